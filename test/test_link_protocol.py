"""The link's message mapping: round trips within the documented quantisation, content checks.

Known answers: every float field arrives within ``2**-24 * |v|`` (float32 rounding), a command
channel within ``h * 2**-24`` of its scale, stamps exactly; the command box of sim.yaml maps
exactly onto [-1, 1]; frames whose content breaks the contract are rejected with their kind.
"""

from pathlib import Path

from flapping_flight.config import ConfigError, load_params, resolve
from flapping_flight.datatypes import ImuSample, MagSample, SensorBatch
import numpy as np
from pymavlink.dialects.v20 import common as mavlink
import pytest
from sim_node.link import protocol as p
from sim_node.link.params import load_bridge_params, load_command_scale, load_emulator_params

Q = p.FLOAT32_QUANTUM
SIM = load_params('sim')['sim']['command']
SCALE = p.CommandScale.from_bounds(SIM['lower'], SIM['upper'])
LINK = load_emulator_params().link


def _robot() -> p.Encoder:
    return p.Encoder.for_robot(LINK, SCALE)


def _bridge() -> p.Encoder:
    return p.Encoder.for_bridge(LINK, SCALE)


def _within(got: np.ndarray, want: np.ndarray, rel: float) -> bool:
    got, want = np.asarray(got), np.asarray(want)
    return bool(np.all(np.abs(got - want) <= rel * np.abs(want) + 1e-300))


def test_scale_maps_the_sim_command_box_onto_unit_interval():
    lower, upper = np.array(SIM['lower']), np.array(SIM['upper'])
    for corner, want in ((lower, -1.0), (upper, 1.0)):
        controls, clamped = SCALE.to_controls(corner)
        assert not clamped
        np.testing.assert_allclose(controls, want, atol=1e-15)
    mid, _ = SCALE.to_controls((lower + upper) / 2)
    np.testing.assert_allclose(mid, 0.0, atol=1e-15)
    # The documented numbers of the module docstring.
    assert SCALE.center == (9.0, 0.0, 0.0, 0.0)
    assert SCALE.half_range == (9.0, 3.0, 3.5, 0.15)
    assert load_command_scale() == SCALE


def test_command_round_trip_within_scale_quantum():
    rng = np.random.default_rng(1)
    lower, upper = np.array(SIM['lower']), np.array(SIM['upper'])
    enc = _bridge()
    for i in range(500):
        cmd = lower + (upper - lower) * rng.random(4)
        stamp = int(rng.integers(0, 2 ** 63))
        pkt = p.decode_frame(enc.encode(p.ActuatorCommand(stamp, cmd)), SCALE)
        assert pkt.record.time_usec == stamp
        err = np.abs(pkt.record.command - cmd)
        assert np.all(err <= SCALE.quantum() * 1.0001 + 1e-12), (cmd, err)
        assert pkt.target == (LINK.robot_system_id, LINK.robot_component_id)
        assert (pkt.system, pkt.component) == (LINK.bridge_system_id, LINK.bridge_component_id)
        assert pkt.seq == i % 256
    # The quantum is the float32 one: far below the command noise of sim.yaml.
    assert np.all(SCALE.quantum() < 1e-6)


def test_command_outside_the_box_is_clamped_and_counted():
    enc = _bridge()
    pkt = p.decode_frame(enc.encode(p.ActuatorCommand(7, np.array([30.0, -9.0, 0.0, 0.2]))),
                         SCALE)
    np.testing.assert_allclose(pkt.record.command, [18.0, -3.0, 0.0, 0.15], rtol=1e-7)
    assert enc.clamped == 1
    with pytest.raises(ValueError, match='NaN'):
        enc.encode(p.ActuatorCommand(8, np.array([np.nan, 0.0, 0.0, 0.0])))


def test_imu_round_trip_within_float32_and_gauss_conversion():
    rng = np.random.default_rng(2)
    enc = _robot()
    for _ in range(300):
        gyro = rng.normal(0.0, 5.0, 3)
        accel = rng.normal(0.0, 20.0, 3)
        mag = rng.normal(0.0, 5e-5, 3)            # T, Earth-field magnitude
        stamp = int(rng.integers(0, 2 ** 40))
        frame = enc.encode(p.ImuReport(stamp, gyro, accel, mag))
        rec = p.decode_frame(frame, SCALE).record
        assert rec.time_usec == stamp
        assert _within(rec.gyro, gyro, Q) and _within(rec.accel, accel, Q)
        assert _within(rec.mag, mag, Q + 1e-15)
        assert len(frame) == 74           # the size the bandwidth budget uses
    # The wire carries gauss: 5e-5 T is 0.5 G in the float field.
    msg = mavlink.MAVLink(None).decode(bytearray(enc.encode(
        p.ImuReport(1, np.zeros(3), np.zeros(3), np.array([5e-5, 0.0, -2e-5])))))
    assert msg.xmag == pytest.approx(0.5, rel=Q) and msg.zmag == pytest.approx(-0.2, rel=Q)
    assert msg.fields_updated == 0x1FF


def test_imu_reports_merge_samples_by_stamp_and_keep_partial_ones():
    g, a, m = np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 9.81]), np.array([2e-5, 0, -4.8e-5])
    batch = SensorBatch(imu=[ImuSample(0.001, g, a), ImuSample(0.002, g, a)],
                        mag=[MagSample(0.002, m), MagSample(0.003, m)])
    reports = p.imu_reports(batch)
    assert [r.time_usec for r in reports] == [1000, 2000, 3000]
    assert reports[0].mag is None and reports[2].gyro is None
    enc = _robot()
    recs = [p.decode_frame(enc.encode(r), SCALE).record for r in reports]
    assert recs[0].mag_sample() is None
    assert recs[2].imu_sample() is None
    s = recs[1].imu_sample()
    assert s.t == pytest.approx(0.002, abs=1e-12)
    assert _within(s.accel, a, Q) and _within(recs[1].mag_sample().field, m, Q + 1e-15)
    bits = mavlink.MAVLink(None).decode(bytearray(enc.encode(reports[2]))).fields_updated
    assert bits == p.MAG_BITS


def test_control_records_round_trip():
    robot, bridge = _robot(), _bridge()
    cases = [
        (bridge, p.ArmCommand(True)), (bridge, p.ArmCommand(False)),
        (bridge, p.OtherCommand(mavlink.MAV_CMD_NAV_TAKEOFF)),
        (robot, p.CommandAck(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                             mavlink.MAV_RESULT_TEMPORARILY_REJECTED)),
        (bridge, p.TimeSync(0, 123456789012345)), (robot, p.TimeSync(42, 123456789012345)),
        (robot, p.robot_heartbeat(1, True)), (robot, p.robot_heartbeat(2, False)),
        (bridge, p.bridge_heartbeat()),
    ]
    for enc, rec in cases:
        assert p.decode_frame(enc.encode(rec), SCALE).record == rec
    echo = p.decode_frame(robot.encode(p.CommandEcho(99, np.array([12.0, 1.0, -1.0, 0.05]),
                                                     True)), SCALE).record
    assert echo.time_usec == 99 and echo.motors_on
    np.testing.assert_allclose(echo.command, [12.0, 1.0, -1.0, 0.05], atol=1e-6)
    off = p.decode_frame(robot.encode(p.CommandEcho(100, np.zeros(4), False)), SCALE).record
    assert not off.motors_on and np.all(np.abs(off.command) < 1e-6)
    hb = mavlink.MAVLink(None).decode(bytearray(robot.encode(p.robot_heartbeat(1, True))))
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.type == mavlink.MAV_TYPE_FLAPPING_WING and hb.custom_mode == 1
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE


def _raw(msg: mavlink.MAVLink_message) -> bytes:
    return msg.pack(mavlink.MAVLink(None, LINK.bridge_system_id, LINK.bridge_component_id))


@pytest.mark.parametrize('msg, why', [
    (mavlink.MAVLink_set_actuator_control_target_message(
        1, 0, 1, 1, [float('nan'), 0, 0, 0, 0, 0, 0, 0]), 'NaN'),
    (mavlink.MAVLink_set_actuator_control_target_message(
        1, 0, 1, 1, [1.5, 0, 0, 0, 0, 0, 0, 0]), r'outside \[-1, 1\]'),
    (mavlink.MAVLink_set_actuator_control_target_message(
        1, 2, 1, 1, [0, 0, 0, 0, 0, 0, 0, 0]), 'group 2'),
    (mavlink.MAVLink_highres_imu_message(1, 0, 0, 9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F | 0x40,
                                         0), 'part of mag'),
    (mavlink.MAVLink_highres_imu_message(1, 0, 0, 9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x07, 0),
     'only one of gyro and accel'),
    (mavlink.MAVLink_highres_imu_message(1, float('inf'), 0, 9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                         0x3F, 0), 'infinite'),
    (mavlink.MAVLink_command_long_message(1, 1, 400, 0, 0.5, 0, 0, 0, 0, 0, 0), 'param1'),
])
def test_frames_breaking_the_contract_are_invalid(msg, why):
    with pytest.raises(p.FrameError, match=why) as info:
        p.decode_frame(_raw(msg), SCALE)
    assert info.value.kind == p.INVALID


def test_decode_frame_names_the_failure():
    frame = bytearray(_bridge().encode(p.ArmCommand(True)))
    frame[12] ^= 0x10
    with pytest.raises(p.FrameError) as info:
        p.decode_frame(bytes(frame), SCALE)
    assert info.value.kind == p.CRC
    other = _raw(mavlink.MAVLink_param_request_list_message(1, 1))
    with pytest.raises(p.FrameError) as info:
        p.decode_frame(other, SCALE)
    assert info.value.kind == p.UNHANDLED
    with pytest.raises(p.FrameError) as info:
        p.decode_frame(_bridge().encode(p.ArmCommand(True)) + b'\x00', SCALE)
    assert info.value.kind == p.JUNK


def test_params_load_and_bad_values_name_file_and_key(tmp_path: Path):
    emu, bridge = load_emulator_params(), load_bridge_params()
    assert emu.firmware.watchdog_timeout == 0.05
    assert emu.link == bridge.link and emu.scale == bridge.scale == SCALE
    text = resolve('hardware').read_text()
    bad = tmp_path / 'hardware.yaml'
    bad.write_text(text.replace('url: udpin://127.0.0.1:14560', 'url: tcp://robot:1'))
    with pytest.raises(ConfigError, match=r"emulator\.url.*unknown scheme 'tcp'"):
        load_emulator_params(bad)
    bad.write_text(text.replace('watchdog_timeout: 0.05', 'watchdog_timeout: -1.0'))
    with pytest.raises(ConfigError, match=r'firmware\.watchdog_timeout.*>= 0.002'):
        load_emulator_params(bad)
    bad.write_text(text.replace('url: udp://127.0.0.1:14560', 'url: udpin://0.0.0.0:1'))
    with pytest.raises(ConfigError, match=r'bridge\.url.*udp/serial'):
        load_bridge_params(bad)
