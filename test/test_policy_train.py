"""DDPG training and shipped weights: a seeded short run repeats exactly; the loader checks."""

import json

from flapping_flight.stack import load_stack_config
import numpy as np
from policy.config import load_config
from policy.ddpg import actor_of, build_model, ScaledReward, small_config, train
from policy.env import EscapeEnv
from policy.hover import HoverPool
from policy.weights import Actor, build_meta, config_for_weights, load_actor, META_FILE
from policy.weights import save_actor, WeightsError
import pytest
from sim_node.plant import load_plant_config
import torch

CFG = load_config()
QUICK = {'episodes': 3, 'max_timesteps': 3000, 'learning_starts': 60, 'train_every': 30,
         'gradient_steps': 4, 'batch_size': 32, 'eval_episodes': 0, 'epoch_steps': 100000}


@pytest.fixture(scope='module')
def pool():
    p = HoverPool(CFG.policy, load_plant_config(), load_stack_config(), 11, vehicles=1,
                  snapshots=2, spacing=0.1)
    p.fill()
    return p


def _state(result):
    return {k: v.clone() for k, v in result.actor.state_dict().items()}


def test_seeded_short_training_is_deterministic(pool, tmp_path):
    cfg = small_config(CFG, seed=5, **QUICK)
    a = train(cfg, tmp_path / 'a', progress=False, pool=pool)
    b = train(cfg, tmp_path / 'b', progress=False, pool=pool)
    assert a.timesteps == b.timesteps > QUICK['learning_starts']
    assert [e['return'] for e in a.episodes] == [e['return'] for e in b.episodes]
    for key, value in _state(a).items():
        assert torch.equal(value, _state(b)[key]), key
    c = train(small_config(CFG, seed=6, **QUICK), tmp_path / 'c', progress=False, pool=pool)
    assert any(not torch.equal(v, _state(c)[k]) for k, v in _state(a).items())
    # The outputs of a run: checkpoint, CSVs and the training curve.
    assert (tmp_path / 'a' / 'training_curve.png').stat().st_size > 1000
    assert (tmp_path / 'a' / 'episodes.csv').read_text().count('\n') == 1 + len(a.episodes)
    assert list((tmp_path / 'a' / 'checkpoints').glob('actor_epoch*.pt'))


def test_actor_copies_the_learner_and_its_output_layers_start_small(pool):
    cfg = small_config(CFG, seed=0)
    env = ScaledReward(EscapeEnv(cfg, pool), cfg.training.reward_scale)
    model = build_model(env, cfg.training, 1000)
    actor = actor_of(model, cfg.training.actor_layers)
    obs = np.random.default_rng(0).uniform(-1, 1, (5, 18)).astype(np.float32)
    for o in obs:
        np.testing.assert_allclose(actor.act(o), model.predict(o, deterministic=True)[0],
                                   atol=1e-6)
    init = cfg.training.final_layer_init
    with torch.no_grad():
        assert float(model.actor.mu[-2].weight.abs().max()) <= init
        assert float(model.critic.qf0[-1].weight.abs().max()) <= init
    assert model.actor.optimizer.param_groups[0]['lr'] == cfg.training.actor_learning_rate
    group = model.critic.optimizer.param_groups[0]
    assert group['lr'] == cfg.training.critic_learning_rate
    assert group['weight_decay'] == cfg.training.critic_l2
    assert [m.out_features for m in model.critic.qf0 if hasattr(m, 'out_features')] == [64, 64, 1]
    assert [m.out_features for m in actor.net if hasattr(m, 'out_features')] == [32, 32, 4]


def test_weights_round_trip_and_metadata_mismatches_are_refused(tmp_path):
    torch.manual_seed(0)
    actor = Actor((32, 32))
    meta = build_meta(CFG, (32, 32), 0, {'run_id': 'test'})
    folder = save_actor(tmp_path / 'run', actor, meta)
    loaded, got = load_actor(folder, CFG)
    obs = np.linspace(-1, 1, 18)
    np.testing.assert_array_equal(loaded.act(obs), actor.act(obs))
    assert got['obs_spec_version'] == meta['obs_spec_version'] and got['git']['commit']
    for key in ('params_hash', 'versions', 'seed', 'config'):
        assert key in got

    def tampered(**changes):
        m = json.loads((folder / META_FILE).read_text())
        m.update(changes)
        dest = tmp_path / f'bad{len(list(tmp_path.iterdir()))}'
        save_actor(dest, actor, m)
        return dest

    with pytest.raises(WeightsError, match='observation spec'):
        load_actor(tampered(obs_spec_version='escape-obs-0'), CFG)
    with pytest.raises(WeightsError, match='params hash.*stack'):
        load_actor(tampered(params_hash='0' * 16,
                            params_files={**meta['params_files'], 'stack': 'x'}), CFG)
    # policy.yaml is recorded, not checked (its spec is compared entry by entry).
    load_actor(tampered(params_files={**meta['params_files'], 'policy': 'x'}), CFG)
    load_actor(tampered(params_hash='0' * 16), CFG, allow_params_change=True)
    other = load_config(overrides={'policy.action.residual_upper': [9.0, 3.0, 3.5, 0.15]})
    with pytest.raises(WeightsError, match='residual_upper'):
        load_actor(folder, other, allow_params_change=True)
    with pytest.raises(WeightsError, match='does not fit'):
        load_actor(tampered(actor_layers=[16, 16]), CFG)
    # Weights trained with a policy.* override carry it: the loader needs the same spec.
    zc = load_config(overrides={'policy.action.scaling': 'zero_centered'})
    special = save_actor(tmp_path / 'zc', actor, build_meta(
        zc, (32, 32), 0, {'overrides': {'policy.action.scaling': 'zero_centered',
                                        'training.gamma': 0.9}}))
    with pytest.raises(WeightsError, match='scaling'):
        load_actor(special, CFG)
    fitted = config_for_weights(special)
    assert fitted.policy.action.scaling == 'zero_centered'
    assert fitted.training.gamma == CFG.training.gamma
    load_actor(special, fitted)
    (tmp_path / 'empty').mkdir()
    with pytest.raises(WeightsError, match='missing'):
        load_actor(tmp_path / 'empty', CFG)


def test_training_options_symlog_reward_td3_and_action_penalty(pool):
    cfg = small_config(CFG, algorithm='td3', actor_action_l2=0.5)
    env = ScaledReward(EscapeEnv(cfg, pool), 0.05, 'symlog')
    assert env.reward(1e6 - 1.0) == pytest.approx(0.05 * np.log(1e6))
    assert env.reward(-(np.e - 1.0)) == pytest.approx(-0.05)
    assert ScaledReward(EscapeEnv(cfg, pool), 0.05).reward(100.0) == pytest.approx(5.0)
    model = build_model(env, cfg.training, 1000)
    assert len(model.critic.q_networks) == 2 and model.policy_delay == 2
    obs = torch.zeros((1, 18))
    a = torch.full((1, 4), 0.5)
    with torch.no_grad():
        plain = model.critic.q_networks[0](torch.cat([obs, a], dim=1))
        assert float(model.critic.q1_forward(obs, a)) == pytest.approx(float(plain) - 0.5)


def test_latch_reward_is_paid_once_at_the_completion_latch(pool):
    # a = 0 is no residual: the controller alone flies the escape.
    cfg = load_config(overrides={'policy.action.scaling': 'zero_centered',
                                 'policy.termination.deadlines': False})
    plain = ScaledReward(EscapeEnv(cfg, pool), 0.05)
    paid = ScaledReward(EscapeEnv(cfg, pool), 0.05, latch_reward=3.0)
    plain.reset(seed=5)
    paid.reset(seed=5)
    extra, quality = [], []
    for _ in range(1000):
        _, r0, end0, cut0, _ = plain.step(np.zeros(4))
        _, r1, end1, cut1, info = paid.step(np.zeros(4))
        extra.append(r1 - r0)
        if 'latch_quality' in info:
            quality.append(info['latch_quality'])
        if end1 or cut1:
            break
    assert len(quality) == 1, 'the controller alone completes this escape once'
    assert -2.0 <= quality[0] <= 1.0
    assert sum(abs(e) > 0.0 for e in extra) == 1
    assert max(extra, key=abs) == pytest.approx(3.0 * quality[0])
