"""``flapping-flight launch sim`` with the real node executables that exist: start, stop, bag.

sim_node and recorder_node run as real processes on their own domain; the launcher's options
must reach them (the seed and mode in sim_node's start log), SIGINT must stop both cleanly
(the recorder closes its bag) and the bag must read back undamaged.
"""

from pathlib import Path
import time

from flapping_flight.bag.reader import BagReader
from flapping_flight.bringup import (find_executable, LaunchOptions, load_graph, plan,
                                     processes)
from nodes_graph import Launch
import pytest

DOMAIN_ID = 80
START_TIMEOUT = 30.0  # s; sim_node builds the MuJoCo model and may compile numba code
FIRST_TICKS = 0.01    # s sim: the recorded flight begins within this of t = 0


@pytest.mark.ros
def test_launch_sim_starts_and_stops_the_real_nodes(tmp_path: Path) -> None:
    bag = tmp_path / 'run.mcap'
    run = Launch('sim', '--only', 'sim_node', 'recorder_node', '--bag', str(bag), '--seed', '5',
                 '--mode', 'realtime', '--domain-id', str(DOMAIN_ID))
    try:
        ready, recording = run.wait_for(('[sim_node]', 'ready'),
                                        ('[recorder_node]', 'recording to'),
                                        timeout=START_TIMEOUT)
        # The launcher's --seed and --mode beat sim.yaml's own sim_node section.
        assert 'realtime plant ready' in ready and 'seed 5' in ready, ready
        assert str(bag) in recording
        code, seconds = run.stop(timeout=20.0)
    finally:
        run.kill()
    lines, text = run.lines, run.text()
    assert code == 0, text
    assert seconds < 5.0, f'stop took {seconds:.1f} s\n{text}'  # no escalation needed
    assert 'sim_node stopped (exit code 0)' in text
    assert 'recorder_node stopped (exit code 0)' in text
    assert 'SIGTERM' not in text.replace('SIGINT received', '')
    assert any(x.startswith('[recorder_node]') and 'closed' in x for x in lines), text
    reader = BagReader(bag)
    assert not reader.damaged


@pytest.mark.ros
def test_launch_sim_flies_the_installed_graph_and_records_it(tmp_path: Path) -> None:
    graph = load_graph('sim')
    installed = [n.name for n in graph.nodes if find_executable(n.executable) is not None]
    if 'controller_node' not in installed:
        pytest.skip('the flight stack nodes are not installed yet: nothing closes the loop')
    bag = tmp_path / 'flight.mcap'
    run = Launch('sim', '--only', *installed, '--bag', str(bag), '--domain-id',
                 str(DOMAIN_ID + 1))
    try:
        run.wait_for(('[sim_node]', 'controller seen: starting the plant'),
                     timeout=START_TIMEOUT)
        # Let the lockstep loop run for a while (the recorder subscribes within 0.5 s).
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            assert run.proc.poll() is None, run.text()
            time.sleep(0.1)
        code, seconds = run.stop(timeout=20.0)
    finally:
        run.kill()
    text = run.text()
    assert code == 0, text
    # Every process (the flight stack shares one) ended on the launcher's SIGINT, within its
    # wait (no SIGTERM, no SIGKILL).
    launched = processes(plan(graph, LaunchOptions(only=tuple(installed), record=True)))
    assert 'flight_stack' in [p.name for p in launched]
    for launch in launched:
        assert f'{launch.name} stopped (' in text, text
    assert 'sending SIGTERM' not in text and 'sending SIGKILL' not in text, text
    for name in ('sim_node', 'recorder_node'):
        assert f'{name} stopped (exit code 0)' in text, text
    reader = BagReader(bag)
    assert not reader.damaged
    counts = {name: info.message_count for name, info in reader.topics.items()}
    # The loop closed through separate processes: in lockstep every plant tick (/clock, reliable)
    # waited for a command (reliable), so the two counts match up to the pipelined tick, the
    # tick in flight at the stop and the few ms between the recorder's two unsubscriptions
    # (2 % + 3). The tick rate itself depends on the machine's load.
    assert counts.get('/clock', 0) >= 10, counts
    assert abs(counts['/clock'] - counts.get('/wingbeat_cmd', 0)) <= 0.02 * counts['/clock'] + 3, (
        counts, text)
    assert counts.get('/imu/data_raw', 0) > 0 and counts.get('/odom', 0) > 0, counts
    # Recorded, the plant starts once the recorder subscribes both processes' topics (sim_node's
    # node.await_recorder): the bag holds the flight from its first ticks (the IMU samples are
    # best effort). Before, the recorder at nice 10 saw one process 0.5-2.4 s late.
    imu = reader.read_arrays('/imu/data_raw').header_stamp_ns
    cmd = reader.read_arrays('/wingbeat_cmd').fields['data'][:, 4]
    assert imu.min() <= FIRST_TICKS * 1e9 and cmd.min() <= FIRST_TICKS, (imu.min(), cmd.min())
