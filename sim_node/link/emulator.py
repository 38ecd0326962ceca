"""The robot emulator: the plant running in real time behind the MAVLink link.

This module owns the real-time loop that stands in for the robot: the `Firmware` decides what
the motors get, the plant integrates one 2 ms tick per call, and every IMU sample leaves as a
HIGHRES_IMU frame at the moment the robot would have measured it. It imports no rclpy; it is
a harness, so it does look at a clock (injected, default `time.monotonic`).

Timing
------
The robot clock is ``min(wall - anchor, plant.t)`` [s, as whole us on the wire]: wall time
since the start, never ahead of the physics. Tick k runs when the robot clock reaches its
start ``plant.t``, with the firmware's output at that instant; its samples (stamped in
(t_k, t_k + 2 ms]) are sent when the clock reaches their stamps. Link input is handled as it
arrives (the loop waits in ``select`` on the transport, and polls it between any two ticks),
so an echo goes back within the parse-and-encode time, not at the next tick. When the loop
falls behind the wall clock it catches up tick by tick; beyond ``max_lag`` it gives up the
lost time instead (a *slip*, counted), so the robot clock stays continuous and monotonic.
HEARTBEAT goes out every ``heartbeat_period`` and at once when the firmware state changes.

Fault injection: `cut_link` kills the robot's radio (nothing sent, everything received dropped
unread) while the plant and the firmware run on, so its watchdog acts as on a real link loss.

Motion capture is not the robot's: a lab's mocap system sees the robot from outside. With a
``mocap_sink`` the emulator stands in for that system too and hands each plant mocap sample
(robot-clock stamps) to the sink when the robot clock reaches its arrival time; `anchor` maps
the robot clock onto the wall clock for the sink's stamps.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
import select
import threading
import time
from typing import Any, Callable, Protocol, TYPE_CHECKING

from flapping_flight.config import spec
from flapping_flight.datatypes import FloatArray, MocapSample, SensorBatch, TrueState
import numpy as np
from sim_node.link.firmware import Firmware
from sim_node.link.protocol import (Encoder, imu_reports, ImuReport, N_CHANNELS, StreamParser,
                                    usec)
from sim_node.link.transport import open_transport, Transport

if TYPE_CHECKING:
    from sim_node.link.params import EmulatorParams


class TickOutput(Protocol):
    """What one plant tick returns."""

    sensors: SensorBatch
    state: TrueState


class Plant(Protocol):
    """The plant API the emulator drives (`sim_node.plant.simulator.Plant`)."""

    @property
    def t(self) -> float:
        """Simulated time since the last reset [s]."""

    def reset(self, seed: int | None = None) -> TrueState:
        """Start a new run."""

    def step(self, command: FloatArray) -> TickOutput:
        """Advance one control tick under `command` (4,) [V, V, V, -]."""


@dataclass(frozen=True, slots=True)
class EmulatorConfig:
    """Emulator settings (params/hardware.yaml ``robot_emulator.emulator``)."""

    url: str = spec(doc='link URL of the robot side (udpin://, serial://, pty://)')
    seed: int = spec(doc='plant seed of the first run', lo=0)
    max_lag: float = spec(unit='s', doc='lag behind the wall clock beyond which time is '
                          'given up instead of caught up', lo=2.0e-3, hi=1.0)


@dataclass(slots=True)
class EmulatorStats:
    """Counters of one `RobotEmulator.run`."""

    ticks: int = 0
    imu_frames: int = 0   # HIGHRES_IMU frames handed to the transport
    frames_sent: int = 0
    heartbeats: int = 0
    replies: int = 0
    encode_errors: int = 0
    slips: int = 0
    slipped: float = 0.0
    max_lag: float = 0.0
    wall_time: float = 0.0
    plant_time: float = 0.0
    crashed: bool = False
    cut_frames_out: int = 0   # frames not sent while the link was cut
    cut_bytes_in: int = 0     # bytes dropped unread while the link was cut
    link_cuts: int = 0
    commands_applied: list[Any] = field(default_factory=list)

    @property
    def real_time_factor(self) -> float:
        """Return plant time advanced per wall second."""
        return self.plant_time / self.wall_time if self.wall_time > 0.0 else 0.0


class RobotEmulator:
    """Runs a plant behind a link the way the robot's firmware would.

    Parameters
    ----------
    plant
        The plant (`Plant` protocol); reset at the start of `run`.
    transport
        The robot end of the link.
    firmware
        The command rules; its output drives the plant every tick.
    encoder, parser
        MAVLink framing of the robot (sender ids: the robot's; targets: the bridge's).
    config
        Emulator settings.
    heartbeat_period
        HEARTBEAT period [s] (params ``link.heartbeat_period``).
    clock
        Monotonic wall clock [s].
    record_commands
        Keep every applied command as (plant t [s], command (4,)) in the stats (tests).
    mocap_sink
        Called with each plant mocap sample when the robot clock reaches its arrival time.

    """

    def __init__(self, plant: Plant, transport: Transport, firmware: Firmware,
                 encoder: Encoder, parser: StreamParser, config: EmulatorConfig,
                 heartbeat_period: float, clock: Callable[[], float] = time.monotonic,
                 record_commands: bool = False,
                 mocap_sink: Callable[[MocapSample], None] | None = None) -> None:
        self.plant = plant
        self.transport = transport
        self.firmware = firmware
        self.encoder = encoder
        self.parser = parser
        self.config = config
        self.heartbeat_period = heartbeat_period
        self.clock = clock
        self.record_commands = record_commands
        self.stats = EmulatorStats()
        self.state: TrueState | None = None
        self.mocap_sink = mocap_sink
        self._anchor = 0.0
        self._outbox: deque[ImuReport] = deque()
        self._mocap: deque[MocapSample] = deque()
        self._cut = False

    @property
    def anchor(self) -> float:
        """Return the clock reading at robot time 0 [s] (moves forward when time is given up)."""
        return self._anchor

    def robot_time(self) -> float:
        """Return the robot clock [s] (see the module docstring)."""
        return min(self.clock() - self._anchor, self.plant.t)

    def run(self, duration: float | None = None,
            stop: threading.Event | None = None) -> EmulatorStats:
        """Reset the plant and run until `duration` wall seconds pass or `stop` is set.

        One motors-off tick is run and thrown away first (then the plant is reset with the
        same seed), so first-call compilation never stalls the real-time loop.
        """
        self.plant.reset(self.config.seed)
        self.plant.step(np.zeros(N_CHANNELS))
        self.state = self.plant.reset(self.config.seed)
        st = self.stats
        start = self.clock()
        self._anchor = start - self.plant.t
        t0 = self.plant.t
        next_beat = self.plant.t
        beat_state = self.firmware.state
        fd = self.transport.fileno()
        while not (stop is not None and stop.is_set()):
            wall = self.clock()
            if duration is not None and wall - start >= duration:
                break
            now = min(wall - self._anchor, self.plant.t)
            now_us = usec(now)
            while self._outbox and self._outbox[0].time_usec <= now_us:
                # Encoded when sent, so sequence numbers follow the wire order.
                st.imu_frames += self._send_record(self._outbox.popleft())
            while self._mocap and self._mocap[0].t_arrival <= now:
                self.mocap_sink(self._mocap.popleft())
            if now >= next_beat or self.firmware.state != beat_state:
                # A state change (arm, disarm, watchdog cut) is announced at once.
                beat_state = self.firmware.state
                self._send_record(self.firmware.heartbeat())
                st.heartbeats += 1
                next_beat = now + self.heartbeat_period
            if wall - self._anchor >= self.plant.t:
                self._tick(wall)
            # Input is polled between any two ticks, also while catching up, so commands are
            # never left waiting behind a run of late ticks.
            due = min(self.plant.t, next_beat)
            if self._outbox:
                due = min(due, self._outbox[0].time_usec * 1e-6)
            if self._mocap:
                due = min(due, self._mocap[0].t_arrival)
            timeout = max(0.0, due - (self.clock() - self._anchor))
            readable, _, _ = select.select([fd], [], [], timeout)
            if readable:
                self._receive()
        st.wall_time = self.clock() - start
        st.plant_time = self.plant.t - t0
        return st

    def _tick(self, wall: float) -> None:
        st = self.stats
        lag = wall - self._anchor - self.plant.t
        st.max_lag = max(st.max_lag, lag)
        if lag > self.config.max_lag:
            self._anchor += lag
            st.slips += 1
            st.slipped += lag
        t = self.plant.t
        command = self.firmware.output(usec(t))
        if self.record_commands:
            st.commands_applied.append((t, command))
        result = self.plant.step(command)
        self.state = result.state
        st.crashed = st.crashed or bool(result.state.crashed)
        st.ticks += 1
        self._outbox.extend(imu_reports(result.sensors))
        if self.mocap_sink is not None:
            self._mocap.extend(result.sensors.mocap)

    @property
    def link_cut(self) -> bool:
        """Return whether the link is cut (fault injection: the robot's radio is dead)."""
        return self._cut

    def cut_link(self, cut: bool) -> None:
        """Cut (True) or restore (False) the link: while cut nothing is sent or acted on.

        The plant and the firmware run on: without commands its watchdog cuts the motors.
        Callable from a signal handler or another thread.
        """
        if cut and not self._cut:
            self.stats.link_cuts += 1
        self._cut = cut

    def _receive(self) -> None:
        data = self.transport.recv()
        if not data:
            return
        if self._cut:
            self.stats.cut_bytes_in += len(data)
            return
        now_us = usec(self.robot_time())
        for packet in self.parser.feed(data):
            for reply in self.firmware.handle(packet, now_us):
                self._send_record(reply)
                self.stats.replies += 1

    def _send_record(self, record: Any) -> bool:
        try:
            frame = self.encoder.encode(record)
        except ValueError:
            self.stats.encode_errors += 1
            return False
        return self._send(frame)

    def _send(self, frame: bytes) -> bool:
        if self._cut:
            self.stats.cut_frames_out += 1
            return False
        sent = self.transport.send(frame)
        self.stats.frames_sent += sent
        return sent


def build_emulator(plant: Plant, params: EmulatorParams, transport: Transport | None = None,
                   clock: Callable[[], float] = time.monotonic,
                   record_commands: bool = False,
                   mocap_sink: Callable[[MocapSample], None] | None = None) -> RobotEmulator:
    """Return an emulator for `plant` from loaded params (opens ``emulator.url`` if needed)."""
    link = params.link
    return RobotEmulator(
        plant, transport if transport is not None else open_transport(params.emulator.url),
        Firmware(params.firmware, link), Encoder.for_robot(link, params.scale),
        StreamParser(params.scale), params.emulator, link.heartbeat_period, clock=clock,
        record_commands=record_commands, mocap_sink=mocap_sink)
