"""position_fusion_node: delayed-mocap position fusion, one tick per imu/data message.

Subscribes mocap/pose (stamped at capture, arriving late) and imu/data (one per 500 Hz tick from
marg_fusion_node), publishes odom and /diagnostics. The mocap poses received since the previous
tick are queued (their arrival time is the tick that consumes them); on imu/data stamped t the
node calls `FlightStack.position_step` (t, the tick's rates and mean specific force, the fused
attitude, the queued poses) on a position-only part of the stack and publishes odom stamped t
(`convert.estimate_msg`): fused position and the message's attitude, world velocity, the fused
body rates, the filter's position and velocity covariance, and the two health flags
(``pose.covariance[0]`` = -1: position unhealthy, ``pose.covariance[21]`` = -1: attitude
unhealthy). The controller reads back exactly `flapping_flight.stack.estimate_from` of the
ROS-free loop (`convert.estimate_fields`). A tick not later than the previous one is dropped
(counted).

Under ``use_sim_time`` a pose belongs to the tick whose /clock the plant published next (the
plant publishes a tick's samples, the poses among them, then its /clock, from one process):
the node compares the DDS source timestamps of the poses and of /clock, so neither the order in
which the executor serves the two topics nor the plant running one tick ahead (pipelined
lockstep) nor the two paths (plant -> here, plant -> marg_fusion_node -> here) can move a pose
to another tick; the tick stamped t runs once /clock has reached t, with exactly the poses the
ROS-free loop gives it. At most ``node.max_clock_hold`` ticks wait for /clock (then the oldest
runs anyway, with every pose received, counted). Without sim time every pose received before a
tick goes into it.

Parameters: ``position_fusion.*`` (stack.yaml ``position_fusion_node.position_fusion``, plus
``position_fusion.gravity`` and ``position_fusion.accel_range`` whose defaults are sim.yaml
``sim.gravity`` and stack.yaml ``marg.accel_range``) and ``node.*`` (stack_nodes.yaml). A valid
runtime update of ``position_fusion.*`` restarts the filter (it re-initialises from the next
mocap pose: change it on the ground); an invalid one is rejected with the reason.
"""

from __future__ import annotations

from collections import deque

from flapping_flight.config import ConfigError
from flapping_flight.control import Estimate
from flapping_flight.datatypes import MocapSample
from flapping_flight.estimation import PositionConfig, PositionFilter
from flapping_flight.estimation.load import (load_gravity, MARG_KEY, MARG_NODE, POSITION_KEY,
                                             POSITION_NODE)
from flapping_flight.interfaces import (CLOCK_TOPIC, DIAGNOSTICS, IMU_FUSED, MOCAP_POSE, ODOM,
                                        qos_overriding, qos_profile)
from flapping_flight.nodes import convert, wire
from flapping_flight.nodes.diagnostics import after_tick, diagnostic_array, OK, WARN
from flapping_flight.nodes.params import ConfigParameters, ParameterFileError
from flapping_flight.nodes.runner import run_node
from flapping_flight.nodes.stack_nodes import (check_overrides, NODE_KEY, node_settings,
                                               Periodic, PositionNodeConfig, seconds_ns,
                                               stack_part, stack_section)
from rclpy.node import Node


class PositionFusionNode(Node):
    """The position filter between imu/data + mocap/pose and odom."""

    def __init__(self) -> None:
        super().__init__(POSITION_NODE)
        section = stack_section(POSITION_NODE, POSITION_KEY)
        marg = stack_section(MARG_NODE, MARG_KEY)
        try:
            injected = {'gravity': load_gravity(), 'accel_range': marg['accel_range']}
        except (ConfigError, FileNotFoundError) as exc:
            raise ParameterFileError(f'{POSITION_NODE}: {exc}') from exc
        except KeyError:
            raise ParameterFileError(f'{POSITION_NODE}: stack.yaml: key '
                                     f'{MARG_NODE}.ros__parameters.{MARG_KEY}.accel_range: '
                                     f'missing') from None
        self._position = ConfigParameters(self, POSITION_KEY, PositionConfig,
                                          {**section, **injected},
                                          on_change=self._on_position_change)
        self._node = ConfigParameters(self, NODE_KEY, PositionNodeConfig,
                                      node_settings(POSITION_NODE),
                                      on_change=self._on_node_change)
        check_overrides(self, (POSITION_KEY, NODE_KEY))
        self.stack = stack_part(position=self._position.value)
        self._mocap: list[tuple[int, MocapSample]] = []
        self._pending: deque = deque()
        self._clocks: deque[tuple[int, int]] = deque(
            maxlen=2 * self._node.value.max_clock_hold)
        self._clock_ns: int | None = None
        self._boundary: int | None = None
        self._gate = bool(self.get_parameter('use_sim_time').value)
        self._t_last: float | None = None
        self._healthy: bool | None = None
        self._diag = Periodic(self._node.value.diagnostics_period)
        self.counters = {'ticks': 0, 'stale_ticks': 0, 'mocap_received': 0, 'clock_overruns': 0,
                         'late_mocap': 0}
        self._pub = self.create_publisher(ODOM.msg_type, ODOM.name, qos_profile(ODOM.qos))
        self._diag_pub = self.create_publisher(DIAGNOSTICS.msg_type, DIAGNOSTICS.name,
                                               qos_profile(DIAGNOSTICS.qos))
        # Raw: the hot path decodes and encodes its CDR itself (`wire`).
        self.create_subscription(MOCAP_POSE.msg_type, MOCAP_POSE.name, self._on_mocap,
                                 qos_profile(MOCAP_POSE.qos), raw=True,
                                 qos_overriding_options=qos_overriding())
        if self._gate:
            self.create_subscription(CLOCK_TOPIC.msg_type, CLOCK_TOPIC.name, self._on_clock,
                                     qos_profile(CLOCK_TOPIC.qos), raw=True,
                                     qos_overriding_options=qos_overriding())
        self.create_subscription(IMU_FUSED.msg_type, IMU_FUSED.name, self._on_imu,
                                 qos_profile(IMU_FUSED.qos), raw=True,
                                 qos_overriding_options=qos_overriding())
        self.get_logger().info('position fusion ready' + (
            f': ticks wait for {CLOCK_TOPIC.name} (use_sim_time)' if self._gate else ''))

    # ------------------------------------------------------------------ parameters
    def _on_position_change(self, cfg: PositionConfig) -> None:
        self.stack.position = PositionFilter(cfg)
        self.get_logger().warn('position_fusion parameters changed: filter restarted '
                               '(re-initialised from the next mocap pose)')

    def _on_node_change(self, cfg: PositionNodeConfig) -> None:
        self._diag = Periodic(cfg.diagnostics_period)

    # --------------------------------------------------------------------- inputs
    def _on_mocap(self, buf: bytes, info: dict) -> None:
        self.counters['mocap_received'] += 1
        src = info['source_timestamp']
        if self._boundary is not None and src <= self._boundary:
            self.counters['late_mocap'] += 1
            self.get_logger().warn(
                f'{MOCAP_POSE.name} published before the /clock of the fused tick '
                f't={self._t_last:.6f} s arrived after it: fused one tick late',
                throttle_duration_sec=1.0)
        self._mocap.append((src, wire.mocap_sample(buf, float('nan'))))

    def _on_clock(self, buf: bytes, info: dict) -> None:
        self._clock_ns = wire.clock_ns(buf)
        self._clocks.append((self._clock_ns, info['source_timestamp']))
        while self._pending and seconds_ns(self._pending[0][0]) <= self._clock_ns:
            self._tick(*self._pending.popleft())

    def _on_imu(self, buf: bytes) -> None:
        fields = wire.fused_imu_fields(buf)
        if self._gate and (self._pending or self._clock_ns is None
                           or seconds_ns(fields[0]) > self._clock_ns):
            self._pending.append(fields)
            if len(self._pending) > self._node.value.max_clock_hold:
                self.counters['clock_overruns'] += 1
                self._tick(*self._pending.popleft())
            return
        self._tick(*fields)

    def _take_mocap(self, t: float) -> list[MocapSample]:
        """Return the poses the tick ending at t consumes (arrival time t)."""
        boundary = None
        if self._gate:
            t_ns = seconds_ns(t)
            boundary = next((src for c, src in self._clocks if c >= t_ns), None)
        if boundary is None:
            taken, self._mocap = self._mocap, []
        else:
            taken = [m for m in self._mocap if m[0] <= boundary]
            self._mocap = [m for m in self._mocap if m[0] > boundary]
            self._boundary = boundary
        return [MocapSample(m.t_capture, t, m.position, m.quat) for _, m in taken]

    def _tick(self, t: float, quat, tick_imu, attitude_healthy: bool) -> None:
        if self._t_last is not None and not t > self._t_last:
            self.counters['stale_ticks'] += 1
            self.get_logger().warn(f'{IMU_FUSED.name} at t={t:.6f} s is not after the previous '
                                   f'tick ({self._t_last:.6f} s): dropped',
                                   throttle_duration_sec=1.0)
            return
        if self._t_last is None:
            clock = '' if not self._gate else f', /clock at {(self._clock_ns or 0) * 1e-9:.3f} s'
            self.get_logger().info(f'first tick: t={t:.3f} s{clock}')
        self._t_last = t
        mocap = self._take_mocap(t)
        pos = self.stack.position_step(t, tick_imu, quat, mocap)
        est = Estimate(pos.t, pos.position, pos.velocity, quat, tick_imu.gyro, pos.healthy,
                       attitude_healthy)
        self._pub.publish(wire.estimate(est, pos.covariance))
        self.counters['ticks'] += 1
        if self._healthy is not None and self._healthy != pos.healthy:
            self.get_logger().info(f'position {"healthy" if pos.healthy else "unhealthy"} at '
                                   f't={t:.3f} s (mocap age {pos.mocap_age:.3f} s)')
        self._healthy = pos.healthy
        if self._diag.due(t):
            after_tick(self, self._diagnostics, t, pos)

    def _diagnostics(self, t: float, pos) -> None:
        filt = self.stack.position
        level, message = (OK, 'fusing') if pos.healthy else (
            WARN, 'waiting for mocap' if not filt.initialized else 'mocap lost')
        values = dict(self.counters, healthy=pos.healthy, initialized=filt.initialized,
                      mocap_age=pos.mocap_age, sim_time=t)
        values.update({f'rejected_{k}': v for k, v in filt.rejected.items()})
        self._diag_pub.publish(diagnostic_array(convert.to_stamp(t), POSITION_NODE, level,
                                                message, values))


def main(args: list[str] | None = None) -> int:
    """Run position_fusion_node."""
    return run_node(PositionFusionNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
