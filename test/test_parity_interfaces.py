"""sim_node and hardware_bridge_node serve the flight stack the same interfaces.

Both nodes are built in one process (the bridge on a UDP loopback pair whose far end the test
drives as the robot) and their advertised endpoints are read back from the ROS graph. Known
answers: for what the robot provides (``imu/data_raw``, ``imu/mag``, ``/diagnostics`` published;
``wingbeat_cmd`` subscribed) both nodes advertise exactly the type and QoS of
`flapping_flight.interfaces`; the bridge advertises nothing else (no /clock: on hardware the
graph runs on wall time; no simulator-only topic), serves ``arm`` and ``disarm`` as
std_srvs/Trigger, and sim_node serves ``sim/reset``. The IMU and magnetometer messages of both
carry the body frame and the same layout (no orientation: covariance[0] = -1).
"""

import math
import time

from flapping_flight.interfaces import (ARM, BODY_FRAME, CLOCK_TOPIC, DIAGNOSTICS, DISARM,
                                        GROUND_TRUTH, IMU_RAW, MAG, MOCAP_POSE, qos_profile,
                                        SIM_RESET, WING_STATE, WINGBEAT_CMD)
from flapping_flight.nodes.convert import command_msg
import numpy as np
import pytest
from sim_node.link import protocol as p
from sim_node.link.params import load_emulator_params
from sim_node.link.transport import UdpTransport

pytestmark = pytest.mark.ros

DOMAIN_ID = '54'
TIMEOUT = 20.0
#: Endpoints every rclpy node has, not part of the graph's contract.
INFRASTRUCTURE = {'/rosout', '/parameter_events'}


def _qos_tuple(qos) -> tuple:
    return (qos.reliability, qos.durability, qos.history, qos.depth)


def _fq(name: str) -> str:
    return name if name.startswith('/') else '/' + name


@pytest.fixture(scope='module')
def nodes():
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sim_node.nodes.hardware_bridge_node import HardwareBridgeNode
    from sim_node.nodes.sim_node import SimNode

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv('ROS_DOMAIN_ID', DOMAIN_ID)
        robot = UdpTransport('127.0.0.1', 0, listen=True)
        rclpy.init()
        made = []
        try:
            made.append(HardwareBridgeNode(parameter_overrides=[
                Parameter('bridge.url', value=f'udp://127.0.0.1:{robot.local_address[1]}')]))
            made.append(SimNode())
            made.append(rclpy.create_node('parity_probe'))
            executor = SingleThreadedExecutor()
            for n in made:
                executor.add_node(n)
            yield {'bridge': made[0], 'sim': made[1], 'probe': made[2], 'executor': executor,
                   'robot': robot}
        finally:
            for n in made:
                close = getattr(n, 'close', None)
                if close is not None:
                    close()
                n.destroy_node()
            rclpy.try_shutdown()
            robot.close()


def _spin_until(executor, done, timeout=TIMEOUT):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.02)
        if done():
            return
    raise AssertionError('timed out')


def _endpoints(probe, node: str, kind: str) -> dict[str, tuple[str, tuple]]:
    """Return {topic: (type, (reliability, durability))} of a node's endpoints, from the graph.

    Discovery carries reliability and durability; history and depth stay local (`_local`).
    """
    names = (probe.get_publisher_names_and_types_by_node(node, '/') if kind == 'pub'
             else probe.get_subscriber_names_and_types_by_node(node, '/'))
    out = {}
    for topic, _ in names:
        if topic in INFRASTRUCTURE:
            continue
        infos = (probe.get_publishers_info_by_topic(topic) if kind == 'pub'
                 else probe.get_subscriptions_info_by_topic(topic))
        (info,) = [i for i in infos if i.node_name == node]
        out[topic] = (info.topic_type, _qos_tuple(info.qos_profile)[:2])
    return out


def _local(node, kind: str) -> dict[str, tuple[str, tuple]]:
    """Return {topic: (type, full qos tuple)} from the node's own endpoint objects."""
    endpoints = node.publishers if kind == 'pub' else node.subscriptions
    out = {}
    for e in endpoints:
        if e.topic_name in INFRASTRUCTURE:
            continue
        t = e.msg_type
        pkg = t.__module__.split('.')[0]
        out[e.topic_name] = (f'{pkg}/msg/{t.__name__}', _qos_tuple(e.qos_profile))
    return out


def _want(topic, full: bool = False) -> tuple[str, tuple]:
    qos = _qos_tuple(qos_profile(topic.qos))
    return topic.type_name, qos if full else qos[:2]


def test_both_nodes_advertise_the_interface_modules_types_and_qos(nodes):
    probe, executor = nodes['probe'], nodes['executor']
    robot_pubs = {_fq(t.name): _want(t) for t in (IMU_RAW, MAG, DIAGNOSTICS)}
    robot_subs = {_fq(WINGBEAT_CMD.name): _want(WINGBEAT_CMD)}
    sim_only = {_fq(t.name): _want(t)
                for t in (CLOCK_TOPIC, MOCAP_POSE, GROUND_TRUTH, WING_STATE)}

    def seen():
        return all(set(robot_pubs) <= set(_endpoints(probe, n, 'pub'))
                   for n in ('sim_node', 'hardware_bridge_node')) and set(sim_only) <= set(
            _endpoints(probe, 'sim_node', 'pub'))

    _spin_until(executor, seen)
    bridge_pubs = _endpoints(probe, 'hardware_bridge_node', 'pub')
    bridge_subs = _endpoints(probe, 'hardware_bridge_node', 'sub')
    sim_pubs = _endpoints(probe, 'sim_node', 'pub')
    sim_subs = _endpoints(probe, 'sim_node', 'sub')
    assert bridge_pubs == robot_pubs                 # nothing more: no /clock on hardware
    assert bridge_subs == robot_subs
    assert {k: sim_pubs[k] for k in robot_pubs} == robot_pubs
    assert {k: sim_pubs[k] for k in sim_only} == sim_only
    assert sim_subs == robot_subs
    # History and depth too, from each node's own endpoints.
    full_pubs = {_fq(t.name): _want(t, True) for t in (IMU_RAW, MAG, DIAGNOSTICS)}
    full_subs = {_fq(WINGBEAT_CMD.name): _want(WINGBEAT_CMD, True)}
    assert _local(nodes['bridge'], 'pub') == full_pubs
    assert _local(nodes['bridge'], 'sub') == full_subs
    sim_local = _local(nodes['sim'], 'pub')
    assert {k: sim_local[k] for k in full_pubs} == full_pubs
    assert _local(nodes['sim'], 'sub') == full_subs
    services = {n: {s: tuple(t) for s, t in probe.get_service_names_and_types_by_node(n, '/')
                    if not s.startswith(f'/{n}/')}
                for n in ('sim_node', 'hardware_bridge_node')}
    assert services['hardware_bridge_node'] == {_fq(s.name): (s.type_name,) for s in (ARM,
                                                                                      DISARM)}
    assert services['sim_node'] == {_fq(SIM_RESET.name): (SIM_RESET.type_name,)}


def test_imu_and_mag_messages_have_the_same_frame_and_layout(nodes):
    probe, executor, robot = nodes['probe'], nodes['executor'], nodes['robot']
    got: dict[str, list] = {'imu': [], 'mag': []}
    probe.create_subscription(IMU_RAW.msg_type, IMU_RAW.name, got['imu'].append,
                              qos_profile(IMU_RAW.qos))
    probe.create_subscription(MAG.msg_type, MAG.name, got['mag'].append, qos_profile(MAG.qos))
    # sim_node starts once a command publisher exists, its sensor topics are matched (mocap
    # included) and its start delay passed.
    probe.create_subscription(MOCAP_POSE.msg_type, MOCAP_POSE.name, lambda _m: None,
                              qos_profile(MOCAP_POSE.qos))
    commands = probe.create_publisher(WINGBEAT_CMD.msg_type, WINGBEAT_CMD.name,
                                      qos_profile(WINGBEAT_CMD.qos))

    def answer(msg):
        """Answer each tick with motors off, as the controller would: lockstep goes on."""
        commands.publish(command_msg(np.zeros(4), msg.clock.sec + msg.clock.nanosec * 1e-9))

    # Unanswered, sim_node would stop after its first two ticks, whose best-effort samples
    # can be lost while the new subscriptions still match (a few were, on a slow machine).
    probe.create_subscription(CLOCK_TOPIC.msg_type, CLOCK_TOPIC.name, answer,
                              qos_profile(CLOCK_TOPIC.qos))
    # The bridge's publishers must know the probe before the robot's samples go out: a sample
    # published before discovery matched the two is lost (volatile QoS), by design.
    sensor_pubs = [pub for pub in nodes['bridge'].publishers
                   if pub.topic_name in {_fq(IMU_RAW.name), _fq(MAG.name)}]
    assert len(sensor_pubs) == 2
    _spin_until(executor, lambda: all(pub.get_subscription_count() >= 1 for pub in sensor_pubs))
    # The robot: heard of the bridge through its heartbeat, it sends two samples.
    emu = load_emulator_params()
    enc = p.Encoder.for_robot(emu.link, emu.scale)
    _spin_until(executor, lambda: robot.recv() != b'')
    sent = nodes['bridge'].get_clock().now().nanoseconds * 1e-9
    for k in (1, 2):
        robot.send(enc.encode(p.ImuReport(1000 * k, np.array([0.1, 0.2, 0.3]),
                                          np.array([0.0, 0.0, 9.81]),
                                          np.array([2e-5, 0.0, -4.8e-5]))))

    def split(msgs):
        """Return (sim_node's, the bridge's real) messages: sim time starts at 0, wall does not."""
        sim = [m for m in msgs if m.header.stamp.sec < 10**6]
        hw = [m for m in msgs if m.header.stamp.sec >= 10**6 and not any(
            math.isnan(v) for v in _vector(m))]
        return sim, hw

    def from_both():
        return all(len(part) >= 2 for msgs in got.values() for part in split(msgs))

    _spin_until(executor, from_both)
    for kind, msgs in got.items():
        sim, hw = split(msgs)
        assert {m.header.frame_id for m in sim} == {m.header.frame_id for m in hw} == {
            BODY_FRAME}, kind
    sim_imu, hw_imu = split(got['imu'])
    assert all(m.orientation_covariance[0] == -1.0 for m in sim_imu + hw_imu)
    assert [tuple(m.orientation_covariance) for m in hw_imu[:1]] == [
        tuple(m.orientation_covariance) for m in sim_imu[:1]]
    assert hw_imu[0].linear_acceleration.z == pytest.approx(9.81, rel=1e-6)
    # On the node's (wall) clock: after the robot sent the samples, never after their arrival.
    bridge_now = nodes['bridge'].get_clock().now().nanoseconds * 1e-9
    stamp = hw_imu[-1].header.stamp
    assert sent <= stamp.sec + stamp.nanosec * 1e-9 <= bridge_now


def _vector(msg) -> tuple[float, ...]:
    v = msg.angular_velocity if hasattr(msg, 'angular_velocity') else msg.magnetic_field
    return (v.x, v.y, v.z)
