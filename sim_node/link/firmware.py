"""The robot firmware's side of the link contract, as a pure class.

This module owns what the microcontroller does with link records: arming, the command
watchdog, stale-command rejection, the command echo, heartbeats and time sync. It imports no
rclpy, reads no files and looks at no clock: every call takes the robot clock ``now_usec``.
The robot emulator runs it in front of the plant; the real firmware implements the same rules.

Rules
-----
- States (`FirmwareState`, sent as HEARTBEAT custom_mode): DISARMED, ARMED, FAILSAFE. The
  motors run only while ARMED with an accepted command; otherwise `output` is all zeros
  (0 V on both motors).
- Commands (SET_ACTUATOR_CONTROL_TARGET from the bridge, targeted at this robot or broadcast)
  are accepted in every state. A command is rejected as *stale* when its stamp is not newer
  than the command in force (a replayed, duplicated or reordered frame), and as *late* when it
  arrived more than ``max_command_age`` later than the freshest command of the stream
  predicts: with ``d = now_usec - stamp`` (transit delay plus an unknown clock offset), the
  reference ``d_min`` is the smallest ``d`` seen, allowed to creep up by
  ``clock_drift_tolerance`` per second so clock drift is never mistaken for lateness; a
  command is late when ``d - d_min > max_command_age``. The bridge's clock need not be synced.
- Watchdog: when no command has been accepted for more than ``watchdog_timeout``, the stream
  ends: an ARMED robot goes to FAILSAFE (motors off), and the stream's stamp history is
  forgotten, so a restarted bridge whose clock starts over is heard again. The check runs on
  every call, so the emulator, which asks for its output every 2 ms tick, cuts the motors at
  most ``watchdog_timeout`` + one tick after the last command.
- Arming (COMMAND_LONG ARM_DISARM param1 1) is accepted only while a command stream is alive
  (PX4's offboard rule) and is the only way out of FAILSAFE: a robot that lost its link stays
  off until the bridge arms it again. Disarming is always accepted and takes effect at the
  next `output` call. Each gets a COMMAND_ACK.
- The echo (ACTUATOR_CONTROL_TARGET) of an accepted command is returned at most once per
  ``echo_period``; it carries the command's stamp and the output now in force.
- TIMESYNC requests (tc1 0) are answered with the robot clock in ns.
- Records from any sender other than the configured bridge, or targeted at another system,
  are ignored and counted.
"""

from __future__ import annotations

from dataclasses import dataclass
import enum

from flapping_flight.config import spec
from flapping_flight.datatypes import FloatArray
import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from sim_node.link.protocol import (ActuatorCommand, ArmCommand, CommandAck, CommandEcho,
                                    Heartbeat, LinkConfig, N_CHANNELS, OtherCommand, Packet,
                                    Record, robot_heartbeat, TimeSync, usec)


class FirmwareState(enum.IntEnum):
    """The robot's arming state (HEARTBEAT custom_mode)."""

    DISARMED = 0
    ARMED = 1
    FAILSAFE = 2


@dataclass(frozen=True, slots=True)
class FirmwareConfig:
    """Firmware rules (params/hardware.yaml ``robot_emulator.firmware``)."""

    watchdog_timeout: float = spec(unit='s', doc='motors cut after this long without a '
                                   'command', lo=2.0e-3, hi=1.0)
    max_command_age: float = spec(unit='s', doc='a command arriving this much later than the '
                                  'freshest one predicts is rejected', lo=1.0e-3, hi=1.0)
    clock_drift_tolerance: float = spec(unit='s/s', doc='rate at which the transit-delay '
                                        'reference may creep up', lo=0.0, hi=0.1)
    echo_period: float = spec(unit='s', doc='minimum spacing of command echoes (0: echo '
                              'every command)', lo=0.0, hi=1.0)


@dataclass(slots=True)
class FirmwareCounters:
    """What the firmware saw and did."""

    commands: int = 0
    accepted: int = 0
    stale: int = 0
    late: int = 0
    arms: int = 0
    arm_rejected: int = 0
    disarms: int = 0
    watchdog_cuts: int = 0
    heartbeats: int = 0
    timesyncs: int = 0
    unsupported: int = 0
    echoes: int = 0
    foreign: int = 0
    ignored: int = 0


class Firmware:
    """The microcontroller's command handling (see the module docstring for the rules).

    Parameters
    ----------
    config
        Watchdog, staleness and echo settings.
    link
        The MAVLink ids of this robot and of the bridge it obeys.

    """

    def __init__(self, config: FirmwareConfig, link: LinkConfig) -> None:
        self.config = config
        self.link = link
        self.counters = FirmwareCounters()
        self.state = FirmwareState.DISARMED
        self.state_since_usec = 0
        self.latest: ActuatorCommand | None = None      # the command in force (None: none)
        self.last_command_usec: int | None = None       # robot time of the last accepted one
        self._alive = False
        self.last_heartbeat_usec: int | None = None
        self._timeout = usec(config.watchdog_timeout)
        self._max_age = usec(config.max_command_age)
        self._echo_period = usec(config.echo_period)
        self._ref_delay: float | None = None
        self._ref_usec = 0
        self._last_echo_usec: int | None = None
        self._zero = np.zeros(N_CHANNELS)

    @property
    def stream_alive(self) -> bool:
        """Return whether a command was accepted within the watchdog timeout."""
        return self._alive

    @property
    def motors_on(self) -> bool:
        """Return whether `output` drives the motors with the latest command."""
        return self.state == FirmwareState.ARMED and self.stream_alive

    def poll(self, now_usec: int) -> None:
        """Run the watchdog at robot time `now_usec`."""
        last = self.last_command_usec
        if self._alive and last is not None and now_usec - last > self._timeout:
            self._alive = False
            self.latest = None
            self._ref_delay = None
            if self.state == FirmwareState.ARMED:
                self.counters.watchdog_cuts += 1
                self._set_state(FirmwareState.FAILSAFE, now_usec)

    def output(self, now_usec: int) -> FloatArray:
        """Return the command (4,) [V, V, V, -] to drive the motors with now (zeros when off)."""
        self.poll(now_usec)
        if self.motors_on and self.latest is not None:
            return self.latest.command.copy()
        return self._zero.copy()

    def heartbeat(self) -> Heartbeat:
        """Return the robot's HEARTBEAT record."""
        return robot_heartbeat(self.state, self.state == FirmwareState.ARMED)

    def handle(self, packet: Packet, now_usec: int) -> list[Record]:
        """Act on one received packet at robot time `now_usec`; return the replies to send."""
        self.poll(now_usec)
        link = self.link
        if (packet.system, packet.component) != (link.bridge_system_id,
                                                 link.bridge_component_id):
            self.counters.foreign += 1
            return []
        if packet.target is not None and packet.target[0] not in (0, link.robot_system_id):
            self.counters.foreign += 1
            return []
        rec = packet.record
        if isinstance(rec, ActuatorCommand):
            return self._command(rec, now_usec)
        if isinstance(rec, ArmCommand):
            return [self._arm(rec.arm, now_usec)]
        if isinstance(rec, Heartbeat):
            self.counters.heartbeats += 1
            self.last_heartbeat_usec = now_usec
            return []
        if isinstance(rec, TimeSync):
            if rec.tc1 != 0:
                self.counters.ignored += 1
                return []
            self.counters.timesyncs += 1
            return [TimeSync(tc1=now_usec * 1000, ts1=rec.ts1)]
        if isinstance(rec, OtherCommand):
            self.counters.unsupported += 1
            return [CommandAck(rec.command, mavlink.MAV_RESULT_UNSUPPORTED)]
        self.counters.ignored += 1
        return []

    def _command(self, rec: ActuatorCommand, now_usec: int) -> list[Record]:
        c = self.counters
        c.commands += 1
        if self.latest is not None and rec.time_usec <= self.latest.time_usec:
            c.stale += 1
            return []
        delay = float(now_usec - rec.time_usec)
        ref = delay
        if self._ref_delay is not None:
            crept = self._ref_delay + self.config.clock_drift_tolerance * (now_usec
                                                                           - self._ref_usec)
            ref = min(crept, delay)
            if delay - ref > self._max_age:
                c.late += 1
                return []
        self._ref_delay = ref
        self._ref_usec = now_usec
        self.latest = rec
        self.last_command_usec = now_usec
        self._alive = True
        c.accepted += 1
        if self._last_echo_usec is not None and \
                now_usec - self._last_echo_usec < self._echo_period:
            return []
        self._last_echo_usec = now_usec
        c.echoes += 1
        on = self.motors_on
        return [CommandEcho(rec.time_usec, rec.command.copy() if on else self._zero.copy(), on)]

    def _arm(self, arm: bool, now_usec: int) -> CommandAck:
        cmd = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        if not arm:
            self.counters.disarms += 1
            self._set_state(FirmwareState.DISARMED, now_usec)
            return CommandAck(cmd, mavlink.MAV_RESULT_ACCEPTED)
        if not self.stream_alive:
            self.counters.arm_rejected += 1
            return CommandAck(cmd, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
        self.counters.arms += 1
        self._set_state(FirmwareState.ARMED, now_usec)
        return CommandAck(cmd, mavlink.MAV_RESULT_ACCEPTED)

    def _set_state(self, state: FirmwareState, now_usec: int) -> None:
        if state != self.state:
            self.state = state
            self.state_since_usec = now_usec
