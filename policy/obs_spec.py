"""The policy's observation and action vectors: order, units, frames, bounds and scaling.

Observation version ``OBS_SPEC_VERSION``: 18 float32 values, world frame W (z up, the paper's
frame: hover at p0 heading 0, target p_T heading 180 deg), all from the robot's own estimators
(what ``imu/data`` and ``odom`` carry), never ground truth:

====  =========================  ======  ==================================================
idx   name                       unit    content
====  =========================  ======  ==================================================
0-8   r11 r12 r13 r21 ... r33    -       R_WB of the fused attitude, row-major (no B1 bug)
9-11  x_rel y_rel z_rel          m       fused CoM position minus p_T
12-14 vx vy vz                   m/s     fused CoM velocity, W
15-17 p q r                      rad/s   fused bias-corrected body rates, B
====  =========================  ======  ==================================================

(MODEL.md 9.1: the paper lists rates before velocities, Flappy velocities before rates; this
spec freezes Flappy's order.) Each value is clipped to its declared bound (R entries to [-1, 1],
position, velocity and rates to the configured bounds), non-finite values become 0, and the
position, velocity and rate entries are divided by their configured scales (1 = raw SI, as
Flappy), so every observation lies in `observation_bounds`. The length never depends on a rate
setting.

Action: a in [-1, 1]^4, channels `flapping_flight.datatypes.COMMAND_LABELS` (u_z, delta_v,
v_0, delta_sigma), scaled to the residual by `scale_action` (affine, Flappy: lo + (a + 1)(hi -
lo)/2; or zero_centered: a = 0 is no residual). The controller adds the residual to its output
and clips the sum (MODEL.md 9.2). Pure numpy: no torch, no rclpy.
"""

from __future__ import annotations

from typing import Sequence

from flapping_flight.datatypes import COMMAND_LABELS
from flapping_flight.geometry import quat_to_rot
import numpy as np
import numpy.typing as npt

from .config import ActionConfig, ObservationConfig

OBS_SPEC_VERSION = 'escape-obs-1'
OBS_NAMES: tuple[str, ...] = (
    'r11', 'r12', 'r13', 'r21', 'r22', 'r23', 'r31', 'r32', 'r33',
    'x_rel', 'y_rel', 'z_rel', 'vx', 'vy', 'vz', 'p', 'q', 'r')
OBS_UNITS: tuple[str, ...] = ('-',) * 9 + ('m',) * 3 + ('m/s',) * 3 + ('rad/s',) * 3
OBS_DIM = len(OBS_NAMES)
ACTION_NAMES: tuple[str, ...] = tuple(COMMAND_LABELS)
ACTION_DIM = len(ACTION_NAMES)
ROTATION = slice(0, 9)
POSITION = slice(9, 12)
VELOCITY = slice(12, 15)
RATES = slice(15, 18)


def observation_scales(cfg: ObservationConfig) -> np.ndarray:
    """Return the (18,) divisors of the observation (1 for the rotation entries)."""
    return np.concatenate([np.ones(9), np.full(3, cfg.position_scale),
                           np.full(3, cfg.velocity_scale), np.full(3, cfg.rate_scale)])


def observation_bounds(cfg: ObservationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Return the (low, high) float32 bounds of the (scaled) observation."""
    high = np.concatenate([np.ones(9), np.full(3, cfg.position_bound),
                           np.full(3, cfg.velocity_bound), np.full(3, cfg.rate_bound)])
    high = (high / observation_scales(cfg)).astype(np.float32)
    return -high, high


def build_observation(quat: npt.ArrayLike, position: npt.ArrayLike, velocity: npt.ArrayLike,
                      rates: npt.ArrayLike, target: npt.ArrayLike,
                      cfg: ObservationConfig) -> np.ndarray:
    """Return the 18-value observation (float32) from the fused state.

    Parameters
    ----------
    quat
        (4,) fused attitude (w, x, y, z), body to world.
    position, velocity
        (3,) fused CoM position [m, W] and velocity [m/s, W].
    rates
        (3,) fused bias-corrected body rates [rad/s, B].
    target
        (3,) p_T [m, W].
    cfg
        The declared bounds.

    """
    q = np.asarray(quat, dtype=float)
    if np.all(np.isfinite(q)) and float(np.dot(q, q)) > 0.0:
        rot = quat_to_rot(q).reshape(9)
    else:
        rot = np.zeros(9)
    obs = np.concatenate([rot, np.asarray(position, dtype=float) - np.asarray(target, float),
                          np.asarray(velocity, dtype=float), np.asarray(rates, dtype=float)])
    obs = np.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0) / observation_scales(cfg)
    low, high = observation_bounds(cfg)
    return np.clip(obs.astype(np.float32), low, high)


def split_observation(obs: npt.ArrayLike, cfg: ObservationConfig) -> dict[str, np.ndarray]:
    """Return the parts of an observation in SI units: rotation, position, velocity, rates."""
    o = np.asarray(obs, dtype=float).reshape(OBS_DIM) * observation_scales(cfg)
    return {'rotation': o[ROTATION].reshape(3, 3), 'position': o[POSITION],
            'velocity': o[VELOCITY], 'rates': o[RATES]}


def scale_action(action: npt.ArrayLike, cfg: ActionConfig) -> np.ndarray:
    """Return the residual [V, V, V, -] of a policy action (clipped to [-1, 1] first)."""
    a = np.clip(np.asarray(action, dtype=float).reshape(ACTION_DIM), -1.0, 1.0)
    lo, hi = np.asarray(cfg.residual_lower), np.asarray(cfg.residual_upper)
    if cfg.scaling == 'affine':
        return lo + 0.5 * (a + 1.0) * (hi - lo)
    return np.where(a >= 0.0, a * hi, -a * lo)


def unscale_action(residual: Sequence[float], cfg: ActionConfig) -> np.ndarray:
    """Return the action whose residual this is (the inverse of `scale_action` in range)."""
    r = np.asarray(residual, dtype=float).reshape(ACTION_DIM)
    lo, hi = np.asarray(cfg.residual_lower), np.asarray(cfg.residual_upper)
    if cfg.scaling == 'affine':
        a = 2.0 * (r - lo) / (hi - lo) - 1.0
    else:
        a = np.where(r >= 0.0, r / hi, -r / lo)
    return np.clip(a, -1.0, 1.0)


def spec_dict(obs: ObservationConfig, action: ActionConfig) -> dict:
    """Return the spec as plain data (stored in the weights' metadata and compared on load)."""
    low, high = observation_bounds(obs)
    return {
        'version': OBS_SPEC_VERSION,
        'observation': list(OBS_NAMES),
        'observation_units': list(OBS_UNITS),
        'observation_high': [float(x) for x in high],
        'observation_scale': [float(x) for x in observation_scales(obs)],
        'action': list(ACTION_NAMES),
        'residual_lower': [float(x) for x in action.residual_lower],
        'residual_upper': [float(x) for x in action.residual_upper],
        'scaling': action.scaling,
    }
