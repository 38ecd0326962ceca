"""controller_node alone as a process, driven tick by tick by this test's odom.

The test plays the estimator side: it publishes odom stamped t and waits for the command stamped
t (a two-node lockstep ring). Checked: one command per tick with the tick's stamp; a stale odom
is dropped and counted; requests before the first tick, setpoints outside HOVER and a figure-8
outside HOVER are refused with the reason; takeoff -> HOVER -> ``track`` (TRACK) -> ``land``
(LAND) with every mode change logged; a controller parameter change is refused while flying;
controller/state carries the labelled telemetry; an armed
maneuver whose policy never answers waits ``node.residual_wait`` per tick, goes on without the
residual, and ends as "policy lost" once no residual came for ``max_age``; /diagnostics counts it.
"""

from __future__ import annotations

import time

from flapping_flight.control import Estimate, load_controller_params, Mode, TELEMETRY_LABELS
from flapping_flight.interfaces import (CONTROLLER_STATE, DIAGNOSTICS, LAND, MANEUVER, ODOM,
                                        qos_profile, SETPOINT, TAKEOFF, TRACK, WINGBEAT_CMD)
from flapping_flight.nodes import convert
from flapping_flight.nodes.stack_nodes import node_settings
from flapping_flight.stack import stamp_seconds
from nodes_graph import Probe, Processes
import pytest

pytestmark = pytest.mark.ros
DOMAIN = 73
START = 60.0          # s wall
TICK_WAIT = 5.0       # s wall for one command
HOVER_ALTITUDE = 0.05  # m: a short climb keeps the run short
PARAMS = load_controller_params()
PERIOD = PARAMS.supervisor.nominal_dt
MAX_AGE = PARAMS.arc.residual.max_age
PARAMS_NODE = node_settings('controller_node')
MODE = TELEMETRY_LABELS.index('mode')


def test_controller_ticks_services_telemetry_and_a_lost_policy(tmp_path) -> None:
    procs = Processes(DOMAIN, tmp_path)
    probe = Probe(DOMAIN)
    node = probe.node
    cmds: dict[int, tuple] = {}
    states: list = []
    diags: list[dict] = []

    def on_cmd(msg) -> None:
        values, stamp = convert.command_fields(msg)
        cmds[round(stamp * 1e9)] = tuple(values)

    probe.subscribe(WINGBEAT_CMD, on_cmd)
    probe.subscribe(CONTROLLER_STATE, states.append)
    probe.subscribe(DIAGNOSTICS, lambda m: diags.extend(
        {kv.key: kv.value for kv in s.values} | {'_message': s.message}
        for s in m.status if s.name == 'controller_node'))
    odom = node.create_publisher(ODOM.msg_type, ODOM.name, qos_profile(ODOM.qos))
    setpoint = node.create_publisher(SETPOINT.msg_type, SETPOINT.name, qos_profile(SETPOINT.qos))
    k = [0]

    def tick(stamp_k: int | None = None) -> float:
        """Publish the next odom (the ground, level, healthy); wait for its command."""
        if stamp_k is None:
            k[0] += 1
            stamp_k = k[0]
        t = stamp_seconds(stamp_k * PERIOD)
        odom.publish(convert.estimate_msg(Estimate(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                                   (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))))
        probe.wait_for(lambda: round(t * 1e9) in cmds, TICK_WAIT, f'command stamped {t}')
        return t

    def mode() -> int:
        with probe.lock:
            return int(states[-1].data[MODE])

    try:
        procs.start('controller_node', '-p', 'use_sim_time:=true', '-p',
                    f'controller.reference.sequencer.hover_altitude:={HOVER_ALTITUDE}')
        probe.wait_for(lambda: node.count_subscribers(ODOM.name) > 0, START, 'controller up')
        reply = probe.call(TAKEOFF)
        assert not reply.success and 'no state estimate yet' in reply.message
        for _ in range(50):
            tick()
        # A stale odom (the same stamp again) gets no command.
        n_cmds = len(cmds)
        odom.publish(convert.estimate_msg(Estimate(stamp_seconds(k[0] * PERIOD), (0.0,) * 3,
                                                   (0.0,) * 3, (1.0, 0.0, 0.0, 0.0),
                                                   (0.0,) * 3)))
        setpoint.publish(convert.setpoint_msg(0.0, (0.1, 0.0, 0.3), 0.0))
        assert procs.wait_log('controller_node', 'setpoints are accepted in HOVER only', 10.0)
        assert not probe.call(TRACK).success
        reply = probe.call(TAKEOFF)
        assert reply.success, reply.message
        t_takeoff = stamp_seconds(k[0] * PERIOD)
        assert reply.message == f'taking off (t={t_takeoff:.9f} s)'
        assert len(cmds) == n_cmds
        for _ in range(int(5.0 / PERIOD)):
            tick()
            if mode() == Mode.HOVER:
                break
        assert mode() == Mode.HOVER, procs.log('controller_node')
        ok, why = probe.set_parameter('controller_node', 'controller.arc.altitude.k_1z', 1.2)
        assert not ok and 'only in IDLE (mode HOVER)' in why, why
        reply = probe.call(TRACK)
        assert reply.success and reply.message.startswith('tracking'), reply.message
        for _ in range(5):
            tick()
        assert mode() == Mode.TRACK
        # The policy is armed but never answers.
        reply = probe.call(MANEUVER, MANEUVER.srv_type.Request(data=True))
        assert reply.success, reply.message
        wall = time.monotonic()
        waits = round(MAX_AGE / PERIOD) + 1
        for _ in range(waits + 3):
            tick()
        wall = time.monotonic() - wall
        assert wall > waits * PARAMS_NODE['residual_wait'] * 0.9
        assert procs.wait_log('controller_node', 'policy lost', 5.0)
        reply = probe.call(LAND)
        assert reply.success and reply.message.startswith('landing'), reply.message
        t_land = stamp_seconds(k[0] * PERIOD)
        for _ in range(int(1.5 * PARAMS_NODE['diagnostics_period'] / PERIOD)):
            tick()
            with probe.lock:
                if diags and float(diags[-1]['sim_time']) > t_land:
                    break
        with probe.lock:
            last = diags[-1]
            layout = states[-1].layout.dim[0]
        assert float(last['sim_time']) > t_land
    finally:
        codes = procs.close()
        probe.close()
    assert codes == {'controller_node': 0}
    assert layout.label == ','.join(TELEMETRY_LABELS) and layout.size == len(TELEMETRY_LABELS)
    assert int(last['stale_odom']) == 1 and int(last['residual_timeouts']) == waits
    assert int(last['residual_missing']) >= waits and int(last['residual_used']) == 0
    assert last['mode'] in ('LAND', 'IDLE') and last['maneuver'] == 'False'
    log = procs.log('controller_node')
    for text in ('mode TAKEOFF', 'takeoff requested', 'mode HOVER', 'mode TRACK',
                 'tracking Figure8', 'maneuver ended', 'mode LAND', 'land requested',
                 'goes on without it'):
        assert text in log, text
    # One command per tick, stamped with it, motors off before the takeoff.
    assert sorted(cmds) == [round(stamp_seconds(i * PERIOD) * 1e9) for i in range(1, k[0] + 1)]
    assert all(v == 0.0 for i in range(1, 51)
               for v in cmds[round(stamp_seconds(i * PERIOD) * 1e9)])
