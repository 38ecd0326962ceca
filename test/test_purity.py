"""Pure cores stay pure: importing them loads neither rclpy nor torch.

Each module or package is imported in a fresh interpreter, together with every submodule of a
package, and the interpreter reports which import first pulled a forbidden module in. The pure
packages that do not exist yet are skipped by looking at the file system; a present one that
fails to import, or imports rclpy or torch, fails.
"""

import json
from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parent.parent
FORBIDDEN = ('rclpy', 'torch')
PURE = (
    'flapping_flight.config',
    'flapping_flight.geometry',
    'flapping_flight.datatypes',
    'flapping_flight.interfaces',
    'flapping_flight.control',
    'flapping_flight.estimation',
    'flapping_flight.reference',
    'sim_node.plant',
    'sim_node.sensors',
)
TIMEOUT = 120.0

PROBE = """
import importlib, json, pkgutil, sys
forbidden = tuple(sys.argv[2:])
root = importlib.import_module(sys.argv[1])
names = [sys.argv[1]]
if hasattr(root, '__path__'):
    names += [m.name for m in pkgutil.walk_packages(root.__path__, root.__name__ + '.')]
culprits = {}
for name in names:
    importlib.import_module(name)
    for bad in forbidden:
        if bad in sys.modules and bad not in culprits:
            culprits[bad] = name
print(json.dumps({'imported': names, 'culprits': culprits}))
"""


def _exists(module: str) -> bool:
    path = ROOT.joinpath(*module.split('.'))
    return path.is_dir() or path.with_suffix('.py').is_file()


def _probe(module: str) -> dict:
    proc = subprocess.run([sys.executable, '-c', PROBE, module, *FORBIDDEN], cwd=ROOT,
                          capture_output=True, text=True, timeout=TIMEOUT)
    assert proc.returncode == 0, f'importing {module} failed:\n{proc.stderr}'
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize('module', PURE)
def test_pure_module_imports_no_rclpy_or_torch(module: str) -> None:
    if not _exists(module):
        pytest.skip(f'{module} does not exist yet')
    report = _probe(module)
    assert module in report['imported']
    assert not report['culprits'], (
        f'{module} is a pure core but importing it loaded: '
        + ', '.join(f'{bad} (first seen after importing {by})'
                    for bad, by in report['culprits'].items()))


def test_probe_detects_a_forbidden_import() -> None:
    # The check itself must be able to fail: an rclpy shell module does load rclpy.
    proc = subprocess.run([sys.executable, '-c', PROBE, 'rclpy.qos', *FORBIDDEN], cwd=ROOT,
                          capture_output=True, text=True, timeout=TIMEOUT)
    if proc.returncode != 0:
        pytest.skip('rclpy is not importable here')
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report['culprits'] == {'rclpy': 'rclpy.qos'}
