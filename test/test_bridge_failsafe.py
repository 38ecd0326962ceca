"""Link cut mid-hover, through the link's pure cores: plant, firmware, wire, bridge and stack.

No ROS and no sockets, but every record crosses the real MAVLink encoding both ways: the robot
(plant behind `Firmware`) streams HIGHRES_IMU frames that reach the bridge (`LinkBridge`) 0.3 ms
later; the bridge's samples are cut into 2 ms ticks on their stamps, as the event-driven MARG
node does, and the flight stack (`FlightStack`) runs one tick per closed tick; its commands go
back through `LinkBridge.command` and reach the firmware 1 ms after the data (so the command
from tick k's data drives tick k+2, the graph's pipeline). The graph clock is the system clock
(an epoch offset), the robot's starts at 0. Mocap comes on its own path, as from an external
driver, and is not cut.

Known answers: the robot is armed, takes off and hovers at the sequencer's altitude; after the
cut the firmware stops the motors more than the watchdog time and at most one tick after the
last command it accepted; the bridge reports the link lost within ``link_timeout`` (+ one
tick) of the last frame; the missing samples it then delivers keep the stack ticking, the MARG
filter turns unhealthy and the supervisor goes to FAILSAFE within ``link_timeout`` +
``imu_timeout`` + the bridged ticks, and from then on commands motors off; no exception.
"""

from flapping_flight.control import Mode
from flapping_flight.datatypes import MocapSample
from flapping_flight.stack import FlightStack, load_stack_config
import numpy as np
import pytest
from sim_node.link import protocol as p
from sim_node.link.bridge import LinkBridge, LinkState
from sim_node.link.firmware import Firmware, FirmwareState
from sim_node.link.params import load_bridge_params, load_emulator_params
from sim_node.plant import load_plant_config, Plant

EPOCH_NS = 1_797_000_000_000_000_000       # graph clock (system time) at robot time 0
UPLINK_NS = 300_000                         # IMU frame transit [ns]
DOWNLINK_NS = 700_000                       # stack compute + command transit after the data [ns]
T_ARM, T_TAKEOFF, T_CUT, T_END = 0.3, 0.6, 4.0, 4.4   # robot time [s]


class TickCutter:
    """Close 2 ms ticks on the sample stamps: tick k closes once its last sample has come."""

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self.k: int | None = None
        self.imu: list = []
        self.mag: list = []
        self.spacing_ns: int | None = None
        self.newest_ns: int | None = None

    def add(self, imu: list, mag: list) -> list[tuple[float, list, list]]:
        closed = []
        for s, m in zip(imu, mag):
            ns = int(round(s.t * 1e9))
            if self.newest_ns is not None:
                gap = ns - self.newest_ns
                self.spacing_ns = gap if self.spacing_ns is None else min(self.spacing_ns, gap)
            self.newest_ns = ns
            k = ns // self.period_ns
            if self.k is None:
                self.k = k
            while k > self.k:
                closed.append(self._close())
            self.imu.append(s)
            self.mag.append(m)
            if self.spacing_ns is not None and ns + self.spacing_ns >= (self.k + 1) * \
                    self.period_ns:
                closed.append(self._close())
        return closed

    def _close(self) -> tuple[float, list, list]:
        out = ((self.k + 1) * self.period_ns * 1e-9, self.imu, self.mag)
        self.k += 1
        self.imu, self.mag = [], []
        return out


def test_link_cut_mid_hover_stops_the_motors_and_the_stack_fails_safe():
    emu, bpar = load_emulator_params(), load_bridge_params()
    plant_cfg, stack_cfg = load_plant_config(), load_stack_config()
    period = plant_cfg.sim.control_period
    period_ns = int(round(period * 1e9))
    plant = Plant(plant_cfg, seed=0)
    plant.reset(seed=0)
    firmware = Firmware(emu.firmware, emu.link)
    robot_enc, robot_rx = p.Encoder.for_robot(emu.link, emu.scale), p.StreamParser(emu.scale)
    bridge = LinkBridge(bpar.bridge, bpar.link, bpar.scale)
    stack = FlightStack(stack_cfg)
    cutter = TickCutter(period_ns)
    downlink: list[tuple[int, bytes]] = []      # (robot ns of arrival, frame)
    mocap_queue: list[MocapSample] = []
    motors: list[tuple[float, bool]] = []
    stack_log: list[tuple[float, Mode, tuple]] = []
    lost_at = hover_z = t_failsafe = None
    takeoff_ok = False
    for j in range(int(round(T_END / period))):
        t0_ns, t1_ns = j * period_ns, (j + 1) * period_ns
        linked = t0_ns < T_CUT * 1e9
        for when, frame in [d for d in downlink if d[0] <= t0_ns]:
            downlink.remove((when, frame))
            if when > T_CUT * 1e9:
                continue                                 # the cut takes both directions
            for packet in robot_rx.feed(frame):
                firmware.handle(packet, when // 1000)
        command = firmware.output(t0_ns // 1000)
        motors.append((t0_ns * 1e-9, bool(np.any(command != 0.0))))
        result = plant.step(command)
        arrival = t1_ns + UPLINK_NS
        received = bridge.receive(b''.join(robot_enc.encode(r) for r in p.imu_reports(
            result.sensors)), arrival, EPOCH_NS + arrival) if linked else None
        if bridge.poll(arrival) is not None:
            lost_at = arrival
        missing = bridge.fill(EPOCH_NS + arrival)
        imu = (received.imu if received else []) + missing.imu
        mag = (received.mag if received else []) + missing.mag
        mocap_queue += [MocapSample(m.t_capture + EPOCH_NS * 1e-9, m.t_arrival + EPOCH_NS * 1e-9,
                                    m.position, m.quat) for m in result.sensors.mocap]
        for t_end, tick_imu, tick_mag in cutter.add(imu, mag):
            due = [m for m in mocap_queue if m.t_arrival <= t_end]
            mocap_queue = [m for m in mocap_queue if m.t_arrival > t_end]
            out = stack.step(t_end, tick_imu, tick_mag, due)
            sup = stack.supervisor
            stack_log.append((t_end - EPOCH_NS * 1e-9, sup.mode, out.command))
            if not takeoff_ok and t0_ns >= T_TAKEOFF * 1e9:
                takeoff_ok, _ = sup.takeoff(t_end)
            if t_failsafe is None and sup.mode == Mode.FAILSAFE:
                t_failsafe = t_end - EPOCH_NS * 1e-9
            sent = arrival + DOWNLINK_NS
            frame, _ = bridge.command(np.array(out.command), t_end, sent, EPOCH_NS + sent)
            if frame is not None and linked:
                downlink.append((sent, frame))
        if linked and abs(t0_ns - T_ARM * 1e9) < period_ns / 2:
            downlink.append((arrival + DOWNLINK_NS, bridge.arm_frame(True)))
        if abs(t0_ns - (T_CUT - 0.1) * 1e9) < period_ns / 2:
            hover_z = result.state.position[2]
    hover_altitude = stack_cfg.controller.reference.sequencer.hover_altitude
    # Before the cut: armed, took off, hovering at the altitude.
    assert takeoff_ok and firmware.counters.arms == 1
    assert hover_z == pytest.approx(hover_altitude, abs=0.03)
    modes_before = [m for t, m, _ in stack_log if T_CUT - 0.2 < t < T_CUT]
    assert modes_before and set(modes_before) == {Mode.HOVER}
    # The robot: motors off more than the watchdog and at most a tick after the last command.
    last_cmd = firmware.last_command_usec * 1e-6
    assert T_CUT - 3 * period < last_cmd <= T_CUT
    t_off = next(t for t, on in motors if t > last_cmd and not on)
    assert emu.firmware.watchdog_timeout < t_off - last_cmd <= \
        emu.firmware.watchdog_timeout + period + 1e-9
    assert all(not on for t, on in motors if t >= t_off)
    assert firmware.state == FirmwareState.FAILSAFE and firmware.counters.watchdog_cuts == 1
    # The bridge: lost within the timeout (polled once per tick) of the last frame.
    last_frame = bridge.last_heard_ns
    assert bridge.state == LinkState.LOST and lost_at is not None
    assert bpar.bridge.link_timeout < (lost_at - last_frame) * 1e-9 <= \
        bpar.bridge.link_timeout + period + 1e-9
    assert bridge.counters.missing_samples > 0 and bridge.counters.link_down > 0
    # The stack: FAILSAFE from the missing samples, then motors off for good.
    assert t_failsafe is not None
    sup_cfg = stack_cfg.controller.supervisor
    bound = (bpar.bridge.link_timeout + stack_cfg.marg.imu_timeout
             + (sup_cfg.nonfinite_attitude_ticks + 3) * period)
    assert 0.0 < t_failsafe - T_CUT <= bound, (t_failsafe - T_CUT, bound)
    assert 'attitude' in stack.supervisor.reason
    after = [cmd for t, m, cmd in stack_log if t >= t_failsafe]
    assert after and all(cmd == (0.0, 0.0, 0.0, 0.0) for cmd in after)
