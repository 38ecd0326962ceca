"""sim_node: the 10 kHz MuJoCo plant as a ROS 2 node, in lockstep or real time.

Publishes /clock, imu/data_raw and imu/mag (1 kHz), mocap/pose (200 Hz, stamped at capture and
delivered 25 ms late), sim/ground_truth (500 Hz), sim/wing_state (decimated) and /diagnostics;
subscribes wingbeat_cmd; serves sim/reset.

Lockstep (default): after integrating tick k the node publishes its sensor samples and /clock,
then integrates the next tick only when the command answering the right data has arrived. The
command carries the stamp of the data it answers; with ``node.pipeline`` the command applied
during tick k answers the data up to t_(k-1), so the plant integrates while the stack computes
(as the authors' simulator and a real onboard loop do: the observation is one period old).
`sim_node.lockstep.ClosedLoop` runs the same schedule without ROS. When no command comes within
``node.command_timeout`` wall seconds the node logs it and runs on in real time with the
``node.command_loss`` policy until commands return.

Real time: ticks are paced to the wall clock and apply, on the same pipelined schedule, the
command answering the data they need, or the newest older one when that has not come (a late
tick); a command older than ``node.realtime_stale`` counts as lost. When the node falls more
than ``node.realtime_max_lag`` behind (its process stalled), the plant slips (counted in
``slips``, the wall seconds it let pass in ``slipped``) rather than integrating a burst of
ticks no command could answer. The pacing runs in the executor's own thread
(`flapping_flight.nodes.runner` waits for messages until the next tick is due, takes what has
come, then calls `SimNode.run_due`): with a pacing thread beside the executor the two fought
for the GIL, and the command callback waited behind the plant's integration (measured: the sim
received commands a median 1.0 ms, p90 2.7 ms after it had published the data they answer, and
8-30 % of the ticks were late). Every callback and every tick runs in that one thread, so the
node holds no lock.
"""

from __future__ import annotations

from dataclasses import dataclass
import time
from typing import Any

from flapping_flight.config import load_params, spec
from flapping_flight.interfaces import (CLOCK_TOPIC, DIAGNOSTICS, GROUND_TRUTH, IMU_RAW, MAG,
                                        MOCAP_POSE, qos_profile, SIM_RESET, WING_STATE,
                                        WINGBEAT_CMD)
from flapping_flight.nodes import convert, wire
from flapping_flight.nodes.diagnostics import diagnostic_array, ERROR, OK, WARN
from flapping_flight.nodes.params import ConfigParameters
from flapping_flight.nodes.runner import run_node
from flapping_flight.realtime import StealMeter
import numpy as np
from rclpy.node import Node

from ..plant import Plant, PlantInputError, SimulationDiverged, warm_up
from ..plant.config import (PlantConfig, RandomizationConfig, SensorConfig, SimConfig,
                            VehicleConfig)
from ..plant.physics import COL


@dataclass(frozen=True, slots=True)
class SimNodeConfig:
    """Settings of the sim_node process (params/sim.yaml `sim_node.node`)."""

    mode: str = spec('', 'lockstep or realtime', choices=('lockstep', 'realtime'))
    pipeline: bool = spec('', 'lockstep pipelined by one tick')
    seed: int = spec('-', 'seed of the run', lo=0)
    randomize: bool = spec('', 'dynamics randomization at reset')
    sensor_noise: bool = spec('', 'sensor noise and biases')
    start_delay: float = spec('s', 'wall wait after the controller appears', lo=0.0)
    command_timeout: float = spec('s', 'lockstep wait for a command (wall)', lo=0.01)
    lockstep_max_rtf: float = spec('-', 'lockstep: at most this many sim s per wall s (0: no '
                                   'limit)', lo=0.0)
    realtime_max_lag: float = spec('s', 'realtime: a plant this far behind the wall clock slips '
                                   '(pauses sim time) instead of catching up', lo=0.0)
    schema_version: int = spec('-', 'layout version of sim_node.yaml', lo=1, hi=1)
    command_loss: str = spec('', 'plant input when commands stop',
                             choices=('hold', 'motors_off'))
    realtime_stale: float = spec('s', 'realtime: newest command older than this is lost',
                                 lo=0.0)
    wing_state_substeps: int = spec('substeps', 'sim/wing_state decimation', lo=1)
    diagnostics_period: float = spec('s', 'sim-time period of /diagnostics', lo=0.01)
    await_recorder: str = spec('', 'the plant starts once this node subscribes imu/data_raw '
                               'and wingbeat_cmd (empty: no wait)')
    recorder_wait: float = spec('s', 'wall wait for await_recorder, then start without it',
                                lo=0.0)
    recorder_settle: float = spec('s', 'wall wait after await_recorder subscribes, for the '
                                  'publishers of other processes to match it', lo=0.0)


#: Real time: received commands kept, in ticks behind the newest (the stale rule is far shorter).
REALTIME_KEPT = 64


class _Stopped(Exception):
    """The plant stopped for good (the error is logged); unwinds the current callback."""


class SimNode(Node):
    """The plant behind the graph's sensor and command topics."""

    def __init__(self) -> None:
        super().__init__('sim_node')
        vparams = load_params('vehicle.yaml')
        sparams = load_params('sim.yaml', node='sim_node')
        # Pacing settings that do not change the simulation live in sim_node.yaml.
        sparams['node'] = {**sparams['node'],
                           **load_params('sim_node.yaml', node='sim_node')['node']}
        self._vehicle = ConfigParameters(self, 'vehicle', VehicleConfig, vparams['vehicle'])
        self._sim = ConfigParameters(self, 'sim', SimConfig, sparams['sim'])
        self._sensors = ConfigParameters(self, 'sensors', SensorConfig, sparams['sensors'])
        self._random = ConfigParameters(self, 'randomization', RandomizationConfig,
                                        sparams['randomization'])
        self._node = ConfigParameters(self, 'node', SimNodeConfig, sparams['node'])
        cfg = self._node.value
        self.plant_cfg = PlantConfig(self._vehicle.value, self._sim.value, self._sensors.value,
                                     self._random.value)
        self.plant = Plant(self.plant_cfg, seed=cfg.seed, randomize=cfg.randomize,
                           sensor_noise=cfg.sensor_noise)
        warm_up(self.plant_cfg)     # before the runner freezes the startup objects
        self.period = self.plant.n_sub * self.plant.dt
        self._pubs = {t.name: self.create_publisher(t.msg_type, t.name, qos_profile(t.qos))
                      for t in (CLOCK_TOPIC, IMU_RAW, MAG, MOCAP_POSE, GROUND_TRUTH, WING_STATE,
                                DIAGNOSTICS)}
        self.create_subscription(WINGBEAT_CMD.msg_type, WINGBEAT_CMD.name, self._on_command,
                                 qos_profile(WINGBEAT_CMD.qos), raw=True)
        self.create_service(SIM_RESET.srv_type, SIM_RESET.name, self._on_reset)
        self.exit_code = 0
        self._time_offset = 0.0
        self._reset_plant(cfg.seed)
        self._started = False
        self._seen_controller = None
        self._recorder_seen = None
        self._stopped = False       # the plant failed: no more ticks
        self._pacing = False        # ticks paced to the wall clock (realtime, or commands lost)
        self._next_due = 0.0        # time.monotonic() at which the next paced tick is due
        self._diag_wall = time.monotonic()
        self._diag_sim = 0.0
        self._steal = StealMeter()
        self._next_diag = 0.0
        self._wall = self.create_timer(0.05, self._watchdog)
        self.get_logger().info(
            f'{cfg.mode} plant ready: {self.plant.n_sub} substeps of {self.plant.dt * 1e3:g} ms '
            f'per {self.period * 1e3:g} ms tick, seed {cfg.seed}, randomize {cfg.randomize}')

    # ----------------------------------------------------------------- state and reset
    def _reset_plant(self, seed: int | None) -> None:
        self.state = self.plant.reset(seed=seed)
        self.tick = 0
        # Lockstep: stamp tick -> command; real time: stamp tick -> (command, stamp).
        self.commands: dict[int, Any] = {}
        self.last_cmd = np.zeros(4)
        self.counters = {'ticks': 0, 'rejected_commands': 0, 'timeouts': 0, 'late_commands': 0,
                         'lost_ticks': 0, 'slips': 0, 'slipped': 0.0}
        self.command_lost = False
        self._wait_since = time.monotonic()
        self._pace_origin = (time.monotonic(), self.plant.t)

    def _on_reset(self, request, response):  # noqa: ARG002 - Trigger has an empty request
        self._time_offset += self.plant.t
        self._reset_plant(None)
        response.success = True
        response.message = f'plant reset on the ground at sim time {self._time_offset:.3f} s'
        self.get_logger().info(response.message)
        if self._node.value.mode == 'lockstep' and self._started:
            self._advance_safely()
        return response

    # ------------------------------------------------------------------------ commands
    def _on_command(self, buf: bytes) -> None:
        try:
            cmd, stamp = wire.command_fields(buf)
        except convert.MalformedCommand as exc:
            self.counters['rejected_commands'] += 1
            self.get_logger().warn(f'rejected {WINGBEAT_CMD.name}: {exc}; holding the last '
                                   f'safe command', throttle_duration_sec=1.0)
            return
        tick = int(round((stamp - self._time_offset) / self.period))
        if self._node.value.mode == 'realtime':
            commands = self.commands
            commands[tick] = (cmd, stamp)
            # Oldest first (insertion order): drop what fell out of the kept window.
            oldest = next(iter(commands))
            while oldest < tick - REALTIME_KEPT:
                del commands[oldest]
                oldest = next(iter(commands))
            return
        self.commands[tick] = cmd
        if self.command_lost:
            self.get_logger().info(f'{WINGBEAT_CMD.name} is back: lockstep resumes')
            self.command_lost = False
            self._pacing = False
        if self._started:
            self._advance_safely()

    def _advance_safely(self) -> None:
        try:
            self._advance()
        except _Stopped:
            pass

    def _needed_stamp_tick(self, n: int) -> int:
        """Return the data tick (stamp index) whose answer drives tick n."""
        return n - 1 if self._node.value.pipeline else n

    # ------------------------------------------------------------------------ stepping
    def _advance(self) -> None:
        """Integrate as many lockstep ticks as the received commands allow."""
        while not self.command_lost:
            need = self._needed_stamp_tick(self.tick)
            if need <= 0:
                cmd = np.zeros(4)
            elif need in self.commands:
                cmd = self.commands.pop(need)
                for old in [k for k in self.commands if k < need]:
                    del self.commands[old]
            else:
                return
            self._integrate(cmd)
            self._wait_since = time.monotonic()
            self._pace()

    def _pace(self) -> None:
        """Hold lockstep to ``node.lockstep_max_rtf`` (a recorded flight: the bag keeps up)."""
        rtf = self._node.value.lockstep_max_rtf
        if rtf <= 0.0:
            return
        now = time.monotonic()
        due = self._pace_origin[0] + (self.plant.t - self._pace_origin[1]) / rtf
        if due - now > 0.0:
            time.sleep(due - now)
        elif now - due > 0.1:   # far behind (a stall): pace from here, no catch-up burst
            self._pace_origin = (now, self.plant.t)

    def _integrate(self, cmd: np.ndarray) -> None:
        try:
            result = self.plant.step(cmd)
        except (PlantInputError, SimulationDiverged) as exc:
            self.get_logger().fatal(f'plant stopped: {exc}')
            self.exit_code = 3
            self._stopped = True
            import rclpy
            rclpy.try_shutdown(context=self.context)
            raise _Stopped() from exc
        self.last_cmd = cmd
        self.state = result.state
        self.tick += 1
        self.counters['ticks'] += 1
        self._publish(result)

    def _publish(self, result) -> None:
        """Publish tick k's magnetometer and mocap samples, /clock, the IMU samples, then the rest.

        The order is the stack's: position_fusion_node takes the mocap poses published before
        the /clock of a tick as that tick's and runs the tick once that /clock has come, and
        marg_fusion_node closes its tick on the last of the tick's IMU and magnetometer
        samples. So the tick's last IMU sample, published last of what the stack consumes,
        sets the whole tick off the moment it arrives (the IMU-to-command latency of
        bench/graph.py is counted from its publication), while the ground truth and the wing
        state, which only observers read, are still being published.
        """
        off = self._time_offset
        pubs = self._pubs
        for s in result.sensors.mag:
            pubs[MAG.name].publish(wire.mag(_shift(s, off)))
        for s in result.sensors.mocap:
            pubs[MOCAP_POSE.name].publish(wire.pose(_shift_mocap(s, off)))
        state = result.state
        now = state.t + off
        pubs[CLOCK_TOPIC.name].publish(wire.clock(now))
        for s in result.sensors.imu:
            pubs[IMU_RAW.name].publish(wire.imu_raw(_shift(s, off)))
        pubs[GROUND_TRUTH.name].publish(wire.odometry(
            now, state.position, state.quat, state.velocity, state.omega))
        step = self._node.value.wing_state_substeps
        k0 = self.plant.k - self.plant.n_sub
        snap = result.snapshot
        for i in range((-k0) % step, snap.shape[0], step):
            pubs[WING_STATE.name].publish(wire.wing_state(
                (k0 + i) * self.plant.dt + off, snap[i, COL['wing_angles']],
                snap[i, COL['wing_rates']]))
        if now >= self._next_diag:
            self._diagnostics(now)

    def _diagnostics(self, now: float) -> None:
        cfg = self._node.value
        wall = time.monotonic()
        rtf = (now - self._diag_sim) / max(wall - self._diag_wall, 1e-9)
        self._diag_wall, self._diag_sim = wall, now
        self._next_diag = now + cfg.diagnostics_period
        level, message = OK, 'running'
        if self.plant.crashed:
            level, message = ERROR, f'crashed: {self.plant.crash_reason}'
        elif self.command_lost:
            level, message = WARN, f'commands lost: {cfg.command_loss}'
        values = dict(self.counters, mode=cfg.mode, real_time_factor=rtf, sim_time=now,
                      clamped_commands=self.plant.clamped_commands,
                      contact=self.state.contact)
        self._steal.report(values)     # the hypervisor's share since the last report
        self._pubs[DIAGNOSTICS.name].publish(diagnostic_array(
            convert.to_stamp(now), 'sim_node', level, message, values))

    # ---------------------------------------------------------------- start, watchdog
    def _recorder_ready(self, cfg: SimNodeConfig, waited: float) -> bool:
        """Return whether the plant may start as far as the recorder is concerned.

        Recorded, the bag must hold the flight from its first tick. A recorder that yields the
        CPU (nice 10) while the plant and the stack load discovered one of the two processes'
        topics up to 2.4 s late (measured), and that much of them was missing from the bag. It
        subscribes the topics of a process it discovers in one pass, so its subscriptions to
        imu/data_raw (this node's) and wingbeat_cmd (the controller's) mean both are recorded
        (not /clock: a recorder on sim time subscribes it for its clock from the start). This
        node seeing the recorder's wingbeat_cmd subscription does not mean the controller's
        publisher has matched it (a fresh-clone run lost the first 8 commands, 16 ms of sim time,
        that way): the plant waits `recorder_settle` more. Given up after `recorder_wait`, with
        a warning (a recorder told to leave either out).
        """
        if not cfg.await_recorder:
            return True
        if self._recorder_seen is None and all(
                any(info.node_name == cfg.await_recorder
                    for info in self.get_subscriptions_info_by_topic(topic))
                for topic in (IMU_RAW.name, WINGBEAT_CMD.name)):
            self._recorder_seen = time.monotonic()
        if self._recorder_seen is not None:
            return time.monotonic() - self._recorder_seen >= cfg.recorder_settle
        if waited < cfg.recorder_wait:
            return False
        self.get_logger().warning(
            f'{cfg.await_recorder} has not subscribed {IMU_RAW.name} and '
            f'{WINGBEAT_CMD.name} after {cfg.recorder_wait:g} s (node.recorder_wait): starting '
            f'the plant without waiting for it')
        return True

    def _watchdog(self) -> None:
        cfg = self._node.value
        if not self._started:
            # Start once the controller publishes commands and the sensor topics are matched
            # by their consumers (a loaded machine discovers slowly; ticks published before the
            # fusion nodes match would be lost and lockstep would stall at once).
            if self.count_publishers(WINGBEAT_CMD.name) == 0 or any(
                    self._pubs[t.name].get_subscription_count() == 0
                    for t in (IMU_RAW, MAG, MOCAP_POSE)):
                return
            if self._seen_controller is None:
                self._seen_controller = time.monotonic()
            waited = time.monotonic() - self._seen_controller
            if waited < cfg.start_delay or not self._recorder_ready(cfg, waited):
                return
            self._started = True
            self.get_logger().info('controller seen: starting the plant')
            if cfg.mode == 'realtime':
                self._start_pacing()
            else:
                self._advance_safely()
            return
        if cfg.mode != 'lockstep' or self.command_lost:
            return
        if time.monotonic() - self._wait_since > cfg.command_timeout:
            self.counters['timeouts'] += 1
            self.command_lost = True
            waiting_for = self._needed_stamp_tick(self.tick) * self.period
            self.get_logger().error(
                f'no {WINGBEAT_CMD.name} answering t={waiting_for:.3f} s within '
                f'{cfg.command_timeout} s: running on in real time with {cfg.command_loss} '
                f'until commands return')
            self._start_pacing()

    def _realtime_command(self) -> tuple[np.ndarray, float, bool]:
        """Return (command, its stamp, late) for the next real-time tick (-1 stamp: none yet).

        The schedule is lockstep's: tick n applies the command answering the data of tick
        ``_needed_stamp_tick(n)``, never a fresher one (a fast stack must not shorten the
        pipelined delay the controller and the policy were built for); when that one has not
        come, the newest older one, and the tick counts as late.
        """
        need = self._needed_stamp_tick(self.tick)
        if need in self.commands:   # the usual case: the scheduled answer has come
            cmd, stamp = self.commands[need]
            return cmd, stamp, False
        usable = [k for k in self.commands if k < need]
        if not usable:
            return self.last_cmd, -1.0, False
        cmd, stamp = self.commands[max(usable)]
        return cmd, stamp, True

    def _loss_command(self) -> np.ndarray:
        return self.last_cmd.copy() if self._node.value.command_loss == 'hold' else np.zeros(4)

    def _start_pacing(self) -> None:
        self._pacing = True
        self._next_due = time.monotonic()

    def next_due(self) -> float | None:
        """Return the time.monotonic() at which `run_due` must run next (None: not pacing)."""
        return self._next_due if self._pacing and not self._stopped else None

    def run_due(self) -> None:
        """Integrate one tick paced to the wall clock (realtime, or lockstep with commands lost).

        The runner calls it once `next_due` has passed, after taking the messages that have
        come by then.
        """
        cfg = self._node.value
        start = time.monotonic()
        if start - self._next_due > cfg.realtime_max_lag:
            # This process fell behind (a stall of its own, not of the stack): slip, as a
            # simulator below real time does, rather than integrate a burst of ticks that no
            # command can answer yet. The schedule restarts from this tick, so the next ones
            # leave the stack its whole period again.
            self.counters['slips'] += 1
            self.counters['slipped'] += start - self._next_due
            self._next_due = start
        if cfg.mode == 'lockstep' and not self.command_lost:
            self._pacing = False
            self._wait_since = time.monotonic()
            return
        if cfg.mode == 'lockstep':
            cmd = self._loss_command()
            self.counters['lost_ticks'] += 1
        else:
            cmd, stamp, late = self._realtime_command()
            now = self.plant.t + self._time_offset
            if stamp < 0.0 or now - stamp > cfg.realtime_stale:
                cmd = self._loss_command() if stamp >= 0.0 else np.zeros(4)
                if stamp >= 0.0:
                    self.counters['lost_ticks'] += 1
            elif late:
                self.counters['late_commands'] += 1
        try:
            self._integrate(cmd)
        except _Stopped:
            self._pacing = False
            return
        self._next_due += self.period

    def close(self) -> None:
        """Stop pacing."""
        self._stopped = True
        self._pacing = False


def _shift(sample, offset: float):
    if offset == 0.0:
        return sample
    return type(sample)(sample.t + offset, *[getattr(sample, f) for f in sample.__slots__[1:]])


def _shift_mocap(sample, offset: float):
    if offset == 0.0:
        return sample
    return type(sample)(sample.t_capture + offset, sample.t_arrival + offset, sample.position,
                        sample.quat)


def main(args: list[str] | None = None) -> int:
    """Run sim_node."""
    return run_node(SimNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
