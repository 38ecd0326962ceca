"""``ros2 launch flapping_flight sim.launch.py``: the simulated graph of params/graph_sim.yaml.

For users with a full ROS 2 install; ``flapping-flight launch sim`` starts the same command
lines without the launch system. The arguments (``record:=true bag:=PATH mode:=realtime
seed:=3 set:='node.key=value ...' remap:='node:from:=to ...' only:='sim_node ...'
domain_id:=N``) are those of `flapping_flight.bringup.LAUNCH_ARGUMENTS`; this file only calls
`flapping_flight.bringup.launch_description`.
"""

from flapping_flight import bringup


def generate_launch_description():
    """Return the launch description of the sim graph."""
    return bringup.launch_description('sim')
