"""Typed samples, states and commands shared by the plant, the flight stack and the nodes.

Units are SI; frames follow `flapping_flight.geometry` (world W z-up, body B x ventral, y left,
z up; quaternions w-first, body to world). Arrays are float64 numpy arrays of the stated shape.
Times ``t`` are seconds since the start of the run (sim time, or the robot's clock).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Order of the four wingbeat-modulation channels in every command vector (MODEL.md 3.1):
#: nominal amplitude u_z [V], differential amplitude delta_v [V], bias v_0 [V], split-cycle
#: delta_sigma [-].
COMMAND_LABELS = ('u_z', 'delta_v', 'v_0', 'delta_sigma')


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU sample.

    gyro: (3,) body rates [rad/s, B]. accel: (3,) specific force [m/s^2, B], gravity included
    (reads +g on body z at rest upright).
    """

    t: float
    gyro: FloatArray
    accel: FloatArray


@dataclass(frozen=True, slots=True)
class MagSample:
    """One magnetometer sample: field (3,) [T, B], hard-iron offset and noise included."""

    t: float
    field: FloatArray


@dataclass(frozen=True, slots=True)
class MocapSample:
    """One motion-capture pose, stamped at capture and delivered ``t_arrival - t_capture`` late.

    position: (3,) torso CoM [m, W]. quat: (4,) attitude (w, x, y, z), body to world.
    """

    t_capture: float
    t_arrival: float
    position: FloatArray
    quat: FloatArray


@dataclass(frozen=True, slots=True)
class TrueState:
    """Ground truth of the simulated vehicle at time t.

    position: (3,) torso CoM [m, W]; quat: (4,) torso attitude (w, x, y, z); velocity: (3,)
    torso CoM velocity [m/s, W]; omega: (3,) body rates [rad/s, B]; wing_angles: (4,) left
    stroke, left rotation, right stroke, right rotation [rad]; wing_rates: (4,) their rates
    [rad/s]; contact: the robot touches the ground; crashed: a contact other than the base
    resting on the floor (or an impact) happened this tick.
    """

    t: float
    position: FloatArray
    quat: FloatArray
    velocity: FloatArray
    omega: FloatArray
    wing_angles: FloatArray
    wing_rates: FloatArray
    contact: bool
    crashed: bool


@dataclass(slots=True)
class SensorBatch:
    """Sensor samples produced during one control tick, in time order per stream."""

    imu: list[ImuSample] = field(default_factory=list)
    mag: list[MagSample] = field(default_factory=list)
    mocap: list[MocapSample] = field(default_factory=list)


def command_vector(u_z: float = 0.0, delta_v: float = 0.0, v_0: float = 0.0,
                   delta_sigma: float = 0.0) -> FloatArray:
    """Return a wingbeat command (4,) in `COMMAND_LABELS` order."""
    return np.array([u_z, delta_v, v_0, delta_sigma], dtype=float)
