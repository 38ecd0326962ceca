"""Wingbeat modulation: the two motor voltages from the 4 commands (MODEL.md section 3).

Commands [u_z, delta_v, v_0, delta_sigma]: the left motor gets amplitude u_z + delta_v and split
cycle 0.5 - delta_sigma, the right one u_z - delta_v and 0.5 + delta_sigma, both the bias v_0.
Each waveform falls from +V to -V over the first fraction sigma of the period and rises back over
the rest (a cosine on each part), plus the bias, then is clipped to +-voltage_limit.
"""

from __future__ import annotations

import math

import numba


@numba.njit(cache=True)
def waveform(t: float, frequency: float, amplitude: float, bias: float, split: float) -> float:
    """Return one motor's unclipped drive voltage [V] at time t [s] (phase 0 at t = 0)."""
    period = 1.0 / frequency
    tau = t - math.floor(t / period) * period
    rising_from = split * period
    if tau < rising_from:
        return amplitude * math.cos(math.pi * tau / rising_from) + bias
    return amplitude * math.cos(math.pi * (tau / period - 1.0) / (1.0 - split)) + bias


@numba.njit(cache=True)
def motor_voltages(t: float, u_z: float, delta_v: float, v_0: float, delta_sigma: float,
                   frequency: float, limit: float) -> tuple[float, float]:
    """Return the clipped (left, right) motor voltages [V] at time t [s]."""
    left = waveform(t, frequency, u_z + delta_v, v_0, 0.5 - delta_sigma)
    right = waveform(t, frequency, u_z - delta_v, v_0, 0.5 + delta_sigma)
    return min(max(left, -limit), limit), min(max(right, -limit), limit)
