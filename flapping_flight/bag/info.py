"""``flapping-flight bag-info BAG``: what a bag holds, like ``ros2 bag info`` (ROS-free).

Lists the files, the writer, the time span, and per topic the type, message count, mean rate
(by log time) and the recorded QoS; says when a file was damaged and what was recovered.
"""

from __future__ import annotations

import argparse
import sys
import warnings

from .reader import BagError, BagReader, BagWarning


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the ``bag-info`` options."""
    parser.add_argument('bag', help='a .mcap file or a rosbag2 bag directory')


def describe(reader: BagReader) -> str:
    """Return the report text for an open bag."""
    lines = [f'bag:        {reader.path}',
             f'files:      {", ".join(p.name for p in reader.files)}',
             f'library:    {reader.library}']
    meta = reader.metadata
    if meta is not None:
        lines.append(f'metadata:   rosbag2 version {meta.version}, ros_distro '
                     f'{meta.ros_distro or "-"}')
    start, end = reader.start_ns, reader.end_ns
    span = (end - start) * 1e-9 if start is not None and end is not None else 0.0
    lines.append(f'duration:   {span:.3f} s' + (
        f' (start {start // 1_000_000_000}.{start % 1_000_000_000:09d} s)'
        if start is not None else ''))
    lines.append(f'messages:   {reader.message_count}')
    if reader.damaged:
        lines.append('state:      DAMAGED (read up to the damage; see the warning)')
    lines.append('topics:')
    width = max((len(n) for n in reader.topics), default=0)
    for name, info in sorted(reader.topics.items()):
        rate = (f'{(info.message_count - 1) / span:9.1f} Hz'
                if span > 0 and info.message_count > 1 else ' ' * 12)
        qos = ', '.join(sorted({f'{o.reliability}/{o.durability}' for o in info.offered_qos}))
        kind = ' [service events]' if info.is_service_event else ''
        lines.append(f'  {name:<{width}}  {info.message_count:8d} msgs {rate}  '
                     f'{info.type_name or "<no type>"}{kind}  qos: {qos or "-"}')
    return '\n'.join(lines) + '\n'


def run(args: argparse.Namespace) -> int:
    """Print the report; return 0, or 2 when the bag cannot be opened."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always', BagWarning)
        try:
            reader = BagReader(args.bag)
        except (BagError, FileNotFoundError, ValueError) as exc:
            sys.stderr.write(f'flapping-flight bag-info: {exc}\n')
            return 2
        with reader:
            text = describe(reader)
    sys.stdout.write(text)
    sys.stdout.flush()
    for w in caught:
        sys.stderr.write(f'warning: {w.message}\n')
    return 0
