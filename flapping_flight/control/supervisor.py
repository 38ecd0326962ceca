"""Flight modes and failsafes around the ARC: the controller node's whole core.

Modes: IDLE (motors off, on the ground), TAKEOFF, HOVER, TRACK (a `ReferenceSource` such as the
figure-8), LAND (the `Sequencer` handles takeoff, hover and landing, motors off at touchdown),
EMERGENCY_LAND (blind landing) and FAILSAFE (motors off, latched until `reset`).

Safety rules, checked every tick while flying:

* a tilt (angle between body z and W z) beyond ``max_tilt`` outside a policy maneuver cuts the
  motors (FAILSAFE) with a reason;
* a position estimate flagged unhealthy by the position estimator (mocap lost for longer than it
  allows) for more than ``position_unhealthy_grace``, or non-finite for more than
  ``nonfinite_position_ticks``, starts a controlled blind landing (until then the ARC flies on
  the estimator's dead-reckoned position): the reference descends at
  ``emergency_descent_speed``, the ARC holds that vertical speed on the estimator's
  dead-reckoned velocity (pure feedforward on its adapted mass and disturbance when the velocity
  is not finite either) and levels the attitude from the MARG estimate, and the motors go off
  once the descent has reached the ground plus a margin;
* a non-finite attitude or rate (or one the MARG filter flags unhealthy) is bridged with the
  last good value for at most ``nonfinite_attitude_ticks``, then FAILSAFE;
* non-finite numbers never reach the output: a non-finite command, reference or residual is
  replaced (motors off, hold, drop) and counted.

Each mode change is recorded as an `Event` with its reason (`pop_events`).
"""

from __future__ import annotations

from dataclasses import dataclass
import enum
import math
from typing import Sequence

from flapping_flight.control.arc import Arc, Command, TELEMETRY_LABELS as ARC_LABELS
from flapping_flight.control.inputs import Estimate, Residual
from flapping_flight.control.params import ControllerParams
from flapping_flight.geometry import quat_to_euler_floats
from flapping_flight.reference.base import Reference, ReferenceSource
from flapping_flight.reference.sequencer import Phase, Sequencer
from flapping_flight.reference.waypoint import WaypointFilter

MOTORS_OFF: Command = (0.0, 0.0, 0.0, 0.0)
_MAX_EVENTS = 256


class Mode(enum.IntEnum):
    """Supervisor mode; the value is what telemetry carries."""

    IDLE = 0
    TAKEOFF = 1
    HOVER = 2
    TRACK = 3
    LAND = 4
    EMERGENCY_LAND = 5
    FAILSAFE = 6


FLYING = (Mode.TAKEOFF, Mode.HOVER, Mode.TRACK, Mode.LAND, Mode.EMERGENCY_LAND)
_PHASE_MODE = {Phase.TAKEOFF: Mode.TAKEOFF, Phase.HOVER: Mode.HOVER, Phase.LAND: Mode.LAND}

#: Labels of the supervisor's telemetry: the ARC's labels followed by these.
SUPERVISOR_LABELS = ('mode', 'phase', 'tilt', 'maneuver', 'nonfinite_attitude',
                     'nonfinite_position', 'motors_on')
TELEMETRY_LABELS = ARC_LABELS + SUPERVISOR_LABELS


@dataclass(frozen=True, slots=True)
class Event:
    """A mode change: time [s], the new mode and why."""

    t: float
    mode: Mode
    reason: str


def _as_list(values: Sequence[float]) -> list[float]:
    tolist = getattr(values, 'tolist', None)
    return tolist() if tolist is not None else [float(x) for x in values]


def _finite(values: Sequence[float]) -> bool:
    total = sum(values)
    return total - total == 0.0


class Supervisor:
    """Mode logic, references and failsafes around one `Arc`.

    Parameters
    ----------
    params
        The controller config (``controller`` of stack.yaml).

    """

    def __init__(self, params: ControllerParams) -> None:
        self.params = params
        self.config = params.supervisor
        self.arc = Arc(params.arc)
        self.sequencer = Sequencer(params.reference.sequencer, params.reference.waypoint)
        self._blind_filter = WaypointFilter(params.reference.waypoint)
        self._cos_max_tilt = math.cos(self.config.max_tilt)
        self.events: list[Event] = []
        self.mode = Mode.IDLE
        self.reason = 'start-up'
        self.maneuver = False
        self.rejected_ticks = 0
        self.nonfinite_inputs = 0
        self._t_prev: float | None = None
        self._good_att: tuple[Sequence[float], Sequence[float]] | None = None
        self._good_pos: tuple[Sequence[float], Sequence[float]] | None = None
        self._healthy = False
        self._bad_att = 0
        self._bad_pos = 0
        self._t_unhealthy: float | None = None
        self._source: ReferenceSource | None = None
        self._last_ref: Reference | None = None
        self._t_blind_off = 0.0
        self._tilt = 0.0
        self.command: Command = MOTORS_OFF
        self.telemetry: tuple[float, ...] = (0.0,) * len(TELEMETRY_LABELS)

    # -- mode changes -----------------------------------------------------------------------
    def _set_mode(self, t: float, mode: Mode, reason: str) -> None:
        self.mode = mode
        self.reason = reason
        self.events.append(Event(t, mode, reason))
        if len(self.events) > _MAX_EVENTS:
            del self.events[0]

    @property
    def last_reference(self) -> Reference | None:
        """The reference of the last flying tick (None before the first takeoff)."""
        return self._last_ref

    def pop_events(self) -> list[Event]:
        """Return and forget the mode changes recorded since the last call."""
        events, self.events = self.events, []
        return events

    def reset(self, t: float = 0.0) -> None:
        """Motors off and back to IDLE (clears a latched FAILSAFE)."""
        self.sequencer.stop()
        self._source = None
        self.maneuver = False
        self._set_mode(t, Mode.IDLE, 'reset')

    def _failsafe(self, t: float, reason: str) -> None:
        self.sequencer.stop()
        self._source = None
        self._set_mode(t, Mode.FAILSAFE, reason)

    def takeoff(self, t: float, hover_duration: float | None = None,
                hover_altitude: float | None = None) -> tuple[bool, str]:
        """Start the takeoff from the current estimate (IDLE only); return (accepted, message).

        Parameters
        ----------
        t
            Time [s].
        hover_duration
            Hover time before the automatic landing [s]; None hovers until `land`.
        hover_altitude
            Hover height [m, W z]; None takes the configured one.

        """
        if self.mode == Mode.FAILSAFE:
            return False, f'failsafe latched ({self.reason}); reset first'
        if self.mode != Mode.IDLE:
            return False, f'not on the ground (mode {self.mode.name})'
        if (self._good_pos is None or self._good_att is None or not self._healthy
                or self._bad_att):
            return False, 'no healthy state estimate yet'
        (p, v), (q, om) = self._good_pos, self._good_att
        estimate = Estimate(t, p, v, q, om, True)
        yaw = quat_to_euler_floats(q[0], q[1], q[2], q[3])[2]
        self.arc.reset(estimate)
        self.sequencer.start(t, p, yaw, hover_duration, hover_altitude)
        self._last_ref = self.sequencer.filter.last
        self.maneuver = False
        self._set_mode(t, Mode.TAKEOFF, 'takeoff requested')
        return True, 'taking off'

    def start_mission(self, t: float) -> tuple[bool, str]:
        """Take off, hover for the configured ``hover_duration``, land and stop the motors."""
        return self.takeoff(t, self.params.reference.sequencer.hover_duration)

    def land(self, t: float) -> tuple[bool, str]:
        """Land at the current x, y (from TAKEOFF, HOVER or TRACK)."""
        if self.mode == Mode.LAND:
            return True, 'already landing'
        if self.mode == Mode.TRACK and self._last_ref is not None:
            self.sequencer.hold(t, self._last_ref)
            self._source = None
        elif self.mode not in (Mode.TAKEOFF, Mode.HOVER):
            return False, f'cannot land from mode {self.mode.name}'
        self.sequencer.land(t)
        self.maneuver = False
        self._set_mode(t, Mode.LAND, 'land requested')
        return True, 'landing'

    def track(self, t: float, source: ReferenceSource) -> tuple[bool, str]:
        """Fly `source` (HOVER or TRACK only); back to HOVER when it reports finished."""
        if self.mode not in (Mode.HOVER, Mode.TRACK):
            return False, f'tracking needs HOVER (mode {self.mode.name})'
        self._source = source
        self._set_mode(t, Mode.TRACK, f'tracking {type(source).__name__}')
        return True, 'tracking'

    def set_setpoint(self, t: float, position: Sequence[float], yaw: float) -> tuple[bool, str]:
        """Move the hover point [m, W] and heading [rad] (HOVER only)."""
        values = [float(v) for v in position] + [float(yaw)]
        if len(values) != 4 or not _finite(values):
            return False, f'setpoint must be 3 finite coordinates and a finite yaw, got {values}'
        if self.mode != Mode.HOVER:
            return False, f'setpoints are accepted in HOVER only (mode {self.mode.name})'
        self.sequencer.set_hover_point(t, values[:3], values[3])
        return True, 'moving'

    def set_maneuver(self, active: bool) -> None:
        """Mark a policy maneuver in progress (the tilt limit is then suspended by default)."""
        self.maneuver = bool(active)

    def _start_blind_landing(self, t: float, reason: str) -> None:
        ref = self._last_ref
        if ref is None:
            p = self._good_pos[0] if self._good_pos is not None else (0.0, 0.0, 0.0)
            ref = Reference.hold(p)
        ground = (self.sequencer.ground[2] if self.sequencer.phase != Phase.IDLE
                  else self.config.ground_altitude)
        f = self._blind_filter
        f.set_state(t, ref)
        speed = self.config.emergency_descent_speed
        # The descent is aimed below the floor so the reference still sinks at full speed when
        # the motors go off: the floor, not the reference, stops the robot.
        after = f.config.settling_time + self.config.emergency_touchdown_margin
        goal = (ref.position[0], ref.position[1], ground - speed * after)
        f.set_target(t, goal, ref.yaw, speed=speed)
        drop = max(0.0, ref.position[2] - ground)
        self._t_blind_off = t + drop / speed + after
        self.sequencer.stop()
        self._source = None
        self.maneuver = False
        self._set_mode(t, Mode.EMERGENCY_LAND, reason)

    # -- one tick ---------------------------------------------------------------------------
    def _sanitize(self, est: Estimate) -> Estimate:
        q, om, p, v = (_as_list(est.quat), _as_list(est.omega), _as_list(est.position),
                       _as_list(est.velocity))
        att_ok = (est.attitude_healthy and _finite(q) and _finite(om)
                  and sum(x * x for x in q) > 0.0)
        pos_ok = _finite(p) and _finite(v)
        if att_ok:
            self._good_att = (q, om)
            self._bad_att = 0
        else:
            self._bad_att += 1
        if pos_ok:
            self._good_pos = (p, v)
            self._bad_pos = 0
        else:
            self._bad_pos += 1
        self._healthy = pos_ok and est.position_healthy
        if att_ok and pos_ok:
            return Estimate(est.t, p, v, q, om, est.position_healthy)
        self.nonfinite_inputs += 1
        if self._good_att is None or self._good_pos is None:
            return Estimate(est.t, p, v, q, om, False)
        (p, v), (q, om) = self._good_pos, self._good_att
        return Estimate(est.t, p, v, q, om, self._healthy)

    def step(self, t: float, estimate: Estimate, residual: Residual | None = None
             ) -> tuple[Command, tuple[float, ...]]:
        """Run one 500 Hz tick.

        Parameters
        ----------
        t
            Tick time [s] (dt is the difference to the previous tick; the first tick takes
            ``nominal_dt``; a non-increasing t is rejected and the previous output returned).
        estimate
            The fused state (may contain NaN: bridged, counted, never propagated).
        residual
            Optional policy residual (used only while flying under position feedback).

        Returns
        -------
        command
            (4,) wing-drive command; all zeros means motors off.
        telemetry
            Floats labelled by `TELEMETRY_LABELS`.

        """
        cfg = self.config
        dt = cfg.nominal_dt if self._t_prev is None else t - self._t_prev
        if not dt > 0.0:
            self.rejected_ticks += 1
            return self.command, self.telemetry
        self._t_prev = t
        est = self._sanitize(estimate)
        mode = self.mode
        if mode in FLYING:
            self._check_safety(t)
            mode = self.mode
        arc_tel = self.arc.telemetry
        if mode in (Mode.IDLE, Mode.FAILSAFE):
            command = MOTORS_OFF
        elif mode == Mode.EMERGENCY_LAND:
            ref = self._blind_filter.update(t)
            if self._bad_pos:
                # No finite velocity either: pure feedforward (s_z = 0).
                est = Estimate(est.t, est.position, ref.velocity, est.quat, est.omega, False)
            command, arc_tel = self.arc.step(t, est, ref, dt, None, blind=True)
            if t >= self._t_blind_off:
                self._set_mode(t, Mode.IDLE, 'blind landing complete: motors off')
                command = MOTORS_OFF
        else:
            ref = self._reference(t, est)
            if self.mode in (Mode.IDLE, Mode.FAILSAFE):
                command = MOTORS_OFF
            else:
                self._last_ref = ref
                command, arc_tel = self.arc.step(t, est, ref, dt, residual)
        if not _finite(command):
            self._failsafe(t, f'non-finite command {command}')
            command = MOTORS_OFF
        self.command = command
        self.telemetry = arc_tel + (
            float(self.mode), float(self.sequencer.phase), self._tilt, float(self.maneuver),
            float(self._bad_att), float(self._bad_pos),
            0.0 if command == MOTORS_OFF else 1.0)
        return command, self.telemetry

    def _check_safety(self, t: float) -> None:
        cfg = self.config
        if self._good_att is None or self._bad_att > cfg.nonfinite_attitude_ticks:
            self._failsafe(t, f'attitude estimate not finite for {self._bad_att} ticks')
            return
        w, x, y, z = self._good_att[0]
        r33 = (w * w - x * x - y * y + z * z) / (w * w + x * x + y * y + z * z)
        self._tilt = math.acos(max(-1.0, min(1.0, r33)))
        if r33 < self._cos_max_tilt and (cfg.tilt_check_in_maneuver or not self.maneuver):
            self._failsafe(t, f'tilt {self._tilt:.3f} rad beyond the limit '
                              f'{cfg.max_tilt:.3f} rad: motors off')
            return
        if self.mode == Mode.EMERGENCY_LAND:
            return
        if self._good_pos is None or self._bad_pos > cfg.nonfinite_position_ticks:
            self._start_blind_landing(
                t, f'position estimate not finite for {self._bad_pos} ticks: blind landing')
        elif not self._healthy and self._bad_pos == 0:
            if self._t_unhealthy is None:
                self._t_unhealthy = t
            if t - self._t_unhealthy > cfg.position_unhealthy_grace:
                self._start_blind_landing(
                    t, f'position estimator unhealthy (mocap lost) for '
                       f'{t - self._t_unhealthy:.3f} s: blind landing')
        else:
            self._t_unhealthy = None

    def _reference(self, t: float, est: Estimate) -> Reference:
        if self.mode == Mode.TRACK and self._source is not None:
            ref = self._source.reference(t)
            if not ref.is_finite():
                self.nonfinite_inputs += 1
                self.sequencer.hold(t, self._last_ref)
                self._source = None
                self._set_mode(t, Mode.HOVER, 'non-finite trajectory reference: hovering')
                return self.sequencer.filter.last
            if self._source.finished(t):
                self.sequencer.hold(t, ref)
                self._source = None
                self._set_mode(t, Mode.HOVER, 'trajectory finished: hovering')
            return ref
        # The touchdown check judges the cycle-averaged state (the ARC's low-passed inputs):
        # the torso's wingbeat jiggle alone is ~0.2 m/s peak.
        filtered = self.arc.filtered_state
        position, velocity = (est.position, est.velocity) if filtered is None else filtered
        ref = self.sequencer.update(t, position, velocity)
        phase = self.sequencer.phase
        if phase == Phase.DOWN:
            self._set_mode(t, Mode.IDLE, f'landed, motors off ({self.sequencer.note})')
        elif phase == Phase.IDLE:
            self._set_mode(t, Mode.IDLE, 'mission stopped')
        else:
            new = _PHASE_MODE[phase]
            if new != self.mode:
                self._set_mode(t, new, self.sequencer.note)
        return ref
