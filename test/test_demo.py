"""The main job: ``flapping-flight demo`` end to end through the lockstep ROS graph.

Exactly what ``make demo`` runs (bring-up with the recorder, takeoff, hover, ``escape/trigger``,
the policy's escape, hover, landing, shutdown, analysis of the new bag), with the demo's own
parameters: 20 s of wall time here. Checks what the user is promised: exit 0, a bag with every
phase in it, a report, the plots, and an escape that meets issue 6's success definition, judged
by the analysis on the recorded ground truth. The trigger's sim time depends on the wall-clock
retry of the call; with session 4's policy and IMU model the outcome hung on that tick (3 of
about 12 runs did not complete), so the test then checked only that the escape was judged.
Session 5's IMU model and policy succeed on every tick measured (see the assertion).
"""

import json
import math
import os
import subprocess
import sys

from flapping_flight.bag.reader import BagReader
import pytest

pytestmark = pytest.mark.ros


def test_demo_flies_the_escape_and_leaves_bag_report_and_plots(tmp_path):
    out = tmp_path / 'demo'
    cmd = [sys.executable, '-m', 'flapping_flight.cli', 'demo', '--out', str(out),
           '--seed', '0']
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
    report = (analysis / 'report.md').read_text()
    for png in ('trajectory.png', 'kinematics.png', 'wings.png', 'adaptation.png'):
        assert (analysis / png).stat().st_size > 10_000, png
    result = json.loads((analysis / 'analysis.json').read_text())
    (maneuver,) = result['maneuvers']
    # The escape meets issue 6's success definition (issue 9). Ten demo runs in session 5, each
    # triggered on another tick (t0 5.46-5.80 s), all succeeded in 19.3-21.3 wingbeats, with
    # the hold within 51-54 mm (limit 70) and 8-10 deg (limit 30).
    assert maneuver['success'], maneuver['reason']
    assert 'success' in report and 'success' in text
    assert maneuver['t0'] > 0 and maneuver['target_heading'] == pytest.approx(math.pi)
    assert 'setpoint jump' in maneuver['trigger'] and maneuver['target_source'] == 'setpoint'
    assert result['missing_topics'] == {}
    assert result['tracking_table'] is not None


def test_demo_refuses_an_output_folder_that_holds_a_bag(tmp_path):
    # The recorder would refuse to overwrite it, and the analysis then report the old flight.
    old = tmp_path / 'flight.mcap'
    old.write_bytes(b'old flight')
    proc = subprocess.run([sys.executable, '-m', 'flapping_flight.cli', 'demo', '--out',
                           str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert str(old) in proc.stderr and 'already holds a demo bag' in proc.stderr
    assert old.read_bytes() == b'old flight' and not (tmp_path / 'launch.log').exists()
