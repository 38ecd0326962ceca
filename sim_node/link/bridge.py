"""The bridge's side of the robot link, as a pure class: what `hardware_bridge_node` computes.

This module owns everything the bridge decides about link traffic: mapping the robot's IMU
stamps onto the graph's clock, checking wingbeat commands before they are forwarded, link-loss
detection, arming requests, heartbeats and the health figures the node reports on
/diagnostics. It imports no rclpy, reads no files and looks at no clock: every call takes the
bridge's monotonic clock ``mono_ns`` and, where stamps are involved, the graph clock
``ros_ns`` (the node clock; system time on hardware). The node shell owns the threads, the
transport and the ROS messages.

Rules
-----
- Only good frames from the robot's MAVLink ids count as heard; a frame from anyone else, or
  targeted at another system, is counted as foreign and dropped. Corrupt and malformed bytes
  are counted by the `StreamParser` (`ParserStats`) and never acted on.
- IMU stamps: a HIGHRES_IMU sample taken at robot time ``tau`` is stamped ``tau + offset`` on the
  graph clock, where ``offset`` is the lower envelope of ``arrival - tau`` (the smallest transit
  delay seen), allowed to creep up by ``clock_drift_tolerance`` per second so a slow robot crystal
  is followed (`ClockMap`). When every arrival for ``clock_step_samples`` samples in a row is more
  than ``clock_step`` later than the map says, the robot clock has stepped back against the graph
  clock (a robot clock that pauses, as the emulator's does past a long stall): the offset jumps to
  the smallest of those delays, counted in ``clock_steps``. Creeping at the drift tolerance
  instead, a 26 ms step (measured: one emulator stall at start-up) kept every command stale for
  tens of seconds. Samples that arrive together are stamped with the offset after all of them, so a
  stamp is never later than its arrival and the robot's sampling intervals are kept. A sample whose
  robot stamp is not after the previous one is dropped as out of order, unless the robot clock
  stepped back by more than ``link_timeout`` (a restarted robot), which restarts the map. With a
  monotonic graph clock the stamps only increase; a sample whose stamp would not be after the
  previous one (the system clock stepped back) is dropped and counted, so the graph never sees a
  stamp go back.
- Link state: WAITING until the first good frame, UP while frames keep coming, LOST when
  nothing was heard for ``link_timeout``; it is UP again at the next good frame (the clock map
  restarts, the robot may have rebooted).
- Commands (``wingbeat_cmd``: four channels and the stamp of the data they answer) are
  forwarded only while the link is UP. A command is rejected, counted by the first reason
  that applies, when its stamp is more than ``max_command_age`` older than the graph clock
  (stale) or newer than it (future: another clock), when it is older than the last forwarded
  one (reordered), or while the link is not UP. A forwarded command leaves as
  SET_ACTUATOR_CONTROL_TARGET stamped with the bridge's monotonic clock [us], strictly
  increasing, so the robot's echo gives the round trip time and the robot's own stale rule
  holds.
- While the link is LOST the bridge goes on delivering samples, marked missing: NaN gyro,
  accelerometer and field, stamped on the robot's sample spacing (the smallest interval seen)
  from the last real sample up to the graph clock (`LinkBridge.fill`). The stack's nodes tick
  on their input stamps, so a silent topic would freeze them in flight; missing samples keep
  them ticking, the MARG filter rejects every one and turns unhealthy after its
  ``imu_timeout``, and the supervisor cuts the motors (FAILSAFE), while the robot's watchdog
  cuts them on its side.
- The echo (ACTUATOR_CONTROL_TARGET) gives the round-trip time; half of it is the one-way
  latency estimate.

Health (`LinkBridge.health`, published on /diagnostics): over the window since the last report
``imu_rate_hz``, ``mag_rate_hz`` (samples delivered), ``rtt_mean_ms``, ``rtt_p99_ms``,
``rtt_max_ms``, ``latency_ms`` (half the mean round trip), ``echoes_in_window`` and
``stamp_lag_max_ms`` (the most a sample arrived after its stamp: delay above the smallest); now
``link``, ``robot_state`` (from its HEARTBEAT) and ``last_heard_age_ms``; cumulative
``crc_errors``, ``bad_frames``, ``junk_bytes`` (parser), ``dropped_frames`` (gaps in the
robot's sequence numbers), ``frames``, ``imu_samples``, ``imu_out_of_order``,
``imu_stamp_backsteps``, ``imu_missing_samples``, ``imu_clock_steps``, ``foreign_frames``,
``link_losses`` and the commands forwarded and rejected by reason. Level ERROR while the link
is lost; WARN while waiting for the robot, while it is in FAILSAFE, or when the window saw bad
frames or rejected commands.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
import enum
import math

from flapping_flight.config import spec
from flapping_flight.datatypes import FloatArray, ImuSample, MagSample
import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from sim_node.link.firmware import FirmwareState
from sim_node.link.protocol import (ActuatorCommand, ArmCommand, bridge_heartbeat,
                                    CommandAck, CommandEcho, CommandScale, Encoder, Heartbeat,
                                    ImuReport, LinkConfig, StreamParser)

#: Round-trip times kept for `LinkBridge.rtt_history` (the newest ones).
RTT_HISTORY = 4096


class LinkState(enum.Enum):
    """What the bridge knows of the link."""

    WAITING = 'waiting'   # no good frame from the robot yet
    UP = 'up'
    LOST = 'lost'


@dataclass(frozen=True, slots=True)
class BridgeLinkConfig:
    """Bridge side of the link (params/hardware.yaml ``hardware_bridge_node.bridge``)."""

    url: str = spec(doc='link URL of the robot (udp://, serial://)')
    link_timeout: float = spec(unit='s', doc='link reported lost after this long without a '
                               'frame', lo=1.0e-3, hi=10.0)
    max_command_age: float = spec(unit='s', doc='a wingbeat_cmd whose stamp is older than '
                                  'the node clock by more is rejected', lo=1.0e-3, hi=1.0)
    clock_drift_tolerance: float = spec(unit='s/s', doc='rate at which the IMU stamp offset '
                                        'may creep up', lo=0.0, hi=0.1)
    clock_step: float = spec(unit='s', doc='arrivals later than the IMU stamp offset by more, '
                             'clock_step_samples in a row, step the offset', lo=1.0e-4, hi=1.0)
    clock_step_samples: int = spec(unit='samples', doc='consecutive late arrivals that make a '
                                   'robot clock step', lo=2, hi=100000)
    ack_timeout: float = spec(unit='s', doc='wait for the COMMAND_ACK of an arm or disarm '
                              'request', lo=1.0e-3, hi=1.0)
    diagnostics_period: float = spec(unit='s', doc='period of the link health report',
                                     lo=0.1, hi=10.0)


class ClockMap:
    """Robot clock [us] to graph clock [ns]: the lower envelope of arrival minus robot stamp.

    Parameters
    ----------
    drift_tolerance
        Rate [s/s] at which the offset may creep up between samples (crystal drift).
    step, step_samples
        A robot clock step: `step_samples` arrivals in a row later than the offset by more
        than `step` [s] move the offset to the smallest of their delays (`steps` counts them).

    """

    def __init__(self, drift_tolerance: float, step: float = math.inf,
                 step_samples: int = 1) -> None:
        self.drift_tolerance = drift_tolerance
        self.step_ns = step * 1e9
        self.step_samples = step_samples
        self.offset_ns: int | None = None
        self.steps = 0
        self._at_ns = 0
        self._late_run = 0
        self._late_min = 0

    def reset(self) -> None:
        """Forget the offset (a new robot clock)."""
        self.offset_ns = None
        self._late_run = 0

    def update(self, robot_usec: int, arrival_ns: int) -> int:
        """Take a sample stamped `robot_usec` arriving at `arrival_ns`; return its stamp [ns]."""
        delay = arrival_ns - robot_usec * 1000
        if self.offset_ns is None:
            ref = delay
        else:
            elapsed = max(0, arrival_ns - self._at_ns)
            crept = self.offset_ns + int(self.drift_tolerance * elapsed)
            ref = min(crept, delay)
            late = delay - ref
            if late > self.step_ns:
                self._late_min = late if self._late_run == 0 else min(self._late_min, late)
                self._late_run += 1
                if self._late_run >= self.step_samples:
                    ref += self._late_min
                    self.steps += 1
                    self._late_run = 0
            else:
                self._late_run = 0
        self.offset_ns = ref
        self._at_ns = arrival_ns
        return robot_usec * 1000 + ref


@dataclass(slots=True)
class BridgeCounters:
    """What the bridge saw and did (cumulative)."""

    frames: int = 0           # good frames from the robot
    imu_samples: int = 0      # IMU (gyro + accel) samples delivered
    mag_samples: int = 0
    imu_out_of_order: int = 0
    missing_samples: int = 0  # NaN samples delivered while the link was lost
    stamp_backsteps: int = 0  # samples dropped: their stamp would go back (clock step)
    clock_steps: int = 0      # robot clock steps back the IMU stamps followed (`ClockMap`)
    robot_restarts: int = 0
    heartbeats_in: int = 0
    heartbeats_out: int = 0
    echoes: int = 0
    acks: int = 0
    foreign: int = 0
    ignored: int = 0
    link_losses: int = 0
    commands_in: int = 0
    forwarded: int = 0
    stale: int = 0
    future: int = 0
    reordered: int = 0
    link_down: int = 0
    malformed_commands: int = 0
    encode_errors: int = 0

    @property
    def rejected(self) -> int:
        """Return every command not forwarded."""
        return (self.stale + self.future + self.reordered + self.link_down
                + self.malformed_commands + self.encode_errors)


@dataclass(slots=True)
class Received:
    """What one `LinkBridge.receive` call produced, in stream order."""

    imu: list[ImuSample] = field(default_factory=list)
    mag: list[MagSample] = field(default_factory=list)
    acks: list[CommandAck] = field(default_factory=list)
    events: list[str] = field(default_factory=list)


class LinkBridge:
    """The bridge's link logic (see the module docstring for the rules).

    Parameters
    ----------
    config
        Timeouts, staleness and clock settings.
    link
        The MAVLink ids of both ends and the heartbeat period.
    scale
        The command scale of the actuator messages.

    """

    def __init__(self, config: BridgeLinkConfig, link: LinkConfig, scale: CommandScale) -> None:
        self.config = config
        self.link = link
        self.encoder = Encoder.for_bridge(link, scale)
        self.parser = StreamParser(scale)
        self.clock_map = ClockMap(config.clock_drift_tolerance, config.clock_step,
                                  config.clock_step_samples)
        self.counters = BridgeCounters()
        self.state = LinkState.WAITING
        self.robot_state: FirmwareState | None = None
        self.last_heard_ns: int | None = None
        self.last_stamp = -math.inf             # newest command stamp forwarded [s]
        self.rtt_history: deque[float] = deque(maxlen=RTT_HISTORY)
        self._robot = (link.robot_system_id, link.robot_component_id)
        self._last_robot_usec: int | None = None
        self._last_stamp_ns = -1
        self._spacing_ns: int | None = None     # smallest robot sample interval seen
        self._last_wire_usec = -1
        self._next_beat_ns: int | None = None
        self._window_ns: int | None = None
        self._window_imu = 0
        self._window_mag = 0
        self._window_rtt: list[float] = []
        self._window_base = BridgeCounters()
        self._window_bad = 0
        self._window_lag = 0

    def configure(self, config: BridgeLinkConfig) -> None:
        """Apply new settings (the url takes effect only when the transport is reopened)."""
        self.config = config
        self.clock_map.drift_tolerance = config.clock_drift_tolerance
        self.clock_map.step_ns = config.clock_step * 1e9
        self.clock_map.step_samples = config.clock_step_samples

    # --------------------------------------------------------------------------- receive
    def receive(self, data: bytes, mono_ns: int, ros_ns: int) -> Received:
        """Parse bytes from the robot that arrived at `mono_ns` / `ros_ns`; return the results."""
        out = Received()
        c = self.counters
        batch: list[ImuReport] = []
        for packet in self.parser.feed(data):
            if (packet.system, packet.component) != self._robot or (
                    packet.target is not None
                    and packet.target[0] not in (0, self.link.bridge_system_id)):
                c.foreign += 1
                continue
            c.frames += 1
            self.last_heard_ns = mono_ns
            if self.state != LinkState.UP:
                was = self.state
                self.state = LinkState.UP
                self.clock_map.reset()
                self._last_robot_usec = None
                out.events.append('link up' if was == LinkState.WAITING else 'link back')
            rec = packet.record
            if isinstance(rec, ImuReport):
                self._imu(rec, ros_ns, out, batch)
            elif isinstance(rec, CommandEcho):
                c.echoes += 1
                rtt = (mono_ns - rec.time_usec * 1000) * 1e-9
                if 0.0 <= rtt < 10.0:
                    self.rtt_history.append(rtt)
                    self._window_rtt.append(rtt)
            elif isinstance(rec, Heartbeat):
                c.heartbeats_in += 1
                self._heartbeat(rec, out)
            elif isinstance(rec, CommandAck):
                c.acks += 1
                out.acks.append(rec)
            else:
                c.ignored += 1      # TIMESYNC replies, and records only the bridge sends
        self._stamp(batch, ros_ns, out)
        return out

    def _imu(self, rec: ImuReport, ros_ns: int, out: Received,
             batch: list[ImuReport]) -> None:
        """Order-check one report and feed the clock map; `_stamp` stamps the batch later."""
        c = self.counters
        last = self._last_robot_usec
        if last is not None and rec.time_usec <= last:
            if last - rec.time_usec <= self.config.link_timeout * 1e6:
                c.imu_out_of_order += 1
                return
            c.robot_restarts += 1
            self._stamp(batch, ros_ns, out)
            self.clock_map.reset()
            out.events.append(f'robot clock restarted ({last * 1e-6:.3f} s -> '
                              f'{rec.time_usec * 1e-6:.3f} s)')
        if last is not None and rec.time_usec > last:
            gap = (rec.time_usec - last) * 1000
            if self._spacing_ns is None or gap < self._spacing_ns:
                self._spacing_ns = gap
        self._last_robot_usec = rec.time_usec
        offset = self.clock_map.offset_ns
        steps = self.clock_map.steps
        self.clock_map.update(rec.time_usec, ros_ns)
        if self.clock_map.steps != steps:
            c.clock_steps += 1
            out.events.append(f'robot clock stepped back by '
                              f'{(self.clock_map.offset_ns - offset) * 1e-6:.1f} ms against the '
                              'graph clock: IMU stamps re-anchored')
        batch.append(rec)

    def _stamp(self, batch: list[ImuReport], ros_ns: int, out: Received) -> None:
        """Stamp the reports that arrived together with the offset after all of them."""
        c = self.counters
        offset = self.clock_map.offset_ns
        for rec in batch:
            stamp_ns = rec.time_usec * 1000 + offset
            if stamp_ns <= self._last_stamp_ns:
                c.stamp_backsteps += 1
                continue
            self._last_stamp_ns = stamp_ns
            self._window_lag = max(self._window_lag, ros_ns - stamp_ns)
            t = stamp_ns * 1e-9
            if rec.gyro is not None and rec.accel is not None:
                out.imu.append(ImuSample(t, rec.gyro, rec.accel))
                c.imu_samples += 1
                self._window_imu += 1
            if rec.mag is not None:
                out.mag.append(MagSample(t, rec.mag))
                c.mag_samples += 1
                self._window_mag += 1
        batch.clear()

    def _heartbeat(self, rec: Heartbeat, out: Received) -> None:
        if rec.mav_type != mavlink.MAV_TYPE_FLAPPING_WING:
            self.counters.ignored += 1
            return
        try:
            state = FirmwareState(rec.custom_mode)
        except ValueError:
            self.counters.ignored += 1
            return
        if state != self.robot_state:
            before = 'unknown' if self.robot_state is None else self.robot_state.name
            out.events.append(f'robot {before} -> {state.name}')
            self.robot_state = state

    # --------------------------------------------------------------------------- timing
    def poll(self, mono_ns: int) -> str | None:
        """Run the link-loss check at `mono_ns`; return an event text when the link was lost."""
        if self.state != LinkState.UP or self.last_heard_ns is None:
            return None
        silent = (mono_ns - self.last_heard_ns) * 1e-9
        if silent <= self.config.link_timeout:
            return None
        self.state = LinkState.LOST
        self.counters.link_losses += 1
        return f'link lost: nothing heard from the robot for {silent * 1e3:.1f} ms'

    @property
    def fill_period(self) -> float | None:
        """Return the spacing [s] of missing samples while the link is lost, else None."""
        if self.state != LinkState.LOST or self._spacing_ns is None or self._last_stamp_ns < 0:
            return None
        return self._spacing_ns * 1e-9

    def fill(self, ros_ns: int) -> Received:
        """Return the missing (NaN) samples due up to graph time `ros_ns` (link lost only)."""
        out = Received()
        if self.fill_period is None:
            return out
        nan = np.full(3, np.nan)
        while self._last_stamp_ns + self._spacing_ns <= ros_ns:
            self._last_stamp_ns += self._spacing_ns
            t = self._last_stamp_ns * 1e-9
            out.imu.append(ImuSample(t, nan, nan))
            out.mag.append(MagSample(t, nan))
            self.counters.missing_samples += 1
        return out

    def heartbeat(self, mono_ns: int) -> bytes | None:
        """Return the bridge's HEARTBEAT frame when one is due at `mono_ns`, else None."""
        if self._next_beat_ns is not None and mono_ns < self._next_beat_ns:
            return None
        self._next_beat_ns = mono_ns + int(self.link.heartbeat_period * 1e9)
        self.counters.heartbeats_out += 1
        return self.encoder.encode(bridge_heartbeat())

    def next_deadline_ns(self, mono_ns: int) -> int:
        """Return when `poll` or `heartbeat` next has something to do [ns, monotonic]."""
        due = mono_ns if self._next_beat_ns is None else self._next_beat_ns
        if self.state == LinkState.UP and self.last_heard_ns is not None:
            due = min(due, self.last_heard_ns + int(self.config.link_timeout * 1e9) + 1)
        return due

    # --------------------------------------------------------------------------- commands
    def command(self, command: FloatArray, stamp: float, mono_ns: int,
                ros_ns: int) -> tuple[bytes | None, str]:
        """Check a wingbeat command stamped `stamp` [s, graph clock]; return (frame, reason).

        The frame is None when the command is rejected; the reason is '' when forwarded,
        else the first that applies of 'stale', 'future', 'reordered' (the command's own
        stamp), 'link_down', 'encode'.
        """
        c = self.counters
        c.commands_in += 1
        age = ros_ns * 1e-9 - stamp
        if age > self.config.max_command_age:
            c.stale += 1
            return None, 'stale'
        if age < -self.config.max_command_age:
            c.future += 1
            return None, 'future'
        if stamp < self.last_stamp:
            c.reordered += 1
            return None, 'reordered'
        if self.state != LinkState.UP:
            c.link_down += 1
            return None, 'link_down'
        wire = max(mono_ns // 1000, self._last_wire_usec + 1)
        try:
            frame = self.encoder.encode(ActuatorCommand(wire, np.asarray(command, dtype=float)))
        except ValueError:
            c.encode_errors += 1
            return None, 'encode'
        self._last_wire_usec = wire
        self.last_stamp = stamp
        c.forwarded += 1
        return frame, ''

    def count_malformed_command(self) -> None:
        """Count a wingbeat_cmd message that did not have the stamped layout."""
        self.counters.commands_in += 1
        self.counters.malformed_commands += 1

    def arm_frame(self, arm: bool) -> bytes:
        """Return the COMMAND_LONG frame that arms (True) or disarms (False) the robot."""
        return self.encoder.encode(ArmCommand(arm))

    # --------------------------------------------------------------------------- health
    def health(self, mono_ns: int) -> tuple[int, str, dict[str, float | int | str]]:
        """Return (level 0 ok / 1 warn / 2 error, message, values) and start a new window.

        Rates and round-trip figures are over the window since the previous call; counters
        are cumulative. Levels follow diagnostic_msgs/DiagnosticStatus.
        """
        c = self.counters
        p = self.parser.stats
        span = None if self._window_ns is None else (mono_ns - self._window_ns) * 1e-9
        rtt = sorted(self._window_rtt)
        values: dict[str, float | int | str] = {
            'link': self.state.value,
            'robot_state': 'unknown' if self.robot_state is None else self.robot_state.name,
            'imu_rate_hz': self._window_imu / span if span else 0.0,
            'mag_rate_hz': self._window_mag / span if span else 0.0,
            'rtt_mean_ms': 1e3 * sum(rtt) / len(rtt) if rtt else math.nan,
            'rtt_p99_ms': 1e3 * rtt[min(len(rtt) - 1, int(0.99 * len(rtt)))] if rtt else math.nan,
            'rtt_max_ms': 1e3 * rtt[-1] if rtt else math.nan,
            'latency_ms': 0.5e3 * sum(rtt) / len(rtt) if rtt else math.nan,
            'echoes_in_window': len(rtt),
            'last_heard_age_ms': (math.nan if self.last_heard_ns is None
                                  else (mono_ns - self.last_heard_ns) * 1e-6),
            'stamp_lag_max_ms': self._window_lag * 1e-6,
            'crc_errors': p.crc_errors,
            'bad_frames': p.bad_frames,
            'junk_bytes': p.junk_bytes,
            'dropped_frames': p.seq_lost,
            'frames': c.frames,
            'imu_samples': c.imu_samples,
            'imu_out_of_order': c.imu_out_of_order,
            'imu_stamp_backsteps': c.stamp_backsteps,
            'imu_clock_steps': c.clock_steps,
            'imu_missing_samples': c.missing_samples,
            'foreign_frames': c.foreign,
            'link_losses': c.link_losses,
            'commands_forwarded': c.forwarded,
            'commands_rejected': c.rejected,
            'commands_stale': c.stale,
            'commands_future': c.future,
            'commands_reordered': c.reordered,
            'commands_link_down': c.link_down,
            'commands_malformed': c.malformed_commands,
            'commands_clamped': self.encoder.clamped,
        }
        base = self._window_base
        new_bad = p.bad_frames - self._window_bad
        new_stale = c.stale + c.future + c.reordered - (base.stale + base.future
                                                        + base.reordered)
        if self.state == LinkState.LOST:
            level, message = 2, 'link lost: commands are not forwarded'
        elif self.state == LinkState.WAITING:
            level, message = 1, 'waiting for the robot'
        elif self.robot_state == FirmwareState.FAILSAFE:
            level, message = 1, 'robot in failsafe (motors off until armed)'
        elif new_bad or new_stale:
            level, message = 1, f'{new_bad} bad frames, {new_stale} rejected commands'
        else:
            level, message = 0, 'link up'
        self._window_ns = mono_ns
        self._window_imu = self._window_mag = self._window_lag = 0
        self._window_rtt = []
        self._window_base = BridgeCounters(stale=c.stale, future=c.future,
                                           reordered=c.reordered)
        self._window_bad = p.bad_frames
        return level, message, values
