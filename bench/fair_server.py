"""Benchmark of the kernel's fair server against real-time tasks; prints ``name: value`` lines.

On one CPU (the last this process may use), a SCHED_FIFO 5 busy loop (a real-time node with
more work than time) and a SCHED_FIFO 50 sentinel waking every 5 ms (nothing of ours outranks
it); for ``SECONDS`` s without, then ``SECONDS`` s with, a normal (SCHED_OTHER) busy loop on
the same CPU, which the FIFO loop starves. Linux 6.12 and later then runs the normal task from
its *fair server*, above every FIFO priority, for up to 50 ms a second
(`flapping_flight.realtime`): ``fifo_stall_max_ms`` is the sentinel's longest lateness,
``fifo_stalls_per_s`` how often it woke more than 20 ms late (the bridge's command age limit),
each ``_alone`` and ``_starving`` (with the normal loop). ``_starving`` over ``_alone`` is
the ratio this benchmark is for: about 1 where the kernel has no fair server, about 50 ms /
0.1 ms where it has one (session 15: 54.0 ms against 0.1 ms, 1.0 stall a second). Needs the
SCHED_FIFO grant (root, CAP_SYS_NICE or an RLIMIT_RTPRIO; without it, it says so and prints
no figure); takes 2 x SECONDS s.
"""

import os
import subprocess
import sys
import time

SECONDS = 5.0
STALL = 0.02          # s: the hardware graph's bridge.max_command_age

SENTINEL = """
import os, sys, time
cpu, seconds, stall = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
due = time.monotonic() + 0.005
end = due + seconds
worst, stalls = 0.0, 0
while due < end:
    delay = due - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    late = time.monotonic() - due
    worst = max(worst, late)
    stalls += late > stall
    due = max(due, time.monotonic() - 0.005) + 0.005
print(worst, stalls)
"""
BUSY = """
import os, sys, time
cpu, priority, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
os.sched_setaffinity(0, {cpu})
if priority:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
end = time.monotonic() + seconds
while time.monotonic() < end:
    pass
"""


def _run(cpu: int, starving: bool) -> tuple[float, float]:
    """Return (longest sentinel lateness [s], stalls per s) of one phase."""
    py = sys.executable
    hogs = [subprocess.Popen([py, '-c', BUSY, str(cpu), '5', str(SECONDS + 1.0)])]
    if starving:
        hogs.append(subprocess.Popen([py, '-c', BUSY, str(cpu), '0', str(SECONDS + 1.0)]))
    time.sleep(0.3)
    out = subprocess.run([py, '-c', SENTINEL, str(cpu), str(SECONDS), str(STALL)],
                         capture_output=True, text=True, check=True).stdout.split()
    for hog in hogs:
        hog.wait()
    return float(out[0]), int(out[1]) / SECONDS


def main() -> None:
    from flapping_flight.bringup import rt_refusal
    refused = rt_refusal(50)
    if refused is not None:     # nothing to measure: no real-time task can run here
        sys.stderr.write(f'bench/fair_server.py: no figures, SCHED_FIFO is refused: {refused}\n')
        return
    cpu = max(os.sched_getaffinity(0))
    alone, alone_rate = _run(cpu, starving=False)
    starving, starving_rate = _run(cpu, starving=True)
    print(f'fifo_stall_max_ms_alone: {alone * 1e3:.1f}')
    print(f'fifo_stall_max_ms_starving: {starving * 1e3:.1f}')
    print(f'fifo_stalls_per_s_alone: {alone_rate:.1f}')
    print(f'fifo_stalls_per_s_starving: {starving_rate:.1f}')
    print(f'fifo_stall_starving_over_alone: {starving / max(alone, 1e-4):.0f}')


if __name__ == '__main__':
    main()
