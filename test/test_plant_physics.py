"""Plant behaviour against known answers: free fall, ground contact, identified force map."""

import dataclasses
import math

from flapping_flight.config import ConfigError
from flapping_flight.geometry import quat_to_rot
import numpy as np
import pytest
from sim_node.identify import cycle_average, identify
from sim_node.plant import load_plant_config, Plant, PlantInputError, SimulationDiverged

CFG = load_plant_config()
G = CFG.sim.gravity
GF = 1000.0 / G
#: MODEL.md 12.2 (torso held): u_z [V] -> mean lift [gf], stroke amplitude [deg].
TABLE_LIFT = {6: 5.18, 8: 8.70, 10: 12.51, 12: 16.54, 14: 20.73, 16: 25.05, 18: 25.78}
TABLE_AMPLITUDE = {6: 44, 8: 55, 10: 65, 12: 75, 14: 83, 16: 91, 18: 94}


def quiet_plant(**kwargs):
    return Plant(CFG, seed=0, randomize=False, sensor_noise=False, actuation_noise=False,
                 **kwargs)


def test_free_fall_at_g():
    """In vacuum the whole multibody falls at g; in air the wings' drag slows it a little."""
    vacuum = dataclasses.replace(CFG, vehicle=dataclasses.replace(
        CFG.vehicle, aero=dataclasses.replace(CFG.vehicle.aero, air_density=0.0)))
    drops = []
    for cfg in (vacuum, CFG):
        plant = Plant(cfg, seed=0, randomize=False, sensor_noise=False, actuation_noise=False)
        start = plant.reset(position=(0.0, 0.0, 2.0))
        for _ in range(100):
            state = plant.step([0, 0, 0, 0]).state
        t = state.t
        assert t == pytest.approx(0.2)
        drop = start.position[2] - state.position[2]
        drops.append(drop)
        if cfg is vacuum:
            # Semi-implicit Euler: exact up to g dt t / 2 = 0.1 mm.
            assert drop == pytest.approx(0.5 * G * t * t, abs=1.5e-4)
            assert state.velocity[2] == pytest.approx(-G * t, rel=1e-6)
            assert np.allclose(state.position[:2], 0.0, atol=1e-6)
        else:
            # Wings hanging edge-on to the fall (alpha = 0) feel almost no drag.
            assert 0.99 * drops[0] < drop <= drops[0]
        assert not state.contact


def test_resting_on_the_ground_is_stable():
    plant = quiet_plant()
    start = plant.reset()
    heights = []
    for i in range(500):
        state = plant.step([0, 0, 0, 0]).state
        if i >= 250:
            heights.append(state.position[2])
    base_bottom = quat_to_rot(state.quat) @ np.array(
        [0, 0, CFG.vehicle.geometry.base_z - 0.5 * CFG.vehicle.geometry.base_thickness])
    origin = state.position - quat_to_rot(state.quat) @ np.array(CFG.vehicle.torso.com)
    penetration = CFG.sim.ground.height - (origin + base_bottom)[2]
    assert state.contact and not state.crashed
    assert penetration < 0.5e-3
    assert np.linalg.norm(state.position[:2] - start.position[:2]) < 1e-5
    assert np.std(heights) < 1e-7
    assert np.linalg.norm(state.velocity) < 1e-4


def test_enough_amplitude_lifts_off():
    plant = quiet_plant()
    start = plant.reset()
    for _ in range(150):
        state = plant.step([15.0, 0, 0, 0]).state
    assert not state.contact and not plant.crashed
    assert state.position[2] - start.position[2] > 0.02
    assert state.velocity[2] > 0.0


@pytest.fixture(scope='module')
def held():
    return quiet_plant(fixed_base=True)


@pytest.mark.parametrize('volts', sorted(TABLE_LIFT))
def test_held_lift_and_amplitude_match_model_table(held, volts):
    avg = cycle_average(held, (float(volts), 0.0, 0.0, 0.0))
    assert avg.force[2] * GF == pytest.approx(TABLE_LIFT[volts], rel=0.10)
    assert math.degrees(avg.stroke_amplitude) == pytest.approx(TABLE_AMPLITUDE[volts], rel=0.10)
    assert math.degrees(avg.rotation_peak) <= 50.0


def test_lift_at_18_volts_and_hover_amplitude():
    fmap, runs = identify(CFG, lift_voltages=(6.0, 8.0, 10.0, 12.0, 14.0), beats=12)
    assert 9.6 <= fmap.hover_amplitude <= 10.2
    held = quiet_plant(fixed_base=True)
    lift18 = cycle_average(held, (18.0, 0, 0, 0), 12, 12).force[2] * GF
    assert lift18 == pytest.approx(26.0, abs=1.5)
    # Torque signs: +delta_v -> +roll, +v_0 -> +pitch, +delta_sigma -> +yaw (MODEL.md 0.1).
    assert fmap.k_tx > 0.0 and fmap.k_ty > 0.0 and fmap.k_tz > 0.0
    # MODEL.md 12.2 reproduction: 1.05 N mm/V roll and 0.58 N mm/V pitch.
    assert fmap.k_tx == pytest.approx(1.05e-3, rel=0.10)
    assert fmap.k_ty == pytest.approx(0.58e-3, rel=0.10)
    amps = [r.stroke_amplitude for r in runs['lift']]
    assert all(b > a for a, b in zip(amps, amps[1:]))


def test_imu_at_rest_reads_g_up_with_bias():
    plant = Plant(CFG, seed=3, randomize=False, actuation_noise=False)
    plant.reset()
    gyro, accel = [], []
    for _ in range(500):
        res = plant.step([0, 0, 0, 0])
        gyro += [s.gyro for s in res.sensors.imu]
        accel += [s.accel for s in res.sensors.imu]
    assert len(gyro) == 1000
    n = len(gyro)
    imu = CFG.sensors.imu
    tol_g = 4 * imu.gyro_noise_std / math.sqrt(n)
    tol_a = 4 * imu.accel_noise_std / math.sqrt(n)
    assert np.allclose(np.mean(gyro, axis=0), plant.sensors.gyro_bias, atol=tol_g)
    assert np.linalg.norm(plant.sensors.gyro_bias) > 0.0
    assert np.allclose(np.mean(accel, axis=0), [0.0, 0.0, G], atol=tol_a)
    assert np.std(np.asarray(gyro)[:, 0]) == pytest.approx(imu.gyro_noise_std, rel=0.1)


def test_mocap_arrives_exactly_the_latency_late_and_starts_true():
    plant = Plant(CFG, seed=4, randomize=False, actuation_noise=False, sensor_noise=False)
    start = plant.reset(position=(0.1, -0.2, 1.0))
    mc = CFG.sensors.mocap
    latency = mc.latency_samples * mc.period_substeps * CFG.sim.timestep
    samples, truth = [], {}
    for _ in range(100):
        res = plant.step([0, 0, 0, 0])
        samples += res.sensors.mocap
        truth[round(res.state.t, 6)] = res.state.position
    assert latency == pytest.approx(0.025)
    assert len(samples) == pytest.approx(100 * 2e-3 * 200, abs=1)
    for s in samples:
        assert s.t_arrival - s.t_capture == pytest.approx(latency, abs=1e-12)
    # The delay line starts full of the true initial pose (MODEL.md 11, B3).
    first = samples[0]
    assert first.t_capture < 0.0 and np.allclose(first.position, start.position, atol=1e-9)
    # Later samples show where the robot was at capture, not at arrival.
    late = [s for s in samples if round(s.t_capture, 6) in truth and s.t_capture > 0.05]
    assert late
    for s in late:
        assert np.allclose(s.position, truth[round(s.t_capture, 6)], atol=1e-6)


def test_same_seed_same_randomized_vehicle():
    a = Plant(CFG, seed=11)
    b = Plant(CFG, seed=11)
    a.reset(seed=5)
    b.reset(seed=5)
    assert a.vehicle == b.vehicle
    a.reset(seed=6)
    assert a.vehicle != b.vehicle
    assert a.vehicle.motor.resistance_left >= CFG.vehicle.motor.resistance_left
    ra = [a.step([10, 0, 0, 0]).state.position for _ in range(20)]
    a.reset(seed=5)
    rb = [a.step([10, 0, 0, 0]).state.position for _ in range(20)]
    b.reset(seed=5)
    rc = [b.step([10, 0, 0, 0]).state.position for _ in range(20)]
    assert np.array_equal(rb, rc) and not np.array_equal(ra, rb)


def test_bad_commands():
    plant = quiet_plant()
    plant.reset()
    with pytest.raises(PlantInputError, match='NaN'):
        plant.step([float('nan'), 0, 0, 0])
    with pytest.raises(PlantInputError, match='4 numbers'):
        plant.step([1.0, 2.0])
    res = plant.step([40.0, -9.0, 0.0, 1.0])
    assert plant.clamped_commands == 1
    assert np.allclose(res.command, [18.0, -3.0, 0.0, 0.15])
    assert np.all(np.isfinite(res.state.position))


def test_divergence_stops_with_a_clear_error():
    sim = dataclasses.replace(CFG.sim, divergence=dataclasses.replace(
        CFG.sim.divergence, max_speed=0.5))
    plant = Plant(dataclasses.replace(CFG, sim=sim), seed=0, randomize=False)
    plant.reset(position=(0, 0, 5.0))
    with pytest.raises(SimulationDiverged, match='speed'):
        for _ in range(200):
            plant.step([0, 0, 0, 0])


def test_malformed_vehicle_yaml_names_the_key(tmp_path):
    text = (tmp_path / 'v.yaml')
    src = open(CFG_PATH()).read().replace('gear_ratio: 10.0', 'gear_ratio: ten')
    text.write_text(src)
    with pytest.raises(ConfigError, match=r'vehicle\.motor\.gear_ratio.*expected a number'):
        load_plant_config(vehicle=text)
    text.write_text(src.replace('gear_ratio: ten', 'gear_ratio: 10.0').replace(
        '      hinge:', '      hinge_typo:'))
    with pytest.raises(ConfigError, match='hinge_typo'):
        load_plant_config(vehicle=text)


def CFG_PATH():
    from flapping_flight.config import resolve
    return resolve('vehicle.yaml')


def test_crash_is_detected_when_landing_on_a_wing():
    plant = quiet_plant()
    plant.reset(position=(0.0, 0.0, 0.15), rpy=(1.4, 0.0, 0.0))
    crashed = False
    for _ in range(200):
        state = plant.step([0, 0, 0, 0]).state
        crashed |= state.crashed
    assert crashed and plant.crashed and plant.crash_reason


def test_imu_reads_zero_specific_force_in_free_fall():
    """A real accelerometer reads zero specific force in free fall, whatever the attitude."""
    vacuum = dataclasses.replace(CFG, vehicle=dataclasses.replace(
        CFG.vehicle, aero=dataclasses.replace(CFG.vehicle.aero, air_density=0.0)))
    plant = Plant(vacuum, seed=0, randomize=False, sensor_noise=False, actuation_noise=False)
    plant.reset(position=(0.0, 0.0, 3.0), rpy=(0.3, -0.2, 1.0))
    accel = []
    for _ in range(50):
        accel += [s.accel for s in plant.step([0, 0, 0, 0]).sensors.imu]
    assert np.allclose(accel, 0.0, atol=1e-6)


def test_imu_sample_is_the_mean_of_its_period_substeps():
    """Each IMU sample is the mean of the 10 substeps ending at it (anti_alias 'mean').

    A MEMS IMU's decimation, checked against a 10 kHz point-sampled IMU on the same flight.
    """
    imu = CFG.sensors.imu
    assert imu.anti_alias == 'mean' and imu.period_substeps == 10

    def flight(**changes):
        sensors = dataclasses.replace(CFG.sensors, imu=dataclasses.replace(imu, **changes))
        plant = Plant(dataclasses.replace(CFG, sensors=sensors), seed=0, randomize=False,
                      sensor_noise=False, actuation_noise=False)
        plant.reset(position=(0.0, 0.0, 1.0))
        out = []
        for _ in range(40):                 # flapping near hover: wing-stop impulses
            out += plant.step([12.0, 0.3, 0.2, 0.02]).sensors.imu
        return ({round(s.t / CFG.sim.timestep): s.gyro for s in out},
                {round(s.t / CFG.sim.timestep): s.accel for s in out})

    gyro, accel = flight()
    gyro_10k, accel_10k = flight(anti_alias='none', period_substeps=1)
    assert len(gyro) == 80 and len(gyro_10k) == 800
    for k in list(accel)[1:]:
        window = range(k - 9, k + 1)
        assert np.allclose(accel[k], np.mean([accel_10k[j] for j in window], axis=0), atol=1e-9)
        assert np.allclose(gyro[k], np.mean([gyro_10k[j] for j in window], axis=0), atol=1e-12)
    # The point samples differ from the mean: the substeps' acceleration swings within 1 ms.
    spread = np.std([accel_10k[j] - accel[k] for k in list(accel)[1:]
                     for j in range(k - 9, k + 1)])
    assert spread > 1.0


WARM_UP_PROBE = """
import gc, sys
import numpy as np
from sim_node.plant import load_plant_config, Plant, warm_up
cfg = load_plant_config()
if sys.argv[1] == 'warm':
    warm_up(cfg)
plant = Plant(cfg, seed=3)
plant.reset(seed=3)
gc.collect()
before = len(gc.get_objects())
plant.step(np.zeros(4))
print(len(gc.get_objects()) - before)
"""


def test_warm_up_loads_the_compiled_tick_before_the_first_step():
    """After `warm_up` a process's first tick builds no objects; without, tens of thousands.

    Those are the numba tick loaded from its cache. A real-time process freezes what exists
    after warming up, so nothing is left for a long full collection later.
    """
    import subprocess
    import sys
    new = {}
    for mode in ('cold', 'warm'):
        out = subprocess.run([sys.executable, '-c', WARM_UP_PROBE, mode], capture_output=True,
                             text=True, timeout=120, check=True)
        new[mode] = int(out.stdout.split()[-1])
    assert new['cold'] > 10_000
    assert new['warm'] < 200
