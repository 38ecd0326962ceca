"""The onboard flight stack as one pure object: MARG fusion -> position fusion -> controller.

`FlightStack.step` runs one 500 Hz tick in the order the node graph runs it, and each of its
three parts is also callable alone (`attitude_step`, `position_step`, `control_step`): the
``marg_fusion_node``, ``position_fusion_node`` and ``controller_node`` shells call exactly these,
so the ROS graph, the ROS-free lockstep loop (`sim_node.lockstep`) and the training environment
compute the same numbers from the same inputs.

What passes between the parts is what the topics carry: ``imu/data`` holds the fused attitude
(`AttitudeEstimate.quat`), the bias-corrected rates and the tick's mean specific force
(`tick_imu_sample`); ``odom`` holds the fused position, velocity and attitude, with health
flags encoded as in `flapping_flight.nodes.convert`. Times are seconds on the nanosecond grid
of ROS stamps (`stamp_seconds`), so a value survives the trip through a message unchanged.
ROS-free: imports neither rclpy nor torch.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import os
from typing import Sequence

from flapping_flight.control import (ControllerParams, Estimate, load_controller_params,
                                     Residual, Supervisor)
from flapping_flight.datatypes import ImuSample, MagSample, MocapSample
from flapping_flight.estimation import (AttitudeEstimate, load_marg_config,
                                        load_position_config, MargConfig, MargFilter,
                                        PositionConfig, PositionEstimate, PositionFilter)
import numpy as np

PathLike = str | os.PathLike


def stamp_seconds(t: float) -> float:
    """Return t [s] rounded to the nanosecond grid exactly as a ROS stamp reads back."""
    ns = int(round(t * 1e9))
    return ns // 1_000_000_000 + (ns % 1_000_000_000) * 1e-9


def tick_imu_sample(t: float, attitude: AttitudeEstimate,
                    imu_samples: Sequence[ImuSample]) -> ImuSample:
    """Return what ``imu/data`` carries for a tick: fused rates and the mean specific force.

    The mean is over the tick's finite samples (the position filter range-checks it); with none,
    it is NaN and the position filter holds its last input.
    """
    n = 0
    sx = sy = sz = 0.0
    for s in imu_samples:
        ax, ay, az = float(s.accel[0]), float(s.accel[1]), float(s.accel[2])
        if math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az):
            sx += ax
            sy += ay
            sz += az
            n += 1
    mean = np.array([sx / n, sy / n, sz / n]) if n else np.full(3, np.nan)
    return ImuSample(t=t, gyro=np.asarray(attitude.omega, dtype=float), accel=mean)


@dataclass(frozen=True)
class StackConfig:
    """Configs of the three parts of the stack."""

    marg: MargConfig
    position: PositionConfig
    controller: ControllerParams


def load_stack_config(stack: PathLike | None = None, vehicle: PathLike = 'vehicle',
                      sim: PathLike = 'sim') -> StackConfig:
    """Load the stack's configs from params/ (stack.yaml plus the injected shared numbers)."""
    return StackConfig(marg=load_marg_config(stack, vehicle=vehicle, sim=sim),
                       position=load_position_config(stack, sim=sim),
                       controller=load_controller_params(stack or 'stack', sim=sim))


@dataclass(frozen=True, slots=True)
class StackOutput:
    """What one tick of the stack produced."""

    command: tuple[float, float, float, float]
    telemetry: tuple[float, ...]
    attitude: AttitudeEstimate
    position: PositionEstimate
    estimate: Estimate


class FlightStack:
    """MARG filter, position filter and supervisor (with its ARC), run one tick at a time."""

    def __init__(self, cfg: StackConfig) -> None:
        self.cfg = cfg
        self.marg = MargFilter(cfg.marg)
        self.position = PositionFilter(cfg.position)
        self.supervisor = Supervisor(cfg.controller)

    def attitude_step(self, t: float, imu: Sequence[ImuSample],
                      mag: Sequence[MagSample]) -> tuple[AttitudeEstimate, ImuSample]:
        """Run the MARG update for the tick ending at t; return it and the imu/data sample."""
        att = self.marg.update(t, imu, mag)
        return att, tick_imu_sample(t, att, imu)

    def position_step(self, t: float, tick_imu: ImuSample, quat: Sequence[float],
                      mocap: Sequence[MocapSample]) -> PositionEstimate:
        """Run the position update for the tick ending at t."""
        return self.position.update(t, (tick_imu,), quat, mocap)

    def control_step(self, t: float, estimate: Estimate,
                     residual: Residual | None) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Run the supervisor and controller for the tick ending at t."""
        return self.supervisor.step(t, estimate, residual)

    def step(self, t: float, imu: Sequence[ImuSample], mag: Sequence[MagSample],
             mocap: Sequence[MocapSample], residual: Residual | None = None) -> StackOutput:
        """Run the whole stack for the tick ending at t (the order the node graph runs)."""
        att, tick_imu = self.attitude_step(t, imu, mag)
        pos = self.position_step(t, tick_imu, att.quat, mocap)
        est = estimate_from(pos, att)
        command, telemetry = self.control_step(t, est, residual)
        return StackOutput(command=tuple(command), telemetry=telemetry, attitude=att,
                           position=pos, estimate=est)


def estimate_from(pos: PositionEstimate, att: AttitudeEstimate) -> Estimate:
    """Return the controller's input from the two estimators' outputs."""
    return Estimate(pos.t, pos.position, pos.velocity, att.quat, att.omega, pos.healthy,
                    att.healthy)
