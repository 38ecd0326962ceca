"""The scripted flights of issue 4: hover, figure-8 and altitude steps, as supervisor requests.

A mission is a small script that watches the supervisor's mode and issues its requests
(`takeoff`, `track`, `land`) when they are due; it never touches the controller otherwise. It
talks to anything with the `Supervisor` request interface (`MissionTarget`): the supervisor
itself in the ROS-free closed loop, or a client of the controller node's services in the ROS
demo, so both fly the same script.

* ``hover``: take off from the ground, hover at the sequencer's hover altitude for the
  configured hover time, land, motors off.
* ``figure8``: take off, hover, fly the figure-8 (`flapping_flight.reference.Figure8`) at its
  altitude, hover, land.
* ``step``: take off, hover, fly a schedule of altitude steps through the prescribed-performance
  `AltitudeStepFilter`, hover, land.

Every duration and step size is in ``params/stack.yaml`` (``flight_missions``).
`run_mission` flies one mission in `sim_node.lockstep.ClosedLoop` (the sim side is imported
lazily, so the scripts stay importable from ROS-free and plant-free code) and returns its log,
mode changes and Table I. Pure scripts: no rclpy, no clock, no files (the loader excepted).
"""

from __future__ import annotations

from dataclasses import dataclass
import os
from typing import Callable, Protocol, Sequence

from flapping_flight.config import build, ConfigError, load_params, resolve, spec
from flapping_flight.control import ControllerParams, Mode, TELEMETRY_LABELS
from flapping_flight.metrics import tracking_table, TrackingTable
from flapping_flight.reference import AltitudeStepFilter, Figure8, Reference, ReferenceSource
import numpy as np

MISSIONS = ('hover', 'figure8', 'step')
NODE = 'flight_missions'
KEY = 'missions'


@dataclass(frozen=True, slots=True)
class MissionTimes:
    """Times shared by every mission."""

    ground_wait: float = spec('s', 'time on the ground before the takeoff request (MARG '
                              'alignment and first mocap fixes)', lo=0.0, hi=60.0)
    takeoff_timeout: float = spec('s', 'give up when the takeoff is still refused after this',
                                  lo=0.0, hi=600.0)
    pre_hover: float = spec('s', 'hover after the takeoff before a trajectory starts', lo=0.0)
    post_hover: float = spec('s', 'hover after a trajectory before the landing', lo=0.0)
    landing_timeout: float = spec('s', 'give up when the motors are still on this long after '
                                  'the landing request', lo=0.0, hi=600.0)


@dataclass(frozen=True, slots=True)
class StepMission:
    """Altitude steps: each target is held for the dwell time."""

    altitudes: tuple[float, ...] = spec('m', 'successive altitude targets, W z', lo=0.0)
    dwell: float = spec('s', 'time between two steps (and after the last)', lo=0.1)


@dataclass(frozen=True, slots=True)
class MissionConfig:
    """The ``missions`` section of ``flight_missions`` in stack.yaml."""

    schema_version: int = spec('-', 'version of this section', lo=1, hi=1)
    times: MissionTimes = spec(doc='shared times')
    step: StepMission = spec(doc='altitude-step mission')


def load_mission_config(name: str | os.PathLike = 'stack') -> MissionConfig:
    """Read the ``flight_missions`` section of stack.yaml (or `name`).

    Raises
    ------
    ConfigError
        When the section or a key is missing or malformed (the message names file and key).

    """
    path = resolve(name)
    merged = load_params(path, NODE)
    if KEY not in merged:
        raise ConfigError(str(path), f'{NODE}.ros__parameters.{KEY}', 'missing')
    cfg = build(MissionConfig, merged[KEY], str(path), KEY + '.')
    if not cfg.step.altitudes:
        raise ConfigError(str(path), KEY + '.step.altitudes', 'expected at least one altitude')
    return cfg


class MissionTarget(Protocol):
    """The request interface a mission drives (`flapping_flight.control.Supervisor`'s)."""

    mode: Mode
    reason: str

    def takeoff(self, t: float, hover_duration: float | None = None,
                hover_altitude: float | None = None) -> tuple[bool, str]:
        """Request the takeoff."""

    def land(self, t: float) -> tuple[bool, str]:
        """Request the landing."""

    def track(self, t: float, source: ReferenceSource) -> tuple[bool, str]:
        """Request tracking of a reference source."""

    @property
    def last_reference(self) -> Reference:
        """The reference of the last flying tick."""


class AltitudeSchedule:
    """A `ReferenceSource`: altitude steps at given times through an `AltitudeStepFilter`.

    Parameters
    ----------
    step_filter
        The prescribed-performance altitude filter (reset here at the start point).
    t_start
        Absolute time of the first step [s].
    start
        Hover point (x, y, z) [m, W] and heading [rad] at the start: ``(x, y, z, yaw)``.
    altitudes, dwell
        Targets [m] and the time between steps [s]; finished one dwell after the last step.

    """

    def __init__(self, step_filter: AltitudeStepFilter, t_start: float,
                 start: Sequence[float], altitudes: Sequence[float], dwell: float) -> None:
        x, y, z, yaw = (float(v) for v in start)
        self.filter = step_filter
        self.filter.reset(t_start, (x, y, z), yaw)
        self._steps = [(t_start + i * dwell, float(a)) for i, a in enumerate(altitudes)]
        self._end = t_start + len(self._steps) * dwell

    def reference(self, t: float) -> Reference:
        """Return the reference at t [s], stepping the target when a step is due."""
        while self._steps and t >= self._steps[0][0]:
            self.filter.set_target(t, self._steps.pop(0)[1])
        return self.filter.reference(t)

    def finished(self, t: float) -> bool:
        """Return True one dwell time after the last step."""
        return not self._steps and t >= self._end


class Mission:
    """A scripted flight: call `update` every tick until `done` (then see `failure`).

    Build one with `make_mission`. The script is a list of stages; each waits for its
    condition on the target's mode, then issues its request once (a refused takeoff is asked
    again every tick until ``takeoff_timeout``). `notes` records (t, stage, message) of each
    request and of a failure.
    """

    def __init__(self, name: str, stages: Sequence[tuple[str, str, float]],
                 times: MissionTimes, t0: float,
                 sources: Callable[[str, float, MissionTarget], ReferenceSource]) -> None:
        self.name = name
        self.done = False
        self.failure: str | None = None
        self.notes: list[tuple[float, str, str]] = []
        self._stages = list(stages)
        self._times = times
        self._t0 = t0
        self._sources = sources
        self._index = 0
        self._t_mode: float | None = None
        self._t_takeoff: float | None = None
        self._t_land: float | None = None
        self._flown = False

    @property
    def stage(self) -> str:
        """Name of the stage the script waits in ('done' at the end)."""
        return 'done' if self.done else self._stages[self._index][0]

    def update(self, t: float, target: MissionTarget) -> None:
        """Advance the script at time t [s]: issue the request that is due, if any."""
        if self.done:
            return
        mode = target.mode
        if mode == Mode.FAILSAFE:
            self._fail(t, f'failsafe: {target.reason}')
            return
        if mode != Mode.IDLE:
            self._flown = True
        times = self._times
        if (self._t_takeoff is not None and not self._flown
                and t - self._t_takeoff > times.takeoff_timeout):
            self._fail(t, f'takeoff still refused after {times.takeoff_timeout} s')
            return
        if self._t_land is not None and t - self._t_land > times.landing_timeout:
            self._fail(t, f'motors still on {times.landing_timeout} s after the landing began')
            return
        name, wait_mode, hold = self._stages[self._index]
        if not self._ready(t, mode, wait_mode, hold):
            return
        ok, message = self._request(name, t, target)
        if message:
            self.notes.append((t, name, message))
        if not ok:
            return
        self._index += 1
        self._t_mode = None
        if self._index == len(self._stages):
            self.done = True

    def _ready(self, t: float, mode: Mode, wait_mode: str, hold: float) -> bool:
        if wait_mode == 'ground':
            return t >= self._t0 + hold
        want = Mode[wait_mode]
        if wait_mode == 'IDLE' and not self._flown:
            return False
        if mode != want:
            self._t_mode = None
            return False
        if self._t_mode is None:
            self._t_mode = t
        return t - self._t_mode >= hold

    def _request(self, name: str, t: float, target: MissionTarget) -> tuple[bool, str]:
        if name == 'takeoff':
            if self._t_takeoff is None:
                self._t_takeoff = t
            return target.takeoff(t, self._sources('hover_duration', t, target))
        if name == 'track':
            return target.track(t, self._sources('source', t, target))
        if name == 'land':
            self._t_land = t
            return target.land(t)
        if name == 'auto-land':
            self._t_land = t
            return True, 'landing (hover time over)'
        return True, ''

    def _fail(self, t: float, reason: str) -> None:
        self.notes.append((t, self.stage, reason))
        self.failure = reason
        self.done = True


def make_mission(name: str, params: ControllerParams, config: MissionConfig,
                 t0: float = 0.0, hover_duration: float | None = None) -> Mission:
    """Return the script of mission `name` ('hover', 'figure8' or 'step') starting at t0 [s].

    Parameters
    ----------
    name
        One of `MISSIONS`.
    params
        The controller config (sequencer, figure-8 and altitude-step references).
    config
        Mission times and the step schedule.
    t0
        Time of the script's start (the robot on the ground).
    hover_duration
        Hover time of the 'hover' mission [s]; None takes the sequencer's ``hover_duration``.

    """
    if name not in MISSIONS:
        raise ValueError(f'unknown mission {name!r}; expected one of {MISSIONS}')
    times = config.times
    ref = params.reference
    duration = ref.sequencer.hover_duration if hover_duration is None else hover_duration

    def sources(what: str, t: float, target: MissionTarget):
        if what == 'hover_duration':
            return duration if name == 'hover' else None
        if name == 'figure8':
            return Figure8(ref.figure8, t_start=t)
        last = target.last_reference
        (x, y, z), yaw = last.position, last.yaw
        return AltitudeSchedule(AltitudeStepFilter(ref.altitude_step), t, (x, y, z, yaw),
                                config.step.altitudes, config.step.dwell)

    # (request, mode to wait for, time to hold that mode first)
    if name == 'hover':
        # The sequencer lands by itself after the hover time.
        stages = [('takeoff', 'ground', times.ground_wait), ('hovering', 'HOVER', 0.0),
                  ('auto-land', 'LAND', 0.0), ('down', 'IDLE', 0.0)]
    else:
        stages = [('takeoff', 'ground', times.ground_wait), ('hovering', 'HOVER', 0.0),
                  ('track', 'HOVER', times.pre_hover), ('tracking', 'TRACK', 0.0),
                  ('land', 'HOVER', times.post_hover), ('down', 'IDLE', 0.0)]
    return Mission(name, stages, times, t0, sources)


@dataclass
class MissionResult:
    """What `run_mission` returns.

    name, seed: the mission and plant seed. log: `FlightLog.arrays()` of the run. events:
    (t, mode name, reason) of every supervisor mode change. table: Table I of the flight.
    success: the script completed and the motors are off on the ground. failure: why not.
    crashed: the plant reported a crash. duration: simulated time [s].
    """

    name: str
    seed: int
    log: dict[str, np.ndarray]
    events: list[tuple[float, str, str]]
    table: TrackingTable
    success: bool
    failure: str | None
    crashed: bool
    duration: float
    notes: list[tuple[float, str, str]]


_LABEL = {name: i for i, name in enumerate(TELEMETRY_LABELS)}


def flight_table(log: dict[str, np.ndarray]) -> TrackingTable:
    """Return Table I of a closed-loop log (true CoM minus the controller's reference)."""
    tel = log['telemetry']
    ref = tel[:, [_LABEL['ref_x'], _LABEL['ref_y'], _LABEL['ref_z']]]
    ref_v = tel[:, [_LABEL['ref_vx'], _LABEL['ref_vy'], _LABEL['ref_vz']]]
    return tracking_table(log['t'], log['true_position'], ref, tel[:, _LABEL['mode']], ref_v)


def run_mission(name: str, seed: int = 0, *, randomize: bool = True, sensor_noise: bool = True,
                actuation_noise: bool | None = None, hover_duration: float | None = None,
                plant_cfg=None, stack_cfg=None, mission_cfg: MissionConfig | None = None,
                setup: Callable[[object], None] | None = None,
                max_duration: float = 120.0, tail: float = 0.5) -> MissionResult:
    """Fly mission `name` in the ROS-free closed loop and return its log and Table I.

    Parameters
    ----------
    name
        One of `MISSIONS`.
    seed
        Plant seed (randomized vehicle, sensor biases and noise).
    randomize, sensor_noise, actuation_noise
        Plant switches (actuation_noise None: sim.yaml's).
    hover_duration
        Hover time of the 'hover' mission [s] (None: the sequencer's).
    plant_cfg, stack_cfg, mission_cfg
        Configurations (None: loaded from params/).
    setup
        Called with the `ClosedLoop` before the first tick (e.g. to add mocap dropouts).
    max_duration
        Simulated-time bound of the run [s].
    tail
        Simulated time kept running after the script ends [s] (the robot at rest on the floor
        with the motors off; not flight time, so not in the table).

    """
    from sim_node.lockstep import ClosedLoop
    from sim_node.plant import load_plant_config
    from flapping_flight.stack import load_stack_config

    plant_cfg = load_plant_config() if plant_cfg is None else plant_cfg
    stack_cfg = load_stack_config() if stack_cfg is None else stack_cfg
    mission_cfg = load_mission_config() if mission_cfg is None else mission_cfg
    loop = ClosedLoop(plant_cfg, stack_cfg, seed=seed, randomize=randomize,
                      sensor_noise=sensor_noise, actuation_noise=actuation_noise)
    if setup is not None:
        setup(loop)
    mission = make_mission(name, stack_cfg.controller, mission_cfg, loop.t, hover_duration)
    events: list[tuple[float, str, str]] = []
    sup = loop.supervisor
    end = int(round(max_duration / loop.period))
    while not mission.done and loop.tick < end:
        mission.update(loop.t, sup)
        loop.step()
        events.extend((e.t, e.mode.name, e.reason) for e in sup.pop_events())
        if loop.plant.crashed:
            break
    if mission.done and not loop.plant.crashed:
        loop.run(tail)
    if mission.done is False and mission.failure is None:
        mission.failure = ('crashed: ' + loop.plant.crash_reason if loop.plant.crashed
                           else f'not finished after {max_duration} s')
    log = loop.log.arrays()
    success = mission.failure is None and sup.mode == Mode.IDLE and not loop.plant.crashed
    return MissionResult(name=name, seed=seed, log=log, events=events, table=flight_table(log),
                         success=success, failure=mission.failure, crashed=loop.plant.crashed,
                         duration=loop.t, notes=mission.notes)
