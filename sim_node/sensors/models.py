"""IMU, magnetometer and motion-capture models sampled from the plant's substep snapshots.

Fixes over the authors' simulator (MODEL.md 6, 11): the accelerometer measures specific force
(gravity included) like a real IMU unless the 'flappy' model is chosen; the magnetometer sees the
Earth field; the mocap delay is a whole number of samples and its delay line starts filled with
the true initial state (bug B3), so the first deliveries report where the robot really is.
With ``anti_alias: mean`` each gyro and accelerometer sample is the mean of the plant substeps
of its sample period (a MEMS IMU oversamples and decimates); point samples of the 10 kHz plant
alias the wingbeat's wing-stop impulses into the band the fusion integrates.
Every random draw comes from the generator given at `reset`. ROS-free.
"""

from __future__ import annotations

from collections import deque
import math

from flapping_flight.datatypes import ImuSample, MagSample, MocapSample, SensorBatch
from flapping_flight.geometry import euler_to_quat, rot_to_euler
import numpy as np

from ..plant.config import SensorConfig
from ..plant.physics import COL


class SensorSuite:
    """All sensors of one plant, sampled at whole substeps (global substep counter k)."""

    def __init__(self, cfg: SensorConfig, gravity: float, dt: float) -> None:
        self.cfg = cfg
        self.dt = dt
        self._g_world = np.array([0.0, 0.0, -gravity])
        self._field_world = np.array(cfg.mag.field_world)
        self._pending: deque[tuple[int, MocapSample | None]] = deque()
        self._dropouts: list[tuple[float, float]] = []
        self.noise = True
        self.gyro_bias = np.zeros(3)
        self.accel_bias = np.zeros(3)
        self.hard_iron = np.zeros(3)
        self._rng = np.random.default_rng(0)
        self._block = np.zeros(4096)
        self._next = self._block.shape[0]
        self._zeros = np.zeros(6)
        self._carry: np.ndarray | None = None     # the last period - 1 substeps' gyro, accel

    def reset(self, rng: np.random.Generator, com: np.ndarray, rot: np.ndarray,
              noise: bool = True) -> None:
        """Draw the per-run biases and fill the mocap delay line with the initial pose."""
        self._rng = rng
        self._next = self._block.shape[0]
        self.noise = noise
        imu, mag = self.cfg.imu, self.cfg.mag
        scale = 1.0 if noise else 0.0
        self.gyro_bias = rng.normal(0.0, 1.0, 3) * np.array(imu.gyro_bias_std) * scale
        self.accel_bias = rng.normal(0.0, 1.0, 3) * np.array(imu.accel_bias_std) * scale
        self.hard_iron = rng.normal(0.0, mag.hard_iron_std, 3) * scale
        self._pending.clear()
        self._dropouts = []
        self._carry = None
        mc = self.cfg.mocap
        for n in range(mc.latency_samples, 0, -1):
            k = -n * mc.period_substeps
            self._capture(k, com, rot)

    def add_dropout(self, t_start: float, t_end: float) -> None:
        """Lose every mocap capture with t_start <= t_capture < t_end [s]."""
        self._dropouts.append((t_start, t_end))

    def _capture(self, k: int, com: np.ndarray, rot: np.ndarray) -> None:
        mc = self.cfg.mocap
        t = k * self.dt
        lost = any(a <= t < b for a, b in self._dropouts) or (
            mc.dropout_probability > 0.0 and self._rng.random() < mc.dropout_probability)
        arrival = k + mc.latency_samples * mc.period_substeps
        if lost:
            self._pending.append((arrival, None))
            return
        pos = np.array(com, dtype=float)
        rpy = rot_to_euler(rot)
        if self.noise:
            pos = pos + self._rng.normal(0.0, mc.position_noise_std, 3)
            rpy = rpy + self._rng.normal(0.0, mc.angle_noise_std, 3)
        quat = euler_to_quat(*rpy)
        self._pending.append((arrival, MocapSample(t_capture=t, t_arrival=arrival * self.dt,
                                                   position=pos, quat=quat)))

    def sample(self, k0: int, snap: np.ndarray) -> SensorBatch:
        """Return the samples due in substeps [k0, k0 + len(snap)) from the snapshot rows."""
        cfg = self.cfg
        batch = SensorBatch()
        n = snap.shape[0]
        due = _due(k0, n, cfg.imu.period_substeps)
        for i, true in zip(due, self._inertial(snap, due)):
            noise = self._normals(6)
            gyro = true[:3] + self.gyro_bias + cfg.imu.gyro_noise_std * noise[:3]
            accel = true[3:] + self.accel_bias + cfg.imu.accel_noise_std * noise[3:]
            batch.imu.append(ImuSample(t=(k0 + i) * self.dt, gyro=gyro, accel=accel))
        for i in _due(k0, n, cfg.mag.period_substeps):
            rot = snap[i, COL['rot']].reshape(3, 3)
            field = rot.T @ self._field_world + self.hard_iron + cfg.mag.noise_std * \
                self._normals(3)
            batch.mag.append(MagSample(t=(k0 + i) * self.dt, field=field))
        for i in _due(k0, n, cfg.mocap.period_substeps):
            self._capture(k0 + i, snap[i, COL['com']], snap[i, COL['rot']].reshape(3, 3))
        last = k0 + n - 1
        while self._pending and self._pending[0][0] <= last:
            _, sample = self._pending.popleft()
            if sample is not None:
                batch.mocap.append(sample)
        return batch

    def _inertial(self, snap: np.ndarray, due: range) -> np.ndarray:
        """Return the true (gyro, accel) the IMU samples at the `due` rows (len(due) x 6).

        'none': the substep's own values. 'mean': the mean of the period substeps ending at
        each due row, continued across ticks (before the first tick: its first substep); the
        windows of successive samples tile the substeps, so they are one reshape.
        """
        imu = self.cfg.imu
        accel = COL['accel_physical'] if imu.accel_model == 'physical' else COL['accel_flappy']
        rows = np.hstack((snap[:, COL['omega']], snap[:, accel]))
        period = imu.period_substeps
        if imu.anti_alias == 'none' or period == 1:
            return rows[due.start::period]
        if self._carry is None:
            self._carry = np.repeat(rows[:1], period - 1, axis=0)
        ext = np.vstack((self._carry, rows))
        self._carry = ext[-(period - 1):].copy()
        # Row i of snap is ext[i + period - 1]: the window ending at it is ext[i:i + period].
        tiles = ext[due.start:due.start + len(due) * period]
        return tiles.reshape(len(due), period, 6).mean(axis=1)

    def _normals(self, count: int) -> np.ndarray:
        """Return `count` standard normals (zeros without noise), drawn in blocks for speed."""
        if not self.noise:
            return self._zeros[:count]
        if self._next + count > self._block.shape[0]:
            self._block = self._rng.standard_normal(self._block.shape[0])
            self._next = 0
        out = self._block[self._next:self._next + count]
        self._next += count
        return out

    @property
    def mocap_latency(self) -> float:
        """Capture-to-delivery delay of every mocap sample [s]."""
        mc = self.cfg.mocap
        return mc.latency_samples * mc.period_substeps * self.dt


def _due(k0: int, n: int, period: int) -> range:
    """Return the row indices i in [0, n) whose substep k0 + i is a multiple of period."""
    return range((-k0) % period, n, period)


def tilt_angle(rot: np.ndarray) -> float:
    """Return the angle between body z and world z [rad]."""
    return math.acos(max(-1.0, min(1.0, float(rot[2, 2]))))
