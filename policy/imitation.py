"""Imitation training of the escape residual (``training.algorithm: dagger``; ours).

Why: the paper's DDPG, and our TD3 recipe, settle at the controller's own pace (session 5-8
trainings: 16.5-22.5 wingbeats at 72-93 % success). What fails the hold is a completion with the
heading still 30-45 deg off (the completion condition takes 45, the hold 30): the faster the
translation, the more often it arrives before the turn. An expert that does better with the
same actuators and the same inputs exists and is simple:

`GatedArcTeacher`: a second ARC, a copy of the flying one at the trigger, with faster lateral
gains (jerk gains (3p, 3p^2, p^3): a triple pole at ``teacher_pole`` on x and y), fed the same
fused estimate and reference every tick, except that while the estimated heading is more than
``teacher_gate`` off the target its reference stands ``teacher_standoff`` short of p_T along the
escape (so the completion cannot come before the turn is most of the way done). Its residual is
its output minus the flying ARC's own output (before the residual: the ARC's adaptation never
sees the residual, so the two see the same history); it is what the policy would have to add to
fly the teacher. Measured (session 9, 100 vehicles, seed 2000): pole 6.5, standoff 0.06 m,
gate 75 deg: 98 % success, median 19.1 wingbeats (gate 90 deg: 98 %, 18.7; 110 deg: 93 %,
16.7); without the gate 70 % at 13.2 (30 vehicles); the controller alone 93 %, 17.7. Its
students lose 1-4 points of success: gate 75 deg 97 %, 19.6; 90 deg 94-95 %, 18.8-18.9.

`train_dagger`: DAgger (Ross et al. 2011). Round k flies every (vehicle, snapshot) of the
training pool once, acting at each step with the teacher's residual with probability
``betas[k]`` and the actor's otherwise, and labels every step before the completion latch with
the teacher's residual (as an action in [-1, 1], `obs_spec.unscale_action`); the actor (the
paper's 2x32 tanh) is then fitted to all labels so far by mean squared error (Adam). After each
round: the evaluation on held-out vehicles, a checkpoint, the CSVs and the training curve,
exactly as the DDPG epochs. The teacher needs the simulator's ARC, so it exists only in
training; the shipped actor sees the 18 observations alone, like any other.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path
import sys
import time

from flapping_flight.control.arc import Arc, TELEMETRY_LABELS
from flapping_flight.control.params import derive_gains
from flapping_flight.stack import load_stack_config
import numpy as np
from sim_node.lockstep import ClosedLoop
from sim_node.plant import load_plant_config
import torch
from tqdm import tqdm

from . import obs_spec
from .config import Config, ImitationConfig
from .ddpg import EpochRecord, plot_training_curve, run_policy_episode, TrainResult, write_progress
from .env import EscapeEnv
from .hover import HoverPool
from .task import Task
from .weights import Actor, configure_torch

_ARC_OUT = tuple(TELEMETRY_LABELS.index(k)
                 for k in ('arc_u_z', 'arc_delta_v', 'arc_v_0', 'arc_delta_sigma'))
_DT = TELEMETRY_LABELS.index('dt')


class GatedArcTeacher:
    """The expert residual of one episode (module docstring).

    Parameters
    ----------
    arc
        The flying ARC at the trigger (copied; the original is not touched).
    cfg
        ``training.imitation`` of policy.yaml.
    task
        The episode's task (target, heading error).

    """

    def __init__(self, arc: Arc, cfg: ImitationConfig, task: Task) -> None:
        p = cfg.teacher_pole
        gains = (3.0 * p, 3.0 * p * p, p ** 3)
        lateral = dataclasses.replace(arc.config.lateral, jerk_gains_x=gains, jerk_gains_y=gains)
        self.arc = copy.deepcopy(arc)
        self.arc.config = dataclasses.replace(arc.config, lateral=lateral)
        self.arc.gains = derive_gains(self.arc.config)
        self.task = task
        back = task.p0 - task.target
        norm = float(np.linalg.norm(back))
        self.standoff = back / norm * cfg.teacher_standoff if norm > 0.0 else np.zeros(3)
        self.gate = cfg.teacher_gate
        self.residual = np.zeros(obs_spec.ACTION_DIM)

    def update(self, loop: ClosedLoop) -> np.ndarray:
        """Run the teacher on the tick `loop` just ran; return its residual [V, V, V, -]."""
        est = loop.last.estimate
        ref = loop.supervisor.last_reference
        tel = loop.supervisor.arc.telemetry
        if ref is None:
            self.residual = np.zeros(obs_spec.ACTION_DIM)
            return self.residual
        if abs(self.task.heading_error(est.quat)) > self.gate:
            shifted = tuple(float(a + b) for a, b in zip(ref.position, self.standoff))
            ref = dataclasses.replace(ref, position=shifted)
        _, own = self.arc.step(est.t, est, ref, tel[_DT], None)
        self.residual = np.array([own[i] - tel[i] for i in _ARC_OUT])
        return self.residual


def fly_round(env: EscapeEnv, states: list, actor: Actor, beta: float, cfg: ImitationConfig,
              rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray], list[dict]]:
    """Fly one DAgger round; return the observations, their labels and per-episode records."""
    action_cfg = env.policy.action
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    episodes: list[dict] = []
    for state in states:
        obs, _ = env.reset(options={'state': state})
        teacher = GatedArcTeacher(env.state.loop.supervisor.arc, cfg, env.task)
        label = obs_spec.unscale_action(teacher.residual, action_cfg)
        total, info = 0.0, {}
        while True:
            if not env.latched:
                xs.append(obs.copy())
                ys.append(label)
            act = label if rng.random() < beta else actor.act(obs)
            obs, reward, terminated, truncated, info = env.step(act)
            total += reward
            label = obs_spec.unscale_action(teacher.update(env.state.loop), action_cfg)
            if terminated or truncated or env.latched:
                break
        latch = info.get('latch_time', env.latch_time)
        episodes.append({'return': total, 'length': float(info.get('t', math.nan)),
                         'completion_wingbeats': (latch * env.escape.wingbeat_frequency
                                                  if math.isfinite(latch) else None),
                         'termination': info.get('reason', ''), 'hold_max_distance': None})
    return xs, ys, episodes


def fit(actor: Actor, xs: list[np.ndarray], ys: list[np.ndarray], cfg: ImitationConfig,
        generator: torch.Generator) -> float:
    """Fit `actor` to the labels by mean squared error; return the last epoch's mean loss."""
    x = torch.as_tensor(np.asarray(xs, dtype=np.float32))
    y = torch.as_tensor(np.asarray(ys, dtype=np.float32))
    opt = torch.optim.Adam(actor.parameters(), lr=cfg.learning_rate)
    n = len(x)
    mean = math.nan
    actor.train()
    for _ in range(cfg.fit_epochs):
        perm = torch.randperm(n, generator=generator)
        total = 0.0
        for i in range(0, n, cfg.batch_size):
            idx = perm[i:i + cfg.batch_size]
            loss = torch.mean((actor(x[idx]) - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        mean = total / n
    actor.eval()
    return mean


def train_dagger(config: Config, out: Path, progress: bool = True,
                 pool: HoverPool | None = None,
                 eval_pool: HoverPool | None = None) -> TrainResult:
    """Train the actor by DAgger on the gated ARC teacher; return it and the training record."""
    configure_torch()
    tc = config.training
    ic = tc.imitation
    t_start = time.perf_counter()
    torch.manual_seed(tc.seed)
    generator = torch.Generator().manual_seed(tc.seed)
    rng = np.random.default_rng(tc.seed)
    if pool is None:
        pool = HoverPool(config.policy, load_plant_config(), load_stack_config(), tc.seed)
    if eval_pool is None and tc.eval_episodes:
        eval_pool = HoverPool(config.policy, pool.plant_cfg, pool.stack_cfg, tc.eval_seed,
                              vehicles=tc.eval_episodes, snapshots=1)
    env = EscapeEnv(config, pool)
    eval_env = EscapeEnv(config, eval_pool, evaluation=True) if eval_pool is not None else None
    actor = Actor(tc.actor_layers)
    actor.eval()
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    episodes: list[dict] = []
    epochs: list[EpochRecord] = []
    states_per_round = pool.vehicles * pool.snapshots
    bar = tqdm(total=len(ic.betas) * states_per_round, unit='ep', file=sys.stderr,
               disable=not progress, dynamic_ncols=True, desc='dagger')
    ckpt = out / 'checkpoints'
    ckpt.mkdir(parents=True, exist_ok=True)
    timesteps = 0
    for k, beta in enumerate(ic.betas, start=1):
        states = [pool.get(v, s) for v in range(pool.vehicles) for s in range(pool.snapshots)]
        rx, ry, eps = fly_round(env, states, actor, beta, ic, rng)
        timesteps += len(rx)
        xs += rx
        ys += ry
        for e in eps:
            episodes.append({'episode': len(episodes) + 1, 'timesteps': timesteps, **e})
        bar.update(len(eps))
        loss = fit(actor, xs, ys, ic, generator)
        results = []
        if eval_env is not None:
            results = [run_policy_episode(eval_env, actor.act, {'vehicle': i})
                       for i in range(tc.eval_episodes)]
        rec = EpochRecord.of(k, timesteps, len(episodes), time.perf_counter() - t_start,
                             results)
        epochs.append(rec)
        torch.save(copy.deepcopy(actor.state_dict()), ckpt / f'actor_epoch{k:03d}.pt')
        write_progress(out, episodes, epochs)
        plot_training_curve(out / 'training_curve.png', episodes, epochs)
        bar.write(f'round {k} (beta {beta:g}): {len(xs)} labels, fit loss {loss:.5f}, eval '
                  f'success {rec.success_rate:.2f}, median {rec.median_wingbeats:.1f} '
                  f'wingbeats, {rec.wall:.0f} s')
    bar.close()
    return TrainResult(actor=actor, selected_epoch=len(epochs), episodes=episodes,
                       epochs=epochs, timesteps=timesteps,
                       wall_time=time.perf_counter() - t_start,
                       pool_rejected=len(pool.rejected), pool_sim_time=pool.sim_time)
