"""The quasi-steady wing model against an independent blade-element integration.

The reference below re-derives each blade element's velocity from rigid-body kinematics
(v + omega x r_P + stroke motion), integrates the normal force and the pitching moment along the
span numerically with a chord distribution whose moments match the vehicle's, and compares with
the closed-form `wing_aero` (MODEL.md 4).
"""

import math

import numpy as np
import pytest

from sim_node.plant import load_plant_config
from sim_node.plant.physics import pack_aero_params, wing_aero

CFG = load_plant_config()
AERO = CFG.vehicle.aero
HINGE = CFG.vehicle.hinge
PARAMS = pack_aero_params(AERO, HINGE)


def chord_polynomials():
    """Return c(r) and c2(r) as quadratic polynomials matching the chord moments."""
    big_r, cbar = AERO.wing_length, AERO.mean_chord
    moments = [AERO.r00, AERO.r11, AERO.r22]
    sq_moments = [AERO.z_cp0, AERO.z_cp1, AERO.z_cp2]
    # int_0^R c(r) r^k dr = cbar R^(k+1) r_kk for k = 0, 1, 2, with c = sum b_j r^j.
    mat = np.array([[big_r ** (j + k + 1) / (j + k + 1) for j in range(3)] for k in range(3)])
    b = np.linalg.solve(mat, [cbar * big_r ** (k + 1) * m for k, m in enumerate(moments)])
    b2 = np.linalg.solve(mat, [cbar ** 2 * big_r ** (k + 1) * m
                               for k, m in enumerate(sq_moments)])
    return np.poly1d(b[::-1]), np.poly1d(b2[::-1])


def reference(side, rates, vel, stroke, stroke_rate, rotation):
    """Integrate normal force and pitching moment along the span (trapezoid, 4001 points)."""
    big_r = AERO.wing_length
    c, c2 = chord_polynomials()
    omega = np.asarray(rates)
    e_span = np.array([-math.sin(stroke), side * math.cos(stroke), 0.0])
    e_in = np.array([-math.cos(stroke), -side * math.sin(stroke), 0.0])
    hinge = np.array([0.0, side * HINGE.shoulder_width, HINGE.stroke_plane_offset])
    r_cp = big_r * AERO.r33 / AERO.r22
    radii = np.linspace(0.0, big_r, 4001)

    def element_velocity(r):
        point = hinge + r * e_span
        return np.asarray(vel) + np.cross(omega, point) + r * stroke_rate * e_in

    v_cp = element_velocity(r_cp)
    ui, uo = v_cp @ e_in, v_cp[2]
    alpha = rotation + math.copysign(math.pi / 2, ui) - math.atan(uo / ui)
    cn = 1.8 * math.sin(2 * alpha) * math.cos(alpha) + 1.95 * math.sin(alpha) \
        - 1.5 * math.cos(2 * alpha) * math.sin(alpha)
    dcp = 0.46 - 0.332 * math.cos(alpha) - 0.037 * math.cos(3 * alpha) \
        - 0.013 * math.cos(5 * alpha)
    u2 = np.array([(element_velocity(r) @ e_in) ** 2 + element_velocity(r)[2] ** 2
                   for r in radii])
    force = 0.5 * AERO.air_density * cn * np.trapezoid(c(radii) * u2, radii)
    moment = -0.5 * AERO.air_density * cn * dcp * np.trapezoid(c2(radii) * u2, radii)
    return force, moment, r_cp


CASES = [
    (1.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 200.0, -0.6),
    (-1.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.3, -150.0, 0.5),
    (1.0, (3.0, -2.0, 5.0), (0.4, -0.3, 0.2), 0.7, 120.0, -0.7),
    (-1.0, (-4.0, 1.5, -6.0), (-0.2, 0.5, -0.6), -0.9, 80.0, 0.2),
    (1.0, (1.0, 2.0, 3.0), (1.0, 0.0, -1.0), 1.2, -220.0, 0.78),
]


@pytest.mark.parametrize('side,rates,vel,stroke,stroke_rate,rotation', CASES)
def test_wing_aero_matches_blade_element_integration(side, rates, vel, stroke, stroke_rate,
                                                     rotation):
    normal, dc, rcp, _ = wing_aero(side, *rates, *vel, stroke, stroke_rate, rotation, 0.0,
                                   PARAMS)
    f_ref, m_ref, rcp_ref = reference(side, rates, vel, stroke, stroke_rate, rotation)
    assert normal == pytest.approx(f_ref, rel=1e-6)
    assert -dc * normal == pytest.approx(m_ref, rel=1e-6)
    assert rcp == pytest.approx(rcp_ref) == pytest.approx(0.0506972, abs=1e-6)


def test_pure_stroke_values_and_signs():
    """Wing moving dorsally (-x) with the rotation at its stop: force opposes the motion."""
    normal, dc, _, _ = wing_aero(1.0, 0, 0, 0, 0, 0, 0, 0.0, 200.0, -math.pi / 4, 0.0, PARAMS)
    # alpha = 45 deg, C_N(45) = 2.652, d_cp(45) from MODEL.md 4.4.
    u2 = 200.0 ** 2
    expect = 0.5 * AERO.air_density * AERO.mean_chord * 2.652 * u2 * AERO.wing_length ** 3 \
        * AERO.r22
    assert normal == pytest.approx(expect, rel=2e-4)
    assert normal > 0.0 and dc > 0.0
    # The pitching moment about the leading edge drives the rotation negative (MODEL.md 0.1).
    assert -dc * normal < 0.0


def test_rotational_damping_opposes_rotation():
    _, _, _, damp_pos = wing_aero(1.0, 0, 0, 0, 0, 0, 0, 0.0, 100.0, 0.0, 300.0, PARAMS)
    _, _, _, damp_neg = wing_aero(1.0, 0, 0, 0, 0, 0, 0, 0.0, 100.0, 0.0, -300.0, PARAMS)
    expect = 0.125 * AERO.air_density * 5.0 * 300.0 ** 2 * AERO.wing_length \
        * AERO.mean_chord ** 4 * AERO.z_rd
    assert damp_pos == pytest.approx(-expect) and damp_neg == pytest.approx(expect)


def test_coefficients_match_model_md():
    from sim_node.plant.physics import cop_fraction, normal_coefficient
    assert normal_coefficient(math.pi / 2, PARAMS) == pytest.approx(3.45)
    assert normal_coefficient(math.pi / 4, PARAMS) == pytest.approx(2.652, abs=1e-3)
    assert cop_fraction(math.pi / 2, PARAMS) == pytest.approx(0.46)
    assert cop_fraction(0.0, PARAMS) == pytest.approx(0.078)
