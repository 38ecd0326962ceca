"""Closed loop on the MuJoCo plant: the hover mission, estimator accuracy, wrong initial estimates.

Everything runs in `sim_node.lockstep.ClosedLoop` (plant, sensors with noise and the 25 ms mocap
latency, MARG and position fusion, supervisor and ARC, the pipelined graph schedule) with
dynamics randomization on unless stated.
"""

import dataclasses
import math

from flapping_flight import fly
from flapping_flight.control import Mode, TELEMETRY_LABELS
from flapping_flight.geometry import euler_to_quat, quat_multiply, quat_to_rot
from flapping_flight.missions import load_mission_config, run_mission
from flapping_flight.stack import load_stack_config
import numpy as np
import pytest
from sim_node.lockstep import ClosedLoop
from sim_node.plant import load_plant_config

L = {name: i for i, name in enumerate(TELEMETRY_LABELS)}
STACK = load_stack_config()
SEQ = STACK.controller.reference.sequencer
TIMES = load_mission_config().times
DEG = math.pi / 180.0


def attitude_errors(est_quat: np.ndarray, true_quat: np.ndarray) -> np.ndarray:
    """Return (N, 3) roll, pitch, yaw errors [deg] of the estimate in the body frame."""
    out = np.empty((len(est_quat), 3))
    for k, (qe, qt) in enumerate(zip(est_quat, true_quat)):
        r = quat_to_rot(qt).T @ quat_to_rot(qe)        # R_true^T R_est: small rotation
        out[k] = (r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1])
    return np.degrees(0.5 * out)


@pytest.fixture(scope='module')
def hover():
    return run_mission('hover', seed=4)


def test_takes_off_hovers_11s_at_04m_lands_and_stops_the_motors(hover):
    assert hover.success, hover.failure
    modes = [name for _, name, _ in hover.events]
    assert modes == ['TAKEOFF', 'HOVER', 'LAND', 'IDLE']
    t_hover = next(t for t, name, _ in hover.events if name == 'HOVER')
    t_land = next(t for t, name, _ in hover.events if name == 'LAND')
    assert t_land - t_hover == pytest.approx(SEQ.hover_duration, abs=0.01)
    assert 'landed, motors off' in hover.events[-1][2]
    log = hover.log
    tel, p = log['telemetry'], log['true_position']
    mode = tel[:, L['mode']]
    ground = p[0]
    # Hovered at 0.4 m above the floor (true CoM, steady part of the hover).
    steady = (mode == Mode.HOVER) & (log['t'] > t_hover + 3.0)
    assert np.abs(p[steady, 2].mean() - SEQ.hover_altitude) < 0.005
    assert np.abs(p[steady, :2] - ground[:2]).max() < 0.05
    # Motors off at the end, on the ground near the takeoff point, with every error < 10 mm.
    off = int(np.flatnonzero(mode == Mode.LAND)[-1]) + 1     # first IDLE tick
    assert log['t'][-1] - log['t'][off] > 0.4
    assert not tel[off:, L['motors_on']].any()                # the stack's command: all zero
    assert log['contact'][-1] and not hover.crashed
    assert np.abs(p[-1, :2] - ground[:2]).max() < 0.05
    assert abs(p[-1, 2] - ground[2]) < SEQ.touchdown_error


def test_hover_tracking_table_is_at_or_below_the_papers(hover):
    # Issue 4's Table I (the paper's 10 real flights) on one randomized, noisy flight; steady z
    # (3.95 mm RMS, 13.75 max) was twice the paper's while the IMU point-sampled the plant.
    verdict = fly.compare(hover.table)
    assert all(verdict.values()), {k: v for k, v in verdict.items() if not v}
    assert hover.table.steady[2].rms < 0.5 * fly.PAPER_TABLE['steady']['z'][0]


def test_attitude_estimate_against_ground_truth_in_hover(hover):
    log = hover.log
    mode = log['telemetry'][:, L['mode']]
    hov = mode == Mode.HOVER
    err = attitude_errors(log['est_quat'][hov], log['true_quat'][hov])
    rms = np.sqrt(np.mean(err ** 2, axis=0))
    assert rms[0] < 2.0 and rms[1] < 2.0 and rms[2] < 3.0, rms


def test_position_estimate_with_the_25ms_latency(hover):
    log = hover.log
    hov = log['telemetry'][:, L['mode']] == Mode.HOVER
    err = log['est_position'][hov] - log['true_position'][hov]
    rms = np.sqrt(np.mean(err ** 2, axis=0))
    assert np.all(rms < 2e-3), rms
    assert load_plant_config().sensors.mocap.latency_samples == 5      # 25 ms at 200 Hz


def _hover_estimate_errors(loop: ClosedLoop) -> tuple[np.ndarray, np.ndarray]:
    """Take `loop` off, hover 6 s; return the RMS attitude [deg] and position [m] errors."""
    ok, message = loop.supervisor.takeoff(loop.t)
    assert ok, message
    loop.run(6.0)
    assert loop.supervisor.mode == Mode.HOVER
    a = loop.log.arrays()
    late = a['t'] > a['t'][-1] - 2.0
    err = attitude_errors(a['est_quat'][late], a['true_quat'][late])
    perr = a['est_position'][late] - a['true_position'][late]
    return np.sqrt(np.mean(err ** 2, axis=0)), np.sqrt(np.mean(perr ** 2, axis=0))


#: Ground time before the takeoff in the recovery test: the MARG fast phase (its gains fade
#: over stack.yaml marg.fast_duration) takes the bias error out in this time.
RECOVERY_GROUND_TIME = STACK.marg.fast_duration


def test_estimators_recover_from_a_wrong_initial_estimate():
    # The same vehicle (seed) flown twice: from a 25/-15/60 deg and 5 cm wrong estimate, and
    # from the right one. Recovered means: converged on the ground, then in hover no worse than
    # the flight that started right (the hover accuracy itself is vehicle-dependent: 0.3-5 deg
    # of heading over seeds 1-6, through the tilt error's coupling into the magnetometer).
    right = ClosedLoop(load_plant_config(), STACK, seed=6)
    right.run(RECOVERY_GROUND_TIME)
    loop = ClosedLoop(load_plant_config(), STACK, seed=6)
    truth = loop.state
    wrong_q = quat_multiply(truth.quat, euler_to_quat(25.0 * DEG, -15.0 * DEG, 60.0 * DEG))
    loop.stack.marg.reset(wrong_q)
    loop.stack.position.reset(np.asarray(truth.position) + (0.05, -0.04, 0.03))
    loop.run(0.02)
    first = attitude_errors(np.array([loop.last.attitude.quat]), np.array([loop.state.quat]))
    assert np.abs(first).max() > 20.0
    assert np.abs(loop.last.position.position - loop.state.position).max() > 0.02
    loop.run(RECOVERY_GROUND_TIME - 0.02)
    err = attitude_errors(np.array([loop.last.attitude.quat]), np.array([loop.state.quat]))
    assert np.abs(err).max() < 2.0, err
    assert np.abs(loop.last.position.position - loop.state.position).max() < 2e-3
    att, pos = _hover_estimate_errors(loop)
    att_right, pos_right = _hover_estimate_errors(right)
    assert np.all(att < att_right + 1.0), (att, att_right)
    assert np.all(att < 6.0), att
    assert np.all(pos < 2e-3), pos
    assert np.all(pos_right < 2e-3), pos_right


def test_randomized_trims_adapt_converge_and_stay_within_bounds():
    plant_cfg = load_plant_config()
    # Trim randomization only (stroke mid offsets, asymmetric springs, higher resistance).
    rnd = dataclasses.replace(plant_cfg.randomization, enabled=True, mass_std=0.0,
                              rotate_limit_std=0.0)
    plant_cfg = dataclasses.replace(plant_cfg, randomization=rnd)
    loop = ClosedLoop(plant_cfg, STACK, seed=11)
    v = loop.plant.vehicle
    assert max(abs(v.stroke.mid_left), abs(v.stroke.mid_right)) > 0.03          # rad
    assert v.motor.resistance_left != v.motor.resistance_right
    loop.run(TIMES.ground_wait)
    assert loop.supervisor.takeoff(loop.t)[0]
    loop.run(14.0)
    assert loop.supervisor.mode == Mode.HOVER
    tel = loop.log.arrays()['telemetry']
    att = STACK.controller.arc.attitude
    tau = tel[:, [L['tau_x0_hat'], L['tau_y0_hat'], L['tau_z0_hat']]]
    dist = tel[:, [L['d_roll_hat'], L['d_pitch_hat'], L['d_yaw_hat']]]
    assert np.all(tau >= np.array(att.tau_min) - 1e-15) and np.all(tau <= att.tau_max)
    assert np.all(dist >= np.array(att.d_min) - 1e-15) and np.all(dist <= att.d_max)
    trim = tau + dist
    t = tel[:, L['t']]
    # They moved from their initial values to carry the randomized offsets ...
    span = np.array(att.tau_max) - np.array(att.tau_min)
    assert np.abs(trim[-1, :2] - trim[0, :2]).max() > 0.05 * span[:2].max()
    # ... and converged: the mean over the last 2 s differs from the 2 s before by < 10 % of
    # the bound span, and the torque loops' mean sliding variables are small (the trims, not
    # s, hold the offsets).
    last, before = t > t[-1] - 2.0, (t > t[-1] - 4.0) & (t <= t[-1] - 2.0)
    change = np.abs(trim[last].mean(axis=0) - trim[before].mean(axis=0))
    assert np.all(change[:2] < 0.1 * span[:2]), change
    late = last | before
    s = tel[late][:, [L['s_roll'], L['s_pitch']]]
    assert np.all(np.abs(s.mean(axis=0)) < 0.3), s.mean(axis=0)
