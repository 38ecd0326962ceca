"""Shared pytest setup: DDS isolation of each test process and the `ros` marker.

Every test process gets its own ROS domain (100-199, from its pid) with discovery limited to
localhost, so parallel runs on one machine never see each other's nodes. A test that needs a
fixed domain sets ``ROS_DOMAIN_ID`` itself (``monkeypatch.setenv``) from its assigned range.
Tests marked ``@pytest.mark.ros`` are skipped when rclpy is not installed. The default per-test
timeout (pytest-timeout) is set in setup.cfg ``[tool:pytest]``. The `damon_stopped` fixture
stops DAMON's page reclaim for a module of wall-clock-bound tests (as test/bridge_flight.py does
for each flight).
"""

import importlib.util
import os
import sys

from flapping_flight.realtime import paused_damon, stopped_note
import pytest

GENERIC_DOMAIN_FIRST = 100
GENERIC_DOMAIN_COUNT = 100


def generic_domain_id(pid: int) -> int:
    """Return the ROS domain id of the test process with this pid (100-199)."""
    return GENERIC_DOMAIN_FIRST + pid % GENERIC_DOMAIN_COUNT


def pytest_configure(config: pytest.Config) -> None:
    """Isolate DDS before any test module or subprocess can start a ROS context."""
    os.environ['ROS_DOMAIN_ID'] = str(generic_domain_id(os.getpid()))
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.pop('ROS_STATIC_PEERS', None)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip the tests marked ``ros`` when rclpy cannot be found."""
    if importlib.util.find_spec('rclpy') is not None:
        return
    skip = pytest.mark.skip(reason='rclpy is not installed (ROS 2 Jazzy runtime missing)')
    for item in items:
        if item.get_closest_marker('ros') is not None:
            item.add_marker(skip)


@pytest.fixture(scope='session')
def ros_domain_id() -> int:
    """Return the ROS domain id this test process uses."""
    return int(os.environ['ROS_DOMAIN_ID'])


@pytest.fixture(scope='module')
def damon_stopped(request: pytest.FixtureRequest):
    """Stop the page-reclaiming DAMON kdamonds we may stop for this module; start them after.

    Their reclaim takes up to 50 ms of CPU a second from wall-clock-bound tests, and starved by
    real-time tasks runs above them (`flapping_flight.realtime`); stderr names what was stopped.
    """
    with paused_damon() as stopped:
        if stopped:
            sys.stderr.write(stopped_note(stopped, request.module.__name__) + '\n')
        yield stopped
