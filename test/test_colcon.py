"""The package works for colcon users: a colcon build lays out what ``ros2 run`` looks for.

The source is copied into a temporary workspace ``src/`` and built there with colcon-core and
colcon-ros (from the venv; no ROS installation needed). colcon runs as ``python -m colcon`` on
this interpreter, so its extensions come from this environment's entry points and the installed
scripts get this interpreter in their shebang, with ``COLCON_HOME`` pointing into the temporary
folder so no user defaults (``~/.colcon/defaults.yaml``) apply.
"""

import json
import os
from pathlib import Path
import shutil
import stat
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = 'flapping_flight'
BUILD_TIMEOUT = 240.0
RUN_TIMEOUT = 60.0
# Top-level folders of the source tree that are not part of the package.
NOT_SOURCE = {'.git', '.venv', '.pytest_cache', 'build', 'install', 'log', 'bags', 'out'}

SCRIPTS = ('import json; from distutils.core import run_setup; '
           "print(json.dumps(run_setup('setup.py', stop_after='init').entry_points))")
# What `ros2 run flapping_flight <exe>` does: find the prefix through the ament index, then
# list the executables in <prefix>/lib/<package>.
ROS2_RUN_LOOKUP = (
    'import json, os, sys; '
    'from ament_index_python.packages import get_package_prefix; '
    'import flapping_flight; '
    'prefix = get_package_prefix(sys.argv[1]); '
    "lib = os.path.join(prefix, 'lib', sys.argv[1]); "
    'exes = sorted(f for f in os.listdir(lib) if os.access(os.path.join(lib, f), os.X_OK)); '
    "print(json.dumps({'prefix': prefix, 'exes': exes, 'module': flapping_flight.__file__}))")


def _ignore(folder: str, names: list[str]) -> set[str]:
    ignored = {n for n in names if n == '__pycache__' or n.endswith('.egg-info')}
    if Path(folder).resolve() == ROOT:
        ignored |= NOT_SOURCE & set(names)
    return ignored


def _clean_env(tmp: Path) -> dict[str, str]:
    # No COLCON_* setting of the caller (defaults file, home, prefix path) reaches the build;
    # a sourced ROS environment (PYTHONPATH, AMENT_PREFIX_PATH) is kept.
    env = {k: v for k, v in os.environ.items() if not k.startswith('COLCON_')}
    env['COLCON_HOME'] = str(tmp / 'colcon_home')
    env['PYTHONDONTWRITEBYTECODE'] = '1'
    return env


def _declared_console_scripts() -> list[str]:
    out = subprocess.run([sys.executable, '-c', SCRIPTS], cwd=ROOT, capture_output=True,
                         text=True, timeout=RUN_TIMEOUT, check=True).stdout
    entries = json.loads(out.strip().splitlines()[-1]).get('console_scripts', [])
    return sorted(entry.split('=')[0].strip() for entry in entries)


@pytest.fixture(scope='module')
def colcon_build(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Build the package with colcon in a temporary workspace; return its folders."""
    tmp = tmp_path_factory.mktemp('colcon_ws')
    src = tmp / 'src' / PACKAGE
    shutil.copytree(ROOT, src, ignore=_ignore, symlinks=True)
    paths = {'ws': tmp, 'src': src, 'build': tmp / 'build', 'install': tmp / 'install',
             'log': tmp / 'log'}
    cmd = [sys.executable, '-m', 'colcon', '--log-base', str(paths['log']), 'build',
           '--base-paths', str(tmp / 'src'), '--build-base', str(paths['build']),
           '--install-base', str(paths['install']), '--executor', 'sequential',
           '--event-handlers', 'console_direct+']
    proc = subprocess.run(cmd, cwd=tmp, env=_clean_env(tmp), capture_output=True, text=True,
                          timeout=BUILD_TIMEOUT)
    assert proc.returncode == 0, (
        f'colcon build failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}')
    assert f'Finished <<< {PACKAGE}' in proc.stdout, proc.stdout
    paths['prefix'] = paths['install'] / PACKAGE
    return paths


def _sourced_env(paths: dict[str, Path]) -> dict[str, str]:
    """Return the environment `source install/setup.bash` gives for this package."""
    prefix = paths['prefix']
    site = prefix / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}'
    env = _clean_env(paths['ws'])
    for var, path in (('AMENT_PREFIX_PATH', prefix), ('PYTHONPATH', site / 'site-packages')):
        env[var] = os.pathsep.join(p for p in (str(path), env.get(var)) if p)
    return env


def test_colcon_installs_ament_index_marker_and_manifest(colcon_build: dict[str, Path]) -> None:
    share = colcon_build['prefix'] / 'share'
    marker = share / 'ament_index' / 'resource_index' / 'packages' / PACKAGE
    assert marker.is_file(), f'missing ament index marker {marker}'
    manifest = share / PACKAGE / 'package.xml'
    assert manifest.read_bytes() == (ROOT / 'package.xml').read_bytes()


def test_colcon_installs_every_params_and_launch_file(colcon_build: dict[str, Path]) -> None:
    share = colcon_build['prefix'] / 'share' / PACKAGE
    yamls = sorted((ROOT / 'params').glob('*.yaml'))
    assert yamls, 'params/ holds no YAML file'
    for folder in ('params', 'launch'):
        for source in sorted((ROOT / folder).rglob('*')):
            if not source.is_file() or '__pycache__' in source.parts:
                continue
            rel = source.relative_to(ROOT)
            installed = share / rel
            assert installed.is_file(), f'{rel} not installed under share/{PACKAGE}'
            assert installed.read_bytes() == source.read_bytes(), f'{rel} differs when installed'


def test_colcon_installs_an_executable_per_console_script(
        colcon_build: dict[str, Path]) -> None:
    declared = _declared_console_scripts()
    assert 'flapping-flight' in declared
    lib = colcon_build['prefix'] / 'lib' / PACKAGE
    for name in declared:
        exe = lib / name
        assert exe.is_file(), f'console script {name!r} not installed as {exe}'
        assert exe.stat().st_mode & stat.S_IXUSR, f'{exe} is not executable'
    # Looked up the way `ros2 run` does, through the ament index of the sourced install space.
    proc = subprocess.run([sys.executable, '-c', ROS2_RUN_LOOKUP, PACKAGE],
                          cwd=colcon_build['ws'], env=_sourced_env(colcon_build),
                          capture_output=True, text=True, timeout=RUN_TIMEOUT)
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    assert Path(found['prefix']) == colcon_build['prefix']
    assert set(declared) <= set(found['exes']), found
    # The sourced environment imports the installed copy, not the source tree.
    assert Path(found['module']).is_relative_to(colcon_build['prefix']), found['module']


def test_installed_command_runs(colcon_build: dict[str, Path]) -> None:
    exe = colcon_build['prefix'] / 'lib' / PACKAGE / 'flapping-flight'
    assert exe.is_file(), f'{exe} not installed'
    proc = subprocess.run([str(exe), '--help'], cwd=colcon_build['ws'],
                          env=_sourced_env(colcon_build), capture_output=True, text=True,
                          timeout=RUN_TIMEOUT)
    assert proc.returncode == 0, f'{exe} --help failed:\n{proc.stdout}\n{proc.stderr}'
    assert proc.stdout.startswith('usage: flapping-flight'), proc.stdout
