"""Frozen configs of the reference generators (the ``controller.reference`` keys of stack.yaml).

Built by `flapping_flight.config.build`; every field carries its unit, meaning and valid range.
"""

from __future__ import annotations

from dataclasses import dataclass

from flapping_flight.config import spec


@dataclass(frozen=True, slots=True)
class AltitudeStepConfig:
    """Altitude step filter with prescribed performance (MODEL.md 8.3, generalised).

    The reference z_r moves toward the target as a first-order lag of time constant
    `time_constant` whose rate is bounded by `max_rate`; its velocity is the difference of z_r
    low-passed with `velocity_time_constant`. The prescribed performance is the envelope
    |z - z_r(t)| < rho(t) on the altitude tracking error: rho = envelope_initial while the
    reference is rate-limited, then (envelope_initial - envelope_final) exp(-age /
    envelope_time_constant) + envelope_final.
    """

    time_constant: float = spec('s', 'first-order lag of the altitude reference', lo=1e-3)
    velocity_time_constant: float = spec('s', 'low-pass on the reference velocity', lo=0.0)
    max_rate: float = spec('m/s', 'bound on |dz_r/dt| (bounded-rate part)', lo=1e-3)
    envelope_initial: float = spec('m', 'tracking-error bound right after a step', lo=0.0)
    envelope_final: float = spec('m', 'steady tracking-error bound', lo=0.0)
    envelope_time_constant: float = spec('s', 'decay time of the bound', lo=1e-3)


@dataclass(frozen=True, slots=True)
class WaypointConfig:
    """Fourth-order critically damped waypoint filter (four equal real poles -omega).

    omega is derived from the settling time: the step response stays within
    `settling_fraction` of the step after `settling_time`.
    """

    settling_time: float = spec('s', 'settling time of a step', lo=1e-3)
    settling_fraction: float = spec('-', 'band of the settling time (0.02: 2 %)', lo=1e-6,
                                    hi=0.5)


@dataclass(frozen=True, slots=True)
class SequencerConfig:
    """Takeoff, hover and landing mission (issue 4)."""

    hover_altitude: float = spec('m', 'hover height of the CoM, W z', lo=0.0)
    hover_duration: float = spec('s', 'hover time before landing in the default mission',
                                 lo=0.0)
    climb_speed: float = spec('m/s', 'speed of the takeoff ramp', lo=1e-3)
    descent_speed: float = spec('m/s', 'speed of the landing ramp', lo=1e-3)
    transit_speed: float = spec('m/s', 'speed of a hover-point move', lo=1e-3)
    arrival_tolerance: float = spec('m', 'reference-to-goal distance that ends a ramp phase',
                                    lo=1e-6)
    touchdown_error: float = spec('m', 'largest per-axis position error for motors off',
                                  lo=1e-6)
    touchdown_speed: float = spec('m/s', 'largest estimated speed for motors off', lo=1e-6)
    touchdown_hold: float = spec('s', 'time the touchdown conditions must hold', lo=0.0)
    touchdown_timeout: float = spec(
        's', 'after the landing reference settles, motors off once only the vertical error '
        'is under touchdown_error for this long (the floor may pin a lateral offset)', lo=0.0)


@dataclass(frozen=True, slots=True)
class Figure8Config:
    """Figure-8: x = cx + a_x sin(2 pi s / T), y = cy + a_y sin(4 pi s / T), z = altitude.

    s is a time warp whose rate ramps 0 -> 1 over `ramp_time` at the start and 1 -> 0 at the
    end (quintic smoothstep), so position, velocity, acceleration and jerk start and end at rest.
    """

    amplitude: tuple[float, float] = spec('m', 'a_x, a_y', lo=0.0)
    period: float = spec('s', 'period T of the x motion', lo=1e-3)
    altitude: float = spec('m', 'W z of the figure', lo=0.0)
    center: tuple[float, float] = spec('m', 'cx, cy in W')
    yaw: float = spec('rad', 'heading held along the figure')
    laps: int = spec('-', 'number of periods flown', lo=1)
    ramp_time: float = spec('s', 'speed-up and slow-down time of the time warp', lo=0.0)


@dataclass(frozen=True, slots=True)
class ReferenceConfig:
    """All reference generators."""

    altitude_step: AltitudeStepConfig
    waypoint: WaypointConfig
    sequencer: SequencerConfig
    figure8: Figure8Config
