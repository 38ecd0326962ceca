r"""``node_container``: several of the package's nodes in one process, on one executor.

The graph descriptions put the flight-stack nodes (marg_fusion_node, position_fusion_node,
controller_node, policy_node) in one process, the way ROS 2 composes components into a
container and the way the robot runs its whole stack on one microcontroller: their 500 Hz
messages to each other then never leave the process, which is what lets the lockstep graph run
faster than real time on a 2-core machine (README, performance). Each node is still its own
rclpy node with its own name, parameters, topics and services, and its own executable for
``ros2 run``; ``flapping-flight launch --separate`` starts every node in its own process.

Usage (the launcher writes these command lines)::

    node_container --node marg_fusion_node --node controller_node --ros-args \\
        --params-file params/stack.yaml -p controller_node:use_sim_time:=true

``--node NAME`` or ``--node NAME=EXECUTABLE`` (the executable's node renamed to NAME); the
``--ros-args`` are the process's, so parameters and remaps are node-qualified
(``-p NAME:key:=value``, ``-r NAME:from:=to``). Exit status: the first non-zero exit status of
a node, 2 for an invalid parameter file or node list.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Any, Callable

#: Executables a container can host -> the node class their console script runs.
NODE_CLASSES = {
    'sim_node': 'sim_node.nodes.sim_node:SimNode',
    'hardware_bridge_node': 'sim_node.nodes.hardware_bridge_node:HardwareBridgeNode',
    'marg_fusion_node': 'flapping_flight.nodes.marg_fusion_node:MargFusionNode',
    'position_fusion_node': 'flapping_flight.nodes.position_fusion_node:PositionFusionNode',
    'controller_node': 'flapping_flight.nodes.controller_node:ControllerNode',
    'policy_node': 'policy.nodes.policy_node:PolicyNode',
}
EXECUTABLE = 'node_container'


def node_class(executable: str) -> Callable[[], Any]:
    """Return the node class of `executable` (KeyError naming the hostable ones)."""
    if executable not in NODE_CLASSES:
        raise KeyError(f'{executable!r} cannot be hosted by {EXECUTABLE} (hostable: '
                       f'{", ".join(NODE_CLASSES)})')
    module, _, name = NODE_CLASSES[executable].partition(':')
    return getattr(importlib.import_module(module), name)


def parse_nodes(specs: list[str]) -> list[tuple[str, str]]:
    """Return (node name, executable) pairs of ``--node`` values; ValueError when invalid."""
    pairs = []
    for spec in specs:
        name, _, executable = spec.partition('=')
        executable = executable or name
        if not name or executable not in NODE_CLASSES:
            raise ValueError(f'--node {spec}: expected NAME or NAME=EXECUTABLE with an '
                             f'executable of {", ".join(NODE_CLASSES)}')
        if any(name == n for n, _ in pairs):
            raise ValueError(f'--node {spec}: node {name} given twice')
        pairs.append((name, executable))
    return pairs


def main(args: list[str] | None = None) -> int:
    """Run the container; return the exit status."""
    from rclpy.utilities import remove_ros_args

    from .runner import run_nodes
    argv = sys.argv if args is None else args
    parser = argparse.ArgumentParser(prog=EXECUTABLE, description=__doc__.split('\n')[0])
    parser.add_argument('--node', action='append', required=True, metavar='NAME[=EXECUTABLE]',
                        help='a node to host (repeatable, started in this order)')
    opts = parser.parse_args(remove_ros_args(argv)[1:])
    try:
        pairs = parse_nodes(opts.node)
    except ValueError as exc:
        sys.stderr.write(f'{EXECUTABLE}: {exc}\n')
        return 2
    return run_nodes([node_class(executable) for _, executable in pairs], argv)


if __name__ == '__main__':
    raise SystemExit(main())
