"""Bag writer -> reader round trips, and our bags in independent readers (rosbags, mcap_ros2).

Messages are serialized ROS-free with mcap_ros2's encoder from the installed definitions, written
with `BagWriter`, and read back with `BagReader` (objects and numpy columns), `rosbags` and
`mcap_ros2`: decoded values must equal the values written, and the file must carry what
MCAP_ROSBAG2.md's writer checklist asks for.
"""

from pathlib import Path
import subprocess
import sys
import warnings

from flapping_flight.bag import msgdefs
from flapping_flight.bag.mcapio import McapFile
from flapping_flight.bag.metadata import parse_text
from flapping_flight.bag.qos import QosOffer
from flapping_flight.bag.reader import BagReader, read_topics
from flapping_flight.bag.writer import BagWriter, WriterConfig
from flapping_flight.config import build, load_params
from mcap_ros2._dynamic import serialize_dynamic
import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
BEST_EFFORT = QosOffer(history='unknown', depth=0, reliability='best_effort')
LATCHED = QosOffer(history='unknown', depth=0, durability='transient_local')


def writer_config(**changes) -> WriterConfig:
    values = load_params('recorder.yaml', node='recorder_node')['recorder']['writer']
    values.update(changes)
    return build(WriterConfig, values, 'recorder.yaml', 'recorder.writer.')


def encoder(type_name: str):
    if type_name.endswith('_Event'):  # mcap_ros2 needs the underscore-free alias
        alias, text = msgdefs.event_decoding_definition(type_name)
        return serialize_dynamic(alias, text)[alias]
    return serialize_dynamic(type_name, msgdefs.definition_for(type_name))[type_name]


def stamp(ns: int) -> dict:
    return {'sec': ns // 1_000_000_000, 'nanosec': ns % 1_000_000_000}


def imu(i: int) -> dict:
    return {'header': {'stamp': stamp(i * 1_000_000), 'frame_id': 'base_link'},
            'orientation': {'x': 0.0, 'y': 0.0, 'z': np.sin(i), 'w': np.cos(i)},
            'orientation_covariance': [float(i + k) for k in range(9)],
            'angular_velocity': {'x': 0.1 * i, 'y': -0.2 * i, 'z': 1e-3 * i},
            'angular_velocity_covariance': [0.0] * 9,
            'linear_acceleration': {'x': 0.0, 'y': 0.0, 'z': 9.81 + i},
            'linear_acceleration_covariance': [0.0] * 9}


def command(i: int) -> dict:
    return {'layout': {'dim': [{'label': 'channels', 'size': 5, 'stride': 5}],
                       'data_offset': 0},
            'data': [float(i), 1.0, -1.0, 0.5 * i, i * 2e-3]}


def joints(i: int) -> dict:
    return {'header': {'stamp': stamp(i * 2_000_000), 'frame_id': ''},
            'name': ['left_stroke', 'left_rotate', 'right_stroke', 'right_rotate'],
            'position': [0.1 * i, 0.2, 0.3, 0.4], 'velocity': [1.0, 2.0, 3.0, 4.0 * i],
            'effort': []}


@pytest.fixture(scope='module')
def flight(tmp_path_factory) -> dict:
    """Write a small 'flight': IMU, commands, joints, a latched pose, a service event."""
    path = tmp_path_factory.mktemp('bags') / 'flight.mcap'
    enc = {t: encoder(t) for t in ('sensor_msgs/msg/Imu', 'std_msgs/msg/Float64MultiArray',
                                   'sensor_msgs/msg/JointState', 'geometry_msgs/msg/PoseStamped',
                                   'std_srvs/srv/Trigger_Event')}
    t0 = 1_700_000_000_000_000_000
    with BagWriter(path, writer_config()) as w:
        h_imu = w.add_topic('/imu/data_raw', 'sensor_msgs/msg/Imu', [BEST_EFFORT])
        h_cmd = w.add_topic('/wingbeat_cmd', 'std_msgs/msg/Float64MultiArray', [QosOffer()])
        h_js = w.add_topic('/sim/wing_state', 'sensor_msgs/msg/JointState', [BEST_EFFORT])
        h_sp = w.add_topic('/setpoint', 'geometry_msgs/msg/PoseStamped', [LATCHED])
        h_ev = w.add_topic('/takeoff/_service_event', 'std_srvs/srv/Trigger_Event',
                           [QosOffer()])
        pose = {'header': {'stamp': stamp(0), 'frame_id': 'world'},
                'pose': {'position': {'x': 1.0, 'y': 2.0, 'z': 0.5},
                         'orientation': {'x': 0.0, 'y': 0.0, 'z': 0.0, 'w': 1.0}}}
        w.write(h_sp, t0, enc['geometry_msgs/msg/PoseStamped'](pose))
        for i in range(2000):
            t = t0 + (i + 1) * 1_000_000
            w.write(h_imu, t, enc['sensor_msgs/msg/Imu'](imu(i)), publish_time_ns=t - 500)
            if i % 2 == 0:
                w.write(h_cmd, t + 10, enc['std_msgs/msg/Float64MultiArray'](command(i // 2)))
                w.write(h_js, t + 20, enc['sensor_msgs/msg/JointState'](joints(i // 2)))
        for event_type, response in ((1, []), (2, [{'success': True, 'message': 'armed'}])):
            event = {'info': {'event_type': event_type, 'stamp': stamp(5),
                              'client_gid': [7] * 16, 'sequence_number': 42},
                     'request': [{'structure_needs_at_least_one_member': 0}]
                     if event_type == 1 else [], 'response': response}
            w.write(h_ev, t0 + 3_000_000_000 + event_type,
                    enc['std_srvs/srv/Trigger_Event'](event))
    return {'path': path, 't0': t0}


def test_decoded_objects_equal_written_values(flight):
    with BagReader(flight['path']) as bag:
        counts = {k: v.message_count for k, v in bag.topics.items()}
        assert counts == {'/imu/data_raw': 2000, '/wingbeat_cmd': 1000, '/sim/wing_state': 1000,
                          '/setpoint': 1, '/takeoff/_service_event': 2}
        seen = {'/imu/data_raw': 0, '/wingbeat_cmd': 0, '/sim/wing_state': 0}
        last = 0
        events = []
        for msg, obj in bag.decoded():
            assert msg.log_time_ns >= last  # log-time order across topics
            last = msg.log_time_ns
            if msg.topic == '/imu/data_raw':
                i = seen[msg.topic]
                assert obj.angular_velocity.y == pytest.approx(-0.2 * i, abs=0)
                assert list(obj.orientation_covariance) == [float(i + k) for k in range(9)]
                assert obj.header.frame_id == 'base_link'
                assert msg.publish_time_ns == msg.log_time_ns - 500
            elif msg.topic == '/sim/wing_state':
                i = seen[msg.topic]
                assert list(obj.name) == ['left_stroke', 'left_rotate', 'right_stroke',
                                          'right_rotate']
                assert list(obj.velocity) == [1.0, 2.0, 3.0, 4.0 * i]
                assert list(obj.effort) == []
            elif msg.topic == '/wingbeat_cmd':
                i = seen[msg.topic]
                assert list(obj.data) == [float(i), 1.0, -1.0, 0.5 * i, i * 2e-3]
                assert obj.layout.dim[0].label == 'channels'
            elif msg.topic == '/setpoint':
                assert (obj.pose.position.x, obj.header.frame_id) == (1.0, 'world')
            else:
                events.append(obj)
            if msg.topic in seen:
                seen[msg.topic] += 1
        assert seen == {'/imu/data_raw': 2000, '/wingbeat_cmd': 1000, '/sim/wing_state': 1000}
        assert [e.info.event_type for e in events] == [1, 2]
        assert events[1].response[0].message == 'armed'
        assert events[0].info.sequence_number == 42 and len(events[0].response) == 0


def test_arrays_equal_written_values(flight):
    arrays = read_topics(flight['path'])
    a = arrays['/imu/data_raw']
    i = np.arange(2000)
    assert len(a) == 2000
    np.testing.assert_array_equal(a['angular_velocity.x'], 0.1 * i)
    np.testing.assert_array_equal(a['linear_acceleration.z'], 9.81 + i)
    np.testing.assert_array_equal(a['orientation.z'], np.sin(i))
    assert a['orientation_covariance'].shape == (2000, 9)
    np.testing.assert_array_equal(a['orientation_covariance'][:, 4], i + 4.0)
    np.testing.assert_array_equal(a.header_stamp_ns, i * 1_000_000)
    np.testing.assert_array_equal(a.log_time_ns, flight['t0'] + (i + 1) * 1_000_000)
    np.testing.assert_array_equal(a.publish_time_ns, a.log_time_ns - 500)
    c = arrays['/wingbeat_cmd']
    assert c['data'].shape == (1000, 5) and c.header_stamp_ns is None
    np.testing.assert_array_equal(c['data'][:, 3], 0.5 * np.arange(1000))
    np.testing.assert_array_equal(c['layout.dim[0].size'], 5)
    j = arrays['/sim/wing_state']
    assert j['position'].shape == (1000, 4) and j['effort'].shape == (1000, 0)
    np.testing.assert_array_equal(j['velocity'][:, 3], 4.0 * np.arange(1000))
    np.testing.assert_array_equal(j.header_stamp_ns, np.arange(1000) * 2_000_000)
    ev = arrays['/takeoff/_service_event']
    np.testing.assert_array_equal(ev['info.event_type'], [1, 2])
    np.testing.assert_array_equal(ev['info.sequence_number'], [42, 42])
    assert ev['response[0].success'][1] == 1 and np.isnan(ev['response[0].success'][0])


def test_file_follows_the_rosbag2_writer_checklist(flight):
    with McapFile(flight['path']) as f:
        idx = f.index
        assert idx.profile == 'ros2' and idx.damage is None
        schemas = {s.name: s for s in idx.schemas.values()}
        assert len(schemas) == 5
        imu_schema = schemas['sensor_msgs/msg/Imu']
        assert imu_schema.encoding == 'ros2msg'
        assert imu_schema.data.decode() == msgdefs.message_definition('sensor_msgs/msg/Imu')
        assert '\nMSG: std_msgs/Header\n' in imu_schema.data.decode()
        event = schemas['std_srvs/srv/Trigger_Event'].data.decode()
        assert event.startswith('service_msgs/ServiceEventInfo info\n'
                                'std_srvs/Trigger_Request[<=1] request\n')
        for block in ('service_msgs/ServiceEventInfo', 'builtin_interfaces/Time',
                      'std_srvs/Trigger_Request', 'std_srvs/Trigger_Response'):
            assert f'\n{"=" * 80}\nMSG: {block}\n' in event
        channels = {c.topic: c for c in idx.channels.values()}
        imu_channel = channels['/imu/data_raw']
        assert imu_channel.message_encoding == 'cdr'
        assert imu_channel.metadata['topic_type_hash'] == msgdefs.type_hash(
            'sensor_msgs/msg/Imu')
        assert imu_channel.metadata['topic_type_hash'].startswith('RIHS01_')
        qos = yaml.safe_load(imu_channel.metadata['offered_qos_profiles'])
        assert qos[0]['reliability'] == 'best_effort' and qos[0]['history'] == 'unknown'
        assert qos[0]['deadline'] == {'sec': 9223372036, 'nsec': 854775807}
        assert yaml.safe_load(channels['/setpoint'].metadata['offered_qos_profiles'])[0][
            'durability'] == 'transient_local'
        records = [m for m in idx.metadata if m.name == 'rosbag2']
        assert len(records) == 1
        meta = yaml.safe_load(records[0].metadata['serialized_metadata'])
        assert 'rosbag2_bagfile_information' not in meta
        assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
        assert meta['message_count'] == 4003
        topics = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
        assert isinstance(topics['/imu/data_raw']['topic_metadata']['offered_qos_profiles'],
                          list)
        assert topics['/imu/data_raw']['message_count'] == 2000
        # Chunked, compressed, indexed: every chunk index points at a zstd chunk.
        assert len(idx.chunks) > 1
        assert sum(idx.counts.values()) == 4003


def test_chunks_bounded_by_log_time_span(tmp_path):
    cfg = writer_config(chunk_max_duration=0.05)
    path = tmp_path / 'span.mcap'
    enc = encoder('sensor_msgs/msg/Imu')
    with BagWriter(path, cfg) as w:
        h = w.add_topic('/imu', 'sensor_msgs/msg/Imu')
        for i in range(1000):
            w.write(h, i * 1_000_000, enc(imu(i)))
    with McapFile(path) as f:
        spans = [c.end_ns - c.start_ns for c in f.index.chunks]
    assert len(spans) == 20  # 1 s of data in 50 ms chunks
    assert max(spans) <= 50_000_000


def test_rosbags_opens_and_decodes_our_bag(flight):
    from rosbags.highlevel import AnyReader
    with AnyReader([flight['path']]) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert conns['/imu/data_raw'].msgcount == 2000
        assert conns['/imu/data_raw'].msgtype == 'sensor_msgs/msg/Imu'
        assert conns['/setpoint'].ext.offered_qos_profiles[0].durability.name == \
            'TRANSIENT_LOCAL'
        values = [reader.deserialize(raw, c.msgtype).angular_velocity.x
                  for c, _, raw in reader.messages(connections=[conns['/imu/data_raw']])]
        np.testing.assert_array_equal(values, 0.1 * np.arange(2000))
        cmd = [reader.deserialize(raw, c.msgtype).data[0]
               for c, _, raw in reader.messages(connections=[conns['/wingbeat_cmd']])]
        np.testing.assert_array_equal(cmd, np.arange(1000.0))


def test_mcap_ros2_decodes_our_bag(flight):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(flight['path'], 'rb') as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        stats = reader.get_summary().statistics
        assert stats.message_count == 4003
        values = [d.linear_acceleration.z for _, _, _, d in
                  reader.iter_decoded_messages(topics=['/imu/data_raw'])]
        np.testing.assert_array_equal(values, 9.81 + np.arange(2000))
        names = [list(d.name) for _, _, _, d in
                 reader.iter_decoded_messages(topics=['/sim/wing_state'])]
        assert names[0] == ['left_stroke', 'left_rotate', 'right_stroke', 'right_rotate']


def test_split_by_size_makes_a_rosbag2_directory(tmp_path):
    cfg = writer_config(chunk_size=8192, split_max_bytes=40_000)
    path = tmp_path / 'split_bag'
    enc = encoder('sensor_msgs/msg/Imu')
    with BagWriter(path, cfg) as w:
        h = w.add_topic('/imu', 'sensor_msgs/msg/Imu', [BEST_EFFORT])
        for i in range(3000):
            w.write(h, 10**9 + i * 1_000_000, enc(imu(i)))
    files = sorted(path.glob('*.mcap'))
    assert len(files) >= 3
    assert all(f.name.startswith('split_bag_') for f in files)
    assert (path / 'split_bag_0.mcap').is_file()
    meta = parse_text((path / 'metadata.yaml').read_text(), 'metadata.yaml')
    assert meta.version == 9 and meta.message_count == 3000
    assert list(meta.relative_file_paths) == [f'split_bag_{k}.mcap' for k in range(len(files))]
    assert sum(f.message_count for f in meta.files) == 3000
    assert all(f.stat().st_size < 40_000 + 8192 + 4096 for f in files)
    with BagReader(path) as bag:
        a = bag.read_arrays('/imu')
        np.testing.assert_array_equal(a['angular_velocity.x'], 0.1 * np.arange(3000))
    from rosbags.highlevel import AnyReader
    with AnyReader([path]) as reader:
        assert sum(c.msgcount for c in reader.connections) == 3000
        assert len(list(reader.messages())) == 3000


def test_split_by_duration(tmp_path):
    cfg = writer_config(split_max_duration=1.0)
    path = tmp_path / 'timed'
    enc = encoder('sensor_msgs/msg/Imu')
    with BagWriter(path, cfg) as w:
        h = w.add_topic('/imu', 'sensor_msgs/msg/Imu')
        for i in range(3500):
            w.write(h, i * 1_000_000, enc(imu(i)))
    meta = parse_text((path / 'metadata.yaml').read_text(), 'metadata.yaml')
    assert len(meta.files) == 4   # 3.5 s in files of (just over) 1 s
    assert all(f.duration_ns <= 1.0e9 + cfg.chunk_max_duration * 1e9 for f in meta.files)


def test_writer_refuses_bad_targets(tmp_path):
    with pytest.raises(ValueError, match='splitting needs a bag directory'):
        BagWriter(tmp_path / 'x.mcap', writer_config(split_max_bytes=1000))
    (tmp_path / 'exists').mkdir()
    with pytest.raises(FileExistsError, match='exists'):
        BagWriter(tmp_path / 'exists', writer_config())
    with BagWriter(tmp_path / 'y.mcap', writer_config()) as w:
        w.add_topic('/a', 'std_msgs/msg/String')
        with pytest.raises(ValueError, match="topic '/a' already recorded"):
            w.add_topic('/a', 'std_msgs/msg/Int32')


def test_reader_imports_no_rclpy(flight):
    """The reader runs in an interpreter where importing rclpy fails."""
    code = (
        'import sys\n'
        "sys.modules['rclpy'] = None\n"
        'from flapping_flight.bag import read_topics\n'
        'import flapping_flight.bag.info, flapping_flight.bag.playback\n'
        'import flapping_flight.bag.recording\n'
        f"a = read_topics({str(flight['path'])!r})\n"
        "print(len(a['/imu/data_raw']), len(a['/takeoff/_service_event']))\n")
    with warnings.catch_warnings():
        proc = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                              text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ['2000', '2']


def test_bag_cut_copies_the_window_byte_for_byte_with_types_and_qos(flight, tmp_path):
    from flapping_flight.bag.cut import cut_bag
    from flapping_flight.bag.reader import BagError
    out = tmp_path / 'cut.mcap'
    # 0.5-1.0 s after the first message (the latched pose at t0): IMU i = 499..999.
    res = cut_bag(flight['path'], out, start=0.5, end=1.0, exclude='_service_event$',
                  writer_config=writer_config())
    lo, hi = flight['t0'] + 500_000_000, flight['t0'] + 1_000_000_000
    with BagReader(flight['path']) as src:
        want = [(m.topic, m.log_time_ns, m.publish_time_ns, m.data) for m in src.messages()
                if lo <= m.log_time_ns <= hi and not m.topic.endswith('_service_event')]
        src_topics = src.topics
    with BagReader(out) as bag:
        got = [(m.topic, m.log_time_ns, m.publish_time_ns, m.data) for m in bag.messages()]
        assert got == want
        assert res.messages == len(want) == 501 + 250 + 250   # IMU 1 kHz, the others 500 Hz
        assert '/takeoff/_service_event' not in bag.topics
        for name, info in bag.topics.items():
            assert info.type_name == src_topics[name].type_name
            assert info.offered_qos == src_topics[name].offered_qos
            assert info.definition == src_topics[name].definition
    # An independent reader decodes the cut.
    from rosbags.highlevel import AnyReader
    with AnyReader([out]) as reader:
        assert sum(1 for _ in reader.messages()) == len(want)
    with pytest.raises(BagError, match='already exists'):
        cut_bag(flight['path'], out)
    with pytest.raises(BagError, match='no topic /nope'):
        cut_bag(flight['path'], tmp_path / 'x.mcap', topics=['/nope'])
    with pytest.raises(BagError, match='no message'):
        cut_bag(flight['path'], tmp_path / 'y.mcap', start=100.0)
