"""Build diagnostic_msgs/DiagnosticArray messages from plain dictionaries."""

from __future__ import annotations

from typing import Any, Mapping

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


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)
