"""Real rosbag2 bags (shared/fixtures/rosbag2, README tables) read with the right counts and types.

Also checks the definition builder against the fixtures' schemas (byte-identical where
MCAP_ROSBAG2.md section 2 says so) and decodes the service-event channels, whose stored schema
is only the .srv text, to the values the rosbag2 tests put in them.
"""

from pathlib import Path
import warnings

from flapping_flight.bag import msgdefs
from flapping_flight.bag.mcapio import McapFile
from flapping_flight.bag.reader import BagReader, BagWarning
import numpy as np
import pytest

FIXTURES = Path('/work/shared/fixtures/rosbag2')
if not FIXTURES.is_dir():
    FIXTURES = Path(__file__).resolve().parents[2] / 'shared' / 'fixtures' / 'rosbag2'
pytestmark = pytest.mark.skipif(not FIXTURES.is_dir(), reason='rosbag2 fixtures not present')

TABLES = {
    'topics_and_services.mcap': {
        '/parameter_events': ('rcl_interfaces/msg/ParameterEvent', 7),
        '/add_two_ints/_service_event': ('example_interfaces/srv/AddTwoInts_Event', 6),
        '/rosout': ('rcl_interfaces/msg/Log', 0),
        '/events/write_split': ('rosbag2_interfaces/msg/WriteSplitEvent', 0),
        '/add_two_ints2/_service_event': ('example_interfaces/srv/AddTwoInts_Event', 0),
    },
    'bag_with_topics_and_service_events': {
        '/test_topic1': ('test_msgs/msg/Strings', 1),
        '/test_topic2': ('test_msgs/msg/Strings', 1),
        '/test_service1/_service_event': ('test_msgs/srv/BasicTypes_Event', 4),
        '/test_service2/_service_event': ('test_msgs/srv/BasicTypes_Event', 4),
        '/events/write_split': ('rosbag2_interfaces/msg/WriteSplitEvent', 0),
    },
    'cdr_test_0.mcap': {
        '/test_topic': ('test_msgs/msg/BasicTypes', 3),
        '/array_topic': ('test_msgs/msg/Arrays', 4),
    },
    'talker.mcap': {
        '/topic': ('std_msgs/msg/String', 10),
        '/rosout': ('rcl_interfaces/msg/Log', 10),
        '/parameter_events': ('rcl_interfaces/msg/ParameterEvent', 0),
    },
}


@pytest.mark.parametrize('name', sorted(TABLES))
def test_fixture_counts_types_and_every_message_decodes(name):
    with warnings.catch_warnings():
        warnings.simplefilter('error', BagWarning)
        with BagReader(FIXTURES / name) as bag:
            got = {t: (i.type_name, i.message_count) for t, i in bag.topics.items()}
            assert got == TABLES[name]
            assert not bag.damaged
            decoded = {}
            for msg, obj in bag.decoded():
                decoded[msg.topic] = decoded.get(msg.topic, 0) + 1
                assert obj is not None
            assert decoded == {t: n for t, (_, n) in TABLES[name].items() if n}
            arrays = bag.read_topics()
            assert {t: len(a) for t, a in arrays.items()} == {
                t: n for t, (_, n) in TABLES[name].items()}


def test_service_events_from_srv_text_schema():
    """Decode AddTwoInts server-side events (1 REQUEST_RECEIVED, 2 RESPONSE_SENT), sum a+b."""
    with BagReader(FIXTURES / 'topics_and_services.mcap') as bag:
        info = bag.topic('/add_two_ints/_service_event')
        assert info.is_service_event and info.definition == 'int64 a\nint64 b\n---\nint64 sum\n'
        events = [obj for _, obj in bag.decoded('/add_two_ints/_service_event')]
    assert [e.info.event_type for e in events] == [1, 2, 1, 2, 1, 2]
    assert [e.info.sequence_number for e in events] == [1, 1, 2, 2, 3, 3]
    requests = [(e.request[0].a, e.request[0].b) for e in events if e.request]
    sums = [e.response[0].sum for e in events if e.response]
    assert requests == [(1, 3), (2, 3), (3, 3)]
    assert sums == [a + b for a, b in requests]
    assert all(len(e.info.client_gid) == 16 for e in events)


def test_client_side_service_events_in_bag_directory():
    """Decode client-side BasicTypes events (0 REQUEST_SENT, 3 RESPONSE_RECEIVED) of a bag dir."""
    path = FIXTURES / 'bag_with_topics_and_service_events'
    with BagReader(path) as bag:
        assert [p.name for p in bag.files] == ['bag_with_topics_and_service_events.mcap']
        assert bag.metadata.version == 8 and bag.message_count == 10
        types = [obj.info.event_type for _, obj in bag.decoded('/test_service1/_service_event')]
        arrays = bag.read_arrays('/test_service2/_service_event')
        strings = [obj.string_value for _, obj in bag.decoded('/test_topic1')]
    assert types == [0, 3, 0, 3]
    np.testing.assert_array_equal(arrays['info.event_type'], [0, 3, 0, 3])
    np.testing.assert_array_equal(arrays['info.sequence_number'], [1, 1, 2, 2])
    assert strings == ['']


def test_zstd_chunk_duplicate_blocks_and_foxy_qos():
    with BagReader(FIXTURES / 'talker.mcap') as bag:
        schema = bag.topic('/parameter_events').definition
        assert schema.count('MSG: rcl_interfaces/Parameter\n') == 3
        topic = bag.topic('/topic')
        assert topic.offered_qos[0].deadline_ns == 9223372036854775807  # Foxy "infinite"
        texts = [obj.data for _, obj in bag.decoded('/topic')]
        logs = bag.read_arrays('/rosout')
    assert texts == [f'Hello, world! {i}' for i in range(10)]
    assert len(logs) == 10 and set(logs['level']) == {20}
    with McapFile(FIXTURES / 'talker.mcap') as f:
        assert f.index.library == 'mcap go #(devel)'


def test_cdr_fixture_values():
    with BagReader(FIXTURES / 'cdr_test_0.mcap') as bag:
        basic = bag.read_arrays('/test_topic')
        arrays = bag.read_arrays('/array_topic')
        objs = [obj for _, obj in bag.decoded('/array_topic')]
    assert arrays['float64_values'].shape == (4, 3)
    assert arrays['bool_values'].dtype == bool
    np.testing.assert_array_equal(arrays['bool_values'][0], [True, False, True])
    np.testing.assert_array_equal(arrays['float64_values'],
                                  [list(o.float64_values) for o in objs])
    np.testing.assert_array_equal(arrays['int32_values'], [list(o.int32_values) for o in objs])
    assert len(basic) == 3
    assert basic.log_time_ns[0] == 1586406456763032325


@pytest.mark.parametrize('type_name', ['test_msgs/msg/Arrays', 'test_msgs/msg/BasicTypes',
                                       'test_msgs/msg/Strings', 'std_msgs/msg/String'])
def test_definition_text_is_byte_identical_to_rosbag2(type_name):
    found = False
    for path in FIXTURES.rglob('*.mcap'):
        with McapFile(path) as f:
            for schema in f.index.schemas.values():
                if schema.name == type_name:
                    found = True
                    assert msgdefs.message_definition(type_name).encode() == schema.data
    assert found


@pytest.mark.parametrize('type_name', ['rcl_interfaces/msg/Log',
                                       'rcl_interfaces/msg/ParameterEvent'])
def test_definition_differs_only_in_time_comment(type_name):
    with McapFile(FIXTURES / 'topics_and_services.mcap') as f:
        schema = next(s for s in f.index.schemas.values() if s.name == type_name)
    ours_main, ours = msgdefs.split_blocks(msgdefs.message_definition(type_name))
    theirs_main, theirs = msgdefs.split_blocks(schema.data.decode())
    assert ours_main == theirs_main and list(ours) == list(theirs)
    assert [k for k in ours if ours[k] != theirs[k]] == ['builtin_interfaces/Time']


def test_type_hash_matches_recorded_hash():
    with BagReader(FIXTURES / 'bag_with_topics_and_service_events') as bag:
        recorded = bag.topic('/test_topic1').type_hash
    assert recorded == msgdefs.type_hash('test_msgs/msg/Strings')
    with BagReader(FIXTURES / 'topics_and_services.mcap') as bag:
        assert bag.topic('/parameter_events').type_hash == msgdefs.type_hash(
            'rcl_interfaces/msg/ParameterEvent')
