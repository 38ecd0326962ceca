"""Benchmarks of the bag tools; each measurement prints one ``name: value`` line.

``recorder_msgs_per_s``: the highest message rate recorder_node sustains with zero drops. A
publisher process publishes every graph topic of interfaces.py that has a rate (types and QoS as
in the graph, realistic payloads, bursts every 2 ms like the lockstep graph), under ``/bench/``,
at k times the graph's full rate for ``LEVEL_S`` seconds per level, raising k level by level.
After each level the bag being written is read back (the recorder finishes a chunk at least
every ``writer.chunk_max_duration``, so the level is already on disk) and the messages received
in the level's time window are counted per topic against what the publisher sent. The first
level with any missing message ends the run; the value is the sent rate of the last complete
level. Details go to stderr, with the recorder's own drop and stamp-gap counts (the payloads'
header stamps advance one nominal period per message).

``analyze_bag_s_per_wall_s``: seconds of flight `flapping-flight analyze` handles per wall
second, the whole command's work (read every topic, Table I, escape metrics, rate report, the
four PNG plots, report.md and analysis.json). The bag is a ``FLIGHT_S`` s ClosedLoop mission
written as the graph publishes it (test/analysis_bags.py: all graph topics at full rate, about
6,200 messages per second of flight): takeoff, hover, the escape's setpoint jump, hover, land.
The best of ``ANALYZE_RUNS`` warm runs counts (the first run also pays imports); stderr splits
the time into metrics and outputs. ``--only NAME`` runs one measurement.
"""

import argparse
import json
import os
from pathlib import Path
import struct
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DOMAIN = '39'
LEVEL_S = 1.5            # s of publishing per level
SETTLE_S = 0.6           # s after a level before the bag is read (> chunk_max_duration)
MULTIPLES = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 14, 16)
TICK_S = 0.002           # s, publisher burst period (the 500 Hz lockstep tick)
POOL = 64                # distinct payloads per topic
WAIT_S = 60.0            # s, bound on any wait for a process
FLIGHT_S = 20.0          # s of flight in the analysis benchmark's bag
ANALYZE_RUNS = 5


def graph_topics() -> list:
    """Return the interfaces.py topics with a nominal rate (the graph's periodic traffic)."""
    from flapping_flight.interfaces import TOPICS
    return [t for t in TOPICS if t.rate_hz]


def bench_name(name: str) -> str:
    """Return the benchmark's copy of a graph topic name."""
    return '/bench/' + name.lstrip('/')


def _payloads(type_name: str, rng: np.random.Generator) -> list[bytes]:
    """Serialize POOL messages of a type with random numeric content and graph-like strings."""
    from flapping_flight.interfaces import import_type, WING_JOINTS
    from rclpy.serialization import serialize_message
    cls = import_type(type_name)
    out = []
    for _ in range(POOL):
        msg = cls()
        _fill(msg, rng)
        if hasattr(msg, 'header'):
            msg.header.frame_id = 'base_link'
        if type_name == 'sensor_msgs/msg/JointState':
            msg.name = list(WING_JOINTS)
            msg.position = rng.normal(size=4).tolist()
            msg.velocity = rng.normal(size=4).tolist()
        if type_name == 'std_msgs/msg/Float64MultiArray':
            msg.data = rng.normal(size=5).tolist()
        out.append(serialize_message(msg))
    return out


def _fill(msg, rng: np.random.Generator) -> None:
    for name, kind in msg.get_fields_and_field_types().items():
        value = getattr(msg, name)
        if kind == 'double':
            setattr(msg, name, float(rng.normal()))
        elif kind.startswith('double['):
            setattr(msg, name, rng.normal(size=len(value)).tolist())
        elif hasattr(value, 'get_fields_and_field_types'):
            _fill(value, rng)


def _stamped(type_name: str) -> bool:
    """Return True when the type starts with a header stamp (the recorder counts its gaps)."""
    from flapping_flight.bag import cdr, msgdefs
    from flapping_flight.bag.recording import stamp_first
    key, defs = cdr.parse_definitions(type_name, msgdefs.definition_for(type_name))
    return stamp_first(defs[key])


def publisher_main() -> int:
    """Run the publisher role: on 'level K' publish K x the graph rates, report the counts."""
    import rclpy
    from flapping_flight.interfaces import qos_profile
    rclpy.init()
    node = rclpy.create_node('bench_publisher')
    rng = np.random.default_rng(0)
    topics = graph_topics()
    pubs = [node.create_publisher(t.msg_type, bench_name(t.name), qos_profile(t.qos))
            for t in topics]
    pools = [_payloads(t.type_name, rng) for t in topics]
    # Header stamps advance one nominal period per message (sim time running k x faster), so
    # the recorder's stamp-gap count sees any message lost on the way.
    periods = [int(1e9 / t.rate_hz) if _stamped(t.type_name) else 0 for t in topics]
    total = [0] * len(topics)
    stamp = struct.Struct('<iI')
    deadline = time.monotonic() + WAIT_S
    while any(p.get_subscription_count() == 0 for p in pubs) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    print('ready', flush=True)
    for line in sys.stdin:
        words = line.split()
        if not words or words[0] != 'level':
            break
        k = float(words[1])
        rates = [t.rate_hz * k for t in topics]
        sent = [0] * len(topics)
        t_start = time.time_ns()
        t0 = time.perf_counter()
        while True:
            elapsed = time.perf_counter() - t0
            if elapsed >= LEVEL_S:
                break
            for j, (pub, pool, rate) in enumerate(zip(pubs, pools, rates)):
                due = int(elapsed * rate) + 1
                while sent[j] < due:
                    data = pool[sent[j] % POOL]
                    if periods[j]:
                        data = data[:4] + stamp.pack(*divmod(total[j] * periods[j],
                                                             1_000_000_000)) + data[12:]
                    pub.publish(data)
                    sent[j] += 1
                    total[j] += 1
            next_tick = t0 + (int(elapsed / TICK_S) + 1) * TICK_S
            time.sleep(max(0.0, next_tick - time.perf_counter()))
        t_end = time.time_ns()
        print(json.dumps({'k': k, 't_start_ns': t_start, 't_end_ns': t_end,
                          'sent': {bench_name(t.name): n for t, n in zip(topics, sent)}}),
              flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def _recorded_in(bag: Path, t_start: int, t_end: int) -> dict[str, int]:
    from flapping_flight.bag.reader import BagReader
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')   # the bag is still being written: no summary yet
        with BagReader(bag) as reader:
            counts: dict[str, int] = {}
            for m in reader.messages(ordered=False):
                if t_start <= m.log_time_ns <= t_end:
                    counts[m.topic] = counts.get(m.topic, 0) + 1
    return counts


def _line(proc: subprocess.Popen) -> str:
    line = proc.stdout.readline()
    if not line:
        raise RuntimeError(f'bench publisher ended: {proc.stderr.read()}')
    return line


def measure_recorder() -> float:
    """Return recorder_msgs_per_s (see the module docstring)."""
    env = dict(os.environ, ROS_DOMAIN_ID=DOMAIN, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    full_rate = sum(t.rate_hz for t in graph_topics())
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / 'bench.mcap'
        exe = Path(sys.executable).with_name('recorder_node')
        recorder = subprocess.Popen(
            [str(exe), '--ros-args', '-p', f'recorder.output:={bag}', '-p',
             'recorder.all_topics:=false', '-p', 'recorder.regex:=^/bench/'],
            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        publisher = subprocess.Popen(
            [sys.executable, __file__, '--publisher'], cwd=ROOT, env=env,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        best = 0.0
        try:
            if _line(publisher).strip() != 'ready':
                raise RuntimeError('bench publisher did not get ready')
            for k in MULTIPLES:
                publisher.stdin.write(f'level {k}\n')
                publisher.stdin.flush()
                level = json.loads(_line(publisher))
                time.sleep(SETTLE_S)
                got = _recorded_in(bag, level['t_start_ns'],
                                   level['t_end_ns'] + int(SETTLE_S * 1e9))
                sent = level['sent']
                missing = {t: n - got.get(t, 0) for t, n in sent.items() if got.get(t, 0) < n}
                rate = sum(sent.values()) / ((level['t_end_ns'] - level['t_start_ns']) * 1e-9)
                sys.stderr.write(f'  level {k:g}x graph ({k * full_rate:.0f} msg/s asked): sent '
                                 f'{rate:.0f} msg/s, missing {sum(missing.values())} '
                                 f'{missing if missing else ""}\n')
                if missing:
                    break
                best = rate
            publisher.stdin.write('quit\n')
            publisher.stdin.flush()
            publisher.wait(timeout=WAIT_S)
        finally:
            for proc in (publisher, recorder):
                if proc.poll() is None:
                    proc.terminate()
                try:
                    proc.wait(timeout=WAIT_S)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=WAIT_S)
        closing = [line for line in recorder.stderr.read().splitlines() if 'closed' in line]
        if closing:
            sys.stderr.write(f'  recorder: {closing[-1].split("]: ", 1)[-1]}\n')
    sys.stderr.write(f'  graph full rate {full_rate:.0f} msg/s; best with zero drops '
                     f'{best / full_rate:.1f}x\n')
    return best


def _mission_bag(path: Path) -> float:
    """Write the analysis benchmark's flight bag; return its duration [s]."""
    import math
    sys.path.insert(0, str(ROOT / 'test'))
    from analysis_bags import escape, fly_bag, land, takeoff
    script = [(0.5, takeoff), (6.0, escape((-0.21, 0.0, 0.4), math.pi)), (12.0, land)]
    return fly_bag(path, FLIGHT_S, script).duration


def measure_analysis() -> float:
    """Return analyze_bag_s_per_wall_s (see the module docstring)."""
    from flapping_flight.bag.analysis import analyze_bag, write_outputs
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / 'mission.mcap'
        t0 = time.perf_counter()
        duration = _mission_bag(bag)
        sys.stderr.write(f'  bag: {duration:.1f} s of flight written in '
                         f'{time.perf_counter() - t0:.1f} s\n')
        best = None
        for run in range(ANALYZE_RUNS + 1):
            t0, c0 = time.perf_counter(), time.process_time()
            analysis = analyze_bag(bag)
            t1 = time.perf_counter()
            write_outputs(analysis, Path(tmp) / f'out{run}')
            t2, c2 = time.perf_counter(), time.process_time()
            sys.stderr.write(f'  run {run}{" (cold)" if run == 0 else ""}: metrics '
                             f'{t1 - t0:.3f} s, plots and report {t2 - t1:.3f} s (cpu '
                             f'{c2 - c0:.3f} s)\n')
            if run and (best is None or t2 - t0 < best[0]):
                best = (t2 - t0, t1 - t0, c2 - c0)
        flight = analysis.duration_s
        sys.stderr.write(f'  {flight:.1f} s of flight, '
                         f'{sum(r.count for r in analysis.topics)} messages: best '
                         f'{best[0]:.3f} s wall, {best[2]:.3f} s cpu ({flight / best[2]:.1f}x '
                         f'real time on cpu time; metrics alone {flight / best[1]:.0f}x)\n')
    return flight / best[0]


MEASUREMENTS = {
    'recorder_msgs_per_s': (measure_recorder, '.0f'),
    'analyze_bag_s_per_wall_s': (measure_analysis, '.1f'),
}


def main(argv: list[str] | None = None) -> int:
    """Run the measurements (or the publisher role) and print one line each."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--only', choices=sorted(MEASUREMENTS), default=None)
    parser.add_argument('--publisher', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.publisher:
        return publisher_main()
    for name, (measure, fmt) in MEASUREMENTS.items():
        if args.only in (None, name):
            print(f'{name}: {measure():{fmt}}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
