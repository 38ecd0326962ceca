"""``flapping-flight emulate-robot``: the plant in real time behind the robot's MAVLink link.

Stands in for the robot's microcontroller so ``hardware_bridge_node`` (and the whole stack
behind it) can be flown without hardware: the MuJoCo plant runs paced to the wall clock, the
firmware rules of `sim_node.link.firmware` drive its motors from the latest accepted command,
its IMU streams out at 1 kHz, and the motors stop when commands stop for the watchdog time
(params/hardware.yaml ``robot_emulator``; 50 ms) or on disarm. Runs until Ctrl-C, SIGTERM or
``--duration``. With ``--url pty://`` it opens a pseudo-terminal pair and prints the
``serial://`` URL to give the bridge (``-p bridge.url:=...``). SIGUSR1 cuts the link (the
robot's radio dies: nothing sent, nothing heard) and the next SIGUSR1 restores it, to try the
bridge's and the stack's link-loss handling.

With ``--mocap-topic NAME`` it also stands in for the lab's motion-capture system: a ROS node
``mocap_emulator`` publishes the plant's mocap poses (geometry_msgs/PoseStamped, frame world,
stamped at capture on the system clock, published at their arrival, 25 ms later by default) on
NAME, which the graph connects to ``mocap/pose`` as it would a real driver's topic: remap the
subscriber (``flapping-flight launch hardware --remap position_fusion_node:mocap/pose:=NAME``)
or the driver (here simply ``--mocap-topic mocap/pose``).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time

from flapping_flight.config import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the command's options."""
    parser.add_argument('--url', help='robot end of the link: udpin://HOST:PORT, '
                        'serial:///dev/DEVICE?baud=N or pty:// (default: params/hardware.yaml '
                        'robot_emulator.emulator.url)')
    parser.add_argument('--seed', type=int, help='plant seed (randomized vehicle, sensor '
                        'biases and noise; default: robot_emulator.emulator.seed)')
    parser.add_argument('--watchdog', type=float, metavar='SECONDS',
                        help='motors cut after this long without a command (default: '
                        'robot_emulator.firmware.watchdog_timeout)')
    parser.add_argument('--duration', type=float, metavar='SECONDS',
                        help='stop after this many wall seconds (default: run until stopped)')
    parser.add_argument('--hardware', default='hardware', metavar='FILE',
                        help='link parameter file (default: params/hardware.yaml)')
    parser.add_argument('--rt-priority', type=int, metavar='N',
                        help='run with real-time (SCHED_FIFO) priority N (1-99): the robot is a '
                        'microcontroller of its own, so a loaded host must not stall it '
                        '(needs CAP_SYS_NICE; default: normal scheduling)')
    parser.add_argument('--mocap-topic', metavar='NAME',
                        help='also publish the mocap poses on this topic, as a mocap driver '
                        'would (for example mocap_emulator/pose; default: no mocap)')


class _MocapPublisher:
    """The emulated mocap driver: a ROS node publishing PoseStamped on the system clock."""

    def __init__(self, topic: str) -> None:
        import rclpy
        from rclpy.signals import SignalHandlerOptions

        from flapping_flight.datatypes import MocapSample
        from flapping_flight.interfaces import MOCAP_POSE, qos_profile
        from flapping_flight.nodes import convert
        self._sample, self._convert = MocapSample, convert     # imported before the run
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('mocap_emulator', context=self.context)
        self.pub = self.node.create_publisher(MOCAP_POSE.msg_type, topic,
                                              qos_profile(MOCAP_POSE.qos))
        self.offset = 0.0           # system clock minus robot clock [s]

    def publish(self, sample) -> None:
        """Publish one robot-clock mocap sample, restamped on the system clock."""
        self.pub.publish(self._convert.pose_msg(self._sample(
            sample.t_capture + self.offset, sample.t_arrival + self.offset, sample.position,
            sample.quat)))

    def close(self) -> None:
        import rclpy
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def run(args: argparse.Namespace) -> int:
    """Run the emulator; return 0 after a clean stop, 2 on bad options."""
    from sim_node.link.emulator import build_emulator
    from sim_node.link.params import load_emulator_params
    from sim_node.link.transport import LinkUrlError, open_transport, PtyTransport
    from flapping_flight.nodes.runner import freeze_startup_objects
    from sim_node.plant import load_plant_config, Plant, warm_up

    overrides = {key: value for key, value in (('emulator.url', args.url),
                                               ('emulator.seed', args.seed),
                                               ('firmware.watchdog_timeout', args.watchdog))
                 if value is not None}
    if args.duration is not None and args.duration <= 0.0:
        sys.stderr.write(f'emulate-robot: --duration must be > 0, got {args.duration}\n')
        return 2
    if args.rt_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        except (OSError, ValueError) as exc:
            sys.stderr.write(f'emulate-robot: option --rt-priority {args.rt_priority}: {exc}\n')
            return 2
    try:
        params = load_emulator_params(args.hardware, overrides=overrides)
        transport = open_transport(params.emulator.url)
    except ConfigError as exc:
        option = {'emulator.url': '--url', 'emulator.seed': '--seed',
                  'firmware.watchdog_timeout': '--watchdog'}.get(exc.key)
        where = (f'option {option} {overrides[exc.key]!r}: {exc.problem}'
                 if option and exc.key in overrides else str(exc))
        sys.stderr.write(f'emulate-robot: {where}\n')
        return 2
    except (LinkUrlError, OSError) as exc:
        sys.stderr.write(f'emulate-robot: cannot open the link: {exc}\n')
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    mocap = _MocapPublisher(args.mocap_topic) if args.mocap_topic else None
    try:
        plant = Plant(load_plant_config(), seed=params.emulator.seed)

        def to_mocap(sample) -> None:
            # The robot clock reads t at wall (system) time anchor + t + (system - monotonic).
            mocap.offset = emulator.anchor + time.time() - time.monotonic()
            mocap.publish(sample)

        emulator = build_emulator(plant, params, transport=transport,
                                  mocap_sink=to_mocap if mocap is not None else None)
        # The robot runs in real time from here: no first-tick load, no long full collections
        # (unfrozen, a full collection scanned the 230,000 objects of this process: 60-150 ms
        # stalls mid-flight, measured, past the firmware's 50 ms watchdog).
        warm_up(plant.cfg)
        freeze_startup_objects()

        def toggle_link(*_) -> None:
            emulator.cut_link(not emulator.link_cut)
            sys.stdout.write(f'emulate-robot: link {"cut" if emulator.link_cut else "restored"}'
                             f' at robot time {emulator.robot_time():.3f} s\n')
            sys.stdout.flush()

        previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, toggle_link)
        peer = (f', bridge url {transport.peer_url}' if isinstance(transport, PtyTransport)
                else '')
        where = f', mocap on {args.mocap_topic}' if mocap is not None else ''
        print(f'emulate-robot: robot on {transport.description}{peer}{where}, seed '
              f'{params.emulator.seed}, watchdog {params.firmware.watchdog_timeout * 1e3:g} ms',
              flush=True)
        st = emulator.run(duration=args.duration, stop=stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        transport.close()
        if mocap is not None:
            mocap.close()
    fw = emulator.firmware.counters
    print(f'emulate-robot: {st.plant_time:.3f} s simulated in {st.wall_time:.3f} s '
          f'(real-time factor {st.real_time_factor:.3f}, {st.slips} slips), '
          f'{st.imu_frames} IMU frames, {fw.accepted} commands accepted '
          f'({fw.stale} stale, {fw.late} late), {fw.arms} arms, {fw.watchdog_cuts} watchdog '
          f'cuts, {st.link_cuts} link cuts, crashed {st.crashed}', flush=True)
    return 0
