"""What the three flight-stack node shells share: settings, stack parts, tick assembly, residuals.

``marg_fusion_node``, ``position_fusion_node`` and ``controller_node`` each run one part of
`flapping_flight.stack.FlightStack` (`stack_part`). Their shell settings (diagnostics period,
telemetry decimation, the residual wait) live in ``params/stack_nodes.yaml`` under ``node``;
their cores' settings are the ``stack.yaml`` sections. Everything here is ROS-free (no rclpy
import): `TickAssembler` (how the MARG node cuts the raw sample streams into control ticks) and
`ResidualInbox` (which policy residual the controller uses at a tick) are plain objects the tests
drive without DDS.

Times are integer nanoseconds on the ROS stamp grid inside the assemblers; `ns_seconds` turns
them into seconds exactly as `flapping_flight.stack.stamp_seconds` and a stamp read back do.
"""

from __future__ import annotations

from dataclasses import dataclass
import os
from typing import Any, Generic, Iterable, Sequence, TypeVar

from flapping_flight.config import ConfigError, load_params, resolve, spec
from flapping_flight.control import ControllerParams, load_controller_params, Residual, Supervisor
from flapping_flight.estimation import MargConfig, MargFilter, PositionConfig, PositionFilter
from flapping_flight.stack import FlightStack

from .params import ParameterFileError, params_files_from_argv

NODES_FILE = 'stack_nodes'
STACK_FILE = 'stack'
NODE_KEY = 'node'

S = TypeVar('S')

PathLike = str | os.PathLike


@dataclass(frozen=True, slots=True)
class FusionNodeConfig:
    """Shell settings of marg_fusion_node (stack_nodes.yaml ``marg_fusion_node.node``)."""

    schema_version: int = spec('-', 'layout version of this section', lo=1, hi=1)
    diagnostics_period: float = spec('s', 'sim-time period of /diagnostics', lo=0.01)


@dataclass(frozen=True, slots=True)
class PositionNodeConfig:
    """Shell settings of position_fusion_node (stack_nodes.yaml ``position_fusion_node.node``)."""

    schema_version: int = spec('-', 'layout version of this section', lo=1, hi=1)
    diagnostics_period: float = spec('s', 'sim-time period of /diagnostics', lo=0.01)
    max_clock_hold: int = spec('ticks', 'use_sim_time: imu/data ticks held for /clock at most',
                               lo=1)


@dataclass(frozen=True, slots=True)
class ControllerNodeConfig:
    """Shell settings of controller_node (stack_nodes.yaml ``controller_node.node``)."""

    schema_version: int = spec('-', 'layout version of this section', lo=1, hi=1)
    diagnostics_period: float = spec('s', 'sim-time period of /diagnostics', lo=0.01)
    telemetry_decimation: int = spec('ticks', 'publish controller/state every this many ticks',
                                     lo=1)
    residual_wait: float = spec('s', 'wall wait for the armed policy residual of the previous '
                                'tick before the controller goes on without it (0: never wait)',
                                lo=0.0, hi=1.0)


def seconds_ns(t: float) -> int:
    """Return t [s] as integer nanoseconds (the ROS stamp grid)."""
    return int(round(t * 1e9))


def ns_seconds(ns: int) -> float:
    """Return seconds from integer nanoseconds, exactly as `stamp_seconds` and a stamp give."""
    return ns // 1_000_000_000 + (ns % 1_000_000_000) * 1e-9


def node_settings(node_name: str, key: str = NODE_KEY,
                  name: PathLike = NODES_FILE) -> dict[str, Any]:
    """Return the ``key`` section of a node in stack_nodes.yaml; raise ParameterFileError."""
    try:
        params = load_params(name, node_name)
    except (ConfigError, FileNotFoundError) as exc:
        raise ParameterFileError(f'{node_name}: {exc}') from exc
    if not isinstance(params.get(key), dict):
        raise ParameterFileError(f'{node_name}: {resolve(name)}: key '
                                 f'{node_name + ".ros__parameters." + key!r}: missing')
    return params[key]


def stack_section(node_name: str, key: str, name: PathLike = STACK_FILE) -> dict[str, Any]:
    """Return the ``key`` section of a node in stack.yaml; raise ParameterFileError."""
    return node_settings(node_name, key, name)


def stack_period(name: PathLike = STACK_FILE) -> float:
    """Return the flight stack's tick [s]: stack.yaml ``controller.supervisor.nominal_dt``.

    Raises
    ------
    ParameterFileError
        When the controller section does not build (the message names the file and key).

    """
    try:
        return load_controller_params(name).supervisor.nominal_dt
    except (ConfigError, FileNotFoundError) as exc:
        raise ParameterFileError(f'stack tick period: {exc}') from exc


def stack_part(marg: MargConfig | None = None, position: PositionConfig | None = None,
               controller: ControllerParams | None = None) -> FlightStack:
    """Return a `FlightStack` holding only the given parts (the others are None).

    Each of `FlightStack.attitude_step`, `position_step` and `control_step` touches its own part
    only, so a node runs exactly the code of the ROS-free loop on its part of the stack.
    """
    stack = FlightStack.__new__(FlightStack)
    stack.cfg = None
    stack.marg = MargFilter(marg) if marg is not None else None
    stack.position = PositionFilter(position) if position is not None else None
    stack.supervisor = Supervisor(controller) if controller is not None else None
    return stack


def check_overrides(node: Any, prefixes: Iterable[str]) -> None:
    """Exit (ParameterFileError) when a parameter file sets an undeclared key of our sections.

    rclpy ignores an override nobody declares, so a misspelt key would silently keep its
    default; this names the file and the key instead.
    """
    overrides = getattr(node, '_parameter_overrides', {})
    prefixes = tuple(f'{p}.' for p in prefixes)
    unknown = sorted(n for n in overrides if n.startswith(prefixes) and not node.has_parameter(n))
    if unknown:
        source = ', '.join(params_files_from_argv()) or 'the node parameters'
        raise ParameterFileError(f'{node.get_name()}: unknown parameter {unknown[0]!r} in '
                                 f'{source} (not a key of the node configuration)')


class Periodic:
    """Due every `period` seconds of the times it is shown (sim time from the tick stamps)."""

    def __init__(self, period: float) -> None:
        self.period = period
        self._next: float | None = None

    def due(self, t: float) -> bool:
        """Return True (and schedule the next) when t reached the next due time."""
        if self._next is not None and t < self._next:
            return False
        self._next = t + self.period
        return True


_OWN, _STALLED = 1, 2


@dataclass
class _Stream:
    newest_ns: int | None = None
    spacing_ns: int | None = None


class TickAssembler(Generic[S]):
    """Cut time-stamped sample streams into control ticks [t_k, t_(k+1)) on the ns grid.

    Tick k holds the samples with ``k * period <= t < (k + 1) * period`` and is processed at its
    end t_(k+1), as the plant produces them (`sim_node.plant.Plant.step`) and the ROS-free loop
    consumes them. A stream is complete for tick k when its newest sample belongs to a later
    tick, or when the newest sample plus the stream's sample spacing (the smallest interval seen)
    reaches t_(k+1), i.e. the tick's last sample has arrived. Tick k closes when every stream is
    complete for it. Streams are judged on their own samples only, because the executor may hand
    over the samples of different topics in any order; a stream that has delivered nothing while
    another is already two ticks further (which a lockstep plant never allows: it is at most one
    tick ahead of the stack) counts as complete, so a dead stream delays ticks by two periods
    instead of stopping them (counted in ``stalls``). A sample of an already closed tick is
    dropped (``late``); ticks without any sample are skipped (``skipped``).

    Parameters
    ----------
    period
        Tick [s].
    streams
        Stream names.

    """

    def __init__(self, period: float, streams: Sequence[str]) -> None:
        self.period_ns = seconds_ns(period)
        if self.period_ns <= 0:
            raise ValueError(f'TickAssembler: period must be > 0 ns, got {period!r} s')
        self.streams = tuple(streams)
        self._state = {name: _Stream() for name in self.streams}
        self._ticks: dict[int, dict[str, list[S]]] = {}
        self.last_closed: int | None = None
        self.counters = {'late': 0, 'out_of_order': 0, 'stalls': 0, 'skipped': 0}

    def reset(self) -> None:
        """Forget every sample and stream spacing (a restart of the stream clock)."""
        self._state = {name: _Stream() for name in self.streams}
        self._ticks.clear()
        self.last_closed = None

    def samples_per_tick(self, stream: str) -> int | None:
        """Return how many samples of `stream` a tick holds (None until its spacing is known)."""
        spacing = self._state[stream].spacing_ns
        return None if spacing is None else -(-self.period_ns // spacing)

    def tick_end(self, k: int) -> float:
        """Return the end time t_(k+1) [s] of tick k (stamp grid)."""
        return ns_seconds((k + 1) * self.period_ns)

    def add(self, stream: str, t_ns: int, sample: S) -> list[tuple[int, dict[str, list[S]]]]:
        """Add one sample stamped t_ns; return the ticks it closed as (k, samples by stream)."""
        st = self._state[stream]
        k = t_ns // self.period_ns
        if self.last_closed is not None and k <= self.last_closed:
            self.counters['late'] += 1
            return []
        if st.newest_ns is not None:
            gap = t_ns - st.newest_ns
            if gap <= 0:
                self.counters['out_of_order'] += 1
                return []
            if st.spacing_ns is None or gap < st.spacing_ns:
                st.spacing_ns = gap
        st.newest_ns = t_ns
        self._ticks.setdefault(k, {name: [] for name in self.streams})[stream].append(sample)
        closed = []
        while self._ticks:
            first = min(self._ticks)
            verdicts = [self._complete(name, first) for name in self.streams]
            if not all(verdicts):
                break
            self.counters['stalls'] += sum(1 for v in verdicts if v == _STALLED)
            if self.last_closed is not None and first > self.last_closed + 1:
                self.counters['skipped'] += first - self.last_closed - 1
            closed.append((first, self._ticks.pop(first)))
            self.last_closed = first
        return closed

    def _complete(self, name: str, k: int) -> int:
        """Return 0 (open), _OWN (complete on its own samples) or _STALLED for tick k."""
        st = self._state[name]
        end = (k + 1) * self.period_ns
        if st.newest_ns is not None:
            if st.newest_ns >= end:
                return _OWN
            if st.spacing_ns is not None and st.newest_ns + st.spacing_ns >= end:
                return _OWN
        far = end + self.period_ns
        if any(o.newest_ns is not None and o.newest_ns >= far
               for n, o in self._state.items() if n != name):
            return _STALLED
        return 0


class ResidualInbox:
    """The policy residuals the controller may use, and the maneuver (arming) window.

    The policy arms the residual input through the controller's ``maneuver`` service (which also
    sets `Supervisor.set_maneuver`); the controller's last tick time at that moment is
    ``t_armed``. From then on, the tick ending at t uses the newest residual stamped in
    [t_armed, t - period]: the residual computed from the previous tick's estimate, the first
    one from the estimate the maneuver was armed on, as the ROS-free loop and the training
    environment schedule it (the ARC drops one older than its ``max_age``). Residuals stamped
    before t_armed, or received while disarmed, are ignored (``ignored``).
    `lost` reports the stream as gone once the newest usable stamp is more than ``max_age``
    behind the one the tick wants.

    Parameters
    ----------
    period
        Controller tick [s].
    max_age
        The residual staleness limit [s] (stack.yaml ``controller.arc.residual.max_age``).

    """

    def __init__(self, period: float, max_age: float) -> None:
        self.period_ns = seconds_ns(period)
        self.max_age_ns = seconds_ns(max_age)
        #: The arming tick (`tick_of`), None while disarmed.
        self.armed_tick: int | None = None
        self._store: dict[int, Residual] = {}   # by tick index
        self.counters = {'received': 0, 'ignored': 0, 'used': 0, 'missing': 0}

    def tick_of(self, t: float) -> int:
        """Return the index of the tick whose stamp t [s] is (the nearest multiple of a period).

        Stamps are matched by tick, not by nanosecond: a stamp reaches this node as float
        seconds, and at a wall-clock epoch (the hardware graph, about 1.8e9 s) a float holds
        it to 238 ns only, so two ticks 2 ms apart came 2,000,128 ns apart (measured), and an
        exact match never found the residual the tick wanted: the controller waited for it
        until the policy, seeing no controller/state, aborted the escape.
        """
        return (seconds_ns(t) + self.period_ns // 2) // self.period_ns

    @property
    def armed(self) -> bool:
        """Return whether a maneuver (residual input) is armed."""
        return self.armed_tick is not None

    def arm(self, t: float) -> None:
        """Arm after the tick ending at t [s]: residuals stamped t or later are used."""
        self.armed_tick = self.tick_of(t)
        self._store.clear()

    def disarm(self) -> None:
        """Stop using residuals."""
        self.armed_tick = None
        self._store.clear()

    def add(self, residual: Residual) -> bool:
        """Store a residual; return False when it is ignored (disarmed or stamped too early)."""
        self.counters['received'] += 1
        k = self.tick_of(residual.t)
        if self.armed_tick is None or k < self.armed_tick:
            self.counters['ignored'] += 1
            return False
        self._store[k] = residual
        horizon = k - self.max_age_ns // self.period_ns - 2
        for old in [s for s in self._store if s < horizon]:
            del self._store[old]
        return True

    def wanted_ns(self, t: float) -> int:
        """Return the stamp [ns] of the residual the tick ending at t [s] wants."""
        return self._wanted(t) * self.period_ns

    def _wanted(self, t: float) -> int:
        return self.tick_of(t) - 1

    def waiting(self, t: float) -> bool:
        """Return True when armed, the residual the tick at t wants is missing, and not `lost`."""
        want = self._wanted(t)
        return (self.armed_tick is not None and want >= self.armed_tick
                and want not in self._store and not self.lost(t))

    def pick(self, t: float) -> Residual | None:
        """Return the residual for the tick ending at t [s] (None when disarmed or none)."""
        if self.armed_tick is None:
            return None
        want = self._wanted(t)
        usable = [s for s in self._store if s <= want]
        if want >= self.armed_tick and want not in self._store:
            self.counters['missing'] += 1
        if not usable:
            return None
        self.counters['used'] += 1
        return self._store[max(usable)]

    def lost(self, t: float) -> bool:
        """Return True when armed and no residual came for longer than ``max_age``."""
        if self.armed_tick is None:
            return False
        want = self._wanted(t)
        newest = max([s for s in self._store if s <= want], default=self.armed_tick)
        return (want - newest) * self.period_ns > self.max_age_ns
