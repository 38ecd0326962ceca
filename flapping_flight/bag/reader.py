"""Read rosbag2 MCAP bags (ours and real rosbag2 ones) without ROS.

Owns opening a bag (a single ``.mcap`` file, or a bag directory through its ``metadata.yaml``),
the merged topic list (type, count, offered QoS, type hash), time-ordered raw messages, decoding
to Python objects (``mcap_ros2`` from the schema text; service events through a rebuilt
definition, MCAP_ROSBAG2.md section 9) and to numpy columns per topic (`read_arrays`,
`read_topics`). Damage is reported, not fatal: a file cut short (a recorder killed mid-chunk)
reads up to the damage with a `warnings.warn`; a topic whose type cannot be decoded is skipped
with a warning; asking for a topic the bag lacks raises `TopicNotFoundError` naming it.

Times: ``log_time_ns`` is the receive time [ns] (transport analysis, playback order);
``header_stamp_ns`` the message's own ``header.stamp`` [ns] (dynamics). Imports no rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence
import warnings

import numpy as np
import numpy.typing as npt

from . import cdr, msgdefs
from .mcapio import McapFile, McapFormatError
from .metadata import BagMetadata, METADATA_FILE, METADATA_KEY, METADATA_RECORD, parse_text
from .qos import parse_offers, QosOffer


class BagError(ValueError):
    """A bag cannot be opened at all (nothing readable); the message names the path."""


class TopicNotFoundError(LookupError):
    """A requested topic is not in the bag; the message names it and lists those present."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ''


class UndecodableTopicError(ValueError):
    """A topic's type has no usable definition (no schema text, unknown or unparsable type)."""


class BagWarning(UserWarning):
    """A bag was damaged or a topic could not be decoded; reading went on without it."""


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag, merged over its files."""

    name: str
    type_name: str
    message_count: int
    offered_qos: tuple[QosOffer, ...]
    type_hash: str
    schema_encoding: str
    definition: str
    serialization_format: str = 'cdr'

    @property
    def is_service_event(self) -> bool:
        """True for a ``<service>/_service_event`` channel."""
        return msgdefs.is_service_event(self.name, self.type_name)


@dataclass(frozen=True, slots=True)
class BagMessage:
    """One stored message: topic, receive and source times [ns], serialized CDR bytes."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass(frozen=True)
class TopicArrays:
    """The numeric fields of one topic as columns, rows in log-time order.

    ``fields`` maps dotted leaf names (``angular_velocity.x``, ``orientation_covariance``,
    ``data``, ``layout.dim[0].size``...) to arrays with one row per message; fixed-size arrays
    and constant-length sequences give 2-D columns. Strings are left out.
    """

    topic: str
    type_name: str
    log_time_ns: npt.NDArray[np.int64]
    publish_time_ns: npt.NDArray[np.int64]
    header_stamp_ns: npt.NDArray[np.int64] | None
    fields: dict[str, np.ndarray] = field(repr=False)

    def __len__(self) -> int:
        return int(self.log_time_ns.shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.fields[name]
        except KeyError:
            raise KeyError(f'topic {self.topic} ({self.type_name}) has no numeric field '
                           f'{name!r}; fields: {", ".join(self.fields)}') from None

    @property
    def log_time_s(self) -> npt.NDArray[np.float64]:
        """Receive times [s]."""
        return self.log_time_ns * 1e-9

    @property
    def header_stamp_s(self) -> npt.NDArray[np.float64] | None:
        """``header.stamp`` times [s], or None when the type has no std_msgs/Header."""
        return None if self.header_stamp_ns is None else self.header_stamp_ns * 1e-9


def _bag_files(path: Path) -> tuple[list[Path], BagMetadata | None]:
    if path.is_file():
        return [path], None
    if not path.exists():
        raise FileNotFoundError(f'bag not found: {path}')
    meta_path = path / METADATA_FILE
    present = sorted(path.glob('*.mcap'), key=_split_index)
    if meta_path.is_file():
        meta = parse_text(meta_path.read_text(), str(meta_path))
        listed = [path / Path(p).name for p in meta.relative_file_paths]
        missing = [str(p) for p in listed if not p.is_file()]
        if missing:
            raise BagError(f'{meta_path}: relative_file_paths lists missing files: '
                           f'{", ".join(missing)}')
        extra = [p for p in present if p not in listed]
        if extra:
            warnings.warn(f'{path}: {", ".join(p.name for p in extra)} not listed in '
                          f'{METADATA_FILE}; reading them too', BagWarning, stacklevel=4)
        return listed + extra, meta
    if not present:
        raise BagError(f'{path}: a directory with neither {METADATA_FILE} nor .mcap files')
    warnings.warn(f'{path}: no {METADATA_FILE}; reading its .mcap files in name order',
                  BagWarning, stacklevel=4)
    return present, None


def _split_index(p: Path) -> tuple[str, int]:
    stem, _, tail = p.stem.rpartition('_')
    return (stem, int(tail)) if tail.isdigit() else (p.stem, -1)


class BagReader:
    """An open bag. Use as a context manager, or call `close`.

    Parameters
    ----------
    path
        A ``.mcap`` file or a rosbag2 bag directory.

    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        paths, self._dir_metadata = _bag_files(self.path)
        self._files: list[McapFile] = []
        try:
            for p in paths:
                try:
                    f = McapFile(p)
                except McapFormatError as exc:
                    raise BagError(str(exc)) from exc
                self._files.append(f)
                if f.index.damage:
                    warnings.warn(
                        f'{p}: damaged or unfinished bag file ({f.index.damage}); read '
                        f'{sum(f.index.counts.values())} messages in {len(f.index.chunks)} '
                        f'whole chunks before the damage', BagWarning, stacklevel=2)
        except BaseException:
            self.close()
            raise
        self._topics = self._merge_topics()
        self._decoders: dict[str, Any] = {}
        self._bad: dict[str, str] = {}

    # -- structure -----------------------------------------------------------------------------

    def _merge_topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        counts: dict[str, int] = {}
        for f in self._files:
            idx = f.index
            for cid, ch in sorted(idx.channels.items()):
                counts[ch.topic] = counts.get(ch.topic, 0) + idx.counts.get(cid, 0)
                if ch.topic in out:
                    continue
                schema = idx.schemas.get(ch.schema_id)
                try:
                    offers = tuple(parse_offers(ch.metadata.get('offered_qos_profiles', '')))
                except ValueError as exc:
                    warnings.warn(f'{f.path}: topic {ch.topic}: {exc}; QoS ignored',
                                  BagWarning, stacklevel=3)
                    offers = ()
                out[ch.topic] = TopicInfo(
                    name=ch.topic,
                    type_name=schema.name if schema is not None else '',
                    message_count=0, offered_qos=offers,
                    type_hash=ch.metadata.get('topic_type_hash', ''),
                    schema_encoding=schema.encoding if schema is not None else '',
                    definition=(schema.data.decode(errors='replace')
                                if schema is not None else ''),
                    serialization_format=ch.message_encoding)
        return {name: _with_count(info, counts[name]) for name, info in out.items()}

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Every topic (service-event channels included), by name."""
        return dict(self._topics)

    def topic(self, name: str) -> TopicInfo:
        """Return one topic's info; raise `TopicNotFoundError` naming it when absent."""
        info = self._topics.get(name)
        if info is None:
            raise TopicNotFoundError(
                f'{self.path}: topic {name!r} is not in the bag (topics: '
                f'{", ".join(sorted(self._topics)) or "none"})')
        return info

    @property
    def message_count(self) -> int:
        """Messages in the bag (all topics, as read)."""
        return sum(t.message_count for t in self._topics.values())

    @property
    def start_ns(self) -> int | None:
        """First log time [ns], or None for an empty bag."""
        starts = [f.index.start_ns for f in self._files if f.index.start_ns is not None]
        return min(starts) if starts else None

    @property
    def end_ns(self) -> int | None:
        """Last log time [ns], or None for an empty bag."""
        ends = [f.index.end_ns for f in self._files if f.index.end_ns is not None]
        return max(ends) if ends else None

    @property
    def damaged(self) -> bool:
        """Whether a file was cut short or broken; its readable part was kept."""
        return any(f.index.damage for f in self._files)

    @property
    def files(self) -> tuple[Path, ...]:
        """The ``.mcap`` files read, in order."""
        return tuple(f.path for f in self._files)

    @property
    def library(self) -> str:
        """The MCAP header ``library`` of the first file."""
        return self._files[0].index.library if self._files else ''

    @property
    def metadata(self) -> BagMetadata | None:
        """rosbag2 BagMetadata: the last ``rosbag2`` record, else ``metadata.yaml``, else None.

        The record only adds fields (``ros_distro``, ``files``...): counts and times come from
        the files themselves, as rosbag2 computes them.
        """
        for f in reversed(self._files):
            for record in reversed(f.index.metadata):
                if record.name == METADATA_RECORD and METADATA_KEY in record.metadata:
                    try:
                        return parse_text(record.metadata[METADATA_KEY],
                                          f'{f.path} ({METADATA_RECORD} record)')
                    except ValueError as exc:
                        warnings.warn(str(exc), BagWarning, stacklevel=2)
        return self._dir_metadata

    # -- messages ------------------------------------------------------------------------------

    def _resolve(self, topics: Iterable[str] | str | None) -> set[str] | None:
        if topics is None:
            return None
        names = {topics} if isinstance(topics, str) else set(topics)
        for name in names:
            self.topic(name)
        return names

    def messages(self, topics: Iterable[str] | str | None = None,
                 ordered: bool = True) -> Iterator[BagMessage]:
        """Yield raw messages of `topics` (all if None), in log-time order if `ordered`.

        Files of a split bag are read one after the other (rosbag2 splits in time order).
        """
        names = self._resolve(topics)
        for f in self._files:
            by_id = {cid: ch.topic for cid, ch in f.index.channels.items()
                     if names is None or ch.topic in names}
            wanted = frozenset(by_id)
            if not wanted:
                continue
            for m in f.messages(wanted, ordered=ordered):
                topic = by_id.get(m.channel_id)
                if topic is not None:
                    yield BagMessage(topic, m.log_time_ns, m.publish_time_ns, m.data)

    def _definition(self, info: TopicInfo) -> tuple[str, str]:
        """Return (type name to decode as, definition text) for a topic, or raise."""
        if info.is_service_event:
            try:
                return msgdefs.event_decoding_definition(info.type_name, info.definition)
            except (msgdefs.DefinitionNotFound, ValueError) as exc:
                raise UndecodableTopicError(
                    f'{self.path}: topic {info.name} ({info.type_name}): no service '
                    f'definition in the bag or installed: {exc}') from exc
        if info.schema_encoding == 'ros2msg' and info.definition.strip():
            return info.type_name, msgdefs.with_empty_members(info.definition)
        if info.type_name:
            try:
                return info.type_name, msgdefs.with_empty_members(
                    msgdefs.message_definition(info.type_name))
            except (msgdefs.DefinitionNotFound, ValueError):
                pass
        raise UndecodableTopicError(
            f'{self.path}: topic {info.name}: type {info.type_name or "<none>"} has no usable '
            f'definition (schema encoding {info.schema_encoding or "<none>"!s}, '
            f'{len(info.definition)} bytes, and no installed .msg)')

    def decoder(self, topic: str) -> Any:
        """Return the ``mcap_ros2`` decoding function of a topic (bytes -> object)."""
        if topic in self._decoders:
            return self._decoders[topic]
        if topic in self._bad:
            raise UndecodableTopicError(self._bad[topic])
        info = self.topic(topic)
        try:
            from mcap_ros2._dynamic import generate_dynamic
            name, text = self._definition(info)
            decoders = generate_dynamic(name, text)
            fn = decoders.get(name) or decoders[msgdefs.short_name(name)]
        except UndecodableTopicError as exc:
            self._bad[topic] = str(exc)
            raise
        except Exception as exc:  # noqa: BLE001 - the vendored parser raises many types
            self._bad[topic] = (f'{self.path}: topic {topic} ({info.type_name}): definition '
                                f'does not parse: {exc}')
            raise UndecodableTopicError(self._bad[topic]) from exc
        self._decoders[topic] = fn
        return fn

    def decoded(self, topics: Iterable[str] | str | None = None
                ) -> Iterator[tuple[BagMessage, Any]]:
        """Yield (raw message, decoded object) in log-time order.

        A topic that cannot be decoded is skipped with one `BagWarning`; a message that does
        not decode is skipped with a warning naming its topic and time.
        """
        names = self._resolve(topics)
        wanted = set(self._topics) if names is None else names
        usable = set()
        for name in sorted(wanted):
            try:
                self.decoder(name)
                usable.add(name)
            except UndecodableTopicError as exc:
                warnings.warn(f'{exc}; topic skipped', BagWarning, stacklevel=2)
        if not usable:
            return
        for m in self.messages(usable):
            try:
                obj = self._decoders[m.topic](m.data)
            except Exception as exc:  # noqa: BLE001 - a corrupt payload of any kind
                warnings.warn(f'{self.path}: topic {m.topic}: message at log time '
                              f'{m.log_time_ns} ns does not decode ({exc}); skipped',
                              BagWarning, stacklevel=2)
                continue
            yield m, obj

    # -- arrays --------------------------------------------------------------------------------

    def read_topics(self, topics: Sequence[str] | None = None) -> dict[str, TopicArrays]:
        """Decode several topics to `TopicArrays` in one pass over the bag.

        Topics whose type cannot be decoded are skipped with a `BagWarning`; a topic the bag
        lacks raises `TopicNotFoundError`. Reading all topics once is much faster than calling
        `read_arrays` per topic.
        """
        names = list(self._topics) if topics is None else list(topics)
        for name in names:
            self.topic(name)
        definitions = {}
        for name in names:
            info = self._topics[name]
            try:
                type_name, text = self._definition(info)
                cdr.parse_definitions(type_name, text)
                definitions[name] = (type_name, text)
            except UndecodableTopicError as exc:
                warnings.warn(f'{exc}; topic skipped', BagWarning, stacklevel=2)
            except cdr.UnsupportedDefinition as exc:
                warnings.warn(f'{self.path}: topic {name}: {exc}; topic skipped', BagWarning,
                              stacklevel=2)
        collected = self._collect(definitions)
        out = {}
        for name, (type_name, text) in definitions.items():
            log, pub, data = collected[name]
            out[name] = _to_arrays(self.path, self._topics[name], type_name, text, log, pub,
                                   data)
        return out

    def read_arrays(self, topic: str) -> TopicArrays:
        """Decode one topic to `TopicArrays` (rows in log-time order).

        Raises
        ------
        TopicNotFoundError
            When the bag has no such topic.
        UndecodableTopicError
            When the topic's type has no usable definition.

        """
        info = self.topic(topic)
        try:
            type_name, text = self._definition(info)
            cdr.parse_definitions(type_name, text)
        except cdr.UnsupportedDefinition as exc:
            raise UndecodableTopicError(f'{self.path}: topic {topic}: {exc}') from exc
        log, pub, data = self._collect([topic])[topic]
        return _to_arrays(self.path, info, type_name, text, log, pub, data)

    def _collect(self, names: Iterable[str]) -> dict[str, tuple[list, list, list]]:
        """Return {topic: (log times, publish times, payloads)} in file order, one pass."""
        out: dict[str, tuple[list, list, list]] = {name: ([], [], []) for name in names}
        for f in self._files:
            into = {cid: out[ch.topic] for cid, ch in f.index.channels.items()
                    if ch.topic in out}
            if into:
                f.collect(frozenset(into), into)
        return out

    def close(self) -> None:
        """Release every file."""
        for f in self._files:
            f.close()
        self._files = []

    def __enter__(self) -> 'BagReader':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _with_count(info: TopicInfo, count: int) -> TopicInfo:
    return TopicInfo(info.name, info.type_name, count, info.offered_qos, info.type_hash,
                     info.schema_encoding, info.definition, info.serialization_format)


def _to_arrays(path: Path, info: TopicInfo, type_name: str, text: str, log: list[int],
               pub: list[int], data: list[bytes]) -> TopicArrays:
    columns = cdr.decode_columns(type_name, text, data)
    ok = columns.decoded
    if not ok.all():
        warnings.warn(f'{path}: topic {info.name}: {int((~ok).sum())} of {len(ok)} messages do '
                      f'not fit the {info.type_name} definition; left out', BagWarning,
                      stacklevel=3)
    log_ns = np.asarray(log, dtype=np.int64)[ok]
    pub_ns = np.asarray(pub, dtype=np.int64)[ok]
    order = np.argsort(log_ns, kind='stable')
    fields = {k: v[ok][order] for k, v in columns.fields.items()}
    stamp = None
    if 'header.stamp.sec' in fields and 'header.stamp.nanosec' in fields:
        stamp = (fields['header.stamp.sec'].astype(np.int64) * 1_000_000_000
                 + fields['header.stamp.nanosec'].astype(np.int64))
    return TopicArrays(info.name, info.type_name, log_ns[order], pub_ns[order], stamp, fields)


def read_arrays(bag: str | Path | BagReader, topic: str) -> TopicArrays:
    """Return one topic of a bag as numpy columns (see `BagReader.read_arrays`)."""
    if isinstance(bag, BagReader):
        return bag.read_arrays(topic)
    with BagReader(bag) as reader:
        return reader.read_arrays(topic)


def read_topics(bag: str | Path | BagReader,
                topics: Sequence[str] | None = None) -> dict[str, TopicArrays]:
    """Return several topics of a bag as numpy columns in one pass (`BagReader.read_topics`)."""
    if isinstance(bag, BagReader):
        return bag.read_topics(topics)
    with BagReader(bag) as reader:
        return reader.read_topics(topics)
