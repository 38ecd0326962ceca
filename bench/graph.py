"""Benchmark of the whole simulated node graph; prints ``name: value`` lines measured in one run.

The graph is the project's own: ``python -m flapping_flight.cli launch sim`` (params/
graph_sim.yaml: sim_node in one process; marg_fusion_node, position_fusion_node,
controller_node and policy_node composed in the flight_stack ``node_container``, with the
in-process delivery of `flapping_flight.nodes.intra`; no recorder), on the executor of
`flapping_flight.nodes.runner`, in the domain ``$FLAPPING_BENCH_DOMAIN`` (default 77) on
loopback. This process is the only observer: one rclpy node (wall clock, no use_sim_time, so
no /clock subscription) that calls ``takeoff`` and reads /diagnostics (1 Hz of sim time per
node), plus, only during the latency window, imu/data_raw and wingbeat_cmd. Phases, in order:

1. Bare round trip. A child process (this script with ``--pong``) echoes every message of
   ``bench_graph/ping`` on ``bench_graph/pong``; this process sends the next ping from the echo
   callback. Message, QoS and executor are the graph's: the stamped 5-value
   Float64MultiArray of wingbeat_cmd, RELIABLE keep-last 10, `runner.make_executor()` on both
   sides. ``rclpy_roundtrip_p50_ms`` / ``_p99_ms`` are over ``PINGS`` round trips (time.monotonic
   at send and at the echo's callback) after ``WARMUP_PINGS`` discarded ones.
1b. Machine floor (`machine_floor`, before any graph runs): a lone process at the real-time
   graph's SCHED_FIFO priority wakes every stack period for ``FLOOR_S`` s:
   ``machine_wakeup_late_p99_ms``, ``machine_lost_ticks_pct`` (wake-ups a whole period late),
   and ``machine_floor_steal_pct``, the share of the machine's CPU time that the hypervisor
   took meanwhile (``/proc/stat``, `flapping_flight.realtime.CpuTimes`): on this project's VMs
   the late wake-ups of an idle machine rise with it.
2. Lockstep (``--mode lockstep``, pipelined by one tick). Take off (``takeoff`` retried until
   the estimators accept it), wait for the controller's diagnostics to report HOVER, then
   ``graph_lockstep_rtf`` = sim seconds / wall seconds between two sim_node /diagnostics
   messages ``RTF_SIM_S`` sim seconds apart: the sim time is their stamp (the plant's time when
   published, as on /clock), the wall time is time.monotonic() at their reception here.
   ``graph_tick_over_bare_roundtrip`` = wall time per 2 ms tick (tick / RTF) over the bare
   round-trip median. The ring is sim -> flight-stack container -> sim: two DDS hops, one bare
   round trip, with the stack's three hops in-process inside it (pipelined by one tick, the
   plant integrates while the stack computes): 1.0 means a tick costs what rclpy's wake-ups
   cost; above that is the nodes' work, the other messages of a tick (the plant publishes
   about nine) and the contention of the plant, the container and this observer for two
   cores.
3. IMU to command latency in lockstep, in the same hover, right after the RTF window, over
   ``LATENCY_SIM_S`` sim seconds. How the graph stamps: plant tick k integrates [t_k, t_k+1) and
   then publishes its magnetometer and mocap samples, /clock t_k+1 and, last of what the stack
   reads, its IMU samples stamped t_k and t_k + 1 ms; marg_fusion_node closes its tick
   [t_k, t_k+1) on the sample at t_k + 1 ms and stamps imu/data t_k+1; position_fusion_node
   stamps odom t_k+1; controller_node publishes the wingbeat_cmd whose last value (the stamp)
   is t_k+1. So the command stamped t answers, and was computed from, the IMU sample stamped
   t - 1 ms, the newest before t. This process subscribes both topics (imu/data_raw raw, its
   stamp read from the CDR) and, for each command stamped t, takes the latency as the
   command's reception time minus that IMU sample's reception time, both wall-clock receive
   times in this one process: the DDS reception timestamps of rmw's MessageInfo
   (``received_timestamp``: the system clock when this process's reader got the sample, before
   it waits in the executor), so the delivery of the two messages to this observer cancels to
   first order and its own callback queueing does not enter: ``imu_to_cmd_lockstep_p50_ms``,
   ``_p99_ms``. This is not the stack's latency but the pipeline's queue: the pipelined plant
   publishes tick k+1's samples the moment it has the command of tick k-1, so a sample waits
   behind the tick the stack is computing, one to two stack ticks by construction (it falls
   as the graph gets faster). ``graph_lockstep_rtf_observed`` is the RTF of this window (the
   observer's 1.5k messages/s cost CPU that the graph shares).
4. Real time (``--mode realtime``, a fresh graph, sim_node and the flight stack at their
   ``rt_priority`` where the machine grants it): take off, then from the next sim_node
   /diagnostics after the takeoff was accepted, over ``REALTIME_SIM_S`` sim seconds of the
   flight (climb and hover; counted whether or not it reaches HOVER; the controller modes on
   its 1 Hz diagnostics are reported), ``realtime_missed_ticks_pct`` = 100 (late + lost) /
   ticks from the differences of sim_node's own counters on its /diagnostics: each tick applies the
   command of lockstep's pipelined schedule (answering the data up to t_(n-1)), or the newest
   older one: ``late_commands`` counts the ticks where the scheduled one had not come,
   ``lost_ticks`` those whose newest command is older than ``node.realtime_stale`` (the
   ``command_loss`` input is applied instead); the
   plant's own stalls (``slips``: it paused sim time instead of catching up) go to stderr.
   Then, for ``REALTIME_LATENCY_SIM_S`` more, the IMU to command latency as in 3: here the
   plant paces itself to the wall clock and nothing queues ahead of a sample, so this is the
   flight stack's latency as the robot has it, the issue's figure (from an IMU sample's
   publication to the command that used it): ``imu_to_cmd_p50_ms``, ``imu_to_cmd_p99_ms`` from
   the DDS source timestamps of both messages (the publishers' system clock at publication,
   same machine: the publication-to-publication time exactly). Cross-check:
   ``imu_to_cmd_rx_p99_ms`` from their reception timestamps here (it adds this observer's own
   scheduling: in real time the graph runs at SCHED_FIFO and this process does not), and on
   stderr the same from time.monotonic() in the callbacks. Over both windows together,
   ``realtime_steal_pct`` and ``realtime_idle_pct``: the shares of the machine's CPU time
   stolen by the hypervisor and left idle, as in 1b. The same windows split by sim_node's
   per-second ``machine_steal_pct``: over the reports in which the hypervisor took nothing
   (``realtime_unstolen_reports`` of them), ``realtime_missed_ticks_pct_unstolen`` and
   ``imu_to_cmd_p99_ms_unstolen`` (nan under ``UNSTOLEN_MIN_COMMANDS`` commands): the graph's
   own figures, apart from the host's. ``realtime_plant_cpu_us_per_tick`` and
   ``realtime_stack_cpu_us_per_tick``: the CPU time sim_node's process and the flight-stack
   container (all their threads, ``/proc/<pid>/stat``) used per tick over both windows: what
   the graph's own work costs, though not apart from the host (measured, README: it rises with
   the steal, the host slowing the CPUs it leaves the guest).

``load_average_1min`` is printed first and last (the machine is shared). Details go to
stderr; the launcher's logs to a temporary folder named there. Every wait is bounded; every
process started is stopped (SIGINT to its process group, SIGKILL after a grace period; the
launcher stops its nodes itself, and any node still alive after it is killed by its pid).
Targets (issue 5): graph_lockstep_rtf >= 1.0, imu_to_cmd_p99_ms < 1.0,
realtime_missed_ticks_pct < 0.1.
"""

import argparse
import bisect
import math
import os
from pathlib import Path
import signal
import struct
import subprocess
import sys
import tempfile
import time

from flapping_flight.realtime import CpuTimes, STEAL_KEY
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ENV_DOMAIN = 'FLAPPING_BENCH_DOMAIN'
DOMAIN = '77'
SEED = 0
PINGS = 3000              # measured round trips
WARMUP_PINGS = 200        # discarded first round trips
PING_TOPIC = 'bench_graph/ping'
PONG_TOPIC = 'bench_graph/pong'
RTF_SIM_S = 6.0           # s sim of hover for the lockstep real-time factor
LATENCY_SIM_S = 4.0       # s sim of lockstep hover with the latency subscriptions
REALTIME_LATENCY_SIM_S = 8.0  # s sim of real-time hover with them (4,000 commands for the p99)
REALTIME_SIM_S = 6.0      # s sim of hover counted in real time
STARTUP_S = 60.0          # s wall: graph up and takeoff accepted
TAKEOFF_S = 45.0          # s wall: takeoff accepted to HOVER
STALL_S = 15.0            # s wall without a sim_node /diagnostics message
FLOOR_S = 10.0            # s wall of the machine-floor probe's periodic wake-ups
STOP_S = 12.0             # s wall after SIGINT before SIGKILL (the launcher's own 5 + 3 s)
SERVICE_S = 10.0          # s wall for one service answer
UNSTOLEN_MIN_COMMANDS = 500  # commands in unstolen reports for their p99 (else nan)


class BenchError(RuntimeError):
    """A phase did not complete; the message says which and why."""


def _say(text: str) -> None:
    sys.stderr.write(f'[bench/graph] {text}\n')
    sys.stderr.flush()


def _figure(name: str, value: float, digits: int = 3) -> None:
    sys.stdout.write(f'{name}: {value:.{digits}f}\n')
    sys.stdout.flush()


def _stop_group(proc: subprocess.Popen, grace: float) -> None:
    """SIGINT the process group of `proc`, SIGKILL it after `grace` s; reap it."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGINT)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=5.0)


# -------------------------------------------------------------------------- machine floor
def wakeups(seconds: float, period: float, priority: int) -> None:
    """Child process: sleep to a periodic wall-clock deadline; print each wake-up's lateness."""
    if priority:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    n = int(round(seconds / period))
    late = np.empty(n)
    due = time.monotonic()
    for i in range(n):
        due += period
        delay = due - time.monotonic()
        if delay > 0.0:
            time.sleep(delay)
        late[i] = time.monotonic() - due
    sys.stdout.write(' '.join(f'{v:.7f}' for v in late) + '\n')


def machine_floor(period: float) -> dict[str, float]:
    """Measure how late a lone periodic process wakes on this machine (nothing else running).

    A child process at the real-time graph's own scheduling (SCHED_FIFO at sim_node's
    ``rt_priority`` where granted, else normal) sleeps to a deadline every stack period for
    ``FLOOR_S`` s. ``machine_wakeup_late_p99_ms`` is its wake-ups' p99 lateness;
    ``machine_lost_ticks_pct`` the share of wake-ups more than a whole period late: a process
    of the graph, alone on the machine, losing a tick that way cannot keep a real-time tick's
    deadline either, whatever the graph does (a floor under ``realtime_missed_ticks_pct``).
    """
    from flapping_flight.bringup import load_graph, rt_refusal
    priority = load_graph('sim').entry('sim_node').rt_priority
    refused = rt_refusal(priority) if priority else 'no rt_priority in the graph'
    if refused is not None:
        _say(f'machine floor: normal scheduling ({refused})')
        priority = 0
    before = CpuTimes.now()
    probe = subprocess.run([sys.executable, __file__, '--wakeups', str(FLOOR_S), '--priority',
                            str(priority)], capture_output=True, text=True,
                           timeout=FLOOR_S + 30.0)
    if probe.returncode != 0:
        raise BenchError(f'machine floor: the probe failed: {probe.stderr.strip()}')
    shares = CpuTimes.now().since(before)
    late = np.array([float(v) for v in probe.stdout.split()])
    lost = int(np.count_nonzero(late > period))
    _say(f'machine floor: {late.size} wake-ups every {period * 1e3:g} ms at '
         f'{f"SCHED_FIFO {priority}" if priority else "normal scheduling"}: late median '
         f'{np.median(late) * 1e3:.3f} p99 {np.percentile(late, 99) * 1e3:.3f} max '
         f'{late.max() * 1e3:.3f} ms, {lost} more than a period late; {_shares_text(shares)}')
    return {'machine_wakeup_late_p99_ms': float(np.percentile(late, 99) * 1e3),
            'machine_lost_ticks_pct': 100.0 * lost / late.size,
            'machine_floor_steal_pct': shares['steal_pct']}


def _shares_text(shares: dict[str, float]) -> str:
    return (f'machine busy {shares["busy_pct"]:.1f} %, idle {shares["idle_pct"]:.1f} %, stolen '
            f'by the hypervisor {shares["steal_pct"]:.2f} %')


# ----------------------------------------------------------------------------- round trip
def pong(seconds: float) -> None:
    """Echo ping messages for at most `seconds` wall seconds (the ``--pong`` child)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from flapping_flight.interfaces import qos_profile, RELIABLE, WINGBEAT_CMD
    from flapping_flight.nodes.runner import make_executor
    rclpy.init()
    node = rclpy.create_node('bench_graph_pong')
    qos = qos_profile(RELIABLE)
    pub = node.create_publisher(WINGBEAT_CMD.msg_type, PONG_TOPIC, qos)
    node.create_subscription(WINGBEAT_CMD.msg_type, PING_TOPIC, pub.publish, qos)
    executor = make_executor()
    executor.add_node(node)
    end = time.monotonic() + seconds
    try:
        while rclpy.ok() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def roundtrip(node, executor) -> np.ndarray:
    """Return the bare round trips [s] to the ``--pong`` child (measured ones only)."""
    from flapping_flight.interfaces import qos_profile, RELIABLE, WINGBEAT_CMD
    from flapping_flight.nodes import convert
    qos = qos_profile(RELIABLE)
    child = subprocess.Popen([sys.executable, __file__, '--pong', '90'],
                             start_new_session=True)
    pub = node.create_publisher(WINGBEAT_CMD.msg_type, PING_TOPIC, qos)
    rtts: list[float] = []
    sent = {'seq': 0, 'at': 0.0}

    def send() -> None:
        sent['seq'] += 1
        sent['at'] = time.monotonic()
        pub.publish(convert.command_msg([0.0, 0.0, 0.0, 0.0], float(sent['seq'])))

    def on_pong(msg) -> None:
        now = time.monotonic()
        if int(msg.data[4]) != sent['seq']:
            return
        rtts.append(now - sent['at'])
        if len(rtts) < WARMUP_PINGS + PINGS:
            send()

    sub = node.create_subscription(WINGBEAT_CMD.msg_type, PONG_TOPIC, on_pong, qos)
    try:
        end = time.monotonic() + STARTUP_S
        while pub.get_subscription_count() == 0 or node.count_publishers(PONG_TOPIC) == 0:
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > end or child.poll() is not None:
                raise BenchError('round trip: the pong process did not appear')
        # Discovery of the reverse direction can lag the match counts: ping until echoed.
        while not rtts:
            send()
            executor.spin_once(timeout_sec=0.2)
            if time.monotonic() > end:
                raise BenchError('round trip: no echo')
        end = time.monotonic() + 60.0
        resent = 0
        while len(rtts) < WARMUP_PINGS + PINGS:
            count = len(rtts)
            executor.spin_once(timeout_sec=0.1)
            if len(rtts) == count and time.monotonic() - sent['at'] > 0.1:
                resent += 1
                send()
            if time.monotonic() > end:
                raise BenchError(f'round trip: only {len(rtts)} echoes in 60 s')
        if resent:
            _say(f'round trip: {resent} pings resent after 100 ms without an echo')
    finally:
        node.destroy_subscription(sub)
        node.destroy_publisher(pub)
        _stop_group(child, 5.0)
    return np.array(rtts[WARMUP_PINGS:])


# ------------------------------------------------------------------------------ the graph
class Observer:
    """The bench's rclpy node: /diagnostics, the takeoff service, the latency window."""

    def __init__(self, node, executor) -> None:
        from flapping_flight.interfaces import DIAGNOSTICS, qos_profile, TAKEOFF
        self.node, self.executor = node, executor
        self.latest: dict[str, tuple[float, float, dict[str, str]]] = {}
        self.sim: list[tuple[float, float, dict[str, str]]] = []
        self._diag = node.create_subscription(DIAGNOSTICS.msg_type, DIAGNOSTICS.name,
                                              self._on_diag, qos_profile(DIAGNOSTICS.qos))
        self.takeoff = node.create_client(TAKEOFF.srv_type, TAKEOFF.name)
        self._subs: list = []
        self.modes: list[str] = []
        self.imu: dict[int, tuple[int, float, int]] = {}
        self.cmd: list[tuple[int, tuple[int, float, int]]] = []

    def close(self) -> None:
        """Drop the subscriptions and the client."""
        self.stop_latency()
        self.node.destroy_subscription(self._diag)
        self.node.destroy_client(self.takeoff)

    def _on_diag(self, msg) -> None:
        now = time.monotonic()
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        for status in msg.status:
            entry = (now, stamp, {kv.key: kv.value for kv in status.values})
            self.latest[status.name] = entry
            if status.name == 'sim_node':
                self.sim.append(entry)
            mode = entry[2].get('mode', '')
            if status.name == 'controller_node' and mode not in self.modes[-1:]:
                self.modes.append(mode)

    def mode(self) -> str:
        """Return the controller's mode from its newest diagnostics ('' before any)."""
        entry = self.latest.get('controller_node')
        return '' if entry is None else entry[2].get('mode', '')

    def spin_until(self, done, timeout: float, what: str, launcher=None) -> None:
        """Spin until done() holds; raise BenchError after `timeout` s or on a stall."""
        end = time.monotonic() + timeout
        while not done():
            self.executor.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if launcher is not None and launcher.poll() is not None:
                raise BenchError(f'{what}: the graph exited ({launcher.returncode})')
            if self.sim and now - self.sim[-1][0] > STALL_S:
                raise BenchError(f'{what}: no sim_node diagnostics for {STALL_S:g} s wall')
            if now > end:
                raise BenchError(f'{what}: not done within {timeout:g} s wall')

    def call_takeoff(self, launcher) -> str:
        """Call ``takeoff`` until it is accepted; return its message."""
        self.spin_until(lambda: self.takeoff.service_is_ready(), STARTUP_S,
                        'takeoff service', launcher)
        end = time.monotonic() + STARTUP_S
        from std_srvs.srv import Trigger
        while True:
            future = self.takeoff.call_async(Trigger.Request())
            self.spin_until(future.done, SERVICE_S, 'takeoff answer', launcher)
            response = future.result()
            if response.success:
                return response.message
            if time.monotonic() > end:
                raise BenchError(f'takeoff refused for {STARTUP_S:g} s: {response.message}')
            pause = time.monotonic() + 0.3
            self.spin_until(lambda: time.monotonic() > pause, 5.0, 'takeoff retry', launcher)

    def sim_window(self, seconds: float, launcher, what: str):
        """Wait `seconds` of sim time after the next sim_node diagnostics; return both ends."""
        n = len(self.sim)
        self.spin_until(lambda: len(self.sim) > n, STALL_S, what, launcher)
        first = self.sim[n]
        self.spin_until(lambda: self.sim[-1][1] - first[1] >= seconds - 1e-6,
                        seconds * 20.0 + STALL_S, what, launcher)
        return first, self.sim[-1]

    # ------------------------------------------------------------------- latency
    def start_latency(self) -> None:
        """Subscribe imu/data_raw (raw) and wingbeat_cmd with reception and source times."""
        from flapping_flight.interfaces import IMU_RAW, qos_profile, WINGBEAT_CMD
        self.imu, self.cmd = {}, []
        self._subs = [
            self.node.create_subscription(IMU_RAW.msg_type, IMU_RAW.name, self._on_imu,
                                          qos_profile(IMU_RAW.qos), raw=True),
            self.node.create_subscription(WINGBEAT_CMD.msg_type, WINGBEAT_CMD.name,
                                          self._on_cmd, qos_profile(WINGBEAT_CMD.qos))]

    def stop_latency(self) -> None:
        """Drop the latency subscriptions."""
        for sub in self._subs:
            self.node.destroy_subscription(sub)
        self._subs = []

    def _on_imu(self, data: bytes, info) -> None:
        now = time.monotonic()
        sec, nsec = struct.unpack_from('<iI', data, 4)  # CDR LE: header.stamp after encap.
        self.imu[sec * 1_000_000_000 + nsec] = (info['received_timestamp'], now,
                                                info['source_timestamp'])

    def _on_cmd(self, msg, info) -> None:
        now = time.monotonic()
        self.cmd.append((int(round(msg.data[4] * 1e9)),
                         (info['received_timestamp'], now, info['source_timestamp'])))

    def latencies(self, period: float) -> dict:
        """Return the latencies [s] by clock ('dds', 'callback', 'source') and the unmatched.

        A command stamped t is matched with the newest IMU sample stamped before t, within half
        a control period (the sample that closed the tick the command answers).
        """
        stamps = sorted(self.imu)
        pairs, missed = [], 0
        for stamp, times in self.cmd:
            i = bisect.bisect_left(stamps, stamp) - 1
            if i < 0 or stamp - stamps[i] > period * 1e9 / 2.0 + 1000:
                missed += 1
                continue
            imu = self.imu[stamps[i]]
            pairs.append([(times[0] - imu[0]) * 1e-9, times[1] - imu[1],
                          (times[2] - imu[2]) * 1e-9, stamp * 1e-9])
        v = np.array(pairs).reshape(-1, 4)
        return {'dds': v[:, 0], 'callback': v[:, 1], 'source': v[:, 2], 'stamp': v[:, 3],
                'missed': missed, 'mode': self.mode()}


def start_graph(mode: str, domain: str, logdir: Path):
    """Start the launcher; return (process, log path)."""
    log_path = logdir / f'launch_{mode}.log'
    cmd = [sys.executable, '-m', 'flapping_flight.cli', 'launch', 'sim', '--mode', mode,
           '--seed', str(SEED), '--domain-id', domain]
    with open(log_path, 'w') as log:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    _say(f'{mode}: started the graph (launcher pid {proc.pid}), log {log_path}')
    return proc, log_path


def launched(log_path: Path) -> list[tuple[str, int]]:
    """Return the (node or process name, pid) the launcher's log says it started."""
    from flapping_flight.bringup import started_processes
    try:
        text = log_path.read_text(errors='replace')
    except OSError:
        return []
    return [(name, pid) for name, pid, _ in started_processes(text)]


def cpu_seconds(pid: int) -> float:
    """Return the CPU time a process has used so far (all its threads), nan when it is gone."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rpartition(')')[2].split()
    except OSError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')  # utime + stime


def stop_graph(proc: subprocess.Popen, log_path: Path) -> None:
    """Stop the launcher (it stops its nodes); kill any node it left running."""
    _stop_group(proc, STOP_S)
    for name, pid in launched(log_path):
        try:
            cmdline = Path(f'/proc/{pid}/cmdline').read_bytes().decode(errors='replace')
        except OSError:
            continue  # gone
        if name in cmdline or 'node_container' in cmdline:
            _say(f'{name} (pid {pid}) outlived the launcher: SIGKILL')
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


def _counter(entry, key: str) -> float:
    return float(entry[2].get(key, 'nan'))


def _rtf(first, last) -> float:
    return (last[1] - first[1]) / max(last[0] - first[0], 1e-9)


def lockstep(obs: Observer, domain: str, logdir: Path, period: float) -> dict[str, float]:
    """Fly the lockstep phase; return its figures."""
    out: dict[str, float] = {}
    proc, log_path = start_graph('lockstep', domain, logdir)
    try:
        _say(f'lockstep: takeoff: {obs.call_takeoff(proc)}')
        obs.spin_until(lambda: obs.mode() == 'HOVER', TAKEOFF_S, 'lockstep takeoff', proc)
        first, last = obs.sim_window(RTF_SIM_S, proc, 'lockstep hover')
        out['graph_lockstep_rtf'] = _rtf(first, last)
        _say(f'lockstep: hover from t={first[1]:.2f} to {last[1]:.2f} s sim in '
             f'{last[0] - first[0]:.2f} s wall; mode {obs.mode()}; sim_node counters at the '
             f'end: ticks {last[2].get("ticks")}, timeouts {last[2].get("timeouts")}, '
             f'lost_ticks {last[2].get("lost_ticks")}')
        obs.start_latency()
        first, last = obs.sim_window(LATENCY_SIM_S, proc, 'lockstep latency window')
        obs.stop_latency()
        out['graph_lockstep_rtf_observed'] = _rtf(first, last)
        lat = obs.latencies(period)
        if lat['dds'].size == 0:
            raise BenchError('lockstep: no command matched with an IMU sample')
        _say('lockstep latency: ' + _latency_text(lat))
        out['imu_to_cmd_lockstep_p50_ms'] = float(np.median(lat['dds']) * 1e3)
        out['imu_to_cmd_lockstep_p99_ms'] = float(np.percentile(lat['dds'], 99) * 1e3)
    finally:
        obs.stop_latency()
        stop_graph(proc, log_path)
    return out


def realtime(obs: Observer, domain: str, logdir: Path, period: float) -> dict[str, float]:
    """Fly the real-time phase; return its figures."""
    out: dict[str, float] = {}
    obs.latest.clear()
    obs.sim.clear()
    obs.modes.clear()
    proc, log_path = start_graph('realtime', domain, logdir)
    try:
        _say(f'realtime: takeoff: {obs.call_takeoff(proc)}')
        before = CpuTimes.now()
        processes = launched(log_path)
        cpu_before = {name: cpu_seconds(pid) for name, pid in processes}
        first, last = obs.sim_window(REALTIME_SIM_S, proc, 'realtime flight')
        ticks = _counter(last, 'ticks') - _counter(first, 'ticks')
        late = _counter(last, 'late_commands') - _counter(first, 'late_commands')
        lost = _counter(last, 'lost_ticks') - _counter(first, 'lost_ticks')
        out['realtime_missed_ticks_pct'] = 100.0 * (late + lost) / max(ticks, 1.0)
        slips = _counter(last, 'slips') - _counter(first, 'slips')
        slipped = _counter(last, 'slipped') - _counter(first, 'slipped')
        _say(f'realtime: {ticks:.0f} ticks from t={first[1]:.2f} to {last[1]:.2f} s sim '
             f'(rtf {_rtf(first, last):.3f}): {late:.0f} late commands, {lost:.0f} lost ticks, '
             f'{slips:.0f} slips of the plant (its own stalls, {slipped:.3f} s in all);'
             f' controller modes on its 1 Hz diagnostics {"/".join(obs.modes)}, now '
             f'{obs.mode()}; since the start: {last[2].get("late_commands")} late, '
             f'{last[2].get("lost_ticks")} lost of {last[2].get("ticks")} ticks')
        obs.start_latency()
        _, end = obs.sim_window(REALTIME_LATENCY_SIM_S, proc, 'realtime latency window')
        obs.stop_latency()
        cpu = {name: cpu_seconds(pid) - cpu_before[name] for name, pid in processes}
        all_ticks = _counter(end, 'ticks') - _counter(first, 'ticks')
        _say('realtime: CPU time per tick over both windows: ' + ', '.join(
            f'{name} {1e6 * c / all_ticks:.0f} us' for name, c in cpu.items()))
        out['realtime_plant_cpu_us_per_tick'] = 1e6 * cpu.get('sim_node', math.nan) / all_ticks
        out['realtime_stack_cpu_us_per_tick'] = (
            1e6 * cpu.get('flight_stack', math.nan) / all_ticks)
        shares = CpuTimes.now().since(before)
        _say(f'realtime: over both windows {_shares_text(shares)}')
        out['realtime_steal_pct'] = shares['steal_pct']
        out['realtime_idle_pct'] = shares['idle_pct']
        lat = obs.latencies(period)
        if lat['dds'].size == 0:
            raise BenchError('realtime: no command matched with an IMU sample')
        text, unstolen = _steal_split(obs.sim[obs.sim.index(first):], lat)
        _say('realtime: ' + text)
        out.update(unstolen)
        _say('realtime latency: ' + _latency_text(lat))
        out['imu_to_cmd_p50_ms'] = float(np.median(lat['source']) * 1e3)
        out['imu_to_cmd_p99_ms'] = float(np.percentile(lat['source'], 99) * 1e3)
        out['imu_to_cmd_rx_p99_ms'] = float(np.percentile(lat['dds'], 99) * 1e3)
    finally:
        obs.stop_latency()
        stop_graph(proc, log_path)
    return out


def _steal_split(entries, lat: dict) -> tuple[str, dict[str, float]]:
    """Split the real-time figures by sim_node's 1 Hz reports of the hypervisor's steal.

    A report covers the sim time since the one before (in real time, as much wall time); the
    commands of the latency window are assigned to the report whose span holds their stamp.
    Returns the text for stderr and the figures over the *unstolen* reports, those in which
    the hypervisor took not one clock tick (``/proc/stat`` counts 10 ms ticks: on two CPUs one
    tick of a second is 0.5 %): the graph as it runs when the machine is its own.
    """
    pairs = []
    stamps, source = lat['stamp'], lat['source']
    for a, b in zip(entries, entries[1:]):
        steal = b[2].get(STEAL_KEY)
        if steal is None:
            return f'no {STEAL_KEY} in sim_node /diagnostics (no Linux /proc/stat)', {}
        missed = sum(_counter(b, k) - _counter(a, k) for k in ('late_commands', 'lost_ticks'))
        ticks = _counter(b, 'ticks') - _counter(a, 'ticks')
        inside = source[(stamps > a[1]) & (stamps <= b[1])]
        pairs.append((float(steal), missed, ticks, inside))
    parts, figures = [], {}
    for what, keep in (('no steal', lambda v: v == 0.0), ('some steal', lambda v: v > 0.0)):
        chosen = [p for p in pairs if keep(p[0])]
        missed, ticks = sum(p[1] for p in chosen), sum(p[2] for p in chosen)
        latency = np.concatenate([p[3] for p in chosen] or [np.empty(0)])
        p99 = (float(np.percentile(latency, 99) * 1e3) if latency.size >= UNSTOLEN_MIN_COMMANDS
               else math.nan)
        missed_pct = 100.0 * missed / ticks if ticks else math.nan
        parts.append(f'{len(chosen)} reports with {what}: {missed:.0f} of {ticks:.0f} ticks missed'
                     f' ({missed_pct:.3f} %), imu_to_cmd p99 {p99:.3f} ms over {latency.size} '
                     f'commands')
        if what == 'no steal':
            figures = {'realtime_unstolen_reports': float(len(chosen)),
                       'realtime_missed_ticks_pct_unstolen': missed_pct,
                       'imu_to_cmd_p99_ms_unstolen': p99}
    text = ('per sim_node report (missed ticks/steal %): '
            + ' '.join(f'{p[1]:.0f}/{p[0]:.1f}' for p in pairs) + '; ' + '; '.join(parts))
    return text, figures


def _latency_text(lat: dict) -> str:
    parts = [f'{lat["dds"].size} commands matched, {lat["missed"]} without their IMU sample '
             f'(best effort), mode {lat["mode"]}']
    for key, what in (('dds', 'DDS reception'), ('callback', 'callback monotonic'),
                      ('source', 'DDS source')):
        v = lat[key] * 1e3
        parts.append(f'{what} median {np.median(v):.3f} p99 {np.percentile(v, 99):.3f} max '
                     f'{v.max():.3f} ms')
    return '; '.join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--pong', type=float, metavar='SECONDS', help=argparse.SUPPRESS)
    parser.add_argument('--wakeups', type=float, metavar='SECONDS', help=argparse.SUPPRESS)
    parser.add_argument('--priority', type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.wakeups is not None:
        from flapping_flight.nodes.stack_nodes import stack_period
        wakeups(args.wakeups, stack_period(), args.priority)
        return
    os.environ['ROS_DOMAIN_ID'] = os.environ.get(ENV_DOMAIN, DOMAIN)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if args.pong is not None:
        pong(args.pong)
        return
    _figure('load_average_1min', os.getloadavg()[0], 2)
    wall0 = time.monotonic()
    import rclpy

    from flapping_flight.nodes.runner import make_executor
    from flapping_flight.nodes.stack_nodes import stack_period
    period = stack_period()
    domain = os.environ['ROS_DOMAIN_ID']
    logdir = Path(tempfile.mkdtemp(prefix='bench_graph_'))
    rclpy.init()
    node = rclpy.create_node('bench_graph_observer')
    executor = make_executor()
    _say(f'domain {domain}, executor {type(executor).__name__}, logs in {logdir}')
    executor.add_node(node)
    figures: dict[str, float] = {}
    failed = []
    try:
        try:
            rtt = roundtrip(node, executor)
            figures['rclpy_roundtrip_p50_ms'] = float(np.median(rtt) * 1e3)
            figures['rclpy_roundtrip_p99_ms'] = float(np.percentile(rtt, 99) * 1e3)
            _say(f'round trip: {rtt.size} measured, max {rtt.max() * 1e3:.3f} ms')
        except BenchError as exc:
            failed.append(str(exc))
            _say(f'FAILED: {exc}')
        try:
            figures.update(machine_floor(period))
        except BenchError as exc:
            failed.append(str(exc))
            _say(f'FAILED: {exc}')
        obs = Observer(node, executor)
        for phase in (lockstep, realtime):
            try:
                figures.update(phase(obs, domain, logdir, period))
            except BenchError as exc:
                failed.append(str(exc))
                _say(f'FAILED: {exc} (see {logdir})')
        obs.close()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if 'graph_lockstep_rtf' in figures and 'rclpy_roundtrip_p50_ms' in figures:
        tick_ms = period * 1e3 / figures['graph_lockstep_rtf']
        figures['graph_tick_ms'] = tick_ms
        figures['graph_tick_over_bare_roundtrip'] = tick_ms / figures['rclpy_roundtrip_p50_ms']
    names = ('rclpy_roundtrip_p50_ms', 'rclpy_roundtrip_p99_ms', 'graph_lockstep_rtf',
             'graph_lockstep_rtf_observed', 'graph_tick_ms', 'graph_tick_over_bare_roundtrip',
             'imu_to_cmd_lockstep_p50_ms', 'imu_to_cmd_lockstep_p99_ms',
             'machine_wakeup_late_p99_ms', 'machine_lost_ticks_pct', 'machine_floor_steal_pct',
             'realtime_missed_ticks_pct', 'imu_to_cmd_p50_ms', 'imu_to_cmd_p99_ms',
             'imu_to_cmd_rx_p99_ms', 'realtime_steal_pct', 'realtime_idle_pct',
             'realtime_unstolen_reports', 'realtime_missed_ticks_pct_unstolen',
             'imu_to_cmd_p99_ms_unstolen', 'realtime_plant_cpu_us_per_tick',
             'realtime_stack_cpu_us_per_tick')
    for name in names:
        _figure(name, figures.get(name, math.nan))
    _say(f'done in {time.monotonic() - wall0:.0f} s wall')
    _figure('load_average_1min', os.getloadavg()[0], 2)
    if failed:
        raise SystemExit(1)


if __name__ == '__main__':
    main()
