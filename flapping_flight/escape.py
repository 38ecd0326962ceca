"""The escape maneuver's definitions (issue 6) on arrays: completion, success, wingbeats, settling.

The task: from hover, at the trigger t0 the setpoint jumps to p_T with a new heading (the paper:
0.21 m backwards, heading 180 deg). On the true state (position [m, W], velocity [m/s, W], Z-Y-X
yaw [rad], sampled at times t [s]):

* completion: the first sample time t_c >= t0 with |(p - p_T) . d| <= ``completion_distance``,
  |v . d| <= ``completion_speed`` and the heading within ``completion_heading`` of the target,
  where d is the maneuver axis (world x by default, which is issue 6's |x - x_T| and |x_dot|);
* success: completion within ``success_time`` of t0, then over (t_c, t_c + ``hold_time``] within
  ``hold_distance`` of p_T (3-D) and ``hold_heading`` of the target heading, and no ground
  contact from t0 to the end of the hold;
* wingbeats: a duration times the wingbeat frequency (vehicle.yaml ``vehicle.drive.frequency``);
* settling: the first sample time after which the robot stays within ``settle_distance`` of p_T
  and ``settle_heading`` of the target heading up to t0 + ``settle_window`` (or the data's end).

Every threshold is in params/analysis.yaml ``escape``. The functions are pure (numpy only, no
files, no clock, no rclpy): the analysis, the evaluation and the training environment call the
same ones. `completion_mask` also takes single samples (arrays of shape (3,)).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import math
import os
from typing import Any, Mapping

from flapping_flight.config import build, ConfigError, load_params, resolve, spec
import numpy as np
import numpy.typing as npt

ANALYSIS_FILE = 'analysis'
VEHICLE_FILE = 'vehicle'
KEY = 'escape'
SCHEMA_VERSION = 1
X_AXIS = (1.0, 0.0, 0.0)
_TIME_EPS = 1e-6  # s; sample times are on the ns grid, this absorbs float rounding only

PathLike = str | os.PathLike


@dataclass(frozen=True, slots=True)
class EscapeConfig:
    """Thresholds of issue 6 (params/analysis.yaml ``escape``) plus the wingbeat frequency."""

    schema_version: int = spec('-', 'layout version of this section', lo=1, hi=1)
    wingbeat_frequency: float = spec('Hz', 'vehicle.yaml vehicle.drive.frequency (injected)',
                                     lo=1.0, hi=1000.0)
    completion_distance: float = spec('m', '|x - x_T| along the maneuver axis', lo=0.0)
    completion_speed: float = spec('m/s', '|x_dot| along the maneuver axis', lo=0.0)
    completion_heading: float = spec('rad', 'heading error at completion', lo=0.0, hi=math.pi)
    success_time: float = spec('s', 'completion within this long after t0', lo=0.0)
    hold_time: float = spec('s', 'hold after completion', lo=0.0)
    hold_distance: float = spec('m', '3-D distance to p_T during the hold', lo=0.0)
    hold_heading: float = spec('rad', 'heading error during the hold', lo=0.0, hi=math.pi)
    settle_distance: float = spec('m', '3-D distance to p_T once settled', lo=0.0)
    settle_heading: float = spec('rad', 'heading error once settled', lo=0.0, hi=math.pi)
    settle_window: float = spec('s', 'settling is judged up to t0 + this', lo=0.0)
    ground_contact_height: float = spec('m', 'CoM below this height counts as floor contact')


@dataclass(frozen=True)
class EscapeResult:
    """One maneuver's metrics; times in s, distances in m, angles in rad.

    ``t_completion``/``t_settle`` are absolute sample times (None when never reached);
    ``completion_time``/``settle_time`` the same relative to ``t0``, and the ``*_wingbeats``
    fields those durations in wingbeats. ``translation_time``/``heading_time`` are the first
    times after ``t0`` that each part of the completion condition held on its own (the offset
    and speed along the maneuver axis; the heading): the later of the two is the one that
    limited the completion, when they hold together then. ``reason`` says why ``success`` is
    False ('' if it is True). ``hold_max_distance``/``hold_max_heading_error`` are over the
    hold (None without one). ``ground_contact`` covers t0 to the end of the hold (or of the
    data). ``data_end`` is the last sample time; ``settle_window_end`` the last time settling
    was judged at.
    """

    t0: float
    target: tuple[float, float, float]
    target_heading: float
    direction: tuple[float, float, float]
    t_completion: float | None
    completion_time: float | None
    completion_wingbeats: float | None
    success: bool
    reason: str
    t_settle: float | None
    settle_time: float | None
    settle_wingbeats: float | None
    translation_time: float | None
    translation_wingbeats: float | None
    heading_time: float | None
    heading_wingbeats: float | None
    hold_max_distance: float | None
    hold_max_heading_error: float | None
    ground_contact: bool
    data_end: float
    settle_window_end: float

    def as_dict(self) -> dict[str, Any]:
        """Return a JSON-friendly dict."""
        return asdict(self)


def escape_config_from(section: Mapping[str, Any], wingbeat_frequency: float,
                       source: str = KEY) -> EscapeConfig:
    """Build an `EscapeConfig` from the ``escape`` mapping plus the injected wingbeat frequency.

    Raises
    ------
    ConfigError
        On a missing, unknown, mistyped or out-of-range key, a wrong schema version, or a
        ``wingbeat_frequency`` written in the section (it lives in vehicle.yaml).

    """
    if not isinstance(section, Mapping):
        raise ConfigError(source, KEY, 'expected a mapping')
    if 'wingbeat_frequency' in section:
        raise ConfigError(source, f'{KEY}.wingbeat_frequency', 'must not be set here: it is '
                          'vehicle.yaml vehicle.drive.frequency')
    cfg = build(EscapeConfig, {**section, 'wingbeat_frequency': wingbeat_frequency}, source,
                KEY + '.')
    if cfg.schema_version != SCHEMA_VERSION:
        raise ConfigError(source, f'{KEY}.schema_version',
                          f'expected {SCHEMA_VERSION}, got {cfg.schema_version}')
    return cfg


def load_escape_config(analysis: PathLike = ANALYSIS_FILE,
                       vehicle: PathLike = VEHICLE_FILE) -> EscapeConfig:
    """Load params/analysis.yaml ``escape`` and vehicle.yaml ``vehicle.drive.frequency``.

    Raises
    ------
    ConfigError
        When a file or key is malformed (the message names the file and the key).

    """
    from flapping_flight.estimation.load import load_wingbeat_frequency
    source = str(resolve(analysis))
    params = load_params(analysis)
    if KEY not in params:
        raise ConfigError(source, f'/**.ros__parameters.{KEY}', 'missing')
    return escape_config_from(params[KEY], load_wingbeat_frequency(vehicle), source)


def wingbeats(cfg: EscapeConfig, duration: float | None) -> float | None:
    """Return `duration` [s] times the wingbeat frequency (None stays None)."""
    return None if duration is None else float(duration) * cfg.wingbeat_frequency


def heading_error(yaw: npt.ArrayLike, target_heading: float) -> np.ndarray:
    """Return |yaw - target| wrapped to [0, pi] [rad]; `yaw` of any shape."""
    d = np.mod(np.asarray(yaw, dtype=float) - float(target_heading) + math.pi, 2.0 * math.pi)
    return np.abs(d - math.pi)


def unit_direction(direction: npt.ArrayLike) -> np.ndarray:
    """Return `direction` (3,) scaled to unit length; raise ValueError for a zero or bad one."""
    d = np.asarray(direction, dtype=float).reshape(-1)
    n = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError(f'maneuver direction must be a finite non-zero 3-vector, got '
                         f'{np.asarray(direction).tolist()}')
    return d / n


def contact_from_height(cfg: EscapeConfig, position: npt.ArrayLike) -> np.ndarray:
    """Return floor contact per sample from the CoM height: z < ``ground_contact_height``."""
    return np.asarray(position, dtype=float)[..., 2] < cfg.ground_contact_height


def completion_mask(cfg: EscapeConfig, position: npt.ArrayLike, velocity: npt.ArrayLike,
                    yaw: npt.ArrayLike, target: npt.ArrayLike, target_heading: float = math.pi,
                    direction: npt.ArrayLike = X_AXIS) -> np.ndarray:
    """Return whether each sample meets the completion condition (no time involved).

    Parameters
    ----------
    cfg
        Thresholds.
    position, velocity
        (..., 3) true CoM position [m, W] and velocity [m/s, W].
    yaw
        (...) Z-Y-X yaw, the heading [rad].
    target
        (3,) p_T [m, W].
    target_heading
        Heading at the target [rad] (pi in the paper's task).
    direction
        (3,) maneuver axis (normalised here); world x gives issue 6's |x - x_T| and |x_dot|.

    Returns
    -------
    numpy.ndarray
        (...) bool.

    """
    return (_translation_mask(cfg, position, velocity, target, direction)
            & (heading_error(yaw, target_heading) <= cfg.completion_heading))


def _translation_mask(cfg: EscapeConfig, position: npt.ArrayLike, velocity: npt.ArrayLike,
                      target: npt.ArrayLike, direction: npt.ArrayLike) -> np.ndarray:
    """Return the translation part of `completion_mask`: offset and speed along the axis."""
    d = unit_direction(direction)
    offset = (np.asarray(position, dtype=float) - np.asarray(target, dtype=float)) @ d
    speed = np.asarray(velocity, dtype=float) @ d
    return (np.abs(offset) <= cfg.completion_distance) & (np.abs(speed) <= cfg.completion_speed)


def _first(t: np.ndarray, i0: int, mask: np.ndarray) -> float | None:
    """Return the time of the first True of `mask` (which starts at sample `i0`), or None."""
    hits = np.flatnonzero(mask)
    return float(t[i0 + hits[0]]) if hits.size else None


def _after(t: np.ndarray, t0: float) -> int:
    """Return the index of the first sample at or after t0."""
    return int(np.searchsorted(t, t0 - _TIME_EPS, side='left'))


def _check(t: npt.ArrayLike, *arrays: tuple[str, npt.ArrayLike, int]) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f't must be 1-D, got shape {t.shape}')
    if t.size > 1 and not np.all(np.diff(t) > 0.0):
        raise ValueError('t must be strictly increasing')
    for name, a, width in arrays:
        shape = np.shape(a)
        want = (t.size,) if width == 0 else (t.size, width)
        if shape != want:
            raise ValueError(f'{name} must have shape {want}, got {shape}')
    return t


def completion_time(cfg: EscapeConfig, t: npt.ArrayLike, position: npt.ArrayLike,
                    velocity: npt.ArrayLike, yaw: npt.ArrayLike, t0: float,
                    target: npt.ArrayLike, target_heading: float = math.pi,
                    direction: npt.ArrayLike = X_AXIS) -> float | None:
    """Return t_c, the first sample time >= t0 meeting `completion_mask`, or None.

    `t` (n,) strictly increasing [s]; `position`, `velocity` (n, 3); `yaw` (n,).
    """
    t = _check(t, ('position', position, 3), ('velocity', velocity, 3), ('yaw', yaw, 0))
    i0 = _after(t, t0)
    mask = completion_mask(cfg, np.asarray(position)[i0:], np.asarray(velocity)[i0:],
                           np.asarray(yaw)[i0:], target, target_heading, direction)
    return _first(t, i0, mask)


def settle_time(cfg: EscapeConfig, t: npt.ArrayLike, position: npt.ArrayLike,
                yaw: npt.ArrayLike, t0: float, target: npt.ArrayLike,
                target_heading: float = math.pi) -> tuple[float | None, float]:
    """Return (t_settle or None, the last time judged).

    t_settle is the first sample time >= t0 from which every sample up to
    min(t0 + ``settle_window``, last sample) lies within ``settle_distance`` of `target` and
    ``settle_heading`` of `target_heading`; None when the last judged sample is outside.
    """
    t = _check(t, ('position', position, 3), ('yaw', yaw, 0))
    i0 = _after(t, t0)
    i1 = int(np.searchsorted(t, t0 + cfg.settle_window + _TIME_EPS, side='right'))
    if i1 <= i0:
        return None, float(t[-1]) if t.size else float(t0)
    p = np.asarray(position, dtype=float)[i0:i1]
    inside = ((np.linalg.norm(p - np.asarray(target, dtype=float), axis=1)
               <= cfg.settle_distance)
              & (heading_error(np.asarray(yaw)[i0:i1], target_heading) <= cfg.settle_heading))
    end = float(t[i1 - 1])
    if not inside[-1]:
        return None, end
    outside = np.flatnonzero(~inside)
    first = 0 if outside.size == 0 else int(outside[-1]) + 1
    return float(t[i0 + first]), end


def evaluate_escape(cfg: EscapeConfig, t: npt.ArrayLike, position: npt.ArrayLike,
                    velocity: npt.ArrayLike, yaw: npt.ArrayLike, t0: float,
                    target: npt.ArrayLike, target_heading: float = math.pi,
                    contact: npt.ArrayLike | None = None,
                    direction: npt.ArrayLike = X_AXIS) -> EscapeResult:
    """Return completion, success, wingbeats and settling of one maneuver.

    Parameters
    ----------
    cfg
        Thresholds and the wingbeat frequency.
    t
        (n,) sample times [s], strictly increasing.
    position, velocity
        (n, 3) true CoM position [m, W] and velocity [m/s, W].
    yaw
        (n,) Z-Y-X yaw [rad].
    t0
        Trigger time [s].
    target, target_heading
        p_T (3,) [m, W] and the heading there [rad].
    contact
        (n,) floor contact; None infers it from the height (`contact_from_height`).
    direction
        (3,) maneuver axis of the completion condition (world x: issue 6).

    """
    t = _check(t, ('position', position, 3), ('velocity', velocity, 3), ('yaw', yaw, 0))
    p = np.asarray(position, dtype=float)
    yaw = np.asarray(yaw, dtype=float)
    target = np.asarray(target, dtype=float).reshape(3)
    d = unit_direction(direction)
    touch = (contact_from_height(cfg, p) if contact is None
             else np.asarray(contact, dtype=bool).reshape(t.shape))
    t_s, judged = settle_time(cfg, t, p, yaw, t0, target, target_heading)
    data_end = float(t[-1]) if t.size else float(t0)
    i0 = _after(t, t0)
    # The two parts of `completion_mask`, each timed on its own; completion is their first
    # common sample (`completion_time`).
    moved = _translation_mask(cfg, p[i0:], np.asarray(velocity)[i0:], target, d)
    turned = heading_error(yaw[i0:], target_heading) <= cfg.completion_heading
    t_c, t_x, t_h = (_first(t, i0, mask) for mask in (moved & turned, moved, turned))
    translation = None if t_x is None else t_x - t0
    heading = None if t_h is None else t_h - t0
    hold_dist = hold_head = None
    if t_c is None:
        end = data_end
        reason = ('no samples after the trigger' if i0 >= t.size
                  else f'not completed in the {data_end - t0:.3f} s recorded after the trigger')
    else:
        end = t_c + cfg.hold_time
        lo = int(np.searchsorted(t, t_c + _TIME_EPS, side='right'))
        hi = int(np.searchsorted(t, end + _TIME_EPS, side='right'))
        if hi > lo:
            hold_dist = float(np.max(np.linalg.norm(p[lo:hi] - target, axis=1)))
            hold_head = float(np.max(heading_error(yaw[lo:hi], target_heading)))
        reason = ''
        if t_c - t0 > cfg.success_time + _TIME_EPS:
            reason = f'completed {t_c - t0:.3f} s after the trigger (limit {cfg.success_time} s)'
        elif data_end < end - _TIME_EPS:
            reason = (f'data ends {data_end - t_c:.3f} s into the {cfg.hold_time} s hold')
        elif hold_dist is not None and hold_dist > cfg.hold_distance:
            reason = (f'left the {cfg.hold_distance * 1e3:.0f} mm hold ball (max '
                      f'{hold_dist * 1e3:.1f} mm)')
        elif hold_head is not None and hold_head > cfg.hold_heading:
            reason = (f'heading off by up to {math.degrees(hold_head):.1f} deg in the hold '
                      f'(limit {math.degrees(cfg.hold_heading):.0f} deg)')
    k_end = int(np.searchsorted(t, end + _TIME_EPS, side='right'))
    touched = np.flatnonzero(touch[i0:k_end])
    ground = bool(touched.size)
    if ground and not reason:
        reason = f'ground contact at t = {t[i0 + touched[0]]:.3f} s'
    completion = None if t_c is None else t_c - t0
    settle = None if t_s is None else t_s - t0
    return EscapeResult(
        t0=float(t0), target=tuple(float(x) for x in target),
        target_heading=float(target_heading), direction=tuple(float(x) for x in d),
        t_completion=t_c, completion_time=completion,
        completion_wingbeats=wingbeats(cfg, completion), success=not reason, reason=reason,
        t_settle=t_s, settle_time=settle, settle_wingbeats=wingbeats(cfg, settle),
        translation_time=translation, translation_wingbeats=wingbeats(cfg, translation),
        heading_time=heading, heading_wingbeats=wingbeats(cfg, heading),
        hold_max_distance=hold_dist, hold_max_heading_error=hold_head, ground_contact=ground,
        data_end=data_end, settle_window_end=judged)
