"""``flapping-flight demo`` (``make demo``): fly the simulated escape through the ROS graph.

With no other step it brings up the simulated graph in lockstep with the recorder
(``flapping-flight launch sim --record``), takes off from the ground, hovers, calls
``escape/trigger`` as a user would, lets the policy fly the escape, hovers at the new point,
lands, shuts the graph down and analyses the bag it just wrote (``flapping-flight analyze``),
printing where the bag, the report and the plots are and the headline numbers. Progress is shown
while it runs; the graph's own log goes to ``launch.log`` in the output folder.

The client side here is one small rclpy node on sim time: it calls the Trigger services and
watches ``controller/state`` (mode, reference) to know when each phase is done. Every wait is
bounded in wall time and sim time (``params/demo.yaml``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import datetime
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from flapping_flight.config import build, load_params, spec
from flapping_flight.nodes import wire

DEMO_FILE = 'demo'
BAG_NAME = 'flight.mcap'          # the demo's bag in its output folder


@dataclass(frozen=True, slots=True)
class DemoConfig:
    """Timings and limits of the demo (params/demo.yaml ``demo``)."""

    schema_version: int = spec('-', 'file format version', lo=1, hi=1)
    hover_altitude: float = spec('m', 'hover height of the demo', lo=0.05, hi=2.0)
    hover_before_trigger: float = spec('s', 'sim time hovering before the trigger', lo=0.0)
    hover_after_escape: float = spec('s', 'sim time hovering at the new point', lo=0.0)
    escape_timeout: float = spec('s', 'sim time the escape may take', lo=0.1)
    trigger_timeout: float = spec('s', 'sim time escape/trigger is retried while refused',
                                  lo=0.0)
    trigger_retry: float = spec('s', 'sim time between two trigger calls', lo=0.01)
    takeoff_timeout: float = spec('s', 'sim time from takeoff to hover', lo=0.1)
    land_timeout: float = spec('s', 'sim time from the land call to motors off', lo=0.1)
    startup_timeout: float = spec('s', 'wall time for the graph to come up', lo=1.0)
    shutdown_timeout: float = spec('s', 'wall time for the graph to stop', lo=1.0)
    stall_timeout: float = spec('s', 'wall time without sim-time progress before giving up',
                                lo=1.0)
    realtime_max_late_pct: float = spec(
        '%', 'real time: the takeoff waits until the plant reports at most this share of late '
        'commands over one of its diagnostics periods', lo=0.0, hi=100.0)


def load_demo_config(name: str = DEMO_FILE) -> DemoConfig:
    """Read params/demo.yaml."""
    source = str(name)
    return build(DemoConfig, load_params(name)['demo'], source, 'demo.')


class DemoError(RuntimeError):
    """A demo phase did not complete; the message says which and why."""


def _say(text: str) -> None:
    sys.stdout.write(f'[demo] {text}\n')
    sys.stdout.flush()


class _Client:
    """The demo's rclpy node: service calls and controller/state, spun in a thread."""

    def __init__(self, domain_id: int | None) -> None:
        from flapping_flight.control import TELEMETRY_LABELS
        from flapping_flight.interfaces import (CONTROLLER_STATE, DIAGNOSTICS, ESCAPE_TRIGGER,
                                                LAND, qos_profile, TAKEOFF)
        from flapping_flight.nodes.runner import BackgroundNode
        # Wall clock: the demo reads sim time from controller/state (no /clock at 500 Hz here).
        self.spun = BackgroundNode('demo_client', domain_id)
        self.node = self.spun.node
        self.labels = TELEMETRY_LABELS
        self.state: tuple[float, ...] | None = None
        self.state_wall = time.monotonic()
        # Raw and decoded by `wire`: the 500 Hz telemetry must not cost the flight its CPU.
        self.node.create_subscription(CONTROLLER_STATE.msg_type, CONTROLLER_STATE.name,
                                      self._on_state, qos_profile(CONTROLLER_STATE.qos),
                                      raw=True)
        #: sim_node's (ticks, late_commands) counters, one pair per /diagnostics report.
        self.sim_counters: list[tuple[float, float]] = []
        self.node.create_subscription(DIAGNOSTICS.msg_type, DIAGNOSTICS.name,
                                      self._on_diagnostics, qos_profile(DIAGNOSTICS.qos))
        srv = TAKEOFF.srv_type
        self.clients = {s.name: self.node.create_client(srv, s.name)
                        for s in (TAKEOFF, LAND, ESCAPE_TRIGGER)}
        self.spun.start()

    def _on_state(self, buf: bytes) -> None:
        self.state = wire.array_fields(buf)[1]
        self.state_wall = time.monotonic()

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if status.name == 'sim_node':
                values = {kv.key: kv.value for kv in status.values}
                try:
                    self.sim_counters.append((float(values['ticks']),
                                              float(values['late_commands'])))
                except (KeyError, ValueError):
                    pass

    def late_pct(self) -> float | None:
        """Return the plant's late commands over its last diagnostics period [%], if known."""
        if len(self.sim_counters) < 2:
            return None
        (ticks0, late0), (ticks1, late1) = self.sim_counters[-2:]
        return 100.0 * (late1 - late0) / max(ticks1 - ticks0, 1.0)

    def value(self, label: str) -> float:
        """Return the newest controller/state value of `label` (NaN before the first)."""
        if self.state is None or len(self.state) != len(self.labels):
            return float('nan')
        return self.state[self.labels.index(label)]

    @property
    def sim_time(self) -> float:
        """Return the newest controller/state time [s] (sim time)."""
        return self.value('t')

    def wait_services(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        for name, client in self.clients.items():
            while not client.wait_for_service(timeout_sec=0.5):
                if time.monotonic() > end:
                    raise DemoError(f'service {name!r} did not appear within {timeout:.0f} s')

    def call(self, name: str, timeout: float = 10.0) -> tuple[bool, str]:
        from std_srvs.srv import Trigger
        future = self.clients[name].call_async(Trigger.Request())
        end = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > end:
                raise DemoError(f'service {name!r} did not answer within {timeout:.0f} s')
            time.sleep(0.01)
        res = future.result()
        return bool(res.success), str(res.message)

    def close(self) -> None:
        self.spun.close()


def _wait(client: _Client, cfg: DemoConfig, what: str, done, sim_timeout: float) -> None:
    """Wait until done() is true, bounded in sim time and by stalls in wall time."""
    start = client.sim_time
    last_t, last_wall = start, time.monotonic()
    shown = time.monotonic()
    from flapping_flight.control import Mode
    while not done():
        time.sleep(0.02)
        t = client.sim_time
        if client.value('mode') == Mode.FAILSAFE:
            raise DemoError(f'{what}: the controller went to FAILSAFE (motors off) by '
                            f't={t:.2f} s; its reason is in launch.log')
        if t == t and t != last_t:
            last_t, last_wall = t, time.monotonic()
        if time.monotonic() - last_wall > cfg.stall_timeout:
            raise DemoError(f'{what}: sim time stalled at {last_t:.2f} s for '
                            f'{cfg.stall_timeout:.0f} s wall (see launch.log)')
        if start == start and t - start > sim_timeout:
            raise DemoError(f'{what}: not done after {sim_timeout:.1f} s of sim time')
        if time.monotonic() - shown > 2.0:
            shown = time.monotonic()
            mode = client.value('mode')
            _say(f'  t={t:6.2f} s  mode={_mode_name(mode)}  z={client.value("z_f"):.3f} m')


def _wait_keeping_up(client: _Client, cfg: DemoConfig, end: float,
                     launcher: subprocess.Popen) -> None:
    """Real time: wait until the graph answers the plant in time (its start-up is over).

    While the graph's processes start (imports, the recorder's subscriptions, this client) the
    two cores are short and the plant counts late commands; a takeoff then climbs on stale
    commands, which tipped one randomized vehicle in five into FAILSAFE (measured). The robot
    sits on the ground meanwhile, motors off.
    """
    shown = None
    while True:
        pct = client.late_pct()
        if pct is not None and pct <= cfg.realtime_max_late_pct:
            _say(f'real time: the graph keeps up ({pct:.1f} % late commands in the last second)')
            return
        if launcher.poll() is not None:
            raise DemoError(f'the graph exited ({launcher.returncode}); see launch.log')
        if time.monotonic() > end:
            raise DemoError(f'real time: the plant still reported {pct} % late commands after '
                            f'{cfg.startup_timeout:.0f} s (limit {cfg.realtime_max_late_pct} %); '
                            'this machine is too busy for --realtime')
        if pct is not None and pct != shown:
            shown = pct
            _say(f'real time: {pct:.1f} % late commands in the last second; waiting for the '
                 f'graph to keep up (limit {cfg.realtime_max_late_pct} %)')
        time.sleep(0.1)


#: A yaw command within this fraction of its bound counts as on the clip.
CLIP_FRACTION = 0.999
#: Share of the trigger checks with the yaw command on its clip that explains a refused hover.
CLIPPED_SHARE = 0.8


def _yaw_bounds() -> tuple[float, float]:
    """Return the controller's delta_sigma output bounds (params/stack.yaml, ARC clip)."""
    from flapping_flight.stack import load_stack_config
    arc = load_stack_config().controller.arc
    return arc.output_lower[3], arc.output_upper[3]


def _yaw_at_clip(client: _Client, bounds: tuple[float, float]) -> bool:
    """Return whether the controller's yaw command sits on one of its `bounds`."""
    ds = client.value('delta_sigma')
    return ds >= bounds[1] * CLIP_FRACTION or ds <= bounds[0] * CLIP_FRACTION


def _yaw_diagnosis(clipped: list[bool], seed: int) -> str:
    """Explain a hover that never settled because the vehicle has no yaw authority left."""
    if not clipped or sum(clipped) < CLIPPED_SHARE * len(clipped):
        return ''
    return (f'. The yaw command (delta_sigma) sat on its clip in {sum(clipped)} of '
            f'{len(clipped)} checks: the randomized vehicle of seed {seed} has a yaw torque '
            "offset beyond the wing drive's yaw authority and turns on the spot (in the "
            'ROS-free loop too); another --seed flies')


def _mode_name(value: float) -> str:
    from flapping_flight.control import Mode
    try:
        return Mode(int(value)).name
    except ValueError:
        return '?'


def fly(args: argparse.Namespace, cfg: DemoConfig, out: Path) -> Path:
    """Run the graph and the flight; return the bag path."""
    from flapping_flight.control import Mode
    bag = out / BAG_NAME
    cmd = [sys.executable, '-m', 'flapping_flight.cli', 'launch', 'sim', '--record',
           '--bag', str(bag), '--seed', str(args.seed),
           '--mode', 'realtime' if args.realtime else 'lockstep',
           '--set', ('controller_node.controller.reference.sequencer.hover_altitude='
                     f'{cfg.hover_altitude}')]
    if args.domain_id is not None:
        cmd += ['--domain-id', str(args.domain_id)]
    log = open(out / 'launch.log', 'w')
    _say('starting the graph: ' + ' '.join(cmd[3:]))
    from flapping_flight.bringup import child_preexec
    # Its own session (a terminal's Ctrl-C reaches the demo, which stops the graph), and on
    # Linux SIGTERM from the kernel should the demo itself die: no graph outlives it.
    launcher = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True, preexec_fn=child_preexec())
    client = None
    try:
        client = _Client(args.domain_id)
        client.wait_services(cfg.startup_timeout)
        end = time.monotonic() + cfg.startup_timeout
        if args.realtime:
            _wait_keeping_up(client, cfg, end, launcher)
        _say('graph up; waiting for the estimators, then taking off')
        while True:
            ok, message = client.call('takeoff')
            if ok:
                break
            if launcher.poll() is not None:
                raise DemoError(f'the graph exited ({launcher.returncode}); see launch.log')
            if time.monotonic() > end:
                raise DemoError(f'takeoff refused for {cfg.startup_timeout:.0f} s: {message}')
            time.sleep(0.2)
        _say(f'takeoff: {message}')
        _wait(client, cfg, 'takeoff', lambda: client.value('mode') == Mode.HOVER,
              cfg.takeoff_timeout)
        t_hover = client.sim_time
        _wait(client, cfg, 'hover', lambda: client.sim_time - t_hover >= cfg.hover_before_trigger,
              cfg.hover_before_trigger + 5.0)
        # The policy arms only from a stable hover (its own check on the fused estimate);
        # while it refuses, keep hovering and ask again, as a user would.
        t_ask = client.sim_time
        yaw_clipped, yaw_bounds = [], _yaw_bounds()
        while True:
            ok, message = client.call('escape/trigger')
            _say(f'escape/trigger: {message}')
            if ok:
                break
            yaw_clipped.append(_yaw_at_clip(client, yaw_bounds))
            if client.sim_time - t_ask > cfg.trigger_timeout:
                raise DemoError(f'escape refused for {cfg.trigger_timeout:.1f} s of sim time: '
                                f'{message}' + _yaw_diagnosis(yaw_clipped, args.seed))
            t_retry = client.sim_time
            _wait(client, cfg, 'hover before the trigger',
                  lambda: client.sim_time - t_retry >= cfg.trigger_retry, cfg.trigger_retry + 5.0)
        t0 = client.sim_time
        _wait(client, cfg, 'escape', lambda: client.value('maneuver') == 0.0
              and client.sim_time - t0 > 0.1, cfg.escape_timeout)
        t_new = client.sim_time
        _say(f'escape done after {t_new - t0:.2f} s; hovering at the new point')
        _wait(client, cfg, 'hover after the escape',
              lambda: client.sim_time - t_new >= cfg.hover_after_escape,
              cfg.hover_after_escape + 5.0)
        ok, message = client.call('land')
        _say(f'land: {message}')
        _wait(client, cfg, 'landing', lambda: client.value('mode') == Mode.IDLE,
              cfg.land_timeout)
        _say(f'landed, motors off at t={client.sim_time:.2f} s')
    finally:
        if client is not None:
            client.close()
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGINT)
            try:
                launcher.wait(timeout=cfg.shutdown_timeout)
            except subprocess.TimeoutExpired:
                os.killpg(launcher.pid, signal.SIGKILL)
                launcher.wait()
        log.close()
    _say(f'graph stopped (launcher exit {launcher.returncode})')
    return bag


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the ``demo`` options."""
    parser.add_argument('--realtime', action='store_true',
                        help='pace the plant to the wall clock instead of lockstep')
    parser.add_argument('--seed', type=int, default=0, help='seed of the simulated run')
    parser.add_argument('--out', type=Path, default=None,
                        help='output folder (default bags/demo_<date-time>)')
    parser.add_argument('--skip-analysis', action='store_true', help='do not analyse the bag')
    parser.add_argument('--domain-id', type=int, default=None, help='ROS_DOMAIN_ID to use')
    parser.add_argument('--config', default=DEMO_FILE, help='demo parameter file')


def run(args: argparse.Namespace) -> int:
    """Run the demo; 0 on success, 1 when a phase failed."""
    cfg = load_demo_config(args.config)
    stamp = datetime.datetime.now().strftime('%Y_%m_%d-%H_%M_%S')
    out = args.out if args.out is not None else Path('bags') / f'demo_{stamp}'
    if (out / BAG_NAME).exists():
        # The recorder refuses to overwrite a bag; the analysis would then report the old one.
        sys.stderr.write(f'demo: --out {out}: it already holds a demo bag ({out / BAG_NAME}); '
                         'give another folder or remove that one\n')
        return 2
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.monotonic()
    try:
        bag = fly(args, cfg, out)
        if not bag.is_file():
            raise DemoError(f'the recorder wrote no bag at {bag} (see {out / "launch.log"})')
    except DemoError as exc:
        _say(f'FAILED: {exc}')
        if args.realtime:
            _say('real time needs the whole graph to keep up with the wall clock on this '
                 'machine; bench/graph.py prints realtime_missed_ticks_pct (lockstep, the '
                 'default, has no such limit)')
        return 1
    _say(f'bag: {bag}')
    if not args.skip_analysis:
        from flapping_flight.bag.analysis import analyze_bag, write_outputs
        analysis = analyze_bag(bag)
        written = write_outputs(analysis, out / 'analysis')
        sys.stdout.write(analysis.text() + '\n')
        _say('report: ' + str(next(p for p in written if p.name == 'report.md')))
        _say('plots: ' + ', '.join(str(p) for p in written if p.suffix == '.png'))
    _say(f'done in {time.monotonic() - wall0:.0f} s wall')
    return 0
