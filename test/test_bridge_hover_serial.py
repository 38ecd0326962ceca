"""The unchanged flight stack flies the robot emulator through hardware_bridge_node over serial.

Real processes (`bridge_flight.fly`): the emulator opens a pseudo-terminal pair and the bridge
opens its other end with pyserial (``serial:///dev/pts/N?baud=921600``), as it would a UART.

Known answers: the robot is armed, climbs to the sequencer's hover altitude and holds it for
10 s within 5 cm (mocap), the controller in HOVER throughout; with policy_node in the graph,
``escape/trigger`` is then accepted, the robot moves beyond the completion distance, never
touches the floor and is back in HOVER; the launcher and the emulator stop cleanly. Without
policy_node installed, the hover alone.
"""

from bridge_flight import fly, GRAPH_NODES, installed
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_hover_10s_then_the_escape_over_a_serial_pty_pair():
    missing = [n for n in GRAPH_NODES if not installed(n)]
    assert not missing, f'graph executables not installed: {missing}'
    fly('serial', cut=False, escape=installed('policy_node'))
