"""Benchmark of the escape policy: inference time per step and training-env throughput.

Prints, last, ``policy_infer_us: X`` (p99 over single-observation forward passes of the shipped
actor's architecture, one torch thread, `torch.inference_mode`, the way the policy node runs it)
and ``train_env_steps_per_s: Y`` (env steps per wall second of the training env with random
actions, resets from the converged-hover cache included; the cache is filled before timing and
its fill cost is printed separately).
"""

import os
import sys
import time

# This file is named like the `policy` package: drop its folder from the import path first.
sys.path[:] = [p for p in sys.path
               if os.path.abspath(p or '.') != os.path.dirname(os.path.abspath(__file__))]

INFER_CALLS = 5000
ENV_STEPS = 4000
VEHICLES = 2


def main() -> None:
    from flapping_flight.stack import load_stack_config
    import numpy as np
    from policy.config import load_config
    from policy.env import EscapeEnv
    from policy.hover import HoverPool
    from policy.weights import Actor, configure_torch
    from sim_node.plant import load_plant_config

    configure_torch()
    cfg = load_config()
    actor = Actor(cfg.training.actor_layers)
    obs = np.random.default_rng(0).uniform(-1, 1, (INFER_CALLS, 18)).astype(np.float32)
    for o in obs[:200]:
        actor.act(o)
    times = np.empty(INFER_CALLS)
    for i, o in enumerate(obs):
        t0 = time.perf_counter()
        actor.act(o)
        times[i] = time.perf_counter() - t0
    pool = HoverPool(cfg.policy, load_plant_config(), load_stack_config(), 0, vehicles=VEHICLES,
                     snapshots=2)
    t0 = time.perf_counter()
    pool.fill()
    fill = time.perf_counter() - t0
    env = EscapeEnv(cfg, pool)
    rng = np.random.default_rng(1)
    env.reset(seed=0)
    resets = 0
    t0 = time.perf_counter()
    for _ in range(ENV_STEPS):
        _, _, term, trunc, _ = env.step(rng.uniform(-0.2, 0.2, 4))
        if term or trunc:
            env.reset()
            resets += 1
    steps_s = ENV_STEPS / (time.perf_counter() - t0)
    print(f'policy_infer_us_median: {np.median(times) * 1e6:.1f}')
    print(f'hover_cache_fill_s: {fill:.1f} ({VEHICLES} vehicles, {len(pool.rejected)} rejected, '
          f'{pool.sim_time:.1f} s simulated)')
    print(f'env_resets: {resets}')
    print(f'policy_infer_us: {np.percentile(times, 99) * 1e6:.1f}')
    print(f'train_env_steps_per_s: {steps_s:.0f}')


if __name__ == '__main__':
    main()
