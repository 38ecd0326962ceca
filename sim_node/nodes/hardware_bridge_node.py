"""hardware_bridge_node: the robot behind the sensor and command topics, in place of sim_node.

Serves what the robot provides with the topics, types, QoS and frames of ``sim_node``
(`flapping_flight.interfaces`): publishes ``imu/data_raw`` and ``imu/mag`` from the robot's
HIGHRES_IMU stream (1 kHz, frame ``base_link``) and ``/diagnostics`` (link health every
``bridge.diagnostics_period``); subscribes ``wingbeat_cmd`` and forwards it as
SET_ACTUATOR_CONTROL_TARGET; serves ``arm`` and ``disarm`` (std_srvs/Trigger, answered from the
robot's COMMAND_ACK). The link is MAVLink 2 over UDP (``udp://``) or a serial port
(``serial://``), chosen by the ``bridge.url`` parameter; the rules (stamp mapping, stale
commands, link loss) are in `sim_node.link.bridge`, the wire format in
`sim_node.link.protocol`, the robot's side in `sim_node.link.firmware`.

Time: on hardware the graph runs on wall time, so this node publishes no /clock and every node
runs with ``use_sim_time`` false (the node refuses to start with it true). IMU samples are
stamped with the robot's sampling instants mapped onto the node clock (system time), the clock
the external mocap driver stamps with, so the position fusion can line the two up.

Mocap: not served here. An external ROS 2 motion-capture driver publishes the robot's
geometry_msgs/PoseStamped (world frame z up, stamped at capture) and is remapped onto
``mocap/pose``, for example
``ros2 run vrpn_mocap client_node --ros-args -r /vrpn_mocap/hummingbird/pose:=mocap/pose``
(or ``mocap4r2``/``motion_capture_tracking`` with the same ``-r`` remap), or the subscriber
is remapped instead: ``flapping-flight launch hardware --remap
position_fusion_node:mocap/pose:=/vrpn_mocap/hummingbird/pose`` (a remap renames the topic
of the node it is given to: ``from`` is that node's name, ``to`` the one on the graph).

Safety: a command whose stamp (the data it answers) is older than ``bridge.max_command_age``
is rejected and counted. When nothing is heard from the robot for ``bridge.link_timeout`` the
link is reported lost (error log, /diagnostics level ERROR) and commands are no longer
forwarded, so the robot's watchdog cuts the motors and latches its failsafe. The stack learns
it from its inputs: the stack's nodes tick on their input stamps, so instead of falling silent
``imu/data_raw`` and ``imu/mag`` carry missing samples (NaN values, on the robot's sample
spacing, stamped on the node clock) while the link is lost; the MARG filter rejects them and
turns unhealthy after its ``imu_timeout``, and the controller's supervisor, after its bridging
ticks, cuts the motors (FAILSAFE, latched). Arming needs a live command stream (the controller
publishing motors-off commands) and is the only way out of the robot's failsafe.

Parameters: ``link.*`` (params/hardware.yaml ``/**`` section: MAVLink ids, heartbeat period)
and ``bridge.*`` (``hardware_bridge_node.bridge``: url, link_timeout, max_command_age,
clock_drift_tolerance, clock_step, clock_step_samples, ack_timeout, diagnostics_period), declared
with types, ranges and units
and checked at runtime (a new url applies at the next start). The command scale on the wire is
not a parameter: both ends derive it from params/sim.yaml ``sim.command``.

The link is read by a thread of its own (the executor cannot wait on a socket), which
publishes the IMU samples as they arrive; commands are sent from the subscription callback.
The ``arm``/``disarm`` callbacks wait for the ACK up to ``bridge.ack_timeout``, holding the
executor (commands queue meanwhile): arming happens on the ground, under motors-off commands.
"""

from __future__ import annotations

import select
import threading
import time
from typing import Any

from flapping_flight.config import ConfigError, load_params
from flapping_flight.interfaces import (ARM, DIAGNOSTICS, DISARM, IMU_RAW, MAG, qos_profile,
                                        WINGBEAT_CMD)
from flapping_flight.nodes import convert, wire
from flapping_flight.nodes.diagnostics import diagnostic_array
from flapping_flight.nodes.params import ConfigParameters, ParameterFileError
from flapping_flight.nodes.runner import run_node
from flapping_flight.realtime import StealMeter
from pymavlink.dialects.v20 import common as mavlink
from rclpy.node import Node
from sim_node.link.bridge import BridgeLinkConfig, LinkBridge, LinkState, Received
from sim_node.link.params import BRIDGE_NODE, HARDWARE, load_command_scale
from sim_node.link.protocol import CommandAck, LinkConfig
from sim_node.link.transport import LinkUrlError, open_transport, parse_url, Transport

#: Longest wait of the link thread, so a stop request is seen promptly [s].
LOOP_WAIT = 0.05
#: Pause after a readable descriptor gave no data (a closed pty, an ICMP error) [s].
ERROR_PAUSE = 0.002


class HardwareBridgeNode(Node):
    """The robot link behind ``imu/data_raw``, ``imu/mag`` and ``wingbeat_cmd``.

    Parameters
    ----------
    transport
        An open link to use instead of opening ``bridge.url`` (tests); the caller closes it.
    node_options
        Passed to `rclpy.node.Node` (``context``, ``parameter_overrides``, ...).

    """

    def __init__(self, transport: Transport | None = None, **node_options: Any) -> None:
        super().__init__(BRIDGE_NODE, **node_options)
        if self.get_parameter('use_sim_time').value:
            raise ParameterFileError(f'{BRIDGE_NODE}: use_sim_time must be false: the robot '
                                     'runs on wall time and nothing publishes /clock')
        try:
            params = load_params(HARDWARE, node=BRIDGE_NODE)
            scale = load_command_scale()
        except (ConfigError, FileNotFoundError) as exc:
            raise ParameterFileError(f'{BRIDGE_NODE}: {exc}') from exc
        self._link = ConfigParameters(self, 'link', LinkConfig, params['link'])
        self._bridge = ConfigParameters(self, 'bridge', BridgeLinkConfig, params['bridge'],
                                        on_change=self._on_bridge_change)
        cfg = self._bridge.value
        try:
            if parse_url(cfg.url).scheme not in ('udp', 'serial'):
                raise LinkUrlError(f'link url {cfg.url!r}: expected a udp:// or serial:// url')
            self.transport = open_transport(cfg.url) if transport is None else transport
        except (LinkUrlError, OSError) as exc:
            raise ParameterFileError(f'{BRIDGE_NODE}: parameter bridge.url: {exc}') from exc
        self._owns_transport = transport is None
        self.core = LinkBridge(cfg, self._link.value, scale)
        self._lock = threading.Lock()
        self._ack_event = threading.Event()
        self._ack: CommandAck | None = None
        self._imu_pub = self.create_publisher(IMU_RAW.msg_type, IMU_RAW.name,
                                              qos_profile(IMU_RAW.qos))
        self._mag_pub = self.create_publisher(MAG.msg_type, MAG.name, qos_profile(MAG.qos))
        self._diag_pub = self.create_publisher(DIAGNOSTICS.msg_type, DIAGNOSTICS.name,
                                               qos_profile(DIAGNOSTICS.qos))
        self.create_subscription(WINGBEAT_CMD.msg_type, WINGBEAT_CMD.name, self._on_command,
                                 qos_profile(WINGBEAT_CMD.qos), raw=True)
        self.create_service(ARM.srv_type, ARM.name, lambda req, res: self._arm(True, res))
        self.create_service(DISARM.srv_type, DISARM.name,
                            lambda req, res: self._arm(False, res))
        self._steal = StealMeter()
        self._diag_timer = self.create_timer(cfg.diagnostics_period, self._diagnostics)
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._link_loop, name='robot_link', daemon=True)
        self._thread.start()
        self.get_logger().info(f'robot link on {self.transport.description}')

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _on_bridge_change(self, cfg: BridgeLinkConfig) -> None:
        with self._lock:
            old = self.core.config
            self.core.configure(cfg)
        if cfg.url != old.url:
            self.get_logger().warn('bridge.url changes take effect at the next start')
        if cfg.diagnostics_period != old.diagnostics_period:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(cfg.diagnostics_period, self._diagnostics)

    # ------------------------------------------------------------------------- link side
    def _link_loop(self) -> None:
        core, tx, log = self.core, self.transport, self.get_logger()
        fd = tx.fileno()
        while not self._stop.is_set():
            wait = (core.next_deadline_ns(time.monotonic_ns()) - time.monotonic_ns()) * 1e-9
            fill = core.fill_period
            if fill is not None:
                wait = min(wait, fill)
            readable, _, _ = select.select([fd], [], [], min(max(wait, 0.0), LOOP_WAIT))
            with self._lock:
                # Read even when select saw nothing: this thread may have been descheduled
                # since, and the loss check must never run with frames left unread.
                data = tx.recv()
                out = Received()
                if data:
                    out = core.receive(data, time.monotonic_ns(), self._now_ns())
                lost = core.poll(time.monotonic_ns())
                missing = core.fill(self._now_ns())
                beat = core.heartbeat(time.monotonic_ns())
                if beat is not None:
                    tx.send(beat)
            if lost is not None:
                log.error(f'{lost}: no longer forwarding {WINGBEAT_CMD.name}; {IMU_RAW.name} '
                          'carries missing (NaN) samples until the robot is heard again')
            out.imu += missing.imu
            out.mag += missing.mag
            if not self.context.ok():
                break                   # shutting down: the publishers are gone
            self._publish(out)
            if readable and not data:
                self._stop.wait(ERROR_PAUSE)

    def _publish(self, out: Received) -> None:
        log = self.get_logger()
        for s in out.imu:
            self._imu_pub.publish(wire.imu_raw(s))
        for m in out.mag:
            self._mag_pub.publish(wire.mag(m))
        for ack in out.acks:
            if ack.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                self._ack = ack
                self._ack_event.set()
        for event in out.events:
            if 'FAILSAFE' in event:
                log.warn(event)
            else:
                log.info(event)

    # ---------------------------------------------------------------------- graph side
    def _on_command(self, buf: bytes) -> None:
        try:
            cmd, stamp = wire.command_fields(buf)
        except convert.MalformedCommand as exc:
            with self._lock:
                self.core.count_malformed_command()
            self.get_logger().warn(f'rejected {WINGBEAT_CMD.name}: {exc}',
                                   throttle_duration_sec=1.0)
            return
        with self._lock:
            frame, why = self.core.command(cmd, stamp, time.monotonic_ns(), self._now_ns())
            if frame is not None:
                self.transport.send(frame)
        if why and why != 'link_down':
            self.get_logger().warn(f'rejected {WINGBEAT_CMD.name} stamped {stamp:.6f} s: {why} '
                                   f'(limit {self.core.config.max_command_age * 1e3:g} ms)',
                                   throttle_duration_sec=1.0)

    def _arm(self, arm: bool, response):
        what = 'arm' if arm else 'disarm'
        with self._lock:
            link = self.core.state
            self._ack_event.clear()
            self._ack = None
            sent = self.transport.send(self.core.arm_frame(arm))
        if link != LinkState.UP:
            response.success = False
            response.message = (f'link {link.value}: {what} request sent anyway; without '
                                'commands the robot watchdog keeps the motors off')
        elif not sent:
            response.success = False
            response.message = f'{what} request dropped by {self.transport.description}'
        elif not self._ack_event.wait(self.core.config.ack_timeout):
            response.success = False
            response.message = (f'no COMMAND_ACK within {self.core.config.ack_timeout * 1e3:g}'
                                f' ms: robot state {self._robot_state()}')
        elif self._ack.result == mavlink.MAV_RESULT_ACCEPTED:
            response.success = True
            response.message = f'robot {what}ed'
        else:
            name = mavlink.enums['MAV_RESULT'][self._ack.result].name
            hint = (f' (arming needs a live command stream: is the controller publishing '
                    f'{WINGBEAT_CMD.name}?)' if arm else '')
            response.success = False
            response.message = f'robot refused to {what}: {name}{hint}'
        # rclpy ties a severity to each logging call site: one call per severity.
        if response.success:
            self.get_logger().info(f'{what}: {response.message}')
        else:
            self.get_logger().error(f'{what}: {response.message}')
        return response

    def _robot_state(self) -> str:
        state = self.core.robot_state
        return 'unknown' if state is None else state.name

    def _diagnostics(self) -> None:
        with self._lock:
            level, message, values = self.core.health(time.monotonic_ns())
            st = self.transport.stats
            values.update(tx_dropped=st.tx_dropped, tx_errors=st.tx_errors,
                          rx_errors=st.rx_errors, bytes_received=st.bytes_received,
                          bytes_sent=st.bytes_sent)
        self._steal.report(values)     # the hypervisor's share since the last report
        self._diag_pub.publish(diagnostic_array(
            convert.to_stamp(self._now_ns() * 1e-9), BRIDGE_NODE, level, message, values,
            hardware_id=self.transport.description))

    def close(self) -> None:
        """Stop the link thread, ask the robot to disarm, and close an owned transport."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        with self._lock:
            self.transport.send(self.core.arm_frame(False))
            if self._owns_transport:
                self.transport.close()


def main(args: list[str] | None = None) -> int:
    """Run hardware_bridge_node."""
    return run_node(HardwareBridgeNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
