"""TickExecutor and the node container: every kind of rclpy work is served, in one process.

`flapping_flight.nodes.executor.TickExecutor` calls subscription callbacks itself and hands
everything else to rclpy's SingleThreadedExecutor. It must serve what the graph's nodes rely on
(subscriptions in publication order, wall and sim-time timers, services, clients' futures,
coroutine callbacks, entities created and destroyed while spinning, MessageInfo callbacks) and
must sleep when there is nothing to do. ``node_container`` must run several nodes of one
process with their own names and parameters, and exit 2 naming a bad node list.
"""

import subprocess
import sys
import time

from flapping_flight.nodes.container import node_class, NODE_CLASSES, parse_nodes
import pytest

rclpy = pytest.importorskip('rclpy')

WAIT = 10.0  # s: bound of every wait


@pytest.fixture
def node():
    from flapping_flight.nodes.executor import TickExecutor
    context = rclpy.Context()
    rclpy.init(context=context)
    n = rclpy.create_node('tick_executor_test', context=context)
    executor = TickExecutor(context=context)
    executor.add_node(n)
    yield n, executor
    executor.shutdown()
    n.destroy_node()
    rclpy.try_shutdown(context=context)


def _spin_until(executor, done, timeout: float = WAIT) -> None:
    end = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < end, 'timed out'
        executor.spin_once(timeout_sec=0.05)


@pytest.mark.ros
def test_subscriptions_timers_services_and_clients_are_all_served(node) -> None:
    from std_msgs.msg import Int32
    from std_srvs.srv import Trigger
    n, executor = node
    got, infos, ticks = [], [], []
    n.create_subscription(Int32, 'numbers', lambda m: got.append(m.data), 100)
    n.create_subscription(Int32, 'numbers', lambda m, info: infos.append(info), 100)
    n.create_timer(0.02, lambda: ticks.append(time.monotonic()))

    def serve(request, response):
        response.success, response.message = True, f'served after {len(got)}'
        return response

    n.create_service(Trigger, 'poke', serve)
    client = n.create_client(Trigger, 'poke')
    pub = n.create_publisher(Int32, 'numbers', 100)
    _spin_until(executor, lambda: pub.get_subscription_count() == 2 and client.service_is_ready())
    for i in range(50):
        pub.publish(Int32(data=i))
    future = client.call_async(Trigger.Request())
    _spin_until(executor, lambda: len(got) == 50 and len(infos) == 50 and future.done()
                and len(ticks) >= 5)
    assert got == list(range(50))  # every message, in publication order
    assert all('source_timestamp' in info for info in infos)
    assert future.result().success
    periods = [b - a for a, b in zip(ticks, ticks[1:])]
    assert 0.01 < sorted(periods)[len(periods) // 2] < 0.04, periods


@pytest.mark.ros
def test_a_clients_done_callback_runs_where_its_reply_is_taken_without_a_hand_over(node) -> None:
    # policy_node's escape/trigger waits on its controller's reply this way: a hand-over to
    # rclpy's machinery (a full wait-set rebuild) for the done-callback stalled the stream.
    from std_srvs.srv import Trigger
    n, executor = node
    n.create_service(Trigger, 'poke', lambda request, response: response)
    client = n.create_client(Trigger, 'poke')
    _spin_until(executor, client.service_is_ready)
    hand_overs, called = [], []
    hand_over = executor._hand_over

    def counted() -> None:
        hand_overs.append(1)
        hand_over()
    executor._hand_over = counted
    for _ in range(5):
        executor.spin_once(timeout_sec=0.01)
    hand_overs.clear()
    future = client.call_async(Trigger.Request())
    future.add_done_callback(lambda f: called.append(f.done()))
    _spin_until(executor, future.done)
    assert called == [True]   # in the spin_once that took the reply, not a later task
    assert hand_overs == []


@pytest.mark.ros
def test_coroutine_callbacks_and_entities_added_while_spinning(node) -> None:
    from std_msgs.msg import Int32
    n, executor = node
    got, late = [], []

    async def on_number(msg) -> None:
        got.append(msg.data)

    pub = n.create_publisher(Int32, 'numbers', 10)
    n.create_subscription(Int32, 'numbers', on_number, 10)
    _spin_until(executor, lambda: pub.get_subscription_count() == 1)
    pub.publish(Int32(data=7))
    _spin_until(executor, lambda: got == [7])
    # A subscription created from a callback (the recorder does this) is waited on next time.
    sub = n.create_subscription(Int32, 'late', lambda m: late.append(m.data), 10)
    late_pub = n.create_publisher(Int32, 'late', 10)
    _spin_until(executor, lambda: late_pub.get_subscription_count() == 1)
    late_pub.publish(Int32(data=3))
    _spin_until(executor, lambda: late == [3])
    n.destroy_subscription(sub)
    late_pub.publish(Int32(data=4))
    for _ in range(5):
        executor.spin_once(timeout_sec=0.02)
    assert late == [3]


@pytest.mark.ros
def test_entities_created_and_destroyed_between_wake_ups_are_seen_at_the_next(node) -> None:
    # The executor keeps its wait set until a node's entities change (bench/graph's observer
    # destroys its latency subscriptions between two spins).
    from std_msgs.msg import Int32
    n, executor = node
    got = {'a': [], 'b': []}
    pub = n.create_publisher(Int32, 'changing', 10)
    sub_a = n.create_subscription(Int32, 'changing', lambda m: got['a'].append(m.data), 10)
    _spin_until(executor, lambda: pub.get_subscription_count() == 1)
    pub.publish(Int32(data=1))
    _spin_until(executor, lambda: got['a'] == [1])
    n.destroy_subscription(sub_a)
    n.create_subscription(Int32, 'changing', lambda m: got['b'].append(m.data), 10)
    _spin_until(executor, lambda: pub.get_subscription_count() == 1)
    pub.publish(Int32(data=2))
    _spin_until(executor, lambda: got['b'] == [2])
    assert got['a'] == [1]


@pytest.mark.ros
def test_paced_spin_runs_a_node_on_its_deadlines_after_taking_what_has_come(node) -> None:
    """The runner's paced spin (sim_node in real time): one thread, deadlines on the wall clock.

    Each run publishes a number; the subscription callback runs in the same thread, between
    runs, so by the next run but one every earlier number has been taken, and the runs keep
    their period on average.
    """
    from flapping_flight.nodes import runner
    from std_msgs.msg import Int32
    n, executor = node
    period, runs = 0.02, 50
    got, seen_at_run, times = [], [], []
    pub = n.create_publisher(Int32, 'paced', 100)
    n.create_subscription(Int32, 'paced', lambda m: got.append(m.data), 100)

    class Paced:
        due = time.monotonic() + 0.2   # discovery of the node's own subscription

        def next_due(self):
            return self.due if len(times) < runs else None

        def run_due(self):
            times.append(time.monotonic())
            seen_at_run.append(list(got))
            pub.publish(Int32(data=len(times)))
            self.due += period
            if len(times) == runs:
                rclpy.try_shutdown(context=executor.context)

    watchdog = n.create_timer(WAIT, lambda: rclpy.try_shutdown(context=executor.context))
    runner._spin(executor, [Paced()])
    watchdog.cancel()
    assert len(times) == runs, 'timed out'
    mean = (times[-1] - times[0]) / (runs - 1)
    assert mean == pytest.approx(period, rel=0.05)
    for k in range(2, runs):   # run k+1 sees every number published up to run k-1
        assert seen_at_run[k][:k - 1] == list(range(1, k)), k


@pytest.mark.ros
def test_an_idle_executor_sleeps(node) -> None:
    n, executor = node
    n.create_timer(0.1, lambda: None)
    cpu = time.process_time()
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.5)
    assert time.process_time() - cpu < 0.2  # no busy loop on the executor's own guard


@pytest.mark.ros
def test_a_subscription_takes_as_many_messages_per_wake_up_as_its_node_asks(node) -> None:
    from std_msgs.msg import Int32

    from flapping_flight.nodes.executor import TAKES_PER_WAKE
    n, executor = node
    got, other = [], []
    sub = n.create_subscription(Int32, 'bursts', lambda m: got.append(m.data), 50)
    n.create_subscription(Int32, 'singles', lambda m: other.append(m.data), 50)
    setattr(sub, TAKES_PER_WAKE, 3)
    pub = n.create_publisher(Int32, 'bursts', 50)
    pub_other = n.create_publisher(Int32, 'singles', 50)
    _spin_until(executor, lambda: pub.get_subscription_count() == 1
                and pub_other.get_subscription_count() == 1)
    for i in range(5):
        pub.publish(Int32(data=i))
        pub_other.publish(Int32(data=i))
    time.sleep(1.0)     # all in the readers' queues before the first wake-up
    executor.spin_once(timeout_sec=0.05)
    assert (got, other) == ([0, 1, 2], [0])
    executor.spin_once(timeout_sec=0.05)
    assert (got, other) == ([0, 1, 2, 3, 4], [0, 1])


@pytest.mark.ros
def test_work_for_idle_moments_waits_for_what_has_come_and_runs_one_job_at_a_time(node) -> None:
    # The stack's 1 Hz diagnostics must not run in front of a tick's samples: a job handed to
    # `later` runs only when nothing is ready, one per idle moment, in order.
    from std_msgs.msg import Int32
    n, executor = node
    log = []
    n.create_subscription(Int32, 'idle_numbers', lambda m: log.append(m.data), 50)
    pub = n.create_publisher(Int32, 'idle_numbers', 50)
    _spin_until(executor, lambda: pub.get_subscription_count() == 1)
    for i in range(5):
        pub.publish(Int32(data=i))
    time.sleep(1.0)     # all five in the reader's queue before the first look
    for j in range(3):  # (handed over now: work older than IDLE_MAX_WAIT runs anyway)
        executor.later(log.append, f'job {j}')
    for _ in range(7):
        executor.spin_once(timeout_sec=0.05)
    assert log == [0, 1, 2, 3, 4, 'job 0', 'job 1']
    executor.spin_once(timeout_sec=0.05)
    assert log[-1] == 'job 2'


@pytest.mark.ros
def test_garbage_is_collected_at_idle_moments_only(node) -> None:
    # Node processes collect garbage when the executor is idle, never in a tick's chain.
    import gc
    import weakref
    n, executor = node
    executor.later(lambda: None)     # work that a look at what is ready does not run
    executor.collect_when_idle()
    try:
        assert not gc.isenabled()
        collected = []

        class Cycle:
            pass

        def make_cycle() -> None:
            a = Cycle()
            a.me = a
            weakref.finalize(a, collected.append, 'cycle')
        make_cycle()
        # Past the generation-0 threshold of live allocations: nothing collects without us.
        keep = [[] for _ in range(2 * gc.get_threshold()[0])]
        assert not collected
        executor.spin_once(timeout_sec=0.0)  # a look (the plant's at its tick): no idle work
        assert not collected
        for _ in range(4):
            executor.spin_once(timeout_sec=0.05)
        assert collected == ['cycle'] and gc.get_count()[0] < gc.get_threshold()[0]
        del keep
    finally:
        gc.enable()


@pytest.mark.ros
def test_work_for_idle_moments_runs_anyway_when_the_executor_is_never_idle(node) -> None:
    from flapping_flight.nodes.executor import IDLE_MAX_WAIT
    n, executor = node
    ticks, done = [], []
    # A timer that is always due again by the time its callback returns: never an idle moment.
    n.create_timer(0.0005, lambda: (ticks.append(1), time.sleep(0.001)))
    _spin_until(executor, lambda: len(ticks) >= 2)
    start = time.monotonic()
    executor.later(lambda: done.append(time.monotonic()))
    _spin_until(executor, lambda: done)
    assert IDLE_MAX_WAIT * 0.8 <= done[0] - start <= IDLE_MAX_WAIT + 0.5
    assert len(ticks) > 0.5 * IDLE_MAX_WAIT / 0.0015


def test_container_node_list_is_checked() -> None:
    assert parse_nodes(['controller_node', 'fast=marg_fusion_node']) == [
        ('controller_node', 'controller_node'), ('fast', 'marg_fusion_node')]
    with pytest.raises(ValueError, match='recorder_node'):
        parse_nodes(['recorder_node'])
    with pytest.raises(ValueError, match='given twice'):
        parse_nodes(['controller_node', 'controller_node'])
    # Every hostable executable names the class its console script runs.
    for executable in NODE_CLASSES:
        cls = node_class(executable)
        module = sys.modules[cls.__module__]
        assert f'run_node({cls.__name__}' in open(module.__file__).read(), executable


@pytest.mark.ros
def test_container_exits_2_on_a_bad_node_list() -> None:
    proc = subprocess.run([sys.executable, '-m', 'flapping_flight.nodes.container', '--node',
                           'no_such_node', '--ros-args'], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert '--node no_such_node: expected NAME or NAME=EXECUTABLE' in proc.stderr


@pytest.mark.ros
def test_nodes_of_one_process_share_one_clock_subscription() -> None:
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock

    from flapping_flight.nodes.executor import TickExecutor
    from flapping_flight.nodes.runner import share_clock
    context = rclpy.Context()
    rclpy.init(context=context)
    sim = [Parameter('use_sim_time', value=True)]
    nodes = [rclpy.create_node(f'clocked_{i}', context=context, parameter_overrides=sim)
             for i in range(3)]
    wall = rclpy.create_node('wall_clocked', context=context)
    executor = TickExecutor(context=context)
    try:
        assert share_clock(nodes + [wall]) == 2
        for n in nodes + [wall]:
            executor.add_node(n)
        pub = wall.create_publisher(Clock, '/clock', 10)
        _spin_until(executor, lambda: pub.get_subscription_count() == 1)
        assert wall.count_subscribers('/clock') == 1
        stamp = Clock()
        stamp.clock.sec, stamp.clock.nanosec = 12, 345
        _spin_until(executor, lambda: pub.publish(stamp) or all(
            n.get_clock().now().nanoseconds == 12_000_000_345 for n in nodes))
        assert wall.get_clock().now().nanoseconds > 1_000_000_000_000_000_000
    finally:
        executor.shutdown()
        for n in nodes + [wall]:
            n.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.mark.ros
def test_background_node_on_the_tick_executor_closes_cleanly_under_traffic() -> None:
    """A BackgroundNode closed while a 1 kHz stream flows: no crash, its messages were taken.

    Destroying a node under a TickExecutor still waiting on its handles crashed the process;
    `close` joins the spinning thread first. Five rounds in one process.
    """
    from std_msgs.msg import Int32

    from flapping_flight.nodes.executor import TickExecutor
    from flapping_flight.nodes.runner import BackgroundNode
    source = BackgroundNode('background_source')
    pub = source.node.create_publisher(Int32, 'background_numbers', 10)
    source.node.create_timer(0.001, lambda: pub.publish(Int32(data=1)))
    source.start()
    try:
        for _ in range(5):
            probe = BackgroundNode('background_probe')
            assert isinstance(probe.executor, TickExecutor)
            got = []
            probe.node.create_subscription(Int32, 'background_numbers',
                                           lambda m: got.append(m.data), 10)
            probe.start()
            end = time.monotonic() + WAIT
            while len(got) < 20:
                assert time.monotonic() < end, 'no messages'
                time.sleep(0.01)
            probe.close()
            assert probe.error is None
    finally:
        source.close()


@pytest.mark.ros
def test_a_signalled_stop_waits_for_the_context_shutdown_of_another_thread() -> None:
    # rclpy's signal thread shuts the context down while the interrupted main thread goes on to
    # destroy the nodes (a SIGSEGV in Publisher.destroy when they overlapped): run_nodes waits
    # for the shutdown first, and gives up after its timeout when none comes.
    import threading

    from flapping_flight.nodes.runner import _await_signal_shutdown
    rclpy.init()
    try:
        t0 = time.monotonic()
        assert not _await_signal_shutdown(0.05)
        assert 0.05 <= time.monotonic() - t0 < WAIT
        threading.Timer(0.1, rclpy.shutdown).start()
        t0 = time.monotonic()
        assert _await_signal_shutdown(WAIT)
        assert 0.1 <= time.monotonic() - t0 < WAIT and not rclpy.ok()
    finally:
        rclpy.try_shutdown()


@pytest.mark.ros
def test_a_node_whose_constructor_rejects_its_parameters_is_destroyed_before_the_exit(
        capsys) -> None:
    # The node a constructor had built before it raised must not be left to the interpreter's
    # exit: run_nodes destroys it (its publishers and services gone) and exits 2.
    from rclpy.node import Node
    from std_msgs.msg import Int32

    from flapping_flight.nodes.params import ParameterFileError
    from flapping_flight.nodes.runner import run_nodes
    built = []

    class Rejecting(Node):
        def __init__(self) -> None:
            super().__init__('rejecting_node')
            built.append(self)
            self.pub = self.create_publisher(Int32, 'rejecting_numbers', 10)
            raise ParameterFileError('rejecting_node: params.yaml: key x.y: expected > 0')

    assert run_nodes([Rejecting], args=[]) == 2
    assert 'rejecting_node: params.yaml: key x.y' in capsys.readouterr().err
    node, = built
    assert list(node.publishers) == [] and list(node.services) == []
