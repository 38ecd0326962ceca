"""Real time through the graph: the simulated robot hovers 10 s paced to the wall clock.

``flapping-flight launch sim --mode realtime`` (the default graph: sim_node and the flight stack
in its one process, params/graph_sim.yaml) on its own domain. The plant runs at the wall
clock's pace and applies the newest command, so the stack must keep up on this machine: after
the takeoff the robot must hold the hover point within a wing length for 10 s of sim time,
without FAILSAFE, paced to the wall clock: its wall time is its sim time plus the time the
plant slipped, and the plant slipped no more than the hypervisor took (sim_node's /diagnostics
say how much of each second that was).
"""

import math
import os
from pathlib import Path
import time

from flapping_flight.bringup import rt_refusal
from flapping_flight.config import load_params
from flapping_flight.interfaces import DIAGNOSTICS, GROUND_TRUTH, TAKEOFF
from flapping_flight.nodes import convert
from flapping_flight.realtime import STEAL_KEY
from nodes_graph import Launch, Probe
import numpy as np
import pytest
from sim_node.plant import load_plant_config

DOMAIN = 74
START = 60.0        # s wall: graph up, estimators healthy
HOVER_WAIT = 30.0   # s wall: takeoff to HOVER
HOLD = 10.0         # s sim of hover judged
SETTLE = 1.0        # s sim after HOVER before the judged window
#: The bound of "holds the hover": a wing length (70 mm), as the mocap-dropout test's.
WING_LENGTH = load_plant_config().vehicle.aero.wing_length


def _priorities(launch_log: str) -> dict:
    """Return {process: (priority, main thread's scheduling, receive threads')} at SCHED_FIFO.

    For each process the launcher's log says it started at a SCHED_FIFO priority.
    """
    from flapping_flight.bringup import started_processes
    from flapping_flight.realtime import receive_threads, thread_names
    found = {}
    for name, pid, fifo in started_processes(launch_log):
        if fifo:
            ids = receive_threads(thread_names(Path(f'/proc/{pid}/task')))
            found[name] = (fifo, _scheduling(pid), [_scheduling(t) for t in ids])
    return found


def _rates_per_second(window: list) -> list[float]:
    """Return sim seconds per wall second over each whole sim second of (wall, sim, _) samples."""
    rates = []
    t0 = window[0][1]
    for k in range(int(window[-1][1] - t0)):
        part = [(w, t) for w, t, _ in window if t0 + k <= t <= t0 + k + 1]
        rates.append((part[-1][1] - part[0][1]) / (part[-1][0] - part[0][0]))
    return rates


def _counter(diags: list, key: str) -> float:
    """Return the growth of a sim_node counter over its /diagnostics reports."""
    values = [float(d[key]) for d in diags if key in d]
    return values[-1] - values[0] if values else math.nan


def _scheduling(tid: int) -> tuple[int, int]:
    return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority


@pytest.mark.ros
@pytest.mark.slow
def test_realtime_graph_holds_the_hover_for_ten_seconds() -> None:
    altitude = load_params('stack', node='controller_node')[
        'controller']['reference']['sequencer']['hover_altitude']
    gt: list[tuple[float, float, np.ndarray]] = []
    sim_diag: list[dict[str, str]] = []

    def on_gt(msg) -> None:
        t, p, *_ = convert.odometry_fields(msg)
        gt.append((time.monotonic(), t, p))

    def on_diag(msg) -> None:
        for s in msg.status:
            if s.name == 'sim_node':
                sim_diag.append({kv.key: kv.value for kv in s.values})

    run = Launch('sim', '--mode', 'realtime', '--domain-id', str(DOMAIN))
    probe = Probe(DOMAIN)
    probe.subscribe(GROUND_TRUTH, on_gt, depth=100)
    probe.subscribe(DIAGNOSTICS, on_diag)
    try:
        probe.wait_for(lambda: len(gt) > 100, START, 'plant running')
        end = time.monotonic() + START
        reply = probe.call(TAKEOFF)
        while not reply.success:  # the estimators align first
            assert time.monotonic() < end, reply.message
            time.sleep(0.3)
            reply = probe.call(TAKEOFF)
        line, = run.wait_for(('[controller_node]', 'mode HOVER'), timeout=HOVER_WAIT)
        priorities = _priorities(run.text())
        with probe.lock:
            t_hover = gt[-1][1]
        probe.wait_for(lambda: gt[-1][1] >= t_hover + SETTLE + HOLD, HOLD * 3, 'ten seconds')
    finally:
        probe.close()
        code, _ = run.stop()
    text = run.text()
    assert 'FAILSAFE' not in text, text
    assert code == 0, text
    window = [(w, t, p) for w, t, p in gt if t_hover + SETTLE <= t <= t_hover + SETTLE + HOLD]
    assert window[-1][1] - window[0][1] > HOLD - 0.1
    errors = [float(np.linalg.norm(p - [0.0, 0.0, altitude])) for _, _, p in window]
    assert max(errors) < WING_LENGTH, f'max {max(errors):.3f} m from the hover point'
    # Paced to the wall clock. Second by second a sim second never takes less than a wall
    # second (within 5 %: no catch-up burst). Where the plant's process stalled (the hypervisor
    # holding its vCPU) it slipped (sim time paused: `slipped` wall seconds) instead, so over
    # its reports in the window the wall time is the sim time plus the slipped time. And that
    # slipped time is the host's: at most what the hypervisor took of the plant's vCPU (at most
    # twice the machine's share of two vCPUs) and 1 % more. (A CI run at 3-14 % steal each
    # second ran 0.958 sim seconds a wall second in its median second.)
    rates = _rates_per_second(window)
    assert max(rates) < 1.05, rates
    reports = [d for d in sim_diag if window[0][1] <= float(d['sim_time']) <= window[-1][1]]
    first, last = reports[0], reports[-1]
    sim = float(last['sim_time']) - float(first['sim_time'])
    assert sim > HOLD - 2.0, [d['sim_time'] for d in reports]
    wall_at = np.interp([float(first['sim_time']), float(last['sim_time'])],
                        [t for _, t, _ in window], [w for w, _, _ in window])
    wall = float(wall_at[1] - wall_at[0])
    slipped = float(last['slipped']) - float(first['slipped'])
    steal = float(np.mean([float(d[STEAL_KEY]) for d in reports[1:]])) / 100.0
    accounts = (f'{sim:.3f} s sim + {slipped:.3f} s slipped in {wall:.3f} s wall, '
                f'{_counter(reports, "slips"):.0f} slips, steal {100.0 * steal:.2f} %')
    assert math.isclose(sim + slipped, wall, rel_tol=0.02), accounts
    assert slipped <= (2.0 * steal + 0.01) * wall, accounts
    # The nodes' processes at their SCHED_FIFO priority, their DDS receive threads one above
    # (flapping_flight.realtime.raise_receive_threads), where the machine grants it.
    assert priorities or rt_refusal(1) is not None, text
    for name, (fifo, main, receive) in priorities.items():
        assert main == (os.SCHED_FIFO, fifo), (name, main)
        assert receive and set(receive) == {(os.SCHED_FIFO, fifo + 1)}, (name, receive)
    # sim_node reports the hypervisor's share of each second (Linux /proc/stat), a percentage.
    steals = [float(d[STEAL_KEY]) for d in sim_diag[1:]]
    assert steals and all(0.0 <= v <= 100.0 for v in steals), steals
    last = sim_diag[-1]
    print(f'\nrealtime hover: max error {max(errors) * 1e3:.1f} mm, rms '
          f'{math.sqrt(np.mean(np.square(errors))) * 1e3:.1f} mm over {sim:.1f} s; sim_node '
          f'ticks {last["ticks"]}, late commands {last["late_commands"]}, lost ticks '
          f'{last["lost_ticks"]}; {accounts}; steal each second '
          f'{min(steals):.2f}-{max(steals):.2f} %')
