"""TickExecutor: rclpy's SingleThreadedExecutor with a direct path for subscription callbacks.

Why: rclpy's executors rebuild their wait set from every entity of every node (a node has
about twenty: six parameter services, the /clock subscription, one QoS-event waitable per
publisher and subscription) on every wake-up, and wrap each callback in a Task. Measured on
these machines that is 420-450 us of CPU per received message (RCLPY_PERF.md), which is what
capped the lockstep graph below real time: marg_fusion_node alone receives five messages per
2 ms tick. The EventsExecutor of rclpy 7.1.6 costs less but, measured here, never fires a timer
and never returns from ``spin()`` on SIGINT/SIGTERM.

What it does: one wait set of the nodes' subscriptions, timers, services, clients and guard
conditions, rebuilt only when an entity is added or removed. Every ready timer, subscription,
client response and service request is taken and its callback called directly, in that order
(rclpy's), every ready one per wake-up (a subscription with `TAKES_PER_WAKE` up to that many
of its messages); a client response's future runs its done-callbacks right there. What is
left (a node's guard condition, a pending task such as a coroutine) is handed to the
SingleThreadedExecutor's own machinery, unchanged: one such hand-over rebuilds
the full wait set, 1-2 ms in the four-node flight stack on a fast machine and up to 13 ms on a
slow one, so neither a service call nor a client's reply costs one (measured: the few
hand-overs of one escape trigger used to starve the 500 Hz stream for 10-30 ms in real time,
enough for the robot's 50 ms command watchdog). QoS-event waitables (incompatible QoS
warnings) are not waited on; they are served by that machinery on every hand-over and at least
every ``WAITABLE_PERIOD`` seconds (5 s: a warning a few seconds late costs nothing, while the
hand-overs at 4 per second, 0.1-1.1 ms each in the flight-stack container, were measured among
the late commands in real time). Work nothing waits for runs at idle moments (`later`): when
some is due the executor first waits a short quiet window, serving what comes in it, and runs
one piece once nothing has: the nodes' 1 Hz diagnostics, that periodic hand-over, the
in-process routes' look at the graph, which used to run in front of a tick's samples, and, in
node processes (`collect_when_idle`), the garbage collector. A node with a coroutine callback
makes the executor run everything the base's way. Single-threaded like its base: one callback
at a time, in the spinning thread. In a container, ``intra`` (`flapping_flight.nodes.intra`)
delivers what a callback published to the other nodes of the process right after that
callback, and leaves the subscriptions it serves out of the wait set while they have no
publisher elsewhere.
"""

from __future__ import annotations

from collections import deque
import gc
import inspect
import threading
import time
from typing import Any, Callable

from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.subscription import Subscription
from rclpy.utilities import timeout_sec_to_nsec

try:
    from rclpy._rclpy_pybind11 import InvalidHandle
except ImportError:  # pragma: no cover - the name moved between rclpy releases
    from rclpy.handle import InvalidHandle

WAITABLE_PERIOD = 5.0   # s wall: QoS-event waitables are served at least this often
SHUTDOWN_CHECK = 0.1    # s wall: spin() re-checks the context at least this often
#: A subscription's attribute (its node sets it): how many of its messages one wake-up takes
#: (default 1, rclpy's). marg_fusion_node takes a tick's samples of each stream in one.
TAKES_PER_WAKE = 'takes_per_wake'
#: Idle moments (`TickExecutor.later`), s wall: nothing came for IDLE_QUIET (the gaps inside the
#: plant's burst of a tick's samples are 5-50 us, measured) since the last callback, or for
#: IDLE_QUIET_AFTER_JOB since the last idle job (one job per gap between the 500 Hz ticks); work
#: that has waited IDLE_MAX_WAIT for one runs anyway.
IDLE_QUIET = 0.0001
IDLE_QUIET_AFTER_JOB = 0.01
IDLE_MAX_WAIT = 0.5


class _WaitPlan:
    """The entities of one wait, the refill calls, and how to dispatch what is ready."""

    __slots__ = ('key', 'subs', 'timers', 'services', 'clients', 'guards', 'node_guards',
                 'slow', 'waitables', 'wait_set', 'adds', 'by_pointer')

    def __init__(self, key: tuple, nodes: list, executor_guards: list, context: Any,
                 muted: Any = ()) -> None:
        self.key = key
        self.subs, self.timers, self.services, self.clients = [], [], [], []
        self.node_guards = []
        self.waitables = False
        for node in nodes:
            self.subs.extend(s for s in node.subscriptions if s not in muted)
            self.timers.extend(node.timers)
            self.services.extend(node.services)
            self.clients.extend(node.clients)
            self.node_guards.extend(node.guards)
            self.waitables = self.waitables or any(True for _ in node.waitables)
        # A coroutine callback: the base executor runs everything.
        self.slow = any(inspect.iscoroutinefunction(e.callback)
                        for e in self.subs + self.timers + self.services)
        self.guards = self.node_guards + executor_guards
        # One wait set for the plan's life, refilled before each wait (rcl_wait empties the
        # slots of what was not ready): the calls that refill it, bound once.
        self.wait_set = _rclpy.WaitSet(len(self.subs), len(self.guards), len(self.timers),
                                       len(self.clients), len(self.services), 0, context.handle)
        ws = self.wait_set
        self.adds = ([(ws.add_subscription, e.handle) for e in self.subs]
                     + [(ws.add_timer, e.handle) for e in self.timers]
                     + [(ws.add_service, e.handle) for e in self.services]
                     + [(ws.add_client, e.handle) for e in self.clients]
                     + [(ws.add_guard_condition, e.handle) for e in self.guards])
        self.by_pointer = {kind: {e.handle.pointer: e for e in entities} for kind, entities in (
            ('subscription', self.subs), ('timer', self.timers), ('service', self.services),
            ('client', self.clients))}


def _plan_key(nodes: list) -> tuple:
    """Identify the entity sets of the nodes: the node and entity objects, in order."""
    key = []
    for node in nodes:
        key.append(id(node))
        for entities in (node._subscriptions, node._timers, node._services, node._clients,
                         node._guards):
            key.append(len(entities))
            key.extend(map(id, entities))
    return tuple(key)


class TickExecutor(SingleThreadedExecutor):
    """A SingleThreadedExecutor that runs ready callbacks without rebuilding its wait set."""

    def __init__(self, *, context: Any = None) -> None:
        super().__init__(context=context)
        self._plan: _WaitPlan | None = None
        self._last_slow = time.monotonic()
        self._idle_jobs: deque[tuple[Callable[..., Any], tuple, float]] = deque()
        self._busy_since_job = True     # a callback ran since the last idle job
        self._idle_gc = False           # `collect_when_idle`
        self._gc_due_since: float | None = None
        self._replan = True             # look at the nodes' entities before the next wait
        #: The container's in-process routes (`flapping_flight.nodes.intra`), run after each
        #: callback; None: every message goes through DDS.
        self.intra: Any = None
        # Held by spin_once: its wait set holds raw handles (the guards' too), which must not
        # be destroyed under it (`shutdown` from another thread waits for it).
        self._spinning = threading.RLock()

    def spin(self) -> None:
        """Execute callbacks until shutdown, re-checking it at least every ``SHUTDOWN_CHECK``.

        The bound covers a lost wake-up: a signal's guard trigger taken by a hand-over before
        the signal handler has shut the context down would otherwise leave the idle wait
        blocked for good (seen once: a node that never stopped on SIGINT).
        """
        while self._context.ok() and not self._is_shutdown:
            self.spin_once(timeout_sec=SHUTDOWN_CHECK)

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        """Stop; wait for a `spin_once` in another thread to leave its wait; clean up.

        rclpy's shutdown destroys the executor's guard conditions at once, while a spinning
        thread may still wait on them: in the TickExecutor's own wait set that crashed the
        process (a BackgroundNode closed under a 1 kHz stream).
        """
        with self._shutdown_lock:
            if not self._is_shutdown:
                self._is_shutdown = True
                if self._guard is not None:
                    self._guard.trigger()
        wait = 5.0 if timeout_sec is None or timeout_sec < 0 else timeout_sec
        if self._spinning.acquire(timeout=wait):
            self._spinning.release()
        return super().shutdown(timeout_sec)

    def wake(self) -> None:
        """Note that a node's entities changed (rclpy's Node.create_* and destroy_* call it)."""
        self._replan = True
        super().wake()

    def add_node(self, node: Any) -> bool:
        """Add a node (the next wait includes its entities)."""
        self._replan = True
        return super().add_node(node)

    def remove_node(self, node: Any) -> None:
        """Remove a node (the next wait leaves its entities out)."""
        self._replan = True
        super().remove_node(node)

    def spin_once(self, timeout_sec: float | None = None) -> None:
        """Wait for work once; run every ready callback (the base runs tasks and guards)."""
        with self._spinning:
            if not self._is_shutdown:
                self._spin_once(timeout_sec)

    def later(self, work: Callable[..., Any], *args: Any) -> None:
        """Run ``work(*args)`` at an idle moment: nothing has come for a while (`IDLE_QUIET`).

        For what the 500 Hz chain does not wait for (the nodes' 1 Hz diagnostics,
        `flapping_flight.nodes.diagnostics.after_tick`): one job per gap between two bursts
        of work, in order, so that it runs in the slack after a tick's command rather than in
        front of, or amid, the next tick's samples; after `IDLE_MAX_WAIT` without an idle
        moment it runs anyway.
        """
        self._idle_jobs.append((work, args, time.monotonic()))

    def collect_when_idle(self) -> None:
        """Collect garbage at idle moments only: Python's automatic collection is turned off.

        The collector runs when the allocations since the last collection pass its threshold,
        at whatever instruction makes the 700th, a tick's chain included (gen 0 took 30-100 us
        in the flight-stack container, about 30 times a second). Here the same collections
        (the same thresholds, generation by generation) wait for an idle moment, at most
        `IDLE_MAX_WAIT`. For the process's lifetime (`flapping_flight.nodes.runner`).
        """
        gc.disable()
        self._idle_gc = True

    def _collect(self) -> None:
        """Collect the oldest generation whose count has passed its threshold, as CPython does."""
        self._gc_due_since = None
        counts, thresholds = gc.get_count(), gc.get_threshold()
        gen = 0
        for g in (2, 1):
            if thresholds[g] and counts[g] > thresholds[g]:
                gen = g
                break
        gc.collect(gen)

    def _spin_once(self, timeout_sec: float | None) -> None:
        plan, intra = self._plan, self.intra
        # The nodes' entities change only through `wake` (rclpy's Node.create_* and destroy_*
        # call it), `add_node` and `remove_node`; the muted subscriptions with the routes'
        # version.
        if (plan is None or self._replan
                or (intra is not None and plan.key[0] != intra.version)):
            self._replan = False
            nodes = self.get_nodes()
            key = (-1 if intra is None else intra.version, *_plan_key(nodes))
            if plan is None or plan.key != key:
                plan = self._plan = _WaitPlan(key, nodes, [self._guard, self._sigint_gc],
                                              self._context,
                                              () if intra is None else intra.muted)
        if plan.slow:
            self._replan = True
            super().spin_once(timeout_sec)
            self._drain()
            return
        if self._pending_tasks():
            self._hand_over()
        try:
            job, due_since = self._idle_job(plan)
            if job is not None and timeout_sec is not None and timeout_sec < IDLE_QUIET:
                job = None      # a look at what is ready (the plant's at its tick): no idle work
            if job is None:
                if self._wait_and_run(plan, timeout_sec_to_nsec(timeout_sec)):
                    self._busy_since_job = True
                return
            # Work for an idle moment: first a quiet window, in which what comes is served.
            quiet = IDLE_QUIET if self._busy_since_job else IDLE_QUIET_AFTER_JOB
            if self._wait_and_run(plan, timeout_sec_to_nsec(quiet)):
                self._busy_since_job = True
                if time.monotonic() - due_since < IDLE_MAX_WAIT:
                    return
        except InvalidHandle:
            self._plan = None  # an entity went away under us: rebuild next time
            return
        self._busy_since_job = False
        job()
        self._drain()

    def _idle_job(self, plan: _WaitPlan) -> tuple[Callable[[], Any] | None, float]:
        """Return the work due for an idle moment and since when (time.monotonic), or None.

        A job of `later`; else a garbage collection (`collect_when_idle`); else the in-process
        routes' look at the graph (`IntraProcess.check`, about once a second, up to 3 ms
        measured: 1-2 ticks in real time); else the hand-over that serves the QoS-event
        waitables (every `WAITABLE_PERIOD`, 0.1-1.1 ms).
        """
        if self._idle_jobs:
            return self._run_later_job, self._idle_jobs[0][2]
        now = time.monotonic()
        if self._idle_gc and gc.get_count()[0] > gc.get_threshold()[0]:
            if self._gc_due_since is None:
                self._gc_due_since = now
            return self._collect, self._gc_due_since
        intra = self.intra
        if intra is not None and now >= intra.next_check:
            return intra.check, intra.next_check
        if plan.waitables and now - self._last_slow > WAITABLE_PERIOD:
            return self._hand_over, self._last_slow + WAITABLE_PERIOD
        return None, now

    def _run_later_job(self) -> None:
        work, args, _ = self._idle_jobs.popleft()
        work(*args)

    def _drain(self) -> None:
        """Run the in-process deliveries the callbacks so far have queued."""
        if self.intra is not None:
            self.intra.drain()

    def _wait_and_run(self, plan: _WaitPlan, timeout_nsec: int) -> bool:
        """Wait once on the plan's entities; run what is ready, in rclpy's order per kind.

        Returns whether anything was ready (False: the wait timed out, or a shutdown).
        """
        wait_set = plan.wait_set
        wait_set.clear_entities()
        for add, handle in plan.adds:
            add(handle)
        wait_set.wait(timeout_nsec)
        if self._is_shutdown or not self._context.ok():
            return False
        guards_ready = wait_set.get_ready_entities('guard_condition')
        guard = self._guard
        if guards_ready and guard is not None and guard.handle.pointer in guards_ready:
            self._replan = True     # an entity added or removed, a node added: look again
        node_guard = False
        for condition in plan.node_guards:
            if condition.handle.pointer in guards_ready:
                condition._executor_triggered = True  # the base executor runs its callback
                node_guard = True
        ready = {kind: wait_set.get_ready_entities(kind)
                 for kind in ('timer', 'subscription', 'client', 'service')}
        # After each callback, what it published to a node of this process is delivered
        # before the next ready entity is taken: one tick's chain runs through in one wake-up
        # (its DDS copies held until then, `IntraProcess.hold_dds`).
        drain, intra = self._drain, self.intra
        if intra is not None:
            intra.hold_dds = True
        try:
            for pointer in ready['timer']:
                self._call_timer(plan.by_pointer['timer'].get(pointer))
                drain()
            for pointer in ready['subscription']:
                sub = plan.by_pointer['subscription'].get(pointer)
                for _ in range(getattr(sub, TAKES_PER_WAKE, 1)):
                    if not self._take_and_call(sub):
                        break
                    drain()
            for pointer in ready['client']:
                self._take_response(plan.by_pointer['client'].get(pointer))
                drain()
            for pointer in ready['service']:
                self._serve(plan.by_pointer['service'].get(pointer))
                drain()
        finally:
            if intra is not None:
                intra.release()
        # The executor's own guard only wakes the wait (a node added, a task done, shutdown):
        # work for the base only when a task waits.
        if node_guard or (guards_ready and self._pending_tasks()):
            self._hand_over()
        return bool(guards_ready) or any(ready.values())

    def _pending_tasks(self) -> bool:
        """Return whether a task (a coroutine callback, a future's continuation) is not done."""
        with self._tasks_lock:
            if not self._tasks:
                return False
            self._tasks = [t for t in self._tasks if not t[0].done()]
            return bool(self._tasks)

    def _take_and_call(self, sub: Subscription | None) -> bool:
        """Take one message of `sub` and run its callback; return whether there was one."""
        if sub is None:
            return False
        with sub.handle:
            msg_info = sub.handle.take_message(sub.msg_type, sub.raw)
        if msg_info is None:
            return False
        if sub._callback_type is Subscription.CallbackType.MessageOnly:
            sub.callback(msg_info[0])
        else:
            sub.callback(*msg_info)
        return True

    @staticmethod
    def _call_timer(tmr: Any) -> None:
        if tmr is None:
            return
        with tmr.handle:
            if not tmr.handle.is_timer_ready():  # rcl reports cancelled timers ready
                return
            tmr.handle.call_timer()
        tmr.callback()

    def _take_response(self, client: Any) -> None:
        if client is None:
            return
        with client.handle:
            header, response = client.handle.take_response(client.srv_type.Response)
        if header is None:
            return
        try:
            future = client.get_pending_request(header.request_id.sequence_number)
        except KeyError:
            return  # the request was cancelled
        # No executor set on the future: its done-callbacks run here, now, in this thread, as
        # the executor's own would run them next, without a task and the hand-over that runs
        # it (a full wait-set rebuild: 13 ms measured in the flight-stack container on a slow
        # machine, when policy_node's escape/trigger got its controller's reply). A future an
        # awaiting task already set up keeps its executor, and its callbacks become tasks.
        future.set_result(response)

    @staticmethod
    def _serve(srv: Any) -> None:
        if srv is None:
            return
        with srv.handle:
            request, header = srv.handle.service_take_request(srv.srv_type.Request)
        if header is None:
            return
        srv.send_response(srv.callback(request, srv.srv_type.Response()), header)

    def _hand_over(self) -> None:
        """Let SingleThreadedExecutor run one round of everything ready (never blocks)."""
        self._last_slow = time.monotonic()
        self._replan = True     # its wait may have taken this executor's guard
        super().spin_once(timeout_sec=0.0)
        self._drain()
