"""The hand-written CDR of `flapping_flight.nodes.wire` against rclpy and `convert`.

Encoders: the bytes must be those ``serialize_message`` gives for the convert message. rclpy
leaves its padding bytes uninitialised (they change from call to call), so the comparison is:
same length, every differing byte is zero on our side, and rclpy reads our bytes back as a
message equal, bit for bit, to the convert message. A wrong non-padding byte changes a field
rclpy reads, so the check is exact everywhere but in the padding.

Decoders: on any valid message (rclpy-built with odd frame_id lengths, other joint names, extra
array dimensions; big-endian and XCDR2 buffers written by the small CDR writer below) they must
return what convert returns on ``deserialize_message``, down to the types and the bits.
"""

from dataclasses import fields, is_dataclass
import math
import random
import struct
import subprocess
import sys

from flapping_flight.control.inputs import Estimate
from flapping_flight.datatypes import ImuSample, MagSample, MocapSample
from flapping_flight.interfaces import import_type
from flapping_flight.nodes import convert, wire
import numpy as np
import pytest

pytestmark = pytest.mark.ros   # messages are built and serialized with rclpy's types

N = 150
SPECIAL = (math.nan, -math.nan, math.inf, -math.inf, -0.0, 0.0, 5e-324, 1e-300, -1e300)
NEG_NAN = struct.unpack('<d', struct.pack('<Q', 0xfff8_0000_0000_0001))[0]
IMU = 'sensor_msgs/msg/Imu'
MAG = 'sensor_msgs/msg/MagneticField'
POSE = 'geometry_msgs/msg/PoseStamped'
ODOM = 'nav_msgs/msg/Odometry'
ARRAY = 'std_msgs/msg/Float64MultiArray'
CLOCK = 'rosgraph_msgs/msg/Clock'
JOINTS = 'sensor_msgs/msg/JointState'


def _serialize(msg) -> bytes:
    from rclpy.serialization import serialize_message
    return serialize_message(msg)


def _deserialize(buf: bytes, type_name: str):
    from rclpy.serialization import deserialize_message
    return deserialize_message(buf, import_type(type_name))


def _bits_equal(a, b) -> bool:
    """Return whether two values are equal, floats and arrays bit for bit, types included."""
    if is_dataclass(a):
        return type(a) is type(b) and all(
            _bits_equal(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and a.tobytes() == b.tobytes())
    if isinstance(a, (tuple, list)):
        return (type(a) is type(b) and len(a) == len(b)
                and all(_bits_equal(x, y) for x, y in zip(a, b)))
    if isinstance(a, float):
        return type(b) is float and struct.pack('<d', a) == struct.pack('<d', b)
    return type(a) is type(b) and a == b


def _msg_equal(a, b) -> bool:
    """Return whether two ROS messages hold the same fields, floats bit for bit."""
    if hasattr(a, 'get_fields_and_field_types'):
        return type(a) is type(b) and all(
            _msg_equal(getattr(a, name), getattr(b, name))
            for name in a.get_fields_and_field_types())
    if isinstance(a, str):
        return a == b
    try:
        items_a, items_b = list(a), list(b)
    except TypeError:
        pass
    else:
        return len(items_a) == len(items_b) and all(
            _msg_equal(x, y) for x, y in zip(items_a, items_b))
    if isinstance(a, float):
        return struct.pack('<d', a) == struct.pack('<d', float(b))
    return a == b


def _assert_same_wire(ours: bytes, msg) -> None:
    theirs = _serialize(msg)
    assert isinstance(ours, bytes)
    assert len(ours) == len(theirs), (len(ours), len(theirs))
    assert ours[:4] == b'\x00\x01\x00\x00'
    diffs = [i for i, (x, y) in enumerate(zip(ours, theirs)) if x != y]
    assert all(ours[i] == 0 for i in diffs), f'non-zero bytes differ at {diffs}'
    back = _deserialize(ours, msg.__class__.__module__.split('.')[0] + '/msg/'
                        + msg.__class__.__name__)
    assert _msg_equal(back, msg), (back, msg)


def test_same_wire_can_fail():
    msg = convert.mag_msg(MagSample(1.0, np.array([1.0, 2.0, 3.0])))
    good = wire.mag(MagSample(1.0, np.array([1.0, 2.0, 3.0])))
    _assert_same_wire(good, msg)
    for bad in (wire.mag(MagSample(1.0, np.array([1.0, 2.0, 3.5]))),
                wire.mag(MagSample(1.000000001, np.array([1.0, 2.0, 3.0]))),
                good + b'\x00', good[:-1], good[:26] + b'\x01' + good[27:]):
        with pytest.raises(AssertionError):
            _assert_same_wire(bad, msg)


# Random inputs ---------------------------------------------------------------------------------

def _time(rng: random.Random) -> float:
    kind = rng.randrange(6)
    if kind == 0:
        return rng.uniform(-5.0, 5.0)
    if kind == 1:
        return rng.randrange(-1000, 100_000) * 0.002
    if kind == 2:  # half-nanosecond ties and their neighbours
        return (rng.randrange(-10**10, 10**10) + 0.5) * 1e-9 + rng.choice((0.0, 1e-18, -1e-18))
    if kind == 3:
        return rng.uniform(-2e-9, 2e-9)
    if kind == 4:
        return rng.uniform(0.0, 2e9)
    return float(rng.randrange(-5, 5))


def _value(rng: random.Random) -> float:
    if rng.random() < 0.1:
        return rng.choice(SPECIAL + (NEG_NAN,))
    return rng.gauss(0.0, 10.0 ** rng.randrange(-3, 4))


def _vector(rng: random.Random, n: int):
    values = [_value(rng) for _ in range(n)]
    kind = rng.randrange(4)
    if kind == 0:
        return values
    if kind == 1:
        return tuple(values)
    if kind == 2:
        return np.array(values)
    with np.errstate(over='ignore'):  # large values become inf, as convert's float() keeps
        return np.array(values, dtype=np.float32)


def _finite_vector(rng: random.Random, n: int) -> np.ndarray:
    return np.array([rng.gauss(0.0, 3.0) for _ in range(n)])


# Encoders --------------------------------------------------------------------------------------

def test_imu_raw_is_the_convert_message():
    rng = random.Random(1)
    for _ in range(N):
        sample = ImuSample(_time(rng), _vector(rng, 3), _vector(rng, 3))
        _assert_same_wire(wire.imu_raw(sample), convert.imu_msg(sample))


def test_fused_imu_is_the_convert_message():
    rng = random.Random(2)
    for i in range(N):
        accel = [math.nan] * 3 if i % 5 == 0 else _vector(rng, 3)
        args = (_time(rng), _vector(rng, 4), _vector(rng, 3), accel,
                rng.choice((True, False, 0, 1, np.True_, np.False_)))
        _assert_same_wire(wire.fused_imu(*args), convert.fused_imu_msg(*args))


def test_mag_is_the_convert_message():
    rng = random.Random(3)
    for _ in range(N):
        sample = MagSample(_time(rng), _vector(rng, 3))
        _assert_same_wire(wire.mag(sample), convert.mag_msg(sample))


def test_pose_is_the_convert_message_stamped_zero_before_zero():
    rng = random.Random(4)
    for i in range(N):
        t = rng.choice((math.nan, -1e-12, -3.0)) if i % 7 == 0 else _time(rng)
        sample = MocapSample(t, rng.uniform(0, 5), _vector(rng, 3), _vector(rng, 4))
        ours = wire.pose(sample)
        _assert_same_wire(ours, convert.pose_msg(sample))
        if not t >= 0:
            assert wire.stamp_ns(ours) == 0


def _covariance(rng: random.Random):
    kind = rng.randrange(5)
    if kind == 0:
        return None
    if kind == 1:
        return np.array([_value(rng) for _ in range(36)]).reshape(6, 6)
    if kind == 2:
        return [_value(rng) for _ in range(36)]
    if kind == 3:
        return np.arange(36, dtype=np.int64).reshape(6, 6) - 17
    with np.errstate(over='ignore'):
        return np.array([_value(rng) for _ in range(36)], dtype=np.float32)


def test_odometry_is_the_convert_message():
    rng = random.Random(5)
    for _ in range(N):
        args = (_time(rng), _vector(rng, 3), _vector(rng, 4), _vector(rng, 3), _vector(rng, 3))
        covs = (_covariance(rng), _covariance(rng))
        _assert_same_wire(wire.odometry(*args), convert.odometry_msg(*args))
        _assert_same_wire(wire.odometry(*args, *covs), convert.odometry_msg(*args, *covs))
        _assert_same_wire(wire.odometry(*args, twist_covariance=covs[1]),
                          convert.odometry_msg(*args, twist_covariance=covs[1]))


def test_estimate_is_the_convert_message():
    rng = random.Random(6)
    for i in range(N):
        est = Estimate(_time(rng), _vector(rng, 3), _vector(rng, 3), _vector(rng, 4),
                       _vector(rng, 3), rng.random() < 0.7, rng.random() < 0.7)
        kind = i % 5
        cov = (None if kind == 0 else
               [[_value(rng) for _ in range(6)] for _ in range(6)] if kind == 1 else
               np.eye(4) * _value(rng) if kind == 2 else      # broadcast by convert's numpy
               np.array([_value(rng) for _ in range(36)]).reshape(6, 6))
        ours = wire.estimate(est, cov)
        _assert_same_wire(ours, convert.estimate_msg(est, cov))
        _assert_same_wire(wire.estimate(est), convert.estimate_msg(est))
        assert _bits_equal(wire.estimate_fields(ours),
                           convert.estimate_fields(_deserialize(ours, ODOM)))


def test_wing_state_is_the_convert_message_for_any_lengths():
    rng = random.Random(7)
    for i in range(N):
        n_a, n_r = (4, 4) if i % 3 == 0 else (rng.randrange(7), rng.randrange(7))
        args = (_time(rng), _vector(rng, n_a), _vector(rng, n_r))
        _assert_same_wire(wire.wing_state(*args), convert.wing_state_msg(*args))


def _labels(rng: random.Random) -> list[str]:
    alphabet = 'abcxyz_0é,'
    return [''.join(rng.choice(alphabet) for _ in range(rng.randrange(6)))
            for _ in range(rng.randrange(7))]


def test_labelled_array_is_the_convert_message():
    rng = random.Random(8)
    for i in range(N):
        labels = convert.STAMPED_LABELS if i % 4 == 0 else _labels(rng)
        if i % 2:
            labels = tuple(labels)
        values = _vector(rng, rng.randrange(8))
        _assert_same_wire(wire.labelled_array(values, labels),
                          convert.labelled_array_msg(values, labels))


def test_command_is_the_convert_message():
    rng = random.Random(9)
    for i in range(N):
        cmd = _vector(rng, rng.choice((4, 4, 4, 2, 6, 0)))
        stamp = _time(rng)
        _assert_same_wire(wire.command(cmd, stamp), convert.command_msg(cmd, stamp))


def test_clock_is_the_convert_stamp():
    from rosgraph_msgs.msg import Clock
    rng = random.Random(10)
    for _ in range(N):
        t = _time(rng)
        ours = wire.clock(t)
        _assert_same_wire(ours, Clock(clock=convert.to_stamp(t)))
        stamp = convert.to_stamp(t)
        assert wire.clock_ns(ours) == stamp.sec * 1_000_000_000 + stamp.nanosec


def test_encoders_reject_a_nan_time_like_convert():
    for encode in (lambda t: wire.clock(t), lambda t: wire.mag(MagSample(t, np.zeros(3)))):
        with pytest.raises(ValueError):
            encode(math.nan)
    with pytest.raises(ValueError):
        convert.to_stamp(math.nan)


# Decoders --------------------------------------------------------------------------------------

def _frame_id(rng: random.Random) -> str:
    return ''.join(rng.choice('abcdefgh/_') for _ in range(rng.randrange(10)))


def _stamp(rng: random.Random):
    from builtin_interfaces.msg import Time
    return Time(sec=rng.randrange(-2**31, 2**31), nanosec=rng.randrange(2**32)) \
        if rng.random() < 0.2 else convert.to_stamp(_time(rng))


def _header(rng: random.Random):
    from std_msgs.msg import Header
    return Header(stamp=_stamp(rng), frame_id=_frame_id(rng))


def _floats(rng: random.Random, n: int) -> list[float]:
    return [_value(rng) for _ in range(n)]


def _random_imu(rng: random.Random):
    from sensor_msgs.msg import Imu
    msg = Imu(header=_header(rng))
    o = msg.orientation
    o.x, o.y, o.z, o.w = _floats(rng, 4)
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = _floats(rng, 3)
    a = msg.linear_acceleration
    a.x, a.y, a.z = _floats(rng, 3)
    msg.orientation_covariance = _floats(rng, 9)
    msg.angular_velocity_covariance = _floats(rng, 9)
    msg.linear_acceleration_covariance = _floats(rng, 9)
    if rng.random() < 0.3:
        msg.orientation_covariance[0] = convert.UNHEALTHY
    return msg


def _random_mag(rng: random.Random):
    from sensor_msgs.msg import MagneticField
    msg = MagneticField(header=_header(rng))
    f = msg.magnetic_field
    f.x, f.y, f.z = _floats(rng, 3)
    msg.magnetic_field_covariance = _floats(rng, 9)
    return msg


def _random_pose(rng: random.Random):
    from geometry_msgs.msg import PoseStamped
    msg = PoseStamped(header=_header(rng))
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = _floats(rng, 7)
    return msg


def _random_odometry(rng: random.Random):
    from nav_msgs.msg import Odometry
    msg = Odometry(header=_header(rng), child_frame_id=_frame_id(rng))
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = _floats(rng, 7)
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    lin.x, lin.y, lin.z, ang.x, ang.y, ang.z = _floats(rng, 6)
    msg.pose.covariance = _floats(rng, 36)
    msg.twist.covariance = _floats(rng, 36)
    for index in (convert.POSITION_HEALTH_INDEX, convert.ATTITUDE_HEALTH_INDEX):
        if rng.random() < 0.3:
            msg.pose.covariance[index] = convert.UNHEALTHY
    return msg


def _random_array(rng: random.Random, n: int | None = None):
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=''.join(_labels(rng)), size=rng.randrange(9),
                                          stride=rng.randrange(2**32))
                      for _ in range(rng.choice((0, 1, 1, 2, 3)))]
    msg.layout.data_offset = rng.randrange(2**32)
    n = rng.choice((5, 5, 5, 0, 4, 6)) if n is None else n
    msg.data = [rng.gauss(0.0, 5.0) for _ in range(n)]
    if rng.random() < 0.2 and n:
        msg.data[rng.randrange(n)] = rng.choice((math.nan, math.inf, -math.inf, NEG_NAN))
    return msg


def _random_clock(rng: random.Random):
    from rosgraph_msgs.msg import Clock
    return Clock(clock=_stamp(rng))


def _random_joints(rng: random.Random):
    from sensor_msgs.msg import JointState
    return JointState(header=_header(rng), name=_labels(rng),
                      position=_floats(rng, rng.randrange(4)),
                      velocity=_floats(rng, rng.randrange(4)))


def _stamp_of(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _outcome(decode, *args):
    """Return ('ok', value) or ('raised', exception type, message) of a decoder call."""
    try:
        return ('ok', decode(*args))
    except ValueError as exc:
        return ('raised', type(exc), str(exc))


# (type, random message builder, wire decoder, convert decoder, extra args)
DECODERS = {
    'imu_sample': (IMU, _random_imu, wire.imu_sample, convert.imu_sample, ()),
    'fused_imu_fields': (IMU, _random_imu, wire.fused_imu_fields, convert.fused_imu_fields, ()),
    'mag_sample': (MAG, _random_mag, wire.mag_sample, convert.mag_sample, ()),
    'mocap_sample': (POSE, _random_pose, wire.mocap_sample, convert.mocap_sample, (0.125,)),
    'odometry_fields': (ODOM, _random_odometry, wire.odometry_fields, convert.odometry_fields,
                        ()),
    'estimate_fields': (ODOM, _random_odometry, wire.estimate_fields, convert.estimate_fields,
                        ()),
    'command_fields': (ARRAY, _random_array, wire.command_fields, convert.command_fields, ()),
    'clock_ns': (CLOCK, _random_clock, wire.clock_ns,
                 lambda m: m.clock.sec * 1_000_000_000 + m.clock.nanosec, ()),
}


def _check_decoder(name: str, buf: bytes) -> tuple:
    type_name, _, decode, reference, extra = DECODERS[name]
    ours = _outcome(decode, buf, *extra)
    theirs = _outcome(reference, _deserialize(buf, type_name), *extra)
    assert _bits_equal(ours, theirs), (name, ours, theirs)
    return ours


@pytest.mark.parametrize('name', sorted(DECODERS))
def test_decoder_matches_convert_on_any_message(name):
    _, build, _, _, _ = DECODERS[name]
    rng = random.Random(name)
    outcomes = set()
    for _ in range(N):
        outcomes.add(_check_decoder(name, _serialize(build(rng)))[0])
    assert 'ok' in outcomes
    if name == 'command_fields':
        assert 'raised' in outcomes


def test_decoders_read_our_encoders():
    rng = random.Random(11)
    for _ in range(20):
        t = _time(rng)
        _check_decoder('imu_sample', wire.imu_raw(ImuSample(t, _vector(rng, 3),
                                                            _vector(rng, 3))))
        _check_decoder('fused_imu_fields', wire.fused_imu(t, _vector(rng, 4), _vector(rng, 3),
                                                          [math.nan] * 3, rng.random() < 0.5))
        _check_decoder('mag_sample', wire.mag(MagSample(t, _vector(rng, 3))))
        _check_decoder('mocap_sample', wire.pose(MocapSample(t, 0.0, _vector(rng, 3),
                                                             _vector(rng, 4))))
        est = Estimate(t, _vector(rng, 3), _vector(rng, 3), _vector(rng, 4), _vector(rng, 3),
                       rng.random() < 0.5, rng.random() < 0.5)
        _check_decoder('estimate_fields', wire.estimate(est, np.eye(6)))
        _check_decoder('odometry_fields', wire.estimate(est))
        _check_decoder('command_fields', wire.command(_vector(rng, 4), t))
        _check_decoder('clock_ns', wire.clock(t))


def test_decoders_see_the_health_flags():
    state = (1.0, [0.0] * 3, [0.0] * 3, [1.0, 0.0, 0.0, 0.0], [0.0] * 3)
    for flags in ((False, True), (True, False), (False, False), (True, True)):
        for cov in (None, np.eye(6)):
            got = wire.estimate_fields(wire.estimate(Estimate(*state, *flags), cov))
            assert (got.position_healthy, got.attitude_healthy) == flags
    for healthy in (True, False):
        buf = wire.fused_imu(0.5, [1.0, 0, 0, 0], [0.0] * 3, [math.nan] * 3, healthy)
        assert wire.fused_imu_fields(buf)[3] is healthy
        assert np.isnan(wire.fused_imu_fields(buf)[2].accel).all()


def test_command_fields_raises_convert_malformed_command():
    from std_msgs.msg import Float64MultiArray
    for data in ([1.0] * 4, [1.0] * 6, [], [1.0, 2.0, math.nan, 4.0, 5.0],
                 [1.0, 2.0, 3.0, 4.0, math.inf], [-math.inf, 1e308, 1e308, 1e308, 1e308]):
        buf = _serialize(Float64MultiArray(data=data))
        with pytest.raises(convert.MalformedCommand) as ours:
            wire.command_fields(buf)
        with pytest.raises(convert.MalformedCommand) as theirs:
            convert.command_fields(_deserialize(buf, ARRAY))
        assert str(ours.value) == str(theirs.value)
    # huge but finite values must pass (their sum overflows)
    values, stamp = wire.command_fields(wire.command([1e308] * 4, 1e308))
    assert values.tolist() == [1e308] * 4 and stamp == 1e308


def test_array_fields_reads_labels_and_data_of_any_array():
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    rng = random.Random(5)
    for i in range(N):
        labels = ['x' * rng.randint(0, 9) for _ in range(rng.randint(0, 3))]
        data = [rng.uniform(-1e3, 1e3) for _ in range(rng.randint(0, 12))]
        msg = Float64MultiArray(data=data)
        msg.layout.dim = [MultiArrayDimension(label=lb, size=i, stride=2 * i) for lb in labels]
        msg.layout.data_offset = i
        buf = _serialize(msg)
        assert wire.array_fields(buf) == ((labels[0] if labels else ''), tuple(data))
    telemetry = wire.labelled_array([1.0, -2.5, 3.0], ['t', 'mode', 'ref_x'])
    assert wire.array_fields(telemetry) == ('t,mode,ref_x', (1.0, -2.5, 3.0))
    for k in range(len(telemetry) - 4):
        with pytest.raises(ValueError):
            wire.array_fields(telemetry[:k])


def test_stamp_ns_reads_any_header():
    rng = random.Random(12)
    builders = (_random_imu, _random_mag, _random_pose, _random_odometry, _random_joints)
    for i in range(N):
        msg = builders[i % len(builders)](rng)
        assert wire.stamp_ns(_serialize(msg)) == _stamp_of(msg)
    assert wire.stamp_ns(wire.wing_state(1.5, [1.0], [])) == 1_500_000_000


SAMPLES = {
    'imu_sample': lambda: wire.imu_raw(ImuSample(1.0, np.ones(3), np.ones(3))),
    'fused_imu_fields': lambda: wire.fused_imu(1.0, [1.0, 0, 0, 0], [0] * 3, [0] * 3, True),
    'mag_sample': lambda: wire.mag(MagSample(1.0, np.ones(3))),
    'mocap_sample': lambda: wire.pose(MocapSample(1.0, 1.0, np.ones(3), np.ones(4))),
    'odometry_fields': lambda: wire.odometry(1.0, [0] * 3, [1, 0, 0, 0], [0] * 3, [0] * 3),
    'estimate_fields': lambda: wire.estimate(Estimate(1.0, [0] * 3, [0] * 3, [1, 0, 0, 0],
                                                      [0] * 3)),
    'command_fields': lambda: wire.command([1.0, 2.0, 3.0, 4.0], 5.0),
    'clock_ns': lambda: wire.clock(1.0),
}


@pytest.mark.parametrize('name', sorted(SAMPLES))
def test_truncated_buffers_raise(name):
    type_name, _, decode, _, extra = DECODERS[name]
    error = convert.MalformedCommand if name == 'command_fields' else ValueError
    buf = SAMPLES[name]()
    decode(buf, *extra)
    for k in range(len(buf)):
        with pytest.raises(error):
            decode(buf[:k], *extra)
        if k >= 4:  # the premise: rclpy cannot read it either
            with pytest.raises(Exception):
                _deserialize(buf[:k], type_name)
    decode(buf + b'\x00' * 8, *extra)  # trailing bytes are not an error


def test_stamp_ns_of_a_truncated_header_raises():
    buf = wire.mag(MagSample(1.0, np.ones(3)))
    assert wire.stamp_ns(buf[:26]) == 1_000_000_000  # the header: stamp and 'base_link'
    for k in range(26):
        with pytest.raises(ValueError):
            wire.stamp_ns(buf[:k])
    with pytest.raises(ValueError):
        wire.stamp_ns(b'\x00\x07' + buf[2:])


# Other encapsulations, written by a small CDR writer driven by the message introspection ------

class _Cdr:
    """Write a ROS message as CDR: big or little endian, 8-byte alignment (XCDR1) or 4 (XCDR2)."""

    def __init__(self, order: str, max_align: int = 8):
        self.order, self.max_align = order, max_align
        kind = (0 if order == '>' else 1) + (0 if max_align == 8 else 6)
        self.buf = bytearray(bytes((0, kind, 0, 0)))

    def _prim(self, fmt: str, value) -> None:
        size = struct.calcsize(fmt)
        self.buf += bytes(-(len(self.buf) - 4) % min(size, self.max_align))
        self.buf += struct.pack(self.order + fmt, value)

    def value(self, typ, value) -> None:
        from rosidl_parser.definition import (AbstractNestedType, AbstractString, Array,
                                              BasicType, NamespacedType)
        if isinstance(typ, BasicType):
            self._prim({'double': 'd', 'float': 'f', 'int32': 'i', 'uint32': 'I',
                        'uint8': 'B', 'int8': 'b'}[typ.typename], value)
        elif isinstance(typ, AbstractString):
            data = value.encode() + b'\x00'
            self._prim('I', len(data))
            self.buf += data
        elif isinstance(typ, NamespacedType):
            self.message(value)
        elif isinstance(typ, AbstractNestedType):
            if not isinstance(typ, Array):
                self._prim('I', len(value))
            for item in value:
                self.value(typ.value_type, item)
        else:
            raise TypeError(typ)

    def message(self, msg) -> bytes:
        for typ, name in zip(msg.SLOT_TYPES, msg.get_fields_and_field_types()):
            self.value(typ, getattr(msg, name))
        return bytes(self.buf)


def test_the_cdr_writer_writes_what_rclpy_writes():
    rng = random.Random(13)
    for name in sorted(DECODERS):
        msg = DECODERS[name][1](rng)
        ours, theirs = _Cdr('<').message(msg), _serialize(msg)
        assert len(theirs) - 8 <= len(ours) <= len(theirs)  # rclpy: estimated size
        assert all(x == y or x == 0 for x, y in zip(ours, theirs)), name
        assert _msg_equal(_deserialize(ours, DECODERS[name][0]), msg)


@pytest.mark.parametrize('order, max_align', [('>', 8), ('>', 4), ('<', 4)])
def test_decoders_read_other_encapsulations(order, max_align):
    rng = random.Random(f'{order}{max_align}')
    for name in sorted(DECODERS):
        _, build, decode, _, extra = DECODERS[name]
        for _ in range(30):
            msg = build(rng)
            buf = _Cdr(order, max_align).message(msg)
            assert _msg_equal(_deserialize(buf, DECODERS[name][0]), msg)  # rclpy reads it
            outcome = _check_decoder(name, buf)
            assert _bits_equal(outcome, _outcome(decode, _serialize(msg), *extra))
        if order == '>' and max_align == 8:
            msg = build(rng)
            buf = _Cdr(order).message(msg)
            error = convert.MalformedCommand if name == 'command_fields' else ValueError
            for k in range(len(buf)):
                with pytest.raises(error):
                    decode(buf[:k], *extra)
        else:  # the rclpy fallback turns its errors into ValueError
            with pytest.raises(ValueError):
                decode(_Cdr(order, max_align).message(build(rng))[:6], *extra)


def test_stamp_ns_reads_big_endian():
    rng = random.Random(14)
    for _ in range(20):
        msg = _random_odometry(rng)
        assert wire.stamp_ns(_Cdr('>').message(msg)) == _stamp_of(msg)


def test_wire_imports_no_ros_packages():
    probe = ('import sys, flapping_flight.nodes.wire; '
             'print(sorted(m for m in sys.modules if m.split(".")[0] == "rclpy" '
             'or m.endswith(".msg") or m.endswith("_msgs")))')
    out = subprocess.run([sys.executable, '-c', probe], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert out.strip() == '[]'
