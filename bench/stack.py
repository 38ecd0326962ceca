"""Benchmark of the flight stack: fusion + controller per 2 ms tick, and the ROS-free closed loop.

A hover is flown in `sim_node.lockstep.ClosedLoop` (noise, latency and randomization on); each
tick's `FlightStack.step` (MARG fusion, position fusion, supervisor and ARC, on that tick's
samples) is timed on its own, in thread CPU time (what the work costs; immune to preemption on a
shared machine) and in wall time. Prints ``stack_us_per_tick: median X p99 Y`` (CPU time;
target: p99 under 200 us), ``stack_wall_us_per_tick: ...`` and, last, ``closed_loop_rtf: Z``
(simulated seconds per wall second of the whole loop, plant included; target >= 3).
"""

import time

from flapping_flight.stack import FlightStack, load_stack_config
import numpy as np
from sim_node.lockstep import ClosedLoop
from sim_node.plant import load_plant_config

GROUND_SECONDS = 0.5
FLIGHT_SECONDS = 8.0


def main() -> None:
    loop = ClosedLoop(load_plant_config(), load_stack_config(), seed=1, record=False)
    loop.run(GROUND_SECONDS)
    ok, message = loop.supervisor.takeoff(loop.t)
    if not ok:
        raise SystemExit(f'bench/stack.py: takeoff refused: {message}')
    samples: list[tuple[float, float]] = []
    original = FlightStack.step

    def timed(self, *args, **kwargs):
        c0, w0 = time.thread_time(), time.perf_counter()
        out = original(self, *args, **kwargs)
        samples.append((time.thread_time() - c0, time.perf_counter() - w0))
        return out

    ticks = int(round(FLIGHT_SECONDS / loop.period))
    FlightStack.step = timed
    try:
        for _ in range(ticks):
            loop.step()
    finally:
        FlightStack.step = original
    cpu, wall_us = (np.array(samples) * 1e6).T
    # Closed loop, untimed stack: the real-time factor of plant + sensors + stack.
    loop.reset(seed=2)
    loop.run(GROUND_SECONDS)
    loop.supervisor.takeoff(loop.t)
    t0 = time.perf_counter()
    loop.run(FLIGHT_SECONDS)
    wall = time.perf_counter() - t0
    print(f'ticks: {cpu.size}  mode at end: {loop.supervisor.mode.name}')
    for name, us in (('stack_wall_us_per_tick', wall_us), ('stack_us_per_tick', cpu)):
        print(f'{name}: median {np.median(us):.1f} p99 {np.percentile(us, 99):.1f}'
              f' max {us.max():.1f}')
    print(f'closed_loop_rtf: {FLIGHT_SECONDS / wall:.2f}')


if __name__ == '__main__':
    main()
