"""The shipped actor: a torch state dict plus ``meta.json``, and the loader that checks them.

A weights folder (``policy/weights/<run_id>/``) holds ``actor.pt`` (the state dict of `Actor`,
loaded with ``torch.load(weights_only=True)``) and ``meta.json``: the observation/action spec
(`policy.obs_spec.spec_dict`, with its version), the actor's layer widths, the params hash of
`policy.config.PARAM_FILES` (`flapping_flight.config.params_hash`: vehicle, sim, stack and
analysis yaml) and the hash of each of those and of policy.yaml, the
git commit, library versions, seed, the full training config, the command that made it and its
wall time. `load_actor` refuses a folder whose spec differs from the running one, and (unless
told to allow it) one trained on other parameter files, naming what differs.

Torch lives only in ``policy/``; inference uses one thread and `torch.inference_mode`.
"""

from __future__ import annotations

from dataclasses import asdict, is_dataclass
import json
import os
from pathlib import Path
import platform
import subprocess
import sys
from typing import Any

from flapping_flight.config import params_hash
import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from . import obs_spec
from .config import Config, load_config, PARAM_FILES, RECORDED_FILES

WEIGHTS_FORMAT = 'escape-actor-1'
ACTOR_FILE = 'actor.pt'
META_FILE = 'meta.json'
WEIGHTS_DIR = Path(__file__).resolve().parent / 'weights'


class WeightsError(ValueError):
    """A weights folder is missing, malformed or does not match the running configuration."""


class Actor(nn.Module):
    """The policy network: obs -> (Linear, tanh) x len(layers) -> Linear -> tanh (a in [-1, 1]).

    The module layout is stable-baselines3's TD3/DDPG actor ``mu`` (a `nn.Sequential` named
    ``net`` here), so its state dict copies over key for key.
    """

    def __init__(self, layers: tuple[int, ...] = (32, 32), obs_dim: int = obs_spec.OBS_DIM,
                 act_dim: int = obs_spec.ACTION_DIM) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        width = obs_dim
        for n in layers:
            mods += [nn.Linear(width, n), nn.Tanh()]
            width = n
        mods += [nn.Linear(width, act_dim), nn.Tanh()]
        self.net = nn.Sequential(*mods)
        self.layers = tuple(int(n) for n in layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the action for a batch of observations."""
        return self.net(obs)

    def act(self, obs: npt.ArrayLike) -> np.ndarray:
        """Return the action (4,) for one observation (18,) (no gradient, one thread)."""
        with torch.inference_mode():
            x = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, -1))
            return self.net(x).numpy()[0].astype(float)


def configure_torch() -> None:
    """Limit torch to one thread (the 2-core machine is shared; inference is one small MLP)."""
    torch.set_num_threads(1)


def _plain(value: Any) -> Any:
    if is_dataclass(value):
        return _plain(asdict(value))
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def git_state(root: Path | None = None) -> dict[str, Any]:
    """Return the git commit and whether the tree had changes ('unknown' outside git)."""
    root = root or Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(['git', 'rev-parse', 'HEAD'], cwd=root, capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(['git', 'status', '--porcelain', '--', 'policy', 'params'],
                               cwd=root, capture_output=True, text=True, timeout=10,
                               check=True).stdout.strip() != ''
    except (OSError, subprocess.SubprocessError):
        return {'commit': 'unknown', 'dirty': None}
    return {'commit': commit, 'dirty': dirty}


def library_versions() -> dict[str, str]:
    """Return the versions of the libraries a trained actor depends on."""
    import gymnasium
    import mujoco
    import stable_baselines3
    return {'python': platform.python_version(), 'torch': torch.__version__,
            'numpy': np.__version__, 'stable_baselines3': stable_baselines3.__version__,
            'gymnasium': gymnasium.__version__, 'mujoco': mujoco.__version__}


def params_fingerprint() -> dict[str, Any]:
    """Return the params hash over `PARAM_FILES` and each recorded file's own hash."""
    return {'params_hash': params_hash(*PARAM_FILES),
            'params_files': {name: params_hash(name) for name in RECORDED_FILES}}


def build_meta(config: Config, layers: tuple[int, ...], seed: int,
               extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Return the metadata of an actor trained under `config`."""
    meta = {
        'format': WEIGHTS_FORMAT,
        'obs_spec_version': obs_spec.OBS_SPEC_VERSION,
        'obs_spec': obs_spec.spec_dict(config.policy.observation, config.policy.action),
        'actor_layers': list(layers),
        **params_fingerprint(),
        'git': git_state(),
        'versions': library_versions(),
        'seed': int(seed),
        'config': {'policy': _plain(config.policy), 'training': _plain(config.training),
                   'escape': _plain(config.escape)},
        'platform': {'machine': platform.machine(), 'cpus': os.cpu_count(),
                     'argv': list(sys.argv)},
    }
    meta.update(extra or {})
    return meta


def save_actor(folder: str | os.PathLike, actor: Actor, meta: dict[str, Any]) -> Path:
    """Write ``actor.pt`` and ``meta.json`` into `folder`; return the folder."""
    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    torch.save(actor.state_dict(), path / ACTOR_FILE)
    (path / META_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + '\n')
    return path


def read_meta(folder: str | os.PathLike) -> dict[str, Any]:
    """Return the parsed ``meta.json`` of a weights folder."""
    path = Path(folder) / META_FILE
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise WeightsError(f'{path}: missing (a weights folder holds {ACTOR_FILE} and '
                           f'{META_FILE})') from None
    except json.JSONDecodeError as exc:
        raise WeightsError(f'{path}: not valid JSON: {exc}') from None
    if not isinstance(meta, dict) or meta.get('format') != WEIGHTS_FORMAT:
        found = meta.get('format') if isinstance(meta, dict) else meta
        raise WeightsError(f'{path}: format {found!r}, expected {WEIGHTS_FORMAT!r}')
    return meta


def check_meta(meta: dict[str, Any], config: Config, source: str,
               allow_params_change: bool = False) -> None:
    """Raise `WeightsError` when `meta` does not match the running spec (and params).

    Parameters
    ----------
    meta
        The weights' metadata.
    config
        The running configuration (its spec is compared).
    source
        Folder named in the error.
    allow_params_change
        Accept weights trained on other parameter files (the spec must still match).

    """
    if meta.get('obs_spec_version') != obs_spec.OBS_SPEC_VERSION:
        raise WeightsError(
            f'{source}: observation spec {meta.get("obs_spec_version")!r}, but this code '
            f'builds {obs_spec.OBS_SPEC_VERSION!r}; retrain or use matching weights')
    want = obs_spec.spec_dict(config.policy.observation, config.policy.action)
    have = meta.get('obs_spec', {})
    diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
    if diff:
        raise WeightsError(
            f'{source}: observation/action spec differs in {", ".join(diff)} '
            f'(weights {[have.get(k) for k in diff]}, running {[want.get(k) for k in diff]})')
    if allow_params_change:
        return
    now = params_fingerprint()
    if meta.get('params_hash') != now['params_hash']:
        files = meta.get('params_files', {})
        changed = [n for n in PARAM_FILES if files.get(n) != now['params_files'][n]]
        raise WeightsError(
            f'{source}: trained with params hash {meta.get("params_hash")}, running '
            f'{now["params_hash"]}; changed file(s): {", ".join(changed) or "unknown"} '
            f'(retrain, or allow the change explicitly)')


def resolve_weights(name: str | os.PathLike | None) -> Path:
    """Return a weights folder: a path, a run id in `WEIGHTS_DIR`, or ''/None for the newest."""
    if name:
        path = Path(name)
        if path.is_dir():
            return path
        candidate = WEIGHTS_DIR / str(name)
        if candidate.is_dir():
            return candidate
        raise WeightsError(f'weights {name!r}: no such folder (nor {candidate})')
    runs = sorted(p for p in WEIGHTS_DIR.glob('*') if (p / META_FILE).is_file())
    if not runs:
        raise WeightsError(f'no weights in {WEIGHTS_DIR}; train first (flapping-flight train)')
    return runs[-1]


def config_for_weights(folder: str | os.PathLike | None,
                       overrides: dict[str, Any] | None = None) -> Config:
    """Return policy.yaml with the ``policy.*`` overrides the weights were trained with.

    A run trained with ``--set policy.action.scaling=...`` (say) has that spec; flying it needs
    the same spec, so these overrides (stored in ``meta.json``) are applied first, then
    `overrides`.
    """
    meta = read_meta(resolve_weights(folder))
    trained = {k: v for k, v in (meta.get('overrides') or {}).items() if k.startswith('policy.')}
    return load_config(overrides={**trained, **(overrides or {})})


def load_actor(folder: str | os.PathLike | None, config: Config,
               allow_params_change: bool = False) -> tuple[Actor, dict[str, Any]]:
    """Load and check a weights folder; return the actor (eval mode) and its metadata.

    Raises
    ------
    WeightsError
        When the folder is missing or malformed, or its spec or params differ (see
        `check_meta`).

    """
    path = resolve_weights(folder)
    meta = read_meta(path)
    check_meta(meta, config, str(path), allow_params_change)
    layers = tuple(int(n) for n in meta.get('actor_layers', ()))
    actor = Actor(layers)
    try:
        state = torch.load(path / ACTOR_FILE, weights_only=True)
        actor.load_state_dict(state)
    except FileNotFoundError:
        raise WeightsError(f'{path / ACTOR_FILE}: missing') from None
    except (RuntimeError, KeyError, ValueError) as exc:
        raise WeightsError(f'{path / ACTOR_FILE}: does not fit an actor with layers {layers}: '
                           f'{exc}') from None
    actor.eval()
    return actor, meta
