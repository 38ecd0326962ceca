"""MARG attitude fusion against known truth on synthetic hover flights (estimation_synthetic).

The flights carry the plant's sensor model (sim.yaml: per-run gyro bias, gyro and accelerometer
noise, specific-force accelerometer, magnetometer with residual hard iron) plus a wingbeat
oscillation of 1.5 deg pitch rocking and 6/3/1 m/s^2 of torso acceleration at 34/68/102 Hz.
"""

import dataclasses
import math

from estimation_synthetic import attitude_errors, DEG, Flight, hover, Motion
from flapping_flight.config import ConfigError, load_params
from flapping_flight.datatypes import ImuSample, MagSample
from flapping_flight.estimation import load_marg_config, marg_config_from, MargFilter
from flapping_flight.estimation.marg import _Boxcar
from flapping_flight.geometry import euler_to_quat, euler_to_rot, quat_multiply
import numpy as np
import pytest

RMS_LIMIT = np.array([2.0, 2.0, 3.0])        # deg roll, pitch, yaw (issue 4)
SETTLE_TIME = 1.0                             # s, stated recovery time from a wrong start
SETTLED_LIMIT = np.array([3.0, 3.0, 5.0])     # deg, |error| bound for every t >= SETTLE_TIME


@pytest.fixture(scope='module')
def config():
    return load_marg_config()


def run(flt: Flight, marg: MargFilter, batches=None) -> dict:
    """Feed a flight tick by tick; return estimates and the (N, 3) roll/pitch/yaw error in deg."""
    batches = flt.batches if batches is None else batches
    quats, biases, fast, healthy = [], [], [], []
    for t, b in zip(flt.ticks, batches):
        est = marg.update(float(t), b.imu, b.mag)
        quats.append(est.quat)
        biases.append(est.gyro_bias)
        fast.append(est.fast)
        healthy.append(est.healthy)
    quats = np.array(quats)
    return {'quat': quats, 'bias': np.array(biases), 'fast': np.array(fast),
            'healthy': np.array(healthy), 'err': attitude_errors(quats, flt.rpy) / DEG}


def rms(err: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(err ** 2, axis=0))


@pytest.mark.parametrize('seed', [1, 2, 3, 4])
def test_hover_attitude_error_and_gyro_bias(config, seed):
    flt = hover(20.0, seed)
    marg = MargFilter(config)
    marg.reset()                                   # align from the sensors, no prior
    out = run(flt, marg)
    after = flt.ticks >= SETTLE_TIME
    assert np.all(rms(out['err'][after]) < RMS_LIMIT), rms(out['err'][after])
    assert np.all(np.abs(out['err'][after]) < SETTLED_LIMIT)
    # The per-run gyro bias (sim.yaml: N(0, [0.02, 0.03, 0.015]) rad/s) is learned. The
    # estimate wanders by ~0.004 rad/s (1 sigma) with the wingbeat and the sensor noise, so the
    # mean over the last 5 s is judged, not one sample.
    learned = out['bias'][flt.ticks >= flt.ticks[-1] - 5.0].mean(axis=0)
    assert np.all(np.abs(learned - flt.gyro_bias) < 0.005), (learned, flt.gyro_bias)
    assert out['healthy'][after].all()


@pytest.mark.parametrize('seed', [5, 6])
def test_recovers_from_a_wrong_initial_attitude(config, seed):
    flt = hover(12.0, seed)
    marg = MargFilter(config)
    marg.reset(quat_multiply(flt.quat[0], euler_to_quat(30.0 * DEG, 0.0, 90.0 * DEG)))
    out = run(flt, marg)
    assert np.abs(out['err'][0]).max() > 25.0     # it really started wrong
    after = flt.ticks >= SETTLE_TIME
    worst = np.abs(out['err'][after]).max(axis=0)
    assert np.all(worst < SETTLED_LIMIT), worst
    assert np.all(rms(out['err'][after]) < RMS_LIMIT)
    assert out['fast'][0] and not out['fast'][-1]


def test_plant_batching_order_meets_the_same_bounds(config):
    # The plant hands over a tick's samples from [t_k, t_k+1), ahead of the tick time.
    flt = hover(12.0, 7, batching='leading')
    marg = MargFilter(config)
    marg.reset()
    out = run(flt, marg)
    after = flt.ticks >= SETTLE_TIME
    assert np.all(rms(out['err'][after]) < RMS_LIMIT)


def test_strong_wingbeat_is_rejected(config):
    # Three times the wingbeat acceleration and twice the rocking of the nominal flight.
    motion = Motion(pitch_rocking=3.0 * DEG, accel_x_harmonics=(18.0, 9.0, 3.0),
                    accel_z_second=6.0)
    flt = hover(12.0, 8, motion=motion)
    marg = MargFilter(config)
    marg.reset()
    out = run(flt, marg)
    after = flt.ticks >= SETTLE_TIME
    assert np.all(rms(out['err'][after]) < RMS_LIMIT), rms(out['err'][after])


def test_wingbeat_boxcar_has_zeros_at_every_harmonic(config):
    f = config.wingbeat_frequency
    dt = 1e-3
    for harmonic in (1, 2, 3, 5):
        box = _Boxcar(config.window)
        worst = 0.0
        for i in range(1, 400):
            s = 10.0 * math.sin(2.0 * math.pi * harmonic * f * i * dt + 0.4)
            box.push(dt, s, 2.0, -s)
            if box.full:
                m = box.mean()
                worst = max(worst, abs(m[0]), abs(m[2]))
                assert m[1] == pytest.approx(2.0, abs=1e-12)    # DC passes exactly
        assert worst < 0.1, (harmonic, worst)   # < 1 % of the 10 m/s^2 amplitude
    # A window that is not a whole period leaves the wingbeat in: the check above can fail.
    box = _Boxcar(0.75 * config.window)
    residual = 0.0
    for i in range(1, 400):
        box.push(dt, 10.0 * math.sin(2.0 * math.pi * f * i * dt), 0.0, 0.0)
        if box.full:
            residual = max(residual, abs(box.mean()[0]))
    assert residual > 1.0


def _inject_bad_samples(flt: Flight) -> tuple[list, dict]:
    """Copy the batches and add invalid samples next to the good ones."""
    batches = [dataclasses.replace(b, imu=list(b.imu), mag=list(b.mag)) for b in flt.batches]
    nan3 = np.array([math.nan, 0.0, 0.0])
    counts = {'imu': 0, 'mag': 0, 'imu_dt': 0, 'mag_dt': 0}
    for k in range(500, len(batches), 397):
        b = batches[k]
        good = b.imu[0]
        t_next = good.t + 1e-4
        b.imu.insert(1, ImuSample(t=t_next, gyro=nan3, accel=good.accel))
        b.imu.insert(1, ImuSample(t=t_next, gyro=good.gyro, accel=np.array([0.0, 1e3, 9.8])))
        b.imu.insert(1, ImuSample(t=t_next, gyro=good.gyro, accel=np.full(3, math.inf)))
        b.imu.insert(1, ImuSample(t=good.t, gyro=good.gyro, accel=good.accel))   # repeat
        counts['imu'] += 3
        counts['imu_dt'] += 1
        gm = b.mag[0]
        b.mag.insert(1, MagSample(t=gm.t + 1e-4, field=nan3))
        b.mag.insert(1, MagSample(t=gm.t + 1e-4, field=np.array([1.0, 0.0, 0.0])))
        b.mag.insert(1, MagSample(t=gm.t, field=gm.field))                         # repeat
        counts['mag'] += 2
        counts['mag_dt'] += 1
    return batches, counts


def test_bad_samples_are_rejected_counted_and_change_nothing(config):
    flt = hover(6.0, 9)
    clean = MargFilter(config)
    clean.reset()
    ref = run(flt, clean)
    batches, counts = _inject_bad_samples(flt)
    marg = MargFilter(config)
    marg.reset()
    out = run(flt, marg, batches)
    for reason, n in counts.items():
        assert marg.rejected[reason] == n, (reason, marg.rejected)
    assert n > 0
    assert np.isfinite(out['quat']).all()
    np.testing.assert_array_equal(out['quat'], ref['quat'])
    np.testing.assert_array_equal(out['bias'], ref['bias'])


def test_tick_time_going_back_is_counted_and_returns_the_last_estimate(config):
    flt = hover(1.0, 10)
    marg = MargFilter(config)
    marg.reset(flt.quat[0])
    last = None
    for t, b in zip(flt.ticks[:200], flt.batches[:200]):
        last = marg.update(float(t), b.imu, b.mag)
    again = marg.update(float(flt.ticks[150]), flt.batches[150].imu, flt.batches[150].mag)
    assert again is last
    assert marg.update(math.nan, [], []) is last
    assert marg.rejected['tick_dt'] == 2


def test_imu_gap_is_not_integrated_and_restarts_the_fast_phase(config):
    flt = hover(10.0, 11)
    gap = (6.0, 6.1)                        # 0.1 s without IMU, > max_sample_gap
    assert gap[1] - gap[0] > config.max_sample_gap
    batches = [dataclasses.replace(b, imu=[s for s in b.imu if not gap[0] <= s.t < gap[1]])
               for b in flt.batches]
    marg = MargFilter(config)
    marg.reset()
    out = run(flt, marg, batches)
    assert marg.rejected['imu_gap'] == 1
    in_gap = (flt.ticks > gap[0] + config.imu_timeout + 0.004) & (flt.ticks < gap[1])
    assert not out['healthy'][in_gap].any()
    assert out['healthy'][flt.ticks > gap[1] + 0.01].all()
    assert out['fast'][(flt.ticks > gap[1]) & (flt.ticks < gap[1] + 1.0)].all()
    assert not out['fast'][(flt.ticks > 5.5) & (flt.ticks < gap[0])].any()
    assert np.all(rms(out['err'][flt.ticks > gap[1] + 0.5]) < RMS_LIMIT)


def test_a_held_large_heading_error_restarts_the_fast_phase(config):
    # From 6 s on, the magnetometer's world field turns by 60 deg (a new magnetic environment):
    # the nominal heading gain alone would need seconds; the fast phase must take over.
    flt = hover(10.0, 12)
    turn = euler_to_rot(0.0, 0.0, 60.0 * DEG)
    batches = []
    for b in flt.batches:
        mag = [MagSample(t=m.t, field=_turn_field(m, turn, flt, b)) if m.t >= 6.0 else m
               for m in b.mag]
        batches.append(dataclasses.replace(b, mag=mag))
    marg = MargFilter(config)
    marg.reset()
    out = run(flt, marg, batches)
    t = flt.ticks
    assert not out['fast'][(t > 5.5) & (t < 6.0)].any()
    start = t[np.argmax(out['fast'] & (t > 6.0))]
    persistence = config.large_error_persistence
    assert 6.0 + persistence <= start < 6.0 + persistence + 0.3
    # The estimate follows the turned field (yaw error +60 deg against the old truth).
    yaw = out['err'][:, 2]
    assert abs(yaw[t > 8.0] - 60.0).max() < 5.0


def _turn_field(m: MagSample, turn: np.ndarray, flt: Flight, b) -> np.ndarray:
    # field_B = R^T field_W + h; with R^T replaced by (turn^T R)^T = R^T turn: field rotated
    # in the world by turn, so the estimate's heading moves by the turn's inverse.
    k = int(round(m.t / flt.control_period))
    rot = euler_to_rot(*flt.rpy[min(k, len(flt.rpy) - 1)])
    field_world = rot @ (m.field - flt.hard_iron)
    return rot.T @ (turn.T @ field_world) + flt.hard_iron


def test_reset_rejects_bad_vectors(config):
    marg = MargFilter(config)
    with pytest.raises(ValueError, match='quat'):
        marg.reset([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match='quat'):
        marg.reset([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match='gyro_bias'):
        marg.reset(None, [math.nan, 0.0, 0.0])


def test_config_comes_from_the_parameter_files(config):
    vehicle = load_params('vehicle')['vehicle']
    sim = load_params('sim')['sim']
    assert config.wingbeat_frequency == vehicle['drive']['frequency']
    assert config.gravity == sim['gravity']
    assert config.window == pytest.approx(config.prefilter_wingbeats / config.wingbeat_frequency)
    section = load_params('stack', 'marg_fusion_node')['marg']
    with pytest.raises(ConfigError, match='marg.tilt_gian'):
        marg_config_from({**section, 'tilt_gian': 1.0}, 34.0, 9.81)
    with pytest.raises(ConfigError, match='marg.wingbeat_frequency'):
        marg_config_from({**section, 'wingbeat_frequency': 30.0}, 34.0, 9.81)
    with pytest.raises(ConfigError, match='marg.tilt_gain'):
        marg_config_from({**section, 'tilt_gain': -1.0}, 34.0, 9.81)
    missing = dict(section)
    del missing['imu_timeout']
    with pytest.raises(ConfigError, match='marg.imu_timeout'):
        marg_config_from(missing, 34.0, 9.81)
