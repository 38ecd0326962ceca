"""``flapping-flight play BAG``: republish a bag's messages with their recorded timing.

Publishes the stored CDR bytes unchanged (raw publish) on each topic, with a publisher QoS
adapted from the recorded offers, when the playback clock reaches the message's log time
(`flapping_flight.bag.playback.PlaybackClock`: rate factor, start offset; messages that share
one log time are spread up to the next one, `flapping_flight.bag.playback.spread_ties`, so that a
sim-time bag's bursts do not overrun keep-last subscribers). Publishes /clock with the bag time
at ``player.clock_rate`` so a graph started with ``use_sim_time:=true`` runs on bag time. Topic
selection (``--topics``, ``--exclude``) and remapping (``--remap OLD:=NEW``). Defaults come from
params/recorder.yaml ``player``; Ctrl-C (or SIGTERM) stops playback.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from typing import Any

from flapping_flight.bag.playback import (parse_remaps, plan_topics, PlaybackClock, PlayerConfig,
                                          spread_ties)
from flapping_flight.bag.reader import BagError, BagReader, TopicNotFoundError
from flapping_flight.config import build, ConfigError, load_params, resolve
from flapping_flight.interfaces import CLOCK_TOPIC, import_type, qos_profile

_MAX_SLEEP = 0.05  # s, longest single sleep (keeps Ctrl-C and /clock responsive)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the ``play`` options."""
    parser.add_argument('bag', help='a .mcap file or a rosbag2 bag directory')
    parser.add_argument('--rate', type=float, default=None,
                        help='speed factor (default: params/recorder.yaml player.rate)')
    parser.add_argument('--start-offset', type=float, default=None, metavar='S',
                        help='skip the first S seconds of bag time')
    parser.add_argument('--max-lag', type=float, default=None, metavar='S',
                        help='slip the playback when a message is this late (default: '
                             'params/recorder.yaml player.max_lag; a large value catches up '
                             'in a burst instead)')
    parser.add_argument('--topics', nargs='+', default=None, metavar='TOPIC',
                        help='play only these topics (recorded names)')
    parser.add_argument('--exclude', default=None, metavar='REGEX',
                        help='do not play topics matching this regex')
    parser.add_argument('--remap', nargs='+', default=(), metavar='OLD:=NEW',
                        help='publish recorded topic OLD on NEW')
    clock = parser.add_mutually_exclusive_group()
    clock.add_argument('--clock', dest='clock', action='store_true', default=None,
                       help='publish /clock with the bag time')
    clock.add_argument('--no-clock', dest='clock', action='store_false',
                       help='do not publish /clock')
    parser.add_argument('--clock-rate', type=float, default=None, metavar='HZ',
                        help='/clock rate in wall Hz')
    parser.add_argument('--params', default='recorder.yaml',
                        help='parameter file with the player section')


def load_config(args: argparse.Namespace) -> PlayerConfig:
    """Return the player config: the parameter file's values with the options over them."""
    source = str(resolve(args.params))
    values = dict(load_params(args.params, node='player').get('player', {}))
    overrides = {'rate': args.rate, 'start_offset': args.start_offset, 'max_lag': args.max_lag,
                 'publish_clock': args.clock, 'clock_rate': args.clock_rate}
    values.update({k: v for k, v in overrides.items() if v is not None})
    return build(PlayerConfig, values, source, 'player.')


def _publisher_qos(depth: int, reliability: str, durability: str) -> Any:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=(ReliabilityPolicy.BEST_EFFORT if reliability == 'best_effort'
                     else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if durability == 'transient_local'
                    else DurabilityPolicy.VOLATILE))


def _raise_interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt


def play(reader: BagReader, config: PlayerConfig, topics: list[str] | None,
         exclude: str | None, remaps: dict[str, str], node: Any) -> dict[str, int]:
    """Play `reader` through publishers on `node`; return messages published per topic."""
    log = node.get_logger()
    plan, skipped = plan_topics(reader.topics, topics, exclude, remaps, config.publish_clock)
    for reason in skipped:
        log.info(f'not playing {reason}')
    publishers = {}
    for p in plan:
        try:
            msg_type = import_type(p.type_name)
        except (ImportError, AttributeError, ValueError) as exc:
            log.warning(f'not playing {p.source}: type {p.type_name} not importable ({exc})')
            continue
        publishers[p.source] = node.create_publisher(
            msg_type, p.target, _publisher_qos(config.qos_depth, p.reliability, p.durability))
    counts = dict.fromkeys(publishers, 0)
    if reader.start_ns is None or not publishers:
        log.warning(f'{reader.path}: nothing to play')
        return counts
    clock_pub = None
    if config.publish_clock:
        from rosgraph_msgs.msg import Clock
        clock_pub = node.create_publisher(Clock, CLOCK_TOPIC.name, qos_profile(CLOCK_TOPIC.qos))
        clock_msg = Clock()
    time.sleep(config.start_delay)
    deadline = time.monotonic() + config.subscriber_wait
    while (time.monotonic() < deadline
           and any(pub.get_subscription_count() == 0 for pub in publishers.values())):
        time.sleep(0.02)
    clock = PlaybackClock(reader.start_ns, config.start_offset, config.rate, time.monotonic(),
                          config.max_lag)
    clock_period = 1.0 / config.clock_rate
    next_clock = clock.wall_start_s

    def tick(now: float) -> float:
        ns = clock.bag_time_ns(now)
        clock_msg.clock.sec, clock_msg.clock.nanosec = divmod(ns, 1_000_000_000)
        clock_pub.publish(clock_msg)
        return max(next_clock + clock_period, now)

    log.info(f'playing {len(publishers)} topics of {reader.path} at rate {config.rate}')
    for msg, play_ns in spread_ties(reader.messages(list(publishers))):
        if msg.log_time_ns < clock.origin_ns:
            continue
        due = clock.due_wall(play_ns)
        while True:
            now = time.monotonic()
            due = clock.pace(due, now)  # before /clock: after a slip it shows the new bag time
            if clock_pub is not None and now >= next_clock:
                next_clock = tick(now)
            if now >= due:
                break
            wake = min(due, next_clock) if clock_pub is not None else due
            time.sleep(min(max(wake - now, 0.0), _MAX_SLEEP))
        publishers[msg.topic].publish(msg.data)
        counts[msg.topic] += 1
    if clock_pub is not None:
        tick(time.monotonic())
    if clock.slips:
        log.info(f'the playback slipped {clock.slips} times, {clock.slipped_s:.3f} s in all '
                 f'(the player more than max_lag {config.max_lag:g} s late)')
    # A reliable message still unacknowledged when its publisher is destroyed is lost (seen: the
    # bag's last message, once in a fresh clone's test run).
    from rclpy.duration import Duration
    for pub in [*publishers.values(), *([clock_pub] if clock_pub is not None else [])]:
        pub.wait_for_all_acked(Duration(seconds=config.ack_wait))
    return counts


def run(args: argparse.Namespace) -> int:
    """Play a bag; return 0, or 2 for a bad bag, topic or option."""
    try:
        config = load_config(args)
        remaps = parse_remaps(args.remap)
        reader = BagReader(args.bag)
    except (ConfigError, ValueError, FileNotFoundError, BagError) as exc:
        sys.stderr.write(f'flapping-flight play: {exc}\n')
        return 2
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    rclpy.init(args=['flapping-flight-play'], signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGTERM, _raise_interrupt)
    node = rclpy.create_node('player')
    code = 0
    try:
        counts = play(reader, config, args.topics, args.exclude, remaps, node)
        node.get_logger().info('played ' + ', '.join(f'{k}: {v}' for k, v in counts.items()))
    except (ValueError, TopicNotFoundError) as exc:
        sys.stderr.write(f'flapping-flight play: {exc}\n')
        code = 2
    except KeyboardInterrupt:
        node.get_logger().info('playback interrupted')
    finally:
        reader.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return code
