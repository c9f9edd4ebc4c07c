"""The robot's 500 Hz force-control loop compiled with numba, calling MuJoCo's C library.

:meth:`envs.world.robot.RobotSim._loop` runs the impedance law of :mod:`envs.world.opspace`
once per physics step. In Python every step costs about 100 us of interpreter and NumPy
call overhead on top of MuJoCo's own 15-25 us, and a sweep segment is ~750 steps. This
module runs the same loop as one numba function that calls ``mj_step1``, ``mj_step2``,
``mj_jacSite`` and ``mj_solveM`` from ``libmujoco`` through ctypes, on the very
``MjModel``/``MjData`` (their C addresses) and NumPy views the Python loop uses. It
computes the same law in the same order; floating-point results agree with the Python
loop to rounding (BLAS and LAPACK calls of different builds), see ``tests/test_robot.py``.
It releases the GIL, so the robots of a vector env can step on several cores at once.

:func:`available` says whether the kernel could be built (a ``libmujoco`` shared library
beside the ``mujoco`` package, numba importable); where not, the robot falls back to the
Python loop.

Units: SI (m, N, N m, s); frames as in :mod:`envs.world.robot` (world, z up).
"""

from __future__ import annotations

import ctypes
import glob
import math
import os

import mujoco
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

#: Codes of the loop's stop reasons in the kernel's integer state.
REASONS = (None, "force_limit", "contact_lost")

# Integer state: contact flag, steps since contact was last seen, settled flag,
# control steps run, stop reason (index into REASONS), frames recorded, steps out of
# contact that stop the loop.
I_CONTACT, I_OUT, I_SETTLED, I_STEPS, I_REASON, I_FRAMES, I_LOST = range(7)
# Float state: set-point depth (m), filtered axial force and force magnitude (N), largest
# axial force in contact (N), largest |torque| / limit.
F_DEPTH, F_AX, F_MAG, F_MAX, F_TORQUE = range(5)
# Parameters: dt (s), force-loop gain, max set-point rate (m/s), max depth (m), filter
# coefficient, target force, force limit, contact threshold (N), probe weight (N),
# null-space stiffness and damping, lateral/axial/rotational stiffness, damping ratio.
(P_DT, P_KF, P_VMAX, P_DMAX, P_ALPHA, P_FDES, P_FLIM, P_THR, P_MG, P_KN, P_DN, P_KLAT,
 P_KAX, P_KROT, P_ZETA) = range(15)


def _load_library() -> tuple[int, ...] | None:
    """C addresses of ``mj_step1``, ``mj_step2``, ``mj_jacSite`` and ``mj_solveM`` in the
    ``libmujoco`` beside the ``mujoco`` package, or None where there is none."""
    folder = os.path.dirname(mujoco.__file__)
    paths = sorted(glob.glob(os.path.join(folder, "libmujoco.so*"))
                   + glob.glob(os.path.join(folder, "libmujoco*.dylib"))
                   + glob.glob(os.path.join(folder, "mujoco.dll")))
    if not paths or not hasattr(mujoco.MjData, "_address"):
        return None
    try:
        lib = ctypes.CDLL(paths[0])
        return tuple(ctypes.cast(getattr(lib, name), ctypes.c_void_p).value
                     for name in ("mj_step1", "mj_step2", "mj_jacSite", "mj_solveM"))
    except (OSError, AttributeError):
        return None


@intrinsic
def _call_md(typingctx, fn, m, d):
    """``fn(m, d)``: a C function ``void (const mjModel*, mjData*)`` at address ``fn``."""
    def codegen(context, builder, signature, args):
        vp = ir.IntType(8).as_pointer()
        f = builder.inttoptr(args[0], ir.FunctionType(ir.VoidType(), [vp, vp]).as_pointer())
        builder.call(f, [builder.inttoptr(a, vp) for a in args[1:]])
    return types.void(types.int64, types.int64, types.int64), codegen


@intrinsic
def _call_md_ppi(typingctx, fn, m, d, x, y, n):
    """``fn(m, d, x, y, n)``: ``void (const mjModel*, mjData*, mjtNum*, mjtNum*, int)``."""
    def codegen(context, builder, signature, args):
        vp, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fty = ir.FunctionType(ir.VoidType(), [vp, vp, vp, vp, i32])
        f = builder.inttoptr(args[0], fty.as_pointer())
        builder.call(f, [builder.inttoptr(a, vp) for a in args[1:5]]
                     + [builder.trunc(args[5], i32)])
    return types.void(*([types.int64] * 6)), codegen


@njit(nogil=True, cache=True)
def _refresh(fns, m_addr, d_addr, jac, out, R_d, prm, q_posture, qpos, qvel, D6, tau_null):
    """Task inertia, critical damping ``D6`` and null-space torque ``tau_null``, as
    :func:`envs.world.opspace.task_inertia` and :func:`~envs.world.opspace.axis_damping`,
    with the same BLAS and LAPACK calls in the same order (bit-identical results)."""
    nv = jac.shape[1]
    _call_md_ppi(fns[3], m_addr, d_addr, out.ctypes.data, jac.ctypes.data, 6)  # M^-1 J^T
    minv_jt = np.ascontiguousarray(out.T)
    lam = np.linalg.solve(jac @ minv_jt + 1e-6 * np.eye(6), np.eye(6))  # numpy's inv: gesv
    n_t = np.eye(nv) - jac.T @ lam @ minv_jt.T
    stiff = np.array([prm[P_KLAT], prm[P_KLAT], prm[P_KAX]])
    m_axes = np.zeros(3)
    for i in range(3):  # einsum("ji,jk,ki->i"): j outer, k inner, products left to right
        acc = 0.0
        for j in range(3):
            for kk in range(3):
                acc += R_d[j, i] * lam[j, kk] * R_d[kk, i]
        m_axes[i] = acc
    d = 2.0 * prm[P_ZETA] * np.sqrt(stiff * np.maximum(m_axes, 1e-3))
    D6[:3, :3] = (R_d * d) @ R_d.T
    i_rot = max((lam[3, 3] + lam[4, 4] + lam[5, 5]) / 3.0, 1e-4)
    D6[3, 3] = D6[4, 4] = D6[5, 5] = 2.0 * prm[P_ZETA] * np.sqrt(prm[P_KROT] * i_rot)
    tau0 = np.zeros(nv)
    tau0[:7] = prm[P_KN] * (q_posture - qpos[:7]) - prm[P_DN] * qvel[:7]
    tau_null[:] = (n_t @ tau0)[:7]


@njit(nogil=True, cache=True)
def _run(fns, m_addr, d_addr, sid, ft_sid, A, b, c, vel_d, R_ref, settle, n_steps, upd,
         settle_need, q_posture, z_ft, lim, prm, st_f, st_i, qpos_all, qvel, bias, ctrl,
         sensor, site_xpos, site_xmat, fr_q, fr_f, fr_step, steps_per_frame):
    """The loop of :meth:`envs.world.robot.RobotSim._loop_python`; state in ``st_f`` and
    ``st_i`` (see the ``F_*`` and ``I_*`` indices), frames into ``fr_*``."""
    nv = qvel.shape[0]
    jac = np.zeros((6, nv))
    out = np.zeros((6, nv))
    D6 = np.zeros((6, 6))
    tau_null = np.zeros(7)
    s12 = np.zeros(12)
    inv_lim = 1.0 / lim
    jac_addr, jacr_addr = jac.ctypes.data, jac.ctypes.data + 3 * nv * 8
    dt, kf, vmax, dmax = prm[P_DT], prm[P_KF], prm[P_VMAX], prm[P_DMAX]
    alpha, f_des, f_lim, thr, mg = prm[P_ALPHA], prm[P_FDES], prm[P_FLIM], prm[P_THR], prm[P_MG]
    depth, f_ax, f_mag = st_f[F_DEPTH], st_f[F_AX], st_f[F_MAG]
    f_max, torque_ratio = st_f[F_MAX], st_f[F_TORQUE]
    contact, out_steps, lost_steps = st_i[I_CONTACT], st_i[I_OUT], st_i[I_LOST]
    settle_count, n_fr = 0, st_i[I_FRAMES]
    i = -1
    for i in range(n_steps):
        _call_md(fns[0], m_addr, d_addr)
        k = 0 if settle else i
        _call_md_ppi(fns[2], m_addr, d_addr, jac_addr, jacr_addr, sid)
        if i % upd == 0:
            _refresh(fns, m_addr, d_addr, jac, out, R_ref[k], prm, q_posture, qpos_all, qvel,
                     D6, tau_null)
        for j in range(3):
            s12[j] = site_xpos[sid, j]
        for j in range(9):
            s12[3 + j] = site_xmat[sid, j]
        wrench = A[k] @ s12 + b[k] + depth * c[k] + D6 @ (vel_d[k] - jac @ qvel)
        tau = wrench @ np.ascontiguousarray(jac[:, :7])  # numpy: jac[:, :7].T @ wrench
        tau += tau_null
        tau += bias[:7]
        ratio = np.max(np.abs(tau) * inv_lim)
        for j in range(7):
            ctrl[j] = min(max(tau[j], -lim[j]), lim[j])
        if ratio > torque_ratio:
            torque_ratio = ratio
        _call_md(fns[1], m_addr, d_addr)
        f_s = sensor[:3]
        f_w = np.dot(f_s, site_xmat[ft_sid, 6:9])
        f_ax += alpha * (np.dot(f_s, z_ft) - mg * site_xmat[sid, 8] - f_ax)
        f_ss = np.dot(f_s, f_s)
        f_mag += alpha * (math.sqrt(max(f_ss - 2.0 * mg * f_w + mg * mg, 0.0)) - f_mag)
        depth += dt * min(max(kf * (f_des - f_ax), -vmax), vmax)
        depth = min(max(depth, -0.05), dmax)
        if f_ax > thr:
            contact, out_steps = 1, 0
        elif contact:
            out_steps += 1
        if contact:
            if f_ax > f_max:
                f_max = f_ax
            if f_mag > f_lim:
                st_i[I_REASON] = 1
                break
            if out_steps >= lost_steps:
                st_i[I_REASON] = 2
                break
        if settle:
            if contact and abs(f_ax - f_des) < 0.3:
                settle_count += 1
            else:
                settle_count = 0
            if settle_count >= settle_need:
                st_i[I_SETTLED] = 1
                break
        elif i % steps_per_frame == 0:
            for j in range(7):
                fr_q[n_fr, j] = qpos_all[j]
            fr_f[n_fr] = f_ax
            fr_step[n_fr] = i
            n_fr += 1
    st_f[F_DEPTH], st_f[F_AX], st_f[F_MAG], st_f[F_MAX] = depth, f_ax, f_mag, f_max
    st_f[F_TORQUE] = torque_ratio
    st_i[I_CONTACT], st_i[I_OUT], st_i[I_FRAMES] = contact, out_steps, n_fr
    st_i[I_STEPS] += i + 1


_FUNCTIONS = _load_library()


def kernel():
    """The compiled loop ``run(m_addr, d_addr, ...)`` with MuJoCo's functions bound, or
    None where the library cannot be found (compiled on first use, then cached on disk)."""
    if _FUNCTIONS is None:
        return None
    fns = np.array(_FUNCTIONS, dtype=np.int64)
    return lambda *args: _run(fns, *args)


def available() -> bool:
    """Whether the compiled loop can run here."""
    return _FUNCTIONS is not None
