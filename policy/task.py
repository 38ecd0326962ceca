"""The escape task as pure functions of states: completion, reward, terminations, metrics.

Frame: the paper's (W z up; hover at p0 with heading 0, target p_T = p0 + target_offset with
heading psi_T). MODEL.md 9.5/9.6 write the authors' reward and terminations in Flappy's frame
(start at x = -0.21 heading pi, target the origin heading 0); the two frames differ by a
rotation of pi about z and a shift, so with s = (x - x_T) d, d = sign(x0 - x_T), the distance
still to go along the escape (Flappy's x = -s):

* heading projection x_proj = i_B . h_T, h_T = (cos psi_T, sin psi_T, 0) (Flappy's R11);
* attitude error (roll, pitch, wrap(yaw - psi_T)) (Flappy's Euler angles);
* translation term translation min(0, margin - s) (Flappy's 24 min(0, x + 0.05));
* terminations s < -overshoot, s > backward, |y - y_T| > lateral, |z - z_T| > vertical, after
  heading_deadline x_proj < 0, after translation_deadline s > translation_remaining; plus any
  ground contact.

Completion, success and settling are `flapping_flight.escape` (analysis.yaml ``escape``, the
definitions the flight analysis uses too): completion is |x - x_T| <= 0.05 m, |x_dot| <= 1 m/s
and the heading within 45 deg of psi_T on the true state. Pure numpy: no torch, no rclpy.
"""

from __future__ import annotations

import math

from flapping_flight.escape import completion_mask, EscapeConfig, EscapeResult
from flapping_flight.escape import evaluate_escape
from flapping_flight.geometry import quat_to_euler_floats, wrap_angle
import numpy as np
import numpy.typing as npt

from .config import PolicyConfig

#: Termination reasons `Task.termination` returns ('' = none).
CONTACT = 'ground contact'
OVERSHOOT = 'overshot the target'
BACKWARD = 'left the box backwards'
LATERAL = 'left the box sideways'
VERTICAL = 'left the box vertically'
HEADING_SLOW = 'heading turned too slowly'
TRANSLATION_SLOW = 'translated too slowly'


class Task:
    """The escape from hover at `p0` (heading `yaw0`) to p_T (issue 6, MODEL.md 9).

    Parameters
    ----------
    cfg
        The ``policy`` config.
    escape
        Completion, success and settle thresholds (analysis.yaml ``escape``).
    p0
        (3,) hover point [m, W] at the trigger.

    """

    def __init__(self, cfg: PolicyConfig, escape: EscapeConfig, p0: npt.ArrayLike) -> None:
        self.cfg = cfg
        self.escape = escape
        task = cfg.task
        self.p0 = np.asarray(p0, dtype=float).reshape(3)
        self.target = self.p0 + np.asarray(task.target_offset, dtype=float)
        self.psi_t = float(task.target_heading)
        self.h_t = (math.cos(self.psi_t), math.sin(self.psi_t))
        dx = float(task.target_offset[0])
        self.direction = -1.0 if dx > 0.0 else 1.0

    # -- geometry of the task ---------------------------------------------------------------
    def to_go(self, x: float) -> float:
        """Return s, the distance still to go along the escape [m] (< 0: past the target)."""
        return (float(x) - float(self.target[0])) * self.direction

    def heading_error(self, quat: npt.ArrayLike) -> float:
        """Return |wrap(yaw - psi_T)| [rad] of a quaternion (w, x, y, z)."""
        yaw = quat_to_euler_floats(*(float(v) for v in quat))[2]
        return abs(wrap_angle(yaw - self.psi_t))

    def heading_projection(self, quat: npt.ArrayLike) -> float:
        """Return i_B . h_T: 1 facing the target heading, -1 facing the start heading."""
        w, x, y, z = (float(v) for v in quat)
        n = w * w + x * x + y * y + z * z
        r11 = 1.0 - 2.0 * (y * y + z * z) / n
        r21 = 2.0 * (x * y + w * z) / n
        return r11 * self.h_t[0] + r21 * self.h_t[1]

    def distance(self, position: npt.ArrayLike) -> float:
        """Return the 3-D distance to p_T [m]."""
        return float(np.linalg.norm(np.asarray(position, dtype=float) - self.target))

    def latch_quality(self, velocity: npt.ArrayLike, quat: npt.ArrayLike) -> float:
        """Return how well a completion in this state sets up the hold, in [-2, 1].

        +1 when the heading is already within the hold's limit (a completion further off fails
        the hold at once), else -1; minus |x_dot| over the completion speed limit (the speed
        the controller must brake in the hold ball). The training option
        ``training.latch_reward`` pays this once, at the latch.
        """
        esc = self.escape
        heading = 1.0 if self.heading_error(quat) <= esc.hold_heading else -1.0
        return heading - abs(float(np.asarray(velocity, dtype=float)[0])) / esc.completion_speed

    # -- the task's judgements --------------------------------------------------------------
    def completed(self, position: npt.ArrayLike, velocity: npt.ArrayLike,
                  quat: npt.ArrayLike) -> bool:
        """Return True when the completion condition holds for this state."""
        yaw = quat_to_euler_floats(*(float(v) for v in quat))[2]
        return bool(completion_mask(self.escape, np.asarray(position, dtype=float),
                                    np.asarray(velocity, dtype=float), yaw, self.target,
                                    self.psi_t))

    def reward(self, position: npt.ArrayLike, velocity: npt.ArrayLike, quat: npt.ArrayLike,
               omega: npt.ArrayLike, action: npt.ArrayLike,
               previous_action: npt.ArrayLike) -> float:
        """Return the reward of one tick: the paper's form, MODEL.md 9.5 weights, paper frame.

        Parameters
        ----------
        position, velocity
            (3,) CoM [m, W] and its velocity [m/s, W].
        quat
            (4,) attitude (w, x, y, z).
        omega
            (3,) body rates [rad/s, B].
        action, previous_action
            (4,) raw policy actions in [-1, 1] (this step's and the previous step's).

        """
        w = self.cfg.reward
        a = np.asarray(action, dtype=float)
        da = a - np.asarray(previous_action, dtype=float)
        roll, pitch, yaw = quat_to_euler_floats(*(float(v) for v in quat))
        e_yaw = wrap_angle(yaw - self.psi_t)
        cost = w.cost_scale * (
            w.action * float(a @ a) + w.action_rate * float(da @ da)
            + w.position * self.distance(position)
            + w.attitude * math.sqrt(roll * roll + pitch * pitch + e_yaw * e_yaw)
            + w.velocity * float(np.linalg.norm(velocity))
            + w.rate * float(np.linalg.norm(omega)))
        qw, qx, qy, qz = (float(v) for v in quat)
        n = qw * qw + qx * qx + qy * qy + qz * qz
        r33 = 1.0 - 2.0 * (qx * qx + qy * qy) / n
        return (1.0 / (cost * cost + w.epsilon) + w.heading * self.heading_projection(quat)
                + w.upright * min(0.0, r33)
                + w.translation * min(0.0, w.translation_margin - self.to_go(position[0])))

    def termination(self, t: float, position: npt.ArrayLike, quat: npt.ArrayLike,
                    contact: bool, heuristics: bool = True, deadlines: bool = True) -> str:
        """Return why the episode ends at time t [s after the trigger], or '' to go on.

        Parameters
        ----------
        t
            Time since the trigger [s].
        position, quat
            True CoM position [m, W] and attitude.
        contact
            The robot touches the ground.
        heuristics
            Apply the box and deadline ends (MODEL.md 9.6); contact always ends the episode.
        deadlines
            With `heuristics`, also apply the heading and translation deadlines.

        """
        if contact:
            return CONTACT
        if not heuristics:
            return ''
        c = self.cfg.termination
        s = self.to_go(position[0])
        if s < -c.overshoot:
            return OVERSHOOT
        if s > c.backward:
            return BACKWARD
        if abs(float(position[1]) - float(self.target[1])) > c.lateral:
            return LATERAL
        if abs(float(position[2]) - float(self.target[2])) > c.vertical:
            return VERTICAL
        if not deadlines:
            return ''
        if t > c.heading_deadline and self.heading_projection(quat) < 0.0:
            return HEADING_SLOW
        if t > c.translation_deadline and s > c.translation_remaining:
            return TRANSLATION_SLOW
        return ''


def episode_result(task: Task, t: npt.ArrayLike, position: npt.ArrayLike,
                   velocity: npt.ArrayLike, quat: npt.ArrayLike, contact: npt.ArrayLike,
                   t0: float) -> EscapeResult:
    """Judge an escape from its true-state record with `flapping_flight.escape.evaluate_escape`.

    Parameters
    ----------
    task
        The task (target, heading, thresholds).
    t
        (N,) absolute tick times [s], strictly increasing, after the trigger.
    position, velocity, quat
        (N, 3), (N, 3), (N, 4) true CoM position, velocity and attitude.
    contact
        (N,) ground contact flags.
    t0
        Trigger time [s].

    """
    quats = np.asarray(quat, dtype=float).reshape(-1, 4)
    yaw = np.array([quat_to_euler_floats(*(float(v) for v in q))[2] for q in quats])
    return evaluate_escape(task.escape, np.asarray(t, dtype=float),
                           np.asarray(position, dtype=float).reshape(-1, 3),
                           np.asarray(velocity, dtype=float).reshape(-1, 3), yaw, t0,
                           task.target, task.psi_t, np.asarray(contact, dtype=bool))
