"""Adaptive robust controller (ARC) at 500 Hz: altitude, lateral and heading laws (MODEL.md 8).

The law follows MODEL.md 8.2-8.5 (the paper's section II as the authors' simulator runs it):

* inputs low-passed at the configured cut-offs, alpha = dt / (RC + dt) with the measured dt;
* altitude: s_z = dz_f - dz_eq, dz_eq = dz_r - k_1z e_z; u_z = (u_a + u_s1 + u_s2) / (R33 K_Fz)
  with u_a = -phi_z^T theta_z, phi_z = [-(g + d2z_eq), -R33 K_Fz V_s, 1], theta_z = [m, 1, d_z],
  u_s1 = -k_s1z s_z, u_s2 = -h_z^2 / (4 eps_z) s_z, and the projection-bounded adaptation
  theta_dot = Gamma_z phi_z s_z;
* lateral: the jerk compound error j_eq = j_r - l1 e_a - l2 e_v - l3 e_p per W axis, projected
  on the body axes: omega_x,eq = (m / F_z) j_eq . j_B, omega_y,eq = (m / F_z) j_eq . i_B;
* heading: omega_z,eq = r_r - lambda_psi e_psi;
* torque loops: s = (p + omega_x,eq, q - omega_y,eq, r - omega_z,eq), command_i =
  (-(tau_0 + d + M)_i - (k_s1 + h^2 / (4 eps))_i s_i) / K_i with the same adaptation of the trims
  tau_0 and disturbances d (M, the gyroscopic/inertia regressor, is zeroed as the authors do unless
  ``regressor_model_terms``); the adaptation law sees s clipped to ``adaptation_s_limit`` (ours:
  a deliberate large error, the escape's 180 deg turn, does not wind the trims up).

Generalised setpoint: the controller tracks any `Reference` (position, velocity, acceleration,
jerk, heading and heading rate); with a reference at rest at the origin it is the authors' law.
Fixes (each one a named option, MODEL.md 11): B1 R12 entry, B9 yaw unwrapped before filtering and
heading error wrapped, B10 F_z floored, filters started at the first sample.
`Arc.step` returns the clipped ARC output plus the residual, clipped to the residual bounds
(MODEL.md 9.2), and a telemetry tuple labelled by `TELEMETRY_LABELS`.

Pure core: floats only in the hot path (no numpy), no rclpy, no clock, no files.
"""

from __future__ import annotations

import math
from typing import Sequence

from flapping_flight.control.inputs import Estimate, Residual
from flapping_flight.control.params import ArcConfig, derive_gains
from flapping_flight.geometry import quat_to_euler_floats, wrap_angle
from flapping_flight.reference.base import Reference

Command = tuple[float, float, float, float]

#: Labels of the telemetry tuple `Arc.step` returns (published as controller/state).
TELEMETRY_LABELS: tuple[str, ...] = (
    't', 'dt',
    's_z', 's_roll', 's_pitch', 's_yaw',
    'm_hat', 'd_z_hat',
    'tau_x0_hat', 'tau_y0_hat', 'tau_z0_hat', 'd_roll_hat', 'd_pitch_hat', 'd_yaw_hat',
    'ref_x', 'ref_y', 'ref_z', 'ref_vx', 'ref_vy', 'ref_vz', 'ref_ax', 'ref_ay', 'ref_az',
    'ref_jx', 'ref_jy', 'ref_jz', 'ref_yaw', 'ref_yaw_rate',
    'x_f', 'y_f', 'z_f', 'vx_f', 'vy_f', 'vz_f', 'ax_f', 'ay_f', 'az_f',
    'roll_f', 'pitch_f', 'yaw_f', 'p_f', 'q_f', 'r_f',
    'e_x', 'e_y', 'e_z', 'e_yaw',
    'jerk_eq_x', 'jerk_eq_y', 'jerk_eq_z', 'omega_eq_x', 'omega_eq_y', 'omega_eq_z',
    'zddot_eq', 'thrust',
    'arc_u_z', 'arc_delta_v', 'arc_v_0', 'arc_delta_sigma',
    'res_u_z', 'res_delta_v', 'res_v_0', 'res_delta_sigma', 'residual_used',
    'u_z', 'delta_v', 'v_0', 'delta_sigma',
    'blind', 'rejected_dt', 'dropped_residuals',
)


def _floats(values: Sequence[float]) -> Sequence[float]:
    tolist = getattr(values, 'tolist', None)
    return tolist() if tolist is not None else values


def _project(value: float, rate: float, lo: float, hi: float, dt: float) -> float:
    """One discrete projection step (MODEL.md 8.3): stop at a bound, Euler step, clip."""
    if (value >= hi and rate > 0.0) or (value <= lo and rate < 0.0):
        return value
    value += dt * rate
    return hi if value > hi else lo if value < lo else value


class Arc:
    """The adaptive robust controller.

    Parameters
    ----------
    config
        Gains, bounds, force map, filters, clips and options (``controller.arc`` of stack.yaml).

    """

    def __init__(self, config: ArcConfig) -> None:
        self.config = config
        self.gains = derive_gains(config)
        self.rejected_dt = 0
        self.dropped_residuals = 0
        self.reset()

    # -- state ------------------------------------------------------------------------------
    @property
    def filtered_state(self) -> tuple[tuple[float, float, float],
                                      tuple[float, float, float]] | None:
        """The low-passed position [m, W] and velocity [m/s, W] of the last step, or None.

        The filters (``filters.position_cutoff``) remove the torso's wingbeat jiggle, so this
        is the cycle-averaged motion (what the touchdown check judges). None before the first
        step after a reset.
        """
        if not self._started:
            return None
        p, v = self._pos, self._vel
        return (p[0], p[1], p[2]), (v[0], v[1], v[2])

    def reset(self, estimate: Estimate | None = None) -> None:
        """Restart filters and adaptation from their initial values.

        Parameters
        ----------
        estimate
            When given (and ``flappy_filters_start_at_zero`` is off) the filters start at it;
            otherwise they start at the first sample `step` sees (or at 0 with the option on).

        """
        c = self.config
        self.m_hat, self._theta_one, self.dz_hat = c.altitude.theta_initial
        self.tau_hat = list(c.attitude.tau_initial)
        self.d_hat = list(c.attitude.d_initial)
        self._started = False
        self._pos = [0.0] * 3
        self._vel = [0.0] * 3
        self._acc_xy = [0.0, 0.0]
        self._zdd = 0.0
        self._att = [0.0] * 3         # roll, pitch, yaw (filtered; yaw unwrapped unless B9 opt)
        self._rate = [0.0] * 3
        self._vz_raw_prev = 0.0
        self._yaw_raw_unwrapped = 0.0
        self._zdot_eq_prev = 0.0
        self._omega_eq_prev = [0.0] * 3
        self.command: Command = (0.0, 0.0, 0.0, 0.0)
        self.telemetry: tuple[float, ...] = (0.0,) * len(TELEMETRY_LABELS)
        if estimate is not None:
            self._start(estimate)

    def _start(self, est: Estimate) -> None:
        self._started = True
        if self.config.options.flappy_filters_start_at_zero:
            return
        p, v = _floats(est.position), _floats(est.velocity)
        w, x, y, z = _floats(est.quat)
        roll, pitch, yaw = quat_to_euler_floats(w, x, y, z)
        self._pos = [p[0], p[1], p[2]]
        self._vel = [v[0], v[1], v[2]]
        self._vz_raw_prev = v[2]
        self._att = [roll, pitch, yaw]
        self._yaw_raw_unwrapped = yaw
        om = _floats(est.omega)
        self._rate = [om[0], om[1], om[2]]
        self._zdot_eq_prev = math.nan   # first tick: d2z_eq = 0
        self._omega_eq_prev = [math.nan] * 3

    # -- one tick ---------------------------------------------------------------------------
    def step(self, t: float, estimate: Estimate, reference: Reference, dt: float,
             residual: Residual | None = None, blind: bool = False
             ) -> tuple[Command, tuple[float, ...]]:
        """Run one control tick.

        Parameters
        ----------
        t
            Tick time [s] (judges the residual's age).
        estimate
            The state estimate (must be finite; the supervisor guarantees it).
        reference
            What to track.
        dt
            Measured time since the previous tick [s]; a step with dt <= 0, dt > max_dt or a
            non-finite dt is rejected: nothing is updated and the previous output is returned.
        residual
            Optional residual added to the ARC output; dropped when older (or newer) than
            ``residual.max_age`` or not finite.
        blind
            Fly without position feedback (the blind landing): the altitude sliding surface
            becomes the vertical-velocity error s_z = dz_f - dz_r (the estimator's
            dead-reckoned velocity), with the frozen adapted mass and disturbance and the
            reference's acceleration as feedforward; the attitude is levelled
            (omega_eq = blind_level_gain (R32, R31)), the heading held; altitude adaptation
            frozen.

        Returns
        -------
        command
            (4,) [u_z V, delta_v V, v_0 V, delta_sigma] sent to the wing drive.
        telemetry
            Floats labelled by `TELEMETRY_LABELS`.

        """
        if not (0.0 < dt <= self.config.max_dt):
            self.rejected_dt += 1
            return self.command, self.telemetry
        if not self._started:
            self._start(estimate)
        c = self.config
        g = self.gains
        opt = c.options
        fm = c.force_map

        # ---- inputs and filters (MODEL.md 8.2) ----
        p = _floats(estimate.position)
        v = _floats(estimate.velocity)
        qw, qx, qy, qz = _floats(estimate.quat)
        om = _floats(estimate.omega)
        roll_raw, pitch_raw, yaw_raw = quat_to_euler_floats(qw, qx, qy, qz)
        if opt.flappy_yaw_filter_wrapped:
            yaw_in = yaw_raw
        else:
            yaw_in = self._yaw_raw_unwrapped + wrap_angle(yaw_raw - self._yaw_raw_unwrapped)
            self._yaw_raw_unwrapped = yaw_in

        a_p = dt / (g.rc_position + dt)
        pos, vel = self._pos, self._vel
        vx_prev, vy_prev = vel[0], vel[1]
        for i in range(3):
            pos[i] += a_p * (p[i] - pos[i])
            vel[i] += a_p * (v[i] - vel[i])
        zdd_raw = (v[2] - self._vz_raw_prev) / dt
        self._vz_raw_prev = v[2]
        self._zdd += a_p * (zdd_raw - self._zdd)
        ax_f = (vel[0] - vx_prev) / dt
        ay_f = (vel[1] - vy_prev) / dt
        att = self._att
        a_att = dt / (g.rc_attitude + dt)
        att[0] += a_att * (roll_raw - att[0])
        att[1] += a_att * (pitch_raw - att[1])
        att[2] += dt / (g.rc_yaw + dt) * (yaw_in - att[2])
        rate = self._rate
        for i in range(3):
            rate[i] += dt / (g.rc_rate[i] + dt) * (om[i] - rate[i])
        x_f, y_f, z_f = pos
        vx_f, vy_f, vz_f = vel
        zdd_f = self._zdd
        roll, pitch, yaw = att
        p_f, q_f, r_f = rate

        rp, rv, ra, rj = (reference.position, reference.velocity, reference.acceleration,
                          reference.jerk)

        # ---- altitude ARC (MODEL.md 8.3) ----
        alt = c.altitude
        cr, sr = math.cos(roll), math.sin(roll)
        cp, sp = math.cos(pitch), math.sin(pitch)
        r33 = cp * cr
        if abs(r33) < alt.r33_floor:
            r33 = math.copysign(alt.r33_floor, r33)
        gravity = c.gravity
        m_hat, dz_hat = self.m_hat, self.dz_hat
        k_fz, v_s = fm.k_fz, fm.v_s
        e_z = z_f - rp[2]
        if blind:
            zdot_eq = rv[2]
            s_z = vz_f - zdot_eq
            zdd_eq = ra[2]
        else:
            zdot_eq = rv[2] - alt.k_1z * e_z
            s_z = vz_f - zdot_eq
            prev = self._zdot_eq_prev
            zdd_eq = (zdot_eq - prev) / dt if prev == prev else 0.0
        self._zdot_eq_prev = zdot_eq
        u_a = m_hat * (gravity + zdd_eq) + self._theta_one * r33 * k_fz * v_s - dz_hat
        u_z_raw = (u_a - g.k_total_z * s_z) / (r33 * k_fz)
        lo, hi = c.output_lower, c.output_upper
        u_z = hi[0] if u_z_raw > hi[0] else lo[0] if u_z_raw < lo[0] else u_z_raw
        if not blind:
            self.m_hat = _project(m_hat, g.gamma_z[0] * -(gravity + zdd_eq) * s_z,
                                  alt.theta_min[0], alt.theta_max[0], dt)
            self.dz_hat = _project(dz_hat, g.gamma_z[2] * s_z, alt.theta_min[2],
                                   alt.theta_max[2], dt)

        # ---- lateral law on the jerk compound error (MODEL.md 8.4) ----
        thrust = k_fz * (u_z - v_s)
        if opt.flappy_thrust_unfloored:
            if thrust == 0.0:
                thrust = c.lateral.thrust_floor
        elif thrust < c.lateral.thrust_floor:
            thrust = c.lateral.thrust_floor
        cy, sy = math.cos(yaw), math.sin(yaw)
        r11, r21, r31 = cy * cp, sy * cp, -sp
        r12 = cy * sp * (cr if opt.flappy_r12_bug else sr) - sy * cr
        r22, r32 = sy * sp * sr + cy * cr, cp * sr
        lat = c.lateral
        e_x, e_y = x_f - rp[0], y_f - rp[1]
        e_vx, e_vy, e_vz = vx_f - rv[0], vy_f - rv[1], vz_f - rv[2]
        e_ax, e_ay, e_az = ax_f - ra[0], ay_f - ra[1], zdd_f - ra[2]
        gx, gy, gz = lat.jerk_gains_x, lat.jerk_gains_y, lat.jerk_gains_z
        if blind:
            jx = jy = jz = 0.0
            wx_eq = lat.blind_level_gain * r32
            wy_eq = lat.blind_level_gain * r31
        else:
            jx = rj[0] - gx[0] * e_ax - gx[1] * e_vx - gx[2] * e_x
            jy = rj[1] - gy[0] * e_ay - gy[1] * e_vy - gy[2] * e_y
            jz = rj[2] - gz[0] * e_az - gz[1] * e_vz - gz[2] * e_z
            mass = self.m_hat if opt.lateral_mass_adapted else fm.mass_nominal
            k = mass / thrust
            wx_eq = k * (jx * r12 + jy * r22 + jz * r32)
            wy_eq = k * (jx * r11 + jy * r21 + jz * r31)
        e_yaw = yaw - reference.yaw
        if not opt.flappy_heading_error_unwrapped:
            e_yaw = wrap_angle(e_yaw)
        wz_eq = reference.yaw_rate - c.heading.lambda_psi * e_yaw
        s_att = (p_f + wx_eq, q_f - wy_eq, r_f - wz_eq)

        # ---- torque loops and trim adaptation (MODEL.md 8.4) ----
        if opt.regressor_model_terms:
            ix, iy, iz = fm.inertia
            prev = self._omega_eq_prev
            dw = [(w_eq - w_prev) / dt if w_prev == w_prev else 0.0
                  for w_eq, w_prev in zip((wx_eq, wy_eq, wz_eq), prev)]
            model = (-(iz - iy) * q_f * r_f + ix * dw[0],
                     -(iz - ix) * p_f * r_f - iy * dw[1],
                     -(iy - ix) * p_f * q_f - iz * dw[2])
            self._omega_eq_prev = [wx_eq, wy_eq, wz_eq]
        else:
            model = (0.0, 0.0, 0.0)
        att_c = c.attitude
        tau, dist = self.tau_hat, self.d_hat
        out = [u_z, 0.0, 0.0, 0.0]
        s_limit = att_c.adaptation_s_limit
        for i in range(3):
            s = s_att[i]
            cmd = (-(tau[i] + dist[i] + model[i]) - g.k_total[i] * s) / fm.k_t[i]
            j = i + 1
            out[j] = hi[j] if cmd > hi[j] else lo[j] if cmd < lo[j] else cmd
            lim = s_limit[i]
            s = lim if s > lim else -lim if s < -lim else s
            tau[i] = _project(tau[i], g.gamma_tau[i] * s, att_c.tau_min[i], att_c.tau_max[i],
                              dt)
            dist[i] = _project(dist[i], g.gamma_d[i] * s, att_c.d_min[i], att_c.d_max[i], dt)

        # ---- residual and the sum clip (MODEL.md 9.2) ----
        res = (0.0, 0.0, 0.0, 0.0)
        used = 0.0
        rc = c.residual
        if residual is not None:
            vals = _floats(residual.values)
            age = t - residual.t
            total = vals[0] + vals[1] + vals[2] + vals[3] + age
            if total - total == 0.0 and -rc.max_age <= age <= rc.max_age:
                res = (vals[0], vals[1], vals[2], vals[3])
                used = 1.0
            else:
                self.dropped_residuals += 1
        rlo, rhi = rc.lower, rc.upper
        final = []
        for i in range(4):
            val = out[i] + res[i]
            final.append(rhi[i] if val > rhi[i] else rlo[i] if val < rlo[i] else val)
        command = (final[0], final[1], final[2], final[3])
        self.command = command
        self.telemetry = (
            t, dt, s_z, s_att[0], s_att[1], s_att[2], self.m_hat, self.dz_hat,
            tau[0], tau[1], tau[2], dist[0], dist[1], dist[2],
            rp[0], rp[1], rp[2], rv[0], rv[1], rv[2], ra[0], ra[1], ra[2], rj[0], rj[1], rj[2],
            reference.yaw, reference.yaw_rate,
            x_f, y_f, z_f, vx_f, vy_f, vz_f, ax_f, ay_f, zdd_f, roll, pitch, yaw, p_f, q_f, r_f,
            e_x, e_y, e_z, e_yaw, jx, jy, jz, wx_eq, wy_eq, wz_eq, zdd_eq, thrust,
            out[0], out[1], out[2], out[3], res[0], res[1], res[2], res[3], used,
            command[0], command[1], command[2], command[3],
            1.0 if blind else 0.0, float(self.rejected_dt), float(self.dropped_residuals))
        return command, self.telemetry
