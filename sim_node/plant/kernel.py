"""The compiled 2 ms tick: drive signal, motors, aerodynamics and 20 MuJoCo substeps in one call.

`run_tick` runs entirely in numba and calls MuJoCo's C `mj_step1`/`mj_step2` directly, so one
control tick costs one Python call; per substep it evaluates the waveform (or holds it), the two
motor torques, the two wings' quasi-steady loads from fresh kinematics, writes them into
`qfrc_applied`/`xfrc_applied` and completes the step. Each substep's pre-step true state is
recorded in a snapshot row (columns named by `SNAPSHOT_COLUMNS`) for the sensor models and
ground truth. The model layout it assumes is the one `model.build_mjcf` generates.
"""

from __future__ import annotations

import os

import llvmlite.binding as llvm
import mujoco
import numba
from numba import types
import numpy as np

from .aero import wing_aero
from .drive import motor_voltages
from .motor import stroke_torque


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
)
COL = {}
_start = 0
for _name, _width in SNAPSHOT_COLUMNS:
    COL[_name] = slice(_start, _start + _width)
    _start += _width
SNAPSHOT_WIDTH = _start
C_ORIGIN, C_ROT, C_COM, C_VEL, C_OMEGA, C_ACC, C_WANG, C_WRATE, C_AF, C_AM, C_VOLT, C_TAU, \
    C_FLOOR = (COL[n].start for n, _ in SNAPSHOT_COLUMNS)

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
             dt: float, hold: bool, free_base: bool, snap: np.ndarray) -> None:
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
