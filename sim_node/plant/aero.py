"""Quasi-steady blade-element aerodynamics of one flapping wing (MODEL.md section 4).

`wing_aero` is the model as a pure function of one wing's state. It is compiled with numba so the
10 kHz substep kernel calls the same code; it is equally callable from Python.

Signature (SI units, body frame B of the torso: x ventral, y left, z up)::

    wing_aero(side, p, q, r, u, v, w, stroke, stroke_rate, rotation, rotation_rate, params)
        -> (normal_force, chord_offset, span_offset, damping_moment)

- ``side``: +1.0 for the left wing, -1.0 for the right wing.
- ``p, q, r``: body angular velocity [rad/s, B]; ``u, v, w``: torso CoM velocity [m/s, B].
- ``stroke``, ``stroke_rate``: stroke angle psi [rad] and rate [rad/s] about the wing's own
  stroke axis (+z_B left, -z_B right; positive moves the tip dorsally, toward -x_B).
- ``rotation``, ``rotation_rate``: passive wing rotation theta [rad] about the leading edge
  (+y of the wing frame G for both wings; positive swings the trailing edge toward -x) and rate.
- ``params``: `pack_aero_params` output (air density, geometry, chord moments, coefficients).

Returns, in the wing frame G (origin at the hinge; x_G is the wing normal):

- ``normal_force`` F_N [N] along +x_G;
- ``chord_offset`` d_c [m] >= 0, the chordwise centre of pressure behind the leading edge, so the
  force acts at the G point (0, side * span_offset, -d_c);
- ``span_offset`` r_cp [m], the spanwise centre of pressure (R r33 / r22);
- ``damping_moment`` M_rd [N m] about +y_G (rotational damping of the wing pitch).

The aerodynamic pitching moment about the leading edge is not returned separately: the force
offset produces it (MODEL.md 4.6).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .config import Aero, Hinge

AERO_PARAMS = ('rho', 'R', 'chord', 'r00', 'r11', 'r22', 'r33', 'zcp0', 'zcp1', 'zcp2', 'zrd',
               'crd', 'cn0', 'cn1', 'cn2', 'cp0', 'cp1', 'cp2', 'cp3', 'd0', 'ds')
(I_RHO, I_R, I_CHORD, I_R00, I_R11, I_R22, I_R33, I_ZCP0, I_ZCP1, I_ZCP2, I_ZRD, I_CRD,
 I_CN0, I_CN1, I_CN2, I_CP0, I_CP1, I_CP2, I_CP3, I_D0, I_DS) = range(len(AERO_PARAMS))


def pack_aero_params(aero: Aero, hinge: Hinge) -> np.ndarray:
    """Return the float64 parameter vector `wing_aero` reads, in `AERO_PARAMS` order."""
    return np.array([
        aero.air_density, aero.wing_length, aero.mean_chord, aero.r00, aero.r11, aero.r22,
        aero.r33, aero.z_cp0, aero.z_cp1, aero.z_cp2, aero.z_rd, aero.rotational_damping,
        *aero.normal_coefficients, *aero.cop_coefficients,
        hinge.shoulder_width, hinge.stroke_plane_offset,
    ], dtype=np.float64)


@numba.njit(cache=True, fastmath=False)
def normal_coefficient(alpha: float, params: np.ndarray) -> float:
    """Return C_N(alpha) (alpha in rad)."""
    return (params[I_CN0] * math.sin(2.0 * alpha) * math.cos(alpha)
            + params[I_CN1] * math.sin(alpha)
            + params[I_CN2] * math.cos(2.0 * alpha) * math.sin(alpha))


@numba.njit(cache=True, fastmath=False)
def cop_fraction(alpha: float, params: np.ndarray) -> float:
    """Return d_cp(alpha), the chordwise centre of pressure as a fraction of the chord."""
    return (params[I_CP0] + params[I_CP1] * math.cos(alpha)
            + params[I_CP2] * math.cos(3.0 * alpha) + params[I_CP3] * math.cos(5.0 * alpha))


@numba.njit(cache=True, fastmath=False)
def wing_aero(side: float, p: float, q: float, r: float, u: float, v: float, w: float,
              stroke: float, stroke_rate: float, rotation: float, rotation_rate: float,
              params: np.ndarray) -> tuple[float, float, float, float]:
    """Quasi-steady loads on one wing; see the module docstring for the full contract."""
    d0 = params[I_D0]
    ds = params[I_DS]
    big_r = params[I_R]
    chord = params[I_CHORD]
    rho = params[I_RHO]
    cs = math.cos(stroke)
    sn = math.sin(stroke)
    # Relative-velocity coefficients, U(r) = U1 r + U0 (MODEL.md 4.2).
    uo1 = side * p * cs + q * sn
    uo0 = side * p * d0 + w
    ui1 = stroke_rate + side * r
    ui0 = side * (r * d0 * cs - (v - p * ds) * sn) - (u + q * ds) * cs
    r_cp = big_r * params[I_R33] / params[I_R22]
    ui_c = ui1 * r_cp + ui0
    uo_c = uo1 * r_cp + uo0
    # Angle of attack at the spanwise centre of pressure (MODEL.md 4.3).
    if ui_c > 0.0:
        alpha = rotation + 0.5 * math.pi - math.atan(uo_c / ui_c)
    elif ui_c < 0.0:
        alpha = rotation - 0.5 * math.pi - math.atan(uo_c / ui_c)
    else:
        alpha = rotation
    cn = normal_coefficient(alpha, params)
    a2 = ui1 * ui1 + uo1 * uo1
    a1 = 2.0 * (ui1 * ui0 + uo1 * uo0)
    a0 = ui0 * ui0 + uo0 * uo0
    r2 = big_r * big_r
    r3 = r2 * big_r
    normal = 0.5 * rho * chord * cn * (a2 * r3 * params[I_R22] + a1 * r2 * params[I_R11]
                                       + a0 * big_r * params[I_R00])
    pitch = -0.5 * rho * chord * chord * cn * cop_fraction(alpha, params) * (
        a2 * r3 * params[I_ZCP2] + a1 * r2 * params[I_ZCP1] + a0 * big_r * params[I_ZCP0])
    chord_offset = -pitch / normal if normal != 0.0 else 0.0
    damping = (-0.125 * rho * params[I_CRD] * abs(rotation_rate) * rotation_rate * big_r
               * chord ** 4 * params[I_ZRD])
    return normal, chord_offset, r_cp, damping
