"""Process entry point shared by every node: init, spin, clean shutdown, exit code.

Follows the Jazzy examples: ``rclpy.init``, build the node, spin an executor, catch
KeyboardInterrupt and ExternalShutdownException (SIGINT and SIGTERM), destroy the node and
``try_shutdown``. The executor is the SingleThreadedExecutor: the experimental EventsExecutor of
rclpy 7.1.6 costs half the CPU per message (RCLPY_PERF.md) but, measured here, never fires a
wall-clock timer and never returns from ``spin()`` on SIGINT/SIGTERM, so it is opt-in
(``$FLAPPING_FLIGHT_EXECUTOR=events``) for nodes without timers. Never the
MultiThreadedExecutor. A node started with an invalid parameter exits with status 2 and a
message naming the file and key.
"""

from __future__ import annotations

import os
import sys
from typing import Any, Callable

from .params import ParameterFileError

ENV_EXECUTOR = 'FLAPPING_FLIGHT_EXECUTOR'
_SIGNAL_RETRIES = 3


def make_executor() -> Any:
    """Return the executor: SingleThreadedExecutor unless ``$FLAPPING_FLIGHT_EXECUTOR=events``."""
    from rclpy.executors import SingleThreadedExecutor
    if os.environ.get(ENV_EXECUTOR, 'single') != 'events':
        return SingleThreadedExecutor()
    try:
        from rclpy.experimental import EventsExecutor
    except ImportError:
        return SingleThreadedExecutor()
    return EventsExecutor()


def _spin(executor: Any) -> None:
    """Spin until shutdown, riding out rclpy 7.1.6's failed take on a signal.

    A SIGINT/SIGTERM that lands inside ``take_message`` turns into ``RuntimeError: Unable to
    convert call argument`` (measured: about 1 stop in 10 under a 1 kHz stream) before rclpy's
    handler has shut the context down; spinning on then ends with the shutdown.
    """
    for attempt in range(_SIGNAL_RETRIES + 1):
        try:
            executor.spin()
            return
        except RuntimeError as exc:
            if 'Unable to convert call argument' not in str(exc) or attempt == _SIGNAL_RETRIES:
                raise


def run_node(factory: Callable[[], Any], args: list[str] | None = None) -> int:
    """Run one node until shutdown; return the process exit code.

    The node may set an integer attribute ``exit_code`` (default 0) before it calls
    ``rclpy.shutdown`` itself, to end the process with that status.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=sys.argv if args is None else args)
    node = None
    code = 0
    try:
        node = factory()
        executor = make_executor()
        executor.add_node(node)
        try:
            _spin(executor)
        finally:
            executor.shutdown()
    except ParameterFileError as exc:
        sys.stderr.write(f'{exc}\n')
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # rclpy 7.1.6 reports a signal landing inside an rcl call as a RuntimeError (the wait set
        # or a node created on the context the signal has just shut down): a clean stop then.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            code = code or int(getattr(node, 'exit_code', 0))
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code
