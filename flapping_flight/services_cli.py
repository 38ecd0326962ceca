"""``flapping-flight trigger|takeoff|land|arm|disarm``: call the graph's std_srvs/Trigger services.

``trigger`` calls escape/trigger (policy_node), ``takeoff`` and ``land`` the controller's
services, ``arm`` and ``disarm`` the hardware bridge's (the robot's motors; names and types from
`flapping_flight.interfaces`). The response message is printed;
the exit status is 0 when the service answered ``success: true``, 1 on ``success: false`` and 2
when the service was not available (or did not answer) within ``--timeout``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import os
import sys
import time

from flapping_flight.interfaces import ARM, DISARM, ESCAPE_TRIGGER, LAND, Service, TAKEOFF

#: Subcommand -> the Trigger service it calls.
SERVICES = {'trigger': ESCAPE_TRIGGER, 'takeoff': TAKEOFF, 'land': LAND, 'arm': ARM,
            'disarm': DISARM}
DEFAULT_TIMEOUT = 5.0  # s wall, discovery plus the answer (discovery on loopback takes < 1 s)
EXIT_SUCCESS, EXIT_REFUSED, EXIT_UNAVAILABLE = 0, 1, 2


@dataclass(frozen=True)
class TriggerResult:
    """The outcome of one call: ``answered`` False means no service (or no answer) in time."""

    answered: bool
    success: bool
    message: str

    @property
    def exit_code(self) -> int:
        """Return the process exit status of this outcome."""
        if not self.answered:
            return EXIT_UNAVAILABLE
        return EXIT_SUCCESS if self.success else EXIT_REFUSED


def call_trigger(service: Service, timeout: float, domain_id: int | None = None) -> TriggerResult:
    """Call a Trigger service once, waiting at most `timeout` wall seconds in all.

    Parameters
    ----------
    service
        The service (relative name, resolved in the root namespace).
    timeout
        Wall seconds for discovery and the answer together.
    domain_id
        ROS_DOMAIN_ID to use (default: the environment's).

    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node(f'flapping_flight_cli_{os.getpid()}', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    deadline = time.monotonic() + timeout
    try:
        client = node.create_client(service.srv_type, service.name)
        if not client.wait_for_service(timeout_sec=timeout):
            return TriggerResult(False, False, f'service {service.name} ({service.type_name}) '
                                 f'not available within {timeout:g} s')
        future = client.call_async(service.srv_type.Request())
        executor.spin_until_future_complete(future,
                                            timeout_sec=max(0.0, deadline - time.monotonic()))
        if not future.done():
            return TriggerResult(False, False, f'service {service.name} did not answer within '
                                 f'{timeout:g} s')
        response = future.result()
        return TriggerResult(True, bool(response.success), response.message)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options shared by the service commands."""
    parser.add_argument('--timeout', type=float, default=DEFAULT_TIMEOUT, metavar='S',
                        help=f'seconds to wait for the service and its answer '
                        f'(default {DEFAULT_TIMEOUT:g})')
    parser.add_argument('--domain-id', type=int, default=None, metavar='N',
                        help="ROS_DOMAIN_ID (default: the environment's)")


def run(args: argparse.Namespace) -> int:
    """Call the service of ``args.command``; print its message; return the exit status."""
    service = SERVICES[args.command]
    if not args.timeout > 0.0:
        sys.stderr.write(f'--timeout {args.timeout}: expected a positive number of seconds\n')
        return EXIT_UNAVAILABLE
    try:
        result = call_trigger(service, args.timeout, args.domain_id)
    except KeyboardInterrupt:
        sys.stderr.write(f'flapping-flight {args.command}: interrupted\n')
        return EXIT_UNAVAILABLE
    if not result.answered:
        sys.stderr.write(f'flapping-flight {args.command}: {result.message}\n')
    else:
        sys.stdout.write(f'{result.message}\n')
        if not result.success:
            sys.stderr.write(f'flapping-flight {args.command}: {service.name} refused\n')
    return result.exit_code
