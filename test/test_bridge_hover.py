"""The unchanged flight stack flies the robot emulator through hardware_bridge_node over UDP.

Real processes (`bridge_flight.fly`): the emulator and the hardware graph from
``flapping-flight launch hardware`` on loopback UDP; the cut is the emulator's fault injection
(SIGUSR1: the robot's radio dies, its plant and firmware run on).

Known answers: the robot is armed, climbs to the sequencer's hover altitude and holds it for
10 s within 5 cm (mocap), the controller in HOVER throughout. Then the link is cut mid-hover:
the bridge reports the loss on /diagnostics (level ERROR), the controller goes to FAILSAFE (the
missing samples turn the MARG estimate unhealthy), the robot's motors stop (it falls: mocap z
drops), the emulator counts a watchdog cut; every process is still alive and the launcher
stops cleanly (exit 0). The escape through the bridge is test_bridge_escape.py.
"""

from bridge_flight import fly, GRAPH_NODES, installed
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_hover_10s_over_udp_then_a_link_cut_fails_safe():
    missing = [n for n in GRAPH_NODES if not installed(n)]
    assert not missing, f'graph executables not installed: {missing}'
    fly('udp', cut=True)
