"""Closed loop on the MuJoCo plant: the figure-8 and altitude-step missions, and `fly`.

Randomization, sensor noise and the 25 ms mocap latency are on (`run_mission` defaults).
"""

import json

from flapping_flight import fly
from flapping_flight.control import Mode, TELEMETRY_LABELS
from flapping_flight.missions import load_mission_config, run_mission
from flapping_flight.stack import load_stack_config
import numpy as np
import pytest

L = {name: i for i, name in enumerate(TELEMETRY_LABELS)}
REF = load_stack_config().controller.reference
MISSIONS = load_mission_config()


def test_figure8_is_flown_and_tracked():
    r = run_mission('figure8', seed=4)
    assert r.success, r.failure
    assert [m for _, m, _ in r.events] == ['TAKEOFF', 'HOVER', 'TRACK', 'HOVER', 'LAND', 'IDLE']
    tel, p = r.log['telemetry'], r.log['true_position']
    track = tel[:, L['mode']] == Mode.TRACK
    ref = tel[:, [L['ref_x'], L['ref_y'], L['ref_z']]]
    ground = p[0]
    # The reference is the figure: x = 0.2 sin(2 pi t / 10), y = 0.1 sin(4 pi t / 10) at 0.4 m.
    fig = REF.figure8
    span = ref[track].max(axis=0) - ref[track].min(axis=0)
    assert span[0] == pytest.approx(2 * fig.amplitude[0], rel=0.01)
    assert span[1] == pytest.approx(2 * fig.amplitude[1], rel=0.01)
    assert np.abs(ref[track, 2] - fig.altitude).max() < 1e-9
    assert (track.sum() * 0.002) == pytest.approx(fig.laps * fig.period + fig.ramp_time, abs=0.01)
    # The robot flew it: the true CoM covers the figure and stays close to the reference.
    flown = p[track]
    assert flown[:, 0].max() - flown[:, 0].min() > 0.9 * span[0]
    assert flown[:, 1].max() - flown[:, 1].min() > 0.9 * span[1]
    err = p[track] - ref[track]
    rms = np.sqrt(np.mean(err ** 2, axis=0))
    assert np.all(rms < (0.02, 0.02, 0.012)), rms
    assert np.abs(err).max() < 0.06
    assert np.abs(p[-1, :2] - ground[:2]).max() < 0.06          # landed back at the start


def test_altitude_steps_follow_the_prescribed_envelope():
    r = run_mission('step', seed=6)
    assert r.success, r.failure
    tel, p = r.log['telemetry'], r.log['true_position']
    track = tel[:, L['mode']] == Mode.TRACK
    ref_z = tel[track, L['ref_z']]
    # Every step target is reached by the reference and by the robot.
    t = r.log['t'][track]
    dwell = MISSIONS.step.dwell
    for k, target in enumerate(MISSIONS.step.altitudes):
        end = (t >= t[0] + (k + 1) * dwell - 0.5) & (t < t[0] + (k + 1) * dwell)
        assert np.abs(ref_z[end] - target).max() < 0.02
        assert np.abs(p[track][end, 2] - target).max() < 0.03
    assert np.abs(p[track, 2] - ref_z).max() < 0.05
    assert r.table.transient[2].rms < 15.0


def test_fly_command_prints_the_table_as_json_and_plots(tmp_path, capsys):
    from flapping_flight.cli import main
    code = main(['fly', 'hover', '--seed', '4', '--hover-duration', '1.0', '--json',
                 '--plot', str(tmp_path)])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out['mission'] == 'hover' and out['seeds'] == [4]
    table = out['table']
    for part in ('transient', 'steady'):
        for axis in 'xyz':
            stats = table[part][axis]
            assert 0.0 <= stats['rms'] <= stats['peak'] < 200.0
    assert table['steady_seconds'] > 0.5 and out['flights'][0]['success']
    assert set(out['at_or_below_paper']) == {f'{p}.{a}.{s}' for p in ('transient', 'steady')
                                             for a in 'xyz' for s in ('rms', 'max')}
    pngs = sorted(path.name for path in tmp_path.glob('*.png'))
    assert len(pngs) == 3 and all(name.startswith('fly_hover_seed4') for name in pngs)
    assert fly.PAPER_TABLE['steady']['z'] == (3.95, 13.75)
