"""``flapping-flight train``: train the escape policy and ship the actor.

Runs `policy.ddpg.train` (DDPG or TD3), or `policy.imitation.train_dagger` for
``training.algorithm: dagger``, with policy.yaml (``--set KEY=VALUE`` overrides any value by its
dotted key, e.g. ``--set training.gamma=1.0``), writes checkpoints, CSVs and the training curve to
``--out/<run_id>/``, and ships ``actor.pt``, ``meta.json`` (spec, params hash, git commit,
library versions, seed, config, the command and its wall time), the curve and the CSVs to
``policy/weights/<run_id>/`` (``--no-ship`` keeps them in the output folder only).
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
from pathlib import Path
import shlex
import shutil
import sys
import time
from typing import Any

from flapping_flight.config import ConfigError
import yaml

DEFAULT_OUT = Path('out') / 'train'
SHIPPED = ('actor.pt', 'meta.json', 'training_curve.png', 'episodes.csv', 'epochs.csv')


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """Parse ``KEY=VALUE`` strings (VALUE in YAML) into a dict of dotted keys."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition('=')
        if not sep or not key.strip():
            raise ValueError(f'--set expects KEY=VALUE (dotted key), got {item!r}')
        out[key.strip()] = yaml.safe_load(value)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the train options."""
    parser.add_argument('--seed', type=int, default=None,
                        help='training seed (default: policy.yaml training.seed)')
    parser.add_argument('--episodes', type=int, default=None,
                        help='training episodes (default: training.episodes)')
    parser.add_argument('--run-id', default=None,
                        help='name of the run (default: ddpg-s<seed>-<UTC time>)')
    parser.add_argument('--out', type=Path, default=DEFAULT_OUT,
                        help=f'folder for checkpoints and logs (default {DEFAULT_OUT})')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='KEY=VALUE', help='override a policy.yaml value (dotted key)')
    parser.add_argument('--no-ship', action='store_true',
                        help='do not copy the actor into policy/weights/<run_id>/')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def run(args: argparse.Namespace) -> int:
    """Train, save and ship; return the exit code."""
    from .config import load_config
    try:
        overrides = parse_overrides(args.overrides)
        if args.seed is not None:
            overrides['training.seed'] = args.seed
        if args.episodes is not None:
            overrides['training.episodes'] = args.episodes
        config = load_config(overrides=overrides)
    except (ConfigError, ValueError) as exc:
        print(f'flapping-flight train: {exc}', file=sys.stderr)
        return 2
    from .ddpg import train
    from .imitation import train_dagger
    from .weights import build_meta, git_state, params_fingerprint, save_actor, WEIGHTS_DIR
    tc = config.training
    run_id = args.run_id or f'ddpg-s{tc.seed}-{time.strftime("%Y%m%dT%H%M%S", time.gmtime())}'
    out = Path(args.out) / run_id
    # The actor belongs to the parameter files and code it was trained with: record them now.
    start = {**params_fingerprint(), 'git': git_state()}
    t0 = time.perf_counter()
    learn = train_dagger if tc.algorithm == 'dagger' else train
    result = learn(config, out, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    # `flapping-flight ...` and `python -m flapping_flight.cli ...` both leave the subcommand
    # and its options in argv[1:].
    command = 'flapping-flight ' + ' '.join(shlex.quote(a) for a in sys.argv[1:])
    changed = params_fingerprint()['params_hash'] != start['params_hash']
    if changed:
        print('flapping-flight train: warning: the parameter files changed during training; '
              'the weights carry the hash of the start', file=sys.stderr)
    meta = build_meta(config, tc.actor_layers, tc.seed, {
        **start, 'params_changed_during_training': changed, 'run_id': run_id,
        'command': command, 'overrides': overrides,
        'wall_time_s': round(wall, 1), 'timesteps': result.timesteps,
        'episodes': len(result.episodes), 'selected_epoch': result.selected_epoch,
        'epochs': [asdict(e) for e in result.epochs],
        'hover_pool': {'rejected_vehicles': result.pool_rejected,
                       'sim_time_s': round(result.pool_sim_time, 1)}})
    save_actor(out, result.actor, meta)
    print(f'trained {len(result.episodes)} episodes, {result.timesteps} steps in {wall:.0f} s; '
          f'selected epoch {result.selected_epoch}; output {out}')
    if not args.no_ship:
        dest = WEIGHTS_DIR / run_id
        dest.mkdir(parents=True, exist_ok=True)
        for name in SHIPPED:
            if (out / name).is_file():
                shutil.copy2(out / name, dest / name)
        print(f'shipped: {dest}')
    return 0
