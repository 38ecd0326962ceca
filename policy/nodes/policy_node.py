"""policy_node: the escape maneuver's residual policy on the node graph (issue 6).

Loads the trained actor (parameter ``weights``: a run id in ``policy/weights/`` or a folder; ''
takes the newest shipped run), checked by `policy.weights.load_actor` against the running
observation/action spec: a mismatch ends the process with status 2 and a message naming what
differs, and so does a ``weights`` that does not exist. Weights trained on other parameter
files load with a warning when ``allow_params_change`` (else they are refused the same way).
Weights trained with ``policy.*`` overrides (meta.json ``overrides``: another action scaling,
observation scales...) fly with them: the node sets those parameters at start and logs them, as
`policy.weights.config_for_weights` does for ``flapping-flight evaluate``.
With no weights given and none shipped the node runs on and refuses every trigger, naming why.
Torch runs on one thread (`policy.weights.configure_torch`).

Serves ``escape/trigger`` (std_srvs/Trigger): accepted only from the training environment's
converged hover (`policy.hover.HoverMonitor` on the fused estimate, with the controller's mode
and hover point from controller/state), refused otherwise with the reason, and refused while an
escape is in progress. The callback only decides and sends the asynchronous ``maneuver`` true
request; it never waits, and its reply (success = the escape was requested) is sent at once.
The rest is `policy.nodes.session.EscapeSession` (the phases, the safety checks, completion on
the estimate, the timeout, the release), driven by:

* odom: one `EscapeSession.on_odom` per message (inference runs here, never in a service
  callback): while armed, one policy/residual per odom stamped with its stamp;
* controller/state: mode, maneuver flag, reference (labels read from the message layout);
* the ``maneuver`` replies: the arming reply's tick time is t0; the escape setpoint (p_T,
  heading psi_T) then goes to ``setpoint/jump`` (``task.setpoint: jump``, the environment's
  setpoint jump) or ``setpoint`` (transit), before the first residual.

Publishes policy/state (diagnostic_msgs/DiagnosticStatus, latched: phase, armed, reason,
result, t0, completion time and wingbeats, the jump's lag in ticks, counters) on every change
and /diagnostics every ``node.diagnostics_period`` of odom time. Parameters: ``weights``,
``allow_params_change``, ``policy.*`` (the spec and task shared with the environment; read at
start: the weights were checked against them) and ``node.*`` (`policy.nodes.session.NodeConfig`;
changeable at run time), defaults from params/policy.yaml ``policy_node``.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
import time
from typing import Any

from flapping_flight.config import ConfigError, load_params, resolve, unflatten
from flapping_flight.interfaces import (CONTROLLER_STATE, DIAGNOSTICS, ESCAPE_TRIGGER, MANEUVER,
                                        ODOM, POLICY_RESIDUAL, POLICY_STATE, qos_profile,
                                        SETPOINT, SETPOINT_JUMP)
from flapping_flight.nodes import convert, wire
from flapping_flight.nodes.diagnostics import after_tick, diagnostic_array, OK, WARN
from flapping_flight.nodes.params import (ConfigParameters, ParameterFileError,
                                          params_files_from_argv)
from flapping_flight.nodes.runner import run_node
from flapping_flight.nodes.stack_nodes import check_overrides, Periodic, stack_period
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from .session import (ControllerSample, EscapeSession, ManeuverOut, NodeConfig, Phase,
                      ResidualOut, SetpointOut)
from ..config import Config, load_config, NODE, policy_config_from, POLICY_FILE, PolicyConfig
from ..weights import (check_meta, configure_torch, load_actor, read_meta, resolve_weights,
                       WeightsError)

POLICY_KEY = 'policy'
NODE_KEY = 'node'
WEIGHTS_KEY = 'weights'
ALLOW_KEY = 'allow_params_change'
#: Labels of controller/state this node reads.
STATE_FIELDS = ('t', 'mode', 'maneuver', 'ref_x', 'ref_y', 'ref_z', 'ref_yaw')
TIMER_PERIOD = 0.05  # s wall: how often pending maneuver replies are checked for a timeout


class WeightsRefused(ParameterFileError):
    """The weights cannot be flown (missing, malformed, or not matching the running spec)."""


class _PolicyParameters(ConfigParameters):
    """The ``policy`` section, built and cross-checked as `policy.config.load_config` does."""

    def _build(self, flat: dict[str, Any]) -> Any:
        source = ', '.join(params_files_from_argv()) or f'parameters of {self.node.get_name()}'
        data = unflatten(flat)
        altitude = data['task'].pop('hover_altitude')
        rate_bound = data['observation'].pop('rate_bound')
        return policy_config_from(data, altitude, rate_bound, source)


def _defaults() -> tuple[dict[str, Any], Config]:
    """Return policy.yaml's policy_node section (with the injected numbers) and the config."""
    try:
        base = load_config()
        section = load_params(resolve(POLICY_FILE), NODE)
    except (ConfigError, FileNotFoundError) as exc:
        raise ParameterFileError(f'{NODE}: {exc}') from exc
    section = copy.deepcopy(section)
    for key in (POLICY_KEY, NODE_KEY, WEIGHTS_KEY, ALLOW_KEY):
        if key not in section:
            raise ParameterFileError(f'{NODE}: {resolve(POLICY_FILE)}: key '
                                     f'{NODE}.ros__parameters.{key}: missing')
    policy = section[POLICY_KEY]
    policy['task']['hover_altitude'] = base.policy.task.hover_altitude
    policy['observation']['rate_bound'] = base.policy.observation.rate_bound
    return section, base


def _as_type(kind: Any, value: Any) -> Any:
    """Return a meta.json value as the ROS parameter type `kind` expects (ints as floats...)."""
    from rclpy.parameter import Parameter
    if kind == Parameter.Type.DOUBLE and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if kind == Parameter.Type.DOUBLE_ARRAY and isinstance(value, (list, tuple)):
        return [float(v) for v in value]
    if kind == Parameter.Type.INTEGER_ARRAY and isinstance(value, (list, tuple)):
        return [int(v) for v in value]
    return value


class PolicyNode(Node):
    """The escape trigger, the residual stream and the release, around `EscapeSession`."""

    def __init__(self) -> None:
        super().__init__(NODE)
        section, base = _defaults()
        self._policy = _PolicyParameters(self, POLICY_KEY, PolicyConfig, section[POLICY_KEY])
        self._node = ConfigParameters(self, NODE_KEY, NodeConfig, section[NODE_KEY],
                                      on_change=self._on_node_change)
        for key, value in ((WEIGHTS_KEY, str(section[WEIGHTS_KEY])),
                           (ALLOW_KEY, bool(section[ALLOW_KEY]))):
            try:
                self.declare_parameter(key, value)
            except Exception as exc:  # rclpy raises several types for a bad override
                raise ParameterFileError(f'{NODE}: invalid parameter {key!r}: {exc}') from exc
        check_overrides(self, (POLICY_KEY, NODE_KEY))
        self.exit_code = 0
        self._infer = {'count': 0, 'total_us': 0.0, 'max_us': 0.0}
        self.weights_note = ''
        folder, meta, unavailable = self._find_weights()
        if meta is not None:
            self._apply_trained(meta, folder)
        self.add_on_set_parameters_callback(self._guard_params)
        self.config = Config(policy=self._policy.value, training=base.training,
                             evaluation=base.evaluation, escape=base.escape)
        self.period = stack_period()
        act = None if meta is None else self._load_actor(folder)
        self.session = EscapeSession(self.config.policy, self.config.escape, self._node.value,
                                     self.period, act, unavailable)
        self._diag = Periodic(self._node.value.diagnostics_period)
        self._state_index: tuple[str, tuple[int, ...]] | None = None
        self._pending: dict[bool, float] = {}
        self._logged_phase = Phase.IDLE
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._pub_residual = self.create_publisher(
            POLICY_RESIDUAL.msg_type, POLICY_RESIDUAL.name, qos_profile(POLICY_RESIDUAL.qos))
        self._pub_jump = self.create_publisher(SETPOINT_JUMP.msg_type, SETPOINT_JUMP.name,
                                               qos_profile(SETPOINT_JUMP.qos))
        self._pub_setpoint = self.create_publisher(SETPOINT.msg_type, SETPOINT.name,
                                                   qos_profile(SETPOINT.qos))
        self._pub_state = self.create_publisher(POLICY_STATE.msg_type, POLICY_STATE.name,
                                                qos_profile(POLICY_STATE.qos))
        self._pub_diag = self.create_publisher(DIAGNOSTICS.msg_type, DIAGNOSTICS.name,
                                               qos_profile(DIAGNOSTICS.qos))
        # Raw: the 500 Hz inputs are decoded from their CDR directly (`wire`).
        self.create_subscription(CONTROLLER_STATE.msg_type, CONTROLLER_STATE.name,
                                 self._on_controller, qos_profile(CONTROLLER_STATE.qos),
                                 raw=True)
        self.create_subscription(ODOM.msg_type, ODOM.name, self._on_odom, qos_profile(ODOM.qos),
                                 raw=True)
        self._maneuver = self.create_client(MANEUVER.srv_type, MANEUVER.name)
        self.create_service(ESCAPE_TRIGGER.srv_type, ESCAPE_TRIGGER.name, self._on_trigger)
        self.create_timer(TIMER_PERIOD, self._on_timer, clock=self._steady)
        self._publish_state()
        self.get_logger().info(f'policy ready: {self.weights_note}; escape/trigger served')

    # ------------------------------------------------------------------ weights
    def _find_weights(self) -> tuple[Path | None, dict[str, Any] | None, str]:
        """Return (folder, meta, '') of the weights, or (None, None, why) when none is shipped."""
        name = self.get_parameter(WEIGHTS_KEY).value
        try:
            folder = resolve_weights(name)
        except WeightsError as exc:
            if name:
                raise WeightsRefused(f'{NODE}: weights refused: {exc}') from exc
            self.weights_note = f'no weights ({exc}): every trigger is refused'
            self.get_logger().warn(self.weights_note)
            return None, None, str(exc)
        try:
            return folder, read_meta(folder), ''
        except WeightsError as exc:
            raise WeightsRefused(f'{NODE}: weights refused: {exc}') from exc

    def _apply_trained(self, meta: dict[str, Any], folder: Path) -> None:
        """Set the ``policy.*`` parameters the weights were trained with (their spec).

        As `policy.weights.config_for_weights` does for ``flapping-flight evaluate``: a run
        trained with ``--set policy.action.scaling=...`` (say) flies with that setting, whatever
        the parameter file says; the spec check then runs on the result.
        """
        from rclpy.parameter import Parameter
        trained = {k: v for k, v in (meta.get('overrides') or {}).items()
                   if k.startswith(POLICY_KEY + '.')}
        params = []
        for key, value in sorted(trained.items()):
            if not self.has_parameter(key):
                raise WeightsRefused(f'{NODE}: weights refused: {folder} was trained with '
                                     f'{key}={value!r}, not a parameter of this node')
            params.append(Parameter(key, value=_as_type(self.get_parameter(key).type_, value)))
        for param, result in zip(params, self.set_parameters(params)):
            if not result.successful:
                raise WeightsRefused(f'{NODE}: weights refused: {folder} was trained with '
                                     f'{param.name}={param.value!r}: {result.reason}')
        if params:
            self.get_logger().info('flying the settings the weights were trained with: '
                                   + ', '.join(f'{p.name}={p.value}' for p in params))

    def _load_actor(self, folder: Path) -> Any:
        """Load and check the actor; return the timed act function."""
        try:
            actor, meta = load_actor(folder, self.config, allow_params_change=True)
        except WeightsError as exc:
            raise WeightsRefused(f'{NODE}: weights refused: {exc}') from exc
        try:
            check_meta(meta, self.config, str(folder), allow_params_change=False)
        except WeightsError as exc:
            if not self.get_parameter(ALLOW_KEY).value:
                raise WeightsRefused(f'{NODE}: weights refused ({ALLOW_KEY} is false): '
                                     f'{exc}') from exc
            self.get_logger().warn(f'flying weights trained on other parameter files: {exc}')
        if self.config.policy.task.latch != 'estimate':
            self.get_logger().warn(
                f'policy.task.latch is {self.config.policy.task.latch!r}: the node has no ground '
                f'truth and judges completion on the estimate')
        configure_torch()
        actor.act(np.zeros(len(meta['obs_spec']['observation']), dtype=np.float32))
        self.weights_note = (f'weights {folder} (run {meta.get("run_id", folder.name)}, spec '
                             f'{meta["obs_spec_version"]}, layers {meta["actor_layers"]})')

        def act(obs: np.ndarray) -> np.ndarray:
            start = time.perf_counter()
            action = actor.act(obs)
            us = (time.perf_counter() - start) * 1e6
            self._infer['count'] += 1
            self._infer['total_us'] += us
            self._infer['max_us'] = max(self._infer['max_us'], us)
            return action
        return act

    # --------------------------------------------------------------- parameters
    def _guard_params(self, params: list) -> Any:
        from rcl_interfaces.msg import SetParametersResult
        for p in params:
            if p.name in (WEIGHTS_KEY, ALLOW_KEY) or p.name.startswith(POLICY_KEY + '.'):
                return SetParametersResult(
                    successful=False, reason=f'{p.name} is read at start (the weights were '
                                             f'checked against it): restart the node')
        return SetParametersResult(successful=True)

    def _on_node_change(self, cfg: NodeConfig) -> None:
        self.session.node = cfg
        self._diag = Periodic(cfg.diagnostics_period)

    # ------------------------------------------------------------------- inputs
    def _on_odom(self, buf: bytes) -> None:
        est = wire.estimate_fields(buf)
        self._run(self.session.on_odom(est))
        if self._diag.due(est.t):
            after_tick(self, self._diagnostics, est.t)

    def _on_controller(self, buf: bytes) -> None:
        try:
            labels, data = wire.array_fields(buf)
        except ValueError as exc:
            self.get_logger().warn(f'{CONTROLLER_STATE.name} unreadable: {exc}',
                                   throttle_duration_sec=1.0)
            return
        if self._state_index is None or self._state_index[0] != labels:
            names = labels.split(',')
            missing = [f for f in STATE_FIELDS if f not in names]
            if missing:
                self.get_logger().warn(f'{CONTROLLER_STATE.name} without {missing}: ignored',
                                       throttle_duration_sec=1.0)
                return
            self._state_index = (labels, tuple(names.index(f) for f in STATE_FIELDS))
        idx = self._state_index[1]
        if len(data) <= max(idx):
            return
        t, mode, maneuver, x, y, z, yaw = (float(data[i]) for i in idx)
        self._run(self.session.on_controller(ControllerSample(
            t, int(mode) if math.isfinite(mode) else -1, maneuver != 0.0, (x, y, z), yaw)))

    def _on_trigger(self, request, response):  # noqa: ARG002 - Trigger has an empty request
        ok, message, requests = self.session.trigger(self._maneuver.service_is_ready())
        response.success = bool(ok)
        response.message = message
        if ok:
            self.get_logger().info(f'trigger accepted: {message}')
        else:
            self.get_logger().warn(f'trigger refused: {message}')
        self._run(requests)
        return response

    def _on_reply(self, active: bool, future) -> None:
        self._pending.pop(active, None)
        try:
            reply = future.result()
        except Exception as exc:  # noqa: BLE001 - a failed call is reported, not raised
            self._run(self.session.on_maneuver_reply(active, False, f'call failed: {exc}'))
            return
        if reply is None:
            self._run(self.session.on_maneuver_reply(active, False, 'no reply'))
            return
        self._run(self.session.on_maneuver_reply(active, bool(reply.success), reply.message))

    def _on_timer(self) -> None:
        now = self._steady.now().nanoseconds * 1e-9
        for active, deadline in list(self._pending.items()):
            if now > deadline:
                del self._pending[active]
                self._run(self.session.on_reply_timeout(active))
        self._publish_state()

    # ------------------------------------------------------------------ outputs
    def _run(self, requests: list) -> None:
        for req in requests:
            if isinstance(req, ResidualOut):
                self._pub_residual.publish(wire.command(req.values, req.t))
            elif isinstance(req, SetpointOut):
                pub = self._pub_jump if req.jump else self._pub_setpoint
                pub.publish(convert.setpoint_msg(req.t, req.position, req.yaw))
            elif isinstance(req, ManeuverOut):
                self._call_maneuver(req.active)
        self._publish_state()

    def _call_maneuver(self, active: bool) -> None:
        future = self._maneuver.call_async(MANEUVER.srv_type.Request(data=active))
        self._pending[active] = (self._steady.now().nanoseconds * 1e-9
                                 + self.session.node.service_timeout)
        future.add_done_callback(lambda f, a=active: self._on_reply(a, f))

    def _status_values(self) -> dict[str, Any]:
        n = self._infer['count']
        return dict(self.session.state(), weights=self.weights_note,
                    infer_mean_us=self._infer['total_us'] / n if n else math.nan,
                    infer_max_us=self._infer['max_us'] if n else math.nan)

    def _publish_state(self) -> None:
        s = self.session
        if not s.changed:
            return
        s.changed = False
        est = s.last_odom
        stamp = convert.to_stamp(est.t if est is not None else 0.0)
        level = WARN if s.result in ('aborted', 'refused by the controller') else OK
        status = diagnostic_array(stamp, NODE, level, f'{s.phase.value}: {s.reason}',
                                  self._status_values()).status[0]
        self._pub_state.publish(status)
        if s.phase != self._logged_phase:
            self._logged_phase = s.phase
            if s.phase == Phase.IDLE:
                self.get_logger().info(f'escape over ({s.result}): {s.reason}')
            else:
                self.get_logger().info(f'escape {s.phase.value}: {s.reason}')

    def _diagnostics(self, t: float) -> None:
        s = self.session
        level = WARN if s.act is None or s.result == 'aborted' else OK
        self._pub_diag.publish(diagnostic_array(convert.to_stamp(t), NODE, level,
                                                f'{s.phase.value}: {s.reason}',
                                                self._status_values()))


def main(args: list[str] | None = None) -> int:
    """Run policy_node."""
    return run_node(PolicyNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
