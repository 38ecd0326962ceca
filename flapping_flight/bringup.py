"""``flapping-flight launch sim|hardware``: start the node graph as processes.

This module owns the graph descriptions (``params/graph_<name>.yaml``: one entry per node; nodes
with the same ``process`` share one `flapping_flight.nodes.container` process, every other node
has its own) and the launcher that runs them without the ROS 2 launch system (``launch`` is not
pip-installable). The same description feeds ``launch/*.launch.py`` through `launch_nodes`, so
``ros2 launch`` and ``flapping-flight launch`` start identical command lines.

Three layers, each testable on its own:

- `load_graph` reads and validates a description (`GraphError` names the file and the key);
- `plan` applies the launcher options (``--record``, ``--bag``, ``--mode``, ``--seed``,
  ``--set``, ``--remap``, ``--only``), checks every parameter override against the keys of the
  node's parameter files and returns one `NodeLaunch` per node (pure: no processes, no ROS);
- `processes` groups them into processes: a `ProcessLaunch` (the ``node_container`` executable
  with every member's node-qualified arguments) per ``process`` of two or more launched nodes,
  the `NodeLaunch` itself otherwise, or every node alone with ``--separate``;
- `Launcher` starts each node's installed console script with ``--ros-args -r __node:=<name>
  --params-file <file>... -p <name>:<key>:=<value>... -r <from>:=<to>...``, prefixes every line
  of its stdout/stderr with ``[name]`` and forwards it, and stops the graph on SIGINT, SIGTERM
  or SIGHUP, or when a required node exits: SIGINT to every child, SIGTERM after
  ``shutdown.sigint_timeout``, SIGKILL after ``shutdown.sigterm_timeout`` (a repeated signal
  skips to the next stage).

Each child runs in its own process group (a terminal's Ctrl-C reaches the launcher only, which
forwards one SIGINT) and, on Linux, is sent SIGTERM by the kernel if the launcher itself dies.
Exit status: 0 after a requested stop, 1 when a required node exited, 2 when the graph could not
be started (bad description or option, missing executable or parameter file).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
import math
import os
from pathlib import Path
import re
import selectors
import shlex
import signal
import subprocess
import sys
import time
from typing import Any, Callable, Iterable, Mapping, TextIO

from flapping_flight.config import (build, ConfigError, flatten, load_params, params_dir,
                                    resolve, spec)
from flapping_flight.nodes.container import EXECUTABLE as CONTAINER, NODE_CLASSES
from flapping_flight.realtime import (DAMON_ADMIN, damon_reclaimers, damon_warnings,
                                      LOWEST_FIFO, lowest_fifo, PROC_STAT, steal_warnings)
import yaml

PACKAGE = 'flapping_flight'
SCHEMA_VERSION = 1
#: Environment variable: extra folders (os.pathsep-separated) searched first for executables.
ENV_NODE_PATH = 'FLAPPING_FLIGHT_NODE_PATH'
#: Launcher flags a graph entry can be enabled by (``enabled_by``).
FLAGS = ('record',)
#: Executables that can share a process (``process``): the container's node classes.
HOSTABLE = tuple(NODE_CLASSES)
#: Launcher options a graph maps onto node parameters (``options``).
OPTIONS = ('mode', 'seed', 'bag')
#: Parameters every rclpy node declares itself (not in the project's parameter files).
ROS_BUILTIN_PARAMETERS = {'use_sim_time': False}
_NAME = re.compile(r'[A-Za-z_][A-Za-z0-9_]*$')
#: An rclpy log line (``[INFO] [1797291917.61] [controller_node]: ...``, colours allowed).
_LOG_LINE = re.compile(r'(?:\x1b\[[0-9;]*m)?\[[A-Z]+\] \[[0-9.]+\] \[([A-Za-z0-9_.]+)\]')
_ENTRY_KEYS = ('name', 'executable', 'params', 'parameters', 'remaps', 'required', 'enabled_by',
               'process', 'nice', 'rt_priority')
_TOP_KEYS = ('schema_version', 'graph', 'shutdown', 'options', 'recording', 'realtime_when',
             'nodes')
_TYPE_WORDS = {bool: 'true or false', int: 'an integer', float: 'a number', str: 'a string'}
_POLL = 0.1  # s, longest wait of the event loop (child exits are polled)
_DRAIN = 1.0  # s, longest wait for a dead child's last output


class GraphError(ConfigError):
    """A graph description, launcher option or override is invalid (names file and key)."""


@dataclass(frozen=True, slots=True)
class ShutdownConfig:
    """Escalation timing of a graph's shutdown (``shutdown`` section)."""

    sigint_timeout: float = spec('s', 'wall wait after SIGINT before SIGTERM', lo=0.0)
    sigterm_timeout: float = spec('s', 'wall wait after SIGTERM before SIGKILL', lo=0.0)


@dataclass(frozen=True)
class NodeEntry:
    """One node process of a graph description, as written (parameter files not yet read)."""

    name: str
    executable: str
    params: tuple[str, ...]
    parameters: tuple[tuple[str, Any], ...]
    remaps: tuple[tuple[str, str], ...]
    required: bool
    enabled_by: str | None
    index: int
    process: str | None = None
    nice: int = 0
    rt_priority: int = 0


@dataclass(frozen=True)
class Graph:
    """A validated graph description."""

    name: str
    source: str
    shutdown: ShutdownConfig
    options: dict[str, tuple[tuple[str, str], ...]]
    nodes: tuple[NodeEntry, ...]
    #: Overrides applied when the recorder runs: node -> ((parameter, value), ...).
    recording: dict[str, tuple[tuple[str, Any], ...]] = field(default_factory=dict)
    #: The node parameter values under which the graph runs in real time, when the nodes'
    #: ``rt_priority`` applies: node -> ((parameter, value), ...); empty: always.
    realtime_when: dict[str, tuple[tuple[str, Any], ...]] = field(default_factory=dict)

    def entry(self, name: str) -> NodeEntry:
        """Return the entry of node `name` (KeyError when there is none)."""
        for node in self.nodes:
            if node.name == name:
                return node
        raise KeyError(name)


@dataclass(frozen=True)
class LaunchOptions:
    """What the user asked for on the command line (or as ``ros2 launch`` arguments).

    ``sets`` holds ``node.key=value`` strings, ``remaps`` ``node:from:=to`` strings, ``only``
    node names (empty: every enabled node).
    """

    record: bool = False
    bag: str | None = None
    mode: str | None = None
    seed: int | None = None
    sets: tuple[str, ...] = ()
    remaps: tuple[str, ...] = ()
    only: tuple[str, ...] = ()
    domain_id: int | None = None
    separate: bool = False


@dataclass(frozen=True)
class NodeLaunch:
    """The resolved launch of one node: everything its command line needs but the executable."""

    name: str
    executable: str
    params_files: tuple[str, ...]
    parameters: tuple[tuple[str, Any], ...]
    remaps: tuple[tuple[str, str], ...]
    required: bool
    process: str | None = None
    nice: int = 0
    rt_priority: int = 0

    def ros_arguments(self, node_rename: bool = True) -> list[str]:
        """Return the ``--ros-args`` part (without the flag itself).

        Overrides are node-qualified (``-p name:key:=value``): a wildcard ``-p`` loses against
        the node's own section of a parameter file, whatever the order.
        """
        args = ['-r', f'__node:={self.name}'] if node_rename else []
        for path in self.params_files:
            args += ['--params-file', path]
        for key, value in self.parameters:
            args += ['-p', f'{self.name}:{key}:={format_value(value)}']
        for old, new in self.remaps:
            args += ['-r', f'{old}:={new}']
        return args

    def command(self, executable: str | os.PathLike) -> list[str]:
        """Return the full command line with the given executable path."""
        return [str(executable), '--ros-args', *self.ros_arguments()]

    def describe(self) -> str:
        """Return how the launcher names this process: ``node NAME``."""
        return f'node {self.name}'

    def prefix(self, line: str) -> str:
        """Return the name the launcher prefixes an output line of this process with."""
        return self.name


@dataclass(frozen=True)
class ProcessLaunch:
    """Several nodes in one ``node_container`` process (graph entries with one ``process``)."""

    name: str
    nodes: tuple[NodeLaunch, ...]

    @property
    def executable(self) -> str:
        """The container's console script."""
        return CONTAINER

    @property
    def required(self) -> bool:
        """A process is required when one of its nodes is: they live and die together."""
        return any(node.required for node in self.nodes)

    @property
    def nice(self) -> int:
        """The process's niceness: its most important (least nice) node's."""
        return min(node.nice for node in self.nodes)

    @property
    def rt_priority(self) -> int:
        """The process's real-time priority: its most urgent node's (0: normal scheduling)."""
        return max(node.rt_priority for node in self.nodes)

    def ros_arguments(self) -> list[str]:
        """Return the ``--ros-args`` part: every member's arguments, node-qualified.

        Parameter files appear once, in first-use order; each node picks its own section.
        """
        files: list[str] = []
        args: list[str] = []
        for node in self.nodes:
            if node.name != node.executable:
                args += ['-r', f'{node.executable}:__node:={node.name}']
            files += [f for f in node.params_files if f not in files]
        for node in self.nodes:
            for key, value in node.parameters:
                args += ['-p', f'{node.name}:{key}:={format_value(value)}']
            for old, new in node.remaps:
                args += ['-r', f'{node.name}:{old}:={new}']
        return [a for f in files for a in ('--params-file', f)] + args

    def container_arguments(self) -> list[str]:
        """Return the container's own arguments (``--node NAME[=EXECUTABLE]`` per member)."""
        out = []
        for node in self.nodes:
            spec = node.name if node.name == node.executable else f'{node.name}={node.executable}'
            out += ['--node', spec]
        return out

    def command(self, executable: str | os.PathLike) -> list[str]:
        """Return the full command line with the given container executable path."""
        return [str(executable), *self.container_arguments(), '--ros-args',
                *self.ros_arguments()]

    def prefix(self, line: str) -> str:
        """Return the member whose rclpy logger wrote `line`, else the process name.

        A container's lines then carry the same ``[node]`` prefixes as separate processes'.
        """
        match = _LOG_LINE.match(line)
        if match:
            logger = match.group(1).split('.')[0]
            if any(node.name == logger for node in self.nodes):
                return logger
        return self.name

    def describe(self) -> str:
        """Return how the launcher names this process: ``process NAME (its nodes)``."""
        return f'process {self.name} ({", ".join(node.name for node in self.nodes)})'


Launch = NodeLaunch | ProcessLaunch


# --------------------------------------------------------------------------- description
def graph_path(graph: str | os.PathLike) -> Path:
    """Return the description file of `graph`: a name (``sim`` -> graph_sim.yaml) or a path."""
    path = Path(graph)
    if path.suffix in ('.yaml', '.yml') or path.is_file():
        if not path.is_file():
            raise GraphError(str(path), '<file>', 'graph description not found')
        return path
    candidate = params_dir() / f'graph_{graph}.yaml'
    if not candidate.is_file():
        known = sorted(p.stem[len('graph_'):] for p in params_dir().glob('graph_*.yaml'))
        raise GraphError(str(candidate), '<file>',
                         f'no graph named {str(graph)!r} (known: {", ".join(known)})')
    return candidate


def load_graph(graph: str | os.PathLike) -> Graph:
    """Read and validate a graph description.

    Raises
    ------
    GraphError
        Naming the file and the dotted key (``nodes[2].executable``) of the first problem.

    """
    path = graph_path(graph)
    source = str(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise GraphError(source, '<file>', f'not valid YAML: {exc}') from exc
    if not isinstance(doc, dict):
        raise GraphError(source, '<file>', 'expected a mapping with keys ' + ', '.join(_TOP_KEYS))
    _check_keys(doc, _TOP_KEYS, ('schema_version', 'graph', 'shutdown', 'nodes'), source, '')
    if doc['schema_version'] != SCHEMA_VERSION:
        raise GraphError(source, 'schema_version',
                         f'expected {SCHEMA_VERSION}, got {doc["schema_version"]!r}')
    name = doc['graph']
    if not isinstance(name, str) or not name:
        raise GraphError(source, 'graph', f'expected a non-empty string, got {name!r}')
    try:
        shutdown = build(ShutdownConfig, doc['shutdown'], source, 'shutdown.')
    except ConfigError as exc:
        raise GraphError(exc.source, exc.key, exc.problem) from exc
    nodes = doc['nodes']
    if not isinstance(nodes, list) or not nodes:
        raise GraphError(source, 'nodes', 'expected a non-empty list of node entries')
    entries: list[NodeEntry] = []
    for i, raw in enumerate(nodes):
        entry = _entry(raw, i, source)
        if any(e.name == entry.name for e in entries):
            raise GraphError(source, f'nodes[{i}].name', f'duplicate node name {entry.name!r}')
        entries.append(entry)
    names = {e.name for e in entries}
    for entry in entries:
        if entry.process in names:
            raise GraphError(source, f'nodes[{entry.index}].process',
                             f'process name {entry.process!r} is also a node name')
    options = _options(doc.get('options') or {}, entries, source)
    recording = _node_values(doc.get('recording') or {}, entries, source, 'recording')
    realtime_when = _node_values(doc.get('realtime_when') or {}, entries, source,
                                 'realtime_when')
    return Graph(name, source, shutdown, options, tuple(entries), recording, realtime_when)


def _check_keys(mapping: Mapping, allowed: Iterable[str], required: Iterable[str], source: str,
                prefix: str) -> None:
    allowed = tuple(allowed)
    for key in mapping:
        if key not in allowed:
            raise GraphError(source, f'{prefix}{key}',
                             f'unknown key (expected one of: {", ".join(allowed)})')
    for key in required:
        if key not in mapping:
            raise GraphError(source, f'{prefix}{key}', 'missing')


def _entry(raw: Any, i: int, source: str) -> NodeEntry:
    where = f'nodes[{i}]'
    if not isinstance(raw, dict):
        raise GraphError(source, where, f'expected a mapping, got {raw!r}')
    _check_keys(raw, _ENTRY_KEYS, ('name', 'executable', 'params', 'required'), source,
                where + '.')
    for key in ('name', 'executable'):
        if not isinstance(raw[key], str) or not _NAME.match(raw[key]):
            raise GraphError(source, f'{where}.{key}', 'expected a name of letters, digits and '
                             f'underscores, got {raw[key]!r}')
    params = raw['params']
    if not isinstance(params, list) or not all(isinstance(p, str) and p for p in params):
        raise GraphError(source, f'{where}.params',
                         f'expected a list of parameter file names, got {params!r}')
    parameters = raw.get('parameters') or {}
    if not isinstance(parameters, dict):
        raise GraphError(source, f'{where}.parameters',
                         f'expected a mapping of parameter names to values, got {parameters!r}')
    for key, value in parameters.items():
        _check_value(value, source, f'{where}.parameters.{key}')
    remaps = raw.get('remaps') or {}
    if not isinstance(remaps, dict) or not all(
            isinstance(k, str) and isinstance(v, str) and k and v for k, v in remaps.items()):
        raise GraphError(source, f'{where}.remaps',
                         f'expected a mapping of topic names (from: to), got {remaps!r}')
    if not isinstance(raw['required'], bool):
        raise GraphError(source, f'{where}.required',
                         f'expected true or false, got {raw["required"]!r}')
    enabled_by = raw.get('enabled_by')
    if enabled_by is not None and enabled_by not in FLAGS:
        raise GraphError(source, f'{where}.enabled_by',
                         f'expected one of {list(FLAGS)}, got {enabled_by!r}')
    process = raw.get('process')
    if process is not None:
        if not isinstance(process, str) or not _NAME.match(process):
            raise GraphError(source, f'{where}.process', 'expected a name of letters, digits and '
                             f'underscores, got {process!r}')
        if raw['executable'] not in HOSTABLE:
            raise GraphError(source, f'{where}.process', f'{raw["executable"]} cannot share a '
                             f'process (the container hosts {", ".join(HOSTABLE)})')
    nice = raw.get('nice', 0)
    if isinstance(nice, bool) or not isinstance(nice, int) or not 0 <= nice <= 19:
        raise GraphError(source, f'{where}.nice', 'expected an integer 0..19 (added to the '
                         f"launcher's niceness), got {nice!r}")
    rt_priority = raw.get('rt_priority', 0)
    if isinstance(rt_priority, bool) or not isinstance(rt_priority, int) or not (
            0 <= rt_priority <= 99):
        raise GraphError(source, f'{where}.rt_priority', 'expected an integer 0..99 (SCHED_FIFO '
                         f'priority, 0: normal scheduling), got {rt_priority!r}')
    if rt_priority and nice:
        raise GraphError(source, f'{where}.rt_priority', 'a node has a niceness or a real-time '
                         f'priority, not both (nice {nice}, rt_priority {rt_priority})')
    return NodeEntry(raw['name'], raw['executable'], tuple(params),
                     tuple((str(k), v) for k, v in parameters.items()),
                     tuple(remaps.items()), raw['required'], enabled_by, i, process, nice,
                     rt_priority)


def _check_value(value: Any, source: str, key: str) -> None:
    """Reject override values a ``-p`` argument cannot carry."""
    items = value if isinstance(value, list) else [value]
    if isinstance(value, list) and not value:
        raise GraphError(source, key, 'an empty list has no parameter type; give the values')
    for item in items:
        if not isinstance(item, (bool, int, float, str)):
            raise GraphError(source, key, f'expected a number, bool, string or a flat list of '
                             f'them, got {value!r}')
        if isinstance(item, float) and not math.isfinite(item):
            raise GraphError(source, key, f'expected a finite number, got {value!r}')
    if isinstance(value, list) and len({_kind(v) for v in value}) > 1:
        raise GraphError(source, key, f'list elements must share one type, got {value!r}')


def _kind(value: Any) -> type:
    return float if isinstance(value, (int, float)) and not isinstance(value, bool) else type(
        value)


def _check_node(node: Any, names: set[str], source: str, key: str) -> None:
    """Raise GraphError at `key` unless `node` names a node of the graph."""
    if node not in names:
        raise GraphError(source, key,
                         f'no node of that name in the graph ({", ".join(sorted(names))})')


def _node_values(raw: Any, entries: list[NodeEntry], source: str, section: str) -> dict:
    """Parse a section of node names to parameter values (``recording``, ``realtime_when``)."""
    if not isinstance(raw, dict):
        raise GraphError(source, section, f'expected a mapping of node names to parameter '
                         f'values, got {raw!r}')
    names = {e.name for e in entries}
    out = {}
    for node, values in raw.items():
        _check_node(node, names, source, f'{section}.{node}')
        if not isinstance(values, dict) or not values:
            raise GraphError(source, f'{section}.{node}', f'expected a mapping of parameter '
                             f'names to values, got {values!r}')
        for key, value in values.items():
            _check_value(value, source, f'{section}.{node}.{key}')
        out[node] = tuple((str(k), v) for k, v in values.items())
    return out


def _options(raw: Any, entries: list[NodeEntry], source: str) -> dict:
    if not isinstance(raw, dict):
        raise GraphError(source, 'options', f'expected a mapping, got {raw!r}')
    names = {e.name for e in entries}
    out = {}
    for option, targets in raw.items():
        if option not in OPTIONS:
            raise GraphError(source, f'options.{option}',
                             f'unknown option (expected one of: {", ".join(OPTIONS)})')
        if not isinstance(targets, dict) or not targets:
            raise GraphError(source, f'options.{option}', f'expected a mapping of node names to '
                             f'parameter keys, got {targets!r}')
        for node, key in targets.items():
            _check_node(node, names, source, f'options.{option}.{node}')
            if not isinstance(key, str) or not key:
                raise GraphError(source, f'options.{option}.{node}',
                                 f'expected a parameter key, got {key!r}')
        out[option] = tuple(targets.items())
    return out


# ------------------------------------------------------------------------------ planning
def format_value(value: Any) -> str:
    """Return `value` as a ``-p`` argument value (rcl's YAML: quoted strings stay strings)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, int):
        return repr(value)
    if isinstance(value, float):
        # '1e-05' is a double to rcl but a string to YAML 1.1 readers: write '1.0e-05'.
        mantissa, e, exponent = repr(value).partition('e')
        if e and '.' not in mantissa:
            mantissa += '.0'
        return mantissa + e + exponent
    if isinstance(value, str):
        return "'" + value.replace("'", "''") + "'"
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(format_value(v) for v in value) + ']'
    raise TypeError(f'cannot pass {value!r} as a parameter value')


def parse_set(text: str) -> tuple[str, str, Any, str]:
    """Split a ``--set node.key=value`` string into (node, key, YAML value, raw value)."""
    left, sep, raw = text.partition('=')
    node, dot, key = left.partition('.')
    if not sep or not dot or not node or not key:
        raise GraphError('--set', text, 'expected NODE.KEY=VALUE (for example '
                         'sim_node.node.seed=3)')
    try:
        value = yaml.safe_load(raw) if raw.strip() else raw
    except yaml.YAMLError:
        value = raw
    return node, key, value, raw


def parse_remap(text: str) -> tuple[str, str, str]:
    """Split a ``--remap node:from:=to`` string into (node, from, to)."""
    left, sep, new = text.partition(':=')
    node, colon, old = left.partition(':')
    if not sep or not colon or not node or not old or not new:
        raise GraphError('--remap', text, 'expected NODE:FROM:=TO (for example '
                         'position_fusion_node:mocap/pose:=/vrpn/bird/pose)')
    return node, old, new


def coerce(value: Any, current: Any, source: str, key: str, raw: str | None = None) -> Any:
    """Return `value` in the type of the parameter's current value, or raise `GraphError`.

    A number given for a float parameter becomes a float; a string parameter set from the
    command line keeps the text as typed (``--set x.name=0`` is the string ``'0'``).
    """
    if isinstance(current, str) and raw is not None:
        return raw
    if isinstance(current, (list, tuple)):
        if not isinstance(value, list):
            raise GraphError(source, key, f'expected a list like {list(current)!r}, got {value!r}')
        if current:
            value = [coerce(v, current[0], source, key) for v in value]
        _check_value(value, source, key)
        return value
    expect = type(current)
    if isinstance(current, bool):
        ok = isinstance(value, bool)
    elif isinstance(current, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(current, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    else:
        ok = isinstance(value, expect)
    if not ok:
        raise GraphError(source, key, f'expected {_TYPE_WORDS.get(expect, expect.__name__)} '
                         f'(the parameter files have {current!r}), got {value!r}')
    _check_value(value, source, key)
    return value


def _file_values(entry: NodeEntry, graph: Graph) -> tuple[tuple[str, ...], dict[str, Any]]:
    """Resolve the entry's parameter files; return their paths and merged dotted values."""
    files = []
    values: dict[str, Any] = {}
    for j, name in enumerate(entry.params):
        try:
            path = resolve(name)
        except FileNotFoundError as exc:
            raise GraphError(graph.source, f'nodes[{entry.index}].params[{j}]',
                             f'parameter file {name!r} of {entry.name} not found '
                             f'(looked in {params_dir()})') from exc
        files.append(str(path.resolve()))
        try:
            values.update(flatten(load_params(path, node=entry.name)))
        except ConfigError as exc:
            raise GraphError(exc.source, exc.key, exc.problem) from exc
    # The flight-stack nodes also read their ``node.*`` settings from stack_nodes.yaml by
    # themselves, whatever files they are given (the section named by the executable,
    # `flapping_flight.nodes.stack_nodes.node_settings`): a graph's ``parameters`` and
    # ``--set`` may override those too.
    from flapping_flight.nodes.stack_nodes import NODES_FILE
    try:
        implicit = flatten(load_params(NODES_FILE, node=entry.executable))
    except ConfigError as exc:
        raise GraphError(exc.source, exc.key, exc.problem) from exc
    for key, value in implicit.items():
        values.setdefault(key, value)
    return tuple(files), values


def _lookup(values: dict[str, Any], key: str, entry: NodeEntry, files: tuple[str, ...],
            source: str, where: str) -> Any:
    if key in values:
        return values[key]
    if key in ROS_BUILTIN_PARAMETERS:
        return ROS_BUILTIN_PARAMETERS[key]
    names = ', '.join(Path(f).name for f in files) or 'no parameter files'
    raise GraphError(source, where, f'{entry.name} has no parameter {key!r} (not in {names})')


def plan(graph: Graph, options: LaunchOptions | None = None) -> tuple[NodeLaunch, ...]:
    """Return the node launches of `graph` under `options`, in graph order.

    Every override (graph ``parameters``, ``--mode``/``--seed``/``--bag``, ``--set``) must name
    a key of the node's parameter files (or ``use_sim_time``) and match its type.

    Raises
    ------
    GraphError
        On an unknown node, option, key or a value of the wrong type, or a missing file.

    """
    options = options or LaunchOptions()
    record = options.record or options.bag is not None
    enabled = [e for e in graph.nodes if e.enabled_by is None or (
        e.enabled_by == 'record' and record)]
    names = {e.name for e in graph.nodes}
    for name in options.only:
        if name not in names:
            raise GraphError(graph.source, 'nodes', f'--only {name}: no node of that name '
                             f'(nodes: {", ".join(e.name for e in graph.nodes)})')
        entry = graph.entry(name)
        if entry not in enabled:
            raise GraphError(graph.source, f'nodes[{entry.index}].enabled_by',
                             f'--only {name}: {name} starts only with --{entry.enabled_by}')
    if options.only:
        enabled = [e for e in enabled if e.name in options.only]
    if not enabled:
        raise GraphError(graph.source, 'nodes', 'no node to launch (every entry needs a flag)')
    launched = {e.name for e in enabled}

    extra: dict[str, list[tuple[str, Any, str, str, str | None]]] = {n: [] for n in launched}
    for option in OPTIONS:
        value = getattr(options, option)
        if value is None:
            continue
        if option not in graph.options:
            have = ', '.join(graph.options) or 'none'
            raise GraphError(graph.source, 'options', f'graph {graph.name} has no --{option} '
                             f'option (options: {have})')
        if not any(node in launched for node, _ in graph.options[option]):
            targets = ', '.join(node for node, _ in graph.options[option])
            raise GraphError(graph.source, f'options.{option}', f'--{option}: {targets} '
                             f'not launched')
        if option == 'bag':
            value = str(Path(value).expanduser().absolute())
        for node, key in graph.options[option]:
            if node in launched:
                extra[node].append((key, value, graph.source, f'options.{option}.{node}', None))
    if record:
        for node, values in graph.recording.items():
            if node in launched:
                extra[node] += [(key, value, graph.source, f'recording.{node}.{key}', None)
                                for key, value in values]
    for text in options.sets:
        node, key, value, raw = parse_set(text)
        if node not in launched:
            raise GraphError('--set', text, f'{node} is not launched (launched: '
                             f'{", ".join(sorted(launched))})')
        extra[node].append((key, value, '--set', text, raw))
    remaps: dict[str, list[tuple[str, str]]] = {n: [] for n in launched}
    for text in options.remaps:
        node, old, new = parse_remap(text)
        if node not in launched:
            raise GraphError('--remap', text, f'{node} is not launched (launched: '
                             f'{", ".join(sorted(launched))})')
        remaps[node].append((old, new))

    resolved: dict[str, tuple[NodeEntry, tuple[str, ...], Any, dict[str, Any]]] = {}
    for entry in enabled:
        files, values = _file_values(entry, graph)
        overrides: dict[str, Any] = {}
        pending = [(k, v, graph.source, f'nodes[{entry.index}].parameters.{k}', None)
                   for k, v in entry.parameters] + extra[entry.name]
        for key, value, source, where, raw in pending:
            current = _lookup(values, key, entry, files, source, where)
            overrides[key] = coerce(value, current, source, where, raw)
        resolved[entry.name] = (entry, files, values, overrides)
    realtime = _runs_in_real_time(graph, resolved)
    return tuple(NodeLaunch(entry.name, entry.executable, files, tuple(overrides.items()),
                            entry.remaps + tuple(remaps[entry.name]), entry.required,
                            entry.process, entry.nice, entry.rt_priority if realtime else 0)
                 for entry, files, _, overrides in resolved.values())


def _runs_in_real_time(graph: Graph, resolved: Mapping[str, tuple]) -> bool:
    """Return whether the launched nodes' parameters meet the graph's ``realtime_when``."""
    for node, pairs in graph.realtime_when.items():
        if node not in resolved:
            return False
        entry, files, values, overrides = resolved[node]
        for key, want in pairs:
            have = overrides[key] if key in overrides else _lookup(
                values, key, entry, files, graph.source, f'realtime_when.{node}.{key}')
            if have != want:
                return False
    return True


def processes(launches: Iterable[NodeLaunch], separate: bool = False) -> tuple[Launch, ...]:
    """Group planned nodes into processes, in the order of each process's first node.

    Nodes sharing a ``process`` become one `ProcessLaunch` when two or more of them are
    launched; a node alone in its process (``--only``) and every node with `separate` runs
    its own executable.
    """
    launches = tuple(launches)
    if separate:
        return launches
    members: dict[str, list[NodeLaunch]] = {}
    for launch in launches:
        if launch.process is not None:
            members.setdefault(launch.process, []).append(launch)
    out: list[Launch] = []
    for launch in launches:
        group = members.get(launch.process) if launch.process is not None else None
        if group is None or len(group) == 1:
            out.append(launch)
        elif group[0] is launch:
            out.append(ProcessLaunch(launch.process, tuple(group)))
    return tuple(out)


# ----------------------------------------------------------------------- ros2 launch glue
#: ``ros2 launch`` arguments of launch/*.launch.py: name -> (default, description).
LAUNCH_ARGUMENTS = {
    'record': ('false', 'also start the nodes enabled by --record (the bag recorder)'),
    'bag': ('', 'bag path for the recorder (implies record)'),
    'mode': ('', 'sim_node mode: lockstep or realtime (graph option)'),
    'seed': ('', 'seed of the run (graph option)'),
    'set': ('', 'space-separated node.key=value parameter overrides'),
    'remap': ('', 'space-separated node:from:=to remappings'),
    'only': ('', 'space-separated node names: start only these'),
    'domain_id': ('', 'ROS_DOMAIN_ID of the nodes (empty: inherited)'),
    'separate': ('false', "every node in its own process (ignore the graph's process groups)"),
}


def options_from_launch_arguments(values: Mapping[str, str]) -> LaunchOptions:
    """Return the `LaunchOptions` of ``ros2 launch`` argument strings (`LAUNCH_ARGUMENTS`)."""
    def text(name: str) -> str:
        return str(values.get(name, LAUNCH_ARGUMENTS[name][0])).strip()

    flags = {}
    for name in ('record', 'separate'):
        flags[name] = text(name).lower()
        if flags[name] not in ('true', 'false'):
            raise GraphError('launch argument', name,
                             f'expected true or false, got {flags[name]!r}')
    ints = {}
    for name in ('seed', 'domain_id'):
        try:
            ints[name] = int(text(name)) if text(name) else None
        except ValueError as exc:
            raise GraphError('launch argument', name,
                             f'expected an integer, got {text(name)!r}') from exc
    return LaunchOptions(record=flags['record'] == 'true', bag=text('bag') or None,
                         mode=text('mode') or None, seed=ints['seed'],
                         sets=tuple(text('set').split()), remaps=tuple(text('remap').split()),
                         only=tuple(text('only').split()), domain_id=ints['domain_id'],
                         separate=flags['separate'] == 'true')


def launch_nodes(graph: str | os.PathLike, values: Mapping[str, str]) -> list[dict[str, Any]]:
    """Return keyword arguments of one ``launch_ros.actions.Node`` per process of `graph`.

    `values` are the ``ros2 launch`` argument strings. Each dict has ``package``,
    ``executable``, ``name`` for a single node (``exec_name`` for a container, whose nodes keep
    their own names), ``arguments`` for a container (its ``--node`` list), ``ros_arguments``
    (the launcher's own, without the node rename that ``name`` does), ``prefix`` (``nice -n N``
    for a process with a niceness, ``chrt -f N`` for one with a real-time priority when this
    machine grants it), ``output``,
    ``sigterm_timeout``/``sigkill_timeout`` (launch's names for the SIGINT and SIGTERM waits),
    ``additional_env`` when a domain id is given, and ``required`` (not a Node argument: the
    launch file turns it into an ``on_exit`` shutdown).
    """
    g = load_graph(graph)
    options = options_from_launch_arguments(values)
    launches = processes(plan(g, options), options.separate)
    rt_granted = any(launch.rt_priority for launch in launches) and rt_refusal() is None
    out = []
    for launch in launches:
        kwargs: dict[str, Any] = {'package': PACKAGE, 'executable': launch.executable}
        if isinstance(launch, ProcessLaunch):
            kwargs.update(exec_name=launch.name, arguments=launch.container_arguments(),
                          ros_arguments=launch.ros_arguments())
        else:
            kwargs.update(name=launch.name, ros_arguments=launch.ros_arguments(node_rename=False))
        prefix = launch_prefix(launch, rt_granted)
        if prefix:
            kwargs['prefix'] = prefix
        kwargs.update({
            'output': 'screen', 'sigterm_timeout': str(g.shutdown.sigint_timeout),
            'sigkill_timeout': str(g.shutdown.sigterm_timeout), 'required': launch.required})
        if options.domain_id is not None:
            kwargs['additional_env'] = {'ROS_DOMAIN_ID': str(options.domain_id)}
        out.append(kwargs)
    return out


# ---------------------------------------------------------------------------- executables
def executable_dirs(argv0: str | None = None, executable: str | None = None,
                    package_file: str | None = None,
                    environ: Mapping[str, str] | None = None) -> list[Path]:
    """Return the folders searched for node executables, in order, without duplicates.

    ``$FLAPPING_FLIGHT_NODE_PATH``; the folder of the running ``flapping-flight`` script (a
    venv's ``bin``, or ``<prefix>/lib/flapping_flight`` in a colcon install space); the prefix
    holding this package (``<prefix>/lib/pythonX.Y/site-packages/flapping_flight``); the folder
    of the interpreter; ``<sys.prefix>/bin`` and ``<sys.prefix>/lib/flapping_flight``; each
    ``$AMENT_PREFIX_PATH`` entry that has the package. Never the whole ``$PATH``: a node of
    another install would be started silently.
    """
    env = os.environ if environ is None else environ
    argv0 = sys.argv[0] if argv0 is None else argv0
    executable = sys.executable if executable is None else executable
    package_file = __file__ if package_file is None else package_file
    dirs = [Path(p) for p in env.get(ENV_NODE_PATH, '').split(os.pathsep) if p]
    if argv0 and Path(argv0).is_file():
        dirs.append(Path(argv0).absolute().parent)
    site = Path(package_file).absolute().parent.parent
    if site.name in ('site-packages', 'dist-packages') and len(site.parents) >= 3:
        prefix = site.parents[2]
        dirs += [prefix / 'lib' / PACKAGE, prefix / 'bin']
    if executable:
        dirs.append(Path(executable).parent)
    dirs += [Path(sys.prefix) / 'bin', Path(sys.prefix) / 'lib' / PACKAGE]
    for entry in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        marker = Path(entry) / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE
        if entry and marker.is_file():
            dirs.append(Path(entry) / 'lib' / PACKAGE)
    unique: list[Path] = []
    for d in dirs:
        if d not in unique:
            unique.append(d)
    return unique


def find_executable(name: str, dirs: Iterable[Path] | None = None) -> Path | None:
    """Return the first executable file `name` in `dirs` (default `executable_dirs`)."""
    for d in executable_dirs() if dirs is None else dirs:
        path = d / name
        if path.is_file() and os.access(path, os.X_OK):
            return path
    return None


def resolve_executables(launches: Iterable[Launch],
                        dirs: Iterable[Path] | None = None) -> dict[str, Path | None]:
    """Map each launch's (process) name to its executable path (None when not installed)."""
    dirs = list(executable_dirs() if dirs is None else dirs)
    return {launch.name: find_executable(launch.executable, dirs) for launch in launches}


# ------------------------------------------------------------------------------- launcher
def describe_exit(code: int) -> str:
    """Return a process exit status as text (``exit code 3``, ``killed by SIGKILL``)."""
    if code < 0:
        try:
            return f'killed by {signal.Signals(-code).name}'
        except ValueError:
            return f'killed by signal {-code}'
    return f'exit code {code}'


def rt_refusal(priority: int = 1) -> str | None:
    """Return why this machine refuses a SCHED_FIFO `priority` to our processes (None: granted).

    Probed in a child process (this one's scheduling is left alone): root without the
    CAP_SYS_NICE capability, or a user without an RLIMIT_RTPRIO, is refused.
    """
    if not hasattr(os, 'sched_setscheduler'):
        return f'no SCHED_FIFO on {sys.platform}'
    probe = subprocess.run([sys.executable, '-c', 'import os; os.sched_setscheduler(0, '
                            f'os.SCHED_FIFO, os.sched_param({int(priority)}))'],
                           capture_output=True, text=True)
    if probe.returncode == 0:
        return None
    lines = probe.stderr.strip().splitlines()
    return lines[-1] if lines else f'exit code {probe.returncode}'


#: The launcher's line for a process it started (`Launcher.start`), read back by
#: `started_processes`: ``started NAME (pid N[, SCHED_FIFO P]...`` for a node,
#: ``started process NAME (its nodes) (pid N...`` for a container.
STARTED_LINE = re.compile(r'\[launch\] started (?:process )?(?P<name>\S+) (?:\([^)]*\) )?'
                          r'\(pid (?P<pid>\d+)(?:, SCHED_FIFO (?P<fifo>\d+))?')


def started_processes(log: str) -> list[tuple[str, int, int]]:
    """Return (name, pid, SCHED_FIFO priority or 0) of each process a launcher's `log` started.

    The name is the node's, or the process's for a container (``flight_stack``).
    """
    return [(m['name'], int(m['pid']), int(m['fifo'] or 0)) for m in STARTED_LINE.finditer(log)]


def realtime_warnings(launches: Iterable[Launch],
                      damon_root: str | os.PathLike = DAMON_ADMIN,
                      stat: str | os.PathLike = PROC_STAT) -> list[str]:
    """Return what on this machine outranks a graph's real-time processes (none: empty).

    Only for a graph with an ``rt_priority``: a running DAMON kdamond that reclaims pages, and
    a hypervisor that steals the machine's CPUs (`flapping_flight.realtime`): no SCHED_FIFO
    priority avoids either's stalls.
    """
    if not any(launch.rt_priority for launch in launches):
        return []
    return damon_warnings(damon_reclaimers(damon_root)) + steal_warnings(stat)


def launch_prefix(launch: Launch, rt_granted: bool) -> str:
    """Return the command prefix of `launch` under ros2 launch: ``nice -n N``, ``chrt -f N``."""
    if launch.nice:
        return f'nice -n {launch.nice}'
    if launch.rt_priority and rt_granted:
        return f'chrt -f {launch.rt_priority}'
    return ''


def child_preexec(nice: int = 0, rt_priority: int = 0) -> Callable[[], None] | None:
    """Return a child's preexec: its niceness or real-time priority; on Linux, our death's SIGTERM.

    Used for the node processes and by the programs that start a launcher (demo, escape-graph),
    so that no process of a graph outlives whoever started it. A refused real-time priority
    leaves the child on normal scheduling (the launcher reports it: `Launcher._start_all`).
    """
    prctl = None
    if sys.platform.startswith('linux'):
        import ctypes
        try:
            prctl = ctypes.CDLL(None, use_errno=True).prctl
        except (OSError, AttributeError):
            prctl = None
    if prctl is None and not nice and not rt_priority:
        return None
    parent = os.getpid()
    pr_set_pdeathsig = 1  # <linux/prctl.h>

    def preexec() -> None:
        if nice:
            os.nice(nice)
        if rt_priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            except OSError:
                pass
        if prctl is not None:
            prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
            if os.getppid() != parent:  # the launcher died before prctl took effect
                os._exit(1)

    return preexec


def _is_fifo(pid: int) -> bool:
    try:
        return os.sched_getscheduler(pid) == os.SCHED_FIFO
    except OSError:
        return False


@dataclass
class _Child:
    launch: Launch
    proc: subprocess.Popen
    buffers: dict[int, bytearray] = field(default_factory=dict)
    streams: dict[int, TextIO] = field(default_factory=dict)
    code: int | None = None


class Launcher:
    """Run node processes, forward their output, stop them together.

    Parameters
    ----------
    launches
        The processes (a node, or a container of nodes), started in this order.
    executables
        Process name -> executable path (every launch must have one).
    shutdown
        The SIGINT and SIGTERM waits of the stop sequence.
    env
        Environment of the children (default: this process's).
    out, err
        Where children's stdout and stderr lines go; the launcher's own messages go to `err`.

    """

    def __init__(self, launches: Iterable[Launch], executables: Mapping[str, Path],
                 shutdown: ShutdownConfig, env: Mapping[str, str] | None = None,
                 out: TextIO | None = None, err: TextIO | None = None) -> None:
        self.launches = tuple(launches)
        self.executables = dict(executables)
        self.shutdown = shutdown
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault('PYTHONUNBUFFERED', '1')
        self.out = out or sys.stdout
        self.err = err or sys.stderr
        self.children: list[_Child] = []
        self._selector = selectors.DefaultSelector()
        self._signals: list[int] = []

    def log(self, message: str) -> None:
        """Write one launcher message to `err`."""
        self.err.write(f'[launch] {message}\n')
        self.err.flush()

    # ------------------------------------------------------------------- main loop
    def run(self) -> int:
        """Start every node, supervise them until a stop; return the exit status."""
        wake_r, wake_w = os.pipe()
        os.set_blocking(wake_r, False)
        os.set_blocking(wake_w, False)
        previous = {}
        handled = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        old_wakeup = signal.set_wakeup_fd(wake_w)
        for signum in handled:
            previous[signum] = signal.signal(signum, self._on_signal)
        self._selector.register(wake_r, selectors.EVENT_READ, None)
        try:
            return self._supervise()
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            signal.set_wakeup_fd(old_wakeup)
            self._selector.close()
            os.close(wake_r)
            os.close(wake_w)

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self._signals.append(signum)

    def _supervise(self) -> int:
        if not self._start_all():
            self._stop('a node could not be started')
            return 2
        status = 0
        stage = 0  # 0 running, 1 SIGINT sent, 2 SIGTERM sent, 3 SIGKILL sent
        deadline = float('inf')
        seen_signals = 0
        while True:
            self._pump(min(_POLL, max(0.0, deadline - time.monotonic())))
            for child in self._reap():
                what = describe_exit(child.code)
                if stage:
                    self.log(f'{child.launch.name} stopped ({what})')
                elif child.launch.required:
                    self.log(f'required {child.launch.describe()} exited ({what}): '
                             f'stopping the graph')
                    status = 1
                else:
                    self.log(f'{child.launch.name} exited ({what}); it is not required, the '
                             f'graph keeps running')
            running = [c for c in self.children if c.code is None]
            if not running:
                break
            new_signals = self._signals[seen_signals:]
            seen_signals = len(self._signals)
            if stage == 0 and (status or new_signals):
                if new_signals:
                    self.log(f'{signal.Signals(new_signals[0]).name} received: stopping '
                             f'{len(running)} nodes')
                stage, deadline = self._escalate(1, running)
                continue
            if stage and (new_signals or time.monotonic() >= deadline) and stage < 3:
                if not new_signals:
                    names = ', '.join(c.launch.name for c in running)
                    wait = (self.shutdown.sigint_timeout if stage == 1
                            else self.shutdown.sigterm_timeout)
                    self.log(f'still running {wait:g} s after '
                             f'{"SIGINT" if stage == 1 else "SIGTERM"}: {names}')
                stage, deadline = self._escalate(stage + 1, running)
        self._drain_all()
        if status:
            self.log('graph stopped after a required node exited')
        return status

    def _escalate(self, stage: int, running: list[_Child]) -> tuple[int, float]:
        sig = {1: signal.SIGINT, 2: signal.SIGTERM, 3: signal.SIGKILL}[stage]
        for child in running:
            self._signal(child, sig)
        if stage == 1:
            return stage, time.monotonic() + self.shutdown.sigint_timeout
        if stage == 2:
            self.log('sending SIGTERM to ' + ', '.join(c.launch.name for c in running))
            return stage, time.monotonic() + self.shutdown.sigterm_timeout
        self.log('sending SIGKILL to ' + ', '.join(c.launch.name for c in running))
        return stage, float('inf')

    @staticmethod
    def _signal(child: _Child, sig: int) -> None:
        try:
            os.killpg(child.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            try:
                child.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    # -------------------------------------------------------------------- children
    def _start_all(self) -> bool:
        if any(launch.rt_priority for launch in self.launches) and lowest_fifo():
            # A normal process that real-time nodes starve gets the CPU back from the kernel's
            # fair server, above them all, for up to 50 ms at once (flapping_flight/realtime.py).
            self.log(f'launcher at SCHED_FIFO {LOWEST_FIFO}, below its real-time nodes; the '
                     f'nodes start on normal scheduling and take their own priority')
        for launch in self.launches:
            cmd = launch.command(self.executables[launch.name])
            try:
                proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, env=self.env, process_group=0,
                                        preexec_fn=child_preexec(launch.nice, launch.rt_priority),
                                        close_fds=True)
            except OSError as exc:
                self.log(f'cannot start {launch.name} ({cmd[0]}): {exc}')
                return False
            child = _Child(launch, proc)
            for pipe, stream in ((proc.stdout, self.out), (proc.stderr, self.err)):
                fd = pipe.fileno()
                os.set_blocking(fd, False)
                child.buffers[fd] = bytearray()
                child.streams[fd] = stream
                self._selector.register(fd, selectors.EVENT_READ, child)
            self.children.append(child)
            what = launch.name if isinstance(launch, NodeLaunch) else launch.describe()
            nice = f', nice {launch.nice}' if launch.nice else ''
            if launch.rt_priority:
                nice = f', SCHED_FIFO {launch.rt_priority}' if _is_fifo(proc.pid) else (
                    f'; SCHED_FIFO {launch.rt_priority} refused, normal scheduling')
            self.log(f'started {what} (pid {proc.pid}{nice}): {shlex.join(cmd)}')
        return True

    def _pump(self, timeout: float) -> None:
        """Wait up to `timeout` for output or a signal; forward complete lines."""
        for key, _ in self._selector.select(timeout):
            if key.data is None:
                try:
                    while os.read(key.fd, 512):
                        pass
                except BlockingIOError:
                    pass
                continue
            self._read(key.data, key.fd)

    def _read(self, child: _Child, fd: int) -> bool:
        """Read what `fd` has; forward complete lines; return False at end of file."""
        try:
            data = os.read(fd, 65536)
        except BlockingIOError:
            return True
        buf = child.buffers[fd]
        if not data:
            if buf:
                self._emit(child, fd, bytes(buf))
                buf.clear()
            self._selector.unregister(fd)
            os.close(fd)
            del child.buffers[fd]
            return False
        buf += data
        while True:
            end = buf.find(b'\n')
            if end < 0:
                break
            self._emit(child, fd, bytes(buf[:end]))
            del buf[:end + 1]
        return True

    def _emit(self, child: _Child, fd: int, line: bytes) -> None:
        stream = child.streams[fd]
        text = line.decode('utf-8', errors='replace').rstrip('\r')
        try:
            stream.write(f'[{child.launch.prefix(text)}] {text}\n')
            stream.flush()
        except (BrokenPipeError, ValueError):
            pass  # our own output went away (a closed pager): keep supervising the graph

    def _reap(self) -> list[_Child]:
        """Return the children that exited since the last call (their output drained)."""
        done = []
        for child in self.children:
            if child.code is None and child.proc.poll() is not None:
                self._drain(child)
                child.code = child.proc.returncode
                done.append(child)
        return done

    def _drain(self, child: _Child) -> None:
        """Forward a dead child's remaining output (bounded: a grandchild may hold a pipe)."""
        end = time.monotonic() + _DRAIN
        while child.buffers and time.monotonic() < end:
            for fd in list(child.buffers):
                try:
                    while self._read(child, fd):
                        ready = selectors.DefaultSelector()
                        ready.register(fd, selectors.EVENT_READ)
                        hit = ready.select(max(0.0, end - time.monotonic()))
                        ready.close()
                        if not hit:
                            break
                except OSError:
                    break
        for fd in list(child.buffers):
            if child.buffers[fd]:
                self._emit(child, fd, bytes(child.buffers[fd]))
            self._selector.unregister(fd)
            os.close(fd)
            del child.buffers[fd]

    def _drain_all(self) -> None:
        for child in self.children:
            if child.buffers:
                self._drain(child)

    def _stop(self, reason: str) -> None:
        """Stop the children already started (start failure): the full escalation."""
        running = [c for c in self.children if c.proc.poll() is None]
        if not running:
            return
        self.log(f'{reason}: stopping {", ".join(c.launch.name for c in running)}')
        for sig, wait in ((signal.SIGINT, self.shutdown.sigint_timeout),
                          (signal.SIGTERM, self.shutdown.sigterm_timeout),
                          (signal.SIGKILL, None)):
            for child in running:
                self._signal(child, sig)
            end = time.monotonic() + (wait if wait is not None else _DRAIN)
            while time.monotonic() < end and any(c.proc.poll() is None for c in running):
                self._pump(_POLL)
            running = [c for c in running if c.proc.poll() is None]
            if not running:
                break
        for child in self.children:
            child.proc.wait()
            self._drain(child)


# ------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the ``launch`` options."""
    parser.add_argument('graph', help='graph name (sim, hardware: params/graph_<name>.yaml) or '
                        'the path of a graph description')
    parser.add_argument('--domain-id', type=int, default=None, metavar='N',
                        help='ROS_DOMAIN_ID of every node (default: inherited)')
    parser.add_argument('--record', action='store_true',
                        help='also start the recorder (nodes with enabled_by: record)')
    parser.add_argument('--bag', default=None, metavar='PATH',
                        help='bag path for the recorder (implies --record; default: '
                        'params/recorder.yaml naming)')
    parser.add_argument('--mode', choices=('lockstep', 'realtime'), default=None,
                        help='sim_node mode (default: params/sim.yaml)')
    parser.add_argument('--seed', type=int, default=None, metavar='N', help='seed of the run')
    parser.add_argument('--set', dest='sets', action='append', default=[],
                        metavar='NODE.KEY=VALUE', help='override a node parameter (repeatable)')
    parser.add_argument('--remap', dest='remaps', action='append', default=[],
                        metavar='NODE:FROM:=TO', help='remap a topic of one node (repeatable)')
    parser.add_argument('--only', nargs='+', default=[], metavar='NODE',
                        help='start only these nodes of the graph')
    parser.add_argument('--separate', action='store_true',
                        help="every node in its own process (ignore the graph's process groups)")
    parser.add_argument('--dry-run', action='store_true',
                        help='print the command lines and exit')


def run(args: argparse.Namespace) -> int:
    """Run ``flapping-flight launch``; return the exit status."""
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        sys.stderr.write(f'--domain-id {args.domain_id}: expected 0..232 (DDS domain ids)\n')
        return 2
    options = LaunchOptions(record=args.record, bag=args.bag, mode=args.mode, seed=args.seed,
                            sets=tuple(args.sets), remaps=tuple(args.remaps),
                            only=tuple(args.only), domain_id=args.domain_id,
                            separate=args.separate)
    try:
        graph = load_graph(args.graph)
        launches = processes(plan(graph, options), options.separate)
    except (GraphError, ConfigError) as exc:
        sys.stderr.write(f'flapping-flight launch: {exc}\n')
        return 2
    dirs = executable_dirs()
    executables = resolve_executables(launches, dirs)
    missing = [launch for launch in launches if executables[launch.name] is None]
    env = dict(os.environ)
    if args.domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(args.domain_id)
    if args.dry_run:
        prefix = f'ROS_DOMAIN_ID={args.domain_id} ' if args.domain_id is not None else ''
        rt_granted = any(launch.rt_priority for launch in launches) and rt_refusal() is None
        for launch in launches:
            nice = launch_prefix(launch, rt_granted)
            sys.stdout.write(prefix + (nice + ' ' if nice else '') + shlex.join(launch.command(
                executables[launch.name] or launch.executable)) + '\n')
    for launch in missing:
        sys.stderr.write(
            f'flapping-flight launch: executable {launch.executable!r} of {launch.describe()} '
            f'(graph {graph.source}) is not installed; looked in: '
            f'{", ".join(str(d) for d in dirs)}. Start a subset with --only.\n')
    if missing:
        return 2
    if args.dry_run:
        return 0
    if sys.stderr.isatty() and 'RCUTILS_COLORIZED_OUTPUT' not in env:
        env['RCUTILS_COLORIZED_OUTPUT'] = '1'
    for warning in realtime_warnings(launches):
        sys.stderr.write(f'[launch] warning: {warning}\n')
    launcher = Launcher(launches, executables, graph.shutdown, env=env)
    return launcher.run()


def launch_description(graph: str) -> Any:
    """Return the ``ros2 launch`` description of a graph (the launch files' whole body).

    The declared arguments are `LAUNCH_ARGUMENTS`; an OpaqueFunction maps `launch_nodes` onto
    ``launch_ros.actions.Node`` at launch time, a required node's exit shutting the launch down.
    ``launch`` and ``launch_ros`` are imported here: they exist only on a full ROS 2 install.
    """
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
    from launch_ros.actions import Node

    def nodes(context: Any, *args: Any, **kwargs: Any) -> list[Any]:
        values = {name: context.launch_configurations.get(name, default)
                  for name, (default, _) in LAUNCH_ARGUMENTS.items()}
        actions = []
        for kw in launch_nodes(graph, values):
            if kw.pop('required'):
                label = kw.get('name') or kw['exec_name']
                kw['on_exit'] = Shutdown(reason=f'required node {label} exited')
            actions.append(Node(**kw))
        return actions

    arguments = [DeclareLaunchArgument(name, default_value=default, description=text)
                 for name, (default, text) in LAUNCH_ARGUMENTS.items()]
    return LaunchDescription(arguments + [OpaqueFunction(function=nodes)])
