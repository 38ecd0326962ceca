"""System identification in simulation: the linear force map, found as on the robot.

With the torso held (welded, no gravity), sweep each command channel around hover, average the
aerodynamic force and moment over whole wingbeats, and fit the map of MODEL.md 8.1:
F_z = K_Fz (u_z - V_s), tau_x = K_Tx delta_v + tau_x0, tau_y = K_Ty v_0 + tau_y0,
tau_z = K_Tz delta_sigma + tau_z0. Moments are taken about the vehicle CoM, in the body frame.
`flapping-flight identify` prints the map (or JSON) and can plot lift and torques.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass
import json
import math
from pathlib import Path

import numpy as np

from .plant import load_plant_config, Plant, PlantConfig
from .plant.physics import COL


@dataclass(frozen=True)
class CycleAverage:
    """Wingbeat-averaged loads under one constant command (torso held).

    force: (3,) mean aero force [N, B]; moment: (3,) mean aero moment about the vehicle CoM
    [N m, B]; stroke_amplitude: half peak-to-peak stroke, mean of both wings [rad];
    rotation_peak: largest |wing rotation| [rad].
    """

    command: tuple[float, float, float, float]
    force: tuple[float, float, float]
    moment: tuple[float, float, float]
    stroke_amplitude: float
    rotation_peak: float


def vehicle_com(plant: Plant) -> np.ndarray:
    """Return the whole vehicle's CoM in the torso frame at zero wing angles [m]."""
    v = plant.vehicle
    h = v.hinge
    parts = [
        (v.torso.mass, np.array(v.torso.com)),
        (v.leading_edge_left.mass, np.array(v.leading_edge_left.com)
         + [0.0, h.shoulder_width, h.stroke_plane_offset]),
        (v.wing_left.mass, np.array(v.wing_left.com)
         + [0.0, h.shoulder_width, h.stroke_plane_offset]),
        (v.leading_edge_right.mass, np.array(v.leading_edge_right.com)
         + [0.0, -h.shoulder_width, h.stroke_plane_offset]),
        (v.wing_right.mass, np.array(v.wing_right.com)
         + [0.0, -h.shoulder_width, h.stroke_plane_offset]),
    ]
    total = sum(mass for mass, _ in parts)
    return sum(mass * c for mass, c in parts) / total


def cycle_average(plant: Plant, command: tuple[float, float, float, float],
                  settle_beats: int = 20, average_beats: int = 20) -> CycleAverage:
    """Hold `command` on a welded-torso plant; average over whole wingbeats after settling."""
    plant.reset(seed=0)
    period = 1.0 / plant.vehicle.drive.frequency
    tick = plant.n_sub * plant.dt
    settle = int(round(settle_beats * period / tick))
    count = int(round(average_beats * period / tick))
    # Whole beats: 34 Hz and 2 ms ticks are incommensurate, so average an integer tick count
    # closest to whole beats (error < 1 tick over 20 beats).
    for _ in range(settle):
        plant.step(command)
    force = np.zeros(3)
    moment = np.zeros(3)
    stroke = np.zeros((count * plant.n_sub, 2))
    rot_peak = 0.0
    com = vehicle_com(plant)
    for i in range(count):
        snap = plant.step(command).snapshot
        f = snap[:, COL['aero_force']]
        m_origin = snap[:, COL['aero_moment']]
        force += f.sum(axis=0)
        # Move the moment from the torso origin to the vehicle CoM: M_c = M_o - r_oc x F.
        moment += (m_origin - np.cross(com, f)).sum(axis=0)
        ang = snap[:, COL['wing_angles']]
        stroke[i * plant.n_sub:(i + 1) * plant.n_sub] = ang[:, [0, 2]]
        rot_peak = max(rot_peak, float(np.max(np.abs(ang[:, [1, 3]]))))
    n = count * plant.n_sub
    amp = 0.5 * float(np.mean(stroke.max(axis=0) - stroke.min(axis=0)))
    return CycleAverage(command=tuple(float(c) for c in command),
                        force=tuple(float(x) for x in force / n),
                        moment=tuple(float(x) for x in moment / n),
                        stroke_amplitude=amp, rotation_peak=rot_peak)


@dataclass(frozen=True)
class ForceMap:
    """The fitted linear force map (MODEL.md 8.1 symbols, SI units)."""

    k_fz: float
    v_s: float
    k_tx: float
    tau_x0: float
    k_ty: float
    tau_y0: float
    k_tz: float
    tau_z0: float
    hover_amplitude: float  # where the measured lift curve crosses the weight [V]


def _fit(x: list[float], y: list[float]) -> tuple[float, float]:
    slope, offset = np.polyfit(np.asarray(x), np.asarray(y), 1)
    return float(slope), float(offset)


def identify(cfg: PlantConfig, hover: float = 10.0,
             lift_voltages: tuple[float, ...] = (6.0, 8.0, 10.0, 12.0, 14.0, 16.0),
             delta_v: tuple[float, ...] = (-1.0, 0.0, 1.0),
             v_0: tuple[float, ...] = (-1.0, 0.0, 1.0),
             delta_sigma: tuple[float, ...] = (-0.1, 0.0, 0.1),
             beats: int = 20) -> tuple[ForceMap, dict[str, list[CycleAverage]]]:
    """Sweep each input around hover (torso held) and fit the linear force map.

    Returns the map and the runs of each sweep ('lift', 'roll', 'pitch', 'yaw').
    """
    plant = Plant(cfg, seed=0, randomize=False, sensor_noise=False, actuation_noise=False,
                  fixed_base=True)

    def sweep(cmds: list[tuple[float, float, float, float]]) -> list[CycleAverage]:
        return [cycle_average(plant, c, settle_beats=beats, average_beats=beats) for c in cmds]

    runs = {
        'lift': sweep([(u, 0.0, 0.0, 0.0) for u in lift_voltages]),
        'roll': sweep([(hover, dv, 0.0, 0.0) for dv in delta_v]),
        'pitch': sweep([(hover, 0.0, v0, 0.0) for v0 in v_0]),
        'yaw': sweep([(hover, 0.0, 0.0, ds) for ds in delta_sigma]),
    }
    lifts = [r.force[2] for r in runs['lift']]
    k_fz, off = _fit(list(lift_voltages), lifts)
    v_s = -off / k_fz
    roll = [r.moment[0] for r in runs['roll']]
    pitch = [r.moment[1] for r in runs['pitch']]
    yaw = [r.moment[2] for r in runs['yaw']]
    k_tx, tx0 = _fit(list(delta_v), roll)
    k_ty, ty0 = _fit(list(v_0), pitch)
    k_tz, tz0 = _fit(list(delta_sigma), yaw)
    weight = cfg.vehicle.mass * cfg.sim.gravity
    fmap = ForceMap(k_fz=k_fz, v_s=v_s, k_tx=k_tx, tau_x0=tx0, k_ty=k_ty, tau_y0=ty0, k_tz=k_tz,
                    tau_z0=tz0, hover_amplitude=float(np.interp(weight, lifts, lift_voltages)))
    return fmap, runs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `identify` options."""
    parser.add_argument('--vehicle', default='vehicle.yaml', help='vehicle parameter file')
    parser.add_argument('--sim', default='sim.yaml', help='simulator parameter file')
    parser.add_argument('--beats', type=int, default=20,
                        help='wingbeats to settle, then to average, per operating point')
    parser.add_argument('--json', action='store_true', help='print the map as JSON')
    parser.add_argument('--plot', type=Path, default=None,
                        help='write lift and torque plots (PNG) into this folder')


def run(args: argparse.Namespace) -> int:
    """Run the identification and report it."""
    cfg = load_plant_config(args.vehicle, args.sim)
    fmap, runs = identify(cfg, beats=args.beats)
    if args.json:
        print(json.dumps({'force_map': asdict(fmap),
                          'runs': {k: [asdict(r) for r in v] for k, v in runs.items()}},
                         indent=2))
    else:
        gf = 1000.0 / cfg.sim.gravity
        print(f'force map of {cfg.vehicle.name} (torso held, {args.beats} beats averaged)')
        print(f'  K_Fz   = {fmap.k_fz:.5f} N/V     V_s    = {fmap.v_s:.4f} V')
        print(f'  K_Tx   = {fmap.k_tx * 1e3:.4f} N mm/V  tau_x0 = {fmap.tau_x0 * 1e3:+.4f} N mm')
        print(f'  K_Ty   = {fmap.k_ty * 1e3:.4f} N mm/V  tau_y0 = {fmap.tau_y0 * 1e3:+.4f} N mm')
        print(f'  K_Tz   = {fmap.k_tz * 1e3:.4f} N mm    tau_z0 = {fmap.tau_z0 * 1e3:+.4f} N mm')
        print(f'  hover amplitude for {cfg.vehicle.mass * 1e3:.2f} g: '
              f'{fmap.hover_amplitude:.3f} V')
        print('  u_z [V]  lift [gf]  stroke amp [deg]  peak rotation [deg]')
        for r in runs['lift']:
            print(f'  {r.command[0]:6.1f}  {r.force[2] * gf:9.2f}  '
                  f'{math.degrees(r.stroke_amplitude):16.1f}  '
                  f'{math.degrees(r.rotation_peak):19.1f}')
    if args.plot is not None:
        plot_identification(runs, cfg, args.plot)
    return 0


def plot_identification(runs: dict[str, list[CycleAverage]], cfg: PlantConfig,
                        folder: Path) -> list[Path]:
    """Write lift-vs-amplitude and torque-vs-input plots; return the files written."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    gf = 1000.0 / cfg.sim.gravity
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.plot([r.command[0] for r in runs['lift']], [r.force[2] * gf for r in runs['lift']], 'o-')
    ax.axhline(cfg.vehicle.mass * 1000.0, ls='--', c='gray', label='weight')
    ax.set_xlabel('u_z [V]')
    ax.set_ylabel('cycle-averaged lift [gf]')
    ax.legend()
    ax.grid(True)
    out = [folder / 'identify_lift.png', folder / 'identify_torques.png']
    fig.tight_layout()
    fig.savefig(out[0], dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for axis, (name, ch, label) in enumerate((('roll', 1, 'delta_v [V]'),
                                              ('pitch', 2, 'v_0 [V]'),
                                              ('yaw', 3, 'delta_sigma [-]'))):
        axes[axis].plot([r.command[ch] for r in runs[name]],
                        [r.moment[axis] * 1e3 for r in runs[name]], 'o-')
        axes[axis].set_xlabel(label)
        axes[axis].set_ylabel(f'{name} torque [N mm]')
        axes[axis].grid(True)
    fig.tight_layout()
    fig.savefig(out[1], dpi=100)
    plt.close(fig)
    return out
