"""recorder_node: record topics to a rosbag2-compatible MCAP bag (flapping_flight.bag.writer).

Records every topic (default), a list, or a regex (params/recorder.yaml), through raw
subscriptions (the CDR bytes are stored as received), looking for new topics every
``discovery_period``. Each subscription adapts to the topic's publishers: best effort when any
publisher is, transient local only when all are; it is re-created when a publisher that needs a
looser request appears. Callbacks only stamp the bytes and append them to a bounded queue; a
writer thread drains it, so chunk compression never blocks reception.

What "dropped" counts (on /diagnostics every ``diagnostics_period`` and in the exit log): messages
that reached this process, or that the middleware says this subscription lost, and that are not
in the bag -- (1) queue full: the writer fell ``queue_size`` messages behind; (2) write errors
(disk full...); (3) middleware ``message_lost`` events. Messages the DDS layer silently replaces
in a full keep-last queue are not visible here; ``stamp_gaps`` estimates them, together with any
upstream loss, from header-stamp steps on topics with a nominal rate in interfaces.py.

Stops on SIGINT/SIGTERM: stops receiving, drains the queue, closes the bag (summary, metadata),
publishes a final status. Killed outright, the bag keeps every finished chunk (at most
``writer.chunk_max_duration`` of data is lost) and the reader recovers it with a warning.
"""

from __future__ import annotations

import datetime as dt
import os
import signal
import sys
import time
from typing import Any, Callable

from flapping_flight.bag.qos import adapt_offers, QosOffer
from flapping_flight.bag.recording import (bag_path, RecorderConfig, RecordingSession,
                                           TopicSelector)
from flapping_flight.bag.writer import BagWriter
from flapping_flight.config import load_params
from flapping_flight.interfaces import DIAGNOSTICS, import_type, qos_profile
from flapping_flight.nodes.diagnostics import diagnostic_array, ERROR, OK, WARN
from flapping_flight.nodes.params import ConfigParameters, ParameterFileError
from flapping_flight.nodes.runner import make_executor
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

_HISTORY = {0: 'system_default', 1: 'keep_last', 2: 'keep_all', 3: 'unknown'}
_RELIABILITY = {0: 'system_default', 1: 'reliable', 2: 'best_effort', 3: 'unknown',
                4: 'best_available'}
_DURABILITY = {0: 'system_default', 1: 'transient_local', 2: 'volatile', 3: 'unknown',
               4: 'best_available'}
_LIVELINESS = {0: 'system_default', 1: 'automatic', 2: 'manual_by_node', 3: 'manual_by_topic',
               4: 'unknown', 5: 'best_available'}


def offer_from_profile(profile: Any) -> QosOffer:
    """Return the `QosOffer` of an rclpy QoSProfile (as get_publishers_info_by_topic gives)."""
    return QosOffer(
        history=_HISTORY.get(int(profile.history), 'unknown'), depth=int(profile.depth),
        reliability=_RELIABILITY.get(int(profile.reliability), 'unknown'),
        durability=_DURABILITY.get(int(profile.durability), 'unknown'),
        deadline_ns=int(profile.deadline.nanoseconds),
        lifespan_ns=int(profile.lifespan.nanoseconds),
        liveliness=_LIVELINESS.get(int(profile.liveliness), 'unknown'),
        liveliness_lease_duration_ns=int(profile.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def request_profile(request: QosOffer, depth: int) -> QoSProfile:
    """Return the subscription QoSProfile for an adapted request."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=(ReliabilityPolicy.BEST_EFFORT if request.reliability == 'best_effort'
                     else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if request.durability == 'transient_local'
                    else DurabilityPolicy.VOLATILE))


class RecorderNode(Node):
    """Record topics into one bag for the lifetime of the process."""

    def __init__(self) -> None:
        super().__init__('recorder_node')
        defaults = load_params('recorder.yaml', node='recorder_node')['recorder']
        self._params = ConfigParameters(self, 'recorder', RecorderConfig, defaults)
        self.add_on_set_parameters_callback(self._reject_changes)
        cfg = self.config = self._params.value
        self._selector = TopicSelector(cfg)
        now_ns: Callable[[], int] = (self._sim_now if self.get_parameter('use_sim_time').value
                                     else time.time_ns)

        self.bag = bag_path(cfg, dt.datetime.now())
        try:
            writer = BagWriter(self.bag, cfg.writer,
                               ros_distro=os.environ.get('ROS_DISTRO', 'jazzy'))
        except (OSError, ValueError) as exc:
            raise ParameterFileError(f'{self.get_name()}: cannot open bag {self.bag} '
                                     f'(recorder.output / recorder.output_dir): {exc}') from exc
        self.session = RecordingSession(writer, cfg, now_ns)
        self._subs: dict[str, tuple[Any, QosOffer, int]] = {}
        self._skipped: set[str] = set()
        self._closed = False
        self._reported_error = False
        self._last_written = (time.monotonic(), 0)
        self._diag_pub = self.create_publisher(
            DIAGNOSTICS.msg_type, DIAGNOSTICS.name, qos_profile(DIAGNOSTICS.qos))
        # Discovery and status run on the steady clock: under use_sim_time the recorder must
        # find /clock itself, and a paused simulation must not stop its status.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(cfg.discovery_period, self._discover, clock=steady)
        self.create_timer(cfg.diagnostics_period, self._publish_status, clock=steady)
        self.get_logger().info(f'recording to {self.bag}')
        self._discover()

    def _sim_now(self) -> int:
        return self.get_clock().now().nanoseconds

    def _reject_changes(self, params: list) -> Any:
        from rcl_interfaces.msg import SetParametersResult
        names = [p.name for p in params if p.name.startswith('recorder.')]
        if names:
            return SetParametersResult(successful=False, reason=(
                f'{", ".join(names)}: recorder parameters are fixed while a bag is open'))
        return SetParametersResult(successful=True)

    def _skip(self, name: str, why: str) -> None:
        self._skipped.add(name)
        self.get_logger().warning(f'not recording {name}: {why}')

    def _discover(self) -> None:
        if self._closed:
            return
        for name, types in self.get_topic_names_and_types():
            if name in self._skipped:
                continue
            if name not in self._subs and not self._selector.wants(name):
                self._skipped.add(name)
                continue
            if len(types) != 1:
                self._skip(name, f'publishers disagree on its type ({", ".join(types)})')
                continue
            infos = self.get_publishers_info_by_topic(name)
            if not infos:
                continue
            offers = [offer_from_profile(i.qos_profile) for i in infos]
            request = adapt_offers(offers)
            if name in self._subs:
                sub, current, handle = self._subs[name]
                if (request.reliability, request.durability) != (current.reliability,
                                                                 current.durability):
                    self.destroy_subscription(sub)
                    self._subscribe(name, import_type(types[0]), handle, request)
                continue
            try:
                msg_type = import_type(types[0])
            except (ImportError, AttributeError, ValueError) as exc:
                self._skip(name, f'type {types[0]} is not importable ({exc})')
                continue
            hashes = {str(i.topic_type_hash) for i in infos}
            handle = self.session.add_topic(name, types[0], offers,
                                            hashes.pop() if len(hashes) == 1 else '')
            self._subscribe(name, msg_type, handle, request)
            self.get_logger().info(
                f'recording {name} [{types[0]}] ({request.reliability}, {request.durability})')

    def _subscribe(self, name: str, msg_type: Any, handle: int, request: QosOffer) -> None:
        session = self.session

        def on_lost(info: Any) -> None:
            session.note_lost(handle, info.total_count_change)

        sub = self.create_subscription(
            msg_type, name, session.receiver(handle),
            request_profile(request, self.config.subscription_depth), raw=True,
            event_callbacks=SubscriptionEventCallbacks(message_lost=on_lost))
        self._subs[name] = (sub, request, handle)

    def stats(self) -> dict[str, Any]:
        """Return the recording counters (see the module docstring for what they mean)."""
        return {'bag': str(self.bag), 'topics': len(self._subs), **self.session.stats()}

    def _publish_status(self, final: bool = False) -> None:
        stats = self.stats()
        t, written = time.monotonic(), stats['written']
        t0, w0 = self._last_written
        self._last_written = (t, written)
        stats['write_rate'] = (written - w0) / (t - t0) if t > t0 else 0.0
        stats['state'] = 'closed' if final else 'recording'
        error = self.session.error
        if error is not None:
            level, message = ERROR, f'bag write failed: {error}'
            if not self._reported_error:
                self._reported_error = True
                self.get_logger().error(f'bag write failed, dropping from now on: {error}')
        elif stats['dropped']:
            level, message = WARN, f'{stats["dropped"]} messages dropped'
        else:
            level, message = OK, 'bag closed' if final else 'recording'
        self._diag_pub.publish(diagnostic_array(
            self.get_clock().now().to_msg(), f'{self.get_name()}: bag', level, message, stats,
            hardware_id=str(self.bag)))

    def close(self) -> None:
        """Stop receiving, drain the queue, close the bag, report; idempotent."""
        if self._closed:
            return
        self._closed = True
        for sub, _, _ in list(self._subs.values()):
            self.destroy_subscription(sub)
        self.session.close()
        if self.session.error is not None:
            self.get_logger().error(f'{self.bag}: {self.session.error}')
        stats = self.stats()
        if rclpy.ok():
            self._publish_status(final=True)
        per_topic = ', '.join(f'{k}: {v}' for k, v in self.session.writer.topic_counts().items())
        self.get_logger().info(
            f'closed {self.bag}: {stats["written"]} messages on {stats["topics"]} topics '
            f'({per_topic}); dropped {stats["dropped"]} (queue full {stats["dropped_queue_full"]}'
            f', write errors {stats["dropped_write_error"]}, middleware lost '
            f'{stats["middleware_lost"]}); stamp gaps {stats["stamp_gaps"]}')


def main(args: list[str] | None = None) -> int:
    """Run the recorder until SIGINT/SIGTERM; return the exit code (2: bad parameter)."""
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future

    # Our own signal handlers: the bag must be closed (and the final status published) while
    # the context is still valid, so we spin in bounded slices until one has come.
    rclpy.init(args=sys.argv if args is None else args,
               signal_handler_options=SignalHandlerOptions.NO)
    stop = Future()

    def on_signal(signum: int, _frame: Any) -> None:
        if not stop.done():
            stop.set_result(signum)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node = None
    code = 0
    try:
        node = RecorderNode()
        executor = make_executor()
        executor.add_node(node)
        try:
            while rclpy.ok() and not stop.done():
                executor.spin_once(timeout_sec=0.25)  # bounded: the signal is seen within it
        finally:
            executor.shutdown()
    except ParameterFileError as exc:
        sys.stderr.write(f'{exc}\n')
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    raise SystemExit(main())
