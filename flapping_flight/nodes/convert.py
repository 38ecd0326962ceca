"""Conversions between the project's data types and standard ROS 2 messages.

The only place a message field is read or written. Stamps are sim (or robot) time in seconds;
`to_stamp`/`from_stamp` convert exactly at the nanosecond. Command-like arrays
(`wingbeat_cmd`, `policy/residual`) are Float64MultiArray with a labelled layout: the four
channels of `COMMAND_LABELS` followed by ``stamp``, the time [s] of the sensor data the command
was computed from (lockstep matches on it; the plant side rejects stale commands with it).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from flapping_flight.control.inputs import Estimate
from flapping_flight.datatypes import (COMMAND_LABELS, ImuSample, MagSample, MocapSample,
                                       TrueState)
from flapping_flight.geometry import euler_to_quat, quat_to_euler_floats
from flapping_flight.interfaces import BODY_FRAME, WING_JOINTS, WORLD_FRAME
import numpy as np

STAMPED_LABELS = COMMAND_LABELS + ('stamp',)

#: Health flags on the fused topics: imu/data ``orientation_covariance[0]`` and odom
#: ``pose.covariance[0]`` (position) / ``pose.covariance[21]`` (attitude) hold -1 when unhealthy
#: (the REP-145 "no estimate" marker); a healthy estimate carries its variance (>= 0) there.
UNHEALTHY = -1.0
POSITION_HEALTH_INDEX = 0
ATTITUDE_HEALTH_INDEX = 21


def to_stamp(t: float) -> Any:
    """Return a builtin_interfaces/Time for t seconds (t >= 0)."""
    from builtin_interfaces.msg import Time
    ns = int(round(t * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def from_stamp(stamp: Any) -> float:
    """Return seconds from a builtin_interfaces/Time."""
    return stamp.sec + stamp.nanosec * 1e-9


def imu_msg(sample: ImuSample) -> Any:
    """Return a sensor_msgs/Imu (no orientation) for a raw IMU sample."""
    from sensor_msgs.msg import Imu
    msg = Imu()
    msg.header.stamp = to_stamp(sample.t)
    msg.header.frame_id = BODY_FRAME
    msg.orientation_covariance[0] = -1.0
    g, a = sample.gyro, sample.accel
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (
        float(g[0]), float(g[1]), float(g[2]))
    msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (
        float(a[0]), float(a[1]), float(a[2]))
    return msg


def imu_sample(msg: Any) -> ImuSample:
    """Return the ImuSample of a sensor_msgs/Imu."""
    w, a = msg.angular_velocity, msg.linear_acceleration
    return ImuSample(t=from_stamp(msg.header.stamp), gyro=np.array([w.x, w.y, w.z]),
                     accel=np.array([a.x, a.y, a.z]))


def fused_imu_msg(t: float, quat: Sequence[float], omega: Sequence[float],
                  accel: Sequence[float], healthy: bool) -> Any:
    """Return the imu/data sensor_msgs/Imu of one tick of the MARG fusion.

    orientation: the fused attitude (w, x, y, z), body to world; ``orientation_covariance[0]``
    is -1 when the filter is not healthy. angular_velocity: the bias-corrected rates [rad/s, B].
    linear_acceleration: the tick's mean specific force [m/s^2, B] (NaN when the tick had none).
    """
    from sensor_msgs.msg import Imu
    msg = Imu()
    msg.header.stamp = to_stamp(t)
    msg.header.frame_id = BODY_FRAME
    o = msg.orientation
    o.w, o.x, o.y, o.z = float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])
    if not healthy:
        msg.orientation_covariance[0] = UNHEALTHY
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (
        float(omega[0]), float(omega[1]), float(omega[2]))
    msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (
        float(accel[0]), float(accel[1]), float(accel[2]))
    return msg


def fused_imu_fields(msg: Any) -> tuple[float, np.ndarray, ImuSample, bool]:
    """Return (t, quat (4,), tick ImuSample (rates, mean specific force), healthy) of imu/data."""
    o = msg.orientation
    return (from_stamp(msg.header.stamp), np.array([o.w, o.x, o.y, o.z]), imu_sample(msg),
            bool(msg.orientation_covariance[0] != UNHEALTHY))


def mag_msg(sample: MagSample) -> Any:
    """Return a sensor_msgs/MagneticField for a magnetometer sample."""
    from sensor_msgs.msg import MagneticField
    msg = MagneticField()
    msg.header.stamp = to_stamp(sample.t)
    msg.header.frame_id = BODY_FRAME
    f = sample.field
    msg.magnetic_field.x, msg.magnetic_field.y, msg.magnetic_field.z = (
        float(f[0]), float(f[1]), float(f[2]))
    return msg


def mag_sample(msg: Any) -> MagSample:
    """Return the MagSample of a sensor_msgs/MagneticField."""
    f = msg.magnetic_field
    return MagSample(t=from_stamp(msg.header.stamp), field=np.array([f.x, f.y, f.z]))


def pose_msg(sample: MocapSample) -> Any:
    """Return a geometry_msgs/PoseStamped stamped at capture time."""
    from geometry_msgs.msg import PoseStamped
    msg = PoseStamped()
    msg.header.stamp = to_stamp(sample.t_capture) if sample.t_capture >= 0 else to_stamp(0.0)
    msg.header.frame_id = WORLD_FRAME
    _set_pose(msg.pose, sample.position, sample.quat)
    return msg


def mocap_sample(msg: Any, t_arrival: float) -> MocapSample:
    """Return the MocapSample of a geometry_msgs/PoseStamped received at t_arrival [s]."""
    p, q = msg.pose.position, msg.pose.orientation
    return MocapSample(t_capture=from_stamp(msg.header.stamp), t_arrival=t_arrival,
                       position=np.array([p.x, p.y, p.z]), quat=np.array([q.w, q.x, q.y, q.z]))


def _set_pose(pose: Any, position: Sequence[float], quat: Sequence[float]) -> None:
    pose.position.x, pose.position.y, pose.position.z = (
        float(position[0]), float(position[1]), float(position[2]))
    pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = (
        float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3]))


def setpoint_msg(t: float, position: Sequence[float], yaw: float) -> Any:
    """Return a setpoint geometry_msgs/PoseStamped (world position, heading as a yaw rotation)."""
    from geometry_msgs.msg import PoseStamped
    msg = PoseStamped()
    msg.header.stamp = to_stamp(t)
    msg.header.frame_id = WORLD_FRAME
    _set_pose(msg.pose, position, euler_to_quat(0.0, 0.0, float(yaw)))
    return msg


def setpoint_fields(msg: Any) -> tuple[str, tuple[float, float, float], float]:
    """Return (frame id, position [m], heading [rad]) of a setpoint PoseStamped.

    The heading is the Z-Y-X yaw of the orientation (roll and pitch are ignored).
    """
    p, q = msg.pose.position, msg.pose.orientation
    yaw = quat_to_euler_floats(q.w, q.x, q.y, q.z)[2]
    return msg.header.frame_id, (p.x, p.y, p.z), yaw


def odometry_msg(t: float, position: Sequence[float], quat: Sequence[float],
                 velocity: Sequence[float], omega: Sequence[float],
                 pose_covariance: np.ndarray | None = None,
                 twist_covariance: np.ndarray | None = None) -> Any:
    """Return a nav_msgs/Odometry: pose in world, linear twist in world, angular in body.

    The linear velocity is expressed in the world frame (child_frame_id stays the body frame
    for the angular part), as the position fusion estimates it; REP-105 users should note it.
    """
    from nav_msgs.msg import Odometry
    msg = Odometry()
    msg.header.stamp = to_stamp(t)
    msg.header.frame_id = WORLD_FRAME
    msg.child_frame_id = BODY_FRAME
    _set_pose(msg.pose.pose, position, quat)
    tw = msg.twist.twist
    tw.linear.x, tw.linear.y, tw.linear.z = (float(velocity[0]), float(velocity[1]),
                                             float(velocity[2]))
    tw.angular.x, tw.angular.y, tw.angular.z = (float(omega[0]), float(omega[1]),
                                                float(omega[2]))
    if pose_covariance is not None:
        msg.pose.covariance = [float(x) for x in np.asarray(pose_covariance).reshape(36)]
    if twist_covariance is not None:
        msg.twist.covariance = [float(x) for x in np.asarray(twist_covariance).reshape(36)]
    return msg


def odometry_fields(msg: Any) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (t, position, quat, velocity, omega) of a nav_msgs/Odometry."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    return (from_stamp(msg.header.stamp), np.array([p.x, p.y, p.z]),
            np.array([q.w, q.x, q.y, q.z]), np.array([lin.x, lin.y, lin.z]),
            np.array([ang.x, ang.y, ang.z]))


def estimate_msg(estimate: Estimate, covariance: np.ndarray | None = None) -> Any:
    """Return the odom nav_msgs/Odometry of a fused `Estimate` stamped ``estimate.t``.

    pose: fused position and attitude; twist.linear: world velocity; twist.angular: body rates.
    `covariance` (6, 6) of (position, velocity) from the position filter fills the position
    block of ``pose.covariance`` and the linear block of ``twist.covariance``. Health flags:
    ``pose.covariance[0]`` = -1 when the position is unhealthy, ``pose.covariance[21]`` = -1
    when the attitude is. `estimate_fields` reads back the same `Estimate`.
    """
    pose_cov = np.zeros((6, 6))
    twist_cov = np.zeros((6, 6))
    if covariance is not None:
        cov = np.asarray(covariance, dtype=float)
        pose_cov[:3, :3] = cov[:3, :3]
        twist_cov[:3, :3] = cov[3:, 3:]
    pose_cov = pose_cov.reshape(36)
    if not estimate.position_healthy:
        pose_cov[POSITION_HEALTH_INDEX] = UNHEALTHY
    if not estimate.attitude_healthy:
        pose_cov[ATTITUDE_HEALTH_INDEX] = UNHEALTHY
    return odometry_msg(estimate.t, estimate.position, estimate.quat, estimate.velocity,
                        estimate.omega, pose_cov, twist_cov)


def estimate_fields(msg: Any) -> Estimate:
    """Return the `Estimate` an odom message written by `estimate_msg` carries."""
    t, position, quat, velocity, omega = odometry_fields(msg)
    cov = msg.pose.covariance
    return Estimate(t, position, velocity, quat, omega,
                    bool(cov[POSITION_HEALTH_INDEX] != UNHEALTHY),
                    bool(cov[ATTITUDE_HEALTH_INDEX] != UNHEALTHY))


def ground_truth_msg(state: TrueState) -> Any:
    """Return the nav_msgs/Odometry of the true state (CoM, world velocity, body rates)."""
    return odometry_msg(state.t, state.position, state.quat, state.velocity, state.omega)


def wing_state_msg(t: float, angles: Sequence[float], rates: Sequence[float]) -> Any:
    """Return a sensor_msgs/JointState of the four wing joints."""
    from sensor_msgs.msg import JointState
    msg = JointState()
    msg.header.stamp = to_stamp(t)
    msg.name = list(WING_JOINTS)
    msg.position = [float(a) for a in angles]
    msg.velocity = [float(r) for r in rates]
    return msg


def labelled_array_msg(values: Sequence[float], labels: Sequence[str]) -> Any:
    """Return a std_msgs/Float64MultiArray whose one dimension is labelled 'a,b,c'."""
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=','.join(labels), size=len(labels),
                                          stride=len(labels))]
    msg.data = [float(v) for v in values]
    return msg


def command_msg(command: Sequence[float], stamp: float) -> Any:
    """Return a stamped 4-channel command (wingbeat_cmd or policy/residual)."""
    return labelled_array_msg(list(command[:4]) + [stamp], STAMPED_LABELS)


class MalformedCommand(ValueError):
    """A command message does not have the stamped 4-channel layout or holds NaN/inf."""


def command_fields(msg: Any) -> tuple[np.ndarray, float]:
    """Return (command (4,), stamp [s]) of a stamped command message; raise MalformedCommand."""
    data = msg.data
    if len(data) != len(STAMPED_LABELS):
        raise MalformedCommand(f'expected {len(STAMPED_LABELS)} values '
                               f'({",".join(STAMPED_LABELS)}), got {len(data)}')
    values = np.array(data, dtype=float)
    if not all(math.isfinite(v) for v in values):
        raise MalformedCommand(f'non-finite value in {values.tolist()}')
    return values[:4], float(values[4])
