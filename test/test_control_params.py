"""Controller config: stack.yaml builds, bad values are named, the cores import no ROS/torch."""

import copy
import subprocess
import sys

from flapping_flight.config import ConfigError, load_params
from flapping_flight.control.params import controller_params, load_controller_params
import pytest


def _raw():
    raw = copy.deepcopy(load_params('stack', node='controller_node')['controller'])
    raw['arc']['gravity'] = load_params('sim')['sim']['gravity']
    return raw


def test_stack_yaml_builds():
    p = load_controller_params()
    assert p.arc.force_map.k_fz == 0.0165 and p.arc.residual.upper == (18.0, 3.0, 3.5, 0.15)
    assert p.arc.gravity == load_params('sim')['sim']['gravity']
    assert p.arc.output_upper == (18.0, 2.0, 2.5, 0.15)
    assert not any((p.arc.options.flappy_r12_bug, p.arc.options.flappy_thrust_unfloored,
                    p.arc.options.regressor_model_terms))


@pytest.mark.parametrize('edit, key', [
    (lambda m: m['arc']['altitude'].update(k_1z_typo=1.0), 'controller.arc.altitude.k_1z_typo'),
    (lambda m: m['arc']['altitude'].update(theta_initial=[0.02, 1.0, 0.0]),
     'controller.arc.altitude.theta_initial[0]'),
    (lambda m: m['arc']['attitude'].update(d_initial=[0.0, 0.0, 1.0]),
     'controller.arc.attitude.d_initial[2]'),
    (lambda m: m['arc']['lateral'].update(jerk_gains_x=[2.0, 4.0, 10.0]),
     'controller.arc.lateral.jerk_gains_x'),
    (lambda m: m['arc']['altitude'].update(k_eq=0.3), 'controller.arc.altitude.k_eq'),
    (lambda m: m['arc']['residual'].update(lower=[0.0, 3.0, -3.5, -0.15]),
     'controller.arc.residual'),
    (lambda m: m['arc']['filters'].update(position_cutoff=-2.0),
     'controller.arc.filters.position_cutoff'),
    (lambda m: m['arc']['options'].pop('flappy_r12_bug'), 'controller.arc.options.flappy_r12_bug'),
    (lambda m: m['reference']['figure8'].update(amplitude=[0.2]),
     'controller.reference.figure8.amplitude'),
    (lambda m: m['supervisor'].update(max_tilt='big'), 'controller.supervisor.max_tilt'),
    (lambda m: m.update(schema_version=2), 'controller.schema_version'),
    (lambda m: m['arc'].pop('gravity'), 'controller.arc.gravity'),
])
def test_bad_values_name_the_key(edit, key):
    raw = _raw()
    edit(raw)
    with pytest.raises(ConfigError) as info:
        controller_params(raw, 'stack.yaml')
    assert info.value.key == key and info.value.source == 'stack.yaml'


def test_missing_section_is_named(tmp_path):
    path = tmp_path / 'empty.yaml'
    path.write_text('controller_node:\n  ros__parameters:\n    other: 1\n')
    with pytest.raises(ConfigError, match='controller'):
        load_controller_params(path)


def test_cores_import_no_ros_or_torch():
    code = ('import sys; import flapping_flight.control, flapping_flight.reference; '
            'import flapping_flight.control.supervisor; '
            'print(sorted(m for m in ("rclpy", "torch", "numpy") if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True, timeout=60).stdout.strip()
    assert 'rclpy' not in out and 'torch' not in out
