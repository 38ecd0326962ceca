"""``flapping-flight oracle``: the fastest open-loop residual found for one vehicle (a bound).

A bound for the policy, measured rather than argued. The policy adds a residual to the
controller from what the robot estimates; the oracle instead searches, for one vehicle, its
noise realization included (the seeded hover state is deep-copied, so every flight of a plan is
the same flight), the open-loop residual plan that completes soonest and still succeeds. What
the oracle cannot beat on a vehicle, no policy on that vehicle can beat with this controller
underneath, up to what the search misses (it is a local search: its figure is an upper bound of
the optimum, found from the controller alone outward).

The plan: `OracleConfig.blocks` actions a in [-1, 1]^4, each held for ``block_ticks`` control
ticks from the trigger, then no residual; the environment drops it at the completion latch, as
it does a policy's residual. The search: the cross-entropy method (Rubinstein 1999) with
elitism: each iteration samples ``population`` plans from a diagonal Gaussian (clipped to
[-1, 1]), the first of them always the best so far, flies them, and moves the mean and std
toward the ``elites`` cheapest by ``smoothing``. It starts from the controller alone (the mean
is the action of no residual, `no_residual`: with the paper's ``affine`` scaling a = 0 adds
1.5 V of thrust).

The cost of a flight (`plan_cost`), in wingbeats, orders every success before every failure:
a success costs its completion wingbeats; a completion whose hold fails, the success deadline's
wingbeats plus its completion wingbeats; no completion, twice the deadline's wingbeats plus the
distance to p_T and the heading error at the end, each over its completion threshold. A search
flight stops as soon as its judgement is known (the hold broken, or held for ``hold_time``);
the reported flights are full evaluation episodes judged by `flapping_flight.escape`.

``turn_wingbeats`` is when the heading first came within the hold's 30 deg: a successful escape
cannot complete before it (it must hold 30 deg from its completion on), so it bounds the
completion of any policy that turns no faster than this one.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field
import json
from pathlib import Path
import sys
import time
from typing import Any

from flapping_flight.stack import load_stack_config
import numpy as np
from sim_node.plant import load_plant_config

from . import obs_spec
from .config import Config, load_config, OracleConfig
from .env import EscapeEnv
from .hover import HoverPool

DEFAULT_OUT = Path('out') / 'oracle'


@dataclass(frozen=True)
class Outcome:
    """One flight of a plan: its cost and what decided it."""

    cost: float
    success: bool
    completion_wingbeats: float | None


@dataclass
class OracleResult:
    """The search on one vehicle."""

    vehicle: int
    seed: int
    plan: np.ndarray
    best: Outcome
    history: list[float] = field(default_factory=list)
    flights: int = 0
    wall_time: float = 0.0


def no_residual(env: EscapeEnv) -> np.ndarray:
    """Return the action whose residual is zero (with ``affine`` scaling a = 0 is +1.5 V)."""
    return obs_spec.unscale_action(np.zeros(obs_spec.ACTION_DIM), env.policy.action)


def plan_action(plan: np.ndarray, block_ticks: int, tick: int, rest: np.ndarray) -> np.ndarray:
    """Return the action of `plan` ((blocks, 4)) at tick `tick` after the trigger; then `rest`."""
    block = tick // block_ticks
    return plan[block] if block < len(plan) else rest


def plan_cost(env: EscapeEnv, vehicle: int, plan: np.ndarray, block_ticks: int) -> Outcome:
    """Fly `plan` on `vehicle` of an evaluation env's pool until its judgement is known."""
    esc = env.escape
    deadline = esc.success_time * esc.wingbeat_frequency
    env.reset(options={'vehicle': vehicle, 'snapshot': 0})
    task = env.task
    rest = no_residual(env)
    tick = 0
    while True:
        _, _, terminated, truncated, info = env.step(plan_action(plan, block_ticks, tick, rest))
        tick += 1
        s = env.state.loop.state
        if env.latched:
            wb = env.latch_time * esc.wingbeat_frequency
            if (task.distance(s.position) > esc.hold_distance
                    or task.heading_error(s.quat) > esc.hold_heading or s.contact):
                return Outcome(deadline + wb, False, wb)
            if info['t'] >= env.latch_time + esc.hold_time - 0.5 * env.state.loop.period:
                return Outcome(wb, True, wb)
        if terminated or truncated:
            if env.latched:
                return Outcome(deadline + env.latch_time * esc.wingbeat_frequency, False,
                               env.latch_time * esc.wingbeat_frequency)
            return Outcome(2.0 * deadline + task.distance(s.position) / esc.completion_distance
                           + task.heading_error(s.quat) / esc.completion_heading, False, None)


def search(env: EscapeEnv, vehicle: int, cfg: OracleConfig,
           progress: bool = False) -> OracleResult:
    """Cross-entropy search of the cheapest plan on `vehicle` of `env`'s pool (module doc)."""
    t_start = time.perf_counter()
    shape = (cfg.blocks, obs_spec.ACTION_DIM)
    rng = np.random.default_rng([cfg.seed, vehicle])
    mean = np.tile(no_residual(env), (cfg.blocks, 1))
    std = np.full(shape, cfg.init_std)
    best_plan = mean.copy()
    best = plan_cost(env, vehicle, best_plan, cfg.block_ticks)
    result = OracleResult(vehicle, env.pool.get(vehicle).seed, best_plan, best, [best.cost], 1)
    for it in range(cfg.iterations):
        plans = np.clip(mean + std * rng.standard_normal((cfg.population,) + shape), -1.0, 1.0)
        plans[0] = best_plan
        outcomes = [best] + [plan_cost(env, vehicle, p, cfg.block_ticks) for p in plans[1:]]
        result.flights += cfg.population - 1
        costs = np.array([o.cost for o in outcomes])
        order = np.argsort(costs, kind='stable')
        if costs[order[0]] < best.cost:
            best_plan, best = plans[order[0]].copy(), outcomes[order[0]]
        elite = plans[order[:cfg.elites]]
        mean = cfg.smoothing * elite.mean(axis=0) + (1.0 - cfg.smoothing) * mean
        std = np.maximum(cfg.smoothing * elite.std(axis=0) + (1.0 - cfg.smoothing) * std,
                         cfg.min_std)
        result.history.append(best.cost)
        if progress:
            print(f'[oracle] vehicle {vehicle} iteration {it + 1}/{cfg.iterations}: best '
                  f'{best.cost:.2f} ({"success" if best.success else "failure"}), '
                  f'{int(np.sum([o.success for o in outcomes]))}/{cfg.population} succeeded, '
                  f'{time.perf_counter() - t_start:.0f} s', file=sys.stderr)
    result.plan, result.best = best_plan, best
    result.wall_time = time.perf_counter() - t_start
    return result


def fly(env: EscapeEnv, vehicle: int, plan: np.ndarray | None,
        block_ticks: int) -> dict[str, Any]:
    """Fly a full evaluation episode of `vehicle` (None: the controller alone); its metrics."""
    env.reset(options={'vehicle': vehicle, 'snapshot': 0})
    rest = no_residual(env)
    tick = 0
    while True:
        a = rest if plan is None else plan_action(plan, block_ticks, tick, rest)
        _, _, terminated, truncated, info = env.step(a)
        tick += 1
        if terminated or truncated:
            break
    metrics = dict(info['metrics'])
    rec = env.record
    turn = next((t for t, q in zip(rec.t, rec.quat)
                 if env.task.heading_error(q) <= env.escape.hold_heading), None)
    metrics['turn_wingbeats'] = (None if turn is None
                                 else (turn - env.t0) * env.escape.wingbeat_frequency)
    return metrics


def oracle_vehicle(config: Config, seed: int, vehicle: int,
                   progress: bool = False) -> dict[str, Any]:
    """Search one vehicle of the seeded evaluation pool; return the report of both flights."""
    cfg = config.evaluation.oracle
    pool = HoverPool(config.policy, load_plant_config(), load_stack_config(), seed,
                     vehicles=vehicle + 1, snapshots=1)
    env = EscapeEnv(config, pool, evaluation=True)
    res = search(env, vehicle, cfg, progress)
    controller = fly(EscapeEnv(config, pool, evaluation=True, residual=False), vehicle, None,
                     cfg.block_ticks)
    oracle = fly(env, vehicle, res.plan, cfg.block_ticks)
    return {'vehicle': vehicle, 'vehicle_seed': res.seed, 'controller': controller,
            'oracle': oracle, 'search': {**asdict(res.best), 'history': res.history,
                                         'flights': res.flights, 'wall_time': res.wall_time},
            'plan': res.plan.tolist()}


def _wb(value: float | None) -> str:
    return '-' if value is None else f'{value:.1f}'


def report_line(r: dict[str, Any]) -> str:
    """Return one vehicle's line of the text report."""
    parts = []
    for name in ('controller', 'oracle'):
        m = r[name]
        parts.append(f'{name} {"success" if m["success"] else "fail"} '
                     f'{_wb(m["completion_wingbeats"])} wb (turn {_wb(m["turn_wingbeats"])})')
    return f'vehicle {r["vehicle"]:3d}: ' + '; '.join(parts)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the oracle options."""
    parser.add_argument('--vehicles', type=int, nargs='+', default=[0],
                        help='vehicle indices of the seeded evaluation pool (default 0)')
    parser.add_argument('--seed', type=int, default=None,
                        help='seed of the vehicles (default: evaluation.seed, as evaluate)')
    parser.add_argument('--iterations', type=int, default=None,
                        help='search iterations (default: evaluation.oracle.iterations)')
    parser.add_argument('--jobs', type=int, default=1, help='vehicles searched at once')
    parser.add_argument('--out', type=Path, default=DEFAULT_OUT,
                        help=f'folder of oracle.json (default {DEFAULT_OUT})')
    parser.add_argument('--json', action='store_true', help='print the JSON report')
    parser.add_argument('--quiet', action='store_true', help='no progress on stderr')


def _one(job: tuple[dict, int, int, bool]) -> dict[str, Any]:
    overrides, seed, vehicle, progress = job
    return oracle_vehicle(load_config(overrides=overrides), seed, vehicle, progress)


def run(args: argparse.Namespace) -> int:
    """Run ``flapping-flight oracle``."""
    overrides = {} if args.iterations is None else {
        'evaluation.oracle.iterations': args.iterations}
    config = load_config(overrides=overrides)
    seed = config.evaluation.seed if args.seed is None else args.seed
    if any(v < 0 for v in args.vehicles) or args.jobs < 1:
        print('flapping-flight oracle: --vehicles must be >= 0 and --jobs >= 1', file=sys.stderr)
        return 2
    jobs = [(overrides, seed, v, not args.quiet) for v in args.vehicles]
    t_start = time.perf_counter()
    if args.jobs > 1 and len(jobs) > 1:
        import multiprocessing
        with multiprocessing.get_context('spawn').Pool(min(args.jobs, len(jobs))) as pool:
            results = pool.map(_one, jobs)
    else:
        results = [_one(job) for job in jobs]
    summary: dict[str, Any] = {'seed': seed, 'oracle': asdict(config.evaluation.oracle),
                               'wall_time': time.perf_counter() - t_start, 'vehicles': results}
    for name in ('controller', 'oracle'):
        wb = [r[name]['completion_wingbeats'] for r in results if r[name]['success']]
        summary[f'{name}_success'] = sum(r[name]['success'] for r in results) / len(results)
        summary[f'{name}_median_wingbeats'] = float(np.median(wb)) if wb else None
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / 'oracle.json').write_text(json.dumps(summary, indent=1) + '\n')
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        for r in results:
            print(report_line(r))
        for name in ('controller', 'oracle'):
            med = summary[f'{name}_median_wingbeats']
            print(f'{name}: {100 * summary[f"{name}_success"]:.0f} % success, median '
                  f'{"-" if med is None else f"{med:.1f}"} wingbeats of the successes')
        print(f'wall time {summary["wall_time"]:.0f} s; report {args.out / "oracle.json"}')
    return 0
