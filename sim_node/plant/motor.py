"""Quasi-static DC motor with gearbox, one per wing (MODEL.md section 2).

The rotor inertia is not part of this torque: it is the stroke joint's armature N^2 eta J_m in
the MuJoCo model (MODEL.md 2 [REC]), which is equivalent and unconditionally stable.
"""

from __future__ import annotations

import numba
import numpy as np

from .config import Motor

MOTOR_PARAMS = ('kt', 'gear', 'efficiency', 'friction', 'damping')
I_KT, I_GEAR, I_EFF, I_FRICTION, I_DAMPING = range(len(MOTOR_PARAMS))


def pack_motor_params(motor: Motor) -> np.ndarray:
    """Return the float64 vector `stroke_torque` reads, in `MOTOR_PARAMS` order."""
    return np.array([motor.torque_constant, motor.gear_ratio, motor.efficiency, motor.friction,
                     motor.damping], dtype=np.float64)


@numba.njit(cache=True)
def stroke_torque(voltage: float, stroke_rate: float, resistance: float,
                  params: np.ndarray) -> float:
    """Return the output torque on the stroke joint [N m] for a voltage [V] and rate [rad/s].

    tau = N eta (K_t (V - K_t N psi_dot) / R - c_m N psi_dot - f_m sgn(psi_dot)).
    """
    kt = params[I_KT]
    gear = params[I_GEAR]
    omega_m = gear * stroke_rate
    current = (voltage - kt * omega_m) / resistance
    sign = 1.0 if stroke_rate > 0.0 else (-1.0 if stroke_rate < 0.0 else 0.0)
    motor = kt * current - params[I_DAMPING] * omega_m - params[I_FRICTION] * sign
    return gear * params[I_EFF] * motor
