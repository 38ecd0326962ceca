"""Reference generators: waypoint filter, altitude step filter and figure-8 (known answers)."""

import math

from flapping_flight.control.params import load_controller_params
from flapping_flight.reference import (AltitudeStepFilter, Figure8, settling_constant,
                                       WaypointFilter)
from flapping_flight.reference.params import Figure8Config, WaypointConfig
import numpy as np
import pytest

PARAMS = load_controller_params()
DT = 0.002


def _run(f, t_end, dt=DT, t0=0.0):
    ts = np.arange(t0, t_end, dt) + dt
    refs = [f.update(t) for t in ts]
    p = np.array([r.position for r in refs])
    v = np.array([r.velocity for r in refs])
    a = np.array([r.acceleration for r in refs])
    j = np.array([r.jerk for r in refs])
    return ts, p, v, a, j


def test_settling_constant_known_answer():
    # exp(-x) (1 + x + x^2/2 + x^3/6) = 0.02 at x = 9.0841 (four equal poles).
    x = settling_constant(0.02)
    assert x == pytest.approx(9.08412, abs=1e-4)
    assert math.exp(-x) * (1 + x + x * x / 2 + x ** 3 / 6) == pytest.approx(0.02, rel=1e-9)
    with pytest.raises(ValueError):
        settling_constant(1.5)


def test_waypoint_step_settles_at_the_configured_time():
    cfg = WaypointConfig(settling_time=0.8, settling_fraction=0.02)
    f = WaypointFilter(cfg)
    f.reset(0.0, (0.0, 0.0, 0.0), 0.0)
    f.set_target(0.0, (0.1, -0.2, 0.3), 0.5)
    ts, p, v, a, j = _run(f, 2.0)
    goal = np.array([0.1, -0.2, 0.3])
    frac = np.abs(p - goal) / np.abs(goal)
    before = ts < 0.8 - 0.01
    after = ts > 0.8 + 0.01
    # Critically damped: no overshoot, inside the 2 % band exactly from t_s on.
    assert frac[after].max() < 0.02
    assert frac[before][-1].min() > 0.02
    assert np.all((p - goal) * np.sign(-goal) >= -1e-12)
    assert f.update(2.0).yaw == pytest.approx(0.5, abs=1e-3)


def test_waypoint_exact_whatever_the_tick_length():
    cfg = PARAMS.reference.waypoint
    outs = []
    for dt in (0.0005, 0.002, 0.0137):
        f = WaypointFilter(cfg)
        f.reset(0.0, (0.0, 0.0, 0.4), 0.0)
        f.set_target(0.0, (0.3, 0.1, 0.6), 1.0, speed=0.2)
        t = 0.0
        while t < 1.3:
            t = min(1.3, t + dt)
            f.update(t)
        r = f.update(1.3)
        outs.append(np.r_[r.position, r.velocity, r.acceleration, r.jerk, r.yaw])
    assert np.allclose(outs[0], outs[1], atol=1e-10)
    assert np.allclose(outs[0], outs[2], atol=1e-10)


def test_waypoint_derivatives_consistent_and_jerk_lipschitz():
    cfg = PARAMS.reference.waypoint
    f = WaypointFilter(cfg)
    f.reset(0.0, (0.0, 0.0, 0.0), 0.0)
    f.set_target(0.0, (0.2, 0.0, 0.4), 0.0, speed=0.2)      # ramp
    dt = 1e-4
    ts, p, v, a, j = _run(f, 1.0, dt)
    f.set_target(1.0, (-0.1, 0.3, 0.2), 0.0)               # a step in mid-motion
    ts2, p2, v2, a2, j2 = _run(f, 3.0, dt, t0=1.0)
    ts, p, v, a, j = (np.r_[ts, ts2], np.r_[p, p2], np.r_[v, v2], np.r_[a, a2], np.r_[j, j2])
    # Each output is the derivative of the previous one: central differences agree within the
    # output's own change over one tick (the snap jumps where the target steps).
    for lo, hi in ((p, v), (v, a), (a, j)):
        num = (lo[2:] - lo[:-2]) / (2 * dt)
        assert np.abs(num - hi[1:-1]).max() <= np.abs(np.diff(hi, axis=0)).max() + 1e-9
        assert np.abs(num - hi[1:-1]).max() < 0.01 * np.abs(hi).max()
    # p, v, a, j continuous (no jump at the ramp or at the target step): the largest one-tick
    # change shrinks with the tick.
    for x in (p, v, a, j):
        assert np.abs(np.diff(x, axis=0)).max() < 0.01 * max(1e-3, np.abs(x).max())
    # Jerk Lipschitz: |dj| / dt bounded by the largest snap of the filter (finite, computed).
    w = f.omega
    lipschitz = np.abs(np.diff(j, axis=0)).max() / dt
    step = 0.5   # the largest target jump (m) applied above
    assert lipschitz <= 1.01 * step * w ** 4 + 1e-9
    assert np.isfinite(lipschitz)


def test_waypoint_ramp_bounds_the_speed():
    cfg = PARAMS.reference.waypoint
    f = WaypointFilter(cfg)
    f.reset(0.0, (0.0, 0.0, 0.0), 0.0)
    f.set_target(0.0, (0.0, 0.0, 1.0), 0.0, speed=0.2)
    ts, p, v, a, j = _run(f, 8.0)
    assert np.abs(v[:, 2]).max() <= 0.2 + 1e-9
    assert p[-1, 2] == pytest.approx(1.0, abs=1e-6)
    assert f.arrived(8.0, 1e-4)
    assert np.all(np.diff(p[:, 2]) >= -1e-12)        # no overshoot backwards


def test_waypoint_heading_takes_the_short_way():
    f = WaypointFilter(PARAMS.reference.waypoint)
    f.reset(0.0, (0.0, 0.0, 0.0), 3.0)
    f.set_target(0.0, (0.0, 0.0, 0.0), -3.0)         # 0.28 rad across +-pi, not 6 rad back
    r = f.update(5.0)
    assert r.yaw == pytest.approx(2.0 * math.pi - 3.0, abs=1e-6)


def test_waypoint_set_state_continues_without_jump():
    f8 = Figure8(PARAMS.reference.figure8, 0.0)
    ref = f8.reference(6.0)
    f = WaypointFilter(PARAMS.reference.waypoint)
    f.set_state(6.0, ref)
    nxt = f.update(6.0 + 1e-4)
    assert np.allclose(nxt.position, ref.position, atol=1e-4)
    assert np.allclose(nxt.velocity, ref.velocity, atol=1e-3)
    assert np.allclose(nxt.acceleration, ref.acceleration, atol=1e-2)


def test_altitude_step_first_order_rate_bounded_and_envelope():
    cfg = PARAMS.reference.altitude_step
    f = AltitudeStepFilter(cfg)
    f.reset(0.0, (0.1, 0.2, 0.4), 0.3)
    f.set_target(0.0, 0.45)            # small step: pure exponential
    t = 0.0
    zs = []
    while t < 3.0:
        t += DT
        zs.append(f.update(t))
    z = np.array(zs)
    ts = np.arange(1, len(z) + 1) * DT
    assert np.allclose(z[:, 0], 0.45 - 0.05 * np.exp(-ts / cfg.time_constant), atol=1e-12)
    # The velocity reference is the lag's rate low-passed with tau_v: close to 0.05/tau e^-t/tau.
    late = ts > 0.5
    lag_rate = 0.05 / cfg.time_constant * np.exp(-ts[late] / cfg.time_constant)
    assert np.allclose(z[late, 1], lag_rate, rtol=0.05)
    ref = f.reference(3.0)
    assert ref.position[:2] == (0.1, 0.2) and ref.yaw == 0.3
    # Large step: the reference moves at the rate bound first.
    f.set_target(3.0, 0.0)
    t, vmax = 3.0, 0.0
    while t < 4.0:
        t += DT
        vmax = max(vmax, abs((f.update(t))[1]))
    assert vmax == pytest.approx(cfg.max_rate, rel=1e-3)
    # Envelope: rho_0 while rate-limited, then the exponential toward rho_inf.
    gap = 0.45 - 0.05 * math.exp(-3.0 / cfg.time_constant)
    t_lin = (gap - cfg.max_rate * cfg.time_constant) / cfg.max_rate
    assert f.error_bound(3.0 + 0.5 * t_lin) == pytest.approx(cfg.envelope_initial)
    age = 2.0
    expected = ((cfg.envelope_initial - cfg.envelope_final)
                * math.exp(-age / cfg.envelope_time_constant) + cfg.envelope_final)
    assert f.error_bound(3.0 + t_lin + age) == pytest.approx(expected, rel=1e-3)
    lo, hi = f.envelope(4.0)
    assert hi - lo == pytest.approx(2 * f.error_bound(4.0))


def _figure(ramp):
    c = PARAMS.reference.figure8
    return Figure8(Figure8Config(amplitude=c.amplitude, period=c.period, altitude=c.altitude,
                                 center=c.center, yaw=c.yaw, laps=c.laps, ramp_time=ramp), 1.0)


def test_figure8_shape_and_analytic_derivatives():
    c = PARAMS.reference.figure8
    plain = _figure(0.0)
    # The figure: x = 0.2 sin(2 pi t / 10), y = 0.1 sin(4 pi t / 10) at z = 0.4.
    for tau in (0.3, 1.3, 2.5, 7.0):
        r = plain.reference(1.0 + tau)
        assert r.position == pytest.approx(
            (0.2 * math.sin(2 * math.pi * tau / 10), 0.1 * math.sin(4 * math.pi * tau / 10),
             0.4), abs=1e-12)
        w = 2 * math.pi / 10
        assert r.jerk[0] == pytest.approx(-0.2 * w ** 3 * math.cos(w * tau), abs=1e-12)
    assert c.amplitude == (0.2, 0.1) and c.period == 10.0 and c.altitude == 0.4
    f = _figure(c.ramp_time)
    h = 1e-4
    ts = np.arange(0.5, 1.0 + f.duration + 0.5, h)
    refs = [f.reference(t) for t in ts]
    p = np.array([r.position for r in refs])
    v = np.array([r.velocity for r in refs])
    a = np.array([r.acceleration for r in refs])
    j = np.array([r.jerk for r in refs])
    for lo, hi in ((p, v), (v, a), (a, j)):
        num = (lo[2:] - lo[:-2]) / (2 * h)
        assert np.abs(num - hi[1:-1]).max() < 1e-4
    # Starts and ends at rest at the centre, at the figure's height, jerk continuous.
    for k in (0, -1):
        assert np.allclose(p[k], (0.0, 0.0, 0.4)) and np.allclose(v[k], 0.0)
        assert np.allclose(a[k], 0.0) and np.allclose(j[k], 0.0)
    assert np.abs(np.diff(j, axis=0)).max() < 1e-3
    assert not f.finished(1.0 + f.duration - 0.01) and f.finished(1.0 + f.duration)
    assert f.duration == pytest.approx(c.laps * c.period + c.ramp_time)
    with pytest.raises(ValueError, match='ramp_time'):
        Figure8(Figure8Config((0.2, 0.1), 1.0, 0.4, (0.0, 0.0), 0.0, 1, 2.0))
