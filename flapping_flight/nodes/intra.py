"""In-process delivery between the nodes of one container (rclcpp's intra-process comms, in rclpy).

Why: the flight stack's 500 Hz chain imu/data_raw -> marg_fusion_node -> imu/data ->
position_fusion_node -> odom -> controller_node -> wingbeat_cmd crosses three topics whose
publisher and subscribers live in the same ``node_container``. Through DDS each of those hops is
a loopback delivery plus a wake-up of the process's executor; measured here that was most of the
2-5 ms p99 from an IMU sample to its command (README, performance). rclcpp hands such messages
over inside the process; rclpy has no such path, so this module is one.

What it does: a publisher of a topic that a subscription of a node in the same process takes
gets a ``publish`` that still publishes over DDS (the recorder, the bridge, any other process see
every message as before) and also queues the same bytes for each local subscription; the
executor (`TickExecutor`) runs the queue right after the callback that published, so the chain
of one tick runs through in one wake-up. Inside the executor's callbacks the DDS publication of
a routed message waits until that chain has run (``hold_dds``): the chain's last publication,
the command to the plant in another process, goes out before its intermediate topics' copies
(30-50 us each, measured), which follow in their order. Every local subscription gets each
message once, in publication order, exactly as through DDS, only sooner; a message object
published on a routed topic is serialized once (DDS carries those bytes) and a message
subscription gets it deserialized. All of a topic's local subscriptions are routed, message
ones too, so the order across topics between two nodes of the process is kept (the policy's
setpoint jump and its first residual reach the controller in the order it published them).

The DDS subscriptions stay (``ros2 node info`` and the graph look as before), but while every
publisher of a routed topic is in this process they are left out of the executor's wait set
("muted"): DDS still fills their queue (keep-last, so it never blocks a writer), nothing wakes
for the copies. Once a second a `check` counts the topic's publishers in the ROS graph; when
there are more than this process's (one in another process appeared: a bag played into the
stack, ``ros2 topic pub``), the subscription is waited on again, and its DDS callback drops
the copies of what it already had in-process (by their bytes: every hot-path message carries
its stamp, and a byte-identical message is a duplicate anyway), so that publisher is heard
from that check on.

``$FLAPPING_FLIGHT_INTRA_PROCESS=off`` turns it off (to compare; `runner.run_nodes`).
"""

from __future__ import annotations

from collections import deque
import time
from typing import Any, Callable

ENV_SWITCH = 'FLAPPING_FLIGHT_INTRA_PROCESS'
#: Messages a subscription remembers as delivered in-process, waiting for their DDS copy: a
#: copy that best-effort DDS lost expires after this many newer ones (0.5 s of a 500 Hz topic).
REMEMBERED = 256
CHECK_PERIOD = 1.0  # s wall between two looks at the graph for publishers in other processes


class _Inbox:
    """One local subscription: its callback, and the in-process messages DDS has to bring."""

    __slots__ = ('callback', 'with_info', 'pending', 'order', 'duplicates')

    def __init__(self, callback: Callable, with_info: bool) -> None:
        self.callback = callback
        self.with_info = with_info
        self.pending: dict[bytes, int] = {}
        self.order: deque[bytes] = deque()
        self.duplicates = 0

    def remember(self, buf: bytes) -> None:
        self.pending[buf] = self.pending.get(buf, 0) + 1
        self.order.append(buf)
        if len(self.order) > REMEMBERED:
            self._forget(self.order.popleft())

    def _forget(self, buf: bytes) -> None:
        n = self.pending.get(buf, 0)
        if n > 1:
            self.pending[buf] = n - 1
        elif n:
            del self.pending[buf]

    def seen(self, buf: bytes) -> bool:
        """Return whether `buf` is the DDS copy of a message delivered in-process; forget it."""
        if buf not in self.pending:
            return False
        self._forget(buf)
        self.duplicates += 1
        return True


class IntraProcess:
    """The in-process routes of a container's nodes; `drain` runs what their publishers queued."""

    def __init__(self, nodes: list[Any]) -> None:
        self._nodes = list(nodes)
        self._queue: deque[tuple[_Inbox, bytes]] = deque()
        self._held: deque[tuple[Callable, bytes]] = deque()
        #: Set by the executor around its callbacks: routed DDS publications wait for `drain`.
        self.hold_dds = False
        self._local_publishers: dict[str, int] = {}
        by_topic: dict[str, list[tuple[Any, _Inbox]]] = {}
        for node in nodes:
            for sub in node.subscriptions:
                inbox = _Inbox(sub.callback, sub._callback_type.name == 'WithMessageInfo')
                by_topic.setdefault(sub.topic_name, []).append((sub, inbox))
        self.routes: dict[str, list[_Inbox]] = {}
        for node in nodes:
            for pub in node.publishers:
                subs = [(s, i) for s, i in by_topic.get(pub.topic_name, ())
                        if s.msg_type is pub.msg_type]
                if subs:
                    self._route(pub, [i for _, i in subs])
        #: Routed topic -> its local subscriptions (whose DDS callbacks drop duplicates).
        self.subscriptions: dict[str, list[Any]] = {}
        for topic, inboxes in self.routes.items():
            for sub, inbox in by_topic[topic]:
                if inbox in inboxes:
                    if not sub.raw:
                        _take_raw(sub, inbox)
                    sub.callback = _filtered(inbox)
                    self.subscriptions.setdefault(topic, []).append(sub)
        #: The subscriptions the executor leaves out of its wait set, and a counter of changes.
        self.muted: set[Any] = set()
        self.version = 0
        self.external: dict[str, bool] = {}
        self._next_check = 0.0
        self.check(force=True)

    def _route(self, pub: Any, inboxes: list[_Inbox]) -> None:
        topic = pub.topic_name
        self._local_publishers[topic] = self._local_publishers.get(topic, 0) + 1
        known = self.routes.setdefault(topic, [])
        known.extend(i for i in inboxes if i not in known)
        publish_dds = pub.publish
        queue, held = self._queue, self._held

        def publish(msg: Any) -> None:
            # DDS carries these very bytes, so their copies are known by them.
            buf = msg if isinstance(msg, bytes) else _serialize(msg)
            for inbox in inboxes:
                inbox.remember(buf)
                queue.append((inbox, buf))
            if self.hold_dds:
                held.append((publish_dds, buf))
            else:
                publish_dds(buf)

        pub.publish = publish

    def drain(self) -> None:
        """Deliver the queued messages in-process, in order; then the held DDS copies."""
        queue, held = self._queue, self._held
        while queue or held:
            while queue:
                inbox, buf = queue.popleft()
                if inbox.with_info:
                    now = time.time_ns()
                    inbox.callback(buf, {'source_timestamp': now, 'received_timestamp': now,
                                         'publication_sequence_number': 0,
                                         'reception_sequence_number': 0})
                else:
                    inbox.callback(buf)
            while held:
                publish_dds, buf = held.popleft()
                publish_dds(buf)

    def release(self) -> None:
        """Stop holding DDS publications; publish what is still held (a callback raised)."""
        self.hold_dds = False
        while self._held:
            publish_dds, buf = self._held.popleft()
            publish_dds(buf)

    @property
    def next_check(self) -> float:
        """The time.monotonic() from which `check` looks at the graph again."""
        return self._next_check

    def check(self, now: float | None = None, force: bool = False) -> list[str]:
        """Mute the routed subscriptions of topics without a publisher in another process.

        Looks at the graph at most every `CHECK_PERIOD` s (always with `force`); returns the
        changes, as log lines.
        """
        now = time.monotonic() if now is None else now
        if not force and now < self._next_check:
            return []
        self._next_check = now + CHECK_PERIOD
        node = self._nodes[0]
        changes = []
        for topic, subs in self.subscriptions.items():
            # A count (4 us) instead of the endpoint list (25 us): this runs in the 500 Hz loop.
            external = node.count_publishers(topic) > self._local_publishers[topic]
            if external != self.external.get(topic, not external):
                changes.append(f'{topic}: ' + (
                    'a publisher in another process: its messages taken through DDS too'
                    if external else 'every publisher in this process: in-process only'))
            self.external[topic] = external
            for sub in subs:
                if external:
                    self.muted.discard(sub)
                else:
                    self.muted.add(sub)
        if changes:
            self.version += 1
            for line in changes:
                node.get_logger().info(f'in-process delivery: {line}')
        return changes

    def duplicates(self) -> dict[str, int]:
        """Return, per routed topic, the DDS copies dropped so far (summed over subscriptions)."""
        return {t: sum(i.duplicates for i in inboxes) for t, inboxes in self.routes.items()}


def _serialize(msg: Any) -> bytes:
    from rclpy.serialization import serialize_message
    return serialize_message(msg)


def _take_raw(sub: Any, inbox: _Inbox) -> None:
    """Make a routed message subscription take bytes and hand its callback the message."""
    from rclpy.serialization import deserialize_message
    callback, msg_type = inbox.callback, sub.msg_type
    if inbox.with_info:
        def on_bytes_with_info(buf: bytes, info: Any) -> None:
            callback(deserialize_message(buf, msg_type), info)
        inbox.callback = on_bytes_with_info
    else:
        def on_bytes(buf: bytes) -> None:
            callback(deserialize_message(buf, msg_type))
        inbox.callback = on_bytes
    sub.raw = True


def _filtered(inbox: _Inbox) -> Callable:
    """Return the DDS-side callback of a routed subscription: drop the copies already delivered."""
    callback, seen = inbox.callback, inbox.seen
    if inbox.with_info:
        def on_dds_with_info(buf: bytes, info: Any) -> None:
            if not seen(buf):
                callback(buf, info)
        return on_dds_with_info

    def on_dds(buf: bytes) -> None:
        if not seen(buf):
            callback(buf)
    return on_dds
