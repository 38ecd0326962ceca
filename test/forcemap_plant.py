"""Test-only plant: a 6-DOF rigid body driven by the controller's linear force map.

Thrust along body z is k_fz (u_z - v_s) (never negative), torques are k_t * command + offsets
(MODEL.md 8.1), each with an optional gain mismatch (the MuJoCo plant has about 1.2x roll, 1.8x
pitch and 1.7x yaw authority, MODEL.md 12.2), mass and inertia from vehicle.yaml (12.45 g, the
composite inertia of the five links at zero joint angles). A floor at the takeoff altitude holds
the robot (no penetration, no sliding, no rotation while the thrust is below the weight).
Integrated with semi-implicit Euler at `substep`; `fly` runs the controller at 2 ms with the
observation one tick old (MODEL.md 5.2).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import functools
import math
from typing import Callable

from flapping_flight.config import load_params
from flapping_flight.control.inputs import Estimate
from flapping_flight.control.params import ControllerParams, load_controller_params
import numpy as np

HOVER_STROKE_AMPLITUDE_DEG = 65.0  # MODEL.md 12.2: the stroke amplitude at hover (10 V)
LINK_OFFSETS = {  # link frame origins in B [m] at zero joint angles (MODEL.md 1.2)
    'torso': (0.0, 0.0, 0.0),
    'leading_edge_left': (0.0, 13.95e-3, 18.9913e-3),
    'leading_edge_right': (0.0, -13.95e-3, 18.9913e-3),
    'wing_left': (0.0, 13.95e-3, 18.9913e-3),
    'wing_right': (0.0, -13.95e-3, 18.9913e-3),
}


def vehicle_mass_inertia() -> tuple[float, tuple[float, float, float]]:
    """Return the total mass [kg] and the diagonal of the inertia about the CoM [kg m^2]."""
    mass, inertia, _ = _mass_com_inertia()
    return mass, inertia


def _mass_com_inertia() -> tuple[float, tuple[float, float, float], np.ndarray]:
    v = load_params('vehicle')['vehicle']
    links = [(v[k]['mass'], np.add(o, v[k]['com']), v[k]['inertia'])
             for k, o in LINK_OFFSETS.items()]
    mass = sum(m for m, _, _ in links)
    com = sum(m * c for m, c, _ in links) / mass
    inertia = np.zeros((3, 3))
    for m, c, (ixx, iyy, izz, ixy, ixz, iyz) in links:
        d = c - com
        inertia += np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        inertia += m * (d @ d * np.eye(3) - np.outer(d, d))
    return mass, (inertia[0, 0], inertia[1, 1], inertia[2, 2]), com


@functools.lru_cache(maxsize=4)
def stroke_averaged_damping(stroke_amplitude: float, samples: int = 4000
                            ) -> tuple[tuple[float, ...], ...]:
    """Return the 6x6 wingbeat-averaged load derivatives d[F; M]/d[omega; v] in B at hover.

    From the quasi-steady model of MODEL.md 4 with vehicle.yaml's aero constants: a cosine stroke
    of the given amplitude [rad] at the drive frequency, the wing at its rotation stop opposite
    the stroke direction (MODEL.md 0.1, 12.2), loads at the CoP about the vehicle CoM,
    central differences around zero body motion. Rows: F_x, F_y, F_z [N], M_x, M_y, M_z [N m];
    columns: p, q, r [rad/s], u, v, w [m/s]. These are the flapping counter-torques and forces
    that damp the body (the yaw loop of the ARC relies on them).
    """
    v = load_params('vehicle')['vehicle']
    aero, hinge = v['aero'], v['hinge']
    rho, length, chord = aero['air_density'], aero['wing_length'], aero['mean_chord']
    r00, r11, r22, r33 = aero['r00'], aero['r11'], aero['r22'], aero['r33']
    z2, z1, z0 = aero['z_cp2'], aero['z_cp1'], aero['z_cp0']
    cn, cp = aero['normal_coefficients'], aero['cop_coefficients']
    d0, ds = hinge['shoulder_width'], hinge['stroke_plane_offset']
    stop = v['rotate']['upper_left']
    freq = v['drive']['frequency']
    r_cp = length * r33 / r22
    _, _, com = _mass_com_inertia()
    phase = 2.0 * np.pi * (np.arange(samples) + 0.5) / samples
    psi = stroke_amplitude * np.cos(phase)
    psid = -stroke_amplitude * 2.0 * np.pi * freq * np.sin(phase)
    theta = -stop * np.sign(psid)

    def loads(body: np.ndarray) -> np.ndarray:
        p, q, r, u, vv, w = body
        total = np.zeros(6)
        for side in (1.0, -1.0):
            uo1 = side * p * np.cos(psi) + q * np.sin(psi)
            uo0 = side * p * d0 + w
            ui1 = psid + side * r
            ui0 = side * (r * d0 * np.cos(psi) - (vv - p * ds) * np.sin(psi)) \
                - (u + q * ds) * np.cos(psi)
            ui, uo = ui1 * r_cp + ui0, uo1 * r_cp + uo0
            alpha = theta + np.sign(ui) * np.pi / 2.0 - np.arctan(uo / ui)
            c_n = (cn[0] * np.sin(2 * alpha) * np.cos(alpha) + cn[1] * np.sin(alpha)
                   + cn[2] * np.cos(2 * alpha) * np.sin(alpha))
            d_cp = cp[0] + cp[1] * np.cos(alpha) + cp[2] * np.cos(3 * alpha) \
                + cp[3] * np.cos(5 * alpha)
            a2, a1, a0 = ui1 ** 2 + uo1 ** 2, 2 * (ui1 * ui0 + uo1 * uo0), ui0 ** 2 + uo0 ** 2
            f_n = 0.5 * rho * chord * c_n * (a2 * length ** 3 * r22 + a1 * length ** 2 * r11
                                             + a0 * length * r00)
            m_a = -0.5 * rho * chord ** 2 * c_n * d_cp * (
                a2 * length ** 3 * z2 + a1 * length ** 2 * z1 + a0 * length * z0)
            d_c = -m_a / f_n
            cs, sn = np.cos(side * psi), np.sin(side * psi)
            ct, st = np.cos(theta), np.sin(theta)
            # x_G and the CoP (0, s r_cp, -d_c)_G in B: R_z(s psi) R_y(theta).
            xg = np.stack([cs * ct, sn * ct, -st])
            local = np.stack([-d_c * st, side * r_cp * np.ones_like(d_c), -d_c * ct])
            point = np.stack([cs * local[0] - sn * local[1], sn * local[0] + cs * local[1],
                              local[2]])
            point += np.array([[0.0], [side * d0], [ds]]) - np.asarray(com)[:, None]
            force = xg * f_n
            total[:3] += force.mean(axis=1)
            total[3:] += np.cross(point.T, force.T).mean(axis=0)
        return total

    rows = np.zeros((6, 6))
    for k in range(6):
        step = np.zeros(6)
        step[k] = 0.05
        rows[:, k] = (loads(step) - loads(-step)) / 0.1
    return tuple(tuple(float(x) for x in row) for row in rows)


@dataclass
class PlantSpec:
    """Truth of the test plant; gains are multiples of the controller's force map."""

    mass: float
    inertia: tuple[float, float, float]
    k_fz: float
    v_s: float
    k_t: tuple[float, float, float]
    gravity: float
    thrust_gain: float = 1.0
    torque_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    torque_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    force_disturbance: tuple[float, float, float] = (0.0, 0.0, 0.0)
    damping: tuple[tuple[float, ...], ...] | None = None
    ground: float | None = 0.0
    substep: float = 5e-4
    position_noise: float = 0.0
    velocity_noise: float = 0.0
    attitude_noise: float = 0.0
    rate_noise: float = 0.0
    seed: int = 0

    @classmethod
    def nominal(cls, params: ControllerParams | None = None, **overrides: object) -> 'PlantSpec':
        """Return the plant with vehicle.yaml mass/inertia and the controller's force map."""
        params = params or load_controller_params()
        mass, inertia = vehicle_mass_inertia()
        fm = params.arc.force_map
        spec = cls(mass=mass, inertia=inertia, k_fz=fm.k_fz, v_s=fm.v_s, k_t=fm.k_t,
                   gravity=params.arc.gravity,
                   damping=stroke_averaged_damping(math.radians(HOVER_STROKE_AMPLITUDE_DEG)))
        for key, value in overrides.items():
            setattr(spec, key, value)
        return spec


@dataclass
class ForceMapPlant:
    """The rigid body; state p, v [W], q (w, x, y, z) body to world, omega [B]."""

    spec: PlantSpec
    p: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    v: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    q: list = field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0])
    w: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    t: float = 0.0
    on_ground: bool = False
    impact_speed: float = 0.0

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.spec.seed)
        if self.spec.ground is not None and self.p[2] <= self.spec.ground:
            self.p[2] = self.spec.ground
            self.on_ground = True

    def rot(self) -> tuple[float, ...]:
        """Return R_WB row-major as 9 floats."""
        w, x, y, z = self.q
        return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))

    def tilt(self) -> float:
        """Return the angle between body z and W z [rad]."""
        return math.acos(max(-1.0, min(1.0, self.rot()[8])))

    def advance(self, command: tuple[float, float, float, float], duration: float) -> None:
        """Integrate `duration` [s] under a held command."""
        s = self.spec
        n = max(1, round(duration / s.substep))
        h = duration / n
        u_z, dv, v0, ds = command
        thrust = max(0.0, s.thrust_gain * s.k_fz * (u_z - s.v_s))
        tau = [s.torque_gain[i] * s.k_t[i] * c + s.torque_offset[i]
               for i, c in enumerate((dv, v0, ds))]
        if u_z == 0.0 and dv == 0.0 and v0 == 0.0 and ds == 0.0:
            thrust, tau = 0.0, [0.0, 0.0, 0.0]   # motors off: no trim torques either
        ix, iy, iz = s.inertia
        fd = s.force_disturbance
        damp = s.damping
        for _ in range(n):
            r = self.rot()
            fx, fy, fz = fd
            tx, ty, tz = tau
            if damp is not None and not self.on_ground:
                vx, vy, vz = self.v
                body = (self.w[0], self.w[1], self.w[2], r[0] * vx + r[3] * vy + r[6] * vz,
                        r[1] * vx + r[4] * vy + r[7] * vz, r[2] * vx + r[5] * vy + r[8] * vz)
                load = [sum(row[k] * body[k] for k in range(6)) for row in damp]
                fx += r[0] * load[0] + r[1] * load[1] + r[2] * load[2]
                fy += r[3] * load[0] + r[4] * load[1] + r[5] * load[2]
                fz += r[6] * load[0] + r[7] * load[1] + r[8] * load[2]
                tx, ty, tz = tx + load[3], ty + load[4], tz + load[5]
            ax = (thrust * r[2] + fx) / s.mass
            ay = (thrust * r[5] + fy) / s.mass
            az = (thrust * r[8] + fz) / s.mass - s.gravity
            if self.on_ground:
                if az <= 0.0:
                    self.v = [0.0, 0.0, 0.0]
                    self.w = [0.0, 0.0, 0.0]
                    self.t += h
                    continue
                self.on_ground = False
            self.v = [self.v[0] + h * ax, self.v[1] + h * ay, self.v[2] + h * az]
            self.p = [self.p[i] + h * self.v[i] for i in range(3)]
            wx, wy, wz = self.w
            self.w = [wx + h * (tx - (iz - iy) * wy * wz) / ix,
                      wy + h * (ty - (ix - iz) * wz * wx) / iy,
                      wz + h * (tz - (iy - ix) * wx * wy) / iz]
            self._rotate(h)
            if s.ground is not None and self.p[2] < s.ground:
                self.impact_speed = max(self.impact_speed, -self.v[2])
                self.p[2] = s.ground
                self.v = [0.0, 0.0, 0.0]
                self.w = [0.0, 0.0, 0.0]
                self.on_ground = True
            self.t += h

    def _rotate(self, h: float) -> None:
        wx, wy, wz = self.w
        angle = math.sqrt(wx * wx + wy * wy + wz * wz) * h
        if angle < 1e-15:
            return
        k = math.sin(0.5 * angle) / (angle / h)
        dw, dx, dy, dz = math.cos(0.5 * angle), wx * k, wy * k, wz * k
        w, x, y, z = self.q
        q = [w * dw - x * dx - y * dy - z * dz, w * dx + x * dw + y * dz - z * dy,
             w * dy - x * dz + y * dw + z * dx, w * dz + x * dy - y * dx + z * dw]
        n = math.sqrt(sum(c * c for c in q))
        self.q = [c / n for c in q]

    def estimate(self) -> Estimate:
        """Return the (optionally noisy) state as the controller's estimate."""
        s = self.spec
        p, v, q, w = list(self.p), list(self.v), list(self.q), list(self.w)
        if s.position_noise or s.velocity_noise or s.attitude_noise or s.rate_noise:
            n = self.rng.normal(size=12)
            p = [p[i] + s.position_noise * n[i] for i in range(3)]
            v = [v[i] + s.velocity_noise * n[3 + i] for i in range(3)]
            w = [w[i] + s.rate_noise * n[9 + i] for i in range(3)]
            half = [0.5 * s.attitude_noise * n[6 + i] for i in range(3)]
            a, b, c, d = q
            q = [a - b * half[0] - c * half[1] - d * half[2],
                 b + a * half[0] + c * half[2] - d * half[1],
                 c + a * half[1] + d * half[0] - b * half[2],
                 d + a * half[2] + b * half[1] - c * half[0]]
        return Estimate(self.t, p, v, q, w, True)


@dataclass
class Log:
    """Time series of a flight: one row per control tick."""

    t: list = field(default_factory=list)
    p: list = field(default_factory=list)
    ref: list = field(default_factory=list)
    command: list = field(default_factory=list)
    telemetry: list = field(default_factory=list)
    tilt: list = field(default_factory=list)
    mode: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """Return the columns as numpy arrays."""
        return {k: np.asarray(getattr(self, k)) for k in
                ('t', 'p', 'ref', 'command', 'telemetry', 'tilt', 'mode')}


def fly(plant: ForceMapPlant, controller_step: Callable, duration: float, dt: float = 0.002,
        hook: Callable | None = None, estimate_hook: Callable | None = None) -> Log:
    """Run the closed loop: at tick k the controller sees the state of tick k-1.

    Parameters
    ----------
    plant
        The plant (its time is the start time).
    controller_step
        ``(t, estimate) -> (command, telemetry)``.
    duration
        Flight time [s].
    dt
        Control period [s].
    hook
        Optional ``(t, plant) -> None`` called before each tick (mission events, faults).
    estimate_hook
        Optional ``(t, estimate) -> estimate`` to corrupt the observation.

    """
    log = Log()
    obs = plant.estimate()
    steps = int(round(duration / dt))
    for _ in range(steps):
        t = plant.t
        if hook is not None:
            hook(t, plant)
        est = obs if estimate_hook is None else estimate_hook(t, obs)
        command, telemetry = controller_step(t, est)
        obs = plant.estimate()        # the state at t, seen by the next tick
        log.t.append(t)
        log.p.append(list(plant.p))
        log.tilt.append(plant.tilt())
        log.command.append(command)
        log.telemetry.append(telemetry)
        plant.advance(command, dt)
    return log
