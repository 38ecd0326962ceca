"""Everything the plant compiles with numba, in one module (so numba's cache stays coherent).

numba caches each function keyed on its own source file only, so jitted functions that call each
other across modules can run stale code after an edit. The drive signal, the motor, the
quasi-steady aerodynamics and the 2 ms tick therefore live together here.

Wing drive (MODEL.md 3)
-----------------------
Wingbeat modulation: the two motor voltages from the 4 commands (MODEL.md section 3).

Commands [u_z, delta_v, v_0, delta_sigma]: the left motor gets amplitude u_z + delta_v and split
cycle 0.5 - delta_sigma, the right one u_z - delta_v and 0.5 + delta_sigma, both the bias v_0.
Each waveform falls from +V to -V over the first fraction sigma of the period and rises back over
the rest (a cosine on each part), plus the bias, then is clipped to +-voltage_limit.

Motor (MODEL.md 2)
------------------
Quasi-static DC motor with gearbox, one per wing (MODEL.md section 2).

Two terms of MODEL.md 2 are not part of this torque but of the stroke joint in the MuJoCo model,
where the solver treats them implicitly: the rotor inertia is the joint's armature N^2 eta J_m
(MODEL.md 2 [REC]), and the motor's Coulomb friction N eta f_m is added to the joint's
frictionloss. An explicit sgn(psi_dot) torque chatters at rest (it reverses every 0.1 ms step
and shakes the robot); the constraint form is exact and stable.

Aerodynamics (MODEL.md 4)
-------------------------
Quasi-steady blade-element aerodynamics of one flapping wing (MODEL.md section 4).

`wing_aero` is the model as a pure function of one wing's state. It is compiled with numba so the
10 kHz substep kernel calls the same code; it is equally callable from Python.

Signature (SI units, body frame B of the torso: x ventral, y left, z up)::

    wing_aero(side, p, q, r, u, v, w, stroke, stroke_rate, rotation, rotation_rate, params)
        -> (normal_force, chord_offset, span_offset, damping_moment)

- ``side``: +1.0 for the left wing, -1.0 for the right wing.
- ``p, q, r``: body angular velocity [rad/s, B]; ``u, v, w``: torso CoM velocity [m/s, B].
- ``stroke``, ``stroke_rate``: stroke angle psi [rad] and rate [rad/s] about the wing's own
  stroke axis (+z_B left, -z_B right; positive moves the tip dorsally, toward -x_B).
- ``rotation``, ``rotation_rate``: passive wing rotation theta [rad] about the leading edge
  (+y of the wing frame G for both wings; positive swings the trailing edge toward -x) and rate.
- ``params``: `pack_aero_params` output (air density, geometry, chord moments, coefficients).

Returns, in the wing frame G (origin at the hinge; x_G is the wing normal):

- ``normal_force`` F_N [N] along +x_G;
- ``chord_offset`` d_c [m] >= 0, the chordwise centre of pressure behind the leading edge, so the
  force acts at the G point (0, side * span_offset, -d_c);
- ``span_offset`` r_cp [m], the spanwise centre of pressure (R r33 / r22);
- ``damping_moment`` M_rd [N m] about +y_G (rotational damping of the wing pitch).

The aerodynamic pitching moment about the leading edge is not returned separately: the force
offset produces it (MODEL.md 4.6).

The tick
--------
The compiled 2 ms tick: drive signal, motors, aerodynamics and 20 MuJoCo substeps in one call.

`run_tick` runs entirely in numba and calls MuJoCo's C `mj_step1`/`mj_step2` directly, so one
control tick costs one Python call; per substep it evaluates the waveform (or holds it), the two
motor torques, the two wings' quasi-steady loads from fresh kinematics, writes them into
`qfrc_applied`/`xfrc_applied` and completes the step. Each substep's pre-step true state is
recorded in a snapshot row (columns named by `SNAPSHOT_COLUMNS`) for the sensor models and
ground truth. The model layout it assumes is the one `model.build_mjcf` generates.
"""

from __future__ import annotations

import math
import os

import llvmlite.binding as llvm
import mujoco
import numba
from numba import types
import numpy as np

from .config import Aero, Hinge, Motor


# ---------------------------------------------------------------- wing drive
@numba.njit(cache=True)
def waveform(t: float, frequency: float, amplitude: float, bias: float, split: float) -> float:
    """Return one motor's unclipped drive voltage [V] at time t [s] (phase 0 at t = 0)."""
    period = 1.0 / frequency
    tau = t - math.floor(t / period) * period
    rising_from = split * period
    if tau < rising_from:
        return amplitude * math.cos(math.pi * tau / rising_from) + bias
    return amplitude * math.cos(math.pi * (tau / period - 1.0) / (1.0 - split)) + bias


@numba.njit(cache=True)
def motor_voltages(t: float, u_z: float, delta_v: float, v_0: float, delta_sigma: float,
                   frequency: float, limit: float) -> tuple[float, float]:
    """Return the clipped (left, right) motor voltages [V] at time t [s]."""
    left = waveform(t, frequency, u_z + delta_v, v_0, 0.5 - delta_sigma)
    right = waveform(t, frequency, u_z - delta_v, v_0, 0.5 + delta_sigma)
    return min(max(left, -limit), limit), min(max(right, -limit), limit)


# --------------------------------------------------------------------- motor
MOTOR_PARAMS = ('kt', 'gear', 'efficiency', 'damping')
I_KT, I_GEAR, I_EFF, I_DAMPING = range(len(MOTOR_PARAMS))


def pack_motor_params(motor: Motor) -> np.ndarray:
    """Return the float64 vector `stroke_torque` reads, in `MOTOR_PARAMS` order."""
    return np.array([motor.torque_constant, motor.gear_ratio, motor.efficiency, motor.damping],
                    dtype=np.float64)


@numba.njit(cache=True)
def stroke_torque(voltage: float, stroke_rate: float, resistance: float,
                  params: np.ndarray) -> float:
    """Return the output torque on the stroke joint [N m] for a voltage [V] and rate [rad/s].

    tau = N eta (K_t (V - K_t N psi_dot) / R - c_m N psi_dot); friction and rotor inertia
    act through the joint (module docstring).
    """
    kt = params[I_KT]
    gear = params[I_GEAR]
    omega_m = gear * stroke_rate
    current = (voltage - kt * omega_m) / resistance
    motor = kt * current - params[I_DAMPING] * omega_m
    return gear * params[I_EFF] * motor


# ---------------------------------------------------------------- aerodynamics
AERO_PARAMS = ('rho', 'R', 'chord', 'r00', 'r11', 'r22', 'r33', 'zcp0', 'zcp1', 'zcp2', 'zrd',
               'crd', 'cn0', 'cn1', 'cn2', 'cp0', 'cp1', 'cp2', 'cp3', 'd0', 'ds')
(I_RHO, I_R, I_CHORD, I_R00, I_R11, I_R22, I_R33, I_ZCP0, I_ZCP1, I_ZCP2, I_ZRD, I_CRD,
 I_CN0, I_CN1, I_CN2, I_CP0, I_CP1, I_CP2, I_CP3, I_D0, I_DS) = range(len(AERO_PARAMS))


def pack_aero_params(aero: Aero, hinge: Hinge) -> np.ndarray:
    """Return the float64 parameter vector `wing_aero` reads, in `AERO_PARAMS` order."""
    return np.array([
        aero.air_density, aero.wing_length, aero.mean_chord, aero.r00, aero.r11, aero.r22,
        aero.r33, aero.z_cp0, aero.z_cp1, aero.z_cp2, aero.z_rd, aero.rotational_damping,
        *aero.normal_coefficients, *aero.cop_coefficients,
        hinge.shoulder_width, hinge.stroke_plane_offset,
    ], dtype=np.float64)


@numba.njit(cache=True, fastmath=False)
def normal_coefficient(alpha: float, params: np.ndarray) -> float:
    """Return C_N(alpha) (alpha in rad)."""
    return (params[I_CN0] * math.sin(2.0 * alpha) * math.cos(alpha)
            + params[I_CN1] * math.sin(alpha)
            + params[I_CN2] * math.cos(2.0 * alpha) * math.sin(alpha))


@numba.njit(cache=True, fastmath=False)
def cop_fraction(alpha: float, params: np.ndarray) -> float:
    """Return d_cp(alpha), the chordwise centre of pressure as a fraction of the chord."""
    return (params[I_CP0] + params[I_CP1] * math.cos(alpha)
            + params[I_CP2] * math.cos(3.0 * alpha) + params[I_CP3] * math.cos(5.0 * alpha))


@numba.njit(cache=True, fastmath=False)
def wing_aero(side: float, p: float, q: float, r: float, u: float, v: float, w: float,
              stroke: float, stroke_rate: float, rotation: float, rotation_rate: float,
              params: np.ndarray) -> tuple[float, float, float, float]:
    """Quasi-steady loads on one wing; see the module docstring for the full contract."""
    d0 = params[I_D0]
    ds = params[I_DS]
    big_r = params[I_R]
    chord = params[I_CHORD]
    rho = params[I_RHO]
    cs = math.cos(stroke)
    sn = math.sin(stroke)
    # Relative-velocity coefficients, U(r) = U1 r + U0 (MODEL.md 4.2).
    uo1 = side * p * cs + q * sn
    uo0 = side * p * d0 + w
    ui1 = stroke_rate + side * r
    ui0 = side * (r * d0 * cs - (v - p * ds) * sn) - (u + q * ds) * cs
    r_cp = big_r * params[I_R33] / params[I_R22]
    ui_c = ui1 * r_cp + ui0
    uo_c = uo1 * r_cp + uo0
    # Angle of attack at the spanwise centre of pressure (MODEL.md 4.3).
    if ui_c > 0.0:
        alpha = rotation + 0.5 * math.pi - math.atan(uo_c / ui_c)
    elif ui_c < 0.0:
        alpha = rotation - 0.5 * math.pi - math.atan(uo_c / ui_c)
    else:
        alpha = rotation
    cn = normal_coefficient(alpha, params)
    a2 = ui1 * ui1 + uo1 * uo1
    a1 = 2.0 * (ui1 * ui0 + uo1 * uo0)
    a0 = ui0 * ui0 + uo0 * uo0
    r2 = big_r * big_r
    r3 = r2 * big_r
    normal = 0.5 * rho * chord * cn * (a2 * r3 * params[I_R22] + a1 * r2 * params[I_R11]
                                       + a0 * big_r * params[I_R00])
    pitch = -0.5 * rho * chord * chord * cn * cop_fraction(alpha, params) * (
        a2 * r3 * params[I_ZCP2] + a1 * r2 * params[I_ZCP1] + a0 * big_r * params[I_ZCP0])
    chord_offset = -pitch / normal if normal != 0.0 else 0.0
    damping = (-0.125 * rho * params[I_CRD] * abs(rotation_rate) * rotation_rate * big_r
               * chord ** 4 * params[I_ZRD])
    return normal, chord_offset, r_cp, damping


# ----------------------------------------------------------------------- tick
def _mujoco_library() -> str:
    folder = os.path.dirname(mujoco.__file__)
    names = sorted(n for n in os.listdir(folder) if n.startswith('libmujoco.so'))
    if not names:
        raise ImportError(f'no libmujoco shared library next to {mujoco.__file__}')
    return os.path.join(folder, names[-1])


llvm.load_library_permanently(_mujoco_library())
_mj_step1 = types.ExternalFunction('mj_step1', types.void(types.intp, types.intp))
_mj_step2 = types.ExternalFunction('mj_step2', types.void(types.intp, types.intp))

# Body and degree-of-freedom layout of the generated model.
TORSO, LEFT_WING, RIGHT_WING = 1, 3, 5
QPOS_WINGS = 7          # qpos[7:11]: left stroke, left rotate, right stroke, right rotate
DOF_WINGS = 6           # qvel[6:10], same order

SNAPSHOT_COLUMNS = (
    ('origin', 3),        # torso frame origin [m, W]
    ('rot', 9),           # R_WB row-major
    ('com', 3),           # torso CoM [m, W]
    ('vel_origin', 3),    # torso origin velocity [m/s, W]
    ('omega', 3),         # body rates [rad/s, B]
    ('acc_origin', 3),    # torso origin acceleration [m/s^2, W] (this substep)
    ('wing_angles', 4),   # rad
    ('wing_rates', 4),    # rad/s
    ('aero_force', 3),    # total aerodynamic force [N, W]
    ('aero_moment', 3),   # total aerodynamic moment about the torso origin [N m, W]
    ('voltage', 2),       # left, right motor voltage [V]
    ('motor_torque', 2),  # left, right stroke torque [N m]
    ('floor_force', 1),   # |constraint force| on the free joint: >0 while touching the floor
    ('accel_physical', 3),  # specific force at the torso origin [m/s^2, B], gravity included
    ('accel_flappy', 3),  # gravity-free dv_B/dt at the torso origin [m/s^2, B] (MODEL.md 6.1)
)
COL = {}
_start = 0
for _name, _width in SNAPSHOT_COLUMNS:
    COL[_name] = slice(_start, _start + _width)
    _start += _width
SNAPSHOT_WIDTH = _start
C_ORIGIN, C_ROT, C_COM, C_VEL, C_OMEGA, C_ACC, C_WANG, C_WRATE, C_AF, C_AM, C_VOLT, C_TAU, \
    C_FLOOR, C_APHYS, C_AFLAPPY = (COL[n].start for n, _ in SNAPSHOT_COLUMNS)

#: The state at the end of the tick, written by `run_tick` into its `out` vector.
FINAL_COLUMNS = (
    ('position', 3),      # torso CoM [m, W]
    ('quat', 4),          # torso attitude (w, x, y, z), body to world
    ('velocity', 3),      # torso CoM velocity [m/s, W]
    ('omega', 3),         # body rates [rad/s, B]
    ('wing_angles', 4),   # rad
    ('wing_rates', 4),    # rad/s
    ('speed', 1),         # |origin velocity| [m/s]
    ('rate', 1),          # |body rate| [rad/s]
    ('wing_rate', 1),     # max |wing joint rate| [rad/s]
    ('finite', 1),        # 1.0 when qpos and qvel are all finite
)
FINAL = {}
_start = 0
for _name, _width in FINAL_COLUMNS:
    FINAL[_name] = slice(_start, _start + _width)
    _start += _width
FINAL_WIDTH = _start
FINAL_POS, FINAL_QUAT, FINAL_VEL, FINAL_OMEGA, FINAL_WANG, FINAL_WRATE, FINAL_SPEED, FINAL_RATE, \
    FINAL_WRATE_MAX, FINAL_FINITE = (FINAL[n].start for n, _ in FINAL_COLUMNS)

DRIVE_PARAMS = ('frequency', 'voltage_limit', 'resistance_left', 'resistance_right')


@numba.njit(cache=True)
def _apply_wing(side: float, body: int, jq: int, jd: int, p: float, q: float, r: float,
                u: float, v: float, w: float, qpos: np.ndarray, qvel: np.ndarray,
                xpos: np.ndarray, xmat: np.ndarray, xipos: np.ndarray, xfrc: np.ndarray,
                aero_p: np.ndarray, row: np.ndarray) -> None:
    normal, dc, rcp, damping = wing_aero(side, p, q, r, u, v, w, qpos[jq], qvel[jd],
                                         qpos[jq + 1], qvel[jd + 1], aero_p)
    g = xmat[body]
    # Force along x_G at the G point (0, side r_cp, -d_c); torque about y_G.
    ly = side * rcp
    lz = -dc
    px = xpos[body, 0] + g[1] * ly + g[2] * lz
    py = xpos[body, 1] + g[4] * ly + g[5] * lz
    pz = xpos[body, 2] + g[7] * ly + g[8] * lz
    fx = normal * g[0]
    fy = normal * g[3]
    fz = normal * g[6]
    tx = damping * g[1]
    ty = damping * g[4]
    tz = damping * g[7]
    # xfrc_applied acts at the body CoM: add the lever-arm moment of the force.
    ax = px - xipos[body, 0]
    ay = py - xipos[body, 1]
    az = pz - xipos[body, 2]
    xfrc[body, 0] = fx
    xfrc[body, 1] = fy
    xfrc[body, 2] = fz
    xfrc[body, 3] = tx + ay * fz - az * fy
    xfrc[body, 4] = ty + az * fx - ax * fz
    xfrc[body, 5] = tz + ax * fy - ay * fx
    # Totals about the torso origin, for identification and telemetry.
    bx = px - xpos[TORSO, 0]
    by = py - xpos[TORSO, 1]
    bz = pz - xpos[TORSO, 2]
    row[C_AF] += fx
    row[C_AF + 1] += fy
    row[C_AF + 2] += fz
    row[C_AM] += tx + by * fz - bz * fy
    row[C_AM + 1] += ty + bz * fx - bx * fz
    row[C_AM + 2] += tz + bx * fy - by * fx


@numba.njit(cache=True)
def run_tick(m_addr: int, d_addr: int, qpos: np.ndarray, qvel: np.ndarray, qacc: np.ndarray,
             qfrc_constraint: np.ndarray, xpos: np.ndarray, xmat: np.ndarray,
             xipos: np.ndarray, xfrc: np.ndarray, qfrc: np.ndarray, aero_p: np.ndarray,
             motor_p: np.ndarray, drive_p: np.ndarray, cmd: np.ndarray, k0: int, n_sub: int,
             dt: float, hold: bool, free_base: bool, gravity: float, com_body: np.ndarray,
             snap: np.ndarray, out: np.ndarray) -> None:
    """Advance n_sub substeps from global substep k0 under the 4-channel command `cmd`.

    With `free_base` false (torso welded, identification) the wing joints come first in
    qpos/qvel and the body velocity is zero.
    """
    wq = QPOS_WINGS if free_base else 0
    wd = DOF_WINGS if free_base else 0
    freq = drive_p[0]
    limit = drive_p[1]
    vl_hold, vr_hold = motor_voltages(k0 * dt, cmd[0], cmd[1], cmd[2], cmd[3], freq, limit)
    for i in range(n_sub):
        _mj_step1(m_addr, d_addr)
        row = snap[i]
        row[:] = 0.0
        if hold:
            vl = vl_hold
            vr = vr_hold
        else:
            vl, vr = motor_voltages((k0 + i) * dt, cmd[0], cmd[1], cmd[2], cmd[3], freq, limit)
        tl = stroke_torque(vl, qvel[wd], drive_p[2], motor_p)
        tr = stroke_torque(vr, qvel[wd + 2], drive_p[3], motor_p)
        qfrc[wd] = tl
        qfrc[wd + 2] = tr
        rm = xmat[TORSO]
        if free_base:
            p = qvel[3]
            q = qvel[4]
            r = qvel[5]
            # Torso CoM velocity in W, then in B (MODEL.md 4.1).
            wx = rm[0] * p + rm[1] * q + rm[2] * r
            wy = rm[3] * p + rm[4] * q + rm[5] * r
            wz = rm[6] * p + rm[7] * q + rm[8] * r
            cx = xipos[TORSO, 0] - xpos[TORSO, 0]
            cy = xipos[TORSO, 1] - xpos[TORSO, 1]
            cz = xipos[TORSO, 2] - xpos[TORSO, 2]
            vx = qvel[0] + wy * cz - wz * cy
            vy = qvel[1] + wz * cx - wx * cz
            vz = qvel[2] + wx * cy - wy * cx
            u = rm[0] * vx + rm[3] * vy + rm[6] * vz
            v = rm[1] * vx + rm[4] * vy + rm[7] * vz
            w = rm[2] * vx + rm[5] * vy + rm[8] * vz
        else:
            p = q = r = u = v = w = 0.0
        _apply_wing(1.0, LEFT_WING, wq, wd, p, q, r, u, v, w, qpos, qvel, xpos,
                    xmat, xipos, xfrc, aero_p, row)
        _apply_wing(-1.0, RIGHT_WING, wq + 2, wd + 2, p, q, r, u, v, w, qpos,
                    qvel, xpos, xmat, xipos, xfrc, aero_p, row)
        for j in range(3):
            row[C_ORIGIN + j] = xpos[TORSO, j]
            row[C_COM + j] = xipos[TORSO, j]
        for j in range(9):
            row[C_ROT + j] = rm[j]
        if free_base:
            for j in range(3):
                row[C_VEL + j] = qvel[j]
                row[C_OMEGA + j] = qvel[3 + j]
        for j in range(4):
            row[C_WANG + j] = qpos[wq + j]
            row[C_WRATE + j] = qvel[wd + j]
        row[C_VOLT] = vl
        row[C_VOLT + 1] = vr
        row[C_TAU] = tl
        row[C_TAU + 1] = tr
        _mj_step2(m_addr, d_addr)
        if free_base:
            f = 0.0
            for j in range(3):
                row[C_ACC + j] = qacc[j]
            for j in range(6):
                f += abs(qfrc_constraint[j])
            row[C_FLOOR] = f
            ax = qacc[0]
            ay = qacc[1]
            az = qacc[2]
            # Specific force R^T (a - g_W), g_W = (0, 0, -g).
            row[C_APHYS] = rm[0] * ax + rm[3] * ay + rm[6] * (az + gravity)
            row[C_APHYS + 1] = rm[1] * ax + rm[4] * ay + rm[7] * (az + gravity)
            row[C_APHYS + 2] = rm[2] * ax + rm[5] * ay + rm[8] * (az + gravity)
            # Flappy's accelerometer: R^T a - omega x (R^T v), no gravity.
            v0 = row[C_VEL]
            v1 = row[C_VEL + 1]
            v2 = row[C_VEL + 2]
            vbx = rm[0] * v0 + rm[3] * v1 + rm[6] * v2
            vby = rm[1] * v0 + rm[4] * v1 + rm[7] * v2
            vbz = rm[2] * v0 + rm[5] * v1 + rm[8] * v2
            row[C_AFLAPPY] = rm[0] * ax + rm[3] * ay + rm[6] * az - (q * vbz - r * vby)
            row[C_AFLAPPY + 1] = rm[1] * ax + rm[4] * ay + rm[7] * az - (r * vbx - p * vbz)
            row[C_AFLAPPY + 2] = rm[2] * ax + rm[5] * ay + rm[8] * az - (p * vby - q * vbx)
    _final_state(qpos, qvel, wq, wd, free_base, com_body, out)


@numba.njit(cache=True)
def _final_state(qpos: np.ndarray, qvel: np.ndarray, wq: int, wd: int, free_base: bool,
                 com_body: np.ndarray, out: np.ndarray) -> None:
    finite = 1.0
    for j in range(qpos.shape[0]):
        if not math.isfinite(qpos[j]):
            finite = 0.0
    for j in range(qvel.shape[0]):
        if not math.isfinite(qvel[j]):
            finite = 0.0
    out[:] = 0.0
    out[FINAL_FINITE] = finite
    worst = 0.0
    for j in range(4):
        out[FINAL_WANG + j] = qpos[wq + j]
        out[FINAL_WRATE + j] = qvel[wd + j]
        worst = max(worst, abs(qvel[wd + j]))
    out[FINAL_WRATE_MAX] = worst
    if not free_base:
        out[FINAL_QUAT] = 1.0
        return
    qw, qx, qy, qz = qpos[3], qpos[4], qpos[5], qpos[6]
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if n > 0.0:
        qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    r00 = 1 - 2 * (qy * qy + qz * qz)
    r01 = 2 * (qx * qy - qw * qz)
    r02 = 2 * (qx * qz + qw * qy)
    r10 = 2 * (qx * qy + qw * qz)
    r11 = 1 - 2 * (qx * qx + qz * qz)
    r12 = 2 * (qy * qz - qw * qx)
    r20 = 2 * (qx * qz - qw * qy)
    r21 = 2 * (qy * qz + qw * qx)
    r22 = 1 - 2 * (qx * qx + qy * qy)
    lx = r00 * com_body[0] + r01 * com_body[1] + r02 * com_body[2]
    ly = r10 * com_body[0] + r11 * com_body[1] + r12 * com_body[2]
    lz = r20 * com_body[0] + r21 * com_body[1] + r22 * com_body[2]
    p, q, r = qvel[3], qvel[4], qvel[5]
    wx = r00 * p + r01 * q + r02 * r
    wy = r10 * p + r11 * q + r12 * r
    wz = r20 * p + r21 * q + r22 * r
    out[FINAL_POS] = qpos[0] + lx
    out[FINAL_POS + 1] = qpos[1] + ly
    out[FINAL_POS + 2] = qpos[2] + lz
    out[FINAL_QUAT] = qw
    out[FINAL_QUAT + 1] = qx
    out[FINAL_QUAT + 2] = qy
    out[FINAL_QUAT + 3] = qz
    out[FINAL_VEL] = qvel[0] + wy * lz - wz * ly
    out[FINAL_VEL + 1] = qvel[1] + wz * lx - wx * lz
    out[FINAL_VEL + 2] = qvel[2] + wx * ly - wy * lx
    out[FINAL_OMEGA] = p
    out[FINAL_OMEGA + 1] = q
    out[FINAL_OMEGA + 2] = r
    out[FINAL_SPEED] = math.sqrt(qvel[0] ** 2 + qvel[1] ** 2 + qvel[2] ** 2)
    out[FINAL_RATE] = math.sqrt(p * p + q * q + r * r)
