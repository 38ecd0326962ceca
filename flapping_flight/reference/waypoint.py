"""Fourth-order critically damped waypoint filter: p, v, a and jerk continuous, jerk Lipschitz.

Each channel (x, y, z in W and the heading) is the chain (s + omega)^4 p = omega^4 r driven by a
target r(t) that either jumps (a step) or moves at a constant rate toward its goal (a ramp, for
speed-bounded moves). The filter state is advanced in closed form over any interval, so the
output does not depend on the tick length: with r(t) = r0 + w t the solution is the particular
part p_p = r0 + w t - 4 w / omega plus a homogeneous part e(t) = exp(-omega t) c(t), c a cubic
fixed by the initial derivatives. The snap is a bounded function of the state, hence the jerk is
Lipschitz. This replaces the authors' second-order filter (MODEL.md 8.4, t_s = 0.02 s), whose
acceleration and jerk are finite differences.
"""

from __future__ import annotations

import math
from typing import Sequence

from flapping_flight.geometry import wrap_angle
from flapping_flight.reference.base import Reference
from flapping_flight.reference.params import WaypointConfig

_CHANNELS = 4  # x, y, z, yaw


def settling_constant(fraction: float) -> float:
    """Return omega * t_s of (s + omega)^4 for a step that settles within `fraction`.

    Solves exp(-x) (1 + x + x^2/2 + x^3/6) = fraction (the step response's remaining error,
    decreasing in x) by bisection; 0.02 gives 9.0841.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f'settling fraction must be in (0, 1), got {fraction}')
    lo, hi = 0.0, 1.0
    while math.exp(-hi) * (1.0 + hi + hi * hi / 2.0 + hi ** 3 / 6.0) > fraction:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if math.exp(-mid) * (1.0 + mid + mid * mid / 2.0 + mid ** 3 / 6.0) > fraction:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


class WaypointFilter:
    """Smooth a piecewise target (steps and constant-speed ramps) for x, y, z and heading.

    Parameters
    ----------
    config
        Settling time and band; omega = settling_constant(fraction) / settling_time.

    """

    def __init__(self, config: WaypointConfig) -> None:
        self.config = config
        self.omega = settling_constant(config.settling_fraction) / config.settling_time
        self._t = 0.0
        self._state = [[0.0, 0.0, 0.0, 0.0] for _ in range(_CHANNELS)]
        self._goal = [0.0] * _CHANNELS
        self._target = [0.0] * _CHANNELS   # the moving target at time _t
        self._rate = [0.0] * _CHANNELS     # its rate while t < _ramp_end
        self._ramp_end = 0.0
        self._last: Reference = Reference.hold((0.0, 0.0, 0.0))

    # -- set-up -------------------------------------------------------------------------------
    def reset(self, t: float, position: Sequence[float], yaw: float) -> Reference:
        """Put the filter at rest at `position` [m, W] with heading `yaw` [rad] at time t [s]."""
        values = [float(position[0]), float(position[1]), float(position[2]), float(yaw)]
        self._t = float(t)
        for i, v in enumerate(values):
            self._state[i] = [v, 0.0, 0.0, 0.0]
            self._goal[i] = v
            self._target[i] = v
            self._rate[i] = 0.0
        self._ramp_end = self._t
        self._last = self._output()
        return self._last

    def set_state(self, t: float, reference: Reference) -> None:
        """Continue from another source's reference (same p, v, a, jerk): no jump at the switch.

        The goal becomes the reference's position (a stop from the given motion).
        """
        self._t = float(t)
        chans = ((0, 0), (1, 1), (2, 2))
        for i, k in chans:
            self._state[i] = [reference.position[k], reference.velocity[k],
                              reference.acceleration[k], reference.jerk[k]]
        self._state[3] = [reference.yaw, reference.yaw_rate, 0.0, 0.0]
        for i in range(_CHANNELS):
            self._goal[i] = self._state[i][0]
            self._target[i] = self._state[i][0]
            self._rate[i] = 0.0
        self._ramp_end = self._t
        self._last = self._output()

    def set_target(self, t: float, position: Sequence[float], yaw: float,
                   speed: float | None = None) -> None:
        """Aim at a new goal from time t [s].

        Parameters
        ----------
        t
            Time the new goal takes effect [s]; the filter is first advanced to t.
        position
            (3,) goal [m, W].
        yaw
            Goal heading [rad]; the branch nearest the current heading is taken.
        speed
            None: the target steps to the goal. Otherwise the target moves from the filter's
            current position to the goal along a straight line at this speed [m/s] (the heading
            still steps).

        """
        if t > self._t:
            self.update(t)
        x, y, z = float(position[0]), float(position[1]), float(position[2])
        yaw_goal = self._state[3][0] + wrap_angle(float(yaw) - self._state[3][0])
        goal = (x, y, z, yaw_goal)
        for i in range(_CHANNELS):
            self._goal[i] = goal[i]
            self._rate[i] = 0.0
        self._target[3] = yaw_goal
        if speed is None or speed <= 0.0:
            self._target[:3] = [x, y, z]
            self._ramp_end = self._t
            return
        start = [self._state[i][0] for i in range(3)]
        delta = [goal[i] - start[i] for i in range(3)]
        dist = math.sqrt(delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2)
        if dist <= 0.0:
            self._target[:3] = [x, y, z]
            self._ramp_end = self._t
            return
        duration = dist / speed
        for i in range(3):
            self._target[i] = start[i]
            self._rate[i] = delta[i] / duration
        self._ramp_end = self._t + duration

    # -- queries ------------------------------------------------------------------------------
    @property
    def goal(self) -> tuple[float, float, float, float]:
        """Return the current goal: x, y, z [m, W] and the heading [rad]."""
        g = self._goal
        return g[0], g[1], g[2], g[3]

    @property
    def last(self) -> Reference:
        """The reference returned by the last `update` (or set-up call)."""
        return self._last

    def ramp_done(self, t: float) -> bool:
        """Return True when the moving target has reached the goal by time t [s]."""
        return t >= self._ramp_end

    def distance_to_goal(self) -> float:
        """Return the distance [m] from the filter position to the goal (x, y, z)."""
        s, g = self._state, self._goal
        return math.sqrt((s[0][0] - g[0]) ** 2 + (s[1][0] - g[1]) ** 2 + (s[2][0] - g[2]) ** 2)

    def arrived(self, t: float, tolerance: float) -> bool:
        """Return True when the ramp is over and the position is within `tolerance` [m]."""
        return self.ramp_done(t) and self.distance_to_goal() < tolerance

    # -- propagation --------------------------------------------------------------------------
    def update(self, t: float) -> Reference:
        """Advance the filter to time t [s] (no-op for t <= the last time); return the output."""
        h = t - self._t
        if not h > 0.0:
            return self._last
        if self._ramp_end > self._t:
            h1 = min(h, self._ramp_end - self._t)
            self._advance(h1, ramp=True)
            if self._t + h1 >= self._ramp_end:
                for i in range(3):
                    self._target[i] = self._goal[i]
                    self._rate[i] = 0.0
            h -= h1
            self._t += h1
        if h > 0.0:
            self._advance(h, ramp=False)
            self._t += h
        self._last = self._output()
        return self._last

    def _advance(self, h: float, ramp: bool) -> None:
        w = self.omega
        decay = math.exp(-w * h)
        w2, w3 = w * w, w * w * w
        for i in range(_CHANNELS):
            rate = self._rate[i] if ramp else 0.0
            r0 = self._target[i]
            p, v, a, j = self._state[i]
            # Homogeneous part relative to the particular solution of the ramp target.
            e0 = p - (r0 - 4.0 * rate / w)
            e1 = v - rate
            e2, e3 = a, j
            c0 = e0
            c1 = e1 + w * e0
            c2 = e2 + 2.0 * w * e1 + w2 * e0
            c3 = e3 + 3.0 * w * e2 + 3.0 * w2 * e1 + w3 * e0
            z0 = c0 + h * (c1 + h * (c2 / 2.0 + h * c3 / 6.0))
            z1 = c1 + h * (c2 + h * c3 / 2.0)
            z2 = c2 + h * c3
            z3 = c3
            e0 = decay * z0
            e1 = decay * (z1 - w * z0)
            e2 = decay * (z2 - 2.0 * w * z1 + w2 * z0)
            e3 = decay * (z3 - 3.0 * w * z2 + 3.0 * w2 * z1 - w3 * z0)
            r1 = r0 + rate * h
            self._state[i] = [e0 + r1 - 4.0 * rate / w, e1 + rate, e2, e3]
            if ramp:
                self._target[i] = r1

    def _output(self) -> Reference:
        s = self._state
        return Reference((s[0][0], s[1][0], s[2][0]), (s[0][1], s[1][1], s[2][1]),
                         (s[0][2], s[1][2], s[2][2]), (s[0][3], s[1][3], s[2][3]),
                         s[3][0], s[3][1])

    def snap(self) -> tuple[float, float, float, float]:
        """Return the fourth derivative of each channel now (x, y, z, yaw), for checks."""
        w = self.omega
        out = []
        for i in range(_CHANNELS):
            p, v, a, j = self._state[i]
            rate = self._rate[i] if self._ramp_end > self._t else 0.0
            e0 = p - (self._target[i] - 4.0 * rate / w)
            e1 = v - rate
            out.append(-(4.0 * w * j + 6.0 * w * w * a + 4.0 * w ** 3 * e1 + w ** 4 * e0))
        return out[0], out[1], out[2], out[3]
