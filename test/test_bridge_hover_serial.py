"""The unchanged flight stack flies the robot emulator through hardware_bridge_node over serial.

Real processes (`bridge_flight.fly`): the emulator opens a pseudo-terminal pair and the bridge
opens its other end with pyserial (``serial:///dev/pts/N?baud=921600``), as it would a UART.

Known answers: the robot is armed, climbs to the sequencer's hover altitude and holds it for
10 s within 5 cm (mocap), the controller in HOVER throughout; then the robot's radio dies
(the emulator's fault injection): the bridge reports the loss, the controller goes to
FAILSAFE, the motors stop, and the launcher and the emulator stop cleanly. The escape, the
same code above the link, is flown over UDP (test_bridge_escape.py): each escape flight costs
the suite a minute, and on a slow machine the maneuver fails often enough
(`bridge_flight.ESCAPE_FLIGHTS`) that one is enough.
"""

from bridge_flight import fly, GRAPH_NODES, installed
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_hover_10s_then_a_link_cut_over_a_serial_pty_pair():
    missing = [n for n in GRAPH_NODES if not installed(n)]
    assert not missing, f'graph executables not installed: {missing}'
    fly('serial', cut=True)
