"""Escape task on constructed states: reward, completion, terminations, metrics, config errors."""

import math

from flapping_flight.config import ConfigError
from flapping_flight.geometry import euler_to_quat
import numpy as np
from policy import task as T
from policy.config import load_config
from policy.hover import HoverMonitor
import pytest

CFG = load_config()
P0 = np.array([0.0, 0.0, 0.4])
TASK = T.Task(CFG.policy, CFG.escape, P0)
W = CFG.policy.reward
Z3 = np.zeros(3)
Z4 = np.zeros(4)
AT_TARGET = euler_to_quat(0.0, 0.0, math.pi)
AT_START = euler_to_quat(0.0, 0.0, 0.0)


def test_target_is_behind_the_hover_point_facing_back():
    np.testing.assert_allclose(TASK.target, [-0.21, 0.0, 0.4])
    assert TASK.to_go(0.0) == pytest.approx(0.21)
    assert TASK.to_go(-0.25) == pytest.approx(-0.04)
    assert TASK.heading_projection(AT_TARGET) == pytest.approx(1.0)
    assert TASK.heading_projection(AT_START) == pytest.approx(-1.0)
    assert TASK.heading_error(euler_to_quat(0.0, 0.0, -math.pi + 0.1)) == pytest.approx(0.1)


def test_reward_at_the_goal_is_the_inverse_epsilon_plus_heading():
    r = TASK.reward(TASK.target, Z3, AT_TARGET, Z3, Z4, Z4)
    assert r == pytest.approx(1.0 / W.epsilon + W.heading)


def test_reward_at_the_start_has_the_known_cost_and_shaping():
    r = TASK.reward(P0, Z3, AT_START, Z3, Z4, Z4)
    cost = W.cost_scale * (W.position * 0.21 + W.attitude * math.pi)
    shaping = -W.heading + W.translation * (W.translation_margin - 0.21)
    assert r == pytest.approx(1.0 / (cost ** 2 + W.epsilon) + shaping, rel=1e-12)
    # MODEL.md 9.5 magnitudes: first term of order 1e2 at the start, shaping about -8.
    assert 100.0 < 1.0 / (cost ** 2 + W.epsilon) < 300.0
    assert shaping == pytest.approx(-4.0 - 24.0 * 0.16)


def test_reward_action_velocity_rate_and_upright_terms():
    a = np.array([1.0, 0.0, 0.0, 0.0])
    cost = W.cost_scale * (W.action + W.action_rate)
    r = TASK.reward(TASK.target, Z3, AT_TARGET, Z3, a, Z4)
    assert r == pytest.approx(1.0 / (cost ** 2 + W.epsilon) + W.heading)
    # Same action as before: no smoothness cost.
    r2 = TASK.reward(TASK.target, Z3, AT_TARGET, Z3, a, a)
    assert r2 == pytest.approx(1.0 / ((W.cost_scale * W.action) ** 2 + W.epsilon) + W.heading)
    v, om = np.array([0.0, 3.0, 4.0]), np.array([0.0, 0.0, 2.0])
    cost = W.cost_scale * (W.velocity * 5.0 + W.rate * 2.0)
    r3 = TASK.reward(TASK.target, v, AT_TARGET, om, Z4, Z4)
    assert r3 == pytest.approx(1.0 / (cost ** 2 + W.epsilon) + W.heading)
    # Upside down at the target, facing back: R33 = -1, heading projection -1 (roll pi flips
    # the body y and z axes only), Euler error |(pi, 0, 0)|.
    flip = euler_to_quat(math.pi, 0.0, math.pi)
    cost = W.cost_scale * W.attitude * math.pi
    r4 = TASK.reward(TASK.target, Z3, flip, Z3, Z4, Z4)
    assert r4 == pytest.approx(1.0 / (cost ** 2 + W.epsilon) + W.heading - W.upright)


def test_completion_thresholds():
    e = CFG.escape
    x_t = TASK.target[0]
    ok_q = euler_to_quat(0.0, 0.0, math.pi - e.completion_heading + 0.01)
    p_in = TASK.target + np.array([e.completion_distance - 1e-3, 0.03, -0.02])
    v_in = np.array([-(e.completion_speed - 0.01), 0.5, 0.0])
    assert TASK.completed(p_in, v_in, ok_q)
    assert not TASK.completed(p_in + [2e-3, 0, 0], v_in, ok_q)
    assert not TASK.completed(p_in, v_in - [0.02, 0, 0], ok_q)
    assert not TASK.completed(p_in, v_in, euler_to_quat(0.0, 0.0, math.pi / 2))
    # Past the target counts too (|x - x_T|), as does the other heading branch.
    assert TASK.completed([x_t - 0.04, 0, 0.4], Z3, euler_to_quat(0.0, 0.0, -math.pi + 0.2))


def test_latch_quality_rewards_a_completion_the_hold_can_keep():
    hold = CFG.escape.hold_heading
    inside = euler_to_quat(0.0, 0.0, math.pi - 0.9 * hold)
    outside = euler_to_quat(0.0, 0.0, math.pi - 1.1 * hold)
    speed = CFG.escape.completion_speed
    assert TASK.latch_quality(Z3, AT_TARGET) == pytest.approx(1.0)
    assert TASK.latch_quality(Z3, inside) == pytest.approx(1.0)
    assert TASK.latch_quality(Z3, outside) == pytest.approx(-1.0)
    assert TASK.latch_quality([-0.5 * speed, 0.3, 0.0], inside) == pytest.approx(0.5)
    assert TASK.latch_quality([speed, 0.0, 0.0], outside) == pytest.approx(-2.0)


@pytest.mark.parametrize('t, position, yaw, contact, reason', [
    (0.1, [0.0, 0.0, 0.4], 0.0, True, T.CONTACT),
    (0.1, [-0.32, 0.0, 0.4], 0.0, False, T.OVERSHOOT),
    (0.1, [0.095, 0.0, 0.4], 0.0, False, T.BACKWARD),
    (0.1, [0.0, 0.21, 0.4], 0.0, False, T.LATERAL),
    (0.1, [0.0, 0.0, 0.61], 0.0, False, T.VERTICAL),
    (0.29, [0.0, 0.0, 0.4], 0.0, False, ''),
    (0.31, [0.0, 0.0, 0.4], 0.0, False, T.HEADING_SLOW),
    (0.31, [0.0, 0.0, 0.4], math.pi, False, ''),
    (0.36, [-0.12, 0.0, 0.4], math.pi, False, T.TRANSLATION_SLOW),
    (0.36, [-0.14, 0.0, 0.4], math.pi, False, ''),
])
def test_terminations_mirror_model_9_6(t, position, yaw, contact, reason):
    q = euler_to_quat(0.0, 0.0, yaw)
    assert TASK.termination(t, position, q, contact) == reason
    # Without the heuristics only contact ends an (evaluation) episode.
    assert TASK.termination(t, position, q, contact, heuristics=False) == (
        T.CONTACT if contact else '')


def test_episode_result_on_a_constructed_escape():
    dt = 0.002
    t0 = 10.0
    n = 1500
    t = t0 + dt * np.arange(1, n + 1)
    s = np.clip((t - t0) / 0.4, 0.0, 1.0)              # 0.4 s linear move, then hold
    pos = np.column_stack([-0.21 * s, np.zeros(n), np.full(n, 0.4)])
    vel = np.gradient(pos, t, axis=0)
    yaw = math.pi * np.clip((t - t0) / 0.25, 0.0, 1.0)   # turned after 0.25 s
    quat = np.array([euler_to_quat(0.0, 0.0, y) for y in yaw])
    res = T.episode_result(TASK, t, pos, vel, quat, np.zeros(n, bool), t0)
    # The speed 0.525 m/s is below 1 m/s and the heading is done first: t_c is the first tick
    # within 50 mm of x_T, s >= 1 - 0.05 / 0.21, t - t0 >= 0.30476 s.
    k = int(np.argmax(s >= 1.0 - 0.05 / 0.21 - 1e-12))
    assert res.completion_time == pytest.approx(t[k] - t0)
    assert res.completion_time == pytest.approx(0.306)
    assert res.completion_wingbeats == pytest.approx(0.306 * CFG.escape.wingbeat_frequency)
    assert res.success
    assert res.settle_time == pytest.approx(t[np.argmax(s >= 1.0 - 0.035 / 0.21)] - t0, abs=dt)
    # An overshoot of 80 mm during the hold fails the 70 mm ball.
    over = pos.copy()
    over[400, 0] = -0.29
    assert not T.episode_result(TASK, t, over, vel, quat, np.zeros(n, bool), t0).success
    touched = np.zeros(n, bool)
    touched[300] = True
    assert not T.episode_result(TASK, t, pos, vel, quat, touched, t0).success


def test_hover_monitor_needs_the_whole_window():
    hv = CFG.policy.hover
    mon = HoverMonitor(hv, P0, 0.0, 0.002)
    q = euler_to_quat(0.0, 0.0, 0.0)
    assert mon.needed == round(hv.window / 0.002)
    for _ in range(mon.needed - 1):
        assert not mon.update(True, P0, Z3, q)
    assert mon.update(True, P0, Z3, q)
    assert not mon.update(True, P0 + [hv.position_tolerance + 1e-3, 0, 0], Z3, q)
    assert mon.count == 0
    assert not mon.update(False, P0, Z3, q)
    assert not mon.within(P0, Z3, euler_to_quat(hv.tilt_tolerance + 0.01, 0.0, 0.0))
    assert not mon.within(P0, [hv.speed_tolerance + 0.01, 0, 0], q)
    assert not mon.within(P0, Z3, euler_to_quat(0.0, 0.0, hv.heading_tolerance + 0.01))


def test_bad_config_is_reported_with_its_key():
    with pytest.raises(ConfigError, match='policy.task.setpoint'):
        load_config(overrides={'policy.task.setpoint': 'teleport'})
    with pytest.raises(ConfigError, match='training.nonsense'):
        load_config(overrides={'training.nonsense': 1})
    with pytest.raises(ConfigError, match='policy.action.residual_lower'):
        load_config(overrides={'policy.action.residual_lower': [9.0, -3.0, -3.5, -0.15]})
    with pytest.raises(ConfigError, match='override'):
        load_config(overrides={'gamma': 0.9})
