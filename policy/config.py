"""Frozen configs of the escape maneuver, built from ``params/policy.yaml``.

`PolicyConfig` is the ``policy`` section of ``policy_node`` (spec, task, reward, terminations,
hover check, env); `TrainingConfig` and `EvaluationConfig` are the ``training`` and
``evaluation`` sections of ``policy_training`` (read by the offline tools only). Three numbers
are injected from their own files so each is written once: the hover altitude (stack.yaml
``controller.reference.sequencer.hover_altitude``) and the gyro full scale (stack.yaml
``marg.gyro_range``). Completion, success and settling thresholds (and the wingbeat frequency)
are `flapping_flight.escape.EscapeConfig` (analysis.yaml ``escape``), shared with the flight
analysis. `load_config` returns them all, with `overrides` (dotted keys) applied first.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import os
from typing import Any, Mapping

from flapping_flight.config import build, ConfigError, flatten, load_params, resolve, spec
from flapping_flight.config import unflatten
from flapping_flight.escape import EscapeConfig, load_escape_config

PathLike = str | os.PathLike
Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]

SCHEMA_VERSION = 1
POLICY_FILE = 'policy'
STACK_FILE = 'stack'
VEHICLE_FILE = 'vehicle'
ANALYSIS_FILE = 'analysis'
NODE = 'policy_node'
TRAINING_SECTION = 'policy_training'
#: Parameter files whose bytes the weights' params hash covers: the plant, the flight stack and
#: the task thresholds the actor was trained against. policy.yaml itself is recorded, not checked:
#: its observation/action spec is compared entry by entry, and its training, evaluation and node
#: settings do not change what a trained actor does.
PARAM_FILES = ('vehicle', 'sim', 'stack', 'analysis')
RECORDED_FILES = PARAM_FILES + ('policy',)


@dataclass(frozen=True, slots=True)
class ActionConfig:
    """Scaling of the policy action a in [-1, 1]^4 to the residual (MODEL.md 9.2)."""

    residual_lower: Vec4 = spec('V, V, V, -', 'residual at a = -1')
    residual_upper: Vec4 = spec('V, V, V, -', 'residual at a = +1')
    scaling: str = spec('', 'affine (Flappy) or zero_centered (a = 0 is no residual)',
                        choices=('affine', 'zero_centered'))


@dataclass(frozen=True, slots=True)
class ObservationConfig:
    """Declared bounds of the observation (values are clipped into them)."""

    position_bound: float = spec('m', 'per-axis bound of fused p - p_T', lo=1e-3)
    velocity_bound: float = spec('m/s', 'per-axis bound of the fused velocity', lo=1e-3)
    rate_bound: float = spec('rad/s', 'per-axis bound of the rates (stack.yaml gyro_range)',
                             lo=1e-3)
    position_scale: float = spec('m', 'the policy sees position / this', lo=1e-6)
    velocity_scale: float = spec('m/s', 'the policy sees velocity / this', lo=1e-6)
    rate_scale: float = spec('rad/s', 'the policy sees rates / this', lo=1e-6)


@dataclass(frozen=True, slots=True)
class TaskConfig:
    """The escape: target, trigger, episode and latch (thresholds: analysis.yaml escape)."""

    target_offset: Vec3 = spec('m', 'p_T - p0')
    target_heading: float = spec('rad', 'psi_T')
    setpoint: str = spec('', 'jump (reference at rest at p_T) or transit (set_setpoint only)',
                         choices=('jump', 'transit'))
    episode_length: float = spec('s', 'training episode after the trigger', lo=0.01)
    latch: str = spec('', 'state the residual latch judges', choices=('true_state', 'estimate'))
    hover_altitude: float = spec('m', 'h of p0 = (0, 0, h) (stack.yaml, injected)', lo=0.0)


@dataclass(frozen=True, slots=True)
class HoverConfig:
    """The converged-hover check before the trigger (on the fused estimate)."""

    ground_time: float = spec('s', 'on the floor before the takeoff', lo=0.0)
    window: float = spec('s', 'the tolerances hold this long', lo=0.0)
    position_tolerance: float = spec('m', '3-D distance to p0', lo=0.0)
    speed_tolerance: float = spec('m/s', 'fused speed', lo=0.0)
    tilt_tolerance: float = spec('rad', 'angle of body z to world z', lo=0.0, hi=math.pi)
    heading_tolerance: float = spec('rad', 'heading error to the hover heading', lo=0.0,
                                    hi=math.pi)
    timeout: float = spec('s', 'after the takeoff; later is a rejected vehicle', lo=0.0)


@dataclass(frozen=True, slots=True)
class RewardConfig:
    """The paper's reward with the MODEL.md 9.5 weights (paper frame)."""

    action: float = spec('1/unit^2', 'weight of sum a^2', lo=0.0)
    action_rate: float = spec('1/unit^2', 'weight of sum (a - a_prev)^2', lo=0.0)
    position: float = spec('1/m', 'weight of |p_T - p|', lo=0.0)
    attitude: float = spec('1/rad', 'weight of |(roll, pitch, yaw - psi_T)|', lo=0.0)
    velocity: float = spec('s/m', 'weight of |v|', lo=0.0)
    rate: float = spec('s/rad', 'weight of |omega_B|', lo=0.0)
    cost_scale: float = spec('-', 'factor on the summed cost', lo=0.0)
    epsilon: float = spec('-', 'in 1 / (cost^2 + epsilon)', lo=1e-12)
    heading: float = spec('-', 'weight of i_B . h_T', lo=0.0)
    upright: float = spec('-', 'weight of min(0, R33)', lo=0.0)
    translation: float = spec('1/m', 'weight of min(0, margin - s)', lo=0.0)
    translation_margin: float = spec('m', 'distance to go that is not penalised', lo=0.0)


@dataclass(frozen=True, slots=True)
class TerminationConfig:
    """Early ends of a training episode (MODEL.md 9.6 mirrored), plus contact."""

    overshoot: float = spec('m', 'past x_T along the escape', lo=0.0)
    backward: float = spec('m', 'distance to go beyond which the run ends', lo=0.0)
    lateral: float = spec('m', '|y - y_T| limit', lo=0.0)
    vertical: float = spec('m', '|z - z_T| limit', lo=0.0)
    heading_deadline: float = spec('s', 'after it, i_B . h_T < 0 ends the run', lo=0.0)
    translation_deadline: float = spec('s', 'after it, too far to go ends the run', lo=0.0)
    translation_remaining: float = spec('m', 'distance to go allowed after the deadline', lo=0.0)
    deadlines: bool = spec('', 'apply the heading and translation deadlines in training')
    heuristics_in_evaluation: bool = spec('', 'apply the box and deadline ends in evaluation')


@dataclass(frozen=True, slots=True)
class EnvConfig:
    """Plant switches and the converged-hover cache of the training env."""

    randomize: bool = spec('', 'dynamics randomization per vehicle')
    sensor_noise: bool = spec('', 'sensor noise and biases')
    vehicles: int = spec('', 'randomized vehicles in the training pool', lo=1)
    snapshots: int = spec('', 'hover states kept per vehicle', lo=1)
    snapshot_spacing: float = spec('s', 'sim time between kept states', lo=0.0)


@dataclass(frozen=True, slots=True)
class PolicyConfig:
    """The ``policy`` section of policy.yaml."""

    schema_version: int = spec('', 'policy.yaml policy schema', lo=1)
    action: ActionConfig = spec()
    observation: ObservationConfig = spec()
    task: TaskConfig = spec()
    hover: HoverConfig = spec()
    reward: RewardConfig = spec()
    termination: TerminationConfig = spec()
    env: EnvConfig = spec()


@dataclass(frozen=True, slots=True)
class ImitationConfig:
    """DAgger on the gated ARC teacher (``training.imitation``; `policy.imitation`)."""

    teacher_pole: float = spec('1/s', "triple pole of the teacher's x and y jerk gains", lo=0.1)
    teacher_gate: float = spec('rad', 'heading error above which the teacher stands off',
                               lo=0.0, hi=math.pi)
    teacher_standoff: float = spec('m', 'how far short of p_T the gated reference stands',
                                   lo=0.0)
    betas: tuple[float, ...] = spec('-', 'per round: probability of acting with the teacher',
                                    lo=0.0, hi=1.0)
    fit_epochs: int = spec('', 'passes over all labels after each round', lo=1)
    batch_size: int = spec('', 'minibatch of the fit', lo=1)
    learning_rate: float = spec('-', 'Adam', lo=0.0)


@dataclass(frozen=True, slots=True)
class TrainingConfig:
    """DDPG training (``training`` of policy_training)."""

    schema_version: int = spec('', 'training schema', lo=1)
    algorithm: str = spec('', 'ddpg (the paper), td3 or dagger (imitation)',
                          choices=('ddpg', 'td3', 'dagger'))
    td3_policy_delay: int = spec('', 'critic updates per actor update (td3)', lo=1)
    td3_target_noise: float = spec('-', 'target policy smoothing std (td3)', lo=0.0)
    td3_noise_clip: float = spec('-', 'target policy smoothing clip (td3)', lo=0.0)
    seed: int = spec('', 'seed of networks, noise, pool and episode draws', lo=0)
    episodes: int = spec('', 'training episodes', lo=1)
    max_timesteps: int = spec('', 'cap on env steps', lo=1)
    epoch_steps: int = spec('', 'samples per epoch (log, checkpoint, evaluation)', lo=1)
    reward_scale: float = spec('-', 'factor on the reward the learner sees', lo=0.0)
    reward_transform: str = spec('', 'linear or symlog before the scale',
                                 choices=('linear', 'symlog'))
    actor_layers: tuple[int, ...] = spec('', 'hidden widths of the actor (tanh)')
    critic_layers: tuple[int, ...] = spec('', 'hidden widths of the critic (tanh)')
    final_layer_init: float = spec('-', 'U(+-) init of the output layers', lo=0.0)
    gamma: float = spec('-', 'discount', lo=0.0, hi=1.0)
    tau: float = spec('-', 'soft target update per gradient step', lo=0.0, hi=1.0)
    batch_size: int = spec('', 'minibatch', lo=1)
    buffer_size: int = spec('', 'replay capacity (capped at max_timesteps)', lo=1)
    actor_learning_rate: float = spec('-', 'Adam', lo=0.0)
    critic_learning_rate: float = spec('-', 'Adam', lo=0.0)
    critic_l2: float = spec('-', 'critic weight decay', lo=0.0)
    actor_action_l2: float = spec('-', 'penalty on sum pi(s)^2 in the actor loss', lo=0.0)
    latch_reward: float = spec('-', 'learner reward times the latch quality, paid at the '
                               'completion latch (0: the paper)')
    learning_starts: int = spec('', 'samples before the first update', lo=0)
    warmup: str = spec('', 'actions before learning_starts: random or policy (+ noise)',
                       choices=('random', 'policy'))
    train_every: int = spec('', 'env steps between update rounds', lo=1)
    gradient_steps: int = spec('', 'gradient steps per round', lo=1)
    ou_sigma: float = spec('-', 'Ornstein-Uhlenbeck exploration sigma', lo=0.0)
    ou_theta: float = spec('-', 'Ornstein-Uhlenbeck theta', lo=0.0)
    ou_dt: float = spec('-', 'Ornstein-Uhlenbeck dt', lo=1e-9)
    timeout_bootstrap: bool = spec('', 'bootstrap the value at a timeout')
    eval_episodes: int = spec('', 'deterministic evaluation episodes', lo=0)
    eval_every: int = spec('', 'epochs between evaluations', lo=1)
    eval_seed: int = spec('', 'seed of the per-epoch evaluation vehicles', lo=0)
    select: str = spec('', 'which actor is shipped', choices=('last', 'best'))
    imitation: ImitationConfig = spec()


@dataclass(frozen=True, slots=True)
class OracleConfig:
    """The open-loop residual plan search (``evaluation.oracle``; `policy.oracle`)."""

    blocks: int = spec('', 'plan length in blocks (the residual is zero after them)', lo=1)
    block_ticks: int = spec('', 'control ticks per block (the residual is constant in one)',
                            lo=1)
    population: int = spec('', 'plans sampled per iteration', lo=2)
    elites: int = spec('', 'best plans of an iteration that set the next distribution', lo=1)
    iterations: int = spec('', 'search iterations', lo=0)
    init_std: float = spec('-', 'initial sampling std per action entry (a in [-1, 1])', lo=0.0)
    min_std: float = spec('-', 'floor of the sampling std', lo=0.0)
    smoothing: float = spec('-', 'weight of the elites in the new mean and std (1: no memory)',
                            lo=0.0, hi=1.0)
    seed: int = spec('', 'seed of the sampling (plus the vehicle index)', lo=0)


@dataclass(frozen=True, slots=True)
class EvaluationConfig:
    """Evaluation defaults (``evaluation`` of policy_training)."""

    schema_version: int = spec('', 'evaluation schema', lo=1)
    weights: str = spec('', "run id in policy/weights ('' = the newest)")
    episodes: int = spec('', 'episodes', lo=1)
    seed: int = spec('', 'seed of the evaluation vehicles', lo=0)
    plot_episodes: int = spec('', 'trajectories drawn per controller', lo=0)
    oracle: OracleConfig = spec()


@dataclass(frozen=True, slots=True)
class Config:
    """Everything policy.yaml holds."""

    policy: PolicyConfig
    training: TrainingConfig
    evaluation: EvaluationConfig
    escape: EscapeConfig


def _lookup(params: Mapping[str, Any], dotted: str, source: str) -> Any:
    node: Any = params
    for part in dotted.split('.'):
        if not isinstance(node, Mapping) or part not in node:
            raise ConfigError(source, dotted, 'missing')
        node = node[part]
    if isinstance(node, bool) or not isinstance(node, (int, float)):
        raise ConfigError(source, dotted, f'expected a number, got {node!r}')
    return float(node)


def _section(params: Mapping[str, Any], key: str, source: str) -> dict[str, Any]:
    value = params.get(key)
    if not isinstance(value, Mapping):
        raise ConfigError(source, key, 'missing or not a mapping')
    return dict(value)


def _apply(section: dict[str, Any], prefix: str, overrides: Mapping[str, Any]) -> dict:
    flat = flatten(section)
    for key, value in overrides.items():
        if key.startswith(prefix + '.'):
            flat[key[len(prefix) + 1:]] = value
    return unflatten(flat)


def _check_overrides(overrides: Mapping[str, Any], source: str) -> None:
    for key in overrides:
        if key.split('.')[0] not in ('policy', 'training', 'evaluation'):
            raise ConfigError(source, key, 'an override key starts with policy., training. or '
                                           'evaluation.')


def policy_config_from(section: Mapping[str, Any], hover_altitude: float, rate_bound: float,
                       source: str = NODE) -> PolicyConfig:
    """Build a `PolicyConfig` from the ``policy`` mapping plus the two injected numbers."""
    data = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in section.items()}
    for key, extra in (('task', {'hover_altitude': hover_altitude}),
                       ('observation', {'rate_bound': rate_bound})):
        sub = data.get(key)
        if not isinstance(sub, dict):
            raise ConfigError(source, f'policy.{key}', 'missing or not a mapping')
        for name in extra:
            if name in sub:
                raise ConfigError(source, f'policy.{key}.{name}',
                                  'must not be set here: it is read from its own parameter file')
        sub.update(extra)
    cfg = build(PolicyConfig, data, source, 'policy.')
    if cfg.schema_version != SCHEMA_VERSION:
        raise ConfigError(source, 'policy.schema_version',
                          f'expected {SCHEMA_VERSION}, got {cfg.schema_version}')
    a = cfg.action
    for i, (lo, hi) in enumerate(zip(a.residual_lower, a.residual_upper)):
        if not lo < hi:
            raise ConfigError(source, 'policy.action.residual_lower',
                              f'channel {i}: lower {lo} >= upper {hi}')
        if a.scaling == 'zero_centered' and not lo < 0.0 < hi:
            raise ConfigError(source, 'policy.action.scaling',
                              f'zero_centered needs lower < 0 < upper (channel {i})')
    return cfg


def load_config(name: PathLike = POLICY_FILE, stack: PathLike = STACK_FILE,
                vehicle: PathLike = VEHICLE_FILE, analysis: PathLike = ANALYSIS_FILE,
                overrides: Mapping[str, Any] | None = None) -> Config:
    """Read policy.yaml (plus the injected numbers) and apply `overrides`.

    Parameters
    ----------
    name, stack, vehicle, analysis
        Parameter files (paths or names in the params folder).
    overrides
        Dotted keys such as ``training.gamma`` or ``policy.task.setpoint`` with new values.

    Raises
    ------
    ConfigError
        On a missing, unknown, mistyped or out-of-range key (named with its file).

    """
    overrides = dict(overrides or {})
    path = resolve(name)
    source = str(path)
    _check_overrides(overrides, source)
    node = load_params(path, NODE)
    offline = load_params(path, TRAINING_SECTION)
    stack_path = resolve(stack)
    stack_params = load_params(stack_path)
    h = _lookup(stack_params, 'controller.reference.sequencer.hover_altitude', str(stack_path))
    gyro = _lookup(stack_params, 'marg.gyro_range', str(stack_path))
    policy = policy_config_from(_apply(_section(node, 'policy', source), 'policy', overrides),
                                h, gyro, source)
    training = build(TrainingConfig, _apply(_section(offline, 'training', source), 'training',
                                            overrides), source, 'training.')
    evaluation = build(EvaluationConfig, _apply(_section(offline, 'evaluation', source),
                                                'evaluation', overrides), source, 'evaluation.')
    for key, cfg in (('training', training), ('evaluation', evaluation)):
        if cfg.schema_version != SCHEMA_VERSION:
            raise ConfigError(source, f'{key}.schema_version',
                              f'expected {SCHEMA_VERSION}, got {cfg.schema_version}')
    if evaluation.oracle.elites > evaluation.oracle.population - 1:
        raise ConfigError(source, 'evaluation.oracle.elites',
                          f'expected fewer than the population ({evaluation.oracle.population}) '
                          f'minus one, got {evaluation.oracle.elites}')
    if not all(w >= 1 for w in training.actor_layers + training.critic_layers):
        raise ConfigError(source, 'training.actor_layers', 'layer widths must be >= 1')
    return Config(policy=policy, training=training, evaluation=evaluation,
                  escape=load_escape_config(analysis, vehicle))
