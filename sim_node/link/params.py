"""Loading the link's settings from params/hardware.yaml (and the command scale from sim.yaml).

This module owns the path from the parameter files to the link's config dataclasses, for the
emulator command, the tests and the offline tools (the bridge node declares the same keys as
ROS parameters). It imports no rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass
import os
from typing import Any, Mapping

from flapping_flight.config import build, ConfigError, load_params, resolve
from sim_node.link.bridge import BridgeLinkConfig
from sim_node.link.emulator import EmulatorConfig
from sim_node.link.firmware import FirmwareConfig
from sim_node.link.protocol import CommandScale, LinkConfig
from sim_node.link.transport import LinkUrlError, parse_url

HARDWARE = 'hardware'
SIM = 'sim'
BRIDGE_NODE = 'hardware_bridge_node'
EMULATOR_NODE = 'robot_emulator'


@dataclass(frozen=True, slots=True)
class EmulatorParams:
    """Everything the robot emulator needs besides the plant."""

    link: LinkConfig
    firmware: FirmwareConfig
    emulator: EmulatorConfig
    scale: CommandScale


@dataclass(frozen=True, slots=True)
class BridgeParams:
    """Everything the bridge's link layer needs."""

    link: LinkConfig
    bridge: BridgeLinkConfig
    scale: CommandScale


def load_command_scale(name: str | os.PathLike = SIM) -> CommandScale:
    """Return the wire command scale derived from ``sim.command`` of the sim parameter file."""
    source = str(resolve(name))
    params = load_params(name)
    try:
        bounds = params['sim']['command']
        return CommandScale.from_bounds(bounds['lower'], bounds['upper'])
    except (KeyError, TypeError) as exc:
        raise ConfigError(source, 'sim.command', 'expected lower and upper lists') from exc
    except ValueError as exc:
        raise ConfigError(source, 'sim.command', str(exc)) from exc


def _section(params: dict, source: str, key: str) -> dict:
    if key not in params:
        raise ConfigError(source, key, 'missing')
    return params[key]


def _override(params: dict, overrides: Mapping[str, Any] | None, source: str) -> dict:
    """Return params with dotted ``section.key`` values replaced (command-line options)."""
    if not overrides:
        return params
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in params.items()}
    for dotted, value in overrides.items():
        section, _, key = dotted.partition('.')
        if not key or not isinstance(out.get(section), dict) or key not in out[section]:
            raise ConfigError(source, dotted, 'override of a key the file does not have')
        out[section][key] = value
    return out


def _check_url(url: str, source: str, key: str, schemes: tuple[str, ...]) -> None:
    try:
        scheme = parse_url(url).scheme
    except LinkUrlError as exc:
        raise ConfigError(source, key, str(exc)) from exc
    if scheme not in schemes:
        raise ConfigError(source, key, f'expected a {"/".join(schemes)} url, got {url!r}')


def load_emulator_params(hardware: str | os.PathLike = HARDWARE,
                         sim: str | os.PathLike = SIM,
                         overrides: Mapping[str, Any] | None = None) -> EmulatorParams:
    """Return the emulator's settings; raise `ConfigError` naming the file and key.

    `overrides` maps dotted keys (``'emulator.url'``, ``'firmware.watchdog_timeout'``) to
    values that replace the file's before validation.
    """
    source = str(resolve(hardware))
    params = _override(load_params(hardware, EMULATOR_NODE), overrides, source)
    unknown = sorted(set(params) - {'link', 'firmware', 'emulator'})
    if unknown:
        raise ConfigError(source, unknown[0], 'unknown section for robot_emulator')
    out = EmulatorParams(
        link=build(LinkConfig, _section(params, source, 'link'), source, 'link.'),
        firmware=build(FirmwareConfig, _section(params, source, 'firmware'), source,
                       'firmware.'),
        emulator=build(EmulatorConfig, _section(params, source, 'emulator'), source,
                       'emulator.'),
        scale=load_command_scale(sim))
    _check_url(out.emulator.url, source, 'emulator.url', ('udpin', 'serial', 'pty'))
    return out


def load_bridge_params(hardware: str | os.PathLike = HARDWARE,
                       sim: str | os.PathLike = SIM,
                       overrides: Mapping[str, Any] | None = None) -> BridgeParams:
    """Return the bridge link settings; raise `ConfigError` naming the file and key.

    `overrides` maps dotted keys (``'bridge.url'``) to values that replace the file's.
    """
    source = str(resolve(hardware))
    params = _override(load_params(hardware, BRIDGE_NODE), overrides, source)
    unknown = sorted(set(params) - {'link', 'bridge'})
    if unknown:
        raise ConfigError(source, unknown[0], 'unknown section for hardware_bridge_node')
    out = BridgeParams(
        link=build(LinkConfig, _section(params, source, 'link'), source, 'link.'),
        bridge=build(BridgeLinkConfig, _section(params, source, 'bridge'), source, 'bridge.'),
        scale=load_command_scale(sim))
    _check_url(out.bridge.url, source, 'bridge.url', ('udp', 'serial'))
    return out
