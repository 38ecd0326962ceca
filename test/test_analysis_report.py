"""The analysis' pure parts without a bag: gap counting, topic lookup, triggers, JSON output.

Flights here are built directly as `Flight` series (no ROS, no bag): two escapes there and back
with the exponential approach of test_analysis_escape.py, so each completion time is known.
"""

import json
import math

from flapping_flight.bag.analysis import (Analysis, ControllerSeries, evaluate_maneuvers,
                                          find_triggers, Flight, load_analysis_config,
                                          resolve_topics, SetpointSeries, stamp_gaps,
                                          TruthSeries)
from flapping_flight.escape import load_escape_config
from flapping_flight.geometry import euler_to_quat
from flapping_flight.metrics import tracking_table
import numpy as np
import pytest

CFG = load_analysis_config()
ECFG = load_escape_config()
DT = 0.002


def test_stamp_gaps_count_missing_messages_and_backward_steps():
    stamps = np.array([0, 1, 2, 5, 6, 6, 8]) * 1_000_000
    gaps, missing, largest, back = stamp_gaps(stamps, 1e6, 1.5)
    assert (gaps, missing, largest, back) == (2, 3, 3_000_000, 1)
    # Only the selected pairs are judged (a flight segment boundary is not a gap).
    pairs = np.array([True, True, False, True, True, True])
    assert stamp_gaps(stamps, 1e6, 1.5, pairs) == (1, 1, 2_000_000, 1)
    # A step of exactly 1.5 periods is within tolerance.
    assert stamp_gaps(np.array([0, 2, 5]), 2.0, 1.5)[:2] == (0, 0)


def test_topics_are_found_under_a_namespace():
    bag = ['/robot1/imu/data_raw', '/robot1/odom', '/robot2/odom', '/clock', '/imu/data']
    found, notes = resolve_topics(bag)
    assert found['imu/data_raw'] == '/robot1/imu/data_raw'
    assert found['imu/data'] == '/imu/data' and found['/clock'] == '/clock'
    assert 'odom' not in found and 'several candidates' in notes[0]
    found, notes = resolve_topics(bag, namespace='/robot2/')
    assert found == {'odom': '/robot2/odom', '/clock': '/clock'} and notes == []


def _approach(t, t0, start, target, psi0, psi1, tau=0.1, tau_h=0.02):
    s = np.clip(t - t0, 0.0, None)
    k = np.exp(-s / tau)[:, None]
    p = np.asarray(target) + (np.asarray(start) - np.asarray(target)) * k
    v = np.where((t >= t0)[:, None], -(p - np.asarray(target)) / tau, 0.0)
    yaw = psi1 + (psi0 - psi1) * np.exp(-s / tau_h)
    return p, v, yaw


def _there_and_back():
    """Return a Flight: escape at 0.5 s to (-0.21, 0, 0.4), back to the origin at 4.5 s."""
    t = np.round(np.arange(DT, 8.5, DT), 9)
    home, away = (0.0, 0.0, 0.4), (-0.21, 0.0, 0.4)
    p1, v1, y1 = _approach(t, 0.5, home, away, 0.0, math.pi)
    p2, v2, y2 = _approach(t, 4.5, away, home, math.pi, 2 * math.pi)
    second = t >= 4.5
    p = np.where(second[:, None], p2, p1)
    v = np.where(second[:, None], v2, v1)
    yaw = np.mod(np.where(second, y2, y1) + math.pi, 2 * math.pi) - math.pi
    quat = np.array([euler_to_quat(0.0, 0.0, y) for y in yaw])
    truth = TruthSeries('/sim/ground_truth', t, p, v, quat,
                        np.stack([np.zeros_like(t), np.zeros_like(t), yaw], axis=1))
    flag = (((t >= 0.55) & (t < 2.0)) | ((t >= 4.8) & (t < 6.0))).astype(float)
    ref = np.where(((t >= 0.5) & (t < 4.5))[:, None], away, home)
    ref_yaw = np.where((t >= 0.5) & (t < 4.5), math.pi, 0.0)
    ctrl = ControllerSeries(t, {'t': t, 'mode': np.full_like(t, 2.0), 'maneuver': flag,
                                'ref_x': ref[:, 0], 'ref_y': ref[:, 1], 'ref_z': ref[:, 2],
                                'ref_yaw': ref_yaw, 'ref_vx': 0 * t, 'ref_vy': 0 * t,
                                'ref_vz': 0 * t}, 0)
    sp = SetpointSeries(np.array([0.5, 4.5]), np.array([away, home]), np.array([math.pi, 0.0]))
    return Flight(truth=truth, controller=ctrl, setpoints=sp)


def test_two_maneuvers_are_separate_and_each_has_its_completion():
    flight = _there_and_back()
    triggers = find_triggers(flight, CFG)
    # 0.5 s: setpoint + reference step + flag 50 ms later (one trigger); 4.5 s: setpoint and
    # reference step; the flag edge at 4.8 s is 0.3 s later, more than trigger_match: its own.
    assert [round(tr.t0, 3) for tr in triggers] == [0.5, 4.5, 4.8]
    assert set(triggers[0].sources) == {'setpoint jump', 'reference step', 'maneuver flag'}
    assert triggers[2].sources == ('maneuver flag',) and triggers[2].target is None
    reports, notes = evaluate_maneuvers(flight, triggers[:2], ECFG)
    assert notes == []
    s_c = max(0.1 * math.log(0.21 / 0.05), 0.1 * math.log(0.21 / 0.1), 0.02 * math.log(4.0))
    for m, t0, heading in zip(reports, (0.5, 4.5), (math.pi, 0.0)):
        expected = math.ceil(round((t0 + s_c) / DT, 9)) * DT
        assert m.result.t_completion == pytest.approx(expected, abs=1e-9)
        assert m.result.target_heading == pytest.approx(heading)
        assert m.result.success
    # The first maneuver is judged up to the second trigger, not beyond.
    assert reports[0].result.data_end < 4.5
    assert reports[1].result.direction == pytest.approx((1.0, 0.0, 0.0))
    assert reports[0].result.direction == pytest.approx((-1.0, 0.0, 0.0))


def test_without_a_true_state_triggers_are_noted():
    flight = _there_and_back()
    flight.truth = None
    reports, notes = evaluate_maneuvers(flight, find_triggers(flight, CFG), ECFG)
    assert reports == [] and 'no escape metrics' in notes[0]


def test_json_output_has_no_nan():
    t = np.arange(0.0, 1.0, DT)
    zeros = np.zeros((t.size, 3))
    table = tracking_table(t, zeros, zeros, np.full(t.size, 1), zeros + 1.0)  # no steady state
    assert math.isnan(table.steady[0].rms)
    analysis = Analysis(bag='x.mcap', duration_s=1.0, damaged=False, topics=[], missing={},
                        table=table, maneuvers=[], notes=[], position_source=None, config=CFG,
                        escape_config=ECFG)
    text = json.dumps(analysis.as_dict(), allow_nan=False)
    assert json.loads(text)['tracking_table']['steady']['x']['rms'] is None
    assert '| x |' in analysis.markdown() and '| - |' in analysis.markdown()
