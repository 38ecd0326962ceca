"""Supervisor on the force-map plant: mission, failsafes (tilt, NaN, lost position), refusals."""

import math

from flapping_flight.control.inputs import Estimate, Residual
from flapping_flight.control.params import load_controller_params
from flapping_flight.control.supervisor import Mode, MOTORS_OFF, Supervisor, TELEMETRY_LABELS
from forcemap_plant import fly, ForceMapPlant, PlantSpec
import numpy as np
import pytest

PARAMS = load_controller_params()
SUP = PARAMS.supervisor
SEQ = PARAMS.reference.sequencer
L = {k: i for i, k in enumerate(TELEMETRY_LABELS)}
MISMATCH = {'torque_gain': (1.2, 1.8, 1.7), 'torque_offset': (2e-4, -1e-4, -5e-5)}
NAN3 = [math.nan] * 3


def _flight(duration, events=(), estimate_hook=None, residual=None, mission=False, **plant):
    sup = Supervisor(PARAMS)
    body = ForceMapPlant(PlantSpec.nominal(PARAMS, **plant))
    start = Supervisor.start_mission if mission else Supervisor.takeoff
    pending = [(0.005, lambda s, t, b: start(s, t))] + list(events)

    def hook(t, b):
        while pending and t >= pending[0][0]:
            pending.pop(0)[1](sup, t, b)

    def step(t, est):
        return sup.step(t, est, residual(t) if residual else None)

    log = fly(body, step, duration, hook=hook, estimate_hook=estimate_hook).arrays()
    return sup, body, log


def _kick(rate):
    def act(sup, t, body):
        body.w = [rate, 0.0, 0.0]
    return act


def test_mission_takeoff_hover_11s_land_motors_off_when_down():
    sup, body, log = _flight(24.0, mission=True, **MISMATCH)
    t, p, cmd, tel = log['t'], log['p'], log['command'], log['telemetry']
    mode = tel[:, L['mode']]
    hover = mode == Mode.HOVER
    assert hover.sum() * 0.002 == pytest.approx(SEQ.hover_duration, abs=0.01)
    assert np.abs(p[hover, 2] - SEQ.hover_altitude).max() < 0.003
    events = list(sup.events)
    assert [e.mode for e in events] == [Mode.TAKEOFF, Mode.HOVER, Mode.LAND, Mode.IDLE]
    off = next(i for i in range(len(t)) if t[i] > 1.0 and not cmd[i].any())
    # Motors off only once down (within touchdown_error of the floor) with every error under
    # 10 mm ...
    ref = tel[off - 1, [L['ref_x'], L['ref_y'], L['ref_z']]]
    assert np.abs(p[off] - ref).max() < SEQ.touchdown_error
    assert p[off, 2] < SEQ.touchdown_error and body.on_ground
    assert 'down' in events[-1].reason
    # ... stay off afterwards, and the landing was soft (no harder than the descent plus a drop
    # from the touchdown band).
    assert not cmd[off:].any()
    g = PARAMS.arc.gravity
    assert body.impact_speed < SEQ.descent_speed + math.sqrt(2.0 * g * SEQ.touchdown_error)
    assert sup.mode == Mode.IDLE


def test_tilt_beyond_the_limit_cuts_the_motors():
    sup, body, log = _flight(4.0, [(3.0, _kick(25.0))])
    tel, cmd = log['telemetry'], log['command']
    assert sup.mode == Mode.FAILSAFE and 'tilt' in sup.reason
    first = int(np.argmax(tel[:, L['mode']] == Mode.FAILSAFE))
    assert not cmd[first:].any()
    # Cut within one tick of the observed tilt crossing the limit (the observation is a tick old).
    crossing = int(np.argmax(log['tilt'] > SUP.max_tilt))
    assert crossing <= first <= crossing + 2
    ok, msg = sup.takeoff(4.0)
    assert not ok and 'failsafe' in msg
    sup.reset(4.0)
    assert sup.mode == Mode.IDLE
    # The same kick during a policy maneuver is not cut (the ARC recovers instead).
    sup, body, log = _flight(5.0, [(2.99, lambda s, t, b: s.set_maneuver(True)),
                                   (3.0, _kick(25.0))])
    assert log['tilt'].max() > SUP.max_tilt
    assert sup.mode == Mode.HOVER


def _corrupt(t0, ticks, field):
    count = {'n': 0}

    def hook(t, est):
        if t >= t0 and count['n'] < ticks:
            count['n'] += 1
            parts = {'t': est.t, 'position': est.position, 'velocity': est.velocity,
                     'quat': est.quat, 'omega': est.omega,
                     'position_healthy': est.position_healthy}
            if field == 'attitude_healthy':
                parts[field] = False
            else:
                parts[field] = [math.nan] * len(parts[field])
            return Estimate(**parts)
        return est
    return hook


@pytest.mark.parametrize('field, ticks, mode', [
    ('quat', SUP.nonfinite_attitude_ticks, Mode.HOVER),          # bridged
    ('omega', SUP.nonfinite_attitude_ticks + 1, Mode.FAILSAFE),   # then motors off
    ('attitude_healthy', SUP.nonfinite_attitude_ticks + 1, Mode.FAILSAFE),   # MARG flag
    ('position', SUP.nonfinite_position_ticks, Mode.HOVER),
    ('velocity', SUP.nonfinite_position_ticks + 1, Mode.EMERGENCY_LAND),
])
def test_nan_inputs_never_reach_the_output(field, ticks, mode):
    def residual(t):
        return Residual(t, (math.nan, 0.0, 0.0, 0.0) if 3.0 < t < 3.1 else (0.0,) * 4)
    sup, body, log = _flight(3.5, estimate_hook=_corrupt(3.0, ticks, field),
                             residual=residual)
    cmd, tel = log['command'], log['telemetry']
    assert np.all(np.isfinite(cmd)) and np.all(np.isfinite(tel))
    assert sup.mode == mode
    assert sup.nonfinite_inputs == ticks
    # The NaN residual (3.0 < t < 3.1) is dropped on every tick the ARC runs with a residual
    # (not after the failsafe nor in the blind landing, which takes no residual).
    assert sup.arc.dropped_residuals == (50 if mode == Mode.HOVER else ticks - 1)
    if mode == Mode.FAILSAFE:
        assert 'attitude' in sup.reason
    if mode == Mode.HOVER:
        assert np.abs(np.array(log['p'][-1]) - (0.0, 0.0, SEQ.hover_altitude)).max() < 2e-3


def _mocap_lost(t0, t1=math.inf):
    frozen = {}

    def hook(t, est):
        if not t0 <= t < t1:
            return est
        frozen.setdefault('p', list(est.position))
        # The estimator keeps dead-reckoning the velocity but flags the position unhealthy.
        return Estimate(est.t, frozen['p'], est.velocity, est.quat, est.omega, False)
    return hook


def test_lost_position_leads_to_a_controlled_landing():
    sup, body, log = _flight(13.0, estimate_hook=_mocap_lost(5.0), **MISMATCH)
    t, p, cmd, tel = log['t'], log['p'], log['command'], log['telemetry']
    modes = [e.mode for e in sup.events]
    assert modes == [Mode.TAKEOFF, Mode.HOVER, Mode.EMERGENCY_LAND, Mode.IDLE]
    blind = next(e for e in sup.events if e.mode == Mode.EMERGENCY_LAND)
    assert blind.t == pytest.approx(5.0 + SUP.position_unhealthy_grace, abs=0.01)
    assert 'mocap' in blind.reason
    during = tel[:, L['mode']] == Mode.EMERGENCY_LAND
    # Descends at the configured speed, level (attitude from the MARG estimate), softly.
    vz = np.diff(p[during, 2]) / 0.002
    assert np.median(vz[vz < -0.05]) == pytest.approx(-SUP.emergency_descent_speed, rel=0.1)
    assert log['tilt'][during].max() < 0.05
    assert body.on_ground and body.impact_speed < SUP.emergency_descent_speed + 0.05
    off = int(np.argmax(t > sup.events[-1].t))
    assert not cmd[off:].any()
    assert np.abs(p[-1, :2]).max() < 0.01


def test_short_position_loss_is_ridden_through():
    sup, body, log = _flight(6.0, estimate_hook=_mocap_lost(3.0, 3.5))
    assert sup.mode == Mode.HOVER
    assert np.abs(log['p'][-1] - np.array((0.0, 0.0, SEQ.hover_altitude))).max() < 2e-3


def test_requests_are_checked():
    sup = Supervisor(PARAMS)
    ok, msg = sup.takeoff(0.0)
    assert not ok and 'estimate' in msg
    est = Estimate(0.0, [0.0, 0.0, 0.0], [0.0] * 3, [1.0, 0.0, 0.0, 0.0], [0.0] * 3, True)
    assert sup.step(0.0, est)[0] == MOTORS_OFF
    assert not sup.land(0.0)[0]
    assert not sup.set_setpoint(0.0, (0.0, 0.0, 0.3), 0.0)[0]
    unhealthy = Estimate(0.002, [0.0] * 3, [0.0] * 3, [1.0, 0.0, 0.0, 0.0], [0.0] * 3, False)
    sup.step(0.002, unhealthy)
    assert not sup.takeoff(0.002)[0]
    unaligned = Estimate(0.003, [0.0] * 3, [0.0] * 3, [1.0, 0.0, 0.0, 0.0], [0.0] * 3, True,
                         attitude_healthy=False)
    sup.step(0.003, unaligned)
    assert not sup.takeoff(0.003)[0]
    sup.step(0.004, est)
    assert sup.takeoff(0.004) == (True, 'taking off')
    assert not sup.takeoff(0.004)[0]
    cmd, tel = sup.step(0.006, est)
    assert cmd != MOTORS_OFF and tel[L['mode']] == Mode.TAKEOFF
    # A repeated or backwards stamp is rejected: same output, counted.
    again = sup.step(0.006, est)
    assert again[0] == cmd and sup.rejected_ticks == 1
    ok, msg = sup.set_setpoint(0.008, (math.nan, 0.0, 0.3), 0.0)
    assert not ok and 'finite' in msg
    assert sup.land(0.01) == (True, 'landing')
