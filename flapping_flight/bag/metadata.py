"""rosbag2 ``BagMetadata`` (MCAP_ROSBAG2.md sections 5 and 7): build and parse.

Owns the version-9 YAML written in the ``rosbag2`` MCAP Metadata record (no top-level key) and in
a bag directory's ``metadata.yaml`` (``rosbag2_bagfile_information`` key), and a tolerant parser
for versions 4-9 (QoS as a string below 9, as a sequence from 9). ROS-free.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import yaml

from .qos import offer_to_dict, offers_to_yaml, parse_offers, QosOffer

METADATA_VERSION = 9
METADATA_RECORD = 'rosbag2'
METADATA_KEY = 'serialized_metadata'
METADATA_FILE = 'metadata.yaml'
TOP_KEY = 'rosbag2_bagfile_information'
EMPTY_START_NS = 9223372036854775807  # rosbag2's starting time of a bag with no message


@dataclass(frozen=True, slots=True)
class TopicMetadata:
    """One topic of a bag as rosbag2 describes it."""

    name: str
    type_name: str
    serialization_format: str = 'cdr'
    offered_qos_profiles: tuple[QosOffer, ...] = ()
    type_description_hash: str = ''
    message_count: int = 0


@dataclass(frozen=True, slots=True)
class FileMetadata:
    """One storage file of a bag: relative path, first log time [ns], duration [ns], count."""

    path: str
    starting_time_ns: int
    duration_ns: int
    message_count: int


@dataclass(frozen=True, slots=True)
class BagMetadata:
    """The fields of rosbag2's BagMetadata that we write and read."""

    version: int = METADATA_VERSION
    storage_identifier: str = 'mcap'
    starting_time_ns: int = EMPTY_START_NS
    duration_ns: int = 0
    message_count: int = 0
    topics: tuple[TopicMetadata, ...] = ()
    files: tuple[FileMetadata, ...] = ()
    relative_file_paths: tuple[str, ...] = ()
    compression_format: str = ''
    compression_mode: str = ''
    custom_data: dict[str, str] | None = None
    ros_distro: str = ''
    extra: dict[str, Any] = field(default_factory=dict)


def to_dict(meta: BagMetadata) -> dict[str, Any]:
    """Return the BagMetadata mapping in the form of `meta.version` (9: QoS as a sequence)."""
    def qos(offers: Sequence[QosOffer]) -> Any:
        if meta.version >= 9:
            return [offer_to_dict(o) for o in offers]
        return offers_to_yaml(offers)

    return {
        'version': meta.version,
        'storage_identifier': meta.storage_identifier,
        'duration': {'nanoseconds': int(meta.duration_ns)},
        'starting_time': {'nanoseconds_since_epoch': int(meta.starting_time_ns)},
        'message_count': int(meta.message_count),
        'topics_with_message_count': [
            {'topic_metadata': {
                'name': t.name, 'type': t.type_name,
                'serialization_format': t.serialization_format,
                'offered_qos_profiles': qos(t.offered_qos_profiles),
                'type_description_hash': t.type_description_hash},
             'message_count': int(t.message_count)}
            for t in meta.topics],
        'compression_format': meta.compression_format,
        'compression_mode': meta.compression_mode,
        'relative_file_paths': list(meta.relative_file_paths),
        'files': [
            {'path': f.path,
             'starting_time': {'nanoseconds_since_epoch': int(f.starting_time_ns)},
             'duration': {'nanoseconds': int(f.duration_ns)},
             'message_count': int(f.message_count)}
            for f in meta.files],
        'custom_data': dict(meta.custom_data) if meta.custom_data else None,
        'ros_distro': meta.ros_distro,
    }


def dump_record(meta: BagMetadata) -> str:
    """Return the ``serialized_metadata`` text of the MCAP ``rosbag2`` record (no top key)."""
    return yaml.safe_dump(to_dict(meta), sort_keys=False, default_flow_style=False)


def dump_file(meta: BagMetadata) -> str:
    """Return the text of a bag directory's ``metadata.yaml``."""
    return yaml.safe_dump({TOP_KEY: to_dict(meta)}, sort_keys=False, default_flow_style=False)


def write_file(directory: Path, meta: BagMetadata) -> None:
    """Write ``<directory>/metadata.yaml`` atomically (temporary file, then rename)."""
    tmp = directory / (METADATA_FILE + '.tmp')
    tmp.write_text(dump_file(meta))
    tmp.replace(directory / METADATA_FILE)


def _ns(mapping: Any, key: str, inner: str, source: str) -> int:
    try:
        return int(mapping[key][inner])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f'{source}: key {key}.{inner}: expected an integer') from exc


def parse(doc: Any, source: str) -> BagMetadata:
    """Parse a BagMetadata mapping (with or without the top-level key).

    Raises
    ------
    ValueError
        Naming `source` and the key when a required field is missing or malformed.

    """
    if isinstance(doc, dict) and TOP_KEY in doc:
        doc = doc[TOP_KEY]
    if not isinstance(doc, dict):
        raise ValueError(f'{source}: expected a BagMetadata mapping')
    if 'version' not in doc:
        raise ValueError(f'{source}: key version: missing')
    topics = []
    for i, item in enumerate(doc.get('topics_with_message_count') or []):
        try:
            tm = item['topic_metadata']
            topics.append(TopicMetadata(
                name=str(tm['name']), type_name=str(tm['type']),
                serialization_format=str(tm.get('serialization_format', 'cdr')),
                offered_qos_profiles=tuple(parse_offers(tm.get('offered_qos_profiles'))),
                type_description_hash=str(tm.get('type_description_hash') or ''),
                message_count=int(item.get('message_count', 0))))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f'{source}: key topics_with_message_count[{i}]: {exc}') from exc
    files = []
    for i, item in enumerate(doc.get('files') or []):
        files.append(FileMetadata(
            path=str(item['path']),
            starting_time_ns=_ns(item, 'starting_time', 'nanoseconds_since_epoch',
                                 f'{source}: files[{i}]'),
            duration_ns=_ns(item, 'duration', 'nanoseconds', f'{source}: files[{i}]'),
            message_count=int(item.get('message_count', 0))))
    known = {'version', 'storage_identifier', 'duration', 'starting_time', 'message_count',
             'topics_with_message_count', 'compression_format', 'compression_mode',
             'relative_file_paths', 'files', 'custom_data', 'ros_distro'}
    return BagMetadata(
        version=int(doc['version']),
        storage_identifier=str(doc.get('storage_identifier', '')),
        starting_time_ns=_ns(doc, 'starting_time', 'nanoseconds_since_epoch', source)
        if 'starting_time' in doc else EMPTY_START_NS,
        duration_ns=_ns(doc, 'duration', 'nanoseconds', source) if 'duration' in doc else 0,
        message_count=int(doc.get('message_count', 0)),
        topics=tuple(topics), files=tuple(files),
        relative_file_paths=tuple(str(p) for p in doc.get('relative_file_paths') or ()),
        compression_format=str(doc.get('compression_format') or ''),
        compression_mode=str(doc.get('compression_mode') or ''),
        custom_data=doc.get('custom_data') or None,
        ros_distro=str(doc.get('ros_distro') or ''),
        extra={k: v for k, v in doc.items() if k not in known})


def parse_text(text: str, source: str) -> BagMetadata:
    """Parse BagMetadata YAML text; `source` names the file or record in errors."""
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f'{source}: not valid YAML: {exc}') from exc
    return parse(doc, source)
