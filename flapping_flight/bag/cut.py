"""``flapping-flight bag-cut IN OUT``: copy a time window and topic selection of a bag (ROS-free).

The messages are copied byte for byte (CDR as recorded, log and publish times kept) with each
topic's type, definition, type hash and recorded QoS, into a new MCAP bag written by
`BagWriter` with the recorder's chunking and compression (params/recorder.yaml
``recorder.writer``), so the cut opens wherever the original does (``ros2 bag``, Foxglove,
`flapping-flight analyze` and `play`). Times are seconds from the bag's first message.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
import re
import sys

from flapping_flight.config import build, ConfigError, load_params

from .reader import BagError, BagReader
from .writer import BagWriter, WriterConfig


@dataclass(frozen=True, slots=True)
class CutResult:
    """What a cut copied."""

    path: Path
    messages: int
    topics: dict[str, int]
    start_ns: int | None
    end_ns: int | None


def load_writer_config(name: str = 'recorder') -> WriterConfig:
    """Return the recorder's writer settings (``recorder.writer`` of params/recorder.yaml)."""
    section = load_params(name, 'recorder_node').get('recorder', {})
    return build(WriterConfig, section.get('writer'), str(name), 'recorder.writer.')


def cut_bag(src: str | Path, dst: str | Path, start: float = 0.0, end: float | None = None,
            topics: list[str] | None = None, exclude: str = '',
            writer_config: WriterConfig | None = None) -> CutResult:
    """Copy the messages of `src` with log time in [start, end] s (from its first message).

    Parameters
    ----------
    src, dst
        Input bag (file or rosbag2 directory) and output ``.mcap`` path (must not exist).
    start, end
        Window in seconds from the first message of `src` (``end`` None: to the last).
    topics
        Topics to keep (None: all).
    exclude
        Regex (``re.search``) of topics to drop, applied after `topics`.
    writer_config
        Chunking and compression (default: params/recorder.yaml).

    Raises
    ------
    BagError
        When the output exists, a listed topic is not in the bag, or the window is empty.

    """
    out = Path(dst)
    if out.exists():
        raise BagError(f'{out}: already exists (bag-cut does not overwrite)')
    if end is not None and end < start:
        raise BagError(f'bag-cut: --end {end} s is before --start {start} s')
    cfg = writer_config if writer_config is not None else load_writer_config()
    drop = re.compile(exclude) if exclude else None
    with BagReader(src) as reader:
        infos = reader.topics
        if topics:
            missing = [t for t in topics if t not in infos]
            if missing:
                raise BagError(f'{src}: no topic {", ".join(missing)} (has: '
                               f'{", ".join(sorted(infos))})')
        names = [t for t in (topics or sorted(infos)) if not (drop and drop.search(t))]
        first = reader.start_ns
        if first is None or not names:
            raise BagError(f'{src}: nothing to copy (no messages or every topic excluded)')
        lo = first + int(round(start * 1e9))
        hi = None if end is None else first + int(round(end * 1e9))
        handles: dict[str, int] = {}
        counts: dict[str, int] = {}
        t_min = t_max = None
        with BagWriter(out, cfg) as writer:
            for name in names:
                info = infos[name]
                handles[name] = writer.add_topic(name, info.type_name, info.offered_qos,
                                                 info.type_hash, info.definition)
            for m in reader.messages(names):
                if m.log_time_ns < lo or (hi is not None and m.log_time_ns > hi):
                    continue
                writer.write(handles[m.topic], m.log_time_ns, m.data, m.publish_time_ns)
                counts[m.topic] = counts.get(m.topic, 0) + 1
                t_min = m.log_time_ns if t_min is None else min(t_min, m.log_time_ns)
                t_max = m.log_time_ns if t_max is None else max(t_max, m.log_time_ns)
    total = sum(counts.values())
    if not total:
        out.unlink(missing_ok=True)
        raise BagError(f'{src}: no message in [{start}, {end}] s')
    return CutResult(out, total, counts, t_min, t_max)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the ``bag-cut`` options."""
    parser.add_argument('bag', help='input: a .mcap file or a rosbag2 bag directory')
    parser.add_argument('out', help='output .mcap file (must not exist)')
    parser.add_argument('--start', type=float, default=0.0,
                        help='window start, s from the first message (default 0)')
    parser.add_argument('--end', type=float, default=None,
                        help='window end, s from the first message (default: the last)')
    parser.add_argument('--topics', nargs='+', default=None, help='topics to keep (default all)')
    parser.add_argument('--exclude', default='', help='regex of topics to drop')


def run(args: argparse.Namespace) -> int:
    """Cut the bag; return the exit code."""
    try:
        res = cut_bag(args.bag, args.out, args.start, args.end, args.topics, args.exclude)
    except (BagError, ConfigError, OSError) as exc:
        print(f'bag-cut: {exc}', file=sys.stderr)
        return 1
    span = (res.end_ns - res.start_ns) * 1e-9 if res.start_ns is not None else 0.0
    print(f'{res.path}: {res.messages} messages on {len(res.topics)} topics, {span:.3f} s, '
          f'{res.path.stat().st_size / 1e6:.2f} MB')
    return 0
