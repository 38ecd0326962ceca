"""Converged hover before the trigger: the check, the flight to it, and a cache of hover states.

Every escape starts from hover at p0 with the controller converged. `HoverMonitor` is the
check, on the fused estimate (what the robot itself has, so the policy node can run the same
test): the supervisor is in HOVER and, for ``hover.window`` seconds in a row, the estimate is
within ``position_tolerance`` of p0, slower than ``speed_tolerance``, tilted less than
``tilt_tolerance`` and within ``heading_tolerance`` of the hover heading.

Reaching it costs about 4-5 s of simulated flight (alignment on the floor, climb, settling).
`fly_to_hover` flies one randomized vehicle there and keeps deep copies of the whole closed
loop (plant with its MuJoCo state and sensor generators, estimators, controller) at convergence
and every ``snapshot_spacing`` seconds after while still converged. `HoverPool` caches them per
vehicle and hands out copies, so an episode restored from the cache is the episode a fresh
flight would have given (checked bit for bit by the tests). No torch.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
import math

from flapping_flight.control import Mode
from flapping_flight.geometry import quat_to_euler_floats, wrap_angle
from flapping_flight.stack import StackConfig, StackOutput
import numpy as np
import numpy.typing as npt
from sim_node.lockstep import ClosedLoop
from sim_node.plant import PlantConfig, SimulationDiverged

from .config import HoverConfig, PolicyConfig


class HoverMonitor:
    """Streaming converged-hover check on the fused estimate.

    Parameters
    ----------
    cfg
        Tolerances and window.
    p0
        (3,) hover point [m, W].
    yaw0
        Hover heading [rad].
    period
        Tick length [s] (the window is a whole number of ticks).

    """

    def __init__(self, cfg: HoverConfig, p0: npt.ArrayLike, yaw0: float, period: float) -> None:
        self.cfg = cfg
        self.p0 = np.asarray(p0, dtype=float).reshape(3)
        self.yaw0 = float(yaw0)
        self.needed = max(1, int(round(cfg.window / period)))
        self.count = 0
        self._cos_tilt = math.cos(cfg.tilt_tolerance)

    def within(self, position: npt.ArrayLike, velocity: npt.ArrayLike,
               quat: npt.ArrayLike) -> bool:
        """Return True when one fused state is within every tolerance."""
        c = self.cfg
        p = np.asarray(position, dtype=float)
        v = np.asarray(velocity, dtype=float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            return False
        w, x, y, z = (float(q) for q in quat)
        n = w * w + x * x + y * y + z * z
        if not n > 0.0:
            return False
        r33 = 1.0 - 2.0 * (x * x + y * y) / n
        yaw = quat_to_euler_floats(w, x, y, z)[2]
        return bool(float(np.linalg.norm(p - self.p0)) <= c.position_tolerance
                    and float(np.linalg.norm(v)) <= c.speed_tolerance
                    and r33 >= self._cos_tilt
                    and abs(wrap_angle(yaw - self.yaw0)) <= c.heading_tolerance)

    def update(self, hovering: bool, position: npt.ArrayLike, velocity: npt.ArrayLike,
               quat: npt.ArrayLike) -> bool:
        """Add one tick; return True when the last `window` seconds were all within."""
        if hovering and self.within(position, velocity, quat):
            self.count += 1
        else:
            self.count = 0
        return self.count >= self.needed

    def update_from(self, loop: ClosedLoop, out: StackOutput) -> bool:
        """Add the tick `out` of `loop` (mode from its supervisor)."""
        return self.update(loop.supervisor.mode == Mode.HOVER, out.position.position,
                           out.position.velocity, out.attitude.quat)


@dataclass
class HoverState:
    """A converged hover: the closed loop at that tick and where it hovers."""

    loop: ClosedLoop
    seed: int
    tick: int
    p0: np.ndarray
    yaw0: float


@dataclass
class HoverFlight:
    """What `fly_to_hover` got: the kept states, or the reason there are none."""

    seed: int
    states: list[HoverState] = field(default_factory=list)
    reason: str = ''
    converged_at: float = math.nan
    sim_time: float = 0.0


def new_loop(policy: PolicyConfig, plant_cfg: PlantConfig, stack_cfg: StackConfig,
             seed: int) -> ClosedLoop:
    """Return a closed loop on the floor for one vehicle (randomization and noise per config)."""
    env = policy.env
    return ClosedLoop(plant_cfg, stack_cfg, seed=seed, randomize=env.randomize,
                      sensor_noise=env.sensor_noise, record=False)


def fly_to_hover(policy: PolicyConfig, plant_cfg: PlantConfig, stack_cfg: StackConfig,
                 seed: int, snapshots: int = 1, spacing: float = 0.0,
                 stop_tick: int | None = None) -> HoverFlight:
    """Take off one vehicle and keep deep copies of its converged hover.

    Parameters
    ----------
    policy
        The ``policy`` config (hover check, env switches).
    plant_cfg, stack_cfg
        Plant and stack configs.
    seed
        Seed of the vehicle (randomization, sensor biases and noise).
    snapshots
        States to keep: at the first convergence, then every `spacing` seconds while converged.
    spacing
        Sim time between kept states [s].
    stop_tick
        Stop at this tick instead and keep the loop as it is there (the fresh flight the
        cache is checked against); the convergence test still runs.

    """
    hv = policy.hover
    loop = new_loop(policy, plant_cfg, stack_cfg, seed)
    flight = HoverFlight(seed=seed)
    loop.run(hv.ground_time)
    ok, msg = loop.supervisor.takeoff(loop.t)
    if not ok:
        flight.reason = f'takeoff refused: {msg}'
        return flight
    gx, gy, _gz, gyaw = loop.supervisor.sequencer.filter.goal
    p0 = np.array([gx, gy, policy.task.hover_altitude])
    monitor = HoverMonitor(hv, p0, gyaw, loop.period)
    deadline = loop.t + hv.timeout
    next_keep = -math.inf
    try:
        while loop.t < deadline - 0.5 * loop.period:
            out = loop.step()
            mode = loop.supervisor.mode
            if mode not in (Mode.TAKEOFF, Mode.HOVER):
                flight.reason = (f'mode {mode.name} before a converged hover: '
                                 f'{loop.supervisor.reason}')
                break
            converged = monitor.update_from(loop, out)
            if stop_tick is not None:
                if loop.tick >= stop_tick:
                    flight.states.append(HoverState(loop, seed, loop.tick, p0, gyaw))
                    break
                continue
            if converged and loop.t >= next_keep - 0.5 * loop.period:
                if not flight.states:
                    flight.converged_at = loop.t
                flight.states.append(HoverState(copy.deepcopy(loop), seed, loop.tick, p0, gyaw))
                next_keep = loop.t + spacing
                if len(flight.states) >= snapshots:
                    break
    except SimulationDiverged as exc:
        flight.reason = f'simulation diverged: {exc}'
    if not flight.states and not flight.reason:
        flight.reason = f'no converged hover within {hv.timeout} s of the takeoff'
    flight.sim_time = loop.t
    return flight


def vehicle_seed(base: int, index: int, attempt: int = 0) -> int:
    """Return the plant seed of vehicle `index` (attempt > 0: its replacements)."""
    return int(np.random.SeedSequence([base, index, attempt]).generate_state(1)[0])


class HoverPool:
    """Converged hover states of randomized vehicles, flown on first use and then copied.

    Parameters
    ----------
    policy
        The ``policy`` config.
    plant_cfg, stack_cfg
        Plant and stack configs.
    base_seed
        Vehicle i is seeded by `vehicle_seed(base_seed, i, attempt)`; a vehicle that does not
        reach a converged hover is replaced by its next attempt (counted in `rejected`).
    vehicles, snapshots, spacing
        Pool size, states per vehicle and their spacing [s] (default: ``policy.env``).
    max_attempts
        Replacements tried per vehicle before giving up with an error.

    """

    def __init__(self, policy: PolicyConfig, plant_cfg: PlantConfig, stack_cfg: StackConfig,
                 base_seed: int, vehicles: int | None = None, snapshots: int | None = None,
                 spacing: float | None = None, max_attempts: int = 20) -> None:
        self.policy = policy
        self.plant_cfg = plant_cfg
        self.stack_cfg = stack_cfg
        self.base_seed = int(base_seed)
        env = policy.env
        self.vehicles = env.vehicles if vehicles is None else int(vehicles)
        self.snapshots = env.snapshots if snapshots is None else int(snapshots)
        self.spacing = env.snapshot_spacing if spacing is None else float(spacing)
        self.max_attempts = max_attempts
        self._states: dict[int, list[HoverState]] = {}
        self.rejected: list[tuple[int, int, str]] = []
        self.sim_time = 0.0

    def states(self, index: int) -> list[HoverState]:
        """Return the cached states of vehicle `index` (flying it on first use)."""
        if index not in self._states:
            for attempt in range(self.max_attempts):
                seed = vehicle_seed(self.base_seed, index, attempt)
                flight = fly_to_hover(self.policy, self.plant_cfg, self.stack_cfg, seed,
                                      self.snapshots, self.spacing)
                self.sim_time += flight.sim_time
                if flight.states:
                    self._states[index] = flight.states
                    break
                self.rejected.append((index, seed, flight.reason))
            else:
                raise RuntimeError(
                    f'vehicle {index}: no converged hover in {self.max_attempts} attempts; last: '
                    f'{self.rejected[-1][2]}')
        return self._states[index]

    def get(self, index: int, snapshot: int = 0) -> HoverState:
        """Return a private deep copy of state `snapshot` of vehicle `index`."""
        states = self.states(index)
        src = states[snapshot % len(states)]
        return HoverState(copy.deepcopy(src.loop), src.seed, src.tick, src.p0.copy(), src.yaw0)

    def release(self, index: int) -> None:
        """Forget the cached states of vehicle `index` (it is flown again if asked for)."""
        self._states.pop(index, None)

    def fill(self) -> None:
        """Fly every vehicle of the pool now."""
        for i in range(self.vehicles):
            self.states(i)

    @property
    def cached(self) -> int:
        """Number of vehicles flown so far."""
        return len(self._states)
