"""The ROS-free closed loop: plant + sensors + flight stack, in the node graph's lockstep schedule.

One `ClosedLoop.step` is one 2 ms tick. The schedule is exactly the sim node's (see
`sim_node.nodes.sim_node`): the stack processes the samples of tick k (its estimate and command
are stamped at the tick's end t_(k+1)), and with ``pipeline`` that command drives the plant during
tick k+2 (ticks 0 and 1 run motors-off), as a pipelined lockstep graph and a real onboard loop
do. A policy residual computed from the estimate of tick k is used by the controller at tick
k+1, as in the graph. Same seed, same results; tests, the `fly` command and the training
environment all run this.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

from flapping_flight.control import Residual
from flapping_flight.datatypes import ImuSample, MagSample, MocapSample, SensorBatch
from flapping_flight.stack import FlightStack, StackConfig, StackOutput, stamp_seconds
import numpy as np

from .plant import Plant, PlantConfig, TickResult

#: (t, estimate) -> residual values (4,) or None, called after each tick's stack step.
ResidualSource = Callable[[float, StackOutput], Sequence[float] | None]


def quantize_batch(batch: SensorBatch) -> SensorBatch:
    """Return the batch with every time on the ROS-stamp nanosecond grid."""
    return SensorBatch(
        imu=[ImuSample(stamp_seconds(s.t), s.gyro, s.accel) for s in batch.imu],
        mag=[MagSample(stamp_seconds(s.t), s.field) for s in batch.mag],
        mocap=[MocapSample(stamp_seconds(s.t_capture), stamp_seconds(s.t_arrival), s.position,
                           s.quat) for s in batch.mocap])


@dataclass
class FlightLog:
    """Per-tick records of a closed-loop run (arrays built by `arrays`)."""

    t: list[float] = field(default_factory=list)
    true_position: list[np.ndarray] = field(default_factory=list)
    true_quat: list[np.ndarray] = field(default_factory=list)
    true_velocity: list[np.ndarray] = field(default_factory=list)
    true_omega: list[np.ndarray] = field(default_factory=list)
    est_position: list[np.ndarray] = field(default_factory=list)
    est_velocity: list[np.ndarray] = field(default_factory=list)
    est_quat: list[np.ndarray] = field(default_factory=list)
    command: list[np.ndarray] = field(default_factory=list)
    telemetry: list[tuple[float, ...]] = field(default_factory=list)
    contact: list[bool] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """Return every record as a numpy array (first axis: tick)."""
        return {name: np.asarray(getattr(self, name)) for name in self.__dataclass_fields__}


class ClosedLoop:
    """Plant and flight stack in lockstep.

    Parameters
    ----------
    plant_cfg, stack_cfg
        Configurations (`sim_node.plant.load_plant_config`, `flapping_flight.stack.
        load_stack_config`).
    seed
        Seed of the plant (randomized vehicle, sensor biases and noise).
    randomize, sensor_noise, actuation_noise
        Plant switches (None: the config's).
    pipeline
        The sim node's ``node.pipeline``: commands act two ticks after their data's tick.
    record
        Keep a `FlightLog`.

    """

    def __init__(self, plant_cfg: PlantConfig, stack_cfg: StackConfig, seed: int = 0,
                 randomize: bool | None = None, sensor_noise: bool = True,
                 actuation_noise: bool | None = None, pipeline: bool = True,
                 record: bool = True) -> None:
        self.plant = Plant(plant_cfg, seed=seed, randomize=randomize, sensor_noise=sensor_noise,
                           actuation_noise=actuation_noise)
        self.stack_cfg = stack_cfg
        self.pipeline = pipeline
        self.record = record
        self.period = plant_cfg.sim.control_period
        self.residual_source: ResidualSource | None = None
        self.reset(seed)

    def reset(self, seed: int | None = None, **initial) -> None:
        """Reset plant (keyword arguments go to `Plant.reset`) and a fresh stack."""
        self.state = self.plant.reset(seed=seed, **initial)
        self.stack = FlightStack(self.stack_cfg)
        self.tick = 0
        depth = 2 if self.pipeline else 1
        self._commands: deque[np.ndarray] = deque(np.zeros(4) for _ in range(depth))
        self._residual: Residual | None = None
        self.last: StackOutput | None = None
        self.result: TickResult | None = None
        self.log = FlightLog()

    @property
    def t(self) -> float:
        """Time at the end of the last tick [s, stamp grid]."""
        return stamp_seconds(self.tick * self.period)

    @property
    def supervisor(self):
        """Return the stack's mode logic, which takes takeoff, land and setpoint requests."""
        return self.stack.supervisor

    def step(self) -> StackOutput:
        """Run one tick: plant under the scheduled command, then the stack on its samples."""
        cmd = self._commands.popleft()
        self.result = self.plant.step(cmd)
        self.tick += 1
        t = self.t
        batch = quantize_batch(self.result.sensors)
        out = self.stack.step(t, batch.imu, batch.mag, batch.mocap, self._residual)
        self._commands.append(np.asarray(out.command, dtype=float))
        self._residual = None
        if self.residual_source is not None:
            values = self.residual_source(t, out)
            if values is not None:
                self._residual = Residual(t, tuple(float(v) for v in values))
        self.state = self.result.state
        self.last = out
        if self.record:
            self._log(t, out)
        return out

    def set_residual(self, values: Sequence[float] | None, t: float | None = None) -> None:
        """Give the controller's next tick this residual, stamped t (default: now).

        The path `residual_source` takes, for a caller that computes the residual between
        ticks from the last estimate (the training environment): used by the next `step` only.
        """
        self._residual = None if values is None else Residual(
            self.t if t is None else t, tuple(float(v) for v in values))

    def _log(self, t: float, out: StackOutput) -> None:
        log, s = self.log, self.state
        log.t.append(t)
        log.true_position.append(s.position)
        log.true_quat.append(s.quat)
        log.true_velocity.append(s.velocity)
        log.true_omega.append(s.omega)
        log.est_position.append(np.asarray(out.position.position))
        log.est_velocity.append(np.asarray(out.position.velocity))
        log.est_quat.append(np.asarray(out.attitude.quat))
        log.command.append(self.result.command)
        log.telemetry.append(out.telemetry)
        log.contact.append(s.contact)

    def run(self, duration: float, until: Callable[['ClosedLoop'], bool] | None = None) -> None:
        """Step for `duration` seconds of sim time (or until `until(self)` is true)."""
        end = self.tick + int(round(duration / self.period))
        while self.tick < end:
            self.step()
            if until is not None and until(self):
                return


def closed_loop_config(plant_cfg: PlantConfig, *, randomize: bool | None = None,
                       mocap_dropout: float | None = None) -> PlantConfig:
    """Return a copy of `plant_cfg` with a few common overrides applied."""
    cfg = plant_cfg
    if randomize is not None:
        cfg = replace(cfg, randomization=replace(cfg.randomization, enabled=randomize))
    if mocap_dropout is not None:
        mocap = replace(cfg.sensors.mocap, dropout_probability=mocap_dropout)
        cfg = replace(cfg, sensors=replace(cfg.sensors, mocap=mocap))
    return cfg
