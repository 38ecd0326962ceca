"""Figure-8 trajectory with analytic derivatives up to jerk (issue 4).

x = cx + a_x sin(2 pi s / T), y = cy + a_y sin(4 pi s / T), z = altitude, with s(t) a time warp
whose rate ramps from 0 to 1 over the ramp time (quintic smoothstep ds/dt = 10u^3 - 15u^4 +
6u^5), stays at 1, and ramps back to 0, so the trajectory starts and ends at rest at (cx, cy)
with continuous position, velocity, acceleration and jerk. With ramp_time = 0 it is the plain
figure (s = t), which starts at full speed.
"""

from __future__ import annotations

import math

from flapping_flight.reference.base import Reference
from flapping_flight.reference.params import Figure8Config


def _warp_in(u: float, ramp: float) -> tuple[float, float, float, float]:
    """Return s, ds/dt, d2s/dt2, d3s/dt3 of the speed-up at u = t / ramp in [0, 1]."""
    u2, u3 = u * u, u * u * u
    s = ramp * (2.5 * u3 * u - 3.0 * u3 * u2 + u3 * u3)
    s1 = 10.0 * u3 - 15.0 * u3 * u + 6.0 * u3 * u2
    s2 = (30.0 * u2 - 60.0 * u3 + 30.0 * u2 * u2) / ramp
    s3 = (60.0 * u - 180.0 * u2 + 120.0 * u3) / (ramp * ramp)
    return s, s1, s2, s3


class Figure8:
    """The figure-8 as a `ReferenceSource` started at `t_start`.

    Parameters
    ----------
    config
        Amplitudes, period, altitude, centre, heading, laps, ramp time.
    t_start
        Absolute time [s] of the trajectory's start.

    """

    def __init__(self, config: Figure8Config, t_start: float = 0.0) -> None:
        if config.laps * config.period < config.ramp_time:
            raise ValueError(
                f'figure8: laps * period ({config.laps * config.period} s) must be at least '
                f'ramp_time ({config.ramp_time} s)')
        self.config = config
        self.t_start = float(t_start)
        self._s_end = config.laps * config.period
        self.duration = self._s_end + config.ramp_time

    def start_point(self) -> tuple[float, float, float]:
        """Return the (rest) start and end point [m, W]."""
        c = self.config
        return c.center[0], c.center[1], c.altitude

    def warp(self, tau: float) -> tuple[float, float, float, float]:
        """Return the warped time s and its first three derivatives at tau = t - t_start."""
        ramp = self.config.ramp_time
        if tau <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        if tau >= self.duration:
            return self._s_end, 0.0, 0.0, 0.0
        if ramp <= 0.0:
            return tau, 1.0, 0.0, 0.0
        if tau < ramp:
            return _warp_in(tau / ramp, ramp)
        if tau > self.duration - ramp:
            s, s1, s2, s3 = _warp_in((self.duration - tau) / ramp, ramp)
            return self._s_end - s, s1, -s2, s3
        return 0.5 * ramp + (tau - ramp), 1.0, 0.0, 0.0

    def reference(self, t: float) -> Reference:
        """Return the reference at absolute time t [s]."""
        c = self.config
        s, s1, s2, s3 = self.warp(t - self.t_start)
        out = []
        for amp, k in ((c.amplitude[0], 1.0), (c.amplitude[1], 2.0)):
            w = 2.0 * math.pi * k / c.period
            sn, cs = math.sin(w * s), math.cos(w * s)
            f0, f1, f2, f3 = amp * sn, amp * w * cs, -amp * w * w * sn, -amp * w ** 3 * cs
            out.append((f0, f1 * s1, f2 * s1 * s1 + f1 * s2,
                        f3 * s1 ** 3 + 3.0 * f2 * s1 * s2 + f1 * s3))
        (x0, x1, x2, x3), (y0, y1, y2, y3) = out
        return Reference((c.center[0] + x0, c.center[1] + y0, c.altitude), (x1, y1, 0.0),
                         (x2, y2, 0.0), (x3, y3, 0.0), c.yaw, 0.0)

    def finished(self, t: float) -> bool:
        """Return True once the figure (with its slow-down) is complete."""
        return t - self.t_start >= self.duration
