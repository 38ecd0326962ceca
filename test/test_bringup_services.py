"""``flapping-flight trigger|takeoff|land|arm|disarm`` against a tiny Trigger server process.

The server answers escape/trigger, takeoff and disarm with success, land and arm with a
refusal; the exit status must follow (0 or 1), the response message must be printed, and
with no server the command must give up with status 2 within its timeout.
"""

import os
import subprocess
import sys
import time

import pytest

DOMAIN_ID = 83
EMPTY_DOMAIN_ID = 84

SERVER = """
import signal

from flapping_flight.interfaces import ARM, DISARM, ESCAPE_TRIGGER, LAND, TAKEOFF
import rclpy
from rclpy.signals import SignalHandlerOptions

ANSWERS = {ESCAPE_TRIGGER: (True, 'escape armed'), TAKEOFF: (True, 'taking off to 0.4 m'),
           LAND: (False, 'not flying: nothing to land'),
           ARM: (False, 'robot refused to arm: MAV_RESULT_DENIED'),
           DISARM: (True, 'robot disarmed')}
stop = []


def answer(success, message):
    def callback(request, response):
        response.success, response.message = success, message
        return response
    return callback


# Own signal handling and a bounded spin: rclpy's SIGTERM handling sometimes left this process
# sleeping after a served call (measured here), which would stall the test's teardown.
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node('trigger_server')
for service, (success, message) in ANSWERS.items():
    node.create_service(service.srv_type, service.name, answer(success, message))
print('ready', flush=True)
while not stop:
    rclpy.spin_once(node, timeout_sec=0.05)
node.destroy_node()
rclpy.shutdown()
"""


def _cli(*args: str, domain: int, timeout: float = 30.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    return subprocess.run([sys.executable, '-m', 'flapping_flight.cli', *args], env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope='module')
def server(tmp_path_factory: pytest.TempPathFactory):
    script = tmp_path_factory.mktemp('trigger') / 'server.py'
    script.write_text(SERVER)
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID))
    proc = subprocess.Popen([sys.executable, str(script)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == 'ready', proc.stderr.read()
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)


@pytest.mark.ros
@pytest.mark.parametrize('command, code, message', [
    ('trigger', 0, 'escape armed'),
    ('takeoff', 0, 'taking off to 0.4 m'),
    ('land', 1, 'not flying: nothing to land'),
    ('arm', 1, 'robot refused to arm: MAV_RESULT_DENIED'),
    ('disarm', 0, 'robot disarmed'),
])
def test_response_is_printed_and_sets_the_exit_status(server, command, code, message) -> None:
    done = _cli(command, '--timeout', '10', domain=DOMAIN_ID)
    assert done.returncode == code, done.stderr
    assert done.stdout.splitlines() == [message]


@pytest.mark.ros
def test_domain_id_option_selects_the_graph(server) -> None:
    # The environment points at an empty domain; --domain-id finds the server.
    done = _cli('trigger', '--domain-id', str(DOMAIN_ID), '--timeout', '10',
                domain=EMPTY_DOMAIN_ID)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == 'escape armed'


@pytest.mark.ros
def test_unavailable_service_exits_2_within_the_timeout() -> None:
    t0 = time.monotonic()
    done = _cli('land', '--timeout', '1.0', domain=EMPTY_DOMAIN_ID)
    seconds = time.monotonic() - t0
    assert done.returncode == 2
    assert done.stdout == ''
    assert 'service land (std_srvs/srv/Trigger) not available within 1 s' in done.stderr
    assert seconds < 10.0  # 1 s of waiting plus the interpreter's and rclpy's start
