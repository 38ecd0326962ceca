"""Rotation conventions, defined once: every other module converts through here.

Quaternions are w-first ``(w, x, y, z)``, unit norm, rotating body B into world W (so
``v_W = R_WB @ v_B``), the same order MuJoCo uses. Euler angles are Z-Y-X (yaw, pitch, roll) with
``R_WB = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (MODEL.md 0.1). World W is z-up; body B has x ventral,
y left, z up along the body axis.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def quat_to_rot(q: npt.ArrayLike) -> FloatArray:
    """Return R_WB (3x3) for a unit quaternion q = (w, x, y, z) (normalised here)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rot_to_quat(rot: npt.ArrayLike) -> FloatArray:
    """Return the unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd)."""
    m = np.asarray(rot, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s,
                      (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s,
                      (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s,
                      (m[1, 2] + m[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s,
                      (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def euler_to_rot(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Return R_WB = Rz(yaw) Ry(pitch) Rx(roll) (rad)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def rot_to_euler(rot: npt.ArrayLike) -> FloatArray:
    """Return (roll, pitch, yaw) in rad, yaw in (-pi, pi], from R_WB (MODEL.md 0.1)."""
    m = np.asarray(rot, dtype=float)
    roll = math.atan2(m[2, 1], m[2, 2])
    pitch = math.asin(max(-1.0, min(1.0, -m[2, 0])))
    yaw = wrap_angle(math.atan2(m[1, 0], m[0, 0]))
    return np.array([roll, pitch, yaw])


def euler_to_quat(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Return the quaternion (w, x, y, z) of Z-Y-X Euler angles (rad)."""
    return rot_to_quat(euler_to_rot(roll, pitch, yaw))


def quat_to_euler(q: npt.ArrayLike) -> FloatArray:
    """Return (roll, pitch, yaw) in rad of a quaternion (w, x, y, z)."""
    return rot_to_euler(quat_to_rot(q))


def quat_multiply(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Return the Hamilton product a * b of two (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_conjugate(q: npt.ArrayLike) -> FloatArray:
    """Return the conjugate (inverse of a unit quaternion)."""
    w, x, y, z = q
    return np.array([w, -x, -y, -z])


def quat_from_rotvec(rv: npt.ArrayLike) -> FloatArray:
    """Return the quaternion of a rotation vector (axis * angle, rad)."""
    rv = np.asarray(rv, dtype=float)
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.array([1.0, 0.5 * rv[0], 0.5 * rv[1], 0.5 * rv[2]]) / math.sqrt(
            1.0 + 0.25 * angle * angle)
    axis = rv / angle
    s = math.sin(0.5 * angle)
    return np.array([math.cos(0.5 * angle), axis[0] * s, axis[1] * s, axis[2] * s])


def quat_angle(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Return the angle (rad, in [0, pi]) of the rotation taking a to b."""
    d = abs(float(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return 2.0 * math.acos(min(1.0, d))


def wrap_angle(angle: float) -> float:
    """Wrap an angle to (-pi, pi] (an angle already there is returned unchanged)."""
    if -math.pi < angle <= math.pi:
        return angle
    wrapped = math.fmod(angle + math.pi, 2.0 * math.pi)
    if wrapped <= 0.0:
        wrapped += 2.0 * math.pi
    return wrapped - math.pi


def heading(rot: npt.ArrayLike) -> float:
    """Return the Z-Y-X yaw of R_WB, the heading: rad in (-pi, pi]."""
    m = np.asarray(rot)
    return wrap_angle(math.atan2(m[1, 0], m[0, 0]))


def quat_to_euler_floats(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Return (roll, pitch, yaw) in rad of a quaternion given as four floats, without numpy.

    The hot-path twin of `quat_to_euler` (same Z-Y-X extraction, yaw in (-pi, pi]); the
    quaternion need not be exactly unit (the rotation-matrix entries are taken in homogeneous
    form and divided by the squared norm).
    """
    n2 = w * w + x * x + y * y + z * z
    r31 = 2.0 * (x * z - w * y) / n2
    roll = math.atan2(2.0 * (y * z + w * x), w * w - x * x - y * y + z * z)
    pitch = math.asin(max(-1.0, min(1.0, -r31)))
    yaw = wrap_angle(math.atan2(2.0 * (x * y + w * z), w * w + x * x - y * y - z * z))
    return roll, pitch, yaw


def quats_to_euler(q: npt.ArrayLike) -> FloatArray:
    """Return (n, 3) (roll, pitch, yaw) in rad of (n, 4) quaternions (w, x, y, z), vectorized.

    The array twin of `quat_to_euler_floats` (same Z-Y-X extraction, yaw in (-pi, pi],
    quaternions need not be exactly unit).
    """
    a = np.asarray(q, dtype=float).reshape(-1, 4)
    w, x, y, z = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    n2 = w * w + x * x + y * y + z * z
    roll = np.arctan2(2.0 * (y * z + w * x), w * w - x * x - y * y + z * z)
    pitch = np.arcsin(np.clip(-2.0 * (x * z - w * y) / n2, -1.0, 1.0))
    yaw = np.arctan2(2.0 * (x * y + w * z), w * w + x * x - y * y - z * z)
    yaw = np.where(yaw <= -math.pi, yaw + 2.0 * math.pi, yaw)
    return np.stack([roll, pitch, yaw], axis=1)
