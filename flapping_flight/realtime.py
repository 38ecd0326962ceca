"""What the machine does to real-time processes: DAMON's page reclaim, found and stopped.

Linux's DAMON (``/sys/kernel/mm/damon/admin``) can run a kernel thread, a *kdamond*, that
monitors memory accesses and applies schemes to what it finds cold: ``pageout`` reclaims it.
Measured on the 2-core Firecracker VMs this project is tested on (sessions 14-15, README "The
hardware bridge"): with a ``paddr`` ``pageout`` scheme running (quota 50 ms of reclaim per
second), the stall sentinels of test/bridge_flight.py, pinned at SCHED_FIFO 50 where nothing of
ours can delay them, woke 21-51 ms late in 3 of 16 bridge flights of session 15 (40-50 ms in
most of session 14's); with it stopped, in none of 18. A stall that long outlasts the bridge's
20 ms command age limit, and the robot's 50 ms watchdog may cut the motors. No scheduling
priority outranks the kernel's reclaim, so a real-time graph warns about it
(`damon_warnings`), and the test harness, where it may write sysfs, stops it for its flights
(`paused_damon`) and starts it again after.

The reading is a pure function of a sysfs tree (`damon_reclaimers` takes its root), so it is
tested on a fake one.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
import os
from pathlib import Path
from typing import Iterator

DAMON_ADMIN = Path('/sys/kernel/mm/damon/admin')
#: The one DAMOS action that only counts (every other one moves, reclaims or promotes pages).
PASSIVE_ACTIONS = ('stat',)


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
    return [f'{k.describe()} is running: its page reclaim has stopped this kind of machine for '
            f"20-50 ms at a time whatever the real-time priority, longer than the bridge's "
            f'command age limit; for real-time flights stop it: echo off > {k.state}'
            for k in kdamonds]


def stopped_note(kdamonds: list[Kdamond], what: str) -> str:
    """Return the line saying that `kdamonds` were stopped for `what` ('' when none were)."""
    if not kdamonds:
        return ''
    return (', '.join(k.describe() for k in kdamonds) + f' stopped for {what} (its page '
            f'reclaim stalls this machine for 20-50 ms); started again after')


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
