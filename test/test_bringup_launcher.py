"""The launcher with dummy node processes: output prefixing, clean stops, dead required nodes.

Every test starts ``flapping-flight launch <graph>`` as a process over dummy node executables
(test/bringup_dummies.py), so the signals, process groups and exit statuses are the real ones.
"""

from pathlib import Path
import re
import shlex
import signal
import time

from bringup_dummies import (alive, events, kill_all, make_dummies, start_launcher, stop,
                             wait_for_pids, write_graph)
import pytest


@pytest.fixture
def dummies(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    return tmp_path, make_dummies(tmp_path)


def _run_until_sigint(graph, env, tmp, names):
    """Launch `graph`, wait for every named dummy, stop with SIGINT; return (code, out, err)."""
    proc = start_launcher(graph, env)
    pids = {}
    try:
        pids = wait_for_pids(tmp / 'logs', names)
        code, out, err, _ = stop(proc, signal.SIGINT)
    finally:
        kill_all(proc, pids)
    return code, out, err


def test_output_is_prefixed_and_forwarded_per_stream(dummies) -> None:
    tmp, env = dummies
    graph = write_graph(tmp, [{'name': 'alpha'},
                              {'name': 'beta', 'parameters': {'dummy.banner': 'hi there'}}])
    code, out, err = _run_until_sigint(graph, env, tmp, ['alpha', 'beta'])
    assert code == 0, err
    out_lines, err_lines = out.splitlines(), err.splitlines()
    assert '[alpha] hello from alpha' in out_lines
    assert '[beta] hi there from beta' in out_lines        # the -p override reached the node
    assert '[alpha] alpha warning on stderr' in err_lines  # stderr stays stderr ...
    assert not any('warning on stderr' in line for line in out_lines)  # ... and only there
    # The last partial line (no newline before exit) is forwarded too, prefixed.
    assert '[alpha] last words without newline' in out_lines
    assert '[beta] beta stopping on SIGINT' in out_lines
    # Every forwarded child line carries exactly one prefix of a launched node.
    for line in out_lines:
        assert line.startswith(('[alpha] ', '[beta] ')), line


def test_nice_lowers_the_priority_of_that_node_only(dummies) -> None:
    import os
    tmp, env = dummies
    graph = write_graph(tmp, [{'name': 'flight'}, {'name': 'logger', 'nice': 7}])
    code, out, err = _run_until_sigint(graph, env, tmp, ['flight', 'logger'])
    assert code == 0, err
    base = os.nice(0)
    assert f'[flight] flight niceness {base}' in out.splitlines()
    assert f'[logger] logger niceness {min(base + 7, 19)}' in out.splitlines()
    assert re.search(r'started logger \(pid \d+, nice 7\)', err), err


def test_rt_priority_runs_that_node_sched_fifo_where_granted(dummies) -> None:
    import os
    from flapping_flight.bringup import rt_refusal, started_processes
    tmp, env = dummies
    graph = write_graph(tmp, [{'name': 'flight', 'rt_priority': 3}, {'name': 'logger'}])
    proc = start_launcher(graph, env)
    pids = {}
    try:
        pids = wait_for_pids(tmp / 'logs', ['flight', 'logger'])
        launcher = (os.sched_getscheduler(proc.pid), os.sched_getparam(proc.pid).sched_priority)
        code, out, err, _ = stop(proc, signal.SIGINT)
    finally:
        kill_all(proc, pids)
    assert code == 0, err
    # Started by a launcher on SCHED_FIFO, a node without a priority is on normal scheduling.
    assert '[logger] logger scheduler other' in out.splitlines()
    refused = rt_refusal(3)
    # The launcher's "started" lines read back (bench/graph.py, the real-time graph test).
    assert sorted(started_processes(err)) == sorted(
        [('flight', pids['flight'], 0 if refused else 3), ('logger', pids['logger'], 0)]), err
    if refused is None:
        assert '[flight] flight scheduler fifo 3' in out.splitlines()
        assert re.search(r'started flight \(pid \d+, SCHED_FIFO 3\)', err), err
        # The launcher itself at the lowest FIFO priority: never a normal task they starve.
        assert launcher == (os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, 1), launcher
        assert 'launcher at SCHED_FIFO 1, below its real-time nodes' in err
    else:   # a machine that refuses it: said so, and the node runs anyway
        assert '[flight] flight scheduler other' in out.splitlines()
        assert re.search(r'started flight \(pid \d+; SCHED_FIFO 3 refused, normal scheduling\)',
                         err), err


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_every_child_with_sigint_and_exits_zero(dummies, sig) -> None:
    tmp, env = dummies
    names = ['a', 'b', 'c']
    graph = write_graph(tmp, [{'name': n} for n in names])
    proc = start_launcher(graph, env)
    pids = {}
    try:
        pids = wait_for_pids(tmp / 'logs', names)
        code, out, err, seconds = stop(proc, sig)
    finally:
        kill_all(proc, pids)
    assert code == 0, err
    assert seconds < 2.0, f'stop took {seconds:.2f} s'
    for name in names:
        # One SIGINT each, forwarded by the launcher whatever signal it got itself.
        assert events(tmp / 'logs', name) == ['SIGINT']
        assert not alive(pids[name]), f'{name} (pid {pids[name]}) outlived the launcher'
    assert f'{signal.Signals(sig).name} received' in err


def test_stubborn_children_get_sigterm_then_sigkill_within_bounded_waits(dummies) -> None:
    tmp, env = dummies
    graph = write_graph(tmp, [{'name': 'polite'},
                              {'name': 'deaf', 'parameters': {'dummy.ignore': 'SIGINT'}},
                              {'name': 'stone', 'parameters': {'dummy.ignore': 'SIGINT+SIGTERM'}}],
                        sigint_timeout=0.6, sigterm_timeout=0.6)
    proc = start_launcher(graph, env)
    pids = {}
    try:
        pids = wait_for_pids(tmp / 'logs', ['polite', 'deaf', 'stone'])
        code, out, err, seconds = stop(proc, signal.SIGTERM)
    finally:
        kill_all(proc, pids)
    assert code == 0, err
    # 0.6 s SIGINT wait + 0.6 s SIGTERM wait, then SIGKILL: bounded.
    assert 1.2 <= seconds < 3.0, f'stop took {seconds:.2f} s'
    assert events(tmp / 'logs', 'polite') == ['SIGINT']
    assert events(tmp / 'logs', 'deaf') == ['SIGINT', 'SIGTERM']
    assert events(tmp / 'logs', 'stone') == ['SIGINT', 'SIGTERM']  # then SIGKILL (uncatchable)
    assert 'sending SIGTERM to deaf, stone' in err
    assert 'sending SIGKILL to stone' in err
    assert 'stone stopped (killed by SIGKILL)' in err
    assert not any(alive(p) for p in pids.values())


def test_second_signal_skips_the_sigint_wait(dummies) -> None:
    tmp, env = dummies
    graph = write_graph(tmp, [{'name': 'deaf', 'parameters': {'dummy.ignore': 'SIGINT'}}],
                        sigint_timeout=20.0, sigterm_timeout=20.0)
    proc = start_launcher(graph, env)
    pids = {}
    try:
        pids = wait_for_pids(tmp / 'logs', ['deaf'])
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        end = time.monotonic() + 5.0
        while events(tmp / 'logs', 'deaf') != ['SIGINT'] and time.monotonic() < end:
            time.sleep(0.02)
        code, out, err, _ = stop(proc, signal.SIGINT)
        seconds = time.monotonic() - t0
    finally:
        kill_all(proc, pids)
    assert code == 0, err
    assert events(tmp / 'logs', 'deaf') == ['SIGINT', 'SIGTERM']
    assert seconds < 5.0  # far below the 20 s wait the second Ctrl-C skipped


def test_required_node_death_stops_the_rest_and_exits_nonzero(dummies) -> None:
    tmp, env = dummies
    graph = write_graph(tmp, [
        {'name': 'steady'},
        {'name': 'fragile', 'parameters': {'dummy.exit_after': 0.5, 'dummy.exit_code': 7}},
        {'name': 'other'}])
    t0 = time.monotonic()
    proc = start_launcher(graph, env)
    pids = {}
    try:
        pids = wait_for_pids(tmp / 'logs', ['steady', 'fragile', 'other'])
        out, err = proc.communicate(timeout=15.0)
    finally:
        kill_all(proc, pids)
    assert proc.returncode == 1, err
    assert time.monotonic() - t0 < 8.0
    assert 'required node fragile exited (exit code 7): stopping the graph' in err
    assert '[fragile] fragile exits by itself' in out
    for name in ('steady', 'other'):
        assert events(tmp / 'logs', name) == ['SIGINT']
        assert f'{name} stopped (exit code 0)' in err
    assert events(tmp / 'logs', 'fragile') == []  # it was dead: never signalled
    assert not any(alive(p) for p in pids.values())


def test_optional_node_death_is_reported_and_the_graph_runs_on(dummies) -> None:
    tmp, env = dummies
    graph = write_graph(tmp, [
        {'name': 'core'},
        {'name': 'extra', 'required': False,
         'parameters': {'dummy.exit_after': 0.2, 'dummy.exit_code': 3}}])
    proc = start_launcher(graph, env)
    pids = {}
    try:
        pids = wait_for_pids(tmp / 'logs', ['core', 'extra'])
        end = time.monotonic() + 10.0
        while alive(pids['extra']) and time.monotonic() < end:
            time.sleep(0.02)
        time.sleep(0.3)
        assert proc.poll() is None, 'the launcher stopped for a node that is not required'
        assert alive(pids['core'])
        code, out, err, _ = stop(proc, signal.SIGTERM)
    finally:
        kill_all(proc, pids)
    assert code == 0, err
    assert 'extra exited (exit code 3); it is not required, the graph keeps running' in err
    assert events(tmp / 'logs', 'core') == ['SIGINT']


def test_children_die_with_a_killed_launcher(dummies) -> None:
    tmp, env = dummies
    graph = write_graph(tmp, [{'name': 'orphan_a'}, {'name': 'orphan_b'}])
    proc = start_launcher(graph, env)
    pids = {}
    try:
        pids = wait_for_pids(tmp / 'logs', ['orphan_a', 'orphan_b'])
        proc.kill()  # SIGKILL: the launcher cannot stop anything itself
        proc.communicate(timeout=5.0)
        end = time.monotonic() + 5.0
        while any(alive(p) for p in pids.values()) and time.monotonic() < end:
            time.sleep(0.02)
    finally:
        kill_all(proc, pids)
    for name in ('orphan_a', 'orphan_b'):
        assert events(tmp / 'logs', name) == ['SIGTERM']  # the kernel's parent-death signal


def test_missing_executable_is_named_and_nothing_starts(dummies) -> None:
    tmp, env = dummies
    graph = write_graph(tmp, [{'name': 'here'},
                              {'name': 'absent', 'executable': 'no_such_node'}])
    proc = start_launcher(graph, env)
    out, err = proc.communicate(timeout=15.0)
    assert proc.returncode == 2
    assert "executable 'no_such_node' of node absent" in err
    assert str(tmp / 'bin') in err  # where it looked
    assert not list((tmp / 'logs').glob('*.pid'))


def test_dry_run_prints_the_command_lines(dummies) -> None:
    tmp, env = dummies
    graph = write_graph(tmp, [{'name': 'one', 'parameters': {'dummy.exit_code': 4}}])
    proc = start_launcher(graph, env, '--dry-run', '--domain-id', '85',
                          '--set', 'one.dummy.banner=0', '--remap', 'one:in:=/out')
    out, err = proc.communicate(timeout=15.0)
    assert proc.returncode == 0, err
    lines = out.splitlines()
    assert len(lines) == 1
    # A line to paste in a shell: the value of a string parameter is quoted for rcl's YAML.
    assert shlex.split(lines[0]) == [
        'ROS_DOMAIN_ID=85', str(tmp / 'bin' / 'dummy'), '--ros-args', '-r', '__node:=one',
        '--params-file', str(tmp / 'dummy.yaml'), '-p', 'one:dummy.exit_code:=4',
        '-p', "one:dummy.banner:='0'", '-r', 'in:=/out']
    assert not list((tmp / 'logs').glob('*.pid'))


def test_bad_override_exits_2_before_starting(dummies) -> None:
    tmp, env = dummies
    graph = write_graph(tmp, [{'name': 'one'}])
    proc = start_launcher(graph, env, '--set', 'one.dummy.exit_code=soon')
    out, err = proc.communicate(timeout=15.0)
    assert proc.returncode == 2
    assert "--set: key 'one.dummy.exit_code=soon': expected an integer" in err
    assert not list((tmp / 'logs').glob('*.pid'))


def test_start_failure_stops_the_nodes_already_started(dummies) -> None:
    tmp, env = dummies
    broken = tmp / 'bin' / 'broken'
    broken.write_text('#!/nonexistent/interpreter\n')
    broken.chmod(0o755)
    graph = write_graph(tmp, [{'name': 'first'}, {'name': 'second', 'executable': 'broken'}])
    proc = start_launcher(graph, env)
    try:
        out, err = proc.communicate(timeout=15.0)
    finally:
        kill_all(proc)
    assert proc.returncode == 2, err
    assert 'cannot start second' in err and 'stopping first' in err
    started = re.search(r'started first \(pid (\d+)\)', err)
    assert started, err
    assert not alive(int(started.group(1)))
    # It was stopped through the escalation's first step (SIGINT), possibly before it got as
    # far as installing its own handler.
    assert events(tmp / 'logs', 'first') in ([], ['SIGINT'])
    assert 'SIGKILL' not in err
