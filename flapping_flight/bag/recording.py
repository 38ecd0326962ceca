"""ROS-free parts of the recorder: its config, topic selection, bag naming, stamp-gap counting.

The rclpy shell (`flapping_flight.nodes.recorder_node`) discovers topics and receives bytes; this
module decides which topics to record, where the bag goes, and counts gaps in header stamps.
No rclpy, no clock: times are passed in.
"""

from __future__ import annotations

from dataclasses import dataclass
import datetime as dt
from pathlib import Path
import re
import struct

from flapping_flight.config import spec
from flapping_flight.interfaces import TOPICS

from .writer import default_bag_name, WriterConfig

_STAMP = struct.Struct('<iI')


@dataclass(frozen=True, slots=True)
class RecorderConfig:
    """params/recorder.yaml ``recorder``: what to record, where, and how."""

    schema_version: int = spec(lo=1, hi=1, doc='layout version of this section')
    all_topics: bool = spec(doc='record every topic (minus exclude_regex)')
    topics: tuple[str, ...] = spec(doc="fully qualified topics to record ('' entries ignored)")
    regex: str = spec(doc="record topics matching this Python regex ('' matches nothing)")
    exclude_regex: str = spec(doc="never record topics matching this regex ('' excludes none)")
    include_hidden: bool = spec(doc='also record hidden topics and service-event channels')
    discovery_period: float = spec(unit='s', lo=0.01, doc='period of the search for topics')
    output: str = spec(doc="bag path ('' = output_dir/prefix_date-time); .mcap = one file")
    output_dir: str = spec(doc='folder of automatically named bags')
    prefix: str = spec(doc='name prefix of automatically named bags')
    directory: bool = spec(doc='write a rosbag2 bag directory even without splitting')
    queue_size: int = spec(unit='messages', lo=1, doc='bound of the receive-to-writer queue')
    subscription_depth: int = spec(unit='messages', lo=1, doc='keep-last depth per topic')
    diagnostics_period: float = spec(unit='s', lo=0.05, doc='/diagnostics period')
    gap_tolerance: float = spec(unit='periods', lo=1.0,
                                doc='a header-stamp step longer than this many nominal periods '
                                'is a gap')
    writer: WriterConfig = spec(doc='chunking, compression, split')


def _hidden(name: str) -> bool:
    return any(part.startswith('_') for part in name.split('/') if part)


class TopicSelector:
    """Decide whether a discovered topic is recorded, from a `RecorderConfig`."""

    def __init__(self, config: RecorderConfig) -> None:
        self.config = config
        self._listed = frozenset(t for t in config.topics if t)
        self._regex = re.compile(config.regex) if config.regex else None
        self._exclude = re.compile(config.exclude_regex) if config.exclude_regex else None

    def wants(self, name: str) -> bool:
        """Return True when topic `name` (fully qualified) should be recorded."""
        if self._exclude is not None and self._exclude.search(name):
            return False
        if name in self._listed:
            return True
        if _hidden(name) and not self.config.include_hidden:
            return False
        if self.config.all_topics:
            return True
        return self._regex is not None and self._regex.search(name) is not None


def bag_path(config: RecorderConfig, now: dt.datetime) -> Path:
    """Return the bag to write: `config.output`, or a dated name under `config.output_dir`."""
    if config.output:
        return Path(config.output)
    name = default_bag_name(now, config.prefix)
    as_directory = (config.directory or config.writer.split_max_bytes > 0
                    or config.writer.split_max_duration > 0)
    return Path(config.output_dir) / (name if as_directory else name + '.mcap')


def nominal_rate(topic: str) -> float | None:
    """Return the rate [Hz] `interfaces.py` gives a topic (matched by name suffix), or None."""
    for t in TOPICS:
        if t.rate_hz is None:
            continue
        if t.name.startswith('/'):
            if topic == t.name:
                return t.rate_hz
        elif topic == '/' + t.name or topic.endswith('/' + t.name):
            return t.rate_hz
    return None


def stamp_first(definition_fields: tuple) -> bool:
    """Return True when a type's first field is a std_msgs/Header or a builtin Time."""
    if not definition_fields:
        return False
    return definition_fields[0].base in ('std_msgs/Header', 'builtin_interfaces/Time')


class StampGaps:
    """Count messages missing from a stream by the steps of its header stamps.

    A step longer than `tolerance` nominal periods counts ``round(step / period) - 1`` missing
    messages. This sees losses anywhere upstream of the bag (publisher skipped a tick, transport
    dropped it, the subscription queue overflowed); it cannot tell them apart.
    """

    __slots__ = ('period_ns', 'limit_ns', 'last_ns', 'missing', 'backwards')

    def __init__(self, rate_hz: float, tolerance: float) -> None:
        self.period_ns = 1e9 / rate_hz
        self.limit_ns = tolerance * self.period_ns
        self.last_ns: int | None = None
        self.missing = 0
        self.backwards = 0

    def update_cdr(self, data: bytes) -> None:
        """Update from a CDR payload whose first field is the stamp (little-endian)."""
        if len(data) >= 12 and data[1] == 1:
            sec, nsec = _STAMP.unpack_from(data, 4)
            self.update(sec * 1_000_000_000 + nsec)

    def update(self, stamp_ns: int) -> None:
        """Update from one stamp [ns]."""
        last = self.last_ns
        self.last_ns = stamp_ns
        if last is None:
            return
        step = stamp_ns - last
        if step > self.limit_ns:
            self.missing += int(round(step / self.period_ns)) - 1
        elif step < 0:
            self.backwards += 1
