"""``flapping-flight emulate-robot``: the plant in real time behind the robot's MAVLink link.

Stands in for the robot's microcontroller so ``hardware_bridge_node`` (and the whole stack
behind it) can be flown without hardware: the MuJoCo plant runs paced to the wall clock, the
firmware rules of `sim_node.link.firmware` drive its motors from the latest accepted command,
its IMU streams out at 1 kHz, and the motors stop when commands stop for the watchdog time
(params/hardware.yaml ``robot_emulator``; 50 ms) or on disarm. Runs until Ctrl-C, SIGTERM or
``--duration``. With ``--url pty://`` it opens a pseudo-terminal pair and prints the
``serial://`` URL to give the bridge (``-p bridge.url:=...``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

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


def run(args: argparse.Namespace) -> int:
    """Run the emulator; return 0 after a clean stop, 2 on bad options."""
    from sim_node.link.emulator import build_emulator
    from sim_node.link.params import load_emulator_params
    from sim_node.link.transport import LinkUrlError, open_transport, PtyTransport
    from sim_node.plant import load_plant_config, Plant

    overrides = {key: value for key, value in (('emulator.url', args.url),
                                               ('emulator.seed', args.seed),
                                               ('firmware.watchdog_timeout', args.watchdog))
                 if value is not None}
    if args.duration is not None and args.duration <= 0.0:
        sys.stderr.write(f'emulate-robot: --duration must be > 0, got {args.duration}\n')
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
    try:
        plant = Plant(load_plant_config(), seed=params.emulator.seed)
        emulator = build_emulator(plant, params, transport=transport)
        peer = (f', bridge url {transport.peer_url}' if isinstance(transport, PtyTransport)
                else '')
        print(f'emulate-robot: robot on {transport.description}{peer}, seed '
              f'{params.emulator.seed}, watchdog {params.firmware.watchdog_timeout * 1e3:g} ms',
              flush=True)
        st = emulator.run(duration=args.duration, stop=stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        transport.close()
    fw = emulator.firmware.counters
    print(f'emulate-robot: {st.plant_time:.3f} s simulated in {st.wall_time:.3f} s '
          f'(real-time factor {st.real_time_factor:.3f}, {st.slips} slips), '
          f'{st.imu_frames} IMU frames, {fw.accepted} commands accepted '
          f'({fw.stale} stale, {fw.late} late), {fw.arms} arms, {fw.watchdog_cuts} watchdog '
          f'cuts, crashed {st.crashed}', flush=True)
    return 0
