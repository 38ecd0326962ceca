"""The firmware contract: watchdog, arming, stale and late commands, echo, time sync.

Known answers from params/hardware.yaml (watchdog 50 ms, max command age 20 ms, drift
tolerance 1e-3 s/s, echo every 10 ms): the motors follow the latest command until exactly
50 ms after it and are off 1 us later; a 2 ms tick loop therefore cuts within 50 ms + one tick;
after a cut the robot stays off until it is armed again; replayed and late commands are never
applied.
"""

from flapping_flight.config import load_params
import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from sim_node.link import protocol as p
from sim_node.link.firmware import Firmware, FirmwareState
from sim_node.link.params import load_emulator_params

PARAMS = load_emulator_params()
LINK = PARAMS.link
CFG = PARAMS.firmware
SIM = load_params('sim')['sim']
TICK_US = p.usec(SIM['control_period'])
TIMEOUT_US = p.usec(CFG.watchdog_timeout)
AGE_US = p.usec(CFG.max_command_age)
HOVER = np.array([12.0, 0.5, -0.3, 0.02])
OFFSET = 987_654_321          # the bridge's clock is unrelated to the robot's


def _pkt(record, system=LINK.bridge_system_id, component=LINK.bridge_component_id,
         target=(LINK.robot_system_id, LINK.robot_component_id)) -> p.Packet:
    return p.Packet(system, component, 0, target, record)


def _cmd(fw: Firmware, now: int, stamp: int | None = None, cmd=HOVER) -> list:
    stamp = now + OFFSET if stamp is None else stamp
    return fw.handle(_pkt(p.ActuatorCommand(stamp, np.asarray(cmd, dtype=float))), now)


def _arm(fw: Firmware, now: int, arm: bool = True) -> p.CommandAck:
    (ack,) = fw.handle(_pkt(p.ArmCommand(arm)), now)
    assert ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    return ack


def _armed() -> Firmware:
    fw = Firmware(CFG, LINK)
    _cmd(fw, 1_000)
    assert _arm(fw, 1_500).result == mavlink.MAV_RESULT_ACCEPTED
    return fw


def test_arming_needs_a_live_command_stream_and_motors_follow_commands():
    fw = Firmware(CFG, LINK)
    assert np.all(fw.output(0) == 0.0) and fw.state == FirmwareState.DISARMED
    assert _arm(fw, 100).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert fw.counters.arm_rejected == 1 and fw.state == FirmwareState.DISARMED
    _cmd(fw, 1_000)
    assert np.all(fw.output(2_000) == 0.0)          # a command alone does not spin motors
    assert _arm(fw, 2_500).result == mavlink.MAV_RESULT_ACCEPTED
    np.testing.assert_array_equal(fw.output(4_000), HOVER)
    assert fw.heartbeat() == p.robot_heartbeat(FirmwareState.ARMED, True)
    _cmd(fw, 5_000, cmd=[14.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(fw.output(6_000), [14.0, 0.0, 0.0, 0.0])


def test_watchdog_cuts_exactly_after_the_timeout_and_needs_rearming():
    fw = _armed()
    last = 40_000
    _cmd(fw, last)
    np.testing.assert_array_equal(fw.output(last + TIMEOUT_US), HOVER)
    assert np.all(fw.output(last + TIMEOUT_US + 1) == 0.0)
    assert fw.state == FirmwareState.FAILSAFE and fw.counters.watchdog_cuts == 1
    assert fw.state_since_usec == last + TIMEOUT_US + 1
    hb = fw.heartbeat()
    assert not hb.armed and hb.custom_mode == FirmwareState.FAILSAFE
    assert hb.system_status == mavlink.MAV_STATE_CRITICAL
    # Commands resume: still off until armed again.
    t = last + 200_000
    _cmd(fw, t)
    assert np.all(fw.output(t + 1_000) == 0.0) and fw.state == FirmwareState.FAILSAFE
    assert _arm(fw, t + 1_500).result == mavlink.MAV_RESULT_ACCEPTED
    np.testing.assert_array_equal(fw.output(t + 2_000), HOVER)


def test_a_tick_loop_cuts_within_timeout_plus_one_tick():
    for phase in range(0, TICK_US, 250):         # last command anywhere inside a tick
        fw = _armed()
        last = 10 * TICK_US + phase
        _cmd(fw, last)
        tick = 11 * TICK_US
        while np.any(fw.output(tick) != 0.0):
            tick += TICK_US
        assert TIMEOUT_US < tick - last <= TIMEOUT_US + TICK_US


def test_disarm_cuts_at_the_next_output_and_is_always_accepted():
    fw = _armed()
    _cmd(fw, 3_000)
    assert _arm(fw, 3_100, arm=False).result == mavlink.MAV_RESULT_ACCEPTED
    assert np.all(fw.output(3_200) == 0.0) and fw.state == FirmwareState.DISARMED
    assert _arm(fw, 3_300, arm=False).result == mavlink.MAV_RESULT_ACCEPTED
    assert fw.counters.disarms == 2
    assert _arm(fw, 3_400).result == mavlink.MAV_RESULT_ACCEPTED   # stream still alive


def test_replayed_and_reordered_commands_are_stale():
    fw = _armed()
    _cmd(fw, 10_000, stamp=OFFSET + 10_000, cmd=[15.0, 0, 0, 0])
    assert _cmd(fw, 10_500, stamp=OFFSET + 10_000, cmd=[1.0, 0, 0, 0]) == []   # duplicate
    assert _cmd(fw, 10_600, stamp=OFFSET + 8_000, cmd=[2.0, 0, 0, 0]) == []    # older
    assert fw.counters.stale == 2
    np.testing.assert_array_equal(fw.output(11_000), [15.0, 0, 0, 0])


def test_late_commands_are_rejected_and_do_not_feed_the_watchdog():
    fw = _armed()
    for k in range(1, 20):                    # a steady stream, 0.3 ms transit
        _cmd(fw, 1_000 + k * TICK_US + 300, stamp=OFFSET + 1_000 + k * TICK_US)
    t = 1_000 + 20 * TICK_US
    # Jitter well inside the limit is accepted.
    _cmd(fw, t + 5_000, stamp=OFFSET + t, cmd=[13.0, 0, 0, 0])
    assert fw.counters.late == 0
    # A backlog burst (shorter than the watchdog): stamps newer than the last accepted, but
    # delivered more than 20 ms later than the stream predicts.
    accepted = fw.counters.accepted
    for k in range(1, 10):
        stamp = OFFSET + t + k * TICK_US
        _cmd(fw, stamp - OFFSET + 300 + AGE_US + 1_000, stamp=stamp, cmd=[1.0, 0, 0, 0])
    assert fw.counters.late == 9 and fw.counters.accepted == accepted
    np.testing.assert_array_equal(fw.output(t + 5_000 + TIMEOUT_US), [13.0, 0, 0, 0])
    assert np.all(fw.output(t + 5_000 + TIMEOUT_US + 1) == 0.0)      # watchdog not fed
    assert fw.state == FirmwareState.FAILSAFE


def test_slow_clock_drift_is_not_mistaken_for_lateness():
    fw = _armed()
    # The robot clock runs 500 ppm fast for 100 s: delay grows 50 ms, tolerance is 1000 ppm.
    for k in range(1, 10_000):
        stamp = OFFSET + k * 10_000
        now = int(k * 10_000 * 1.0005) + 300
        _cmd(fw, now, stamp=stamp)
    assert fw.counters.late == 0 and fw.state == FirmwareState.ARMED


def test_a_restarted_bridge_clock_is_heard_after_the_stream_ends():
    fw = _armed()
    _cmd(fw, 5_000, stamp=OFFSET + 5_000)
    t = 5_000 + TIMEOUT_US + 10_000
    fw.poll(t)
    assert fw.state == FirmwareState.FAILSAFE
    _cmd(fw, t, stamp=17)                     # the new bridge's clock starts near zero
    assert fw.latest.time_usec == 17 and fw.counters.stale == 0


def test_echo_rate_content_and_timesync():
    fw = Firmware(CFG, LINK)
    echo_us = p.usec(CFG.echo_period)
    (first,) = _cmd(fw, 1_000, stamp=55)
    assert first == p.CommandEcho(55, first.command, False) and np.all(first.command == 0.0)
    _arm(fw, 1_100)
    echoes = [_cmd(fw, 1_000 + k * TICK_US, stamp=55 + k * TICK_US) for k in range(1, 101)]
    n = sum(len(e) for e in echoes)
    assert n == (100 * TICK_US) // echo_us
    last = [e for e in echoes if e][-1][0]
    assert last.motors_on and np.all(last.command == HOVER)
    (sync,) = fw.handle(_pkt(p.TimeSync(0, 123_456_789)), 7_000)
    assert sync == p.TimeSync(7_000_000, 123_456_789)
    assert fw.handle(_pkt(p.TimeSync(5, 1)), 7_001) == []          # a reply, not a request


def test_foreign_and_unsupported_input_is_ignored_and_counted():
    fw = Firmware(CFG, LINK)
    _cmd(fw, 1_000)
    assert fw.handle(_pkt(p.ArmCommand(True), component=LINK.bridge_component_id + 1), 1_100) == []
    assert fw.handle(_pkt(p.ArmCommand(True), target=(LINK.robot_system_id + 1, 1)), 1_100) == []
    assert fw.counters.foreign == 2 and fw.state == FirmwareState.DISARMED
    (ack,) = fw.handle(_pkt(p.OtherCommand(mavlink.MAV_CMD_NAV_TAKEOFF)), 1_200)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED and fw.counters.unsupported == 1
    assert fw.handle(_pkt(p.ImuReport(1, None, None, np.zeros(3)), target=None), 1_300) == []
    assert fw.counters.ignored == 1
    # Broadcast target 0 is obeyed.
    assert _arm_broadcast(fw, 1_400).result == mavlink.MAV_RESULT_ACCEPTED


def _arm_broadcast(fw: Firmware, now: int) -> p.CommandAck:
    (ack,) = fw.handle(_pkt(p.ArmCommand(True), target=(0, 0)), now)
    return ack
