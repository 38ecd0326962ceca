"""Graph descriptions, launch planning and the ros2-launch mapping (no processes, no ROS).

The shipped graphs (params/graph_*.yaml) must say what ARCHITECTURE.md 1 draws; broken
descriptions and options must fail with the file and the key; the launch files must build
exactly the launcher's command lines (checked through stand-in ``launch``/``launch_ros``
modules, since the real ones are not pip-installable).
"""

from pathlib import Path
import runpy
import sys
import types

from flapping_flight import bringup
from flapping_flight.bringup import GraphError, LaunchOptions, load_graph, NodeLaunch, plan
from flapping_flight.config import params_dir
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
STACK = ['marg_fusion_node', 'position_fusion_node', 'controller_node']


def _params(name: str) -> str:
    return str((params_dir() / name).resolve())


# ---------------------------------------------------------------- the shipped graphs
def test_sim_graph_is_the_architecture_graph_on_sim_time() -> None:
    graph = load_graph('sim')
    assert graph.name == 'sim'
    assert [n.name for n in graph.nodes] == ['recorder_node', 'sim_node', *STACK, 'policy_node']
    launches = {launch.name: launch for launch in plan(graph)}
    # The recorder only starts with --record.
    assert 'recorder_node' not in launches
    # sim_node publishes /clock; every other node runs on it.
    for name, launch in launches.items():
        assert dict(launch.parameters)['use_sim_time'] is (name != 'sim_node'), name
    assert {n for n, launch in launches.items() if launch.required} == {'sim_node', *STACK}
    assert launches['sim_node'].params_files == (_params('vehicle.yaml'), _params('sim.yaml'),
                                                 _params('sim_node.yaml'))
    for name in STACK:
        assert launches[name].params_files == (_params('stack.yaml'),)
    # The flight stack shares one process; the recorder yields the CPU to the flight.
    stack = {n.name for n in graph.nodes if n.process == 'flight_stack'}
    assert stack == {*STACK, 'policy_node'}
    assert graph.entry('recorder_node').nice > 0
    assert all(n.nice == 0 for n in graph.nodes if n.name != 'recorder_node')
    # Every executable of the graph is a console script of setup.py (or a node still to land).
    scripts = (ROOT / 'setup.py').read_text()
    for node in graph.nodes:
        assert node.executable == node.name
        if node.name in ('sim_node', 'recorder_node'):
            assert f"'{node.executable} = " in scripts


def test_hardware_graph_swaps_the_plant_and_runs_on_wall_time() -> None:
    sim, hw = load_graph('sim'), load_graph('hardware')
    names = [n.name for n in hw.nodes]
    assert 'sim_node' not in names and 'hardware_bridge_node' in names
    # The flight stack is the same, with the same parameter files (the stack does not branch).
    for name in STACK + ['policy_node', 'recorder_node']:
        assert hw.entry(name).params == sim.entry(name).params
        assert hw.entry(name).required == sim.entry(name).required
    launches = plan(hw, LaunchOptions(record=True))
    assert all(dict(launch.parameters)['use_sim_time'] is False for launch in launches)
    assert hw.entry('hardware_bridge_node').required
    # The robot's watchdog: the controller never holds a command back for a late residual.
    by_name = {launch.name: dict(launch.parameters) for launch in launches}
    assert by_name['controller_node']['node.residual_wait'] == 0.0
    # No simulator options on the robot.
    with pytest.raises(GraphError, match='graph hardware has no --seed option'):
        plan(hw, LaunchOptions(seed=1))


def test_real_time_priority_applies_only_while_the_graph_runs_in_real_time() -> None:
    sim, hw = load_graph('sim'), load_graph('hardware')
    flight = {'sim_node', *STACK, 'policy_node'}
    assert {n.name for n in sim.nodes if n.rt_priority > 0} == flight
    assert sim.entry('recorder_node').rt_priority == 0
    # Lockstep (the default) has no deadline: normal scheduling for every process.
    assert all(launch.rt_priority == 0 for launch in bringup.processes(plan(sim)))
    for options in (LaunchOptions(mode='realtime'),
                    LaunchOptions(sets=('sim_node.node.mode=realtime',))):
        by_name = {launch.name: launch for launch in bringup.processes(plan(sim, options))}
        assert by_name['sim_node'].rt_priority == sim.entry('sim_node').rt_priority
        assert by_name['flight_stack'].rt_priority == max(
            sim.entry(n).rt_priority for n in flight - {'sim_node'})
    # The robot is always real time; the recorder stays niced, never real-time.
    hw_launches = {launch.name: launch for launch in bringup.processes(plan(
        hw, LaunchOptions(record=True)))}
    assert hw_launches['hardware_bridge_node'].rt_priority > 0
    assert hw_launches['flight_stack'].rt_priority > 0
    assert hw_launches['recorder_node'].rt_priority == 0 and hw_launches['recorder_node'].nice
    # Under ros2 launch the priority is a chrt prefix, only where the machine grants it.
    stack = hw_launches['flight_stack']
    assert bringup.launch_prefix(stack, True) == f'chrt -f {stack.rt_priority}'
    assert bringup.launch_prefix(stack, False) == ''
    assert bringup.launch_prefix(hw_launches['recorder_node'], True) == 'nice -n 10'


def test_a_real_time_graph_is_warned_of_damon_reclaim_and_a_lockstep_one_is_not(
        tmp_path: Path) -> None:
    kdamond = tmp_path / 'kdamonds' / '0'
    (kdamond / 'contexts' / '0' / 'schemes' / '0').mkdir(parents=True)
    (kdamond / 'state').write_text('on\n')
    (kdamond / 'contexts' / '0' / 'operations').write_text('paddr\n')
    (kdamond / 'contexts' / '0' / 'schemes' / '0' / 'action').write_text('pageout\n')
    stat = tmp_path / 'stat'            # a machine without steal: only DAMON is warned of
    stat.write_text('cpu  90390 780 11763 161923 203 0 212 0 0 0\n')
    hw = bringup.processes(plan(load_graph('hardware')))
    lockstep = bringup.processes(plan(load_graph('sim')))
    warning, = bringup.realtime_warnings(hw, tmp_path, stat)
    assert f'echo off > {kdamond}/state' in warning
    assert bringup.realtime_warnings(lockstep, tmp_path, stat) == []
    assert bringup.realtime_warnings(hw, tmp_path / 'no_damon', stat) == []
    (kdamond / 'state').write_text('off\n')
    assert bringup.realtime_warnings(hw, tmp_path, stat) == []


def test_a_real_time_graph_is_warned_of_a_hypervisor_that_steals_the_cpus(tmp_path: Path) -> None:
    hw = bringup.processes(plan(load_graph('hardware')))
    lockstep = bringup.processes(plan(load_graph('sim')))
    stat = tmp_path / 'stat'
    # 2707 of 267,778 ticks since boot stolen: 1.01 %, over the 0.5 % that warns.
    stat.write_text('cpu  90390 780 11763 161923 203 0 212 2707 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n')
    warning, = bringup.realtime_warnings(hw, tmp_path / 'no_damon', stat)
    assert 'hypervisor has taken 1.01 % of its CPU time since boot' in warning
    assert str(stat) in warning and 'machine_steal_pct' in warning
    assert bringup.realtime_warnings(lockstep, tmp_path / 'no_damon', stat) == []
    stat.write_text('cpu  90390 780 11763 161923 203 0 212 1300 0 0\n')   # 0.49 %
    assert bringup.realtime_warnings(hw, tmp_path / 'no_damon', stat) == []
    assert bringup.realtime_warnings(hw, tmp_path / 'no_damon', tmp_path / 'no_stat') == []


def test_options_set_the_parameters_the_graph_maps_them_to(tmp_path: Path) -> None:
    bag = tmp_path / 'run.mcap'
    launches = {launch.name: launch for launch in plan(load_graph('sim'), LaunchOptions(
        bag=str(bag), mode='realtime', seed=7, sets=('controller_node.use_sim_time=true',
                                                     'sim_node.sim.gravity=9'),
        remaps=('position_fusion_node:mocap/pose:=/vrpn/bird/pose',)))}
    # --bag implies --record and is passed as an absolute path.
    assert dict(launches['recorder_node'].parameters)['recorder.output'] == str(bag)
    sim = dict(launches['sim_node'].parameters)
    assert sim['node.mode'] == 'realtime' and sim['node.seed'] == 7
    # An integer given for a float parameter is passed as a float (rcl would type it int).
    assert sim['sim.gravity'] == 9.0 and isinstance(sim['sim.gravity'], float)
    assert launches['position_fusion_node'].remaps == (('mocap/pose', '/vrpn/bird/pose'),)
    assert launches['sim_node'].ros_arguments() == [
        '-r', '__node:=sim_node', '--params-file', _params('vehicle.yaml'),
        '--params-file', _params('sim.yaml'), '--params-file', _params('sim_node.yaml'),
        '-p', 'sim_node:use_sim_time:=false',
        '-p', "sim_node:node.mode:='realtime'", '-p', 'sim_node:node.seed:=7',
        '-p', 'sim_node:node.lockstep_max_rtf:=1.0',
        '-p', "sim_node:node.await_recorder:='recorder_node'", '-p', 'sim_node:sim.gravity:=9.0']
    # Recorded, the lockstep plant keeps to real time and waits for the recorder (the graph's
    # `recording` overrides) ...
    assert sim['node.lockstep_max_rtf'] == 1.0 and sim['node.await_recorder'] == 'recorder_node'
    # ... and only then.
    unrecorded = {launch.name: launch for launch in plan(load_graph('sim'))}
    assert not {'node.lockstep_max_rtf', 'node.await_recorder'} & set(
        dict(unrecorded['sim_node'].parameters))


def test_set_reaches_the_node_settings_a_stack_node_reads_by_itself() -> None:
    # controller_node reads node.* from stack_nodes.yaml though the graph gives it stack.yaml.
    launches = {launch.name: launch for launch in plan(load_graph('sim'), LaunchOptions(
        sets=('controller_node.node.residual_wait=1',)))}
    wait = dict(launches['controller_node'].parameters)['node.residual_wait']
    assert wait == 1.0 and isinstance(wait, float)
    with pytest.raises(GraphError, match='expected a number'):
        plan(load_graph('sim'), LaunchOptions(sets=('controller_node.node.residual_wait=x',)))
    with pytest.raises(GraphError, match="no parameter 'node.residual_wait'"):
        plan(load_graph('sim'), LaunchOptions(sets=('policy_node.node.residual_wait=1',)))


def test_only_starts_a_subset_and_checks_names() -> None:
    graph = load_graph('sim')
    assert [x.name for x in plan(graph, LaunchOptions(only=('sim_node',)))] == ['sim_node']
    with pytest.raises(GraphError, match='--only sim: no node of that name'):
        plan(graph, LaunchOptions(only=('sim',)))
    with pytest.raises(GraphError, match='recorder_node starts only with --record'):
        plan(graph, LaunchOptions(only=('recorder_node',)))
    with pytest.raises(GraphError, match='controller_node is not launched'):
        plan(graph, LaunchOptions(only=('sim_node',), sets=('controller_node.x=1',)))
    with pytest.raises(GraphError, match='--bag: recorder_node not launched'):
        plan(graph, LaunchOptions(only=('sim_node',), bag='x.mcap'))


# ------------------------------------------------------------------ -p value format
@pytest.mark.parametrize('value, text', [
    (True, 'true'), (False, 'false'), (3, '3'), (2.0, '2.0'), (1e-05, '1.0e-05'),
    (-2.5e+20, '-2.5e+20'),
    ('realtime', "'realtime'"), ('0', "'0'"), ("it's", "'it''s'"), ('a: b', "'a: b'"),
    ([1.0, 2.5], '[1.0, 2.5]'), (['x', 'y'], "['x', 'y']"), ([True], '[true]'),
])
def test_format_value_is_read_back_by_yaml_as_the_same_value(value, text) -> None:
    assert bringup.format_value(value) == text
    assert yaml.safe_load(text) == value


def test_set_keeps_text_for_string_parameters_and_types_the_rest() -> None:
    launch = plan(load_graph('sim'), LaunchOptions(only=('sim_node',), sets=(
        'sim_node.sim.integrator=0', 'sim_node.node.pipeline=false',
        'sim_node.sim.command.lower=[0, -3, -3.5, -0.1]')))[0]
    values = dict(launch.parameters)
    assert values['sim.integrator'] == '0'        # a string parameter: the text as typed
    assert values['node.pipeline'] is False
    assert values['sim.command.lower'] == [0.0, -3.0, -3.5, -0.1]
    assert all(isinstance(v, float) for v in values['sim.command.lower'])


# --------------------------------------------------------------------------- processes
def test_the_flight_stack_runs_in_one_container_process() -> None:
    launches = plan(load_graph('sim'), LaunchOptions(
        remaps=('controller_node:setpoint:=/goal',), sets=('policy_node.use_sim_time=true',)))
    procs = bringup.processes(launches)
    assert [p.name for p in procs] == ['sim_node', 'flight_stack']
    stack = procs[1]
    assert isinstance(stack, bringup.ProcessLaunch) and stack.required
    assert [n.name for n in stack.nodes] == [*STACK, 'policy_node']
    cmd = stack.command('/bin/node_container')
    assert cmd[:10] == ['/bin/node_container', '--node', 'marg_fusion_node', '--node',
                        'position_fusion_node', '--node', 'controller_node', '--node',
                        'policy_node', '--ros-args']
    args = cmd[10:]
    # Each parameter file once; every override and remap qualified by its node.
    assert args[:4] == ['--params-file', _params('stack.yaml'), '--params-file',
                        _params('policy.yaml')]
    assert args.count('-r') == 1
    assert args[args.index('-r') + 1] == 'controller_node:setpoint:=/goal'
    assert 'policy_node:use_sim_time:=true' in args and '__node' not in ' '.join(args)
    # --separate, or a group of one (--only), runs the nodes' own executables.
    assert bringup.processes(launches, separate=True) == launches
    alone = bringup.processes(plan(load_graph('sim'), LaunchOptions(
        only=('sim_node', 'controller_node'))))
    assert [type(p) for p in alone] == [NodeLaunch, NodeLaunch]
    # A container's output lines carry the prefix of the node whose logger wrote them.
    assert stack.prefix('[INFO] [1797.5] [policy_node]: policy ready') == 'policy_node'
    assert stack.prefix('Traceback (most recent call last):') == 'flight_stack'


def test_a_renamed_node_in_a_container_is_renamed_by_its_own_rule() -> None:
    a = NodeLaunch('fast_controller', 'controller_node', ('/p/stack.yaml',), (), (), True,
                   'stack')
    b = NodeLaunch('marg_fusion_node', 'marg_fusion_node', ('/p/stack.yaml',), (), (), True,
                   'stack')
    (proc,) = bringup.processes([a, b])
    assert proc.container_arguments() == ['--node', 'fast_controller=controller_node', '--node',
                                          'marg_fusion_node']
    assert proc.ros_arguments() == ['--params-file', '/p/stack.yaml', '-r',
                                    'controller_node:__node:=fast_controller']


# ------------------------------------------------------------ errors name file and key
BASE = {
    'schema_version': 1, 'graph': 'test',
    'shutdown': {'sigint_timeout': 1.0, 'sigterm_timeout': 1.0},
    'nodes': [{'name': 'sim_node', 'executable': 'sim_node', 'params': ['sim.yaml'],
               'required': True},
              {'name': 'recorder_node', 'executable': 'recorder_node',
               'params': ['recorder.yaml'], 'required': False, 'enabled_by': 'record'}],
}


def _write(tmp_path: Path, doc: dict) -> Path:
    path = tmp_path / 'graph_test.yaml'
    path.write_text(yaml.safe_dump(doc))
    return path


def _edit(change) -> dict:
    doc = yaml.safe_load(yaml.safe_dump(BASE))
    change(doc)
    return doc


@pytest.mark.parametrize('change, key, problem', [
    (lambda d: d.pop('nodes'), 'nodes', 'missing'),
    (lambda d: d.update(extra=1), 'extra', 'unknown key'),
    (lambda d: d.update(schema_version=2), 'schema_version', 'expected 1'),
    (lambda d: d['shutdown'].update(sigint_timeout=-1.0), 'shutdown.sigint_timeout',
     'expected >= 0.0'),
    (lambda d: d['shutdown'].pop('sigterm_timeout'), 'shutdown.sigterm_timeout', 'missing'),
    (lambda d: d.update(nodes=[]), 'nodes', 'non-empty list'),
    (lambda d: d['nodes'][1].pop('executable'), 'nodes[1].executable', 'missing'),
    (lambda d: d['nodes'][0].update(executable='lib/sim_node'), 'nodes[0].executable',
     'letters, digits and underscores'),
    (lambda d: d['nodes'][0].update(respawn=True), 'nodes[0].respawn', 'unknown key'),
    (lambda d: d['nodes'][0].update(required='yes'), 'nodes[0].required', 'true or false'),
    (lambda d: d['nodes'][0].update(params='sim.yaml'), 'nodes[0].params', 'list of parameter'),
    (lambda d: d['nodes'][1].update(enabled_by='always'), 'nodes[1].enabled_by',
     "expected one of ['record']"),
    (lambda d: d['nodes'][1].update(name='sim_node'), 'nodes[1].name', 'duplicate node name'),
    (lambda d: d['nodes'][0].update(remaps={'a': 3}), 'nodes[0].remaps', 'topic names'),
    (lambda d: d['nodes'][0].update(parameters={'node.seed': {'a': 1}}),
     'nodes[0].parameters.node.seed', 'flat list'),
    (lambda d: d['nodes'][0].update(parameters={'sim.command.lower': []}),
     'nodes[0].parameters.sim.command.lower', 'empty list'),
    (lambda d: d.update(options={'speed': {'sim_node': 'x'}}), 'options.speed',
     'unknown option'),
    (lambda d: d.update(options={'seed': {'plant': 'node.seed'}}), 'options.seed.plant',
     'no node of that name'),
    (lambda d: d['nodes'][1].update(process='logs'), 'nodes[1].process',
     'recorder_node cannot share a process'),
    (lambda d: d['nodes'][0].update(process='sim node'), 'nodes[0].process',
     'letters, digits and underscores'),
    (lambda d: d['nodes'][0].update(process='recorder_node'), 'nodes[0].process',
     'also a node name'),
    (lambda d: d['nodes'][1].update(nice=20), 'nodes[1].nice', 'integer 0..19'),
    (lambda d: d['nodes'][1].update(nice=True), 'nodes[1].nice', 'integer 0..19'),
    (lambda d: d['nodes'][1].update(rt_priority=100), 'nodes[1].rt_priority', 'integer 0..99'),
    (lambda d: d['nodes'][1].update(rt_priority='high'), 'nodes[1].rt_priority',
     'integer 0..99'),
    (lambda d: d['nodes'][1].update(rt_priority=5, nice=3), 'nodes[1].rt_priority',
     'not both'),
    (lambda d: d.update(realtime_when={'plant': {'node.mode': 'realtime'}}),
     'realtime_when.plant', 'no node of that name'),
    (lambda d: d.update(recording={'plant': {'node.seed': 1}}), 'recording.plant',
     'no node of that name'),
    (lambda d: d.update(recording={'sim_node': {'node.seed': {'a': 1}}}),
     'recording.sim_node.node.seed', 'flat list'),
])
def test_description_errors_name_the_file_and_key(tmp_path: Path, change, key,
                                                  problem) -> None:
    path = _write(tmp_path, _edit(change))
    with pytest.raises(GraphError) as info:
        load_graph(path)
    assert info.value.source == str(path)
    assert info.value.key == key
    assert problem in info.value.problem
    assert str(path) in str(info.value) and repr(key) in str(info.value)


@pytest.mark.parametrize('change, options, key, problem', [
    # Overrides are checked against the keys and types of the node's parameter files.
    (lambda d: d['nodes'][0].update(parameters={'node.sede': 1}), LaunchOptions(),
     'nodes[0].parameters.node.sede', "sim_node has no parameter 'node.sede' (not in sim.yaml)"),
    (lambda d: d['nodes'][0].update(parameters={'node.seed': 1.5}), LaunchOptions(),
     'nodes[0].parameters.node.seed', 'expected an integer'),
    (lambda d: d['nodes'][0].update(parameters={'use_sim_time': 'no'}), LaunchOptions(),
     'nodes[0].parameters.use_sim_time', 'expected true or false'),
    (lambda d: d['nodes'][0].update(params=['sim.yaml', 'nowhere.yaml']), LaunchOptions(),
     'nodes[0].params[1]', "parameter file 'nowhere.yaml' of sim_node not found"),
    (lambda d: d.update(options={'seed': {'sim_node': 'node.seedd'}}), LaunchOptions(seed=2),
     'options.seed.sim_node', "no parameter 'node.seedd'"),
    (lambda d: None, LaunchOptions(mode='realtime'), 'options', 'has no --mode option'),
    (lambda d: d['nodes'][0].update(enabled_by='record'), LaunchOptions(), 'nodes',
     'no node to launch'),
])
def test_plan_errors_name_the_file_and_key(tmp_path: Path, change, options, key,
                                           problem) -> None:
    path = _write(tmp_path, _edit(change))
    with pytest.raises(GraphError) as info:
        plan(load_graph(path), options)
    assert (info.value.source, info.value.key) == (str(path), key)
    assert problem in info.value.problem


@pytest.mark.parametrize('text, problem', [
    ('sim_node.node.seed=abc', 'expected an integer'),
    ('sim_node.node.seed', 'expected NODE.KEY=VALUE'),
    ('sim_node=3', 'expected NODE.KEY=VALUE'),
    ('sim_node.sim.command.lower=1.0', 'expected a list'),
    ('sim_node.sim.command.lower=[1, x]', 'expected a number'),
])
def test_bad_set_strings_are_named(text: str, problem: str) -> None:
    with pytest.raises(GraphError) as info:
        plan(load_graph('sim'), LaunchOptions(only=('sim_node',), sets=(text,)))
    assert info.value.source == '--set' and info.value.key.startswith(text.split('[')[0][:10])
    assert problem in info.value.problem


def test_unknown_graph_name_lists_the_known_ones() -> None:
    with pytest.raises(GraphError, match=r"no graph named 'moon' \(known: .*hardware.*sim"):
        load_graph('moon')


# ------------------------------------------------------------------- executables
def test_executables_are_found_in_a_colcon_install_space(tmp_path: Path) -> None:
    prefix = tmp_path / 'install' / 'flapping_flight'
    lib = prefix / 'lib' / 'flapping_flight'
    site = prefix / 'lib' / 'python3.12' / 'site-packages' / 'flapping_flight'
    for d in (lib, site):
        d.mkdir(parents=True)
    (lib / 'sim_node').write_text('#!/bin/sh\n')
    (lib / 'sim_node').chmod(0o755)
    (lib / 'not_executable').write_text('')
    (lib / 'flapping-flight').write_text('#!/usr/bin/python3\n')
    # Run as /usr/bin/python3 <prefix>/lib/flapping_flight/flapping-flight, or as a module
    # (argv[0] then is the module file; colcon's own lib folder comes before /usr/bin).
    for argv0 in (str(lib / 'flapping-flight'), str(site / 'cli.py')):
        dirs = bringup.executable_dirs(argv0=argv0, executable='/usr/bin/python3',
                                       package_file=str(site / 'bringup.py'), environ={})
        assert lib in dirs
        assert bringup.find_executable('sim_node', dirs) == lib / 'sim_node'
        assert bringup.find_executable('not_executable', dirs) is None
    # An ament prefix path that holds the package is searched too.
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages'
    marker.mkdir(parents=True)
    (marker / 'flapping_flight').write_text('')
    dirs = bringup.executable_dirs(argv0='', executable='', package_file='/elsewhere/x.py',
                                   environ={'AMENT_PREFIX_PATH': f'/opt/ros/jazzy:{prefix}'})
    assert lib in dirs and Path('/opt/ros/jazzy/lib/flapping_flight') not in dirs


def test_executables_of_this_venv_are_next_to_the_interpreter() -> None:
    path = bringup.find_executable('sim_node')
    assert path == Path(sys.executable).parent / 'sim_node'


# --------------------------------------------------------------------- ros2 launch
def test_launch_nodes_carry_the_launcher_command_lines(tmp_path: Path) -> None:
    values = {'record': 'true', 'bag': str(tmp_path / 'b.mcap'), 'seed': '4',
              'set': 'sim_node.node.pipeline=false  controller_node.use_sim_time=true',
              'only': 'recorder_node sim_node controller_node', 'domain_id': '86'}
    kwargs = bringup.launch_nodes('sim', values)
    launches = plan(load_graph('sim'), bringup.options_from_launch_arguments(values))
    assert [k['name'] for k in kwargs] == ['recorder_node', 'sim_node', 'controller_node']
    for kw, launch in zip(kwargs, launches):
        assert kw['package'] == 'flapping_flight' and kw['executable'] == launch.executable
        # launch_ros renames the node itself (name=); the rest is the launcher's command line.
        assert kw['ros_arguments'] == launch.ros_arguments()[2:]
        assert kw['required'] is launch.required
        assert kw['additional_env'] == {'ROS_DOMAIN_ID': '86'}
        assert (kw['sigterm_timeout'], kw['sigkill_timeout']) == ('5.0', '3.0')
    assert 'sim_node:node.seed:=4' in kwargs[1]['ros_arguments']
    assert 'sim_node:node.pipeline:=false' in kwargs[1]['ros_arguments']
    with pytest.raises(GraphError, match="launch argument: key 'record'"):
        bringup.launch_nodes('sim', {'record': 'yes'})
    with pytest.raises(GraphError, match="launch argument: key 'seed'"):
        bringup.launch_nodes('sim', {'seed': 'x'})


class _Action:
    def __init__(self, *args, **kwargs) -> None:
        self.args, self.kwargs = args, kwargs


def _stand_in_launch(monkeypatch: pytest.MonkeyPatch) -> None:
    """Install minimal ``launch`` and ``launch_ros`` modules that record what they are given."""
    launch = types.ModuleType('launch')
    actions = types.ModuleType('launch.actions')
    ros = types.ModuleType('launch_ros')
    ros_actions = types.ModuleType('launch_ros.actions')
    for name in ('DeclareLaunchArgument', 'OpaqueFunction', 'Shutdown'):
        setattr(actions, name, type(name, (_Action,), {}))
    launch.LaunchDescription = type('LaunchDescription', (_Action,), {})
    ros_actions.Node = type('Node', (_Action,), {})
    launch.actions, ros.actions = actions, ros_actions
    for name, module in (('launch', launch), ('launch.actions', actions), ('launch_ros', ros),
                         ('launch_ros.actions', ros_actions)):
        monkeypatch.setitem(sys.modules, name, module)


@pytest.mark.parametrize('graph', ['sim', 'hardware'])
def test_launch_files_build_one_node_per_planned_launch(monkeypatch, graph: str) -> None:
    _stand_in_launch(monkeypatch)
    module = runpy.run_path(str(ROOT / 'launch' / f'{graph}.launch.py'))
    description = module['generate_launch_description']()
    entries = description.args[0]
    declared = {a.kwargs.get('name', a.args[0] if a.args else None): a.kwargs['default_value']
                for a in entries[:-1]}
    assert declared == {k: v[0] for k, v in bringup.LAUNCH_ARGUMENTS.items()}
    opaque = entries[-1]
    context = types.SimpleNamespace(launch_configurations={
        **declared, 'record': 'true', 'only': 'recorder_node controller_node'})
    nodes = opaque.kwargs['function'](context)
    expected = bringup.launch_nodes(graph, context.launch_configurations)
    assert [n.kwargs['name'] for n in nodes] == ['recorder_node', 'controller_node']
    for node, kw in zip(nodes, expected):
        required = kw.pop('required')
        on_exit = node.kwargs.pop('on_exit', None)
        assert node.kwargs == kw
        # A required node's exit shuts the launch down, as the launcher does.
        assert (on_exit is not None) is required
        if required:
            assert 'controller_node' in on_exit.kwargs['reason']


def test_node_launch_command_line_order() -> None:
    launch = NodeLaunch('n', 'exe', ('/p/a.yaml', '/p/b.yaml'), (('k', 1), ('s', 'x')),
                        (('in', 'out'),), True)
    # Files first, then node-qualified overrides (which win over the files' node sections).
    assert launch.command('/bin/exe') == [
        '/bin/exe', '--ros-args', '-r', '__node:=n', '--params-file', '/p/a.yaml',
        '--params-file', '/p/b.yaml', '-p', 'n:k:=1', '-p', "n:s:='x'", '-r', 'in:=out']
