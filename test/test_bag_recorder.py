"""recorder_node as a process: record a tiny publisher, stop it by SIGTERM or SIGKILL, read back.

SIGTERM: every published message is in the bag with the values published (best-effort IMU at
1 kHz, reliable commands, a latched setpoint published before the recorder started), and the
recorder's own /diagnostics says nothing was dropped. SIGKILL mid-run: the bag opens with a
warning and holds an unbroken prefix of the stream up to its last finished chunk.
"""

import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from flapping_flight.bag.reader import BagReader, BagWarning
from flapping_flight.config import load_params
import numpy as np
import pytest

pytestmark = pytest.mark.ros
ROOT = Path(__file__).resolve().parent.parent
DOMAIN_SIGTERM, DOMAIN_SIGKILL = '30', '32'
WAIT = 60.0  # s, bound on any wait for a process

PUBLISHER = r"""
import json, sys, time
import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import Imu
from std_msgs.msg import Float64MultiArray
rate, duration = float(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = rclpy.create_node('tiny_publisher')
imu = node.create_publisher(Imu, '/test/imu/data_raw', QoSProfile(
    depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
cmd = node.create_publisher(Float64MultiArray, '/test/cmd', QoSProfile(depth=10))
latched = node.create_publisher(PoseStamped, '/test/setpoint', QoSProfile(
    depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
sp = PoseStamped()
sp.header.frame_id = 'world'
sp.pose.position.z = 0.75
latched.publish(sp)
deadline = time.monotonic() + 60.0
while (imu.get_subscription_count() == 0 or cmd.get_subscription_count() == 0
       or latched.get_subscription_count() == 0) and time.monotonic() < deadline:
    time.sleep(0.02)
time.sleep(0.5)
print('started', flush=True)
m = Imu()
m.header.frame_id = 'base_link'
c = Float64MultiArray()
t0 = time.perf_counter()
i = n_cmd = 0
while time.perf_counter() - t0 < duration:
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(i * 1_000_000, 1_000_000_000)
    m.angular_velocity.x = float(i)
    m.linear_acceleration.z = 9.81 + i * 1e-3
    imu.publish(m)
    if i % 10 == 0:
        c.data = [float(n_cmd), -float(n_cmd), 0.5]
        cmd.publish(c)
        n_cmd += 1
    i += 1
    if i % 100 == 0:
        print(f'sent {i}', flush=True)
    while time.perf_counter() < t0 + i / rate:
        time.sleep(0.0002)
print(json.dumps({'imu': i, 'cmd': n_cmd}), flush=True)
time.sleep(0.5)
node.destroy_node()
rclpy.try_shutdown()
"""


def _env(domain: str) -> dict:
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = domain
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    return env


def _recorder(bag: Path, env: dict) -> subprocess.Popen:
    exe = Path(sys.executable).with_name('recorder_node')
    cmd = [str(exe)] if exe.exists() else [sys.executable, '-m',
                                           'flapping_flight.nodes.recorder_node']
    return subprocess.Popen(
        cmd + ['--ros-args', '-p', f'recorder.output:={bag}', '-p', 'recorder.all_topics:=false',
               '-p', 'recorder.regex:=^/test/', '-p', "recorder.topics:=['/diagnostics']"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _publisher(tmp_path: Path, env: dict, rate: float, duration: float) -> subprocess.Popen:
    script = tmp_path / 'tiny_publisher.py'
    script.write_text(PUBLISHER)
    return subprocess.Popen([sys.executable, str(script), str(rate), str(duration)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=WAIT)


def _wait_line(proc: subprocess.Popen, prefix: str) -> str:
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise AssertionError(f'process ended before printing {prefix!r}: '
                                 f'{proc.stderr.read() if proc.stderr else ""}')
        if line.startswith(prefix):
            return line
    raise AssertionError(f'no {prefix!r} line within {WAIT} s')


def test_sigterm_closes_a_complete_bag(tmp_path):
    env = _env(DOMAIN_SIGTERM)
    bag = tmp_path / 'run.mcap'
    recorder = _recorder(bag, env)
    publisher = _publisher(tmp_path, env, 1000.0, 2.0)
    try:
        sent = json.loads(_wait_line(publisher, '{'))
        publisher.wait(timeout=WAIT)
        time.sleep(1.2)   # let the last messages and one more status arrive
        recorder.send_signal(signal.SIGTERM)
        log, _ = recorder.communicate(timeout=WAIT)
    finally:
        _stop(publisher, recorder)
    assert recorder.returncode == 0, log
    assert 'dropped 0 ' in log, log
    with BagReader(bag) as reader:
        assert not reader.damaged
        topics = reader.topics
        assert topics['/test/imu/data_raw'].message_count == sent['imu']
        assert topics['/test/cmd'].message_count == sent['cmd']
        assert topics['/test/setpoint'].message_count == 1
        assert topics['/test/imu/data_raw'].offered_qos[0].reliability == 'best_effort'
        assert topics['/test/setpoint'].offered_qos[0].durability == 'transient_local'
        assert topics['/test/imu/data_raw'].type_hash.startswith('RIHS01_')
        imu = reader.read_arrays('/test/imu/data_raw')
        cmds = [obj.data for _, obj in reader.decoded('/test/cmd')]
        (setpoint,) = [obj for _, obj in reader.decoded('/test/setpoint')]
        status = [obj for _, obj in reader.decoded('/diagnostics')]
    i = np.arange(sent['imu'])
    np.testing.assert_array_equal(imu['angular_velocity.x'], i)
    np.testing.assert_array_equal(imu['linear_acceleration.z'], 9.81 + i * 1e-3)
    np.testing.assert_array_equal(imu.header_stamp_ns, i * 1_000_000)
    assert np.all(np.diff(imu.log_time_ns) >= 0)
    assert [list(c) for c in cmds] == [[float(k), -float(k), 0.5] for k in range(sent['cmd'])]
    assert (setpoint.header.frame_id, setpoint.pose.position.z) == ('world', 0.75)
    assert status, 'the recorder published no /diagnostics status while recording'
    values = {kv.key: kv.value for kv in status[-1].status[0].values}
    assert values['dropped'] == '0' and values['stamp_gaps'] == '0'
    assert int(values['written']) > 0 and values['state'] == 'recording'


def test_sigkill_keeps_every_finished_chunk(tmp_path):
    env = _env(DOMAIN_SIGKILL)
    bag = tmp_path / 'killed.mcap'
    chunk_span = load_params('recorder.yaml', node='recorder_node')['recorder']['writer'][
        'chunk_max_duration']
    recorder = _recorder(bag, env)
    publisher = _publisher(tmp_path, env, 1000.0, 30.0)
    try:
        _wait_line(publisher, 'started')
        last = 0
        while last < 2000:
            last = int(_wait_line(publisher, 'sent').split()[1])
        recorder.kill()
        recorder.wait(timeout=WAIT)
    finally:
        _stop(publisher, recorder)
    with pytest.warns(BagWarning, match='damaged or unfinished'):
        reader = BagReader(bag)
    with reader:
        values = reader.read_arrays('/test/imu/data_raw')['angular_velocity.x']
        assert reader.topic('/test/setpoint').message_count == 1
    # An unbroken prefix of the stream, missing at most the chunk in progress at the kill.
    np.testing.assert_array_equal(values, np.arange(len(values)))
    assert len(values) >= last - 1000.0 * (chunk_span + 0.5)
