"""DiagnosticArray messages from plain dictionaries, and work run off the tick (`after_tick`)."""

from __future__ import annotations

from typing import Any, Callable, Mapping

OK, WARN, ERROR, STALE = 0, 1, 2, 3


def diagnostic_array(stamp: Any, name: str, level: int, message: str,
                     values: Mapping[str, Any], hardware_id: str = '') -> Any:
    """Return a DiagnosticArray with one status; values are formatted with str()."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    status = DiagnosticStatus(level=bytes([level]), name=name, message=message,
                              hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = [status]
    return msg


def after_tick(node: Any, work: Callable[..., Any], *args: Any) -> None:
    """Run ``work(*args)`` once the tick in progress is out: at the executor's next idle moment.

    A node run by `flapping_flight.nodes.runner` on the TickExecutor has ``run_later``
    (`flapping_flight.nodes.executor.TickExecutor.later`): the work then runs when no message
    is waiting, after the tick's chain has published its command; without it, at once. For
    what the command does not wait for: the 1 Hz diagnostics of the four stack nodes fall on
    the same tick and cost 0.15-0.4 ms each (measured), which made about one real-time command
    a second late, and run one per drain they still came in front of the next tick's samples.
    """
    later = getattr(node, 'run_later', None)
    if later is None:
        work(*args)
    else:
        later(work, *args)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)
