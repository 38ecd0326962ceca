"""``flapping-flight evaluate``: the escape policy and the controller alone on seeded episodes.

Each episode is a fresh randomized vehicle (`policy.hover.vehicle_seed` of ``--seed``) flown to
a converged hover; the policy run and (with ``--baseline``) the controller-alone run start from
deep copies of that same hover state and get the same setpoint jump. Episodes last
``success_time + hold_time`` (3 s) and are judged by `flapping_flight.escape.evaluate_escape`
(completion, success, settling, wingbeats). The summary gives the success rate, the median and
spread (quartiles, range) of the wingbeats to completion and to settling and to each part of
the completion condition on its own (the translation, the heading) with how often the heading
came last, the controller's yaw-command saturation during the turn, and the speed-up of the
policy over the controller;
``--json`` prints it (and every episode) as JSON. The plot is the paper's Figure 5 form: roll,
pitch, yaw, x and heading error against wingbeats since the trigger.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import sys
import time
from typing import Any, Callable

from flapping_flight.config import ConfigError
from flapping_flight.geometry import quat_to_euler_floats
from flapping_flight.stack import load_stack_config
import numpy as np
from sim_node.plant import load_plant_config

from . import obs_spec
from .config import Config, load_config
from .env import EscapeEnv
from .hover import HoverPool
from .train import parse_overrides
from .weights import config_for_weights, configure_torch, load_actor, WeightsError

POLICY = 'policy'
BASELINE = 'controller'
DEFAULT_OUT = Path('out') / 'evaluate'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the evaluate options."""
    parser.add_argument('--episodes', type=int, default=None,
                        help='episodes (default: policy.yaml evaluation.episodes)')
    parser.add_argument('--seed', type=int, default=None,
                        help='seed of the evaluation vehicles (default: evaluation.seed)')
    parser.add_argument('--baseline', action='store_true',
                        help='also fly the controller alone from the same hover states')
    parser.add_argument('--controller-only', action='store_true',
                        help='fly the controller alone only (no weights needed)')
    parser.add_argument('--json', action='store_true', help='print the results as JSON')
    parser.add_argument('--weights', default=None,
                        help='weights folder or run id in policy/weights (default: '
                             'evaluation.weights, else the newest)')
    parser.add_argument('--allow-params-mismatch', action='store_true',
                        help='accept weights trained on other parameter files (same spec)')
    parser.add_argument('--out', type=Path, default=DEFAULT_OUT,
                        help=f'folder for the plot and results (default {DEFAULT_OUT})')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='KEY=VALUE', help='override a policy.yaml value (dotted key)')
    parser.add_argument('--quiet', action='store_true', help='no per-episode lines on stderr')


def _stats(values: list[float]) -> dict[str, Any]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if not v.size:
        return {'n': 0, 'median': None, 'p25': None, 'p75': None, 'min': None, 'max': None}
    return {'n': int(v.size), 'median': float(np.median(v)),
            'p25': float(np.percentile(v, 25)), 'p75': float(np.percentile(v, 75)),
            'min': float(v.min()), 'max': float(v.max())}


def run_episode(env: EscapeEnv, act: Callable[[np.ndarray], np.ndarray] | None,
                state: Any) -> dict[str, Any]:
    """Fly one evaluation episode from `state`; return its metrics and its record."""
    obs, _ = env.reset(options={'state': state})
    zero = np.zeros(obs_spec.ACTION_DIM)
    while True:
        obs, _r, terminated, truncated, info = env.step(zero if act is None else act(obs))
        if terminated or truncated:
            break
    rec = env.record.arrays()
    result = dict(info['metrics'])
    result['termination'] = info['reason']
    result['return'] = info['return']
    cmd = rec['command']
    t = rec['t'] - env.t0
    t_c = result['completion_time']
    turn = t <= (t_c if t_c is not None else t[-1] if t.size else 0.0)
    clip = env.config.policy.action.residual_upper[3]
    if cmd.size and turn.any():
        result['yaw_saturation'] = float(np.mean(np.abs(cmd[turn, 3]) >= clip - 1e-6))
    else:
        result['yaw_saturation'] = None
    result['seed'] = state.seed
    return {'result': result, 'record': rec, 't0': env.t0}


def summarize(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Return success rate and wingbeat statistics of a list of episode results."""
    n = len(results)
    succ = sum(bool(r['success']) for r in results)
    done = [r['completion_wingbeats'] for r in results]
    terms: dict[str, int] = {}
    for r in results:
        key = r['termination'].split(':')[0] if r['termination'] else 'ran to the end'
        terms[key] = terms.get(key, 0) + 1
    sat = [r['yaw_saturation'] for r in results if r['yaw_saturation'] is not None]
    return {'episodes': n, 'successes': succ, 'success_rate': succ / n if n else None,
            'completed': sum(x is not None for x in done),
            'completion_wingbeats': _stats(done),
            'settle_wingbeats': _stats([r['settle_wingbeats'] for r in results]),
            'translation_wingbeats': _stats([r['translation_wingbeats'] for r in results]),
            'heading_wingbeats': _stats([r['heading_wingbeats'] for r in results]),
            # Completions whose last condition to hold was the heading (not the translation).
            'heading_last': sum(r['completion_time'] is not None
                                and r['heading_time'] > r['translation_time'] for r in results),
            'hold_max_distance': _stats([r['hold_max_distance'] for r in results]),
            'ground_contact': sum(bool(r['ground_contact']) for r in results),
            'yaw_saturation': float(np.mean(sat)) if sat else None,
            'terminations': terms}


def _fmt(s: dict[str, Any], scale: float = 1.0) -> str:
    if not s['n']:
        return 'none'
    m, lo, hi, a, b = (scale * s[k] for k in ('median', 'p25', 'p75', 'min', 'max'))
    return f'{m:5.1f} [{lo:5.1f}, {hi:5.1f}] {a:5.1f}-{b:5.1f} (n={s["n"]})'


def report_text(summary: dict[str, Any]) -> str:
    """Return the human-readable results table."""
    lines = [f'escape evaluation: {summary["episodes"]} episodes, seed {summary["seed"]}, '
             f'weights {summary.get("weights") or "-"}; hover vehicles rejected: '
             f'{summary["rejected_vehicles"]}',
             f'{"":18s} {"success":>8s} {"completed":>9s}  '
             f'{"completion wingbeats: median [p25, p75] min-max":50s}  settle wingbeats']
    for name in (POLICY, BASELINE):
        s = summary.get(name)
        if s is None:
            continue
        label = 'policy' if name == POLICY else 'controller alone'
        lines.append(f'{label:18s} {100 * s["success_rate"]:7.1f}% '
                     f'{100 * s["completed"] / s["episodes"]:8.1f}%  '
                     f'{_fmt(s["completion_wingbeats"]):50s}  {_fmt(s["settle_wingbeats"])}')
    for name in (POLICY, BASELINE):
        s = summary.get(name)
        if s is None:
            continue
        sat = s['yaw_saturation']
        lines.append(f'  {name}: hold max distance {_fmt(s["hold_max_distance"], 1e3)} mm; yaw '
                     f'command saturated {"-" if sat is None else f"{100 * sat:.0f}%"} of the '
                     f'turn; contact {s["ground_contact"]}; ends {s["terminations"]}')
        lines.append(f'  {name}: first in the translation part of the completion condition '
                     f'after {_fmt(s["translation_wingbeats"])} wingbeats, within the heading '
                     f'after {_fmt(s["heading_wingbeats"])}; the heading came last in '
                     f'{s["heading_last"]} of {s["completed"]} completions')
    if summary.get('speedup') is not None:
        lines.append(f'median wingbeats, controller alone / policy: {summary["speedup"]:.2f}x')
    lines.append(f'wall time {summary["wall_time"]:.0f} s')
    return '\n'.join(lines)


def plot_figure5(path: Path, runs: dict[str, list[dict[str, Any]]], freq: float,
                 psi_t: float) -> None:
    """Plot roll, pitch, yaw, x and heading error against wingbeats (the paper's Figure 5)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(5, 1, figsize=(7, 11), sharex=True)
    colors = {POLICY: 'tab:blue', BASELINE: 'tab:orange'}
    labels = {POLICY: 'policy + controller', BASELINE: 'controller alone'}
    for name, episodes in runs.items():
        for k, ep in enumerate(episodes):
            rec = ep['record']
            if not rec['t'].size:
                continue
            wb = (rec['t'] - ep['t0']) * freq
            eul = np.array([quat_to_euler_floats(*(float(v) for v in q)) for q in rec['quat']])
            yaw = np.unwrap(eul[:, 2])
            herr = np.degrees(np.abs(np.angle(np.exp(1j * (eul[:, 2] - psi_t)))))
            kw = {'color': colors[name], 'lw': 0.8, 'alpha': 0.6,
                  'label': labels[name] if k == 0 else None}
            axes[0].plot(wb, np.degrees(eul[:, 0]), **kw)
            axes[1].plot(wb, np.degrees(eul[:, 1]), **kw)
            axes[2].plot(wb, np.degrees(yaw), **kw)
            axes[3].plot(wb, rec['position'][:, 0], **kw)
            axes[4].plot(wb, herr, **kw)
            wb_c = ep['result']['completion_wingbeats']
            if wb_c is not None:
                axes[3].axvline(wb_c, color=colors[name], lw=0.5, ls=':')
    for ax, label in zip(axes, ('roll [deg]', 'pitch [deg]', 'yaw [deg]', 'x [m]',
                                '|heading - 180| [deg]')):
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    for deg in (45, 30, 15):
        axes[4].axhline(deg, color='k', lw=0.5, ls='--')
    axes[0].legend(loc='best')
    axes[-1].set_xlabel('wingbeats since the trigger')
    fig.suptitle('Escape maneuver: body kinematics (Figure 5 form)')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def evaluate(config: Config, episodes: int, seed: int, actor: Any | None, baseline: bool,
             plot: Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Fly `episodes` seeded episodes; return the summary (and every episode's result)."""
    t_start = time.perf_counter()
    pool = HoverPool(config.policy, load_plant_config(), load_stack_config(), seed,
                     vehicles=episodes, snapshots=1)
    envs: dict[str, tuple[EscapeEnv, Any]] = {}
    if actor is not None:
        envs[POLICY] = (EscapeEnv(config, pool, evaluation=True), actor.act)
    if baseline:
        envs[BASELINE] = (EscapeEnv(config, pool, evaluation=True, residual=False), None)
    results: dict[str, list] = {name: [] for name in envs}
    kept: dict[str, list] = {name: [] for name in envs}
    for i in range(episodes):
        for name, (env, act) in envs.items():
            ep = run_episode(env, act, pool.get(i))
            results[name].append(ep['result'])
            if len(kept[name]) < config.evaluation.plot_episodes:
                kept[name].append(ep)
            if progress:
                r = ep['result']
                wb = r['completion_wingbeats']
                print(f'[{i + 1}/{episodes}] {name:10s} seed {r["seed"]:>10d}: '
                      f'{"success" if r["success"] else "fail   "} completion '
                      f'{"-" if wb is None else f"{wb:5.1f}"} wingbeats '
                      f'{r["reason"] or ""}', file=sys.stderr)
        pool.release(i)
    summary: dict[str, Any] = {'episodes': episodes, 'seed': seed,
                               'rejected_vehicles': len(pool.rejected)}
    for name in envs:
        summary[name] = summarize(results[name])
    pm = summary.get(POLICY, {}).get('completion_wingbeats', {}).get('median')
    bm = summary.get(BASELINE, {}).get('completion_wingbeats', {}).get('median')
    summary['speedup'] = bm / pm if pm and bm else None
    summary['wall_time'] = time.perf_counter() - t_start
    summary['results'] = results
    if plot is not None and kept:
        plot.parent.mkdir(parents=True, exist_ok=True)
        plot_figure5(plot, kept, config.escape.wingbeat_frequency,
                     config.policy.task.target_heading)
        summary['plot'] = str(plot)
    return summary


def run(args: argparse.Namespace) -> int:
    """Run the evaluation; return the exit code."""
    try:
        overrides = parse_overrides(args.overrides)
        config = load_config(overrides=overrides)
        weights = args.weights or config.evaluation.weights
        if not args.controller_only:
            # Fly the weights with the observation/action spec they were trained with.
            config = config_for_weights(weights, overrides)
    except (ConfigError, ValueError) as exc:
        print(f'flapping-flight evaluate: {exc}', file=sys.stderr)
        return 2
    episodes = args.episodes or config.evaluation.episodes
    seed = config.evaluation.seed if args.seed is None else args.seed
    actor, meta = None, None
    if not args.controller_only:
        configure_torch()
        try:
            actor, meta = load_actor(weights, config, args.allow_params_mismatch)
        except WeightsError as exc:
            print(f'flapping-flight evaluate: {exc}', file=sys.stderr)
            return 2
    out = Path(args.out)
    summary = evaluate(config, episodes, seed, actor, args.baseline or args.controller_only,
                       out / 'figure5.png', progress=not args.quiet)
    summary['weights'] = meta.get('run_id') if meta else None
    out.mkdir(parents=True, exist_ok=True)
    (out / 'results.json').write_text(json.dumps(summary, indent=2) + '\n')
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(report_text(summary))
        print(f'plot: {summary.get("plot")}; results: {out / "results.json"}')
    return 0
