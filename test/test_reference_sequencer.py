"""Takeoff -> hover -> land sequencer: phases, timing and the motors-off rule (< 10 mm, down)."""

from flapping_flight.control.params import load_controller_params
from flapping_flight.reference import Phase, Sequencer
import numpy as np
import pytest

PARAMS = load_controller_params()
CFG = PARAMS.reference.sequencer
DT = 0.002


def _mission(offset=(0.0, 0.0, 0.0), t_end=20.0, hover=2.0, floor=0.0):
    """Fly the sequencer with an estimate = reference (pinned at the floor) + offset."""
    seq = Sequencer(CFG, PARAMS.reference.waypoint)
    seq.start(0.0, (0.05, -0.02, floor), 0.3, hover_duration=hover)
    t, log = 0.0, []
    est = np.array([0.05, -0.02, floor])
    while t < t_end and seq.phase != Phase.DOWN:
        t += DT
        ref = seq.update(t, est, (0.0, 0.0, 0.0))
        est = np.array(ref.position)
        est[2] = max(est[2], floor)
        est += offset
        log.append((t, seq.phase, ref, est.copy()))
    return seq, log


def test_mission_phases_heights_and_motors_off_when_down():
    seq, log = _mission()
    phases = [p for _, p, _, _ in log]
    # Phases in order, no going back.
    order = [Phase.TAKEOFF, Phase.HOVER, Phase.LAND, Phase.DOWN]
    seen = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert seen == order
    t_hover = next(t for t, p, _, _ in log if p == Phase.HOVER)
    # Climb ramp at the climb speed plus the filter's lag, then the hover height.
    assert t_hover == pytest.approx(CFG.hover_altitude / CFG.climb_speed
                                    + 4 / seq.filter.omega, abs=0.5)
    hover_refs = [r for _, p, r, _ in log if p == Phase.HOVER]
    assert hover_refs[-1].position[2] == pytest.approx(CFG.hover_altitude, abs=CFG
                                                       .arrival_tolerance)
    assert max(abs(r.velocity[2]) for _, _, r, _ in log) <= CFG.climb_speed + 1e-9
    t_land = next(t for t, p, _, _ in log if p == Phase.LAND)
    assert t_land - t_hover == pytest.approx(2.0, abs=2 * DT)
    # Lands where it took off (same altitude), under the hover point, motors off.
    t_down, _, ref_down, est_down = log[-1]
    assert seq.phase == Phase.DOWN and not seq.motors_on
    # The touchdown check starts once the descent is within touchdown_error of the ground.
    assert 0.0 <= ref_down.position[2] <= CFG.touchdown_error
    assert 0.0 <= est_down[2] < CFG.touchdown_error
    assert np.allclose(ref_down.position[:2], (0.05, -0.02), atol=1e-9)
    assert 'down' in seq.note
    descent = max(abs(r.velocity[2]) for t, p, r, _ in log if p == Phase.LAND)
    assert descent <= CFG.descent_speed + 1e-9


def test_motors_stay_on_while_errors_exceed_10mm():
    # A 12 mm vertical error (e.g. an estimate bias) never satisfies "down and < 10 mm".
    seq, log = _mission(offset=(0.0, 0.0, 0.012), t_end=20.0)
    assert seq.phase == Phase.LAND and seq.motors_on
    # A 12 mm lateral error pinned by the floor: motors stay on until the timeout, then off.
    seq, log = _mission(offset=(0.012, 0.0, 0.0), t_end=30.0)
    assert seq.phase == Phase.DOWN and 'pinned' in seq.note
    t_settle = next(t for t, p, r, _ in log
                    if p == Phase.LAND and r.position[2] <= CFG.touchdown_error)
    assert log[-1][0] - t_settle >= CFG.touchdown_timeout
    # 8 mm on every axis is under the limit: off after the hold time.
    seq, log = _mission(offset=(0.008, -0.008, 0.0))
    assert seq.phase == Phase.DOWN and 'pinned' not in seq.note


def test_land_request_and_hover_point_moves():
    seq = Sequencer(CFG, PARAMS.reference.waypoint)
    seq.start(0.0, (0.0, 0.0, 0.0), 0.0)               # hover until told
    t = 0.0
    while seq.phase != Phase.HOVER:
        t += DT
        seq.update(t, (0.0, 0.0, 0.0))
    assert seq.set_hover_point(t, (0.1, 0.0, 0.3), 0.0)
    t_move = t
    while t < t_move + 5.0:
        t += DT
        r = seq.update(t, (0.0, 0.0, 0.0))
    assert r.position == pytest.approx((0.1, 0.0, 0.3), abs=1e-4)
    assert seq.phase == Phase.HOVER
    seq.land(t)
    assert seq.phase == Phase.LAND
    assert not seq.set_hover_point(t, (0.0, 0.0, 0.4), 0.0)
