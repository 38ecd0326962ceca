"""Behaviour of flapping_flight.config: ROS parameter files to validated frozen dataclasses."""

import dataclasses
from pathlib import Path

from flapping_flight import config
from flapping_flight.config import build, ConfigError, flatten, load_params, spec, unflatten
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
SOURCE = '/fake/params/example.yaml'


@dataclasses.dataclass(frozen=True, slots=True)
class Gains:
    kp: float = spec(unit='1/s', doc='proportional gain', lo=0.0, hi=100.0)
    axes: tuple[float, float, float] = spec(unit='m', doc='per-axis value', lo=-1.0, hi=1.0)
    scale: tuple[float, ...] = spec(unit='-', doc='any number of factors', default=(1.0,))


@dataclasses.dataclass(frozen=True, slots=True)
class Example:
    name: str = spec(doc='label')
    count: int = spec(doc='how many', lo=1)
    enabled: bool = spec(doc='switch')
    mode: str = spec(doc='one of two', choices=('substep', 'control_hold'))
    gains: Gains = spec(doc='nested section')
    limit: float | None = spec(unit='m', doc='optional bound', default=None, lo=0.0)
    rate: float = spec(unit='Hz', doc='with a default', default=500.0, lo=0.0)


def _good() -> dict:
    return {
        'name': 'bird', 'count': 3, 'enabled': True, 'mode': 'substep',
        'gains': {'kp': 2, 'axes': [0.1, -0.2, 0.3], 'scale': [1.0, 2.0]},
    }


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _expect_error(mapping: object, key: str, fragment: str) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        build(Example, mapping, SOURCE)
    err = info.value
    assert err.source == SOURCE
    assert err.key == key
    assert SOURCE in str(err) and repr(key) in str(err)
    assert fragment in err.problem, err.problem
    return err


def test_build_converts_and_freezes() -> None:
    cfg = build(Example, _good(), SOURCE)
    assert cfg.gains.kp == 2.0 and isinstance(cfg.gains.kp, float)
    assert cfg.gains.axes == (0.1, -0.2, 0.3)
    assert cfg.gains.scale == (1.0, 2.0)
    assert cfg.limit is None and cfg.rate == 500.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.count = 4  # type: ignore[misc]


def test_optional_field_accepts_a_value_and_checks_it() -> None:
    assert build(Example, {**_good(), 'limit': 0.5}, SOURCE).limit == 0.5
    _expect_error({**_good(), 'limit': -0.5}, 'limit', 'expected >= 0.0')


def test_unknown_key_names_file_and_dotted_key() -> None:
    data = _good()
    data['gains']['kd'] = 1.0
    err = _expect_error(data, 'gains.kd', 'unknown key')
    assert 'kp' in err.problem  # lists what is expected


def test_non_string_key_is_reported_not_crashed_on() -> None:
    # YAML 1.1 turns an unquoted `on:` into the boolean True.
    data = _good()
    data['gains'].update(yaml.safe_load('on: 1.0'))
    _expect_error(data, 'gains.True', 'key is not a string')


def test_missing_key_names_dotted_key() -> None:
    data = _good()
    del data['gains']['kp']
    _expect_error(data, 'gains.kp', 'missing')
    data = _good()
    del data['count']
    _expect_error(data, 'count', 'missing')


@pytest.mark.parametrize('key, value, fragment', [
    ('count', 2.0, 'expected an integer'),
    ('count', True, 'expected an integer'),
    ('enabled', 1, 'expected true or false'),
    ('name', 5, 'expected a string'),
    ('mode', 'fast', "expected one of ['substep', 'control_hold']"),
    ('gains', [1.0], 'expected a mapping'),
])
def test_wrong_type_names_dotted_key(key: str, value: object, fragment: str) -> None:
    _expect_error({**_good(), key: value}, key, fragment)


@pytest.mark.parametrize('gains, key, fragment', [
    ({'kp': 'fast'}, 'gains.kp', 'expected a number'),
    ({'kp': False}, 'gains.kp', 'expected a number'),
    ({'kp': float('nan')}, 'gains.kp', 'expected a finite number'),
    ({'kp': float('inf')}, 'gains.kp', 'expected a finite number'),
    ({'kp': 100.5}, 'gains.kp', 'expected <= 100.0'),
    ({'kp': -1e-9}, 'gains.kp', 'expected >= 0.0'),
    ({'axes': [0.1, 0.2]}, 'gains.axes', 'expected 3 values, got 2'),
    ({'axes': 0.1}, 'gains.axes', 'expected a list'),
    ({'axes': [0.1, 2.0, 0.3]}, 'gains.axes[1]', 'expected <= 1.0'),
    ({'scale': [1.0, 'x']}, 'gains.scale[1]', 'expected a number'),
])
def test_bad_nested_value_names_dotted_key(gains: dict, key: str, fragment: str) -> None:
    data = _good()
    data['gains'].update(gains)
    _expect_error(data, key, fragment)


def test_range_bounds_are_inclusive() -> None:
    data = _good()
    data['gains'].update(kp=100.0, axes=[-1.0, 1.0, 0.0])
    cfg = build(Example, data, SOURCE)
    assert cfg.gains.kp == 100.0 and cfg.gains.axes == (-1.0, 1.0, 0.0)
    assert build(Example, {**_good(), 'count': 1}, SOURCE).count == 1
    _expect_error({**_good(), 'count': 0}, 'count', 'expected >= 1')


def test_unsupported_field_type_is_a_programming_error() -> None:
    @dataclasses.dataclass(frozen=True)
    class Odd:
        items: list = dataclasses.field(default_factory=list)

    with pytest.raises(TypeError, match='unsupported config field type'):
        build(Odd, {'items': [1]}, SOURCE)


def test_malformed_yaml_names_the_file(tmp_path: Path) -> None:
    path = _write(tmp_path, 'broken.yaml', '/**:\n  ros__parameters:\n    a: [1, 2\n')
    with pytest.raises(ConfigError) as info:
        load_params(path)
    assert str(path) in str(info.value) and 'not valid YAML' in str(info.value)


@pytest.mark.parametrize('text, key', [
    ('', '<file>'),
    ('- 1\n- 2\n', '<file>'),
    ('node_a:\n  gain: 1.0\n', 'node_a'),
    ('node_a:\n  ros__parameters: [1, 2]\n', 'node_a.ros__parameters'),
])
def test_not_ros_parameter_form_names_file_and_section(tmp_path: Path, text: str,
                                                       key: str) -> None:
    path = _write(tmp_path, 'odd.yaml', text)
    with pytest.raises(ConfigError) as info:
        load_params(path)
    assert info.value.source == str(path) and info.value.key == key


ROS_FORM = """\
/**:
  ros__parameters:
    common: {rate: 500.0, frame: world}
    gains: {kp: 1.0, ki: 0.1}
node_a:
  ros__parameters:
    gains: {kp: 2.0}
    only_a: true
/node_b:
  ros__parameters:
    gains: {ki: 0.5}
    common: {frame: map}
node_c:
  ros__parameters:
    gains: {kp: 9.0}
"""


def test_ros_form_merges_wildcard_then_node_section(tmp_path: Path) -> None:
    path = _write(tmp_path, 'graph.yaml', ROS_FORM)
    assert load_params(path, node='node_a') == {
        'common': {'rate': 500.0, 'frame': 'world'},
        'gains': {'kp': 2.0, 'ki': 0.1},  # merged key by key, not replaced
        'only_a': True,
    }
    # A section written with the leading slash matches the bare node name.
    assert load_params(path, node='node_b') == {
        'common': {'rate': 500.0, 'frame': 'map'},
        'gains': {'kp': 1.0, 'ki': 0.5},
    }
    # A node with no section of its own gets the wildcard section alone.
    assert load_params(path, node='other') == {
        'common': {'rate': 500.0, 'frame': 'world'},
        'gains': {'kp': 1.0, 'ki': 0.1},
    }
    # node=None merges every section in file order: later sections win.
    merged = load_params(path)
    assert merged['gains'] == {'kp': 9.0, 'ki': 0.5}
    assert merged['common'] == {'rate': 500.0, 'frame': 'map'} and merged['only_a'] is True


def test_resolve_finds_bare_names_in_params_dir(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    _write(tmp_path, 'mine.yaml', '/**:\n  ros__parameters:\n    x: 1.5\n')
    monkeypatch.setenv(config.ENV_PARAMS_DIR, str(tmp_path))
    monkeypatch.chdir(tmp_path.parent)
    assert config.params_dir() == tmp_path
    assert load_params('mine') == {'x': 1.5}
    assert load_params('mine.yaml') == {'x': 1.5}
    with pytest.raises(FileNotFoundError, match='absent'):
        config.resolve('absent')


def test_params_dir_defaults_to_the_source_tree(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(config.ENV_PARAMS_DIR, raising=False)
    assert config.params_dir() == ROOT / 'params'


def test_params_hash_tracks_file_bytes(tmp_path: Path) -> None:
    path = _write(tmp_path, 'a.yaml', '/**:\n  ros__parameters:\n    x: 1.0\n')
    first = config.params_hash(path)
    assert len(first) == 16 and first == config.params_hash(path)
    path.write_text('/**:\n  ros__parameters:\n    x: 1.5\n')
    assert config.params_hash(path) != first


def test_flatten_and_unflatten_are_inverse() -> None:
    nested = {'a': {'b': {'c': 1.0, 'd': [1, 2]}, 'e': 'x'}, 'f': True}
    flat = flatten(nested)
    assert flat == {'a.b.c': 1.0, 'a.b.d': [1, 2], 'a.e': 'x', 'f': True}
    assert unflatten(flat) == nested


#: Graph descriptions (graph_*.yaml) are not ROS parameter files: the launcher reads them.
GRAPH_FILES = sorted((ROOT / 'params').glob('graph_*.yaml'))
PARAM_FILES = sorted(set((ROOT / 'params').glob('*.yaml')) - set(GRAPH_FILES))


@pytest.mark.parametrize('path', GRAPH_FILES, ids=lambda p: p.name)
def test_every_graph_description_loads(path: Path) -> None:
    from flapping_flight.bringup import load_graph
    graph = load_graph(path)
    assert graph.nodes, f'{path.name} names no node'


def test_params_folder_has_the_core_files() -> None:
    names = {p.name for p in PARAM_FILES}
    assert {'vehicle.yaml', 'sim.yaml', 'stack.yaml'} <= names


@pytest.mark.parametrize('path', PARAM_FILES, ids=lambda p: p.name)
def test_every_params_file_loads_and_round_trips(path: Path) -> None:
    merged = load_params(path)
    assert merged, f'{path} has no parameters'
    assert unflatten(flatten(merged)) == merged
    # Every section on its own is in ROS form.
    doc = yaml.safe_load(path.read_text())
    for section in doc:
        node = None if section == '/**' else str(section).lstrip('/')
        assert load_params(path, node=node), f'{path.name}: section {section} is empty'
    flat = flatten(merged)
    # STYLE.md 4.4: a config file carries a schema_version, so a reader can reject a file
    # written for another layout.
    versions = [v for k, v in flat.items() if k.split('.')[-1] == 'schema_version']
    assert versions and all(isinstance(v, int) for v in versions), (
        f'{path.name} has no integer schema_version')
    for key, value in flat.items():
        # A null has no ROS parameter type (and an empty list no element type).
        assert value is not None and value != [], f'{path.name}: {key} has no value'
