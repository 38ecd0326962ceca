"""Harness of the flights through hardware_bridge_node and the robot emulator (real processes).

`fly` starts ``flapping-flight emulate-robot`` (the MuJoCo plant in real time behind the
MAVLink link, and the lab's mocap system publishing on ``mocap_emulator/pose``) and
``flapping-flight launch hardware`` (hardware_bridge_node, marg_fusion_node,
position_fusion_node, controller_node on wall time; the fusion node's ``mocap/pose`` remapped
onto the mocap topic as for a real driver) over loopback UDP or a serial pseudo-terminal pair (the
link is cut by the emulator's fault injection, SIGUSR1: the robot's radio dies); a `Monitor`
node arms the robot, calls ``takeoff`` and watches the mocap poses (the truth on hardware),
the /diagnostics of the bridge and the controller, and the controller's mode-change log lines.
Used by test_bridge_hover*.py; `Proxy` (UDP between the bridge and the robot, cutting and
injecting) by test_bridge_node.py.
"""

import math
import os
from pathlib import Path
import queue
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

from flapping_flight.escape import load_escape_config
from flapping_flight.interfaces import (ARM, DIAGNOSTICS, ESCAPE_TRIGGER, MOCAP_POSE,
                                        qos_profile, TAKEOFF)
from flapping_flight.realtime import fifo_thread, paused_damon, StealMeter, stopped_note
from flapping_flight.stack import load_stack_config
import numpy as np

DOMAIN_ID = 55
BIN = Path(sys.executable).parent
MOCAP_TOPIC = 'mocap_emulator/pose'
GRAPH_NODES = ('hardware_bridge_node', 'marg_fusion_node', 'position_fusion_node',
               'controller_node')
HOVER_S = 10.0
HOVER_TOL = 0.05             # m, on the mocap altitude during the hover
START_TIMEOUT = 60.0         # s, graph up, aligned and accepting takeoff
CLIMB_TIMEOUT = 15.0         # s, takeoff to HOVER
TRIGGER_TIMEOUT = 10.0       # s, escape/trigger asked again until the hover is judged stable
RT_PRIORITY = 10             # SCHED_FIFO priority of the emulator, when permitted
SENTINEL_PRIORITY = 50       # SCHED_FIFO priority of the stall sentinels, above every process
MACHINE_STALL = 0.02         # s: a sentinel woken this late saw its CPU taken from the machine
SENTINEL_REPORT = 0.005      # s: shorter stops are reported with a failure, not counted
SENTINEL_PERIOD = 0.005      # s between a sentinel's wake-ups (at 1 ms the two took 0.09 core)
MACHINE_RETRIES = 2          # flights flown again after a failure during a machine stall
# The hypervisor's share of the CPU time over a flight at which a failure counts as the
# machine's too: from 0.8 % on, no real-time graph run met its 1 ms p99 (session 18), and a
# fresh clone's escape failed at about 10 % with no single 20 ms stall (a command 28 ms old
# at the bridge, the robot's watchdog cut, the tilt limit).
MACHINE_STEAL_PCT = 1.0
# Escapes flown in all when the maneuver itself fails (the link and the hover held): through the
# bridge on the 2-core test machine, the emulated robot's plant sharing it, an escape succeeded
# in 10 of 10 flights in one hour and 14 of 26 in a slower one (session 15).
ESCAPE_FLIGHTS = 3
SEQ = load_stack_config().controller.reference.sequencer
#: A supervisor mode change, as controller_node logs it (through the launcher's prefix).
MODE_LINE = r'\[controller_node\].*mode (\w+) at t='


class Proxy:
    """UDP between the bridge (front) and the robot (back): forwards, cuts, injects."""

    def __init__(self, robot_port: int) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(('127.0.0.1', 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.connect(('127.0.0.1', robot_port))
        self.port = self.front.getsockname()[1]
        self.bridge: tuple[str, int] | None = None
        self.cut = threading.Event()
        self.inject: queue.Queue[bytes] = queue.Queue()
        self.down_while_cut = 0          # bridge datagrams that the cut swallowed
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self.front, self.back], [], [], 0.005)
            for sock in readable:
                try:
                    data, addr = sock.recvfrom(65536)
                except OSError:
                    continue
                try:
                    if sock is self.front:
                        self.bridge = addr
                        if self.cut.is_set():
                            self.down_while_cut += 1
                        else:
                            self.back.send(data)
                    elif not self.cut.is_set() and self.bridge is not None:
                        self.front.sendto(data, self.bridge)
                except OSError:
                    # The far end is not listening (yet, or any more): the datagram is lost,
                    # as on a real link; ECONNREFUSED must not end the relay.
                    continue
            while self.bridge is not None and not self.inject.empty():
                try:
                    self.front.sendto(self.inject.get(), self.bridge)
                except OSError:
                    break

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.front.close()
        self.back.close()


class Process:
    """A child process whose merged output is collected by a thread."""

    def __init__(self, args: list[str], env: dict[str, str]) -> None:
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, env=env, start_new_session=True)
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._collect, daemon=True)
        self._thread.start()

    def _collect(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip('\n'))

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for line in list(self.lines):
                m = re.search(pattern, line)
                if m:
                    return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f'no {pattern!r} in the output:\n' + '\n'.join(self.lines[-40:]))

    def stop(self, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            code = self.proc.wait(5.0)
        self._thread.join(5.0)
        return code

    def text(self) -> str:
        return '\n'.join(self.lines)


class ManeuverFailed(AssertionError):
    """The escape went wrong after `escape/trigger` was accepted, the link and hover healthy."""


class Monitor:
    """The test's node: mocap truth, controller mode, bridge health, service calls."""

    def __init__(self) -> None:
        import rclpy

        from flapping_flight.nodes.runner import make_executor

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=DOMAIN_ID)
        self.node = rclpy.create_node('hover_monitor', context=self.context)
        self.lock = threading.Lock()
        self.mocap: list[tuple[float, float]] = []        # (wall, z)
        self.xy: list[tuple[float, float]] = []
        self.modes: list[tuple[float, str]] = []          # (wall, mode) from /diagnostics
        self.fused = False                                # position fusion reported healthy
        self.health: list[tuple[float, int, dict]] = []   # (wall, level, values)
        self.node.create_subscription(MOCAP_POSE.msg_type, MOCAP_TOPIC, self._on_mocap,
                                      qos_profile(MOCAP_POSE.qos))
        self.node.create_subscription(DIAGNOSTICS.msg_type, DIAGNOSTICS.name, self._on_diag,
                                      qos_profile(DIAGNOSTICS.qos))
        self.clients = {s.name: self.node.create_client(s.srv_type, s.name)
                        for s in (ARM, TAKEOFF, ESCAPE_TRIGGER)}
        self.watched: list[Process] = []        # a wait fails as soon as one of them exits
        # The graph's own executor: rclpy's rebuilds its wait set for every message, and at
        # 200 Hz of mocap this process took a fifth of a core from a saturated 2-core machine.
        self.executor = make_executor(self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException
        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def _on_mocap(self, msg) -> None:
        p = msg.pose.position
        with self.lock:
            self.mocap.append((time.time(), p.z))
            self.xy.append((p.x, p.y))

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            with self.lock:
                if status.name == 'hardware_bridge_node':
                    self.health.append((time.time(), status.level[0], values))
                elif status.name == 'controller_node':
                    self.modes.append((time.time(), values['mode']))
                elif status.name == 'position_fusion_node':
                    self.fused = self.fused or values.get('healthy') == 'True'

    def call(self, service: str, timeout: float = 5.0) -> tuple[bool, str]:
        client = self.clients[service]
        if not client.wait_for_service(timeout_sec=timeout):
            return False, f'{service} not available'
        future = client.call_async(client.srv_type.Request())
        end = time.monotonic() + timeout
        while not future.done() and time.monotonic() < end:
            time.sleep(0.01)
        if not future.done():
            return False, f'{service} did not answer'
        return future.result().success, future.result().message

    def retry(self, service: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        answer = (False, 'never called')
        while time.monotonic() < end:
            answer = self.call(service)
            if answer[0]:
                return answer[1]
            time.sleep(0.5)
        raise AssertionError(f'{service} refused: {answer[1]}')

    def wait(self, what, timeout: float, why: str) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                if what():
                    return
            dead = [p for p in self.watched if p.proc.poll() is not None]
            if dead:
                raise AssertionError(f'waiting for {why}: {dead[0].proc.args[1]} exited '
                                     f'with {dead[0].proc.returncode}')
            time.sleep(0.02)
        raise AssertionError(f'timed out: {why}')

    def close(self) -> None:
        import rclpy
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(2.0)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _rt_option() -> list[str]:
    """Return the emulator's real-time priority option when this process may grant it.

    The robot is a microcontroller of its own; on a shared 2-core test machine the emulator
    competes with the graph and stalls for tens of ms under normal scheduling (a stall the
    bridge would rightly report as a link loss).
    """
    from flapping_flight.bringup import rt_refusal
    return ['--rt-priority', str(RT_PRIORITY)] if rt_refusal(RT_PRIORITY) is None else []


SENTINEL = """
import os, sys, time
cpu, priority, limit, period = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), float(
    sys.argv[4])
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
print('sentinel up', flush=True)
due = time.monotonic()
while True:
    due += period
    delay = due - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    late = time.monotonic() - due
    if late > limit:
        print(f'stall {time.time() - late:.3f} {late:.4f}', flush=True)
        due = time.monotonic()
"""


class Sentinels:
    """One process per CPU, pinned, at the highest real-time priority, waking every 5 ms.

    No process of ours can delay them, only the machine (the hypervisor taking the virtual
    CPU, an interrupt storm) or the kernel (its fair server running starved normal tasks, its
    kernel threads among them, above every real-time priority: `flapping_flight.realtime`):
    a sentinel woken `MACHINE_STALL` late saw that CPU stop for everyone (and the shorter
    stops from `SENTINEL_REPORT` on are reported with a failure). On a real robot the
    firmware runs on a microcontroller of its own; here the emulated robot, the bridge and the
    stack stop together, and a stop longer than the command age limit can end in the robot's
    watchdog cut whatever the stack does. Without the SCHED_FIFO grant there are no sentinels,
    and nothing counts as a machine stall.
    """

    def __init__(self, env: dict[str, str]) -> None:
        from flapping_flight.bringup import rt_refusal
        self.procs: list[Process] = []
        if rt_refusal(SENTINEL_PRIORITY) is not None or not hasattr(os, 'sched_getaffinity'):
            return
        for cpu in sorted(os.sched_getaffinity(0)):
            self.procs.append(Process([sys.executable, '-c', SENTINEL, str(cpu),
                                       str(SENTINEL_PRIORITY), str(SENTINEL_REPORT),
                                       str(SENTINEL_PERIOD)], env))
        for proc in self.procs:
            proc.wait_for('sentinel up', 10.0)

    def stalls(self, at_least: float = MACHINE_STALL) -> list[tuple[float, float]]:
        """Return the stops of `at_least` seen so far: (wall time it began, seconds)."""
        out = []
        for proc in self.procs:
            for line in list(proc.lines):
                if line.startswith('stall '):
                    _, start, length = line.split()
                    if float(length) >= at_least:
                        out.append((float(start), float(length)))
        return sorted(out)

    def close(self) -> None:
        for proc in self.procs:
            if proc.proc.poll() is None:
                proc.stop(signal.SIGTERM, timeout=5.0)


def fly(link: str, cut: bool, escape: bool = False) -> None:
    """Fly `_fly_once`; again only after a machine stall, or after a failed maneuver.

    DAMON's page reclaim, which the kernel runs above every real-time task once the graph has
    starved it (`flapping_flight.realtime`), is stopped for the flights where we may stop it,
    and stderr says so. A failed flight is flown again (`MACHINE_RETRIES` at most) when the
    `Sentinels` saw the machine itself stall during it, or the hypervisor took
    `MACHINE_STEAL_PCT` or more of the CPU time over it; an escape whose maneuver failed
    (`ManeuverFailed`: the trigger accepted with the link and the hover healthy) is flown again
    until one of `ESCAPE_FLIGHTS` succeeds. stderr says why each time; any other failure
    fails at once.
    """
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID))
    # This thread, the monitor's threads and the processes it starts run at the lowest FIFO
    # priority where granted: as normal tasks starved by the real-time graph they would get
    # the kernel's fair server, which stops every real-time task for up to 50 ms at once.
    with paused_damon() as stopped, fifo_thread():
        if stopped:
            sys.stderr.write(stopped_note(stopped, 'the flights') + '\n')
        stalled = maneuvers = 0
        while True:
            sentinels = Sentinels(env)
            steal = StealMeter()
            try:
                _fly_once(link, cut, escape, env)
                return
            except AssertionError as exc:
                stalls = sentinels.stalls()
                stops = [length for _, length in sentinels.stalls(SENTINEL_REPORT)]
                stolen = steal.read()
                what = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
                host = ('the hypervisor took ' + ('an unknown share' if stolen is None else
                                                  f'{stolen:.2f} %') + ' of the CPU time')
                sys.stderr.write(
                    f'flight failed: {host}, {len(stalls)} machine stalls; the CPUs stopped '
                    f'{len(stops)} times for {SENTINEL_REPORT * 1e3:.0f} ms or more'
                    + (f' (longest {max(stops) * 1e3:.0f} ms)' if stops else '') + '\n')
                if ((stalls or (stolen is not None and stolen >= MACHINE_STEAL_PCT))
                        and stalled < MACHINE_RETRIES):
                    stalled += 1
                    why = f'while the machine stalled ({host}): ' + ', '.join(
                        f'{length * 1e3:.0f} ms at {start:.3f}' for start, length in stalls)
                elif isinstance(exc, ManeuverFailed) and maneuvers + 1 < ESCAPE_FLIGHTS:
                    maneuvers += 1
                    why = f'in the maneuver (escape {maneuvers} of at most {ESCAPE_FLIGHTS})'
                else:
                    raise
                sys.stderr.write(f'flight failed ({what}) {why}; flying again\n')
            finally:
                sentinels.close()


def _fly_once(link: str, cut: bool, escape: bool, env: dict[str, str]) -> None:
    """Arm, take off, hover 10 s; then optionally cut the link or trigger the escape."""
    processes: list[Process] = []
    monitor = Monitor()
    try:
        if link == 'udp':
            port = _free_udp_port()
            robot_url = f'udpin://127.0.0.1:{port}'
        else:
            robot_url = 'pty://'
        emulator = Process([str(BIN / 'flapping-flight'), 'emulate-robot', '--url', robot_url,
                            '--mocap-topic', MOCAP_TOPIC, *_rt_option()], env)
        processes.append(emulator)
        if link == 'udp':
            bridge_url = f'udp://127.0.0.1:{port}'
        else:
            bridge_url = emulator.wait_for(r'bridge url (serial://\S+?),', 30.0).group(1)
        launcher = Process([str(BIN / 'flapping-flight'), 'launch', 'hardware',
                            '--domain-id', str(DOMAIN_ID), '--only', *GRAPH_NODES,
                            *(['policy_node'] if escape else []),
                            '--set', f'hardware_bridge_node.bridge.url={bridge_url}',
                            '--remap', f'position_fusion_node:mocap/pose:={MOCAP_TOPIC}'], env)
        processes.append(launcher)
        monitor.watched = list(processes)
        # As an operator does: arm once the stack is up and fusing mocap. Armed while the
        # graph's processes were still starting, a 0.3 s stall there once let the robot's
        # watchdog cut the motors before the takeoff.
        monitor.wait(lambda: monitor.modes and monitor.mocap and monitor.fused, START_TIMEOUT,
                     'controller diagnostics, mocap flowing and the position fused')
        monitor.retry(ARM.name, START_TIMEOUT)
        monitor.retry(TAKEOFF.name, START_TIMEOUT)
        launcher.wait_for(MODE_LINE.replace(r'(\w+)', 'HOVER'), CLIMB_TIMEOUT)
        first = len(launcher.lines)
        start = time.time()
        time.sleep(HOVER_S)
        end = time.time()
        changes = [m.group(1) for line in launcher.lines[first:]
                   if (m := re.search(MODE_LINE, line))]
        with monitor.lock:
            z = np.array([v for t, v in monitor.mocap if start <= t <= end])
            modes = {m for t, m in monitor.modes if start <= t <= end}
        assert not changes and modes == {'HOVER'}, (changes, modes)
        assert len(z) > 100 * HOVER_S                             # 200 Hz mocap
        assert np.all(np.abs(z - SEQ.hover_altitude) < HOVER_TOL), (
            f'mocap altitude {z.min():.3f}-{z.max():.3f} m over the hover, not within '
            f'{HOVER_TOL} m of {SEQ.hover_altitude} m')
        if escape:
            # From hover the policy flies the escape and the controller hovers at its target:
            # accepted, a move beyond the completion distance, no floor contact, HOVER again.
            cfg = load_escape_config()
            with monitor.lock:
                x0, y0 = monitor.xy[-1]
            # As a user (and the demo) does: ask again while the policy judges the hover not
            # yet stable (its 0.5 s window of tolerances).
            monitor.retry(ESCAPE_TRIGGER.name, TRIGGER_TIMEOUT)
            t0 = time.time()
            time.sleep(cfg.settle_window)
            with monitor.lock:
                moved = max(math.hypot(x - x0, y - y0) for x, y in monitor.xy[-int(
                    200 * cfg.settle_window):])
                low = min(v for t, v in monitor.mocap if t >= t0)
            failed = [what for what, bad in (
                (f'moved {moved:.3f} m, not beyond {cfg.completion_distance} m',
                 moved <= cfg.completion_distance),
                (f'mocap z down to {low:.3f} m (floor contact below '
                 f'{cfg.ground_contact_height} m)', low <= cfg.ground_contact_height),
                (f'controller in {monitor.modes[-1][1]}, not HOVER',
                 monitor.modes[-1][1] != 'HOVER')) if bad]
            if failed:
                told = [line.split(']: ', 1)[-1] for line in launcher.lines
                        if 'escape over' in line or 'mode FAILSAFE' in line]
                raise ManeuverFailed('; '.join(failed) + ' (' + '; '.join(told[:2]) + ')')
        if cut:
            emulator.proc.send_signal(signal.SIGUSR1)         # the robot's radio dies
            cut_at = time.time()
            emulator.wait_for(r'link cut at robot time', 5.0)
            monitor.wait(lambda: any(t > cut_at and lv == 2 and v['link'] == 'lost'
                                     for t, lv, v in monitor.health), 5.0,
                         'the bridge reporting the loss')
            launcher.wait_for(MODE_LINE.replace(r'(\w+)', 'FAILSAFE'), 5.0)
            monitor.wait(lambda: monitor.mocap[-1][1] < SEQ.hover_altitude / 2, 5.0,
                         'the robot falling (motors off)')
            assert launcher.proc.poll() is None and emulator.proc.poll() is None
        assert launcher.stop() == 0, launcher.text()[-3000:]
        assert emulator.stop() == 0
        summary = emulator.wait_for(r'(\d+) watchdog cuts, (\d+) link cuts', 5.0)
        if cut:
            assert int(summary.group(1)) >= 1 and int(summary.group(2)) == 1
            assert 'link lost' in launcher.text()
    finally:
        for proc in processes:
            if proc.proc.poll() is None:
                proc.stop(signal.SIGTERM, timeout=10.0)
            sys.stderr.write('\n'.join(proc.lines[-60:]) + '\n')   # shown when a test fails
        monitor.close()


def installed(executable: str) -> bool:
    """Return whether a console script of the project is installed."""
    return (BIN / executable).exists() or shutil.which(executable) is not None
