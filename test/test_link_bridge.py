"""The bridge's link logic (`sim_node.link.bridge`) on synthetic traffic, without ROS.

Known answers: IMU stamps map onto the graph clock at the robot's sampling instants plus the
smallest transit delay (never later than the arrival, intervals kept, a +-100 ppm crystal
followed); commands are rejected exactly at ``max_command_age`` (stale and future), when
reordered and while the link is down, and forwarded ones carry strictly increasing wire stamps
and the command within the scale's quantum; the link is lost exactly after ``link_timeout`` of
silence, missing (NaN) samples continue the stream on the robot's spacing while it is lost, and
it is back at the next good frame; a restarted robot clock restarts the map; fuzzed
bytes never raise, never deliver a sample, never raise the link, and are all counted; the
health window gives the IMU rate and round-trip percentiles of known traffic. Toward the robot,
fuzz and bit-flipped command and arm frames never reach the firmware: the motors never run.
"""

import math

from flapping_flight.config import load_params
import numpy as np
from pymavlink.dialects.v20 import common as mavlink
import pytest
from sim_node.link import protocol as p
from sim_node.link.bridge import ClockMap, LinkBridge, LinkState
from sim_node.link.firmware import Firmware, FirmwareState
from sim_node.link.params import load_bridge_params, load_emulator_params

PARAMS = load_bridge_params()
CFG = PARAMS.bridge
SIM = load_params('sim')
IMU_US = p.usec(SIM['sensors']['imu']['period_substeps'] * SIM['sim']['timestep'])
EPOCH_NS = 1_797_000_000_000_000_000        # a system-clock time: the graph's clock on hardware
HOVER = np.array([12.0, 0.4, -0.2, 0.03])


def _robot() -> p.Encoder:
    return p.Encoder.for_robot(PARAMS.link, PARAMS.scale)


def _imu(enc: p.Encoder, t_us: int) -> bytes:
    return enc.encode(p.ImuReport(t_us, np.array([0.1, -0.2, 0.3]), np.array([0.0, 0.0, 9.81]),
                                  np.array([2e-5, 0.0, -4.8e-5])))


def _up(bridge: LinkBridge, enc: p.Encoder, mono_ns: int = 0) -> None:
    bridge.receive(_imu(enc, 1000), mono_ns, EPOCH_NS + mono_ns)
    assert bridge.state == LinkState.UP


def test_clock_map_keeps_the_robot_intervals_and_follows_crystal_drift():
    rng = np.random.default_rng(3)
    for ppm in (-100.0, 0.0, 100.0):
        cmap = ClockMap(CFG.clock_drift_tolerance)
        n = 20000                                            # 20 s at 1 kHz
        robot_us = np.arange(n) * IMU_US
        true_ns = EPOCH_NS + (robot_us * 1000 * (1.0 + ppm * 1e-6)).astype(np.int64)
        delay_ns = 300_000 + rng.exponential(150_000, n).astype(np.int64)   # >= 0.3 ms
        arrival = true_ns + delay_ns
        stamps = np.array([cmap.update(int(r), int(a)) for r, a in zip(robot_us, arrival)])
        assert np.all(stamps <= arrival)                     # never later than the arrival
        # After a second the offset sits on the lower envelope of the delay: the stamp is the
        # true sampling instant plus the minimum delay, within the creep allowance and the
        # crystal drift it follows.
        err = (stamps - true_ns - delay_ns.min())[1000:] * 1e-9
        assert np.all(np.abs(err) < 1.0e-4), (ppm, np.abs(err).max())
        dt = np.diff(stamps[1000:]) * 1e-9
        assert np.median(dt) == pytest.approx(IMU_US * 1e-6, rel=2e-3)


def test_clock_map_follows_a_robot_clock_step_but_not_a_host_stall():
    cmap = ClockMap(CFG.clock_drift_tolerance, CFG.clock_step, CFG.clock_step_samples)
    delay = 300_000                                          # ns, steady transit delay
    step = 26_000_000                                        # a 26 ms emulator stall
    n = 3000
    robot_us = np.arange(n) * IMU_US
    arrival = EPOCH_NS + robot_us * 1000 + delay
    arrival[1500:] += step                                   # the robot clock fell behind
    # A host stall before it: 30 samples delivered late in one burst, then on time again.
    burst = slice(700, 730)
    arrival[burst] = arrival[729] + 30_000_000
    stamps = np.array([cmap.update(int(r), int(a)) for r, a in zip(robot_us, arrival)])
    assert cmap.steps == 1
    lag = (arrival - stamps) * 1e-6                          # ms: arrival minus stamp
    assert np.all(lag[750:1500] < 0.4)                       # the burst stepped nothing
    steps_at = 1500 + CFG.clock_step_samples
    assert np.all(lag[steps_at:] < 0.4), lag[steps_at:].max()  # re-anchored at once
    assert np.all(np.diff(stamps[steps_at:]) == IMU_US * 1000)
    assert CFG.clock_step_samples * IMU_US * 1e-6 < 0.1      # within 0.1 s of the step


def test_imu_frames_become_samples_stamped_on_the_graph_clock():
    bridge, enc = LinkBridge(CFG, PARAMS.link, PARAMS.scale), _robot()
    assert bridge.state == LinkState.WAITING
    got = bridge.receive(_imu(enc, 100_000) + _imu(enc, 101_000), 0, EPOCH_NS)
    assert got.events == ['link up']
    assert [s.t for s in got.imu] == [EPOCH_NS * 1e-9 - 1e-3, EPOCH_NS * 1e-9]
    assert [m.t for m in got.mag] == [s.t for s in got.imu]
    np.testing.assert_allclose(got.imu[0].accel, [0.0, 0.0, 9.81], rtol=2 ** -23)
    np.testing.assert_allclose(got.mag[0].field, [2e-5, 0.0, -4.8e-5], rtol=2 ** -23)
    # Duplicated or reordered samples are dropped; a clock step back beyond the link timeout
    # is a restarted robot: the map restarts and the stamps go on after the old ones.
    again = bridge.receive(_imu(enc, 101_000) + _imu(enc, 90_000), 10**6, EPOCH_NS + 10**6)
    assert again.imu == [] and bridge.counters.imu_out_of_order == 2
    restart = bridge.receive(_imu(enc, 0), 2_000_000, EPOCH_NS + 2_000_000)
    assert bridge.counters.robot_restarts == 1 and 'restarted' in restart.events[0]
    assert restart.imu[0].t == pytest.approx((EPOCH_NS + 2_000_000) * 1e-9, abs=1e-9)
    # With a monotonic graph clock the stamps can only increase; when the system clock steps
    # back (NTP), a stamp that would go back is dropped and counted, never published.
    step_back = bridge.receive(_imu(enc, 1000), 0, EPOCH_NS + 2_000_000 - 5_000_000)
    assert step_back.imu == [] and bridge.counters.stamp_backsteps == 1
    later = bridge.receive(_imu(enc, 8000), 0, EPOCH_NS + 4_000_000)
    assert later.imu[0].t == pytest.approx((EPOCH_NS + 4_000_000) * 1e-9, abs=1e-9)


def test_commands_are_checked_against_their_stamp_and_the_link():
    bridge, enc = LinkBridge(CFG, PARAMS.link, PARAMS.scale), _robot()
    now = EPOCH_NS + 10**9
    frame, why = bridge.command(HOVER, now * 1e-9, 0, now)
    assert frame is None and why == 'link_down'              # nothing heard yet
    _up(bridge, enc)
    age = CFG.max_command_age
    cases = [(now * 1e-9 - age * 1.01, 'stale'), (now * 1e-9 + age * 1.01, 'future'),
             (now * 1e-9 - age * 0.99, ''), (now * 1e-9 - age * 0.5, ''),
             (now * 1e-9 - age * 0.7, 'reordered'), (now * 1e-9 - age * 0.5, '')]
    wire = []
    parser = p.StreamParser(PARAMS.scale)
    for i, (stamp, want) in enumerate(cases):
        frame, why = bridge.command(HOVER, stamp, 5_000_000, now)   # same bridge microsecond
        assert why == want, (i, why, want)
        if frame is not None:
            (packet,) = parser.feed(frame)
            assert packet.target == (PARAMS.link.robot_system_id, PARAMS.link.robot_component_id)
            assert np.all(np.abs(packet.record.command - HOVER) <= PARAMS.scale.quantum())
            wire.append(packet.record.time_usec)
    assert wire == [5000, 5001, 5002]                        # strictly increasing
    c = bridge.counters
    assert (c.forwarded, c.stale, c.future, c.reordered, c.link_down) == (3, 1, 1, 1, 1)
    assert c.rejected == 4


def test_link_is_lost_exactly_after_the_timeout_and_back_at_the_next_frame():
    bridge, enc = LinkBridge(CFG, PARAMS.link, PARAMS.scale), _robot()
    bridge.receive(_imu(enc, 1000) + _imu(enc, 1000 + IMU_US), 0, EPOCH_NS)
    timeout_ns = int(CFG.link_timeout * 1e9)
    assert bridge.next_deadline_ns(0) <= timeout_ns + 1
    assert bridge.poll(timeout_ns) is None
    assert bridge.fill_period is None and bridge.fill(EPOCH_NS + timeout_ns).imu == []
    event = bridge.poll(timeout_ns + 1000)
    assert event.startswith('link lost') and bridge.state == LinkState.LOST
    assert bridge.poll(timeout_ns + 2000) is None and bridge.counters.link_losses == 1
    # While lost, missing samples continue the stream on the robot's spacing up to now.
    assert bridge.fill_period == IMU_US * 1e-6
    missing = bridge.fill(EPOCH_NS + timeout_ns + 500_000)
    n = (timeout_ns + 500_000) // (IMU_US * 1000)
    assert len(missing.imu) == len(missing.mag) == n
    assert np.all(np.isnan(missing.imu[0].gyro)) and np.all(np.isnan(missing.mag[-1].field))
    np.testing.assert_allclose([s.t - EPOCH_NS * 1e-9 for s in missing.imu],
                               (np.arange(n) + 1) * IMU_US * 1e-6, atol=1e-6)
    assert bridge.fill(EPOCH_NS + timeout_ns + 600_000).imu == []
    now = EPOCH_NS + timeout_ns
    assert bridge.command(HOVER, now * 1e-9, timeout_ns + 3000, now) == (None, 'link_down')
    level, message, values = bridge.health(timeout_ns + 4000)
    assert level == 2 and values['link'] == 'lost' and 'not forwarded' in message
    assert values['last_heard_age_ms'] == pytest.approx(CFG.link_timeout * 1e3, abs=0.01)
    back = bridge.receive(_imu(enc, 99_000), 10**9, EPOCH_NS + 10**9)
    assert back.events == ['link back'] and bridge.state == LinkState.UP
    assert back.imu[0].t == (EPOCH_NS + 10**9) * 1e-9 and bridge.fill_period is None
    assert bridge.command(HOVER, (EPOCH_NS + 10**9) * 1e-9, 10**9, EPOCH_NS + 10**9)[1] == ''


def test_heartbeats_acks_and_foreign_frames():
    bridge, enc = LinkBridge(CFG, PARAMS.link, PARAMS.scale), _robot()
    period_ns = int(PARAMS.link.heartbeat_period * 1e9)
    beats = [bridge.heartbeat(t) for t in (0, period_ns - 1, period_ns)]
    assert beats[0] is not None and beats[1] is None and beats[2] is not None
    (hb,) = p.StreamParser(PARAMS.scale).feed(beats[0])
    assert (hb.system, hb.component) == (PARAMS.link.bridge_system_id,
                                         PARAMS.link.bridge_component_id)
    assert hb.record.mav_type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    data = (enc.encode(p.robot_heartbeat(FirmwareState.ARMED, True))
            + enc.encode(p.CommandAck(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                      mavlink.MAV_RESULT_ACCEPTED))
            + enc.encode(p.robot_heartbeat(FirmwareState.FAILSAFE, False)))
    stranger = p.Encoder(PARAMS.scale, 7, 1, 1, 191)
    data += _imu(stranger, 1000) + stranger.encode(p.robot_heartbeat(FirmwareState.ARMED, True))
    got = bridge.receive(data, 1, EPOCH_NS)
    assert got.events == ['link up', 'robot unknown -> ARMED', 'robot ARMED -> FAILSAFE']
    assert [a.result for a in got.acks] == [mavlink.MAV_RESULT_ACCEPTED]
    assert got.imu == [] and bridge.counters.foreign == 2
    assert bridge.robot_state == FirmwareState.FAILSAFE
    (arm,) = p.StreamParser(PARAMS.scale).feed(bridge.arm_frame(True))
    assert arm.record == p.ArmCommand(True)


def test_fuzzed_bytes_are_counted_and_never_acted_on():
    rng = np.random.default_rng(8)
    bridge = LinkBridge(CFG, PARAMS.link, PARAMS.scale)
    total = 0
    for _ in range(400):
        junk = rng.integers(0, 256, int(rng.integers(1, 600)), dtype=np.uint8).tobytes()
        if rng.random() < 0.5:
            junk = bytes([p.STX]) + junk                     # a frame start, then garbage
        total += len(junk)
        got = bridge.receive(junk, 0, EPOCH_NS)
        assert got.imu == [] and got.mag == [] and got.acks == [] and got.events == []
    st = bridge.parser.stats
    assert bridge.state == LinkState.WAITING and bridge.counters.frames == 0
    assert st.frames == 0 and st.bad_frames > 0
    assert st.junk_bytes + bridge.parser.pending == total
    # Good frames after (and between) the garbage are all found.
    enc = _robot()
    good = b''.join(_imu(enc, 1000 * (k + 1)) + rng.integers(0, 256, 50, dtype=np.uint8)
                    .tobytes() for k in range(50))
    got = bridge.receive(good + _imu(enc, 51_000), 0, EPOCH_NS)
    assert len(got.imu) == 51 and bridge.state == LinkState.UP
    _, _, values = bridge.health(0)
    assert values['bad_frames'] == st.bad_frames and values['crc_errors'] == st.crc_errors


def test_health_window_rates_round_trips_and_levels():
    bridge, enc = LinkBridge(CFG, PARAMS.link, PARAMS.scale), _robot()
    bridge.health(0)                                          # opens the window
    rtts_ms = np.linspace(0.2, 2.2, 101)                      # p99 = 2.18 ms, mean 1.2 ms
    for k in range(500):
        mono = k * IMU_US * 1000
        bridge.receive(_imu(enc, (k + 1) * IMU_US), mono, EPOCH_NS + mono)
    for k, rtt in enumerate(rtts_ms):
        mono = 10**9 + k
        sent_us = (mono - int(rtt * 1e6)) // 1000
        bridge.receive(enc.encode(p.CommandEcho(sent_us, HOVER, True)), mono, EPOCH_NS)
    level, message, v = bridge.health(2 * 10**9)
    assert (level, message) == (0, 'link up')
    assert v['imu_rate_hz'] == pytest.approx(250.0)
    assert v['echoes_in_window'] == 101
    assert v['rtt_p99_ms'] == pytest.approx(rtts_ms[99], abs=2e-3)
    assert v['rtt_mean_ms'] == pytest.approx(1.2, abs=2e-3)
    assert v['latency_ms'] == pytest.approx(0.6, abs=1e-3)
    level, _, v = bridge.health(3 * 10**9)                    # a new, empty window
    assert v['imu_rate_hz'] == 0.0 and math.isnan(v['rtt_p99_ms'])
    bridge.receive(b'\xfd' + bytes(40), 3 * 10**9, EPOCH_NS)
    level, message, _ = bridge.health(4 * 10**9)
    assert level == 1 and message.startswith('1 bad frames')


def test_fuzz_toward_the_robot_never_moves_its_motors():
    emu = load_emulator_params()
    fw = Firmware(emu.firmware, emu.link)
    parser = p.StreamParser(emu.scale)
    bridge_enc = p.Encoder.for_bridge(emu.link, emu.scale)
    rng = np.random.default_rng(13)
    corrupted = 0
    now_us = 0
    for i in range(600):
        now_us += 1000
        if i % 3 == 0:       # a real command or arm request with one bit flipped
            rec = p.ActuatorCommand(now_us, HOVER) if i % 2 else p.ArmCommand(True)
            frame = bytearray(bridge_enc.encode(rec))
            frame[p.HEADER_LEN + int(rng.integers(0, frame[1]))] ^= 1 << int(rng.integers(8))
            data = bytes(frame)
            corrupted += 1
        else:
            data = bytes([p.STX]) + rng.integers(0, 256, int(rng.integers(1, 300)),
                                                 dtype=np.uint8).tobytes()
        for packet in parser.feed(data):
            fw.handle(packet, now_us)
        assert not np.any(fw.output(now_us))
    st = parser.stats
    assert st.frames == 0 and st.crc_errors >= corrupted and st.bad_frames >= 600
    assert fw.counters.commands == fw.counters.arms == 0
    assert fw.state == FirmwareState.DISARMED
