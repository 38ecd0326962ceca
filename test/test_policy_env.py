"""Escape env on the real closed loop: env checker, cache restore = fresh flight, residual path.

One randomized vehicle is flown to a converged hover once per module (a few seconds of sim).
"""

from flapping_flight.control import Mode, TELEMETRY_LABELS
from flapping_flight.stack import load_stack_config
from gymnasium.utils.env_checker import check_env
import numpy as np
from policy.config import load_config
from policy.env import EscapeEnv
from policy.hover import fly_to_hover, HoverMonitor, HoverPool
import pytest
from sim_node.plant import load_plant_config

CFG = load_config()
PLANT = load_plant_config()
STACK = load_stack_config()
L = {k: i for i, k in enumerate(TELEMETRY_LABELS)}
SEED = 7


@pytest.fixture(scope='module')
def pool():
    p = HoverPool(CFG.policy, PLANT, STACK, SEED, vehicles=1, snapshots=2, spacing=0.1)
    p.fill()
    return p


def test_cached_hover_is_converged_and_in_hover(pool):
    for state in pool.states(0):
        loop = state.loop
        assert loop.supervisor.mode == Mode.HOVER
        out = loop.last
        mon = HoverMonitor(CFG.policy.hover, state.p0, state.yaw0, loop.period)
        assert mon.within(out.position.position, out.position.velocity, out.attitude.quat)
        assert state.p0[2] == pytest.approx(CFG.policy.task.hover_altitude)
    a, b = pool.states(0)
    assert b.tick - a.tick == round(0.1 / a.loop.period)


def test_env_passes_the_gymnasium_checker(pool):
    env = EscapeEnv(CFG, pool)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (4,)


def _run(env, state, actions):
    obs0, _ = env.reset(options={'state': state})
    obs = [obs0]
    for a in actions:
        o, _r, term, trunc, _ = env.step(a)
        obs.append(o)
        if term or trunc:
            break
    return np.array(obs), env.record.arrays()


def test_restored_episode_is_identical_to_a_fresh_flight(pool):
    cached = pool.states(0)[1]
    fresh = fly_to_hover(CFG.policy, PLANT, STACK, cached.seed, stop_tick=cached.tick)
    assert fresh.states and fresh.states[0].tick == cached.tick
    actions = np.random.default_rng(1).uniform(-1.0, 1.0, (250, 4))
    env = EscapeEnv(CFG, pool, evaluation=True)
    obs_a, rec_a = _run(env, pool.get(0, 1), actions)
    obs_b, rec_b = _run(env, fresh.states[0], actions)
    assert len(obs_a) == len(actions) + 1
    np.testing.assert_array_equal(obs_a, obs_b)
    for key in ('t', 'position', 'velocity', 'quat', 'omega', 'command', 'reward'):
        np.testing.assert_array_equal(rec_a[key], rec_b[key], err_msg=key)
    # A second copy from the cache is the same again (the cache is never mutated).
    obs_c, _ = _run(env, pool.get(0, 1), actions)
    np.testing.assert_array_equal(obs_a, obs_c)


def test_residual_reaches_the_controller_one_tick_later_and_the_latch_drops_it(pool):
    env = EscapeEnv(CFG, pool)
    env.reset(options={'vehicle': 0, 'snapshot': 0})
    loop = env.state.loop
    # Reset put a_prev to zero (B5 fixed): the first reward carries the full action-rate cost.
    a = np.ones(4)
    t_obs = loop.t
    _, r, _, _, _ = env.step(a)
    tel = loop.last.telemetry
    upper = CFG.policy.action.residual_upper
    assert tel[L['residual_used']] == 1.0
    assert [tel[L[k]] for k in ('res_u_z', 'res_delta_v', 'res_v_0', 'res_delta_sigma')] == \
        pytest.approx(list(upper))
    assert loop.t == pytest.approx(t_obs + loop.period)
    s = env.record
    assert r == pytest.approx(env.task.reward(s.position[0], s.velocity[0], s.quat[0],
                                              s.omega[0], a, np.zeros(4)))
    # Once completion has latched, the residual is never applied again.
    env.latched = True
    env.step(a)
    assert loop.last.telemetry[L['residual_used']] == 0.0
    # The controller-alone env ignores the action.
    base = EscapeEnv(CFG, pool, residual=False)
    base.reset(options={'vehicle': 0})
    base.step(a)
    assert base.state.loop.last.telemetry[L['residual_used']] == 0.0


def test_trigger_jumps_the_setpoint_and_marks_the_maneuver(pool):
    env = EscapeEnv(CFG, pool)
    env.reset(options={'vehicle': 0})
    env.step(np.zeros(4))
    tel = env.state.loop.last.telemetry
    assert [tel[L['ref_x']], tel[L['ref_y']], tel[L['ref_z']]] == pytest.approx(
        list(env.task.target))
    assert abs(tel[L['ref_yaw']]) == pytest.approx(CFG.policy.task.target_heading)
    assert tel[L['maneuver']] == 1.0
    # With the transit setpoint the reference starts moving from p0 instead.
    cfg = load_config(overrides={'policy.task.setpoint': 'transit'})
    slow = EscapeEnv(cfg, pool)
    slow.reset(options={'vehicle': 0})
    slow.step(np.zeros(4))
    tel = slow.state.loop.last.telemetry
    assert abs(tel[L['ref_x']] - slow.task.p0[0]) < 0.01


def test_episode_lengths_training_and_evaluation(pool):
    env = EscapeEnv(CFG, pool, residual=False)
    env.reset(options={'vehicle': 0})
    n = 0
    while True:
        _, _, term, trunc, info = env.step(np.zeros(4))
        n += 1
        if term or trunc:
            break
    steps = round(CFG.policy.task.episode_length / env.state.loop.period)
    assert (trunc and n == steps and not info['reason']) or (term and info['reason'] and n < steps)
    assert 'metrics' in info and 'return' in info
    ev = EscapeEnv(CFG, pool, evaluation=True, residual=False)
    assert ev.length == pytest.approx(CFG.escape.success_time + CFG.escape.hold_time)
