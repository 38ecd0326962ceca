"""Flight metrics shared by `flapping-flight fly`, `evaluate` and `analyze` (pure, numpy only).

The tracking-error table is the paper's Table I form: per axis, the mean, RMS and maximum of
|error| split into "transient" (takeoff, altitude steps, landing, trajectories) and "steady
state" (hover with a settled reference) samples, in millimetres. Error is the true (or
motion-capture) CoM position minus the controller's reference position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

#: Supervisor mode values (flapping_flight.control.Mode) counted as flight.
MODE_TAKEOFF, MODE_HOVER, MODE_TRACK, MODE_LAND, MODE_EMERGENCY = 1, 2, 3, 4, 5
FLYING_MODES = (MODE_TAKEOFF, MODE_HOVER, MODE_TRACK, MODE_LAND, MODE_EMERGENCY)


@dataclass(frozen=True)
class AxisStats:
    """Mean (signed), RMS and peak (max |.|) of one axis' error [mm]."""

    mean: float
    rms: float
    peak: float


@dataclass(frozen=True)
class TrackingTable:
    """Table I: per axis (x, y, z), transient and steady-state error statistics [mm]."""

    transient: tuple[AxisStats, AxisStats, AxisStats]
    steady: tuple[AxisStats, AxisStats, AxisStats]
    transient_seconds: float
    steady_seconds: float

    def as_dict(self) -> dict:
        """Return a JSON-friendly nested dict."""
        return {part: {axis: vars(stats) for axis, stats in zip('xyz', getattr(self, part))}
                for part in ('transient', 'steady')} | {
            'transient_seconds': self.transient_seconds, 'steady_seconds': self.steady_seconds}

    def text(self) -> str:
        """Return the table as text in the paper's layout."""
        lines = ['axis | transient mean / RMS / max [mm] | steady-state mean / RMS / max [mm]',
                 '-----|----------------------------------|-----------------------------------']
        for i, axis in enumerate('xyz'):
            a, b = self.transient[i], self.steady[i]
            lines.append(f'  {axis}  | {a.mean:8.2f} / {a.rms:6.2f} / {a.peak:7.2f}    |'
                         f' {b.mean:8.2f} / {b.rms:6.2f} / {b.peak:7.2f}')
        lines.append(f'({self.transient_seconds:.1f} s transient, '
                     f'{self.steady_seconds:.1f} s steady state)')
        return '\n'.join(lines)


def _stats(err: np.ndarray) -> tuple[AxisStats, AxisStats, AxisStats]:
    if err.shape[0] == 0:
        nan = AxisStats(float('nan'), float('nan'), float('nan'))
        return nan, nan, nan
    mm = err * 1000.0
    return tuple(AxisStats(float(np.mean(mm[:, i])), float(np.sqrt(np.mean(mm[:, i] ** 2))),
                           float(np.max(np.abs(mm[:, i])))) for i in range(3))


def steady_mask(mode: npt.ArrayLike, ref_velocity: npt.ArrayLike,
                settle_speed: float = 1e-3) -> np.ndarray:
    """Return the steady-state samples: HOVER with the reference at rest (|v_ref| < settle)."""
    mode = np.asarray(mode)
    speed = np.linalg.norm(np.asarray(ref_velocity, dtype=float), axis=1)
    return (mode == MODE_HOVER) & (speed < settle_speed)


def tracking_table(t: npt.ArrayLike, position: npt.ArrayLike, reference: npt.ArrayLike,
                   mode: npt.ArrayLike, ref_velocity: npt.ArrayLike,
                   settle_speed: float = 1e-3) -> TrackingTable:
    """Return Table I from per-sample time [s], position and reference [m, W] and mode.

    Flight samples are those with a flying mode; steady state is `steady_mask`, transient the
    other flight samples.
    """
    t = np.asarray(t, dtype=float)
    err = np.asarray(position, dtype=float) - np.asarray(reference, dtype=float)
    mode = np.asarray(mode)
    flying = np.isin(mode, FLYING_MODES)
    steady = flying & steady_mask(mode, ref_velocity, settle_speed)
    transient = flying & ~steady
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    return TrackingTable(transient=_stats(err[transient]), steady=_stats(err[steady]),
                         transient_seconds=float(transient.sum()) * dt,
                         steady_seconds=float(steady.sum()) * dt)


def average_tables(tables: list[TrackingTable]) -> TrackingTable:
    """Average each entry over several flights (the paper's 10-flight table)."""
    def avg(part: str) -> tuple[AxisStats, AxisStats, AxisStats]:
        return tuple(AxisStats(*(float(np.nanmean([getattr(getattr(tb, part)[i], f)
                                                  for tb in tables]))
                                 for f in ('mean', 'rms', 'peak'))) for i in range(3))
    return TrackingTable(transient=avg('transient'), steady=avg('steady'),
                         transient_seconds=sum(tb.transient_seconds for tb in tables),
                         steady_seconds=sum(tb.steady_seconds for tb in tables))
