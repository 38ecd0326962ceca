"""ROS-free parts of the bag player: its config, the topic plan, and the playback clock.

`PlaybackClock` maps bag log time to wall time: with rate r and start offset s, the message
logged at t is due ``(t - (t0 + s)) / r`` wall seconds after playback starts, where t0 is the
bag's first log time; /clock carries the bag time of "now". `plan_topics` picks the topics to
play (selection, service events and a recorded /clock left out, remapping) and the publisher QoS
adapted from the recorded offers as rosbag2's player does. `spread_ties` spreads messages that
share one log time over the time to the next one. No rclpy, no clock reads.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import re
from typing import Any, Iterable, Iterator, Mapping, Sequence

from flapping_flight.config import spec

from .qos import QosOffer
from .reader import TopicInfo

CLOCK_TOPIC_NAME = '/clock'
#: Longest bag time [ns] over which `spread_ties` spreads one group of equal log times (five
#: 2 ms /clock steps of a lockstep recording; longer gaps are silences, not a clock step).
TIE_SPREAD_MAX_NS = 10_000_000


@dataclass(frozen=True, slots=True)
class PlayerConfig:
    """params/recorder.yaml ``player``: playback defaults (the command line overrides them)."""

    schema_version: int = spec(lo=1, hi=1, doc='layout version of this section')
    rate: float = spec(unit='-', lo=1e-3, doc='playback speed factor (1 = recorded timing)')
    start_offset: float = spec(unit='s', lo=0.0, doc='skip this much bag time at the start')
    publish_clock: bool = spec(doc='publish /clock with the bag time')
    clock_rate: float = spec(unit='Hz', lo=1.0, doc='/clock publication rate (wall)')
    qos_depth: int = spec(unit='messages', lo=1, doc='keep-last depth of each publisher')
    start_delay: float = spec(unit='s', lo=0.0,
                              doc='wall wait after creating publishers, for discovery')
    subscriber_wait: float = spec(unit='s', lo=0.0,
                                  doc='then wait up to this long for every publisher to have a '
                                      'subscriber (a loaded machine discovers slowly)')
    ack_wait: float = spec(unit='s', lo=0.0,
                           doc='at the end, wait up to this long for the reliable subscribers '
                               'to acknowledge the last messages before the publishers go')
    max_lag: float = spec(unit='s', lo=0.0,
                          doc='a message this much later than due (the player stalled) slips '
                              'the playback instead of a catch-up burst (`PlaybackClock.pace`)')


@dataclass(frozen=True, slots=True)
class PlannedTopic:
    """One topic to play: recorded name, name to publish on, type, publisher QoS request."""

    source: str
    target: str
    type_name: str
    reliability: str
    durability: str


def adapt_publisher(offers: Sequence[QosOffer]) -> tuple[str, str]:
    """Return (reliability, durability) for a publisher that matches the recorded offers.

    Reliable unless a recorded publisher was best effort; transient local only if all were
    (rosbag2 ``Rosbag2QoS::adapt_offer_to_recorded_offers``). No offers: reliable, volatile.
    """
    if not offers:
        return 'reliable', 'volatile'
    reliable = all(o.reliability != 'best_effort' for o in offers)
    latched = all(o.durability == 'transient_local' for o in offers)
    return ('reliable' if reliable else 'best_effort',
            'transient_local' if latched else 'volatile')


def parse_remaps(items: Sequence[str]) -> dict[str, str]:
    """Parse ``old:=new`` items; raise ValueError naming a malformed one."""
    out = {}
    for item in items:
        old, sep, new = item.partition(':=')
        if not sep or not old or not new:
            raise ValueError(f'remap {item!r}: expected OLD:=NEW')
        out[old] = new
    return out


def plan_topics(topics: Mapping[str, TopicInfo], selected: Sequence[str] | None,
                exclude: str | None, remaps: Mapping[str, str],
                publish_clock: bool) -> tuple[list[PlannedTopic], list[str]]:
    """Return (topics to play, reasons for those left out).

    Raises
    ------
    ValueError
        When a selected or remapped topic is not in the bag (the message names it).

    """
    for name in list(selected or ()) + list(remaps):
        if name not in topics:
            raise ValueError(f'topic {name!r} is not in the bag (topics: '
                             f'{", ".join(sorted(topics))})')
    pattern = re.compile(exclude) if exclude else None
    plan, skipped = [], []
    for name, info in topics.items():
        if selected and name not in selected:
            continue
        if pattern is not None and pattern.search(name):
            skipped.append(f'{name}: excluded')
            continue
        if info.is_service_event:
            skipped.append(f'{name}: service event channel (not replayed)')
            continue
        target = remaps.get(name, name)
        if publish_clock and target == CLOCK_TOPIC_NAME:
            skipped.append(f'{name}: the player publishes /clock itself')
            continue
        if not info.type_name:
            skipped.append(f'{name}: no type in the bag')
            continue
        reliability, durability = adapt_publisher(info.offered_qos)
        plan.append(PlannedTopic(name, target, info.type_name, reliability, durability))
    return plan, skipped


class PlaybackClock:
    """Map between bag log time [ns] and wall time [s] for one playback.

    `pace` lets the playback slip after a stall of the player (its process, or the whole
    machine, held): the bag time pauses for as long as the player was late, and the messages
    after keep their recorded spacing. Catching up instead publishes every message that came
    due during the stall at once, and that burst overruns keep-last subscribers (the sensor QoS
    keeps 10). Under injected 20-120 ms stalls of one or both CPUs every replay into fusion
    nodes with such queues lost samples, even at 0.08x; with this slip and 2000-deep queues
    none did (test_bag_replay_fusion.py). ``slips`` and ``slipped_s`` count the slips.
    """

    def __init__(self, bag_start_ns: int, start_offset_s: float, rate: float,
                 wall_start_s: float, max_lag: float = math.inf) -> None:
        if rate <= 0:
            raise ValueError(f'rate must be > 0, got {rate}')
        self.origin_ns = bag_start_ns + int(round(start_offset_s * 1e9))
        self.rate = rate
        self.wall_start_s = wall_start_s
        self.max_lag = max_lag
        self.slips = 0
        self.slipped_s = 0.0

    def pace(self, due: float, now: float) -> float:
        """Return the wall time [s] a message due at `due` goes, it being `now` (wall [s]).

        More than ``max_lag`` late, the playback slips by the lag: the message is due now, and
        so is the bag time `bag_time_ns` gives for now.
        """
        lag = now - due
        if lag <= self.max_lag:
            return due
        self.wall_start_s += lag
        self.slips += 1
        self.slipped_s += lag
        return now

    def due_wall(self, log_time_ns: int) -> float:
        """Return the wall time [s] at which a message logged at `log_time_ns` is published."""
        return self.wall_start_s + (log_time_ns - self.origin_ns) * 1e-9 / self.rate

    def bag_time_ns(self, wall_s: float) -> int:
        """Return the bag time [ns] that playback has reached at wall time `wall_s`."""
        return self.origin_ns + int(round((wall_s - self.wall_start_s) * self.rate * 1e9))


def spread_ties(messages: Iterable[Any], max_spread_ns: int = TIE_SPREAD_MAX_NS
                ) -> Iterator[tuple[Any, int]]:
    """Yield (message, play time [ns]) for log-time ordered messages (``.log_time_ns``).

    A recorder on sim time logs every message it takes during one /clock step with that step's
    time, and after a stall (the time source keeps only the newest /clock) the whole backlog of
    its queues at once: groups of tens of messages with one log time. Published at one instant,
    such a group overruns keep-last subscribers (the sensor QoS keeps 10) and loses samples on
    every replay. So the k-th of the n messages logged at t is played at
    ``t + k * min(t_next - t, max_spread_ns) / n``, t_next the next log time: the recorded order
    is kept and no message is played after the next one's log time. The last group is not
    spread; messages with distinct log times keep them. A backlog of a long stall still plays
    faster than it was produced (a sim-time bag of a loaded machine had 184 messages, 67 ms of
    samples, at one time and the next 2 ms later); a bag logged in wall time has no such groups.
    """
    group: list[Any] = []
    for msg in messages:
        if group and msg.log_time_ns != group[0].log_time_ns:
            t = group[0].log_time_ns
            step = min(msg.log_time_ns - t, max_spread_ns) / len(group)
            for k, m in enumerate(group):
                yield m, t + int(k * step)
            group = []
        group.append(msg)
    for m in group:
        yield m, m.log_time_ns
