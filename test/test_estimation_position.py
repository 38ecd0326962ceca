"""Position fusion against known truth on synthetic hover flights (estimation_synthetic).

Mocap at 200 Hz arrives 25 ms after capture (sim.yaml), the accelerometer carries the wingbeat,
and the attitude that rotates it comes from the MARG filter in the loop (never from mocap).
"""

import dataclasses
import math

from estimation_synthetic import Flight, hover, Motion
from flapping_flight.config import ConfigError, load_params
from flapping_flight.datatypes import ImuSample
from flapping_flight.estimation import (load_marg_config, load_position_config, MargFilter,
                                        position_config_from, PositionFilter)
from flapping_flight.geometry import quat_to_rot
import numpy as np
import pytest
from scipy.linalg import expm

RMS_LIMIT = 2.0e-3          # m per axis (issue 4)
DRIFT = Motion(drift_velocity=(0.2, -0.1, 0.05))     # m/s: makes the 25 ms latency matter


@pytest.fixture(scope='module')
def config():
    return load_position_config()


@pytest.fixture(scope='module')
def synthetic_config(config):
    # The synthetic flight's accelerometer error is white sensor noise only (0.0158
    # m/s^2/sqrt(Hz), sim.yaml); stack.yaml's density is the flying plant's, whose wingbeat
    # aliases into the 1 kHz samples. Covariance checks use the density of the flight flown.
    return dataclasses.replace(config, accel_noise_density=(0.02, 0.02, 0.02))


@pytest.fixture(scope='module')
def marg_config():
    return load_marg_config()


def attitudes(flt: Flight, marg_config, batches=None) -> list[np.ndarray]:
    """Run the MARG filter over the flight and return its quaternion per tick."""
    marg = MargFilter(marg_config)
    marg.reset()
    batches = flt.batches if batches is None else batches
    return [marg.update(float(t), b.imu, b.mag).quat for t, b in zip(flt.ticks, batches)]


def run(flt: Flight, pos: PositionFilter, quats, batches=None) -> dict:
    batches = flt.batches if batches is None else batches
    p, v, cov, age, healthy = [], [], [], [], []
    for t, b, q in zip(flt.ticks, batches, quats):
        est = pos.update(float(t), b.imu, q, b.mocap)
        p.append(est.position)
        v.append(est.velocity)
        cov.append(est.covariance)
        age.append(est.mocap_age)
        healthy.append(est.healthy)
    p = np.array(p)
    return {'p': p, 'v': np.array(v), 'cov': np.array(cov), 'age': np.array(age),
            'healthy': np.array(healthy), 'err': p - flt.position}


def rms(err: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(err ** 2, axis=0))


@pytest.mark.parametrize('seed', [1, 2])
def test_hover_position_error_with_the_mocap_latency(config, marg_config, seed):
    flt = hover(10.0, seed, motion=DRIFT)
    assert flt.mocap_latency == pytest.approx(0.025)
    quats = attitudes(flt, marg_config)
    pos = PositionFilter(config)
    pos.reset(flt.position[0])
    out = run(flt, pos, quats)
    after = flt.ticks >= 0.5
    assert np.all(rms(out['err'][after]) < RMS_LIMIT), rms(out['err'][after])
    assert np.all(rms(out['err'][after]) < 0.5e-3)      # the margin actually reached
    assert out['healthy'][after].all()
    assert rms(out['v'][after] - flt.velocity[after]).max() < 0.02
    # The same captures applied as if they were fresh (stamped at arrival) lag by 25 ms of
    # flight: the latency compensation is what keeps the error small.
    stale = [dataclasses.replace(b, mocap=[dataclasses.replace(m, t_capture=m.t_arrival)
                                           for m in b.mocap]) for b in flt.batches]
    naive = PositionFilter(config)
    naive.reset(flt.position[0])
    lagged = run(flt, naive, quats, stale)
    assert rms(lagged['err'][after])[0] > RMS_LIMIT


class ReplayReference:
    """Textbook delayed-measurement Kalman filter, written independently of the core.

    Keeps the state, covariance and input of every tick; a capture rewinds to its capture time,
    is fused there and the state is re-propagated through every stored input to now. The
    discretisation (Phi, Q) comes from Van Loan's matrix exponential.
    """

    def __init__(self, cfg, p0):
        self.cfg = cfg
        a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
        self.qc = [np.diag([0.0, qa ** 2, qb ** 2]) for qa, qb in
                   zip(cfg.accel_noise_density, cfg.bias_random_walk)]
        self.a = a
        self.x = np.zeros((3, 3))
        self.x[:, 0] = p0
        self.p = np.array([np.diag([cfg.initial_position_std ** 2,
                                    cfg.initial_velocity_std ** 2,
                                    cfg.initial_bias_std ** 2])] * 3)
        self.hist = []          # (t, a (3,), x (3, 3), P (3, 3, 3))
        self.last_capture = -math.inf
        self._cache = {}

    def _disc(self, tau, k):
        key = (tau, k)
        if key not in self._cache:
            m = np.zeros((6, 6))
            m[:3, :3] = -self.a
            m[:3, 3:] = self.qc[k]
            m[3:, 3:] = self.a.T
            e = expm(m * tau)
            phi = e[3:, 3:].T
            self._cache[key] = (phi, phi @ e[:3, 3:])
        return self._cache[key]

    def _predict(self, x, p, acc, tau):
        x, p = x.copy(), p.copy()
        for k in range(3):
            phi, q = self._disc(tau, k)
            x[k] = phi @ x[k] + np.array([0.5 * tau * tau, tau, 0.0]) * acc[k]
            p[k] = phi @ p[k] @ phi.T + q
        return x, p

    def tick(self, t, acc):
        if not self.hist:
            self.hist.append((t, np.zeros(3), self.x, self.p))
            return
        t0, _, x, p = self.hist[-1]
        x, p = self._predict(x, p, acc, t - t0)
        self.hist.append((t, np.asarray(acc, dtype=float), x, p))

    def capture(self, tc, z):
        if tc <= self.hist[0][0] or tc <= self.last_capture:
            return
        self.last_capture = tc
        j = max(i for i, h in enumerate(self.hist) if h[0] <= tc)
        tj, _, x, p = self.hist[j]
        if j + 1 < len(self.hist):
            x, p = self._predict(x, p, self.hist[j + 1][1], tc - tj)
        r = self.cfg.mocap_position_std ** 2
        x, p = x.copy(), p.copy()
        for k in range(3):
            s = p[k][0, 0] + r
            gain = p[k][:, 0] / s
            x[k] = x[k] + gain * (z[k] - x[k][0])
            p[k] = p[k] - np.outer(gain, p[k][0, :])
        t_prev = tc
        if j + 1 == len(self.hist):
            self.hist[j] = (tj, self.hist[j][1], x, p)
            return
        for i in range(j + 1, len(self.hist)):
            ti, ai, _, _ = self.hist[i]
            x, p = self._predict(x, p, ai, ti - t_prev)
            self.hist[i] = (ti, ai, x, p)
            t_prev = ti

    @property
    def now(self):
        return self.hist[-1]


def test_equals_a_full_replay_of_the_stored_inputs(config, marg_config):
    # Gate and bias clamp off: the reference has neither. A dropout longer than the input ring
    # buffer exercises the drag of the delayed state.
    cfg = dataclasses.replace(config, innovation_gate=0.0, bias_limit=1e9)
    flt = hover(3.0, 3, motion=DRIFT, dropouts=((1.0, 1.4),))
    assert 0.4 > cfg.input_buffer_size * flt.control_period
    quats = attitudes(flt, marg_config)
    pos = PositionFilter(cfg)
    pos.reset(flt.position[0])
    ref = ReplayReference(cfg, flt.position[0])
    g = np.array([0.0, 0.0, -cfg.gravity])
    acc = np.zeros(3)
    worst_p = worst_v = worst_c = 0.0
    for t, b, q in zip(flt.ticks, flt.batches, quats):
        est = pos.update(float(t), b.imu, q, b.mocap)
        if b.imu:
            acc = quat_to_rot(q) @ np.mean([s.accel for s in b.imu], axis=0) + g
        ref.tick(float(t), acc)
        for m in b.mocap:
            ref.capture(m.t_capture, m.position)
        _, _, x, p = ref.now
        worst_p = max(worst_p, np.abs(est.position - x[:, 0]).max())
        worst_v = max(worst_v, np.abs(est.velocity - x[:, 1]).max())
        cov = np.zeros((6, 6))
        for k in range(3):
            cov[np.ix_([k, k + 3], [k, k + 3])] = p[k][:2, :2]
        worst_c = max(worst_c, np.abs(est.covariance - cov).max() / np.abs(cov).max())
    assert worst_p < 1e-9 and worst_v < 1e-8, (worst_p, worst_v)
    assert worst_c < 1e-6, worst_c


def test_recovers_from_a_wrong_initial_position(config, marg_config):
    flt = hover(3.0, 4, motion=DRIFT)
    quats = attitudes(flt, marg_config)
    pos = PositionFilter(config)
    offset = np.array([0.1, -0.1, 0.1])              # 0.17 m off
    pos.reset(flt.position[0] + offset)
    out = run(flt, pos, quats)
    err = np.linalg.norm(out['err'], axis=1)
    first = flt.mocap_latency                     # arrival of the first capture that is fused
    assert err[flt.ticks < first].min() > 0.15
    assert err[flt.ticks >= first + 0.02].max() < RMS_LIMIT    # within 20 ms of the first fix
    assert rms(out['err'][flt.ticks >= 0.5]).max() < 0.5e-3


def test_initialises_from_the_first_capture(config, marg_config):
    flt = hover(2.0, 5, motion=DRIFT)
    quats = attitudes(flt, marg_config)
    pos = PositionFilter(config)
    pos.reset(None)
    out = run(flt, pos, quats)
    t = flt.ticks
    assert not out['healthy'][t < flt.mocap_latency].any()
    assert out['age'][0] == math.inf
    assert out['healthy'][t >= flt.mocap_latency + 0.002].all()
    assert np.abs(out['err'][t >= 0.2]).max() < RMS_LIMIT


@pytest.mark.parametrize('seed', [6, 7])
def test_half_second_dropout_stays_bounded_and_flags_health(synthetic_config, marg_config,
                                                            seed):
    config = synthetic_config
    t0, t1 = 4.0, 4.5
    flt = hover(7.0, seed, motion=DRIFT, dropouts=((t0, t1),))
    quats = attitudes(flt, marg_config)
    pos = PositionFilter(config)
    pos.reset(flt.position[0])
    out = run(flt, pos, quats)
    t = flt.ticks
    latency = flt.mocap_latency
    last_capture = max(c for c in np.arange(0.0, t0, 0.005) if c < t0 - 1e-9)
    # Unhealthy exactly when the newest fused capture is older than the timeout.
    expect_unhealthy = (t - last_capture > config.mocap_timeout + 1e-9) & (t < t1 + latency)
    np.testing.assert_array_equal(~out['healthy'][t > 1.0], expect_unhealthy[t > 1.0])
    assert out['healthy'][t >= t1 + latency + 0.002].all()
    # Drift while coasting: stated bound 30 mm (under half the 70 mm wing length), and inside
    # 4 sigma of the filter's own covariance on every axis.
    coast = (t > t0 + latency) & (t < t1 + latency)
    drift = np.abs(out['err'][coast])
    assert drift.max() < 0.03, drift.max()
    sigma = np.sqrt(out['cov'][coast][:, [0, 1, 2], [0, 1, 2]])
    assert np.all(drift < 4.0 * sigma)
    # The position variance grows through the dropout and collapses when mocap is back.
    var = out['cov'][coast][:, 0, 0]
    assert np.all(np.diff(var) > 0.0)
    assert out['cov'][t > t1 + latency + 0.1][:, 0, 0].max() < 1e-2 * var.max()
    assert rms(out['err'][t > t1 + latency + 0.1]).max() < 0.5e-3


def test_nees_is_consistent_over_seeded_runs(synthetic_config, marg_config):
    config = synthetic_config
    # Mean normalised estimation error squared of (p, v), 6 dof: a covariance that were half
    # or twice the truth would land outside [0.5, 1.5] * 6.
    values = []
    for seed in range(20, 25):
        flt = hover(6.0, seed, motion=DRIFT)
        quats = attitudes(flt, marg_config)
        pos = PositionFilter(config)
        pos.reset(flt.position[0])
        out = run(flt, pos, quats)
        after = flt.ticks >= 1.0
        x = np.concatenate([out['err'], out['v'] - flt.velocity], axis=1)[after]
        cov = out['cov'][after]
        values.append(np.einsum('ni,ni->n', x, np.linalg.solve(cov, x[..., None])[..., 0]))
    nees = np.concatenate(values)
    assert 0.5 * 6 < nees.mean() < 1.5 * 6, nees.mean()
    assert np.mean(nees > 16.8) < 0.05          # chi-square(6) 99 % quantile


def _bad_batches(flt: Flight) -> tuple[list, dict]:
    batches = [dataclasses.replace(b, imu=list(b.imu), mocap=list(b.mocap))
               for b in flt.batches]
    counts = {'imu': 0, 'mocap': 0, 'mocap_old': 0, 'mocap_future': 0}
    for k in range(200, len(batches), 151):
        b = batches[k]
        s = b.imu[0]
        b.imu.append(ImuSample(t=s.t, gyro=s.gyro, accel=np.array([math.nan, 0.0, 9.8])))
        b.imu.append(ImuSample(t=s.t, gyro=s.gyro, accel=np.array([0.0, 500.0, 9.8])))
        counts['imu'] += 2
        if b.mocap:
            m = b.mocap[0]
            b.mocap.append(dataclasses.replace(m))                          # duplicate
            b.mocap.append(dataclasses.replace(m, t_capture=m.t_capture - 0.001))   # older
            counts['mocap_old'] += 2
            b.mocap.append(dataclasses.replace(m, position=np.array([math.nan, 0.0, 0.4])))
            b.mocap.append(dataclasses.replace(m, position=np.array([0.0, 1e3, 0.4])))
            b.mocap.append(dataclasses.replace(m, t_capture=math.inf))
            counts['mocap'] += 3
            b.mocap.append(dataclasses.replace(m, t_capture=float(flt.ticks[k]) + 0.01))
            counts['mocap_future'] += 1
    return batches, counts


def test_bad_samples_are_rejected_counted_and_change_nothing(config, marg_config):
    flt = hover(4.0, 8, motion=DRIFT)
    quats = attitudes(flt, marg_config)
    clean = PositionFilter(config)
    clean.reset(flt.position[0])
    ref = run(flt, clean, quats)
    batches, counts = _bad_batches(flt)
    pos = PositionFilter(config)
    pos.reset(flt.position[0])
    out = run(flt, pos, quats, batches)
    # The clean run already drops the capture at t = 0 (not after the first tick): add to it.
    assert clean.rejected['mocap_old'] == 1
    for reason, n in counts.items():
        assert n > 0 and pos.rejected[reason] == n + clean.rejected[reason], (
            reason, pos.rejected)
    assert np.isfinite(out['p']).all() and np.isfinite(out['cov']).all()
    np.testing.assert_array_equal(out['p'], ref['p'])
    np.testing.assert_array_equal(out['cov'], ref['cov'])


def test_bad_attitude_and_ticks_are_counted(config, marg_config):
    flt = hover(3.0, 9, motion=DRIFT)
    quats = attitudes(flt, marg_config)
    bad = [np.array([math.nan, 0.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0, 0.0])]
    for k in range(300, 1500, 100):
        quats[k] = bad[k % 2]
    pos = PositionFilter(config)
    pos.reset(flt.position[0])
    out = run(flt, pos, quats)
    assert pos.rejected['quat'] == 12
    assert rms(out['err'][flt.ticks > 0.5]).max() < RMS_LIMIT       # the held attitude is used
    last = pos.update(float(flt.ticks[-1]), [], quats[-1], [])       # same tick again
    assert pos.rejected['tick_dt'] == 1
    np.testing.assert_array_equal(last.position, out['p'][-1])
    assert pos.update(math.nan, [], quats[-1], []) is last
    assert pos.rejected['tick_dt'] == 2


def test_long_tick_coasts_and_grows_the_covariance(config, marg_config):
    flt = hover(2.0, 10, motion=DRIFT)
    quats = attitudes(flt, marg_config)
    pos = PositionFilter(config)
    pos.reset(flt.position[0])
    before = None
    for t, b, q in zip(flt.ticks[:500], flt.batches[:500], quats[:500]):
        before = pos.update(float(t), b.imu, q, b.mocap)
    t_late = float(flt.ticks[499]) + 0.5                            # a 0.5 s stall
    assert t_late - float(flt.ticks[499]) > config.max_tick_dt
    after = pos.update(t_late, flt.batches[500].imu, quats[500], [])
    assert pos.rejected['tick_gap'] == 1
    assert np.isfinite(after.position).all()
    assert after.covariance[0, 0] > 100.0 * before.covariance[0, 0]
    np.testing.assert_allclose(after.position, before.position + 0.5 * before.velocity,
                               atol=1e-9)


def test_outlier_is_gated_and_a_persistent_jump_relocks(config, marg_config):
    flt = hover(5.0, 11, motion=DRIFT)
    quats = attitudes(flt, marg_config)
    jump = np.array([0.3, 0.0, 0.0])
    batches = []
    for t, b in zip(flt.ticks, flt.batches):
        mocap = []
        for m in b.mocap:
            if abs(m.t_capture - 1.5) < 1e-6:           # one wild capture
                m = dataclasses.replace(m, position=m.position + jump)
            elif m.t_capture >= 3.0:                    # the mocap frame shifts for good
                m = dataclasses.replace(m, position=m.position + jump)
            mocap.append(m)
        batches.append(dataclasses.replace(b, mocap=mocap))
    pos = PositionFilter(config)
    pos.reset(flt.position[0])
    out = run(flt, pos, quats, batches)
    t = flt.ticks
    assert pos.rejected['relock'] == 1
    assert pos.rejected['mocap_outlier'] == 1 + config.max_consecutive_outliers
    assert np.abs(out['err'][(t > 0.5) & (t < 3.0)]).max() < RMS_LIMIT   # the wild one ignored
    shifted = out['err'][t > 3.5] - jump
    assert np.abs(shifted).max() < RMS_LIMIT


def test_config_comes_from_the_parameter_files(config):
    assert config.gravity == load_params('sim')['sim']['gravity']
    marg = load_params('stack', 'marg_fusion_node')['marg']
    assert config.accel_range == marg['accel_range']
    section = load_params('stack', 'position_fusion_node')['position_fusion']
    assert config.accel_noise_density == tuple(section['accel_noise_density'])
    with pytest.raises(ConfigError, match='position_fusion.gravity'):
        position_config_from({**section, 'gravity': 9.8}, 9.81, 156.9)
    with pytest.raises(ConfigError, match=r'position_fusion.accel_noise_density'):
        position_config_from({**section, 'accel_noise_density': [0.02, 0.02]}, 9.81, 156.9)
    with pytest.raises(ConfigError, match='position_fusion.mocap_timeout'):
        position_config_from({**section, 'mocap_timeout': 'soon'}, 9.81, 156.9)
    # The covariance-free core would not be a Kalman filter: the noise model must be stated.
    with pytest.raises(ConfigError, match='position_fusion.mocap_position_std'):
        position_config_from({**section, 'mocap_position_std': 0.0}, 9.81, 156.9)


def test_reset_rejects_bad_vectors(config):
    pos = PositionFilter(config)
    with pytest.raises(ValueError, match='position'):
        pos.reset([0.0, math.nan, 0.0])
    with pytest.raises(ValueError, match='velocity'):
        pos.reset([0.0, 0.0, 0.0], [1.0, 2.0])
