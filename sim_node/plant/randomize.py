"""Dynamics randomization of the vehicle (MODEL.md section 10), from a seeded generator."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .config import Link, RandomizationConfig, VehicleConfig

#: A mass factor below this would be unphysical; N(1, 0.1) reaches it with p < 1e-15.
_MIN_MASS_FACTOR = 0.2


def _scaled(link: Link, k: float) -> Link:
    return replace(link, mass=float(link.mass * k),
                   inertia=tuple(float(i * k) for i in link.inertia))


def randomize_vehicle(vehicle: VehicleConfig, cfg: RandomizationConfig,
                      rng: np.random.Generator) -> VehicleConfig:
    """Return a perturbed copy of `vehicle`; every draw comes from `rng`, in a fixed order.

    Stroke springs and the four rotation stops are scaled by N(1, std) factors, the stroke rest
    positions are drawn absolutely from N(0, std), each link's mass and inertia share one
    N(1, std) factor, and each motor resistance is scaled by 1 + |N(0, std)| (only increases).
    """
    st, rot, mot = vehicle.stroke, vehicle.rotate, vehicle.motor
    k_spring = rng.normal(1.0, cfg.stroke_stiffness_std, 2)
    k_limit = rng.normal(1.0, cfg.rotate_limit_std, 4)
    mids = rng.normal(0.0, cfg.stroke_mid_std, 2)
    k_mass = np.maximum(rng.normal(1.0, cfg.mass_std, 5), _MIN_MASS_FACTOR)
    k_res = 1.0 + np.abs(rng.normal(0.0, cfg.resistance_std, 2))
    return replace(
        vehicle,
        stroke=replace(st, stiffness_left=float(st.stiffness_left * k_spring[0]),
                       stiffness_right=float(st.stiffness_right * k_spring[1]),
                       mid_left=float(mids[0]), mid_right=float(mids[1])),
        rotate=replace(rot, lower_left=float(rot.lower_left * k_limit[0]),
                       upper_left=float(rot.upper_left * k_limit[1]),
                       lower_right=float(rot.lower_right * k_limit[2]),
                       upper_right=float(rot.upper_right * k_limit[3])),
        torso=_scaled(vehicle.torso, k_mass[0]),
        leading_edge_left=_scaled(vehicle.leading_edge_left, k_mass[1]),
        leading_edge_right=_scaled(vehicle.leading_edge_right, k_mass[2]),
        wing_left=_scaled(vehicle.wing_left, k_mass[3]),
        wing_right=_scaled(vehicle.wing_right, k_mass[4]),
        motor=replace(mot, resistance_left=float(mot.resistance_left * k_res[0]),
                      resistance_right=float(mot.resistance_right * k_res[1])),
    )
