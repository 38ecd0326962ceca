"""Frozen configs of the controller (the ``controller`` key of ``controller_node`` in stack.yaml).

`controller_params` builds and cross-checks them from a parameter mapping; `load_controller_params`
reads ``params/stack.yaml`` through `flapping_flight.config`. ``arc.gravity`` is not written in
stack.yaml: it is ``sim.yaml`` ``sim.gravity`` (one number, one place, as the estimators do),
injected here. Derived gains (h, epsilon, Gamma, k_s1, filter time constants) are computed from
these primary values in `derive_gains`, never typed in.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import os
from typing import Any, Mapping

from flapping_flight.config import build, ConfigError, load_params, resolve, spec
from flapping_flight.reference.params import ReferenceConfig

Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]

SCHEMA_VERSION = 1
NODE = 'controller_node'
STACK_FILE = 'stack'
SIM_FILE = 'sim'


@dataclass(frozen=True, slots=True)
class ForceMapConfig:
    """The controller's force map (MODEL.md 8.1, paper eq. 2)."""

    k_fz: float = spec('N/V', 'thrust per volt of amplitude above v_s', lo=1e-9)
    v_s: float = spec('V', 'starting voltage', lo=0.0)
    k_t: Vec3 = spec('N m/V, N m/V, N m', 'roll, pitch, yaw torque per command unit', lo=1e-12)
    mass_nominal: float = spec('kg', 'mass used in the lateral law (Flappy: not adapted)',
                               lo=1e-6)
    inertia: Vec3 = spec('kg m^2', 'Ix, Iy, Iz of the regressor model terms', lo=0.0)


@dataclass(frozen=True, slots=True)
class FilterConfig:
    """First-order input low-passes, alpha = dt / (RC + dt), RC = 1 / (2 pi f_c) (MODEL.md 8.2)."""

    position_cutoff: float = spec('Hz', 'x, y, z, their velocities and raw d2z/dt2', lo=1e-3)
    attitude_cutoff: float = spec('Hz', 'roll and pitch', lo=1e-3)
    yaw_cutoff: float = spec('Hz', 'yaw', lo=1e-3)
    rate_cutoff: Vec3 = spec('Hz', 'gyro x, y, z', lo=1e-3)


@dataclass(frozen=True, slots=True)
class AltitudeConfig:
    """Altitude ARC (MODEL.md 8.3): theta_z = [m, 1, d_z]."""

    k_1z: float = spec('1/s', 'sliding-surface gain', lo=0.0)
    k_s1z: float = spec('N s/m', 'stabilising gain', lo=0.0)
    k_eq: float = spec('1/s', 'sets eps_z = 2 h_z / (4 k_eq - k_1z)', lo=0.0)
    h_margin: float = spec('N', 'h_z = sum(theta_max - theta_min) + h_margin', lo=0.0)
    gamma: float = spec('-', 'adaptation scale, Gamma_z = gamma W_z^2', lo=0.0)
    w: Vec3 = spec('-', 'W_z diagonal (m, 1, d_z)', lo=0.0)
    theta_initial: Vec3 = spec('kg, -, N', 'initial [m, 1, d_z]')
    theta_min: Vec3 = spec('kg, -, N', 'projection lower bounds')
    theta_max: Vec3 = spec('kg, -, N', 'projection upper bounds')
    r33_floor: float = spec('-', 'smallest |R33| divided by (guards the thrust at 90 deg)',
                            lo=1e-6, hi=1.0)


@dataclass(frozen=True, slots=True)
class LateralConfig:
    """Lateral law on the jerk compound error (MODEL.md 8.4): gains (lambda1, lambda2, lambda3)."""

    jerk_gains_x: Vec3 = spec('1/s, 1/s^2, 1/s^3', 'on e_a, e_v, e_p of x', lo=0.0)
    jerk_gains_y: Vec3 = spec('1/s, 1/s^2, 1/s^3', 'on e_a, e_v, e_p of y', lo=0.0)
    jerk_gains_z: Vec3 = spec('1/s, 1/s^2, 1/s^3', 'on e_a, e_v, e_p of z (B11: not Hurwitz)',
                              lo=0.0)
    thrust_floor: float = spec('N', 'F_z floor in m / F_z (B10)', lo=1e-9)
    blind_level_gain: float = spec('1/s', 'levelling rate gain when flying without position',
                                   lo=0.0)


@dataclass(frozen=True, slots=True)
class HeadingConfig:
    """Heading law omega_z,eq = r_ref - lambda_psi e_psi (MODEL.md 8.4)."""

    lambda_psi: float = spec('1/s', 'heading gain', lo=0.0)


@dataclass(frozen=True, slots=True)
class AttitudeConfig:
    """Roll, pitch and yaw torque loops: theta = [tau_0, 1, d] per axis (MODEL.md 8.4)."""

    k_s1_per_gain: Vec3 = spec('V s/rad, V s/rad, s/rad', 'k_s1 = this * K_T', lo=0.0)
    eps: Vec3 = spec('-', 'robust-term epsilon', lo=1e-12)
    h_margin: float = spec('N m', 'h = (tau_max - tau_min) + (d_max - d_min) + h_margin', lo=0.0)
    k_eq: Vec3 = spec('-', 'k_i = k_eq^2 / (4 zeta^2)', lo=0.0)
    damping_ratio: float = spec('-', 'zeta of k_i', lo=1e-6)
    w_tau: Vec3 = spec('N m', 'W entry of tau_0; gamma = k_i / (W_tau^2 + W_d^2)', lo=0.0)
    w_d: Vec3 = spec('N m', 'W entry of d', lo=0.0)
    tau_initial: Vec3 = spec('N m', 'initial torque trims')
    tau_min: Vec3 = spec('N m', 'trim lower bounds')
    tau_max: Vec3 = spec('N m', 'trim upper bounds')
    d_initial: Vec3 = spec('N m', 'initial disturbances')
    d_min: Vec3 = spec('N m', 'disturbance lower bounds')
    d_max: Vec3 = spec('N m', 'disturbance upper bounds')
    adaptation_s_limit: Vec3 = spec('rad/s', '|s| entering the trim adaptation is clipped here',
                                    lo=1e-9)


@dataclass(frozen=True, slots=True)
class OptionsConfig:
    """Named deviations from, or returns to, the authors' behaviour (MODEL.md 11)."""

    flappy_r12_bug: bool = spec(doc='B1: R12 with cos(roll) in place of sin(roll)')
    flappy_yaw_filter_wrapped: bool = spec(doc='B9: low-pass the wrapped yaw')
    flappy_heading_error_unwrapped: bool = spec(doc='B9: do not wrap e_psi')
    flappy_thrust_unfloored: bool = spec(doc='B10: m / F_z with F_z unfloored')
    flappy_filters_start_at_zero: bool = spec(doc='filters start at 0, not at the first sample')
    regressor_model_terms: bool = spec(doc='B12: keep the gyroscopic/inertia regressor terms')
    lateral_mass_adapted: bool = spec(doc='use the adapted mass in omega_eq (Flappy: nominal)')


@dataclass(frozen=True, slots=True)
class ResidualConfig:
    """Residual input (MODEL.md 9.2): sum clip and staleness."""

    lower: Vec4 = spec('V, V, V, -', 'lower clip of ARC + residual')
    upper: Vec4 = spec('V, V, V, -', 'upper clip of ARC + residual')
    max_age: float = spec('s', 'a residual older (or newer) than this is dropped', lo=0.0)


@dataclass(frozen=True, slots=True)
class ArcConfig:
    """The adaptive robust controller."""

    gravity: float = spec('m/s^2', 'gravity in the altitude regressor', lo=0.0)
    max_dt: float = spec('s', 'a step longer than this is rejected', lo=1e-6)
    output_lower: Vec4 = spec('V, V, V, -', 'ARC output clip, lower (MODEL.md 3.4)')
    output_upper: Vec4 = spec('V, V, V, -', 'ARC output clip, upper')
    force_map: ForceMapConfig = spec(doc='force-map constants')
    filters: FilterConfig = spec(doc='input filters')
    altitude: AltitudeConfig = spec(doc='altitude ARC')
    lateral: LateralConfig = spec(doc='lateral law')
    heading: HeadingConfig = spec(doc='heading law')
    attitude: AttitudeConfig = spec(doc='torque loops')
    residual: ResidualConfig = spec(doc='residual input')
    options: OptionsConfig = spec(doc='behaviour switches')


@dataclass(frozen=True, slots=True)
class SupervisorConfig:
    """Modes and failsafes."""

    nominal_dt: float = spec('s', 'dt of the first tick after start-up', lo=1e-6)
    max_tilt: float = spec('rad', 'tilt (angle of body z from W z) that cuts the motors',
                           lo=0.0, hi=math.pi)
    tilt_check_in_maneuver: bool = spec(doc='apply max_tilt during a policy maneuver too')
    nonfinite_attitude_ticks: int = spec('ticks', 'non-finite attitude ticks bridged with the '
                                         'last good value before the failsafe', lo=0)
    nonfinite_position_ticks: int = spec('ticks', 'non-finite position ticks bridged before '
                                         'the blind landing', lo=0)
    position_unhealthy_grace: float = spec('s', 'time the position estimator may report '
                                           'unhealthy before the blind landing starts', lo=0.0)
    emergency_descent_speed: float = spec('m/s', 'blind landing descent speed', lo=1e-3)
    emergency_touchdown_margin: float = spec('s', 'extra time after the blind descent has '
                                             'reached the ground before motors off', lo=0.0)
    ground_altitude: float = spec('m', 'CoM height resting on the floor when no takeoff '
                                  'point is known', lo=-100.0, hi=100.0)


@dataclass(frozen=True, slots=True)
class ControllerParams:
    """Everything the controller node's cores need."""

    schema_version: int = spec('-', 'version of this section', lo=1)
    arc: ArcConfig = spec(doc='ARC')
    supervisor: SupervisorConfig = spec(doc='supervisor')
    reference: ReferenceConfig = spec(doc='reference generators')


@dataclass(frozen=True, slots=True)
class ArcGains:
    """Gains derived from `ArcConfig` (MODEL.md 8.3-8.5 tables)."""

    h_z: float
    eps_z: float
    k_robust_z: float          # h_z^2 / (4 eps_z)  [N s/m]
    k_total_z: float           # k_s1z + k_robust_z
    gamma_z: Vec3              # gamma W_z^2
    k_s1: Vec3                 # k_s1_per_gain * K_T
    h: Vec3
    k_robust: Vec3             # h^2 / (4 eps)
    k_total: Vec3
    k_i: Vec3
    gamma: Vec3
    gamma_tau: Vec3            # gamma W_tau^2
    gamma_d: Vec3              # gamma W_d^2
    rc_position: float         # 1 / (2 pi f_c) [s]
    rc_attitude: float
    rc_yaw: float
    rc_rate: Vec3


def derive_gains(c: ArcConfig) -> ArcGains:
    """Return the derived gains of an ARC config."""
    a, t = c.altitude, c.attitude
    h_z = sum(hi - lo for hi, lo in zip(a.theta_max, a.theta_min)) + a.h_margin
    eps_z = 2.0 * h_z / (4.0 * a.k_eq - a.k_1z)
    k_robust_z = h_z * h_z / (4.0 * eps_z)
    gamma_z = tuple(a.gamma * w * w for w in a.w)
    k_s1 = tuple(r * k for r, k in zip(t.k_s1_per_gain, c.force_map.k_t))
    h = tuple((t.tau_max[i] - t.tau_min[i]) + (t.d_max[i] - t.d_min[i]) + t.h_margin
              for i in range(3))
    k_robust = tuple(h[i] * h[i] / (4.0 * t.eps[i]) for i in range(3))
    k_i = tuple(k * k / (4.0 * t.damping_ratio ** 2) for k in t.k_eq)
    gamma = tuple(k_i[i] / (t.w_tau[i] ** 2 + t.w_d[i] ** 2) if t.w_tau[i] + t.w_d[i] > 0.0
                  else 0.0 for i in range(3))
    f = c.filters

    def rc(fc: float) -> float:
        return 1.0 / (2.0 * math.pi * fc)

    return ArcGains(
        h_z=h_z, eps_z=eps_z, k_robust_z=k_robust_z, k_total_z=a.k_s1z + k_robust_z,
        gamma_z=gamma_z, k_s1=k_s1, h=h, k_robust=k_robust,
        k_total=tuple(k_s1[i] + k_robust[i] for i in range(3)), k_i=k_i, gamma=gamma,
        gamma_tau=tuple(gamma[i] * t.w_tau[i] ** 2 for i in range(3)),
        gamma_d=tuple(gamma[i] * t.w_d[i] ** 2 for i in range(3)),
        rc_position=rc(f.position_cutoff), rc_attitude=rc(f.attitude_cutoff),
        rc_yaw=rc(f.yaw_cutoff), rc_rate=tuple(rc(fc) for fc in f.rate_cutoff))


def _check_bounds(source: str, key: str, lo: tuple, init: tuple, hi: tuple) -> None:
    for i, (a, b, c) in enumerate(zip(lo, init, hi)):
        if not a <= b <= c:
            raise ConfigError(source, f'{key}[{i}]',
                              f'expected min <= initial <= max, got {a} <= {b} <= {c}')


def validate(params: ControllerParams, source: str) -> None:
    """Cross-check a built config; raise `ConfigError` naming the key."""
    if params.schema_version != SCHEMA_VERSION:
        raise ConfigError(source, 'controller.schema_version',
                          f'expected {SCHEMA_VERSION}, got {params.schema_version}')
    arc = params.arc
    p = 'controller.arc.'
    a = arc.altitude
    _check_bounds(source, p + 'altitude.theta_initial', a.theta_min, a.theta_initial,
                  a.theta_max)
    if not 4.0 * a.k_eq > a.k_1z:
        raise ConfigError(source, p + 'altitude.k_eq',
                          f'expected 4 k_eq > k_1z (eps_z > 0), got {a.k_eq}, {a.k_1z}')
    if a.w[1] != 0.0:
        raise ConfigError(source, p + 'altitude.w[1]', 'the fixed "1" entry must have W = 0')
    if not a.theta_min[0] > 0.0:
        raise ConfigError(source, p + 'altitude.theta_min[0]', 'the mass bound must be > 0')
    t = arc.attitude
    _check_bounds(source, p + 'attitude.tau_initial', t.tau_min, t.tau_initial, t.tau_max)
    _check_bounds(source, p + 'attitude.d_initial', t.d_min, t.d_initial, t.d_max)
    for name in ('jerk_gains_x', 'jerk_gains_y'):
        l1, l2, l3 = getattr(arc.lateral, name)
        if not (l1 > 0.0 and l2 > 0.0 and l3 > 0.0 and l1 * l2 > l3):
            raise ConfigError(source, p + 'lateral.' + name,
                              f'expected a Hurwitz s^3 + l1 s^2 + l2 s + l3 (l1 l2 > l3 > 0), '
                              f'got {(l1, l2, l3)}')
    for key, lo, hi in (('output', arc.output_lower, arc.output_upper),
                        ('residual', arc.residual.lower, arc.residual.upper)):
        for i, (x, y) in enumerate(zip(lo, hi)):
            if not x < y:
                raise ConfigError(source, f'{p}{key}', f'channel {i}: lower {x} >= upper {y}')
    if not arc.max_dt > params.supervisor.nominal_dt:
        raise ConfigError(source, p + 'max_dt', 'expected max_dt > supervisor.nominal_dt')


def controller_params(mapping: Mapping[str, Any], source: str,
                      gravity: float | None = None) -> ControllerParams:
    """Build and validate `ControllerParams` from the ``controller`` mapping.

    Parameters
    ----------
    mapping
        The ``controller`` section.
    source
        File name used in error messages.
    gravity
        ``sim.gravity`` [m/s^2], injected as ``arc.gravity`` (None: the mapping must hold it).

    """
    if gravity is not None:
        if not isinstance(mapping, Mapping) or not isinstance(mapping.get('arc'), Mapping):
            raise ConfigError(source, 'controller.arc', 'expected a mapping')
        mapping = dict(mapping)
        mapping['arc'] = dict(mapping['arc'], gravity=gravity)
    params = build(ControllerParams, mapping, source, 'controller.')
    validate(params, source)
    return params


def load_controller_params(name: str | os.PathLike = STACK_FILE,
                           sim: str | os.PathLike = SIM_FILE) -> ControllerParams:
    """Read the controller config from parameter files (default stack.yaml and sim.yaml)."""
    path = resolve(name)
    merged = load_params(path, NODE)
    if 'controller' not in merged:
        raise ConfigError(str(path), f'{NODE}.ros__parameters.controller', 'missing')
    sim_path = resolve(sim)
    sim_params = load_params(sim_path, NODE)
    try:
        gravity = sim_params['sim']['gravity']
    except (KeyError, TypeError):
        raise ConfigError(str(sim_path), 'sim.gravity', 'missing') from None
    if isinstance(gravity, bool) or not isinstance(gravity, (int, float)):
        raise ConfigError(str(sim_path), 'sim.gravity', f'expected a number, got {gravity!r}')
    return controller_params(merged['controller'], str(path), float(gravity))
