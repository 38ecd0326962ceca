"""Takeoff -> hover -> land mission: the reference from the ground to a hover point and back.

The mission starts on the ground. Takeoff ramps the target straight up at the climb speed to
the hover altitude (through the fourth-order `WaypointFilter`, so p, v, a and jerk stay
continuous); hover holds the point (it can be moved at the transit speed) for the hover duration
or until `land` is called; landing ramps the target down at the descent speed to the altitude the
robot took off from. The motors go off (phase DOWN) once the landing reference is
within `touchdown_error` of the ground, the estimate is within `touchdown_error` of the reference
laterally and of the takeoff altitude vertically and slower than `touchdown_speed`, all for
`touchdown_hold`; if the floor pins a lateral offset, only the vertical error counts after
`touchdown_timeout`.
"""

from __future__ import annotations

import enum
import math
from typing import Sequence

from flapping_flight.reference.base import Reference
from flapping_flight.reference.params import SequencerConfig, WaypointConfig
from flapping_flight.reference.waypoint import WaypointFilter


class Phase(enum.IntEnum):
    """Mission phase; the value is what telemetry carries."""

    IDLE = 0
    TAKEOFF = 1
    HOVER = 2
    LAND = 3
    DOWN = 4


class Sequencer:
    """Mission reference generator.

    Parameters
    ----------
    config
        Mission heights, speeds and touchdown conditions.
    waypoint
        The smoothing filter's settling time.

    """

    def __init__(self, config: SequencerConfig, waypoint: WaypointConfig) -> None:
        self.config = config
        self.filter = WaypointFilter(waypoint)
        self.phase = Phase.IDLE
        self.note = ''
        self._ground = (0.0, 0.0, 0.0)
        self._hover_duration: float | None = None
        self._t_hover = 0.0
        self._t_settled: float | None = None
        self._t_ok: float | None = None

    @property
    def motors_on(self) -> bool:
        """True while flying (takeoff, hover, land)."""
        return self.phase in (Phase.TAKEOFF, Phase.HOVER, Phase.LAND)

    @property
    def ground(self) -> tuple[float, float, float]:
        """Where the robot took off from [m, W]."""
        return self._ground

    def start(self, t: float, position: Sequence[float], yaw: float,
              hover_duration: float | None = None, hover_altitude: float | None = None) -> None:
        """Begin a takeoff from rest at `position` [m, W] with heading `yaw` [rad] at t [s].

        Parameters
        ----------
        t, position, yaw
            Time and the estimated pose on the ground.
        hover_duration
            Hover time before the automatic landing [s]; None hovers until `land`.
        hover_altitude
            Hover height [m, W z]; None takes the configured one.

        """
        c = self.config
        x, y, z = (float(v) for v in position)
        self._ground = (x, y, z)
        self._hover_duration = hover_duration
        alt = c.hover_altitude if hover_altitude is None else float(hover_altitude)
        self.filter.reset(t, (x, y, z), yaw)
        self.filter.set_target(t, (x, y, alt), yaw, speed=c.climb_speed)
        self.phase = Phase.TAKEOFF
        self.note = 'takeoff'
        self._t_settled = self._t_ok = None

    def land(self, t: float) -> None:
        """Descend from the current reference to the takeoff altitude, below the current x, y."""
        if self.phase not in (Phase.TAKEOFF, Phase.HOVER):
            return
        ref = self.filter.update(t)
        x, y, _z, yaw = self.filter.goal
        if self.phase == Phase.TAKEOFF:
            x, y = ref.position[0], ref.position[1]
        self.filter.set_target(t, (x, y, self._ground[2]), yaw, speed=self.config.descent_speed)
        self.phase = Phase.LAND
        self.note = 'landing'
        self._t_settled = self._t_ok = None

    def hold(self, t: float, reference: Reference) -> None:
        """Hover from another source's reference without a jump (after tracking a trajectory)."""
        self.filter.set_state(t, reference)
        self.phase = Phase.HOVER
        self._t_hover = float(t)
        self._hover_duration = None
        self.note = 'hover'

    def set_hover_point(self, t: float, position: Sequence[float], yaw: float) -> bool:
        """Move the hover point (only while hovering) at the transit speed; return success."""
        if self.phase != Phase.HOVER:
            return False
        self.filter.set_target(t, position, yaw, speed=self.config.transit_speed)
        return True

    def stop(self) -> None:
        """Abandon the mission (motors off by the caller); back to IDLE."""
        self.phase = Phase.IDLE
        self.note = 'stopped'

    def update(self, t: float, position: Sequence[float],
               velocity: Sequence[float] = (0.0, 0.0, 0.0)) -> Reference:
        """Advance to t [s] given the estimated position [m, W] and velocity [m/s, W].

        Returns the reference (at rest at the last point once the phase is IDLE or DOWN).
        """
        c = self.config
        ref = self.filter.update(t)
        if self.phase == Phase.TAKEOFF:
            if self.filter.arrived(t, c.arrival_tolerance):
                self.phase = Phase.HOVER
                self._t_hover = t
                self.note = 'hover'
        elif self.phase == Phase.HOVER:
            if (self._hover_duration is not None
                    and t - self._t_hover >= self._hover_duration):
                self.land(t)
                ref = self.filter.last
        elif self.phase == Phase.LAND:
            self._check_touchdown(t, ref, position, velocity)
        return ref

    def _check_touchdown(self, t: float, ref: Reference, position: Sequence[float],
                         velocity: Sequence[float]) -> None:
        c = self.config
        # The check starts once the descent reference is within touchdown_error of the ground,
        # not only once it has settled: the floor (the base, tilted by the trim attitude) stops
        # the robot about then, and a robot left thrusting on its base skids.
        if ref.position[2] > self._ground[2] + c.touchdown_error:
            return
        if self._t_settled is None:
            self._t_settled = t
        ex = abs(position[0] - ref.position[0])
        ey = abs(position[1] - ref.position[1])
        ez = abs(position[2] - self._ground[2])
        speed = math.sqrt(velocity[0] ** 2 + velocity[1] ** 2 + velocity[2] ** 2)
        slow = speed < c.touchdown_speed
        all_ok = slow and max(ex, ey, ez) < c.touchdown_error
        late = t - self._t_settled >= c.touchdown_timeout
        if all_ok or (late and slow and ez < c.touchdown_error):
            if self._t_ok is None:
                self._t_ok = t
            if t - self._t_ok >= c.touchdown_hold:
                self.phase = Phase.DOWN
                self.note = (f'down: errors x {ex * 1e3:.1f} y {ey * 1e3:.1f} z {ez * 1e3:.1f} mm'
                             + ('' if all_ok else ' (lateral error pinned by the floor)'))
        else:
            self._t_ok = None
