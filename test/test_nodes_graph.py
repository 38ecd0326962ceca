"""The flight graph as real processes in lockstep: sim_node + the three flight-stack nodes.

One flight (module fixture) on ROS domain 70: take off (service), hover, move the hover point
(setpoint topic), arm the policy residual input (maneuver service) while this test answers every
odom with a residual as a policy node would, disarm it, inject malformed and NaN commands on
wingbeat_cmd, then SIGKILL the controller. Checked against the ROS-free `ClosedLoop` with the
same seed and the same request times (read from the replies and logs):

* the ground truth is identical, tick by tick, bit for bit (same code on the same inputs: the
  nodes carry every number through float64 fields and nanosecond stamps, and the tick assembly
  and the /clock ordering of mocap poses make delivery order irrelevant);
* the bad commands are rejected and counted by the sim and change nothing;
* with the controller gone, the sim logs the command loss and applies ``motors_off``: the robot
  falls to the floor.

The lockstep graph rate (sim seconds per wall second, all four nodes and this probe running) is
measured over the hover and printed.
"""

from __future__ import annotations

import math
from pathlib import Path
import re
import time

from flapping_flight.config import load_params
from flapping_flight.control import TELEMETRY_LABELS
from flapping_flight.interfaces import (DIAGNOSTICS, GROUND_TRUTH, IMU_FUSED, MANEUVER, ODOM,
                                        POLICY_RESIDUAL, qos_profile, SETPOINT, TAKEOFF,
                                        WINGBEAT_CMD)
from flapping_flight.nodes import convert
from flapping_flight.stack import load_stack_config
from nodes_graph import Probe, Processes
import numpy as np
import pytest
from sim_node.lockstep import ClosedLoop
from sim_node.plant import load_plant_config

pytestmark = pytest.mark.ros
DOMAIN = 70
STACK_NODES = ('marg_fusion_node', 'position_fusion_node', 'controller_node')
START = 60.0       # s wall: bound on process start-up (imports, numba cache, discovery)
FLIGHT = 120.0     # s wall: bound on any flight phase
T_TAKEOFF = 1.0    # s sim: takeoff request after the MARG has aligned on the ground
SETPOINT_DX = 0.03     # m: hover point moved along x
MANEUVER_TIME = 0.3    # s sim with the residual input armed
HOLD_AFTER = 0.5       # s sim of hover after the bad commands
COMMAND_TIMEOUT = 4.0  # s wall: sim_node's wait for a command before its loss policy
START_DELAY = 3.0      # s wall: sim_node's wait after the controller appears (discovery)
STAMP = re.compile(r'\(t=([0-9.]+) s\)')


def residual_of(t: float) -> tuple[float, float, float, float]:
    """Return the test policy's residual for the estimate stamped t (a known function of t)."""
    return (0.4 * math.cos(20.0 * t), 0.05, -0.05 * math.sin(10.0 * t), 0.0)


def _stamp(message: str) -> float:
    match = STAMP.search(message)
    assert match, message
    return float(match.group(1))


class _Flight:
    """What the flight recorded."""

    def __init__(self) -> None:
        self.gt: dict[int, tuple] = {}
        self.gt_wall: list[tuple[float, float]] = []
        self.diag: list[tuple[str, str, dict]] = []
        self.odom_seen: list[float] = []
        self.t_armed: float | None = None
        self.t_disarmed: float | None = None
        self.residuals_sent = 0
        self.events: dict[str, float] = {}
        self.logs: dict[str, str] = {}
        self.codes: dict[str, int] = {}
        self.bad_sent = 0
        self.t_bad: float = 0.0
        self.t_kill: float = 0.0
        self.rtf = 0.0

    def now(self) -> float:
        return max(self.gt, default=0) * 1e-9


@pytest.fixture(scope='module')
def flight(tmp_path_factory) -> _Flight:
    log_dir = Path(tmp_path_factory.mktemp('graph'))
    rec = _Flight()
    procs = Processes(DOMAIN, log_dir)
    probe = Probe(DOMAIN)
    node = probe.node
    residual_pub = node.create_publisher(POLICY_RESIDUAL.msg_type, POLICY_RESIDUAL.name,
                                         qos_profile(POLICY_RESIDUAL.qos))
    bad_pub = node.create_publisher(WINGBEAT_CMD.msg_type, WINGBEAT_CMD.name,
                                    qos_profile(WINGBEAT_CMD.qos))
    setpoint_pub = node.create_publisher(SETPOINT.msg_type, SETPOINT.name,
                                         qos_profile(SETPOINT.qos))

    def on_gt(msg) -> None:
        t, p, q, v, w = convert.odometry_fields(msg)
        rec.gt[round(t * 1e9)] = (p, q, v, w)
        rec.gt_wall.append((time.monotonic(), t))

    def send_residuals() -> None:
        # A policy answers each estimate from the arming tick on with a residual stamped with it.
        if rec.t_armed is None:
            return
        for t in rec.odom_seen:
            if t >= rec.t_armed and (rec.t_disarmed is None or t < rec.t_disarmed):
                residual_pub.publish(convert.command_msg(residual_of(t), t))
                rec.residuals_sent += 1
        rec.odom_seen.clear()

    def on_odom(msg) -> None:
        rec.odom_seen.append(convert.from_stamp(msg.header.stamp))
        if len(rec.odom_seen) > 50:
            del rec.odom_seen[0]
        send_residuals()

    def on_diag(msg) -> None:
        for s in msg.status:
            rec.diag.append((s.name, s.message, {kv.key: kv.value for kv in s.values}))

    probe.subscribe(GROUND_TRUTH, on_gt, depth=2000)
    probe.subscribe(ODOM, on_odom, depth=2000)
    probe.subscribe(DIAGNOSTICS, on_diag)
    try:
        for name in STACK_NODES:
            # A generous residual wait: this probe, sharing the loaded machine, is the policy.
            extra = ('-p', 'node.residual_wait:=1.0') if name == 'controller_node' else ()
            procs.start(name, '-p', 'use_sim_time:=true', *extra)
        probe.wait_for(lambda: all(node.count_publishers(t.name) for t in (
            IMU_FUSED, ODOM, WINGBEAT_CMD)), START, 'flight-stack nodes up')
        # The loss policy needs the timeout; 4 s rides out a stall of this loaded machine. The
        # plant starts START_DELAY after it sees the controller: its sensor writers must have
        # matched the fusion nodes' readers by then, or the first ticks are lost.
        procs.start('sim_node', '-p', f'node.command_timeout:={COMMAND_TIMEOUT}', '-p',
                    f'node.start_delay:={START_DELAY}')
        probe.wait_for(lambda: rec.now() >= T_TAKEOFF, START + FLIGHT, 'plant running')
        reply = probe.call(TAKEOFF)
        assert reply.success, reply.message
        rec.events['takeoff'] = _stamp(reply.message)
        assert procs.wait_log('controller_node', 'mode HOVER', FLIGHT), \
            procs.log('controller_node')
        wall0, sim0 = time.monotonic(), rec.now()
        probe.wait_for(lambda: rec.now() >= sim0 + 0.3, FLIGHT, 'hover')
        rec.rtf = (rec.now() - sim0) / (time.monotonic() - wall0)
        # The hover point moves 3 cm along x (latched setpoint, yaw 0).
        goal = (SETPOINT_DX, 0.0, 0.4)
        setpoint_pub.publish(convert.setpoint_msg(rec.now(), goal, 0.0))
        assert procs.wait_log('controller_node', 'setpoint (0.030', FLIGHT)
        line = [x for x in procs.log('controller_node').splitlines() if 'setpoint (' in x][0]
        assert 'moving' in line, line
        rec.events['setpoint'] = _stamp(line)
        # The residual input: armed, answered for MANEUVER_TIME, disarmed.
        reply = probe.call(MANEUVER, MANEUVER.srv_type.Request(data=True))
        assert reply.success, reply.message
        with probe.lock:
            rec.t_armed = _stamp(reply.message)
            send_residuals()
        probe.wait_for(lambda: rec.now() >= rec.t_armed + MANEUVER_TIME, FLIGHT, 'maneuver')
        reply = probe.call(MANEUVER, MANEUVER.srv_type.Request(data=False))
        assert reply.success, reply.message
        with probe.lock:
            rec.t_disarmed = _stamp(reply.message)
        # Bad commands: NaN, inf and a wrong length, stamped as the next ticks' would be.
        with probe.lock:
            t = rec.now()
        bad = [[math.nan, 0.0, 0.0, 0.0, t + 0.004], [12.0, math.inf, 0.0, 0.0, t + 0.006],
               [12.0, 0.0, 0.0, t + 0.008]]
        for values in bad:
            msg = convert.labelled_array_msg(values, convert.STAMPED_LABELS)
            bad_pub.publish(msg)
        rec.bad_sent, rec.t_bad = len(bad), t
        probe.wait_for(lambda: rec.now() >= t + HOLD_AFTER, FLIGHT, 'hover after bad input')
        # The controller dies: the sim times out, logs it and applies its loss policy.
        with probe.lock:
            rec.t_kill = rec.now()
        procs.kill('controller_node')
        assert procs.wait_log('sim_node', 'no wingbeat_cmd answering', FLIGHT), \
            procs.log('sim_node')
        probe.wait_for(lambda: rec.gt[max(rec.gt)][0][2] < 0.05, FLIGHT, 'fall to the floor')
        t_fallen = rec.now()
        probe.wait_for(lambda: any(d[0] == 'sim_node' and d[2].get('sim_time', '0') and
                                   float(d[2]['sim_time']) > t_fallen for d in rec.diag),
                       FLIGHT, 'sim diagnostics after the fall')
    finally:
        rec.codes = procs.close()
        probe.close()
        rec.logs = {name: procs.log(name) for name in procs.procs}
    print(f'\ngraph_lockstep_rtf: {rec.rtf:.3f} (sim s per wall s, sim_node + 3 stack nodes + '
          f'probe, hover)')
    return rec


def _replay(rec: _Flight) -> ClosedLoop:
    """Fly the ROS-free loop with the same seed and the flight's request times; return it."""
    node = load_params('sim', node='sim_node')['node']
    loop = ClosedLoop(load_plant_config(), load_stack_config(), seed=node['seed'],
                      randomize=node['randomize'], sensor_noise=node['sensor_noise'],
                      pipeline=node['pipeline'])

    def residual(t, _out):
        return residual_of(t) if rec.t_armed <= t < rec.t_disarmed else None

    loop.residual_source = residual
    ev = {k: round(v * 1e9) for k, v in rec.events.items()}
    armed, disarmed = round(rec.t_armed * 1e9), round(rec.t_disarmed * 1e9)
    end = round(rec.t_kill * 1e9)
    while round(loop.t * 1e9) < end:
        loop.step()
        ns = round(loop.t * 1e9)
        sup = loop.supervisor
        if ns == ev['takeoff']:
            assert sup.takeoff(loop.t)[0]
        if ns == ev['setpoint']:
            assert sup.set_setpoint(loop.t, (SETPOINT_DX, 0.0, 0.4), 0.0)[0]
        if ns == armed:
            sup.set_maneuver(True)
        if ns == disarmed:
            sup.set_maneuver(False)
    return loop


def test_ground_truth_equals_the_ros_free_loop(flight: _Flight) -> None:
    # Precondition: the fusion nodes saw the plant from its first tick (discovery was done).
    first = 'first tick: t=0.002 s'
    assert first in flight.logs['marg_fusion_node'], flight.logs['marg_fusion_node']
    assert first in flight.logs['position_fusion_node'], flight.logs['position_fusion_node']
    late = [float(t) for t in re.findall(r'fused tick t=([0-9.]+) s arrived after it',
                                         flight.logs['position_fusion_node'])]
    assert not [t for t in late if t < flight.t_kill], late
    loop = _replay(flight)
    log = loop.log.arrays()
    t_ns = np.round(log['t'] * 1e9).astype(np.int64)
    got = [(i, flight.gt[k]) for i, k in enumerate(t_ns) if k in flight.gt]
    # Best effort to this probe (whose reader the plant may discover a little after its first
    # ticks on the ground): nearly every tick from the first one received, before the takeoff.
    first = got[0][0]
    assert log['t'][first] < flight.events['takeoff'], log['t'][first]
    assert len(got) >= 0.98 * (len(t_ns) - first), (len(got), len(t_ns) - first)
    assert flight.residuals_sent > 0.9 * MANEUVER_TIME / loop.period
    names = ('true_position', 'true_quat', 'true_velocity', 'true_omega')
    for j, name in enumerate(names):
        ref = np.array([log[name][i] for i, _ in got])
        graph = np.array([g[j] for _, g in got])
        bad = np.flatnonzero(np.any(ref != graph, axis=1))
        assert bad.size == 0, (f'{name} differs first at t={log["t"][got[bad[0]][0]]:.3f} s '
                               f'by {np.abs(ref - graph).max():.3g}')
    # The flight really flew: hover 0.4 m up at the moved hover point, the residual acted.
    p = log['true_position'][-1]
    assert abs(p[2] - 0.4) < 0.03 and abs(p[0] - SETPOINT_DX) < 0.03, p
    # The residual acted on exactly the ticks (t_armed, t_disarmed].
    tel = np.asarray(log['telemetry'])
    used = tel[:, TELEMETRY_LABELS.index('residual_used')]
    assert used.sum() == round((flight.t_disarmed - flight.t_armed) / loop.period)
    # No residual wait timed out, no tick was stale, nothing was dropped.
    assert 'goes on without it' not in flight.logs['controller_node']


def test_bad_commands_are_rejected_counted_and_change_nothing(flight: _Flight) -> None:
    after = [d for d in flight.diag
             if d[0] == 'sim_node' and float(d[2]['sim_time']) > flight.t_bad]
    assert after, 'no sim_node diagnostics after the bad commands'
    # The newest report: the plant's sim time may pass a report before the bad commands land.
    assert int(after[-1][2]['rejected_commands']) == flight.bad_sent
    log = flight.logs['sim_node']
    assert 'rejected wingbeat_cmd' in log and 'holding the last safe command' in log
    # The ground-truth equality of the other test covers 'change nothing'; here the hover held.
    ns = [k for k in flight.gt if flight.t_bad * 1e9 < k <= flight.t_kill * 1e9]
    z = np.array([flight.gt[k][0][2] for k in ns])
    assert z.size and np.abs(z - 0.4).max() < 0.03


def test_controller_killed_sim_logs_the_loss_and_cuts_the_motors(flight: _Flight) -> None:
    log = flight.logs['sim_node']
    assert 'running on in real time with motors_off until commands return' in log, log
    # The sim's status after the loss: commands lost (or, once the fall has hit the floor hard
    # enough, the crash, which its status reports first), one timeout, ticks run without commands.
    after = [d for d in flight.diag if d[0] == 'sim_node' and int(d[2]['timeouts']) > 0]
    assert after, [d[1] for d in flight.diag if d[0] == 'sim_node']
    assert after[0][1] in ('commands lost: motors_off', ) or after[0][1].startswith('crashed')
    assert all(int(d[2]['timeouts']) == 1 for d in after)
    assert int(after[-1][2]['lost_ticks']) > 0
    # Motors off from about the kill: the robot falls 0.4 m and rests on the floor.
    ns = sorted(k for k in flight.gt if k > flight.t_kill * 1e9)
    z = np.array([flight.gt[k][0][2] for k in ns])
    assert z[0] > 0.35 and z[-1] < 0.05
    # The other nodes ran on and stopped cleanly on SIGINT.
    assert all(flight.codes[n] == 0 for n in ('sim_node', 'marg_fusion_node',
                                              'position_fusion_node')), flight.codes
