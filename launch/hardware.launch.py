"""``ros2 launch flapping_flight hardware.launch.py``: the robot graph of graph_hardware.yaml.

For users with a full ROS 2 install; ``flapping-flight launch hardware`` starts the same command
lines without the launch system (params/graph_hardware.yaml). The arguments (``record:=true
bag:=PATH set:='node.key=value ...' remap:='node:from:=to ...' only:='controller_node ...'
domain_id:=N``) are those of `flapping_flight.bringup.LAUNCH_ARGUMENTS`; this file only calls
`flapping_flight.bringup.launch_description`.
"""

from flapping_flight import bringup


def generate_launch_description():
    """Return the launch description of the hardware graph."""
    return bringup.launch_description('hardware')
