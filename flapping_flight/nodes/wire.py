"""Hand-written CDR encoders and decoders of the 500 Hz hot-path messages.

Each function is the twin of one `flapping_flight.nodes.convert` function, working on the bytes
rclpy publishes (``Publisher.publish`` accepts them) and a ``raw=True`` subscription delivers,
without building a Python message object: an encoder returns the bytes
``rclpy.serialization.serialize_message`` returns for the convert message, a decoder returns
what the convert function returns on ``deserialize_message(buf, Type)``.

Wire format: XCDR1 as rmw_fastrtps writes it, a 4-byte encapsulation header (00 01 = little
endian CDR, 00 00 = big endian; the two option bytes are ignored) then the fields in order, each
primitive aligned to its size relative to the end of the encapsulation header. So the position
of the doubles after a header depends on the frame_id length. Quaternions travel as (x, y, z,
w); the project's arrays are w-first. A sequence of doubles is aligned to 8 only when it is not
empty. Encoders write zero padding; rclpy's padding bytes are whatever its buffer held before
(uninitialised memory), so two rclpy serializations of one message may differ there, and only
there. rclpy's length is fastrtps's *estimated* size, which aligns every double sequence even
when empty: a JointState (empty effort) or an empty Float64MultiArray comes out 4 or 8 bytes
longer than its fields; the encoders append the same zero tail (decoders never need it: a
message taken from DDS has its real length). Decoders accept any valid
message of the type (any frame_id and label lengths, any JointState names, any number of
Float64MultiArray dims), decode big-endian CDR natively, hand any other encapsulation (XCDR2,
parameter lists) to rclpy's ``deserialize_message`` and the convert function (imported lazily),
and raise ValueError (`convert.MalformedCommand` for commands) on a truncated buffer.

Timings on this machine [us per call], ours vs serialize/deserialize_message + convert, Python
3.11, timeit best of 3 x 5 runs on 2 cores shared with a benchmark (read the ratios):

    imu_raw                 0.5 vs 18.0    imu_sample              1.8 vs 20.8
    fused_imu               0.6 vs 18.7    fused_imu_fields        2.2 vs 22.6
    mag                     0.4 vs 12.0    mag_sample              1.3 vs 14.4
    pose                    0.6 vs 15.8    mocap_sample            2.0 vs 20.5
    odometry                0.9 vs 26.3    odometry_fields         1.9 vs 42.7
    estimate (6x6 cov)      2.2 vs 38.0    estimate_fields         2.9 vs 45.4
    wing_state              0.8 vs 13.4    command_fields          1.1 vs 10.5
    labelled_array (10)     0.6 vs  9.6    clock_ns                0.2 vs  5.0
    command                 0.4 vs  9.4    stamp_ns (odom)         0.2 vs 38.1
    clock                   0.2 vs  5.4

The decoders' time is mostly numpy array and frozen dataclass construction (convert pays it
too); the rclpy path's is message construction and its Python/C conversion.
"""

from __future__ import annotations

import struct
from typing import Any, Callable, Sequence

from flapping_flight.control.inputs import Estimate
from flapping_flight.datatypes import ImuSample, MagSample, MocapSample
from flapping_flight.interfaces import BODY_FRAME, WING_JOINTS, WORLD_FRAME
from flapping_flight.nodes.convert import (ATTITUDE_HEALTH_INDEX, MalformedCommand,
                                           POSITION_HEALTH_INDEX, STAMPED_LABELS, UNHEALTHY)
import numpy as np

__all__ = [
    'array_fields', 'clock', 'clock_ns', 'command', 'command_fields', 'estimate',
    'estimate_fields', 'fused_imu', 'fused_imu_fields', 'imu_raw', 'imu_sample',
    'labelled_array', 'mag', 'mag_sample', 'mocap_sample', 'odometry', 'odometry_fields',
    'pose', 'stamp_ns', 'wing_state',
]

ENCAPSULATION = b'\x00\x01\x00\x00'  # CDR little endian, no options
_NS = 1_000_000_000
_ND = np.ndarray
_S = struct.Struct
_U32 = _S('<I')


def _cdr_string(text: str, offset: int) -> tuple[bytes, int]:
    """Return (length + UTF-8 bytes + NUL, end offset) of a CDR string at a 4-aligned offset."""
    data = text.encode() + b'\x00'
    return _U32.pack(len(data)) + data, offset + 4 + len(data)


def _pad(data: bytes, end: int, alignment: int) -> bytes:
    """Return data followed by the zero padding that brings offset `end` to `alignment`."""
    return data + bytes(-end % alignment)


def _frame(frame_id: str) -> bytes:
    """Return the frame_id string of a header (at offset 8) padded to the next 8 boundary."""
    data, end = _cdr_string(frame_id, 8)
    return _pad(data, end, 8)


_ZEROS36 = bytes(288)
_FRAME_BODY = _frame(BODY_FRAME)    # 'base_link': offsets 8..24
_FRAME_WORLD = _frame(WORLD_FRAME)  # 'world': offsets 8..24
_ODOM_FRAMES, _end = _cdr_string(WORLD_FRAME, 8)
_ODOM_FRAMES = _pad(_ODOM_FRAMES, _end, 4)
_child, _end = _cdr_string(BODY_FRAME, _end + -_end % 4)
_ODOM_FRAMES = _pad(_ODOM_FRAMES + _child, _end, 8)  # offsets 8..40
#: Imu orientation (0, 0, 0, 1) and orientation_covariance (-1, 0, ...) of a raw sample.
_RAW_ORIENTATION = _S('<4d9d').pack(0.0, 0.0, 0.0, 1.0, UNHEALTHY, *[0.0] * 8)

# Encoders: encapsulation, stamp, padded frame(s), then the body.
_BODY_HEAD = f'<4siI{len(_FRAME_BODY)}s'
_WORLD_HEAD = f'<4siI{len(_FRAME_WORLD)}s'
_ODOM_HEAD = f'<4siI{len(_ODOM_FRAMES)}s'
_IMU_RAW = _S(_BODY_HEAD + '104s3d72x3d72x')
_FUSED_IMU = _S(_BODY_HEAD + '4dd64x3d72x3d72x')
_MAG = _S(_BODY_HEAD + '3d72x')
_POSE = _S(_WORLD_HEAD + '7d')
_ODOMETRY = _S(_ODOM_HEAD + '7d288s6d288s')
#: Odometry with the estimate's covariance layout: pose covariance position block (index 0
#: carries the position health flag) and index 21 (attitude flag), twist linear block.
_BLOCK = '3d24x3d24x3d'
_ESTIMATE = _S(f'{_ODOM_HEAD}7d{_BLOCK}48xd112x6d{_BLOCK}168x')
_CLOCK = _S('<4siI')
_ZERO_BLOCK = (0.0,) * 9


def imu_raw(sample: ImuSample) -> bytes:
    """Return the sensor_msgs/Imu bytes of `convert.imu_msg`."""
    ns = int(round(sample.t * 1e9))
    g, a = sample.gyro, sample.accel
    if type(g) is _ND:
        g = g.tolist()
    if type(a) is _ND:
        a = a.tolist()
    return _IMU_RAW.pack(ENCAPSULATION, ns // _NS, ns % _NS, _FRAME_BODY, _RAW_ORIENTATION,
                         g[0], g[1], g[2], a[0], a[1], a[2])


def fused_imu(t: float, quat: Sequence[float], omega: Sequence[float],
              accel: Sequence[float], healthy: bool) -> bytes:
    """Return the imu/data sensor_msgs/Imu bytes of `convert.fused_imu_msg`."""
    ns = int(round(t * 1e9))
    if type(quat) is _ND:
        quat = quat.tolist()
    if type(omega) is _ND:
        omega = omega.tolist()
    if type(accel) is _ND:
        accel = accel.tolist()
    return _FUSED_IMU.pack(ENCAPSULATION, ns // _NS, ns % _NS, _FRAME_BODY,
                           quat[1], quat[2], quat[3], quat[0], 0.0 if healthy else UNHEALTHY,
                           omega[0], omega[1], omega[2], accel[0], accel[1], accel[2])


def mag(sample: MagSample) -> bytes:
    """Return the sensor_msgs/MagneticField bytes of `convert.mag_msg`."""
    ns = int(round(sample.t * 1e9))
    f = sample.field
    if type(f) is _ND:
        f = f.tolist()
    return _MAG.pack(ENCAPSULATION, ns // _NS, ns % _NS, _FRAME_BODY, f[0], f[1], f[2])


def pose(sample: MocapSample) -> bytes:
    """Return the geometry_msgs/PoseStamped bytes of `convert.pose_msg` (t_capture < 0: 0)."""
    ns = int(round(sample.t_capture * 1e9)) if sample.t_capture >= 0 else 0
    p, q = sample.position, sample.quat
    if type(p) is _ND:
        p = p.tolist()
    if type(q) is _ND:
        q = q.tolist()
    return _POSE.pack(ENCAPSULATION, ns // _NS, ns % _NS, _FRAME_WORLD,
                      p[0], p[1], p[2], q[1], q[2], q[3], q[0])


def _covariance_bytes(covariance: Any) -> bytes:
    if covariance is None:
        return _ZEROS36
    return np.asarray(covariance).reshape(36).astype('<f8').tobytes()


def _plain(*vectors: Any) -> list:
    """Return the vectors with numpy arrays as lists (indexing a list is cheaper)."""
    return [v.tolist() if type(v) is _ND else v for v in vectors]


def odometry(t: float, position: Sequence[float], quat: Sequence[float],
             velocity: Sequence[float], omega: Sequence[float],
             pose_covariance: np.ndarray | None = None,
             twist_covariance: np.ndarray | None = None) -> bytes:
    """Return the nav_msgs/Odometry bytes of `convert.odometry_msg`."""
    ns = int(round(t * 1e9))
    p, q, v, w = _plain(position, quat, velocity, omega)
    return _ODOMETRY.pack(ENCAPSULATION, ns // _NS, ns % _NS, _ODOM_FRAMES,
                          p[0], p[1], p[2], q[1], q[2], q[3], q[0],
                          _covariance_bytes(pose_covariance),
                          v[0], v[1], v[2], w[0], w[1], w[2],
                          _covariance_bytes(twist_covariance))


def estimate(est: Estimate, covariance: np.ndarray | None = None) -> bytes:
    """Return the odom nav_msgs/Odometry bytes of `convert.estimate_msg`."""
    if covariance is None:
        pos_block = vel_block = _ZERO_BLOCK
    else:
        cov = np.asarray(covariance, dtype=float)
        if cov.shape != (6, 6):
            return _estimate_general(est, cov)
        r0, r1, r2, r3, r4, r5 = cov.tolist()
        pos_block = (r0[0], r0[1], r0[2], r1[0], r1[1], r1[2], r2[0], r2[1], r2[2])
        vel_block = (r3[3], r3[4], r3[5], r4[3], r4[4], r4[5], r5[3], r5[4], r5[5])
    ns = int(round(est.t * 1e9))
    p, q, v, w = _plain(est.position, est.quat, est.velocity, est.omega)
    return _ESTIMATE.pack(ENCAPSULATION, ns // _NS, ns % _NS, _ODOM_FRAMES,
                          p[0], p[1], p[2], q[1], q[2], q[3], q[0],
                          pos_block[0] if est.position_healthy else UNHEALTHY, *pos_block[1:],
                          0.0 if est.attitude_healthy else UNHEALTHY,
                          v[0], v[1], v[2], w[0], w[1], w[2], *vel_block)


def _estimate_general(est: Estimate, cov: np.ndarray) -> bytes:
    """Return `estimate` bytes for a covariance that is not (6, 6): convert's numpy steps."""
    pose_cov = np.zeros((6, 6))
    twist_cov = np.zeros((6, 6))
    pose_cov[:3, :3] = cov[:3, :3]
    twist_cov[:3, :3] = cov[3:, 3:]
    pose_cov = pose_cov.reshape(36)
    if not est.position_healthy:
        pose_cov[POSITION_HEALTH_INDEX] = UNHEALTHY
    if not est.attitude_healthy:
        pose_cov[ATTITUDE_HEALTH_INDEX] = UNHEALTHY
    return odometry(est.t, est.position, est.quat, est.velocity, est.omega, pose_cov,
                    twist_cov)


def _doubles(values: Any) -> list:
    return values.tolist() if type(values) is _ND else list(values)


# JointState: header with an empty frame_id (offset 8..16), the wing joint names, then the
# position count at offset 92 (wire offsets are relative to the end of the encapsulation).
_JOINT_NAMES = _U32.pack(len(WING_JOINTS))
_end = 20
for _name in WING_JOINTS:
    _data, _stop = _cdr_string(_name, _end)
    _JOINT_NAMES = _pad(_JOINT_NAMES + _data, _stop, 4)
    _end = _stop + -_stop % 4
_WING_PREFIX = _frame('') + _JOINT_NAMES
_WING_NAMES_END = 8 + len(_WING_PREFIX)
_wing_structs: dict[tuple[int, int], struct.Struct] = {}


def _wing_struct(n_pos: int, n_vel: int) -> struct.Struct:
    """Return the Struct of a wing JointState with these sequence lengths (cached)."""
    key = (n_pos, n_vel)
    s = _wing_structs.get(key)
    if s is None:
        fmt, end, est = f'<4siI{len(_WING_PREFIX)}s', _WING_NAMES_END, _WING_NAMES_END
        for n in (n_pos, n_vel, 0):  # effort is empty
            fmt += 'I'
            end += 4
            est += 4 + -(est + 4) % 8 + 8 * n  # fastrtps's estimate always aligns
            if n:
                fmt += f'{-end % 8}x{n}d'
                end += -end % 8 + 8 * n
        s = _S(fmt + f'{est - end}x')
        if len(_wing_structs) < 64:
            _wing_structs[key] = s
    return s


def wing_state(t: float, angles: Sequence[float], rates: Sequence[float]) -> bytes:
    """Return the sensor_msgs/JointState bytes of `convert.wing_state_msg`."""
    ns = int(round(t * 1e9))
    a, r = _doubles(angles), _doubles(rates)
    na, nr = len(a), len(r)
    return _wing_struct(na, nr).pack(ENCAPSULATION, ns // _NS, ns % _NS, _WING_PREFIX,
                                     na, *a, nr, *r, 0)


_array_layouts: dict[Any, tuple[bytes, int]] = {}
_array_structs: dict[tuple[int, int], struct.Struct] = {}


def _array_layout(labels: Sequence[str]) -> tuple[bytes, int]:
    """Return (layout bytes up to the data count, its end offset) of a labelled array."""
    try:
        return _array_layouts[labels]
    except (KeyError, TypeError):
        pass
    data, end = _cdr_string(','.join(labels), 4)
    layout = _pad(_U32.pack(1) + data, end, 4)
    end += -end % 4
    layout += struct.pack('<III', len(labels), len(labels), 0)  # size, stride, data_offset
    result = (layout, end + 12)
    try:
        if len(_array_layouts) < 64:
            _array_layouts[labels] = result
    except TypeError:  # labels is a list
        pass
    return result


def _array_struct(layout_size: int, n: int) -> struct.Struct:
    key = (layout_size, n)
    s = _array_structs.get(key)
    if s is None:
        end = layout_size + 4
        fmt = f'<4s{layout_size}sI'
        if n:
            fmt += f'{-end % 8}x{n}d'
            end += -end % 8 + 8 * n
        else:
            fmt += f'{-end % 8}x'  # fastrtps's estimated size aligns the empty sequence
        s = _S(fmt)
        if len(_array_structs) < 64:
            _array_structs[key] = s
    return s


def labelled_array(values: Sequence[float], labels: Sequence[str]) -> bytes:
    """Return the std_msgs/Float64MultiArray bytes of `convert.labelled_array_msg`."""
    layout, size = _array_layout(labels)
    v = _doubles(values)
    return _array_struct(size, len(v)).pack(ENCAPSULATION, layout, len(v), *v)


_CMD_LAYOUT, _CMD_LAYOUT_SIZE = _array_layout(STAMPED_LABELS)
_COMMAND = _array_struct(_CMD_LAYOUT_SIZE, len(STAMPED_LABELS))


def command(command: Sequence[float], stamp: float) -> bytes:
    """Return the stamped command Float64MultiArray bytes of `convert.command_msg`."""
    c = command[:4]
    if len(c) == 4:
        return _COMMAND.pack(ENCAPSULATION, _CMD_LAYOUT, 5, c[0], c[1], c[2], c[3], stamp)
    return labelled_array(list(c) + [stamp], STAMPED_LABELS)


def clock(t: float) -> bytes:
    """Return the rosgraph_msgs/Clock bytes of ``Clock(clock=convert.to_stamp(t))``."""
    ns = int(round(t * 1e9))
    return _CLOCK.pack(ENCAPSULATION, ns // _NS, ns % _NS)


# Decoders. Each table holds the big-endian and the little-endian Struct: index it with the
# second encapsulation byte once the first one is known to be 0.
def _both(fmt: str) -> tuple[struct.Struct, struct.Struct]:
    return _S('>' + fmt), _S('<' + fmt)


_HEADER = _both('iII')        # stamp sec, nanosec, frame_id length (with its NUL)
_STAMP = _both('iI')
_COUNT = _both('I')
_IMU_SAMPLE = _both('104x3d72x3d72x')
_FUSED_FIELDS = _both('4dd64x3d72x3d72x')
_MAG_FIELD = _both('3d72x')
_POSE_FIELDS = _both('7d')
_ODOM_FIELDS = _both('7d288x6d288x')
_ESTIMATE_FIELDS = _both('7dd160xd112x6d288x')
_COMMAND_DATA = _both('5d')
_TRUNCATED = (struct.error, IndexError)


def _body(buf: Any, e: int) -> tuple[int, int, int]:
    """Return (sec, nanosec, offset of the 8-aligned field after the header) of a message."""
    sec, nsec, n = _HEADER[e].unpack_from(buf, 4)
    return sec, nsec, ((n + 19) & -8) + 4


def _fallback(buf: Any, type_name: str, decode: Callable[..., Any], *args: Any,
              error: type[Exception] = ValueError) -> Any:
    """Decode a buffer of another encapsulation with rclpy and the convert function."""
    from flapping_flight.interfaces import import_type
    from rclpy.serialization import deserialize_message
    try:
        if len(buf) < 4:
            raise ValueError(f'{len(buf)} bytes')
        msg = deserialize_message(bytes(buf), import_type(type_name))
    except Exception as exc:  # rclpy raises its own RMWError
        raise error(f'cannot deserialize {type_name}: {exc}') from exc
    return decode(msg, *args)


def _truncated(type_name: str, buf: Any, exc: Exception) -> ValueError:
    return ValueError(f'truncated or malformed {type_name} ({len(buf)} bytes): {exc}')


def _convert() -> Any:
    from flapping_flight.nodes import convert
    return convert


def imu_sample(buf: Any) -> ImuSample:
    """Return `convert.imu_sample` of a serialized sensor_msgs/Imu."""
    try:
        e = buf[1]
        if buf[0] or e > 1:
            return _fallback(buf, 'sensor_msgs/msg/Imu', _convert().imu_sample)
        sec, nsec, off = _body(buf, e)
        g0, g1, g2, a0, a1, a2 = _IMU_SAMPLE[e].unpack_from(buf, off)
    except _TRUNCATED as exc:
        raise _truncated('sensor_msgs/Imu', buf, exc) from None
    return ImuSample(t=sec + nsec * 1e-9, gyro=np.array((g0, g1, g2)),
                     accel=np.array((a0, a1, a2)))


def fused_imu_fields(buf: Any) -> tuple[float, np.ndarray, ImuSample, bool]:
    """Return `convert.fused_imu_fields` of a serialized imu/data sensor_msgs/Imu."""
    try:
        e = buf[1]
        if buf[0] or e > 1:
            return _fallback(buf, 'sensor_msgs/msg/Imu', _convert().fused_imu_fields)
        sec, nsec, off = _body(buf, e)
        x, y, z, w, c0, g0, g1, g2, a0, a1, a2 = _FUSED_FIELDS[e].unpack_from(buf, off)
    except _TRUNCATED as exc:
        raise _truncated('sensor_msgs/Imu', buf, exc) from None
    t = sec + nsec * 1e-9
    return (t, np.array((w, x, y, z)),
            ImuSample(t=t, gyro=np.array((g0, g1, g2)), accel=np.array((a0, a1, a2))),
            c0 != UNHEALTHY)


def mag_sample(buf: Any) -> MagSample:
    """Return `convert.mag_sample` of a serialized sensor_msgs/MagneticField."""
    try:
        e = buf[1]
        if buf[0] or e > 1:
            return _fallback(buf, 'sensor_msgs/msg/MagneticField', _convert().mag_sample)
        sec, nsec, off = _body(buf, e)
        field = _MAG_FIELD[e].unpack_from(buf, off)
    except _TRUNCATED as exc:
        raise _truncated('sensor_msgs/MagneticField', buf, exc) from None
    return MagSample(t=sec + nsec * 1e-9, field=np.array(field))


def mocap_sample(buf: Any, t_arrival: float) -> MocapSample:
    """Return `convert.mocap_sample` of a serialized geometry_msgs/PoseStamped."""
    try:
        e = buf[1]
        if buf[0] or e > 1:
            return _fallback(buf, 'geometry_msgs/msg/PoseStamped', _convert().mocap_sample,
                             t_arrival)
        sec, nsec, off = _body(buf, e)
        px, py, pz, x, y, z, w = _POSE_FIELDS[e].unpack_from(buf, off)
    except _TRUNCATED as exc:
        raise _truncated('geometry_msgs/PoseStamped', buf, exc) from None
    return MocapSample(t_capture=sec + nsec * 1e-9, t_arrival=t_arrival,
                       position=np.array((px, py, pz)), quat=np.array((w, x, y, z)))


def _odometry_body(buf: Any, e: int) -> tuple[int, int, int]:
    """Return (sec, nanosec, offset of the pose) of an Odometry (after child_frame_id)."""
    sec, nsec, n = _HEADER[e].unpack_from(buf, 4)
    off = (n + 19) & -4  # child_frame_id length, 4-aligned
    n, = _COUNT[e].unpack_from(buf, off)
    return sec, nsec, ((off + n + 7) & -8) + 4


def odometry_fields(buf: Any) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return `convert.odometry_fields` of a serialized nav_msgs/Odometry."""
    try:
        e = buf[1]
        if buf[0] or e > 1:
            return _fallback(buf, 'nav_msgs/msg/Odometry', _convert().odometry_fields)
        sec, nsec, off = _odometry_body(buf, e)
        px, py, pz, x, y, z, w, vx, vy, vz, wx, wy, wz = _ODOM_FIELDS[e].unpack_from(buf, off)
    except _TRUNCATED as exc:
        raise _truncated('nav_msgs/Odometry', buf, exc) from None
    return (sec + nsec * 1e-9, np.array((px, py, pz)), np.array((w, x, y, z)),
            np.array((vx, vy, vz)), np.array((wx, wy, wz)))


def estimate_fields(buf: Any) -> Estimate:
    """Return `convert.estimate_fields` of a serialized odom nav_msgs/Odometry."""
    try:
        e = buf[1]
        if buf[0] or e > 1:
            return _fallback(buf, 'nav_msgs/msg/Odometry', _convert().estimate_fields)
        sec, nsec, off = _odometry_body(buf, e)
        (px, py, pz, x, y, z, w, c0, c21,
         vx, vy, vz, wx, wy, wz) = _ESTIMATE_FIELDS[e].unpack_from(buf, off)
    except _TRUNCATED as exc:
        raise _truncated('nav_msgs/Odometry', buf, exc) from None
    return Estimate(sec + nsec * 1e-9, np.array((px, py, pz)), np.array((vx, vy, vz)),
                    np.array((w, x, y, z)), np.array((wx, wy, wz)),
                    c0 != UNHEALTHY, c21 != UNHEALTHY)


_WRONG_LENGTH = (f'expected {len(STAMPED_LABELS)} values ({",".join(STAMPED_LABELS)}), '
                 'got ')


def _array_scan(buf: Any, e: int) -> tuple[str, int, int]:
    """Return (first dimension's label or '', data count, data offset) of a Float64MultiArray."""
    count = _COUNT[e]
    n, = count.unpack_from(buf, 4)
    off = 8
    label = ''
    for i in range(n):  # each dimension: label, size, stride
        length, = count.unpack_from(buf, off)
        if i == 0 and length > 1:
            label = bytes(buf[off + 4:off + 3 + length]).decode('utf-8')
        off = (off + length + 15) & -4
    n, = count.unpack_from(buf, off + 4)  # after data_offset
    off += 8
    if n:
        off = ((off + 3) & -8) + 4
    if len(buf) < off + 8 * n:
        raise struct.error(f'{n} values need {off + 8 * n} bytes')
    return label, n, off


def command_fields(buf: Any) -> tuple[np.ndarray, float]:
    """Return `convert.command_fields` of a serialized Float64MultiArray (MalformedCommand)."""
    try:
        e = buf[1]
        if buf[0] or e > 1:
            return _fallback(buf, 'std_msgs/msg/Float64MultiArray', _convert().command_fields,
                             error=MalformedCommand)
        _, n, off = _array_scan(buf, e)
        if n != 5:
            raise MalformedCommand(f'{_WRONG_LENGTH}{n}')
        values = _COMMAND_DATA[e].unpack_from(buf, off)
    except (*_TRUNCATED, UnicodeDecodeError) as exc:
        raise MalformedCommand(f'truncated or malformed std_msgs/Float64MultiArray '
                               f'({len(buf)} bytes): {exc}') from None
    a, b, c, d, s = values
    if a * 0.0 + b * 0.0 + c * 0.0 + d * 0.0 + s * 0.0 != 0.0:  # NaN for any NaN or inf
        raise MalformedCommand(f'non-finite value in {list(values)}')
    return np.array(values)[:4], s


def array_fields(buf: Any) -> tuple[str, tuple[float, ...]]:
    """Return (label of the first dimension or '', data) of a serialized Float64MultiArray.

    The labelled telemetry of `convert.labelled_array_msg` (controller/state) reads back as
    its ``','.join(labels)`` and values.
    """
    try:
        e = buf[1]
        if buf[0] or e > 1:
            return _fallback(buf, 'std_msgs/msg/Float64MultiArray', _array_msg_fields)
        label, n, off = _array_scan(buf, e)
        return label, struct.unpack_from(('>' if e == 0 else '<') + f'{n}d', buf, off)
    except (*_TRUNCATED, UnicodeDecodeError) as exc:
        raise _truncated('std_msgs/Float64MultiArray', buf, exc) from None


def _array_msg_fields(msg: Any) -> tuple[str, tuple[float, ...]]:
    dims = msg.layout.dim
    return (dims[0].label if dims else ''), tuple(float(v) for v in msg.data)


def clock_ns(buf: Any) -> int:
    """Return the time [ns] of a serialized rosgraph_msgs/Clock."""
    try:
        e = buf[1]
        if buf[0] or e > 1:
            return _fallback(buf, 'rosgraph_msgs/msg/Clock', _clock_msg_ns)
        sec, nsec = _STAMP[e].unpack_from(buf, 4)
    except _TRUNCATED as exc:
        raise _truncated('rosgraph_msgs/Clock', buf, exc) from None
    return sec * _NS + nsec


def _clock_msg_ns(msg: Any) -> int:
    return msg.clock.sec * _NS + msg.clock.nanosec


def stamp_ns(buf: Any) -> int:
    """Return the header stamp [ns] of any serialized message that starts with a Header.

    Only CDR (either endianness) is read: a buffer of another encapsulation raises ValueError,
    as does one too short to hold the header (stamp and frame_id).
    """
    try:
        e = buf[1]
        if buf[0] or e > 1:
            raise ValueError(f'unsupported CDR encapsulation {bytes(buf[:2]).hex()}')
        sec, nsec, n = _HEADER[e].unpack_from(buf, 4)
        if len(buf) < 16 + n:
            raise struct.error(f'frame_id of {n} bytes')
    except _TRUNCATED as exc:
        raise _truncated('header', buf, exc) from None
    return sec * _NS + nsec


del _end, _child, _data, _stop, _name
