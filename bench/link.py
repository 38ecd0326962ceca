"""Benchmark of the robot link: bridge and emulator on UDP loopback; prints ``name: value`` lines.

Three processes, as in a flight: the robot emulator (``flapping-flight emulate-robot``, the
MuJoCo plant in real time; at real-time priority when this process may grant it, as the robot
is a microcontroller of its own), hardware_bridge_node (run in this process, on its own executor
thread; at the SCHED_FIFO priority the hardware graph gives it, where granted), and a stand-in
controller (at the flight stack's priority) (this script with ``--stand-in``) that subscribes
``imu/data_raw`` and answers every second sample with a stamped ``wingbeat_cmd``, as the
stack's 500 Hz controller does. Both spin the graph's executor (`runner.make_executor`, the
TickExecutor) and take and publish their 500 Hz-1 kHz messages as bytes (`wire`), as the
graph's nodes do.

``link_rtt_p99_ms``: 99th percentile of the round trip from the bridge sending a command to the
robot's echo of it arriving back at the bridge (SET_ACTUATOR_CONTROL_TARGET out,
ACTUATOR_CONTROL_TARGET back; the firmware echoes at most every ``echo_period``, 100 Hz), over
the measurement window; the bridge's command age limit is raised to 1 s here so every command
is forwarded, and the ages the commands arrive with are reported instead.
``link_imu_rate_hz``: IMU samples per second that reached the stand-in controller's
subscription (the graph side of the bridge) over the same window.
Details (median round trip, the longest gap between delivered samples, link losses, rejected
commands, the bridge's CPU use) go to stderr first. Targets: X < 2 ms, Y >= 990.
"""

import argparse
import json
import math
import os
from pathlib import Path
import subprocess
import sys
import threading
import time

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DOMAIN = '56'
PORT = 14596
WARMUP_S = 2.0           # s after the link is up before measuring
MEASURE_S = 10.0         # s of measurement
WAIT_S = 30.0            # s, bound on any wait
EMULATOR_RT = 10         # SCHED_FIFO priority of the emulator when permitted (the robot's MCU)


def stand_in(duration: float) -> None:
    """Run the stand-in controller for `duration` s after its first sample; print JSON."""
    import rclpy

    from flapping_flight.interfaces import IMU_RAW, qos_profile, WINGBEAT_CMD
    from flapping_flight.nodes import wire
    from flapping_flight.nodes.runner import make_executor
    rclpy.init()
    node = rclpy.create_node('bench_stand_in_controller')
    pub = node.create_publisher(WINGBEAT_CMD.msg_type, WINGBEAT_CMD.name,
                                qos_profile(WINGBEAT_CMD.qos))
    arrivals: list[float] = []

    def on_imu(buf: bytes) -> None:
        sample = wire.imu_sample(buf)
        if not math.isfinite(sample.gyro[0]):
            return
        arrivals.append(time.monotonic())
        if len(arrivals) % 2 == 0:
            pub.publish(wire.command((0.0, 0.0, 0.0, 0.0), sample.t))

    node.create_subscription(IMU_RAW.msg_type, IMU_RAW.name, on_imu, qos_profile(IMU_RAW.qos),
                             raw=True)
    executor = make_executor()
    executor.add_node(node)
    end = time.monotonic() + WAIT_S + duration
    while time.monotonic() < end and (not arrivals or arrivals[-1] - arrivals[0] < duration):
        executor.spin_once(timeout_sec=0.05)
    node.destroy_node()
    rclpy.try_shutdown()
    print(json.dumps({'arrivals': arrivals}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--stand-in', type=float, metavar='SECONDS', help=argparse.SUPPRESS)
    parser.add_argument('--seconds', type=float, default=MEASURE_S,
                        help=f'measurement window [s] (default {MEASURE_S})')
    args = parser.parse_args()
    os.environ.setdefault('ROS_DOMAIN_ID', DOMAIN)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    from flapping_flight.bringup import load_graph, rt_refusal
    granted = rt_refusal(EMULATOR_RT) is None
    if granted:
        # The bridge and the stand-in controller at the priorities the hardware graph gives the
        # bridge and the flight stack (params/graph_hardware.yaml rt_priority), set before
        # rclpy starts its threads, which inherit it.
        graph = load_graph('hardware')
        node = 'controller_node' if args.stand_in is not None else 'hardware_bridge_node'
        priority = graph.entry(node).rt_priority
        if priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    if args.stand_in is not None:
        stand_in(args.stand_in)
        return
    total = WARMUP_S + args.seconds
    bin_dir = Path(sys.executable).parent
    rt = ['--rt-priority', str(EMULATOR_RT)] if granted else []
    emulator = subprocess.Popen(
        [str(bin_dir / 'flapping-flight'), 'emulate-robot', '--url',
         f'udpin://127.0.0.1:{PORT}', '--duration', str(total + 10.0), *rt],
        stdout=subprocess.PIPE, text=True)
    controller = subprocess.Popen([sys.executable, __file__, '--stand-in', str(total)],
                                  stdout=subprocess.PIPE, text=True)
    import rclpy
    from rclpy.parameter import Parameter

    from flapping_flight.nodes.runner import make_executor
    from sim_node.nodes.hardware_bridge_node import HardwareBridgeNode
    rclpy.init()
    # Every command is forwarded (age limit 1 s) so the round trip is the link's; the ages the
    # commands arrive with are recorded and reported against the 20 ms default separately.
    bridge = HardwareBridgeNode(parameter_overrides=[
        Parameter('bridge.url', value=f'udp://127.0.0.1:{PORT}'),
        Parameter('bridge.max_command_age', value=1.0)])
    ages: list[float] = []
    command = bridge.core.command

    def timed_command(cmd, stamp, mono_ns, ros_ns):
        ages.append(ros_ns * 1e-9 - stamp)
        return command(cmd, stamp, mono_ns, ros_ns)

    bridge.core.command = timed_command
    executor = make_executor()
    executor.add_node(bridge)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        end = time.monotonic() + WAIT_S
        while bridge.core.counters.forwarded == 0 and time.monotonic() < end:
            time.sleep(0.05)
        if bridge.core.counters.forwarded == 0:
            raise SystemExit('bench/link.py: no command went through the bridge')
        time.sleep(WARMUP_S)
        c0 = bridge.core.counters
        before = (c0.link_losses, c0.stale + c0.future + c0.reordered, c0.forwarded)
        bridge.core.rtt_history.clear()
        n_ages = len(ages)
        t_start, cpu_start = time.monotonic(), time.process_time()
        time.sleep(args.seconds)
        t_stop, cpu = time.monotonic(), time.process_time() - cpu_start
        age = np.array(ages[n_ages:]) * 1e3
        rtt = np.array(bridge.core.rtt_history) * 1e3
        c = bridge.core.counters
        losses = c.link_losses - before[0]
        rejected = c.stale + c.future + c.reordered - before[1]
        forwarded = c.forwarded - before[2]
        out, _ = controller.communicate(timeout=WAIT_S + total)
    finally:
        bridge.close()
        executor.shutdown(timeout_sec=1.0)
        bridge.destroy_node()
        rclpy.try_shutdown()
        for proc in (controller, emulator):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(10.0)
    arrivals = np.array(json.loads(out.strip().splitlines()[-1])['arrivals'])
    window = arrivals[(arrivals >= t_start) & (arrivals < t_stop)]
    rate = len(window) / (t_stop - t_start)
    gaps = np.diff(window) * 1e3 if len(window) > 1 else np.zeros(1)
    load = os.getloadavg()[0]

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if len(a) else math.nan

    sys.stderr.write(
        f'window {t_stop - t_start:.1f} s, load average {load:.2f}, emulator '
        f'{"real-time" if rt else "normal"} priority: {len(rtt)} echoes, '
        f'rtt median {pct(rtt, 50):.3f} ms, p99 {pct(rtt, 99):.3f} ms, max {pct(rtt, 100):.3f} '
        f'ms; {len(window)} IMU samples delivered, longest gap {gaps.max():.1f} ms, gaps > '
        f'20 ms: {int(np.sum(gaps > 20.0))}; {forwarded} commands forwarded, {rejected} '
        f'rejected; command age at the bridge (IMU stamp to arrival) median {pct(age, 50):.2f}'
        f' ms, p99 {pct(age, 99):.2f} ms, {int(np.sum(age > 20.0))} of {len(age)} beyond the '
        f'20 ms default; link losses {losses}; bridge CPU '
        f'{cpu / (t_stop - t_start) * 100:.0f} % of a core\n')
    print(f'link_rtt_p99_ms: {pct(rtt, 99):.3f}')
    print(f'link_imu_rate_hz: {rate:.1f}')


if __name__ == '__main__':
    main()
