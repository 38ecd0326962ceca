"""MARG attitude fusion: gyro, accelerometer and magnetometer, 500 Hz, as the robot runs onboard.

A complementary filter in the Mahony form (Mahony, Hamel, Pflimlin 2008, "Nonlinear complementary
filters on the special orthogonal group", eq. 32): the bias-corrected gyro is integrated per IMU
sample, and two slow corrections pull the estimate toward the accelerometer's gravity direction
(roll, pitch) and the magnetometer's horizontal field direction (heading), each through a
proportional and an integral (gyro-bias) gain.

The flapping body rocks at the wingbeat and the torso's specific force carries several m/s^2 at
the wingbeat frequency and its harmonics. Both vector measurements therefore pass through a
time-weighted boxcar mean spanning a whole number of wingbeat periods, whose transfer function has
zeros at the wingbeat frequency and every harmonic. The samples are rotated into the world frame
with the current estimate before they are averaged: the rocking the gyro already tracks drops
out, and what is left is the attitude error times the mean specific force. Heading uses only the
horizontal part of the averaged field, so magnetic disturbances never tilt the estimate.

Fast convergence: for `MargConfig.fast_duration` after a reset (or an IMU gap, or an error that
stays above `MargConfig.large_error_threshold` for `MargConfig.large_error_persistence`) the fast
gains apply. With ``reset(quat=None)`` the attitude is first aligned from one full averaging
window of accelerometer and magnetometer samples (TRIAD) and the fast phase follows.

Bad input is never fused: a sample with a NaN/inf or a component beyond the configured full scale
is skipped, and so is a sample whose time does not advance; each is counted in
`MargFilter.rejected`. A gap longer than `MargConfig.max_sample_gap` is not integrated across
(the rotation over it is unknown): it is counted and starts the fast phase. A tick time that goes
backwards is counted and returns the previous estimate; nothing in `MargFilter.update` raises.

Pure core: imports no rclpy, reads no file, looks at no clock. Frames and quaternions follow
`flapping_flight.geometry` (w-first, body to world; world z up, x magnetic north unless
`MargConfig.declination` says otherwise).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import math
from typing import Sequence

from flapping_flight.config import spec
from flapping_flight.datatypes import FloatArray, ImuSample, MagSample
from flapping_flight.geometry import rot_to_quat
import numpy as np

#: Counter names of `MargFilter.rejected`.
REJECT_REASONS = ('imu', 'mag', 'imu_dt', 'mag_dt', 'imu_gap', 'tick_dt')

# Running boxcar sums are recomputed from the stored samples this often (pushes), so rounding
# from the add/subtract updates cannot accumulate over a long flight.
_REFRESH_PUSHES = 4096


@dataclass(frozen=True, slots=True)
class MargConfig:
    """Gains, windows and bounds of `MargFilter` (``params/stack.yaml`` ``marg_fusion_node``).

    `wingbeat_frequency` and `gravity` are not written in stack.yaml: the loader takes them from
    ``vehicle.yaml`` (``vehicle.drive.frequency``) and ``sim.yaml`` (``sim.gravity``), where they
    live once.
    """

    schema_version: int = spec(doc='parameter schema version', lo=1, hi=1)
    wingbeat_frequency: float = spec('Hz', 'wingbeat frequency the prefilter rejects', lo=1.0,
                                     hi=1000.0)
    gravity: float = spec('m/s^2', 'local gravity', lo=9.0, hi=10.5)
    prefilter_wingbeats: int = spec('-', 'boxcar span in whole wingbeat periods', lo=1, hi=20)
    declination: float = spec('rad', 'angle from world +x to the horizontal Earth field, '
                              'positive about +z', lo=-math.pi, hi=math.pi)
    tilt_gain: float = spec('1/s', 'roll/pitch proportional gain (nominal)', lo=0.0, hi=100.0)
    tilt_bias_gain: float = spec('1/s^2', 'roll/pitch gyro-bias integral gain (nominal)',
                                 lo=0.0, hi=1000.0)
    heading_gain: float = spec('1/s', 'heading proportional gain (nominal)', lo=0.0, hi=100.0)
    heading_bias_gain: float = spec('1/s^2', 'heading gyro-bias integral gain (nominal)',
                                    lo=0.0, hi=1000.0)
    fast_tilt_gain: float = spec('1/s', 'roll/pitch proportional gain, fast phase', lo=0.0,
                                 hi=100.0)
    fast_tilt_bias_gain: float = spec('1/s^2', 'roll/pitch integral gain, fast phase', lo=0.0,
                                      hi=1000.0)
    fast_heading_gain: float = spec('1/s', 'heading proportional gain, fast phase', lo=0.0,
                                    hi=100.0)
    fast_heading_bias_gain: float = spec('1/s^2', 'heading integral gain, fast phase', lo=0.0,
                                         hi=1000.0)
    fast_duration: float = spec('s', 'length of the fast phase', lo=0.0, hi=60.0)
    large_error_threshold: float = spec('rad', 'tilt or heading error that, held, restarts the '
                                        'fast phase', lo=0.0, hi=math.pi)
    large_error_persistence: float = spec('s', 'how long the large error must last', lo=0.0,
                                          hi=60.0)
    bias_clip_error: float = spec('rad', 'a channel error beyond this enters the bias '
                                  'integrator clipped to this size (anti-windup)', lo=0.0,
                                  hi=math.pi)
    gyro_bias_limit: float = spec('rad/s', 'bound on each gyro-bias component', lo=0.0, hi=10.0)
    accel_gate: float = spec('-', 'relative deviation of the mean specific force from g above '
                             'which the tilt correction pauses', lo=0.0, hi=10.0)
    mag_min_horizontal: float = spec('-', 'smallest horizontal share of the mean field for a '
                                     'heading correction', lo=0.0, hi=1.0)
    gyro_range: float = spec('rad/s', 'gyro full scale; beyond is rejected', lo=0.0)
    accel_range: float = spec('m/s^2', 'accelerometer full scale; beyond is rejected', lo=0.0)
    mag_range: float = spec('T', 'magnetometer full scale; beyond is rejected', lo=0.0)
    max_sample_gap: float = spec('s', 'longest sample interval that is integrated', lo=0.0,
                                 hi=10.0)
    imu_timeout: float = spec('s', 'IMU silence after which the estimate is unhealthy', lo=0.0,
                              hi=10.0)

    @property
    def window(self) -> float:
        """Return the boxcar span [s]: `prefilter_wingbeats` wingbeat periods."""
        return self.prefilter_wingbeats / self.wingbeat_frequency


@dataclass(frozen=True, slots=True)
class AttitudeEstimate:
    """Output of one `MargFilter.update`.

    t: time the estimate refers to [s] (the newest fused sample, or the tick if later).
    quat: (4,) attitude (w, x, y, z), body to world. omega: (3,) newest gyro sample minus the
    bias estimate [rad/s, B]. gyro_bias: (3,) estimated gyro bias [rad/s, B]. healthy: aligned
    and IMU samples arriving (within `MargConfig.imu_timeout`). fast: the fast phase is on.
    """

    t: float
    quat: FloatArray
    omega: FloatArray
    gyro_bias: FloatArray
    healthy: bool
    fast: bool


class _Boxcar:
    """Time-weighted running mean of a 3-vector over the last `span` seconds.

    Each sample carries the interval it stands for as its weight. Once the stored weight exceeds
    the span, the oldest sample counts only with the part of its interval inside the span, so the
    mean is that of the zero-order-held signal over exactly `span`.
    """

    __slots__ = ('span', 'buf', 'sw', 'sx', 'sy', 'sz', 'pushes')

    def __init__(self, span: float) -> None:
        self.span = span
        self.buf: deque[tuple[float, float, float, float]] = deque()
        self.clear()

    def clear(self) -> None:
        self.buf.clear()
        self.sw = self.sx = self.sy = self.sz = 0.0
        self.pushes = 0

    def push(self, w: float, x: float, y: float, z: float) -> None:
        buf = self.buf
        buf.append((w, x, y, z))
        self.sw += w
        self.sx += w * x
        self.sy += w * y
        self.sz += w * z
        span = self.span
        while self.sw - buf[0][0] >= span:
            ow, ox, oy, oz = buf.popleft()
            self.sw -= ow
            self.sx -= ow * ox
            self.sy -= ow * oy
            self.sz -= ow * oz
        self.pushes += 1
        if self.pushes >= _REFRESH_PUSHES:
            self._refresh()

    def _refresh(self) -> None:
        self.pushes = 0
        self.sw = self.sx = self.sy = self.sz = 0.0
        for w, x, y, z in self.buf:
            self.sw += w
            self.sx += w * x
            self.sy += w * y
            self.sz += w * z

    @property
    def full(self) -> bool:
        return self.sw >= self.span

    def mean(self) -> tuple[float, float, float] | None:
        sw = self.sw
        if sw <= 0.0:
            return None
        if sw > self.span:
            excess = sw - self.span
            _, ox, oy, oz = self.buf[0]
            inv = 1.0 / self.span
            return ((self.sx - excess * ox) * inv, (self.sy - excess * oy) * inv,
                    (self.sz - excess * oz) * inv)
        inv = 1.0 / sw
        return self.sx * inv, self.sy * inv, self.sz * inv

    def rotate(self, rot: FloatArray) -> None:
        """Rotate every stored vector by the 3x3 matrix `rot` (one-off, at alignment)."""
        items = list(self.buf)
        self.buf.clear()
        for w, x, y, z in items:
            v = rot @ np.array([x, y, z])
            self.buf.append((w, float(v[0]), float(v[1]), float(v[2])))
        self._refresh()


def _rotate(w: float, x: float, y: float, z: float,
            vx: float, vy: float, vz: float) -> tuple[float, float, float]:
    """Rotate (vx, vy, vz) by the unit quaternion (w, x, y, z): q v q*."""
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + y * tz - z * ty,
            vy + w * ty + z * tx - x * tz,
            vz + w * tz + x * ty - y * tx)


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


class MargFilter:
    """Gyro + accelerometer + magnetometer attitude filter (see the module docstring).

    Parameters
    ----------
    config
        Gains, windows and bounds.

    """

    def __init__(self, config: MargConfig) -> None:
        self.config = config
        self.rejected: dict[str, int] = {}
        self._acc = _Boxcar(config.window)
        self._mag = _Boxcar(config.window)
        self.reset()

    def reset(self, quat: Sequence[float] | FloatArray | None = None,
              gyro_bias: Sequence[float] | FloatArray | None = None) -> None:
        """Restart the filter.

        Parameters
        ----------
        quat
            (4,) initial attitude (w, x, y, z), body to world; ``None`` aligns the attitude from
            the first full averaging window of accelerometer and magnetometer samples.
        gyro_bias
            (3,) initial gyro-bias estimate [rad/s, B]; ``None`` is zero.

        Raises
        ------
        ValueError
            When `quat` or `gyro_bias` has the wrong length or is not finite, or `quat` is zero.

        """
        if quat is None:
            self._q = (1.0, 0.0, 0.0, 0.0)
            self._aligned = False
        else:
            q = [float(v) for v in quat]
            n = math.sqrt(sum(v * v for v in q))
            if len(q) != 4 or not math.isfinite(n) or n == 0.0:
                raise ValueError(f'MargFilter.reset: quat must be 4 finite values, got {quat!r}')
            self._q = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
            self._aligned = True
        if gyro_bias is None:
            self._b = [0.0, 0.0, 0.0]
        else:
            b = [float(v) for v in gyro_bias]
            if len(b) != 3 or not all(math.isfinite(v) for v in b):
                raise ValueError(
                    f'MargFilter.reset: gyro_bias must be 3 finite values, got {gyro_bias!r}')
            self._b = b
        self._acc.clear()
        self._mag.clear()
        self._corr = (0.0, 0.0, 0.0)        # proportional correction rate [rad/s, B]
        self._t_state: float | None = None  # time of self._q
        self._t_tick: float | None = None
        self._t_mag: float | None = None
        self._t_corr: float | None = None   # state time of the last correction
        self._t_imu: float | None = None    # time of the newest accepted IMU sample
        self._gyro = (0.0, 0.0, 0.0)        # newest accepted gyro sample [rad/s, B]
        # Aligned filters start the fast phase at their first sample, the others at alignment.
        self._fast_until = -math.inf
        self._fast_at_start = quat is not None
        self._large_since: float | None = None
        self._bias_hold = [False, False]    # tilt, heading: bias learning paused (large error)
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)
        self._last = self._estimate(0.0, False)

    @property
    def aligned(self) -> bool:
        """Return whether the attitude has been initialised (given or aligned)."""
        return self._aligned

    def update(self, t: float, imu_samples: Sequence[ImuSample],
               mag_samples: Sequence[MagSample]) -> AttitudeEstimate:
        """Fuse the samples that arrived during one tick and return the estimate.

        Parameters
        ----------
        t
            Tick time [s]. When it is later than the newest sample (by at most
            `MargConfig.imu_timeout`), the state is extrapolated to it with the newest rate.
        imu_samples
            IMU samples of the tick, in time order (usually 2 at 1 kHz).
        mag_samples
            Magnetometer samples of the tick, in time order.

        Returns
        -------
        AttitudeEstimate
            The estimate after this tick.

        """
        cfg = self.config
        if not math.isfinite(t) or (self._t_tick is not None and t < self._t_tick):
            self.rejected['tick_dt'] += 1
            return self._last
        self._t_tick = t
        n_mag = len(mag_samples)
        j = 0
        for s in imu_samples:
            ts = s.t
            gx, gy, gz = s.gyro.tolist()
            ax, ay, az = s.accel.tolist()
            gr = cfg.gyro_range
            ar = cfg.accel_range
            # A NaN fails every comparison, so the 'not (... <= ...)' form rejects it too.
            if not (math.isfinite(ts) and -gr <= gx <= gr and -gr <= gy <= gr and -gr <= gz <= gr
                    and -ar <= ax <= ar and -ar <= ay <= ar and -ar <= az <= ar):
                self.rejected['imu'] += 1
                continue
            if self._t_state is None:
                self._start(ts)
            else:
                dt = ts - self._t_state
                if dt <= 0.0:
                    self.rejected['imu_dt'] += 1
                    continue
                if ts - self._t_imu > cfg.max_sample_gap:
                    self.rejected['imu_gap'] += 1
                    self._gap(ts)
                else:
                    px, py, pz = self._gyro
                    self._integrate(0.5 * (gx + px), 0.5 * (gy + py), 0.5 * (gz + pz), dt)
                    w, x, y, z = self._q
                    fx, fy, fz = _rotate(w, x, y, z, ax, ay, az)
                    self._acc.push(dt, fx, fy, fz)
            self._t_state = ts
            self._t_imu = ts
            self._gyro = (gx, gy, gz)
            while j < n_mag and mag_samples[j].t <= ts:
                self._push_mag(mag_samples[j])
                j += 1
        while j < n_mag:
            self._push_mag(mag_samples[j])
            j += 1
        t_state = self._t_state
        if t_state is not None:
            if not self._aligned:
                self._try_align(t_state)
            else:
                self._correct(t_state)
        # The output is extrapolated to the tick with the held rate (not across a silence of
        # the IMU), but the state stays at its newest sample: the next tick's first sample,
        # stamped at this tick's end, is then integrated, not rejected as not advancing.
        q_out = None
        if t_state is not None and t > t_state and t - self._t_imu <= cfg.imu_timeout:
            q_state = self._q
            px, py, pz = self._gyro
            self._integrate(px, py, pz, t - t_state)
            q_out, self._q = self._q, q_state
        healthy = (self._aligned and self._t_imu is not None
                   and t - self._t_imu <= cfg.imu_timeout)
        self._last = self._estimate(t if t_state is None else max(t, t_state), healthy, q_out)
        return self._last

    def _start(self, ts: float) -> None:
        self._t_corr = ts
        if self._fast_at_start:
            self._fast_until = ts + self.config.fast_duration

    def _gap(self, ts: float) -> None:
        self._acc.clear()
        self._mag.clear()
        self._t_mag = None
        self._t_corr = ts
        if self._aligned:
            self._fast_until = ts + self.config.fast_duration

    def _integrate(self, gx: float, gy: float, gz: float, dt: float) -> None:
        """Advance the attitude by the corrected rate held over dt (q <- q * dq, normalised)."""
        b = self._b
        c = self._corr
        hx = 0.5 * dt * (gx - b[0] + c[0])
        hy = 0.5 * dt * (gy - b[1] + c[1])
        hz = 0.5 * dt * (gz - b[2] + c[2])
        w, x, y, z = self._q
        nw = w - x * hx - y * hy - z * hz
        nx = x + w * hx + y * hz - z * hy
        ny = y + w * hy + z * hx - x * hz
        nz = z + w * hz + x * hy - y * hx
        inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        self._q = (nw * inv, nx * inv, ny * inv, nz * inv)

    def _push_mag(self, m: MagSample) -> None:
        cfg = self.config
        tm = m.t
        mx, my, mz = m.field.tolist()
        mr = cfg.mag_range
        if not (math.isfinite(tm) and -mr <= mx <= mr and -mr <= my <= mr and -mr <= mz <= mr):
            self.rejected['mag'] += 1
            return
        t_prev = self._t_mag
        self._t_mag = tm
        if t_prev is None:
            return
        dt = tm - t_prev
        if dt <= 0.0:
            self.rejected['mag_dt'] += 1
            self._t_mag = t_prev
            return
        if dt > cfg.max_sample_gap:
            self._mag.clear()
            return
        w, x, y, z = self._q
        wx, wy, wz = _rotate(w, x, y, z, mx, my, mz)
        self._mag.push(dt, wx, wy, wz)

    def _try_align(self, t_state: float) -> None:
        """TRIAD alignment from one full window: tilt from the force, heading from the field."""
        if not (self._acc.full and self._mag.full):
            return
        f = np.array(self._acc.mean())
        m = np.array(self._mag.mean())
        up = f / np.linalg.norm(f)
        east = np.cross(up, m)
        if np.linalg.norm(east) < 1e-12 * np.linalg.norm(m):
            return
        east /= np.linalg.norm(east)
        north = np.cross(east, up)
        # Rows: the measured north/east/up directions, in the filter's current frame; the
        # reference north is rotated by the declination about world z.
        measured = np.vstack([north, east, up])
        cd, sd = math.cos(self.config.declination), math.sin(self.config.declination)
        reference = np.array([[cd, sd, 0.0], [-sd, cd, 0.0], [0.0, 0.0, 1.0]])
        rot = reference.T @ measured
        w, x, y, z = self._q
        qc = _rot_to_quat(rot)
        self._q = _quat_mul(qc, (w, x, y, z))
        self._acc.rotate(rot)
        self._mag.rotate(rot)
        self._aligned = True
        self._t_corr = t_state
        self._fast_until = t_state + self.config.fast_duration

    def _correct(self, t_state: float) -> None:
        """Compute the correction rate and integrate the gyro bias from the windowed means."""
        cfg = self.config
        dt = t_state - (self._t_corr if self._t_corr is not None else t_state)
        self._t_corr = t_state
        fast = t_state < self._fast_until
        e_tx = e_ty = e_h = 0.0
        tilt_err = head_err = 0.0
        tilt_ok = head_ok = False
        f = self._acc.mean()
        if f is not None:
            fx, fy, fz = f
            n = math.sqrt(fx * fx + fy * fy + fz * fz)
            if n > 0.0 and abs(n / cfg.gravity - 1.0) <= cfg.accel_gate:
                inv = 1.0 / n
                ux, uy, uz = fx * inv, fy * inv, fz * inv
                e_tx, e_ty = uy, -ux     # u x z_W: rotates the measured up onto world up
                tilt_err = math.atan2(math.sqrt(ux * ux + uy * uy), uz)
                tilt_ok = True
        mm = self._mag.mean()
        if mm is not None:
            mx, my, mz = mm
            h = math.sqrt(mx * mx + my * my)
            if h > 0.0 and h >= cfg.mag_min_horizontal * math.sqrt(h * h + mz * mz):
                e_h = _wrap(cfg.declination - math.atan2(my, mx))
                head_err = abs(e_h)
                head_ok = True
        if tilt_err > cfg.large_error_threshold or head_err > cfg.large_error_threshold:
            if self._large_since is None:
                self._large_since = t_state
            elif t_state - self._large_since >= cfg.large_error_persistence and not fast:
                self._fast_until = t_state + cfg.fast_duration
                fast = True
        else:
            self._large_since = None
        kt, kit = cfg.tilt_gain, cfg.tilt_bias_gain
        kh, kih = cfg.heading_gain, cfg.heading_bias_gain
        if fast and cfg.fast_duration > 0.0:
            # The fast gains fade linearly into the nominal ones over the fast phase, so the
            # hand-over does not step the loop bandwidth.
            phi = min(1.0, (self._fast_until - t_state) / cfg.fast_duration)
            kt += phi * (cfg.fast_tilt_gain - kt)
            kit += phi * (cfg.fast_tilt_bias_gain - kit)
            kh += phi * (cfg.fast_heading_gain - kh)
            kih += phi * (cfg.fast_heading_bias_gain - kih)
        w, x, y, z = self._q
        # World-frame correction, taken to the body frame by q* (R_WB^T).
        self._corr = _rotate(w, -x, -y, -z, kt * e_tx, kt * e_ty, kh * e_h)
        if dt > 0.0:
            # Anti-windup by clipping, not freezing: a large error (a maneuver, a disturbed
            # accelerometer) moves the bias at most as fast as an error of bias_clip_error, and
            # an unlearned bias whose equilibrium error |rate error| / gain exceeds the clip
            # is still learned (a hard freeze above it trapped such runs for good).
            # An error above large_error_threshold is not a bias (one within gyro_bias_limit
            # holds at most limit / gain of it): a wrong initial estimate or a knock. The
            # proportional term alone takes it out; the bias integrator waits until the error
            # is first back under bias_clip_error (the fast gains guarantee that: limit /
            # fast gain < clip). Integrating the decay wound the bias up by ~0.05 rad/s, 3-4
            # deg of heading error for the rest of the flight.
            clip = cfg.bias_clip_error
            large = cfg.large_error_threshold
            hold = self._bias_hold
            if tilt_ok:
                hold[0] = tilt_err > large or (hold[0] and tilt_err > clip)
            if head_ok:
                hold[1] = head_err > large or (hold[1] and head_err > clip)
            bt = kit * dt * (min(1.0, clip / tilt_err) if tilt_err > 0.0 else 1.0) \
                if tilt_ok and not hold[0] else 0.0
            bh = kih * dt * (min(1.0, clip / head_err) if head_err > 0.0 else 1.0) \
                if head_ok and not hold[1] else 0.0
            if bt != 0.0 or bh != 0.0:
                dbx, dby, dbz = _rotate(w, -x, -y, -z, bt * e_tx, bt * e_ty, bh * e_h)
                lim = cfg.gyro_bias_limit
                b = self._b
                b[0] = min(lim, max(-lim, b[0] - dbx))
                b[1] = min(lim, max(-lim, b[1] - dby))
                b[2] = min(lim, max(-lim, b[2] - dbz))

    def _estimate(self, t: float, healthy: bool,
                  quat: tuple[float, float, float, float] | None = None) -> AttitudeEstimate:
        b = self._b
        g = self._gyro
        fast = self._t_state is not None and self._t_state < self._fast_until
        return AttitudeEstimate(
            t=t, quat=np.array(self._q if quat is None else quat),
            omega=np.array((g[0] - b[0], g[1] - b[1], g[2] - b[2])),
            gyro_bias=np.array(b), healthy=healthy, fast=fast)


def _quat_mul(a: tuple[float, float, float, float],
              b: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _rot_to_quat(rot: FloatArray) -> tuple[float, float, float, float]:
    q = rot_to_quat(rot)
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])
