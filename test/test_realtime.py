"""flapping_flight.realtime: DAMON's reclaim found and stopped (on a fake sysfs tree); FIFO 1."""

import os
from pathlib import Path
import threading

from flapping_flight.bringup import rt_refusal
from flapping_flight.realtime import (damon_reclaimers, damon_warnings, fifo_thread,
                                      LOWEST_FIFO, paused_damon)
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
