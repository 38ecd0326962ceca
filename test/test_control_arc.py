"""ARC law, one tick at a time: MODEL.md 8.3-8.5 known answers, the bug fixes and the clips."""

import dataclasses
import math

from flapping_flight.control.arc import _project, Arc, TELEMETRY_LABELS
from flapping_flight.control.inputs import Estimate, Residual
from flapping_flight.control.params import derive_gains, load_controller_params
from flapping_flight.geometry import euler_to_quat, euler_to_rot
from flapping_flight.reference import Reference
import numpy as np
import pytest

PARAMS = load_controller_params()
CFG = PARAMS.arc
DT = 0.002
L = {k: i for i, k in enumerate(TELEMETRY_LABELS)}
# The authors' torque-loop gains and initial trims (MODEL.md 8.4), where stack.yaml retunes them
# for the MuJoCo plant: the known answers of the tables are checked with the authors' values.
# The authors' attitude loops (MODEL.md 8.4 table): their k_s1, trims and yaw trim range, and
# no clip of s in the adaptation law.
FLAPPY = dataclasses.replace(CFG, attitude=dataclasses.replace(
    CFG.attitude, k_s1_per_gain=(0.7, 0.9, 0.001), tau_initial=(-0.2788e-3, 0.1009e-3, 0.099e-3),
    tau_min=(-0.7e-3, -0.25e-3, -0.1e-3), tau_max=(0.7e-3, 0.25e-3, 0.1e-3),
    adaptation_s_limit=(1e12, 1e12, 1e12)))


def _options(**kw):
    return dataclasses.replace(CFG, options=dataclasses.replace(CFG.options, **kw))


def _est(p=(0.0, 0.0, 0.4), v=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    return Estimate(0.0, list(p), list(v), list(euler_to_quat(*rpy)), list(w), True)


HOVER = Reference((0.0, 0.0, 0.4))


def test_derived_gains_match_the_authors_tables():
    g = derive_gains(FLAPPY)
    assert g.h_z == pytest.approx(0.115)
    assert g.eps_z == pytest.approx(0.092)
    assert g.k_robust_z == pytest.approx(0.035938, rel=1e-4)
    assert g.gamma_z == pytest.approx((4.6543e-3, 0.0, 5.3151e-2), rel=1e-4)
    assert g.k_s1 == pytest.approx((6.3476e-4, 2.8791e-4, 1.8401e-6), rel=1e-4)
    assert g.h == pytest.approx((2.6e-3, 1.2e-3, 0.44e-3))
    assert g.k_robust == pytest.approx((1.69e-5, 3.6e-6, 4.84e-7), rel=1e-4)
    assert g.gamma == pytest.approx((422.425, 2500.755, 5.46016), rel=1e-5)
    assert g.gamma_tau == pytest.approx((8.2795e-4, 6.2519e-4, 4.9141e-7), rel=1e-4)
    assert g.gamma_d == pytest.approx((4.2242e-4, 6.2519e-4, 8.7363e-9), rel=1e-4)
    volts_per_s = [g.k_total[i] / CFG.force_map.k_t[i] for i in range(3)]
    assert volts_per_s == pytest.approx((0.7186, 0.9113, 1.263e-3), rel=1e-3)
    for rc, alpha in ((g.rc_position, 0.024517), (g.rc_attitude, 0.200849)):
        assert DT / (rc + DT) == pytest.approx(alpha, rel=1e-4)


def test_first_tick_at_rest_is_the_feedforward():
    arc = Arc(FLAPPY)
    cmd, tel = arc.step(0.0, _est(), HOVER, DT)
    fm, th = CFG.force_map, CFG.altitude.theta_initial
    # u_z = V_s + (m g - d_z) / K_Fz: 9.64 V with the ARC's 12 g and d_z = 0.1 mN.
    assert cmd[0] == pytest.approx(fm.v_s + (th[0] * CFG.gravity - th[2]) / fm.k_fz, rel=1e-12)
    assert cmd[0] == pytest.approx(9.640, abs=1e-3)
    # Trims only: -tau_0 / K = (+0.307 V, -0.315 V, -0.0538), MODEL.md 8.4 table.
    assert cmd[1:] == pytest.approx((0.307, -0.315, -0.0538), abs=1e-3)
    assert tel[L['s_z']] == 0.0 and tel[L['thrust']] == pytest.approx(
        fm.k_fz * (cmd[0] - fm.v_s))
    assert len(tel) == len(TELEMETRY_LABELS)


@pytest.mark.parametrize('est, channel, sign', [
    (_est(w=(0.5, 0.0, 0.0)), 1, -1),          # rolling right -> oppose with delta_v < 0
    (_est(w=(0.0, 0.5, 0.0)), 2, -1),          # pitching -> v_0 < 0
    (_est(rpy=(0.0, 0.0, 0.1)), 3, -1),        # heading error +0.1 rad -> delta_sigma < 0
    (_est(p=(0.05, 0.0, 0.4)), 2, -1),         # +x error: pitch down (thrust toward -x)
    (_est(p=(0.0, 0.05, 0.4)), 1, +1),         # +y error: roll right (thrust toward -y)
    (_est(p=(0.0, 0.0, 0.45)), 0, -1),         # too high: less thrust
])
def test_feedback_signs(est, channel, sign):
    base, _ = Arc(CFG).step(0.0, _est(), HOVER, DT)
    cmd, _ = Arc(CFG).step(0.0, est, HOVER, DT)
    assert sign * (cmd[channel] - base[channel]) > 0.0


def test_generalised_setpoint_is_translation_invariant():
    shift = np.array([0.3, -0.2, 0.25])
    a, b = Arc(CFG), Arc(CFG)
    rng = np.random.default_rng(3)
    for k in range(200):
        p = np.array([0.01, -0.02, 0.4]) + 0.01 * rng.normal(size=3)
        v = 0.05 * rng.normal(size=3)
        rpy = 0.05 * rng.normal(size=3)
        ref = Reference((0.0, 0.0, 0.4), (0.01, 0.0, 0.0), (0.0, 0.02, 0.0), (0.1, 0.0, 0.0),
                        0.0)
        moved = Reference(tuple(np.add(ref.position, shift)), ref.velocity, ref.acceleration,
                          ref.jerk, ref.yaw)
        ca, _ = a.step(k * DT, _est(p, v, rpy), ref, DT)
        cb, _ = b.step(k * DT, _est(p + shift, v, rpy), moved, DT)
        assert ca == pytest.approx(cb, abs=1e-9)


def test_b1_r12_entry():
    rpy = (0.3, 0.2, 0.5)
    est = _est(p=(0.0, 0.04, 0.4), rpy=rpy)         # a y error: jerk along y only (and z)
    rot = euler_to_rot(*rpy)
    for bug in (False, True):
        arc = Arc(_options(flappy_r12_bug=bug))
        _, tel = arc.step(0.0, est, HOVER, DT)
        j = np.array([tel[L['jerk_eq_x']], tel[L['jerk_eq_y']], tel[L['jerk_eq_z']]])
        col = rot[:, 1].copy()
        if bug:
            cr, sp, cy, sy = math.cos(rpy[0]), math.sin(rpy[1]), math.cos(rpy[2]), math.sin(
                rpy[2])
            col[0] = cy * sp * cr - sy * cr
        k = CFG.force_map.mass_nominal / tel[L['thrust']]
        assert tel[L['omega_eq_x']] == pytest.approx(k * j @ col, rel=1e-9)
    # The bug changes R12 by cy sp (cr - sr): here a visible difference.
    assert abs(math.cos(0.5) * math.sin(0.2) * (math.cos(0.3) - math.sin(0.3))) > 0.1


def test_b9_yaw_through_pi():
    def run(**opt):
        arc = Arc(_options(**opt))
        yaws = np.r_[np.linspace(3.0, math.pi, 10), np.linspace(-math.pi, -3.0, 10)[1:]]
        out = []
        for k, yaw in enumerate(yaws):
            _, tel = arc.step(k * DT, _est(rpy=(0.0, 0.0, yaw)), Reference(
                (0.0, 0.0, 0.4), yaw=-3.0), DT)
            out.append((tel[L['yaw_f']], tel[L['e_yaw']], arc.command[3]))
        return np.array(out)
    fixed = run()
    # Unwrapped before filtering: the filtered yaw moves on from 3.0 past pi (no swing to 0).
    assert np.all(np.diff(fixed[:, 0]) > 0) and fixed[-1, 0] > math.pi
    # Wrapped error: heading 3.0 -> 3.28 vs target -3.0 (= 3.28): the error shrinks to ~0.
    assert np.all(np.abs(fixed[:, 1]) < 0.3) and abs(fixed[-1, 1]) < 0.1
    flappy = run(flappy_yaw_filter_wrapped=True, flappy_heading_error_unwrapped=True)
    # The wrapped input jumps -2 pi: the low-passed yaw swings toward 0 and e_psi ~ 6 rad.
    assert flappy[-1, 0] < 1.0
    assert abs(flappy[0, 1]) > 5.0 and abs(flappy[0, 2]) == pytest.approx(
        CFG.output_upper[3])


def test_b10_thrust_floor():
    est = _est(p=(0.0, 0.05, 1.4))      # 1 m too high: u_z clips at 0, below V_s
    fixed_cmd, fixed = Arc(CFG).step(0.0, est, HOVER, DT)
    assert fixed_cmd[0] == 0.0
    assert fixed[L['thrust']] == CFG.lateral.thrust_floor
    _, flappy = Arc(_options(flappy_thrust_unfloored=True)).step(0.0, est, HOVER, DT)
    assert flappy[L['thrust']] == pytest.approx(-CFG.force_map.k_fz * CFG.force_map.v_s)
    # m / F_z flips sign with the unfloored (negative) thrust: the lateral law reverses.
    assert fixed[L['omega_eq_x']] * flappy[L['omega_eq_x']] < 0.0


def test_b12_regressor_terms():
    w = (0.3, -0.4, 0.8)
    est = _est(w=w)
    off, _ = Arc(CFG).step(0.0, est, HOVER, DT)
    on, _ = Arc(_options(regressor_model_terms=True)).step(0.0, est, HOVER, DT)
    ix, iy, iz = CFG.force_map.inertia
    p, q, r = w      # the filters start at the first sample: the filtered rates are these
    model = (-(iz - iy) * q * r, -(iz - ix) * p * r, -(iy - ix) * p * q)
    for i in range(3):
        assert on[i + 1] - off[i + 1] == pytest.approx(-model[i] / CFG.force_map.k_t[i],
                                                       rel=1e-9)


def test_bad_dt_is_rejected_and_nothing_changes():
    arc = Arc(CFG)
    cmd, tel = arc.step(0.0, _est(), HOVER, DT)
    state = (arc.m_hat, arc.dz_hat, list(arc.tau_hat), list(arc.d_hat))
    for dt in (0.0, -DT, math.nan, CFG.max_dt * 1.5, math.inf):
        c2, t2 = arc.step(0.1, _est(p=(0.3, 0.3, 0.1)), HOVER, dt)
        assert c2 == cmd and t2 is tel
    assert arc.rejected_dt == 5
    assert state == (arc.m_hat, arc.dz_hat, list(arc.tau_hat), list(arc.d_hat))


def test_residual_sum_clip_and_staleness():
    r = CFG.residual
    arc = Arc(CFG)
    base, _ = arc.step(0.0, _est(), HOVER, DT)
    arc = Arc(CFG)
    res = Residual(0.0, (8.0, 3.0, -3.5, 0.15))
    cmd, tel = arc.step(0.0, _est(), HOVER, DT, res)
    # Sum then clip to [0, 18] x [-3, 3] x [-3.5, 3.5] x [-0.15, 0.15] (not the ARC clips).
    assert cmd[0] == pytest.approx(min(r.upper[0], base[0] + 8.0))
    assert cmd[1] == r.upper[1] and cmd[2] == r.lower[2] and cmd[3] == pytest.approx(
        base[3] + 0.15)
    assert tel[L['residual_used']] == 1.0
    arc = Arc(CFG)
    cmd, _ = arc.step(0.0, _est(), HOVER, DT, Residual(0.0, (12.0, 0.0, 0.0, 0.0)))
    assert cmd[0] == r.upper[0] == 18.0
    for stale in (Residual(-r.max_age - 1e-4, (1.0, 0.0, 0.0, 0.0)),
                  Residual(r.max_age + 1e-4, (1.0, 0.0, 0.0, 0.0)),
                  Residual(0.0, (math.nan, 0.0, 0.0, 0.0)),
                  Residual(0.0, (math.inf, 0.0, 0.0, 0.0))):
        arc = Arc(CFG)
        cmd, tel = arc.step(0.0, _est(), HOVER, DT, stale)
        assert cmd == base and tel[L['residual_used']] == 0.0
        assert arc.dropped_residuals == 1
    arc = Arc(CFG)
    cmd, _ = arc.step(0.0, _est(), HOVER, DT, Residual(-r.max_age + 1e-4, (1.0, 0, 0, 0)))
    assert cmd[0] == pytest.approx(base[0] + 1.0)


def test_projection_keeps_estimates_in_bounds():
    assert _project(1.0, 5.0, 0.0, 1.0, 0.1) == 1.0          # at max, pushing out: stop
    assert _project(1.0, -5.0, 0.0, 1.0, 0.1) == 0.5         # at max, pulling in: move
    assert _project(0.9, 5.0, 0.0, 1.0, 0.1) == 1.0          # overshoot: clip
    assert _project(0.0, -1.0, 0.0, 1.0, 0.1) == 0.0
    arc = Arc(FLAPPY)
    a, t = FLAPPY.altitude, FLAPPY.attitude
    # Persistently too low and spinning: every estimate runs to its bound and stays there.
    for k in range(20000):
        arc.step(k * DT, _est(p=(0.0, 0.0, 0.2), w=(1.0, 1.0, 1.0)), HOVER, DT)
        assert a.theta_min[0] <= arc.m_hat <= a.theta_max[0]
    assert arc.m_hat == a.theta_max[0]
    assert arc.dz_hat == a.theta_min[2]
    assert arc.tau_hat == list(t.tau_max) and arc.d_hat[:2] == list(t.d_max[:2])
    # Yaw disturbance gain is tiny (8.7e-9): it only creeps toward its bound.
    assert 0.0 < arc.d_hat[2] < t.d_max[2]


def test_trim_adaptation_sees_s_clipped_so_a_deliberate_turn_does_not_wind_it_up():
    # A held 90 deg heading error (the escape's turn): s_yaw = r + lambda_psi e ~ 630 rad/s.
    lim = CFG.attitude.adaptation_s_limit[2]
    g = derive_gains(CFG)
    est = _est(rpy=(0.0, 0.0, math.pi / 2))
    arc, free = Arc(CFG), Arc(dataclasses.replace(CFG, attitude=dataclasses.replace(
        CFG.attitude, adaptation_s_limit=(1e12, 1e12, 1e12))))
    for k in range(200):                                   # 0.4 s
        _, tel = arc.step(k * DT, est, HOVER, DT)
        free.step(k * DT, est, HOVER, DT)
    assert tel[L['s_yaw']] > 5 * lim
    # Clipped: tau_z0 moved at most Gamma lim per second; unclipped it ran ~6x further.
    moved = arc.tau_hat[2] - CFG.attitude.tau_initial[2]
    assert moved == pytest.approx(g.gamma_tau[2] * lim * 200 * DT, rel=0.05)
    assert free.tau_hat[2] - CFG.attitude.tau_initial[2] > 5 * moved
