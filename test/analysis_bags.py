"""Synthetic flight bags for the analysis tests and bench/bags.py (known answers).

`fly_bag` runs a `sim_node.lockstep.ClosedLoop` flight and writes, tick by tick, the messages
the graph publishes for it (sim_node: /clock, imu/data_raw, imu/mag, mocap/pose stamped at
capture and logged at arrival, sim/ground_truth, sim/wing_state every ``wing_state_substeps``
substeps; the fusion nodes: imu/data, odom; the controller: wingbeat_cmd and controller/state;
setpoint when the script moves it) with `flapping_flight.nodes.convert` and
`rclpy.serialization.serialize_message` into a bag written by the project's `BagWriter`. Log
times are the stamps plus a small fixed transport delay per topic (the recorder on sim time).
The ClosedLoop log and the exact wing samples come back with the bag, so a test compares the
analysis of the bag with numbers computed directly from them.

`write_series_bag` writes a constructed trajectory (ground truth only, or with a controller
state and a setpoint) for escape cases with a known completion time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from flapping_flight.bag.writer import BagWriter, WriterConfig
from flapping_flight.config import load_params
from flapping_flight.control import TELEMETRY_LABELS
from flapping_flight.datatypes import ImuSample, MocapSample
from flapping_flight.geometry import euler_to_quat
from flapping_flight.interfaces import (CLOCK_TOPIC, CONTROLLER_STATE, GROUND_TRUTH, IMU_FUSED,
                                        IMU_RAW, MAG, MOCAP_POSE, ODOM, SETPOINT, WING_STATE,
                                        WINGBEAT_CMD)
from flapping_flight.nodes import convert
from flapping_flight.stack import load_stack_config
import numpy as np
from sim_node.lockstep import ClosedLoop
from sim_node.plant import load_plant_config
from sim_node.plant.physics import COL

ALL_TOPICS = (CLOCK_TOPIC, IMU_RAW, MAG, MOCAP_POSE, IMU_FUSED, ODOM, SETPOINT, WINGBEAT_CMD,
              CONTROLLER_STATE, GROUND_TRUTH, WING_STATE)
SIM_DELAY_NS = 100_000      # sim_node -> recorder
STACK_DELAY_NS = 300_000    # fusion / controller -> recorder
WRITER = WriterConfig(chunk_size=786432, chunk_max_duration=0.25, compression='zstd',
                      split_max_bytes=0, split_max_duration=0.0)


def full_name(name: str) -> str:
    """Return the fully qualified topic name the recorder stores."""
    return name if name.startswith('/') else '/' + name


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _serializer():
    from rclpy.serialization import serialize_message
    return serialize_message


@dataclass
class RecordedFlight:
    """A written bag and what was flown: ClosedLoop log arrays, wing samples, setpoints."""

    path: Path
    log: dict[str, np.ndarray]
    wing_t: np.ndarray
    wing_angles: np.ndarray
    setpoints: list[tuple[float, tuple[float, float, float], float]] = field(
        default_factory=list)
    duration: float = 0.0


class _Recorder:
    """Write the messages of each ClosedLoop tick, as the graph's nodes publish them."""

    def __init__(self, writer: BagWriter, loop: ClosedLoop, topics: Sequence) -> None:
        self.writer = writer
        self.loop = loop
        self.serialize = _serializer()
        self.handles = {t.name: writer.add_topic(full_name(t.name), t.type_name)
                        for t in topics}
        node = load_params('sim.yaml', node='sim_node')['node']
        self.wing_step = int(node['wing_state_substeps'])
        self.wing_t: list[float] = []
        self.wing_angles: list[np.ndarray] = []

    def _put(self, topic, msg, log_ns: int) -> None:
        handle = self.handles.get(topic.name)
        if handle is not None:
            self.writer.write(handle, log_ns, self.serialize(msg))

    def tick(self) -> None:
        loop = self.loop
        res, out, state = loop.result, loop.last, loop.state
        for s in res.sensors.imu:
            self._put(IMU_RAW, convert.imu_msg(s), _ns(s.t) + SIM_DELAY_NS)
        for s in res.sensors.mag:
            self._put(MAG, convert.mag_msg(s), _ns(s.t) + SIM_DELAY_NS)
        for s in res.sensors.mocap:
            self._put(MOCAP_POSE, convert.pose_msg(s), _ns(s.t_arrival) + SIM_DELAY_NS)
        t = loop.t
        self._put(GROUND_TRUTH, convert.odometry_msg(state.t, state.position, state.quat,
                                                     state.velocity, state.omega),
                  _ns(state.t) + SIM_DELAY_NS)
        plant = loop.plant
        k0 = plant.k - plant.n_sub
        snap = res.snapshot
        for i in range((-k0) % self.wing_step, snap.shape[0], self.wing_step):
            tw = (k0 + i) * plant.dt
            angles = snap[i, COL['wing_angles']].copy()
            self.wing_t.append(convert.from_stamp(convert.to_stamp(tw)))
            self.wing_angles.append(angles)
            self._put(WING_STATE, convert.wing_state_msg(tw, angles, snap[i, COL['wing_rates']]),
                      _ns(tw) + SIM_DELAY_NS)
        from rosgraph_msgs.msg import Clock
        self._put(CLOCK_TOPIC, Clock(clock=convert.to_stamp(t)), _ns(t) + SIM_DELAY_NS)
        att = out.attitude
        fused = convert.imu_msg(ImuSample(t, att.omega, np.zeros(3)))
        fused.orientation_covariance[0] = 0.0
        q = fused.orientation
        q.w, q.x, q.y, q.z = (float(v) for v in att.quat)
        self._put(IMU_FUSED, fused, _ns(t) + STACK_DELAY_NS)
        pos = out.position
        self._put(ODOM, convert.odometry_msg(t, pos.position, att.quat, pos.velocity,
                                             att.omega), _ns(t) + STACK_DELAY_NS)
        self._put(WINGBEAT_CMD, convert.command_msg(out.command, t), _ns(t) + STACK_DELAY_NS)
        self._put(CONTROLLER_STATE, convert.labelled_array_msg(out.telemetry, TELEMETRY_LABELS),
                  _ns(t) + STACK_DELAY_NS)

    def setpoint(self, t: float, position: Sequence[float], yaw: float) -> None:
        msg = convert.pose_msg(MocapSample(t, t, np.asarray(position, dtype=float),
                                           euler_to_quat(0.0, 0.0, yaw)))
        self._put(SETPOINT, msg, _ns(t) + STACK_DELAY_NS)


Action = Callable[[ClosedLoop, Callable[[Sequence[float], float], None]], None]


def fly_bag(path: Path, duration: float, script: Sequence[tuple[float, Action]] = (),
            seed: int = 1, topics: Sequence = ALL_TOPICS) -> RecordedFlight:
    """Fly `duration` s of ClosedLoop and write its bag at `path`.

    `script` holds (time [s], action(loop, setpoint)) pairs run at the first tick at or after
    their time; an action calls the supervisor and may call ``setpoint(position, yaw)``, which
    both moves the controller's hover point and publishes the setpoint message.
    """
    loop = ClosedLoop(load_plant_config(), load_stack_config(), seed=seed)
    writer = BagWriter(path, WRITER)
    rec = _Recorder(writer, loop, topics)
    flight = RecordedFlight(path, {}, np.zeros(0), np.zeros((0, 4)))
    pending = sorted(script, key=lambda item: item[0])

    def setpoint(position: Sequence[float], yaw: float) -> None:
        ok, msg = loop.supervisor.set_setpoint(loop.t, position, yaw)
        assert ok, msg
        rec.setpoint(loop.t, position, yaw)
        flight.setpoints.append((loop.t, tuple(float(v) for v in position), float(yaw)))

    ticks = int(round(duration / loop.period))
    for _ in range(ticks):
        while pending and loop.t >= pending[0][0] - 1e-9:
            pending.pop(0)[1](loop, setpoint)
        loop.step()
        rec.tick()
    writer.close()
    flight.log = loop.log.arrays()
    flight.wing_t = np.asarray(rec.wing_t)
    flight.wing_angles = np.asarray(rec.wing_angles).reshape(-1, 4)
    flight.duration = loop.t
    return flight


def takeoff(loop: ClosedLoop, _setpoint) -> None:
    """Script action: take off."""
    ok, msg = loop.supervisor.takeoff(loop.t)
    assert ok, msg


def land(loop: ClosedLoop, _setpoint) -> None:
    """Script action: land."""
    ok, msg = loop.supervisor.land(loop.t)
    assert ok, msg


def escape(target: Sequence[float], yaw: float) -> Action:
    """Script action: jump the setpoint to `target` with heading `yaw` and flag the maneuver."""
    def action(loop: ClosedLoop, setpoint) -> None:
        setpoint(target, yaw)
        loop.supervisor.set_maneuver(True)
    return action


def write_series_bag(path: Path, t: np.ndarray, position: np.ndarray, velocity: np.ndarray,
                     yaw: np.ndarray, controller: dict[str, np.ndarray] | None = None,
                     setpoints: Sequence[tuple[float, Sequence[float], float]] = (),
                     truth_topic=GROUND_TRUTH) -> None:
    """Write a constructed trajectory with its truth, controller state and setpoints.

    The truth is Odometry on `truth_topic` (or PoseStamped for mocap/pose); `controller` maps
    telemetry labels to (n,) values on the same times (others are 0); `setpoints` are
    (t, position, yaw) messages.
    """
    serialize = _serializer()
    with BagWriter(path, WRITER) as writer:
        truth = writer.add_topic(full_name(truth_topic.name), truth_topic.type_name)
        ctrl = (writer.add_topic(full_name(CONTROLLER_STATE.name), CONTROLLER_STATE.type_name)
                if controller is not None else None)
        sp = (writer.add_topic(full_name(SETPOINT.name), SETPOINT.type_name)
              if setpoints else None)
        pending = sorted(setpoints, key=lambda s: s[0])
        for i, ti in enumerate(t):
            while pending and pending[0][0] <= ti + 1e-9:
                ts, p, psi = pending.pop(0)
                msg = convert.pose_msg(MocapSample(ts, ts, np.asarray(p, dtype=float),
                                                   euler_to_quat(0.0, 0.0, psi)))
                writer.write(sp, _ns(ts) + STACK_DELAY_NS, serialize(msg))
            q = euler_to_quat(0.0, 0.0, float(yaw[i]))
            if truth_topic.type_name == GROUND_TRUTH.type_name:
                msg = convert.odometry_msg(float(ti), position[i], q, velocity[i], np.zeros(3))
            else:
                msg = convert.pose_msg(MocapSample(float(ti), float(ti), position[i], q))
            writer.write(truth, _ns(ti) + SIM_DELAY_NS, serialize(msg))
            if ctrl is not None:
                row = [float(controller[k][i]) if k in controller else 0.0
                       for k in TELEMETRY_LABELS]
                writer.write(ctrl, _ns(ti) + STACK_DELAY_NS,
                             serialize(convert.labelled_array_msg(row, TELEMETRY_LABELS)))


def copy_bag(src: Path, dst: Path, keep: Callable[[str, int], bool]) -> dict[str, int]:
    """Copy a bag message by message, keeping those with ``keep(topic, index in topic)``.

    A topic none of whose messages is kept is left out entirely. Returns the kept counts.
    """
    from flapping_flight.bag.reader import BagReader
    seen: dict[str, int] = {}
    kept: dict[str, int] = {}
    with BagReader(src) as reader, BagWriter(dst, WRITER) as writer:
        types = {name: info.type_name for name, info in reader.topics.items()}
        handles: dict[str, int] = {}
        for m in reader.messages():
            i = seen.get(m.topic, 0)
            seen[m.topic] = i + 1
            if not keep(m.topic, i):
                continue
            if m.topic not in handles:
                handles[m.topic] = writer.add_topic(m.topic, types[m.topic])
            writer.write(handles[m.topic], m.log_time_ns, m.data, m.publish_time_ns)
            kept[m.topic] = kept.get(m.topic, 0) + 1
    return kept
