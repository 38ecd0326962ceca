"""policy_node: the escape session core, the node in the lockstep graph, refused weights.

Session core (no DDS, the env's hover check and task on hand-made estimates): a trigger is
refused before odom, without the controller's mode, outside HOVER and before the converged-hover
window has been held (each with its reason); accepted once it has, then refused while armed; the
arming reply's tick is t0, the setpoint jump to p_T = p0 + target_offset with heading psi_T comes
first, then one residual per estimate from t0 on, stamped with it and equal to the scaled action
of its observation; completion on the estimate, the episode timeout and the safety aborts end it
(zeros in place of the residual until the disarm), a still-tilted robot is released only once
upright (or after ``release_timeout``), and a controller that ends the maneuver ends it.

The graph (real processes, ``flapping-flight launch sim --only`` the four flight nodes and
policy_node, lockstep, on ROS domain 92): a trigger on the ground is refused, the robot takes
off, the trigger is accepted once policy/state reports the converged hover, a second one is
refused while armed, and the escape runs to its end with a small actor saved through
`policy.weights.save_actor` (a small residual that picks the turn direction: the controller
flies the jump). Checked: the
jump lands on the arming tick (the reference is p0 at t0 and p_T at the next tick), one residual
per odom tick from t0 to the completion, each equal to the actor's output on that odom's
observation (recomputed here), used by the controller at the next tick; no residual wait timed
out; the maneuver is disarmed on completion; the robot ends near p_T facing 180 deg.

Weights: a folder whose spec differs makes policy_node exit with status 2 and a message naming
the difference; weights trained with a ``policy.*`` override fly with it (the node sets it, as
``flapping-flight evaluate`` does). Both run beside the flight. The escape-graph summary counts
and medians are checked on hand-made flights.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from flapping_flight.control import Estimate, Mode, TELEMETRY_LABELS
from flapping_flight.geometry import euler_to_quat
from flapping_flight.interfaces import (CONTROLLER_STATE, ESCAPE_TRIGGER, GROUND_TRUTH,
                                        POLICY_RESIDUAL, POLICY_STATE, SETPOINT_JUMP, TAKEOFF)
from flapping_flight.nodes import convert
from nodes_graph import Launch, Probe
import numpy as np
from policy import obs_spec
from policy.config import load_config
from policy.nodes.session import (ControllerSample, EscapeSession, ManeuverOut, NodeConfig,
                                  Phase, ResidualOut, SetpointOut)
from policy.task import Task
import pytest

CONFIG = load_config()
POLICY = CONFIG.policy
PERIOD = 0.002
NODE_CFG = NodeConfig(schema_version=1, diagnostics_period=1.0, max_tilt=math.pi / 2,
                      release_timeout=0.1, setpoint_timeout=0.02, state_timeout=0.02,
                      odom_buffer=50, service_timeout=2.0)
P0 = np.array([0.01, -0.02, 0.4])
TARGET = P0 + np.asarray(POLICY.task.target_offset)
PSI_T = POLICY.task.target_heading
HOVER_TICKS = int(round(POLICY.hover.window / PERIOD))


def _actor(obs: np.ndarray) -> np.ndarray:
    """Return the action of a known policy: tanh of fixed linear maps of the observation."""
    o = np.asarray(obs, dtype=float)
    return np.tanh(np.array([0.1 * o[9], -0.2 * o[12], 0.05 * o[17], 0.3 * o[2]]))


def _est(t: float, p=P0, v=(0.0, 0.0, 0.0), yaw=0.0, roll=0.0, omega=(0.0, 0.0, 0.0),
         healthy: bool = True) -> Estimate:
    return Estimate(t, np.asarray(p, float), np.asarray(v, float),
                    np.asarray(euler_to_quat(roll, 0.0, yaw)), np.asarray(omega, float),
                    healthy, True)


def _ctrl(t: float, mode: Mode = Mode.HOVER, maneuver: bool = False, ref=P0,
          yaw: float = 0.0) -> ControllerSample:
    return ControllerSample(t, int(mode), maneuver, tuple(float(v) for v in ref), yaw)


def _tick(k: int) -> float:
    return round(k * PERIOD, 9)


def _hovering_session(ticks: int = HOVER_TICKS, **kw) -> tuple[EscapeSession, int]:
    """Return a session fed `ticks` hover ticks at P0 (controller HOVER) and the next k."""
    s = EscapeSession(POLICY, CONFIG.escape, kw.pop('node', NODE_CFG), PERIOD,
                      kw.pop('act', _actor), **kw)
    for k in range(1, ticks + 1):
        s.on_controller(_ctrl(_tick(k)))
        s.on_odom(_est(_tick(k)))
    return s, ticks + 1


def _armed(**kw) -> tuple[EscapeSession, int, list]:
    """Return a session armed at t0 = the last hover tick, the next k and the requests."""
    s, k = _hovering_session(**kw)
    ok, msg, reqs = s.trigger()
    assert ok, msg
    out = s.on_maneuver_reply(True, True, f'maneuver armed (t={_tick(k - 1):.9f} s)')
    return s, k, out


# ------------------------------------------------------------------ session core
def test_trigger_refusals_name_the_reason() -> None:
    s = EscapeSession(POLICY, CONFIG.escape, NODE_CFG, PERIOD, _actor)
    assert s.trigger()[:2] == (False, 'no odom received yet')
    s.on_odom(_est(0.002))
    ok, msg, _ = s.trigger()
    assert not ok and 'controller/state' in msg
    s.on_controller(_ctrl(0.004, Mode.TAKEOFF))
    s.on_odom(_est(0.004))
    ok, msg, _ = s.trigger()
    assert not ok and 'controller mode TAKEOFF, not HOVER' in msg
    # HOVER, within the tolerances, but the window is not over yet: how long it has held.
    for k in range(3, 3 + HOVER_TICKS // 2):
        s.on_controller(_ctrl(_tick(k)))
        s.on_odom(_est(_tick(k)))
    ok, msg, _ = s.trigger()
    assert not ok and f'for {(HOVER_TICKS // 2) * PERIOD:.3f} s of the' in msg, msg
    # An estimate 8 cm off the hover point restarts the window and is named.
    k = 3 + HOVER_TICKS // 2
    s.on_controller(_ctrl(_tick(k)))
    s.on_odom(_est(_tick(k), p=P0 + [0.08, 0.0, 0.0]))
    ok, msg, _ = s.trigger()
    assert not ok and 'estimate 0.080 m from the hover point' in msg, msg
    assert s.counters['refused_triggers'] == 5 and s.phase == Phase.IDLE
    # No policy at all: refused whatever the hover, with the loader's reason.
    s2, _ = _hovering_session(act=None, unavailable='no weights in policy/weights')
    assert s2.trigger()[:2] == (False, 'no policy loaded: no weights in policy/weights')


def test_accepted_from_the_converged_hover_then_refused_while_armed() -> None:
    s, k = _hovering_session(HOVER_TICKS - 1)
    assert not s.converged and not s.trigger()[0]
    s.on_controller(_ctrl(_tick(k)))
    s.on_odom(_est(_tick(k)))
    assert s.converged
    ok, msg, reqs = s.trigger()
    assert ok and reqs == [ManeuverOut(True)] and s.phase == Phase.ARMING, msg
    np.testing.assert_allclose(s.task.target, TARGET, atol=0, rtol=0)
    ok, msg, reqs = s.trigger()
    assert not ok and reqs == [] and 'in progress (phase ARMING' in msg
    # The controller refuses the arming: back to IDLE with its reason, the window starts anew.
    assert s.on_maneuver_reply(True, False, 'a maneuver starts from HOVER or TRACK') == []
    assert s.phase == Phase.IDLE and 'refused the maneuver: a maneuver starts' in s.reason
    assert not s.trigger()[0]


def test_arming_reply_jump_first_then_one_residual_per_estimate_from_t0() -> None:
    s, k = _hovering_session()
    t0 = _tick(k - 1)
    assert s.trigger()[0]
    # Estimates arriving while the reply is on its way are kept and answered with it.
    s.on_odom(_est(_tick(k), v=(-0.01, 0.0, 0.0)))
    out = s.on_maneuver_reply(True, True, f'maneuver armed: residuals ... (t={t0:.9f} s)')
    assert s.phase == Phase.ARMED and s.t0 == t0
    assert out[0] == SetpointOut(t0, tuple(TARGET), PSI_T, True)
    assert [r.t for r in out[1:]] == [t0, _tick(k)]
    for r, est in zip(out[1:], (_est(t0), _est(_tick(k), v=(-0.01, 0.0, 0.0)))):
        obs = obs_spec.build_observation(est.quat, est.position, est.velocity, est.omega,
                                         TARGET, POLICY.observation)
        want = obs_spec.scale_action(_actor(obs), POLICY.action)
        assert r.policy and r.values == tuple(want)
    # One residual per later estimate, stamped with it; a repeated stamp is not answered twice.
    assert math.isnan(s.state()['setpoint_lag_ticks'])
    s.on_controller(_ctrl(_tick(k), maneuver=True, ref=TARGET, yaw=PSI_T))
    assert s.state()['setpoint_lag_ticks'] == 0.0
    (r,) = s.on_odom(_est(_tick(k + 1)))
    assert isinstance(r, ResidualOut) and r.t == _tick(k + 1) and r.policy
    assert s.on_odom(_est(_tick(k + 1))) == []
    assert s.counters['residuals'] == 3


def test_completion_on_the_estimate_drops_the_residual_and_disarms() -> None:
    s, k, _ = _armed()
    s.on_controller(_ctrl(_tick(k), maneuver=True, ref=TARGET, yaw=PSI_T))
    assert s.on_odom(_est(_tick(k), p=TARGET + [0.06, 0, 0], yaw=PSI_T))[0].policy
    out = s.on_odom(_est(_tick(k + 1), p=TARGET + [0.04, 0, 0], v=(-0.5, 0, 0), yaw=PSI_T))
    assert out == [ResidualOut(_tick(k + 1), (0.0,) * 4, False), ManeuverOut(False)]
    assert s.phase == Phase.DISARMING and s.result == 'completed'
    assert s.state()['completion_time'] == pytest.approx(2 * PERIOD)
    assert s.state()['completion_wingbeats'] == pytest.approx(2 * PERIOD * 34.0)
    # Zeros until the disarm reply, then nothing.
    assert s.on_odom(_est(_tick(k + 2), p=TARGET, yaw=PSI_T)) == [
        ResidualOut(_tick(k + 2), (0.0,) * 4, False)]
    s.on_maneuver_reply(False, True, 'maneuver ended')
    assert s.phase == Phase.IDLE and not s.armed and 'disarmed' in s.reason
    assert s.on_odom(_est(_tick(k + 3), p=TARGET, yaw=PSI_T)) == []


def test_a_tilted_robot_is_released_once_upright_or_after_the_release_timeout() -> None:
    tilted = POLICY.hover.tilt_tolerance + 0.1
    s, k, _ = _armed()
    s.on_controller(_ctrl(_tick(k), maneuver=True, ref=TARGET, yaw=PSI_T))
    out = s.on_odom(_est(_tick(k), p=TARGET, yaw=PSI_T, roll=tilted))
    assert out == [ResidualOut(_tick(k), (0.0,) * 4, False)] and s.phase == Phase.RELEASING
    s.on_controller(_ctrl(_tick(k + 1), maneuver=True, ref=TARGET, yaw=PSI_T))
    assert s.on_odom(_est(_tick(k + 1), p=TARGET, yaw=PSI_T, roll=tilted))[-1].policy is False
    out = s.on_odom(_est(_tick(k + 2), p=TARGET, yaw=PSI_T, roll=0.1))
    assert out[-1] == ManeuverOut(False) and s.phase == Phase.DISARMING
    # Never upright: released after release_timeout (50 ticks) all the same.
    s, k, _ = _armed()
    n_release = int(round(NODE_CFG.release_timeout / PERIOD))
    for j in range(n_release + 1):
        s.on_controller(_ctrl(_tick(k + j), maneuver=True, ref=TARGET, yaw=PSI_T))
        out = s.on_odom(_est(_tick(k + j), p=TARGET, yaw=PSI_T, roll=tilted))
        assert (ManeuverOut(False) in out) == (j == n_release), j


def test_the_episode_timeout_ends_the_residual() -> None:
    s, k, out = _armed()
    n = int(round(POLICY.task.episode_length / PERIOD))
    used = sum(1 for r in out if isinstance(r, ResidualOut) and r.policy)
    for j in range(1, n + 1):
        t = _tick(k - 1 + j)
        s.on_controller(_ctrl(t, maneuver=True, ref=TARGET, yaw=PSI_T))
        out = s.on_odom(_est(t))
        used += sum(1 for r in out if isinstance(r, ResidualOut) and r.policy)
    # The environment's episode: residuals from the estimates at t0 ... t0 + T - period.
    assert used == n and s.result == 'timeout' and s.phase == Phase.DISARMING
    assert s.counters['timeouts'] == 1


@pytest.mark.parametrize('case, reason', [
    ('nan', 'non-finite estimate'),
    ('unhealthy', 'the estimate is unhealthy'),
    ('tilt', 'tilt 1.700 rad beyond 1.571 rad'),
    ('stale', 'controller/state lost'),
    ('mode', 'controller mode EMERGENCY_LAND'),
    ('no_jump', 'did not jump to p_T within 0.02 s'),
])
def test_safety_aborts_disarm_at_once_with_the_reason(case: str, reason: str) -> None:
    s, k, _ = _armed()
    t = _tick(k)
    ref = P0 if case == 'no_jump' else TARGET
    if case != 'stale':
        s.on_controller(_ctrl(t, Mode.EMERGENCY_LAND if case == 'mode' else Mode.HOVER,
                              maneuver=True, ref=ref, yaw=PSI_T))
    est = {'nan': _est(t, p=(math.nan, 0.0, 0.4)), 'unhealthy': _est(t, healthy=False),
           'tilt': _est(t, roll=1.7)}.get(case, _est(t))
    if case == 'stale':
        est = _est(t + NODE_CFG.state_timeout + PERIOD)
    if case == 'no_jump':
        out = []
        for j in range(12):
            s.on_controller(_ctrl(_tick(k + j), maneuver=True, ref=ref))
            out = s.on_odom(_est(_tick(k + j)))
            if ManeuverOut(False) in out:
                break
    elif case != 'mode':
        out = s.on_odom(est)
    if case == 'mode':
        assert s.phase == Phase.DISARMING and s.result == 'aborted'
    else:
        assert out[-1] == ManeuverOut(False) and out[0].values == (0.0,) * 4
    assert s.reason.startswith('aborted: ') and reason in s.reason, s.reason
    assert s.counters['aborts'] == 1


def test_the_controller_ending_the_maneuver_ends_the_escape() -> None:
    s, k, _ = _armed()
    s.on_controller(_ctrl(_tick(k), Mode.EMERGENCY_LAND, maneuver=False, ref=TARGET))
    assert s.phase == Phase.IDLE and s.result == 'ended by the controller'
    assert 'mode EMERGENCY_LAND' in s.reason and s.on_odom(_est(_tick(k))) == []


def test_no_reply_to_the_arming_disarms() -> None:
    s, _ = _hovering_session()
    assert s.trigger()[0]
    assert s.on_reply_timeout(True) == [ManeuverOut(False)]
    assert s.phase == Phase.DISARMING and 'no reply to maneuver true' in s.reason


# ------------------------------------------------------------------------ the graph
DOMAIN = 92
START = 90.0       # s wall: process start-up (imports, numba cache, discovery)
FLIGHT = 120.0     # s wall: bound on any flight phase
T_TAKEOFF = POLICY.hover.ground_time  # s sim: takeoff once the MARG has aligned on the ground
NODES = ('sim_node', 'marg_fusion_node', 'position_fusion_node', 'controller_node',
         'policy_node')
LABEL = {name: TELEMETRY_LABELS.index(name) for name in (
    't', 'mode', 'maneuver', 'ref_x', 'ref_y', 'ref_z', 'ref_yaw', 'res_u_z', 'res_delta_v',
    'res_v_0', 'res_delta_sigma', 'residual_used')}


#: The test actor's constant part: a small split-cycle residual, a yaw torque that picks the
#: turning direction. Without it the 180 deg step puts the controller's heading error at the
#: wrap point (+-pi), and it can hold heading 0 in a chatter between the two turn directions
#: (measured once in this graph: no turn in 2.5 s).
TURN_RESIDUAL = (0.0, 0.0, 0.0, 0.05)


def _save_actor(folder: Path, spec_change: dict | None = None,
                overrides: dict | None = None) -> Path:
    """Save a small actor with correct metadata (a small residual, obs-dependent).

    `overrides`: the policy.yaml overrides it was "trained" with (its spec follows them);
    `spec_change`: a spec written into its metadata as is (a mismatch).
    """
    import torch
    from policy.weights import Actor, build_meta, save_actor
    actor = Actor((8,))
    gen = torch.Generator().manual_seed(0)
    base_action = obs_spec.unscale_action(TURN_RESIDUAL, POLICY.action)
    with torch.no_grad():
        for layer in actor.net:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.copy_(0.05 * torch.randn(layer.weight.shape, generator=gen))
                layer.bias.zero_()
        actor.net[-2].bias.copy_(torch.as_tensor(np.arctanh(base_action), dtype=torch.float32))
    config = load_config(overrides=overrides) if overrides else CONFIG
    meta = build_meta(config, (8,), 0, {'run_id': folder.name, 'overrides': overrides or {}})
    if spec_change:
        meta['obs_spec'].update(spec_change)
    return save_actor(folder, actor, meta)


class _Flight:
    """What the graph flight recorded."""

    def __init__(self) -> None:
        self.odom: dict[int, Estimate] = {}
        self.residuals: dict[int, tuple] = {}
        self.ctrl: dict[int, tuple] = {}
        self.gt: dict[int, tuple] = {}
        self.states: list[dict] = []
        self.jumps: list[tuple] = []
        self.replies: dict[str, object] = {}
        self.text = ''
        self.code = None
        self.weights: Path | None = None

    def now(self) -> float:
        return max(self.gt, default=0) * 1e-9

    def last_state(self) -> dict:
        return self.states[-1] if self.states else {}


@pytest.fixture(scope='module')
def refused(tmp_path_factory) -> tuple[subprocess.Popen, Path]:
    """policy_node started on weights of another spec (runs while the flight starts)."""
    folder = _save_actor(Path(tmp_path_factory.mktemp('weights')) / 'other-spec',
                         {'scaling': 'zero_centered'})
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN + 1))
    proc = subprocess.Popen([str(Path(sys.executable).parent / 'policy_node'), '--ros-args',
                             '-p', f'weights:={folder}'], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    yield proc, folder
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10.0)


@pytest.fixture(scope='module')
def trained_with_overrides(tmp_path_factory) -> tuple[subprocess.Popen, Path]:
    """policy_node on weights trained with another action scaling (runs with the flight)."""
    folder = _save_actor(Path(tmp_path_factory.mktemp('weights')) / 'zero-centered', None,
                         {'policy.action.scaling': 'zero_centered', 'training.gamma': 1.0})
    log = folder.parent / 'node.log'
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN + 2))
    with open(log, 'w') as out:
        proc = subprocess.Popen([str(Path(sys.executable).parent / 'policy_node'), '--ros-args',
                                 '-p', f'weights:={folder}'], env=env, stdout=out,
                                stderr=subprocess.STDOUT)
    yield proc, log
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10.0)


@pytest.fixture(scope='module')
def flight(tmp_path_factory, refused, trained_with_overrides) -> _Flight:
    rec = _Flight()
    rec.weights = _save_actor(Path(tmp_path_factory.mktemp('weights')) / 'test-actor')
    run = Launch('sim', '--only', *NODES, '--domain-id', str(DOMAIN),
                 '--set', f'policy_node.weights={rec.weights}')
    probe = Probe(DOMAIN)

    def on_odom(msg) -> None:
        est = convert.estimate_fields(msg)
        rec.odom[round(est.t * 1e9)] = est

    def on_residual(msg) -> None:
        values, stamp = convert.command_fields(msg)
        rec.residuals[round(stamp * 1e9)] = tuple(values)

    def on_ctrl(msg) -> None:
        rec.ctrl[round(msg.data[LABEL['t']] * 1e9)] = tuple(msg.data)

    def on_gt(msg) -> None:
        t, p, q, v, w = convert.odometry_fields(msg)
        rec.gt[round(t * 1e9)] = (p, q, v)

    def on_state(msg) -> None:
        rec.states.append({kv.key: kv.value for kv in msg.values})

    def on_jump(msg) -> None:
        frame, position, yaw = convert.setpoint_fields(msg)
        rec.jumps.append((convert.from_stamp(msg.header.stamp), position, yaw))

    from flapping_flight.interfaces import ODOM
    probe.subscribe(ODOM, on_odom, depth=2000)
    probe.subscribe(POLICY_RESIDUAL, on_residual, depth=2000)
    probe.subscribe(CONTROLLER_STATE, on_ctrl, depth=2000)
    probe.subscribe(GROUND_TRUTH, on_gt, depth=2000)
    probe.subscribe(POLICY_STATE, on_state)
    probe.subscribe(SETPOINT_JUMP, on_jump)
    try:
        run.wait_for(('[policy_node]', 'policy ready'), timeout=START)
        probe.wait_for(lambda: max(rec.odom, default=0) * 1e-9 >= 0.3, START, 'odom flowing')
        rec.replies['ground'] = probe.call(ESCAPE_TRIGGER)
        probe.wait_for(lambda: rec.now() >= T_TAKEOFF, FLIGHT, 'alignment on the ground')
        reply = probe.call(TAKEOFF)
        assert reply.success, reply.message
        probe.wait_for(lambda: rec.last_state().get('hover_converged') == 'True', FLIGHT,
                       'converged hover on policy/state')
        rec.replies['hover'] = probe.call(ESCAPE_TRIGGER)
        rec.replies['again'] = probe.call(ESCAPE_TRIGGER)
        probe.wait_for(lambda: rec.last_state().get('phase') == 'IDLE'
                       and rec.last_state().get('result', '') != '', FLIGHT, 'escape over')
        with probe.lock:
            t_end = rec.now()
        probe.wait_for(lambda: rec.now() >= t_end + 0.1, FLIGHT, 'hover after the escape')
    finally:
        probe.close()
        rec.code, _ = run.stop()
        rec.text = run.text()
    return rec


def _t0(rec: _Flight) -> float:
    armed = [s for s in rec.states if s.get('phase') == 'ARMED']
    assert armed, rec.states
    return float(armed[0]['t0'])


@pytest.mark.ros
def test_graph_trigger_refused_on_the_ground_accepted_in_hover_refused_while_armed(
        flight: _Flight) -> None:
    ground, hover, again = (flight.replies[k] for k in ('ground', 'hover', 'again'))
    assert not ground.success and 'controller mode IDLE, not HOVER' in ground.message, ground
    assert hover.success and 'escape requested' in hover.message, hover.message
    assert not again.success and 'an escape is in progress' in again.message, again.message
    stops = [x for x in flight.text.splitlines() if x.startswith('[launch]')]
    assert flight.code == 0, stops
    # The policy shares the flight stack's process (params/graph_sim.yaml).
    assert '[launch] flight_stack stopped (exit code 0)' in stops, stops


@pytest.mark.ros
def test_graph_jump_on_the_arming_tick_and_residuals_per_odom_tick(flight: _Flight) -> None:
    from policy.weights import configure_torch, load_actor
    t0 = _t0(flight)
    t0_ns = round(t0 * 1e9)
    period_ns = round(PERIOD * 1e9)
    (jump_t, target, yaw), = flight.jumps
    assert round(jump_t * 1e9) == t0_ns and yaw == PSI_T
    # The controller's reference: the hover point at t0, p_T from the next tick on (the jump
    # landed on the arming tick, as the environment's trigger does it).
    before, after = flight.ctrl[t0_ns], flight.ctrl[t0_ns + period_ns]
    p0 = np.array([before[LABEL[k]] for k in ('ref_x', 'ref_y', 'ref_z')])
    # The hover reference still creeps by microns at t0 (the 4th-order filter converging).
    np.testing.assert_allclose(np.array(target) - p0, POLICY.task.target_offset, atol=2e-5)
    assert [after[LABEL[k]] for k in ('ref_x', 'ref_y', 'ref_z')] == list(target)
    assert after[LABEL['maneuver']] == 1.0 and before[LABEL['maneuver']] == 0.0
    final = flight.last_state()
    assert final['result'] == 'completed' and float(final['setpoint_lag_ticks']) == 0.0, final
    t_c = float(final['t_completion'])
    # One residual per odom tick from t0 (the policy's up to completion, zeros after).
    stamps = sorted(flight.residuals)
    assert stamps[0] == t0_ns and np.all(np.diff(stamps) == period_ns)
    policy_ns = [k for k in stamps if flight.residuals[k] != (0.0,) * 4]
    assert policy_ns == [k for k in stamps if k < round(t_c * 1e9)]
    assert len(policy_ns) == int(final['residuals']) > 100
    # Each is the actor's output on its odom's observation, and the controller used it at the
    # tick after (exactly the values it received).
    configure_torch()
    actor, _ = load_actor(flight.weights, CONFIG, allow_params_change=True)
    checked = 0
    for k in policy_ns:
        est = flight.odom.get(k)
        if est is not None:
            obs = obs_spec.build_observation(est.quat, est.position, est.velocity, est.omega,
                                             np.array(target), POLICY.observation)
            want = obs_spec.scale_action(actor.act(obs), POLICY.action)
            np.testing.assert_allclose(flight.residuals[k], want, rtol=0, atol=1e-9)
            checked += 1
        used = flight.ctrl.get(k + period_ns)
        if used is not None:
            assert used[LABEL['residual_used']] == 1.0
            assert tuple(used[LABEL[n]] for n in ('res_u_z', 'res_delta_v', 'res_v_0',
                                                  'res_delta_sigma')) == flight.residuals[k]
    assert checked > 0.9 * len(policy_ns)
    assert 'goes on without it' not in flight.text, 'a residual wait timed out'


@pytest.mark.ros
def test_graph_disarm_on_completion_judged_on_the_estimate(flight: _Flight) -> None:
    final = flight.last_state()
    t0, t_c, t_rel = _t0(flight), float(final['t_completion']), float(final['t_release'])
    assert final['phase'] == 'IDLE' and final['armed'] == 'False', final
    assert final['reason'].endswith('disarmed') and t_rel == t_c, final
    assert 'maneuver ended: residual input disarmed' in flight.text
    # The controller's maneuver flag drops within a few ticks of the release and stays down.
    period_ns = round(PERIOD * 1e9)
    after = sorted(k for k in flight.ctrl if k > round(t_rel * 1e9) + 10 * period_ns)
    assert after and all(flight.ctrl[k][LABEL['maneuver']] == 0.0 for k in after)
    # Completion came from the estimate: the true state then is about as complete.
    (_, target, _), = flight.jumps
    task = Task(POLICY, CONFIG.escape, np.array(target) - POLICY.task.target_offset)
    true_c = next(k for k in sorted(flight.gt) if k >= round(t0 * 1e9)
                  and task.completed(flight.gt[k][0], flight.gt[k][2], flight.gt[k][1]))
    f = CONFIG.escape.wingbeat_frequency
    p, q, _ = flight.gt[min(flight.gt, key=lambda k: abs(k - round(t_c * 1e9)))]
    print(f'\ngraph escape, small test actor (the controller flies the jump): completion on '
          f'the estimate {(t_c - t0) * f:.1f} wingbeats after t0, on the true state '
          f'{(true_c * 1e-9 - t0) * f:.1f}; true |x - x_T| then {abs(p[0] - target[0]):.3f} m')
    assert abs(p[0] - target[0]) < CONFIG.escape.completion_distance + 0.02, p
    assert task.heading_error(q) < CONFIG.escape.completion_heading + 0.2, q


@pytest.mark.ros
def test_weights_fly_with_the_settings_they_were_trained_with(trained_with_overrides) -> None:
    proc, log = trained_with_overrides
    end = time.monotonic() + START
    while 'policy ready' not in log.read_text() and time.monotonic() < end:
        assert proc.poll() is None, log.read_text()
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30.0) == 0
    text = log.read_text()
    assert ('flying the settings the weights were trained with: '
            'policy.action.scaling=zero_centered\n') in text, text
    assert 'policy ready' in text and 'training.gamma' not in text


@pytest.mark.ros
def test_mismatched_weights_exit_naming_the_difference(refused) -> None:
    proc, folder = refused
    _, stderr = proc.communicate(timeout=START)
    assert proc.returncode == 2, stderr
    assert (f'weights refused: {folder}: observation/action spec differs in scaling (weights '
            f"['zero_centered'], running ['affine'])") in stderr, stderr


def test_graph_flights_summary_counts_and_medians() -> None:
    from policy.nodes.graph_eval import _line, summarize
    nan = math.nan
    flights = [
        {'seed': 0, 'success': True, 'reason': '', 'completion_wingbeats': 20.0,
         'settle_wingbeats': 40.0, 'node_completion_wingbeats': 19.0},
        {'seed': 1, 'success': False, 'reason': 'never completed', 'completion_wingbeats': None,
         'settle_wingbeats': None, 'node_completion_wingbeats': nan},
        {'seed': 2, 'error': 'no converged hover on policy/state in time'},
        {'seed': 3, 'success': True, 'reason': '', 'completion_wingbeats': 22.0,
         'settle_wingbeats': 44.0, 'node_completion_wingbeats': 21.5}]
    s = summarize(flights)
    assert (s['flights'], s['flown'], s['successes']) == (4, 3, 2)
    assert s['success_rate'] == pytest.approx(2 / 3)
    assert s['completion_wingbeats'] == {'median': 21.0, 'q25': 20.5, 'q75': 21.5}
    assert s['settle_wingbeats']['median'] == 42.0
    assert s['median_completion_gap_true_minus_estimate'] == pytest.approx(0.75)
    assert _line(flights[1]).startswith('seed 1: failure (never completed); completion -')
    assert _line(flights[2]) == 'seed 2: not flown: no converged hover on policy/state in time'
