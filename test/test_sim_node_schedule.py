"""sim_node in real time applies commands on lockstep's pipelined schedule, never a fresher one.

One SimNode in this process (nothing spun, no other node): commands are fed
to its command callback as the wire bytes the controller publishes, and the command the next
real-time tick would apply is read back. With ``node.pipeline`` tick n must use the command
answering the data up to t_(n-1): a fresher one (a fast stack) is held back, an older one is used
only when that one is missing, and the tick then counts as late.
"""

from flapping_flight.nodes import convert, wire
import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')


@pytest.fixture
def sim():
    from sim_node.nodes.sim_node import SimNode
    rclpy.init(args=['sim_node', '--ros-args', '-p', 'sim_node:node.mode:=realtime'])
    node = SimNode()
    yield node
    node.close()
    node.destroy_node()
    rclpy.try_shutdown()


@pytest.mark.ros
def test_realtime_tick_uses_the_scheduled_command_not_a_fresher_one(sim) -> None:
    assert sim._node.value.mode == 'realtime' and sim._node.value.pipeline
    period = sim.period
    sim.tick = 10   # the plant is about to integrate tick 10: it needs the answer to t_9
    assert sim._realtime_command()[1] == -1.0            # nothing received yet
    for k in (8, 9, 10):
        sim._on_command(wire.command([float(k), 0.0, 0.0, 0.0], k * period))
    cmd, stamp, late = sim._realtime_command()
    assert cmd[0] == 9.0 and stamp == pytest.approx(9 * period) and not late
    # Without the answer to t_9 the older one is held, and the tick is late.
    del sim.commands[9]
    cmd, stamp, late = sim._realtime_command()
    assert cmd[0] == 8.0 and late
    # A malformed command is rejected and counted, never scheduled.
    sim._on_command(wire.labelled_array([np.nan, 0.0, 0.0, 0.0, 9 * period],
                                        convert.STAMPED_LABELS))
    assert sim.counters['rejected_commands'] == 1 and 9 not in sim.commands
