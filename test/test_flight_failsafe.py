"""Closed loop on the MuJoCo plant: mocap dropouts, bad input and the tilt failsafe.

Each test hovers the randomized plant (noise and the 25 ms mocap latency on) in
`sim_node.lockstep.ClosedLoop`, then loses mocap, corrupts a sample or a tick, or knocks the
robot over, and checks what the stack does about it.
"""

import math

from flapping_flight.control import Mode, MOTORS_OFF, TELEMETRY_LABELS
from flapping_flight.missions import load_mission_config
from flapping_flight.stack import load_stack_config
import numpy as np
import pytest
from sim_node.lockstep import ClosedLoop
from sim_node.plant import load_plant_config

L = {name: i for i, name in enumerate(TELEMETRY_LABELS)}
STACK = load_stack_config()
SUP = STACK.controller.supervisor
TIMES = load_mission_config().times
WING_LENGTH = load_plant_config().vehicle.aero.wing_length      # 70 mm


def hovering(seed: int, settle: float = 4.5, hold: float = 1.5) -> ClosedLoop:
    """Return a loop that took off from the ground and hovers (settled) at 0.4 m."""
    loop = ClosedLoop(load_plant_config(), STACK, seed=seed)
    loop.run(TIMES.ground_wait)
    ok, message = loop.supervisor.takeoff(loop.t)
    assert ok, message
    loop.run(settle, until=lambda lp: lp.supervisor.mode == Mode.HOVER)
    loop.run(hold)
    assert loop.supervisor.mode == Mode.HOVER
    return loop


@pytest.mark.parametrize('seed', [1, 2, 3, 4, 5, 6])
def test_half_second_mocap_dropout_keeps_the_robot_within_a_wing_length(seed):
    # Dead reckoning on the IMU's decimated (anti-aliased) accelerometer; point samples of the
    # plant drifted 77-231 mm over these seeds (the wingbeat aliased into the band).
    loop = hovering(seed, hold=3.0)
    t0 = loop.t + 0.1
    loop.plant.add_mocap_dropout(t0, t0 + 0.5)
    start = len(loop.log.t)
    loop.run(2.5)
    a = loop.log.arrays()
    tel = a['telemetry'][start:]
    ref = tel[:, [L['ref_x'], L['ref_y'], L['ref_z']]]
    dev = np.linalg.norm(a['true_position'][start:] - ref, axis=1)
    assert dev.max() < WING_LENGTH, dev.max()
    # The estimator flagged the loss, the supervisor rode it out (no blind landing).
    assert loop.supervisor.mode == Mode.HOVER
    assert all(e.mode != Mode.EMERGENCY_LAND for e in loop.supervisor.events)
    # ... and the estimate is back on mocap (the growth of its covariance let the first fixes
    # in).
    assert np.abs(a['est_position'][-1] - a['true_position'][-1]).max() < 2e-3


@pytest.mark.parametrize('seed', [1, 2, 3, 4, 5, 6])
def test_longer_mocap_loss_leads_to_a_controlled_landing(seed):
    loop = hovering(seed)
    t0 = loop.t + 0.1
    loop.plant.add_mocap_dropout(t0, t0 + 60.0)
    loop.run(15.0, until=lambda lp: lp.supervisor.mode == Mode.IDLE)
    events = loop.supervisor.pop_events()
    kinds = [e.mode for e in events]
    assert kinds[-2:] == [Mode.EMERGENCY_LAND, Mode.IDLE]
    blind = next(e for e in events if e.mode == Mode.EMERGENCY_LAND)
    assert 'mocap lost' in blind.reason
    # The blind landing starts after the grace time, and ends motors off on the floor, upright.
    assert blind.t - t0 == pytest.approx(SUP.position_unhealthy_grace
                                         + STACK.position.mocap_timeout, abs=0.1)
    assert 'motors off' in events[-1].reason
    loop.run(0.1)
    assert loop.last.command == MOTORS_OFF
    state = loop.state
    assert state.contact and not loop.plant.crashed
    w, x, y, z = state.quat
    assert 1.0 - 2.0 * (x * x + y * y) > math.cos(0.3)          # within 17 deg of upright


def test_nan_sensor_sample_is_rejected_counted_and_never_propagated():
    loop = hovering(4, settle=4.0)
    step = loop.plant.step
    bad = {'left': 3}

    def corrupt(cmd):
        result = step(cmd)
        if bad['left'] > 0 and result.sensors.imu:
            bad['left'] -= 1
            sample = result.sensors.imu[0]
            sample.accel[1] = math.nan
            sample.gyro[2] = math.inf
        return result
    loop.plant.step = corrupt
    counts = []
    while bad['left'] > 0:
        before = loop.stack.marg.rejected['imu']
        left = bad['left']
        loop.step()
        if bad['left'] < left:
            counts.append(loop.stack.marg.rejected['imu'] - before)
            assert np.isfinite(loop.last.attitude.quat).all()
            assert np.isfinite(loop.last.position.position).all()
    assert len(counts) == 3 and all(c >= 1 for c in counts), counts
    loop.run(1.0)
    a = loop.log.arrays()
    assert np.isfinite(a['est_quat']).all() and np.isfinite(a['est_position']).all()
    assert np.isfinite(a['command']).all()
    assert loop.supervisor.mode == Mode.HOVER


def test_non_positive_and_huge_dt_are_rejected():
    loop = hovering(6, settle=4.0)
    out = loop.last
    stack, sup = loop.stack, loop.supervisor
    t = loop.t
    # The same tick again (dt = 0) and a tick back in time: rejected, previous output returned.
    for t_bad in (t, t - 0.002):
        cmd, _ = sup.step(t_bad, out.estimate)
        assert cmd == sup.command
    assert sup.rejected_ticks == 2
    pos_before = stack.position.rejected['tick_dt']
    stack.position.update(t, [], out.attitude.quat, [])
    assert stack.position.rejected['tick_dt'] == pos_before + 1
    # A huge step (1 s, > max_dt): the ARC refuses it and holds its output.
    arc = sup.arc
    held = arc.command
    cmd, _ = arc.step(t + 1.0, out.estimate, sup.last_reference, 1.0)
    assert cmd == held and arc.rejected_dt == 1
    # The flight goes on unharmed.
    loop.run(1.0)
    assert sup.mode == Mode.HOVER


def test_tilt_beyond_the_limit_outside_a_maneuver_cuts_the_motors_with_a_reason():
    loop = hovering(4, settle=4.0)
    loop.plant.data.qvel[3] += 40.0          # a 40 rad/s roll kick (body rate)
    loop.run(0.5, until=lambda lp: lp.supervisor.mode == Mode.FAILSAFE)
    sup = loop.supervisor
    assert sup.mode == Mode.FAILSAFE
    assert 'tilt' in sup.reason and 'motors off' in sup.reason
    loop.run(0.1)
    assert loop.last.command == MOTORS_OFF
    assert not sup.takeoff(loop.t)[0]
