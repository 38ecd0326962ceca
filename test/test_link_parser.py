"""The streaming parser on hostile input: never raises, counts every bad frame, loses no good one.

Known answers (fixed seeds): random bytes yield no frame; each bit-flipped frame between good
frames is exactly one bad region and never decodes; good frames interleaved with garbage, fed
in random chunk sizes, all come back in order; every byte is either in a good frame, counted as
junk, or still pending.
"""

from flapping_flight.config import load_params
import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from sim_node.link import protocol as p
from sim_node.link.params import load_emulator_params

SIM = load_params('sim')['sim']['command']
SCALE = p.CommandScale.from_bounds(SIM['lower'], SIM['upper'])
LINK = load_emulator_params().link


def _frames(n: int, rng: np.random.Generator) -> list[bytes]:
    """Return n valid frames of the link's message types, robot and bridge mixed."""
    robot, bridge = p.Encoder.for_robot(LINK, SCALE), p.Encoder.for_bridge(LINK, SCALE)
    out = []
    for i in range(n):
        kind = i % 5
        if kind in (0, 1):
            out.append(robot.encode(p.ImuReport(1000 * i, rng.normal(size=3), rng.normal(size=3),
                                                rng.normal(0, 5e-5, 3))))
        elif kind == 2:
            out.append(bridge.encode(p.ActuatorCommand(
                2000 * i, np.array(SIM['lower']) + rng.random(4) * 0.5)))
        elif kind == 3:
            out.append(robot.encode(p.robot_heartbeat(1, True)))
        else:
            out.append(bridge.encode(p.TimeSync(0, i)))
    return out


def _feed_in_chunks(parser: p.StreamParser, data: bytes, rng: np.random.Generator) -> list:
    out, i = [], 0
    while i < len(data):
        n = int(rng.integers(1, 200))
        out += parser.feed(data[i:i + n])
        i += n
    return out


def _accounted(parser: p.StreamParser, good_bytes: int) -> bool:
    st = parser.stats
    return st.bytes_in == good_bytes + st.junk_bytes + parser.pending


def test_random_bytes_never_raise_and_yield_no_frame():
    rng = np.random.default_rng(3)
    parser = p.StreamParser(SCALE)
    data = rng.integers(0, 256, 400_000, dtype=np.uint8).tobytes()
    packets = _feed_in_chunks(parser, data, rng)
    st = parser.stats
    assert packets == [] and st.frames == 0 and st.unhandled == 0
    # About one candidate start (0xFD) per 256 bytes, each rejected and counted: mostly for
    # nonzero incompatibility flags, a few for an unknown message id.
    assert st.bad_frames > 0.8 * data.count(bytes([p.STX]))
    assert st.malformed > st.unknown > 0
    assert _accounted(parser, 0)
    # Random bytes that start with the marker and a known message id: CRC errors.
    heads = bytearray()
    for _ in range(2000):
        body = rng.integers(0, 256, 40, dtype=np.uint8).tobytes()
        heads += bytes([p.STX, 28, 0, 0, 0, 1, 1, 105, 0, 0]) + body
    parser = p.StreamParser(SCALE)
    assert parser.feed(bytes(heads)) == []
    assert parser.stats.crc_errors >= 2000 and _accounted(parser, 0)


def test_every_bit_flipped_frame_is_one_bad_region_and_the_good_ones_survive():
    rng = np.random.default_rng(4)
    frames = _frames(600, rng)
    stream, good, n_bad, good_bytes = bytearray(), [], 0, 0
    for i, frame in enumerate(frames):
        if i % 2 == 0:
            stream += frame
            good.append(frame)
            good_bytes += len(frame)
        else:
            bad = bytearray(frame)
            for bit in rng.choice(8 * len(bad), size=int(rng.integers(1, 4)), replace=False):
                bad[bit // 8] ^= 1 << bit % 8
            stream += bad
            n_bad += 1
    tail = _frames(3, rng)
    stream += b''.join(tail)
    good += tail
    good_bytes += sum(len(f) for f in tail)
    parser = p.StreamParser(SCALE)
    packets = _feed_in_chunks(parser, bytes(stream), rng)
    st = parser.stats
    assert len(packets) == len(good) == st.frames
    assert st.bad_regions == n_bad
    assert st.bad_frames + st.junk_bytes > 0 and st.bad_frames >= 0.5 * n_bad
    assert parser.pending == 0 and _accounted(parser, good_bytes)
    decoded = [p.decode_frame(f, SCALE).record for f in good]
    assert [type(r) for r in decoded] == [type(x.record) for x in packets]
    for want, got in zip(decoded, packets):
        if isinstance(want, p.ImuReport):
            assert want.time_usec == got.record.time_usec
            np.testing.assert_array_equal(want.gyro, got.record.gyro)


def test_good_frames_interleaved_with_garbage_are_all_recovered():
    rng = np.random.default_rng(5)
    frames = _frames(1000, rng)
    stream, n_junk = bytearray(), 0
    for frame in frames:
        if rng.random() < 0.5:
            junk = bytearray(rng.integers(0, 256, int(rng.integers(1, 120)), dtype=np.uint8))
            if rng.random() < 0.3:
                junk[0] = p.STX           # a fake frame start right before the real one
            stream += junk
            n_junk += 1
        stream += frame
    parser = p.StreamParser(SCALE)
    packets = _feed_in_chunks(parser, bytes(stream), rng)
    assert len(packets) == len(frames)
    assert parser.stats.bad_regions == n_junk
    assert _accounted(parser, sum(len(f) for f in frames))
    # Byte by byte gives the same answer.
    one = p.StreamParser(SCALE)
    count = sum(len(one.feed(bytes([b]))) for b in stream)
    assert count == len(frames) and one.stats.bad_regions == n_junk


def test_v1_signed_and_oversized_frames_are_dropped_and_counted():
    v1 = mavlink.MAVLink_heartbeat_message(16, 0, 0, 0, 3, 3).pack(
        mavlink.MAVLink(None, 1, 1), force_mavlink1=True)
    good = p.Encoder.for_robot(LINK, SCALE).encode(p.robot_heartbeat(0, False))
    signed = bytearray(good)
    signed[2] = mavlink.MAVLINK_IFLAG_SIGNED
    oversized = bytearray(good)
    oversized[1] = 200                  # longer than HEARTBEAT can be
    parser = p.StreamParser(SCALE)
    packets = parser.feed(v1 + good + bytes(signed) + good + bytes(oversized) + good)
    st = parser.stats
    assert len(packets) == 3 and st.bad_regions == 3
    assert st.malformed == 2 and st.crc_errors == 0


def test_sequence_gaps_count_lost_frames():
    enc = p.Encoder.for_robot(LINK, SCALE)
    frames = [enc.encode(p.robot_heartbeat(0, False)) for _ in range(600)]
    kept = [f for i, f in enumerate(frames) if i % 10 != 3]
    parser = p.StreamParser(SCALE)
    assert len(parser.feed(b''.join(kept))) == len(kept)
    assert parser.stats.seq_lost == 60
