"""Process entry point shared by every node: init, spin, clean shutdown, exit code.

Follows the Jazzy examples: ``rclpy.init``, build the node, spin an executor, catch
KeyboardInterrupt and ExternalShutdownException (SIGINT and SIGTERM), destroy the node and
``try_shutdown``. The executor is `flapping_flight.nodes.executor.TickExecutor`, a
SingleThreadedExecutor that calls subscription callbacks without rebuilding its wait set;
``$FLAPPING_FLIGHT_EXECUTOR=single`` selects rclpy's own SingleThreadedExecutor (to compare, or
should ours misbehave). The experimental EventsExecutor of rclpy 7.1.6, measured here, never
fires a timer and never returns from ``spin()`` on SIGINT/SIGTERM, so it is only for
experiments (``=events``) with nodes without timers. Never the MultiThreadedExecutor. A node
started with an invalid parameter exits with status 2 and a message naming the file and key.
A node that hangs can be asked where: ``kill -USR2 <pid>`` (`STACK_DUMP_SIGNAL`) writes the
Python stack of each of its threads to its stderr and lets it run on.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import sys
import time
from typing import Any, Callable, Sequence

from .params import ParameterFileError

ENV_EXECUTOR = 'FLAPPING_FLIGHT_EXECUTOR'
_SIGNAL_RETRIES = 3
SIGNAL_SHUTDOWN_WAIT = 1.0  # s wall: a stop waits this long at most for the signal's shutdown
STACK_DUMP_SIGNAL = signal.SIGUSR2  # every thread's Python stack to stderr, the node runs on


EXECUTORS = ('tick', 'single', 'events')


def make_executor(context: Any = None) -> Any:
    """Return the executor ``$FLAPPING_FLIGHT_EXECUTOR`` names (tick, single, events; tick)."""
    from rclpy.executors import SingleThreadedExecutor
    name = os.environ.get(ENV_EXECUTOR, 'tick')
    if name not in EXECUTORS:
        raise ValueError(f'${ENV_EXECUTOR}: expected one of {", ".join(EXECUTORS)}, got {name!r}')
    if name == 'single':
        return SingleThreadedExecutor(context=context)
    if name == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    from .executor import TickExecutor
    return TickExecutor(context=context)


def _spin(executor: Any, paced: Sequence[Any] = ()) -> None:
    """Spin until shutdown, riding out rclpy 7.1.6's failed take on a signal.

    A SIGINT/SIGTERM that lands inside ``take_message`` turns into ``RuntimeError: Unable to
    convert call argument`` (measured: about 1 stop in 10 under a 1 kHz stream) before rclpy's
    handler has shut the context down; spinning on then ends with the shutdown.
    """
    for attempt in range(_SIGNAL_RETRIES + 1):
        try:
            if paced:
                _spin_paced(executor, paced)
            else:
                executor.spin()
            return
        except RuntimeError as exc:
            if 'Unable to convert call argument' not in str(exc) or attempt == _SIGNAL_RETRIES:
                raise


def _spin_paced(executor: Any, paced: Sequence[Any]) -> None:
    """Spin, and run each paced node's `run_due` when its `next_due` wall time has come.

    A node paced to the wall clock (sim_node in real time) gets its deadlines from the thread
    that runs its callbacks: the executor waits for messages until the earliest deadline, then
    takes what has come by then (one wait without timeout) and runs the due node. One thread,
    so a callback never waits for the GIL behind the paced work, nor the other way round.
    """
    from .executor import SHUTDOWN_CHECK
    context = executor.context
    while context.ok():
        dues = [(due, node) for node in paced if (due := node.next_due()) is not None]
        now = time.monotonic()
        if not dues:
            executor.spin_once(timeout_sec=SHUTDOWN_CHECK)
            continue
        due, node = min(dues, key=lambda d: d[0])
        if due > now:
            executor.spin_once(timeout_sec=min(due - now, SHUTDOWN_CHECK))
            if time.monotonic() < due:
                continue
        executor.spin_once(timeout_sec=0.0)
        node.run_due()


def run_node(factory: Callable[[], Any], args: list[str] | None = None) -> int:
    """Run one node until shutdown; return the process exit code.

    The node may set an integer attribute ``exit_code`` (default 0) before it calls
    ``rclpy.shutdown`` itself, to end the process with that status.
    """
    return run_nodes([factory], args)


def run_nodes(factories: Sequence[Callable[[], Any]], args: list[str] | None = None) -> int:
    """Run several nodes in this process on one executor until shutdown; return the exit code.

    The nodes are built in order on the default context (node-qualified ``--ros-args`` reach
    each by its name) and spun by one `make_executor` executor, so their messages to each other
    never leave the process. The exit code is the first non-zero ``exit_code`` of a node (2 for
    an invalid parameter file). Every node built is closed and destroyed, in reverse order.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from ..realtime import raise_receive_threads, tight_timer_slack
    signal_stops = (KeyboardInterrupt, ExternalShutdownException, RuntimeError)
    _register_stack_dump()
    tight_timer_slack()     # before rclpy's threads, which inherit it
    rclpy.init(args=sys.argv if args is None else args)
    nodes: list[Any] = []
    code = 0
    try:
        for factory in factories:
            nodes.append(_build(factory))
        share_clock(nodes)
        priority, raised = raise_receive_threads()
        if raised:
            nodes[0].get_logger().info(f'{len(raised)} DDS receive threads at SCHED_FIFO '
                                       f'{priority}, one above the nodes')
        freeze_startup_objects()
        executor = make_executor()
        if hasattr(executor, 'collect_when_idle'):
            executor.collect_when_idle()    # no collection inside a tick's chain
        for node in nodes:      # `diagnostics.after_tick`: work for the executor's idle moments
            node.run_later = getattr(executor, 'later', None)
        intra = route_in_process(nodes, executor)
        if intra is not None and intra.routes:
            nodes[0].get_logger().info('in-process delivery: ' + ', '.join(
                f'{topic} ({len(inboxes)} subscription{"s" * (len(inboxes) > 1)})'
                for topic, inboxes in sorted(intra.routes.items())))
        for node in nodes:
            executor.add_node(node)
        try:
            _spin(executor, [node for node in nodes if hasattr(node, 'next_due')])
        finally:
            if sys.exc_info()[0] in signal_stops:
                _await_signal_shutdown()    # let rclpy's signal thread finish first
            executor.shutdown()
    except ParameterFileError as exc:
        sys.stderr.write(f'{exc}\n')
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        _await_signal_shutdown()        # (a signal during the nodes' start)
    except RuntimeError:
        # rclpy 7.1.6 reports a signal landing inside an rcl call as a RuntimeError (the wait set
        # or a node created on the context the signal has just shut down): a clean stop then.
        if rclpy.ok():
            raise
        _await_signal_shutdown()
    finally:
        for node in reversed(nodes):
            code = code or int(getattr(node, 'exit_code', 0))
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


def _register_stack_dump() -> None:
    """Dump every thread's stack to stderr on `STACK_DUMP_SIGNAL` (not where stderr is no file)."""
    try:
        faulthandler.register(STACK_DUMP_SIGNAL, all_threads=True)
    except (AttributeError, OSError, ValueError):    # io.UnsupportedOperation is both
        pass


def _build(factory: Callable[[], Any]) -> Any:
    """Build one node; if its constructor raises, destroy what it had made of the node first.

    A constructor that rejects a parameter file has already created an rclpy node (its
    parameter services and publishers); left to the garbage collector, that would be torn
    down during the interpreter's exit, after the context's shutdown and in no set order.
    """
    try:
        return factory()
    except BaseException as exc:
        for node in _nodes_of(exc):
            try:
                node.destroy_node()
            except Exception:   # a node whose own __init__ failed early: nothing to destroy
                pass
        raise


def _nodes_of(exc: BaseException) -> list[Any]:
    """Return the rclpy nodes that are ``self`` of a frame `exc` passed through, innermost last."""
    from rclpy.node import Node
    found: list[Any] = []
    tb = exc.__traceback__
    while tb is not None:
        obj = tb.tb_frame.f_locals.get('self')
        if isinstance(obj, Node) and not any(obj is seen for seen in found):
            found.append(obj)
        tb = tb.tb_next
    return found


def _await_signal_shutdown(timeout: float = SIGNAL_SHUTDOWN_WAIT) -> bool:
    """Wait until the context is shut down after a signal; return whether it is.

    On SIGINT/SIGTERM rclpy's own signal thread shuts the context down while this thread,
    interrupted, goes on to destroy the nodes. Destroying a publisher while rcl_shutdown runs in
    that thread crashed the process (SIGSEGV in ``Publisher.destroy`` in 5 of 240 stops of
    marg_fusion_node signalled 0.2-2.5 s after its start; 0 of 240 with this wait, measured).
    The context reads not ok once rcl_shutdown is done. A stop without a signal (an error) has
    a context that stays ok: it waits `timeout` at most.
    """
    import rclpy
    end = time.monotonic() + timeout
    while rclpy.ok():
        if time.monotonic() >= end:
            return False
        time.sleep(0.001)
    return True


def route_in_process(nodes: Sequence[Any], executor: Any) -> Any:
    """Give several nodes on a TickExecutor in-process delivery of the topics they share.

    Returns the `flapping_flight.nodes.intra.IntraProcess` installed on the executor, or None:
    one node, another executor, or ``$FLAPPING_FLIGHT_INTRA_PROCESS=off``.
    """
    from .intra import ENV_SWITCH, IntraProcess
    switch = os.environ.get(ENV_SWITCH, 'on')
    if switch not in ('on', 'off'):
        raise ValueError(f'${ENV_SWITCH}: expected on or off, got {switch!r}')
    if len(nodes) < 2 or switch == 'off' or not hasattr(executor, 'intra'):
        return None
    executor.intra = IntraProcess(list(nodes))
    return executor.intra


def freeze_startup_objects() -> None:
    """Move everything built so far out of the garbage collector's reach (``gc.freeze``).

    A node process holds about 230,000 objects once rclpy, numpy, MuJoCo and torch are loaded;
    a full collection of them takes 75 ms on these machines (measured), which in real time is
    37 control ticks without commands. What the nodes built at startup lives as long as the
    process, so it is frozen: later full collections scan only what came after (0.01 ms).
    """
    import gc
    gc.collect()
    gc.freeze()


def share_clock(nodes: Sequence[Any]) -> int:
    """Let the nodes on sim time share the first one's /clock subscription; return how many.

    Each rclpy node on ``use_sim_time`` has a TimeSource subscribed to /clock; in one process
    the others' would take every /clock message again (500 Hz each). Their clocks are attached
    to the first node's TimeSource instead, which sets them all on each /clock, and their own
    subscriptions are destroyed. A node whose ``use_sim_time`` is changed later keeps the shared
    clock (the container runs the graph's nodes on one time base).
    """
    sim = [n for n in nodes if getattr(getattr(n, '_time_source', None), 'ros_time_is_active',
                                       False)]
    if len(sim) < 2:
        return 0
    source = sim[0]._time_source
    for node in sim[1:]:
        node._time_source.detach_node()
        source.attach_clock(node.get_clock())
    return len(sim) - 1


class BackgroundNode:
    """An rclpy node on a context of its own, spun by `make_executor`'s executor in a thread.

    For the client side of a graph (the demo, ``escape-graph``, tests): create the node's
    subscriptions and clients on `node`, then `start`; `close` stops the executor, joins its
    thread and only then destroys the node (destroying it under a waiting TickExecutor
    crashed the process). A callback that raises while the context is live ends the spin and
    is kept in `error`. The executor is the graph's (TickExecutor): rclpy's
    SingleThreadedExecutor spent about 0.4 ms of CPU on each of the demo's 500 Hz
    controller/state messages, a fifth of a core the real-time graph needs.
    """

    def __init__(self, name: str, domain_id: int | None = None, sim_time: bool = False) -> None:
        import threading

        import rclpy
        from rclpy.parameter import Parameter
        self._rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        overrides = [Parameter('use_sim_time', value=True)] if sim_time else []
        self.node = rclpy.create_node(name, context=self.context,
                                      parameter_overrides=overrides)
        self.executor = make_executor(context=self.context)
        self.executor.add_node(self.node)
        self.error: Exception | None = None
        self._thread = threading.Thread(target=self._spin, daemon=True)

    def start(self) -> 'BackgroundNode':
        """Start spinning; return self."""
        self._thread.start()
        return self

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException
        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass
        except Exception as exc:  # noqa: BLE001 - kept for the owner; a shut-down context is not
            if self.context.ok():
                self.error = exc

    def close(self, timeout: float = 2.0) -> None:
        """Stop the executor, join the thread, destroy the node and shut the context down."""
        self.executor.shutdown(timeout_sec=timeout)
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)
