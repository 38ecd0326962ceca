"""The `flapping-flight` command: one subcommand per feature, each imported only when used.

A feature registers itself by adding one line to `COMMANDS`: the subcommand name, the module
that provides it, and a one-line help. That module defines ``add_arguments(parser)`` and
``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    'demo': ('flapping_flight.demo', 'fly the simulated escape through the ROS graph, record, '
             'analyse (make demo)'),
    'identify': ('sim_node.identify', 'identify the force map in simulation (torso held)'),
    'fly': ('flapping_flight.fly', 'fly hover, figure8 or step in the ROS-free closed loop'),
    'play': ('flapping_flight.nodes.player', 'replay a bag with its recorded timing and /clock'),
    'bag-info': ('flapping_flight.bag.info', 'list the topics, counts and QoS of a bag'),
    'bag-cut': ('flapping_flight.bag.cut', 'copy a time window and topic selection of a bag'),
    'train': ('policy.train', 'train the escape-maneuver policy (DDPG) and ship its weights'),
    'evaluate': ('policy.evaluate', 'evaluate the escape policy and the controller alone'),
    'oracle': ('policy.oracle', 'search the fastest open-loop residual on a vehicle (a bound)'),
    'escape-graph': ('policy.nodes.graph_eval',
                     'fly seeded escapes through the lockstep node graph (true-state judged)'),
    'analyze': ('flapping_flight.bag.analysis', 'Table I, escape metrics, rates, plots of a bag'),
    'launch': ('flapping_flight.bringup', 'start a node graph (sim, hardware) as processes'),
    'trigger': ('flapping_flight.services_cli', 'call escape/trigger (arm the escape maneuver)'),
    'takeoff': ('flapping_flight.services_cli', "call the controller's takeoff service"),
    'land': ('flapping_flight.services_cli', "call the controller's land service"),
    'arm': ('flapping_flight.services_cli', "call the hardware bridge's arm service (motors on)"),
    'disarm': ('flapping_flight.services_cli', "call the hardware bridge's disarm service"),
    'emulate-robot': ('sim_node.emulate', 'run the plant in real time behind the robot link'),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """Return the argument parser; import the module of `only` (or of every command)."""
    parser = argparse.ArgumentParser(
        prog='flapping-flight',
        description='Flight stack and simulator of the flapping-wing hummingbird robot.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    for name, (module, help_text) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        sp.set_defaults(_module=module)
        if only in (None, name):
            importlib.import_module(module).add_arguments(sp)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the process exit code."""
    argv = sys.argv[1:] if argv is None else argv
    first = next((a for a in argv if not a.startswith('-')), None)
    only = first if first in COMMANDS else '<none>'
    args = build_parser(only).parse_args(argv)
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == '__main__':
    sys.exit(main())
