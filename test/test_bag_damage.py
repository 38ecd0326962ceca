"""Damaged and odd bags: read what is there, warn about the rest, name what is missing.

A writer killed mid-chunk is simulated by cutting a finished file inside a chunk: the reader must
return exactly the messages of the whole chunks before the cut, with a warning. A topic whose
type has no definition is skipped with a warning; a topic that is not in the bag is an error
naming it.
"""

from pathlib import Path
import shutil

from flapping_flight.bag import msgdefs
from flapping_flight.bag.mcapio import McapFile
from flapping_flight.bag.reader import (BagError, BagReader, BagWarning, read_arrays,
                                        TopicNotFoundError, UndecodableTopicError)
from flapping_flight.bag.writer import BagWriter, WriterConfig
from flapping_flight.config import build, load_params
from mcap_ros2._dynamic import serialize_dynamic
import numpy as np
import pytest


def writer_config(**changes) -> WriterConfig:
    values = load_params('recorder.yaml', node='recorder_node')['recorder']['writer']
    values.update(changes)
    return build(WriterConfig, values, 'recorder.yaml', 'recorder.writer.')


def float_msg(v: float) -> bytes:
    enc = serialize_dynamic('std_msgs/msg/Float64',
                            msgdefs.definition_for('std_msgs/msg/Float64'))['std_msgs/msg/Float64']
    return enc({'data': v})


def write_stream(path: Path, n: int, **cfg) -> None:
    with BagWriter(path, writer_config(**cfg)) as w:
        h = w.add_topic('/x', 'std_msgs/msg/Float64')
        for i in range(n):
            w.write(h, 10**9 + i * 1_000_000, float_msg(float(i)))


@pytest.fixture
def chunked(tmp_path) -> Path:
    path = tmp_path / 'whole.mcap'
    write_stream(path, 1000, chunk_max_duration=0.1)   # 10 chunks of ~100 messages
    return path


def test_cut_inside_a_chunk_reads_the_whole_chunks_before_it(chunked, tmp_path):
    with McapFile(chunked) as f:
        chunks = f.index.chunks
        assert len(chunks) == 10
        cut = chunks[6].offset + 40   # inside the Chunk record of chunk 6
        expected = sum(1 for c in chunks[:6] for _ in f.chunk_messages(c, None))
    cut_path = tmp_path / 'cut.mcap'
    cut_path.write_bytes(chunked.read_bytes()[:cut])
    with pytest.warns(BagWarning, match=r'cut inside a record .* 6 whole chunks'):
        bag = BagReader(cut_path)
    with bag:
        assert bag.damaged
        assert bag.topic('/x').message_count == expected
        values = [obj.data for _, obj in bag.decoded()]
        arrays = bag.read_arrays('/x')
    assert values == [float(i) for i in range(expected)]
    np.testing.assert_array_equal(arrays['data'], np.arange(expected, dtype=float))
    assert 500 <= expected <= 700


@pytest.mark.parametrize('keep', [8, 40, -9])
def test_cut_at_header_or_in_summary(chunked, tmp_path, keep):
    data = chunked.read_bytes()
    cut_path = tmp_path / 'cut.mcap'
    cut_path.write_bytes(data[:keep])
    with pytest.warns(BagWarning, match='damaged or unfinished'):
        bag = BagReader(cut_path)
    with bag:
        count = bag.message_count
    assert count == (1000 if keep < 0 else 0)


def test_not_mcap_and_missing_paths(tmp_path):
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(b'not an mcap file at all')
    with pytest.raises(BagError, match='not an MCAP file'):
        BagReader(bad)
    with pytest.raises(FileNotFoundError, match='nowhere.mcap'):
        BagReader(tmp_path / 'nowhere.mcap')


def test_unknown_type_is_skipped_with_a_warning(tmp_path):
    path = tmp_path / 'mystery.mcap'
    with BagWriter(path, writer_config()) as w:
        known = w.add_topic('/x', 'std_msgs/msg/Float64')
        unknown = w.add_topic('/mystery', 'fake_pkg/msg/Mystery')
        broken = w.add_topic('/broken', 'fake_pkg/msg/Broken',
                             definition='this is not a message definition\n')
        for i in range(10):
            w.write(known, i, float_msg(float(i)))
            w.write(unknown, i, b'\x00\x01\x00\x00\x01\x02\x03\x04')
            w.write(broken, i, b'\x00\x01\x00\x00\x01\x02\x03\x04')
    with BagReader(path) as bag:
        assert bag.topic('/mystery').schema_encoding == ''
        with pytest.warns(BagWarning) as caught:
            got = [(m.topic, obj.data) for m, obj in bag.decoded()]
        text = ' '.join(str(w.message) for w in caught)
        assert 'fake_pkg/msg/Mystery' in text and 'fake_pkg/msg/Broken' in text
        assert got == [('/x', float(i)) for i in range(10)]
        with pytest.warns(BagWarning, match='/mystery'):
            arrays = bag.read_topics()
        assert sorted(arrays) == ['/x']
        with pytest.raises(UndecodableTopicError, match='/mystery'):
            bag.read_arrays('/mystery')
        assert len(list(bag.messages('/mystery'))) == 10   # raw bytes stay readable


def test_missing_topic_is_named(chunked):
    with pytest.raises(TopicNotFoundError, match=r"topic '/odom' is not in the bag .*/x"):
        read_arrays(chunked, '/odom')
    with BagReader(chunked) as bag:
        with pytest.raises(TopicNotFoundError, match="'/odom'"):
            list(bag.decoded(['/x', '/odom']))
        with pytest.raises(TopicNotFoundError, match="'/imu'"):
            bag.read_topics(['/imu'])


def test_directory_without_metadata_and_killed_split_bag(tmp_path):
    path = tmp_path / 'killed'
    with BagWriter(path, writer_config(chunk_max_duration=0.05, split_max_duration=0.3)) as w:
        h = w.add_topic('/x', 'std_msgs/msg/Float64')
        for i in range(1000):
            w.write(h, 10**9 + i * 1_000_000, float_msg(float(i)))
    files = sorted(path.glob('*.mcap'), key=lambda p: int(p.stem.rsplit('_', 1)[1]))
    assert len(files) == 4
    # A recorder killed in its last file: that file is cut inside a chunk.
    last = files[-1]
    with McapFile(last) as f:
        lost = sum(1 for c in f.index.chunks[-1:] for _ in f.chunk_messages(c, None))
        cut = f.index.chunks[-1].offset + 20
    last.write_bytes(last.read_bytes()[:cut])
    with pytest.warns(BagWarning, match=last.name):
        with BagReader(path) as bag:
            values = bag.read_arrays('/x')['data']
    np.testing.assert_array_equal(values, np.arange(1000 - lost, dtype=float))
    # Without metadata.yaml the files are read in split-index order, with a warning.
    (path / 'metadata.yaml').unlink()
    with pytest.warns(BagWarning, match='no metadata.yaml'):
        with BagReader(path) as bag:
            assert [p.name for p in bag.files] == [p.name for p in files]


def test_metadata_listing_a_missing_file(tmp_path):
    path = tmp_path / 'bag'
    with BagWriter(path, writer_config(split_max_duration=0.2)) as w:
        h = w.add_topic('/x', 'std_msgs/msg/Float64')
        for i in range(500):
            w.write(h, i * 1_000_000, float_msg(float(i)))
    victim = path / 'bag_1.mcap'
    shutil.move(victim, tmp_path / 'elsewhere.mcap')
    with pytest.raises(BagError, match='bag_1.mcap'):
        BagReader(path)
