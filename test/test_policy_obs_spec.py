"""Observation and action spec of the escape policy: order, round trip, bounds, scaling."""

from dataclasses import replace
import math

from flapping_flight.geometry import euler_to_quat, quat_to_rot
import numpy as np
from policy import obs_spec
from policy.config import load_config
import pytest

CFG = load_config()
OBS = CFG.policy.observation
ACT = CFG.policy.action


def test_observation_round_trip_recovers_every_part():
    q = euler_to_quat(0.1, -0.2, 2.5)
    p = np.array([-0.1, 0.02, 0.43])
    v = np.array([-0.8, 0.1, -0.05])
    w = np.array([1.5, -2.0, 12.0])
    target = np.array([-0.21, 0.0, 0.4])
    obs = obs_spec.build_observation(q, p, v, w, target, OBS)
    assert obs.dtype == np.float32 and obs.shape == (obs_spec.OBS_DIM,) == (18,)
    parts = obs_spec.split_observation(obs, OBS)
    np.testing.assert_allclose(parts['rotation'], quat_to_rot(q), atol=1e-7)
    np.testing.assert_allclose(parts['position'], p - target, atol=1e-7)
    np.testing.assert_allclose(parts['velocity'], v, atol=1e-7)
    np.testing.assert_allclose(parts['rates'], w, atol=1e-6)
    # Row-major R_WB: index 1 is R12 (the entry B1 got wrong), index 3 is R21.
    rot = quat_to_rot(q)
    assert obs[1] == pytest.approx(rot[0, 1], abs=1e-7)
    assert obs[3] == pytest.approx(rot[1, 0], abs=1e-7)
    assert obs_spec.OBS_NAMES[1] == 'r12' and obs_spec.OBS_NAMES[9:12] == (
        'x_rel', 'y_rel', 'z_rel')


def test_observation_is_clipped_into_its_declared_box_and_nan_becomes_zero():
    low, high = obs_spec.observation_bounds(OBS)
    q = euler_to_quat(0.0, 0.0, 0.0)
    far = obs_spec.build_observation(q, [5.0, -5.0, 0.0], [50.0, 0.0, math.nan],
                                     [100.0, -100.0, 0.0], np.zeros(3), OBS)
    assert np.all(far >= low) and np.all(far <= high)
    assert far[9] == pytest.approx(OBS.position_bound)
    assert far[10] == pytest.approx(-OBS.position_bound)
    assert far[12] == pytest.approx(OBS.velocity_bound)
    assert far[14] == 0.0
    assert far[15] == pytest.approx(OBS.rate_bound, rel=1e-6)
    bad = obs_spec.build_observation([math.nan] * 4, np.zeros(3), np.zeros(3), np.zeros(3),
                                     np.zeros(3), OBS)
    assert np.all(bad[:9] == 0.0)


def test_action_scaling_maps_the_corners_and_inverts():
    lo, hi = np.array(ACT.residual_lower), np.array(ACT.residual_upper)
    np.testing.assert_allclose(obs_spec.scale_action(-np.ones(4), ACT), lo)
    np.testing.assert_allclose(obs_spec.scale_action(np.ones(4), ACT), hi)
    np.testing.assert_allclose(obs_spec.scale_action(np.zeros(4), ACT), 0.5 * (lo + hi))
    assert obs_spec.scale_action(np.zeros(4), ACT)[0] == pytest.approx(1.5)   # [-5, 8] V
    np.testing.assert_allclose(obs_spec.scale_action(3 * np.ones(4), ACT), hi)  # clipped
    zc = replace(ACT, scaling='zero_centered')
    np.testing.assert_allclose(obs_spec.scale_action(np.zeros(4), zc), 0.0)
    np.testing.assert_allclose(obs_spec.scale_action(-np.ones(4), zc), lo)
    np.testing.assert_allclose(obs_spec.scale_action(0.5 * np.ones(4), zc), 0.5 * hi)
    rng = np.random.default_rng(0)
    for cfg in (ACT, zc):
        a = rng.uniform(-1, 1, (20, 4))
        back = np.array([obs_spec.unscale_action(obs_spec.scale_action(x, cfg), cfg) for x in a])
        np.testing.assert_allclose(back, a, atol=1e-12)


def test_spec_dict_carries_version_and_changes_with_the_action_bounds():
    d = obs_spec.spec_dict(OBS, ACT)
    assert d['version'] == obs_spec.OBS_SPEC_VERSION
    assert len(d['observation']) == 18 and d['action'] == ['u_z', 'delta_v', 'v_0', 'delta_sigma']
    other = replace(ACT, residual_upper=(9.0,) + ACT.residual_upper[1:])
    assert obs_spec.spec_dict(OBS, other) != d
    assert obs_spec.spec_dict(OBS, ACT) == d


def test_observation_scales_divide_the_values_and_their_bounds():
    scaled = replace(OBS, position_scale=0.1, velocity_scale=2.0, rate_scale=10.0)
    q = euler_to_quat(0.0, 0.1, 0.0)
    p, v, w = np.array([0.05, 0.0, 0.4]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 5.0, 0.0])
    obs = obs_spec.build_observation(q, p, v, w, np.array([0.0, 0.0, 0.4]), scaled)
    assert obs[9] == pytest.approx(0.5) and obs[12] == pytest.approx(0.5)
    assert obs[16] == pytest.approx(0.5)
    parts = obs_spec.split_observation(obs, scaled)
    np.testing.assert_allclose(parts['velocity'], v, atol=1e-6)
    low, high = obs_spec.observation_bounds(scaled)
    assert high[9] == pytest.approx(OBS.position_bound / 0.1)
    assert obs_spec.spec_dict(scaled, ACT) != obs_spec.spec_dict(OBS, ACT)
