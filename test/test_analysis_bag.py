"""`flapping-flight analyze` on synthetic bags, against numbers computed without the bag.

The main bag is a 9 s `ClosedLoop` flight (takeoff at 0.5 s, at 5 s the escape's setpoint jump
to (-0.21, 0, 0.4) m with heading 180 deg and the maneuver flag) written message by message as
the graph publishes it (test/analysis_bags.py). Table I and the escape metrics of its analysis
must equal `metrics.tracking_table` and `escape.evaluate_escape` run directly on the ClosedLoop
log; the rate report must count what was written. Derived bags drop known messages (gaps) or
whole topics (missing topics, mocap instead of ground truth). Constructed trajectories give
escapes with an analytic completion time.
"""

import json
import math
from pathlib import Path

from analysis_bags import (copy_bag, escape, fly_bag, full_name, takeoff, write_series_bag,
                           WRITER)
from flapping_flight import cli
from flapping_flight.bag.analysis import (AnalysisError, analyze_bag, load_analysis_config,
                                          NEEDS)
from flapping_flight.control import TELEMETRY_LABELS
from flapping_flight.escape import evaluate_escape, load_escape_config
from flapping_flight.geometry import quats_to_euler
from flapping_flight.interfaces import (CONTROLLER_STATE, GROUND_TRUTH, IMU_RAW, MOCAP_POSE,
                                        SETPOINT, Topic, TOPICS, WING_STATE)
from flapping_flight.metrics import MODE_HOVER, MODE_LAND, MODE_TRACK, tracking_table
import numpy as np
import pytest

pytestmark = pytest.mark.ros   # messages are built and serialized with rclpy's types

L = {k: i for i, k in enumerate(TELEMETRY_LABELS)}
CFG = load_analysis_config()
ECFG = load_escape_config()
TARGET = (-0.21, 0.0, 0.4)
T_ESCAPE = 5.0
DURATION = 9.0
FIXTURES = Path('/work/shared/fixtures/rosbag2')


@pytest.fixture(scope='module')
def flight(tmp_path_factory):
    path = tmp_path_factory.mktemp('analysis') / 'escape.mcap'
    return fly_bag(path, DURATION, [(0.5, takeoff), (T_ESCAPE, escape(TARGET, math.pi))])


@pytest.fixture(scope='module')
def analysis(flight):
    return analyze_bag(flight.path)


def _log_columns(flight):
    log = flight.log
    tel = log['telemetry']
    ref = tel[:, [L['ref_x'], L['ref_y'], L['ref_z']]]
    ref_v = tel[:, [L['ref_vx'], L['ref_vy'], L['ref_vz']]]
    return log['t'], tel, ref, ref_v


def test_table_one_equals_the_closed_loop_log(flight, analysis):
    t, tel, ref, ref_v = _log_columns(flight)
    mode = tel[:, L['mode']].copy()
    t0 = flight.setpoints[0][0]
    busy = (((t >= t0) & (t <= t0 + ECFG.settle_window)) | (tel[:, L['maneuver']] > 0.5))
    mode[busy & (mode == MODE_HOVER)] = MODE_TRACK
    expected = tracking_table(t, flight.log['true_position'], ref, mode, ref_v,
                              CFG.steady_speed)
    got = analysis.table
    assert got is not None and analysis.position_source == full_name(GROUND_TRUTH.name)
    assert got.transient_seconds == pytest.approx(expected.transient_seconds)
    assert got.steady_seconds == pytest.approx(expected.steady_seconds)
    assert got.steady_seconds > 0.5 and got.transient_seconds > 3.0
    for part in ('transient', 'steady'):
        for a, b in zip(getattr(got, part), getattr(expected, part)):
            assert (a.mean, a.rms, a.peak) == pytest.approx((b.mean, b.rms, b.peak), abs=1e-9)


def test_escape_metrics_equal_the_closed_loop_log(flight, analysis):
    t, tel, ref, _ = _log_columns(flight)
    log = flight.log
    t0, target, heading = flight.setpoints[0]
    assert t0 == pytest.approx(T_ESCAPE)
    start = ref[np.searchsorted(t, t0) - 1]
    yaw = quats_to_euler(log['true_quat'])[:, 2]
    expected = evaluate_escape(ECFG, t, log['true_position'], log['true_velocity'], yaw, t0,
                               target, heading, contact=log['contact'],
                               direction=np.asarray(target) - start)
    assert len(analysis.maneuvers) == 1
    m = analysis.maneuvers[0]
    assert m.trigger.t0 == pytest.approx(t0, abs=1e-9)
    assert set(m.trigger.sources) == {'setpoint jump', 'maneuver flag'}
    assert m.target_source == 'setpoint'
    got = m.result
    assert expected.t_completion is not None and expected.t_settle is not None
    assert got.t_completion == expected.t_completion
    assert got.t_settle == expected.t_settle
    assert got.completion_wingbeats == pytest.approx((expected.t_completion - t0) * 34.0)
    assert (got.success, got.reason) == (expected.success, expected.reason)
    assert got.hold_max_distance == pytest.approx(expected.hold_max_distance)
    assert got.target == pytest.approx(TARGET) and got.target_heading == pytest.approx(math.pi)


def test_rate_report_counts_what_was_written(flight, analysis):
    reports = {r.topic: r for r in analysis.topics}
    ticks = int(round(DURATION / 0.002))
    expected_counts = {'/clock': ticks, '/imu/data_raw': 2 * ticks, '/imu/mag': 2 * ticks,
                       '/sim/ground_truth': ticks, '/controller/state': ticks,
                       '/wingbeat_cmd': ticks, '/odom': ticks, '/imu/data': ticks,
                       '/sim/wing_state': len(flight.wing_t), '/setpoint': 1}
    for name, n in expected_counts.items():
        assert reports[name].count == n, name
    for topic in TOPICS:
        r = reports.get(full_name(topic.name))
        if r is None or topic.rate_hz is None:
            continue
        assert r.expected_rate_hz == topic.rate_hz
        assert r.stamp_gaps == 0 and r.stamp_missing == 0 and r.log_stalls == 0, r
        if topic.name != MOCAP_POSE.name:
            assert r.stamp_rate_hz == pytest.approx(topic.rate_hz, rel=1e-6), r
            assert r.coverage == pytest.approx(1.0, abs=1e-3)
    assert reports['/controller/state'].stamp_source == 'data[t]'
    assert reports['/wingbeat_cmd'].stamp_source == 'data[stamp]'
    assert reports['/clock'].stamp_source == 'clock'
    # Controller time exists only while flying: takeoff at 0.5 s, so ~0.5 s carry no time.
    ctrl = reports['/controller/state']
    assert ctrl.stamped == analysis.flight.controller.t.size
    assert ctrl.count - ctrl.stamped == pytest.approx(0.5 / 0.002, abs=2)
    # Mocap delivered at the start carries the pre-start captures stamped 0 (convert.pose_msg).
    assert reports['/mocap/pose'].stamp_backwards >= 1
    assert set(analysis.missing) == {'policy/residual', '/diagnostics'}


def test_dropped_messages_are_found_as_gaps(flight, tmp_path):
    drops = {'/imu/data_raw': range(2000, 2050), '/controller/state': range(3000, 3010),
             '/sim/wing_state': range(100, 101), '/clock': range(10, 13)}
    path = tmp_path / 'gaps.mcap'
    copy_bag(flight.path, path, lambda topic, i: i not in drops.get(topic, ()))
    reports = {r.topic: r for r in analyze_bag(path).topics}
    for topic, dropped in drops.items():
        r = reports[topic]
        assert (r.stamp_gaps, r.stamp_missing) == (1, len(dropped)), r
        assert r.stamp_max_step_s == pytest.approx((len(dropped) + 1) / r.expected_rate_hz)
    # Receive-time pauses over 20 ms: the imu (51 ms) and controller (22 ms) drops only.
    assert reports['/imu/data_raw'].log_stalls == 1
    assert reports['/controller/state'].log_stalls == 1
    assert reports['/clock'].log_stalls == 0 and reports['/sim/wing_state'].log_stalls == 0
    assert reports['/imu/mag'].stamp_missing == 0


def test_missing_topics_are_named_and_mocap_stands_in(flight, analysis, tmp_path):
    gone = {full_name(t.name) for t in (GROUND_TRUTH, WING_STATE, SETPOINT)}
    path = tmp_path / 'robot.mcap'
    copy_bag(flight.path, path, lambda topic, i: topic not in gone)
    a = analyze_bag(path)
    for t in (GROUND_TRUTH, WING_STATE, SETPOINT):
        assert a.missing[t.name] == NEEDS[t.name]
    assert a.position_source == full_name(MOCAP_POSE.name)
    assert any('mocap/pose' in n for n in a.notes)
    # Table I from 200 Hz mocap (0.1 mm noise) interpolated at the ticks: close to the truth's.
    for part in ('transient', 'steady'):
        for got, truth in zip(getattr(a.table, part), getattr(analysis.table, part)):
            assert got.rms == pytest.approx(truth.rms, abs=0.5)
    # The maneuver is still found (flag), the target is the controller's reference.
    (m,) = a.maneuvers
    assert m.trigger.sources == ('maneuver flag',) and m.target_source == 'controller reference'
    assert m.result.target == pytest.approx(TARGET, abs=1e-3)
    truth = analysis.maneuvers[0].result
    assert abs(m.trigger.t0 - truth.t0) <= 0.0021
    assert abs(m.result.t_completion - truth.t_completion) <= 0.0101
    text = a.markdown()
    assert '## Missing topics' in text and 'sim/wing_state' in text


def test_command_line_writes_report_plots_and_json(flight, tmp_path, capsys):
    out = tmp_path / 'out'
    assert cli.main(['analyze', str(flight.path), '--out', str(out), '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    assert data['maneuvers'][0]['t_completion'] is not None
    assert data['tracking_table']['steady']['z']['rms'] > 0.0
    assert data['wingbeat_frequency_hz'] == 34.0
    names = {'trajectory.png', 'kinematics.png', 'wings.png', 'adaptation.png'}
    for name in names:
        blob = (out / name).read_bytes()
        assert blob[:8] == b'\x89PNG\r\n\x1a\n' and len(blob) > 10_000, name
    report = (out / 'report.md').read_text()
    for name in names:
        assert f']({name})' in report
    assert '## Tracking error (Table I)' in report and '| 5.000 |' in report
    assert json.loads((out / 'analysis.json').read_text())['bag'] == str(flight.path)


def test_nothing_to_analyze_is_an_error(tmp_path, capsys):
    with pytest.raises(AnalysisError, match='none of the flight graph topics'):
        analyze_bag(FIXTURES / 'talker.mcap')
    assert cli.main(['analyze', str(FIXTURES / 'talker.mcap'), '--out', str(tmp_path)]) == 2
    assert 'nothing to analyze' in capsys.readouterr().err
    assert cli.main(['analyze', str(tmp_path / 'absent.mcap')]) == 2
    assert 'not found' in capsys.readouterr().err


def _constructed(tau=0.1, tau_h=0.02, duration=4.5, t0=0.5, y_offset=0.003):
    t = np.round(np.arange(0.002, duration, 0.002), 9)
    s = np.clip(t - t0, 0.0, None)
    e = -0.21 * np.exp(-s / tau)
    p = np.stack([TARGET[0] - e, np.full_like(t, y_offset), np.full_like(t, TARGET[2])], 1)
    v = np.zeros_like(p)
    v[:, 0] = np.where(t >= t0, e / tau, 0.0)
    yaw = np.mod(math.pi * (1.0 - np.exp(-s / tau_h)) + math.pi, 2 * math.pi) - math.pi
    after = t >= t0 - 1e-9
    armed = after & (t < t0 + 1.5)   # the policy disarms after completion
    ctrl = {'t': t, 'mode': np.full_like(t, MODE_HOVER), 'maneuver': armed.astype(float),
            'ref_x': np.where(after, TARGET[0], 0.0), 'ref_z': np.full_like(t, TARGET[2]),
            'ref_yaw': np.where(after, math.pi, 0.0)}
    s_c = max(tau * math.log(0.21 / 0.05), tau * math.log(0.21 / tau), tau_h * math.log(4.0))
    t_c = math.ceil(round((t0 + s_c) / 0.002, 9)) * 0.002
    return t, p, v, yaw, ctrl, t_c


def test_target_is_taken_before_a_landing_moves_the_reference(tmp_path):
    # The robot lands 2 s after the trigger, inside the 3 s settle window: the landing's
    # descending reference must not become the escape's target.
    t, p, v, yaw, ctrl, t_c = _constructed()
    landing = t >= 2.5
    ctrl['mode'] = np.where(landing, float(MODE_LAND), ctrl['mode'])
    ctrl['ref_z'] = np.where(landing, TARGET[2] - 0.3 * (t - 2.5), ctrl['ref_z'])
    path = tmp_path / 'landing.mcap'
    write_series_bag(path, t, p, v, yaw, controller=ctrl)
    (m,) = analyze_bag(path).maneuvers
    assert m.target_source == 'controller reference'
    assert m.result.target == pytest.approx(TARGET, abs=1e-9)
    assert m.result.t_completion == pytest.approx(t_c, abs=1e-9)


def test_escape_setpoint_jump_topic_gives_trigger_and_target(tmp_path):
    # policy_node sends p_T on setpoint/jump, not setpoint: it is a setpoint to the analysis,
    # and a bag without messages on setpoint is then not short of setpoints.
    from flapping_flight.bag.reader import BagReader
    from flapping_flight.bag.writer import BagWriter
    t, p, v, yaw, ctrl, t_c = _constructed()
    src = tmp_path / 'src.mcap'
    write_series_bag(src, t, p, v, yaw, controller=ctrl, setpoints=[(0.5, TARGET, math.pi)])
    path = tmp_path / 'jump.mcap'
    with BagReader(src) as reader, BagWriter(path, WRITER) as writer:
        handles = {}
        for name, info in reader.topics.items():
            new = '/setpoint/jump' if name == '/setpoint' else name
            handles[name] = writer.add_topic(new, info.type_name)
        writer.add_topic('/setpoint', 'geometry_msgs/msg/PoseStamped')     # recorded, empty
        for m in reader.messages():
            writer.write(handles[m.topic], m.log_time_ns, m.data)
    a = analyze_bag(path)
    (m,) = a.maneuvers
    assert 'setpoint jump' in m.trigger.sources and m.target_source == 'setpoint'
    assert m.result.t_completion == pytest.approx(t_c, abs=1e-9)
    assert SETPOINT.name not in a.missing


def test_constructed_escape_has_its_known_completion(tmp_path):
    t, p, v, yaw, ctrl, t_c = _constructed()
    path = tmp_path / 'constructed.mcap'
    write_series_bag(path, t, p, v, yaw, controller=ctrl)
    a = analyze_bag(path)
    (m,) = a.maneuvers
    assert set(m.trigger.sources) == {'maneuver flag', 'reference step'}
    assert m.trigger.t0 == pytest.approx(0.5) and m.target_source == 'controller reference'
    assert m.result.t_completion == pytest.approx(t_c, abs=1e-9)
    assert m.result.completion_wingbeats == pytest.approx((t_c - 0.5) * 34.0)
    assert m.result.success
    # Table I: steady state is the hover outside [t0, t0 + 3 s], 3 mm off in y exactly.
    steady = (t < 0.5) | (t > 3.5)
    assert a.table.steady_seconds == pytest.approx(steady.sum() * 0.002)
    assert a.table.steady[1].mean == pytest.approx(3.0) and a.table.steady[0].peak < 1e-9
    assert a.table.transient[0].peak == pytest.approx(210.0, abs=1e-6)
    # The same flight seen by mocap only (velocity by differentiation): same completion tick.
    path = tmp_path / 'constructed_mocap.mcap'
    write_series_bag(path, t, p, v, yaw, controller=ctrl, truth_topic=MOCAP_POSE)
    a = analyze_bag(path)
    assert a.position_source == full_name(MOCAP_POSE.name)
    assert a.maneuvers[0].result.t_completion == pytest.approx(t_c, abs=1e-9)
    assert a.missing[GROUND_TRUTH.name] == NEEDS[GROUND_TRUTH.name]


def test_setpoint_alone_triggers_and_a_lone_truth_gives_no_table(tmp_path):
    t, p, v, yaw, _, t_c = _constructed()
    path = tmp_path / 'setpoint.mcap'
    write_series_bag(path, t, p, v, yaw, setpoints=[(0.5, TARGET, math.pi)])
    a = analyze_bag(path)
    (m,) = a.maneuvers
    assert m.trigger.sources == ('setpoint jump',) and m.target_source == 'setpoint'
    assert m.result.t_completion == pytest.approx(t_c, abs=1e-9)
    assert a.table is None and CONTROLLER_STATE.name in a.missing
    assert 'Unavailable' in a.markdown()
    # A setpoint that moves 5 cm without turning is no maneuver.
    path = tmp_path / 'small.mcap'
    write_series_bag(path, t, p, v, yaw, setpoints=[(0.5, (0.05, 0.0, 0.4), 0.0)])
    assert analyze_bag(path).maneuvers == []
    assert IMU_RAW.name in a.missing


def test_truncated_bag_is_analysed_up_to_the_damage(flight, tmp_path):
    data = flight.path.read_bytes()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:int(len(data) * 0.6)])
    a = analyze_bag(cut)
    assert a.damaged and any('damaged' in n for n in a.notes)
    assert 3.0 < a.duration_s < 0.75 * DURATION
    assert a.table is not None and a.table.steady_seconds > 0.0


def test_a_topic_of_the_wrong_type_is_not_used(tmp_path):
    t, p, v, yaw, ctrl, _ = _constructed()
    fake = Topic(GROUND_TRUTH.name, MOCAP_POSE.type_name, MOCAP_POSE.qos, GROUND_TRUTH.rate_hz)
    path = tmp_path / 'mistyped.mcap'
    write_series_bag(path, t, p, v, yaw, controller=ctrl, truth_topic=fake)
    a = analyze_bag(path)
    assert a.missing[GROUND_TRUTH.name].endswith(f'(recorded with type {MOCAP_POSE.type_name})')
    assert a.flight.truth is None and a.table is None and a.maneuvers == []
    assert any('no escape metrics' in n for n in a.notes)
    assert any(n.startswith('/sim/ground_truth: type geometry_msgs/msg/PoseStamped')
               for n in a.notes)
    # The topic is still in the rate report, without a nominal rate.
    report = {r.topic: r for r in a.topics}['/sim/ground_truth']
    assert report.count == t.size and report.expected_rate_hz is None
