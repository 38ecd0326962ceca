"""Position fusion: delayed motion capture and the accelerometer in a Kalman filter, 500 Hz.

State per world axis i: position p_i [m], velocity v_i [m/s] and an acceleration bias b_i [m/s^2]
(it absorbs the accelerometer bias and the slowly varying gravity leak of a small attitude error).
The model is continuous-time,

    p_dot = v,   v_dot = a_i - b_i + w_a,   b_dot = w_b,

with a = R_WB(q) f_B + g_W the accelerometer's specific force f_B rotated by the fused attitude q
(`flapping_flight.estimation.marg`) with gravity g_W = (0, 0, -g) removed, held over each tick.
w_a and w_b are white with the spectral densities `PositionConfig.accel_noise_density`**2 and
`PositionConfig.bias_random_walk`**2. The three axes are independent (isotropic mocap noise), so
the 9-state filter is three 3-state filters, written out in plain floats.

Delayed measurements (the paper's simplified robust multi-sensor fusion after Lynen et al. 2013,
"A robust and modular multi-sensor fusion approach applied to MAV navigation"): every mocap
position is applied at its capture time. The filter keeps a delayed posterior (x_d, P_d) at the
time of the last applied capture and a ring buffer of the per-tick inputs since then. A new
capture moves x_d forward through the stored inputs to its capture time, is fused there, and the
state now is re-propagated from the corrected x_d. Because the model is linear in the state with
known inputs, re-propagating equals adding Phi(t_now - t_c) @ dx_c to the current state (dx_c the
correction at capture time), which is what the code does: exactly the replay, at the cost of one
step. The covariance is propagated in closed form (Phi(tau) P Phi(tau)^T + Q(tau) is exact for any
tau, since it does not depend on the inputs), so P_d is only advanced when it is needed.

Mocap health: `PositionEstimate.mocap_age` is the time since the newest fused capture; the
estimate is healthy while it is under `PositionConfig.mocap_timeout`. During a dropout the state
coasts on the IMU and the covariance grows; the ring buffer drags x_d along so it never falls
out of the buffer.

Bad input is never fused and never raises inside `PositionFilter.update`: a NaN/inf or
out-of-range accelerometer sample, attitude or mocap sample is skipped and counted in
`PositionFilter.rejected`; a tick time that does not advance is counted and returns the previous
estimate; a tick longer than `PositionConfig.max_tick_dt` is counted ('tick_gap') and coasted
with zero net acceleration, its covariance grown over the whole interval.

Pure core: imports no rclpy, reads no file, looks at no clock.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Sequence

from flapping_flight.config import spec
from flapping_flight.datatypes import FloatArray, ImuSample, MocapSample
import numpy as np

#: Counter names of `PositionFilter.rejected`.
REJECT_REASONS = ('imu', 'quat', 'mocap', 'mocap_old', 'mocap_future', 'mocap_outlier',
                  'relock', 'tick_dt', 'tick_gap')

# Flat indices in the (6, 6) (position, velocity) covariance of: the three position variances,
# the position-velocity covariances (upper, then lower triangle), the three velocity variances.
_COV_INDEX = np.array([0, 7, 14, 3, 10, 17, 18, 25, 32, 21, 28, 35])

# A capture stamped this little after the tick (rounding of two float clocks) counts as at it.
_TIME_EPS = 1e-9


@dataclass(frozen=True, slots=True)
class PositionConfig:
    """Noise model, bounds and timeouts of `PositionFilter` (``params/stack.yaml``).

    `gravity` and `accel_range` are not written in this section: the loader takes them from
    ``sim.yaml`` ``sim.gravity`` and the MARG section's ``marg.accel_range``. Per-axis tuples
    are in world (x, y, z) order.
    """

    schema_version: int = spec(doc='parameter schema version', lo=1, hi=1)
    gravity: float = spec('m/s^2', 'local gravity', lo=9.0, hi=10.5)
    accel_noise_density: tuple[float, float, float] = spec(
        'm/s^2/sqrt(Hz)', 'white acceleration noise density per world axis', lo=0.0)
    bias_random_walk: tuple[float, float, float] = spec(
        'm/s^2/sqrt(s)', 'acceleration-bias random walk per world axis', lo=0.0)
    mocap_position_std: float = spec('m', 'mocap position noise per axis', lo=1e-9, hi=1.0)
    initial_position_std: float = spec('m', 'prior std of a given initial position', lo=1e-9)
    initial_velocity_std: float = spec('m/s', 'prior std of the initial velocity', lo=1e-9)
    initial_bias_std: float = spec('m/s^2', 'prior std of the acceleration bias', lo=1e-9)
    bias_limit: float = spec('m/s^2', 'bound on each acceleration-bias component', lo=0.0)
    innovation_gate: float = spec('-', 'NIS (chi-square, 3 dof) above which a capture is an '
                                  'outlier; 0 disables the gate', lo=0.0)
    max_consecutive_outliers: int = spec('-', 'outliers in a row after which the filter '
                                         're-locks onto the next capture', lo=1)
    mocap_timeout: float = spec('s', 'mocap age beyond which the estimate is unhealthy',
                                lo=0.0, hi=60.0)
    input_buffer_size: int = spec('ticks', 'ring buffer of stored inputs (must span the mocap '
                                  'latency)', lo=4, hi=100000)
    max_tick_dt: float = spec('s', 'longest tick propagated with the measured input', lo=0.0,
                              hi=10.0)
    accel_range: float = spec('m/s^2', 'accelerometer full scale; beyond is rejected', lo=0.0)
    position_bound: float = spec('m', 'largest |mocap coordinate| accepted', lo=0.0)
    quat_norm_tolerance: float = spec('-', 'largest | |q| - 1 | of an accepted attitude',
                                      lo=0.0, hi=1.0)


@dataclass(frozen=True, slots=True)
class PositionEstimate:
    """Output of one `PositionFilter.update`.

    t: tick time [s]. position: (3,) CoM [m, W]. velocity: (3,) [m/s, W]. covariance: (6, 6)
    of (position, velocity). mocap_age: t minus the newest fused capture time [s] (inf before
    the first). healthy: initialised and mocap_age <= `PositionConfig.mocap_timeout`.
    accel_bias: (3,) estimated acceleration bias [m/s^2, W].
    """

    t: float
    position: FloatArray
    velocity: FloatArray
    covariance: FloatArray
    mocap_age: float
    healthy: bool
    accel_bias: FloatArray


def _propagate_cov(c: list[float], tau: float, qa: float, qb: float) -> None:
    """Propagate one axis' covariance c = [pp, pv, pb, vv, vb, bb] over tau, in place (exact)."""
    pp, pv, pb, vv, vb, bb = c
    h = 0.5 * tau * tau
    # M = F P with F = [[1, tau, -h], [0, 1, -tau], [0, 0, 1]]; then P' = M F^T + Q(tau).
    m_pp = pp + tau * pv - h * pb
    m_pv = pv + tau * vv - h * vb
    m_pb = pb + tau * vb - h * bb
    m_vv = vv - tau * vb
    m_vb = vb - tau * bb
    t2 = tau * tau
    t3 = t2 * tau
    c[0] = m_pp + tau * m_pv - h * m_pb + qa * t3 / 3.0 + qb * t3 * t2 / 20.0
    c[1] = m_pv - tau * m_pb + qa * 0.5 * t2 + qb * t2 * t2 / 8.0
    c[2] = m_pb - qb * t3 / 6.0
    c[3] = m_vv - tau * m_vb + qa * tau + qb * t3 / 3.0
    c[4] = m_vb - qb * 0.5 * t2
    c[5] = bb + qb * tau


class PositionFilter:
    """Delayed-mocap + accelerometer Kalman filter on world position, velocity and accel bias.

    Parameters
    ----------
    config
        Noise model, bounds and timeouts.

    """

    def __init__(self, config: PositionConfig) -> None:
        self.config = config
        n = config.input_buffer_size
        # Ring buffer of per-tick inputs: interval (start, end] and the held world acceleration.
        self._bts = [0.0] * n
        self._bte = [0.0] * n
        self._bax = [0.0] * n
        self._bay = [0.0] * n
        self._baz = [0.0] * n
        self._qa = tuple(d * d for d in config.accel_noise_density)
        self._qb = tuple(d * d for d in config.bias_random_walk)
        self._r = config.mocap_position_std ** 2
        self.rejected: dict[str, int] = {}
        self.reset(None)

    def reset(self, position: Sequence[float] | FloatArray | None,
              velocity: Sequence[float] | FloatArray | None = None) -> None:
        """Restart the filter.

        Parameters
        ----------
        position
            (3,) initial CoM position [m, W] with prior std `PositionConfig.initial_position_std`;
            ``None`` initialises from the first accepted mocap capture.
        velocity
            (3,) initial velocity [m/s, W]; ``None`` is zero. Prior std
            `PositionConfig.initial_velocity_std` either way.

        Raises
        ------
        ValueError
            When a given vector does not have 3 finite values.

        """
        cfg = self.config
        p = self._vector(position, 'position') if position is not None else [0.0, 0.0, 0.0]
        v = self._vector(velocity, 'velocity') if velocity is not None else [0.0, 0.0, 0.0]
        # Delayed posterior (at self._td) and the current state (at self._tn).
        self._xd = [p[0], v[0], 0.0, p[1], v[1], 0.0, p[2], v[2], 0.0]
        self._xn = list(self._xd)
        s_p, s_v, s_b = cfg.initial_position_std, cfg.initial_velocity_std, cfg.initial_bias_std
        self._pd = [[s_p * s_p, 0.0, 0.0, s_v * s_v, 0.0, s_b * s_b] for _ in range(3)]
        self._initialized = position is not None
        self._td = 0.0     # time of x_d
        self._tp = 0.0     # time of P_d
        self._tn: float | None = None
        self._seq_end = 0  # sequence number of the next buffer entry
        self._count = 0    # stored entries
        self._d_seq = 0    # first entry that ends after self._td
        self._a = [0.0, 0.0, 0.0]
        self._rot: tuple[float, ...] | None = None
        self._t_mocap = -math.inf
        self._outliers = 0
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)
        self._last = self._estimate(0.0)

    @property
    def initialized(self) -> bool:
        """Return whether the state has a position (given at reset or from a capture)."""
        return self._initialized

    @staticmethod
    def _vector(value: Sequence[float] | FloatArray, name: str) -> list[float]:
        out = [float(x) for x in value]
        if len(out) != 3 or not all(math.isfinite(x) for x in out):
            raise ValueError(f'PositionFilter.reset: {name} must be 3 finite values, '
                             f'got {value!r}')
        return out

    def update(self, t: float, imu_samples: Sequence[ImuSample],
               quat: Sequence[float] | FloatArray,
               mocap_samples: Sequence[MocapSample]) -> PositionEstimate:
        """Propagate over one tick, fuse the mocap samples that arrived, return the estimate.

        Parameters
        ----------
        t
            Tick time [s]; the tick's input holds over (previous t, t].
        imu_samples
            IMU samples of the tick (their mean specific force is the tick's input).
        quat
            (4,) fused attitude (w, x, y, z), body to world, at the tick.
        mocap_samples
            Mocap samples that arrived during the tick, in capture order.

        Returns
        -------
        PositionEstimate
            The estimate at t.

        """
        cfg = self.config
        tn = self._tn
        if not math.isfinite(t) or (tn is not None and t <= tn):
            self.rejected['tick_dt'] += 1
            return self._last
        if tn is None:
            self._tn = self._td = self._tp = t
        else:
            dt = t - tn
            ax, ay, az = self._input(imu_samples, quat)
            xn = self._xn
            if dt > cfg.max_tick_dt:
                self.rejected['tick_gap'] += 1
                ax, ay, az = xn[2], xn[5], xn[8]
            self._push(tn, t, ax, ay, az)
            h = 0.5 * dt * dt
            for i, a in ((0, ax), (3, ay), (6, az)):
                u = a - xn[i + 2]
                xn[i] += xn[i + 1] * dt + u * h
                xn[i + 1] += u * dt
            self._tn = t
        for m in mocap_samples:
            self._fuse(m, t)
        self._last = self._estimate(t)
        return self._last

    def _input(self, imu_samples: Sequence[ImuSample],
               quat: Sequence[float] | FloatArray) -> tuple[float, float, float]:
        """Return the tick's world acceleration: mean specific force, rotated, minus gravity."""
        cfg = self.config
        w, x, y, z = quat.tolist() if isinstance(quat, np.ndarray) else quat
        n2 = w * w + x * x + y * y + z * z
        tol = cfg.quat_norm_tolerance
        if math.isfinite(n2) and abs(math.sqrt(n2) - 1.0) <= tol:
            inv = 1.0 / math.sqrt(n2)
            w, x, y, z = w * inv, x * inv, y * inv, z * inv
            self._rot = (
                1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
                2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
                2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))
        else:
            self.rejected['quat'] += 1
        rot = self._rot
        if rot is None:
            return self._a[0], self._a[1], self._a[2]
        sx = sy = sz = 0.0
        k = 0
        ar = cfg.accel_range
        for s in imu_samples:
            fx, fy, fz = s.accel.tolist()
            if not (-ar <= fx <= ar and -ar <= fy <= ar and -ar <= fz <= ar):
                self.rejected['imu'] += 1
                continue
            sx += fx
            sy += fy
            sz += fz
            k += 1
        if k == 0:
            return self._a[0], self._a[1], self._a[2]
        inv = 1.0 / k
        sx *= inv
        sy *= inv
        sz *= inv
        r = rot
        a = self._a
        a[0] = r[0] * sx + r[1] * sy + r[2] * sz
        a[1] = r[3] * sx + r[4] * sy + r[5] * sz
        a[2] = r[6] * sx + r[7] * sy + r[8] * sz - cfg.gravity
        return a[0], a[1], a[2]

    def _push(self, ts: float, te: float, ax: float, ay: float, az: float) -> None:
        n = self.config.input_buffer_size
        if self._count == n:
            oldest = self._seq_end - n
            if self._d_seq == oldest:
                # x_d would lose its input: drag it to the end of the oldest entry.
                self._advance_delayed(self._bte[oldest % n])
            self._count -= 1
        i = self._seq_end % n
        self._bts[i] = ts
        self._bte[i] = te
        self._bax[i] = ax
        self._bay[i] = ay
        self._baz[i] = az
        self._seq_end += 1
        self._count += 1

    def _advance_delayed(self, target: float) -> None:
        """Propagate x_d through the stored inputs from self._td to target (<= newest end)."""
        n = self.config.input_buffer_size
        xd = self._xd
        td = self._td
        s = self._d_seq
        end = self._seq_end
        while td < target and s < end:
            i = s % n
            te = self._bte[i]
            seg_end = te if te < target else target
            tau = seg_end - td
            if tau > 0.0:
                h = 0.5 * tau * tau
                for j, a in ((0, self._bax[i]), (3, self._bay[i]), (6, self._baz[i])):
                    u = a - xd[j + 2]
                    xd[j] += xd[j + 1] * tau + u * h
                    xd[j + 1] += u * tau
            td = seg_end
            if te <= target:
                s += 1
        self._td = td
        self._d_seq = s

    def _cov_at(self, t: float) -> list[list[float]]:
        """Return the per-axis covariances propagated from self._tp to t (not stored)."""
        tau = t - self._tp
        out = []
        for k in range(3):
            c = list(self._pd[k])
            if tau > 0.0:
                _propagate_cov(c, tau, self._qa[k], self._qb[k])
            out.append(c)
        return out

    def _fuse(self, m: MocapSample, t: float) -> None:
        cfg = self.config
        tc = m.t_capture
        zx, zy, zz = m.position.tolist()
        pb = cfg.position_bound
        if not (math.isfinite(tc) and -pb <= zx <= pb and -pb <= zy <= pb and -pb <= zz <= pb):
            self.rejected['mocap'] += 1
            return
        if tc > t + _TIME_EPS:
            self.rejected['mocap_future'] += 1
            return
        tc = min(tc, t)
        if not self._initialized:
            self._initialize(zx, zy, zz, tc, t)
            return
        if tc <= self._td:
            self.rejected['mocap_old'] += 1
            return
        self._advance_delayed(tc)
        pc = self._cov_at(tc)
        xd = self._xd
        r = self._r
        z = (zx, zy, zz)
        nis = 0.0
        for k in range(3):
            y = z[k] - xd[3 * k]
            nis += y * y / (pc[k][0] + r)
        self._pd = pc
        self._tp = tc
        if cfg.innovation_gate > 0.0 and nis > cfg.innovation_gate:
            self._outliers += 1
            if self._outliers <= cfg.max_consecutive_outliers:
                self.rejected['mocap_outlier'] += 1
                return
            self.rejected['relock'] += 1
            self._relock(z, tc)
            return
        self._outliers = 0
        tau = self._tn - tc if self._tn is not None else 0.0
        h = 0.5 * tau * tau
        lim = cfg.bias_limit
        xn = self._xn
        for k in range(3):
            c = pc[k]
            j = 3 * k
            s = c[0] + r
            y = z[k] - xd[j]
            kp, kv, kb = c[0] / s, c[1] / s, c[2] / s
            dp, dv, db = kp * y, kv * y, kb * y
            b_new = min(lim, max(-lim, xd[j + 2] + db))
            db = b_new - xd[j + 2]
            xd[j] += dp
            xd[j + 1] += dv
            xd[j + 2] = b_new
            # Re-propagation of the correction to now: Phi(tau) @ (dp, dv, db).
            xn[j] += dp + tau * dv - h * db
            xn[j + 1] += dv - tau * db
            xn[j + 2] += db
            pp, pv, pbb = c[0], c[1], c[2]
            c[0] = pp - pp * pp / s
            c[1] = pv - pp * pv / s
            c[2] = pbb - pp * pbb / s
            c[3] = c[3] - pv * pv / s
            c[4] = c[4] - pv * pbb / s
            c[5] = c[5] - pbb * pbb / s
        self._t_mocap = tc

    def _initialize(self, zx: float, zy: float, zz: float, tc: float, t: float) -> None:
        """Take the first capture as the position (at tc, or the oldest stored input if later)."""
        cfg = self.config
        oldest = self._seq_end - self._count
        if self._count:
            t_first = self._bts[oldest % cfg.input_buffer_size]
        else:
            t_first = t
        td = max(tc, t_first)
        self._xd = [zx, 0.0, 0.0, zy, 0.0, 0.0, zz, 0.0, 0.0]
        self._td = self._tp = td
        s_v, s_b = cfg.initial_velocity_std, cfg.initial_bias_std
        self._pd = [[self._r, 0.0, 0.0, s_v * s_v, 0.0, s_b * s_b] for _ in range(3)]
        self._d_seq = oldest
        while self._d_seq < self._seq_end and (
                self._bte[self._d_seq % cfg.input_buffer_size] <= td):
            self._d_seq += 1
        self._initialized = True
        self._t_mocap = tc
        self._replay_to_now()

    def _relock(self, z: tuple[float, float, float], tc: float) -> None:
        """Jump to a capture after too many outliers: position := capture, wide prior."""
        cfg = self.config
        xd = self._xd
        for k in range(3):
            xd[3 * k] = z[k]
        s_p, s_v, s_b = cfg.initial_position_std, cfg.initial_velocity_std, cfg.initial_bias_std
        self._pd = [[s_p * s_p, 0.0, 0.0, s_v * s_v, 0.0, s_b * s_b] for _ in range(3)]
        self._tp = tc
        self._outliers = 0
        self._t_mocap = tc
        self._replay_to_now()

    def _replay_to_now(self) -> None:
        """Recompute the current state from x_d through every stored input after it."""
        saved = (list(self._xd), self._td, self._d_seq)
        if self._tn is not None:
            self._advance_delayed(self._tn)
        self._xn = list(self._xd)
        self._xd, self._td, self._d_seq = saved

    def _estimate(self, t: float) -> PositionEstimate:
        cfg = self.config
        xn = self._xn
        tau = t - self._tp
        if tau < 0.0:
            tau = 0.0
        h = 0.5 * tau * tau
        t3 = tau * h
        values = [0.0] * 12
        for k in range(3):
            pp, pv, pb, vv, vb, bb = self._pd[k]
            qa, qb = self._qa[k], self._qb[k]
            # The (p, v) block of _propagate_cov, without storing it.
            m_pv = pv + tau * vv - h * vb
            m_pb = pb + tau * vb - h * bb
            m_vb = vb - tau * bb
            values[k] = (pp + tau * pv - h * pb + tau * m_pv - h * m_pb
                         + qa * t3 * (2.0 / 3.0) + qb * t3 * h * 0.2)
            values[3 + k] = values[6 + k] = m_pv - tau * m_pb + qa * h + qb * h * h * 0.5
            values[9 + k] = vv - tau * vb - tau * m_vb + qa * tau + qb * t3 * (2.0 / 3.0)
        cov = np.zeros(36)
        cov[_COV_INDEX] = values
        age = t - self._t_mocap
        return PositionEstimate(
            t=t, position=np.array((xn[0], xn[3], xn[6])),
            velocity=np.array((xn[1], xn[4], xn[7])), covariance=cov.reshape(6, 6),
            mocap_age=age, healthy=self._initialized and age <= cfg.mocap_timeout,
            accel_bias=np.array((xn[2], xn[5], xn[8])))
