"""The imitation trainer: the gated ARC teacher's residual, and a seeded DAgger run."""

import copy
import dataclasses
import math

from flapping_flight.config import ConfigError
from flapping_flight.stack import load_stack_config
import numpy as np
from policy import obs_spec
from policy.config import load_config
from policy.ddpg import small_config
from policy.env import EscapeEnv
from policy.hover import HoverPool
from policy.imitation import fit, GatedArcTeacher, train_dagger
from policy.weights import Actor
import pytest
from sim_node.plant import load_plant_config
import torch

# The teacher's residuals exceed the paper's affine range: the trained recipe's ranges.
CFG = load_config(overrides={'policy.action.scaling': 'zero_centered',
                             'policy.action.residual_lower': [-3.0, -3.0, -3.5, -0.15],
                             'policy.action.residual_upper': [5.0, 3.0, 3.5, 0.15]})
IC = CFG.training.imitation


@pytest.fixture(scope='module')
def pool():
    p = HoverPool(CFG.policy, load_plant_config(), load_stack_config(), 11, vehicles=2,
                  snapshots=1)
    p.fill()
    return p


def _fly_teacher(env, state, cfg, seconds):
    """Fly the teacher's residual; return the env's true x track and the teacher."""
    obs, _ = env.reset(options={'state': state})
    teacher = GatedArcTeacher(env.state.loop.supervisor.arc, cfg, env.task)
    xs = []
    for _ in range(int(round(seconds / env.state.loop.period))):
        a = obs_spec.unscale_action(teacher.residual, env.policy.action)
        obs, _r, terminated, truncated, _info = env.step(a)
        teacher.update(env.state.loop)
        xs.append(float(env.state.loop.state.position[0]))
        if terminated or truncated:
            break
    return np.asarray(xs), teacher


def test_a_teacher_with_the_flying_gains_adds_nothing(pool):
    # The teacher copies the ARC at the trigger and sees its inputs (estimate, reference, dt)
    # tick by tick: with the flying gains and no gate its output is the ARC's own, exactly.
    env = EscapeEnv(CFG, pool, evaluation=True)
    env.reset(options={'state': pool.get(0)})
    arc = env.state.loop.supervisor.arc
    teacher = GatedArcTeacher(arc, dataclasses.replace(IC, teacher_gate=math.pi), env.task)
    teacher.arc = copy.deepcopy(arc)
    for _ in range(200):
        env.step(np.zeros(obs_spec.ACTION_DIM))
        assert np.array_equal(teacher.update(env.state.loop), np.zeros(4))
    # ... while the faster gains do add a residual in the escape's first ticks.
    env.reset(options={'state': pool.get(0)})
    fast = GatedArcTeacher(env.state.loop.supervisor.arc,
                           dataclasses.replace(IC, teacher_gate=math.pi), env.task)
    env.step(np.zeros(obs_spec.ACTION_DIM))
    assert np.abs(fast.update(env.state.loop)[:3]).max() > 0.05


def test_the_gated_teacher_holds_short_of_the_target_until_the_turn(pool):
    env = EscapeEnv(CFG, pool, evaluation=True)
    # Gate 0: the heading is never exactly on target, so the reference stays 0.15 m short of
    # p_T on the side of p0 (x_T = x0 - 0.21): the robot settles there and never completes.
    held = dataclasses.replace(IC, teacher_gate=0.0, teacher_standoff=0.15)
    xs, teacher = _fly_teacher(env, pool.get(1), held, 1.2)
    target_x = float(env.task.target[0])
    assert not env.latched
    assert abs(float(np.mean(xs[-100:])) - (target_x + 0.15)) < 0.03
    # Ungated, the same teacher flies the escape and completes.
    free = dataclasses.replace(IC, teacher_gate=math.pi)
    _fly_teacher(env, pool.get(1), free, 1.2)
    assert env.latched


def test_seeded_dagger_fits_the_teacher_and_repeats(pool, tmp_path):
    cfg = small_config(CFG, seed=3, eval_episodes=1,
                       imitation=dataclasses.replace(IC, betas=(1.0, 0.0), fit_epochs=5))
    a = train_dagger(cfg, tmp_path / 'a', progress=False, pool=pool, eval_pool=pool)
    b = train_dagger(cfg, tmp_path / 'b', progress=False, pool=pool, eval_pool=pool)
    assert len(a.epochs) == 2 and a.timesteps == b.timesteps > 100
    for key, value in a.actor.state_dict().items():
        assert torch.equal(value, b.actor.state_dict()[key]), key
    assert (tmp_path / 'a' / 'training_curve.png').stat().st_size > 1000
    assert len(list((tmp_path / 'a' / 'checkpoints').glob('actor_epoch*.pt'))) == 2
    assert (tmp_path / 'a' / 'episodes.csv').read_text().count('\n') == 1 + 2 * 2


def test_fit_reduces_the_imitation_error():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, obs_spec.OBS_DIM)).astype(np.float32)
    y = np.tanh(x[:, :4] * 0.5)
    actor = Actor((32, 32))
    with torch.no_grad():
        before = float(torch.mean((actor(torch.as_tensor(x)) - torch.as_tensor(y)) ** 2))
    after = fit(actor, list(x), list(y), dataclasses.replace(IC, fit_epochs=20),
                torch.Generator().manual_seed(0))
    assert after < 0.1 * before


def test_imitation_settings_are_validated():
    with pytest.raises(ConfigError, match='training.imitation.betas'):
        load_config(overrides={'training.imitation.betas': [1.0, 1.5]})
    with pytest.raises(ConfigError, match='training.algorithm'):
        load_config(overrides={'training.algorithm': 'ppo'})
