"""Generate the MuJoCo model (MJCF text) of the robot from a `PlantConfig`.

Five links, as the authors' URDF: torso (free joint, or welded for identification) -> stroke
hinge -> leading edge -> rotation hinge -> wing, on each side. Every number comes from the config.
All geoms are massless (explicit inertials); contacts are the explicit pairs below, so the floor
touches the base plate, the torso box and the wings, and the wings can touch each other.
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

from flapping_flight.interfaces import WING_JOINTS
import mujoco

from .config import Link, PlantConfig, VehicleConfig

BODIES = ('torso', 'left_leading_edge', 'left_wing', 'right_leading_edge', 'right_wing')
WING_GEOMS = ('left_wing', 'right_wing')
BASE_GEOM = 'base'
TORSO_GEOM = 'torso_box'
FLOOR_GEOM = 'floor'


def _f(value: float) -> str:
    return repr(float(value))


def _v(values) -> str:
    return ' '.join(_f(x) for x in values)


def _inertial(link: Link) -> str:
    return (f'<inertial pos="{_v(link.com)}" mass="{_f(link.mass)}" '
            f'fullinertia="{_v(link.inertia)}"/>')


def _side(vehicle: VehicleConfig, left: bool, limit_attrs: str) -> str:
    s = 1.0 if left else -1.0
    name = 'left' if left else 'right'
    stroke_j, rotate_j = WING_JOINTS[0:2] if left else WING_JOINTS[2:4]
    st, rot, geo = vehicle.stroke, vehicle.rotate, vehicle.geometry
    stiffness = st.stiffness_left if left else st.stiffness_right
    mid = st.mid_left if left else st.mid_right
    lower, upper = (rot.lower_left, rot.upper_left) if left else (rot.lower_right, rot.upper_right)
    le = vehicle.leading_edge_left if left else vehicle.leading_edge_right
    wing = vehicle.wing_left if left else vehicle.wing_right
    span_lo, span_hi = geo.wing_span
    z_lo, z_hi = geo.wing_chord_z
    wing_pos = (0.0, s * 0.5 * (span_lo + span_hi), 0.5 * (z_lo + z_hi))
    wing_size = (geo.wing_thickness, 0.5 * (span_hi - span_lo), 0.5 * (z_hi - z_lo))
    hinge = (0.0, s * vehicle.hinge.shoulder_width, vehicle.hinge.stroke_plane_offset)
    return f"""
      <body name="{name}_leading_edge" pos="{_v(hinge)}">
        <joint name="{stroke_j}" type="hinge" axis="0 0 {_f(s)}"
               range="{_f(st.lower)} {_f(st.upper)}"
               stiffness="{_f(stiffness)}" springref="{_f(mid)}" damping="{_f(st.damping)}"
               frictionloss="{_f(st.friction + vehicle.motor.output_friction)}"
               armature="{_f(vehicle.motor.armature)}"
               {limit_attrs}/>
        {_inertial(le)}
        <body name="{name}_wing">
          <joint name="{rotate_j}" type="hinge" axis="0 1 0" range="{_f(lower)} {_f(upper)}"
                 damping="{_f(rot.damping)}" frictionloss="{_f(rot.friction)}" {limit_attrs}/>
          {_inertial(wing)}
          <geom name="{name}_wing" type="box" pos="{_v(wing_pos)}" size="{_v(wing_size)}"
                rgba="0.8 0.8 0.9 0.6"/>
        </body>
      </body>"""


def build_mjcf(cfg: PlantConfig, fixed_base: bool = False, base_height: float = 0.5) -> str:
    """Return the MJCF text of the robot.

    Parameters
    ----------
    cfg
        Plant configuration (vehicle geometry, joints, sim options).
    fixed_base
        Weld the torso to the world at `base_height` (system identification), with no gravity
        and no floor.
    base_height
        Torso origin height [m] when `fixed_base`.

    """
    v, sim = cfg.vehicle, cfg.sim
    geo = v.geometry
    limit_attrs = (f'limited="true" solreflimit="{_f(sim.limit_timeconst)} 1" '
                   f'solimplimit="{_v(sim.limit_impedance)}"')
    box_half = (geo.torso_box_half[0], geo.torso_box_half[1],
                0.5 * (geo.torso_box_z[1] - geo.torso_box_z[0]))
    box_pos = (0.0, 0.0, 0.5 * (geo.torso_box_z[0] + geo.torso_box_z[1]))
    base_size = (geo.base_half, geo.base_half, 0.5 * geo.base_thickness)
    gravity = 0.0 if fixed_base else sim.gravity
    root = '' if fixed_base else '<freejoint name="root"/>'
    torso_pos = (0.0, 0.0, base_height) if fixed_base else (0.0, 0.0, 1.0)
    floor = ''
    pairs = ''
    if sim.ground.enabled and not fixed_base:
        ground = sim.ground
        floor = (f'<geom name="{FLOOR_GEOM}" type="plane" size="10 10 0.1" '
                 f'pos="0 0 {_f(ground.height)}" rgba="0.3 0.35 0.3 1"/>')
        contact = (f'friction="{_f(ground.friction)} 0.005 0.0001" '
                   f'solref="{_f(ground.timeconst)} 1" condim="3"')
        pairs = '\n'.join(
            f'    <pair geom1="{FLOOR_GEOM}" geom2="{g}" {contact}/>'
            for g in (BASE_GEOM, TORSO_GEOM) + WING_GEOMS)
    pairs += f'\n    <pair geom1="{WING_GEOMS[0]}" geom2="{WING_GEOMS[1]}" condim="1"/>'
    return f"""<mujoco model={quoteattr(v.name)}>
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="{_f(sim.timestep)}" integrator="{sim.integrator}"
          gravity="0 0 {_f(-gravity)}"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    {floor}
    <body name="torso" pos="{_v(torso_pos)}">
      {root}
      {_inertial(v.torso)}
      <geom name="{TORSO_GEOM}" type="box" pos="{_v(box_pos)}" size="{_v(box_half)}"
            rgba="0.2 0.2 0.25 1"/>
      <geom name="{BASE_GEOM}" type="box" pos="0 0 {_f(geo.base_z)}" size="{_v(base_size)}"
            rgba="0.5 0.4 0.3 1"/>
      {_side(v, True, limit_attrs)}
      {_side(v, False, limit_attrs)}
    </body>
  </worldbody>
  <contact>
{pairs}
  </contact>
</mujoco>
"""


def build_model(cfg: PlantConfig, fixed_base: bool = False,
                base_height: float = 0.5) -> mujoco.MjModel:
    """Compile the MJCF of `build_mjcf` into an MjModel."""
    return mujoco.MjModel.from_xml_string(build_mjcf(cfg, fixed_base, base_height))
