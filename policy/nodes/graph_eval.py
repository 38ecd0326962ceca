"""``flapping-flight escape-graph``: seeded escapes flown through the node graph, judged on truth.

Issue 6's "through the ROS graph" target. Each flight is a fresh lockstep graph
(``flapping-flight launch sim --only`` the four flight nodes and policy_node) with sim seed
``--seed + i`` (a new randomized vehicle, its sensor biases and noise). The flight: takeoff after
``policy.hover.ground_time`` of sim time, escape/trigger as soon as policy/state reports the
converged hover, then ``escape.settle_window`` of sim time after t0 (policy/state's arming
tick). The sim's ground truth (sim/ground_truth) is judged by
`flapping_flight.escape.evaluate_escape` against the p_T and heading of the setpoint jump: the
definitions `flapping-flight evaluate` uses in process, so the two medians compare directly.
A vehicle without a converged hover within ``hover.timeout`` of its takeoff is rejected and
the next seed flown, as the environment's hover pool replaces it (``--episodes`` counts flown
flights). One line per flight, then the success rate and the median and spread of wingbeats to
completion and to settle (``--json``: the same as JSON). Exit status 0, or 2 when a flight
could not be flown (the graph did not start, the trigger was refused in hover) or too many
vehicles were rejected.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any, IO

from flapping_flight.escape import evaluate_escape
from flapping_flight.geometry import quat_to_euler_floats
from flapping_flight.interfaces import (ESCAPE_TRIGGER, GROUND_TRUTH, POLICY_STATE, qos_profile,
                                        SETPOINT_JUMP, TAKEOFF)
from flapping_flight.nodes import convert
from flapping_flight.nodes.runner import BackgroundNode
import numpy as np

NODES = ('sim_node', 'marg_fusion_node', 'position_fusion_node', 'controller_node',
         'policy_node')
STOP_TIMEOUT = 30.0  # s wall for the launcher to stop the graph (its own escalation is 8 s)
DEPTH = 2000         # keep-last depth of the ground-truth subscription (4 s of 500 Hz)
MAX_REJECTED = 2     # vehicles without a converged hover tried per flight asked for, at most


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the escape-graph options."""
    parser.add_argument('--episodes', type=int, default=10, help='flights (default 10)')
    parser.add_argument('--seed', type=int, default=0, help='sim seed of the first flight')
    parser.add_argument('--weights', default='',
                        help="policy_node's weights (run id or folder; default: policy.yaml's)")
    parser.add_argument('--domain-id', type=int, default=95, help='ROS domain of the flights')
    parser.add_argument('--timeout', type=float, default=180.0,
                        help='wall seconds a flight may take in all (default 180)')
    parser.add_argument('--json', action='store_true', help='print the results as JSON')


class _Watch:
    """A probe node in its own context: ground truth, policy/state, the jump; service calls."""

    def __init__(self, domain: int) -> None:
        self.spun = BackgroundNode('escape_graph_probe', domain)
        self.node = self.spun.node
        self.lock = threading.Lock()
        self.gt: dict[int, tuple] = {}
        self.state: dict[str, str] = {}
        self.armed: dict[str, str] = {}
        self.jump: tuple | None = None
        gt_qos = qos_profile(GROUND_TRUTH.qos)
        gt_qos.depth = DEPTH
        self.node.create_subscription(GROUND_TRUTH.msg_type, GROUND_TRUTH.name, self._on_gt,
                                      gt_qos)
        self.node.create_subscription(POLICY_STATE.msg_type, POLICY_STATE.name, self._on_state,
                                      qos_profile(POLICY_STATE.qos))
        self.node.create_subscription(SETPOINT_JUMP.msg_type, SETPOINT_JUMP.name, self._on_jump,
                                      qos_profile(SETPOINT_JUMP.qos))
        self.spun.start()

    def _on_gt(self, msg: Any) -> None:
        t, p, q, v, _ = convert.odometry_fields(msg)
        with self.lock:
            self.gt[round(t * 1e9)] = (p, q, v)

    def _on_state(self, msg: Any) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        with self.lock:
            self.state = values
            if values.get('phase') == 'ARMED' and not self.armed:
                self.armed = values

    def _on_jump(self, msg: Any) -> None:
        _, position, yaw = convert.setpoint_fields(msg)
        with self.lock:
            self.jump = (convert.from_stamp(msg.header.stamp), position, yaw)

    def now(self) -> float:
        """Return the newest ground-truth time [s]."""
        with self.lock:
            return max(self.gt, default=0) * 1e-9

    def wait(self, predicate, deadline: float, what: str, dead=None) -> None:
        """Wait until predicate() (under the lock); raise TimeoutError at `deadline`.

        `dead()` names a reason to give up early ('' to go on): a node of the graph exited.
        """
        while time.monotonic() < deadline:
            with self.lock:
                if predicate():
                    return
            why = dead() if dead is not None else ''
            if why:
                raise RuntimeError(why)
            time.sleep(0.02)
        raise TimeoutError(f'no {what} in time')

    def call(self, service: Any, deadline: float) -> Any:
        """Call a Trigger service; return its response (bounded by `deadline`)."""
        client = self.node.create_client(service.srv_type, service.name)
        if not client.wait_for_service(timeout_sec=max(0.1, deadline - time.monotonic())):
            raise TimeoutError(f'{service.name} not available')
        time.sleep(0.5)  # the reply path matches after the request path (a reply may be lost)
        future = client.call_async(service.srv_type.Request())
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.005)
        if not future.done():
            raise TimeoutError(f'{service.name} did not answer')
        return future.result()

    def close(self) -> None:
        """Stop spinning and shut the context down."""
        self.spun.close()


def _launch(seed: int, weights: str, domain: int, log: IO[str]) -> subprocess.Popen:
    """Start the graph; its output goes to `log` (a pipe nobody reads would stall the nodes)."""
    cmd = [sys.executable, '-m', 'flapping_flight.cli', 'launch', 'sim', '--only', *NODES,
           '--seed', str(seed), '--domain-id', str(domain)]
    if weights:
        cmd += ['--set', f'policy_node.weights={weights}']
    from flapping_flight.bringup import child_preexec
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=child_preexec())  # no graph outlives this process


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=STOP_TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=STOP_TIMEOUT)


def fly(seed: int, weights: str, domain: int, timeout: float, config: Any) -> dict[str, Any]:
    """Fly one escape through the graph; return its record (``error`` when it was not flown)."""
    out: dict[str, Any] = {'seed': seed}
    deadline = time.monotonic() + timeout
    folder = tempfile.TemporaryDirectory(prefix='escape_graph_')
    log_path = Path(folder.name) / 'launch.log'
    with open(log_path, 'a') as log:  # append mode: the reads below never move its writes
        proc = _launch(seed, weights, domain, log)
    watch = _Watch(domain)

    def dead() -> str:
        lines = [x for x in log_path.read_text(errors='replace').splitlines()
                 if x.startswith('[launch]') and ' exited' in x]
        return lines[0] if lines else ''
    try:
        watch.wait(lambda: watch.gt and max(watch.gt) * 1e-9 >= config.policy.hover.ground_time,
                   deadline, 'plant running past the alignment time', dead)
        reply = watch.call(TAKEOFF, deadline)
        if not reply.success:
            raise RuntimeError(f'takeoff refused: {reply.message}')
        # As the env's hover pool: no converged hover within hover.timeout of the takeoff is a
        # rejected vehicle (the refusal names the tolerance it misses).
        give_up = watch.now() + config.policy.hover.timeout
        watch.wait(lambda: watch.state.get('hover_converged') == 'True'
                   or max(watch.gt) * 1e-9 >= give_up, deadline,
                   'converged hover on policy/state', dead)
        reply = watch.call(ESCAPE_TRIGGER, deadline)
        if not reply.success:
            if watch.state.get('hover_converged') != 'True':
                out['rejected'] = (f'no converged hover within {config.policy.hover.timeout} s '
                                   f'of the takeoff: {reply.message}')
                return out
            raise RuntimeError(f'trigger refused: {reply.message}')
        watch.wait(lambda: bool(watch.armed) and watch.jump is not None, deadline, 'arming',
                   dead)
        t0 = watch.jump[0]  # the jump is stamped with the arming tick t0
        end = t0 + config.escape.settle_window
        watch.wait(lambda: max(watch.gt) * 1e-9 >= end, deadline, 'the settle window', dead)
        with watch.lock:
            state, jump = dict(watch.state), watch.jump
            samples = sorted((k, v) for k, v in watch.gt.items() if k * 1e-9 <= end)
    except (TimeoutError, RuntimeError) as exc:
        out['error'] = str(exc)
        return out
    finally:
        watch.close()
        _stop(proc)
        if 'error' in out:
            out['log_tail'] = log_path.read_text(errors='replace').strip().splitlines()[-8:]
        folder.cleanup()
    t = np.array([k * 1e-9 for k, _ in samples])
    p = np.array([s[0] for _, s in samples])
    v = np.array([s[2] for _, s in samples])
    yaw = np.array([quat_to_euler_floats(*(float(x) for x in s[1]))[2] for _, s in samples])
    result = evaluate_escape(config.escape, t, p, v, yaw, t0, jump[1], jump[2])
    out.update(result.as_dict())
    out['node_result'] = state.get('result', '')
    out['node_completion_wingbeats'] = float(state.get('completion_wingbeats', 'nan'))
    out['ground_truth_samples'] = int(t.size)
    return out


def _spread(values: list[float]) -> dict[str, float]:
    if not values:
        return {'median': math.nan, 'q25': math.nan, 'q75': math.nan}
    q = np.percentile(values, [25, 50, 75])
    return {'median': float(q[1]), 'q25': float(q[0]), 'q75': float(q[2])}


def summarize(flights: list[dict[str, Any]]) -> dict[str, Any]:
    """Return the success rate and the wingbeat statistics of the flown flights."""
    flown = [f for f in flights if 'error' not in f]
    done = [f['completion_wingbeats'] for f in flown if f.get('completion_wingbeats') is not None]
    settled = [f['settle_wingbeats'] for f in flown if f.get('settle_wingbeats') is not None]
    node = [f['node_completion_wingbeats'] for f in flown
            if math.isfinite(f.get('node_completion_wingbeats', math.nan))]
    return {'flights': len(flights), 'flown': len(flown),
            'successes': sum(1 for f in flown if f['success']),
            'success_rate': (sum(1 for f in flown if f['success']) / len(flown)
                             if flown else math.nan),
            'completion_wingbeats': _spread(done), 'settle_wingbeats': _spread(settled),
            'node_completion_wingbeats': _spread(node),
            'median_completion_gap_true_minus_estimate': (
                statistics.median(f['completion_wingbeats'] - f['node_completion_wingbeats']
                                  for f in flown if f.get('completion_wingbeats') is not None
                                  and math.isfinite(f['node_completion_wingbeats']))
                if done and node else math.nan)}


def _line(f: dict[str, Any]) -> str:
    if 'rejected' in f:
        return f"seed {f['seed']}: vehicle rejected: {f['rejected']}"
    if 'error' in f:
        tail = '\n    '.join(f.get('log_tail', []))
        return f"seed {f['seed']}: not flown: {f['error']}" + (f'\n    {tail}' if tail else '')
    wb = f.get('completion_wingbeats')
    sb = f.get('settle_wingbeats')
    return (f"seed {f['seed']}: {'success' if f['success'] else 'failure'}"
            f"{'' if f['success'] else ' (' + f['reason'] + ')'}; completion "
            f"{'-' if wb is None else f'{wb:.1f}'} wingbeats (node, on the estimate: "
            f"{f['node_completion_wingbeats']:.1f}), settle {'-' if sb is None else f'{sb:.1f}'}")


def run(args: argparse.Namespace) -> int:
    """Fly the flights and print the results; return the exit status."""
    from policy.config import load_config
    config = load_config()
    flights, rejected = [], []
    seed = args.seed
    while len(flights) < args.episodes and len(rejected) < MAX_REJECTED * args.episodes:
        t = time.monotonic()
        f = fly(seed, args.weights, args.domain_id, args.timeout, config)
        seed += 1
        f['wall_s'] = round(time.monotonic() - t, 1)
        (rejected if 'rejected' in f else flights).append(f)
        if not args.json:
            print(_line(f), flush=True)
    summary = summarize(flights)
    summary['rejected_vehicles'] = [(f['seed'], f['rejected']) for f in rejected]
    if args.json:
        print(json.dumps({'flights': flights, 'summary': summary}, indent=2, default=str))
    else:
        c, s = summary['completion_wingbeats'], summary['settle_wingbeats']
        print(f"{summary['successes']}/{summary['flown']} successes "
              f"({summary['flights']} flights); completion median {c['median']:.1f} wingbeats "
              f"(IQR {c['q25']:.1f}-{c['q75']:.1f}); settle median {s['median']:.1f} "
              f"(IQR {s['q25']:.1f}-{s['q75']:.1f})")
    return 0 if summary['flown'] == summary['flights'] == args.episodes else 2
