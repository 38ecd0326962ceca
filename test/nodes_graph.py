"""Helpers of the node-process tests: start node executables, and a probe node in the test.

`Processes` starts console scripts of the venv on one ROS domain (logs to files, every wait
bounded) and stops them in its ``close``: SIGINT, then SIGKILL after a bound. `Launch` runs
``flapping-flight launch`` and collects its prefixed output lines. `Probe` is an rclpy node in
its own context, spun by a thread, that records sim/ground_truth, /diagnostics and /clock and
calls services with a bounded wait.
"""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable

from flapping_flight.nodes.runner import STACK_DUMP_SIGNAL

BIN = Path(sys.executable).parent
STOP_TIMEOUT = 10.0  # s wall; SIGINT to SIGKILL
STACK_DUMP_WAIT = 1.0  # s wall for a hung node's stack dump to reach its log
CLIENT_SETTLE = 0.5  # s wall after a service appears, before the first request


class Processes:
    """Node processes of one test, on one ROS domain."""

    def __init__(self, domain: int, log_dir: Path) -> None:
        self.env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
                        ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
        self.env.pop('ROS_STATIC_PEERS', None)
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *ros_args: str) -> subprocess.Popen:
        """Start executable `name` with ``--ros-args`` and the given arguments."""
        log = open(self.log_dir / f'{name}.log', 'w')
        proc = subprocess.Popen([str(BIN / name), '--ros-args', *ros_args], env=self.env,
                                stdout=log, stderr=subprocess.STDOUT)
        log.close()
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        """Return what the process has logged so far."""
        return (self.log_dir / f'{name}.log').read_text(errors='replace')

    def wait_log(self, name: str, text: str, timeout: float) -> bool:
        """Wait until `text` is in the log of `name`; return whether it came."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in self.log(name):
                return True
            time.sleep(0.05)
        return False

    def kill(self, name: str) -> None:
        """SIGKILL one process (a crash)."""
        proc = self.procs[name]
        proc.kill()
        proc.wait(timeout=STOP_TIMEOUT)

    def close(self) -> dict[str, int]:
        """Stop every process (SIGINT, then SIGKILL); return their exit codes.

        A node still running `STOP_TIMEOUT` after its SIGINT is first asked for its threads'
        stacks (the runner's `STACK_DUMP_SIGNAL`), which its log, and so the failure, shows.
        """
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        codes = {}
        end = time.monotonic() + STOP_TIMEOUT
        for name, proc in self.procs.items():
            try:
                codes[name] = proc.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                dump_and_kill(proc)
                codes[name] = proc.wait(timeout=STOP_TIMEOUT)
        return codes


def dump_and_kill(proc: subprocess.Popen) -> None:
    """Ask a hung node for its threads' stacks (the runner's `STACK_DUMP_SIGNAL`), then SIGKILL."""
    proc.send_signal(STACK_DUMP_SIGNAL)
    time.sleep(STACK_DUMP_WAIT)
    proc.kill()


class Launch:
    """A ``flapping-flight launch`` process whose output lines are collected as they come."""

    def __init__(self, *args: str) -> None:
        cmd = [sys.executable, '-m', 'flapping_flight.cli', 'launch', *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        self.lines: list[str] = []
        self.readers = [threading.Thread(target=self._collect, args=(s,), daemon=True)
                        for s in (self.proc.stdout, self.proc.stderr)]
        for r in self.readers:
            r.start()

    def _collect(self, stream) -> None:
        for line in stream:
            self.lines.append(line.rstrip('\n'))

    def wait_for(self, *needles: tuple[str, str], timeout: float) -> list[str]:
        """Wait for one line per (prefix, text) pair; return those lines (AssertionError)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            found = [next((x for x in list(self.lines) if x.startswith(p) and t in x), None)
                     for p, t in needles]
            if all(found):
                return found
            assert self.proc.poll() is None, self.text()
            time.sleep(0.05)
        raise AssertionError(f'no {needles} within {timeout} s:\n{self.text()}')

    def stop(self, timeout: float = 30.0) -> tuple[int, float]:
        """SIGINT the launcher (SIGKILL after `timeout`); return its status and the seconds."""
        t0 = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait(timeout=STOP_TIMEOUT)
        for r in self.readers:
            r.join(timeout=5.0)
        return code, time.monotonic() - t0

    def kill(self) -> None:
        """SIGKILL the launcher if it still runs (its children die with it)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=STOP_TIMEOUT)

    def text(self) -> str:
        """Return every line so far."""
        return '\n'.join(self.lines)


class Probe:
    """A test-side node: records topics, publishes, calls services (own context, own thread)."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('test_probe', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self._clients: dict[str, Any] = {}
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException
        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def subscribe(self, topic: Any, callback: Callable[[Any], None], depth: int = 1000,
                  qos: Any = None) -> None:
        """Subscribe a Topic of flapping_flight.interfaces with a deep keep-last history."""
        from flapping_flight.interfaces import qos_profile
        profile = qos if qos is not None else qos_profile(topic.qos)
        profile.depth = depth

        def locked(msg: Any) -> None:
            with self.lock:
                callback(msg)
        self.node.create_subscription(topic.msg_type, topic.name, locked, profile)

    def call(self, service: Any, request: Any = None, timeout: float = 10.0) -> Any:
        """Call a Service of flapping_flight.interfaces; return the response (bounded wait)."""
        client = self._clients.get(service.name)
        if client is None:
            client = self.node.create_client(service.srv_type, service.name)
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f'service {service.name} not available in {timeout} s')
            # The server's response writer may match the new client's reader after the request
            # path (a reply sent before is lost): give discovery a moment, keep the client.
            time.sleep(CLIENT_SETTLE)
            self._clients[service.name] = client
        req = request if request is not None else service.srv_type.Request()
        future = client.call_async(req)
        end = time.monotonic() + timeout
        while not future.done() and time.monotonic() < end:
            time.sleep(0.005)
        if not future.done():
            raise TimeoutError(f'service {service.name} did not answer in {timeout} s')
        return future.result()

    def set_parameter(self, node: str, name: str, value: Any,
                      timeout: float = 30.0) -> tuple[bool, str]:
        """Set one parameter of a node through its set_parameters service: (successful, reason)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        service = f'/{node}/set_parameters'
        client = self._clients.get(service)
        if client is None:
            client = self.node.create_client(SetParameters, service)
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f'service {service} not available in {timeout} s')
            time.sleep(CLIENT_SETTLE)
            self._clients[service] = client
        future = client.call_async(SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()]))
        end = time.monotonic() + timeout
        while not future.done() and time.monotonic() < end:
            time.sleep(0.005)
        if not future.done():
            raise TimeoutError(f'service {service} did not answer in {timeout} s')
        result = future.result().results[0]
        return result.successful, result.reason

    def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str) -> None:
        """Wait until predicate() holds (checked under the lock); raise TimeoutError."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                if predicate():
                    return
            time.sleep(0.01)
        raise TimeoutError(f'{what} within {timeout} s')

    def close(self) -> None:
        """Stop spinning and shut the context down."""
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        self._thread.join(timeout=5.0)
