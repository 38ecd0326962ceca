"""Closed loop on the force-map plant: hover, altitude steps, figure-8, adaptation under mismatch.

The plant (test/forcemap_plant.py) is the controller's own force map with the MuJoCo plant's
gain mismatch (1.2x roll, 1.8x pitch, 1.7x yaw, MODEL.md 12.2), torque offsets and a +-10 %
mass error where stated, the wingbeat-averaged aerodynamic damping, a floor, the controller at
2 ms and the observation one tick old.
"""

from flapping_flight.control.params import load_controller_params
from flapping_flight.control.supervisor import Mode, Supervisor, TELEMETRY_LABELS
from flapping_flight.reference import AltitudeStepFilter, Figure8
from forcemap_plant import fly, ForceMapPlant, PlantSpec
import numpy as np
import pytest

PARAMS = load_controller_params()
L = {k: i for i, k in enumerate(TELEMETRY_LABELS)}
MISMATCH = {'torque_gain': (1.2, 1.8, 1.7), 'torque_offset': (2e-4, -1e-4, -5e-5)}


def _flight(duration, events=(), **plant):
    """Take off at 5 ms, then run (time, action(sup, t)) events; return the columns."""
    sup = Supervisor(PARAMS)
    spec = PlantSpec.nominal(PARAMS, **plant)
    body = ForceMapPlant(spec)
    pending = [(0.005, lambda s, t: s.takeoff(t))] + list(events)

    def hook(t, _plant):
        while pending and t >= pending[0][0]:
            ok, msg = pending.pop(0)[1](sup, t)
            assert ok, msg

    log = fly(body, sup.step, duration, hook=hook).arrays()
    tel = log['telemetry']
    ref = tel[:, [L['ref_x'], L['ref_y'], L['ref_z']]]
    return sup, spec, body, log['t'], log['p'], ref, tel


def test_hover_holds_within_a_millimetre():
    sup, spec, _, t, p, ref, tel = _flight(8.0)
    assert sup.mode == Mode.HOVER
    assert ref[-1] == pytest.approx((0.0, 0.0, PARAMS.reference.sequencer.hover_altitude))
    steady = t > 5.0
    assert np.abs(p[steady] - ref[steady]).max() < 1e-3
    # Sensor noise (mocap-grade position, 3 deg/s gyro): still millimetres.
    sup, spec, _, t, p, ref, tel = _flight(8.0, position_noise=1e-4, velocity_noise=0.01,
                                           attitude_noise=0.005, rate_noise=0.05)
    steady = t > 5.0
    rms = np.sqrt(((p[steady] - ref[steady]) ** 2).mean(axis=0))
    assert np.all(rms < 1e-3) and np.abs(p[steady] - ref[steady]).max() < 3e-3


def test_adaptation_converges_toward_the_truth_under_mismatch():
    hover_z = PARAMS.reference.sequencer.hover_altitude
    a, th = PARAMS.arc.attitude, PARAMS.arc.altitude
    m0 = th.theta_initial[0]
    for scale, sign in ((1.1, 1.0), (0.9, -1.0)):
        offsets = tuple(sign * x for x in MISMATCH['torque_offset'])
        sup, spec, _, t, p, ref, tel = _flight(
            25.0, mass=0.0124 * scale, torque_gain=MISMATCH['torque_gain'],
            torque_offset=offsets)
        flying = t > 0.01
        # Every adapted parameter stays inside its projection bounds the whole flight.
        m = tel[flying, L['m_hat']]
        assert th.theta_min[0] <= m.min() and m.max() <= th.theta_max[0]
        for i, key in enumerate(('tau_x0_hat', 'tau_y0_hat', 'tau_z0_hat')):
            col = tel[flying, L[key]]
            assert a.tau_min[i] <= col.min() and col.max() <= a.tau_max[i]
        for i, key in enumerate(('d_roll_hat', 'd_pitch_hat', 'd_yaw_hat')):
            col = tel[flying, L[key]]
            assert a.d_min[i] <= col.min() and col.max() <= a.d_max[i]
        end = tel[-1]
        # Hover thrust: m_hat g - d_z_hat -> the true weight; the mass moves >= 85 % of the way.
        weight = end[L['m_hat']] * PARAMS.arc.gravity - end[L['d_z_hat']]
        assert weight == pytest.approx(spec.mass * spec.gravity, rel=2e-3)
        assert abs(end[L['m_hat']] - spec.mass) < 0.15 * abs(m0 - spec.mass)
        # Torque trims (tau_0 + d) -> the true offsets in controller units (offset / gain).
        truth = np.array(offsets) / np.array(MISMATCH['torque_gain'])
        trims = np.array([end[L['tau_x0_hat']] + end[L['d_roll_hat']],
                          end[L['tau_y0_hat']] + end[L['d_pitch_hat']],
                          end[L['tau_z0_hat']] + end[L['d_yaw_hat']]])
        assert trims[:2] == pytest.approx(truth[:2], rel=0.01)
        assert trims[2] == pytest.approx(truth[2], rel=0.1)     # yaw adapts slowest
        start = np.array(a.tau_initial) + np.array(a.d_initial)
        assert np.all(np.abs(trims - truth) < 0.2 * np.abs(start - truth))
        steady = t > 15.0
        assert np.abs(p[steady] - ref[steady]).max() < 2e-3
        assert p[-1, 2] == pytest.approx(hover_z, abs=1e-3)


def test_altitude_steps_stay_in_the_prescribed_envelope():
    src = AltitudeStepFilter(PARAMS.reference.altitude_step)
    bounds = []

    def start(sup, t):
        src.reset(t, sup.sequencer.filter.last.position, 0.0)
        return sup.track(t, src)

    def step_to(z):
        def act(sup, t):
            src.set_target(t, z)
            return True, ''
        return act

    events = [(4.0, start), (5.0, step_to(0.5)), (12.0, step_to(0.2))]
    sup, spec, body, t, p, ref, tel = _flight(20.0, events, mass=0.0124 * 1.1, **MISMATCH)
    for tk in t[t >= 5.0]:
        bounds.append(src.error_bound(tk) if tk >= 12.0 else _bound_first(src, tk))
    err = np.abs(p[t >= 5.0, 2] - ref[t >= 5.0, 2])
    assert np.all(err < np.array(bounds))
    # 8 s after the 300 mm step the first-order reference is 300 e^(-8 / 1.5) = 1.4 mm away.
    assert ref[-1, 2] - 0.2 == pytest.approx(0.3 * np.exp(-(20.0 - 12.0) / 1.5), abs=1e-4)
    assert p[-1, 2] == pytest.approx(ref[-1, 2], abs=5e-4)
    # Both steps used the bounded rate or less.
    vz = tel[t >= 5.0, L['ref_vz']]
    assert np.abs(vz).max() <= PARAMS.reference.altitude_step.max_rate + 1e-9
    assert sup.mode == Mode.TRACK


def _bound_first(src, tk):
    """Bound of the first step (the filter has since been re-stepped): recompute it."""
    c = src.config
    age = max(0.0, tk - 5.0)        # 100 mm step: under max_rate * tau, no linear segment
    return (c.envelope_initial - c.envelope_final) * np.exp(-age / c.envelope_time_constant) \
        + c.envelope_final


def test_figure8_tracks_within_bounds():
    fig = []

    def start(sup, t):
        fig.append(Figure8(PARAMS.reference.figure8, t))
        return sup.track(t, fig[0])

    sup, spec, body, t, p, ref, tel = _flight(19.0, [(4.0, start)], **MISMATCH)
    mode = tel[:, L['mode']]
    track = mode == Mode.TRACK
    assert track.sum() * 0.002 == pytest.approx(fig[0].duration, abs=0.01)
    err = p[track] - ref[track]
    rms = np.sqrt((err ** 2).mean(axis=0))
    # Stated bounds: 10 mm RMS and 15 mm max laterally (the 2 Hz input filters lag), 1 mm in z.
    assert np.all(rms[:2] < 0.010) and np.all(np.abs(err[:, :2]).max(axis=0) < 0.015)
    assert rms[2] < 1e-3
    # The figure really was flown: x spans +-0.2 m and y +-0.1 m.
    assert p[track, 0].max() > 0.19 and p[track, 0].min() < -0.19
    assert p[track, 1].max() > 0.09 and p[track, 1].min() < -0.09
    assert sup.mode == Mode.HOVER         # back to hover at the end of the figure
