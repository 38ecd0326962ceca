"""Dummy node executables and graph descriptions for the launcher tests (no ROS).

`make_dummies` writes one tiny Python executable that behaves like a node process as far as the
launcher can tell: it reads ``--ros-args -r __node:=NAME --params-file F -p NAME:key:=value``,
prints a banner on stdout and a warning on stderr, records its pid and every signal it receives
in ``$DUMMY_LOG_DIR``, and exits as its ``dummy.*`` parameters say.
"""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

DUMMY = """#!{python}
import os, signal, sys, time
import yaml

args = sys.argv[sys.argv.index('--ros-args') + 1:]
name, values = None, {{}}
for i, a in enumerate(args):
    if a == '-r' and args[i + 1].startswith('__node:='):
        name = args[i + 1].split(':=', 1)[1]
    if a == '--params-file':
        doc = yaml.safe_load(open(args[i + 1]))
        values.update(doc['/**']['ros__parameters']['dummy'])
for i, a in enumerate(args):
    if a == '-p':
        node, rest = args[i + 1].split(':', 1)
        key, text = rest.split(':=', 1)
        if node == name and key.startswith('dummy.'):
            values[key[len('dummy.'):]] = yaml.safe_load(text)
log_dir = os.environ['DUMMY_LOG_DIR']


def event(text):
    with open(os.path.join(log_dir, name + '.events'), 'a') as f:
        f.write(text + '\\n')


def on_signal(signum, frame):
    signame = signal.Signals(signum).name
    event(signame)
    if signame in values['ignore'].split('+'):
        print(name + ' ignores ' + signame, flush=True)
        return
    print(name + ' stopping on ' + signame, flush=True)
    sys.stdout.write('last words without newline')
    sys.exit(0)


signal.signal(signal.SIGINT, on_signal)
signal.signal(signal.SIGTERM, on_signal)
print(values['banner'] + ' from ' + name, flush=True)
print(name + ' niceness ' + str(os.nice(0)), flush=True)
print(name + ' scheduler ' + ('fifo ' + str(os.sched_getparam(0).sched_priority)
                              if os.sched_getscheduler(0) == os.SCHED_FIFO else 'other'),
      flush=True)
print(name + ' warning on stderr', file=sys.stderr, flush=True)
with open(os.path.join(log_dir, name + '.pid.tmp'), 'w') as f:
    f.write(str(os.getpid()))
os.replace(os.path.join(log_dir, name + '.pid.tmp'), os.path.join(log_dir, name + '.pid'))
start = time.monotonic()
while values['exit_after'] < 0 or time.monotonic() - start < values['exit_after']:
    time.sleep(0.02)
sys.stdout.write(name + ' exits by itself')
sys.exit(values['exit_code'])
"""

PARAMS = """/**:
  ros__parameters:
    dummy:
      exit_after: -1.0    # s; negative: run until a signal
      exit_code: 0
      ignore: ''          # signals to ignore, e.g. SIGINT+SIGTERM
      banner: hello
"""


def make_dummies(tmp: Path) -> dict[str, str]:
    """Write the dummy executable and its parameter file; return the environment to use."""
    bin_dir = tmp / 'bin'
    bin_dir.mkdir()
    exe = bin_dir / 'dummy'
    exe.write_text(DUMMY.format(python=sys.executable))
    exe.chmod(0o755)
    (tmp / 'dummy.yaml').write_text(PARAMS)
    logs = tmp / 'logs'
    logs.mkdir()
    env = dict(os.environ)
    env['FLAPPING_FLIGHT_NODE_PATH'] = str(bin_dir)
    env['DUMMY_LOG_DIR'] = str(logs)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def write_graph(tmp: Path, nodes: list[dict], sigint_timeout: float = 2.0,
                sigterm_timeout: float = 2.0, name: str = 'graph.yaml') -> Path:
    """Write a graph of dummy nodes; each dict: name, required, parameters, nice, rt_priority."""
    lines = ['schema_version: 1', 'graph: dummies', 'shutdown:',
             f'  sigint_timeout: {sigint_timeout}', f'  sigterm_timeout: {sigterm_timeout}',
             'nodes:']
    for node in nodes:
        lines += [f'  - name: {node["name"]}',
                  f'    executable: {node.get("executable", "dummy")}',
                  f'    params: [{tmp / "dummy.yaml"}]',
                  f'    required: {"true" if node.get("required", True) else "false"}']
        for key in ('nice', 'rt_priority'):
            if key in node:
                lines.append(f'    {key}: {node[key]}')
        params = node.get('parameters', {})
        if params:
            lines.append('    parameters:')
            lines += [f'      {k}: {v!r}' if isinstance(v, str) else f'      {k}: {v}'
                      for k, v in params.items()]
    path = tmp / name
    path.write_text('\n'.join(lines) + '\n')
    return path


def start_launcher(graph: Path, env: dict[str, str], *extra: str) -> subprocess.Popen:
    """Start ``flapping-flight launch GRAPH`` as a process (text pipes)."""
    return subprocess.Popen([sys.executable, '-m', 'flapping_flight.cli', 'launch', str(graph),
                             *extra], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def wait_for_pids(logs: Path, names: list[str], timeout: float = 10.0) -> dict[str, int]:
    """Wait until every named dummy wrote its pid file; return the pids."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        files = {n: logs / f'{n}.pid' for n in names}
        if all(f.is_file() for f in files.values()):
            return {n: int(f.read_text()) for n, f in files.items()}
        time.sleep(0.02)
    raise AssertionError(f'dummies {names} did not start within {timeout} s')


def events(logs: Path, name: str) -> list[str]:
    """Return the signals dummy `name` received, in order."""
    path = logs / f'{name}.events'
    return path.read_text().split() if path.is_file() else []


def alive(pid: int) -> bool:
    """Return whether `pid` is a live process (a zombie counts as dead)."""
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(')', 1)[1].split()[0] != 'Z'


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM,
         timeout: float = 15.0) -> tuple[int, str, str, float]:
    """Send `sig` to the launcher; return (exit status, stdout, stderr, seconds to exit)."""
    t0 = time.monotonic()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err, time.monotonic() - t0


def kill_all(proc: subprocess.Popen, pids: dict[str, int] | None = None) -> None:
    """Clean up after a failed test: the launcher and every dummy it started."""
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=5.0)
    for pid in (pids or {}).values():
        if alive(pid):
            os.kill(pid, signal.SIGKILL)
