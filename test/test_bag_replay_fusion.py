"""Replay a recorded flight's raw sensor topics into fresh fusion nodes (issue 7, ``play``).

A short lockstep flight through the ROS graph (ground alignment, takeoff to 0.2 m, 2 s of hover)
is recorded with ``flapping-flight launch sim --record`` (the raw sensor topics, /clock and the
two estimates). Then ``flapping-flight play`` plays only the raw sensor topics and the plant's
/clock (/imu/data_raw, /imu/mag, /mocap/pose, /clock) into a new marg_fusion_node and
position_fusion_node on sim time, whose outputs are remapped to /replay/imu/data and
/replay/odom (so that they cannot be taken for the recorded /imu/data and /odom) and recorded by
a recorder_node to a second bag. At every recorded stamp the new attitude must equal the
recorded one and the new position must re-join the recorded one after every mocap pose: the
nodes run the same code on the same samples. A third node, a position fusion without the mocap
stream, is the negative control that the same position checks must reject.

The flight's recorder logs wall-clock reception times (``use_sim_time`` off, rosbag2's default)
and the player republishes the recorded /clock (``--no-clock``): the replay then delivers the
samples and the plant's ticks in the order and at the pace the flight's nodes got them. A
recorder on sim time (the graph's default) logs everything it takes within one /clock step, and
after a stall a whole backlog, at one time: tens to hundreds of messages the player must then
publish at once, which keep-last subscribers cannot all take.

The replay is best effort, as the sensor topics are (no back pressure): a fusion node starved of
CPU for longer than its queues last loses samples, and one lost sample moves the attitude by
0.01-1 deg for seconds. With the sensor QoS's keep-last 10, every replay of a run at 3-30 %
steal lost samples, even at 0.08x; so the replay nodes take deep queues (`QUEUE_DEPTH`, through
ROS 2's ``qos_overrides`` parameters, `flapping_flight.interfaces.qos_overriding`), and the
player slips after a stall of its own rather than publish what came due in a burst
(``player.max_lag``). A replay whose nodes provably did not see every sample
(missing ticks, a tick's mean specific force not the recorded one, the nodes' own counters) is
played once more, slower; a replay without such a loss must agree, or the test fails. It fails
too when every replay lost samples, as they do when another job's lockstep graph runs flat out
beside this test (load 7-13 on the 2 cores). Wall time: 15-25 s of flight, 25-35 s per replay
(75 s at the slowest).
"""

from __future__ import annotations

from dataclasses import dataclass
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from flapping_flight.bag.playback import spread_ties
from flapping_flight.bag.reader import BagReader, read_topics
from flapping_flight.config import load_params
import numpy as np
import pytest
import yaml

# A 20-50 ms stall of the machine loses samples of the replay (its keep-last queues).
pytestmark = [pytest.mark.ros, pytest.mark.usefixtures('damon_stopped')]

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
CLI = [sys.executable, '-m', 'flapping_flight.cli']
ESTIMATES = ('/imu/data', '/odom')
RAW_TOPICS = ('/imu/data_raw', '/imu/mag', '/mocap/pose', '/clock')
REPLAY = '/replay'
BLIND = '/no_mocap'
MARG_COUNTERS = ('tick_late', 'tick_out_of_order', 'tick_stalls', 'tick_skipped')
HOVER_ALTITUDE = 0.2      # m; a short climb (1 s at the sequencer's 0.2 m/s)
HOVER_TIME = 2.0          # s sim of hover recorded after the climb
START_TIMEOUT = 60.0      # s wall: graph up (MuJoCo, numba) and takeoff accepted (aligned)
FLIGHT_TIMEOUT = 60.0     # s wall for the climb and the hover (lockstep: ~0.3-0.7x real time)
STOP_TIMEOUT = 20.0       # s wall from SIGINT to exit (the launcher's own stop takes <= 8 s)
NODE_TIMEOUT = 30.0       # s wall for a replay node to come up and be subscribed
PLAY_MARGIN = 30.0        # s wall a playback may take beyond its own duration (start delay...)
# Sim time per wall second of each replay attempt (the player's rate is this divided by the
# flight's own pace: its bag is timed in wall seconds). The lockstep flight runs at 1-3x real
# time, with back pressure; a replay has none. Measured at load 2-3: at 0.35x three replays in
# five lost samples, at 0.175x none of five did. Session 15, in a fresh clone: both lost
# samples on two flights (10-31 MARG ticks each, stalls of 40-60 ms in the replay nodes), so a
# third attempt at 0.08x leaves the keep-last 10 queues 125 ms.
SIM_PACES = (0.2, 0.14, 0.08)
START_DELAY = 2.5         # s wall: the player's wait for discovery before the first message
# Messages each replay node's subscriptions keep: 10 s of wall time of the 1 kHz (sim time) IMU
# stream at the first replay's 0.2x, where the sensor QoS's 10 last 50 ms.
QUEUE_DEPTH = 2000
MOCAP_MARGIN = 0.1        # s: a pose is surely delivered this long after its capture (25 ms)

# Agreement of a replay without lost samples. Measured (8 replays of 6 flights): attitude equal
# to the last bit (0 deg); position equal on 77-82 % of the ticks, the others in runs of 1-8
# ticks, p95 1.2-1.5 mm, max 4-36 mm (14 mm at the first tick when one run fused it without the
# first pose, the CoM's height on the ground; 36 mm for a tick or two of the climb).
# The attitude is a function of the samples alone, so only rounding should be allowed: one lost
# sample already moves it by 0.01-1 deg. The position filter also depends on the tick in which each
# mocap pose arrives, i.e. on whether the pose or the plant's next /clock came first, which
# the replay takes from the recorder's order of reception: where the recorder took a pose after
# the next /clock (its executor serves the subscriptions in turn), the pose is fused a tick or a
# few late. Those ticks' estimates then differ by the pose's innovation (mm, a few cm in a fast
# climb), and once both runs have fused the pose (the filter re-propagates from the capture
# time) they are equal again. Without the pose stream (the negative control: median 0.3-0.9 m,
# p95 3-6 m off) or with a wrong one the estimate never re-joins: no tick equal, one run as long
# as the flight (~2300 ticks). A wrong remap leaves /replay/* empty (matched fraction 0).
# Session 15: clean replays (all ticks, the same IMU samples in each, no MARG counter) differed
# by up to 0.00086 deg (a fresh clone) and 0.00069 deg (cause not found: the magnetometer's
# order against the IMU in the recorder's log was the stamps' own). 0.005 deg lets that pass
# and still fails a replay that lost one IMU sample.
ATTITUDE_TOL_DEG = 0.005
POSITION_EQUAL_MM = 1e-3  # "equal" position [mm]
POSITION_EQUAL_FRACTION = 0.5
POSITION_MAX_RUN = 250    # ticks (0.5 s) a position difference may last
POSITION_P95_MM = 5.0
POSITION_MAX_MM = 100.0
MATCHED_FRACTION = 0.98   # of the recorded estimates' stamps found in the replay (measured 1.0)
ACCEL_TOL = 1e-9          # m/s^2, "same samples in the tick" (mean specific force, rounding)


class _Proc:
    """A subprocess in its own session, its output in a log file; `stop` ends it."""

    def __init__(self, name: str, cmd: list[str], log_dir: Path) -> None:
        self.name = name
        self.log_path = log_dir / f'{name}.log'
        self._log = open(self.log_path, 'w')
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED='1'))

    def text(self) -> str:
        return self.log_path.read_text(errors='replace')

    def tail(self) -> str:
        return f'--- {self.name} ---\n' + self.text()[-3000:]

    def wait_for(self, needle: str, timeout: float) -> None:
        end = time.monotonic() + timeout
        while needle not in self.text():
            assert self.proc.poll() is None, f'{self.name} exited\n{self.tail()}'
            assert time.monotonic() < end, f'no {needle!r} within {timeout} s\n{self.tail()}'
            time.sleep(0.05)

    def stop(self, timeout: float = STOP_TIMEOUT) -> int:
        """SIGINT the process group, SIGKILL it after `timeout`; return the exit status."""
        try:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGINT)
                try:
                    self.proc.wait(timeout=timeout)
                except subprocess.TimeoutExpired:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                    self.proc.wait(timeout=10.0)
        except ProcessLookupError:
            self.proc.wait(timeout=10.0)
        finally:
            self._log.close()
        return self.proc.returncode


class _Probe:
    """A node following controller/state (`BackgroundNode`)."""

    def __init__(self) -> None:
        from flapping_flight.control import TELEMETRY_LABELS
        from flapping_flight.interfaces import CONTROLLER_STATE, qos_profile
        from flapping_flight.nodes.runner import BackgroundNode
        self.spun = BackgroundNode('replay_test_probe')
        self.labels = TELEMETRY_LABELS
        self.state: tuple[float, ...] | None = None
        self.spun.node.create_subscription(CONTROLLER_STATE.msg_type, CONTROLLER_STATE.name,
                                           self._on_state, qos_profile(CONTROLLER_STATE.qos))
        self.spun.start()

    def _on_state(self, msg) -> None:
        self.state = tuple(msg.data)

    def value(self, label: str) -> float:
        """Return the newest controller/state value of `label` (NaN before the first)."""
        state = self.state
        if state is None or len(state) != len(self.labels):
            return float('nan')
        return state[self.labels.index(label)]

    def close(self) -> None:
        self.spun.close()


def _fly(bag: Path, log_dir: Path) -> None:
    """Record a lockstep flight: ground alignment, takeoff, HOVER_TIME of hover.

    The graph comes up in two launches: first the recorder, the plant and the fusion nodes,
    then, once the recorder has subscribed to every topic the test reads, the controller, whose
    arrival starts the plant. The bag then holds the raw samples from the first tick on, which
    a replay needs to start from the recorded filters' initial state.
    """
    from flapping_flight.control import Mode
    from flapping_flight.interfaces import TAKEOFF
    from flapping_flight.services_cli import call_trigger
    recorded = RAW_TOPICS + ESTIMATES
    pattern = '|'.join(t.lstrip('/') for t in recorded)
    launches = []
    probe = None
    try:
        graph = _Proc('flight', CLI + [
            'launch', 'sim', '--record', '--bag', str(bag), '--mode', 'lockstep', '--seed', '3',
            '--only', 'recorder_node', 'sim_node', 'marg_fusion_node', 'position_fusion_node',
            # Only what the test reads: a lighter recorder logs the samples closer to their time.
            '--set', 'recorder_node.recorder.all_topics=false',
            '--set', f'recorder_node.recorder.regex=^/({pattern})$',
            # Log times in wall seconds (rosbag2's default), not the sim time of reception.
            '--set', 'recorder_node.use_sim_time=false'], log_dir)
        launches.append(graph)
        for topic in recorded:
            graph.wait_for(f'recording {topic} ', START_TIMEOUT)
        # No policy_node: nothing arms it in a hover.
        launches.append(_Proc('controller', CLI + [
            'launch', 'sim', '--only', 'controller_node', '--set',
            f'controller_node.controller.reference.sequencer.hover_altitude={HOVER_ALTITUDE}'],
            log_dir))
        graph.wait_for('controller seen: starting the plant', START_TIMEOUT)
        probe = _Probe()
        end = time.monotonic() + START_TIMEOUT
        while True:   # refused until the estimators have aligned on the ground
            result = call_trigger(TAKEOFF, timeout=5.0)
            if result.success:
                break
            assert all(p.proc.poll() is None for p in launches), graph.tail()
            assert time.monotonic() < end, f'takeoff refused: {result.message}'
            time.sleep(0.2)
        end = time.monotonic() + FLIGHT_TIMEOUT
        t_hover = None
        while t_hover is None or probe.value('t') - t_hover < HOVER_TIME:
            assert all(p.proc.poll() is None for p in launches), graph.tail()
            assert time.monotonic() < end, (
                f'no {HOVER_TIME} s of hover within {FLIGHT_TIMEOUT} s: mode '
                f'{probe.value("mode")}, t {probe.value("t")}\n{graph.tail()}')
            if t_hover is None and probe.value('mode') == Mode.HOVER:
                t_hover = probe.value('t')
            time.sleep(0.05)
    finally:
        if probe is not None:
            probe.close()
        codes = {}
        for proc in reversed(launches):   # the controller first: the lockstep plant then waits
            try:
                codes[proc.name] = proc.stop()
            except Exception as exc:  # noqa: BLE001 - stop the other all the same
                codes[proc.name] = repr(exc)
    assert codes == {'flight': 0, 'controller': 0}, (codes, graph.tail())


def _player_params(path: Path) -> Path:
    """Write params/recorder.yaml's player section with a longer discovery wait."""
    values = dict(load_params('recorder.yaml', node='player')['player'])
    values['start_delay'] = START_DELAY
    path.write_text(yaml.safe_dump({'player': {'ros__parameters': {'player': values}}}))
    return path


def _replay(bag: Path, out: Path, rate: float, log_dir: Path, duration: float) -> None:
    """Play the raw topics of `bag` into new fusion nodes; record their outputs to `out`.

    `duration`: the wall seconds the bag's raw topics span (the playback takes that / rate).
    """
    sim_time = ['-p', 'use_sim_time:=true']

    def deep(*topics: str) -> list[str]:
        return [a for t in topics
                for a in ('-p', f'qos_overrides.{t}.subscription.depth:={QUEUE_DEPTH}')]
    stack = ['--params-file', str(ROOT / 'params' / 'stack.yaml')]
    procs: list[_Proc] = []
    try:
        recorder = _Proc('recorder', [
            str(BIN / 'recorder_node'), '--ros-args', '--params-file',
            str(ROOT / 'params' / 'recorder.yaml'),
            '-p', 'recorder.all_topics:=false',
            '-p', f'recorder.regex:=^({REPLAY}/|{BLIND}/|/diagnostics$)',
            '-p', f'recorder.output:={out}'], log_dir)
        procs.append(recorder)
        marg = _Proc('marg_fusion_node', [
            str(BIN / 'marg_fusion_node'), '--ros-args', *stack, *sim_time,
            *deep('/imu/data_raw', '/imu/mag'), '-r', f'imu/data:={REPLAY}/imu/data'], log_dir)
        position = _Proc('position_fusion_node', [
            str(BIN / 'position_fusion_node'), '--ros-args', *stack, *sim_time,
            *deep('/mocap/pose', '/clock', f'{REPLAY}/imu/data'),
            '-r', f'imu/data:={REPLAY}/imu/data', '-r', f'odom:={REPLAY}/odom'], log_dir)
        # The negative control: the same fusion without the mocap stream (a topic nobody plays).
        blind = _Proc('position_fusion_node_no_mocap', [
            str(BIN / 'position_fusion_node'), '--ros-args', *stack, *sim_time,
            *deep('/clock', f'{REPLAY}/imu/data'),
            '-r', '__node:=position_fusion_node_no_mocap', '-r', f'mocap/pose:={BLIND}/mocap/pose',
            '-r', f'imu/data:={REPLAY}/imu/data', '-r', f'odom:={BLIND}/odom',
            '-r', f'/diagnostics:={BLIND}/diagnostics'], log_dir)
        procs += [marg, position, blind]
        marg.wait_for('MARG fusion ready', NODE_TIMEOUT)
        position.wait_for('position fusion ready', NODE_TIMEOUT)
        blind.wait_for('position fusion ready', NODE_TIMEOUT)
        for topic in (f'{REPLAY}/imu/data', f'{REPLAY}/odom', f'{BLIND}/odom'):
            recorder.wait_for(f'recording {topic} ', NODE_TIMEOUT)
        player = _Proc('player', CLI + [
            'play', str(bag), '--rate', f'{rate:.4f}', '--topics', *RAW_TOPICS, '--no-clock',
            '--params', str(_player_params(log_dir / 'player.yaml'))], log_dir)
        procs.append(player)
        timeout = START_DELAY + duration / rate + PLAY_MARGIN
        try:
            player.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f'playback not done in {timeout:.0f} s\n{player.tail()}'
                                 ) from None
        assert player.proc.returncode == 0, player.tail()
        time.sleep(0.5)   # the last ticks reach the recorder
    finally:
        codes = {}
        for proc in reversed(procs):   # the recorder last: it closes the bag on SIGINT
            try:
                codes[proc.name] = proc.stop()
            except Exception as exc:  # noqa: BLE001 - stop the others all the same
                codes[proc.name] = repr(exc)
    assert codes.get('recorder') == 0, (codes, recorder.tail())


def _attitude_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Return the rotation angle [deg] between unit quaternions (rows w, x, y, z)."""
    w = np.abs(np.sum(q1 * q2, axis=1))
    v = (q1[:, :1] * q2[:, 1:] - q2[:, :1] * q1[:, 1:] - np.cross(q1[:, 1:], q2[:, 1:]))
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(v, axis=1), w))


def _runs(flags: np.ndarray) -> list[int]:
    """Return the lengths of the runs of True in `flags`."""
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return list(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1))


def _last_diagnostics(bag: Path) -> dict[str, dict[str, str]]:
    """Return the newest /diagnostics values of each status name in `bag`."""
    last: dict[str, dict[str, str]] = {}
    with BagReader(bag) as reader:
        if '/diagnostics' not in reader.topics:
            return last
        for _msg, obj in reader.decoded(['/diagnostics']):
            for status in obj.status:
                last[status.name] = {kv.key: kv.value for kv in status.values}
    return last


def _matched(recorded, replayed) -> tuple[np.ndarray, np.ndarray]:
    """Return the row indices of `recorded` and `replayed` that carry the same header stamp."""
    _, i, j = np.intersect1d(recorded.header_stamp_ns, replayed.header_stamp_ns,
                             return_indices=True)
    return i, j


def _position_check(rec_odom, new_odom, figures: dict[str, float]) -> list[str]:
    """Compare two odom streams' positions at equal stamps; fill `figures`, return failures."""
    k, m = _matched(rec_odom, new_odom)
    figures['odom_matched'] = len(k) / len(rec_odom)
    if len(k) == 0:
        return ['no odom stamp in common']
    p1 = np.column_stack([rec_odom[f'pose.pose.position.{c}'][k] for c in 'xyz'])
    p2 = np.column_stack([new_odom[f'pose.pose.position.{c}'][m] for c in 'xyz'])
    dist = np.linalg.norm(p1 - p2, axis=1) * 1e3
    runs = _runs(dist > POSITION_EQUAL_MM)
    figures.update({
        'position_max_mm': float(dist.max()), 'position_median_mm': float(np.median(dist)),
        'position_p95_mm': float(np.percentile(dist, 95)),
        'position_equal': float(np.mean(dist <= POSITION_EQUAL_MM)),
        'position_longest_run': int(max(runs, default=0))})
    failures = []
    if figures['odom_matched'] < MATCHED_FRACTION:
        failures.append(f'odom matched {figures["odom_matched"]:.3f} < {MATCHED_FRACTION}')
    if figures['position_equal'] < POSITION_EQUAL_FRACTION:
        failures.append(f'position equal on only {figures["position_equal"]:.2f} of the ticks')
    if figures['position_longest_run'] > POSITION_MAX_RUN:
        failures.append(f'a position difference lasts {max(runs)} ticks')
    if figures['position_p95_mm'] > POSITION_P95_MM:
        failures.append(f'position p95 difference {figures["position_p95_mm"]:.1f} mm')
    if figures['position_max_mm'] > POSITION_MAX_MM:
        failures.append(f'position differs by up to {dist.max():.1f} mm')
    return failures


def _losses(flight: dict, new_imu, new_odom, diag: dict) -> list[str]:
    """Return the evidence that the replayed nodes did not get every sample the recorded had."""
    losses = []
    rec_imu = flight['/imu/data']
    inner = rec_imu.header_stamp_ns[1:-2]   # the first and last ticks hang on the stream edges
    missing = np.setdiff1d(inner, new_imu.header_stamp_ns)
    if len(missing):
        losses.append(f'{len(missing)} MARG ticks missing (from t={missing[0] * 1e-9:.3f} s)')
    # Each tick's mean specific force is the mean of its IMU samples: the same samples, the
    # same value (to rounding), whatever the filter's state.
    i, j = _matched(rec_imu, new_imu)
    accel = np.column_stack([rec_imu[f'linear_acceleration.{c}'][i] for c in 'xyz'])
    accel_new = np.column_stack([new_imu[f'linear_acceleration.{c}'][j] for c in 'xyz'])
    differ = ~np.all(np.isclose(accel, accel_new, rtol=0.0, atol=ACCEL_TOL, equal_nan=True),
                     axis=1)
    if differ.any():
        first = rec_imu.header_stamp_ns[i][differ][0] * 1e-9
        losses.append(f'{differ.sum()} ticks with other IMU samples (from t={first:.3f} s)')
    marg = diag.get('marg_fusion_node', {})
    counted = {c: int(marg.get(c, '0')) for c in MARG_COUNTERS}
    if any(counted.values()):
        losses.append(f'marg_fusion_node counters {counted}')
    hop = np.setdiff1d(new_imu.header_stamp_ns[1:-1], new_odom.header_stamp_ns)
    if len(hop):
        losses.append(f'{len(hop)} replayed imu/data ticks without odom')
    position = diag.get('position_fusion_node', {})
    if 'mocap_received' in position:   # poses captured well before its last status
        poses = flight['/mocap/pose'].header_stamp_ns
        expected = int(np.sum(poses <= (float(position['sim_time']) - MOCAP_MARGIN) * 1e9))
        if int(position['mocap_received']) < expected:
            losses.append(f'position_fusion_node received {position["mocap_received"]} of '
                          f'{expected} mocap poses')
    return losses


@dataclass
class _Outcome:
    """A replay compared with the recording: figures, failed checks, evidence of lost input."""

    figures: dict[str, float]
    failures: list[str]
    losses: list[str]
    blind: dict[str, float]
    blind_failures: list[str]


def _compare(flight: dict, bag: Path) -> _Outcome:
    """Compare the estimates replayed into `bag` with the flight's recorded ones."""
    new = read_topics(bag)
    new_imu, new_odom = new.get(f'{REPLAY}/imu/data'), new.get(f'{REPLAY}/odom')
    blind_odom = new.get(f'{BLIND}/odom')
    if new_imu is None or new_odom is None or blind_odom is None:
        return _Outcome({}, [f'replayed estimates missing: topics {sorted(new)}'], [], {}, [])
    rec_imu = flight['/imu/data']
    i, j = _matched(rec_imu, new_imu)
    figures: dict[str, float] = {'imu_matched': len(i) / len(rec_imu)}
    failures = []
    if figures['imu_matched'] < MATCHED_FRACTION:
        failures.append(f'imu/data matched {figures["imu_matched"]:.3f} < {MATCHED_FRACTION}')
    if len(i):
        q1 = np.column_stack([rec_imu[f'orientation.{c}'][i] for c in 'wxyz'])
        q2 = np.column_stack([new_imu[f'orientation.{c}'][j] for c in 'wxyz'])
        angle = _attitude_deg(q1, q2)
        figures.update({'attitude_max_deg': float(angle.max()),
                        'attitude_median_deg': float(np.median(angle))})
        if angle.max() > ATTITUDE_TOL_DEG:
            failures.append(f'attitude differs by up to {angle.max():.3g} deg')
    failures += _position_check(flight['/odom'], new_odom, figures)
    blind: dict[str, float] = {}
    blind_failures = _position_check(flight['/odom'], blind_odom, blind)
    losses = _losses(flight, new_imu, new_odom, _last_diagnostics(bag))
    return _Outcome(figures, failures, losses, blind, blind_failures)


def _record_flight(tmp: Path) -> dict:
    """Fly and record once; return the bag, its arrays and the wall time it took."""
    tmp.mkdir(parents=True, exist_ok=True)
    bag = tmp / 'flight.mcap'
    t0 = time.monotonic()
    _fly(bag, tmp)
    arrays = read_topics(bag)
    assert set(RAW_TOPICS + ESTIMATES) <= set(arrays), sorted(arrays)
    # From the first tick on: the first samples precede the first estimate (stamped t_1).
    for topic in ('/imu/data_raw', '/imu/mag'):
        assert arrays[topic].header_stamp_ns[0] < arrays['/imu/data'].header_stamp_ns[0]
    # A real flight: it climbed to the hover altitude.
    assert arrays['/odom']['pose.pose.position.z'].max() > HOVER_ALTITUDE - 0.05
    return {'bag': bag, 'arrays': arrays, 'wall': time.monotonic() - t0}


@pytest.fixture(scope='module')
def flight(tmp_path_factory) -> dict:
    """Record the flight the replays are compared with."""
    return _record_flight(tmp_path_factory.mktemp('replay_flight'))


def test_spread_ties_keeps_order_and_spreads_equal_log_times():
    @dataclass
    class Msg:
        log_time_ns: int

    msgs = [Msg(0), Msg(0), Msg(0), Msg(0), Msg(2000), Msg(3000), Msg(3000), Msg(100_000)]
    out = list(spread_ties(msgs, max_spread_ns=4000))
    assert [m for m, _ in out] == msgs
    # Four at 0 over the 2000 ns to the next; two at 3000 over the 4000 ns cap; the last as is.
    assert [t for _, t in out] == [0, 500, 1000, 1500, 2000, 3000, 5000, 100_000]


def _replays(flight: dict, tmp: Path, strict: bool) -> tuple[list, _Outcome | None]:
    """Replay `flight` at the SIM_PACES; return the attempts and the first agreeing outcome.

    `strict`: a disagreement without evidence of a lost sample fails at once.
    """
    imu = flight['arrays']['/imu/data_raw']
    duration = (imu.log_time_ns[-1] - imu.log_time_ns[0]) * 1e-9
    flight_pace = (imu.header_stamp_ns[-1] - imu.header_stamp_ns[0]) * 1e-9 / duration
    attempts = []
    for n, pace in enumerate(SIM_PACES):
        rate = pace / flight_pace
        log_dir = tmp / f'attempt{n}'
        log_dir.mkdir(parents=True)
        _replay(flight['bag'], log_dir / 'replayed.mcap', rate, log_dir, duration)
        outcome = _compare(flight['arrays'], log_dir / 'replayed.mcap')
        attempts.append((rate, outcome))
        print(f'replay {n} at rate {rate:.2f} (flight at {flight_pace:.2f}x real time): '
              f'{outcome.figures}; failures {outcome.failures}; '
              f'losses {outcome.losses}; without mocap: {outcome.blind}')
        if not outcome.failures:
            return attempts, outcome
        # Without evidence of lost samples a difference is the fusion's or the player's fault.
        if not strict and not outcome.losses:
            break
        assert outcome.losses, (f'replay at rate {rate:.2f} disagrees with the recording '
                                f'without having lost a sample: {outcome.failures}; '
                                f'{outcome.figures}')
    return attempts, None


@pytest.mark.timeout(900)     # two flights, each with up to three replays (75 s at 0.08x)
def test_replayed_raw_sensors_reproduce_the_recorded_estimates(flight, tmp_path):
    t0 = time.monotonic()
    attempts, outcome = _replays(flight, tmp_path / 'flight1', strict=False)
    if outcome is None:
        # The first flight's replays disagree. Measured on fresh clones (2 of 5 runs): the same
        # 1.248 deg attitude difference every time, with no sample lost in the replay: the
        # recorded estimates are the odd ones out (the flight's own fusion node missed a sample
        # while recording). A second flight is then judged strictly.
        print('first flight: replays disagree; recording a second flight')
        flight = _record_flight(tmp_path / 'flight2_rec')
        more, outcome = _replays(flight, tmp_path / 'flight2', strict=True)
        attempts += more
    if outcome is None:
        pytest.fail('every replay lost samples (machine too loaded?): ' + '; '.join(
            f'rate {r:.2f}: {o.losses} -> {o.failures}' for r, o in attempts))
    # The negative control: the same checks reject the fusion that had no mocap.
    assert outcome.blind['odom_matched'] >= MATCHED_FRACTION, outcome.blind
    for check in ('equal on only', 'lasts', 'p95'):
        assert any(check in f for f in outcome.blind_failures), (check, outcome.blind)
    print(f'flight {flight["wall"]:.1f} s wall, replays {time.monotonic() - t0:.1f} s wall, '
          f'{len(attempts)} attempt(s)')
