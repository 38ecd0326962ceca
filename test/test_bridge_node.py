"""hardware_bridge_node, the robot emulator (a fake plant) and a UDP proxy between them.

The bridge runs as its own process (the installed executable, as the launcher starts it), the
emulator in a forked child, the proxy and a stand-in controller node in the test process. The
proxy can cut the link both ways and inject bytes toward the bridge. The stand-in answers every
second IMU sample with a stamped wingbeat command (motors off on a missing sample); the fake
plant writes the u_z it applied into its gyro x, so the graph sees what the motors got. The
bridge's counters are read from its /diagnostics.

Known answers: IMU samples arrive at 1 kHz in frame base_link, stamped on the node clock no later
than their arrival; ``arm`` succeeds from the robot's ACK and the motors then apply the
commanded u_z; cutting the link stops the emulator's motors more than the watchdog time and at
most one tick after the last command the firmware accepted, the bridge reports the loss on
/diagnostics (level ERROR) and delivers missing (NaN) samples instead of falling silent, and no
command reaches the robot; when the link returns the robot is in FAILSAFE and re-arming
restores the motors. Fuzzed datagrams and corrupted frames are all counted (every fuzzed byte
as junk, each corrupted frame as a CRC error) and never delivered, and no real frame is lost.
Malformed, stale and future commands are rejected by reason. A bad url, an out-of-range
parameter or use_sim_time true ends the executable with status 2 and a message naming the key.
"""

import dataclasses
import math
import multiprocessing
import os
import re
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

from bridge_flight import Proxy
from flapping_flight.config import load_params
from flapping_flight.datatypes import ImuSample, MagSample, SensorBatch, TrueState
from flapping_flight.interfaces import (ARM, BODY_FRAME, DIAGNOSTICS, DISARM, IMU_RAW,
                                        qos_profile, WINGBEAT_CMD)
from flapping_flight.nodes import convert
import numpy as np
import pytest
from sim_node.link import protocol as p
from sim_node.link.emulator import build_emulator
from sim_node.link.params import load_emulator_params
from sim_node.link.transport import UdpTransport

pytestmark = pytest.mark.ros

DOMAIN_ID = '53'
#: The bridge's loss timeout, command age limit and ACK wait and the robot's watchdog here [s]:
#: the emulator, the proxy and the stand-in are Python processes on a shared 2-core machine
#: whose scheduling stalls exceed the defaults (the behaviour at the defaults is
#: test_bridge_failsafe's); the cut lasts 0.3 s and more, the stale command is 1 s old.
LINK_TIMEOUT = 0.1
MAX_AGE = 0.5
ACK_TIMEOUT = 0.1
WATCHDOG = 0.15
EMU = load_emulator_params(overrides={'firmware.watchdog_timeout': WATCHDOG})
SIMFILE = load_params('sim')
TICK = SIMFILE['sim']['control_period']
IMU_PERIOD = SIMFILE['sensors']['imu']['period_substeps'] * SIMFILE['sim']['timestep']
U_Z = 12.0
TIMEOUT = 10.0
DIAG_PERIOD = 0.2


class FakePlant:
    """The `sim_node.plant` API at 1 kHz samples; gyro x carries the applied u_z."""

    def __init__(self) -> None:
        self.k = 0
        self.per_tick = int(round(TICK / IMU_PERIOD))

    @property
    def t(self) -> float:
        return self.k * TICK

    def _state(self) -> TrueState:
        z = np.zeros(3)
        return TrueState(self.t, z, np.array([1.0, 0, 0, 0]), z, z, np.zeros(4), np.zeros(4),
                         True, False)

    def reset(self, seed: int | None = None) -> TrueState:
        self.k = 0
        return self._state()

    def step(self, command: np.ndarray) -> SimpleNamespace:
        t0 = self.t
        self.k += 1
        times = [t0 + (j + 1) * IMU_PERIOD for j in range(self.per_tick)]
        imu = [ImuSample(t, np.array([command[0], 0.0, 0.0]), np.array([0.0, 0.0, 9.81]))
               for t in times]
        mag = [MagSample(t, np.array([2e-5, 0.0, -4.8e-5])) for t in times]
        return SimpleNamespace(sensors=SensorBatch(imu=imu, mag=mag), state=self._state())


def _robot(transport, stop, results) -> None:
    """Child process: run the emulator until `stop`; report the applied commands and counters."""
    emu = build_emulator(FakePlant(), EMU, transport=transport, record_commands=True)
    accepted: list[int] = []
    handle = emu.firmware.handle

    def logged(packet, now):
        n = emu.firmware.counters.accepted
        out = handle(packet, now)
        if emu.firmware.counters.accepted > n:
            accepted.append(now)
        return out

    emu.firmware.handle = logged
    st = emu.run(stop=stop)
    transport.close()
    results.put({'applied': [(t, float(c[0])) for t, c in st.commands_applied],
                 'accepted_us': accepted, 'slips': st.slips,
                 'counters': dataclasses.asdict(emu.firmware.counters)})


class Graph:
    """The bridge process under test and a stand-in controller node on an executor thread."""

    def __init__(self, url: str, log_path: str) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.log = open(log_path, 'w')
        exe = os.path.join(os.path.dirname(sys.executable), 'hardware_bridge_node')
        self.process = subprocess.Popen(
            [exe, '--ros-args', '-p', f'bridge.url:={url}',
             '-p', f'bridge.link_timeout:={LINK_TIMEOUT}',
             '-p', f'bridge.max_command_age:={MAX_AGE}',
             '-p', f'bridge.ack_timeout:={ACK_TIMEOUT}',
             '-p', f'bridge.diagnostics_period:={DIAG_PERIOD}'],
            stdout=self.log, stderr=subprocess.STDOUT)
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('stand_in_controller', context=self.context)
        self.lock = threading.Lock()
        self.imu: list[tuple[float, float, float, str]] = []   # (arrival, stamp, gyro x, frame)
        self.diagnostics: list[tuple[int, str, dict[str, str]]] = []
        self._pub = self.node.create_publisher(WINGBEAT_CMD.msg_type, WINGBEAT_CMD.name,
                                               qos_profile(WINGBEAT_CMD.qos))
        self.node.create_subscription(IMU_RAW.msg_type, IMU_RAW.name, self._on_imu,
                                      qos_profile(IMU_RAW.qos))
        self.node.create_subscription(DIAGNOSTICS.msg_type, DIAGNOSTICS.name,
                                      self._on_diag, qos_profile(DIAGNOSTICS.qos))
        self.clients = {s.name: self.node.create_client(s.srv_type, s.name) for s in (ARM, DISARM)}
        self.error: Exception | None = None
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException
        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass
        except Exception as exc:    # a callback raised: the tests report it
            self.error = exc
            raise

    def _on_imu(self, msg) -> None:
        stamp = convert.from_stamp(msg.header.stamp)
        gx = msg.angular_velocity.x
        with self.lock:
            self.imu.append((time.time(), stamp, gx, msg.header.frame_id))
            n = len(self.imu)
        if n % 2 == 0:
            # Motors off on missing samples, as the stack's supervisor does in failsafe.
            u_z = U_Z if math.isfinite(gx) else 0.0
            self._pub.publish(convert.command_msg([u_z, 0.0, 0.0, 0.0], stamp))

    def _on_diag(self, msg) -> None:
        status = msg.status[0]
        if status.name == 'hardware_bridge_node':
            with self.lock:
                self.diagnostics.append((status.level[0], status.message,
                                         {kv.key: kv.value for kv in status.values}))

    def health(self) -> dict[str, str]:
        """Return the values of the bridge's newest /diagnostics status."""
        with self.lock:
            return dict(self.diagnostics[-1][2]) if self.diagnostics else {}

    def count(self, key: str) -> int:
        return int(self.health().get(key, '0'))

    def gyro_x(self) -> float:
        with self.lock:
            return self.imu[-1][2] if self.imu else math.nan

    def publish(self, data: list[float]) -> None:
        from std_msgs.msg import Float64MultiArray
        self._pub.publish(Float64MultiArray(data=data))

    def call(self, service: str) -> tuple[bool, str]:
        client = self.clients[service]
        assert client.wait_for_service(timeout_sec=TIMEOUT)
        future = client.call_async(client.srv_type.Request())
        end = time.monotonic() + TIMEOUT
        while not future.done() and time.monotonic() < end and self.error is None:
            time.sleep(0.005)
        assert self.error is None, f'the executor died: {self.error!r}'
        assert future.done(), f'{service} did not answer'
        return future.result().success, future.result().message

    def wait(self, what, timeout: float = TIMEOUT) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end and self.error is None:
            if what():
                return
            time.sleep(0.01)
        assert self.error is None, f'the executor died: {self.error!r}'
        raise AssertionError(f'timed out waiting for {what.__doc__ or what}')

    def fresh_health(self) -> dict[str, str]:
        """Return the first /diagnostics values published after this call."""
        with self.lock:
            n = len(self.diagnostics)
        self.wait(lambda: len(self.diagnostics) > n)
        return self.health()

    def fly(self) -> None:
        """Arm until the motors apply the stand-in's u_z.

        A stalled machine may trip the robot's watchdog before the first command gets through;
        arming again is the way out.
        """
        for _ in range(5):
            ok, message = self.call(ARM.name)
            try:
                self.wait(lambda: self.gyro_x() == U_Z, timeout=2.0)
                return
            except AssertionError:
                continue
        raise AssertionError(f'the motors never ran: last arm answer {ok} {message!r}')

    def close(self) -> None:
        import rclpy
        self.process.terminate()
        try:
            self.process.wait(10.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(5.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(2.0)
        self.log.close()


@pytest.fixture(scope='module')
def rig(tmp_path_factory):
    """Emulator child, proxy, bridge process and stand-in; torn down whatever the tests do."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv('ROS_DOMAIN_ID', DOMAIN_ID)
        robot_side = UdpTransport('127.0.0.1', 0, listen=True)
        ctx = multiprocessing.get_context('fork')
        stop, results = ctx.Event(), ctx.Queue()
        child = ctx.Process(target=_robot, args=(robot_side, stop, results), daemon=True)
        child.start()
        proxy = Proxy(robot_side.local_address[1])
        robot_side.close()
        graph = None
        log = str(tmp_path_factory.mktemp('bridge') / 'hardware_bridge_node.log')
        try:
            graph = Graph(f'udp://127.0.0.1:{proxy.port}', log)
            graph.wait(lambda: len(graph.imu) > 0, timeout=30.0)
            yield SimpleNamespace(graph=graph, proxy=proxy, stop=stop, results=results,
                                  child=child, log=log)
        finally:
            stop.set()
            if graph is not None:
                graph.close()
            proxy.close()
            child.join(5.0)
            if child.is_alive():
                child.kill()
                child.join(2.0)


def test_imu_flows_on_the_node_clock_and_arming_drives_the_motors(rig):
    g = rig.graph
    g.wait(lambda: len(g.imu) >= 1500)
    with g.lock:
        recent = g.imu[-1000:]
    arrival = np.array([r[0] for r in recent])
    stamps = np.array([r[1] for r in recent])
    gyro_x = np.array([r[2] for r in recent])
    real = np.isfinite(gyro_x)
    assert {r[3] for r in recent} == {BODY_FRAME} and np.mean(real) > 0.9
    assert np.all(np.diff(stamps) > 0)
    # 1 kHz on the node clock; the robot-to-node clock mapping slews while it converges (the
    # median step measured 1.0011 ms once on a quiet machine), so 0.5 %, not 0.1 %.
    assert np.median(np.diff(stamps[real])) == pytest.approx(IMU_PERIOD, rel=5e-3)
    assert np.all(arrival - stamps > -1e-3)                    # never later than the arrival
    assert abs(np.median(arrival - stamps)) < 5.0              # the node clock, not robot time
    assert np.all(gyro_x[real] == 0.0)                         # disarmed: motors off
    for _ in range(5):      # a stall of this loaded machine can outlast the ACK wait
        ok, message = g.call(DISARM.name)
        if ok:
            break
    assert ok, message
    g.fly()
    health = g.fresh_health()
    assert health['robot_state'] == 'ARMED'
    # The host's own share of the trouble: the hypervisor's steal since the last report.
    assert 0.0 <= float(health['machine_steal_pct']) <= 100.0, health


def test_fuzz_and_corrupt_frames_are_counted_and_never_delivered(rig):
    g, proxy = rig.graph, rig.proxy
    g.wait(lambda: g.health().get('link') == 'up')
    before = g.fresh_health()
    with g.lock:
        n_before = len(g.imu)
    rng = np.random.default_rng(5)
    fuzz_bytes = corrupted = 0
    enc = p.Encoder.for_robot(EMU.link, EMU.scale)
    for i in range(300):
        if i % 3 == 0:
            frame = bytearray(enc.encode(p.ImuReport(10**9 + i, np.full(3, 777.0),
                                                     np.full(3, 777.0), None)))
            frame[p.HEADER_LEN + int(rng.integers(0, frame[1]))] ^= 1 << int(rng.integers(8))
            proxy.inject.put(bytes(frame))
            fuzz_bytes += len(frame)
            corrupted += 1
        else:
            junk = bytes([p.STX]) + rng.integers(0, 256, int(rng.integers(1, 300)),
                                                 dtype=np.uint8).tobytes()
            proxy.inject.put(junk)
            fuzz_bytes += len(junk)
        time.sleep(0.002)
    g.wait(lambda: proxy.inject.empty())
    time.sleep(0.1)
    after = g.fresh_health()
    with g.lock:
        during = g.imu[n_before:]

    def delta(key: str) -> int:
        return int(after[key]) - int(before[key])

    assert g.process.poll() is None
    assert delta('junk_bytes') == fuzz_bytes
    assert delta('crc_errors') >= corrupted and delta('bad_frames') >= 300
    assert delta('dropped_frames') == 0                       # no real frame lost
    assert delta('frames') > 0 and after['link'] == 'up'     # the stream went on
    assert during and all(abs(r[2]) != 777.0 for r in during)


def test_malformed_stale_and_future_commands_are_rejected(rig):
    g = rig.graph
    before = g.fresh_health()
    now = time.time()
    g.publish([U_Z, 0.0, 0.0, 0.0])                            # no stamp
    g.publish([U_Z, 0.0, 0.0, float('nan'), now])
    g.publish([U_Z, 0.0, 0.0, 0.0, now - 1.0])                 # a second old
    g.publish([U_Z, 0.0, 0.0, 0.0, now + 1.0])                 # another clock
    time.sleep(0.1)
    after = g.fresh_health()

    def delta(key: str) -> int:
        return int(after[key]) - int(before[key])

    assert delta('commands_malformed') == 2
    assert delta('commands_future') == 1
    assert delta('commands_stale') == 1


def test_link_cut_stops_the_motors_reports_the_loss_and_rearming_recovers(rig):
    g, proxy = rig.graph, rig.proxy
    g.fly()
    with g.lock:
        n_before = len(g.imu)
    before = g.health()
    proxy.cut.set()
    cut_wall = time.time()
    g.wait(lambda: any(lv == 2 and v['link'] == 'lost' for lv, _, v in g.diagnostics[-3:]),
           timeout=3.0)
    g.wait(lambda: len(g.imu) > n_before + 200)
    down_at_loss = proxy.down_while_cut
    time.sleep(0.3)
    lost = g.fresh_health()
    with g.lock:
        after = [r for r in g.imu[n_before:] if r[0] > cut_wall + LINK_TIMEOUT + 0.1]
    assert after and all(math.isnan(r[2]) for r in after)       # missing, not silent
    assert int(lost['imu_missing_samples']) > int(before['imu_missing_samples'])
    assert int(lost['link_losses']) > int(before['link_losses'])
    assert int(lost['commands_link_down']) > int(before['commands_link_down'])
    # The stand-in goes on commanding, but only heartbeats (5 Hz) go down after the loss.
    assert proxy.down_while_cut - down_at_loss <= 3
    proxy.cut.clear()
    g.wait(lambda: g.health().get('link') == 'up' and g.health().get('robot_state')
           == 'FAILSAFE', timeout=5.0)
    assert g.gyro_x() == 0.0                                    # motors still off
    g.fly()
    rig.stop.set()
    out = rig.results.get(timeout=TIMEOUT)
    rig.child.join(TIMEOUT)
    assert rig.child.exitcode == 0 and out['counters']['watchdog_cuts'] >= 1
    # Robot side: the motors stopped more than the watchdog time, and at most one tick, after
    # the last command the firmware accepted before the cut, the longest silence of the stream
    # (>= 0.3 s; a stall of this machine is shorter).
    accepted = np.array(out['accepted_us']) * 1e-6
    assert np.max(np.diff(accepted)) > 0.3
    last = accepted[np.argmax(np.diff(accepted))]
    applied = out['applied']
    running = [u for t, u in applied if last - 5 * TICK <= t <= last]
    assert running and running[-1] == pytest.approx(U_Z, abs=EMU.scale.quantum()[0]), \
        'the motors were not running at the cut'
    t_off = next(t for t, u in applied if t > last and u == 0.0)   # motors off: all zeros
    assert WATCHDOG < t_off - last <= WATCHDOG + TICK + 1e-6, (t_off, last)


@pytest.mark.parametrize('args, why', [
    (['-p', 'bridge.url:=tcp://robot:1'], "bridge.url: link url 'tcp://robot:1': unknown scheme"),
    (['-p', 'bridge.url:=udpin://0.0.0.0:1'], 'bridge.url: .*expected a udp:// or serial://'),
    (['-p', 'bridge.url:=serial:///dev/ttyNONE'], 'bridge.url: .*cannot open serial:///dev/tty'),
    (['-p', 'bridge.link_timeout:=-1.0'], "'bridge.link_timeout'.*out of range"),
    (['-p', 'use_sim_time:=true'], 'use_sim_time must be false'),
])
def test_bad_parameters_exit_2_naming_the_key(args, why):
    exe = os.path.join(os.path.dirname(sys.executable), 'hardware_bridge_node')
    env = dict(os.environ, ROS_DOMAIN_ID=DOMAIN_ID)
    out = subprocess.run([exe, '--ros-args', *args], capture_output=True, text=True,
                         timeout=TIMEOUT, env=env)
    assert out.returncode == 2
    assert re.search(why, out.stderr), out.stderr
