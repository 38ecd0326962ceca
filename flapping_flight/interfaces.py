"""THE contract of the node graph: every topic, message type, QoS, frame id and service name.

Nothing else in the project writes a topic or service string. Names are relative so a namespace
can be pushed for several vehicles (ARCHITECTURE.md section 3). Message classes are imported
lazily (`Topic.msg_type`) so this module stays importable without a ROS runtime.
"""

from __future__ import annotations

from dataclasses import dataclass
import importlib
from typing import Any

WORLD_FRAME = 'world'
BODY_FRAME = 'base_link'

#: QoS profile names used below; `qos_profile` turns one into an rclpy QoSProfile.
SENSOR = 'sensor'        # best effort, keep last 10 (IMU, mocap, sim state)
RELIABLE = 'reliable'    # reliable, keep last 10 (commands, lockstep tokens, telemetry)
LATCHED = 'latched'      # reliable, transient local, keep last 1 (setpoints, mode/state)
CLOCK = 'clock'          # reliable, keep last 10 (/clock: lockstep answers every tick)


@dataclass(frozen=True)
class Topic:
    """A topic: relative name, message type as ``pkg/msg/Type``, QoS profile name, rate [Hz]."""

    name: str
    type_name: str
    qos: str
    rate_hz: float | None = None

    @property
    def msg_type(self) -> Any:
        """Return the message class (imports the ROS message package)."""
        return import_type(self.type_name)


@dataclass(frozen=True)
class Service:
    """A service: relative name and type as ``pkg/srv/Type``."""

    name: str
    type_name: str

    @property
    def srv_type(self) -> Any:
        """Return the service class (imports the ROS interface package)."""
        return import_type(self.type_name)


def import_type(type_name: str) -> Any:
    """Import a ROS interface class from ``pkg/msg/Type`` or ``pkg/srv/Type``."""
    pkg, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


CLOCK_TOPIC = Topic('/clock', 'rosgraph_msgs/msg/Clock', CLOCK, 500.0)
IMU_RAW = Topic('imu/data_raw', 'sensor_msgs/msg/Imu', SENSOR, 1000.0)
MAG = Topic('imu/mag', 'sensor_msgs/msg/MagneticField', SENSOR, 1000.0)
MOCAP_POSE = Topic('mocap/pose', 'geometry_msgs/msg/PoseStamped', SENSOR, 200.0)
IMU_FUSED = Topic('imu/data', 'sensor_msgs/msg/Imu', SENSOR, 500.0)
ODOM = Topic('odom', 'nav_msgs/msg/Odometry', SENSOR, 500.0)
SETPOINT = Topic('setpoint', 'geometry_msgs/msg/PoseStamped', LATCHED, None)
#: controller_node: the same move as a step, the reference put at rest at the new point at
#: once (the escape's setpoint jump, policy.yaml ``task.setpoint: jump``); HOVER only.
#: Volatile: a controller started later must not replay an old jump.
SETPOINT_JUMP = Topic('setpoint/jump', 'geometry_msgs/msg/PoseStamped', RELIABLE, None)
WINGBEAT_CMD = Topic('wingbeat_cmd', 'std_msgs/msg/Float64MultiArray', RELIABLE, 500.0)
POLICY_RESIDUAL = Topic('policy/residual', 'std_msgs/msg/Float64MultiArray', RELIABLE, 500.0)
#: policy_node: the escape's state (phase, armed, reason, t0, completion), on every change.
POLICY_STATE = Topic('policy/state', 'diagnostic_msgs/msg/DiagnosticStatus', LATCHED, None)
CONTROLLER_STATE = Topic('controller/state', 'std_msgs/msg/Float64MultiArray', SENSOR, 500.0)
GROUND_TRUTH = Topic('sim/ground_truth', 'nav_msgs/msg/Odometry', SENSOR, 500.0)
WING_STATE = Topic('sim/wing_state', 'sensor_msgs/msg/JointState', SENSOR, 1000.0)
DIAGNOSTICS = Topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', RELIABLE, 1.0)

ESCAPE_TRIGGER = Service('escape/trigger', 'std_srvs/srv/Trigger')
TAKEOFF = Service('takeoff', 'std_srvs/srv/Trigger')
LAND = Service('land', 'std_srvs/srv/Trigger')
#: controller_node: fly the figure-8 from HOVER (back to HOVER at its end; `land` ends it early).
TRACK = Service('track', 'std_srvs/srv/Trigger')
#: controller_node: arm (true) / disarm (false) the policy residual input and the maneuver flag.
MANEUVER = Service('maneuver', 'std_srvs/srv/SetBool')
SIM_RESET = Service('sim/reset', 'std_srvs/srv/Trigger')
#: Robot arming (hardware_bridge_node only; the simulated plant needs no arming).
ARM = Service('arm', 'std_srvs/srv/Trigger')
DISARM = Service('disarm', 'std_srvs/srv/Trigger')

#: Joint names published on sim/wing_state, in TrueState.wing_angles order.
WING_JOINTS = ('left_stroke', 'left_rotate', 'right_stroke', 'right_rotate')

TOPICS = (CLOCK_TOPIC, IMU_RAW, MAG, MOCAP_POSE, IMU_FUSED, ODOM, SETPOINT, WINGBEAT_CMD,
          POLICY_RESIDUAL, CONTROLLER_STATE, GROUND_TRUTH, WING_STATE, DIAGNOSTICS)
SERVICES = (ESCAPE_TRIGGER, TAKEOFF, LAND, TRACK, MANEUVER, SIM_RESET, ARM, DISARM)


def qos_overriding() -> Any:
    """Return the options that let a subscription's QoS be set by node parameters, ROS 2's way.

    ``-p qos_overrides./imu/data_raw.subscription.depth:=2000`` (also ``history`` and
    ``reliability``), read once when the node starts: a bag replayed into a node on a loaded
    machine keeps every sample in a deep queue where the sensor QoS's 10 overflow in a stall.
    """
    from rclpy.qos_overriding_options import QoSOverridingOptions
    return QoSOverridingOptions.with_default_policies()


def qos_profile(name: str) -> Any:
    """Return the rclpy QoSProfile for a profile name used in this module."""
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                           ReliabilityPolicy)
    if name == SENSOR:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                          reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE)
    if name == RELIABLE:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    if name == LATCHED:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    if name == CLOCK:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    raise ValueError(f'unknown QoS profile name {name!r}')
