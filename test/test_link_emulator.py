"""The robot emulator in real time behind UDP loopback and a pty pair, with a fake plant.

A test-side "bridge" arms the robot, streams 500 Hz commands, stops, re-arms and disarms.
Known answers: every IMU sample of every tick arrives once, in order, paced to the wall clock;
the plant applies the commanded channels while armed; after the last accepted command the
motors stop more than 50 ms and at most 50 ms + one tick later (robot clock) and the heartbeat
reports FAILSAFE; commands alone do not restart them; after a disarm they stop at the next
tick; the echo returns the command stamp. A cut link (fault injection) sends nothing and acts
on nothing while the plant and the watchdog run on.
"""

import dataclasses
import multiprocessing
import select
import threading
import time
from types import SimpleNamespace

from flapping_flight.config import load_params
from flapping_flight.datatypes import ImuSample, MagSample, SensorBatch, TrueState
import numpy as np
from pymavlink.dialects.v20 import common as mavlink
import pytest
from sim_node.link import protocol as p
from sim_node.link.emulator import build_emulator
from sim_node.link.firmware import FirmwareState
from sim_node.link.params import load_emulator_params
from sim_node.link.transport import open_transport, PtyTransport, UdpTransport

PARAMS = load_emulator_params()
SIMFILE = load_params('sim')
TICK = SIMFILE['sim']['control_period']
IMU_PERIOD = SIMFILE['sensors']['imu']['period_substeps'] * SIMFILE['sim']['timestep']
TICK_US = p.usec(TICK)
TIMEOUT_US = p.usec(PARAMS.firmware.watchdog_timeout)
HOVER = np.array([12.0, 0.4, -0.2, 0.03])


class FakePlant:
    """The `sim_node.plant` API: one call = one tick; IMU and mag samples at 1 kHz."""

    def __init__(self) -> None:
        self.k = 0
        self.per_tick = int(round(TICK / IMU_PERIOD))

    @property
    def t(self) -> float:
        return self.k * TICK

    def _state(self) -> TrueState:
        z = np.zeros(3)
        return TrueState(self.t, z, np.array([1.0, 0, 0, 0]), z, z, np.zeros(4), np.zeros(4),
                         True, False)

    def reset(self, seed: int | None = None) -> TrueState:
        self.k = 0
        return self._state()

    def step(self, command: np.ndarray) -> SimpleNamespace:
        t0 = self.t
        self.k += 1
        times = [t0 + (j + 1) * IMU_PERIOD for j in range(self.per_tick)]
        # The gyro carries the applied u_z so the bridge side can see what the plant got.
        imu = [ImuSample(t, np.array([command[0], t, 0.0]), np.array([0.0, 0.0, 9.81]))
               for t in times]
        mag = [MagSample(t, np.array([2e-5, 0.0, -4.8e-5])) for t in times]
        return SimpleNamespace(sensors=SensorBatch(imu=imu, mag=mag), state=self._state())


class Bridge:
    """Just enough of the bridge: sends records, collects what the robot sends back."""

    def __init__(self, transport) -> None:
        self.tx = transport
        self.enc = p.Encoder.for_bridge(PARAMS.link, PARAMS.scale)
        self.parser = p.StreamParser(PARAMS.scale)
        self.imu: list[tuple[float, p.ImuReport]] = []
        self.beats: list[p.Heartbeat] = []
        self.acks: list[p.CommandAck] = []
        self.rtt: list[float] = []
        self.echoes: list[p.CommandEcho] = []

    def send(self, record) -> None:
        assert self.tx.send(self.enc.encode(record))

    def command(self, cmd: np.ndarray) -> None:
        self.send(p.ActuatorCommand(time.monotonic_ns() // 1000, cmd))

    def pump(self, seconds: float, command: np.ndarray | None = None) -> None:
        """Receive for `seconds`, sending `command` at 500 Hz if given."""
        end = time.monotonic() + seconds
        next_cmd = time.monotonic()
        while (now := time.monotonic()) < end:
            if command is not None and now >= next_cmd:
                self.command(command)
                next_cmd += TICK
            wait = min(end, next_cmd if command is not None else end) - time.monotonic()
            if select.select([self.tx.fileno()], [], [], max(0.0, wait))[0]:
                arrived = time.monotonic()
                for pkt in self.parser.feed(self.tx.recv()):
                    rec = pkt.record
                    if isinstance(rec, p.ImuReport):
                        self.imu.append((arrived, rec))
                    elif isinstance(rec, p.Heartbeat):
                        self.beats.append(rec)
                    elif isinstance(rec, p.CommandAck):
                        self.acks.append(rec)
                    elif isinstance(rec, p.CommandEcho):
                        self.rtt.append(time.monotonic_ns() / 1000 - rec.time_usec)
                        self.echoes.append(rec)


def _run_robot(robot_side, stop, results) -> None:
    """Child process: run the emulator until `stop`; report an ordered event log and stats."""
    emu = build_emulator(FakePlant(), PARAMS, transport=robot_side, record_commands=True)
    fw = emu.firmware
    # ('tick', t_us, command) / ('state', t_us, new state) / ('accept', t_us)
    events: list[tuple] = []
    output, handle, set_state = fw.output, fw.handle, fw._set_state

    def logged_output(now):
        cmd = output(now)
        events.append(('tick', now, cmd.tolist()))
        return cmd

    def logged_handle(packet, now):
        n = fw.counters.accepted
        out = handle(packet, now)
        if fw.counters.accepted > n:
            events.append(('accept', now))
        return out

    def logged_state(state, now):
        if state != fw.state:
            events.append(('state', now, int(state)))
        set_state(state, now)

    def logged_send(frame):
        if frame[7] == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:   # low byte of the message id
            lateness.append(emu.clock() - emu._anchor - p.decode_frame(
                frame, PARAMS.scale).record.time_usec * 1e-6)
        return send(frame)

    lateness: list[float] = []
    send = robot_side.send
    robot_side.send = logged_send
    fw.output, fw.handle, fw._set_state = logged_output, logged_handle, logged_state
    st = emu.run(stop=stop)
    robot_side.close()
    results.put({'events': events, 'ticks': st.ticks, 'lateness': lateness,
                 'imu_frames': st.imu_frames,
                 'rtf': st.real_time_factor, 'slips': st.slips,
                 'tx_dropped': robot_side.stats.tx_dropped,
                 'counters': dataclasses.asdict(fw.counters)})


@pytest.mark.parametrize('link', ['udp', 'pty'])
def test_emulator_streams_imu_obeys_commands_and_cuts_on_link_loss(link):
    if link == 'udp':
        robot_side = UdpTransport('127.0.0.1', 0, listen=True)
        bridge_side = open_transport(f'udp://127.0.0.1:{robot_side.local_address[1]}')
    else:
        robot_side = PtyTransport()
        bridge_side = open_transport(robot_side.peer_url)
    ctx = multiprocessing.get_context('fork')
    stop, results = ctx.Event(), ctx.Queue()
    child = ctx.Process(target=_run_robot, args=(robot_side, stop, results), daemon=True)
    bridge = Bridge(bridge_side)
    try:
        bridge.send(p.bridge_heartbeat())
        child.start()
        if link == 'udp':
            robot_side.close()            # the child owns the robot end now
        # Over UDP the robot hears of its peer from the bridge's heartbeat; the robot's first
        # heartbeat may go out before that and is dropped: wait for the next one.
        bridge.pump(PARAMS.link.heartbeat_period * 1.5)
        assert bridge.beats and bridge.beats[-1].custom_mode == FirmwareState.DISARMED
        bridge.pump(0.05, HOVER)
        bridge.send(p.ArmCommand(True))
        bridge.pump(0.4, HOVER)
        bridge.pump(0.15)                                  # the link goes quiet
        assert bridge.beats[-1].custom_mode == FirmwareState.FAILSAFE
        assert not bridge.beats[-1].armed
        bridge.pump(0.05, HOVER)                           # commands alone: still off
        bridge.send(p.ArmCommand(True))
        bridge.pump(0.1, HOVER)
        bridge.send(p.ArmCommand(False))
        bridge.pump(0.05, HOVER)
        assert bridge.beats[-1].custom_mode == FirmwareState.DISARMED
        stop.set()
        out = results.get(timeout=10.0)
        child.join(10.0)
    finally:
        stop.set()
        if child.is_alive():
            child.kill()
        bridge_side.close()
        robot_side.close()
    assert child.exitcode == 0
    events = out['events']
    # Invariants over the robot's ordered log: the motors run exactly while ARMED, with the
    # latest command; each FAILSAFE came 50 ms + at most one tick after the last accepted
    # command; each disarm stops the motors at the next tick. (A stall of the bridge process
    # on a loaded machine may add a cut: the same rules hold for it.)
    state, last_accept, ticks_on, pending_off = FirmwareState.DISARMED, None, 0, None
    transitions = []
    for ev in events:
        if ev[0] == 'accept':
            last_accept = ev[1]
        elif ev[0] == 'state':
            state = ev[2]
            transitions.append(ev[2])
            if state == FirmwareState.FAILSAFE:
                assert TIMEOUT_US < ev[1] - last_accept <= TIMEOUT_US + TICK_US
            if state == FirmwareState.DISARMED:
                pending_off = ev[1]
        else:
            on = any(c != 0.0 for c in ev[2])
            assert on == (state == FirmwareState.ARMED), ev
            if on:
                np.testing.assert_allclose(ev[2], HOVER, atol=1e-6)
                ticks_on += 1
            if pending_off is not None:
                assert ev[1] - pending_off <= TICK_US
                pending_off = None
    assert transitions[:2] == [FirmwareState.ARMED, FirmwareState.FAILSAFE]
    assert transitions.count(FirmwareState.ARMED) == 2
    assert transitions[-1] == FirmwareState.DISARMED
    assert ticks_on > 0.5 * (0.4 + 0.1) / TICK
    ok = mavlink.MAV_RESULT_ACCEPTED
    assert [a.result for a in bridge.acks] == [ok, ok, ok]
    # Every IMU sample arrived once and in order, or its loss is counted by the robot.
    stamps = [r.time_usec for _, r in bridge.imu]
    step = p.usec(IMU_PERIOD)
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert all(s % step == 0 for s in stamps) and bridge.parser.stats.bad_frames == 0
    missing = stamps[-1] // step - len(stamps)
    assert missing <= out['tx_dropped']
    assert bridge.parser.stats.seq_lost <= out['tx_dropped']
    pumped = PARAMS.link.heartbeat_period * 1.5 + 0.05 + 0.4 + 0.15 + 0.05 + 0.1 + 0.05
    assert len(stamps) > 0.9 * pumped / IMU_PERIOD
    # Paced to the wall clock: a sample never leaves before its stamp (the two samples of a
    # tick are not sent as a burst at the tick start), and typically well within a tick after
    # it (about 0.1 ms on an idle machine; CPU contention adds scheduling delays).
    late = np.array(out['lateness'])
    assert len(late) >= out['imu_frames'] and np.all(late >= 0.0)
    assert np.median(late) < TICK
    assert 0.9 < out['rtf'] < 1.05
    # The plant got the commanded channels while armed (echoed through the gyro x).
    applied = [r.gyro[0] for _, r in bridge.imu]
    assert set(applied) <= {0.0, HOVER[0]} and HOVER[0] in applied
    # Echoes: stamps come back, the content is what the motors apply.
    assert len(bridge.rtt) > 0.5 * (0.05 + 0.4 + 0.05 + 0.1 + 0.05) / PARAMS.firmware.echo_period
    assert np.percentile(bridge.rtt, 50) < 5_000               # us; measured ~0.3 ms
    assert any(e.motors_on and np.allclose(e.command, HOVER, atol=1e-6) for e in bridge.echoes)
    assert out['counters']['stale'] == 0 and out['counters']['arms'] == 2


def test_a_cut_link_sends_nothing_hears_nothing_and_the_watchdog_acts():
    robot_side = UdpTransport('127.0.0.1', 0, listen=True)
    bridge = Bridge(open_transport(f'udp://127.0.0.1:{robot_side.local_address[1]}'))
    emu = build_emulator(FakePlant(), PARAMS, transport=robot_side)
    stop = threading.Event()
    runner = threading.Thread(target=emu.run, kwargs={'stop': stop}, daemon=True)
    try:
        bridge.send(p.bridge_heartbeat())
        runner.start()
        bridge.pump(0.1, HOVER)
        bridge.send(p.ArmCommand(True))
        end = time.monotonic() + 5.0          # a loaded machine may take its time
        while not (bridge.imu and bridge.imu[-1][1].gyro[0] == HOVER[0]):
            assert time.monotonic() < end, 'the motors never ran'
            bridge.pump(0.05, HOVER)
        emu.cut_link(True)
        bridge.pump(0.02)
        n_imu, accepted = len(bridge.imu), emu.firmware.counters.accepted
        bridge.pump(0.2, HOVER)                       # commands into a dead radio
        assert len(bridge.imu) == n_imu and emu.firmware.counters.accepted == accepted
        assert emu.firmware.state == FirmwareState.FAILSAFE     # the watchdog cut the motors
        emu.cut_link(False)
        n_beats = len(bridge.beats)
        bridge.pump(PARAMS.link.heartbeat_period * 1.5, HOVER)
        assert len(bridge.imu) > n_imu + 50 and bridge.imu[-1][1].gyro[0] == 0.0
        assert len(bridge.beats) > n_beats
        assert bridge.beats[-1].custom_mode == FirmwareState.FAILSAFE
    finally:
        stop.set()
        runner.join(5.0)
        robot_side.close()
        bridge.tx.close()
    st = emu.stats
    assert st.link_cuts == 1 and st.cut_frames_out > 150 and st.cut_bytes_in > 0
    assert emu.firmware.counters.watchdog_cuts == 1
