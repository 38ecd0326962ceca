"""The robot link protocol: MAVLink 2 (common dialect) frames to and from typed records.

This module owns the message mapping between `hardware_bridge_node` and the robot's
microcontroller (or the robot emulator) and the scale of every field on the wire. It is pure:
it imports no rclpy, reads no files and looks at no clock; stamps are passed in. It encodes
with `pymavlink.dialects.v20.common` message objects and frames and checks bytes itself, so a
corrupt frame never swallows the valid frame after it.

Message mapping
---------------
Frames are MAVLink 2, unsigned. MAVLink 1 frames, signed frames and frames with unknown
incompatibility flags are dropped and counted. Vectors are in the project's body frame B
(x ventral, y left, z up; `flapping_flight.geometry`), **not** MAVLink's FRD: the firmware
rotates its sensor axes into B. Floats on the wire are IEEE float32, so a value ``v`` arrives
within ``2**-24 * |v|`` (the quantisation the tests check); stamps are exact integers.

============================  ======  ==========  =========================================
message (id)                  dir     rate        field: meaning [unit on the wire] -> record
============================  ======  ==========  =========================================
HIGHRES_IMU (105)             up      1 kHz       time_usec: robot clock at the sample [us]
                                                  xacc..zacc: specific force in B, gravity
                                                  included, +9.81 on z at rest [m/s^2]
                                                  xgyro..zgyro: body rates in B [rad/s]
                                                  xmag..zmag: field in B [gauss] -> T (x 1e-4)
                                                  fields_updated: bits 0-2 accel, 3-5 gyro,
                                                  6-8 mag; a triplet is used only when all
                                                  three of its bits are set, a partial triplet
                                                  makes the frame invalid; pressures,
                                                  temperature: 0, bits clear; id: 0
SET_ACTUATOR_CONTROL_TARGET   down    500 Hz      time_usec: the bridge's command stamp
(139)                                             (bridge monotonic clock) [us]
                                                  group_mlx: 0 (anything else is invalid)
                                                  target_system/component: the robot
                                                  controls[0..3]: the 4 wingbeat channels
                                                  scaled to [-1, 1] (table below); |c| > 1
                                                  or NaN is invalid; controls[4..7]: 0
ACTUATOR_CONTROL_TARGET       up      <= 1 per    time_usec: the echoed command's time_usec
(140), the command echo               echo_period (bridge clock) [us]; round-trip time =
                                                  bridge now - time_usec
                                                  group_mlx: 0
                                                  controls[0..3]: the command the motors
                                                  apply now, same scale (motors off = all
                                                  channels 0, i.e. [-1, 0, 0, 0])
                                                  controls[4]: 1.0 motors on, 0.0 off
HEARTBEAT (0)                 both    1/heartbeat robot: type MAV_TYPE_FLAPPING_WING,
                                      _period     autopilot GENERIC, base_mode
                                                  CUSTOM_MODE_ENABLED | SAFETY_ARMED when
                                                  armed, custom_mode = `FirmwareState`
                                                  (0 disarmed, 1 armed, 2 failsafe),
                                                  system_status STANDBY / ACTIVE / CRITICAL
                                                  bridge: type ONBOARD_CONTROLLER, autopilot
                                                  INVALID, base_mode 0, status ACTIVE
COMMAND_LONG (76)             down    on demand   command MAV_CMD_COMPONENT_ARM_DISARM
                                                  (400); param1 1 arm, 0 disarm (other
                                                  values invalid); other commands are
                                                  answered MAV_RESULT_UNSUPPORTED
COMMAND_ACK (77)              up      per         command 400; result ACCEPTED, or
                                      COMMAND_    TEMPORARILY_REJECTED (arming without a
                                      LONG        fresh command stream); target: the bridge
TIMESYNC (111)                both    on demand   request: tc1 0, ts1 sender clock [ns];
                                                  reply: tc1 responder clock [ns], ts1 the
                                                  request's ts1 (round trip and clock offset)
============================  ======  ==========  =========================================

Command scale (`CommandScale`): ``controls[i] = (x_i - c_i) / h_i`` with
``c = (lower + upper) / 2`` and ``h = (upper - lower) / 2`` of params/sim.yaml
``sim.command``, so the command box maps exactly onto [-1, 1]; the encoder clamps to that box.
With the current bounds: u_z c = 9 V, h = 9 V; delta_v c = 0 V, h = 3 V; v_0 c = 0 V,
h = 3.5 V; delta_sigma c = 0, h = 0.15. A channel arrives within ``h_i * 2**-24``.

Bandwidth: HIGHRES_IMU is a 74-byte frame, 74 kB/s at 1 kHz; with the 100 Hz echo and the
heartbeat the uplink needs about 78 kB/s, 85 % of a 921600-baud 8N1 line: use >= 921600 baud
(2 Mbaud leaves margin). The downlink is 55 B x 500 Hz = 28 kB/s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import struct
from typing import Union

from flapping_flight.config import spec
from flapping_flight.datatypes import FloatArray, ImuSample, MagSample, SensorBatch
import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink

#: Definition of the gauss (CGS): 1 G = 1e-4 T. MAVLink carries magnetic fields in gauss.
TESLA_PER_GAUSS = 1.0e-4
#: Worst-case relative quantisation of a float32 field (round to nearest).
FLOAT32_QUANTUM = 2.0 ** -24

STX = mavlink.PROTOCOL_MARKER_V2
HEADER_LEN = 10
CRC_LEN = 2
MAX_FRAME_LEN = HEADER_LEN + 255 + CRC_LEN

ACCEL_BITS = (mavlink.HIGHRES_IMU_UPDATED_XACC | mavlink.HIGHRES_IMU_UPDATED_YACC
              | mavlink.HIGHRES_IMU_UPDATED_ZACC)
GYRO_BITS = (mavlink.HIGHRES_IMU_UPDATED_XGYRO | mavlink.HIGHRES_IMU_UPDATED_YGYRO
             | mavlink.HIGHRES_IMU_UPDATED_ZGYRO)
MAG_BITS = (mavlink.HIGHRES_IMU_UPDATED_XMAG | mavlink.HIGHRES_IMU_UPDATED_YMAG
            | mavlink.HIGHRES_IMU_UPDATED_ZMAG)

N_CHANNELS = 4
N_CONTROLS = 8
#: ACTUATOR_CONTROL_TARGET.controls index carrying the robot's motors-on flag.
MOTORS_ON_INDEX = 4


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """The parts of the link contract both ends share (params/hardware.yaml ``link``)."""

    schema_version: int = spec(doc='layout version of this section', lo=1, hi=1)
    robot_system_id: int = spec(doc='MAVLink system id of the robot', lo=1, hi=255)
    robot_component_id: int = spec(doc='MAVLink component id of the robot', lo=1, hi=255)
    bridge_system_id: int = spec(doc='MAVLink system id of the bridge', lo=1, hi=255)
    bridge_component_id: int = spec(doc='MAVLink component id of the bridge', lo=1, hi=255)
    heartbeat_period: float = spec(unit='s', doc='HEARTBEAT period of either end',
                                   lo=0.1, hi=1.0)


@dataclass(frozen=True, slots=True)
class CommandScale:
    """Affine map between the wingbeat command and SET_ACTUATOR_CONTROL_TARGET.controls.

    center, half_range: (4,) in `COMMAND_LABELS` order [V, V, V, -];
    ``controls = (command - center) / half_range``.
    """

    center: tuple[float, ...]
    half_range: tuple[float, ...]
    _c: FloatArray = field(init=False, repr=False, compare=False)
    _h: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=float)
        h = np.asarray(self.half_range, dtype=float)
        if c.shape != (N_CHANNELS,) or h.shape != (N_CHANNELS,):
            raise ValueError(f'command scale needs {N_CHANNELS} centers and half ranges, got '
                             f'{self.center!r} and {self.half_range!r}')
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(h)) and np.all(h > 0.0)):
            raise ValueError(f'command scale half ranges must be finite and > 0, got {h}')
        object.__setattr__(self, '_c', c)
        object.__setattr__(self, '_h', h)

    @classmethod
    def from_bounds(cls, lower: npt.ArrayLike, upper: npt.ArrayLike) -> CommandScale:
        """Return the scale mapping the box [lower, upper] (4,) exactly onto [-1, 1]."""
        lo = np.asarray(lower, dtype=float)
        hi = np.asarray(upper, dtype=float)
        if lo.shape != (N_CHANNELS,) or hi.shape != (N_CHANNELS,) or not np.all(hi > lo):
            raise ValueError(f'command bounds must be 4 values each with upper > lower, got '
                             f'lower={lo.tolist()} upper={hi.tolist()}')
        return cls(tuple(((lo + hi) / 2.0).tolist()), tuple(((hi - lo) / 2.0).tolist()))

    def to_controls(self, command: npt.ArrayLike) -> tuple[FloatArray, bool]:
        """Return (controls (4,) in [-1, 1], whether any channel was clamped to the box)."""
        cmd = np.asarray(command, dtype=float).reshape(N_CHANNELS)
        if not np.all(np.isfinite(cmd)):
            raise ValueError(f'command has a NaN or infinite value: {cmd.tolist()}')
        raw = (cmd - self._c) / self._h
        controls = np.clip(raw, -1.0, 1.0)
        return controls, bool(np.any(controls != raw))

    def to_command(self, controls: npt.ArrayLike) -> FloatArray:
        """Return the command (4,) [V, V, V, -] for controls (4,) in [-1, 1]."""
        return self._c + self._h * np.asarray(controls, dtype=float).reshape(N_CHANNELS)

    def quantum(self) -> FloatArray:
        """Return the worst-case wire quantisation of each channel (4,) [V, V, V, -]."""
        return self._h * FLOAT32_QUANTUM


# ------------------------------------------------------------------------------- records
@dataclass(frozen=True, slots=True)
class ImuReport:
    """One HIGHRES_IMU: robot-clock stamp [us]; gyro [rad/s, B], accel [m/s^2, B], mag [T, B].

    A vector is None when its fields_updated bits are clear.
    """

    time_usec: int
    gyro: FloatArray | None
    accel: FloatArray | None
    mag: FloatArray | None

    def imu_sample(self) -> ImuSample | None:
        """Return the gyro/accel part as an ImuSample (t in robot-clock seconds), or None."""
        if self.gyro is None or self.accel is None:
            return None
        return ImuSample(t=self.time_usec * 1e-6, gyro=self.gyro, accel=self.accel)

    def mag_sample(self) -> MagSample | None:
        """Return the magnetometer part as a MagSample (t in robot-clock seconds), or None."""
        if self.mag is None:
            return None
        return MagSample(t=self.time_usec * 1e-6, field=self.mag)


@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """A wingbeat command (4,) [V, V, V, -] stamped with the bridge's clock [us]."""

    time_usec: int
    command: FloatArray


@dataclass(frozen=True, slots=True)
class CommandEcho:
    """The robot's echo: the last accepted command's stamp [us, bridge clock], applied output."""

    time_usec: int
    command: FloatArray
    motors_on: bool


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """HEARTBEAT contents; ``custom_mode`` carries the robot's `FirmwareState`."""

    mav_type: int
    autopilot: int
    armed: bool
    custom_mode: int
    system_status: int


@dataclass(frozen=True, slots=True)
class ArmCommand:
    """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM: arm (True) or disarm (False)."""

    arm: bool


@dataclass(frozen=True, slots=True)
class OtherCommand:
    """A COMMAND_LONG this link does not implement (answered MAV_RESULT_UNSUPPORTED)."""

    command: int


@dataclass(frozen=True, slots=True)
class CommandAck:
    """COMMAND_ACK: the command id and a MAV_RESULT."""

    command: int
    result: int


@dataclass(frozen=True, slots=True)
class TimeSync:
    """TIMESYNC: tc1 0 in a request; responder clock [ns] in a reply; ts1 requester clock [ns]."""

    tc1: int
    ts1: int


Record = Union[ImuReport, ActuatorCommand, CommandEcho, Heartbeat, ArmCommand, OtherCommand,
               CommandAck, TimeSync]


@dataclass(frozen=True, slots=True)
class Packet:
    """A decoded frame: sender ids, sequence number, target (None if untargeted), record."""

    system: int
    component: int
    seq: int
    target: tuple[int, int] | None
    record: Record


def robot_heartbeat(state: int, armed: bool) -> Heartbeat:
    """Return the robot's heartbeat for `FirmwareState` value `state`."""
    status = {0: mavlink.MAV_STATE_STANDBY, 1: mavlink.MAV_STATE_ACTIVE}.get(
        int(state), mavlink.MAV_STATE_CRITICAL)
    return Heartbeat(mavlink.MAV_TYPE_FLAPPING_WING, mavlink.MAV_AUTOPILOT_GENERIC, armed,
                     int(state), status)


def bridge_heartbeat() -> Heartbeat:
    """Return the bridge's heartbeat."""
    return Heartbeat(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, False,
                     0, mavlink.MAV_STATE_ACTIVE)


def usec(t: float) -> int:
    """Return seconds `t` as whole microseconds (round to nearest)."""
    return int(round(t * 1e6))


def imu_reports(batch: SensorBatch) -> list[ImuReport]:
    """Merge a tick's IMU and magnetometer samples into HIGHRES_IMU reports by stamp [us]."""
    by_stamp: dict[int, list] = {}
    for s in batch.imu:
        by_stamp.setdefault(usec(s.t), [None, None])[0] = s
    for m in batch.mag:
        by_stamp.setdefault(usec(m.t), [None, None])[1] = m
    out = []
    for stamp in sorted(by_stamp):
        imu, mag = by_stamp[stamp]
        out.append(ImuReport(stamp,
                             None if imu is None else imu.gyro,
                             None if imu is None else imu.accel,
                             None if mag is None else mag.field))
    return out


# ------------------------------------------------------------------------------ encoding
class Encoder:
    """Packs records into MAVLink 2 frames for one sender, keeping its sequence number.

    Parameters
    ----------
    scale
        The command scale of the actuator messages.
    system, component
        This sender's MAVLink ids.
    target_system, target_component
        The peer's ids, written into targeted messages.

    """

    def __init__(self, scale: CommandScale, system: int, component: int,
                 target_system: int, target_component: int) -> None:
        self.scale = scale
        self.target = (target_system, target_component)
        self._mav = mavlink.MAVLink(None, system, component)
        self.frames = 0
        self.clamped = 0

    @classmethod
    def for_robot(cls, link: LinkConfig, scale: CommandScale) -> Encoder:
        """Return the robot's encoder (sender: robot ids; targets: the bridge)."""
        return cls(scale, link.robot_system_id, link.robot_component_id,
                   link.bridge_system_id, link.bridge_component_id)

    @classmethod
    def for_bridge(cls, link: LinkConfig, scale: CommandScale) -> Encoder:
        """Return the bridge's encoder (sender: bridge ids; targets: the robot)."""
        return cls(scale, link.bridge_system_id, link.bridge_component_id,
                   link.robot_system_id, link.robot_component_id)

    def encode(self, record: Record) -> bytes:
        """Return one frame carrying `record`; raise ValueError on a non-finite value."""
        try:
            buf = _to_message(self, record).pack(self._mav)
        except struct.error as exc:
            raise ValueError(f'{type(record).__name__} field out of its wire range: {exc}') \
                from exc
        self._mav.seq = (self._mav.seq + 1) % 256
        self.frames += 1
        return buf

    def _controls(self, command: FloatArray, extra: float = 0.0) -> list[float]:
        controls, clamped = self.scale.to_controls(command)
        self.clamped += int(clamped)
        out = [0.0] * N_CONTROLS
        out[:N_CHANNELS] = controls.tolist()
        out[MOTORS_ON_INDEX] = extra
        return out


def _vec(v: FloatArray | None, what: str) -> list[float]:
    if v is None:
        return [0.0, 0.0, 0.0]
    a = np.asarray(v, dtype=float).reshape(3)
    if not np.all(np.isfinite(a)):
        raise ValueError(f'{what} has a NaN or infinite value: {a.tolist()}')
    return a.tolist()


def _to_message(enc: Encoder, rec: Record) -> mavlink.MAVLink_message:
    ts, tc = enc.target
    if isinstance(rec, ImuReport):
        if (rec.gyro is None) != (rec.accel is None):
            raise ValueError('an ImuReport carries both gyro and accel or neither')
        bits = ((0 if rec.accel is None else ACCEL_BITS) | (0 if rec.gyro is None else GYRO_BITS)
                | (0 if rec.mag is None else MAG_BITS))
        acc = _vec(rec.accel, 'accel')
        gyr = _vec(rec.gyro, 'gyro')
        mag = [x / TESLA_PER_GAUSS for x in _vec(rec.mag, 'mag')]
        return mavlink.MAVLink_highres_imu_message(
            rec.time_usec, *acc, *gyr, *mag, 0.0, 0.0, 0.0, 0.0, bits, 0)
    if isinstance(rec, ActuatorCommand):
        return mavlink.MAVLink_set_actuator_control_target_message(
            rec.time_usec, 0, ts, tc, enc._controls(rec.command))
    if isinstance(rec, CommandEcho):
        return mavlink.MAVLink_actuator_control_target_message(
            rec.time_usec, 0, enc._controls(rec.command, 1.0 if rec.motors_on else 0.0))
    if isinstance(rec, Heartbeat):
        # A vehicle flags its custom mode; a companion (autopilot INVALID) sends base_mode 0.
        base = (0 if rec.autopilot == mavlink.MAV_AUTOPILOT_INVALID
                else mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if rec.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return mavlink.MAVLink_heartbeat_message(rec.mav_type, rec.autopilot, base,
                                                 rec.custom_mode, rec.system_status, 3)
    if isinstance(rec, ArmCommand):
        return mavlink.MAVLink_command_long_message(
            ts, tc, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0 if rec.arm else 0.0,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if isinstance(rec, OtherCommand):
        return mavlink.MAVLink_command_long_message(ts, tc, rec.command, 0,
                                                    0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if isinstance(rec, CommandAck):
        return mavlink.MAVLink_command_ack_message(rec.command, rec.result, 0, 0, ts, tc)
    if isinstance(rec, TimeSync):
        return mavlink.MAVLink_timesync_message(rec.tc1, rec.ts1)
    raise TypeError(f'cannot encode {type(rec).__name__}; expected one of the link records')


# ------------------------------------------------------------------------------ decoding
#: Kinds of rejected input, as counted by `ParserStats`.
CRC = 'crc'
MALFORMED = 'malformed'
UNKNOWN = 'unknown'
INVALID = 'invalid'
UNHANDLED = 'unhandled'
JUNK = 'junk'


class FrameError(ValueError):
    """A frame was rejected; ``kind`` names why (`ParserStats` counts each kind)."""

    def __init__(self, kind: str, detail: str) -> None:
        self.kind = kind
        super().__init__(f'{kind} frame: {detail}')


@dataclass(slots=True)
class ParserStats:
    """Counters of a `StreamParser`.

    frames: good frames decoded into records; unhandled: good frames of other messages
    (dropped); crc_errors, malformed (bad flags, signed, length beyond the message), unknown
    (message id not in the common dialect), invalid (good CRC, content outside the contract):
    rejected frame candidates; junk_bytes: bytes not part of any good frame; bad_regions:
    maximal runs of such bytes between good frames; seq_lost: frames missing from the senders'
    sequence numbers.
    """

    bytes_in: int = 0
    frames: int = 0
    unhandled: int = 0
    crc_errors: int = 0
    malformed: int = 0
    unknown: int = 0
    invalid: int = 0
    junk_bytes: int = 0
    bad_regions: int = 0
    seq_lost: int = 0

    @property
    def bad_frames(self) -> int:
        """Return every rejected frame candidate (crc + malformed + unknown + invalid)."""
        return self.crc_errors + self.malformed + self.unknown + self.invalid


class StreamParser:
    """Finds, checks and decodes MAVLink 2 frames in a byte stream; never raises on input.

    A rejected candidate only consumes its start byte, so a valid frame that begins inside a
    corrupt one is still found. Frames are decoded into `Packet` records; everything else is
    counted in `stats`.
    """

    def __init__(self, scale: CommandScale) -> None:
        self.scale = scale
        self.stats = ParserStats()
        self._buf = bytearray()
        self._mav = mavlink.MAVLink(None)
        self._last_seq: dict[tuple[int, int], int] = {}
        self._bad = False
        self.last_error = ''

    @property
    def pending(self) -> int:
        """Return the number of buffered bytes waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Packet]:
        """Add bytes; return the packets completed by them, in stream order."""
        st = self.stats
        st.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[Packet] = []
        n = len(buf)
        pos = 0
        while pos < n:
            start = buf.find(STX, pos)
            if start < 0:
                self._junk(n - pos)
                pos = n
                break
            if start > pos:
                self._junk(start - pos)
                pos = start
            if n - pos < HEADER_LEN:
                break
            length = buf[pos + 1]
            kind = None
            msgid = buf[pos + 7] | buf[pos + 8] << 8 | buf[pos + 9] << 16
            msgtype = mavlink.mavlink_map.get(msgid)
            if buf[pos + 2] != 0:
                kind = MALFORMED
            elif msgtype is None:
                kind = UNKNOWN
            elif length > msgtype.unpacker.size:
                kind = MALFORMED
            if kind is None:
                end = pos + HEADER_LEN + length + CRC_LEN
                if end > n:
                    break
                crc = mavlink.x25crc(buf[pos + 1:end - CRC_LEN])
                crc.accumulate(bytes((msgtype.crc_extra,)))
                if crc.crc != (buf[end - 2] | buf[end - 1] << 8):
                    kind = CRC
                else:
                    packet = self._decode(bytes(buf[pos:end]))
                    if isinstance(packet, Packet):
                        out.append(packet)
                        st.frames += 1
                        self._bad = False
                    else:
                        self._count(packet, n=end - pos)
                    pos = end
                    continue
            self._count(kind, n=1)
            pos += 1
        del buf[:pos]
        return out

    def _junk(self, n: int) -> None:
        self.stats.junk_bytes += n
        if not self._bad:
            self._bad = True
            self.stats.bad_regions += 1

    def _count(self, kind: str, n: int) -> None:
        st = self.stats
        if kind == UNHANDLED:
            st.unhandled += 1
            self._bad = False
            return
        if kind == CRC:
            st.crc_errors += 1
        elif kind == MALFORMED:
            st.malformed += 1
        elif kind == UNKNOWN:
            st.unknown += 1
        else:
            st.invalid += 1
        self._junk(n)

    def _decode(self, frame: bytes) -> Packet | str:
        try:
            msg = self._mav.decode(bytearray(frame))
            record, target = _to_record(msg, self.scale)
        except FrameError as exc:
            self.last_error = str(exc)
            return exc.kind
        except (mavlink.MAVError, struct.error, ValueError, TypeError) as exc:
            self.last_error = f'malformed frame: {exc}'
            return MALFORMED
        hdr = msg.get_header()
        key = (hdr.srcSystem, hdr.srcComponent)
        last = self._last_seq.get(key)
        if last is not None:
            self.stats.seq_lost += (hdr.seq - last - 1) % 256
        self._last_seq[key] = hdr.seq
        if record is None:
            return UNHANDLED
        return Packet(hdr.srcSystem, hdr.srcComponent, hdr.seq, target, record)


def decode_frame(frame: bytes, scale: CommandScale) -> Packet:
    """Decode exactly one complete frame; raise `FrameError` naming why it was rejected."""
    parser = StreamParser(scale)
    packets = parser.feed(frame)
    st = parser.stats
    if len(packets) == 1 and st.junk_bytes == 0 and parser.pending == 0:
        return packets[0]
    for kind, count in ((CRC, st.crc_errors), (MALFORMED, st.malformed),
                        (UNKNOWN, st.unknown), (INVALID, st.invalid),
                        (UNHANDLED, st.unhandled)):
        if count:
            raise FrameError(kind, parser.last_error or f'{len(frame)} bytes')
    raise FrameError(JUNK, f'{len(frame)} bytes are not exactly one frame')


def _finite(values: list[float], what: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise FrameError(INVALID, f'{what} has a NaN or infinite value: {values}')


def _triplet(bits: int, mask: int, values: list[float], what: str) -> FloatArray | None:
    have = bits & mask
    if have == 0:
        return None
    if have != mask:
        raise FrameError(INVALID, f'HIGHRES_IMU fields_updated 0x{bits:x} sets part of {what}')
    _finite(values, what)
    return np.array(values, dtype=float)


def _controls(controls: list[float], scale: CommandScale, what: str) -> FloatArray:
    c = list(controls[:N_CHANNELS])
    _finite(c, what)
    if any(abs(x) > 1.0 for x in c):
        raise FrameError(INVALID, f'{what} controls outside [-1, 1]: {c}')
    return scale.to_command(c)


def _to_record(msg: mavlink.MAVLink_message,
               scale: CommandScale) -> tuple[Record | None, tuple[int, int] | None]:
    mid = msg.get_msgId()
    if mid == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
        bits = msg.fields_updated
        accel = _triplet(bits, ACCEL_BITS, [msg.xacc, msg.yacc, msg.zacc], 'accel')
        gyro = _triplet(bits, GYRO_BITS, [msg.xgyro, msg.ygyro, msg.zgyro], 'gyro')
        mag = _triplet(bits, MAG_BITS, [msg.xmag, msg.ymag, msg.zmag], 'mag')
        if (accel is None) != (gyro is None):
            raise FrameError(INVALID, 'HIGHRES_IMU carries only one of gyro and accel')
        if accel is None and mag is None:
            raise FrameError(INVALID, 'HIGHRES_IMU carries no IMU or magnetometer vector')
        return ImuReport(msg.time_usec, gyro, accel,
                         None if mag is None else mag * TESLA_PER_GAUSS), None
    if mid == mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
        if msg.group_mlx != 0:
            raise FrameError(INVALID, f'SET_ACTUATOR_CONTROL_TARGET group {msg.group_mlx} != 0')
        command = _controls(msg.controls, scale, 'SET_ACTUATOR_CONTROL_TARGET')
        return (ActuatorCommand(msg.time_usec, command),
                (msg.target_system, msg.target_component))
    if mid == mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET:
        if msg.group_mlx != 0:
            raise FrameError(INVALID, f'ACTUATOR_CONTROL_TARGET group {msg.group_mlx} != 0')
        command = _controls(msg.controls, scale, 'ACTUATOR_CONTROL_TARGET')
        flag = msg.controls[MOTORS_ON_INDEX]
        if flag not in (0.0, 1.0):
            raise FrameError(INVALID, f'ACTUATOR_CONTROL_TARGET motors flag {flag} not 0 or 1')
        return CommandEcho(msg.time_usec, command, flag == 1.0), None
    if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        return Heartbeat(msg.type, msg.autopilot, armed, msg.custom_mode,
                         msg.system_status), None
    if mid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
        target = (msg.target_system, msg.target_component)
        if msg.command != mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return OtherCommand(msg.command), target
        if msg.param1 not in (0.0, 1.0):
            raise FrameError(INVALID, f'ARM_DISARM param1 {msg.param1} is neither 1 nor 0')
        return ArmCommand(msg.param1 == 1.0), target
    if mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
        return CommandAck(msg.command, msg.result), (msg.target_system, msg.target_component)
    if mid == mavlink.MAVLINK_MSG_ID_TIMESYNC:
        return TimeSync(msg.tc1, msg.ts1), None
    return None, None
