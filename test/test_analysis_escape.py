"""Escape definitions (flapping_flight.escape) on constructed trajectories with known answers.

The constructed escape: from x = 0 the CoM approaches x_T = -0.21 m as e(s) = -0.21 exp(-s/tau)
(s = t - t0), so |x - x_T| <= 0.05 m from s = tau ln(0.21/0.05) and |x_dot| = |e|/tau <= 1 m/s
from s = tau ln(0.21/tau); the heading error is pi exp(-s/tau_h), within 45 deg from
s = tau_h ln 4. Completion is the latest of the three; settling (35 mm, 15 deg) happens at
max(tau ln 6, tau_h ln 12). Sample times are on the 2 ms tick grid, so an answer is the first
tick at or after the analytic time.
"""

import math
import subprocess
import sys

from flapping_flight.config import ConfigError, load_params
from flapping_flight.escape import (completion_mask, completion_time, contact_from_height,
                                    escape_config_from, evaluate_escape, heading_error,
                                    load_escape_config, settle_time, wingbeats)
from flapping_flight.geometry import quat_to_euler_floats, quats_to_euler
import numpy as np
import pytest

CFG = load_escape_config()
DT = 0.002
T0 = 0.5
TARGET = (-0.21, 0.0, 0.4)


def _tick_after(t_exact: float) -> float:
    return math.ceil(round(t_exact / DT, 9)) * DT


def trajectory(tau=0.1, tau_h=0.15, duration=4.0, sign=1.0, y_offset=0.0):
    """Return (t, position, velocity, yaw) of the constructed escape (heading turning by sign)."""
    t = np.arange(0.0, duration, DT)
    s = np.clip(t - T0, 0.0, None)
    e = -0.21 * np.exp(-s / tau)
    x = TARGET[0] - e
    position = np.stack([x, np.full_like(t, y_offset), np.full_like(t, TARGET[2])], axis=1)
    velocity = np.zeros_like(position)
    velocity[:, 0] = np.where(t >= T0, e / tau, 0.0)
    yaw = sign * math.pi * (1.0 - np.exp(-s / tau_h))
    yaw = np.mod(yaw + math.pi, 2 * math.pi) - math.pi  # as a quaternion's yaw reads back
    return t, position, velocity, yaw


@pytest.mark.parametrize('tau, tau_h', [(0.1, 0.15), (0.2, 0.05), (0.25, 0.02)])
def test_completion_and_settle_times_match_the_analytic_answers(tau, tau_h):
    t, p, v, yaw = trajectory(tau, tau_h)
    s_c = max(tau * math.log(0.21 / 0.05), tau * math.log(0.21 / tau) if tau < 0.21 else 0.0,
              tau_h * math.log(4.0))
    s_s = max(tau * math.log(0.21 / 0.035), tau_h * math.log(12.0))
    r = evaluate_escape(CFG, t, p, v, yaw, T0, TARGET, math.pi)
    assert r.t_completion == pytest.approx(_tick_after(T0 + s_c), abs=1e-9)
    assert r.t_settle == pytest.approx(_tick_after(T0 + s_s), abs=1e-9)
    assert r.completion_time == pytest.approx(r.t_completion - T0)
    # Wingbeats at vehicle.yaml's 34 Hz.
    f = load_params('vehicle')['vehicle']['drive']['frequency']
    assert CFG.wingbeat_frequency == f == 34.0
    assert r.completion_wingbeats == pytest.approx((r.t_completion - T0) * f)
    assert r.settle_wingbeats == pytest.approx((r.t_settle - T0) * f)
    assert r.settle_window_end == pytest.approx(T0 + CFG.settle_window)


@pytest.mark.parametrize('tau, tau_h', [(0.1, 0.15), (0.2, 0.05)])
def test_each_part_of_the_completion_is_timed_and_the_later_one_is_the_completion(tau, tau_h):
    # Translation (50 mm and, for tau < 0.21 s, 1 m/s) and heading (45 deg) on their own.
    t, p, v, yaw = trajectory(tau, tau_h)
    s_x = max(tau * math.log(0.21 / 0.05), tau * math.log(0.21 / tau))
    s_h = tau_h * math.log(4.0)
    r = evaluate_escape(CFG, t, p, v, yaw, T0, TARGET, math.pi)
    assert r.translation_time == pytest.approx(_tick_after(T0 + s_x) - T0, abs=1e-9)
    assert r.heading_time == pytest.approx(_tick_after(T0 + s_h) - T0, abs=1e-9)
    assert r.completion_time == pytest.approx(max(r.translation_time, r.heading_time))
    assert r.heading_wingbeats == pytest.approx(r.heading_time * CFG.wingbeat_frequency)
    assert r.translation_wingbeats == pytest.approx(
        r.translation_time * CFG.wingbeat_frequency)
    # A heading that never turns: timed as never, and so is the completion.
    never = evaluate_escape(CFG, t, p, v, np.zeros_like(yaw), T0, TARGET, math.pi)
    assert never.heading_time is None and never.heading_wingbeats is None
    assert never.completion_time is None and never.translation_time == r.translation_time


def test_speed_can_be_the_binding_condition():
    # tau = 0.04 s: within 50 mm at s = 0.0574 s but still at 1.25 m/s; slower than 1 m/s only
    # from s = tau ln(0.21/0.04) = 0.0663 s. The heading is already there.
    t, p, v, yaw = trajectory(tau=0.04, tau_h=0.01)
    assert 0.04 * math.log(0.21 / 0.04) > 0.04 * math.log(0.21 / 0.05)
    tc = completion_time(CFG, t, p, v, yaw, T0, TARGET, math.pi)
    assert tc == pytest.approx(_tick_after(T0 + 0.04 * math.log(0.21 / 0.04)), abs=1e-9)


def test_success_needs_the_hold():
    # Fast heading (tau_h 0.02 s): completion with the heading already within 30 deg; the
    # robot stays within 70 mm and 30 deg for the next second: success.
    t, p, v, yaw = trajectory(tau=0.1, tau_h=0.02)
    r = evaluate_escape(CFG, t, p, v, yaw, T0, TARGET, math.pi)
    assert r.success and r.reason == ''
    assert r.hold_max_distance <= CFG.hold_distance
    assert r.hold_max_heading_error <= CFG.hold_heading
    assert not r.ground_contact
    # Slow heading: completes at 45 deg, still 44 deg off right after: the hold fails.
    t, p, v, yaw = trajectory(tau=0.1, tau_h=0.15)
    r = evaluate_escape(CFG, t, p, v, yaw, T0, TARGET, math.pi)
    assert r.t_completion is not None and not r.success
    assert 'heading' in r.reason and r.hold_max_heading_error > CFG.hold_heading
    # A 75 mm sideways drift during the hold (completion only looks along x).
    t, p, v, yaw = trajectory(tau=0.1, tau_h=0.02)
    p[:, 1] = np.where(t > T0 + 0.6, 0.075, 0.0)
    r = evaluate_escape(CFG, t, p, v, yaw, T0, TARGET, math.pi)
    assert not r.success and '70 mm' in r.reason
    assert r.hold_max_distance == pytest.approx(math.hypot(0.075, np.min(np.abs(
        p[t > T0 + 0.6, 0] - TARGET[0]))), abs=2e-3)


def test_failures_late_short_ground_and_never():
    # Completion after 2 s: tau = 0.6 s reaches 50 mm at s = 0.6 ln 4.2 = 0.86 s (fine), so
    # use a trigger 1.5 s before the maneuver actually starts.
    t, p, v, yaw = trajectory(tau=0.6, tau_h=0.05, duration=6.0)
    r = evaluate_escape(CFG, t, p, v, yaw, T0 - 1.5, TARGET, math.pi)
    assert r.completion_time > CFG.success_time and not r.success
    assert 'limit 2.0 s' in r.reason
    # Data ends 0.5 s after completion: no verdict on the hold.
    t, p, v, yaw = trajectory(tau=0.1, tau_h=0.02)
    end = np.searchsorted(t, T0 + 0.7)
    r = evaluate_escape(CFG, t[:end], p[:end], v[:end], yaw[:end], T0, TARGET, math.pi)
    assert not r.success and 'data ends' in r.reason
    # Ground contact during the hold (explicit flags), and inferred from a CoM at 15 mm.
    t, p, v, yaw = trajectory(tau=0.1, tau_h=0.02)
    contact = (t > T0 + 1.0) & (t < T0 + 1.1)
    r = evaluate_escape(CFG, t, p, v, yaw, T0, TARGET, math.pi, contact=contact)
    assert r.ground_contact and not r.success
    assert r.reason == f'ground contact at t = {T0 + 1.0 + DT:.3f} s'
    p_low = p.copy()
    p_low[(t > T0 + 1.0) & (t < T0 + 1.1), 2] = 0.015
    assert contact_from_height(CFG, p_low).sum() == contact.sum()
    # Never completes (the heading stays at 0).
    t, p, v, yaw = trajectory()
    r = evaluate_escape(CFG, t, p, v, np.zeros_like(yaw), T0, TARGET, math.pi)
    assert r.t_completion is None and r.completion_wingbeats is None and not r.success
    assert r.reason.startswith('not completed')
    # No samples after the trigger.
    r = evaluate_escape(CFG, t, p, v, yaw, t[-1] + 1.0, TARGET, math.pi)
    assert r.reason == 'no samples after the trigger'


def test_heading_wraps_and_the_maneuver_axis_rotates():
    # Turning through -180 deg reaches the same target heading as turning through +180.
    t, p, v, yaw = trajectory(sign=-1.0, tau_h=0.02)
    r_minus = evaluate_escape(CFG, t, p, v, yaw, T0, TARGET, math.pi)
    t, p, v, yaw = trajectory(sign=1.0, tau_h=0.02)
    r_plus = evaluate_escape(CFG, t, p, v, yaw, T0, TARGET, math.pi)
    assert r_minus.t_completion == r_plus.t_completion and r_minus.success
    assert heading_error(np.array([math.pi - 0.1, -math.pi + 0.1]), math.pi) == \
        pytest.approx([0.1, 0.1])
    # The same escape rotated by 90 deg about z (along -y, target heading -pi/2 + pi).
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    target = rot @ np.asarray(TARGET)
    psi = 0.5 * math.pi
    r_rot = evaluate_escape(CFG, t, p @ rot.T, v @ rot.T, yaw + psi, T0, target, math.pi + psi,
                            direction=rot @ np.array([-1.0, 0.0, 0.0]))
    assert r_rot.t_completion == pytest.approx(r_plus.t_completion)
    assert r_rot.t_settle == pytest.approx(r_plus.t_settle)
    # Judged along world x instead, that flight sits at x_T all along: only the heading binds.
    r_x = evaluate_escape(CFG, t, p @ rot.T, v @ rot.T, yaw + psi, T0, target, math.pi + psi)
    assert r_x.t_completion == pytest.approx(_tick_after(T0 + 0.02 * math.log(4.0)), abs=1e-9)
    assert r_x.t_completion < r_plus.t_completion
    with pytest.raises(ValueError, match='direction'):
        completion_mask(CFG, p[0], v[0], yaw[0], TARGET, math.pi, direction=(0, 0, 0))


def test_completion_mask_takes_single_samples():
    assert completion_mask(CFG, np.array([-0.17, 0.0, 0.4]), np.array([-0.9, 0.0, 0.0]),
                           math.pi - 0.7, TARGET)
    assert not completion_mask(CFG, np.array([-0.15, 0.0, 0.4]), np.zeros(3), math.pi, TARGET)
    assert not completion_mask(CFG, np.array(TARGET), np.array([1.1, 0.0, 0.0]), math.pi,
                               TARGET)
    assert not completion_mask(CFG, np.array(TARGET), np.zeros(3), math.pi - 0.8, TARGET)


def test_settling_needs_to_stay_inside():
    t, p, v, yaw = trajectory(tau=0.1, tau_h=0.02)
    s_in = T0 + 0.1 * math.log(6.0)
    # Out of the 35 mm band again for 10 ms at t0 + 1.5 s: settled only after that.
    bump = (t >= T0 + 1.5) & (t < T0 + 1.51)
    p[bump, 2] += 0.04
    ts, end = settle_time(CFG, t, p, yaw, T0, TARGET, math.pi)
    assert ts == pytest.approx(t[bump][-1] + DT)
    assert ts > s_in and end == pytest.approx(T0 + CFG.settle_window)
    # Outside at the end of the window: not settled.
    p[t > T0 + 2.9, 2] += 0.04
    assert settle_time(CFG, t, p, yaw, T0, TARGET, math.pi)[0] is None
    assert wingbeats(CFG, None) is None and wingbeats(CFG, 0.5) == pytest.approx(17.0)


def test_bad_input_and_config_are_named():
    t, p, v, yaw = trajectory()
    with pytest.raises(ValueError, match='velocity must have shape'):
        evaluate_escape(CFG, t, p, v[:-1], yaw, T0, TARGET)
    with pytest.raises(ValueError, match='strictly increasing'):
        evaluate_escape(CFG, t[::-1], p, v, yaw, T0, TARGET)
    section = dict(load_params('analysis')['escape'])
    with pytest.raises(ConfigError, match='wingbeat_frequency.*vehicle.yaml'):
        escape_config_from({**section, 'wingbeat_frequency': 30.0}, 34.0, 'x.yaml')
    with pytest.raises(ConfigError, match="'escape.hold_tme'"):
        escape_config_from({**section, 'hold_tme': 1.0}, 34.0, 'x.yaml')
    with pytest.raises(ConfigError, match='escape.hold_distance.*>= 0'):
        escape_config_from({**section, 'hold_distance': -1.0}, 34.0, 'x.yaml')


def test_vectorized_euler_equals_the_scalar_convention():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(500, 4))
    q[:3] = [[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, -1.0], [1.0, 0.0, 0.0, 0.0]]
    expected = np.array([quat_to_euler_floats(*row) for row in q.tolist()])
    assert np.allclose(quats_to_euler(q), expected, atol=1e-12, rtol=0.0)
    assert np.all(quats_to_euler(q)[:, 2] > -math.pi)


def test_escape_module_is_pure():
    probe = ('import sys, flapping_flight.escape; '
             'print(sorted(m for m in ("rclpy", "torch", "matplotlib") if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', probe], capture_output=True, text=True,
                         timeout=120, check=True).stdout.strip()
    assert out == '[]'
