"""MCAP bag writer in rosbag2's ``ros2`` profile (MCAP_ROSBAG2.md section 11 checklist).

Owns: one ``ros2msg`` Schema per type (full concatenated text, a real ``_Event`` text for service
events), one ``cdr`` Channel per topic with ``offered_qos_profiles`` (Jazzy v9 strings) and
``topic_type_hash``, chunked + compressed data with message indexes, the summary with Statistics,
a v9 ``rosbag2`` Metadata record when each file is closed, optional split by size or duration into
a rosbag2 bag directory (``<dir>/<dir>_N.mcap`` + ``metadata.yaml``), or one ``.mcap`` file.

Crash safety: a chunk is finished and pushed to the operating system once it holds
``chunk_size`` bytes or ``chunk_max_duration`` seconds of log time (and by `maybe_flush` when the
stream goes quiet), so a writer killed at any moment loses at most the chunk in progress; the
reader recovers everything before it. No rclpy; the caller passes bytes and nanosecond times.
"""

from __future__ import annotations

from dataclasses import dataclass
import datetime as dt
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Iterable, Sequence

from flapping_flight.config import spec
from mcap.writer import CompressionType, Writer

from . import msgdefs
from .metadata import (BagMetadata, dump_record, EMPTY_START_NS, FileMetadata, METADATA_KEY,
                       METADATA_RECORD, TopicMetadata, write_file)
from .qos import offers_to_yaml, QosOffer

_COMPRESSION = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                'none': CompressionType.NONE}
_MESSAGE_RECORD_OVERHEAD = 31  # bytes: opcode, length, channel, sequence, two times
_NEVER = 1 << 62


@dataclass(frozen=True, slots=True)
class WriterConfig:
    """Chunking, compression and split settings (params/recorder.yaml ``recorder.writer``)."""

    chunk_size: int = spec(unit='B', lo=4096, doc='finish a chunk once it holds this many bytes')
    chunk_max_duration: float = spec(
        unit='s', lo=0.001, doc='finish a chunk once it spans this much log time (bounds what a '
        'killed writer loses)')
    compression: str = spec(choices=('zstd', 'lz4', 'none'), doc='chunk compression')
    split_max_bytes: int = spec(unit='B', lo=0, doc='start a new file past this size (0: never)')
    split_max_duration: float = spec(
        unit='s', lo=0.0, doc='start a new file past this much log time (0: never)')


def library_string() -> str:
    """Return the MCAP header ``library`` text: our package and the mcap writer versions."""
    def ver(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return 'unknown'
    return f'flapping_flight {ver("flapping_flight")} (mcap-python {ver("mcap")})'


def default_bag_name(now: dt.datetime, prefix: str) -> str:
    """Return rosbag2's style of bag name, ``<prefix>_YYYY_MM_DD-HH_MM_SS``."""
    return f'{prefix}_{now:%Y_%m_%d-%H_%M_%S}'


@dataclass(frozen=True, slots=True)
class _Topic:
    name: str
    type_name: str
    encoding: str
    definition: bytes
    offers: tuple[QosOffer, ...]
    type_hash: str


class BagWriter:
    """Write one bag: a single ``.mcap`` file, or a rosbag2 bag directory when splitting.

    Parameters
    ----------
    path
        A path ending in ``.mcap`` writes one file (split settings must then be 0). Any other
        path is a bag directory, created here and required not to exist, holding
        ``<name>_0.mcap``, ``<name>_1.mcap``... and ``metadata.yaml``.
    config
        Chunking, compression and split settings.
    ros_distro
        Written in the ``rosbag2`` metadata.

    """

    def __init__(self, path: str | Path, config: WriterConfig, ros_distro: str = 'jazzy') -> None:
        self.config = config
        self.path = Path(path)
        self.ros_distro = ros_distro
        self.directory = self.path.suffix != '.mcap'
        if not self.directory and (config.split_max_bytes or config.split_max_duration):
            raise ValueError(f'{self.path}: splitting needs a bag directory (a path without '
                             f'the .mcap suffix), not a single file')
        if self.directory:
            if self.path.exists():
                raise FileExistsError(f'{self.path}: bag directory already exists')
            self.path.mkdir(parents=True)
        else:
            if self.path.exists():
                raise FileExistsError(f'{self.path}: bag file already exists')
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._topics: list[_Topic] = []
        self._by_name: dict[str, int] = {}
        self._counts: list[int] = []
        self._files: list[FileMetadata] = []
        self._file_paths: list[Path] = []
        self._start_ns = EMPTY_START_NS
        self._end_ns = 0
        self._chunk_limit = config.chunk_size
        self._chunk_span = int(round(config.chunk_max_duration * 1e9))
        self._split_bytes = config.split_max_bytes
        self._split_span = int(round(config.split_max_duration * 1e9))
        self._closed = False
        self._open_file()

    # -- files ---------------------------------------------------------------------------------

    def _open_file(self) -> None:
        index = len(self._file_paths)
        if self.directory:
            file_path = self.path / f'{self.path.name}_{index}.mcap'
        else:
            file_path = self.path
        self._stream = open(file_path, 'wb')
        self._mcap = Writer(self._stream, chunk_size=_NEVER,
                            compression=_COMPRESSION[self.config.compression])
        self._mcap.start(profile='ros2', library=library_string())
        self._stream.flush()
        self._file_paths.append(file_path)
        self._file_start = EMPTY_START_NS
        self._file_end = 0
        self._file_count = 0
        self._chunk_bytes = 0
        self._chunk_start: int | None = None
        self._schema_ids: dict[str, int] = {}
        for topic in self._topics:
            self._register(topic)
        if self.directory:
            write_file(self.path, self._metadata(current_open=True))

    def _register(self, topic: _Topic) -> int:
        schema_id = self._schema_ids.get(topic.type_name)
        if schema_id is None:
            schema_id = self._mcap.register_schema(topic.type_name, topic.encoding,
                                                   topic.definition)
            self._schema_ids[topic.type_name] = schema_id
        return self._mcap.register_channel(
            topic.name, 'cdr', schema_id,
            {'offered_qos_profiles': offers_to_yaml(topic.offers),
             'topic_type_hash': topic.type_hash})

    def _close_file(self) -> None:
        self._mcap.flush()
        self._files.append(self._file_metadata())
        self._mcap.add_metadata(METADATA_RECORD,
                                {METADATA_KEY: dump_record(self._metadata(current_open=False))})
        self._mcap.finish()
        self._stream.close()

    def _file_metadata(self) -> FileMetadata:
        name = self._file_paths[-1].name
        if self._file_count == 0:
            return FileMetadata(name, EMPTY_START_NS, 0, 0)
        return FileMetadata(name, self._file_start, self._file_end - self._file_start,
                            self._file_count)

    def _metadata(self, current_open: bool) -> BagMetadata:
        files = list(self._files)
        if current_open:
            files.append(self._file_metadata())
        count = sum(self._counts)
        topics = tuple(
            TopicMetadata(name=t.name, type_name=t.type_name, offered_qos_profiles=t.offers,
                          type_description_hash=t.type_hash, message_count=c)
            for t, c in zip(self._topics, self._counts))
        return BagMetadata(
            starting_time_ns=self._start_ns if count else EMPTY_START_NS,
            duration_ns=self._end_ns - self._start_ns if count else 0,
            message_count=count, topics=topics, files=tuple(files),
            relative_file_paths=tuple(f.path for f in files), ros_distro=self.ros_distro)

    # -- public API ----------------------------------------------------------------------------

    def add_topic(self, topic: str, type_name: str, offers: Sequence[QosOffer] = (),
                  type_hash: str | None = None, definition: str | None = None) -> int:
        """Declare a topic and return its handle for `write` (idempotent per topic name).

        Parameters
        ----------
        topic
            Fully qualified name, e.g. ``/imu/data_raw``.
        type_name
            ``pkg/msg/Type`` (or ``pkg/srv/Name_Event`` for a service-event channel).
        offers
            The publishers' offered QoS at record time.
        type_hash
            ``RIHS01_...``; ``None`` looks it up in the installed ``.json`` (``''`` if absent).
        definition
            The concatenated ``ros2msg`` text; ``None`` builds it from the installed files. When
            no file is found the schema has an empty encoding and no data, as in rosbag2.

        """
        if self._closed:
            raise RuntimeError(f'{self.path}: bag is closed')
        existing = self._by_name.get(topic)
        if existing is not None:
            if self._topics[existing].type_name != type_name:
                raise ValueError(f'{self.path}: topic {topic!r} already recorded with type '
                                 f'{self._topics[existing].type_name}, not {type_name}')
            return existing
        encoding = 'ros2msg'
        if definition is None:
            try:
                definition = msgdefs.definition_for(type_name)
            except (msgdefs.DefinitionNotFound, ValueError):
                definition, encoding = '', ''
        if type_hash is None:
            type_hash = msgdefs.type_hash(type_name)
        entry = _Topic(topic, type_name, encoding, definition.encode(), tuple(offers), type_hash)
        handle = len(self._topics)
        self._topics.append(entry)
        self._counts.append(0)
        self._by_name[topic] = handle
        channel_id = self._register(entry)
        if channel_id != handle + 1:
            raise RuntimeError('channel ids out of step with topic handles')
        return handle

    def write(self, handle: int, log_time_ns: int, data: bytes,
              publish_time_ns: int | None = None) -> None:
        """Append one message: `data` is the serialized CDR with its 4-byte header.

        `log_time_ns` is the receive time [ns]; `publish_time_ns` the source time (defaults to
        the log time). Finishes the chunk when it is full or spans ``chunk_max_duration``.
        """
        self._mcap.add_message(handle + 1, log_time_ns, data,
                               log_time_ns if publish_time_ns is None else publish_time_ns, 0)
        self._counts[handle] += 1
        self._file_count += 1
        if log_time_ns < self._file_start:
            self._file_start = log_time_ns
            if log_time_ns < self._start_ns:
                self._start_ns = log_time_ns
        if log_time_ns > self._file_end:
            self._file_end = log_time_ns
            if log_time_ns > self._end_ns:
                self._end_ns = log_time_ns
        self._chunk_bytes += len(data) + _MESSAGE_RECORD_OVERHEAD
        start = self._chunk_start
        if start is None:
            self._chunk_start = start = log_time_ns
        if self._chunk_bytes >= self._chunk_limit or log_time_ns - start >= self._chunk_span:
            self._finish_chunk(log_time_ns)

    def write_many(self, items: Iterable[tuple[int, int, bytes]]) -> int:
        """Write (handle, log_time_ns, data) triples; return how many were written."""
        n = 0
        for handle, t, data in items:
            self.write(handle, t, data)
            n += 1
        return n

    def _finish_chunk(self, log_time_ns: int) -> None:
        self._mcap.flush()
        self._chunk_bytes = 0
        self._chunk_start = None
        if self._split_bytes and self._stream.tell() >= self._split_bytes:
            self._split()
        elif self._split_span and log_time_ns - self._file_start >= self._split_span:
            self._split()

    def _split(self) -> None:
        self._close_file()
        self._open_file()

    def flush(self) -> None:
        """Finish the chunk in progress and push everything to the operating system."""
        if self._chunk_start is not None:
            self._finish_chunk(self._file_end)
        else:
            self._stream.flush()

    def maybe_flush(self, now_log_ns: int) -> bool:
        """Finish the chunk if it began ``chunk_max_duration`` before `now_log_ns`; say if so.

        For quiet streams: call it periodically with the current log-time clock.
        """
        start = self._chunk_start
        if start is not None and now_log_ns - start >= self._chunk_span:
            self._finish_chunk(self._file_end)
            return True
        return False

    def close(self) -> BagMetadata:
        """Finish the bag (summary, metadata record, ``metadata.yaml``); return its metadata."""
        if self._closed:
            return self._metadata(current_open=False)
        self._closed = True
        self._close_file()
        meta = self._metadata(current_open=False)
        if self.directory:
            write_file(self.path, meta)
        return meta

    @property
    def closed(self) -> bool:
        """True once `close` has run."""
        return self._closed

    @property
    def message_count(self) -> int:
        """Messages written so far, all topics."""
        return sum(self._counts)

    def topic_counts(self) -> dict[str, int]:
        """Messages written so far per topic."""
        return {t.name: c for t, c in zip(self._topics, self._counts)}

    @property
    def file_paths(self) -> tuple[Path, ...]:
        """The ``.mcap`` files of this bag so far."""
        return tuple(self._file_paths)

    def topic_handle(self, topic: str) -> int | None:
        """Return the handle of a declared topic, or None."""
        return self._by_name.get(topic)

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
