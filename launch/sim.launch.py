"""``ros2 launch flapping_flight sim.launch.py``: the simulated graph of params/graph_sim.yaml.

For users with a full ROS 2 install; ``flapping-flight launch sim`` starts the same command
lines without the launch system. The arguments (``record:=true bag:=PATH mode:=realtime
seed:=3 set:='node.key=value ...' remap:='node:from:=to ...' only:='sim_node ...'
domain_id:=N``) are those of `flapping_flight.bringup.LAUNCH_ARGUMENTS`; this file only maps
`flapping_flight.bringup.launch_nodes` onto ``launch_ros.actions.Node``.
"""

from flapping_flight import bringup
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch_ros.actions import Node

GRAPH = 'sim'


def _nodes(context, *args, **kwargs):
    values = {name: context.launch_configurations.get(name, default)
              for name, (default, _) in bringup.LAUNCH_ARGUMENTS.items()}
    actions = []
    for kw in bringup.launch_nodes(GRAPH, values):
        required = kw.pop('required')
        if required:
            kw['on_exit'] = Shutdown(reason=f'required node {kw["name"]} exited')
        actions.append(Node(**kw))
    return actions


def generate_launch_description():
    """Return the launch description: the declared arguments, then the graph's nodes."""
    arguments = [DeclareLaunchArgument(name, default_value=default, description=text)
                 for name, (default, text) in bringup.LAUNCH_ARGUMENTS.items()]
    return LaunchDescription(arguments + [OpaqueFunction(function=_nodes)])
