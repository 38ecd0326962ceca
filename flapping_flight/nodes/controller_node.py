"""controller_node: the 500 Hz supervisor and ARC, one command per odom message.

Subscribes odom (marg_fusion_node -> position_fusion_node), policy/residual, setpoint and
setpoint/jump;
publishes wingbeat_cmd, controller/state and /diagnostics; serves ``takeoff``, ``land``,
``track`` (std_srvs/Trigger) and ``maneuver`` (std_srvs/SetBool).

Each odom message stamped t is one tick: the node calls `FlightStack.control_step` (t, the
`convert.estimate_fields` estimate, the residual) on a controller-only part of the stack and
publishes the command stamped t (`convert.command_msg`: the stamp is the time of the data it
answers, which the plant side matches on), the telemetry labelled by
`flapping_flight.control.TELEMETRY_LABELS` every ``node.telemetry_decimation`` ticks, every
supervisor mode change (`Supervisor.pop_events`) as a log line with its reason, and
/diagnostics every ``node.diagnostics_period`` seconds of tick time.

Requests act between ticks at the time of the last tick t, as `Supervisor` calls made after the
ROS-free loop's step at t; the replies carry the supervisor's message and that time:

* ``takeoff``: climb to the configured hover altitude and hover until ``land``;
* ``land``: land below the current x, y (from TAKEOFF, HOVER or TRACK);
* ``track``: fly the figure-8 of ``controller.reference.figure8`` (amplitudes, period, laps,
  ramp) around the current hover reference (its centre, altitude and heading replace the
  configured ones, so the reference starts where it is); back to HOVER at the end;
* ``setpoint`` (geometry_msgs/PoseStamped, frame ``world`` or empty): move the hover point and
  heading (yaw of the orientation); accepted in HOVER only (logged either way).
* ``setpoint/jump`` (same message and checks): the same move as a step, the hover reference put
  at rest at the new point at once (`Supervisor.set_setpoint`, then the sequencer's waypoint
  filter reset there), as the escape environment's trigger does with ``task.setpoint: jump``
  (`policy.env.trigger`). The policy node publishes it right after its ``maneuver`` arming
  reply and before its first residual; in lockstep the controller is then waiting for that
  residual, and this subscription is taken before policy/residual's, so the jump lands on the
  arming tick as in the environment.

Maneuver and policy residual: the policy node arms the residual input by calling ``maneuver``
with ``data: true`` (in HOVER or TRACK) when its maneuver starts, and ``data: false`` when it
ends. Arming calls `Supervisor.set_maneuver` (the tilt limit is suspended as configured) and
records the last tick time t_a. From then on the tick at t uses the newest residual stamped in
[t_a, t - period] (`ResidualInbox`): the residual the policy computed from the previous tick's
estimate, the first one from the estimate at t_a (the policy knows t_a from the reply), as
`sim_node.lockstep.ClosedLoop` and the training environment schedule it (the ARC drops one
older than ``controller.arc.residual.max_age``). When that residual has not arrived, the node
waits up to ``node.residual_wait`` wall seconds for it (lockstep; 0 never waits), then goes on
without it and counts the timeout. The maneuver ends (disarmed, logged) on ``data: false``,
when the supervisor ends it (land, takeoff, blind landing), or when no residual has come for
longer than ``max_age`` (the policy died; no wait then). Residuals received while disarmed are
ignored. An explicit arming, rather than "a residual stream is active", makes the first
residual of a maneuver as certain as the others (the controller knows to wait for it) and
costs no timeout when the policy stops.

Parameters: ``controller.*`` (stack.yaml ``controller_node.controller``, cross-checked as
`flapping_flight.control.params.validate` does; ``controller.arc.gravity`` defaults to sim.yaml
``sim.gravity``) and ``node.*`` (stack_nodes.yaml). ``controller.*`` changes are accepted only in
IDLE (a fresh supervisor is built); in any other mode they are rejected with the reason.
"""

from __future__ import annotations

from collections import deque
from dataclasses import replace
import time
from typing import Any

from flapping_flight.config import ConfigError
from flapping_flight.control import (ControllerParams, Estimate, Mode, Residual, Supervisor,
                                     TELEMETRY_LABELS)
from flapping_flight.control.params import NODE as CONTROLLER_NODE, validate
from flapping_flight.estimation.load import load_gravity
from flapping_flight.interfaces import (CONTROLLER_STATE, DIAGNOSTICS, LAND, MANEUVER, ODOM,
                                        POLICY_RESIDUAL, qos_overriding, qos_profile, SETPOINT,
                                        SETPOINT_JUMP, TAKEOFF, TRACK, WINGBEAT_CMD, WORLD_FRAME)
from flapping_flight.nodes import convert, wire
from flapping_flight.nodes.diagnostics import after_tick, diagnostic_array, ERROR, OK, WARN
from flapping_flight.nodes.params import (ConfigParameters, ParameterFileError,
                                          params_files_from_argv)
from flapping_flight.nodes.runner import run_node
from flapping_flight.nodes.stack_nodes import (check_overrides, ControllerNodeConfig, NODE_KEY,
                                               node_settings, Periodic, ResidualInbox,
                                               stack_part, stack_section)
from flapping_flight.reference import Figure8
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

CONTROLLER_KEY = 'controller'


class _ControllerParameters(ConfigParameters):
    """The ``controller`` section, also cross-checked (`validate`) on build and on update."""

    def _build(self, flat: dict[str, Any]) -> Any:
        value = super()._build(flat)
        validate(value, ', '.join(params_files_from_argv()) or
                 f'parameters of {self.node.get_name()}')
        return value


def _defaults() -> dict[str, Any]:
    section = stack_section(CONTROLLER_NODE, CONTROLLER_KEY)
    try:
        gravity = load_gravity()
    except (ConfigError, FileNotFoundError) as exc:
        raise ParameterFileError(f'{CONTROLLER_NODE}: {exc}') from exc
    if not isinstance(section.get('arc'), dict):
        raise ParameterFileError(f'{CONTROLLER_NODE}: stack.yaml: key '
                                 f'{CONTROLLER_NODE}.ros__parameters.controller.arc: missing')
    return {**section, 'arc': {**section['arc'], 'gravity': gravity}}


class ControllerNode(Node):
    """Supervisor + ARC between odom and wingbeat_cmd."""

    def __init__(self) -> None:
        super().__init__(CONTROLLER_NODE)
        self._params = _ControllerParameters(self, CONTROLLER_KEY, ControllerParams,
                                             _defaults(), on_change=self._on_params_change)
        self._node = ConfigParameters(self, NODE_KEY, ControllerNodeConfig,
                                      node_settings(CONTROLLER_NODE),
                                      on_change=self._on_node_change)
        check_overrides(self, (CONTROLLER_KEY, NODE_KEY))
        params = self._params.value
        self.stack = stack_part(controller=params)
        self.period = params.supervisor.nominal_dt
        self.inbox = ResidualInbox(self.period, params.arc.residual.max_age)
        self.add_on_set_parameters_callback(self._guard_params)
        self.t: float | None = None
        self._queue: deque[Estimate] = deque()
        self._waiting_t: float | None = None
        self._expired_t: float | None = None
        self._wait_start = 0.0
        self._wait_timer = None
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._make_wait_timer(self._node.value.residual_wait)
        self._diag = Periodic(self._node.value.diagnostics_period)
        self.counters = {'ticks': 0, 'stale_odom': 0, 'rejected_residuals': 0,
                         'residual_timeouts': 0, 'rejected_setpoints': 0}
        self._pub_cmd = self.create_publisher(WINGBEAT_CMD.msg_type, WINGBEAT_CMD.name,
                                              qos_profile(WINGBEAT_CMD.qos))
        self._pub_state = self.create_publisher(CONTROLLER_STATE.msg_type, CONTROLLER_STATE.name,
                                                qos_profile(CONTROLLER_STATE.qos))
        self._pub_diag = self.create_publisher(DIAGNOSTICS.msg_type, DIAGNOSTICS.name,
                                               qos_profile(DIAGNOSTICS.qos))
        # Created before policy/residual's: a ready jump is taken before a ready residual.
        self.create_subscription(SETPOINT_JUMP.msg_type, SETPOINT_JUMP.name,
                                 self._on_setpoint_jump, qos_profile(SETPOINT_JUMP.qos))
        # Raw: the hot path decodes and encodes its CDR itself (`wire`).
        self.create_subscription(POLICY_RESIDUAL.msg_type, POLICY_RESIDUAL.name,
                                 self._on_residual, qos_profile(POLICY_RESIDUAL.qos), raw=True)
        self.create_subscription(ODOM.msg_type, ODOM.name, self._on_odom, qos_profile(ODOM.qos),
                                 raw=True, qos_overriding_options=qos_overriding())
        self.create_subscription(SETPOINT.msg_type, SETPOINT.name, self._on_setpoint,
                                 qos_profile(SETPOINT.qos))
        self.create_service(TAKEOFF.srv_type, TAKEOFF.name, self._on_takeoff)
        self.create_service(LAND.srv_type, LAND.name, self._on_land)
        self.create_service(TRACK.srv_type, TRACK.name, self._on_track)
        self.create_service(MANEUVER.srv_type, MANEUVER.name, self._on_maneuver)
        self.get_logger().info(f'controller ready: {self.period * 1e3:g} ms ticks, mode '
                               f'{self.supervisor.mode.name}')

    @property
    def supervisor(self) -> Supervisor:
        """The mode logic, references and failsafes around the ARC."""
        return self.stack.supervisor

    # ------------------------------------------------------------------ parameters
    def _guard_params(self, params: list) -> Any:
        from rcl_interfaces.msg import SetParametersResult
        names = [p.name for p in params if p.name.startswith(CONTROLLER_KEY + '.')]
        mode = self.supervisor.mode
        if names and mode != Mode.IDLE:
            return SetParametersResult(
                successful=False, reason=f'{names[0]}: controller parameters change only in '
                                         f'IDLE (mode {mode.name})')
        return SetParametersResult(successful=True)

    def _on_params_change(self, params: ControllerParams) -> None:
        self.stack.supervisor = Supervisor(params)
        self.period = params.supervisor.nominal_dt
        self.inbox = ResidualInbox(self.period, params.arc.residual.max_age)
        self.get_logger().info('controller parameters changed: supervisor rebuilt (IDLE)')

    def _on_node_change(self, cfg: ControllerNodeConfig) -> None:
        self._diag = Periodic(cfg.diagnostics_period)
        self._make_wait_timer(cfg.residual_wait)

    def _make_wait_timer(self, wait: float) -> None:
        if self._wait_timer is not None:
            self.destroy_timer(self._wait_timer)
            self._wait_timer = None
        if wait > 0.0:
            self._wait_timer = self.create_timer(wait, self._on_wait_timer, clock=self._steady)
            self._wait_timer.cancel()
        if self._waiting_t is not None:
            self._expired_t = self._waiting_t
            self._stop_wait()
            self._drain()

    # --------------------------------------------------------------------- ticks
    def _on_odom(self, buf: bytes) -> None:
        est = wire.estimate_fields(buf)
        newest = self._queue[-1].t if self._queue else self.t
        if newest is not None and not est.t > newest:
            self.counters['stale_odom'] += 1
            self.get_logger().warn(f'{ODOM.name} at t={est.t:.6f} s is not after the previous '
                                   f'tick ({newest:.6f} s): dropped', throttle_duration_sec=1.0)
            return
        self._queue.append(est)
        self._drain()

    def _drain(self) -> None:
        """Run the queued ticks in order; stop at one waiting for its residual."""
        while self._queue:
            est = self._queue[0]
            if (self._wait_timer is not None and est.t != self._expired_t
                    and self.inbox.waiting(est.t)):
                if self._waiting_t != est.t:
                    self._waiting_t = est.t
                    self._wait_start = time.monotonic()
                    self._wait_timer.reset()
                return
            self._queue.popleft()
            self._stop_wait()
            self._tick(est)

    def _stop_wait(self) -> None:
        # The timer runs only while a tick waits (an rcl call a tick saved otherwise).
        if self._waiting_t is not None and self._wait_timer is not None:
            self._wait_timer.cancel()
        self._waiting_t = None

    def _on_wait_timer(self) -> None:
        if self._waiting_t is None:
            self._wait_timer.cancel()
            return
        self.counters['residual_timeouts'] += 1
        self.get_logger().warn(
            f'no {POLICY_RESIDUAL.name} stamped {self.inbox.wanted_ns(self._waiting_t) * 1e-9:.6f}'
            f' s within {self._node.value.residual_wait} s: tick {self._waiting_t:.6f} s goes on '
            f'without it', throttle_duration_sec=1.0)
        self._expired_t = self._waiting_t
        self._stop_wait()
        self._drain()

    def _tick(self, est: Estimate) -> None:
        t = est.t
        if self.inbox.armed and self.inbox.lost(t):
            self._disarm(t, f'no {POLICY_RESIDUAL.name} for more than '
                            f'{self.inbox.max_age_ns * 1e-9:g} s (policy lost)')
        residual = self.inbox.pick(t)
        command, telemetry = self.stack.control_step(t, est, residual)
        self.t = t
        self._pub_cmd.publish(wire.command(command, t))
        n = self.counters['ticks']
        self.counters['ticks'] = n + 1
        if n % self._node.value.telemetry_decimation == 0:
            self._pub_state.publish(wire.labelled_array(telemetry, TELEMETRY_LABELS))
        self._after_request()
        if self._diag.due(t):
            after_tick(self, self._diagnostics, t)

    def _after_request(self) -> None:
        """Log the supervisor's mode changes; end the maneuver when the supervisor ended it."""
        log = self.get_logger()
        for e in self.supervisor.pop_events():
            text = f'mode {e.mode.name} at t={e.t:.3f} s: {e.reason}'
            if e.mode == Mode.FAILSAFE:
                log.error(text)
            elif e.mode == Mode.EMERGENCY_LAND:
                log.warn(text)
            else:
                log.info(text)
        if self.inbox.armed and not self.supervisor.maneuver:
            self._disarm(self.t, f'the supervisor ended it (mode {self.supervisor.mode.name})')

    def _disarm(self, t: float | None, why: str) -> None:
        self.inbox.disarm()
        self.supervisor.set_maneuver(False)
        when = 'before the first tick' if t is None else f'at t={t:.3f} s'
        self.get_logger().warn(f'maneuver ended {when}: {why}')

    # ------------------------------------------------------------------ residuals
    def _on_residual(self, buf: bytes) -> None:
        try:
            values, stamp = wire.command_fields(buf)
        except convert.MalformedCommand as exc:
            self.counters['rejected_residuals'] += 1
            self.get_logger().warn(f'rejected {POLICY_RESIDUAL.name}: {exc}',
                                   throttle_duration_sec=1.0)
            return
        self.inbox.add(Residual(stamp, tuple(float(v) for v in values)))
        if self._waiting_t is not None and not self.inbox.waiting(self._waiting_t):
            self._drain()

    # ------------------------------------------------------------------- requests
    def _reply(self, response: Any, result: tuple[bool, str]) -> Any:
        ok, message = result
        response.success = bool(ok)
        response.message = message if self.t is None else f'{message} (t={self.t:.9f} s)'
        # One call site per severity: rclpy refuses a severity change at one site.
        if ok:
            self.get_logger().info(f'request: {response.message}')
        else:
            self.get_logger().warn(f'request refused: {response.message}')
        self._after_request()
        return response

    def _no_tick(self) -> tuple[bool, str]:
        return False, f'no state estimate yet (no {ODOM.name} received)'

    def _on_takeoff(self, request, response):  # noqa: ARG002 - Trigger has an empty request
        result = self._no_tick() if self.t is None else self.supervisor.takeoff(self.t)
        return self._reply(response, result)

    def _on_land(self, request, response):  # noqa: ARG002
        result = self._no_tick() if self.t is None else self.supervisor.land(self.t)
        return self._reply(response, result)

    def _on_track(self, request, response):  # noqa: ARG002
        sup = self.supervisor
        if self.t is None:
            return self._reply(response, self._no_tick())
        if sup.mode != Mode.HOVER:
            return self._reply(response, (False, f'the figure-8 starts from HOVER (mode '
                                                 f'{sup.mode.name})'))
        ref = sup.sequencer.filter.last
        cfg = replace(self._params.value.reference.figure8,
                      center=(ref.position[0], ref.position[1]), altitude=ref.position[2],
                      yaw=ref.yaw)
        return self._reply(response, sup.track(self.t, Figure8(cfg, self.t)))

    def _on_maneuver(self, request, response):
        sup = self.supervisor
        if self.t is None:
            return self._reply(response, self._no_tick())
        if not request.data:
            if self.inbox.armed:
                self.inbox.disarm()
                sup.set_maneuver(False)
                return self._reply(response, (True, 'maneuver ended: residual input disarmed'))
            return self._reply(response, (True, 'no maneuver armed'))
        if sup.mode not in (Mode.HOVER, Mode.TRACK):
            return self._reply(response, (False, f'a maneuver starts from HOVER or TRACK '
                                                 f'(mode {sup.mode.name})'))
        self.inbox.arm(self.t)
        sup.set_maneuver(True)
        return self._reply(response, (True, 'maneuver armed: residuals stamped at this tick or '
                                            'later are used'))

    def _on_setpoint_jump(self, msg) -> None:
        self._on_setpoint(msg, jump=True)

    def _on_setpoint(self, msg, jump: bool = False) -> None:
        frame, position, yaw = convert.setpoint_fields(msg)
        if frame not in ('', WORLD_FRAME):
            ok, why = False, f'frame {frame!r} is not {WORLD_FRAME!r}'
        elif self.t is None:
            ok, why = self._no_tick()
        else:
            ok, why = self.supervisor.set_setpoint(self.t, position, yaw)
            if ok and jump:
                self.supervisor.sequencer.filter.reset(self.t, position, yaw)
                why = 'jumped'
        kind = 'setpoint jump' if jump else 'setpoint'
        text = (f'{kind} ({position[0]:.3f}, {position[1]:.3f}, {position[2]:.3f}) m, yaw '
                f'{yaw:.3f} rad: {why}' + ('' if self.t is None else f' (t={self.t:.9f} s)'))
        if ok:
            self.get_logger().info(text)
        else:
            self.counters['rejected_setpoints'] += 1
            self.get_logger().warn(text)
        self._after_request()

    # ---------------------------------------------------------------- diagnostics
    def _diagnostics(self, t: float) -> None:
        sup = self.supervisor
        level = {Mode.FAILSAFE: ERROR, Mode.EMERGENCY_LAND: WARN}.get(sup.mode, OK)
        values = dict(self.counters, mode=sup.mode.name, reason=sup.reason,
                      maneuver=sup.maneuver, rejected_ticks=sup.rejected_ticks,
                      nonfinite_inputs=sup.nonfinite_inputs,
                      dropped_residuals=sup.arc.dropped_residuals, sim_time=t)
        values.update({f'residual_{k}': v for k, v in self.inbox.counters.items()})
        self._pub_diag.publish(diagnostic_array(convert.to_stamp(t), CONTROLLER_NODE, level,
                                                f'{sup.mode.name}: {sup.reason}', values))


def main(args: list[str] | None = None) -> int:
    """Run controller_node."""
    return run_node(ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
