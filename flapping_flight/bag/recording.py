"""ROS-free parts of the recorder: config, topic selection, bag naming, the receive-to-disk path.

The rclpy shell (`flapping_flight.nodes.recorder_node`) discovers topics and subscribes; this
module decides which topics to record and where the bag goes, and `RecordingSession` turns the
received bytes into the bag (bounded queue, writer thread, drop and stamp-gap counters).
No rclpy, no clock reads: the log-time clock is passed in.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import datetime as dt
from pathlib import Path
import re
import struct
import threading
from typing import Any, Callable, Sequence

from flapping_flight.config import spec
from flapping_flight.interfaces import TOPICS

from . import cdr, msgdefs
from .qos import QosOffer
from .writer import BagWriter, default_bag_name, WriterConfig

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


class RecordingSession:
    """The receive-to-disk path of a recorder: bounded queue, writer thread, counters.

    `receiver` returns the callback for one topic: it stamps the bytes with `now_ns` and appends
    them to a queue bounded by ``config.queue_size`` (a full queue drops the message and counts
    it). A writer thread drains the queue into the `BagWriter` in batches, updates the stamp-gap
    counters, and finishes quiet chunks after ``writer.chunk_max_duration``. `close` drains what
    is queued and closes the bag. Thread-safe between one receiving thread and any caller of
    `add_topic`/`stats`; no ROS, the clock is passed in.

    Parameters
    ----------
    writer
        The open bag.
    config
        Recorder settings (queue size, gap tolerance).
    now_ns
        The log-time clock [ns] (wall or sim time).

    """

    _BATCH = 4096        # messages written per lock hold
    _IDLE_WAIT = 0.005   # s, writer thread wait when the queue is empty

    def __init__(self, writer: BagWriter, config: RecorderConfig,
                 now_ns: Callable[[], int]) -> None:
        self.writer = writer
        self.config = config
        self.now_ns = now_ns
        self.lock = threading.Lock()
        self._queue: deque = deque()
        self._wake = threading.Event()
        self._stopping = False
        self._gaps: list[StampGaps | None] = []
        self._queue_drops: list[int] = []
        self._lost: list[int] = []
        self.write_errors = 0
        self.error: str | None = None
        self.queue_peak = 0
        self._closed = False
        self._thread = threading.Thread(target=self._write_loop, name='bag-writer', daemon=True)
        self._thread.start()

    def add_topic(self, name: str, type_name: str, offers: Sequence[QosOffer],
                  type_hash: str) -> int:
        """Declare a topic in the bag; return its handle for `receiver` and `note_lost`."""
        with self.lock:
            handle = self.writer.add_topic(name, type_name, offers, type_hash)
            self._gaps.append(self._gap_counter(name, type_name))
            self._queue_drops.append(0)
            self._lost.append(0)
        return handle

    def _gap_counter(self, name: str, type_name: str) -> StampGaps | None:
        rate = nominal_rate(name)
        if rate is None or msgdefs.is_service_event(name, type_name):
            return None
        try:
            key, defs = cdr.parse_definitions(type_name, msgdefs.definition_for(type_name))
        except (msgdefs.DefinitionNotFound, ValueError):
            return None
        return StampGaps(rate, self.config.gap_tolerance) if stamp_first(defs[key]) else None

    def receiver(self, handle: int) -> Callable[[bytes], None]:
        """Return the callback that queues one topic's serialized messages."""
        queue, limit, now, drops = self._queue, self.config.queue_size, self.now_ns, \
            self._queue_drops
        append = queue.append

        def receive(data: bytes) -> None:
            if len(queue) >= limit:
                drops[handle] += 1
                return
            append((handle, now(), data))

        return receive

    def note_lost(self, handle: int, count: int) -> None:
        """Count messages the middleware reports lost on a topic."""
        self._lost[handle] += int(count)

    def _write_loop(self) -> None:
        queue, writer, gaps = self._queue, self.writer, self._gaps
        popleft = queue.popleft
        while True:
            pending = len(queue)
            if pending == 0:
                if self._stopping:
                    return
                if self.error is None:
                    with self.lock:
                        writer.maybe_flush(self.now_ns())
                self._wake.wait(self._IDLE_WAIT)
                continue
            if pending > self.queue_peak:
                self.queue_peak = pending
            if self.error is not None:
                for _ in range(pending):
                    popleft()
                self.write_errors += pending
                continue
            with self.lock:
                try:
                    for _ in range(min(pending, self._BATCH)):
                        handle, t, data = popleft()
                        writer.write(handle, t, data)
                        g = gaps[handle]
                        if g is not None:
                            g.update_cdr(data)
                except Exception as exc:  # noqa: BLE001 - disk full, closed file...
                    self.write_errors += 1
                    self.error = f'{type(exc).__name__}: {exc}'

    def stats(self) -> dict[str, Any]:
        """Return the counters; ``dropped`` = queue full + write errors + middleware lost."""
        queue_full = sum(self._queue_drops)
        lost = sum(self._lost)
        return {
            'written': self.writer.message_count,
            'dropped': queue_full + self.write_errors + lost,
            'dropped_queue_full': queue_full, 'dropped_write_error': self.write_errors,
            'middleware_lost': lost,
            'stamp_gaps': sum(g.missing for g in self._gaps if g is not None),
            'queue_length': len(self._queue), 'queue_peak': self.queue_peak,
        }

    def close(self) -> None:
        """Write what is queued, stop the thread, close the bag; idempotent.

        A failure to close the bag is kept in `error` (the data already written stays readable).
        """
        if self._closed:
            return
        self._closed = True
        self._stopping = True
        self._wake.set()
        self._thread.join()
        with self.lock:
            try:
                self.writer.close()
            except Exception as exc:  # noqa: BLE001 - disk full, closed file...
                self.error = self.error or f'closing the bag failed: {type(exc).__name__}: {exc}'
