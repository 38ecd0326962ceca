"""The ROS-free stepping API of the plant: reset, then one 2 ms control tick per `step`.

This is what the sim node, the closed-loop tests, the robot emulator and the training env call::

    plant = Plant(load_plant_config(), seed=0)
    state = plant.reset()                      # resting on the floor, sensors from true state
    result = plant.step([10.0, 0.0, 0.0, 0.0]) # u_z, delta_v, v_0, delta_sigma
    result.sensors.imu, result.sensors.mocap, result.state.position, ...

One `step` integrates `sim.substeps` MuJoCo steps (20 x 0.1 ms by default) with the drive,
motor and quasi-steady aerodynamics evaluated every substep (`physics.run_tick`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math

from flapping_flight.datatypes import SensorBatch, TrueState
from flapping_flight.geometry import euler_to_rot, quat_to_rot, rot_to_quat
import mujoco
import numpy as np
import numpy.typing as npt

from . import physics
from .config import PlantConfig, VehicleConfig
from .model import BASE_GEOM, build_model, FLOOR_GEOM
from .randomize import randomize_vehicle
from ..sensors import models as sensor_models


def warm_up(cfg: PlantConfig) -> None:
    """Load the compiled tick now: one motors-off tick of a scratch plant built from `cfg`.

    A process's first `Plant.step` loads the numba-compiled tick from its on-disk cache: 0.5 s
    and about 56,000 new objects here (measured). A real-time process calls this before it
    freezes its startup objects (``gc.freeze``), so that neither the load nor, later, a full
    garbage collection scanning those objects (17 ms measured in sim_node) falls in its run.
    The plants the process flies are not touched.
    """
    scratch = Plant(cfg, seed=0)
    scratch.reset(seed=0)
    scratch.step(np.zeros(4))


class PlantInputError(ValueError):
    """A command is malformed (wrong shape, NaN or infinite)."""


class SimulationDiverged(RuntimeError):
    """The simulated state left the physical envelope (a numerical blow-up)."""


@dataclass(slots=True)
class TickResult:
    """What one control tick produced.

    sensors: samples due during the tick; state: ground truth at the tick's end; command: the
    command actually applied (after clamping and actuation noise); snapshot: (substeps, width)
    per-substep true state, columns in `physics.COL` (a view, overwritten by the next tick).
    """

    sensors: SensorBatch
    state: TrueState
    command: np.ndarray
    snapshot: np.ndarray


class Plant:
    """The simulated robot: MuJoCo multibody + motors + aerodynamics + sensors + contact."""

    def __init__(self, cfg: PlantConfig, seed: int = 0, randomize: bool | None = None,
                 sensor_noise: bool = True, actuation_noise: bool | None = None,
                 fixed_base: bool = False, base_height: float = 0.5) -> None:
        self.cfg = cfg
        self.randomize = cfg.randomization.enabled if randomize is None else randomize
        self.sensor_noise = sensor_noise
        self.actuation_noise = (cfg.sim.actuation_noise.enabled if actuation_noise is None
                                else actuation_noise)
        self.fixed_base = fixed_base
        self.base_height = base_height
        self.n_sub = cfg.sim.substeps
        self.dt = cfg.sim.timestep
        self._root_seed = np.random.SeedSequence(seed)
        self._episode = 0
        self._cmd_lo = np.array(cfg.sim.command.lower)
        self._cmd_hi = np.array(cfg.sim.command.upper)
        self._act_std = np.array(cfg.sim.actuation_noise.std)
        self._snap = np.zeros((self.n_sub, physics.SNAPSHOT_WIDTH))
        self._out = np.zeros(physics.FINAL_WIDTH)
        self._badqacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
        self._cmd = np.zeros(4)
        self.sensors = sensor_models.SensorSuite(cfg.sensors, cfg.sim.gravity, self.dt)
        self.clamped_commands = 0
        self.k = 0
        self.vehicle: VehicleConfig = cfg.vehicle
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.crashed = False
        self.crash_reason = ''
        self._touching = False
        self._last_state: TrueState | None = None

    @property
    def t(self) -> float:
        """Simulated time since the last reset [s]."""
        return self.k * self.dt

    # ----------------------------------------------------------------------------- reset
    def reset(self, seed: int | None = None, position: npt.ArrayLike | None = None,
              rpy: npt.ArrayLike | None = None, velocity: npt.ArrayLike | None = None,
              omega: npt.ArrayLike | None = None, on_ground: bool | None = None) -> TrueState:
        """Start a new run; return the initial true state.

        Parameters
        ----------
        seed
            Seed of this run's randomized vehicle, sensor biases and noise; ``None`` takes the
            next episode of the plant's own seed sequence.
        position
            Torso CoM [m, W] (default `sim.initial.position`).
        rpy
            Z-Y-X roll, pitch, yaw [rad] (default `sim.initial.rpy`).
        velocity
            Torso CoM velocity [m/s, W] (default zero).
        omega
            Body rates [rad/s, B] (default zero).
        on_ground
            Rest the base on the floor, ignoring position z (default `sim.initial.on_ground`
            when no position is given, else false).

        """
        init = self.cfg.sim.initial
        if seed is None:
            seq = self._root_seed.spawn(1)[0]
        else:
            seq = np.random.SeedSequence(seed)
        self._episode += 1
        veh_seq, sens_seq, act_seq = seq.spawn(3)
        vehicle = self.cfg.vehicle
        if self.randomize:
            vehicle = randomize_vehicle(vehicle, self.cfg.randomization,
                                        np.random.default_rng(veh_seq))
        self.vehicle = vehicle
        self._act_rng = np.random.default_rng(act_seq)
        cfg = replace(self.cfg, vehicle=vehicle)
        self.model = build_model(cfg, self.fixed_base, self.base_height)
        self.data = mujoco.MjData(self.model)
        m, d = self.model, self.data
        self._aero_p = physics.pack_aero_params(vehicle.aero, vehicle.hinge)
        self._motor_p = physics.pack_motor_params(vehicle.motor)
        self._drive_p = np.array([vehicle.drive.frequency, vehicle.drive.voltage_limit,
                                  vehicle.motor.resistance_left,
                                  vehicle.motor.resistance_right])
        self._com_body = np.array(vehicle.torso.com)
        if not self.fixed_base:
            if on_ground is None:
                on_ground = init.on_ground if position is None else False
            pos = np.array(init.position if position is None else position, dtype=float)
            rot = euler_to_rot(*(init.rpy if rpy is None else rpy))
            origin = pos - rot @ self._com_body
            if on_ground:
                if not self.cfg.sim.ground.enabled:
                    raise ValueError('on_ground needs sim.ground.enabled')
                origin[2] = self._rest_height(rot)
            d.qpos[0:3] = origin
            d.qpos[3:7] = rot_to_quat(rot)
            omega_b = np.zeros(3) if omega is None else np.asarray(omega, dtype=float)
            vel = np.zeros(3) if velocity is None else np.asarray(velocity, dtype=float)
            # qvel holds the origin's world velocity: remove the CoM lever arm.
            d.qvel[0:3] = vel - np.cross(rot @ omega_b, rot @ self._com_body)
            d.qvel[3:6] = omega_b
        mujoco.mj_forward(m, d)
        self.k = 0
        self.clamped_commands = 0
        self.crashed = False
        self.crash_reason = ''
        state = self._true_state()
        self._touching = state.contact
        self.sensors.reset(np.random.default_rng(sens_seq), state.position,
                           quat_to_rot(state.quat), noise=self.sensor_noise)
        self._last_state = state
        return state

    def _rest_height(self, rot: np.ndarray) -> float:
        """Torso-origin z that puts the lowest base-plate corner on the floor."""
        geo = self.vehicle.geometry
        half, zb, th = geo.base_half, geo.base_z, 0.5 * geo.base_thickness
        corners = np.array([[sx * half, sy * half, zb - th] for sx in (-1, 1) for sy in (-1, 1)])
        lowest = float(np.min((corners @ rot.T)[:, 2]))
        return self.cfg.sim.ground.height - lowest

    # ------------------------------------------------------------------------------ step
    def validate_command(self, command: npt.ArrayLike) -> np.ndarray:
        """Return the command clamped to `sim.command` bounds; raise on NaN/inf or bad shape."""
        try:
            cmd = np.asarray(command, dtype=float).reshape(4)
        except (TypeError, ValueError) as exc:
            raise PlantInputError(
                f'command must be 4 numbers [u_z, delta_v, v_0, delta_sigma], got {command!r}'
            ) from exc
        if not np.all(np.isfinite(cmd)):
            raise PlantInputError(f'command has a NaN or infinite value: {cmd.tolist()}')
        clamped = np.clip(cmd, self._cmd_lo, self._cmd_hi)
        if not np.array_equal(clamped, cmd):
            self.clamped_commands += 1
        return clamped

    def step(self, command: npt.ArrayLike) -> TickResult:
        """Advance one control tick under `command` = [u_z V, delta_v V, v_0 V, delta_sigma].

        Out-of-range channels are clamped to `sim.command` (counted in `clamped_commands`);
        NaN/inf raises `PlantInputError`; a blow-up raises `SimulationDiverged`.
        """
        if self.data is None:
            raise RuntimeError('call reset() before step()')
        cmd = self.validate_command(command)
        if self.actuation_noise:
            cmd = np.clip(cmd + self._act_rng.normal(0.0, 1.0, 4) * self._act_std,
                          self._cmd_lo, self._cmd_hi)
        self._cmd[:] = cmd
        m, d = self.model, self.data
        k0 = self.k
        physics.run_tick(
            m._address, d._address, d.qpos, d.qvel, d.qacc, d.qfrc_constraint, d.xpos, d.xmat,
            d.xipos, d.xfrc_applied, d.qfrc_applied, self._aero_p, self._motor_p, self._drive_p,
            self._cmd, k0, self.n_sub, self.dt, self.cfg.sim.waveform_sampling == 'control_hold',
            not self.fixed_base, self.cfg.sim.gravity, self._com_body, self._snap, self._out)
        self.k = k0 + self.n_sub
        self._check_divergence()
        sensors = self.sensors.sample(k0, self._snap)
        state = self._state_from_out(touched=bool(self._snap[:, physics.C_FLOOR].max() > 0.0))
        self._last_state = state
        return TickResult(sensors=sensors, state=state, command=cmd.copy(), snapshot=self._snap)

    def add_mocap_dropout(self, t_start: float, t_end: float) -> None:
        """Lose every mocap capture between t_start and t_end [s] of this run."""
        self.sensors.add_dropout(t_start, t_end)

    # -------------------------------------------------------------------- state, checks
    def _check_divergence(self) -> None:
        out, lim = self._out, self.cfg.sim.divergence
        if out[physics.FINAL_FINITE] != 1.0:
            raise SimulationDiverged(f'non-finite state at t={self.t:.4f} s')
        if self.data.warning[self._badqacc].number > 0:
            # MuJoCo resets the state itself after a bad acceleration: never run on from that.
            raise SimulationDiverged(
                f'MuJoCo reported an unstable acceleration by t={self.t:.4f} s')
        speed, rate = out[physics.FINAL_SPEED], out[physics.FINAL_RATE]
        if speed > lim.max_speed or rate > lim.max_rate:
            raise SimulationDiverged(
                f'state left the envelope at t={self.t:.4f} s: speed {speed:.3g} m/s '
                f'(limit {lim.max_speed}), rate {rate:.3g} rad/s (limit {lim.max_rate})')
        worst = out[physics.FINAL_WRATE_MAX]
        if worst > lim.max_stroke_rate:
            raise SimulationDiverged(
                f'wing joint rate {worst:.3g} rad/s at t={self.t:.4f} s exceeds '
                f'sim.divergence.max_stroke_rate {lim.max_stroke_rate}')

    def _state_from_out(self, touched: bool) -> TrueState:
        """Build the tick-end TrueState from the kernel's `out` vector."""
        out, fin = self._out, physics.FINAL
        if self.fixed_base:
            return self._true_state(touched)
        quat = out[fin['quat']].copy()
        vel = out[fin['velocity']].copy()
        contact, crashed = self._contact(touched, quat, vel)
        return TrueState(t=self.t, position=out[fin['position']].copy(), quat=quat,
                         velocity=vel, omega=out[fin['omega']].copy(),
                         wing_angles=out[fin['wing_angles']].copy(),
                         wing_rates=out[fin['wing_rates']].copy(), contact=contact,
                         crashed=crashed)

    def _true_state(self, touched: bool = False) -> TrueState:
        d = self.data
        if self.fixed_base:
            rot = np.eye(3)
            origin = np.array([0.0, 0.0, self.base_height])
            quat = np.array([1.0, 0.0, 0.0, 0.0])
            vel_o = np.zeros(3)
            omega = np.zeros(3)
            wq, wd = 0, 0
        else:
            quat = np.array(d.qpos[3:7])
            quat /= np.linalg.norm(quat)
            rot = quat_to_rot(quat)
            origin = np.array(d.qpos[0:3])
            vel_o = np.array(d.qvel[0:3])
            omega = np.array(d.qvel[3:6])
            wq, wd = 7, 6
        lever = rot @ self._com_body
        contact, crashed = self._contact(touched, quat, vel_o)
        return TrueState(t=self.t, position=origin + lever,
                         quat=quat, velocity=vel_o + np.cross(rot @ omega, lever), omega=omega,
                         wing_angles=np.array(d.qpos[wq:wq + 4]),
                         wing_rates=np.array(d.qvel[wd:wd + 4]), contact=contact,
                         crashed=crashed)

    def _contact(self, touched: bool, quat: np.ndarray,
                 vel: np.ndarray) -> tuple[bool, bool]:
        """Classify floor contact; latch a crash with its reason."""
        d, m = self.data, self.model
        contact = touched or (not self.fixed_base and d.ncon > 0 and self._floor_contact())
        crashed_now = False
        if contact and not self.fixed_base:
            rot = quat_to_rot(quat)
            crash = self.cfg.sim.crash
            reason = ''
            if not self._touching and abs(float(vel[2])) > crash.max_impact_speed:
                reason = (f'touchdown at {abs(float(vel[2])):.2f} m/s '
                          f'(limit {crash.max_impact_speed})')
            elif sensor_models.tilt_angle(rot) > crash.max_tilt:
                tilt = math.degrees(sensor_models.tilt_angle(rot))
                reason = f'on the floor tilted {tilt:.0f} deg'
            else:
                floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)
                base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, BASE_GEOM)
                for i in range(d.ncon):
                    g1, g2 = int(d.contact.geom1[i]), int(d.contact.geom2[i])
                    if floor in (g1, g2) and base not in (g1, g2):
                        other = g2 if g1 == floor else g1
                        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, other)
                        reason = f'{name} hit the floor'
                        break
            if reason:
                crashed_now = True
                if not self.crashed:
                    self.crashed = True
                    self.crash_reason = f't={self.t:.3f} s: {reason}'
        self._touching = contact
        return contact, crashed_now

    def _floor_contact(self) -> bool:
        d, m = self.data, self.model
        floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)
        return any(floor in (int(d.contact.geom1[i]), int(d.contact.geom2[i]))
                   for i in range(d.ncon))
