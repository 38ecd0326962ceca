"""`policy.evaluate`'s summary and report on episode results with known answers.

The episodes are judged by `flapping_flight.escape.evaluate_escape` on the constructed escape of
test_analysis_escape.py (x approaches x_T as exp(-s/tau), the heading error decays as
exp(-s/tau_h)), so which part of the completion condition came last is known: the heading when
tau_h ln 4 is past the translation's max(tau ln(0.21/0.05), tau ln(0.21/tau)).
"""

import math

from flapping_flight.escape import evaluate_escape, load_escape_config
import numpy as np
from policy.evaluate import report_text, summarize
import pytest
from test_analysis_escape import T0, TARGET, trajectory

CFG = load_escape_config()


def _episode(tau: float, tau_h: float) -> dict:
    t, p, v, yaw = trajectory(tau, tau_h)
    result = evaluate_escape(CFG, t, p, v, yaw, T0, TARGET, math.pi).as_dict()
    result.update(termination='', yaw_saturation=0.9, seed=0)
    return result


def test_summary_times_each_completion_condition_and_counts_the_heading_last():
    # (tau, tau_h): heading last in the first two (0.21 s and 0.35 s against 0.14 s and
    # 0.07 s of translation), translation last in the third (0.29 s against 0.03 s).
    episodes = [_episode(0.1, 0.15), _episode(0.05, 0.25), _episode(0.2, 0.02)]
    s = summarize(episodes)
    assert s['completed'] == 3 and s['heading_last'] == 2
    heading = [e['heading_wingbeats'] for e in episodes]
    translation = [e['translation_wingbeats'] for e in episodes]
    assert s['heading_wingbeats']['median'] == pytest.approx(np.median(heading))
    assert s['translation_wingbeats']['median'] == pytest.approx(np.median(translation))
    assert s['completion_wingbeats']['median'] == pytest.approx(
        np.median(np.maximum(heading, translation)))
    summary = {'episodes': 3, 'seed': 0, 'rejected_vehicles': 0, 'policy': s,
               'speedup': None, 'wall_time': 1.0}
    assert 'the heading came last in 2 of 3 completions' in report_text(summary)
