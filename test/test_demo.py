"""The main job, shortened: ``flapping-flight demo`` end to end through the lockstep ROS graph.

Same code path as ``make demo`` (bring-up with the recorder, takeoff, hover, ``escape/trigger``,
the policy's escape, hover, landing, shutdown, analysis of the new bag); only the hover phases
are shorter (a demo parameter file written here). Checks what the user is promised: exit 0, a
bag with every phase in it, a report, the plots, and an escape that meets issue 6's success
definition (judged by the analysis on the recorded ground truth).
"""

import json
import os
from pathlib import Path
import subprocess
import sys

from flapping_flight.bag.reader import BagReader
from flapping_flight.config import params_dir
import pytest
import yaml

pytestmark = pytest.mark.ros

SHORT = {'hover_before_trigger': 1.0}


def _short_config(tmp_path: Path) -> Path:
    doc = yaml.safe_load((params_dir() / 'demo.yaml').read_text())
    doc['/**']['ros__parameters']['demo'].update(SHORT)
    path = tmp_path / 'demo_short.yaml'
    path.write_text(yaml.safe_dump(doc))
    return path


def test_shortened_demo_flies_the_escape_and_leaves_bag_report_and_plots(tmp_path):
    out = tmp_path / 'demo'
    cmd = [sys.executable, '-m', 'flapping_flight.cli', 'demo', '--out', str(out),
           '--config', str(_short_config(tmp_path)), '--seed', '0']
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=400,
                          env=dict(os.environ, PYTHONUNBUFFERED='1'))
    log = (out / 'launch.log').read_text() if (out / 'launch.log').exists() else ''
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:] + log[-3000:]
    text = proc.stdout
    for phase in ('takeoff:', 'escape/trigger:', 'escape done', 'land:',
                  'landed, motors off', 'report:', 'plots:'):
        assert phase in text, (phase, text[-3000:])

    bag = out / 'flight.mcap'
    with BagReader(bag) as reader:
        counts = {name: info.message_count for name, info in reader.topics.items()}
    for topic in ('/imu/data_raw', '/mocap/pose', '/wingbeat_cmd', '/controller/state',
                  '/policy/residual', '/policy/state', '/sim/ground_truth', '/clock'):
        assert counts.get(topic, 0) > 0, (topic, counts)
    # The policy flew: residuals at 500 Hz while armed, over at least 0.2 s of the escape.
    assert counts['/policy/residual'] >= 100

    analysis = out / 'analysis'
    assert (analysis / 'report.md').read_text().count('success') >= 1
    for png in ('trajectory.png', 'kinematics.png', 'wings.png', 'adaptation.png'):
        assert (analysis / png).stat().st_size > 10_000, png
    result = json.loads((analysis / 'analysis.json').read_text())
    (maneuver,) = result['maneuvers']
    assert maneuver['success'], maneuver['reason']
    assert 'setpoint jump' in maneuver['trigger'] and maneuver['target_source'] == 'setpoint'
    assert result['missing_topics'] == {}
    assert maneuver['settle_wingbeats'] is not None
    assert result['tracking_table'] is not None
