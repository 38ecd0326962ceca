"""ROS 2 message definitions as rosbag2 stores them in MCAP schemas (MCAP_ROSBAG2.md 2, 9).

Owns: finding ``share/<pkg>/msg/<Type>.msg`` and ``.srv`` files, building the concatenated
``ros2msg`` text exactly as rosbag2's ``LocalMessageDefinitionSource::get_full_text`` does (byte
identical for the fixture types), a real ``<Srv>_Event`` definition for service-event channels,
the REP-2011 type hashes from the ``.json`` files, and splitting a concatenated text back into its
blocks. ROS-free: reads only the interface text files, never imports rclpy.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path
import re
import sys

SEPARATOR = '=' * 80
PRIMITIVES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
    'uint32', 'int64', 'uint64', 'string'))
SERVICE_EVENT_SUFFIX = '/_service_event'
EVENT_INFO_TYPE = 'service_msgs/ServiceEventInfo'

# The field-type regex of local_message_definition_source.cpp.
_DEP_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_SPLIT_RE = re.compile(r'^={3,}\s*$', re.MULTILINE)
_MSG_HEADER_RE = re.compile(r'^(MSG|SRV):\s*(\S+)\s*$')

# Fallback texts for the two definitions every service event needs, used only when neither the
# bag nor the local install provides them (copied from the Jazzy service_msgs and
# builtin_interfaces packages, comments dropped).
_FALLBACK_TEXTS = {
    'service_msgs/ServiceEventInfo': (
        'uint8 REQUEST_SENT = 0\nuint8 REQUEST_RECEIVED = 1\nuint8 RESPONSE_SENT = 2\n'
        'uint8 RESPONSE_RECEIVED = 3\nuint8 event_type\nbuiltin_interfaces/Time stamp\n'
        'char[16] client_gid\nint64 sequence_number\n'),
    'builtin_interfaces/Time': 'int32 sec\nuint32 nanosec\n',
    'builtin_interfaces/Duration': 'int32 sec\nuint32 nanosec\n',
}


class DefinitionNotFound(LookupError):
    """No interface file for a type was found in any share directory."""


def share_dirs() -> tuple[Path, ...]:
    """Return the ``share`` folders searched: ``sys.prefix/share``, then ``$AMENT_PREFIX_PATH``."""
    dirs = [Path(sys.prefix) / 'share']
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / 'share')
    seen: list[Path] = []
    for d in dirs:
        if d not in seen:
            seen.append(d)
    return tuple(seen)


def split_type(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/msg/Type``, ``pkg/srv/Type`` or ``pkg/Type`` into (pkg, kind, name)."""
    parts = type_name.strip('/').split('/')
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    if len(parts) == 2:
        return parts[0], 'msg', parts[1]
    raise ValueError(f'malformed ROS type name {type_name!r} (expected pkg/msg/Type)')


def short_name(type_name: str) -> str:
    """Return ``pkg/Type`` for ``pkg/msg/Type`` (the form used in MSG: blocks)."""
    pkg, _, name = split_type(type_name)
    return f'{pkg}/{name}'


def is_service_event(topic: str, type_name: str) -> bool:
    """Return True for a service-event channel (rosbag2's ``service_utils.cpp`` test)."""
    return (topic.endswith(SERVICE_EVENT_SUFFIX) and '/srv/' in type_name
            and type_name.endswith('_Event'))


def _find_file(pkg: str, kind: str, name: str, suffix: str) -> Path:
    for share in share_dirs():
        path = share / pkg / kind / f'{name}{suffix}'
        if path.is_file():
            return path
    raise DefinitionNotFound(
        f'no {pkg}/{kind}/{name}{suffix} in {", ".join(str(d) for d in share_dirs())}')


@functools.lru_cache(maxsize=None)
def raw_text(type_name: str) -> str:
    """Return the unchanged text of a ``.msg`` (or ``.srv`` for ``pkg/srv/X``) file."""
    pkg, kind, name = split_type(type_name)
    return _find_file(pkg, kind, name, '.srv' if kind == 'srv' else '.msg').read_text()


def dependencies(text: str, package: str) -> list[str]:
    """Return the sorted non-primitive field types of a definition, package-qualified."""
    deps = set()
    for match in _DEP_RE.finditer(text):
        token = match.group(1)
        if token in PRIMITIVES:
            continue
        deps.add(token if '/' in token else f'{package}/{token}')
    return sorted(deps)


def _full_text(text: str, package: str, lookup) -> str:
    seen: set[str] = set()

    def append(body: str, pkg: str) -> str:
        result = body
        for dep in dependencies(body, pkg):
            if dep in seen:
                continue
            seen.add(dep)
            dep_pkg = split_type(dep)[0]
            result += f'\n{SEPARATOR}\nMSG: {dep}\n' + append(lookup(dep), dep_pkg)
        return result

    return append(text, package)


def message_definition(type_name: str) -> str:
    """Return the concatenated ``ros2msg`` definition of ``pkg/msg/Type``.

    Raises
    ------
    DefinitionNotFound
        When the ``.msg`` file of the type or of one of its dependencies is not installed.

    """
    pkg, kind, _ = split_type(type_name)
    if kind != 'msg':
        raise ValueError(f'{type_name!r} is not a message type (use service_event_definition)')
    return _full_text(raw_text(type_name), pkg, raw_text)


def split_srv(text: str) -> tuple[str, str]:
    """Split a ``.srv`` text at its ``---`` line into (request text, response text)."""
    lines = text.split('\n')
    for i, line in enumerate(lines):
        if line.strip() == '---':
            return '\n'.join(lines[:i]) + ('\n' if i else ''), '\n'.join(lines[i + 1:])
    raise ValueError('service definition has no --- line between request and response')


def service_event_definition(event_type: str) -> str:
    """Return a real ``ros2msg`` definition of ``pkg/srv/<Srv>_Event`` (MCAP_ROSBAG2.md 9).

    The main text holds the three Event fields; ``MSG:`` blocks follow for
    ``service_msgs/ServiceEventInfo``, ``builtin_interfaces/Time``, ``pkg/<Srv>_Request``,
    ``pkg/<Srv>_Response`` and their dependencies, in rosbag2's sorted depth-first order.
    """
    pkg, kind, name = split_type(event_type)
    if kind != 'srv' or not name.endswith('_Event'):
        raise ValueError(f'{event_type!r} is not a service event type (pkg/srv/Name_Event)')
    srv = name[:-len('_Event')]
    request, response = split_srv(raw_text(f'{pkg}/srv/{srv}'))
    parts = {f'{pkg}/{srv}_Request': request, f'{pkg}/{srv}_Response': response}
    main = (f'{EVENT_INFO_TYPE} info\n{pkg}/{srv}_Request[<=1] request\n'
            f'{pkg}/{srv}_Response[<=1] response\n')

    def lookup(dep: str) -> str:
        return parts[dep] if dep in parts else raw_text(dep)

    return _full_text(main, pkg, lookup)


def definition_for(type_name: str) -> str:
    """Return the schema text for a topic type: a message or a service-event type."""
    pkg, kind, name = split_type(type_name)
    if kind == 'srv':
        return service_event_definition(type_name)
    return message_definition(type_name)


def type_hash(type_name: str) -> str:
    """Return the ``RIHS01_...`` hash of a type from its installed ``.json``, or ``''``."""
    pkg, kind, name = split_type(type_name)
    base = name[:-len('_Event')] if kind == 'srv' and name.endswith('_Event') else name
    try:
        path = _find_file(pkg, kind, base, '.json')
        hashes = json.loads(path.read_text())['type_hashes']
    except (DefinitionNotFound, OSError, ValueError, KeyError):
        return ''
    wanted = f'{pkg}/{kind}/{name}'
    for entry in hashes:
        if entry.get('type_name') == wanted:
            return str(entry.get('hash_string', ''))
    return ''


def split_blocks(text: str) -> tuple[str, dict[str, str]]:
    """Split a concatenated definition into (main text, {dependency name: text}).

    Accepts duplicate ``MSG:`` blocks (the first copy is kept) and the Jazzy service header
    (``SRV: pkg/srv/Name`` first block), which is returned as the main text.
    """
    chunks = _SPLIT_RE.split(text)
    main = None
    deps: dict[str, str] = {}
    for chunk in chunks:
        body = chunk.lstrip('\n')
        first, _, rest = body.partition('\n')
        match = _MSG_HEADER_RE.match(first)
        if match is None:
            if main is None:
                main = chunk
            continue
        if match.group(1) == 'SRV':
            main = rest
            continue
        deps.setdefault(_normalize(match.group(2)), rest)
    return main or '', deps


def _normalize(name: str) -> str:
    pkg, _, base = split_type(name)
    return f'{pkg}/{base}'


def fallback_text(name: str) -> str | None:
    """Return the built-in text of a definition every service event needs, if it is one."""
    return _FALLBACK_TEXTS.get(_normalize(name))


def _has_fields(text: str) -> bool:
    for raw in text.split('\n'):
        line = raw.strip()
        if not line or line.startswith('#'):
            continue
        tokens = line.split(None, 2)
        if len(tokens) >= 2 and '=' not in tokens[1] and not (
                len(tokens) == 3 and tokens[2].lstrip().startswith('=')):
            return True
    return False


def with_empty_members(text: str) -> str:
    """Give every field-less block the one ``uint8`` member rosidl serializes for it."""
    out = []
    for block in re.split(r'(^={3,}\s*$)', text, flags=re.MULTILINE):
        if _SPLIT_RE.fullmatch(block) is None:
            body = block.lstrip('\n')
            first, _, rest = body.partition('\n')
            fields = rest if _MSG_HEADER_RE.match(first) else body
            if not _has_fields(fields):
                block = block.rstrip('\n') + '\nuint8 structure_needs_at_least_one_member\n'
        out.append(block)
    return ''.join(out)


def event_decoding_definition(event_type: str, schema_text: str = '') -> tuple[str, str]:
    """Return (alias type name, definition) with which ``mcap_ros2`` decodes a service event.

    ``mcap_ros2`` rejects names with ``_`` (``AddTwoInts_Event``), and rosbag2 stores only the
    ``.srv`` text for these channels (MCAP_ROSBAG2.md section 9), so the definition is rebuilt as
    ``pkg/msg/<Srv>Event`` with fields of types ``<Srv>Request`` and ``<Srv>Response``. The
    request and response come from the locally installed ``.srv`` when there is one, else from
    the bag's schema text (a bare ``.srv`` text, a Jazzy ``SRV:`` text, or our ``_Event`` text);
    dependency blocks from the bag are used before local files.

    Raises
    ------
    DefinitionNotFound
        When neither the install nor the schema text holds the service definition.

    """
    pkg, kind, name = split_type(event_type)
    if kind != 'srv' or not name.endswith('_Event'):
        raise ValueError(f'{event_type!r} is not a service event type (pkg/srv/Name_Event)')
    srv = name[:-len('_Event')]
    main, blocks = split_blocks(schema_text) if schema_text else ('', {})
    try:
        request, response = split_srv(raw_text(f'{pkg}/srv/{srv}'))
    except DefinitionNotFound:
        if any(line.strip() == '---' for line in main.split('\n')):
            request, response = split_srv(main)
        elif f'{pkg}/{srv}_Request' in blocks and f'{pkg}/{srv}_Response' in blocks:
            request, response = blocks[f'{pkg}/{srv}_Request'], blocks[f'{pkg}/{srv}_Response']
        else:
            raise
    alias_request, alias_response = f'{pkg}/{srv}Request', f'{pkg}/{srv}Response'
    parts = {alias_request: request, alias_response: response}

    def lookup(dep: str) -> str:
        if dep in parts:
            return parts[dep]
        if dep in blocks:
            return blocks[dep]
        try:
            return raw_text(dep)
        except DefinitionNotFound:
            text = fallback_text(dep)
            if text is None:
                raise
            return text

    text = _full_text(f'{EVENT_INFO_TYPE} info\n{alias_request}[<=1] request\n'
                      f'{alias_response}[<=1] response\n', pkg, lookup)
    return f'{pkg}/msg/{srv}Event', with_empty_members(text)
