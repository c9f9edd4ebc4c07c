"""Cartesian impedance control with explicit force regulation along the probe axis.

The law (in the style of kevinzakka/mjctrl ``opspace.py``, in physical units)::

    e     = p_ref + depth * z_d - p                 (m, world)
    F     = K e + D (v_d - v)                       (N), K = R_d diag(k_lat, k_lat, k_ax) R_d^T
    M     = k_rot * e_rot + d_rot * (w_d - w)       (N m)
    tau   = J^T [F; M] + N^T (k_null (q0 - q) - d_null qd) + qfrc_bias
    depth' = clip(k_f (F_des - F_meas), -v_depth, v_depth)

``p_ref`` is the commanded point on the undeformed skin and ``z_d`` the commanded probe
axis (into the tissue). Along the probe axis the arm is an impedance of ``k_ax`` (500 N/m
in the paper) about a set point ``depth`` below the skin; the force loop moves that set
point until the measured axial force equals ``F_des`` (5 N), which both makes the first
contact (at most ``v_depth``) and holds the force as the skin rises and falls. The
damping D is critical for the task-space inertia ``Lambda = (J M^-1 J^T)^-1``, which,
with the dynamically consistent null-space projector ``N``, is refreshed every few
steps: both change slowly during a sweep and they are the costly part of the law.
Gravity and Coriolis come from MuJoCo's ``qfrc_bias``. ``e_rot`` is the rotation vector
vee(R_d R^T - R R_d^T) / 2 (exact axis, sin of the angle). :class:`envs.world.robot.RobotSim`
evaluates the law each control step with the helpers below.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class ImpedanceGains:
    """Gains of :func:`impedance_torque` (SI units).

    Attributes:
        axial_stiffness_n_m: stiffness along the probe axis (the paper's 500 N/m).
        lateral_stiffness_n_m: stiffness across the skin (probe x, y), holds the path.
        rot_stiffness_nm_rad: orientation stiffness.
        damping_ratio: of every task-space axis, against the task-space inertia.
        force_gain_m_ns: force-loop gain k_f (set-point speed per newton of error).
        max_depth_rate_m_s: limit on the set-point speed (also the approach speed).
        max_depth_m: deepest set point below the undeformed skin.
        null_stiffness_nm_rad, null_damping_nms_rad: posture task in the null space.
        inertia_update_steps: control steps between refreshes of Lambda and N.
    """

    axial_stiffness_n_m: float = 500.0
    lateral_stiffness_n_m: float = 1500.0
    rot_stiffness_nm_rad: float = 80.0
    damping_ratio: float = 1.0
    force_gain_m_ns: float = 0.02
    max_depth_rate_m_s: float = 0.015
    max_depth_m: float = 0.04
    null_stiffness_nm_rad: float = 10.0
    null_damping_nms_rad: float = 2.0
    inertia_update_steps: int = 20

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"ImpedanceGains.{name} must be positive, got {value}")


def task_inertia(model: mujoco.MjModel, data: mujoco.MjData, jac: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Task-space inertia and the null-space projector of the site Jacobian.

    Args:
        jac: (6, nv) site Jacobian [translational; rotational] at the current state
            (``mj_forward`` or ``mj_step1`` already run).

    Returns:
        ``Lambda`` (6, 6) = (J M^-1 J^T)^-1 and ``N_T`` (nv, nv) = I - J^T Lambda J M^-1,
        the transpose of the dynamically consistent null-space projector.
    """
    nv = model.nv
    minv_jt = np.empty((nv, 6))
    # mj_solveM solves M x = y row-wise on a (k, nv) right-hand side.
    out = np.empty((6, nv))
    mujoco.mj_solveM(model, data, out, np.ascontiguousarray(jac))
    minv_jt[:] = out.T
    # A small ridge keeps the inverse bounded near singular postures; far from them it
    # changes Lambda by well under 0.1 %.
    lam = np.linalg.inv(jac @ minv_jt + 1e-6 * np.eye(6))
    n_t = np.eye(nv) - jac.T @ lam @ minv_jt.T
    return lam, n_t


def axis_damping(lam: np.ndarray, R_d: np.ndarray, gains: ImpedanceGains
                 ) -> tuple[np.ndarray, float]:
    """Critical damping for the commanded frame.

    Returns the (3, 3) world translational damping (N s/m) and the scalar rotational
    damping (N m s/rad).
    """
    m_axes = np.einsum("ji,jk,ki->i", R_d, lam[:3, :3], R_d)  # inertia along probe x, y, z
    k = np.array([gains.lateral_stiffness_n_m, gains.lateral_stiffness_n_m,
                  gains.axial_stiffness_n_m])
    d = 2.0 * gains.damping_ratio * np.sqrt(k * np.maximum(m_axes, 1e-3))
    i_rot = max(float(np.trace(lam[3:, 3:])) / 3.0, 1e-4)
    d_rot = 2.0 * gains.damping_ratio * np.sqrt(gains.rot_stiffness_nm_rad * i_rot)
    return (R_d * d) @ R_d.T, d_rot


def stiffness_matrices(R_d: np.ndarray, gains: ImpedanceGains) -> np.ndarray:
    """(..., 3, 3) world translational stiffness (N/m) for commanded frames (..., 3, 3)."""
    k = np.array([gains.lateral_stiffness_n_m, gains.lateral_stiffness_n_m,
                  gains.axial_stiffness_n_m])
    return np.einsum("...ij,j,...kj->...ik", R_d, k, R_d)
