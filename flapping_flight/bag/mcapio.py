"""Low-level MCAP file access for the bag reader: index a file, then stream its messages.

Owns the byte-level walk over an MCAP file (memory-mapped). A complete file is indexed from its
summary section (schemas, channels, statistics, chunk and metadata indexes); a file without a
usable summary (a writer killed mid-run, a file cut short) is indexed by a linear scan that keeps
every record up to the first damaged one and says where it stopped. Messages are streamed from
chunks with a tight record loop (about 1 us per message), optionally in log-time order across
overlapping chunks. Uses the ``mcap`` package's record classes for the rare non-message records;
no ROS import.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import heapq
import io
import mmap
from pathlib import Path
import struct
from typing import Iterator

from mcap.data_stream import ReadDataStream
from mcap.records import Channel, ChunkIndex, Metadata, MetadataIndex, Schema, Statistics

MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = (
    0x01, 0x02, 0x03, 0x04, 0x05, 0x06)
OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_DATA_END = (
    0x08, 0x0B, 0x0C, 0x0D, 0x0F)
FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4
_REC = struct.Struct('<BQ')
_MSG = struct.Struct('<HIQQ')
_CHUNK_HEAD = struct.Struct('<QQQI')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')


class McapFormatError(ValueError):
    """The file is not MCAP at all (bad magic), as opposed to cut short."""


@dataclass(slots=True)
class ChunkRef:
    """Where a chunk's records are: byte range of the Chunk record, its log-time span."""

    offset: int
    start_ns: int
    end_ns: int


@dataclass(slots=True)
class RawMessage:
    """One message as stored: channel id, times [ns], CDR bytes."""

    channel_id: int
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass
class FileIndex:
    """What a file holds, without its message payloads."""

    path: Path
    profile: str = ''
    library: str = ''
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    chunks: list[ChunkRef] = field(default_factory=list)
    loose_messages: list[RawMessage] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    damage: str | None = None
    size: int = 0


def _stream(body: bytes | memoryview) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(bytes(body)))


def _decompress(compression: str, data: memoryview, size: int) -> bytes | memoryview:
    if compression == '':
        return data
    if compression == 'zstd':
        import zstandard
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == 'lz4':
        import lz4.frame
        return lz4.frame.decompress(bytes(data))
    raise ValueError(f'unsupported chunk compression {compression!r}')


def _chunk_records(mm: mmap.mmap | bytes, offset: int) -> tuple[int, int, bytes | memoryview]:
    """Return (start_ns, end_ns, decompressed records) of the Chunk record at `offset`."""
    view = memoryview(mm)
    opcode, length = _REC.unpack_from(mm, offset)
    p = offset + 9
    start, end, usize, _crc = _CHUNK_HEAD.unpack_from(mm, p)
    p += _CHUNK_HEAD.size
    (clen,) = _U32.unpack_from(mm, p)
    compression = bytes(view[p + 4:p + 4 + clen]).decode()
    p += 4 + clen
    (rlen,) = _U64.unpack_from(mm, p)
    p += 8
    if p + rlen > offset + 9 + length or p + rlen > len(mm):
        raise ValueError('chunk records run past the chunk')
    return start, end, _decompress(compression, view[p:p + rlen], usize)


def iter_chunk_messages(data: bytes | memoryview, wanted: frozenset[int] | None,
                        index: FileIndex | None = None) -> Iterator[RawMessage]:
    """Yield the messages of decompressed chunk records; collect schemas/channels into `index`."""
    n = len(data)
    p = 0
    unpack_rec = _REC.unpack_from
    unpack_msg = _MSG.unpack_from
    while p < n:
        opcode, length = unpack_rec(data, p)
        body = p + 9
        p = body + length
        if p > n:
            raise ValueError('record runs past the end of its chunk')
        if opcode == OP_MESSAGE:
            channel, _seq, log_time, pub_time = unpack_msg(data, body)
            if wanted is None or channel in wanted:
                yield RawMessage(channel, log_time, pub_time, bytes(data[body + 22:p]))
        elif index is not None and opcode == OP_SCHEMA:
            schema = Schema.read(_stream(data[body:p]))
            index.schemas.setdefault(schema.id, schema)
        elif index is not None and opcode == OP_CHANNEL:
            channel_rec = Channel.read(_stream(data[body:p]))
            index.channels.setdefault(channel_rec.id, channel_rec)


def _read_header(mm: mmap.mmap, index: FileIndex) -> int:
    if len(mm) < len(MAGIC) or mm[:len(MAGIC)] != MAGIC:
        raise McapFormatError(f'{index.path}: not an MCAP file (bad magic)')
    p = len(MAGIC)
    if len(mm) >= p + 9:
        opcode, length = _REC.unpack_from(mm, p)
        if opcode == OP_HEADER and p + 9 + length <= len(mm):
            s = _stream(mm[p + 9:p + 9 + length])
            index.profile = s.read_prefixed_string()
            index.library = s.read_prefixed_string()
            return p + 9 + length
    return p


def _read_summary(mm: mmap.mmap, index: FileIndex) -> bool:
    """Fill `index` from the summary section; return False when there is none to use."""
    size = len(mm)
    footer_at = size - len(MAGIC) - FOOTER_RECORD_SIZE
    if footer_at < len(MAGIC) or mm[size - len(MAGIC):] != MAGIC or mm[footer_at] != OP_FOOTER:
        return False
    summary_start, _ = struct.unpack_from('<QQ', mm, footer_at + 9)
    if summary_start == 0 or summary_start >= footer_at:
        return False
    p = summary_start
    stats = None
    metadata_offsets = []
    while p < footer_at:
        opcode, length = _REC.unpack_from(mm, p)
        body, p = p + 9, p + 9 + length
        if p > footer_at:
            break
        if opcode == OP_SCHEMA:
            schema = Schema.read(_stream(mm[body:p]))
            index.schemas[schema.id] = schema
        elif opcode == OP_CHANNEL:
            channel = Channel.read(_stream(mm[body:p]))
            index.channels[channel.id] = channel
        elif opcode == OP_STATISTICS:
            stats = Statistics.read(_stream(mm[body:p]))
        elif opcode == OP_CHUNK_INDEX:
            ci = ChunkIndex.read(_stream(mm[body:p]))
            index.chunks.append(ChunkRef(ci.chunk_start_offset, ci.message_start_time,
                                         ci.message_end_time))
        elif opcode == OP_METADATA_INDEX:
            metadata_offsets.append(MetadataIndex.read(_stream(mm[body:p])).offset)
    if p != footer_at or not index.chunks or stats is None:
        index.schemas.clear()
        index.channels.clear()
        index.chunks.clear()
        return False
    index.counts = dict(stats.channel_message_counts)
    if stats.message_count:
        index.start_ns, index.end_ns = stats.message_start_time, stats.message_end_time
    for offset in metadata_offsets:
        opcode, length = _REC.unpack_from(mm, offset)
        if opcode == OP_METADATA:
            index.metadata.append(Metadata.read(_stream(mm[offset + 9:offset + 9 + length])))
    index.chunks.sort(key=lambda c: (c.start_ns, c.offset))
    return True


def _note_time(index: FileIndex, t: int) -> None:
    if index.start_ns is None or t < index.start_ns:
        index.start_ns = t
    if index.end_ns is None or t > index.end_ns:
        index.end_ns = t


def _scan(mm: mmap.mmap, index: FileIndex, p: int) -> None:
    """Index by walking every record; stop at the first damaged one and record where."""
    size = len(mm)
    while True:
        if p == size:
            index.damage = f'ends at byte {p} without a footer'
            return
        if p + 9 > size:
            index.damage = f'cut inside a record header at byte {p} of {size}'
            return
        opcode, length = _REC.unpack_from(mm, p)
        body, end = p + 9, p + 9 + length
        if end > size:
            index.damage = (f'cut inside a record (opcode 0x{opcode:02x}) at byte {p} of {size}: '
                            f'{end - size} bytes missing')
            return
        try:
            if opcode == OP_CHUNK:
                start, stop, records = _chunk_records(mm, p)
                counted = 0
                for msg in iter_chunk_messages(records, None, index):
                    index.counts[msg.channel_id] = index.counts.get(msg.channel_id, 0) + 1
                    _note_time(index, msg.log_time_ns)
                    counted += 1
                if counted:
                    index.chunks.append(ChunkRef(p, start, stop))
            elif opcode == OP_SCHEMA:
                schema = Schema.read(_stream(mm[body:end]))
                index.schemas.setdefault(schema.id, schema)
            elif opcode == OP_CHANNEL:
                channel = Channel.read(_stream(mm[body:end]))
                index.channels.setdefault(channel.id, channel)
            elif opcode == OP_MESSAGE:
                channel_id, _seq, log_time, pub_time = _MSG.unpack_from(mm, body)
                index.loose_messages.append(
                    RawMessage(channel_id, log_time, pub_time, bytes(mm[body + 22:end])))
                index.counts[channel_id] = index.counts.get(channel_id, 0) + 1
                _note_time(index, log_time)
            elif opcode == OP_METADATA:
                index.metadata.append(Metadata.read(_stream(mm[body:end])))
            elif opcode in (OP_DATA_END, OP_FOOTER):
                index.damage = (f'no usable summary section (data ends at byte {p}); every '
                                f'chunk was recovered by scanning')
                return
        except Exception as exc:  # noqa: BLE001 - any decoding failure is damage here
            index.damage = f'damaged record (opcode 0x{opcode:02x}) at byte {p}: {exc}'
            return
        p = end


def _log_time(m: RawMessage) -> int:
    return m.log_time_ns


class McapFile:
    """An open, memory-mapped MCAP file with its `FileIndex`."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh = open(self.path, 'rb')
        size = self.path.stat().st_size
        self.index = FileIndex(self.path, size=size)
        if size == 0:
            self._fh.close()
            raise McapFormatError(f'{self.path}: empty file')
        self._mm = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)
        first = _read_header(self._mm, self.index)
        if not _read_summary(self._mm, self.index):
            _scan(self._mm, self.index, first)
            self.index.chunks.sort(key=lambda c: (c.start_ns, c.offset))

    def close(self) -> None:
        """Release the mapping and the file."""
        if self._mm is not None:
            self._mm.close()
            self._mm = None
            self._fh.close()

    def chunk_messages(self, chunk: ChunkRef,
                       wanted: frozenset[int] | None) -> Iterator[RawMessage]:
        """Yield a chunk's messages in file order (only `wanted` channels if given)."""
        _, _, records = _chunk_records(self._mm, chunk.offset)
        return iter_chunk_messages(records, wanted)

    def collect(self, wanted: frozenset[int],
                into: dict[int, tuple[list[int], list[int], list[bytes]]]) -> None:
        """Append (log times, publish times, payloads) of `wanted` channels, in file order."""
        for m in self.index.loose_messages:
            if m.channel_id in wanted:
                log, pub, data = into[m.channel_id]
                log.append(m.log_time_ns)
                pub.append(m.publish_time_ns)
                data.append(m.data)
        unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
        for chunk in self.index.chunks:
            _, _, records = _chunk_records(self._mm, chunk.offset)
            n = len(records)
            p = 0
            while p < n:
                opcode, length = unpack_rec(records, p)
                body = p + 9
                p = body + length
                if opcode == OP_MESSAGE:
                    channel, _seq, log_time, pub_time = unpack_msg(records, body)
                    if channel in wanted:
                        log, pub, data = into[channel]
                        log.append(log_time)
                        pub.append(pub_time)
                        data.append(bytes(records[body + 22:p]))
            if p > n:
                raise ValueError(f'{self.path}: record runs past the end of its chunk')

    def messages(self, wanted: frozenset[int] | None = None,
                 ordered: bool = True) -> Iterator[RawMessage]:
        """Yield messages, in log-time order if `ordered` (else in file order, faster)."""
        loose = [m for m in self.index.loose_messages if wanted is None or m.channel_id in wanted]
        if not ordered:
            yield from loose
            for chunk in self.index.chunks:
                yield from self.chunk_messages(chunk, wanted)
            return
        chunks = self.index.chunks
        if not loose and all(chunks[k].start_ns >= chunks[k - 1].end_ns
                             for k in range(1, len(chunks))):
            for chunk in chunks:
                batch = list(self.chunk_messages(chunk, wanted))
                if any(batch[k].log_time_ns < batch[k - 1].log_time_ns
                       for k in range(1, len(batch))):
                    batch.sort(key=_log_time)
                yield from batch
            return
        heap: list[tuple[int, int, RawMessage]] = []
        seq = 0
        for m in loose:
            heap.append((m.log_time_ns, seq, m))
            seq += 1
        heapq.heapify(heap)
        i = 0
        while i < len(chunks) or heap:
            while i < len(chunks) and (not heap or chunks[i].start_ns <= heap[0][0]):
                for m in self.chunk_messages(chunks[i], wanted):
                    heapq.heappush(heap, (m.log_time_ns, seq, m))
                    seq += 1
                i += 1
            if heap:
                yield heapq.heappop(heap)[2]

    def __enter__(self) -> 'McapFile':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
