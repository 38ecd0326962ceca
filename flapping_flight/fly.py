"""`flapping-flight fly hover|figure8|step`: a scripted flight in the ROS-free closed loop.

The MuJoCo plant with its sensors (noise, 25 ms mocap latency) and dynamics randomization on by
default, the MARG and position fusion and the controller, in the node graph's pipelined lockstep
schedule (`sim_node.lockstep.ClosedLoop`), flying one of `flapping_flight.missions.MISSIONS`.
Prints the tracking-error table in the paper's Table I form (true CoM minus the controller's
reference; transient = takeoff, steps, trajectory, landing; steady state = hover at rest),
averaged over ``--seeds`` randomized flights (seeds seed, seed + 1, ...); ``--json`` prints the
same numbers as JSON; ``--plot DIR`` writes PNGs of the first flight.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys

from flapping_flight.metrics import average_tables, TrackingTable
from flapping_flight.missions import MissionResult, MISSIONS, run_mission
import numpy as np

#: The paper's Table I (10 real flights, mm): RMS and max per axis, transient and steady.
PAPER_TABLE = {
    'transient': {'x': (21.92, 95.20), 'y': (27.20, 62.01), 'z': (11.33, 41.52)},
    'steady': {'x': (18.67, 51.80), 'y': (14.63, 32.49), 'z': (3.95, 13.75)},
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `fly` options."""
    parser.add_argument('mission', choices=MISSIONS, help='which scripted flight')
    parser.add_argument('--seed', type=int, default=0, help='plant seed of the first flight')
    parser.add_argument('--seeds', type=int, default=1,
                        help='number of randomized flights averaged (seed, seed + 1, ...)')
    parser.add_argument('--no-randomize', action='store_true',
                        help='nominal vehicle (no dynamics randomization)')
    parser.add_argument('--no-noise', action='store_true',
                        help='no sensor noise (biases, white noise; mocap latency stays)')
    parser.add_argument('--hover-duration', type=float, default=None,
                        help='hover time of the hover mission [s] (default: stack.yaml)')
    parser.add_argument('--json', action='store_true', help='print the numbers as JSON')
    parser.add_argument('--plot', type=Path, default=None,
                        help='write PNG plots of the first flight into this folder')


def compare(table: TrackingTable) -> dict[str, bool]:
    """Return, per 'part.axis.rms|max', whether the table is at or below the paper's."""
    out = {}
    for part in ('transient', 'steady'):
        for i, axis in enumerate('xyz'):
            stats = getattr(table, part)[i]
            rms, peak = PAPER_TABLE[part][axis]
            out[f'{part}.{axis}.rms'] = bool(stats.rms <= rms)
            out[f'{part}.{axis}.max'] = bool(stats.peak <= peak)
    return out


def fly(mission: str, seed: int = 0, seeds: int = 1, randomize: bool = True,
        sensor_noise: bool = True, hover_duration: float | None = None
        ) -> tuple[TrackingTable, list[MissionResult]]:
    """Fly `seeds` flights of `mission`; return the averaged table and every result."""
    results = [run_mission(mission, seed + k, randomize=randomize, sensor_noise=sensor_noise,
                           hover_duration=hover_duration) for k in range(seeds)]
    return average_tables([r.table for r in results]), results


def report(mission: str, table: TrackingTable, results: list[MissionResult]) -> dict:
    """Return the JSON-friendly summary of a `fly` run."""
    return {
        'mission': mission,
        'seeds': [r.seed for r in results],
        'table': table.as_dict(),
        'paper': PAPER_TABLE,
        'at_or_below_paper': compare(table),
        'flights': [{'seed': r.seed, 'success': r.success, 'failure': r.failure,
                     'duration': r.duration, 'table': r.table.as_dict()} for r in results],
    }


def run(args: argparse.Namespace) -> int:
    """Fly, print the table (or JSON), optionally plot; exit 1 if a flight failed."""
    if args.seeds < 1:
        print('fly: --seeds must be at least 1', file=sys.stderr)
        return 2
    table, results = fly(args.mission, args.seed, args.seeds, not args.no_randomize,
                         not args.no_noise, args.hover_duration)
    summary = report(args.mission, table, results)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f'{args.mission}: {len(results)} flight(s), seeds {results[0].seed}'
              f'..{results[-1].seed}, randomize {not args.no_randomize}, '
              f'sensor noise {not args.no_noise}')
        for r in results:
            state = 'ok' if r.success else f'FAILED ({r.failure})'
            print(f'  seed {r.seed}: {r.duration:.1f} s, {state}')
        print('tracking error (true CoM - reference), averaged over the flights:')
        print(table.text())
        worse = [k for k, ok in summary['at_or_below_paper'].items() if not ok]
        print('at or below the paper (Table I) on every RMS and max'
              if not worse else 'above the paper on: ' + ', '.join(worse))
    if args.plot is not None:
        for path in plot_flight(results[0], args.plot):
            print(f'wrote {path}', file=sys.stderr if args.json else sys.stdout)
    return 0 if all(r.success for r in results) else 1


def plot_flight(result: MissionResult, folder: Path) -> list[Path]:
    """Write position/reference, error and command plots of one flight; return the files."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from flapping_flight.control import TELEMETRY_LABELS
    folder.mkdir(parents=True, exist_ok=True)
    col = {name: i for i, name in enumerate(TELEMETRY_LABELS)}
    log = result.log
    t, p, tel = log['t'], log['true_position'], log['telemetry']
    ref = tel[:, [col['ref_x'], col['ref_y'], col['ref_z']]]
    stem = f'fly_{result.name}_seed{result.seed}'
    out = [folder / f'{stem}_position.png', folder / f'{stem}_error.png',
           folder / f'{stem}_command.png']
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, axis in enumerate('xyz'):
        axes[i].plot(t, p[:, i], label='true CoM')
        axes[i].plot(t, ref[:, i], '--', label='reference')
        axes[i].plot(t, log['est_position'][:, i], ':', label='estimate')
        axes[i].set_ylabel(f'{axis} [m]')
        axes[i].grid(True)
    axes[0].legend(loc='best')
    axes[-1].set_xlabel('t [s]')
    fig.suptitle(f'{result.name}, seed {result.seed}')
    fig.tight_layout()
    fig.savefig(out[0], dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    err = (p - ref) * 1000.0
    for i, axis in enumerate('xyz'):
        axes[0].plot(t, err[:, i], label=axis)
    axes[0].set_ylabel('true - reference [mm]')
    axes[0].legend(loc='best')
    axes[0].grid(True)
    est = (log['est_position'] - p) * 1000.0
    for i, axis in enumerate('xyz'):
        axes[1].plot(t, est[:, i], label=axis)
    axes[1].set_ylabel('estimate - true [mm]')
    axes[1].set_xlabel('t [s]')
    axes[1].grid(True)
    fig.tight_layout()
    fig.savefig(out[1], dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    names = (('u_z', 'u_z [V]'), ('delta_v', 'delta_v [V]'), ('v_0', 'v_0 [V]'),
             ('delta_sigma', 'delta_sigma [-]'))
    mode = tel[:, col['mode']]
    for ax, (name, label) in zip(axes, names):
        ax.plot(t, tel[:, col[name]], lw=0.5)
        ax.set_ylabel(label)
        ax.grid(True)
    ax2 = axes[0].twinx()
    ax2.plot(t, mode, 'k:', lw=0.8)
    ax2.set_ylabel('mode')
    ax2.set_yticks(np.arange(0, 7))
    axes[-1].set_xlabel('t [s]')
    fig.tight_layout()
    fig.savefig(out[2], dpi=100)
    plt.close(fig)
    return out
