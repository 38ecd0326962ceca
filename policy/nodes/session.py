"""The escape session of policy_node, as a pure core: trigger, arming, residuals, end, release.

No rclpy, no torch, no clock: the node shell (`policy.nodes.policy_node`) feeds the session the
fused estimates (odom), the controller's telemetry (controller/state) and the ``maneuver``
replies, and carries out the requests it returns (`ResidualOut`, `ManeuverOut`,
`SetpointOut`). Times are the stamps of the data (sim or robot time); comparisons are on the
nanosecond grid of the stamps.

Phases (`Phase`): IDLE -> trigger -> ARMING -> arming reply -> ARMED -> completion or timeout ->
RELEASING -> DISARMING -> IDLE. A safety abort goes from ARMED or RELEASING straight to
DISARMING; the controller ending the maneuver itself (land, blind landing, lost policy) goes
back to IDLE.

* IDLE: each odom updates `policy.hover.HoverMonitor`, the training environment's
  converged-hover check, on the fused estimate, with the controller's mode, hover point and
  heading (its reference) from the newest controller/state. A trigger is accepted only when the
  check holds; otherwise it is refused with the reason. The hover point p0 is the reference at
  acceptance, p_T = p0 + ``task.target_offset`` and the heading ``task.target_heading``
  (`policy.task.Task`), and ``maneuver`` true is requested.
* ARMING: odoms are kept (the last ``node.odom_buffer``).
* ARMED, from the arming reply's tick t0 (the controller's last tick when it armed): first the
  setpoint request (p_T, psi_T; a jump or a transit as ``task.setpoint``, as
  `policy.env.trigger`), then one residual per odom stamped t >= t0, stamped t, from that
  odom's 18-value observation (`policy.obs_spec`): the controller adds it at its tick after t,
  exactly as the environment's ``step`` does. Before each residual: the safety checks (a
  non-finite or unhealthy estimate, tilt beyond ``node.max_tilt``, no controller/state for
  ``node.state_timeout`` of odom time, the jump not seen in the controller's reference within
  ``node.setpoint_timeout``), then completion on the estimate (`policy.task.Task.completed`:
  the node has no ground truth), then the episode timeout (``task.episode_length``, the
  training episode). Each controller/state after t0 is checked too: a mode other than HOVER or
  TRACK aborts, a cleared maneuver flag means the controller ended it.
* RELEASING (after completion or the timeout): the residual is dropped for good, as the
  environment's latch does; zeros are sent in its place (the controller's sum is then its own
  output, bit for bit, and a lockstep controller never waits for a residual), until the
  estimated tilt is within ``hover.tilt_tolerance`` or ``node.release_timeout`` has passed:
  then ``maneuver`` false (the controller's tilt limit, suspended in a maneuver, comes back only
  on a robot that cannot trip it).
* DISARMING: zeros until the reply.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import enum
import math
import re
from typing import Any, Callable, Sequence

from flapping_flight.config import spec
from flapping_flight.control import Mode
from flapping_flight.control.inputs import Estimate
from flapping_flight.escape import EscapeConfig
from flapping_flight.geometry import quat_to_euler_floats, wrap_angle
import numpy as np

from .. import obs_spec
from ..config import PolicyConfig
from ..hover import HoverMonitor
from ..task import Task

#: The controller's reply carries the tick time it acted at as ``(t=<seconds> s)``.
REPLY_TIME = re.compile(r'\(t=(-?[0-9]+(?:\.[0-9]*)?) s\)')
#: A reference within this of p_T (and of psi_T) shows the jump [m, rad]: float noise only.
JUMP_TOLERANCE = 1e-6
ZERO = (0.0, 0.0, 0.0, 0.0)


class Phase(enum.Enum):
    """Where the session is (see the module docstring)."""

    IDLE = 'IDLE'
    ARMING = 'ARMING'
    ARMED = 'ARMED'
    RELEASING = 'RELEASING'
    DISARMING = 'DISARMING'


@dataclass(frozen=True, slots=True)
class NodeConfig:
    """Shell settings of policy_node (policy.yaml ``policy_node.node``)."""

    schema_version: int = spec('-', 'layout version of this section', lo=1, hi=1)
    diagnostics_period: float = spec('s', 'sim-time period of /diagnostics', lo=0.01)
    max_tilt: float = spec('rad', 'estimated tilt beyond it aborts an armed escape', lo=0.0,
                           hi=math.pi)
    release_timeout: float = spec('s', 'after completion or timeout, the maneuver is released '
                                  'at the latest this long after', lo=0.0)
    setpoint_timeout: float = spec('s', 'after arming, the reference must show the jump within '
                                   'this', lo=0.0)
    state_timeout: float = spec('s', 'no controller/state for this long (odom time): mode '
                                'unknown', lo=0.0)
    odom_buffer: int = spec('', 'odom messages kept for the arming reply', lo=1)
    service_timeout: float = spec('s', 'wall wait for a maneuver reply', lo=0.01)


@dataclass(frozen=True, slots=True)
class ControllerSample:
    """What policy_node reads from one controller/state message."""

    t: float
    mode: int
    maneuver: bool
    reference: tuple[float, float, float]
    yaw: float


@dataclass(frozen=True, slots=True)
class ResidualOut:
    """Publish policy/residual: `values` (4,) stamped t; `policy` False for a dropped one."""

    t: float
    values: tuple[float, float, float, float]
    policy: bool


@dataclass(frozen=True, slots=True)
class ManeuverOut:
    """Call the controller's ``maneuver`` service with data = `active`."""

    active: bool


@dataclass(frozen=True, slots=True)
class SetpointOut:
    """Publish the escape setpoint (p_T, psi_T) stamped t: on setpoint/jump if `jump`."""

    t: float
    position: tuple[float, float, float]
    yaw: float
    jump: bool


Request = ResidualOut | ManeuverOut | SetpointOut


def ns(t: float) -> int:
    """Return t [s] on the stamp grid [ns]."""
    return int(round(t * 1e9))


def reply_time(message: str) -> float | None:
    """Return the tick time [s] a controller reply names, or None."""
    found = REPLY_TIME.findall(message)
    return float(found[-1]) if found else None


def tilt_of(quat: Sequence[float]) -> float:
    """Return the angle [rad] between body z and world z of a quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in quat)
    n = w * w + x * x + y * y + z * z
    if not n > 0.0:
        return math.nan
    r33 = 1.0 - 2.0 * (x * x + y * y) / n
    return math.acos(max(-1.0, min(1.0, r33)))


def _stamp_text(t: float) -> str:
    """Return a stamp [s] as text at its full nanosecond resolution ('nan' when unset)."""
    return 'nan' if math.isnan(t) else f'{t:.9f}'


def _finite(*arrays: Sequence[float]) -> bool:
    return all(math.isfinite(float(v)) for a in arrays for v in a)


def _mode_name(mode: int) -> str:
    try:
        return Mode(int(mode)).name
    except ValueError:
        return f'mode {mode}'


class EscapeSession:
    """The escape's state machine between the trigger and the release.

    Parameters
    ----------
    policy
        The ``policy`` config (task, hover check, action scaling, observation bounds).
    escape
        Completion thresholds and the wingbeat frequency (analysis.yaml ``escape``).
    node
        The node settings.
    period
        The control tick [s].
    act
        The policy: observation (18,) float32 -> action (4,) in [-1, 1]; None refuses every
        trigger with `unavailable` as the reason (no weights).
    unavailable
        Why there is no policy (when `act` is None).

    """

    def __init__(self, policy: PolicyConfig, escape: EscapeConfig, node: NodeConfig,
                 period: float, act: Callable[[np.ndarray], np.ndarray] | None,
                 unavailable: str = '') -> None:
        self.policy = policy
        self.escape = escape
        self.node = node
        self.period = float(period)
        self.act = act
        self.unavailable = unavailable
        self.monitor = HoverMonitor(policy.hover, np.zeros(3), 0.0, self.period)
        self.buffer: deque[Estimate] = deque(maxlen=node.odom_buffer)
        self.controller: ControllerSample | None = None
        self._ctrl_arrival_ns: int | None = None
        self.last_odom: Estimate | None = None
        self.phase = Phase.IDLE
        self.reason = 'waiting for a stable hover'
        self.result = ''
        self.converged = False
        self.changed = True
        self.task: Task | None = None
        self.t_request = math.nan
        self.t0 = math.nan
        self.t_complete = math.nan
        self.t_release = math.nan
        self.t_setpoint = math.nan
        self._t0_ns: int | None = None
        self._last_ns: int | None = None
        self.counters = {'odom': 0, 'residuals': 0, 'zero_residuals': 0, 'triggers': 0,
                         'refused_triggers': 0, 'completed': 0, 'timeouts': 0, 'aborts': 0,
                         'ended_by_controller': 0, 'odom_gaps': 0}

    # ------------------------------------------------------------------ state
    @property
    def armed(self) -> bool:
        """Return True while the policy's residual input is (being) armed at the controller."""
        return self.phase in (Phase.ARMING, Phase.ARMED, Phase.RELEASING, Phase.DISARMING)

    def _set(self, phase: Phase, reason: str | None = None) -> None:
        self.phase = phase
        if reason is not None:
            self.reason = reason
        self.changed = True

    def state(self) -> dict[str, Any]:
        """Return the published state: phase, armed, reason, result, times, counters."""
        task = self.task
        done = self.t_complete - self.t0
        return {
            'phase': self.phase.value, 'armed': self.armed, 'reason': self.reason,
            'result': self.result, 'hover_converged': self.converged,
            't_request': _stamp_text(self.t_request), 't0': _stamp_text(self.t0),
            't_completion': _stamp_text(self.t_complete), 'completion_time': done,
            'completion_wingbeats': done * self.escape.wingbeat_frequency,
            't_release': _stamp_text(self.t_release),
            'setpoint_lag_ticks': (math.nan if math.isnan(self.t_setpoint) else
                                   (ns(self.t_setpoint) - self._t0_ns - ns(self.period))
                                   / ns(self.period)),
            'target_x': task.target[0] if task else math.nan,
            'target_y': task.target[1] if task else math.nan,
            'target_z': task.target[2] if task else math.nan,
            'target_heading': task.psi_t if task else math.nan,
            **self.counters,
        }

    # ----------------------------------------------------------------- inputs
    def on_controller(self, sample: ControllerSample) -> list[Request]:
        """Take one controller/state; return the requests it causes (an abort's disarm).

        Its age is judged by arrival (the newest odom stamp when it came): on the ground the
        telemetry's ``t`` is the last flying tick's, only ``mode`` is current.
        """
        self.controller = sample
        self._ctrl_arrival_ns = None if self.last_odom is None else ns(self.last_odom.t)
        if self.phase not in (Phase.ARMED, Phase.RELEASING) or ns(sample.t) <= self._t0_ns:
            return []
        if not sample.maneuver:
            self.counters['ended_by_controller'] += 1
            self.result = 'ended by the controller'
            self._set(Phase.IDLE, f'the controller ended the maneuver at t={sample.t:.3f} s '
                                  f'(mode {_mode_name(sample.mode)})')
            return []
        if sample.mode not in (Mode.HOVER, Mode.TRACK):
            return self._abort(f'controller mode {_mode_name(sample.mode)} at t={sample.t:.3f} s')
        task = self.task
        if (math.isnan(self.t_setpoint) and self.policy.task.setpoint == 'jump'
                and float(np.max(np.abs(np.asarray(sample.reference) - task.target)))
                <= JUMP_TOLERANCE and abs(wrap_angle(sample.yaw - task.psi_t)) <= JUMP_TOLERANCE):
            self.t_setpoint = sample.t
            self.changed = True
        return []

    def on_odom(self, est: Estimate) -> list[Request]:
        """Take one fused estimate; return the requests (a residual, a disarm)."""
        self.counters['odom'] += 1
        self.buffer.append(est)
        self.last_odom = est
        if self.controller is not None and self._ctrl_arrival_ns is None:
            self._ctrl_arrival_ns = ns(est.t)
        if self.phase == Phase.IDLE:
            self._watch_hover(est)
            return []
        if self.phase == Phase.ARMING:
            return []
        return self._armed_odom(est)

    def trigger(self, controller_ready: bool = True) -> tuple[bool, str, list[Request]]:
        """Handle escape/trigger: (accepted, message, requests).

        `controller_ready`: the controller's ``maneuver`` service is available.
        """
        refusal = self._refusal() or ('' if controller_ready else
                                      "the controller's maneuver service is not available")
        if refusal:
            self.counters['refused_triggers'] += 1
            return False, refusal, []
        view, est = self.controller, self.last_odom
        self.task = Task(self.policy, self.escape, np.asarray(view.reference, dtype=float))
        self.t_request = est.t
        self.t0 = self.t_complete = self.t_release = self.t_setpoint = math.nan
        self._t0_ns = self._last_ns = None
        self.result = ''
        self.counters['triggers'] += 1
        self.monitor.count = 0
        self.converged = False
        p0, pt = self.task.p0, self.task.target
        message = (f'escape requested at t={est.t:.3f} s from the hover at ({p0[0]:.3f}, '
                   f'{p0[1]:.3f}, {p0[2]:.3f}) m: p_T = ({pt[0]:.3f}, {pt[1]:.3f}, {pt[2]:.3f}) '
                   f'm, heading {self.task.psi_t:.3f} rad; arming the controller (the outcome '
                   f'is on policy/state)')
        self._set(Phase.ARMING, message)
        return True, message, [ManeuverOut(True)]

    def on_maneuver_reply(self, active: bool, success: bool, message: str) -> list[Request]:
        """Take the controller's reply to ``maneuver`` (data = `active`); return the requests."""
        if active and self.phase == Phase.ARMING:
            if not success:
                self.result = 'refused by the controller'
                self._set(Phase.IDLE, f'the controller refused the maneuver: {message}')
                return []
            t_a = reply_time(message)
            if t_a is None:
                return self._abort(f'no tick time in the arming reply {message!r}')
            self.t0 = t_a
            self._t0_ns = ns(t_a)
            task = self.task
            self._set(Phase.ARMED, f'armed at t0={t_a:.3f} s: residuals flowing')
            out: list[Request] = [SetpointOut(t_a, tuple(float(v) for v in task.target),
                                              task.psi_t, self.policy.task.setpoint == 'jump')]
            for est in sorted(self.buffer, key=lambda e: e.t):
                if ns(est.t) >= self._t0_ns and self.phase != Phase.IDLE:
                    out += self._armed_odom(est)
            return out
        if not active and self.phase == Phase.DISARMING:
            self._set(Phase.IDLE, f'{self.reason}; disarmed' if success
                      else f'{self.reason}; the disarm failed: {message}')
        return []

    def on_reply_timeout(self, active: bool) -> list[Request]:
        """No reply to ``maneuver`` (data = `active`) within ``node.service_timeout``."""
        wait = self.node.service_timeout
        if active and self.phase == Phase.ARMING:
            return self._abort(f'no reply to maneuver true within {wait} s')
        if not active and self.phase == Phase.DISARMING:
            self._set(Phase.IDLE, f'{self.reason}; no reply to maneuver false within {wait} s')
        return []

    # ---------------------------------------------------------------- helpers
    def _fresh(self, est: Estimate) -> bool:
        """Return True when a controller/state came within ``state_timeout`` of odom time."""
        return (self._ctrl_arrival_ns is not None
                and self._ctrl_arrival_ns >= ns(est.t) - ns(self.node.state_timeout))

    def _watch_hover(self, est: Estimate) -> None:
        view = self.controller
        if view is not None:
            self.monitor.p0 = np.asarray(view.reference, dtype=float)
            self.monitor.yaw0 = float(view.yaw)
        hovering = self._fresh(est) and view.mode == Mode.HOVER
        converged = self.monitor.update(hovering, est.position, est.velocity, est.quat)
        if converged != self.converged:
            self.converged = converged
            self.reason = ('stable hover: ready' if converged
                           else 'waiting for a stable hover')
            self.changed = True

    def _refusal(self) -> str:
        """Return why a trigger is refused now ('' to accept)."""
        if self.act is None:
            return f'no policy loaded: {self.unavailable}'
        if self.phase != Phase.IDLE:
            return (f'an escape is in progress (phase {self.phase.value}, requested at '
                    f't={self.t_request:.3f} s)')
        est, view = self.last_odom, self.controller
        if est is None:
            return 'no odom received yet'
        if view is None or not self._fresh(est):
            return 'no recent controller/state (the controller mode is unknown)'
        if view.mode != Mode.HOVER:
            return f'not in a stable hover: controller mode {_mode_name(view.mode)}, not HOVER'
        if not self.converged:
            return f'not in a stable hover: {self._hover_gap(est)}'
        return ''

    def _hover_gap(self, est: Estimate) -> str:
        """Name the hover tolerance the last estimate misses, or the window still to hold."""
        c, m = self.policy.hover, self.monitor
        p, v = np.asarray(est.position, float), np.asarray(est.velocity, float)
        dist = float(np.linalg.norm(p - m.p0))
        speed = float(np.linalg.norm(v))
        tilt = tilt_of(est.quat)
        heading = abs(wrap_angle(quat_to_euler_floats(*(float(q) for q in est.quat))[2] - m.yaw0))
        if not dist <= c.position_tolerance:
            return (f'estimate {dist:.3f} m from the hover point (tolerance '
                    f'{c.position_tolerance} m)')
        if not speed <= c.speed_tolerance:
            return f'speed {speed:.3f} m/s (tolerance {c.speed_tolerance} m/s)'
        if not tilt <= c.tilt_tolerance:
            return f'tilt {tilt:.3f} rad (tolerance {c.tilt_tolerance} rad)'
        if not heading <= c.heading_tolerance:
            return f'heading error {heading:.3f} rad (tolerance {c.heading_tolerance} rad)'
        return (f'within the tolerances for {m.count * self.period:.3f} s of the '
                f'{c.window} s window')

    def _abort(self, why: str) -> list[Request]:
        self.counters['aborts'] += 1
        self.result = 'aborted'
        self._set(Phase.DISARMING, f'aborted: {why}')
        return [ManeuverOut(False)]

    def _zero(self, t: float) -> ResidualOut:
        self.counters['zero_residuals'] += 1
        return ResidualOut(t, ZERO, False)

    def _unsafe(self, est: Estimate) -> str:
        if not _finite(est.position, est.velocity, est.quat, est.omega):
            return 'non-finite estimate'
        if not (est.position_healthy and est.attitude_healthy):
            return 'the estimate is unhealthy (position or attitude)'
        tilt = tilt_of(est.quat)
        if not tilt <= self.node.max_tilt:
            return f'tilt {tilt:.3f} rad beyond {self.node.max_tilt:.3f} rad'
        if not self._fresh(est):
            seen = math.nan if self._ctrl_arrival_ns is None else self._ctrl_arrival_ns * 1e-9
            return (f'controller/state lost (the newest came at odom t={seen:.3f} s, now '
                    f't={est.t:.3f} s)')
        if (self.phase == Phase.ARMED and self.policy.task.setpoint == 'jump'
                and math.isnan(self.t_setpoint)
                and ns(est.t) > self._t0_ns + ns(self.node.setpoint_timeout)):
            return (f'the controller reference did not jump to p_T within '
                    f'{self.node.setpoint_timeout} s')
        return ''

    def _release(self, est: Estimate, result: str, reason: str) -> list[Request]:
        self.result = result
        self.t_release = est.t
        self._set(Phase.RELEASING, reason)
        return self._releasing(est)

    def _releasing(self, est: Estimate) -> list[Request]:
        out: list[Request] = [self._zero(est.t)]
        upright = tilt_of(est.quat) <= self.policy.hover.tilt_tolerance
        if upright or ns(est.t) - ns(self.t_release) >= ns(self.node.release_timeout):
            self._set(Phase.DISARMING, f'{self.reason}; released at t={est.t:.3f} s')
            out.append(ManeuverOut(False))
        return out

    def _armed_odom(self, est: Estimate) -> list[Request]:
        """One odom at or after t0: a residual (policy or dropped) and any disarm request."""
        t_ns = ns(est.t)
        if t_ns < self._t0_ns or (self._last_ns is not None and t_ns <= self._last_ns):
            return []
        if self._last_ns is not None and t_ns - self._last_ns > ns(1.5 * self.period):
            self.counters['odom_gaps'] += 1
        self._last_ns = t_ns
        if self.phase == Phase.DISARMING:
            return [self._zero(est.t)]
        why = self._unsafe(est)
        if why:
            return [self._zero(est.t)] + self._abort(why)
        if self.phase == Phase.RELEASING:
            return self._releasing(est)
        task = self.task
        if task.completed(est.position, est.velocity, est.quat):
            self.t_complete = est.t
            self.counters['completed'] += 1
            done = est.t - self.t0
            return self._release(est, 'completed', (
                f'completed on the estimate at t={est.t:.3f} s, {done:.3f} s after t0 '
                f'({done * self.escape.wingbeat_frequency:.1f} wingbeats)'))
        if est.t - self.t0 >= self.policy.task.episode_length - 0.5 * self.period:
            self.counters['timeouts'] += 1
            return self._release(est, 'timeout', (
                f'not completed within the {self.policy.task.episode_length} s episode'))
        obs = obs_spec.build_observation(est.quat, est.position, est.velocity, est.omega,
                                         task.target, self.policy.observation)
        action = np.asarray(self.act(obs), dtype=float).reshape(obs_spec.ACTION_DIM)
        if not _finite(action):
            return [self._zero(est.t)] + self._abort(f'non-finite action {action.tolist()}')
        residual = obs_spec.scale_action(action, self.policy.action)
        self.counters['residuals'] += 1
        return [ResidualOut(est.t, tuple(float(v) for v in residual), True)]
