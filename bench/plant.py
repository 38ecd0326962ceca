"""Benchmark of the plant: simulated seconds per wall second, and our cost over bare MuJoCo.

Prints, last, ``plant_rtf: X`` (one simulator hovering-amplitude flapping with sensors and
randomization on, simulated s per wall s) and ``plant_overhead: Y`` (our wall time per substep
over a bare ``mj_step`` of the same compiled model, measured in the same run).
"""

import time

import mujoco

from sim_node.plant import load_plant_config, Plant

SIM_SECONDS = 4.0


def main() -> None:
    cfg = load_plant_config()
    plant = Plant(cfg, seed=0)
    plant.reset(position=(0.0, 0.0, 5.0))
    for _ in range(50):  # compile and warm up
        plant.step([9.9, 0.0, 0.0, 0.0])
    ticks = int(SIM_SECONDS / cfg.sim.control_period)
    t0 = time.perf_counter()
    for _ in range(ticks):
        plant.step([9.9, 0.0, 0.0, 0.0])
    ours = time.perf_counter() - t0
    model, data = plant.model, mujoco.MjData(plant.model)
    data.qpos[:] = plant.data.qpos
    data.qvel[:] = plant.data.qvel
    t0 = time.perf_counter()
    for _ in range(ticks):
        mujoco.mj_step(model, data, plant.n_sub)
    bare = time.perf_counter() - t0
    substeps = ticks * plant.n_sub
    print(f'ticks: {ticks}  substeps: {substeps}')
    print(f'our_us_per_substep: {ours / substeps * 1e6:.2f}')
    print(f'bare_mj_step_us: {bare / substeps * 1e6:.2f}')
    print(f'plant_us_per_tick: {ours / ticks * 1e6:.1f}')
    print(f'plant_rtf: {SIM_SECONDS / ours:.2f}')
    print(f'plant_overhead: {ours / bare:.2f}')


if __name__ == '__main__':
    main()
