"""Synthetic hover flights with known truth, for the estimator tests.

A smooth hover: slow position and attitude wander (sums of sinusoids) plus the wingbeat: body
pitch rocking and a torso acceleration along x (fundamental and harmonics) and z (second
harmonic), at the vehicle's drive frequency. Everything is analytic, so the true attitude, rates,
acceleration, position and velocity are exact. The sensors follow the plant's sensor model with
the numbers of ``params/sim.yaml`` ``sensors`` (gyro bias and noise, specific-force
accelerometer, magnetometer with residual hard iron, mocap at 200 Hz stamped at capture and
delivered late), all drawn from one seeded generator. Samples are batched per 2 ms tick the way
the stack receives them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

from flapping_flight.config import load_params
from flapping_flight.datatypes import ImuSample, MagSample, MocapSample, SensorBatch
from flapping_flight.geometry import euler_to_quat, euler_to_rot, quat_to_euler, wrap_angle
import numpy as np

DEG = math.pi / 180.0


@dataclass(frozen=True)
class Motion:
    """Amplitudes of the synthetic hover (SI units; angles in rad)."""

    position_wander: tuple[float, float, float] = (0.02, 0.015, 0.01)   # m
    wander_frequency: tuple[float, float, float] = (0.5, 0.37, 0.29)    # Hz
    attitude_wander: tuple[float, float, float] = (2.0 * DEG, 2.0 * DEG, 3.0 * DEG)
    attitude_frequency: tuple[float, float, float] = (0.23, 0.31, 0.11)  # Hz
    yaw0: float = 0.3                                                   # rad
    pitch_rocking: float = 1.5 * DEG                                    # at the wingbeat
    accel_x_harmonics: tuple[float, ...] = (6.0, 3.0, 1.0)             # m/s^2 at f, 2f, 3f
    accel_z_second: float = 2.0                                         # m/s^2 at 2f
    hover_position: tuple[float, float, float] = (0.0, 0.0, 0.4)       # m
    drift_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)       # m/s, constant


@dataclass
class Flight:
    """A synthetic flight: per-tick sensor batches and the truth at each tick time."""

    ticks: np.ndarray                      # (N,) tick times [s]
    batches: list[SensorBatch]
    position: np.ndarray                   # (N, 3) [m, W]
    velocity: np.ndarray                   # (N, 3) [m/s, W]
    quat: np.ndarray                       # (N, 4) body to world
    rpy: np.ndarray                        # (N, 3) Z-Y-X roll, pitch, yaw [rad]
    omega: np.ndarray                      # (N, 3) [rad/s, B]
    gyro_bias: np.ndarray                  # (3,) [rad/s, B]
    hard_iron: np.ndarray                  # (3,) [T, B]
    control_period: float
    mocap_latency: float
    lost_captures: list[float] = field(default_factory=list)


class _Sines:
    """Sum of sinusoids per axis: value, first and second derivative (vectorised over t)."""

    def __init__(self) -> None:
        self.terms: list[tuple[int, float, float, float]] = []   # axis, amplitude, omega, phase

    def add(self, axis: int, amplitude: float, frequency: float, phase: float) -> None:
        self.terms.append((axis, amplitude, 2.0 * math.pi * frequency, phase))

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = np.zeros((t.size, 3))
        dx = np.zeros((t.size, 3))
        ddx = np.zeros((t.size, 3))
        for axis, a, w, ph in self.terms:
            arg = w * t + ph
            x[:, axis] += a * np.sin(arg)
            dx[:, axis] += a * w * np.cos(arg)
            ddx[:, axis] -= a * w * w * np.sin(arg)
        return x, dx, ddx


def _sensor_params() -> tuple[dict, float, float, float, float]:
    params = load_params('sim')
    sim = params['sim']
    vehicle = load_params('vehicle')['vehicle']
    return (params['sensors'], float(sim['timestep']), float(sim['control_period']),
            float(sim['gravity']), float(vehicle['drive']['frequency']))


def hover(duration: float, seed: int, motion: Motion | None = None,
          dropouts: tuple[tuple[float, float], ...] = (), batching: str = 'trailing',
          noise: bool = True) -> Flight:
    """Generate a synthetic hover flight.

    Parameters
    ----------
    duration
        Flight length [s].
    seed
        Seed of the one generator behind phases, biases and noise.
    motion
        Amplitudes; default `Motion()`.
    dropouts
        Capture-time intervals [t0, t1) whose mocap samples are lost.
    batching
        'trailing': tick k at t_k gets the samples with t in (t_{k-1}, t_k]; 'leading': the
        samples with t in [t_k, t_{k+1}) (the plant's order: a tick's samples are produced while
        it is integrated).
    noise
        False gives exact sensors (no bias, noise or hard iron).

    """
    motion = motion or Motion()
    sensors, timestep, control_period, gravity, f_wb = _sensor_params()
    rng = np.random.default_rng(seed)
    scale = 1.0 if noise else 0.0
    imu_cfg, mag_cfg, mc_cfg = sensors['imu'], sensors['mag'], sensors['mocap']
    gyro_bias = rng.normal(0.0, 1.0, 3) * np.array(imu_cfg['gyro_bias_std']) * scale
    accel_bias = rng.normal(0.0, 1.0, 3) * np.array(imu_cfg['accel_bias_std']) * scale
    hard_iron = rng.normal(0.0, mag_cfg['hard_iron_std'], 3) * scale
    field_world = np.array(mag_cfg['field_world'], dtype=float)

    pos = _Sines()
    att = _Sines()
    for k in range(3):
        pos.add(k, motion.position_wander[k], motion.wander_frequency[k], rng.uniform(0, 6.3))
        pos.add(k, 0.2 * motion.position_wander[k], 2.3 * motion.wander_frequency[k],
                rng.uniform(0, 6.3))
        att.add(k, motion.attitude_wander[k], motion.attitude_frequency[k], rng.uniform(0, 6.3))
    att.add(1, motion.pitch_rocking, f_wb, rng.uniform(0, 6.3))
    for n, amp in enumerate(motion.accel_x_harmonics, start=1):
        w = 2.0 * math.pi * n * f_wb
        pos.add(0, -amp / (w * w), n * f_wb, rng.uniform(0, 6.3))
    w2 = 4.0 * math.pi * f_wb
    pos.add(2, -motion.accel_z_second / (w2 * w2), 2.0 * f_wb, rng.uniform(0, 6.3))
    p0 = np.array(motion.hover_position)

    sub_imu = int(imu_cfg['period_substeps'])
    sub_mag = int(mag_cfg['period_substeps'])
    sub_mc = int(mc_cfg['period_substeps'])
    sub_tick = int(round(control_period / timestep))
    n_ticks = int(round(duration / control_period))
    n_sub = n_ticks * sub_tick
    latency_sub = int(mc_cfg['latency_samples']) * sub_mc

    def truth(k_sub: np.ndarray) -> tuple[np.ndarray, ...]:
        t = k_sub * timestep
        p, v, a = pos.at(t)
        e, de, _ = att.at(t)
        e[:, 2] += motion.yaw0
        roll, pitch = e[:, 0], e[:, 1]
        droll, dpitch, dyaw = de[:, 0], de[:, 1], de[:, 2]
        # Z-Y-X Euler rates to body rates.
        omega = np.stack([
            droll - dyaw * np.sin(pitch),
            dpitch * np.cos(roll) + dyaw * np.sin(roll) * np.cos(pitch),
            -dpitch * np.sin(roll) + dyaw * np.cos(roll) * np.cos(pitch)], axis=1)
        drift = np.array(motion.drift_velocity)
        return t, p + p0 + t[:, None] * drift, v + drift, a, e, omega

    k_imu = np.arange(0, n_sub + sub_tick + 1, sub_imu)
    t_imu, _, _, a_imu, e_imu, w_imu = truth(k_imu)
    g_world = np.array([0.0, 0.0, -gravity])
    gyro = w_imu + gyro_bias + scale * rng.normal(0.0, imu_cfg['gyro_noise_std'], w_imu.shape)
    accel = np.empty_like(a_imu)
    for i in range(k_imu.size):
        rot = euler_to_rot(*e_imu[i])
        accel[i] = rot.T @ (a_imu[i] - g_world)
    accel += accel_bias + scale * rng.normal(0.0, imu_cfg['accel_noise_std'], accel.shape)

    k_mag = np.arange(0, n_sub + sub_tick + 1, sub_mag)
    t_mag, _, _, _, e_mag, _ = truth(k_mag)
    mag = np.empty((k_mag.size, 3))
    for i in range(k_mag.size):
        mag[i] = euler_to_rot(*e_mag[i]).T @ field_world
    mag += hard_iron + scale * rng.normal(0.0, mag_cfg['noise_std'], mag.shape)

    k_mc = np.arange(0, n_sub + sub_tick + 1, sub_mc)
    t_mc, p_mc, _, _, e_mc, _ = truth(k_mc)
    p_mc = p_mc + scale * rng.normal(0.0, mc_cfg['position_noise_std'], p_mc.shape)
    e_mc = e_mc + scale * rng.normal(0.0, mc_cfg['angle_noise_std'], e_mc.shape)
    lost = [t for t in t_mc if any(a <= t < b for a, b in dropouts)]
    lost_set = set(lost)

    def tick_of(k_sub: int) -> int:
        # Tick index whose batch holds a sample at substep k_sub.
        if batching == 'trailing':
            return -(-k_sub // sub_tick)        # ceil: (t_{k-1}, t_k]
        if batching == 'leading':
            return k_sub // sub_tick            # [t_k, t_{k+1})
        raise ValueError(f'batching must be trailing or leading, got {batching!r}')

    batches = [SensorBatch() for _ in range(n_ticks + 1)]
    for i, k in enumerate(k_imu):
        j = tick_of(int(k))
        if j <= n_ticks:
            batches[j].imu.append(ImuSample(t=float(t_imu[i]), gyro=gyro[i], accel=accel[i]))
    for i, k in enumerate(k_mag):
        j = tick_of(int(k))
        if j <= n_ticks:
            batches[j].mag.append(MagSample(t=float(t_mag[i]), field=mag[i]))
    for i, k in enumerate(k_mc):
        if float(t_mc[i]) in lost_set:
            continue
        arrival = int(k) + latency_sub
        j = -(-arrival // sub_tick)             # delivered at the first tick at or after arrival
        if j <= n_ticks:
            batches[j].mocap.append(MocapSample(
                t_capture=float(t_mc[i]), t_arrival=arrival * timestep, position=p_mc[i],
                quat=euler_to_quat(*e_mc[i])))

    k_tick = np.arange(0, n_ticks + 1) * sub_tick
    t_tick, p_tick, v_tick, _, e_tick, w_tick = truth(k_tick)
    quat = np.array([euler_to_quat(*e) for e in e_tick])
    return Flight(ticks=t_tick, batches=batches, position=p_tick, velocity=v_tick, quat=quat,
                  rpy=np.array([quat_to_euler(q) for q in quat]), omega=w_tick,
                  gyro_bias=gyro_bias, hard_iron=hard_iron, control_period=control_period,
                  mocap_latency=latency_sub * timestep, lost_captures=lost)


def attitude_errors(quats: np.ndarray, rpy_true: np.ndarray) -> np.ndarray:
    """Return (N, 3) roll, pitch, yaw errors [rad] of estimated quaternions, wrapped."""
    rpy = np.array([quat_to_euler(q) for q in quats])
    err = rpy - rpy_true
    return np.vectorize(wrap_angle)(err)
