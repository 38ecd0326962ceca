"""The bag player: ROS-free timing and topic plan, and `flapping-flight play` into a subscriber.

The ROS test writes a bag (200 Hz reliable stream, a latched setpoint, a recorded /clock that the
player must not replay), plays it at twice the speed with a remap and a start offset, and checks
in a subscriber: every message after the offset arrives, in order, at the recorded spacing
divided by the rate, the setpoint is latched, and /clock carries the bag time.
"""

import os
from pathlib import Path
import subprocess
import sys
import time

from flapping_flight.bag import msgdefs
from flapping_flight.bag.playback import (adapt_publisher, parse_remaps, plan_topics,
                                          PlaybackClock)
from flapping_flight.bag.qos import QosOffer
from flapping_flight.bag.reader import BagReader
from flapping_flight.bag.writer import BagWriter, WriterConfig
from flapping_flight.config import build, load_params
from mcap_ros2._dynamic import serialize_dynamic
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
DOMAIN = '34'
T0 = 1000 * 10**9          # bag time of the first message [ns]
RATE = 200.0               # Hz of the recorded stream
N = 200                    # messages (1 s of bag time)


def _enc(type_name: str):
    return serialize_dynamic(type_name, msgdefs.definition_for(type_name))[type_name]


@pytest.fixture(scope='module')
def bag(tmp_path_factory) -> Path:
    values = load_params('recorder.yaml', node='recorder_node')['recorder']['writer']
    path = tmp_path_factory.mktemp('play') / 'recorded.mcap'
    f64 = _enc('std_msgs/msg/Float64')
    pose = _enc('geometry_msgs/msg/PoseStamped')
    clock = _enc('rosgraph_msgs/msg/Clock')
    with BagWriter(path, build(WriterConfig, values, 'recorder.yaml')) as w:
        stream = w.add_topic('/test/value', 'std_msgs/msg/Float64', [QosOffer()])
        latched = w.add_topic('/test/setpoint', 'geometry_msgs/msg/PoseStamped',
                              [QosOffer(durability='transient_local')])
        recorded_clock = w.add_topic('/clock', 'rosgraph_msgs/msg/Clock', [QosOffer()])
        setpoint = {'header': {'stamp': {'sec': 1, 'nanosec': 0}, 'frame_id': 'world'},
                    'pose': {'position': {'x': 0.0, 'y': 0.0, 'z': 1.25},
                             'orientation': {'x': 0.0, 'y': 0.0, 'z': 0.0, 'w': 1.0}}}
        w.write(latched, T0 + 300_000_000, pose(setpoint))
        for i in range(N):
            t = T0 + int(i * 1e9 / RATE)
            w.write(stream, t, f64({'data': float(i)}))
            w.write(recorded_clock, t, clock({'clock': {'sec': 7, 'nanosec': 0}}))
    return path


def test_playback_clock_maps_bag_time_to_wall_time():
    clock = PlaybackClock(bag_start_ns=5 * 10**9, start_offset_s=1.0, rate=2.0,
                          wall_start_s=100.0)
    assert clock.due_wall(6 * 10**9) == pytest.approx(100.0)
    assert clock.due_wall(8 * 10**9) == pytest.approx(101.0)   # 2 s of bag in 1 s of wall
    assert clock.bag_time_ns(101.5) == 9 * 10**9
    with pytest.raises(ValueError, match='rate'):
        PlaybackClock(0, 0.0, 0.0, 0.0)


def test_a_late_player_slips_instead_of_bursting():
    # 1 kHz of bag time at rate 1, max_lag 2 ms: the player wakes 30 ms late for the message of
    # bag t = 10 ms (a stall). Catching up would publish 30 messages at once; it slips instead.
    clock = PlaybackClock(bag_start_ns=0, start_offset_s=0.0, rate=1.0, wall_start_s=100.0,
                          max_lag=0.002)
    assert clock.pace(clock.due_wall(9_000_000), 100.0105) == pytest.approx(100.009)  # 1.5 ms
    assert clock.slips == 0
    assert clock.pace(clock.due_wall(10_000_000), 100.040) == 100.040
    assert clock.slips == 1 and clock.slipped_s == pytest.approx(0.030)
    # The bag time paused for the stall: now is the late message's time, and the next message
    # keeps its recorded 1 ms spacing.
    assert clock.bag_time_ns(100.040) == 10_000_000
    assert clock.due_wall(11_000_000) == pytest.approx(100.041)
    # Without a max_lag (rosbag2's way) the player catches up.
    eager = PlaybackClock(0, 0.0, 1.0, 100.0)
    assert eager.pace(eager.due_wall(10_000_000), 100.040) == pytest.approx(100.010)
    assert eager.due_wall(11_000_000) == pytest.approx(100.011) and eager.slips == 0


def test_plan_selects_remaps_and_adapts_qos(bag):
    with BagReader(bag) as reader:
        topics = reader.topics
    plan, skipped = plan_topics(topics, None, None, {'/test/value': '/replay/value'}, True)
    by_source = {p.source: p for p in plan}
    assert set(by_source) == {'/test/value', '/test/setpoint'}
    assert by_source['/test/value'].target == '/replay/value'
    assert by_source['/test/setpoint'].durability == 'transient_local'
    assert any('/clock' in s for s in skipped)
    plan, _ = plan_topics(topics, ['/clock'], None, {}, False)
    assert [p.source for p in plan] == ['/clock']
    plan, skipped = plan_topics(topics, None, 'setpoint', {}, True)
    assert [p.source for p in plan] == ['/test/value']
    with pytest.raises(ValueError, match="'/nope' is not in the bag"):
        plan_topics(topics, ['/nope'], None, {}, True)
    with pytest.raises(ValueError, match='OLD:=NEW'):
        parse_remaps(['/a=/b'])
    assert adapt_publisher([QosOffer(), QosOffer(reliability='best_effort')]) == (
        'best_effort', 'volatile')
    assert adapt_publisher([]) == ('reliable', 'volatile')


@pytest.mark.ros
def test_play_republishes_with_timing_and_clock(bag):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from geometry_msgs.msg import PoseStamped
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64

    env = dict(os.environ, ROS_DOMAIN_ID=DOMAIN, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    os.environ['ROS_DOMAIN_ID'] = DOMAIN
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('play_probe', context=context)
    values, clocks, setpoints = [], [], []
    node.create_subscription(Float64, '/replay/value',
                             lambda m: values.append((time.monotonic(), m.data)), 100)
    node.create_subscription(Clock, '/clock', lambda m: clocks.append(
        (time.monotonic(), m.clock.sec * 10**9 + m.clock.nanosec)), 100)
    node.create_subscription(PoseStamped, '/test/setpoint', lambda m: setpoints.append(m),
                             QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    exe = Path(sys.executable).with_name('flapping-flight')
    cmd = [str(exe)] if exe.exists() else [sys.executable, '-m', 'flapping_flight.cli']
    # --max-lag 1 s: on the recorded timeline throughout, a stall of the player caught up as
    # rosbag2's does. With the default 2 ms the player slips instead (every later message a
    # stall's length late: `test_a_late_player_slips_instead_of_bursting`), which at 30-47 %
    # steal moved the median arrival 6 ms off the timeline.
    player = subprocess.Popen(cmd + ['play', str(bag), '--rate', '2.0', '--start-offset', '0.25',
                                     '--max-lag', '1.0', '--remap', '/test/value:=/replay/value'],
                              cwd=ROOT, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60.0
        while player.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)
        log = player.communicate(timeout=30)[0]
    finally:
        if player.poll() is None:
            player.kill()
            player.wait(timeout=30)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert player.returncode == 0, log
    first = int(0.25 * RATE)                     # the start offset skips 50 messages
    assert [v for _, v in values] == [float(i) for i in range(first, N)], log
    arrival = np.array([t for t, _ in values])
    expected = (np.arange(first, N) - first) / RATE / 2.0   # wall s after the first message
    # Against the common offset, not the first arrival: the first message alone can come a few
    # ms late (measured 3.6 ms once, every later one on time), which says nothing of the pacing.
    offset = arrival - expected
    error = offset - np.median(offset)
    assert np.median(np.abs(error)) < 0.003 and np.max(np.abs(error)) < 0.05
    assert len(setpoints) == 1 and setpoints[0].pose.position.z == 1.25
    stamps = np.array([c for _, c in clocks])
    assert len(stamps) > 100                      # ~0.4 s of wall at 500 Hz, minus losses
    assert np.all(np.diff(stamps) >= 0)
    assert stamps.min() >= T0 + 0.25e9 - 1e6 and stamps.max() <= T0 + 1.0e9 + 1e7
    assert 7 * 10**9 not in stamps                 # the recorded /clock was not replayed
    # /clock follows the bag time of the messages: at each arrival, the newest clock is the
    # message's own log time within a few ms of bag time.
    clock_arrival = np.array([t for t, _ in clocks])
    for t_arrival, v in values[20::20]:
        k = np.searchsorted(clock_arrival, t_arrival) - 1
        assert k >= 0
        assert abs(stamps[k] - (T0 + v / RATE * 1e9)) < 0.02e9
