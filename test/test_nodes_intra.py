"""In-process delivery between the nodes of one container (`flapping_flight.nodes.intra`).

A subscription of a node (raw or message) gets a message another node of its process
published on the same executor's wake-up, exactly once and in order; DDS still carries every
message to other processes; a publisher in another process is heard once the graph check has
seen it, without duplicating what came in-process; while every publisher is local, the
subscription is not waited on. Three contexts stand for three processes.
"""

import time

import pytest

rclpy = pytest.importorskip('rclpy')

WAIT = 10.0  # s: bound of every wait
TOPIC = 'intra_test/numbers'


def _spin_until(executor, done, timeout: float = WAIT) -> None:
    end = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < end, 'timed out'
        executor.spin_once(timeout_sec=0.02)


def _bytes(i: int) -> bytes:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Int32
    return serialize_message(Int32(data=i))


def _value(buf: bytes) -> int:
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Int32
    return deserialize_message(buf, Int32).data


def _log_dds(pub, name: str, log: list) -> None:
    """Log to `log` what `pub` hands DDS, as (name, value)."""
    publish = pub.publish

    def logged(msg) -> None:
        log.append((name, _value(msg) if isinstance(msg, bytes) else msg.data))
        publish(msg)
    pub.publish = logged


class _Process:
    """A context with its nodes and an executor: one process of the graph."""

    def __init__(self, names: list[str], tick: bool = True) -> None:
        from rclpy.executors import SingleThreadedExecutor

        from flapping_flight.nodes.executor import TickExecutor
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.nodes = [rclpy.create_node(n, context=self.context) for n in names]
        self.executor = (TickExecutor if tick else SingleThreadedExecutor)(context=self.context)

    def start(self) -> None:
        for n in self.nodes:
            self.executor.add_node(n)

    def close(self) -> None:
        self.executor.shutdown()
        for n in self.nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def graph():
    made = []

    def make(names, tick=True):
        made.append(_Process(names, tick))
        return made[-1]
    yield make
    for p in reversed(made):
        p.close()


@pytest.mark.ros
def test_local_messages_arrive_in_the_wake_up_that_published_them_once_each(graph) -> None:
    from std_msgs.msg import Int32

    from flapping_flight.nodes.runner import route_in_process
    proc = graph(['producer', 'consumer'])
    producer, consumer = proc.nodes
    got, with_info, objects = [], [], []
    consumer.create_subscription(Int32, TOPIC, lambda b: got.append(_value(b)), 50, raw=True)
    consumer.create_subscription(Int32, TOPIC, lambda m: objects.append(m.data), 50)
    consumer.create_subscription(Int32, TOPIC, lambda b, info: with_info.append(
        (_value(b), info['source_timestamp'])), 50, raw=True)
    pub = producer.create_publisher(Int32, TOPIC, 500)  # the observer takes them all at the end
    outside = graph(['observer'], tick=False)
    seen = []
    outside.nodes[0].create_subscription(Int32, TOPIC, lambda m: seen.append(m.data), 500)
    outside.start()
    counter = iter(range(1000))
    sent = []

    def publish_two() -> None:
        for _ in range(2):
            i = next(counter)
            pub.publish(_bytes(i) if i % 3 else Int32(data=i))  # bytes and a message object
            sent.append(i)
    intra = route_in_process(proc.nodes, proc.executor)
    assert list(intra.routes) == [f'/{TOPIC}']
    proc.start()
    # Every publisher is local: the subscriptions are left out of the wait set.
    assert intra.muted and not intra.external[f'/{TOPIC}']
    _spin_until(proc.executor, lambda: pub.get_subscription_count() == 4)
    timer = producer.create_timer(0.01, publish_two)
    for _ in range(40):
        proc.executor.spin_once(timeout_sec=0.05)
        # The wake-up that ran the timer also delivered what it published.
        assert got == sent and objects == sent and [v for v, _ in with_info] == sent
    timer.cancel()
    assert len(sent) >= 40
    assert all(stamp > 0 for _, stamp in with_info)
    # DDS still carries every message to another process.
    end = time.monotonic() + WAIT
    while seen != sent and time.monotonic() < end:
        outside.executor.spin_once(timeout_sec=0.05)
    assert seen == sent


@pytest.mark.ros
def test_a_chains_dds_copies_go_out_after_its_last_publication(graph) -> None:
    # The stack's chain: imu/data -> ... -> wingbeat_cmd to the plant in another process. The
    # command goes out over DDS before the copies of the routed topics it was computed from,
    # which follow in their order once the chain has run; outside a callback, at once.
    from std_msgs.msg import Int32

    from flapping_flight.nodes.runner import route_in_process
    proc = graph(['producer', 'consumer'])
    producer, consumer = proc.nodes
    dds = []
    routed = producer.create_publisher(Int32, TOPIC, 10)
    command = consumer.create_publisher(Int32, 'intra_test/command', 10)
    _log_dds(routed, 'routed', dds)
    _log_dds(command, 'command', dds)

    def on_routed(buf: bytes) -> None:
        # The routed messages are delivered here before they go out over DDS.
        assert all(name == 'command' for name, _ in dds)
        command.publish(Int32(data=_value(buf) + 100))
    consumer.create_subscription(Int32, TOPIC, on_routed, 10, raw=True)

    def tick() -> None:
        routed.publish(_bytes(1))
        routed.publish(_bytes(2))
        once.cancel()
    intra = route_in_process(proc.nodes, proc.executor)
    proc.start()
    once = producer.create_timer(0.01, tick)
    _spin_until(proc.executor, lambda: len(dds) == 4)
    assert dds == [('command', 101), ('command', 102), ('routed', 1), ('routed', 2)]
    assert not intra.hold_dds
    dds.clear()
    routed.publish(_bytes(3))  # outside the executor's callbacks: out over DDS at once
    assert dds == [('routed', 3)]


@pytest.mark.ros
def test_a_publisher_in_another_process_is_heard_and_nothing_is_doubled(graph) -> None:
    from std_msgs.msg import Int32

    from flapping_flight.nodes import intra as intra_module
    from flapping_flight.nodes.runner import route_in_process
    proc = graph(['producer', 'consumer'])
    producer, consumer = proc.nodes
    got = []
    consumer.create_subscription(Int32, TOPIC, lambda b: got.append(_value(b)), 50, raw=True)
    pub = producer.create_publisher(Int32, TOPIC, 50)
    intra = route_in_process(proc.nodes, proc.executor)
    proc.start()
    other = graph(['remote_producer'], tick=False)
    remote = other.nodes[0].create_publisher(Int32, TOPIC, 50)
    other.start()
    _spin_until(proc.executor, lambda: remote.get_subscription_count() == 1)
    _spin_until(proc.executor, lambda: intra.check(force=True) or intra.external[f'/{TOPIC}'])
    assert not intra.muted
    for i in range(20):
        pub.publish(_bytes(i))
        proc.executor.spin_once(timeout_sec=0.0)
    remote.publish(Int32(data=1000))
    _spin_until(proc.executor, lambda: 1000 in got)
    for _ in range(20):
        proc.executor.spin_once(timeout_sec=0.02)
    # The DDS copies of the local messages were dropped; the remote one came once.
    assert sorted(got) == list(range(20)) + [1000]
    assert intra.duplicates()[f'/{TOPIC}'] == 20
    # Once the remote publisher is gone, the subscription is muted again.
    other.nodes[0].destroy_publisher(remote)
    _spin_until(proc.executor, lambda: intra.check(force=True) or not intra.external[f'/{TOPIC}'])
    assert intra.muted
    # A muted subscription's queue is covered: every copy it may hold is still remembered.
    from flapping_flight.interfaces import qos_profile, RELIABLE, SENSOR
    assert intra_module.REMEMBERED >= max(qos_profile(q).depth for q in (SENSOR, RELIABLE))


@pytest.mark.ros
def test_no_routes_for_one_node_another_executor_or_the_switch_off(graph, monkeypatch) -> None:
    from std_msgs.msg import Int32

    from flapping_flight.nodes.intra import ENV_SWITCH
    from flapping_flight.nodes.runner import route_in_process
    proc = graph(['a', 'b'])
    a, b = proc.nodes
    b.create_subscription(Int32, TOPIC, lambda buf: None, 10, raw=True)
    a.create_publisher(Int32, TOPIC, 10)
    assert route_in_process(proc.nodes[:1], proc.executor) is None
    assert route_in_process(proc.nodes, graph(['c'], tick=False).executor) is None
    monkeypatch.setenv(ENV_SWITCH, 'off')
    assert route_in_process(proc.nodes, proc.executor) is None
    monkeypatch.setenv(ENV_SWITCH, 'maybe')
    with pytest.raises(ValueError, match=ENV_SWITCH):
        route_in_process(proc.nodes, proc.executor)
