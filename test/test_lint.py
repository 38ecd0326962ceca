"""Lint as tests, the ament way (ros2/examples' test_flake8.py and test_pep257.py).

Both linters read the repository's configuration in setup.cfg: ``[flake8]`` (ament_flake8's own
settings: 99 columns, Google import order, single quotes) and ``[pydocstyle]`` (the pep257
convention with ament's ignores). ament_pep257 drops pydocstyle's property decorators when it
calls ``pydocstyle.check``, so it holds a ``@property`` docstring ("The simulated time [s].") to
the imperative mood that pydocstyle itself, and flake8-docstrings, exempt properties from; the
test passes them back so both tools agree.
"""

import configparser
from pathlib import Path

from ament_flake8.main import main_with_errors
import ament_pep257.main
from pydocstyle import check
from pydocstyle.config import ConfigurationParser
import pytest

ROOT = Path(__file__).resolve().parent.parent
SETUP_CFG = ROOT / 'setup.cfg'
LINTED = ('flapping_flight', 'sim_node', 'policy', 'test', 'bench', 'launch', 'setup.py')


def _paths() -> list[str]:
    # Git keeps no empty folder, so bench/ or launch/ may be absent on a fresh clone.
    return [p for p in LINTED if (ROOT / p).exists()]


@pytest.mark.linter
def test_flake8(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    rc, errors = main_with_errors(argv=['--config', str(SETUP_CFG), *_paths()])
    assert rc == 0, f'flake8 found {len(errors)} problem(s):\n' + '\n'.join(errors)


@pytest.mark.linter
def test_pep257(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(ROOT)
    cfg = configparser.ConfigParser()
    cfg.read(SETUP_CFG)
    section = cfg['pydocstyle']
    ignores = [code.strip() for code in section['add-ignore'].split(',') if code.strip()]
    properties = set(ConfigurationParser.DEFAULT_PROPERTY_DECORATORS.split(','))

    def check_with_properties(filenames: list[str], **kwargs: object) -> object:
        kwargs.setdefault('property_decorators', properties)
        return check(filenames, **kwargs)

    monkeypatch.setattr(ament_pep257.main, 'check', check_with_properties)
    # Paths first: --add-ignore takes every argument after it.
    argv = [*_paths(), '--convention', section['convention'], '--add-ignore', *ignores]
    rc = ament_pep257.main.main(argv=argv)
    problems = capsys.readouterr().err  # ament_pep257 prints one line per problem there
    assert rc == 0, 'pep257 found problems:\n' + problems
