"""The escape-maneuver gymnasium environment on the robot's own closed loop.

Same plant, sensors, fusion and controller as the node graph (`sim_node.lockstep.ClosedLoop`),
with dynamics randomization and sensor noise on (``policy.env``). One step is one 2 ms tick.

* ``reset``: a converged hover at p0 (heading 0) of a randomized vehicle, from the
  `policy.hover.HoverPool` cache (a deep copy, identical to flying it fresh), then the trigger
  at t0: the controller's setpoint becomes p_T with heading psi_T (``supervisor.set_setpoint``;
  with ``task.setpoint: jump`` the reference is put at rest at p_T, the paper's setpoint jump)
  and ``supervisor.set_maneuver(True)``. The observation is the `policy.obs_spec` vector of the
  last tick's fused estimate.
* ``step(a)``: the residual `scale_action(a)` goes to the controller's next tick, stamped with
  the estimate it was computed from, exactly one tick later as in the graph
  (`ClosedLoop.set_residual`); the tick runs; reward (`policy.task.Task.reward`) and
  terminations are judged on the true state. Once the completion condition is first met the
  residual is dropped for good (the latch, MODEL.md 9.3; the reward still sees the action).
* The episode lasts ``task.episode_length`` (truncation); evaluation episodes
  (``evaluation=True``) last ``success_deadline + success_hold`` and end early only on contact,
  a controller failsafe or a numerical divergence, so success and settling can be judged.
  The final ``info`` holds ``metrics`` (`policy.task.episode_metrics`).

No torch: the policy is whatever calls ``step``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from flapping_flight.control import Mode
from flapping_flight.escape import EscapeResult
from flapping_flight.stack import load_stack_config, StackConfig, StackOutput
import gymnasium
from gymnasium import spaces
import numpy as np
import numpy.typing as npt
from sim_node.plant import load_plant_config, PlantConfig, SimulationDiverged

from . import obs_spec
from .config import Config, load_config
from .hover import HoverPool, HoverState
from .task import episode_result, Task

DIVERGED = 'simulation diverged'


@dataclass
class EpisodeRecord:
    """True states and actions of one episode, one row per tick after the trigger (t absolute)."""

    t: list[float] = field(default_factory=list)
    position: list[np.ndarray] = field(default_factory=list)
    velocity: list[np.ndarray] = field(default_factory=list)
    quat: list[np.ndarray] = field(default_factory=list)
    omega: list[np.ndarray] = field(default_factory=list)
    contact: list[bool] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
    residual_used: list[bool] = field(default_factory=list)
    command: list[np.ndarray] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """Return every column as a numpy array."""
        return {name: np.asarray(getattr(self, name)) for name in self.__dataclass_fields__}


def trigger(state: HoverState, task: Task, setpoint: str) -> float:
    """Fire the escape on a hovering loop; return t0 [s].

    The setpoint moves to p_T with heading psi_T through ``supervisor.set_setpoint`` (which
    checks the mode); with ``setpoint == 'jump'`` the hover reference is then put at rest at p_T
    (a step of the setpoint, as in the paper) instead of the sequencer's transit-speed move.
    """
    loop = state.loop
    sup = loop.supervisor
    t0 = loop.t
    ok, msg = sup.set_setpoint(t0, task.target, task.psi_t)
    if not ok:
        raise RuntimeError(f'escape trigger refused by the supervisor: {msg}')
    if setpoint == 'jump':
        sup.sequencer.filter.reset(t0, task.target, task.psi_t)
    sup.set_maneuver(True)
    return t0


class EscapeEnv(gymnasium.Env):
    """Escape maneuver from a converged hover (issue 6).

    Parameters
    ----------
    config
        policy.yaml and the escape thresholds (default: `policy.config.load_config()`).
    pool
        Hover cache (default: a pool of ``policy.env.vehicles`` vehicles seeded `pool_seed`).
    plant_cfg, stack_cfg
        Plant and stack configs of the default pool.
    pool_seed
        Base seed of the default pool's vehicles.
    evaluation
        Run evaluation episodes (full length for success and settling, no heuristic ends
        unless ``termination.heuristics_in_evaluation``).
    residual
        Apply the policy residual (False: the controller alone; the action is ignored).

    """

    metadata = {'render_modes': []}

    def __init__(self, config: Config | None = None, pool: HoverPool | None = None,
                 plant_cfg: PlantConfig | None = None, stack_cfg: StackConfig | None = None,
                 pool_seed: int = 0, evaluation: bool = False, residual: bool = True) -> None:
        super().__init__()
        self.config = load_config() if config is None else config
        self.policy = self.config.policy
        self.escape = self.config.escape
        if pool is None:
            pool = HoverPool(self.policy, plant_cfg or load_plant_config(),
                             stack_cfg or load_stack_config(), pool_seed)
        self.pool = pool
        self.evaluation = evaluation
        self.use_residual = residual
        low, high = obs_spec.observation_bounds(self.policy.observation)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (obs_spec.ACTION_DIM,), dtype=np.float32)
        self.length = (self.escape.success_time + self.escape.hold_time if evaluation
                       else self.policy.task.episode_length)
        self.heuristics = (not evaluation) or self.policy.termination.heuristics_in_evaluation
        self.state: HoverState | None = None
        self.task: Task | None = None
        self.record = EpisodeRecord()
        self.t0 = 0.0
        self.latched = False
        self.latch_time = float('nan')
        self.reason = ''
        self._prev_action = np.zeros(obs_spec.ACTION_DIM)
        self._obs = np.zeros(obs_spec.OBS_DIM, dtype=np.float32)
        self._done = True
        self._period = 0.0

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode from a cached converged hover and fire the trigger.

        Options: ``state`` (a `HoverState` to start from, used as is), or ``vehicle`` and
        ``snapshot`` (pool indices; default: drawn from the env's generator).
        """
        super().reset(seed=seed)
        options = options or {}
        state = options.get('state')
        if state is None:
            vehicle = options.get('vehicle')
            if vehicle is None:
                vehicle = int(self.np_random.integers(self.pool.vehicles))
            snapshot = options.get('snapshot')
            if snapshot is None:
                snapshot = int(self.np_random.integers(self.pool.snapshots))
            state = self.pool.get(int(vehicle), int(snapshot))
        self._start(state)
        return self._obs.copy(), {'t0': self.t0, 'seed': state.seed, 'tick': state.tick}

    def step(self, action: npt.ArrayLike) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Apply the residual of `action` at the next tick and run it."""
        if self._done or self.state is None:
            raise RuntimeError('call reset() before step() (the episode is over)')
        loop, task = self.state.loop, self.task
        a = np.clip(np.asarray(action, dtype=float).reshape(obs_spec.ACTION_DIM), -1.0, 1.0)
        applied = self.use_residual and not self.latched
        residual = obs_spec.scale_action(a, self.policy.action) if applied else None
        loop.set_residual(residual, loop.t)
        try:
            out = loop.step()
        except SimulationDiverged as exc:
            self.reason = f'{DIVERGED}: {exc}'
            self._done = True
            info = {'t': loop.t - self.t0, 'reason': self.reason, 'completed': self.latched,
                    'metrics': self.metrics().as_dict(), 'latch_time': self.latch_time,
                    'return': float(sum(self.record.reward))}
            return self._obs.copy(), 0.0, True, False, info
        s = loop.state
        t = loop.t - self.t0
        latch_quality = None
        if not self.latched:
            if self.policy.task.latch == 'true_state':
                met = task.completed(s.position, s.velocity, s.quat)
            else:
                met = task.completed(out.position.position, out.position.velocity,
                                     out.attitude.quat)
            if met:
                self.latched = True
                self.latch_time = t
                latch_quality = task.latch_quality(s.velocity, s.quat)
        reward = task.reward(s.position, s.velocity, s.quat, s.omega, a, self._prev_action)
        self._prev_action = a
        reason = task.termination(t, s.position, s.quat, s.contact, self.heuristics,
                                  self.policy.termination.deadlines)
        mode = loop.supervisor.mode
        if not reason and mode != Mode.HOVER:
            reason = f'controller mode {mode.name}: {loop.supervisor.reason}'
        self._obs = self._observe(out)
        rec = self.record
        rec.t.append(loop.t)
        rec.position.append(s.position)
        rec.velocity.append(s.velocity)
        rec.quat.append(s.quat)
        rec.omega.append(s.omega)
        rec.contact.append(bool(s.contact))
        rec.action.append(a)
        rec.residual_used.append(applied)
        rec.command.append(loop.result.command)
        rec.reward.append(reward)
        terminated = bool(reason)
        truncated = not terminated and t >= self.length - 0.5 * self._period
        info: dict[str, Any] = {'t': t, 'reason': reason, 'completed': self.latched}
        if latch_quality is not None:
            info['latch_quality'] = latch_quality
        if terminated or truncated:
            self._done = True
            self.reason = reason
            info['metrics'] = self.metrics().as_dict()
            info['latch_time'] = self.latch_time
            info['return'] = float(sum(rec.reward))
        return self._obs.copy(), float(reward), terminated, truncated, info

    # -- helpers ------------------------------------------------------------------------------
    def _start(self, state: HoverState) -> None:
        self.state = state
        self.task = Task(self.policy, self.escape, state.p0)
        self._period = state.loop.period
        self.t0 = trigger(state, self.task, self.policy.task.setpoint)
        self.latched = False
        self.latch_time = float('nan')
        self.reason = ''
        self._prev_action = np.zeros(obs_spec.ACTION_DIM)
        self.record = EpisodeRecord()
        self._done = False
        self._obs = self._observe(state.loop.last)

    def _observe(self, out: StackOutput) -> np.ndarray:
        return obs_spec.build_observation(out.attitude.quat, out.position.position,
                                          out.position.velocity, out.attitude.omega,
                                          self.task.target, self.policy.observation)

    def metrics(self) -> EscapeResult:
        """Judge the episode so far (`policy.task.episode_result` of its record)."""
        r = self.record
        return episode_result(self.task, r.t, r.position, r.velocity, r.quat, r.contact,
                              self.t0)
