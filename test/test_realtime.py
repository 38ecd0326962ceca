"""flapping_flight.realtime: DAMON, FIFO 1 and the hypervisor's steal.

DAMON's reclaim found and stopped (on a fake sysfs tree); the lowest FIFO priority; the steal
share of a window from two /proc/stat readings.
"""

import os
from pathlib import Path
import threading
import time

from flapping_flight.bringup import rt_refusal
from flapping_flight.realtime import (CpuTimes, damon_reclaimers, damon_warnings, fifo_thread,
                                      LOWEST_FIFO, paused_damon, raise_receive_threads,
                                      STEAL_KEY, StealMeter)
import pytest


def _kdamond(root: Path, k: int, state: str, contexts: list[tuple[str, list[str]]]) -> Path:
    path = root / 'kdamonds' / str(k)
    path.mkdir(parents=True)
    (path / 'state').write_text(state + '\n')
    (path / 'pid').write_text('350\n')
    for c, (ops, actions) in enumerate(contexts):
        context = path / 'contexts' / str(c)
        context.mkdir(parents=True)
        (context / 'operations').write_text(ops + '\n')
        for s, action in enumerate(actions):
            scheme = context / 'schemes' / str(s)
            scheme.mkdir(parents=True)
            (scheme / 'action').write_text(action + '\n')
        (context / 'schemes' / 'nr_schemes').write_text(f'{len(actions)}\n')
    (root / 'kdamonds' / 'nr_kdamonds').write_text(f'{k + 1}\n')
    return path


def test_only_running_kdamonds_that_act_on_pages_count(tmp_path):
    _kdamond(tmp_path, 0, 'on', [('paddr', ['pageout'])])
    _kdamond(tmp_path, 1, 'off', [('paddr', ['pageout'])])         # stopped
    _kdamond(tmp_path, 2, 'on', [('vaddr', ['stat'])])             # only counts
    _kdamond(tmp_path, 3, 'on', [('vaddr', ['stat']), ('paddr', ['stat', 'lru_deprio'])])
    found = damon_reclaimers(tmp_path)
    assert [k.path.name for k in found] == ['0', '3']
    assert found[0].schemes == (('paddr', 'pageout'),)
    assert found[1].schemes == (('paddr', 'lru_deprio'),)
    assert found[0].describe() == 'DAMON kdamond 0 (paddr pageout)'
    warning, _ = damon_warnings(found)
    assert 'DAMON kdamond 0 (paddr pageout) is running' in warning
    assert f'echo off > {tmp_path}/kdamonds/0/state' in warning


def test_no_damon_is_no_warning(tmp_path):
    assert damon_reclaimers(tmp_path / 'absent') == []
    assert damon_reclaimers(tmp_path) == []
    assert damon_warnings([]) == []


def test_paused_for_the_block_and_started_again_after(tmp_path):
    on = _kdamond(tmp_path, 0, 'on', [('paddr', ['pageout'])])
    off = _kdamond(tmp_path, 1, 'off', [('paddr', ['pageout'])])
    with paused_damon(tmp_path) as stopped:
        assert [k.path for k in stopped] == [on]
        assert (on / 'state').read_text() == 'off\n'
        assert damon_reclaimers(tmp_path) == []
    assert (on / 'state').read_text() == 'on\n'
    assert (off / 'state').read_text() == 'off\n'                # never started by us


def test_started_again_when_the_block_fails(tmp_path):
    on = _kdamond(tmp_path, 0, 'on', [('paddr', ['pageout'])])
    try:
        with paused_damon(tmp_path):
            raise RuntimeError('flight failed')
    except RuntimeError:
        pass
    assert (on / 'state').read_text() == 'on\n'


def test_one_we_may_not_stop_is_left_running(tmp_path, monkeypatch):
    locked = _kdamond(tmp_path, 0, 'on', [('paddr', ['pageout'])])
    free = _kdamond(tmp_path, 1, 'on', [('paddr', ['pageout'])])
    write_text = Path.write_text

    def refuse(self, *args, **kwargs):
        if self == locked / 'state':
            raise PermissionError(13, 'Permission denied', str(self))   # not root
        return write_text(self, *args, **kwargs)

    monkeypatch.setattr(Path, 'write_text', refuse)
    with paused_damon(tmp_path) as stopped:
        assert [k.path for k in stopped] == [free]
        assert (locked / 'state').read_text() == 'on\n'
    assert (free / 'state').read_text() == 'on\n'


def test_fifo_thread_lends_its_priority_to_the_threads_it_starts_then_gives_it_back():
    if rt_refusal(LOWEST_FIFO) is not None:
        pytest.skip(f'SCHED_FIFO refused here: {rt_refusal(LOWEST_FIFO)}')
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    seen = []

    def record():
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))

    with fifo_thread() as granted:
        assert granted
        assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == (
            os.SCHED_FIFO, LOWEST_FIFO)
        thread = threading.Thread(target=record)
        thread.start()
        thread.join()
    assert seen == [(os.SCHED_FIFO, LOWEST_FIFO)]
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before


def test_the_receive_threads_run_one_priority_above_the_thread_that_raises_them():
    # Threads named as Fast DDS 2.14 names its own; only the receive threads are raised.
    if rt_refusal(LOWEST_FIFO + 1) is not None:
        pytest.skip(f'SCHED_FIFO refused here: {rt_refusal(LOWEST_FIFO + 1)}')
    import ctypes
    libc = ctypes.CDLL(None)
    release, ids = threading.Event(), {}

    def named(name: str) -> None:
        libc.prctl(15, name.encode(), 0, 0, 0)  # PR_SET_NAME
        ids[name] = threading.get_native_id()
        release.wait(10.0)

    names = ('dds.shm.7001', 'dds.udp.7411', 'dds.shm.wdog', 'dds.ev.0', 'worker')
    assert raise_receive_threads() == (0, [])   # not on SCHED_FIFO: nothing
    with fifo_thread():
        threads = [threading.Thread(target=named, args=(n,)) for n in names]
        for t in threads:
            t.start()
        end = time.monotonic() + 10.0
        while len(ids) < len(names) and time.monotonic() < end:
            time.sleep(0.01)
        try:
            priority, raised = raise_receive_threads()
            prios = {n: os.sched_getparam(tid).sched_priority for n, tid in ids.items()}
        finally:
            release.set()
            for t in threads:
                t.join()
    assert priority == LOWEST_FIFO + 1
    assert sorted(raised) == sorted([ids['dds.shm.7001'], ids['dds.udp.7411']])
    assert prios == {'dds.shm.7001': LOWEST_FIFO + 1, 'dds.udp.7411': LOWEST_FIFO + 1,
                     'dds.shm.wdog': LOWEST_FIFO, 'dds.ev.0': LOWEST_FIFO,
                     'worker': LOWEST_FIFO}


# Two readings of this project's test VM, 10 s apart, a lone FIFO process waking every 2 ms
# (session 17): 2102 ticks of two CPUs' time, 94 of them stolen.
STAT_BEFORE = """cpu  90390 780 11763 161923 203 0 212 2707 0 0
cpu0 45001 390 5900 80950 100 0 150 1350 0 0
cpu1 45389 390 5863 80973 103 0 62 1357 0 0
intr 123 0 0
ctxt 456
"""
STAT_AFTER = """cpu  90463 780 11774 163847 203 0 212 2801 0 0
cpu0 45040 390 5905 81910 100 0 150 1400 0 0
cpu1 45423 390 5869 81937 103 0 62 1401 0 0
"""


def test_the_steal_share_of_a_window_comes_from_the_aggregate_cpu_line():
    before, after = CpuTimes.parse(STAT_BEFORE), CpuTimes.parse(STAT_AFTER)
    assert before == CpuTimes(busy=90390 + 780 + 11763 + 212, idle=161923 + 203, steal=2707)
    shares = after.since(before)
    # busy 73 + 11, idle 1924, steal 94 of 2102
    assert shares['steal_pct'] == pytest.approx(100 * 94 / 2102)
    assert shares['busy_pct'] == pytest.approx(100 * 84 / 2102)
    assert shares['idle_pct'] == pytest.approx(100 * 1924 / 2102)
    assert sum(shares.values()) == pytest.approx(100.0)


def test_this_machines_counters_read_and_a_bad_stat_is_refused(tmp_path):
    first = CpuTimes.now()
    assert min(first.busy, first.idle, first.steal) >= 0
    for bad in ('intr 1 2 3\n', 'cpu  1 2 3\n', 'cpu  1 2 x 4 5 6 7 8\n'):
        (tmp_path / 'stat').write_text(bad)
        with pytest.raises(ValueError, match='/proc/stat: expected a line "cpu'):
            CpuTimes.now(tmp_path / 'stat')
    with pytest.raises(ValueError, match='no CPU time passed'):
        first.since(first)


def test_the_steal_meter_reads_successive_windows_and_none_where_it_cannot(tmp_path):
    stat = tmp_path / 'stat'
    stat.write_text(STAT_BEFORE)
    meter = StealMeter(stat)
    stat.write_text(STAT_AFTER)
    assert meter.read() == pytest.approx(100 * 94 / 2102)
    assert meter.read() is None         # no CPU time counted since
    stat.unlink()
    assert meter.read() is None         # no /proc/stat
    stat.write_text(STAT_AFTER)
    assert meter.read() is None         # the reading before was missing
    here = StealMeter()                 # this machine's own /proc/stat, 0.1 s apart
    time.sleep(0.1)
    share = here.read()
    assert share is not None and 0.0 <= share <= 100.0, share
    # As a node's /diagnostics value: there when known, left out when not.
    stat.write_text(STAT_BEFORE)
    meter, values, unknown = StealMeter(stat), {'ticks': 1}, {}
    stat.write_text(STAT_AFTER)
    meter.report(values)
    meter.report(unknown)
    assert values == {'ticks': 1, STEAL_KEY: pytest.approx(100 * 94 / 2102)} and unknown == {}
