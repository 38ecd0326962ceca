"""Altitude step filter with prescribed performance (MODEL.md 8.3, generalised).

The authors' altitude reference is a first-order lag (tau = 1.5 s) on the altitude target, its
velocity the reference's difference low-passed with tau_v = 0.05 s. Here the lag is integrated
exactly over each interval and its rate is bounded (|dz_r/dt| <= max_rate, a straight segment
followed by the exponential), and the prescribed performance is explicit: after a step at t_s the
tracking error must stay inside |z - z_r(t)| < rho(t), with rho(t) = rho_0 while the reference
is rate-limited (up to t_s + t_lin) and (rho_0 - rho_inf) exp(-(t - t_s - t_lin) / T) + rho_inf
after it, together with the reference's own bounds |dz_r/dt| <= max_rate and
|z_r - z_target| <= |z_r(t_s) - z_target| exp(-(t - t_s - t_lin) / tau).
"""

from __future__ import annotations

import math
from typing import Sequence

from flapping_flight.reference.base import Reference
from flapping_flight.reference.params import AltitudeStepConfig


class AltitudeStepFilter:
    """Altitude reference for steps; also a `ReferenceSource` holding x, y and heading.

    Parameters
    ----------
    config
        Time constants, rate bound and envelope.

    """

    def __init__(self, config: AltitudeStepConfig) -> None:
        self.config = config
        self._t = 0.0
        self._z = 0.0
        self._target = 0.0
        self._v = 0.0
        self._a = 0.0
        self._t_step = -math.inf
        self._t_linear = 0.0
        self._hold: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._last = Reference.hold((0.0, 0.0, 0.0))

    def reset(self, t: float, position: Sequence[float], yaw: float = 0.0) -> None:
        """Rest at `position` [m, W] (z is the altitude, x and y are held) with heading yaw."""
        self._t = float(t)
        self._z = self._target = float(position[2])
        self._v = self._a = 0.0
        self._t_step = -math.inf
        self._hold = (float(position[0]), float(position[1]), float(yaw))
        self._last = self._make()

    def set_target(self, t: float, altitude: float) -> None:
        """Step the altitude target to `altitude` [m, W z] at time t [s]."""
        self.update(t)
        self._target = float(altitude)
        self._t_step = float(t)
        c = self.config
        self._t_linear = max(0.0, (abs(self._target - self._z) - c.max_rate * c.time_constant)
                             / c.max_rate)

    @property
    def target(self) -> float:
        """The altitude target [m]."""
        return self._target

    def error_bound(self, t: float) -> float:
        """Return the prescribed tracking-error bound rho(t) [m].

        rho_0 while the reference is rate-limited (and from the step on), then the exponential
        decay toward rho_inf; rho_inf before any step.
        """
        c = self.config
        if t < self._t_step:
            return c.envelope_final
        age = max(0.0, t - self._t_step - self._t_linear)
        return ((c.envelope_initial - c.envelope_final)
                * math.exp(-age / c.envelope_time_constant) + c.envelope_final)

    def envelope(self, t: float) -> tuple[float, float]:
        """Return the (lower, upper) altitude band [m] at t: z_r(t) -+ rho(t) (update first)."""
        rho = self.error_bound(t)
        return self._z - rho, self._z + rho

    def update(self, t: float) -> tuple[float, float, float]:
        """Advance to t [s]; return (z_r [m], dz_r/dt [m/s], d2z_r/dt2 [m/s^2])."""
        h = t - self._t
        if h > 0.0:
            c = self.config
            z_old = self._z
            self._z = self._advance(z_old, h)
            v_raw = (self._z - z_old) / h
            alpha = h / (c.velocity_time_constant + h)
            v_new = self._v + alpha * (v_raw - self._v)
            self._a = (v_new - self._v) / h
            self._v = v_new
            self._t = float(t)
            self._last = self._make()
        return self._z, self._v, self._a

    def _advance(self, z: float, h: float) -> float:
        c = self.config
        gap = self._target - z
        linear_gap = c.max_rate * c.time_constant
        if abs(gap) > linear_gap:
            # Rate-limited segment at max_rate until the lag's own rate drops below the bound.
            t_lin = (abs(gap) - linear_gap) / c.max_rate
            step = math.copysign(c.max_rate, gap)
            if h <= t_lin:
                return z + step * h
            z += step * t_lin
            h -= t_lin
            gap = self._target - z
        return self._target - gap * math.exp(-h / c.time_constant)

    def _make(self) -> Reference:
        x, y, yaw = self._hold
        return Reference((x, y, self._z), (0.0, 0.0, self._v), (0.0, 0.0, self._a), yaw=yaw)

    def reference(self, t: float) -> Reference:
        """Return the reference at t [s] (x, y and heading held, z from the filter)."""
        self.update(t)
        return self._last

    def finished(self, t: float) -> bool:
        """Return False: an altitude-step source runs until the supervisor is told otherwise."""
        return False
