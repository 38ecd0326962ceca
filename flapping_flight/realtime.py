"""What the kernel does to real-time processes, and how we keep out of its way.

**The fair server.** Linux (6.12 and later; this project's test VMs run 7.3) guarantees normal
(SCHED_OTHER) tasks 50 ms of every second per CPU: when SCHED_FIFO tasks have kept a runnable
normal task off a CPU, its *fair server*, a deadline task above every FIFO priority, runs the
normal tasks there for up to that 50 ms at once. Measured here (session 15): a FIFO 5 busy
loop and a normal busy loop pinned to one CPU, with a FIFO 50 sentinel waking every 5 ms on
it: the sentinel and the FIFO loop stopped for 50-54 ms once a second; without the normal
loop, never. A saturated machine running real-time nodes beside normal processes (a launcher
forwarding logs, a test's monitor node, kernel threads) then sees 50 ms stops of everything
real-time: past the bridge's 20 ms command age limit and as long as the robot's watchdog. So
whatever supervises a real-time graph runs at the lowest FIFO priority itself (`lowest_fifo`,
`fifo_thread`): below every node, and never a normal task starved by them.

**DAMON.** Linux's DAMON (``/sys/kernel/mm/damon/admin``) can run a kernel thread, a
*kdamond*, that monitors memory accesses and applies schemes to what it finds cold:
``pageout`` reclaims it. It is a normal task with up to its quota of work a second (50 ms on
the test VMs, a ``paddr`` ``pageout`` scheme); starved by the real-time nodes, it runs in the
fair server's 50 ms. The stall sentinels of test/bridge_flight.py (SCHED_FIFO 50) woke 21-51
ms late in 3 of 16 bridge flights of session 15 with it running (40-50 ms in most of session
14's) and in none of 18 with it stopped, in one hour; in a slower hour, in 8 of 24 with it
stopped (all while the rest of the harness was still a normal process): one of the tasks the
fair server runs, not the only one. A real-time graph warns of it (`damon_warnings`), and the
test harness, where it may write sysfs, stops it for its flights (`paused_damon`) and starts
it again after.

**Steal.** On a virtual machine the hypervisor takes a vCPU away now and then to run other
guests: ``/proc/stat`` counts that time as *steal*. Nothing inside the guest, whatever its
priority, runs then. Measured here (session 17), on an idle guest (95 % idle) with a lone
SCHED_FIFO 5 process waking every 2 ms for 10 s, six times: steal 0.7-4.5 % of the two vCPUs'
time, and the wake-ups more than a 2 ms tick late rose with it, 11 at 0.7 % to 76 at 4.5 % (of
5,000; p99 lateness 0.85 to 2.29 ms). `CpuTimes` reads the counters, `CpuTimes.since` the shares
of a window and `StealMeter` the steal of successive windows, so a benchmark, or sim_node's
/diagnostics in real time, can say how much of the machine it did not have; a real-time graph
started on a machine that has lost `STEAL_WARN_PCT` of its time since boot is warned
(`steal_warnings`).

**Receive threads.** Fast DDS hands a process the samples it receives in threads of its own
(named ``dds.shm.<port>`` and ``dds.udp.<port>`` by Fast DDS 2.14), which inherit the
process's SCHED_FIFO priority; a FIFO thread does not preempt another of its priority, so a
sample arriving while both CPUs run the plant's and the stack's main threads waited for one of
them to block. Measured here (session 18, per-sample trace of the flight-stack container in
real time): from the plant's publication of an IMU sample to its reception in the container
p50 27-32 us, p90 122-133 us at the nodes' priority; p50 23, p90 55 us one above it, and
bench/graph.py's ``imu_to_cmd_p50_ms`` 0.399-0.453 against 0.433-0.513 in four runs each,
alternated (README, performance). A node process at SCHED_FIFO puts its receive threads one
priority above itself (`raise_receive_threads`, in `flapping_flight.nodes.runner`); they only
hand samples over.

**Timer slack.** Linux lets the timed waits of a normal task expire up to its *timer slack*
late (50 us by default) so that it can merge wake-ups; SCHED_FIFO tasks have none. Measured
here (session 18): an rcl wait with a zero timeout and nothing ready took 83 us of wall time at
normal priority (26 us CPU), 2.5 us with a 1 ns slack or at SCHED_FIFO; ``time.sleep(0)`` 108
us. The node processes take a 1 ns slack (`tight_timer_slack`, in `flapping_flight.nodes.runner`
before rclpy starts its threads), so that their short waits (the TickExecutor's quiet windows,
sim_node's pacing) last what they ask at normal priority too.

The readings are pure functions of their input (`damon_reclaimers` takes a sysfs root,
`CpuTimes.parse` the text of ``/proc/stat``), so they are tested on fakes.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
import os
from pathlib import Path
import sys
from typing import Iterator

LOWEST_FIFO = 1     # SCHED_FIFO priorities run 1 (lowest) to 99
DAMON_ADMIN = Path('/sys/kernel/mm/damon/admin')
PROC_STAT = Path('/proc/stat')
STAT_HEAD_BYTES = 512  # the aggregate cpu line, first in /proc/stat, is well within this
STEAL_KEY = 'machine_steal_pct'  # the /diagnostics value of a `StealMeter.report`
STEAL_WARN_PCT = 0.5   # % of the CPU time stolen since boot that warns a real-time graph
PR_SET_TIMERSLACK = 29  # prctl(2) option (linux/prctl.h)
TIMER_SLACK_NS = 1      # `tight_timer_slack`: 0 would mean "the default" to prctl
#: Fast DDS 2.14's receive threads (`raise_receive_threads`), by their names' prefixes; the
#: shared-memory transport's watchdog thread starts with one of them and receives nothing.
RECEIVE_THREAD_PREFIXES = ('dds.shm.', 'dds.udp.')
NOT_RECEIVE_THREADS = ('dds.shm.wdog',)
TASKS = Path('/proc/self/task')
#: The one DAMOS action that only counts (every other one moves, reclaims or promotes pages).
PASSIVE_ACTIONS = ('stat',)


def lowest_fifo(reset_on_fork: bool = True) -> bool:
    """Put the calling thread on SCHED_FIFO `LOWEST_FIFO`; return False where refused.

    `reset_on_fork`: the processes it starts begin on normal scheduling (each then takes its
    own priority), not on this one.
    """
    if not hasattr(os, 'sched_setscheduler') or not sys.platform.startswith('linux'):
        return False
    policy = os.SCHED_FIFO | (os.SCHED_RESET_ON_FORK if reset_on_fork else 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(LOWEST_FIFO))
    except (OSError, ValueError):
        return False
    return True


def receive_threads(names: dict[int, str]) -> list[int]:
    """Return the ids of the middleware's receive threads among `names` (thread id -> name)."""
    return sorted(tid for tid, name in names.items()
                  if name.startswith(RECEIVE_THREAD_PREFIXES) and name not in NOT_RECEIVE_THREADS)


def thread_names(tasks: Path = TASKS) -> dict[int, str]:
    """Return thread id -> name of the threads under `tasks` (``/proc/<pid>/task``)."""
    names = {}
    for task in tasks.iterdir():
        try:
            names[int(task.name)] = (task / 'comm').read_text().strip()
        except (OSError, ValueError):  # a thread that has just ended
            continue
    return names


def raise_receive_threads(tasks: Path = TASKS) -> tuple[int, list[int]]:
    """Put this process's receive threads one SCHED_FIFO priority above the calling thread.

    Returns (their priority, the thread ids raised); (0, []) where the calling thread is not
    on SCHED_FIFO or the machine refuses.
    """
    if not sys.platform.startswith('linux') or not hasattr(os, 'sched_getscheduler'):
        return 0, []
    try:
        if (os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK) != os.SCHED_FIFO:
            return 0, []
        priority = min(os.sched_getparam(0).sched_priority + 1,
                       os.sched_get_priority_max(os.SCHED_FIFO))
        raised = []
        for tid in receive_threads(thread_names(tasks)):
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            except ProcessLookupError:
                continue
            raised.append(tid)
    except (OSError, ValueError):
        return 0, []
    return priority, raised


def tight_timer_slack() -> bool:
    """Set the calling thread's timer slack to `TIMER_SLACK_NS`; return False where refused.

    Threads created after inherit it (rclpy's and the DDS threads, when called before them).
    """
    if not sys.platform.startswith('linux'):
        return False
    import ctypes
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, TIMER_SLACK_NS, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


@contextmanager
def fifo_thread() -> Iterator[bool]:
    """Run the calling thread at SCHED_FIFO `LOWEST_FIFO` for the block; yield whether granted.

    The threads and processes started in the block keep it (a child may take another
    priority itself); the calling thread gets its own scheduling back after.
    """
    if not hasattr(os, 'sched_getscheduler') or not sys.platform.startswith('linux'):
        yield False
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    granted = lowest_fifo(reset_on_fork=False)
    try:
        yield granted
    finally:
        if granted:
            os.sched_setscheduler(0, policy, param)


@dataclass(frozen=True)
class Kdamond:
    """A running kdamond whose schemes act on pages."""

    path: Path                          # .../kdamonds/<k>
    schemes: tuple[tuple[str, str], ...]    # (operations, action) of each acting scheme

    def describe(self) -> str:
        """Return e.g. ``DAMON kdamond 0 (paddr pageout)``."""
        return (f'DAMON kdamond {self.path.name} ('
                + ', '.join(f'{ops} {action}' for ops, action in self.schemes) + ')')

    @property
    def state(self) -> Path:
        """The file that stops (``off``) and starts (``on``) it."""
        return self.path / 'state'


@dataclass(frozen=True)
class CpuTimes:
    """The machine's CPU time counters (all CPUs, in clock ticks) from ``/proc/stat``."""

    busy: int       # user, nice, system, irq, softirq (guest time is inside user and nice)
    idle: int       # idle and iowait
    steal: int      # taken by the hypervisor

    @classmethod
    def parse(cls, text: str) -> CpuTimes:
        """Read the aggregate ``cpu`` line of `text`, the contents of ``/proc/stat``."""
        for line in text.splitlines():
            fields = line.split()
            if fields and fields[0] == 'cpu':
                if len(fields) < 9 or not all(f.isdigit() for f in fields[1:]):
                    break
                user, nice, system, idle, iowait, irq, softirq, steal = map(int, fields[1:9])
                return cls(user + nice + system + irq + softirq, idle + iowait, steal)
        raise ValueError('/proc/stat: expected a line "cpu <user> <nice> <system> <idle> '
                         '<iowait> <irq> <softirq> <steal> ..." of counters')

    @classmethod
    def now(cls, path: str | os.PathLike = PROC_STAT) -> CpuTimes:
        """Return the counters as they are (from the first whole lines only: 18 us, not 44)."""
        with open(path, 'rb', buffering=0) as stat:
            head = stat.read(STAT_HEAD_BYTES).decode('ascii', errors='replace')
        return cls.parse(head[:head.rfind('\n') + 1])

    def since(self, earlier: CpuTimes) -> dict[str, float]:
        """Return the shares (%) of busy, idle and steal time between `earlier` and these."""
        delta = {'busy': self.busy - earlier.busy, 'idle': self.idle - earlier.idle,
                 'steal': self.steal - earlier.steal}
        total = sum(delta.values())
        if total <= 0:
            raise ValueError('/proc/stat: no CPU time passed between the two readings')
        return {f'{key}_pct': 100.0 * value / total for key, value in delta.items()}


class StealMeter:
    """The hypervisor's share (%) of the machine's CPU time between successive `read` calls."""

    def __init__(self, path: str | os.PathLike = PROC_STAT) -> None:
        self._path = path
        self._last = self._now()

    def _now(self) -> CpuTimes | None:
        try:
            return CpuTimes.now(self._path)
        except (OSError, ValueError):
            return None

    def read(self) -> float | None:
        """Return the steal share since the last call (or the start); None where unknown.

        Unknown: no ``/proc/stat`` as Linux writes it (another system), or no CPU time counted
        in between (two calls within one clock tick).
        """
        earlier, self._last = self._last, self._now()
        if earlier is None or self._last is None:
            return None
        try:
            return self._last.since(earlier)['steal_pct']
        except ValueError:
            return None

    def report(self, values: dict) -> None:
        """Add `read` to a node's /diagnostics `values` as `STEAL_KEY` (nothing where unknown)."""
        steal = self.read()
        if steal is not None:
            values[STEAL_KEY] = steal


def steal_warnings(stat: str | os.PathLike = PROC_STAT) -> list[str]:
    """Return a warning when the hypervisor has taken `STEAL_WARN_PCT` or more since boot.

    None where ``/proc/stat`` cannot be read as Linux writes it, or where it has not.
    """
    try:
        share = CpuTimes.now(stat).since(CpuTimes(0, 0, 0))['steal_pct']
    except (OSError, ValueError):
        return []
    if share < STEAL_WARN_PCT:
        return []
    return [f'this is a virtual machine whose hypervisor has taken {share:.2f} % of its CPU time '
            f'since boot (steal in {stat}): while it does, no priority keeps a real-time tick '
            f"(sim_node's /diagnostics report {STEAL_KEY} each second)"]


def _read(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ''


def _numbered(folder: Path) -> list[Path]:
    try:
        return sorted((p for p in folder.iterdir() if p.name.isdigit()),
                      key=lambda p: int(p.name))
    except OSError:
        return []


def damon_reclaimers(root: str | os.PathLike = DAMON_ADMIN) -> list[Kdamond]:
    """Return the running kdamonds under `root` with a scheme that acts on pages.

    A kdamond counts when its ``state`` reads ``on`` and a scheme of one of its contexts has an
    ``action`` other than ``stat``. No DAMON (no `root`, unreadable files): an empty list.
    """
    found = []
    for kdamond in _numbered(Path(root) / 'kdamonds'):
        if _read(kdamond / 'state') != 'on':
            continue
        schemes = tuple((_read(context / 'operations') or '?', action)
                        for context in _numbered(kdamond / 'contexts')
                        for scheme in _numbered(context / 'schemes')
                        if (action := _read(scheme / 'action')) and action not in PASSIVE_ACTIONS)
        if schemes:
            found.append(Kdamond(kdamond, schemes))
    return found


def damon_warnings(kdamonds: list[Kdamond]) -> list[str]:
    """Return one warning per kdamond, naming the file that stops it."""
    return [f'{k.describe()} is running: a normal kernel thread with up to 50 ms of page reclaim '
            f'a second, which, starved by real-time nodes, the kernel runs above them all for as '
            f"long (stalls of 20-50 ms here, past the bridge's command age limit); for "
            f'real-time flights stop it: echo off > {k.state}'
            for k in kdamonds]


def stopped_note(kdamonds: list[Kdamond], what: str) -> str:
    """Return the line saying that `kdamonds` were stopped for `what` ('' when none were)."""
    if not kdamonds:
        return ''
    return (', '.join(k.describe() for k in kdamonds) + f' stopped for {what} (its page '
            f'reclaim, starved, runs above every real-time task); started again after')


@contextmanager
def paused_damon(root: str | os.PathLike = DAMON_ADMIN) -> Iterator[list[Kdamond]]:
    """Stop the page-acting kdamonds under `root` that we may stop; start them again after.

    Yields the kdamonds stopped (``off`` written to their ``state``; ``on`` on exit, which
    starts them again from the configuration their sysfs files hold). One we may not write
    (not root) is left running and not yielded.
    """
    stopped: list[Kdamond] = []
    try:
        for kdamond in damon_reclaimers(root):
            try:
                kdamond.state.write_text('off\n')
            except OSError:
                continue
            stopped.append(kdamond)
        yield stopped
    finally:
        for kdamond in stopped:
            try:
                kdamond.state.write_text('on\n')
            except OSError:
                pass
