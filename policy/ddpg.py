"""DDPG training of the escape policy with stable-baselines3 (the paper's algorithm).

`train` builds the env on a seeded `HoverPool`, a stable-baselines3 DDPG with the paper's
networks (actor 2x32 tanh with tanh output, critic 2x64 tanh with linear output, both output
layers initialised U(+-final_layer_init)), separate Adam rates for actor and critic, an L2 on
the critic, Ornstein-Uhlenbeck exploration on the normalised action and the reward scaled by
``reward_scale`` (everything in ``policy_training.training`` of policy.yaml), and runs it for
``episodes`` episodes. Every ``epoch_steps`` samples it evaluates the current actor on
``eval_episodes`` held-out vehicles, writes a checkpoint, the per-episode CSV and the
training-curve PNG. The result is the selected actor (``select``: last or best epoch).

Torch lives only in ``policy/`` and runs on one thread.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
import math
from pathlib import Path
import sys
import time
from typing import Any, Callable

from flapping_flight.stack import load_stack_config
import gymnasium
import numpy as np
from sim_node.plant import load_plant_config
from stable_baselines3 import DDPG, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
import torch
from torch import nn
from tqdm import tqdm

from . import obs_spec
from .config import Config, TrainingConfig
from .env import EscapeEnv
from .hover import HoverPool
from .weights import Actor, configure_torch


class ScaledReward(gymnasium.Wrapper):
    """The reward the learner sees: scale r (the paper) or scale symlog(r), plus the latch pay.

    `latch_reward` (learner units, 0 = the paper) times the env's ``latch_quality`` is added
    on the step the completion latches (`policy.task.Task.latch_quality`).
    """

    def __init__(self, env: gymnasium.Env, scale: float, transform: str = 'linear',
                 latch_reward: float = 0.0) -> None:
        super().__init__(env)
        self.scale = float(scale)
        self.symlog = transform == 'symlog'
        self.latch_reward = float(latch_reward)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        """Step the env; return its outputs with the learner's reward."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        r = self.reward(reward)
        if 'latch_quality' in info:
            r += self.latch_reward * float(info['latch_quality'])
        return obs, r, terminated, truncated, info

    def reward(self, reward: float) -> float:
        """Return the transformed, scaled reward of the env's reward."""
        r = float(reward)
        if self.symlog:
            r = math.copysign(math.log1p(abs(r)), r)
        return self.scale * r


class _EscapeLearner:
    """Separate actor/critic learning rates, critic L2, small output layers, policy warm-up."""

    def __init__(self, *args: Any, actor_lr: float, critic_lr: float, critic_l2: float,
                 final_init: float, warmup_policy: bool = False, action_l2: float = 0.0,
                 **kwargs: Any) -> None:
        self._rates = (float(actor_lr), float(critic_lr), float(critic_l2), float(final_init))
        self._warmup_policy = bool(warmup_policy)
        self._action_l2 = float(action_l2)
        super().__init__(*args, **kwargs)

    def _sample_action(self, learning_starts: int, action_noise: Any = None,
                       n_envs: int = 1) -> Any:
        """Warm up with the actor plus noise instead of uniform actions when asked."""
        return super()._sample_action(0 if self._warmup_policy else learning_starts,
                                      action_noise, n_envs)

    def _setup_model(self) -> None:
        super()._setup_model()
        actor_lr, critic_lr, l2, init = self._rates
        if init > 0.0:
            with torch.no_grad():
                layers = [_last_linear(self.actor.mu)] + [
                    _last_linear(q) for q in self.critic.q_networks]
                for layer in layers:
                    layer.weight.uniform_(-init, init)
                    layer.bias.uniform_(-init, init)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor.optimizer = torch.optim.Adam(self.actor.parameters(), lr=actor_lr)
        self.critic.optimizer = torch.optim.Adam(self.critic.parameters(), lr=critic_lr,
                                                 weight_decay=l2)
        if self._action_l2 > 0.0:
            # SB3 uses q1_forward only in the actor loss -q1(s, pi(s)): penalise there.
            q1, lam = self.critic.q1_forward, self._action_l2

            def penalised(obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
                return q1(obs, actions) - lam * (actions ** 2).sum(dim=1, keepdim=True)

            self.critic.q1_forward = penalised

    def _update_learning_rate(self, optimizers: Any) -> None:
        """Keep the two fixed learning rates (SB3 would set one schedule on both)."""


class EscapeDDPG(_EscapeLearner, DDPG):
    """DDPG (the paper's algorithm) with the escape learner's settings."""


class EscapeTD3(_EscapeLearner, TD3):
    """TD3 (twin critics, delayed actor, target smoothing) with the same settings (ours)."""


def _last_linear(seq: nn.Sequential) -> nn.Linear:
    return [m for m in seq if isinstance(m, nn.Linear)][-1]


def build_model(env: gymnasium.Env, tc: TrainingConfig,
                total_steps: int) -> EscapeDDPG | EscapeTD3:
    """Return the DDPG (or TD3) learner for `env` configured by `tc`."""
    noise = OrnsteinUhlenbeckActionNoise(
        mean=np.zeros(obs_spec.ACTION_DIM), sigma=tc.ou_sigma * np.ones(obs_spec.ACTION_DIM),
        theta=tc.ou_theta, dt=tc.ou_dt)
    td3 = tc.algorithm == 'td3'
    policy_kwargs = {'net_arch': {'pi': list(tc.actor_layers), 'qf': list(tc.critic_layers)},
                     'activation_fn': nn.Tanh, 'n_critics': 2 if td3 else 1}
    extra: dict[str, Any] = {}
    if td3:
        extra = {'policy_delay': tc.td3_policy_delay, 'target_policy_noise': tc.td3_target_noise,
                 'target_noise_clip': tc.td3_noise_clip}
    cls = EscapeTD3 if td3 else EscapeDDPG
    return cls(
        'MlpPolicy', env, learning_rate=tc.critic_learning_rate,
        buffer_size=min(tc.buffer_size, total_steps), learning_starts=tc.learning_starts,
        batch_size=tc.batch_size, tau=tc.tau, gamma=tc.gamma,
        train_freq=(tc.train_every, 'step'), gradient_steps=tc.gradient_steps,
        action_noise=noise,
        replay_buffer_kwargs={'handle_timeout_termination': tc.timeout_bootstrap},
        policy_kwargs=policy_kwargs, seed=tc.seed, device='cpu', verbose=0,
        actor_lr=tc.actor_learning_rate, critic_lr=tc.critic_learning_rate,
        critic_l2=tc.critic_l2, final_init=tc.final_layer_init,
        warmup_policy=tc.warmup == 'policy', action_l2=tc.actor_action_l2, **extra)


def actor_of(model: EscapeDDPG | EscapeTD3, layers: tuple[int, ...]) -> Actor:
    """Return a standalone copy of the learner's actor."""
    actor = Actor(layers)
    actor.net.load_state_dict(model.actor.mu.state_dict())
    actor.eval()
    return actor


@dataclass
class EpochRecord:
    """Evaluation of the actor after one epoch."""

    epoch: int
    timesteps: int
    episodes: int
    wall: float
    success_rate: float
    completion_rate: float
    median_wingbeats: float
    mean_return: float

    @classmethod
    def of(cls, epoch: int, timesteps: int, episodes: int, wall: float,
           results: list[tuple[dict, float]]) -> EpochRecord:
        """Summarize the (metrics, return) pairs of `run_policy_episode` (none: NaN)."""
        succ = [r['success'] for r, _ in results]
        wb = [r['completion_wingbeats'] for r, _ in results
              if r['completion_wingbeats'] is not None]
        return cls(epoch=epoch, timesteps=timesteps, episodes=episodes, wall=wall,
                   success_rate=float(np.mean(succ)) if succ else math.nan,
                   completion_rate=len(wb) / len(results) if results else math.nan,
                   median_wingbeats=float(np.median(wb)) if wb else math.nan,
                   mean_return=float(np.mean([g for _, g in results])) if results else math.nan)


@dataclass
class TrainResult:
    """What `train` produced."""

    actor: Actor
    selected_epoch: int
    episodes: list[dict] = field(default_factory=list)
    epochs: list[EpochRecord] = field(default_factory=list)
    timesteps: int = 0
    wall_time: float = 0.0
    pool_rejected: int = 0
    pool_sim_time: float = 0.0


def run_policy_episode(env: EscapeEnv, act: Callable[[np.ndarray], np.ndarray] | None,
                       options: dict) -> tuple[dict, float]:
    """Run one episode (act None: the controller alone); return the metrics and raw return."""
    obs, _ = env.reset(options=options)
    zero = np.zeros(obs_spec.ACTION_DIM)
    total = 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(zero if act is None else act(obs))
        total += reward
        if terminated or truncated:
            return {**info['metrics'], 'termination': info['reason']}, total


class TrainingMonitor(BaseCallback):
    """Episode bookkeeping, progress bar, epoch evaluation, checkpoints, curve, early stop."""

    def __init__(self, config: Config, out: Path, eval_env: EscapeEnv | None,
                 progress: bool = True) -> None:
        super().__init__(verbose=0)
        self.cfg = config
        self.tc = config.training
        self.out = out
        self.eval_env = eval_env
        self.freq = config.escape.wingbeat_frequency
        self.episodes: list[dict] = []
        self.epochs: list[EpochRecord] = []
        self.actors: dict[int, dict] = {}
        self.t_start = time.perf_counter()
        self.bar = tqdm(total=self.tc.episodes, unit='ep', file=sys.stderr, disable=not progress,
                        dynamic_ncols=True, desc='train')

    def _on_step(self) -> bool:
        for done, info in zip(self.locals['dones'], self.locals['infos']):
            if not done:
                continue
            m = info.get('metrics', {})
            latch = info.get('latch_time', math.nan)
            rec = {'episode': len(self.episodes) + 1, 'timesteps': self.num_timesteps,
                   'return': float(info.get('return', math.nan)),
                   'length': float(info.get('t', math.nan)),
                   'completion_wingbeats': latch * self.freq if math.isfinite(latch) else None,
                   'termination': info.get('reason', ''),
                   'hold_max_distance': m.get('hold_max_distance')}
            self.episodes.append(rec)
            self.bar.update(1)
            recent = self.episodes[-20:]
            done_frac = np.mean([r['completion_wingbeats'] is not None for r in recent])
            self.bar.set_postfix(ret=f'{np.mean([r["return"] for r in recent]):.3g}',
                                 done=f'{done_frac:.2f}', steps=self.num_timesteps)
        if self.num_timesteps % self.tc.epoch_steps == 0:
            self._epoch()
        return len(self.episodes) < self.tc.episodes

    def _on_training_end(self) -> None:
        if not self.epochs or self.epochs[-1].timesteps != self.num_timesteps:
            self._epoch()
        self.bar.close()

    def _epoch(self) -> None:
        epoch = len(self.epochs) + 1
        actor = actor_of(self.model, self.tc.actor_layers)
        self.actors[epoch] = copy.deepcopy(actor.state_dict())
        results = []
        final = (self.num_timesteps >= self.tc.max_timesteps
                 or len(self.episodes) >= self.tc.episodes)
        if self.eval_env is not None and (epoch % self.tc.eval_every == 0 or final):
            for i in range(self.tc.eval_episodes):
                results.append(run_policy_episode(self.eval_env, actor.act, {'vehicle': i}))
        rec = EpochRecord.of(epoch, self.num_timesteps, len(self.episodes),
                             time.perf_counter() - self.t_start, results)
        self.epochs.append(rec)
        ckpt = self.out / 'checkpoints'
        ckpt.mkdir(parents=True, exist_ok=True)
        torch.save(self.actors[epoch], ckpt / f'actor_epoch{epoch:03d}.pt')
        self.model.save(ckpt / 'ddpg_latest.zip')
        write_progress(self.out, self.episodes, self.epochs)
        plot_training_curve(self.out / 'training_curve.png', self.episodes, self.epochs)
        self.bar.write(f'epoch {epoch}: {rec.timesteps} steps, {rec.episodes} episodes, eval '
                       f'success {rec.success_rate:.2f}, completed {rec.completion_rate:.2f}, '
                       f'median {rec.median_wingbeats:.1f} wingbeats, {rec.wall:.0f} s')

    def selected(self) -> tuple[int, dict]:
        """Return (epoch, actor state) per ``select``."""
        if self.tc.select == 'best' and self.epochs:
            def key(r: EpochRecord) -> tuple:
                wb = r.median_wingbeats if math.isfinite(r.median_wingbeats) else math.inf
                return (np.nan_to_num(r.success_rate), np.nan_to_num(r.completion_rate), -wb)
            best = max(self.epochs, key=key)
            return best.epoch, self.actors[best.epoch]
        last = self.epochs[-1].epoch
        return last, self.actors[last]


def write_progress(out: Path, episodes: list[dict], epochs: list[EpochRecord]) -> None:
    """Write ``episodes.csv`` and ``epochs.csv`` into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    cols = ['episode', 'timesteps', 'return', 'length', 'completion_wingbeats', 'termination',
            'hold_max_distance']
    lines = [','.join(cols)]
    for e in episodes:
        lines.append(','.join('' if e[c] is None else str(e[c]).replace(',', ';') for c in cols))
    (out / 'episodes.csv').write_text('\n'.join(lines) + '\n')
    ecols = list(EpochRecord.__dataclass_fields__)
    rows = [','.join(ecols)] + [','.join(str(getattr(r, c)) for c in ecols) for r in epochs]
    (out / 'epochs.csv').write_text('\n'.join(rows) + '\n')


def plot_training_curve(path: Path, episodes: list[dict], epochs: list[EpochRecord]) -> None:
    """Plot returns, training completion times and the epoch evaluations."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=False)
    if episodes:
        n = np.array([e['episode'] for e in episodes])
        ret = np.array([e['return'] for e in episodes])
        axes[0].plot(n, ret, '.', ms=2, alpha=0.4, label='episode')
        k = min(20, len(ret))
        axes[0].plot(n[k - 1:], np.convolve(ret, np.ones(k) / k, mode='valid'), label=f'mean {k}')
        axes[0].set_yscale('symlog')
        wb = np.array([np.nan if e['completion_wingbeats'] is None else e['completion_wingbeats']
                       for e in episodes])
        axes[1].plot(n, wb, '.', ms=3)
    axes[0].set_ylabel('return (unscaled)')
    axes[0].legend(loc='best')
    axes[1].set_ylabel('completion [wingbeats]')
    axes[1].set_xlabel('training episode')
    if epochs:
        ts = [r.timesteps for r in epochs]
        axes[2].plot(ts, [r.success_rate for r in epochs], 'o-', label='eval success rate')
        axes[2].plot(ts, [r.completion_rate for r in epochs], 's-', label='eval completed')
        ax2 = axes[2].twinx()
        ax2.plot(ts, [r.median_wingbeats for r in epochs], 'k^--', label='median wingbeats')
        ax2.set_ylabel('median completion [wingbeats]')
        ax2.legend(loc='upper right')
    axes[2].set_ylim(-0.05, 1.05)
    axes[2].set_xlabel('env steps (2 ms each)')
    axes[2].legend(loc='upper left')
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train(config: Config, out: Path, progress: bool = True, pool: HoverPool | None = None,
          eval_pool: HoverPool | None = None) -> TrainResult:
    """Train the escape policy; return the selected actor and the training record.

    Parameters
    ----------
    config
        policy.yaml (training section included).
    out
        Folder for checkpoints, CSVs and the training curve.
    progress
        Show a progress bar (stderr).
    pool, eval_pool
        Hover caches to use (default: seeded from ``training.seed`` / ``eval_seed``).

    """
    configure_torch()
    tc = config.training
    t_start = time.perf_counter()
    if pool is None:
        pool = HoverPool(config.policy, load_plant_config(), load_stack_config(), tc.seed)
    if eval_pool is None and tc.eval_episodes:
        eval_pool = HoverPool(config.policy, pool.plant_cfg, pool.stack_cfg, tc.eval_seed,
                              vehicles=tc.eval_episodes, snapshots=1)
    env = ScaledReward(EscapeEnv(config, pool), tc.reward_scale, tc.reward_transform,
                       tc.latch_reward)
    eval_env = EscapeEnv(config, eval_pool, evaluation=True) if eval_pool is not None else None
    model = build_model(env, tc, tc.max_timesteps)
    monitor = TrainingMonitor(config, out, eval_env, progress)
    model.learn(total_timesteps=tc.max_timesteps, callback=monitor, log_interval=None)
    epoch, state = monitor.selected()
    actor = Actor(tc.actor_layers)
    actor.load_state_dict(state)
    actor.eval()
    return TrainResult(actor=actor, selected_epoch=epoch, episodes=monitor.episodes,
                       epochs=monitor.epochs, timesteps=model.num_timesteps,
                       wall_time=time.perf_counter() - t_start,
                       pool_rejected=len(pool.rejected), pool_sim_time=pool.sim_time)


def small_config(config: Config, **training: Any) -> Config:
    """Return `config` with some training fields replaced (tests, quick runs)."""
    return replace(config, training=replace(config.training, **training))
