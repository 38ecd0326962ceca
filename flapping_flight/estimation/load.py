"""Build the estimator configs from ``params/stack.yaml`` (plus the numbers that live elsewhere).

`MargConfig.wingbeat_frequency` is the vehicle's drive frequency (``vehicle.yaml``
``vehicle.drive.frequency``), both filters' `gravity` is ``sim.yaml`` ``sim.gravity`` and
`PositionConfig.accel_range` is the accelerometer full scale of the MARG section
(``marg.accel_range``); they are injected here so each number is written once. The node
shells, which hold their own section as ROS parameters, call `marg_config_from` /
`position_config_from` with that mapping and the injected numbers.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

from flapping_flight.config import build, ConfigError, load_params, resolve

from .marg import MargConfig
from .position_fusion import PositionConfig

STACK_FILE = 'stack'
VEHICLE_FILE = 'vehicle'
SIM_FILE = 'sim'
MARG_NODE = 'marg_fusion_node'
POSITION_NODE = 'position_fusion_node'
MARG_KEY = 'marg'
POSITION_KEY = 'position_fusion'

PathLike = str | os.PathLike


def _lookup(params: Mapping[str, Any], dotted: str, source: str) -> Any:
    node: Any = params
    for part in dotted.split('.'):
        if not isinstance(node, Mapping) or part not in node:
            raise ConfigError(source, dotted, 'missing')
        node = node[part]
    return node


def _inject(section: Any, key: str, extra: Mapping[str, Any], source: str) -> dict[str, Any]:
    if not isinstance(section, Mapping):
        raise ConfigError(source, key, 'expected a mapping')
    for name in extra:
        if name in section:
            raise ConfigError(source, f'{key}.{name}',
                              'must not be set here: it is read from its own parameter file')
    return {**section, **extra}


def marg_config_from(section: Mapping[str, Any], wingbeat_frequency: float, gravity: float,
                     source: str = MARG_NODE) -> MargConfig:
    """Build a `MargConfig` from the ``marg`` mapping plus the two injected numbers.

    Raises
    ------
    ConfigError
        On a missing, unknown, mistyped or out-of-range key, or an injected key set in section.

    """
    merged = _inject(section, MARG_KEY, {'wingbeat_frequency': wingbeat_frequency,
                                         'gravity': gravity}, source)
    return build(MargConfig, merged, source, MARG_KEY + '.')


def position_config_from(section: Mapping[str, Any], gravity: float, accel_range: float,
                         source: str = POSITION_NODE) -> PositionConfig:
    """Build a `PositionConfig` from the ``position_fusion`` mapping plus the injected numbers.

    Raises
    ------
    ConfigError
        On a missing, unknown, mistyped or out-of-range key, or an injected key set in section.

    """
    merged = _inject(section, POSITION_KEY, {'gravity': gravity, 'accel_range': accel_range},
                     source)
    return build(PositionConfig, merged, source, POSITION_KEY + '.')


def _section(path: PathLike | None, node: str, key: str) -> tuple[Any, str]:
    name = STACK_FILE if path is None else path
    source = str(resolve(name))
    params = load_params(name, node)
    if key not in params:
        raise ConfigError(source, f'{node}.ros__parameters.{key}', 'missing')
    return params[key], source


def load_gravity(sim: PathLike = SIM_FILE) -> float:
    """Return ``sim.gravity`` [m/s^2] from the sim parameter file."""
    return _lookup(load_params(sim), 'sim.gravity', str(resolve(sim)))


def load_wingbeat_frequency(vehicle: PathLike = VEHICLE_FILE) -> float:
    """Return ``vehicle.drive.frequency`` [Hz] from the vehicle parameter file."""
    return _lookup(load_params(vehicle), 'vehicle.drive.frequency', str(resolve(vehicle)))


def load_marg_config(path: PathLike | None = None, vehicle: PathLike = VEHICLE_FILE,
                     sim: PathLike = SIM_FILE) -> MargConfig:
    """Load the ``marg_fusion_node`` section of stack.yaml (or `path`) into a `MargConfig`.

    Raises
    ------
    ConfigError
        When the file or a key is malformed (the message names the file and key).

    """
    section, source = _section(path, MARG_NODE, MARG_KEY)
    return marg_config_from(section, load_wingbeat_frequency(vehicle), load_gravity(sim), source)


def load_position_config(path: PathLike | None = None,
                         sim: PathLike = SIM_FILE) -> PositionConfig:
    """Load the ``position_fusion_node`` section of stack.yaml (or `path`) into a config.

    Raises
    ------
    ConfigError
        When the file or a key is malformed (the message names the file and key).

    """
    section, source = _section(path, POSITION_NODE, POSITION_KEY)
    marg, marg_source = _section(path, MARG_NODE, MARG_KEY)
    accel_range = _lookup(marg, 'accel_range', marg_source + f' ({MARG_NODE}.{MARG_KEY})')
    return position_config_from(section, load_gravity(sim), accel_range, source)
