"""`policy.oracle`: the plan search on one vehicle, against answers known without it.

* A plan of no residual is the controller alone: its flight is bit-identical to the env with
  the residual off, so the search's starting cost is the controller's own completion.
* The early-stopped judgement of a plan agrees with the full episode judged by
  `flapping_flight.escape` (success and completion wingbeats), for the plan the search returns.
* Elitism: the best cost never rises, and the search never returns worse than the controller.
* The cost orders every success before every failure, with the deadline in wingbeats as the gap.
"""

import numpy as np
from policy import obs_spec
from policy.config import load_config
from policy.env import EscapeEnv
from policy.hover import HoverPool
from policy.oracle import fly, no_residual, Outcome, plan_action, plan_cost, search
import pytest

SEED = 2000
VEHICLE = 0


@pytest.fixture(scope='module')
def setup():
    config = load_config(overrides={'evaluation.oracle.population': 6,
                                    'evaluation.oracle.elites': 2,
                                    'evaluation.oracle.iterations': 2,
                                    'evaluation.oracle.blocks': 8})
    from flapping_flight.stack import load_stack_config
    from sim_node.plant import load_plant_config
    pool = HoverPool(config.policy, load_plant_config(), load_stack_config(), SEED,
                     vehicles=1, snapshots=1)
    return config, pool, EscapeEnv(config, pool, evaluation=True)


def test_plan_action_holds_each_block_then_no_residual(setup):
    config, pool, env = setup
    rest = no_residual(env)
    # The paper's affine scaling: a = 0 is +1.5 V on u_z, no residual is a_z = -1 + 10/13.
    lo, hi = config.policy.action.residual_lower, config.policy.action.residual_upper
    assert np.allclose(obs_spec.scale_action(rest, config.policy.action), 0.0, atol=1e-12)
    assert rest[0] == pytest.approx(-1.0 + 2.0 * (0.0 - lo[0]) / (hi[0] - lo[0]))
    plan = np.arange(8.0).reshape(2, 4)
    assert np.array_equal(plan_action(plan, 3, 0, rest), plan[0])
    assert np.array_equal(plan_action(plan, 3, 2, rest), plan[0])
    assert np.array_equal(plan_action(plan, 3, 3, rest), plan[1])
    assert np.array_equal(plan_action(plan, 3, 6, rest), rest)


def test_zero_plan_is_the_controller_alone(setup):
    config, pool, env = setup
    cfg = config.evaluation.oracle
    zero = np.tile(no_residual(env), (cfg.blocks, 1))
    alone = fly(EscapeEnv(config, pool, evaluation=True, residual=False), VEHICLE, None,
                cfg.block_ticks)
    planned = fly(env, VEHICLE, zero, cfg.block_ticks)
    assert planned == alone
    cost = plan_cost(env, VEHICLE, zero, cfg.block_ticks)
    assert cost.success == alone['success']
    assert cost.completion_wingbeats == pytest.approx(alone['completion_wingbeats'])


def test_search_never_worsens_and_its_judgement_matches_the_full_episode(setup):
    config, pool, env = setup
    cfg = config.evaluation.oracle
    res = search(env, VEHICLE, cfg)
    assert len(res.history) == cfg.iterations + 1
    assert all(b <= a for a, b in zip(res.history, res.history[1:]))
    assert res.best.cost == res.history[-1] <= res.history[0]
    assert res.flights == 1 + cfg.iterations * (cfg.population - 1)
    full = fly(env, VEHICLE, res.plan, cfg.block_ticks)
    assert full['success'] == res.best.success
    assert full['completion_wingbeats'] == pytest.approx(res.best.completion_wingbeats)
    # Seeded: the same search finds the same plan.
    again = search(env, VEHICLE, cfg)
    assert np.array_equal(again.plan, res.plan) and again.history == res.history


def test_cost_orders_successes_before_failures(setup):
    config, pool, env = setup
    esc = config.escape
    deadline = esc.success_time * esc.wingbeat_frequency
    # A plan that throws the robot over at full residual: no completion.
    wild = np.tile([1.0, 1.0, 1.0, -1.0], (config.evaluation.oracle.blocks, 1))
    out = plan_cost(env, VEHICLE, wild, config.evaluation.oracle.block_ticks)
    assert isinstance(out, Outcome) and not out.success
    assert out.cost > deadline  # any success costs at most the deadline


def test_cli_with_no_iterations_reports_the_controller_twice(tmp_path, capsys):
    import argparse
    import json

    from policy import oracle
    parser = argparse.ArgumentParser()
    oracle.add_arguments(parser)
    args = parser.parse_args(['--vehicles', str(VEHICLE), '--seed', str(SEED),
                              '--iterations', '0', '--out', str(tmp_path), '--quiet'])
    assert oracle.run(args) == 0
    report = json.loads((tmp_path / 'oracle.json').read_text())
    (r,) = report['vehicles']
    # No search: the plan is no residual, so the oracle's flight is the controller's.
    assert r['oracle'] == r['controller']
    assert r['search']['flights'] == 1 and r['search']['history'] == [r['search']['cost']]
    assert report['oracle_success'] == report['controller_success']
    assert f'vehicle {VEHICLE:3d}: controller ' in capsys.readouterr().out
    bad = parser.parse_args(['--vehicles', '-1', '--out', str(tmp_path), '--quiet'])
    assert oracle.run(bad) == 2


def test_config_rejects_more_elites_than_samples():
    from flapping_flight.config import ConfigError
    with pytest.raises(ConfigError, match='evaluation.oracle.elites'):
        load_config(overrides={'evaluation.oracle.population': 8,
                               'evaluation.oracle.elites': 8})
    with pytest.raises(ConfigError, match='evaluation.oracle.smoothing'):
        load_config(overrides={'evaluation.oracle.smoothing': 1.5})
