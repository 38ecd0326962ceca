"""Parameters of the flight-stack nodes as processes: bad files, runtime updates.

A node started with an invalid parameter file (out of range, failing the controller's cross-check,
an unknown key, a wrong type) exits 2 with a message naming the file and the key; a runtime
update is validated (rejected with the reason, or accepted and applied). The runner's stack-dump
signal prints where a running node is, and the node runs on. ROS 2's ``qos_overrides``
parameters set the fusion nodes' sensor queues.
"""

import ast
from pathlib import Path
import subprocess
import time

from flapping_flight.nodes.runner import STACK_DUMP_SIGNAL
from flapping_flight.realtime import TIMER_SLACK_NS
from nodes_graph import BIN, dump_and_kill, Probe, Processes
import pytest

pytestmark = pytest.mark.ros
DOMAIN_FILES = 71
DOMAIN_RUNTIME = 72
START = 60.0  # s wall

BAD_FILES = {
    # node, file body, the key the message must name, what it must say
    'marg_out_of_range': ('marg_fusion_node', 'marg:\n      tilt_gain: -1.0',
                          'marg.tilt_gain', 'range'),
    'position_out_of_range': ('position_fusion_node',
                              'position_fusion:\n      mocap_position_std: 5.0',
                              'position_fusion.mocap_position_std', 'range'),
    'controller_cross_check': ('controller_node',
                               'controller:\n      arc:\n        altitude:\n          k_eq: 0.1',
                               'controller.arc.altitude.k_eq', '4 k_eq > k_1z'),
    'controller_unknown_key': ('controller_node', 'node:\n      residual_wiat: 0.01',
                               'node.residual_wiat', 'unknown parameter'),
    'controller_wrong_type': ('controller_node', 'node:\n      telemetry_decimation: ten',
                              'node.telemetry_decimation', 'invalid parameter'),
}


def test_an_invalid_parameter_file_exits_2_naming_the_file_and_key(tmp_path: Path):
    procs = Processes(DOMAIN_FILES, tmp_path)
    files = {}
    for case, (node, body, _, _) in BAD_FILES.items():
        path = tmp_path / f'{case}.yaml'
        path.write_text(f'{node}:\n  ros__parameters:\n    {body}\n')
        files[case] = path
    started = {case: subprocess.Popen(
        [str(BIN / node), '--ros-args', '--params-file', str(files[case])], env=procs.env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for case, (node, *_rest) in BAD_FILES.items()}
    try:
        for case, proc in started.items():
            try:
                out, _ = proc.communicate(timeout=START)
            except subprocess.TimeoutExpired:
                dump_and_kill(proc)
                out, _ = proc.communicate(timeout=10)
                pytest.fail(f'{case}: still running after {START:g} s; its output and stacks:\n'
                            f'{out}')
            _, _, key, says = BAD_FILES[case]
            assert proc.returncode == 2, (case, out)
            assert str(files[case]) in out and key in out and says in out, (case, out)
    finally:
        for proc in started.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)


def test_runtime_updates_are_validated(tmp_path: Path):
    procs = Processes(DOMAIN_RUNTIME, tmp_path)
    probe = Probe(DOMAIN_RUNTIME)
    try:
        procs.start('controller_node')
        procs.start('marg_fusion_node')
        # Cross-check of the controller section: 4 k_eq > k_1z must hold.
        ok, why = probe.set_parameter('controller_node', 'controller.arc.altitude.k_1z', 10.0)
        assert not ok and 'controller.arc.altitude.k_eq' in why and '4 k_eq > k_1z' in why
        # The declared range of a shell setting.
        ok, why = probe.set_parameter('controller_node', 'node.telemetry_decimation', 0)
        assert not ok
        ok, why = probe.set_parameter('marg_fusion_node', 'marg.tilt_gain', -1.0)
        assert not ok
        # Valid updates are applied: on the ground (IDLE) a new supervisor is built.
        ok, why = probe.set_parameter('controller_node', 'controller.arc.altitude.k_1z', 1.2)
        assert ok, why
        assert procs.wait_log('controller_node', 'supervisor rebuilt', 10.0)
        ok, why = probe.set_parameter('marg_fusion_node', 'marg.tilt_gain', 2.0)
        assert ok, why
        assert procs.wait_log('marg_fusion_node', 'filter restarted', 10.0)
    finally:
        codes = procs.close()
        probe.close()
    assert codes == {'controller_node': 0, 'marg_fusion_node': 0}, (
        codes, {name: procs.log(name)[-3000:] for name in codes})


def test_a_node_dumps_its_stacks_on_the_dump_signal_and_runs_on(
        tmp_path: Path, ros_domain_id: int):
    procs = Processes(ros_domain_id, tmp_path)
    try:
        proc = procs.start('marg_fusion_node')
        assert procs.wait_log('marg_fusion_node', 'MARG fusion ready', START), (
            procs.log('marg_fusion_node'))
        proc.send_signal(STACK_DUMP_SIGNAL)
        # The dump ends with the main thread's outermost frames, in the runner (a fresh clone's
        # node was still compiling a lazy import then: the dump reached the log in parts).
        assert procs.wait_log('marg_fusion_node', 'runner.py', 10.0), (
            procs.log('marg_fusion_node'))
        log = procs.log('marg_fusion_node')
        assert 'most recent call first' in log, log
        time.sleep(0.5)
        assert proc.poll() is None, log
        # The runner's timer slack (realtime.tight_timer_slack; 50 us by default).
        assert int(Path(f'/proc/{proc.pid}/timerslack_ns').read_text()) == TIMER_SLACK_NS
    finally:
        codes = procs.close()
    assert codes == {'marg_fusion_node': 0}, (codes, procs.log('marg_fusion_node')[-3000:])


# The fusion nodes and the controller built in one process with ROS 2's QoS override parameters;
# each prints the depth of its subscriptions.
_QOS_PROBE = """
import sys
import rclpy
from flapping_flight.nodes.controller_node import ControllerNode
from flapping_flight.nodes.marg_fusion_node import MargFusionNode
from flapping_flight.nodes.position_fusion_node import PositionFusionNode
rclpy.init(args=sys.argv)
for cls in (MargFusionNode, PositionFusionNode, ControllerNode):
    node = cls()
    print({s.topic_name: s.qos_profile.depth for s in node.subscriptions})
    node.destroy_node()
rclpy.shutdown()
"""


def test_qos_overrides_set_the_sensor_queues():
    # A bag replayed on a loaded machine needs deeper queues than the sensor QoS's 10
    # (test_bag_replay_fusion.py); the standard parameters reach the nodes' raw subscriptions,
    # a remapped topic by its remapped name (on this test process's own ROS_DOMAIN_ID).
    out = subprocess.run(
        [str(BIN / 'python'), '-c', _QOS_PROBE, '--ros-args',
         '-p', 'qos_overrides./imu/data_raw.subscription.depth:=2000',
         '-p', 'qos_overrides./mocap/pose.subscription.depth:=300',
         '-p', 'qos_overrides./replay/imu/data.subscription.depth:=700',
         '-p', 'qos_overrides./odom.subscription.depth:=400',
         '-r', 'imu/data:=/replay/imu/data'],
        capture_output=True, text=True, timeout=START)
    assert out.returncode == 0, out.stderr
    marg, position, controller = (ast.literal_eval(line) for line in out.stdout.splitlines())
    assert marg == {'/imu/data_raw': 2000, '/imu/mag': 10}, out.stdout
    assert position == {'/mocap/pose': 300, '/replay/imu/data': 700}, out.stdout
    assert controller['/odom'] == 400 and controller['/policy/residual'] == 10, out.stdout
