"""ROS 2 parameters from the config dataclasses: declare, build, validate updates.

A node declares every leaf field of its config dataclasses as a parameter (type, description with
unit, range from the field's `spec`), with the values of the project's parameter files as
defaults; `--ros-args --params-file` and ``-p`` overrides apply on top. The declared values are
built back into the frozen dataclass through `flapping_flight.config.build`, so a bad value is
reported with its dotted key, and a runtime update that would not build is rejected with the
reason. ROS-facing, but no rclpy import at module level.
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from typing import Any, Callable

from flapping_flight.config import build, ConfigError, flatten, unflatten


class ParameterFileError(SystemExit):
    """A node was started with an invalid parameter; the message names the file and the key."""


def params_files_from_argv(argv: list[str] | None = None) -> list[str]:
    """Return the ``--params-file`` arguments given to this process (for error messages)."""
    argv = sys.argv if argv is None else argv
    return [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == '--params-file']


def _leaf_hints(cls: type, prefix: str = '') -> dict[str, tuple[Any, dict]]:
    """Map dotted field names of a (nested) dataclass to (type hint, metadata)."""
    out: dict[str, tuple[Any, dict]] = {}
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        hint = hints[field.name]
        origin = typing.get_origin(hint)
        if origin in (typing.Union, types.UnionType):
            hint = [a for a in typing.get_args(hint) if a is not type(None)][0]
        if dataclasses.is_dataclass(hint):
            out.update(_leaf_hints(hint, f'{prefix}{field.name}.'))
        else:
            out[f'{prefix}{field.name}'] = (hint, dict(field.metadata))
    return out


def _descriptor(name: str, hint: Any, meta: dict) -> Any:
    from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                    ParameterType)
    desc = ParameterDescriptor(name=name)
    doc = meta.get('doc') or ''
    unit = meta.get('unit') or ''
    desc.description = f'{doc} [{unit}]' if unit else doc
    origin = typing.get_origin(hint)
    if origin is tuple:
        elem = typing.get_args(hint)[0]
        desc.type = {float: ParameterType.PARAMETER_DOUBLE_ARRAY,
                     int: ParameterType.PARAMETER_INTEGER_ARRAY,
                     bool: ParameterType.PARAMETER_BOOL_ARRAY,
                     str: ParameterType.PARAMETER_STRING_ARRAY}[elem]
    else:
        desc.type = {float: ParameterType.PARAMETER_DOUBLE, int: ParameterType.PARAMETER_INTEGER,
                     bool: ParameterType.PARAMETER_BOOL,
                     str: ParameterType.PARAMETER_STRING}[hint]
    lo, hi = meta.get('min'), meta.get('max')
    if origin is not tuple and hint in (float, int) and (lo is not None or hi is not None):
        big = 1e300 if hint is float else 2 ** 62
        lo = -big if lo is None else lo
        hi = big if hi is None else hi
        if hint is float:
            desc.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                            to_value=float(hi), step=0.0)]
        else:
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
    if meta.get('choices'):
        desc.additional_constraints = 'one of: ' + ', '.join(meta['choices'])
    return desc


def _to_param_value(value: Any) -> Any:
    if isinstance(value, tuple):
        return list(value)
    return value


class ConfigParameters:
    """The parameters of one config section (`prefix`) of a node, backed by a dataclass.

    Parameters
    ----------
    node
        The rclpy node.
    prefix
        The section name (``'sim'``, ``'controller'``...); parameters are ``prefix.field...``.
    cls
        The frozen config dataclass.
    defaults
        The section's mapping from the project's parameter file (nested), the declared defaults.
    on_change
        Called with the new config after a runtime update was accepted.

    """

    def __init__(self, node: Any, prefix: str, cls: type, defaults: dict,
                 on_change: Callable[[Any], None] | None = None) -> None:
        self.node = node
        self.prefix = prefix
        self.cls = cls
        self.on_change = on_change
        self._leaves = _leaf_hints(cls)
        flat_defaults = flatten(defaults)
        source = ', '.join(params_files_from_argv()) or 'the node parameters'
        for name, (hint, meta) in self._leaves.items():
            full = f'{prefix}.{name}'
            if name not in flat_defaults:
                raise ParameterFileError(f'{node.get_name()}: no default for parameter {full!r} '
                                         f'in the project parameter files')
            try:
                node.declare_parameter(full, _to_param_value(flat_defaults[name]),
                                       _descriptor(full, hint, meta))
            except Exception as exc:  # rclpy raises several types for a bad override
                raise ParameterFileError(
                    f'{node.get_name()}: invalid parameter {full!r} from {source}: {exc}'
                ) from exc
        try:
            self.value = self._build(self._current())
        except ConfigError as exc:
            raise ParameterFileError(f'{node.get_name()}: {exc}') from exc
        node.add_on_set_parameters_callback(self._on_set)

    def _current(self) -> dict[str, Any]:
        out = {}
        for name in self._leaves:
            value = self.node.get_parameter(f'{self.prefix}.{name}').value
            out[name] = tuple(value) if isinstance(value, (list, tuple)) or hasattr(
                value, 'tolist') else value
        return out

    def _build(self, flat: dict[str, Any]) -> Any:
        source = ', '.join(params_files_from_argv()) or f'parameters of {self.node.get_name()}'
        return build(self.cls, unflatten(flat), source, f'{self.prefix}.')

    def _on_set(self, params: list) -> Any:
        from rcl_interfaces.msg import SetParametersResult
        flat = self._current()
        touched = False
        for p in params:
            if p.name.startswith(self.prefix + '.') and p.name[len(self.prefix) + 1:] in flat:
                value = p.value
                flat[p.name[len(self.prefix) + 1:]] = (tuple(value) if isinstance(
                    value, (list, tuple)) or hasattr(value, 'tolist') else value)
                touched = True
        if not touched:
            return SetParametersResult(successful=True)
        try:
            new = self._build(flat)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.value = new
        if self.on_change is not None:
            self.on_change(new)
        return SetParametersResult(successful=True)
