"""Load `params/*.yaml` (ROS 2 parameter-file form) into validated, frozen dataclasses.

This module owns the only path from a parameter file to numbers in code. It is ROS-free: the
nodes pass the same files to rclpy, and offline tools, tests and training read them here.

A parameter file holds ``<node name or /**>: {ros__parameters: {...}}``. `load_params` merges the
``/**`` section with the named node's section. `build` turns a nested mapping into a frozen
dataclass, checking every key: unknown keys, missing keys, wrong types and values outside a
field's ``min``/``max`` metadata raise `ConfigError` naming the file and the dotted key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from pathlib import Path
import sys
import types
import typing
from typing import Any, Mapping

import yaml

PACKAGE = 'flapping_flight'
ENV_PARAMS_DIR = 'FLAPPING_FLIGHT_PARAMS'


class ConfigError(ValueError):
    """A parameter file or value is malformed; the message names the file and the key."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        super().__init__(f'{source}: key {key!r}: {problem}')


def params_dir() -> Path:
    """Return the folder holding the parameter files.

    Order: ``$FLAPPING_FLIGHT_PARAMS``; the source tree (``<repo>/params``, also used by an
    editable install); ``<sys.prefix>/share/flapping_flight/params``; the ament index.
    """
    env = os.environ.get(ENV_PARAMS_DIR)
    if env:
        return Path(env)
    source = Path(__file__).resolve().parent.parent / 'params'
    if (source / 'vehicle.yaml').is_file():
        return source
    installed = Path(sys.prefix) / 'share' / PACKAGE / 'params'
    if installed.is_dir():
        return installed
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(PACKAGE)) / 'params'
    except Exception as exc:  # noqa: BLE001 - any failure means the same thing here
        raise FileNotFoundError(
            f'cannot find the {PACKAGE} params folder; set ${ENV_PARAMS_DIR}') from exc


def resolve(name: str | os.PathLike) -> Path:
    """Return the path of a parameter file given as a path or a bare name in `params_dir`."""
    path = Path(name)
    if path.is_file():
        return path
    candidate = params_dir() / path
    if candidate.suffix == '':
        candidate = candidate.with_suffix('.yaml')
    if not candidate.is_file():
        raise FileNotFoundError(f'parameter file not found: {name} (looked in {params_dir()})')
    return candidate


def load_params(name: str | os.PathLike, node: str | None = None) -> dict[str, Any]:
    """Read one parameter file and return its merged ``ros__parameters`` mapping.

    Parameters
    ----------
    name
        A path, or a file name inside `params_dir` (the ``.yaml`` suffix may be left out).
    node
        Node whose section is merged over ``/**``; ``None`` merges every section in file order.

    Raises
    ------
    ConfigError
        When the file is not valid YAML or not in ROS parameter-file form.

    """
    path = resolve(name)
    source = str(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(source, '<file>', f'not valid YAML: {exc}') from exc
    if not isinstance(doc, dict) or not doc:
        raise ConfigError(source, '<file>', 'expected a mapping of node names to ros__parameters')
    merged: dict[str, Any] = {}
    for section, body in doc.items():
        if node is not None and section not in ('/**', node, f'/{node}'):
            continue
        if not isinstance(body, dict) or 'ros__parameters' not in body:
            raise ConfigError(source, str(section), 'expected a mapping with ros__parameters')
        params = body['ros__parameters']
        if not isinstance(params, dict):
            raise ConfigError(source, f'{section}.ros__parameters', 'expected a mapping')
        _deep_merge(merged, params)
    return merged


def _deep_merge(into: dict[str, Any], new: Mapping[str, Any]) -> None:
    for key, value in new.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            _deep_merge(into[key], value)
        else:
            into[key] = value


def flatten(mapping: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
    """Flatten nested mappings to dotted keys, the form ROS 2 parameters take."""
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        dotted = f'{prefix}{key}'
        if isinstance(value, Mapping):
            out.update(flatten(value, dotted + '.'))
        else:
            out[dotted] = value
    return out


def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    """Invert `flatten`."""
    out: dict[str, Any] = {}
    for dotted, value in flat.items():
        node = out
        parts = dotted.split('.')
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


def params_hash(*names: str | os.PathLike) -> str:
    """Return a short sha256 over the given parameter files' bytes (for weights metadata)."""
    digest = hashlib.sha256()
    for name in names:
        path = resolve(name)
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


T = typing.TypeVar('T')


def build(cls: type[T], mapping: Any, source: str, prefix: str = '') -> T:
    """Build the frozen dataclass `cls` from a nested mapping, validating every key.

    Field types understood: float, int, bool, str, tuples of those (fixed length or
    ``tuple[float, ...]``), nested dataclasses, and ``X | None``. A field with a default may be
    left out. Field metadata ``min``/``max`` bound a number (inclusive); ``choices`` limits a str.
    """
    if not isinstance(mapping, Mapping):
        raise ConfigError(source, prefix.rstrip('.') or '<root>', 'expected a mapping')
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in mapping:
        if not isinstance(name, str):
            raise ConfigError(source, f'{prefix}{name}', 'key is not a string (YAML reads '
                              'unquoted on/off/yes/no as booleans and digits as numbers)')
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise ConfigError(source, prefix + unknown[0],
                          f'unknown key (expected one of: {", ".join(sorted(fields))})')
    values = {}
    for name, field in fields.items():
        key = prefix + name
        if name not in mapping:
            if (field.default is dataclasses.MISSING
                    and field.default_factory is dataclasses.MISSING):
                raise ConfigError(source, key, 'missing')
            continue
        values[name] = _convert(hints[name], mapping[name], source, key, field.metadata)
    return cls(**values)


def _convert(hint: Any, value: Any, source: str, key: str, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, source, key, meta)
    if dataclasses.is_dataclass(hint):
        return build(hint, value, source, key + '.')
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(source, key, f'expected a list, got {value!r}')
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        if len(args) != len(value):
            raise ConfigError(source, key, f'expected {len(args)} values, got {len(value)}')
        return tuple(_convert(a, v, source, f'{key}[{i}]', meta)
                     for i, (a, v) in enumerate(zip(args, value)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(source, key, f'expected a number, got {value!r}')
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(source, key, f'expected a finite number, got {value!r}')
        _check_range(value, source, key, meta)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, key, f'expected an integer, got {value!r}')
        _check_range(value, source, key, meta)
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, key, f'expected true or false, got {value!r}')
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(source, key, f'expected a string, got {value!r}')
        choices = meta.get('choices')
        if choices and value not in choices:
            raise ConfigError(source, key, f'expected one of {list(choices)}, got {value!r}')
        return value
    raise TypeError(f'unsupported config field type {hint!r} at {key}')


def _check_range(value: float, source: str, key: str, meta: Mapping[str, Any]) -> None:
    lo, hi = meta.get('min'), meta.get('max')
    if lo is not None and value < lo:
        raise ConfigError(source, key, f'expected >= {lo}, got {value}')
    if hi is not None and value > hi:
        raise ConfigError(source, key, f'expected <= {hi}, got {value}')


def spec(unit: str = '', doc: str = '', lo: float | None = None, hi: float | None = None,
         choices: tuple[str, ...] | None = None, **kwargs: Any) -> Any:
    """Declare a config field with its unit, description and valid range."""
    meta = {'unit': unit, 'doc': doc, 'min': lo, 'max': hi, 'choices': choices}
    return dataclasses.field(metadata=meta, **kwargs)
