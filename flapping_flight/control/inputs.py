"""Inputs of the controller: the state estimate and the policy residual.

Units SI; frames as in `flapping_flight.geometry` (W z-up; B x ventral, y left, z up;
quaternion w-first, body to world).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence


@dataclass(frozen=True, slots=True)
class Estimate:
    """The fused state the controller sees at one tick.

    position: (3,) torso CoM [m, W]. velocity: (3,) [m/s, W]. quat: (4,) attitude (w, x, y, z),
    body to world (the MARG estimate). omega: (3,) body rates [rad/s, B].
    position_healthy: the position estimator's flag (`PositionEstimate.healthy`); False once
    mocap has been lost for longer than that estimator allows (the supervisor then lands without
    position feedback after its grace time). attitude_healthy: the MARG filter's flag
    (`AttitudeEstimate.healthy`); an unhealthy attitude is treated like a non-finite one.
    Sequences may be tuples, lists or numpy arrays.
    """

    t: float
    position: Sequence[float]
    velocity: Sequence[float]
    quat: Sequence[float]
    omega: Sequence[float]
    position_healthy: bool = True
    attitude_healthy: bool = True


@dataclass(frozen=True, slots=True)
class Residual:
    """A residual command added to the controller output (the policy's action, MODEL.md 9.2).

    t: when it was computed [s] (its age is judged against the tick time); values: (4,) in
    `flapping_flight.datatypes.COMMAND_LABELS` order [V, V, V, -].
    """

    t: float
    values: Sequence[float]
