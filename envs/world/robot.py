"""MuJoCo iiwa 14 with a force-controlled curvilinear probe sweeping over the back.

World frame (DESIGN.md): patient prone on a table whose top is z = 0, x to the patient's
right, y cranial, z up (posterior), right-handed. The robot base stands on a pedestal
beside the table, on the patient's left: ``T_world_base`` is a pure translation to
(-0.6, 0, 0) m by default (the base is level with the table top), so the whole lumbar
region (y within +-0.15 m of L3, x within +-0.08 m, skin at z 0.15 to 0.25 m) is
reachable with the probe pointing down, transverse or sagittal; with the skin tilted
20 deg about y, only the near corner (x = -0.08 m, z <= 0.2 m, skin facing the robot)
is out of reach.

Probe frame: origin at the centre of the transducer face, z along the beam into the
tissue, x along the curved array, y the elevation. Orientation keywords of a segment:
``"transverse"`` puts the array across the body (probe x along world +x, the image
plane transverse), ``"sagittal"`` along it (probe x along world +y). Probe z is always
the inward skin normal (smoothed over about the face width).

Tracked poses follow the paper's chain,
``T_world_image = T_world_base @ T_base_ee(q) @ T_ee_probe @ T_probe_image``, with
``T_base_ee`` from the joint angles, the *calibrated* ``T_ee_probe`` (the physical
probe may sit elsewhere, see ``calibration_error``) and optional tracking noise.

A waypoint or pose out of the arm's reach raises :class:`UnreachableError`, a
``ValueError``; bad arguments raise a plain ``ValueError``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np
from scipy.spatial import cKDTree

from envs.core.checks import check_range
from envs.core.geometry import rotvec_to_matrix
from envs.world import control_kernel
from envs.world.heightmap import HeightMap
from envs.world.iiwa import (
    DEFAULT_T_EE_PROBE,
    JOINT_LIMITS_RAD,
    PROBE_MASS_KG,
    TIP_MASS_KG,
    TORQUE_LIMITS_NM,
    iiwa_probe_xml,
    tip_springref_m,
)
from envs.world.opspace import (
    ImpedanceGains,
    axis_damping,
    stiffness_matrices,
    task_inertia,
)
from envs.world.us_probe import CurvilinearProbe

ORIENTATIONS = {"transverse": 0.0, "sagittal": 0.5 * np.pi}  # yaw of probe x about world z
DEFAULT_T_WORLD_BASE = np.eye(4)
DEFAULT_T_WORLD_BASE[0, 3] = -0.6
#: Elbow-up posture reaching over the table with the flange pointing down (rad).
NOMINAL_POSTURE_RAD = np.array([0.0, 0.7, 0.0, -1.3, 0.0, 1.1, 0.0])
_NJ = 7  # arm joints; qpos[7] is the skin-compliance slide of the probe face


class UnreachableError(ValueError):
    """A waypoint or pose the arm cannot reach.

    A subclass of :class:`ValueError`, so that older callers that catch ``ValueError``
    keep working; bad arguments (wrong types or shapes, NaN, out-of-range settings) and
    waypoints off the back surface raise a plain ``ValueError``.
    """


@dataclass(frozen=True)
class Trajectory:
    """Waypoints on the back joined by straight segments.

    Attributes:
        points_m: (K, 3) world points, K >= 2. Only x, y matter: each point and each
            segment between two points is projected straight down onto the skin.
        orientations: K - 1 probe orientations, ``"transverse"`` or ``"sagittal"``,
            one per segment.
        protocol: name of the protocol that made it (``"linear"``, ``"u_shape"``, ...).
    """

    points_m: np.ndarray
    orientations: tuple[str, ...]
    protocol: str = "custom"

    def __post_init__(self) -> None:
        pts = np.array(self.points_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
            raise ValueError(f"points_m must be (K>=2, 3), got shape {pts.shape}")
        bad = ~np.isfinite(pts).all(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(f"waypoint {k} is not finite: {pts[k].tolist()}")
        seg = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
        if (seg < 1e-4).any():
            k = int(np.flatnonzero(seg < 1e-4)[0])
            raise ValueError(f"segment {k} has (near) zero length across the skin: {seg[k]} m")
        ori = tuple(self.orientations)
        if len(ori) != pts.shape[0] - 1:
            raise ValueError(f"need {pts.shape[0] - 1} orientations, got {len(ori)}")
        for o in ori:
            if o not in ORIENTATIONS:
                raise ValueError(f"orientation must be one of {sorted(ORIENTATIONS)}, got {o!r}")
        pts.setflags(write=False)
        object.__setattr__(self, "points_m", pts)
        object.__setattr__(self, "orientations", ori)

    @property
    def n_segments(self) -> int:
        return len(self.orientations)

    @property
    def segment_vectors_m(self) -> np.ndarray:
        """(K-1, 2) x-y displacement (m) of each segment."""
        return np.diff(self.points_m[:, :2], axis=0)

    @property
    def length_m(self) -> float:
        """Total x-y length (m)."""
        return float(np.linalg.norm(self.segment_vectors_m, axis=1).sum())


@dataclass
class Sweep:
    """A recorded sweep: per-frame tracked poses and forces, and its quality figures.

    Per-frame arrays (N frames at ``frame_rate_hz`` during the motion along the path):
        T_world_probe, T_world_image, T_base_ee: (N, 4, 4) tracked poses (m).
        forces: (N,) contact force along the probe axis (N, positive pushing in).
        times_s: (N,) time since the start of the motion along the path.
        in_contact: (N,) bool, axial force above the contact threshold.
        segment: (N,) index of the trajectory segment the commanded point is on.
        qpos: (N, 7) joint angles (rad).
    Figures (after the first contact, over every control step unless said otherwise):
        stopped_reason: None (completed), ``"force_limit"`` or ``"contact_lost"``.
        force_mean_n (over frames), force_max_n, force_min_n (frames in contact).
        path_error_rms_m, path_error_max_m: distance across the skin (normal component
            removed) from the probe origin to the planned path, over frames.
        orientation_error_rms_rad, orientation_error_max_rad: probe vs commanded frame.
        max_torque_ratio: largest |commanded torque| / limit (<= 1 means not saturated).
        min_joint_margin_rad: smallest distance of any joint to its limit, over frames.
        sim_time_s, wall_time_s, control_hz: simulated time, wall time of the whole call.
    """

    T_world_probe: np.ndarray
    T_world_image: np.ndarray
    T_base_ee: np.ndarray
    forces: np.ndarray
    times_s: np.ndarray
    in_contact: np.ndarray
    segment: np.ndarray
    qpos: np.ndarray
    stopped_reason: str | None
    force_mean_n: float
    force_max_n: float
    force_min_n: float
    path_error_rms_m: float
    path_error_max_m: float
    orientation_error_rms_rad: float
    orientation_error_max_rad: float
    max_torque_ratio: float
    min_joint_margin_rad: float
    sim_time_s: float
    wall_time_s: float
    control_hz: float
    info: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.forces.shape[0])


def _check_transform(T, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"{name} must be a finite (4, 4) transform, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation is not a proper rotation matrix")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return T


def _check_affine(T, name: str) -> np.ndarray:
    """A finite (4, 4) affine map (it may scale: image pixels -> probe metres)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name} must be a finite (4, 4) affine transform with last row "
                         f"[0, 0, 0, 1], got {T.tolist() if T.size == 16 else T.shape}")
    return T


def _frames(normals: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 3, 3) probe frames: z = -normal, x = the yaw direction in the tangent plane."""
    z = -normals
    hint = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=-1)
    x = hint - np.sum(hint * z, axis=-1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def _default_T_probe_image() -> np.ndarray:
    return np.asarray(CurvilinearProbe().T_probe_image, dtype=np.float64)


class RobotSim:
    """A KUKA LBR iiwa 14 holding a curvilinear probe over a phantom, in MuJoCo.

    The back surface (``phantom.back_surface``) is ray-cast into a height map
    (:class:`envs.world.heightmap.HeightMap`) that is both the MuJoCo ``hfield`` the probe
    collides with (MuJoCo collides mesh geoms as their convex hulls) and the planner's
    skin model. The skin's compliance is a spring-damper behind the probe face (MuJoCo's
    own soft contacts scale with the effective mass and the number of contact points,
    so they cannot give a set compression): 5 N compresses 3.1 mm at the default
    1600 N/m. The controller (:mod:`envs.world.opspace`) runs once per physics step at
    ``control_hz``; the F/T sensor at the flange, gravity-compensated for the probe and
    low-pass filtered, gives the measured force.

    Path and orientation errors in a :class:`Sweep` are those of the calibrated probe
    frame (what the controller steers and the tracking reports); with a calibration
    error the physical probe is off by that error.

    Args:
        phantom: an :class:`envs.world.phantom.Phantom` with a ``back_surface`` mesh.
        T_world_base: (4, 4) robot base in the world (default ``DEFAULT_T_WORLD_BASE``).
        T_ee_probe: (4, 4) calibrated flange-to-probe transform (default: 0.16 m along
            the flange axis, probe x opposite the flange x).
        calibration_error: (4, 4) true probe mounting relative to ``T_ee_probe``
            (identity: perfect calibration). The controller and the tracked poses use
            ``T_ee_probe``; the physical probe sits at ``T_ee_probe @ calibration_error``.
        T_probe_image: (4, 4) image-to-probe affine map (pixels to metres); default
            ``envs.world.ultrasound.CurvilinearProbe().T_probe_image``.
        gains: :class:`envs.world.opspace.ImpedanceGains`.
        control_hz: control and physics rate (Hz), >= 500.
        hfield_spacing_m: height-field grid step (m).
        tissue_stiffness_n_m, tissue_damping_ns_m: compliance of the skin under the
            probe (a spring-damper behind the face, see :mod:`envs.world.iiwa`).
        contact_solref, contact_solimp: MuJoCo contact parameters of face and skin.
        friction: probe-skin sliding friction (gel).
        force_filter_hz: cut-off of the first-order low-pass on the F/T signal (Hz).
    """

    def __init__(self, phantom, *, T_world_base=None, T_ee_probe=None, calibration_error=None,
                 T_probe_image=None, gains: ImpedanceGains | None = None,
                 control_hz: float = 500.0, hfield_spacing_m: float = 0.003,
                 tissue_stiffness_n_m: float = 1600.0, tissue_damping_ns_m: float = 10.0,
                 contact_solref: tuple[float, float] = (0.005, 1.0),
                 contact_solimp: tuple[float, float, float] = (0.99, 0.99, 0.001),
                 friction: float = 0.05, force_filter_hz: float = 30.0) -> None:
        surface = getattr(phantom, "back_surface", None)
        if surface is None:
            raise ValueError("phantom.back_surface is None: the robot needs the skin surface")
        if not (np.isfinite(control_hz) and control_hz >= 500.0):
            raise ValueError(f"control_hz must be >= 500, got {control_hz}")
        if not (np.isfinite(friction) and friction >= 0):
            raise ValueError(f"friction must be >= 0, got {friction}")
        for name, val in (("tissue_stiffness_n_m", tissue_stiffness_n_m),
                          ("tissue_damping_ns_m", tissue_damping_ns_m)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be positive, got {val}")
        self._tissue = (float(tissue_stiffness_n_m), float(tissue_damping_ns_m))
        self.phantom = phantom
        self.T_world_base = _check_transform(
            DEFAULT_T_WORLD_BASE if T_world_base is None else T_world_base, "T_world_base")
        self.T_ee_probe = _check_transform(
            DEFAULT_T_EE_PROBE if T_ee_probe is None else T_ee_probe, "T_ee_probe")
        self.calibration_error = _check_transform(
            np.eye(4) if calibration_error is None else calibration_error, "calibration_error")
        self.T_probe_image = _check_affine(
            _default_T_probe_image() if T_probe_image is None else T_probe_image,
            "T_probe_image")
        self.gains = gains or ImpedanceGains()
        self.control_hz = float(control_hz)
        if not (np.isfinite(force_filter_hz) and 0 < force_filter_hz < control_hz / 2):
            raise ValueError(f"force_filter_hz must be in (0, control_hz/2), got {force_filter_hz}")
        self.force_filter_hz = float(force_filter_hz)
        self.heightmap = HeightMap.from_mesh(surface, spacing_m=hfield_spacing_m,
                                             margin_m=2 * hfield_spacing_m)
        self.model, self.data = self._build(contact_solref, contact_solimp, friction)
        self._ik_data = mujoco.MjData(self.model)
        self._probe_site = self.model.site("probe").id
        self._flange_site = self.model.site("flange").id
        self._ft_site = self.model.site("ft").id
        self._T_base_world = np.linalg.inv(self.T_world_base)
        # Controller state after the last sweep that ended in steady contact (see
        # ``follow(continue_contact=True)``); None when the robot must start afresh.
        self._carry: _LoopState | None = None
        #: Run the compiled control loop where it is available (see :meth:`_loop`).
        self.compiled = True

    def fork(self, state: dict | None = None) -> RobotSim:
        """A robot of its own over the same scene: it shares this one's MuJoCo model,
        height map and settings (read-only in a sweep) and has its own simulation state,
        so that several envs can sweep one patient at once. Built in microseconds.

        ``state`` (from :meth:`sim_state` of a robot over the same scene, e.g. unpickled)
        is the simulation state the fork starts from; default a fresh one."""
        twin = copy.copy(self)
        if state is None:
            twin.data, twin._ik_data = mujoco.MjData(self.model), mujoco.MjData(self.model)
            twin._carry = None
        else:
            twin.data, twin._ik_data, twin._carry = (state["data"], state["ik_data"],
                                                     state["carry"])
        return twin

    def sim_state(self) -> dict:
        """What :meth:`fork` does not share: the MuJoCo data, the IK scratch data and the
        controller's carry between segments (picklable, under a megabyte)."""
        return {"data": self.data, "ik_data": self._ik_data, "carry": self._carry}

    @property
    def tissue_stiffness_n_m(self) -> float:
        """Stiffness (N/m) of the skin under the probe: compression = force / stiffness."""
        return self._tissue[0]

    # ------------------------------------------------------------------ model
    def _build(self, solref, solimp, friction) -> tuple[mujoco.MjModel, mujoco.MjData]:
        hm = self.heightmap
        h = np.where(hm.on_body, hm.heights_m, 0.0)
        zmin = min(0.0, float(h.min()))
        zrange = max(float(h.max()) - zmin, 1e-3)
        lo, hi = hm.bounds_xy
        size = (0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]), zrange, 0.02)
        pos = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), zmin])
        xml = iiwa_probe_xml(self.T_world_base, self.T_ee_probe, self.calibration_error,
                             hm.shape, size, pos, timestep_s=1.0 / self.control_hz,
                             tissue_stiffness_n_m=self._tissue[0],
                             tissue_damping_ns_m=self._tissue[1], contact_solref=solref,
                             contact_solimp=solimp, friction=friction)
        model = mujoco.MjModel.from_xml_string(xml)
        self.model_xml = xml  # the MJCF of the model (views add their geoms to it)
        # Row 0 of an hfield is at -y and column 0 at -x, as in the height map.
        model.hfield_data[:] = ((h - zmin) / zrange).ravel()
        return model, mujoco.MjData(model)

    # ------------------------------------------------------------- kinematics
    def forward_kinematics(self, qpos: np.ndarray) -> np.ndarray:
        """(N, 7) joint angles -> (N, 4, 4) ``T_base_ee`` (flange in the base frame)."""
        qpos = np.atleast_2d(np.asarray(qpos, dtype=np.float64))
        out = np.empty((qpos.shape[0], 4, 4))
        d = self._ik_data
        for i, q in enumerate(qpos):
            d.qpos[:_NJ] = q
            mujoco.mj_kinematics(self.model, d)
            out[i] = np.eye(4)
            out[i, :3, :3] = d.site_xmat[self._flange_site].reshape(3, 3)
            out[i, :3, 3] = d.site_xpos[self._flange_site]
        return self._T_base_world @ out

    def inverse_kinematics(self, T_world_probe: np.ndarray, q_init: np.ndarray | None = None,
                           max_iters: int = 200) -> np.ndarray | None:
        """Joint angles (7,) placing the calibrated probe frame at ``T_world_probe``.

        Damped least squares within the joint limits (with a 5 deg margin), from
        ``q_init`` (default the nominal posture). Returns None when it does not reach
        1 mm / 0.5 deg, i.e. the pose is out of reach.
        """
        T = _check_transform(T_world_probe, "T_world_probe")
        m, d = self.model, self._ik_data
        lim = JOINT_LIMITS_RAD - np.deg2rad(5.0)
        q = np.array(NOMINAL_POSTURE_RAD if q_init is None else q_init, dtype=np.float64)
        jac = np.zeros((6, m.nv))
        ja = jac[:, :_NJ]
        for _ in range(max_iters):
            d.qpos[:_NJ] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            R = d.site_xmat[self._probe_site].reshape(3, 3)
            e = np.concatenate([T[:3, 3] - d.site_xpos[self._probe_site],
                                _rotation_log(T[:3, :3] @ R.T)])
            if np.linalg.norm(e[:3]) < 1e-3 and np.linalg.norm(e[3:]) < np.deg2rad(0.5):
                return q
            mujoco.mj_jacSite(m, d, jac[:3], jac[3:], self._probe_site)
            dq = ja.T @ np.linalg.solve(ja @ ja.T + 1e-4 * np.eye(6), e)
            null = np.eye(_NJ) - np.linalg.pinv(ja) @ ja
            dq += 0.1 * null @ (NOMINAL_POSTURE_RAD - q)
            step = np.linalg.norm(dq)
            if step > 0.2:
                dq *= 0.2 / step
            q = np.clip(q + dq, -lim, lim)
        return None

    # --------------------------------------------------------------- planning
    def _plan(self, traj: Trajectory, speed: float, accel: float, yaw_rate: float) -> _Plan:
        """Per-control-step references along the skin-projected path.

        Each segment runs a rest-to-rest trapezoidal profile (``speed`` m/s, ``accel``
        m/s^2) along the skin; where the orientation changes between segments the probe
        first turns in place at the corner at ``yaw_rate`` rad/s.

        Raises:
            ValueError: a waypoint, or a segment between two, off the back surface.
        """
        dt = 1.0 / self.control_hz
        hm = self.heightmap
        pts = traj.points_m
        on = hm.contains(pts[:, :2])
        if not on.all():
            k = int(np.flatnonzero(~on)[0])
            lo, hi = hm.bounds_xy
            raise ValueError(f"waypoint {k} at x={pts[k, 0]:.4f}, y={pts[k, 1]:.4f} m is off "
                             f"the back surface (covered: x {lo[0]:.3f}..{hi[0]:.3f}, "
                             f"y {lo[1]:.3f}..{hi[1]:.3f} m)")
        p_chunks, yaw_chunks, seg_chunks, dense = [], [], [], []
        for k in range(traj.n_segments):
            a, b = traj.points_m[k, :2], traj.points_m[k + 1, :2]
            n_s = max(int(np.ceil(np.linalg.norm(b - a) / 2e-4)), 2) + 1
            u = np.linspace(0.0, 1.0, n_s)
            xy = a + u[:, None] * (b - a)
            if not hm.contains(xy).all():
                bad = xy[~hm.contains(xy)][0]
                raise ValueError(f"segment {k} leaves the body at x={bad[0]:.4f}, "
                                 f"y={bad[1]:.4f} m (off the back surface)")
            pts = hm.project(np.column_stack([xy, np.zeros(n_s)]))
            dense.append(pts)
            s_cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0),
                                                                    axis=1))])
            yaw = ORIENTATIONS[traj.orientations[k]]
            if k > 0 and traj.orientations[k] != traj.orientations[k - 1]:
                # Turn the probe in place at the corner before moving on.
                yaw0 = ORIENTATIONS[traj.orientations[k - 1]]
                n_turn = int(np.ceil(abs(yaw - yaw0) / yaw_rate / dt))
                p_chunks.append(np.repeat(pts[:1], n_turn, axis=0))
                yaw_chunks.append(np.linspace(yaw0, yaw, n_turn))
                seg_chunks.append(np.full(n_turn, k))
            s = _trapezoid(s_cum[-1], speed, accel, dt)
            uu = np.interp(s, s_cum, u)
            xy_t = a + uu[:, None] * (b - a)
            p_chunks.append(hm.project(np.column_stack([xy_t, np.zeros(len(s))])))
            yaw_chunks.append(np.full(len(s), yaw))
            seg_chunks.append(np.full(len(s), k))
        p = np.concatenate(p_chunks)
        dense_pts = np.concatenate(dense)
        return _Plan(p_ref_m=p, R_ref=_frames(hm.normal(p[:, :2]), np.concatenate(yaw_chunks)),
                     v_ref_m_s=np.gradient(p, dt, axis=0), segment=np.concatenate(seg_chunks),
                     path_m=dense_pts, path_normals=hm.normal(dense_pts[:, :2]))

    def _tilt_plan(self, p0: np.ndarray, R0: np.ndarray, tilt_rad: float,
                   rate_rad_s: float) -> _Plan:
        """References of a fan about probe x from the reference ``p0`` (m), ``R0``.

        The angle follows ``tilt_rad * (1 - cos(2 pi t / T)) / 2`` with ``T`` set so
        that the fastest rate is ``rate_rad_s`` (rad/s); the path is the point ``p0``.
        """
        dt = 1.0 / self.control_hz
        period = np.pi * abs(tilt_rad) / rate_rad_s
        t = np.arange(int(np.ceil(period / dt)) + 1) * dt
        angle = 0.5 * tilt_rad * (1.0 - np.cos(2.0 * np.pi * np.minimum(t / period, 1.0)))
        R_d = R0 @ rotvec_to_matrix(angle[:, None] * np.array([1.0, 0.0, 0.0]))
        # The probe sits a steady distance ``a`` along its axis from the reference (the
        # force loop's push less the impedance's give): swing the reference against the
        # tilt so that the probe pivots where it stands instead of sliding on the skin.
        p_now = self.data.site_xpos[self._probe_site].copy()
        a = float((p_now - p0) @ R0[:, 2])
        p_ref = p_now - a * R_d[:, :, 2]
        return _Plan(p_ref_m=p_ref, R_ref=R_d, v_ref_m_s=np.zeros_like(p_ref),
                     segment=np.zeros(len(t), dtype=np.int64), path_m=p0[None],
                     path_normals=-R0[None, :, 2])

    def _check_reachable(self, p: np.ndarray, R: np.ndarray, seg: np.ndarray) -> np.ndarray:
        """IK along the path (every ~2 cm and at each segment end); the start posture.

        Args:
            p: (N, 3) world probe positions (m); R: (N, 3, 3) world probe frames;
            seg: (N,) segment of each.

        Returns:
            (7,) joint angles (rad) at the first pose checked.

        Raises:
            UnreachableError: a pose out of the arm's reach.
        """
        idx = np.unique(np.concatenate([
            np.linspace(0, len(p) - 1, max(2, int(np.ceil(_path_len(p) / 0.02)) + 1)).astype(int),
            np.flatnonzero(np.diff(seg)), np.flatnonzero(np.diff(seg)) + 1]))
        q_start, q = None, None
        for i in idx:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R[i], p[i]
            q = self.inverse_kinematics(T, q)
            if q is None:
                raise UnreachableError(
                    f"waypoint on segment {int(seg[i])} at {np.round(p[i], 4).tolist()} m is "
                    f"out of the robot's reach (T_world_base at "
                    f"{self.T_world_base[:3, 3].tolist()})")
            if q_start is None:
                q_start = q
        return q_start

    # ------------------------------------------------------------------ sweep
    def follow(self, trajectory: Trajectory, speed_m_s: float = 0.01,
               frame_rate_hz: float = 20.0, *, force_n: float = 5.0,
               force_limit_n: float = 15.0, contact_threshold_n: float = 1.0,
               lost_contact_s: float = 0.3, accel_m_s2: float = 0.05,
               yaw_rate_rad_s: float = 0.6, settle_timeout_s: float = 4.0,
               tracking_noise_m: float = 0.0, tracking_noise_rad: float = 0.0,
               rng: np.random.Generator | int | None = None,
               continue_contact: bool = False) -> Sweep:
        """Make contact at the first waypoint, then sweep the path under force control.

        With ``continue_contact``, a sweep that starts where the previous one ended in
        steady contact (probe within :data:`CONTINUE_MAX_OFFSET_M` of the first waypoint
        and within :data:`CONTINUE_MAX_ANGLE_RAD` of its orientation) goes on from the
        robot's current state, force loop included, as a robot that never lifts the
        probe between segments; otherwise (and by default) the robot starts at rest
        1 cm above the first waypoint and makes contact first.

        Args:
            trajectory: :class:`Trajectory` (x, y of each waypoint are used).
            speed_m_s: probe speed along the skin (m/s), in (0, 0.1].
            frame_rate_hz: rate of the recorded frames (Hz), in (0, control_hz].
            force_n: target contact force along the probe axis (N).
            force_limit_n: stop when the contact-force magnitude exceeds it (N).
            contact_threshold_n: axial force above which the probe counts as in contact.
            lost_contact_s: stop after this long (s) out of contact once in contact.
            accel_m_s2: acceleration at the start and end of each segment (m/s^2).
            yaw_rate_rad_s: turning rate where the orientation changes between segments.
            settle_timeout_s: longest time allowed to reach the force before moving.
            tracking_noise_m, tracking_noise_rad: std of the noise on each tracked pose.
            rng: generator or seed of the tracking noise.
            continue_contact: go on from the previous sweep's contact when it fits.

        Raises:
            UnreachableError: a waypoint, or the approach pose above the first, out of
                the arm's reach.
            ValueError: bad arguments, waypoints off the back surface.
        """
        t_wall = time.perf_counter()
        if not isinstance(trajectory, Trajectory):
            raise ValueError(f"trajectory must be a Trajectory, got {type(trajectory).__name__}")
        for check in (("speed_m_s", speed_m_s, 0.0, 0.1),
                      ("frame_rate_hz", frame_rate_hz, 0.0, self.control_hz),
                      ("force_n", force_n, 0.0, 30.0), ("accel_m_s2", accel_m_s2, 0.0, 10.0),
                      ("yaw_rate_rad_s", yaw_rate_rad_s, 0.0, 10.0)):
            check_range(*check)
        if not (np.isfinite(force_limit_n) and force_limit_n > force_n):
            raise ValueError(f"force_limit_n ({force_limit_n}) must exceed force_n ({force_n})")
        if not (0 < contact_threshold_n < force_n):
            raise ValueError(f"contact_threshold_n must be in (0, force_n), "
                             f"got {contact_threshold_n}")
        if not (np.isfinite(tracking_noise_m) and np.isfinite(tracking_noise_rad)
                and tracking_noise_m >= 0 and tracking_noise_rad >= 0):
            raise ValueError("tracking noise std must be >= 0, got "
                             f"{tracking_noise_m} m, {tracking_noise_rad} rad")
        plan = self._plan(trajectory, speed_m_s, accel_m_s2, yaw_rate_rad_s)
        q_start = self._check_reachable(plan.p_ref_m, plan.R_ref, plan.segment)
        contact_settings = dict(force_n=force_n, force_limit_n=force_limit_n,
                                threshold_n=contact_threshold_n,
                                lost_steps=max(1, int(lost_contact_s * self.control_hz)))
        tracking = _Tracking(frame_rate_hz, tracking_noise_m, tracking_noise_rad, rng, t_wall)
        carry, self._carry = (self._carry if continue_contact else None), None
        if carry is not None and self._continues_into(plan):
            st = replace(carry, **contact_settings, f_max=0.0, torque_ratio=0.0, steps=0,
                         reason=None)
        else:
            st = self._approach(plan, q_start, settle_timeout_s, contact_settings)
        return self._sweep(plan, st, tracking)

    def _continues_into(self, plan: _Plan) -> bool:
        """Whether the probe is where ``plan`` starts: within :data:`CONTINUE_MAX_OFFSET_M`
        of its first point across the skin (world x-y) and within
        :data:`CONTINUE_MAX_ANGLE_RAD` of its first frame."""
        sid = self._probe_site
        R_now = self.data.site_xmat[sid].reshape(3, 3)
        turn = float(np.linalg.norm(_rotation_log(R_now.T @ plan.R_ref[0])))
        off = float(np.linalg.norm(self.data.site_xpos[sid][:2] - plan.p_ref_m[0][:2]))
        return not (turn > CONTINUE_MAX_ANGLE_RAD or off > CONTINUE_MAX_OFFSET_M)

    def _approach(self, plan: _Plan, q_start: np.ndarray, settle_timeout_s: float,
                  contact_settings: dict) -> _LoopState:
        """Start at rest 1 cm above the plan's first point and settle into contact.

        Args:
            plan: the sweep's references; its first is held while settling.
            q_start: (7,) joint angles (rad) at the first point, the IK's start.
            settle_timeout_s: longest time (s) allowed to reach a steady force.
            contact_settings: ``force_n``, ``force_limit_n``, ``threshold_n`` (N) and
                ``lost_steps`` of the :class:`_LoopState`.

        Returns:
            The loop state after settling; its ``reason`` is ``"contact_lost"`` when no
            steady contact was reached in time, or the fault that stopped the settling.

        Raises:
            UnreachableError: the start pose above the first point is out of reach.
        """
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = plan.R_ref[0], plan.p_ref_m[0] - 0.01 * plan.R_ref[0][:, 2]
        q0 = self.inverse_kinematics(T0, q_start)
        if q0 is None:
            raise UnreachableError(f"the approach pose above "
                                   f"{np.round(plan.p_ref_m[0], 4).tolist()} m is out of reach")
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[:_NJ] = q0
        mujoco.mj_kinematics(m, d)
        # The sprung face starts where its weight balances the spring (no transient).
        tip_axis_z = d.xmat[m.body("probe_tip").id].reshape(3, 3)[2, 2]
        d.qpos[_NJ] = (tip_springref_m(self._tissue[0])
                       - 9.81 * TIP_MASS_KG * tip_axis_z / self._tissue[0])
        mujoco.mj_forward(m, d)
        st = _LoopState(depth=-0.01, q_posture=q0.copy(), **contact_settings)
        self._loop(plan.held_at_start(int(settle_timeout_s * self.control_hz)), st,
                   settle=True)
        if st.reason is None and not st.settled:
            st.reason = "contact_lost"  # never reached a steady contact before moving
        return st

    def tilt_sweep(self, tilt_rad: float, frame_rate_hz: float = 20.0, *,
                   rate_rad_s: float = 0.6, tracking_noise_m: float = 0.0,
                   tracking_noise_rad: float = 0.0,
                   rng: np.random.Generator | int | None = None) -> Sweep:
        """Tilt the probe in place about its array axis (probe x) by ``tilt_rad`` and back.

        The sonographer's fan: the probe stays where the last sweep left it, in contact
        under force control, and rocks about the transducer's array axis so that the
        image plane sweeps the tissue beyond the probe's position, at no distance
        across the skin. With the probe transverse, a positive tilt points the beam
        cranially (world +y); sagittal, towards the patient's left (world -x). The
        angle follows ``tilt_rad * (1 - cos(2 pi t / T)) / 2`` (at rest at both ends),
        with ``T`` set so that the fastest rate is ``rate_rad_s``.

        It continues the previous :meth:`follow` (which must have ended in steady
        contact) and leaves the robot where it can go on with
        ``follow(continue_contact=True)``.

        Args:
            tilt_rad: largest tilt (rad), 0 < ``|tilt_rad|`` <= :data:`MAX_TILT_RAD`.
            frame_rate_hz: rate of the recorded frames (Hz), in (0, control_hz].
            rate_rad_s: fastest angular rate (rad/s), in (0, 5].
            tracking_noise_m, tracking_noise_rad, rng: as in :meth:`follow`.

        Raises:
            UnreachableError: the tilted pose out of the arm's reach.
            ValueError: bad arguments, or no steady contact to continue from.
        """
        t_wall = time.perf_counter()
        for check in (("abs(tilt_rad)", abs(tilt_rad), 0.0, MAX_TILT_RAD),
                      ("frame_rate_hz", frame_rate_hz, 0.0, self.control_hz),
                      ("rate_rad_s", rate_rad_s, 0.0, 5.0)):
            check_range(*check)
        if self._carry is None:
            raise ValueError("tilt_sweep needs the probe in steady contact: call follow() "
                             "first (it must end without a fault)")
        st, self._carry = self._carry, None
        plan = self._tilt_plan(st.p_ref_last, st.R_ref_last, tilt_rad, rate_rad_s)
        ends = [0, len(plan.p_ref_m) // 2]  # at rest and at the largest tilt
        self._check_reachable(plan.p_ref_m[ends], plan.R_ref[ends], plan.segment[:2])
        st = replace(st, f_max=0.0, torque_ratio=0.0, steps=0, reason=None)
        return self._sweep(plan, st, _Tracking(frame_rate_hz, tracking_noise_m,
                                               tracking_noise_rad, rng, t_wall))

    def _sweep(self, plan: _Plan, st: _LoopState, tracking: _Tracking) -> Sweep:
        """The motion along ``plan`` from a settled contact ``st`` (none when ``st``
        already holds a fault), and its :class:`Sweep`."""
        steps_per_frame = max(1, int(round(self.control_hz / tracking.frame_rate_hz)))
        frames = _Frames.allocate(len(plan.p_ref_m), steps_per_frame)
        if st.reason is None:
            self._loop(plan, st, frames=frames)
            if st.reason is None:
                st.p_ref_last, st.R_ref_last = plan.p_ref_m[-1].copy(), plan.R_ref[-1].copy()
                self._carry = st
        return self._finish(plan, st, frames, tracking)

    # ----------------------------------------------------------- control loop
    def _loop(self, plan: _Plan, st: _LoopState, settle: bool = False,
              frames: _Frames | None = None) -> None:
        """Run the controller over the plan's references, one physics step each.

        With ``settle``, hold the first reference until the axial force has stayed
        within 0.3 N of the target for 0.2 s (``st.settled``); otherwise record a frame
        every ``frames.steps_per_frame`` steps into ``frames``. Stops early on a fault
        (``st.reason``) and leaves the controller's state in ``st``.

        Runs the compiled loop of :mod:`envs.world.control_kernel` where it is available
        and :attr:`compiled` is set, else :meth:`_loop_python`; both compute the same.
        """
        run = control_kernel.kernel() if self.compiled else None
        if run is None:
            self._loop_python(plan, st, settle, frames)
            return
        m, d, g = self.model, self.data, self.gains
        dt = 1.0 / self.control_hz
        A, b, c, vel_d = _wrench_terms(plan, g, dt, settle)
        n_ref = len(A)
        R_ref = np.array(plan.R_ref[:n_ref], dtype=np.float64)  # writable: one signature
        prm = np.array([dt, g.force_gain_m_ns, g.max_depth_rate_m_s, g.max_depth_m,
                        dt / (dt + 1.0 / (2.0 * np.pi * self.force_filter_hz)), st.force_n,
                        st.force_limit_n, st.threshold_n,
                        9.81 * (PROBE_MASS_KG + TIP_MASS_KG), g.null_stiffness_nm_rad,
                        g.null_damping_nms_rad, g.lateral_stiffness_n_m,
                        g.axial_stiffness_n_m, g.rot_stiffness_nm_rad, g.damping_ratio])
        st_f = np.array([st.depth, st.f_ax, st.f_mag, st.f_max, st.torque_ratio])
        st_i = np.array([int(st.contact), st.out_steps, int(st.settled), st.steps, 0,
                         frames.count if frames is not None else 0, st.lost_steps],
                        dtype=np.int64)
        if frames is None:
            frames = _Frames.allocate(1, 1)
        run(m._address, d._address, self._probe_site, self._ft_site, A, b, c, vel_d, R_ref,
            settle, len(plan.p_ref_m), g.inertia_update_steps, int(0.2 * self.control_hz),
            np.ascontiguousarray(st.q_posture, dtype=np.float64),
            np.ascontiguousarray(self.T_ee_probe[:3, 2]), TORQUE_LIMITS_NM, prm, st_f, st_i,
            d.qpos, d.qvel, d.qfrc_bias, d.ctrl, d.sensordata, d.site_xpos, d.site_xmat,
            frames.qpos_rad, frames.forces_n, frames.step, frames.steps_per_frame)
        st.depth, st.f_ax, st.f_mag, st.f_max, st.torque_ratio = (float(v) for v in st_f)
        st.contact, st.out_steps = bool(st_i[0]), int(st_i[1])
        st.settled = st.settled or bool(st_i[2])
        st.steps = int(st_i[3])
        if st_i[4]:
            st.reason = control_kernel.REASONS[int(st_i[4])]
        frames.count = int(st_i[5])

    def _loop_python(self, plan: _Plan, st: _LoopState, settle: bool = False,
                     frames: _Frames | None = None) -> None:
        """:meth:`_loop` in Python: the readable reference of the compiled loop and its
        fallback where that cannot be built. Kept to a few NumPy calls per step."""
        m, d, g = self.model, self.data, self.gains
        dt = 1.0 / self.control_hz
        command_torque = self._impedance_torque(plan, st.q_posture, settle)
        R = d.site_xmat[self._probe_site].reshape(3, 3)
        R_ft = d.site_xmat[self._ft_site].reshape(3, 3)
        f_s = d.sensordata[:3]
        qpos = d.qpos[:_NJ]
        # The F/T sensor sees the contact plus the weight of probe and face: remove it.
        mg = 9.81 * (PROBE_MASS_KG + TIP_MASS_KG)
        z_ft = self.T_ee_probe[:3, 2].copy()  # probe axis in the sensor (flange) frame
        kf, vmax, dmax = g.force_gain_m_ns, g.max_depth_rate_m_s, g.max_depth_m
        depth, f_ax, f_mag = st.depth, st.f_ax, st.f_mag
        # First-order low-pass of the F/T signal, as on the real sensor's output.
        alpha = dt / (dt + 1.0 / (2.0 * np.pi * self.force_filter_hz))
        f_des, f_lim, thr = st.force_n, st.force_limit_n, st.threshold_n
        settle_need = int(0.2 * self.control_hz)
        torque_ratio, f_max = st.torque_ratio, st.f_max
        contact, out_steps, lost_steps, settle_count = st.contact, st.out_steps, st.lost_steps, 0
        i = -1
        for i in range(len(plan.p_ref_m)):
            mujoco.mj_step1(m, d)
            r = command_torque(i, 0 if settle else i, depth)
            if r > torque_ratio:
                torque_ratio = float(r)
            mujoco.mj_step2(m, d)
            # Probe equilibrium: contact = -(force from the flange) - weight; in the
            # sensor frame the weight is -mg times the third row of R_ft.
            f_w = float(f_s @ R_ft[2])
            f_ax += alpha * (float(f_s @ z_ft) - mg * float(R[2, 2]) - f_ax)
            f_mag += alpha * (math.sqrt(max(float(f_s @ f_s) - 2.0 * mg * f_w + mg * mg, 0.0))
                              - f_mag)
            depth += dt * min(max(kf * (f_des - f_ax), -vmax), vmax)
            depth = min(max(depth, -0.05), dmax)
            if f_ax > thr:
                contact, out_steps = True, 0
            elif contact:
                out_steps += 1
            if contact:
                if f_ax > f_max:
                    f_max = f_ax
                if f_mag > f_lim:
                    st.reason = "force_limit"
                    break
                if out_steps >= lost_steps:
                    st.reason = "contact_lost"
                    break
            if settle:
                settle_count = settle_count + 1 if contact and abs(f_ax - f_des) < 0.3 else 0
                if settle_count >= settle_need:
                    st.settled = True
                    break
            elif i % frames.steps_per_frame == 0:
                frames.add(qpos, f_ax, i)
        st.depth, st.f_ax, st.f_mag, st.f_max = depth, f_ax, f_mag, f_max
        st.contact, st.out_steps, st.torque_ratio = contact, out_steps, torque_ratio
        st.steps += i + 1

    def _impedance_torque(self, plan: _Plan, q_posture: np.ndarray, settle: bool):
        """The joint-torque command of the impedance controller over ``plan``.

        Returns ``command(i, k, depth_m) -> ratio``, to call after ``mj_step1`` of the
        loop's step ``i``: it writes into ``data.ctrl`` the torques (N m) that track
        reference ``k`` (0 when settling) pushed ``depth_m`` along the probe axis, with
        gravity compensation and the null-space pull towards ``q_posture`` (rad)
        (task inertia and damping refreshed every ``gains.inertia_update_steps`` steps),
        clamped to the torque limits; ``ratio`` is the largest |torque| / limit before
        the clamp.
        """
        m, d, g = self.model, self.data, self.gains
        A, b, c, vel_d = _wrench_terms(plan, g, 1.0 / self.control_hz, settle)
        R_ref = plan.R_ref
        s12 = np.zeros(12)
        jac = np.zeros((6, m.nv))
        jp, jr = jac[:3], jac[3:]
        jac_t7 = jac[:, :_NJ].T
        sid = self._probe_site
        p, R_flat = d.site_xpos[sid], d.site_xmat[sid]
        qvel_all = d.qvel
        qpos, qvel, bias, ctrl = d.qpos[:_NJ], d.qvel[:_NJ], d.qfrc_bias[:_NJ], d.ctrl
        lim, neg_lim = TORQUE_LIMITS_NM, -TORQUE_LIMITS_NM
        inv_lim = 1.0 / lim
        buf = np.zeros(_NJ)
        kn, dn = g.null_stiffness_nm_rad, g.null_damping_nms_rad
        upd = g.inertia_update_steps
        tau0 = np.zeros(m.nv)
        tau_null = np.zeros(_NJ)
        D6 = np.zeros((6, 6))

        def command(i: int, k: int, depth: float) -> float:
            mujoco.mj_jacSite(m, d, jp, jr, sid)
            if i % upd == 0:
                lam, n_t = task_inertia(m, d, jac)
                D6[:3, :3], d_rot = axis_damping(lam, R_ref[k], g)
                D6[3, 3] = D6[4, 4] = D6[5, 5] = d_rot
                tau0[:_NJ] = kn * (q_posture - qpos) - dn * qvel
                tau_null[:] = (n_t @ tau0)[:_NJ]
            s12[:3] = p
            s12[3:] = R_flat
            wrench = A[k] @ s12 + b[k] + depth * c[k] + D6 @ (vel_d[k] - jac @ qvel_all)
            tau = jac_t7 @ wrench
            tau += tau_null
            tau += bias
            np.abs(tau, out=buf)
            np.multiply(buf, inv_lim, out=buf)
            ratio = buf.max()
            np.minimum(np.maximum(tau, neg_lim, out=tau), lim, out=ctrl)
            return ratio

        return command

    # ---------------------------------------------------------------- results
    def _finish(self, plan: _Plan, st: _LoopState, frames: _Frames,
                tracking: _Tracking) -> Sweep:
        """The :class:`Sweep` of the recorded frames: tracked poses and quality figures."""
        n = frames.count
        q, f, idx = frames.qpos_rad[:n], frames.forces_n[:n], frames.step[:n]
        T_base_ee, T_world_probe, true_probe = self._tracked_poses(q, tracking)
        T_world_image = T_world_probe @ self.T_probe_image
        in_contact = f > st.threshold_n
        path_err, ang = _path_and_orientation_errors(plan, true_probe, idx)
        margin = float(np.min(JOINT_LIMITS_RAD - np.abs(q))) if len(q) else float("nan")
        rms = lambda a: float(np.sqrt(np.mean(a**2)))
        return Sweep(
            T_world_probe=T_world_probe, T_world_image=T_world_image, T_base_ee=T_base_ee,
            forces=f, times_s=idx / self.control_hz, in_contact=in_contact,
            segment=plan.segment[idx], qpos=q, stopped_reason=st.reason,
            force_mean_n=float(f.mean()) if len(f) else float("nan"),
            force_max_n=float(st.f_max),
            force_min_n=float(f[in_contact].min()) if in_contact.any() else float("nan"),
            path_error_rms_m=rms(path_err), path_error_max_m=float(path_err.max()),
            orientation_error_rms_rad=rms(ang), orientation_error_max_rad=float(ang.max()),
            max_torque_ratio=float(st.torque_ratio), min_joint_margin_rad=margin,
            sim_time_s=st.steps / self.control_hz,
            wall_time_s=time.perf_counter() - tracking.t_wall_start_s,
            control_hz=self.control_hz,
            info={"planned_steps": int(len(plan.p_ref_m)), "depth_m": float(st.depth)})

    def _tracked_poses(self, q: np.ndarray, tracking: _Tracking):
        """(F, 7) joint angles (rad) -> ``(T_base_ee, T_world_probe, true_probe)``.

        Each (F, 4, 4) (m): the flange in the base frame, the tracked probe frame (with
        the tracking noise of ``tracking``) and the noise-free calibrated probe frame.
        """
        T_base_ee = self.forward_kinematics(q) if len(q) else np.zeros((0, 4, 4))
        T_world_probe = self.T_world_base @ T_base_ee @ self.T_ee_probe
        true_probe = T_world_probe.copy()
        noise_m, noise_rad, rng = tracking.noise_m, tracking.noise_rad, tracking.rng
        if len(q) and (noise_m > 0 or noise_rad > 0):
            gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
            dR = rotvec_to_matrix(gen.normal(0.0, noise_rad, (len(q), 3)))
            T_world_probe[:, :3, :3] = T_world_probe[:, :3, :3] @ dR
            T_world_probe[:, :3, 3] += gen.normal(0.0, noise_m, (len(q), 3))
        return T_base_ee, T_world_probe, true_probe


#: Largest probe offset (m) across the skin and orientation change (rad) from the end of
#: the previous sweep at which ``follow(continue_contact=True)`` goes on in contact.
CONTINUE_MAX_OFFSET_M = 2e-3
CONTINUE_MAX_ANGLE_RAD = 0.05
#: Largest tilt (rad) of :meth:`RobotSim.tilt_sweep` (35 deg).
MAX_TILT_RAD = float(np.deg2rad(35.0))


@dataclass(frozen=True)
class _Plan:
    """The references of one sweep, one per control step, and the path they follow.

    World frame, SI units. Attributes:
        p_ref_m: (N, 3) commanded probe origin (m).
        R_ref: (N, 3, 3) commanded probe frame (columns: probe x, y, z in the world).
        v_ref_m_s: (N, 3) commanded probe velocity (m/s).
        segment: (N,) trajectory segment of each step.
        path_m: (M, 3) the planned path on the skin, densely sampled (m): what the
            path errors of a :class:`Sweep` are measured from.
        path_normals: (M, 3) outward unit skin normals at ``path_m``.
    """

    p_ref_m: np.ndarray
    R_ref: np.ndarray
    v_ref_m_s: np.ndarray
    segment: np.ndarray
    path_m: np.ndarray
    path_normals: np.ndarray

    def held_at_start(self, n_steps: int) -> _Plan:
        """The first reference held for ``n_steps`` control steps, at rest."""
        hold = lambda a: np.broadcast_to(a[0], (n_steps,) + a.shape[1:])
        return replace(self, p_ref_m=hold(self.p_ref_m), R_ref=hold(self.R_ref),
                       v_ref_m_s=np.zeros((1, 3)).repeat(n_steps, 0),
                       segment=hold(self.segment))


@dataclass(frozen=True)
class _Tracking:
    """How a sweep is recorded and reported.

    Attributes:
        frame_rate_hz: rate of the recorded frames (Hz).
        noise_m, noise_rad: std of the noise on each tracked pose (m, rad).
        rng: generator or seed of that noise.
        t_wall_start_s: ``time.perf_counter()`` (s) at the start of the call, for
            :attr:`Sweep.wall_time_s`.
    """

    frame_rate_hz: float
    noise_m: float
    noise_rad: float
    rng: np.random.Generator | int | None
    t_wall_start_s: float


@dataclass
class _Frames:
    """The frames the control loop records, one every ``steps_per_frame`` steps.

    Attributes:
        steps_per_frame: control steps from one frame to the next.
        qpos_rad: (F, 7) joint angles (rad).
        forces_n: (F,) filtered axial contact force (N).
        step: (F,) control step of each frame, counted from the start of the motion.
        count: frames recorded so far (the first ``count`` rows are filled).
    """

    steps_per_frame: int
    qpos_rad: np.ndarray
    forces_n: np.ndarray
    step: np.ndarray
    count: int = 0

    @classmethod
    def allocate(cls, n_steps: int, steps_per_frame: int) -> _Frames:
        """Room for the frames of ``n_steps`` control steps."""
        n_max = (n_steps + steps_per_frame - 1) // steps_per_frame
        return cls(steps_per_frame, np.zeros((n_max, _NJ)), np.zeros(n_max),
                   np.zeros(n_max, dtype=np.int64))

    def add(self, qpos: np.ndarray, force_n: float, step: int) -> None:
        self.qpos_rad[self.count] = qpos
        self.forces_n[self.count] = force_n
        self.step[self.count] = step
        self.count += 1


@dataclass
class _LoopState:
    """The controller's state, carried across the settling, the sweep and the next
    sweep that continues in contact.

    ``depth`` (m) is the force loop's push of the reference along the probe axis,
    ``q_posture`` (rad) the null-space posture; ``force_n``, ``force_limit_n`` and
    ``threshold_n`` (N) the target, the stop limit and the contact threshold;
    ``lost_steps`` the control steps out of contact that stop a sweep. ``f_ax`` and
    ``f_mag`` are the filtered axial force and force magnitude (N), ``f_max`` the
    largest axial force in contact (N), ``torque_ratio`` the largest |torque| / limit,
    ``out_steps`` the steps since contact was last seen, ``steps`` the control steps
    run, ``reason`` the fault that stopped the loop (None: none).
    """

    depth: float
    q_posture: np.ndarray
    force_n: float
    force_limit_n: float
    threshold_n: float
    lost_steps: int
    f_ax: float = 0.0
    f_mag: float = 0.0
    f_max: float = 0.0
    torque_ratio: float = 0.0
    contact: bool = False
    out_steps: int = 0
    settled: bool = False
    steps: int = 0
    reason: str | None = None
    # the last commanded reference (m, rotation) of the sweep, where a fan goes on from
    p_ref_last: np.ndarray | None = None
    R_ref_last: np.ndarray | None = None


def _trapezoid(length: float, speed: float, accel: float, dt: float) -> np.ndarray:
    """Arc length (m) at each control tick of a rest-to-rest trapezoidal profile."""
    t_acc = speed / accel
    if accel * t_acc**2 > length:  # triangular: never reaches full speed
        t_acc = math.sqrt(length / accel)
        speed = accel * t_acc
    t_total = 2 * t_acc + (length - accel * t_acc**2) / speed
    t = np.arange(int(np.ceil(t_total / dt)) + 1) * dt
    s = np.where(t < t_acc, 0.5 * accel * t**2,
                 np.where(t < t_total - t_acc, 0.5 * accel * t_acc**2 + speed * (t - t_acc),
                          length - 0.5 * accel * np.maximum(t_total - t, 0.0) ** 2))
    return np.clip(s, 0.0, length)


def _wrench_terms(plan: _Plan, gains: ImpedanceGains, dt: float, settle: bool):
    """The impedance wrench at each step as an affine map of the probe state.

    Given the step's references the wrench is affine in ``s = [p, vec(R)]`` (probe
    origin in m, then the world probe frame row by row):
    ``F = K (p_ref + depth z_d - p)``, ``M = k_rot vee(R_d R^T - R R_d^T) / 2``, so each
    step's stiffness part is one (6, 12) product, built here for all steps.

    Returns:
        ``(A, b, c, vel_d)``, (n, 6, 12), (n, 6), (n, 6), (n, 6): the wrench (N, N m) of
        step k is ``A[k] @ s + b[k] + depth * c[k] + D (vel_d[k] - J qdot)``, with
        ``vel_d`` the reference twist (m/s, rad/s); n = 1 when ``settle`` (the first
        reference held), else one per step of ``plan``.
    """
    n_ref = 1 if settle else len(plan.p_ref_m)
    K_all = stiffness_matrices(plan.R_ref[:n_ref], gains)
    A = np.zeros((n_ref, 6, 12))
    A[:, :3, :3] = -K_all
    kr = 0.5 * gains.rot_stiffness_nm_rad
    Rd = plan.R_ref[:n_ref]
    for a, (i1, i2) in enumerate(((2, 1), (0, 2), (1, 0))):
        # (R_d R^T)_{i1 i2} - (R_d R^T)_{i2 i1} = sum_k Rd[i1,k] R[i2,k] - Rd[i2,k] R[i1,k]
        A[:, 3 + a, 3 + 3 * i2:6 + 3 * i2] += kr * Rd[:, i1, :]
        A[:, 3 + a, 3 + 3 * i1:6 + 3 * i1] -= kr * Rd[:, i2, :]
    b = np.zeros((n_ref, 6))
    b[:, :3] = np.einsum("nij,nj->ni", K_all, plan.p_ref_m[:n_ref])
    c = np.zeros((n_ref, 6))
    c[:, :3] = np.einsum("nij,nj->ni", K_all, plan.R_ref[:n_ref, :, 2])
    vel_d = np.zeros((n_ref, 6))
    vel_d[:, :3] = plan.v_ref_m_s[:n_ref]
    if not settle:
        vel_d[:, 3:] = _angular_velocity(plan.R_ref, dt)
    return A, b, c, vel_d


def _path_and_orientation_errors(plan: _Plan, true_probe: np.ndarray, step: np.ndarray):
    """Errors of the (F, 4, 4) noise-free probe poses (m) recorded at control ``step``.

    Returns:
        ``(path_err, ang)``, (F,) each: the distance (m) across the skin (the skin
        normal component removed) from the probe origin to the planned path, and the
        angle (rad) between the probe frame and the commanded one; (1,) NaN each when
        no frame was recorded.
    """
    if not len(true_probe):
        return np.full(1, np.nan), np.full(1, np.nan)
    pos = true_probe[:, :3, 3]
    _, nn = cKDTree(plan.path_m).query(pos)
    err = pos - plan.path_m[nn]
    normals = plan.path_normals[nn]
    err -= np.sum(err * normals, axis=1, keepdims=True) * normals
    Rrel = np.einsum("nji,njk->nik", plan.R_ref[step], true_probe[:, :3, :3])
    ang = np.arccos(np.clip((np.trace(Rrel, axis1=1, axis2=2) - 1) / 2, -1, 1))
    return np.linalg.norm(err, axis=1), ang


def _angular_velocity(R: np.ndarray, dt: float) -> np.ndarray:
    """(N, 3, 3) frames at steps of dt -> (N, 3) world angular velocity (rad/s)."""
    w = np.zeros((len(R), 3))
    if len(R) > 1:
        E = np.einsum("nij,nkj->nik", R[1:], R[:-1])  # R_{i+1} R_i^T
        w[:-1] = 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0],
                                 E[:, 1, 0] - E[:, 0, 1]], axis=1) / dt
    return w


def _path_len(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _rotation_log(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) rotation vector (rad)."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R).ravel())
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel
