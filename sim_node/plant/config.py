"""Typed configuration of the plant: vehicle, simulator, sensors and randomization.

Built from `params/vehicle.yaml` and `params/sim.yaml` through `flapping_flight.config`, so a
malformed file names the key and what was expected. ROS-free.
"""

from __future__ import annotations

from dataclasses import dataclass
import os

from flapping_flight.config import build, ConfigError, load_params, resolve, spec

Vec3 = tuple[float, float, float]
Inertia = tuple[float, float, float, float, float, float]
Vec4 = tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class Link:
    """Mass properties of one rigid link (CoM and inertia in the link frame)."""

    mass: float = spec('kg', 'link mass', lo=0.0)
    com: Vec3 = spec('m', 'CoM in the link frame')
    inertia: Inertia = spec('kg m^2', 'ixx iyy izz ixy ixz iyz about the CoM')


@dataclass(frozen=True, slots=True)
class Hinge:
    """Where the stroke hinges sit on the torso."""

    shoulder_width: float = spec('m', '|y| of each stroke hinge (d0)', lo=0.0)
    stroke_plane_offset: float = spec('m', 'z of the stroke hinges (ds)')


@dataclass(frozen=True, slots=True)
class Stroke:
    """Stroke joints: stops, torsional springs, losses."""

    lower: float = spec('rad', 'lower stop')
    upper: float = spec('rad', 'upper stop')
    stiffness_left: float = spec('N m/rad', 'left spring', lo=0.0)
    stiffness_right: float = spec('N m/rad', 'right spring', lo=0.0)
    mid_left: float = spec('rad', 'left spring rest position')
    mid_right: float = spec('rad', 'right spring rest position')
    damping: float = spec('N m s/rad', 'viscous damping', lo=0.0)
    friction: float = spec('N m', 'Coulomb friction', lo=0.0)


@dataclass(frozen=True, slots=True)
class Rotate:
    """Passive wing-rotation joints: hard stops and losses."""

    lower_left: float = spec('rad', 'left lower stop')
    upper_left: float = spec('rad', 'left upper stop')
    lower_right: float = spec('rad', 'right lower stop')
    upper_right: float = spec('rad', 'right upper stop')
    damping: float = spec('N m s/rad', 'viscous damping', lo=0.0)
    friction: float = spec('N m', 'Coulomb friction', lo=0.0)


@dataclass(frozen=True, slots=True)
class Motor:
    """Quasi-static DC motor with gearbox (MODEL.md 2)."""

    resistance_left: float = spec('ohm', 'left armature resistance', lo=1e-3)
    resistance_right: float = spec('ohm', 'right armature resistance', lo=1e-3)
    torque_constant: float = spec('N m/A', 'torque and back-EMF constant', lo=0.0)
    gear_ratio: float = spec('-', 'motor turns per stroke turn', lo=0.0)
    efficiency: float = spec('-', 'mechanical efficiency', lo=0.0, hi=1.0)
    friction: float = spec('N m', 'Coulomb friction at the shaft', lo=0.0)
    damping: float = spec('N m s/rad', 'viscous damping at the shaft', lo=0.0)
    rotor_inertia: float = spec('kg m^2', 'rotor inertia', lo=0.0)

    @property
    def armature(self) -> float:
        """Reflected rotor inertia on the stroke joint, N^2 eta J_m [kg m^2]."""
        return self.gear_ratio ** 2 * self.efficiency * self.rotor_inertia

    @property
    def output_friction(self) -> float:
        """Coulomb friction reflected on the stroke joint, N eta f_m [N m]."""
        return self.gear_ratio * self.efficiency * self.friction


@dataclass(frozen=True, slots=True)
class Drive:
    """Wingbeat drive signal."""

    frequency: float = spec('Hz', 'wingbeat frequency', lo=1.0)
    voltage_limit: float = spec('V', 'clip of each motor waveform', lo=0.0)


@dataclass(frozen=True, slots=True)
class Aero:
    """Quasi-steady blade-element aerodynamics (MODEL.md 4)."""

    air_density: float = spec('kg/m^3', 'rho', lo=0.0)
    wing_length: float = spec('m', 'R', lo=0.0)
    mean_chord: float = spec('m', 'c_bar', lo=0.0)
    r00: float = spec('-', 'chord moment 0')
    r11: float = spec('-', 'chord moment 1')
    r22: float = spec('-', 'chord moment 2')
    r33: float = spec('-', 'chord moment 3')
    z_cp0: float = spec('-', 'chord-squared moment 0')
    z_cp1: float = spec('-', 'chord-squared moment 1')
    z_cp2: float = spec('-', 'chord-squared moment 2')
    z_rd: float = spec('-', 'fourth chord moment')
    rotational_damping: float = spec('-', 'C_rd', lo=0.0)
    normal_coefficients: tuple[float, float, float] = spec('-', 'C_N(alpha) coefficients')
    cop_coefficients: Vec4 = spec('-', 'd_cp(alpha) Fourier coefficients')


@dataclass(frozen=True, slots=True)
class Geometry:
    """Collision and visual shapes in the link frames."""

    torso_box_half: tuple[float, float] = spec('m', 'x, y half extents of the torso box')
    torso_box_z: tuple[float, float] = spec('m', 'z extent of the torso box')
    base_half: float = spec('m', 'half side of the base plate', lo=0.0)
    base_z: float = spec('m', 'z of the base plate')
    base_thickness: float = spec('m', 'base plate thickness', lo=0.0)
    wing_span: tuple[float, float] = spec('m', '|y| extent of the membrane')
    wing_chord_z: tuple[float, float] = spec('m', 'z extent of the membrane')
    wing_thickness: float = spec('m', 'membrane half thickness', lo=0.0)


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """The whole vehicle (params/vehicle.yaml `vehicle`)."""

    schema_version: int = spec('-', 'file format version', lo=1, hi=1)
    name: str = spec('', 'vehicle name')
    torso: Link = spec()
    leading_edge_left: Link = spec()
    leading_edge_right: Link = spec()
    wing_left: Link = spec()
    wing_right: Link = spec()
    hinge: Hinge = spec()
    stroke: Stroke = spec()
    rotate: Rotate = spec()
    motor: Motor = spec()
    drive: Drive = spec()
    aero: Aero = spec()
    geometry: Geometry = spec()

    @property
    def mass(self) -> float:
        """Total mass [kg]."""
        return sum(link.mass for link in (self.torso, self.leading_edge_left,
                                          self.leading_edge_right, self.wing_left,
                                          self.wing_right))


@dataclass(frozen=True, slots=True)
class Ground:
    """Floor contact."""

    enabled: bool = spec('', 'simulate the floor')
    height: float = spec('m', 'floor z in W')
    timeconst: float = spec('s', 'contact solref time constant', lo=2e-4)
    friction: float = spec('-', 'sliding friction', lo=0.0)


@dataclass(frozen=True, slots=True)
class Crash:
    """What counts as a crash."""

    max_tilt: float = spec('rad', 'tilt in contact beyond which it is a crash', lo=0.0)
    max_impact_speed: float = spec('m/s', 'touchdown speed beyond which it is a crash', lo=0.0)


@dataclass(frozen=True, slots=True)
class Divergence:
    """Limits beyond which the simulation stops with an error."""

    max_speed: float = spec('m/s', 'torso speed', lo=0.0)
    max_rate: float = spec('rad/s', 'body rate', lo=0.0)
    max_stroke_rate: float = spec('rad/s', 'wing joint rate', lo=0.0)


@dataclass(frozen=True, slots=True)
class Initial:
    """Initial state used by `Plant.reset` when none is given."""

    position: Vec3 = spec('m', 'torso CoM in W')
    rpy: Vec3 = spec('rad', 'Z-Y-X roll, pitch, yaw')
    on_ground: bool = spec('', 'place the base on the floor (ignores position z)')


@dataclass(frozen=True, slots=True)
class CommandLimits:
    """Bounds of the 4 command channels; outside is clamped and counted."""

    lower: Vec4 = spec('V, V, V, -', 'lower bounds')
    upper: Vec4 = spec('V, V, V, -', 'upper bounds')


@dataclass(frozen=True, slots=True)
class ActuationNoise:
    """Per-tick Gaussian noise on the command channels."""

    enabled: bool = spec('', 'add actuation noise')
    std: Vec4 = spec('V, V, V, -', 'standard deviations')


@dataclass(frozen=True, slots=True)
class SimConfig:
    """The simulator (params/sim.yaml `sim`)."""

    schema_version: int = spec('-', 'file format version', lo=1, hi=1)
    timestep: float = spec('s', 'MuJoCo step', lo=1e-6, hi=1e-2)
    control_period: float = spec('s', 'control tick', lo=1e-4, hi=0.1)
    integrator: str = spec('', 'MuJoCo integrator', choices=('Euler', 'implicitfast', 'RK4'))
    gravity: float = spec('m/s^2', 'gravity magnitude', lo=0.0)
    waveform_sampling: str = spec('', 'drive sampling', choices=('substep', 'control_hold'))
    limit_timeconst: float = spec('s', 'joint stop solref', lo=1e-6)
    limit_impedance: tuple[float, float, float] = spec('-', 'joint stop solimp')
    ground: Ground = spec()
    crash: Crash = spec()
    divergence: Divergence = spec()
    initial: Initial = spec()
    command: CommandLimits = spec()
    actuation_noise: ActuationNoise = spec()

    @property
    def substeps(self) -> int:
        """Whole MuJoCo steps per control tick (checked at load)."""
        return int(round(self.control_period / self.timestep))


@dataclass(frozen=True, slots=True)
class ImuConfig:
    """IMU model."""

    period_substeps: int = spec('substeps', 'sample period', lo=1)
    gyro_noise_std: float = spec('rad/s', 'white noise per sample', lo=0.0)
    gyro_bias_std: Vec3 = spec('rad/s', 'per-run bias draw')
    accel_noise_std: float = spec('m/s^2', 'white noise per sample', lo=0.0)
    accel_bias_std: Vec3 = spec('m/s^2', 'per-run bias draw')
    accel_model: str = spec('', 'accelerometer model', choices=('physical', 'flappy'))
    anti_alias: str = spec('', "gyro and accelerometer decimation: 'mean' of the substeps of "
                           "each sample period, or 'none' (the substep at the sample)",
                           choices=('mean', 'none'))


@dataclass(frozen=True, slots=True)
class MagConfig:
    """Magnetometer model."""

    period_substeps: int = spec('substeps', 'sample period', lo=1)
    field_world: Vec3 = spec('T', 'Earth field in W')
    noise_std: float = spec('T', 'white noise per sample', lo=0.0)
    hard_iron_std: float = spec('T', 'per-run hard-iron draw', lo=0.0)


@dataclass(frozen=True, slots=True)
class MocapConfig:
    """Motion-capture model."""

    period_substeps: int = spec('substeps', 'sample period', lo=1)
    latency_samples: int = spec('samples', 'delivery delay in whole periods', lo=0)
    position_noise_std: float = spec('m', 'position noise', lo=0.0)
    angle_noise_std: float = spec('rad', 'Euler-angle noise', lo=0.0)
    dropout_probability: float = spec('-', 'i.i.d. sample loss', lo=0.0, hi=1.0)


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """All sensor models (params/sim.yaml `sensors`)."""

    schema_version: int = spec('-', 'file format version', lo=1, hi=1)
    imu: ImuConfig = spec()
    mag: MagConfig = spec()
    mocap: MocapConfig = spec()


@dataclass(frozen=True, slots=True)
class RandomizationConfig:
    """Dynamics randomization (MODEL.md 10; params/sim.yaml `randomization`)."""

    schema_version: int = spec('-', 'file format version', lo=1, hi=1)
    enabled: bool = spec('', 'randomize at every reset')
    stroke_stiffness_std: float = spec('-', 'relative', lo=0.0)
    rotate_limit_std: float = spec('-', 'relative', lo=0.0)
    stroke_mid_std: float = spec('rad', 'absolute', lo=0.0)
    mass_std: float = spec('-', 'relative, mass and inertia', lo=0.0)
    resistance_std: float = spec('-', 'relative, increase only', lo=0.0)


@dataclass(frozen=True, slots=True)
class PlantConfig:
    """Everything the plant needs."""

    vehicle: VehicleConfig
    sim: SimConfig
    sensors: SensorConfig
    randomization: RandomizationConfig


def _section(params: dict, key: str, source: str) -> dict:
    if key not in params:
        raise ConfigError(source, key, 'missing section')
    return params[key]


def load_plant_config(vehicle: str | os.PathLike = 'vehicle.yaml',
                      sim: str | os.PathLike = 'sim.yaml') -> PlantConfig:
    """Load and validate the plant configuration from two parameter files."""
    vsrc, ssrc = str(resolve(vehicle)), str(resolve(sim))
    vparams = load_params(vsrc)
    sparams = load_params(ssrc)
    cfg = PlantConfig(
        vehicle=build(VehicleConfig, _section(vparams, 'vehicle', vsrc), vsrc, 'vehicle.'),
        sim=build(SimConfig, _section(sparams, 'sim', ssrc), ssrc, 'sim.'),
        sensors=build(SensorConfig, _section(sparams, 'sensors', ssrc), ssrc, 'sensors.'),
        randomization=build(RandomizationConfig, _section(sparams, 'randomization', ssrc), ssrc,
                            'randomization.'),
    )
    check_plant_config(cfg, ssrc)
    return cfg


def check_plant_config(cfg: PlantConfig, source: str = '<config>') -> None:
    """Check cross-field consistency (whole substeps per tick, stop order, sensor phases)."""
    ratio = cfg.sim.control_period / cfg.sim.timestep
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
        raise ConfigError(source, 'sim.control_period',
                          f'must be a whole multiple of sim.timestep ({ratio:.6g} substeps)')
    st, rot = cfg.vehicle.stroke, cfg.vehicle.rotate
    if not st.lower < st.upper:
        raise ConfigError(source, 'vehicle.stroke.lower', 'must be below vehicle.stroke.upper')
    if not (rot.lower_left < rot.upper_left and rot.lower_right < rot.upper_right):
        raise ConfigError(source, 'vehicle.rotate', 'each lower stop must be below its upper')
    lo, hi = cfg.sim.command.lower, cfg.sim.command.upper
    if any(a >= b for a, b in zip(lo, hi)):
        raise ConfigError(source, 'sim.command', 'each lower bound must be below its upper')
