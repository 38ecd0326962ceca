"""``flapping-flight analyze BAG``: a flight bag as the paper's numbers, plots and a report.

Owns reading a flight out of a bag (ours or a real robot's ``ros2 bag record``) and computing:

* the tracking-error table in the paper's Table I form (`flapping_flight.metrics`): error is the
  true position (sim/ground_truth, else mocap/pose) at each controller tick minus the
  controller's reference (controller/state ``ref_x..ref_z``); transient and steady state come from
  the controller's mode and reference speed, and every maneuver window counts as transient;
* escape metrics (`flapping_flight.escape`) for each maneuver: its trigger t0 is a rising edge of
  controller/state ``maneuver``, a setpoint jump, or a step of the controller's reference (a jump
  of at least ``trigger_distance`` with a turn of at least ``trigger_heading``); the target is
  that setpoint, else the controller's reference ``settle_window`` after t0;
* a rate and gap report per topic: gaps and missing messages from the stamps (the header stamp;
  controller/state's ``t`` entry while flying; wingbeat_cmd's and policy/residual's ``stamp``;
  /clock's time) against the nominal rates of `flapping_flight.interfaces`, and transport timing
  from the log (receive) times;
* PNG plots (`flapping_flight.bag.plots`) and a markdown report beside them.

Dynamics use stamps only, transport only log times, and the report names which. A bag lacking a
topic is analysed as far as it goes and the report says what is missing and what that disables;
`AnalysisError` only when the bag holds none of the graph's topics. Imports no rclpy.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field
import json
import math
import os
from pathlib import Path
import sys
from typing import Any, Mapping, Sequence
import warnings

from flapping_flight import escape as esc
from flapping_flight import interfaces as ifc
from flapping_flight.config import build, ConfigError, load_params, resolve, spec
from flapping_flight.geometry import quats_to_euler
from flapping_flight.metrics import FLYING_MODES, MODE_HOVER, MODE_TRACK, tracking_table
from flapping_flight.metrics import TrackingTable
import numpy as np

from .reader import BagError, BagReader, BagWarning, TopicArrays

ANALYSIS_FILE = 'analysis'
KEY = 'analysis'
SCHEMA_VERSION = 1
_NS = 1_000_000_000

PathLike = str | os.PathLike

#: The graph topics the analysis reads: interfaces.TOPICS plus the escape's setpoint/jump (an
#: optional topic, so a bag without it is not reported as lacking it).
ANALYZED = ifc.TOPICS + (ifc.SETPOINT_JUMP,)

#: What each graph topic is used for, reported when a bag lacks it.
NEEDS: dict[str, str] = {
    ifc.GROUND_TRUTH.name: 'the true state (Table I, escape metrics, kinematics); mocap/pose '
                           'stands in when present',
    ifc.MOCAP_POSE.name: 'the true state of a real-robot bag (when sim/ground_truth is absent)',
    ifc.CONTROLLER_STATE.name: 'Table I (reference and mode), maneuver flags, the adapted '
                               'parameters plot',
    ifc.SETPOINT.name: 'setpoint jumps as maneuver triggers and escape targets (setpoint/jump '
                       'serves too)',
    ifc.WING_STATE.name: 'the wing stroke and rotation plot',
}


class AnalysisError(ValueError):
    """Nothing in the bag can be analysed; the message names the bag and what was expected."""


@dataclass(frozen=True, slots=True)
class AnalysisConfig:
    """params/analysis.yaml ``analysis``."""

    schema_version: int = spec('-', 'layout version of this section', lo=1, hi=1)
    steady_speed: float = spec('m/s', '|v_ref| below this is at rest (Table I)', lo=0.0)
    gap_tolerance: float = spec('periods', 'a stamp step longer than this is a gap', lo=1.0)
    stall_time: float = spec('s', 'a receive-time pause longer than this is a stall', lo=0.0)
    trigger_distance: float = spec('m', 'setpoint/reference jump that triggers', lo=0.0)
    trigger_heading: float = spec('rad', 'heading change that triggers', lo=0.0, hi=math.pi)
    trigger_match: float = spec('s', 'triggers this close are one', lo=0.0)
    plot_points: int = spec('points', 'points per plotted line at most', lo=100)
    kinematics_before: float = spec('s', 'time before t0 in the wingbeat plots', lo=0.0)
    wing_zoom_wingbeats: float = spec('wingbeats', 'wing zoom window', lo=1.0)


def analysis_config_from(section: Mapping[str, Any], source: str = KEY) -> AnalysisConfig:
    """Build an `AnalysisConfig` from the ``analysis`` mapping; raise `ConfigError` if bad."""
    cfg = build(AnalysisConfig, section, source, KEY + '.')
    if cfg.schema_version != SCHEMA_VERSION:
        raise ConfigError(source, f'{KEY}.schema_version',
                          f'expected {SCHEMA_VERSION}, got {cfg.schema_version}')
    return cfg


def load_analysis_config(path: PathLike = ANALYSIS_FILE) -> AnalysisConfig:
    """Load params/analysis.yaml ``analysis``; raise `ConfigError` naming the file and key."""
    source = str(resolve(path))
    params = load_params(path)
    if KEY not in params:
        raise ConfigError(source, f'/**.ros__parameters.{KEY}', 'missing')
    return analysis_config_from(params[KEY], source)


# -- series ------------------------------------------------------------------------------------

def seconds(ns: np.ndarray) -> np.ndarray:
    """Return ns stamps as float seconds exactly as ``sec + nanosec * 1e-9`` reads back."""
    ns = np.asarray(ns, dtype=np.int64)
    return (ns // _NS).astype(float) + (ns % _NS).astype(float) * 1e-9


@dataclass
class TruthSeries:
    """The vehicle's true (or motion-capture) state on its stamps.

    t: (n,) [s]; position (n, 3) [m, W]; velocity (n, 3) [m/s, W] (differentiated for mocap);
    quat (n, 4) (w, x, y, z) body to world; euler (n, 3) roll, pitch, yaw [rad]; source: topic.
    """

    source: str
    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    quat: np.ndarray
    euler: np.ndarray

    def at(self, tq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (mask of `tq` inside the series' span, positions interpolated there)."""
        tq = np.asarray(tq, dtype=float)
        inside = (tq >= self.t[0]) & (tq <= self.t[-1])
        q = tq[inside]
        pos = np.stack([np.interp(q, self.t, self.position[:, i]) for i in range(3)], axis=1)
        return inside, pos


@dataclass
class ControllerSeries:
    """controller/state samples with a valid time: flying modes, ``t`` strictly increasing.

    t: (n,) [s]; columns: label -> (n,) values; idle_samples: samples left out (IDLE and
    FAILSAFE hold the last controller time, so they carry none).
    """

    t: np.ndarray
    columns: dict[str, np.ndarray]
    idle_samples: int

    def get(self, name: str) -> np.ndarray | None:
        """Return one column, or None when the layout lacks it."""
        return self.columns.get(name)

    def stack(self, *names: str) -> np.ndarray | None:
        """Return (n, k) columns, or None if any is missing."""
        cols = [self.columns.get(n) for n in names]
        if any(c is None for c in cols):
            return None
        return np.stack(cols, axis=1)


@dataclass
class SetpointSeries:
    """setpoint messages: t (m,) [s, header stamp], position (m, 3) [m, W], yaw (m,) [rad]."""

    t: np.ndarray
    position: np.ndarray
    yaw: np.ndarray


@dataclass
class WingSeries:
    """sim/wing_state: t (k,) [s]; angles (k, 4) rad in `interfaces.WING_JOINTS` order."""

    t: np.ndarray
    angles: np.ndarray


@dataclass
class Flight:
    """What could be read of a flight (None where the bag lacks it)."""

    truth: TruthSeries | None = None
    controller: ControllerSeries | None = None
    setpoints: SetpointSeries | None = None
    wings: WingSeries | None = None


# -- topic report ------------------------------------------------------------------------------

@dataclass(frozen=True)
class TopicReport:
    """Rates and gaps of one topic.

    Stamp statistics (``stamp_*``) use ``stamp_source`` (header.stamp, data[t], data[stamp],
    clock, or None); ``log_*`` the receive times. Rates in Hz, times in s. ``stamp_missing``
    counts the messages that fit in the gaps longer than ``gap_tolerance`` periods;
    ``stamp_backwards`` the steps that do not advance; ``log_stalls`` the receive pauses longer
    than max(stall_time, gap_tolerance periods).
    """

    topic: str
    type_name: str
    count: int
    expected_rate_hz: float | None
    stamp_source: str | None = None
    stamped: int = 0
    stamp_span_s: float = 0.0
    stamp_rate_hz: float | None = None
    coverage: float | None = None
    stamp_gaps: int = 0
    stamp_missing: int = 0
    stamp_max_step_s: float | None = None
    stamp_backwards: int = 0
    log_span_s: float = 0.0
    log_rate_hz: float | None = None
    log_max_interval_s: float | None = None
    log_p99_interval_s: float | None = None
    log_stalls: int = 0
    decoded: bool = True


def stamp_gaps(stamps_ns: np.ndarray, period_ns: float, tolerance: float,
               pairs: np.ndarray | None = None) -> tuple[int, int, int, int]:
    """Return (gaps, missing messages, largest forward step [ns], non-advancing steps).

    `stamps_ns` in arrival order; `pairs` (len - 1,) selects the consecutive pairs to judge.
    """
    steps = np.diff(np.asarray(stamps_ns, dtype=np.int64))
    if pairs is not None:
        steps = steps[pairs]
    backwards = int(np.count_nonzero(steps <= 0))
    forward = steps[steps > 0]
    big = forward[forward > tolerance * period_ns] if period_ns > 0 else forward[:0]
    missing = int(np.sum(np.rint(big / period_ns) - 1)) if big.size else 0
    return int(big.size), missing, int(forward.max()) if forward.size else 0, backwards


def topic_report(arrays: TopicArrays | None, name: str, type_name: str, count: int,
                 expected_rate: float | None, cfg: AnalysisConfig,
                 stamps: tuple[str, np.ndarray, np.ndarray | None] | None) -> TopicReport:
    """Return the report of one topic.

    `stamps` is (source, stamps [ns] in arrival order, valid mask or None); None without stamps.
    `arrays` None means the topic could not be decoded (only its count is known).
    """
    if arrays is None:
        return TopicReport(name, type_name, count, expected_rate, decoded=False)
    log = arrays.log_time_ns
    period = 1e9 / expected_rate if expected_rate else 0.0
    out: dict[str, Any] = {}
    if log.size:
        span = (int(log[-1]) - int(log[0])) * 1e-9
        out['log_span_s'] = span
        if log.size > 1:
            iv = np.diff(log)
            out['log_rate_hz'] = (log.size - 1) / span if span > 0 else None
            out['log_max_interval_s'] = float(iv.max()) * 1e-9
            out['log_p99_interval_s'] = float(np.percentile(iv, 99)) * 1e-9
            if period:
                limit = max(cfg.stall_time * 1e9, cfg.gap_tolerance * period)
                out['log_stalls'] = int(np.count_nonzero(iv > limit))
    if stamps is not None:
        source, ns, valid = stamps
        pairs = None
        if valid is not None:
            pairs = valid[:-1] & valid[1:]
            good = ns[valid]
        else:
            good = ns
        out['stamp_source'] = source
        out['stamped'] = int(good.size)
        if good.size > 1:
            span = (int(good.max()) - int(good.min())) * 1e-9
            out['stamp_span_s'] = span
            out['stamp_rate_hz'] = (good.size - 1) / span if span > 0 else None
            if period and span > 0:
                out['coverage'] = good.size / (span * expected_rate + 1.0)
            if period:
                gaps, missing, step, back = stamp_gaps(ns, period, cfg.gap_tolerance, pairs)
                out.update(stamp_gaps=gaps, stamp_missing=missing, stamp_backwards=back,
                           stamp_max_step_s=step * 1e-9)
            else:
                steps = np.diff(ns) if pairs is None else np.diff(ns)[pairs]
                out['stamp_backwards'] = int(np.count_nonzero(steps <= 0))
                if steps.size:
                    out['stamp_max_step_s'] = float(max(steps.max(), 0)) * 1e-9
    return TopicReport(name, type_name, count, expected_rate, **out)


# -- maneuvers ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Trigger:
    """A maneuver start: t0 [s], what showed it, and the setpoint target if one came with it."""

    t0: float
    sources: tuple[str, ...]
    target: tuple[float, float, float] | None = None
    target_heading: float | None = None


@dataclass(frozen=True)
class ManeuverReport:
    """One maneuver: its trigger, the start point p0 [m, W] and the escape metrics."""

    trigger: Trigger
    start: tuple[float, float, float]
    result: esc.EscapeResult
    target_source: str


def _wrapped(a: np.ndarray) -> np.ndarray:
    return np.abs(np.mod(a + math.pi, 2.0 * math.pi) - math.pi)


def _jumps(t: np.ndarray, position: np.ndarray, yaw: np.ndarray, prev_position: np.ndarray,
           prev_yaw: np.ndarray, cfg: AnalysisConfig) -> np.ndarray:
    dist = np.linalg.norm(position - prev_position, axis=1)
    turn = _wrapped(yaw - prev_yaw)
    return (dist >= cfg.trigger_distance) & (turn >= cfg.trigger_heading)


def find_triggers(flight: Flight, cfg: AnalysisConfig) -> list[Trigger]:
    """Return the maneuver triggers in time order (see the module docstring)."""
    found: list[tuple[float, str, tuple | None, float | None]] = []
    ctrl, sp = flight.controller, flight.setpoints
    if ctrl is not None:
        flag = ctrl.get('maneuver')
        if flag is not None and flag.size:
            on = flag > 0.5
            edges = np.flatnonzero(on & ~np.concatenate(([False], on[:-1])))
            found += [(float(ctrl.t[i]), 'maneuver flag', None, None) for i in edges]
        ref = ctrl.stack('ref_x', 'ref_y', 'ref_z')
        ref_yaw = ctrl.get('ref_yaw')
        if ref is not None and ref_yaw is not None and ref.shape[0] > 1:
            step = _jumps(ctrl.t[1:], ref[1:], ref_yaw[1:], ref[:-1], ref_yaw[:-1], cfg)
            found += [(float(ctrl.t[i + 1]), 'reference step', None, None)
                      for i in np.flatnonzero(step)]
    if sp is not None and sp.t.size:
        prev_p = np.empty_like(sp.position)
        prev_y = np.empty_like(sp.yaw)
        prev_p[1:], prev_y[1:] = sp.position[:-1], sp.yaw[:-1]
        before = _state_before(flight, float(sp.t[0]))
        ok = np.ones(sp.t.size, dtype=bool)
        if before is None:
            ok[0] = False
        else:
            prev_p[0], prev_y[0] = before
        jump = ok & _jumps(sp.t, sp.position, sp.yaw, prev_p, prev_y, cfg)
        found += [(float(sp.t[i]), 'setpoint jump', tuple(float(v) for v in sp.position[i]),
                   float(sp.yaw[i])) for i in np.flatnonzero(jump)]
    found.sort(key=lambda f: f[0])
    triggers: list[Trigger] = []
    group: list = []
    for item in found + [None]:
        if item is not None and group and item[0] - group[0][0] <= cfg.trigger_match:
            group.append(item)
            continue
        if group:
            with_target = [g for g in group if g[2] is not None]
            target = with_target[0] if with_target else None
            triggers.append(Trigger(
                t0=group[0][0], sources=tuple(dict.fromkeys(g[1] for g in group)),
                target=None if target is None else target[2],
                target_heading=None if target is None else target[3]))
        group = [item] if item is not None else []
    return triggers


def _state_before(flight: Flight, t: float) -> tuple[np.ndarray, float] | None:
    """Return the reference (else true) position and heading just before t, or None."""
    ctrl = flight.controller
    if ctrl is not None:
        ref = ctrl.stack('ref_x', 'ref_y', 'ref_z')
        ref_yaw = ctrl.get('ref_yaw')
        i = int(np.searchsorted(ctrl.t, t, side='left')) - 1
        if ref is not None and ref_yaw is not None and i >= 0:
            return ref[i], float(ref_yaw[i])
    truth = flight.truth
    if truth is not None:
        i = int(np.searchsorted(truth.t, t, side='left')) - 1
        if i >= 0:
            return truth.position[i], float(truth.euler[i, 2])
    return None


def evaluate_maneuvers(flight: Flight, triggers: Sequence[Trigger],
                       escape_cfg: esc.EscapeConfig) -> tuple[list[ManeuverReport], list[str]]:
    """Return the escape metrics of each trigger (needs the true state) and notes."""
    truth, ctrl = flight.truth, flight.controller
    notes: list[str] = []
    reports: list[ManeuverReport] = []
    if truth is None:
        if triggers:
            notes.append(f'{len(triggers)} maneuver trigger(s) found but no true state '
                         '(sim/ground_truth or mocap/pose): no escape metrics')
        return reports, notes
    for k, trig in enumerate(triggers):
        t_next = triggers[k + 1].t0 if k + 1 < len(triggers) else math.inf
        if trig.target is not None:
            target = np.asarray(trig.target)
            heading = float(trig.target_heading)
            target_source = 'setpoint'
        else:
            ref = None if ctrl is None else ctrl.stack('ref_x', 'ref_y', 'ref_z')
            ref_yaw = None if ctrl is None else ctrl.get('ref_yaw')
            t_end = min(trig.t0 + escape_cfg.settle_window, t_next)
            mode = None if ctrl is None else ctrl.get('mode')
            if mode is not None:
                # The target is where the reference ends up while the robot still hovers or
                # tracks: a landing (or failsafe) later in the window moves the reference away.
                after = (ctrl.t >= trig.t0) & ~np.isin(mode, (MODE_HOVER, MODE_TRACK))
                if after.any():
                    t_end = min(t_end, float(ctrl.t[np.argmax(after)]))
            i = -1 if ctrl is None else int(np.searchsorted(ctrl.t, t_end, side='left')) - 1
            if ref is None or ref_yaw is None or i < 0:
                notes.append(f'maneuver at t = {trig.t0:.3f} s: no setpoint and no controller '
                             'reference, so no target: skipped')
                continue
            target, heading = ref[i], float(ref_yaw[i])
            target_source = 'controller reference'
        before = _state_before(flight, trig.t0)
        start = target if before is None else np.asarray(before[0], dtype=float)
        offset = target - start
        direction = (offset if np.linalg.norm(offset) > 1e-9 else np.asarray(esc.X_AXIS))
        lo = int(np.searchsorted(truth.t, trig.t0 - 1e-6, side='left'))
        hi = int(np.searchsorted(truth.t, t_next, side='left'))
        sl = slice(lo, hi)
        result = esc.evaluate_escape(escape_cfg, truth.t[sl], truth.position[sl],
                                     truth.velocity[sl], truth.euler[sl, 2], trig.t0, target,
                                     heading, direction=direction)
        reports.append(ManeuverReport(trig, tuple(float(v) for v in start), result,
                                      target_source))
    return reports, notes


def flight_table(flight: Flight, triggers: Sequence[Trigger], cfg: AnalysisConfig,
                 escape_cfg: esc.EscapeConfig) -> TrackingTable | None:
    """Return Table I, or None without a controller state or true state.

    Samples in a maneuver window [t0, t0 + ``settle_window``] or with the controller's
    maneuver flag count as transient.
    """
    ctrl, truth = flight.controller, flight.truth
    if ctrl is None or truth is None or ctrl.t.size == 0:
        return None
    ref = ctrl.stack('ref_x', 'ref_y', 'ref_z')
    ref_v = ctrl.stack('ref_vx', 'ref_vy', 'ref_vz')
    mode = ctrl.get('mode')
    if ref is None or ref_v is None or mode is None:
        return None
    inside, pos = truth.at(ctrl.t)
    if not inside.any():
        return None
    mode = mode[inside].copy()
    t = ctrl.t[inside]
    busy = np.zeros(t.shape, dtype=bool)
    for trig in triggers:
        busy |= (t >= trig.t0) & (t <= trig.t0 + escape_cfg.settle_window)
    flag = ctrl.get('maneuver')
    if flag is not None:
        busy |= flag[inside] > 0.5
    mode[busy & (mode == MODE_HOVER)] = MODE_TRACK
    return tracking_table(t, pos, ref[inside], mode, ref_v[inside], cfg.steady_speed)


# -- the whole analysis ------------------------------------------------------------------------

@dataclass
class Analysis:
    """Everything `analyze_bag` found; `as_dict` for JSON, `markdown` for the report."""

    bag: str
    duration_s: float
    damaged: bool
    topics: list[TopicReport]
    missing: dict[str, str]
    table: TrackingTable | None
    maneuvers: list[ManeuverReport]
    notes: list[str]
    position_source: str | None
    config: AnalysisConfig
    escape_config: esc.EscapeConfig
    flight: Flight = field(repr=False, default_factory=Flight)

    def as_dict(self) -> dict[str, Any]:
        """Return a JSON-friendly dict (NaN becomes None)."""
        return _json_safe({
            'bag': self.bag, 'duration_s': self.duration_s, 'damaged': self.damaged,
            'position_source': self.position_source, 'missing_topics': self.missing,
            'tracking_table': None if self.table is None else self.table.as_dict(),
            'maneuvers': [{'t0': m.trigger.t0, 'trigger': list(m.trigger.sources),
                           'target_source': m.target_source, 'start': list(m.start),
                           **m.result.as_dict()} for m in self.maneuvers],
            'topics': [asdict(r) for r in self.topics],
            'wingbeat_frequency_hz': self.escape_config.wingbeat_frequency,
            'notes': self.notes})

    def text(self) -> str:
        """Return a short plain-text summary."""
        lines = [f'bag: {self.bag} ({self.duration_s:.2f} s of flight, position from '
                 f'{self.position_source or "-"})']
        if self.missing:
            lines.append('missing topics: ' + ', '.join(sorted(self.missing)))
        if self.table is not None:
            lines += ['tracking error (Table I):', self.table.text()]
        else:
            lines.append('tracking error (Table I): unavailable (needs controller/state and a '
                         'true state)')
        for m in self.maneuvers:
            lines.append(_maneuver_line(m))
        bad = [r for r in self.topics if r.stamp_missing or r.stamp_backwards or not r.decoded]
        for r in bad:
            what = ('not decoded' if not r.decoded else
                    f'{r.stamp_missing} missing in {r.stamp_gaps} gaps, '
                    f'{r.stamp_backwards} non-advancing stamps ({r.stamp_source})')
            lines.append(f'topic {r.topic}: {what}')
        lines += [f'note: {n}' for n in self.notes]
        return '\n'.join(lines)

    def markdown(self, plots: Sequence[str] = ()) -> str:
        """Return the markdown report; `plots` are PNG file names beside it."""
        return _markdown(self, plots)


def _maneuver_line(m: ManeuverReport) -> str:
    r = m.result
    done = ('not completed' if r.completion_time is None else
            f'completion {r.completion_time:.3f} s = {r.completion_wingbeats:.1f} wingbeats')
    settle = ('not settled' if r.settle_time is None else
              f'settle {r.settle_time:.3f} s = {r.settle_wingbeats:.1f} wingbeats')
    verdict = 'success' if r.success else f'failure: {r.reason}'
    return (f'maneuver at t0 = {r.t0:.3f} s ({", ".join(m.trigger.sources)}): {done}, '
            f'{settle}, {verdict}')


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    return obj


def resolve_topics(bag_topics: Sequence[str], namespace: str = ''
                   ) -> tuple[dict[str, str], list[str]]:
    """Map graph topic names (interfaces.py) to the bag's names; return (map, notes).

    Relative names are looked up under `namespace`; with no namespace given, a relative name
    that is not at the root matches the one bag topic ending in it (a pushed namespace).
    """
    ns = namespace.strip('/')
    prefix = f'/{ns}' if ns else ''
    present = set(bag_topics)
    out: dict[str, str] = {}
    notes: list[str] = []
    for topic in ANALYZED:
        if topic.name.startswith('/'):
            if topic.name in present:
                out[topic.name] = topic.name
            continue
        exact = f'{prefix}/{topic.name}'
        if exact in present:
            out[topic.name] = exact
            continue
        if ns:
            continue
        hits = sorted(b for b in present if b.endswith('/' + topic.name))
        if len(hits) == 1:
            out[topic.name] = hits[0]
        elif hits:
            notes.append(f'{topic.name}: several candidates ({", ".join(hits)}); pass '
                         '--namespace to choose')
    return out, notes


def _labels(reader: BagReader, topic: str) -> tuple[str, ...] | None:
    """Return the labels of a labelled Float64MultiArray topic (from its first message)."""
    first = next(iter(reader.messages(topic)), None)
    if first is None:
        return None
    try:
        msg = reader.decoder(topic)(first.data)
    except Exception:  # noqa: BLE001 - an undecodable first message: no labels
        return None
    dims = getattr(getattr(msg, 'layout', None), 'dim', None) or []
    if not dims or not getattr(dims[0], 'label', ''):
        return None
    return tuple(dims[0].label.split(','))


def _unique_increasing(t_ns: np.ndarray) -> np.ndarray:
    """Return indices sorting `t_ns` with duplicates dropped (first kept)."""
    _, idx = np.unique(t_ns, return_index=True)
    return idx


def _truth(arr: TopicArrays, odometry: bool) -> TruthSeries | None:
    if arr.header_stamp_ns is None or len(arr) < 2:
        return None
    pre = 'pose.pose.' if odometry else 'pose.'
    idx = _unique_increasing(arr.header_stamp_ns)
    t = seconds(arr.header_stamp_ns[idx])
    f = arr.fields
    position = np.stack([f[pre + 'position.' + a][idx] for a in 'xyz'], axis=1)
    quat = np.stack([f[pre + 'orientation.' + a][idx] for a in 'wxyz'], axis=1)
    if odometry:
        velocity = np.stack([f['twist.twist.linear.' + a][idx] for a in 'xyz'], axis=1)
    else:
        velocity = np.gradient(position, t, axis=0)
    return TruthSeries(arr.topic, t, position, velocity, quat, quats_to_euler(quat))


def _controller_valid(data: np.ndarray, labels: Sequence[str]) -> np.ndarray:
    """Return the rows with a controller time: a flying mode and ``t`` above all before."""
    col = {name: i for i, name in enumerate(labels)}
    t_all = data[:, col['t']]
    flying = np.isin(data[:, col['mode']], FLYING_MODES)
    tv = np.where(flying, t_all, -np.inf)
    prev = np.concatenate(([-np.inf], np.maximum.accumulate(tv)[:-1]))
    return flying & (t_all > prev)


def _controller(data: np.ndarray, labels: Sequence[str]) -> ControllerSeries:
    keep = _controller_valid(data, labels)
    rows = data[keep]
    return ControllerSeries(rows[:, list(labels).index('t')],
                            {name: rows[:, i] for i, name in enumerate(labels)},
                            int(np.count_nonzero(~keep)))


def _stamps(arr: TopicArrays, labels: tuple[str, ...] | None, is_controller: bool
            ) -> tuple[str, np.ndarray, np.ndarray | None] | None:
    if arr.header_stamp_ns is not None:
        return 'header.stamp', arr.header_stamp_ns, None
    f = arr.fields
    if 'clock.sec' in f and 'clock.nanosec' in f:
        return 'clock', f['clock.sec'].astype(np.int64) * _NS + f['clock.nanosec'], None
    data = f.get('data')
    if labels is None or data is None or data.ndim != 2 or data.shape[1] != len(labels):
        return None
    for key in ('t', 'stamp'):
        if key in labels:
            ns = np.rint(data[:, labels.index(key)] * 1e9).astype(np.int64)
            valid = None
            if is_controller and 'mode' in labels:
                valid = _controller_valid(data, labels)
            return f'data[{key}]', ns, valid
    return None


def _expected_rate(name: str, resolved: Mapping[str, str]) -> tuple[float | None, str | None]:
    for topic in ifc.TOPICS:
        if resolved.get(topic.name) == name:
            return topic.rate_hz, topic.name
    return None, None


def analyze_bag(bag: PathLike | BagReader, config: AnalysisConfig | None = None,
                escape_config: esc.EscapeConfig | None = None,
                namespace: str = '') -> Analysis:
    """Read a bag and compute every metric (plots and report: `write_outputs`).

    Raises
    ------
    BagError, FileNotFoundError
        When the bag cannot be opened.
    AnalysisError
        When it holds none of the flight graph's topics.

    """
    cfg = load_analysis_config() if config is None else config
    ecfg = esc.load_escape_config() if escape_config is None else escape_config
    notes: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always', BagWarning)
        if isinstance(bag, BagReader):
            analysis = _analyze(bag, cfg, ecfg, namespace, notes)
        else:
            with BagReader(bag) as reader:
                analysis = _analyze(reader, cfg, ecfg, namespace, notes)
    analysis.notes[:0] = [str(w.message) for w in caught if issubclass(w.category, BagWarning)]
    return analysis


def _analyze(reader: BagReader, cfg: AnalysisConfig, ecfg: esc.EscapeConfig, namespace: str,
             notes: list[str]) -> Analysis:
    infos = reader.topics
    resolved, res_notes = resolve_topics(list(infos), namespace)
    notes += res_notes
    mistyped = {}
    for topic in ANALYZED:
        name = resolved.get(topic.name)
        if name is not None and infos[name].type_name != topic.type_name:
            mistyped[topic.name] = infos[name].type_name
            notes.append(f'{name}: type {infos[name].type_name or "<none>"}, expected '
                         f'{topic.type_name}: not used as {topic.name}')
            del resolved[topic.name]
    if not resolved:
        raise AnalysisError(
            f'{reader.path}: the bag holds none of the flight graph topics (expected some '
            f'of {", ".join(t.name for t in ifc.TOPICS)}'
            + (f' under namespace {namespace!r}' if namespace else '')
            + f'; it has {", ".join(sorted(infos)) or "no topics"}): nothing to analyze')
    arrays = reader.read_topics(sorted(infos))
    by_graph = {g: arrays[b] for g, b in resolved.items() if b in arrays and len(arrays[b])}
    labels = {name: _labels(reader, name) for name, arr in arrays.items()
              if arr.type_name == 'std_msgs/msg/Float64MultiArray'}
    flight = Flight()
    gt = by_graph.get(ifc.GROUND_TRUTH.name)
    mocap = by_graph.get(ifc.MOCAP_POSE.name)
    if gt is not None:
        flight.truth = _truth(gt, odometry=True)
    if flight.truth is None and mocap is not None:
        flight.truth = _truth(mocap, odometry=False)
        if flight.truth is not None:
            notes.append('no usable sim/ground_truth: the true state is mocap/pose (capture '
                         'stamps, velocity by differentiation)')
    ctrl_name = resolved.get(ifc.CONTROLLER_STATE.name)
    ctrl_arr = by_graph.get(ifc.CONTROLLER_STATE.name)
    if ctrl_arr is not None:
        flight.controller = _read_controller(ctrl_arr, labels.get(ctrl_name), notes)
    # Setpoints: the user's setpoint topic and the policy's setpoint/jump (the escape's p_T),
    # merged in stamp order.
    stamps_ns, positions, quats = [], [], []
    for topic in (ifc.SETPOINT, ifc.SETPOINT_JUMP):
        sp = by_graph.get(topic.name)
        if sp is None or not len(sp) or sp.header_stamp_ns is None:
            continue
        if np.any(sp.header_stamp_ns == 0):
            notes.append(f'{topic.name} messages with a zero stamp were left out (no time to '
                         'place them at)')
        keep = np.flatnonzero(sp.header_stamp_ns != 0)
        f = sp.fields
        stamps_ns.append(sp.header_stamp_ns[keep])
        positions.append(np.stack([f['pose.position.' + a][keep] for a in 'xyz'], axis=1))
        quats.append(np.stack([f['pose.orientation.' + a][keep] for a in 'wxyz'], axis=1))
    if stamps_ns and sum(a.size for a in stamps_ns):
        ns = np.concatenate(stamps_ns)
        order = np.argsort(ns, kind='stable')
        flight.setpoints = SetpointSeries(seconds(ns[order]), np.concatenate(positions)[order],
                                          quats_to_euler(np.concatenate(quats)[order])[:, 2])
    wings = by_graph.get(ifc.WING_STATE.name)
    if wings is not None and len(wings):
        flight.wings = _read_wings(reader, wings, notes)
    triggers = find_triggers(flight, cfg)
    maneuvers, man_notes = evaluate_maneuvers(flight, triggers, ecfg)
    notes += man_notes
    table = flight_table(flight, triggers, cfg, ecfg)
    if table is None and flight.controller is not None and flight.truth is not None:
        notes.append('controller/state and the true state do not overlap in time: no Table I')
    reports = []
    for name in sorted(infos):
        info = infos[name]
        rate, graph_name = _expected_rate(name, resolved)
        arr = arrays.get(name)
        stamps = None
        if arr is not None:
            stamps = _stamps(arr, labels.get(name), graph_name == ifc.CONTROLLER_STATE.name)
        reports.append(topic_report(arr, name, info.type_name, info.message_count, rate, cfg,
                                    stamps))
    missing = {}
    for t in ifc.TOPICS:
        need = NEEDS.get(t.name, 'its rate and gap report')
        if t.name in mistyped:
            missing[t.name] = f'{need} (recorded with type {mistyped[t.name]})'
        elif t.name not in resolved:
            missing[t.name] = need
        elif resolved[t.name] not in arrays:
            missing[t.name] = f'{need} (recorded, not decodable)'
        elif len(arrays[resolved[t.name]]) == 0:
            jump = resolved.get(ifc.SETPOINT_JUMP.name)
            if t.name == ifc.SETPOINT.name and jump in arrays and len(arrays[jump]):
                continue    # the escape's setpoints came on setpoint/jump
            missing[t.name] = f'{need} (recorded without messages)'
    if ifc.GROUND_TRUTH.name in missing and flight.truth is None:
        notes.append('no true state (neither sim/ground_truth nor mocap/pose): no Table I, '
                     'escape metrics or kinematics')
    if flight.truth is not None:
        duration = float(flight.truth.t[-1] - flight.truth.t[0])
    elif flight.controller is not None and flight.controller.t.size > 1:
        duration = float(flight.controller.t[-1] - flight.controller.t[0])
    else:
        start, end = reader.start_ns, reader.end_ns
        duration = (end - start) * 1e-9 if start is not None and end is not None else 0.0
    return Analysis(bag=str(reader.path), duration_s=duration, damaged=reader.damaged,
                    topics=reports, missing=missing, table=table, maneuvers=maneuvers,
                    notes=notes, position_source=None if flight.truth is None
                    else flight.truth.source, config=cfg, escape_config=ecfg, flight=flight)


def _read_controller(arr: TopicArrays, labels: tuple[str, ...] | None,
                     notes: list[str]) -> ControllerSeries | None:
    from flapping_flight.control import TELEMETRY_LABELS
    data = arr.fields.get('data')
    if data is None or data.ndim != 2 or data.shape[0] == 0:
        notes.append(f'{arr.topic}: no fixed-length data rows; controller state not used')
        return None
    if labels is None or len(labels) != data.shape[1]:
        if data.shape[1] != len(TELEMETRY_LABELS):
            notes.append(f'{arr.topic}: {data.shape[1]} values per message and no matching '
                         f'layout label; controller state not used')
            return None
        labels = TELEMETRY_LABELS
        notes.append(f'{arr.topic}: no layout label; assumed control.TELEMETRY_LABELS')
    if 't' not in labels or 'mode' not in labels:
        notes.append(f'{arr.topic}: layout lacks t or mode; controller state not used')
        return None
    return _controller(data, labels)


def _read_wings(reader: BagReader, arr: TopicArrays, notes: list[str]) -> WingSeries | None:
    pos = arr.fields.get('position')
    if arr.header_stamp_ns is None or pos is None or pos.ndim != 2 or pos.shape[1] != 4:
        notes.append(f'{arr.topic}: not 4 joint positions per message; wing plot skipped')
        return None
    order = list(range(4))
    first = next(iter(reader.messages(arr.topic)), None)
    try:
        names = list(reader.decoder(arr.topic)(first.data).name)
        if sorted(names) == sorted(ifc.WING_JOINTS):
            order = [names.index(j) for j in ifc.WING_JOINTS]
    except Exception:  # noqa: BLE001 - keep the recorded order when the names do not decode
        notes.append(f'{arr.topic}: joint names unreadable; recorded order assumed')
    idx = _unique_increasing(arr.header_stamp_ns)
    return WingSeries(seconds(arr.header_stamp_ns[idx]), pos[idx][:, order])


# -- report ------------------------------------------------------------------------------------

def _fmt(x: float | None, scale: float = 1.0, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return '-'
    return f'{x * scale:.{digits}f}'


def _markdown(a: Analysis, plots: Sequence[str]) -> str:
    lines = [f'# Flight analysis: {Path(a.bag).name}', '',
             f'- bag: `{a.bag}`' + (' (DAMAGED: read up to the damage)' if a.damaged else ''),
             f'- flight span: {a.duration_s:.3f} s (stamps)',
             f'- true state from: {a.position_source or "none"}',
             f'- wingbeat frequency: {a.escape_config.wingbeat_frequency:g} Hz (vehicle.yaml)',
             '']
    if a.missing:
        lines += ['## Missing topics', '', '| topic | needed for |', '|---|---|']
        lines += [f'| {name} | {why} |' for name, why in sorted(a.missing.items())]
        lines.append('')
    lines += ['## Tracking error (Table I)', '']
    if a.table is None:
        lines += ['Unavailable: needs controller/state and a true state over the same time.', '']
    else:
        tb = a.table
        lines += [
            'Error = true position (' + (a.position_source or '-') + ', at each controller '
            'tick) minus the controller reference (controller/state ref_x..ref_z), mm. Steady '
            f'state: HOVER with |v_ref| < {a.config.steady_speed * 1e3:g} mm/s outside maneuver '
            'windows; transient: the other flight samples.', '',
            '| axis | transient mean | RMS | max | steady mean | RMS | max |',
            '|---|---|---|---|---|---|---|']
        for i, axis in enumerate('xyz'):
            s, q = tb.transient[i], tb.steady[i]
            lines.append(f'| {axis} | {_fmt(s.mean, 1, 2)} | {_fmt(s.rms, 1, 2)} | '
                         f'{_fmt(s.peak, 1, 2)} | {_fmt(q.mean, 1, 2)} | {_fmt(q.rms, 1, 2)} | '
                         f'{_fmt(q.peak, 1, 2)} |')
        lines += ['', f'{tb.transient_seconds:.2f} s transient, {tb.steady_seconds:.2f} s '
                  'steady state.', '']
    lines += ['## Escape maneuvers', '']
    if not a.maneuvers:
        lines += ['None found (no maneuver flag, setpoint jump or reference step).', '']
    else:
        e = a.escape_config
        lines += [
            f'Completion: |x - x_T| <= {e.completion_distance * 1e3:g} mm and |x_dot| <= '
            f'{e.completion_speed:g} m/s along the maneuver axis, heading within '
            f'{math.degrees(e.completion_heading):.0f} deg. Success: completion within '
            f'{e.success_time:g} s, then {e.hold_time:g} s within {e.hold_distance * 1e3:g} mm '
            f'and {math.degrees(e.hold_heading):.0f} deg, no ground contact. Settle: within '
            f'{e.settle_distance * 1e3:g} mm and {math.degrees(e.settle_heading):.0f} deg up '
            f'to t0 + {e.settle_window:g} s. True state, stamps.', '',
            '| t0 [s] | trigger | target [m] | heading [deg] | completion [s] | wingbeats | '
            'settle [s] | wingbeats | result |',
            '|---|---|---|---|---|---|---|---|---|']
        for m in a.maneuvers:
            r = m.result
            target = ', '.join(f'{v:.3f}' for v in r.target)
            lines.append(
                f'| {r.t0:.3f} | {", ".join(m.trigger.sources)} | ({target}) '
                f'({m.target_source}) | {math.degrees(r.target_heading):.1f} | '
                f'{_fmt(r.completion_time)} | {_fmt(r.completion_wingbeats, 1, 1)} | '
                f'{_fmt(r.settle_time)} | {_fmt(r.settle_wingbeats, 1, 1)} | '
                f'{"success" if r.success else "failure: " + r.reason} |')
        lines.append('')
    lines += ['## Topics', '',
              'Stamps: the header stamp (controller/state: its `t` while flying; commands: '
              'their `stamp`; /clock: its time), judged against the nominal rate of '
              'interfaces.py: a gap is a step longer than '
              f'{a.config.gap_tolerance:g} periods. Log: receive times (transport).', '',
              '| topic | type | msgs | nominal Hz | stamp Hz | coverage | gaps | missing | '
              'max step ms | log Hz | max log interval ms | stalls |',
              '|---|---|---|---|---|---|---|---|---|---|---|---|']
    for r in a.topics:
        if not r.decoded:
            lines.append(f'| {r.topic} | {r.type_name} | {r.count} | '
                         f'{_fmt(r.expected_rate_hz, 1, 0)} | not decoded | | | | | | | |')
            continue
        lines.append(
            f'| {r.topic} | {r.type_name} | {r.count} | {_fmt(r.expected_rate_hz, 1, 0)} | '
            f'{_fmt(r.stamp_rate_hz, 1, 1)} | {_fmt(r.coverage, 100, 1)}'
            f'{"%" if r.coverage is not None else ""} | {r.stamp_gaps} | {r.stamp_missing} | '
            f'{_fmt(r.stamp_max_step_s, 1e3, 1)} | {_fmt(r.log_rate_hz, 1, 1)} | '
            f'{_fmt(r.log_max_interval_s, 1e3, 1)} | {r.log_stalls} |')
    lines.append('')
    if plots:
        lines += ['## Plots', '']
        lines += [f'![{Path(p).stem}]({Path(p).name})' for p in plots]
        lines.append('')
    if a.notes:
        lines += ['## Notes', ''] + [f'- {n}' for n in a.notes] + ['']
    return '\n'.join(lines)


def default_output_dir(bag: PathLike) -> Path:
    """Return ``<bag without .mcap>_analysis`` beside the bag."""
    path = Path(bag)
    stem = path.name[:-5] if path.name.endswith('.mcap') else path.name
    return path.parent / f'{stem}_analysis'


def write_outputs(analysis: Analysis, out_dir: PathLike, plots: bool = True) -> list[Path]:
    """Write the PNG plots, ``report.md`` and ``analysis.json`` into `out_dir`; return paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pngs: list[Path] = []
    if plots:
        from . import plots as plotting
        pngs = plotting.write_plots(analysis, out)
    report = out / 'report.md'
    report.write_text(analysis.markdown([p.name for p in pngs]))
    js = out / 'analysis.json'
    js.write_text(json.dumps(analysis.as_dict(), indent=1) + '\n')
    return pngs + [report, js]


# -- command line ------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the ``analyze`` options."""
    parser.add_argument('bag', help='a .mcap file or a rosbag2 bag directory')
    parser.add_argument('--out', default=None,
                        help='output folder (default: <bag>_analysis beside the bag)')
    parser.add_argument('--json', action='store_true',
                        help='print the metrics as JSON instead of the text summary')
    parser.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    parser.add_argument('--namespace', default='',
                        help='namespace the graph topics were recorded under (default: root, '
                             'or the one match)')


def run(args: argparse.Namespace) -> int:
    """Analyse, write the outputs, print a summary; 0, or 2 when nothing can be analysed."""
    try:
        analysis = analyze_bag(args.bag, namespace=args.namespace)
    except (AnalysisError, BagError, ConfigError, FileNotFoundError) as exc:
        sys.stderr.write(f'flapping-flight analyze: {exc}\n')
        return 2
    out = Path(args.out) if args.out else default_output_dir(args.bag)
    written = write_outputs(analysis, out, plots=not args.no_plots)
    if args.json:
        sys.stdout.write(json.dumps({**analysis.as_dict(),
                                     'outputs': [str(p) for p in written]}, indent=1) + '\n')
    else:
        sys.stdout.write(analysis.text() + f'\nreport: {out / "report.md"}\n')
    sys.stdout.flush()
    return 0
