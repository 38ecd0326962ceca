"""The escape trigger through hardware_bridge_node and the robot emulator (real processes).

`bridge_flight.fly` with policy_node in the hardware graph: armed, hovering for 10 s within
5 cm, then ``escape/trigger``. Known answers: the trigger is accepted; within the escape's
settling window the robot moves beyond the completion distance, never touches the floor
(mocap z above ``ground_contact_height``) and the controller is back in HOVER. The maneuver's
success through the bridge is a rate on the 2-core test machine, the emulated robot sharing
it (10 of 10 in one hour, 14 of 26 in a slower one): an escape that fails in the maneuver,
the link and hover healthy, is flown again, and one of `bridge_flight.ESCAPE_FLIGHTS` must
succeed; a failure before the trigger is accepted fails at once. Skipped while policy_node
is not installed.
"""

from bridge_flight import fly, GRAPH_NODES, installed
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_escape_trigger_through_the_bridge():
    if not installed('policy_node'):
        pytest.skip('policy_node is not installed: the escape through the bridge needs it')
    missing = [n for n in GRAPH_NODES if not installed(n)]
    assert not missing, f'graph executables not installed: {missing}'
    fly('udp', cut=False, escape=True)
