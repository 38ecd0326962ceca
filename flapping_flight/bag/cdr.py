"""Vectorized CDR decoding of many messages of one type into numpy columns.

Owns a small parser for concatenated ``ros2msg`` definitions and a decoder that turns a list of
CDR payloads (XCDR1 as ROS 2 writes it: 4-byte encapsulation header, primitives aligned to their
size relative to the byte after it) into one array per numeric leaf field. The layout of a
message (where each leaf sits) depends only on its string lengths and sequence counts; messages
whose payload length and those length fields equal a template message share its layout, so each
leaf of the whole group is cut out of one ``(n, length)`` byte matrix at once. A topic with a
constant frame id and array sizes is one group. Strings are skipped (not numeric). ROS-free.
"""

from __future__ import annotations

from dataclasses import dataclass
import re
import struct
from typing import Sequence

import numpy as np
import numpy.typing as npt

from . import msgdefs

PRIMITIVE_DTYPES = {
    'bool': ('?', 1), 'byte': ('u1', 1), 'char': ('u1', 1), 'int8': ('i1', 1),
    'uint8': ('u1', 1), 'int16': ('i2', 2), 'uint16': ('u2', 2), 'int32': ('i4', 4),
    'uint32': ('u4', 4), 'int64': ('i8', 8), 'uint64': ('u8', 8), 'float32': ('f4', 4),
    'float64': ('f8', 8)}
STRING_TYPES = ('string', 'wstring')
EMPTY_MEMBER = 'structure_needs_at_least_one_member'
_TIME = (('sec', 'int32', None, False), ('nanosec', 'uint32', None, False))
_FIELD_RE = re.compile(
    r'^([A-Za-z][A-Za-z0-9_/]*)(?:<=\d+)?(?:\[(<=)?(\d*)\])?\s+([A-Za-z][A-Za-z0-9_]*)\s*(.*)$')
_MAX_TEMPLATES = 32  # layouts tried per payload length before decoding one message at a time


class UnsupportedDefinition(ValueError):
    """A definition this decoder cannot lay out (wstring, unknown type, malformed line)."""


@dataclass(frozen=True, slots=True)
class FieldDef:
    """One field: name, base type (primitive, string or ``pkg/Type``), array shape."""

    name: str
    base: str
    size: int | None     # fixed array length, bound of a bounded sequence, or None
    sequence: bool       # True for T[] and T[<=N]


Definitions = dict[str, tuple[FieldDef, ...]]


def _parse_fields(text: str, package: str, source: str) -> tuple[FieldDef, ...]:
    fields = []
    for raw in text.split('\n'):
        line = raw.strip()
        if not line or line.startswith('#'):
            continue
        m = _FIELD_RE.match(line)
        if m is None:
            raise UnsupportedDefinition(f'{source}: cannot parse definition line {raw!r}')
        token, bounded, size_text, name, rest = m.groups()
        if rest.startswith('='):
            continue  # a constant
        is_array = '[' in line.split()[0]
        sequence = is_array and (bounded is not None or size_text == '')
        size = int(size_text) if size_text else None
        if token in PRIMITIVE_DTYPES or token in STRING_TYPES:
            base = token
        elif '/' in token:
            pkg, _, type_name = msgdefs.split_type(token)
            base = f'{pkg}/{type_name}'
        else:
            base = f'{package}/{token}'
        fields.append(FieldDef(name, base, size if is_array else None, sequence))
    if not fields:
        fields.append(FieldDef(EMPTY_MEMBER, 'uint8', None, False))
    return tuple(fields)


def parse_definitions(type_name: str, text: str) -> tuple[str, Definitions]:
    """Parse a concatenated definition; return (key of the main type, definitions by key)."""
    main, deps = msgdefs.split_blocks(text)
    key = msgdefs.short_name(type_name)
    defs: Definitions = {key: _parse_fields(main, key.split('/')[0], type_name)}
    for name, body in deps.items():
        defs.setdefault(name, _parse_fields(body, name.split('/')[0], f'{type_name} ({name})'))
    for time_type in ('builtin_interfaces/Time', 'builtin_interfaces/Duration'):
        defs.setdefault(time_type, tuple(FieldDef(*f) for f in _TIME))
    # Resolve bare ROS 1 style "Header" and check every referenced type exists.
    for owner, fields in list(defs.items()):
        fixed = []
        for f in fields:
            base = f.base
            if base not in PRIMITIVE_DTYPES and base not in STRING_TYPES and base not in defs:
                if base.endswith('/Header') and 'std_msgs/Header' in defs:
                    base = 'std_msgs/Header'
                else:
                    raise UnsupportedDefinition(
                        f'{type_name}: field {owner}.{f.name} has type {f.base}, which the '
                        f'definition does not contain')
            if base == 'wstring':
                raise UnsupportedDefinition(f'{type_name}: wstring fields are not supported')
            fixed.append(FieldDef(f.name, base, f.size, f.sequence))
        defs[owner] = tuple(fixed)
    return key, defs


@dataclass(slots=True)
class _Layout:
    checks: list[tuple[int, int]]                    # (offset, uint32 value) of length fields
    leaves: list[tuple[str, str, int, tuple[int, ...]]]   # (name, dtype, offset, shape)


def _layout(defs: Definitions, key: str, buf: bytes) -> _Layout:
    """Walk one payload and return where every numeric leaf and length field is."""
    little = buf[1] == 1
    u32 = struct.Struct('<I' if little else '>I').unpack_from
    n = len(buf)
    checks: list[tuple[int, int]] = []
    leaves: list[tuple[str, str, int, tuple[int, ...]]] = []

    def align(pos: int, size: int) -> int:
        return pos + (-(pos - 4)) % size

    def read_len(pos: int) -> tuple[int, int]:
        pos = align(pos, 4)
        if pos + 4 > n:
            raise ValueError('payload shorter than its definition')
        value = u32(buf, pos)[0]
        checks.append((pos, value))
        return pos + 4, value

    def walk(type_key: str, prefix: str, pos: int) -> int:
        for f in defs[type_key]:
            name = prefix + f.name
            count = f.size
            if f.sequence:
                pos, count = read_len(pos)
            if f.base in PRIMITIVE_DTYPES:
                code, size = PRIMITIVE_DTYPES[f.base]
                if count is None:
                    pos = align(pos, size)
                    leaves.append((name, code, pos, ()))
                    pos += size
                elif count == 0:
                    leaves.append((name, code, pos, (0,)))
                else:
                    pos = align(pos, size)
                    leaves.append((name, code, pos, (count,)))
                    pos += size * count
                if pos > n:
                    raise ValueError('payload shorter than its definition')
            elif f.base in STRING_TYPES:
                for _ in range(1 if count is None else count):
                    pos, length = read_len(pos)
                    pos += length
                    if pos > n:
                        raise ValueError('payload shorter than its definition')
            elif count is None:
                pos = walk(f.base, name + '.', pos)
            else:
                for i in range(count):
                    pos = walk(f.base, f'{name}[{i}].', pos)
        return pos

    walk(key, '', 4)
    return _Layout(checks, leaves)


def _extract(block: npt.NDArray[np.uint8], layout: _Layout,
             little: bool) -> dict[str, np.ndarray]:
    out = {}
    order = '<' if little else '>'
    m = block.shape[0]
    for name, code, offset, shape in layout.leaves:
        dtype = np.dtype(code if code in ('?', 'u1', 'i1') else order + code)
        count = int(np.prod(shape)) if shape else 1
        if count == 0:
            out[name] = np.zeros((m,) + shape, dtype=dtype.newbyteorder('='))
            continue
        cols = np.ascontiguousarray(block[:, offset:offset + dtype.itemsize * count])
        values = cols.view(dtype).reshape((m,) + shape)
        out[name] = values.astype(dtype.newbyteorder('='), copy=False)
    return out


def _matches(block: npt.NDArray[np.uint8], header: bytes, layout: _Layout,
             little: bool) -> npt.NDArray[np.bool_]:
    ok = (block[:, :4] == np.frombuffer(header, dtype=np.uint8)).all(axis=1)
    dtype = np.dtype('<u4' if little else '>u4')
    for offset, value in layout.checks:
        col = np.ascontiguousarray(block[:, offset:offset + 4]).view(dtype)[:, 0]
        ok &= col == value
    return ok


@dataclass(slots=True)
class DecodedColumns:
    """Numeric leaves of many messages: ``fields[name]`` has one row per decoded message."""

    fields: dict[str, np.ndarray]
    decoded: npt.NDArray[np.bool_]   # (n,) False for payloads that did not fit the definition


def decode_columns(type_name: str, definition: str,
                   payloads: Sequence[bytes]) -> DecodedColumns:
    """Decode `payloads` (CDR with header) of one type into per-leaf numpy columns.

    Rows of messages that do not fit the definition are left out (see ``decoded``). A leaf whose
    shape changes between messages (a sequence of varying length) becomes an object array of
    per-message arrays; a leaf present only in some messages (a sequence of structs) becomes
    float64 with NaN where absent.

    Raises
    ------
    UnsupportedDefinition
        When the definition cannot be parsed or laid out.

    """
    key, defs = parse_definitions(type_name, definition)
    n = len(payloads)
    decoded = np.zeros(n, dtype=bool)
    groups: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []
    partitions: dict[tuple[int, bytes], list[int]] = {}
    for i, data in enumerate(payloads):
        partitions.setdefault((len(data), bytes(data[:4])), []).append(i)
    for (length, header), members in partitions.items():
        idx = np.asarray(members, dtype=np.int64)
        if length < 4 or header[0] != 0 or header[1] not in (0, 1):
            continue
        little = header[1] == 1
        block = np.frombuffer(b''.join(payloads[i] for i in members),
                              dtype=np.uint8).reshape(len(members), length)
        remaining = np.ones(len(members), dtype=bool)
        tries = 0
        while remaining.any():
            first = int(np.flatnonzero(remaining)[0])
            try:
                layout = _layout(defs, key, payloads[members[first]])
            except ValueError:
                remaining[first] = False
                continue
            if tries < _MAX_TEMPLATES:
                ok = remaining & _matches(block, header, layout, little)
            else:
                ok = np.zeros(len(members), dtype=bool)
                ok[first] = True
            tries += 1
            remaining &= ~ok
            groups.append((idx[ok], _extract(block[ok], layout, little)))
            decoded[idx[ok]] = True
    return DecodedColumns(_merge(groups, n), decoded)


def _merge(groups: list[tuple[np.ndarray, dict[str, np.ndarray]]],
           n: int) -> dict[str, np.ndarray]:
    names: list[str] = []
    for _, leaves in groups:
        for name in leaves:
            if name not in names:
                names.append(name)
    out: dict[str, np.ndarray] = {}
    for name in names:
        parts = [(idx, leaves.get(name)) for idx, leaves in groups]
        present = [p for p in parts if p[1] is not None]
        shapes = {p[1].shape[1:] for p in present}
        dtypes = {p[1].dtype for p in present}
        if len(shapes) == 1 and len(present) == len(parts):
            dtype = dtypes.pop() if len(dtypes) == 1 else np.dtype(np.float64)
            col = np.zeros((n,) + shapes.pop(), dtype=dtype)
            for idx, values in parts:
                col[idx] = values
        elif len(shapes) == 1:
            col = np.full((n,) + shapes.pop(), np.nan)
            for idx, values in present:
                col[idx] = values
        else:
            col = np.empty(n, dtype=object)
            for idx, values in present:
                for row, value in zip(idx, values):
                    col[row] = value
        out[name] = col
    return out
