"""Offered-QoS profiles as rosbag2 stores them (MCAP_ROSBAG2.md section 3).

Owns the `QosOffer` value type, its Jazzy (metadata version 9) string-enum YAML form written by
our recorder, and a parser that accepts both that form and the pre-Jazzy integer enums of the
fixtures (including Foxy-era "infinite" durations). ROS-free; the recorder converts rclpy
profiles into `QosOffer` and the player converts back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import yaml

INFINITE_NS = 9223372036854775807  # RMW_DURATION_INFINITE [ns]
_FOXY_INFINITE = (2147483647, 4294967295)  # (sec, nsec) written by Foxy for "infinite"

HISTORY = ('system_default', 'keep_last', 'keep_all', 'unknown')
RELIABILITY = ('system_default', 'reliable', 'best_effort', 'unknown', 'best_available')
DURABILITY = ('system_default', 'transient_local', 'volatile', 'unknown', 'best_available')
LIVELINESS = ('system_default', 'automatic', 'manual_by_node', 'manual_by_topic', 'unknown',
              'best_available')


@dataclass(frozen=True, slots=True)
class QosOffer:
    """One publisher's offered QoS, policies as rmw short keys, durations in ns."""

    history: str = 'unknown'
    depth: int = 0
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline_ns: int = INFINITE_NS
    lifespan_ns: int = INFINITE_NS
    liveliness: str = 'automatic'
    liveliness_lease_duration_ns: int = INFINITE_NS
    avoid_ros_namespace_conventions: bool = False


def _duration_yaml(ns: int, indent: str) -> str:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return f'\n{indent}  sec: {sec}\n{indent}  nsec: {nsec}'


def offer_to_dict(offer: QosOffer) -> dict[str, Any]:
    """Return the v9 mapping of one offer (the form inside metadata version 9)."""
    def dur(ns: int) -> dict[str, int]:
        sec, nsec = divmod(int(ns), 1_000_000_000)
        return {'sec': sec, 'nsec': nsec}
    return {
        'history': offer.history, 'depth': int(offer.depth),
        'reliability': offer.reliability, 'durability': offer.durability,
        'deadline': dur(offer.deadline_ns), 'lifespan': dur(offer.lifespan_ns),
        'liveliness': offer.liveliness,
        'liveliness_lease_duration': dur(offer.liveliness_lease_duration_ns),
        'avoid_ros_namespace_conventions': bool(offer.avoid_ros_namespace_conventions),
    }


def offers_to_yaml(offers: Sequence[QosOffer]) -> str:
    """Return the channel-metadata string ``offered_qos_profiles`` in the Jazzy v9 form.

    An empty sequence gives ``''`` (default QoS at playback, as rosbag2 allows).
    """
    items = []
    for o in offers:
        items.append(
            f'- history: {o.history}\n  depth: {int(o.depth)}\n'
            f'  reliability: {o.reliability}\n  durability: {o.durability}\n'
            f'  deadline:{_duration_yaml(o.deadline_ns, "  ")}\n'
            f'  lifespan:{_duration_yaml(o.lifespan_ns, "  ")}\n'
            f'  liveliness: {o.liveliness}\n'
            f'  liveliness_lease_duration:{_duration_yaml(o.liveliness_lease_duration_ns, "  ")}\n'
            f'  avoid_ros_namespace_conventions: '
            f'{"true" if o.avoid_ros_namespace_conventions else "false"}')
    return '\n'.join(items)


def _policy(value: Any, names: tuple[str, ...], ints: dict[int, str], key: str) -> str:
    if isinstance(value, bool):
        raise ValueError(f'offered_qos_profiles: {key}: expected a name or integer, got {value!r}')
    if isinstance(value, int):
        if value not in ints:
            raise ValueError(f'offered_qos_profiles: {key}: unknown enum value {value}')
        return ints[value]
    text = str(value).strip().lower()
    if text not in names:
        raise ValueError(f'offered_qos_profiles: {key}: expected one of {names}, got {value!r}')
    return text


def _duration_ns(value: Any, key: str) -> int:
    if not isinstance(value, dict) or 'sec' not in value or 'nsec' not in value:
        raise ValueError(f'offered_qos_profiles: {key}: expected {{sec, nsec}}, got {value!r}')
    sec, nsec = int(value['sec']), int(value['nsec'])
    if (sec, nsec) == _FOXY_INFINITE:
        return INFINITE_NS
    return min(sec * 1_000_000_000 + nsec, INFINITE_NS)


# rmw enum integers (rmw/types.h), used by metadata version 8 and below.
_HISTORY_INTS = {0: 'system_default', 1: 'keep_last', 2: 'keep_all', 3: 'unknown'}
_RELIABILITY_INTS = {0: 'system_default', 1: 'reliable', 2: 'best_effort', 3: 'unknown',
                     4: 'best_available'}
_DURABILITY_INTS = {0: 'system_default', 1: 'transient_local', 2: 'volatile', 3: 'unknown',
                    4: 'best_available'}
_LIVELINESS_INTS = {0: 'system_default', 1: 'automatic', 2: 'manual_by_node',
                    3: 'manual_by_topic', 4: 'unknown', 5: 'best_available'}


def parse_offers(value: str | Sequence[dict] | None) -> list[QosOffer]:
    """Parse ``offered_qos_profiles`` (a YAML string or an already-loaded sequence).

    Accepts the v9 string enums and the v8 integer enums, per profile.

    Raises
    ------
    ValueError
        When the text is not YAML, not a sequence of mappings, or a policy is unknown.

    """
    if value is None or value == '':
        return []
    if isinstance(value, str):
        try:
            items = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise ValueError(f'offered_qos_profiles is not valid YAML: {exc}') from exc
    else:
        items = value
    if items is None:
        return []
    if not isinstance(items, list):
        raise ValueError(f'offered_qos_profiles: expected a sequence, got {type(items).__name__}')
    offers = []
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            raise ValueError(f'offered_qos_profiles[{i}]: expected a mapping, got {item!r}')
        offers.append(QosOffer(
            history=_policy(item.get('history', 'unknown'), HISTORY, _HISTORY_INTS, 'history'),
            depth=int(item.get('depth', 0)),
            reliability=_policy(item.get('reliability', 'reliable'), RELIABILITY,
                                _RELIABILITY_INTS, 'reliability'),
            durability=_policy(item.get('durability', 'volatile'), DURABILITY,
                               _DURABILITY_INTS, 'durability'),
            deadline_ns=_duration_ns(item.get('deadline', {'sec': 0, 'nsec': 0}), 'deadline'),
            lifespan_ns=_duration_ns(item.get('lifespan', {'sec': 0, 'nsec': 0}), 'lifespan'),
            liveliness=_policy(item.get('liveliness', 'automatic'), LIVELINESS,
                               _LIVELINESS_INTS, 'liveliness'),
            liveliness_lease_duration_ns=_duration_ns(
                item.get('liveliness_lease_duration', {'sec': 0, 'nsec': 0}),
                'liveliness_lease_duration'),
            avoid_ros_namespace_conventions=bool(
                item.get('avoid_ros_namespace_conventions', False)),
        ))
    return offers


def adapt_offers(offers: Sequence[QosOffer]) -> QosOffer:
    """Return one request compatible with every offer, as rosbag2's adapt_request_to_offers.

    Best effort when any publisher is best effort (a reliable subscription would not match it),
    else reliable; transient local only when every publisher offers it.
    """
    if not offers:
        return QosOffer(history='keep_last', depth=0)
    reliable = all(o.reliability == 'reliable' for o in offers)
    latched = all(o.durability == 'transient_local' for o in offers)
    return QosOffer(history='keep_last', depth=0,
                    reliability='reliable' if reliable else 'best_effort',
                    durability='transient_local' if latched else 'volatile')
