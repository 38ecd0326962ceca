"""PNG plots of a flight analysis (`flapping_flight.bag.analysis.Analysis`).

* ``trajectory.png``: 3-D and top-down path of the true state against the controller reference,
  setpoints and maneuver targets;
* ``kinematics.png``: roll, pitch, yaw, x and the unwrapped heading against wingbeats since each
  maneuver's trigger (the form of the paper's Figure 5), or since the start without one;
* ``wings.png``: wing stroke and rotation angles over a few wingbeats, and their per-wingbeat
  amplitude over the flight (sim/wing_state);
* ``adaptation.png``: the controller's adapted parameters m_hat, d_z_hat, the torque trims
  tau_0_hat (solid) and disturbances d_hat (dashed) (controller/state).

Figures are drawn with matplotlib's Agg canvas directly (no pyplot, no global backend change);
lines are decimated to ``analysis.plot_points`` points. A plot whose data the bag lacks is
skipped. Matplotlib is imported only here.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

DPI = 80
TICKS = 5   # major ticks per axis at most: tick artists are most of matplotlib's drawing time
#: A fixed title height spares matplotlib's per-axes title placement (a tick-label layout pass).
RC = {'axes.titley': 1.0}


def _lean(*axes: Any) -> None:
    """Bound the tick count of every axis of `axes` (2-D or 3-D)."""
    from matplotlib.ticker import MaxNLocator
    for ax in axes:
        for axis in (ax.xaxis, ax.yaxis, getattr(ax, 'zaxis', None)):
            if axis is not None:
                axis.set_major_locator(MaxNLocator(TICKS))


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path) -> Path:
    # zlib level 1: a tenth of the plotting time saved for files ~1.5x larger.
    fig.savefig(path, dpi=DPI, pil_kwargs={'compress_level': 1})
    return path


def _thin(n: int, points: int) -> slice:
    return slice(None, None, max(1, int(math.ceil(n / points))))


def write_plots(analysis: Any, out_dir: Path) -> list[Path]:
    """Draw every plot the bag's data allows into `out_dir`; return the files written."""
    import matplotlib
    makers: tuple[Callable[[Any, Path], Path | None], ...] = (
        plot_trajectory, plot_kinematics, plot_wings, plot_adaptation)
    with matplotlib.rc_context(RC):
        return [p for p in (make(analysis, Path(out_dir)) for make in makers) if p is not None]


def plot_trajectory(analysis: Any, out_dir: Path) -> Path | None:
    """3-D and top-down trajectory against the reference; None without a true state."""
    flight = analysis.flight
    truth = flight.truth
    if truth is None:
        return None
    points = analysis.config.plot_points
    fig = _figure(11.0, 5.0)
    ax3 = fig.add_subplot(1, 2, 1, projection='3d')
    ax2 = fig.add_subplot(1, 2, 2)
    s = _thin(truth.t.size, points)
    p = truth.position[s]
    ax3.plot(p[:, 0], p[:, 1], p[:, 2], lw=1.0, label=f'true ({truth.source})')
    ax2.plot(p[:, 0], p[:, 1], lw=1.0, label=f'true ({truth.source})')
    ctrl = flight.controller
    ref = None if ctrl is None else ctrl.stack('ref_x', 'ref_y', 'ref_z')
    if ref is not None and ref.shape[0]:
        r = ref[_thin(ref.shape[0], points)]
        ax3.plot(r[:, 0], r[:, 1], r[:, 2], '--', lw=1.0, label='reference')
        ax2.plot(r[:, 0], r[:, 1], '--', lw=1.0, label='reference')
    if flight.setpoints is not None:
        sp = flight.setpoints.position
        ax3.scatter(sp[:, 0], sp[:, 1], sp[:, 2], marker='x', color='k', label='setpoints')
        ax2.scatter(sp[:, 0], sp[:, 1], marker='x', color='k', label='setpoints')
    for m in analysis.maneuvers:
        tx, ty, tz = m.result.target
        ax3.scatter([tx], [ty], [tz], marker='o', facecolors='none', edgecolors='r', s=60)
        ax2.scatter([tx], [ty], marker='o', facecolors='none', edgecolors='r', s=60,
                    label='maneuver target')
    ax3.set_xlabel('x [m]')
    ax3.set_ylabel('y [m]')
    ax3.set_zlabel('z [m]')
    ax3.set_title('trajectory (W)')
    ax2.set_xlabel('x [m]')
    ax2.set_ylabel('y [m]')
    ax2.set_aspect('equal', adjustable='datalim')
    ax2.grid(True, alpha=0.4)
    ax2.set_title('top down')
    ax2.legend(loc='upper right', fontsize=8)
    _lean(ax3, ax2)
    fig.subplots_adjust(left=0.0, right=0.98, bottom=0.1, top=0.92, wspace=0.25)
    return _save(fig, out_dir / 'trajectory.png')


def plot_kinematics(analysis: Any, out_dir: Path) -> Path | None:
    """Roll, pitch, yaw, x and heading against wingbeats; None without a true state."""
    truth = analysis.flight.truth
    if truth is None:
        return None
    f = analysis.escape_config.wingbeat_frequency
    points = analysis.config.plot_points
    fig = _figure(8.0, 10.0)
    axes = fig.subplots(5, 1, sharex=True)
    windows = []
    if analysis.maneuvers:
        for k, m in enumerate(analysis.maneuvers):
            t0 = m.trigger.t0
            lo = np.searchsorted(truth.t, t0 - analysis.config.kinematics_before)
            hi = np.searchsorted(truth.t, t0 + analysis.escape_config.settle_window,
                                 side='right')
            windows.append((slice(lo, hi), t0, m, f'maneuver {k + 1} (t0 {t0:.2f} s)'))
        xlabel = 'wingbeats since the trigger'
    else:
        windows.append((slice(None), float(truth.t[0]), None, truth.source))
        xlabel = 'wingbeats since the start'
    for sl, t0, m, label in windows:
        t = truth.t[sl]
        if t.size == 0:
            continue
        s = _thin(t.size, points)
        beats = (t[s] - t0) * f
        euler = np.degrees(truth.euler[sl])
        heading = np.degrees(np.unwrap(truth.euler[sl, 2]))
        heading -= 360.0 * np.round(heading[0] / 360.0)
        yaw = euler[s, 2].copy()
        yaw[1:][np.abs(np.diff(yaw)) > 180.0] = np.nan   # a break, not a line, at the +-180 wrap
        series = (euler[s, 0], euler[s, 1], yaw, truth.position[sl][s, 0], heading[s])
        for ax, y in zip(axes, series):
            ax.plot(beats, y, lw=1.0, label=label)
        if m is not None:
            r = m.result
            axes[3].axhline(r.target[0], color='r', ls=':', lw=0.8)
            target = math.degrees(r.target_heading)
            target += 360.0 * np.round((heading[-1] - target) / 360.0)
            axes[4].axhline(target, color='r', ls=':', lw=0.8)
            for when, style in ((r.completion_time, '--'), (r.settle_time, ':')):
                if when is not None:
                    for ax in axes:
                        ax.axvline(when * f, color='k', ls=style, lw=0.8)
    for ax, name in zip(axes, ('roll [deg]', 'pitch [deg]', 'yaw [deg]', 'x [m]',
                               'heading [deg]')):
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.4)
    names = ', '.join(w[3] for w in windows)
    axes[0].set_title(f'body kinematics, {names} (true state; dashed: completion, dotted: '
                      'settled)', fontsize=10)
    if len(windows) > 1:
        axes[0].legend(loc='upper right', fontsize=8)
    axes[-1].set_xlabel(xlabel)
    _lean(*axes)
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.05, top=0.96, hspace=0.12)
    return _save(fig, out_dir / 'kinematics.png')


def _per_wingbeat_amplitude(t: np.ndarray, angles: np.ndarray, f: float
                            ) -> tuple[np.ndarray, np.ndarray]:
    beat = np.floor((t - t[0]) * f).astype(np.int64)
    starts = np.flatnonzero(np.concatenate(([True], beat[1:] != beat[:-1])))
    hi = np.maximum.reduceat(angles, starts, axis=0)
    lo = np.minimum.reduceat(angles, starts, axis=0)
    return t[starts], 0.5 * (hi - lo)


def plot_wings(analysis: Any, out_dir: Path) -> Path | None:
    """Wing stroke and rotation (zoom and per-wingbeat amplitude); None without wing data."""
    wings = analysis.flight.wings
    if wings is None or wings.t.size < 2:
        return None
    f = analysis.escape_config.wingbeat_frequency
    cfg = analysis.config
    if analysis.maneuvers:
        start = analysis.maneuvers[0].trigger.t0
    else:
        start = 0.5 * (wings.t[0] + wings.t[-1])
    lo = np.searchsorted(wings.t, start)
    hi = np.searchsorted(wings.t, start + cfg.wing_zoom_wingbeats / f, side='right')
    fig = _figure(11.0, 6.5)
    grid = fig.add_gridspec(2, 2)
    zoom = (fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[1, 0]))
    amp_ax = fig.add_subplot(grid[:, 1])
    deg = np.degrees(wings.angles)
    beats = (wings.t[lo:hi] - start) * f
    t_amp, amp = _per_wingbeat_amplitude(wings.t, deg, f)
    s = _thin(t_amp.size, cfg.plot_points)
    for ax, (col_l, col_r, what) in zip(zoom, ((0, 2, 'stroke'), (1, 3, 'rotation'))):
        for col, side, style in ((col_l, 'left', '-'), (col_r, 'right', '--')):
            ax.plot(beats, deg[lo:hi, col], style, lw=1.0, label=side)
            amp_ax.plot(t_amp[s], amp[s, col], style, lw=1.0, label=f'{what} {side}')
        ax.set_ylabel(f'{what} [deg]')
        ax.grid(True, alpha=0.4)
    for m in analysis.maneuvers:
        amp_ax.axvline(m.trigger.t0, color='r', ls=':', lw=0.8)
    zoom[0].set_title('wing angles (sim/wing_state; solid: left, dashed: right)')
    zoom[1].set_xlabel(f'wingbeats since t = {start:.3f} s')
    amp_ax.set_title('half peak-to-peak per wingbeat')
    amp_ax.set_ylabel('amplitude [deg]')
    amp_ax.set_xlabel('t [s] (stamps)')
    amp_ax.grid(True, alpha=0.4)
    amp_ax.legend(loc='lower right', fontsize=8)
    _lean(*zoom, amp_ax)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.08, top=0.95, wspace=0.2, hspace=0.15)
    return _save(fig, out_dir / 'wings.png')


def plot_adaptation(analysis: Any, out_dir: Path) -> Path | None:
    """Adapted parameters against time; None without the controller state."""
    ctrl = analysis.flight.controller
    if ctrl is None or ctrl.t.size < 2 or ctrl.get('m_hat') is None:
        return None
    s = _thin(ctrl.t.size, analysis.config.plot_points)
    t = ctrl.t[s]
    rows = (('m_hat [g]', (('m_hat', '-', 'C0'),)),
            ('d_z_hat [mN]', (('d_z_hat', '-', 'C0'),)),
            ('torque trims [mN m]', (('tau_x0_hat', '-', 'C0'), ('tau_y0_hat', '-', 'C1'),
                                     ('tau_z0_hat', '-', 'C2'), ('d_roll_hat', '--', 'C0'),
                                     ('d_pitch_hat', '--', 'C1'), ('d_yaw_hat', '--', 'C2'))))
    fig = _figure(8.0, 7.0)
    axes = fig.subplots(len(rows), 1, sharex=True)
    for ax, (ylabel, cols) in zip(axes, rows):
        for name, style, color in cols:
            col = ctrl.get(name)
            if col is not None:
                ax.plot(t, col[s] * 1e3, style, color=color, lw=1.0, label=name)
        for m in analysis.maneuvers:
            ax.axvline(m.trigger.t0, color='r', ls=':', lw=0.8)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.4)
    axes[-1].legend(loc='upper left', fontsize=8, ncol=2)
    axes[0].set_title('adapted parameters (controller/state, flying samples)')
    axes[-1].set_xlabel('t [s] (controller time)')
    _lean(*axes)
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.08, top=0.95, hspace=0.12)
    return _save(fig, out_dir / 'adaptation.png')
