"""ament_python packaging for flapping_flight (also a plain pip-installable distribution)."""

from glob import glob
import os

from setuptools import find_packages, setup

PACKAGE = 'flapping_flight'

# One console script per node (installed to lib/flapping_flight for `ros2 run`), plus the
# `flapping-flight` command. Keep this list the only place node executables are named.
NODE_SCRIPTS = [
    'recorder_node = flapping_flight.nodes.recorder_node:main',
    'sim_node = sim_node.nodes.sim_node:main',
    'marg_fusion_node = flapping_flight.nodes.marg_fusion_node:main',
    'position_fusion_node = flapping_flight.nodes.position_fusion_node:main',
    'controller_node = flapping_flight.nodes.controller_node:main',
    'hardware_bridge_node = sim_node.nodes.hardware_bridge_node:main',
    'policy_node = policy.nodes.policy_node:main',
    'node_container = flapping_flight.nodes.container:main',
]
CLI_SCRIPTS = [
    'flapping-flight = flapping_flight.cli:main',
]


def _data_files():
    files = [
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
    ]
    for folder in ('params', 'launch'):
        paths = sorted(p for p in glob(f'{folder}/**/*', recursive=True) if os.path.isfile(p))
        by_dir = {}
        for path in paths:
            by_dir.setdefault(os.path.dirname(path), []).append(path)
        files += [(f'share/{PACKAGE}/{d}', fs) for d, fs in sorted(by_dir.items())]
    return files


setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['flapping_flight*', 'sim_node*', 'policy*']),
    package_data={'policy': ['weights/*/*']},
    data_files=_data_files(),
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='flapping_flight developers',
    maintainer_email='flapping-flight@example.org',
    description='ROS 2 Jazzy flight stack and MuJoCo simulator for a 12 g flapping-wing robot',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={'console_scripts': NODE_SCRIPTS + CLI_SCRIPTS},
)
