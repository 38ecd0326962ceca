"""The reference record the controller tracks, and the protocol of a reference source."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class Reference:
    """What the controller tracks at one instant.

    position, velocity, acceleration, jerk: (3,) tuples of floats in W [m, m/s, m/s^2,
    m/s^3] (the torso CoM). yaw: Z-Y-X heading target [rad] (any branch; the controller wraps
    the heading error). yaw_rate: heading-rate feedforward [rad/s].
    """

    position: Vec3
    velocity: Vec3 = ZERO3
    acceleration: Vec3 = ZERO3
    jerk: Vec3 = ZERO3
    yaw: float = 0.0
    yaw_rate: float = 0.0

    @classmethod
    def hold(cls, position: Sequence[float], yaw: float = 0.0) -> Reference:
        """Return a reference at rest at `position` [m, W] with heading `yaw` [rad]."""
        x, y, z = (float(v) for v in position)
        return cls((x, y, z), yaw=float(yaw))

    def is_finite(self) -> bool:
        """Return True when every number of the record is finite."""
        total = (sum(self.position) + sum(self.velocity) + sum(self.acceleration)
                 + sum(self.jerk) + self.yaw + self.yaw_rate)
        return total - total == 0.0


class ReferenceSource(Protocol):
    """A reference generator the supervisor can track (figure-8, altitude steps, ...)."""

    def reference(self, t: float) -> Reference:
        """Return the reference at absolute time `t` [s] (called with non-decreasing t)."""

    def finished(self, t: float) -> bool:
        """Return True once the source has nothing more to fly at time `t` [s]."""
