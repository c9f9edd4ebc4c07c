"""MJCF of a KUKA LBR iiwa 14 R820 holding a curvilinear probe, over a patient height field.

Written from the public kinematics (FACTS.md section 7): base to joint 2 0.36 m, joint 2
to 4 0.42 m, joint 4 to 6 0.40 m, joint 6 to flange 0.126 m; joint limits +-170, +-120,
+-170, +-120, +-170, +-120, +-175 deg; torque limits 320, 320, 176, 176, 110, 40, 40 N m.
Links are capsules with masses close to the published arm (about 30 kg in all) and the
inertia of a solid cylinder. In the zero posture the arm points straight up along the
base z axis; joint axes alternate z, y, z, -y, z, y, z.

Bodies and sites that :class:`envs.world.robot.RobotSim` relies on:

- site ``flange`` on link 7: the flange frame ``ee`` (z out of the flange).
- body ``probe``: holder and probe, child of link 7 at the flange, carrying the site
  ``ft`` (force and torque sensors ``ft_force`` / ``ft_torque``, the flange F/T sensor)
  and the site ``probe`` at the *calibrated* ``T_ee_probe``. The probe geoms sit at the
  *true* mounting ``T_ee_probe @ calibration_error``, so an injected calibration error
  moves the physical probe away from where the controller believes it is.
- body ``probe_tip``: the transducer face (a 40 mm radius cylinder across the elevation,
  drawn only) on the slide joint ``tissue`` along the probe axis, a spring-damper that
  lumps the skin's compliance; its contact geom ``probe_face`` is a 6 mm sphere
  touching the probe origin.
- geom ``back``: the height field of the back (or gel top), world frame.

Joint torques are ``motor`` actuators with ``ctrlrange`` at the torque limits.
"""

from __future__ import annotations

import numpy as np

#: Joint limits (rad) and torque limits (N m) of the LBR iiwa 14 R820.
JOINT_LIMITS_RAD = np.deg2rad([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])
TORQUE_LIMITS_NM = np.array([320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0])

# Joint origins along the straight-up arm (m from the base), chosen so that the
# published distances 0.36 / 0.42 / 0.40 / 0.126 m hold between joints 2, 4, 6, flange.
_JOINT_Z = (0.1575, 0.2025, 0.2045, 0.2155, 0.1845, 0.2155, 0.081)
_FLANGE_Z = 0.045
_AXES = ("0 0 1", "0 1 0", "0 0 1", "0 -1 0", "0 0 1", "0 1 0", "0 0 1")
_MASSES = (5.76, 6.35, 3.5, 3.5, 3.5, 1.8, 1.2)
_RADII = (0.07, 0.07, 0.065, 0.065, 0.06, 0.055, 0.045)

#: Radius of curvature (m) of the convex array, as on a 5C1-like probe.
PROBE_FACE_RADIUS_M = 0.040
PROBE_MASS_KG = 0.5
#: Mass of the sprung face (kg) and radius of its contact sphere (m).
TIP_MASS_KG = 0.2
CONTACT_RADIUS_M = 0.006


def tip_springref_m(tissue_stiffness_n_m: float) -> float:
    """Rest position (m) of the face's slide: its weight's deflection, probe down."""
    return -9.81 * TIP_MASS_KG / tissue_stiffness_n_m


#: Default calibration: the probe origin (centre of the face) 0.16 m along the flange z,
#: probe x opposite the flange x, so that a transverse probe over the table needs joint 7
#: near zero rather than at its +-175 deg limit.
DEFAULT_T_EE_PROBE = np.diag([-1.0, -1.0, 1.0, 1.0])
DEFAULT_T_EE_PROBE[2, 3] = 0.16


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return q


def _cylinder_inertia(mass: float, radius: float, length: float) -> np.ndarray:
    ixx = mass * (3 * radius**2 + length**2) / 12.0
    return np.array([ixx, ixx, 0.5 * mass * radius**2])


def _link_xml(i: int, inner: str) -> str:
    length = _JOINT_Z[i + 1] if i + 1 < len(_JOINT_Z) else _FLANGE_Z + 0.03
    r, m = _RADII[i], _MASSES[i]
    lo, hi = -JOINT_LIMITS_RAD[i], JOINT_LIMITS_RAD[i]
    return (
        f'<body name="link{i + 1}" pos="0 0 {_JOINT_Z[i]}">'
        f'<joint name="j{i + 1}" axis="{_AXES[i]}" range="{lo:.6f} {hi:.6f}" class="arm"/>'
        f'<inertial pos="0 0 {length / 2:.6f}" mass="{m}" '
        f'diaginertia="{_fmt(_cylinder_inertia(m, r, length))}"/>'
        f'<geom type="capsule" fromto="0 0 0 0 0 {length:.6f}" size="{r}" class="arm_vis" '
        f'rgba="{"1 0.55 0.1 1" if i % 2 == 0 else "0.85 0.85 0.85 1"}"/>'
        f"{inner}</body>"
    )


def _probe_xml(T_ee_probe: np.ndarray, T_ee_true: np.ndarray, tissue_stiffness_n_m: float,
               tissue_damping_ns_m: float) -> str:
    R = PROBE_FACE_RADIUS_M
    q_true, p_true = _quat_wxyz(T_ee_true[:3, :3]), T_ee_true[:3, 3]
    q_cal, p_cal = _quat_wxyz(T_ee_probe[:3, :3]), T_ee_probe[:3, 3]
    depth = float(T_ee_true[2, 3])  # flange-to-face distance, sets the holder length
    holder = max(depth - R - 0.09, 0.01)
    rc = CONTACT_RADIUS_M
    return (
        f'<body name="probe" pos="0 0 {_FLANGE_Z}">'
        f'<inertial pos="0 0 0.08" mass="{PROBE_MASS_KG}" diaginertia="0.0012 0.0012 0.0003"/>'
        '<site name="ft" size="0.01" rgba="0 0 1 0.3"/>'
        f'<site name="probe" pos="{_fmt(p_cal)}" quat="{_fmt(q_cal)}" size="0.004" '
        'rgba="1 0 0 1"/>'
        f'<frame pos="{_fmt(p_true)}" quat="{_fmt(q_true)}">'
        f'<geom type="box" size="0.026 0.013 0.045" pos="0 0 {-R - 0.045:.6f}" '
        'class="probe_vis" rgba="0.25 0.25 0.3 1"/>'
        f'<geom type="cylinder" size="0.035 {holder / 2:.6f}" '
        f'pos="0 0 {-R - 0.09 - holder / 2:.6f}" class="probe_vis" rgba="0.9 0.9 0.95 1"/>'
        # The skin's compliance, lumped into a spring behind the face: the compression
        # under load is then force / stiffness, whatever the arm's posture and however
        # many contact points the height field produces.
        '<body name="probe_tip">'
        f'<inertial pos="0 0 {-R / 2}" mass="{TIP_MASS_KG}" diaginertia="2e-5 2e-5 2e-5"/>'
        # Pre-loaded by the face's weight with the probe pointing down, so that the slide
        # reads force / stiffness.
        f'<joint name="tissue" type="slide" axis="0 0 1" stiffness="{tissue_stiffness_n_m}" '
        f'springref="{tip_springref_m(tissue_stiffness_n_m):.9g}" '
        f'damping="{tissue_damping_ns_m}"/>'
        f'<geom type="cylinder" size="{R} 0.011" pos="0 0 {-R}" euler="1.5707963 0 0" '
        'class="probe_vis" rgba="0.2 0.2 0.25 1"/>'
        # A small sphere makes the contact: MuJoCo's height-field collision costs grow
        # with the geom's footprint, and a sphere is its cheapest convex shape.
        f'<geom name="probe_face" type="sphere" size="{rc}" pos="0 0 {-rc}" '
        'class="probe_contact" rgba="0.9 0.2 0.2 0.5"/>'
        "</body></frame></body>"
    )


def iiwa_probe_xml(
    T_world_base: np.ndarray,
    T_ee_probe: np.ndarray,
    calibration_error: np.ndarray,
    hfield_shape: tuple[int, int],
    hfield_size: tuple[float, float, float, float],
    hfield_pos: np.ndarray,
    *,
    timestep_s: float = 0.002,
    tissue_stiffness_n_m: float = 1600.0,
    tissue_damping_ns_m: float = 10.0,
    contact_solref: tuple[float, float] = (0.005, 1.0),
    contact_solimp: tuple[float, float, float] = (0.99, 0.99, 0.001),
    friction: float = 0.05,
    table_extent_m: tuple[float, float] = (0.35, 1.0),
) -> str:
    """The scene MJCF: table, height field of the back, iiwa 14 on a pedestal, probe.

    Args:
        T_world_base: (4, 4) pose of the robot base in the world (metres).
        T_ee_probe: (4, 4) calibrated flange-to-probe transform (where the controller and
            the tracked poses believe the probe is).
        calibration_error: (4, 4) true mounting relative to the calibrated one; identity
            for a perfect calibration.
        hfield_shape: (nrow, ncol) of the height field (rows along world y).
        hfield_size: MuJoCo hfield size (half x, half y, max elevation, base depth), m.
        hfield_pos: (3,) world position of the height field centre at elevation 0.
        timestep_s: physics step (s); the controller runs once per step.
        tissue_stiffness_n_m, tissue_damping_ns_m: the skin's compliance under the probe,
            a spring-damper behind the face (1600 N/m: 5 N compresses 3.1 mm).
        contact_solref, contact_solimp: MuJoCo contact parameters of the face on the back;
            stiff, so that the compression comes from the spring.
        friction: sliding friction of the gel-coated probe on the skin.
        table_extent_m: half-width (x) and half-length (y) of the table top.

    Returns:
        The MJCF as a string; the height-field elevations are filled in afterwards
        through ``model.hfield_data``.
    """
    chain = _probe_xml(T_ee_probe, T_ee_probe @ calibration_error, tissue_stiffness_n_m,
                       tissue_damping_ns_m)
    chain = f'<site name="flange" pos="0 0 {_FLANGE_Z}" size="0.005"/>' + chain
    for i in reversed(range(7)):
        chain = _link_xml(i, chain)
    contact = (friction, contact_solref, contact_solimp)
    return (_head_xml(timestep_s, hfield_shape, hfield_size, contact)
            + _worldbody_xml(T_world_base, chain, hfield_pos, contact, table_extent_m)
            + _actuators_and_sensors_xml())


def _head_xml(timestep_s: float, hfield_shape: tuple[int, int],
              hfield_size: tuple[float, float, float, float], contact: tuple) -> str:
    """The scene's opening: compiler, physics step (s), visuals, assets (the height field
    asset, ``hfield_shape`` rows x columns, ``hfield_size`` in m) and the geom defaults,
    the probe face's with ``contact`` = (friction, solref, solimp)."""
    nrow, ncol = hfield_shape
    friction, contact_solref, contact_solimp = contact
    return f"""<mujoco model="iiwa14_probe">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep_s}" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual><global offwidth="1280" offheight="720"/><quality shadowsize="2048"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/></visual>
  <asset>
    <hfield name="back" nrow="{nrow}" ncol="{ncol}" size="{_fmt(hfield_size)}"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.3 0.32 0.35"
             rgb2="0.25 0.27 0.3" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
    <material name="skin" rgba="0.93 0.75 0.65 1" specular="0.2"/>
  </asset>
  <default>
    <default class="arm"><joint damping="0.5" armature="0.1"/></default>
    <default class="arm_vis"><geom contype="0" conaffinity="0" group="1"/></default>
    <default class="probe_vis"><geom contype="0" conaffinity="0" group="1"/></default>
    <default class="probe_contact">
      <geom contype="1" conaffinity="0" condim="3" friction="{friction} 0.005 0.0001"
            solref="{_fmt(contact_solref)}" solimp="{_fmt(contact_solimp)}" group="1"/>
    </default>
  </default>
"""


def _worldbody_xml(T_world_base: np.ndarray, chain: str, hfield_pos: np.ndarray,
                   contact: tuple, table_extent_m: tuple[float, float]) -> str:
    """Light, floor, table, the back's height field at ``hfield_pos`` (world m, with
    ``contact`` = (friction, solref, solimp)), and the pedestal with the arm ``chain`` on
    the base at ``T_world_base`` (m)."""
    friction, contact_solref, contact_solimp = contact
    q_base = _quat_wxyz(T_world_base[:3, :3])
    base_z = float(T_world_base[2, 3])
    return f"""  <worldbody>
    <light pos="0 -1 2.5" dir="0 0.4 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" material="floor"
          contype="0" conaffinity="0"/>
    <geom name="table" type="box" size="{table_extent_m[0]} {table_extent_m[1]} 0.375"
          pos="0 0 -0.375" rgba="0.5 0.55 0.6 1" contype="0" conaffinity="0"/>
    <geom name="back" type="hfield" hfield="back" pos="{_fmt(hfield_pos)}" material="skin"
          contype="0" conaffinity="1" condim="3" friction="{friction} 0.005 0.0001"
          solref="{_fmt(contact_solref)}" solimp="{_fmt(contact_solimp)}"/>
    <geom name="pedestal" type="cylinder" size="0.12 {(base_z + 0.75) / 2:.6f}"
          pos="{T_world_base[0, 3]:.6f} {T_world_base[1, 3]:.6f} {(base_z - 0.75) / 2:.6f}"
          rgba="0.3 0.3 0.3 1" contype="0" conaffinity="0"/>
    <body name="base" pos="{_fmt(T_world_base[:3, 3])}" quat="{_fmt(q_base)}">
      <geom type="cylinder" size="0.1 0.075" pos="0 0 0.075" rgba="0.2 0.2 0.2 1"
            contype="0" conaffinity="0"/>
      {chain}
    </body>
  </worldbody>
"""


def _actuators_and_sensors_xml() -> str:
    """The joint torque motors (``ctrlrange`` at the torque limits, N m), the flange F/T
    sensor, and the scene's closing tag."""
    return f"""  <actuator>
    {"".join(f'<motor name="m{i + 1}" joint="j{i + 1}" ctrlrange="{-t} {t}"/>'
             for i, t in enumerate(TORQUE_LIMITS_NM))}
  </actuator>
  <sensor>
    <force name="ft_force" site="ft"/>
    <torque name="ft_torque" site="ft"/>
  </sensor>
</mujoco>
"""
