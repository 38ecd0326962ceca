"""ROS-free recorder parts: topic selection, bag naming, stamp-gap counting, QoS text forms."""

import datetime as dt
from pathlib import Path

from flapping_flight.bag.metadata import BagMetadata, dump_file, parse_text, TopicMetadata
from flapping_flight.bag.qos import (adapt_offers, INFINITE_NS, offers_to_yaml, parse_offers,
                                     QosOffer)
from flapping_flight.bag.recording import (bag_path, nominal_rate, RecorderConfig, StampGaps,
                                           TopicSelector)
from flapping_flight.config import build, ConfigError, load_params
import pytest
import yaml


def recorder_config(**changes) -> RecorderConfig:
    values = load_params('recorder.yaml', node='recorder_node')['recorder']
    values.update(changes)
    return build(RecorderConfig, values, 'recorder.yaml', 'recorder.')


def test_select_all_list_regex_exclude_hidden():
    every = TopicSelector(recorder_config())
    assert every.wants('/imu/data_raw') and every.wants('/rosout')
    assert not every.wants('/takeoff/_service_event') and not every.wants('/_hidden')
    chosen = TopicSelector(recorder_config(all_topics=False, topics=['/odom', ''],
                                           regex='^/imu/', exclude_regex='mag$'))
    assert chosen.wants('/odom') and chosen.wants('/imu/data') and chosen.wants('/imu/data_raw')
    assert not chosen.wants('/imu/mag') and not chosen.wants('/setpoint')
    assert not chosen.wants('')
    hidden = TopicSelector(recorder_config(include_hidden=True, exclude_regex='^/rosout$'))
    assert hidden.wants('/takeoff/_service_event') and not hidden.wants('/rosout')
    listed = TopicSelector(recorder_config(all_topics=False, topics=['/land/_service_event']))
    assert listed.wants('/land/_service_event')


def test_bag_names_follow_rosbag2():
    now = dt.datetime(2026, 3, 4, 5, 6, 7)
    assert bag_path(recorder_config(), now) == Path('bags/flight_2026_03_04-05_06_07.mcap')
    split = recorder_config(writer={**load_params('recorder.yaml', node='recorder_node')[
        'recorder']['writer'], 'split_max_bytes': 1000000})
    assert bag_path(split, now) == Path('bags/flight_2026_03_04-05_06_07')
    assert bag_path(recorder_config(directory=True, prefix='hover'), now) == Path(
        'bags/hover_2026_03_04-05_06_07')
    assert bag_path(recorder_config(output='/tmp/x.mcap'), now) == Path('/tmp/x.mcap')


def test_bad_recorder_value_names_the_key():
    with pytest.raises(ConfigError, match='recorder.writer.compression'):
        recorder_config(writer={**load_params('recorder.yaml', node='recorder_node')[
            'recorder']['writer'], 'compression': 'bz2'})


def test_nominal_rates_come_from_interfaces():
    assert nominal_rate('/imu/data_raw') == 1000.0
    assert nominal_rate('/bird1/imu/data_raw') == 1000.0
    assert nominal_rate('/imu/data') == 500.0
    assert nominal_rate('/clock') == 500.0
    assert nominal_rate('/setpoint') is None      # latched, no rate
    assert nominal_rate('/other') is None


def test_stamp_gaps_count_missing_periods():
    gaps = StampGaps(1000.0, 1.5)
    stamps = [0, 1, 2, 5, 6, 6, 9, 10]            # ms: 2 missing (3, 4), 2 missing (7, 8)
    for ms in stamps:
        gaps.update(ms * 1_000_000)
    assert gaps.missing == 4 and gaps.backwards == 0
    gaps.update(8_000_000)
    assert gaps.backwards == 1
    cdr = StampGaps(500.0, 1.5)
    for k in (0, 1, 4):     # 2 ms period, stamps 0, 2, 8 ms: 2 missing
        sec, nsec = divmod(k * 2_000_000, 1_000_000_000)
        cdr.update_cdr(b'\x00\x01\x00\x00' + sec.to_bytes(4, 'little')
                       + nsec.to_bytes(4, 'little') + b'rest')
    assert cdr.missing == 2


def test_qos_v9_text_round_trip_and_v8_integers():
    offers = [QosOffer(history='keep_last', depth=10, reliability='best_effort'),
              QosOffer(durability='transient_local', deadline_ns=1_500_000_000)]
    text = offers_to_yaml(offers)
    loaded = yaml.safe_load(text)
    assert loaded[0]['reliability'] == 'best_effort' and loaded[0]['history'] == 'keep_last'
    assert loaded[1]['deadline'] == {'sec': 1, 'nsec': 500000000}
    assert loaded[1]['lifespan'] == {'sec': 9223372036, 'nsec': 854775807}
    assert parse_offers(text) == offers
    v8 = ('- history: 3\n  depth: 0\n  reliability: 2\n  durability: 1\n  deadline:\n'
          '    sec: 2147483647\n    nsec: 4294967295\n  lifespan:\n    sec: 10\n    nsec: 0\n'
          '  liveliness: 1\n  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n'
          '  avoid_ros_namespace_conventions: false')
    (offer,) = parse_offers(v8)
    assert (offer.history, offer.reliability, offer.durability) == (
        'unknown', 'best_effort', 'transient_local')
    assert offer.deadline_ns == INFINITE_NS and offer.lifespan_ns == 10 * 10**9
    assert parse_offers('') == []
    with pytest.raises(ValueError, match='reliability'):
        parse_offers('- reliability: sometimes\n')


def test_adapted_subscription_request():
    be, rel = QosOffer(reliability='best_effort'), QosOffer(reliability='reliable')
    latched = QosOffer(durability='transient_local')
    assert adapt_offers([rel, be]).reliability == 'best_effort'
    assert adapt_offers([rel]).reliability == 'reliable'
    assert adapt_offers([latched]).durability == 'transient_local'
    assert adapt_offers([latched, rel]).durability == 'volatile'


def test_metadata_v9_file_form():
    meta = BagMetadata(starting_time_ns=5, duration_ns=7, message_count=3, topics=(
        TopicMetadata('/a', 'std_msgs/msg/String', offered_qos_profiles=(QosOffer(),),
                      message_count=3),), relative_file_paths=('b_0.mcap',),
        ros_distro='jazzy')
    doc = yaml.safe_load(dump_file(meta))
    info = doc['rosbag2_bagfile_information']
    assert info['version'] == 9
    assert isinstance(info['topics_with_message_count'][0]['topic_metadata'][
        'offered_qos_profiles'], list)
    back = parse_text(dump_file(meta), 'metadata.yaml')
    assert back.topics == meta.topics and back.message_count == 3


def _imu_payload(stamp_ns: int, value: float) -> bytes:
    from flapping_flight.bag import msgdefs
    from mcap_ros2._dynamic import serialize_dynamic
    enc = serialize_dynamic('sensor_msgs/msg/Imu', msgdefs.definition_for('sensor_msgs/msg/Imu'))
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return enc['sensor_msgs/msg/Imu']({'header': {'stamp': {'sec': sec, 'nanosec': nsec},
                                                  'frame_id': 'base_link'},
                                       'angular_velocity': {'x': value, 'y': 0.0, 'z': 0.0}})


class FakeClock:
    def __init__(self) -> None:
        self.t = 10**9

    def __call__(self) -> int:
        self.t += 1000
        return self.t


def _session(tmp_path, **changes):
    from flapping_flight.bag.recording import RecordingSession
    from flapping_flight.bag.writer import BagWriter
    cfg = recorder_config(**changes)
    return RecordingSession(BagWriter(tmp_path / 'session.mcap', cfg.writer), cfg, FakeClock())


def test_session_writes_everything_and_counts_stamp_gaps(tmp_path):
    from flapping_flight.bag.reader import read_arrays
    import numpy as np
    session = _session(tmp_path)
    handle = session.add_topic('/imu/data_raw', 'sensor_msgs/msg/Imu', [], '')
    receive = session.receiver(handle)
    kept = [i for i in range(3000) if i not in (100, 2000, 2001)]   # 3 lost upstream
    for i in kept:
        receive(_imu_payload(i * 1_000_000, float(i)))
    session.close()
    stats = session.stats()
    assert stats['written'] == len(kept) and stats['dropped'] == 0
    assert stats['stamp_gaps'] == 3
    arrays = read_arrays(tmp_path / 'session.mcap', '/imu/data_raw')
    np.testing.assert_array_equal(arrays['angular_velocity.x'], kept)
    assert np.all(np.diff(arrays.log_time_ns) > 0)


def test_session_counts_queue_overflow_exactly(tmp_path):
    session = _session(tmp_path, queue_size=10)
    handle = session.add_topic('/x', 'sensor_msgs/msg/Imu', [], '')
    receive = session.receiver(handle)
    payload = _imu_payload(0, 1.0)
    with session.lock:          # the writer thread cannot take anything out meanwhile
        for _ in range(50):
            receive(payload)
    session.note_lost(handle, 2)
    session.close()
    stats = session.stats()
    assert stats['written'] == 10 and stats['dropped_queue_full'] == 40
    assert stats['middleware_lost'] == 2 and stats['dropped'] == 42
    assert stats['queue_peak'] == 10


def test_session_counts_write_failures(tmp_path):
    session = _session(tmp_path)
    handle = session.add_topic('/x', 'sensor_msgs/msg/Imu', [], '')
    receive = session.receiver(handle)
    session.writer._stream.close()   # the disk goes away under the writer
    big = _imu_payload(0, 1.0) * 40000   # larger than a chunk: finished (and written) at once
    for _ in range(5):
        receive(big)
    session.close()
    stats = session.stats()
    assert session.error is not None and 'closed file' in session.error
    assert stats['written'] + stats['dropped_write_error'] >= 5
    assert stats['dropped_write_error'] >= 1 and stats['dropped'] == stats['dropped_write_error']
