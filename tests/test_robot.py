"""RobotSim: model, height field, force-controlled sweeps, safety and bad input."""

from __future__ import annotations

import dataclasses

import mujoco
import numba
import numpy as np
import pytest
import trimesh

from agents.scripted import PROTOCOLS, linear, make, operator_points, u_shape, zigzag
from envs.world import control_kernel
from envs.world.anatomy import sample_spine
from envs.world.heightmap import HeightMap, grid_surface_mesh, synthetic_back_height
from envs.world.iiwa import JOINT_LIMITS_RAD, TORQUE_LIMITS_NM
from envs.world.phantom import Phantom
from envs.world.robot import MAX_TILT_RAD, RobotSim, Trajectory, UnreachableError
from envs.world.ultrasound import CurvilinearProbe

# Requirements of the robot issue.
FORCE_N, FORCE_TOL_N, FORCE_CEIL_N = 5.0, 0.5, 10.0
PATH_RMS_M, ORI_MAX_RAD = 0.002, np.deg2rad(3.0)


def patient_back(x, y):
    return synthetic_back_height(x, y, "patient")


def gel_top(x, y):
    return synthetic_back_height(x, y, "phantom")


@pytest.fixture(scope="module")
def patient_sim(robot_over):
    return robot_over(patient_back)


@pytest.fixture(scope="module")
def wide_sim(robot_over):
    """A gel top reaching y = +-0.9 m, far beyond the arm (coarse: only IK is needed)."""
    return robot_over(gel_top, phantom_kw=dict(half_x_m=0.3, half_y_m=0.9, step_m=0.05),
                      hfield_spacing_m=0.01)


def check_sweep_quality(sw):
    assert sw.stopped_reason is None
    assert abs(sw.force_mean_n - FORCE_N) < FORCE_TOL_N
    assert sw.force_max_n < FORCE_CEIL_N
    assert sw.in_contact.all()
    assert sw.path_error_rms_m < PATH_RMS_M
    assert sw.orientation_error_max_rad < ORI_MAX_RAD
    assert sw.max_torque_ratio < 1.0
    assert sw.min_joint_margin_rad > 0.0


# ------------------------------------------------------------------------ model
def test_model_matches_published_kinematics_and_limits(patient_sim):
    m = patient_sim.model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)  # zero posture: the arm points straight up
    z = {name: d.xpos[m.body(name).id][2] for name in ("link2", "link4", "link6")}
    z["flange"] = d.site_xpos[m.site("flange").id][2]
    assert z["link2"] - patient_sim.T_world_base[2, 3] == pytest.approx(0.36, abs=1e-9)
    assert z["link4"] - z["link2"] == pytest.approx(0.42, abs=1e-9)
    assert z["link6"] - z["link4"] == pytest.approx(0.40, abs=1e-9)
    assert z["flange"] - z["link6"] == pytest.approx(0.126, abs=1e-9)
    np.testing.assert_allclose(m.jnt_range[:7, 1], JOINT_LIMITS_RAD)
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], TORQUE_LIMITS_NM)
    assert np.rad2deg(JOINT_LIMITS_RAD).round().tolist() == [170, 120, 170, 120, 170, 120, 175]
    assert 25.0 < m.body_subtreemass[m.body("link1").id] < 40.0
    assert m.opt.timestep <= 1.0 / 500.0


def test_hfield_matches_back_surface(patient_sim):
    """The collision height field sits where the mesh is (ray cast through MuJoCo)."""
    m, d = patient_sim.model, mujoco.MjData(patient_sim.model)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    back = m.geom("back").id
    for x, y in rng.uniform([-0.15, -0.25], [0.15, 0.25], (20, 2)):
        gid = np.zeros(1, np.int32)
        dist = mujoco.mj_ray(m, d, np.array([x, y, 1.0]), np.array([0.0, 0.0, -1.0]),
                             None, 1, -1, gid)
        assert gid[0] == back
        assert 1.0 - dist == pytest.approx(patient_back(x, y), abs=3e-4)
        assert patient_sim.heightmap.height(np.array([x, y])) == pytest.approx(
            patient_back(x, y), abs=3e-4)


def test_heightmap_normals_and_off_body():
    hm = HeightMap.from_mesh(grid_surface_mesh(gel_top, 0.1, 0.1), margin_m=0.01)
    np.testing.assert_allclose(hm.normal(np.array([[0.0, 0.0], [0.05, -0.05]])),
                               [[0, 0, 1], [0, 0, 1]], atol=1e-9)
    assert hm.contains(np.array([0.0, 0.0]))
    assert not hm.contains(np.array([0.105, 0.0]))  # in the margin: the ray missed
    assert not hm.contains(np.array([0.5, 0.0]))  # outside the grid
    with pytest.raises(ValueError, match="spacing_m"):
        HeightMap.from_mesh(grid_surface_mesh(gel_top), spacing_m=0.0)


def test_inverse_kinematics_round_trip(patient_sim):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # probe pointing down, transverse
    T[:3, 3] = [0.05, -0.1, 0.2]
    q = patient_sim.inverse_kinematics(T)
    assert q is not None and np.all(np.abs(q) < JOINT_LIMITS_RAD)
    T_got = patient_sim.T_world_base @ patient_sim.forward_kinematics(q)[0] @ \
        patient_sim.T_ee_probe
    np.testing.assert_allclose(T_got, T, atol=2e-3)
    T[:3, 3] = [0.0, 1.5, 0.2]
    assert patient_sim.inverse_kinematics(T) is None


def test_default_image_transform_comes_from_the_probe(surface_phantom):
    sim = RobotSim(surface_phantom(gel_top), hfield_spacing_m=0.01)
    np.testing.assert_allclose(sim.T_probe_image, CurvilinearProbe().T_probe_image)


def test_lumbar_workspace_is_reachable(flat_robot):
    """y +-0.15 m around L3, x +-0.08 m, skin 0.15-0.25 m high, probe down, both ways."""
    for x in (-0.08, 0.0, 0.08):
        for y in (-0.15, 0.0, 0.15):
            for z in (0.15, 0.25):
                for R in (np.diag([1.0, -1.0, -1.0]), np.array([[0, 1, 0], [1, 0, 0],
                                                                [0, 0, -1.0]])):
                    T = np.eye(4)
                    T[:3, :3], T[:3, 3] = R, (x, y, z)
                    assert flat_robot.inverse_kinematics(T) is not None, (x, y, z, R[1, 0])


# ---------------------------------------------------------------------- sweeps
def test_linear_sweep_holds_force_path_and_orientation(patient_sim):
    traj = linear([0.0, 0.05, 0.0], [0.0, -0.05, 0.0])
    sw = patient_sim.follow(traj, speed_m_s=0.01, frame_rate_hz=20.0)
    check_sweep_quality(sw)
    # About 10 s of motion (plus the ramps) at 20 frames/s.
    assert 195 <= sw.n_frames <= 215
    np.testing.assert_allclose(np.diff(sw.times_s), 0.05, atol=1e-9)
    assert sw.T_world_image.shape == (sw.n_frames, 4, 4)
    np.testing.assert_allclose(sw.T_world_image, sw.T_world_probe)  # identity T_probe_image
    # The chain: T_world_probe = T_world_base @ T_base_ee @ T_ee_probe.
    np.testing.assert_allclose(sw.T_world_probe, patient_sim.T_world_base @ sw.T_base_ee
                               @ patient_sim.T_ee_probe, atol=1e-12)
    # Probe axis into the skin, array across the body, moving cranio-caudally.
    assert np.all(sw.T_world_probe[:, 2, 2] < -0.95)
    assert np.all(sw.T_world_probe[:, 0, 0] > 0.95)
    y = sw.T_world_probe[:, 1, 3]
    assert y[0] == pytest.approx(0.05, abs=2e-3) and y[-1] == pytest.approx(-0.05, abs=2e-3)
    # 5 N on a 1600 N/m skin: the tracked face sits about 3 mm below the undeformed skin.
    depth = patient_sim.heightmap.height(sw.T_world_probe[:, :2, 3]) - sw.T_world_probe[:, 2, 3]
    assert 0.002 < np.median(depth) < 0.005


@pytest.mark.parametrize("protocol", [u_shape, zigzag])
@pytest.mark.parametrize("surface", ["patient", "gel"])
def test_protocols_over_patient_and_gel(protocol, surface, patient_sim, flat_robot):
    sim = patient_sim if surface == "patient" else flat_robot
    traj = protocol([-0.03, 0.03, 0.0], [0.03, -0.03, 0.0])
    sw = sim.follow(traj, speed_m_s=0.02)
    check_sweep_quality(sw)
    assert set(np.unique(sw.segment)) == set(range(traj.n_segments))


@pytest.mark.slow
@pytest.mark.parametrize("protocol", [linear, u_shape, zigzag])
def test_full_length_protocols(protocol, patient_sim):
    """The paper's spans: L1 level to the sacrum (Linear) or L1 to L5 TPs (U, Zig-Zag)."""
    if protocol is linear:
        traj = linear([0.0, 0.11, 0.0], [0.0, -0.11, 0.0])
    else:
        traj = protocol([-0.04, 0.08, 0.0], [0.05, -0.07, 0.0])
    sw = patient_sim.follow(traj, speed_m_s=0.02)
    check_sweep_quality(sw)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["patient", "phantom"])
def test_protocols_over_procedural_anatomy(kind):
    """The operator's points from the landmarks, then each protocol over the skin (or
    gel top) of ``Phantom.from_spine``."""
    spine = sample_spine(3, spacing_m=0.002)
    phantom = Phantom.from_spine(spine, kind=kind, spacing_m=0.002)
    sim = RobotSim(phantom, T_probe_image=np.eye(4))
    for protocol in PROTOCOLS:
        start, end = operator_points(spine, protocol, rng=3)
        sw = sim.follow(make(protocol, start, end), speed_m_s=0.02)
        check_sweep_quality(sw)


def test_sagittal_segment_turns_the_probe(flat_robot):
    traj = Trajectory(np.array([[0.0, 0.03, 0.0], [0.0, -0.03, 0.0], [0.04, -0.03, 0.0]]),
                      ("transverse", "sagittal"))
    sw = flat_robot.follow(traj, speed_m_s=0.02)
    check_sweep_quality(sw)
    last = sw.T_world_probe[-1, :3, :3]
    assert last[1, 0] > 0.99  # probe x (the array) along world y: sagittal image plane


def test_calibration_error_moves_the_physical_probe_not_the_tracked_one(robot_over):
    err = np.eye(4)
    err[:3, 3] = [0.004, 0.0, 0.0]  # the probe is mounted 4 mm off along its array axis
    sim = robot_over(gel_top, kind="phantom", calibration_error=err)
    sw = sim.follow(linear([0.0, 0.02, 0.0], [0.0, -0.02, 0.0]), speed_m_s=0.02)
    check_sweep_quality(sw)
    tip = sim.data.xpos[sim.model.body("probe_tip").id]
    tracked = sw.T_world_probe[-1]
    offset = tracked[:3, :3].T @ (tip - tracked[:3, 3])
    assert offset[0] == pytest.approx(0.004, abs=5e-4)


def test_tracking_noise_has_the_requested_spread(flat_robot):
    traj = linear([0.0, 0.02, 0.0], [0.0, -0.02, 0.0])
    clean = flat_robot.follow(traj, speed_m_s=0.02)
    noisy = flat_robot.follow(traj, speed_m_s=0.02, tracking_noise_m=0.001,
                           tracking_noise_rad=0.01, rng=3)
    dp = noisy.T_world_probe[:, :3, 3] - clean.T_world_probe[:, :3, 3]
    assert np.std(dp) == pytest.approx(0.001, rel=0.25)
    np.testing.assert_allclose(noisy.T_world_image, noisy.T_world_probe)
    assert noisy.path_error_rms_m < PATH_RMS_M  # errors are of the true motion


# ---------------------------------------------------------------------- safety
def test_unexpected_obstacle_stops_at_the_force_limit(flat_robot):
    """The planner's map misses a 2 cm step in the skin: the probe runs into it."""
    sim = flat_robot
    hm = sim.heightmap
    ys = hm.y0_m + hm.spacing_m * np.arange(hm.shape[0])
    wrong = hm.heights_m - 0.02 * (ys < -0.01)[:, None]
    sim.heightmap = dataclasses.replace(hm, heights_m=wrong)
    try:
        sw = sim.follow(linear([0.0, 0.02, 0.0], [0.0, -0.05, 0.0]), speed_m_s=0.02)
    finally:
        sim.heightmap = hm
    assert sw.stopped_reason == "force_limit"
    assert sw.n_frames > 0 and sw.times_s[-1] < 3.0


def test_skin_falling_away_reports_lost_contact(flat_robot):
    """The planner believes the skin rises 5 cm over y = -0.01..-0.03 m; it does not."""
    sim = flat_robot
    hm = sim.heightmap
    ys = hm.y0_m + hm.spacing_m * np.arange(hm.shape[0])
    ramp = np.clip((-0.01 - ys) / 0.02, 0.0, 1.0)
    sim.heightmap = dataclasses.replace(hm, heights_m=hm.heights_m + 0.05 * ramp[:, None])
    try:
        sw = sim.follow(linear([0.0, 0.02, 0.0], [0.0, -0.05, 0.0]), speed_m_s=0.02)
    finally:
        sim.heightmap = hm
    assert sw.stopped_reason == "contact_lost"
    assert not sw.in_contact[-1]


# ------------------------------------------------------------ compiled loop
def _run_both(sim, run):
    """``run(sim)`` with the compiled control loop and with the Python one."""
    out = []
    for compiled in (True, False):
        sim.compiled = compiled
        try:
            out.append(run(sim))
        finally:
            sim.compiled = True
    return out


@numba.njit
def _numba_matvec(A, x):
    return A @ x


def _same_blas() -> bool:
    """Whether numba's matmul calls BLAS kernels that round as NumPy's do (both use
    OpenBLAS here; other builds may differ in the last bit)."""
    rng = np.random.default_rng(0)
    A, x = rng.normal(size=(6, 12)), rng.normal(size=12)
    return bool(np.array_equal(_numba_matvec(A, x), A @ x))


def _assert_same_sweep(a, b):
    """Bit for bit where the BLAS builds agree (the evaluation downstream amplifies
    rounding, docs/results.md), else to rounding."""
    assert a.stopped_reason == b.stopped_reason and a.n_frames == b.n_frames
    atol = 0.0 if _same_blas() else 1e-9
    np.testing.assert_allclose(a.qpos, b.qpos, rtol=0, atol=atol)
    np.testing.assert_allclose(a.forces, b.forces, rtol=0, atol=1e3 * atol)
    assert abs(a.force_max_n - b.force_max_n) <= 1e3 * atol
    assert abs(a.max_torque_ratio - b.max_torque_ratio) <= atol
    assert a.sim_time_s == b.sim_time_s


@pytest.mark.skipif(not control_kernel.available(), reason="no compiled control loop here")
def test_compiled_loop_computes_what_the_python_loop_does(patient_sim, flat_robot):
    """Sweeps, a fan that continues in contact, a force-limit stop and a lost contact:
    the same frames, forces, faults and step counts, bit for bit."""

    def sweep_and_fan(sim):
        sw = sim.follow(zigzag([-0.02, 0.02, 0.0], [0.02, -0.02, 0.0]), speed_m_s=0.03)
        return sw, sim.tilt_sweep(0.3, rate_rad_s=1.0)

    for a, b in zip(*_run_both(patient_sim, sweep_and_fan), strict=True):
        _assert_same_sweep(a, b)
    hm = flat_robot.heightmap
    ys = hm.y0_m + hm.spacing_m * np.arange(hm.shape[0])
    for wrong in (hm.heights_m - 0.02 * (ys < -0.01)[:, None],  # a step: force limit
                  hm.heights_m + 0.05 * np.clip((-0.01 - ys) / 0.02, 0, 1)[:, None]):
        flat_robot.heightmap = dataclasses.replace(hm, heights_m=wrong)
        try:
            a, b = _run_both(flat_robot, lambda s: s.follow(
                linear([0.0, 0.02, 0.0], [0.0, -0.05, 0.0]), speed_m_s=0.02))
        finally:
            flat_robot.heightmap = hm
        assert a.stopped_reason in ("force_limit", "contact_lost")
        _assert_same_sweep(a, b)


# ------------------------------------------------------------------- bad input
def test_nan_waypoint_is_rejected():
    with pytest.raises(ValueError, match="waypoint 1 is not finite"):
        Trajectory(np.array([[0.0, 0.0, 0.0], [np.nan, 0.1, 0.0]]), ("transverse",))
    with pytest.raises(ValueError, match="orientation"):
        Trajectory(np.array([[0.0, 0.0, 0.0], [0.0, 0.1, 0.0]]), ("oblique",))


def test_off_body_and_unreachable_waypoints_are_rejected(flat_robot, wide_sim, robot_over):
    with pytest.raises(ValueError, match="waypoint 1 .* off the back surface"):
        flat_robot.follow(linear([0.0, 0.0, 0.0], [0.0, 0.9, 0.0]))
    # Two gel blocks with a 4 cm gap between them: both ends on a block, the path not.
    blocks = [grid_surface_mesh(gel_top, 0.1, 0.08).apply_translation([0, dy, 0])
              for dy in (-0.1, 0.1)]
    split = robot_over(phantom_kw=dict(mesh=trimesh.util.concatenate(blocks)))
    with pytest.raises(ValueError, match="segment 0 leaves the body"):
        split.follow(linear([0.0, 0.1, 0.0], [0.0, -0.1, 0.0]))
    with pytest.raises(ValueError, match="out of the robot's reach"):
        wide_sim.follow(linear([0.0, 0.0, 0.0], [0.0, 0.85, 0.0]))


def test_out_of_reach_is_unreachable_error_and_bad_input_a_plain_value_error(flat_robot,
                                                                             wide_sim):
    """Callers tell "the arm cannot get there" from "the call is wrong": the first is an
    UnreachableError (still a ValueError for older callers), the second is not."""
    with pytest.raises(UnreachableError, match="out of the robot's reach"):
        wide_sim.follow(linear([0.0, 0.0, 0.0], [0.0, 0.85, 0.0]))
    assert issubclass(UnreachableError, ValueError)
    traj = linear([0.0, 0.02, 0.0], [0.0, -0.02, 0.0])
    for bad_call in (lambda: flat_robot.follow(traj, speed_m_s=float("nan")),
                     lambda: flat_robot.follow(traj, force_limit_n=4.0),
                     lambda: flat_robot.follow(np.zeros((2, 3))),
                     lambda: flat_robot.follow(linear([0.0, 0.0, 0.0], [0.0, 0.9, 0.0]))):
        with pytest.raises(ValueError) as err:
            bad_call()
        assert not isinstance(err.value, UnreachableError), err.value


def test_bad_arguments_are_rejected(flat_robot, surface_phantom):
    traj = linear([0.0, 0.02, 0.0], [0.0, -0.02, 0.0])
    for kwargs, match in [({"speed_m_s": float("nan")}, "speed_m_s"),
                          ({"speed_m_s": -0.01}, "speed_m_s"),
                          ({"frame_rate_hz": 0.0}, "frame_rate_hz"),
                          ({"force_limit_n": 4.0}, "force_limit_n"),
                          ({"tracking_noise_m": -1.0}, "tracking noise")]:
        with pytest.raises(ValueError, match=match):
            flat_robot.follow(traj, **kwargs)
    with pytest.raises(ValueError, match="Trajectory"):
        flat_robot.follow(np.zeros((2, 3)))
    ph = surface_phantom(gel_top)
    with pytest.raises(ValueError, match="control_hz"):
        RobotSim(ph, T_probe_image=np.eye(4), control_hz=100.0)
    with pytest.raises(ValueError, match="T_ee_probe"):
        RobotSim(ph, T_probe_image=np.eye(4), T_ee_probe=np.ones((4, 4)))
    with pytest.raises(ValueError, match="back_surface"):
        RobotSim(dataclasses.replace(ph, back_surface=None), T_probe_image=np.eye(4))


def test_continued_segments_stay_in_contact_without_a_new_approach(patient_sim):
    """Two segments in a row with continue_contact: the second starts where the first
    ended, needs no settling, and holds force, path and orientation as well."""
    first = Trajectory(np.array([[0.0, 0.04, 0.0], [0.0, 0.0, 0.0]]), ("transverse",))
    second = Trajectory(np.array([[0.0, 0.0, 0.0], [0.0, -0.04, 0.0]]), ("transverse",))
    a = patient_sim.follow(first, speed_m_s=0.02, continue_contact=True)
    b = patient_sim.follow(second, speed_m_s=0.02, continue_contact=True)
    fresh = patient_sim.follow(second, speed_m_s=0.02)
    for sw in (a, b, fresh):
        check_sweep_quality(sw)
    # Continuing skips the approach and the settling: less simulated time, same motion.
    assert b.sim_time_s < fresh.sim_time_s - 0.2
    assert b.n_frames == fresh.n_frames
    np.testing.assert_allclose(b.T_world_probe[0, :3, 3], a.T_world_probe[-1, :3, 3], atol=2e-3)
    # A segment that starts elsewhere, or turns the probe, starts afresh (at rest above).
    turned = Trajectory(np.array([[0.0, -0.04, 0.0], [0.0, -0.06, 0.0]]), ("sagittal",))
    c = patient_sim.follow(turned, speed_m_s=0.02, continue_contact=True)
    check_sweep_quality(c)
    assert c.sim_time_s == pytest.approx(patient_sim.follow(turned, speed_m_s=0.02).sim_time_s)


@pytest.mark.parametrize("tilt_deg", [25.0, -30.0])
def test_tilt_sweep_fans_in_place_under_force(patient_sim, tilt_deg):
    """A fan rocks the probe about its array axis to the asked angle and back, in
    contact at about 5 N, without sliding across the skin, and can be continued."""
    seg = Trajectory(np.array([[0.0, 0.02, 0.0], [0.0, 0.0, 0.0]]), ("transverse",))
    before = patient_sim.follow(seg, speed_m_s=0.02)
    fan = patient_sim.tilt_sweep(np.deg2rad(tilt_deg), frame_rate_hz=30.0)
    assert fan.stopped_reason is None and fan.in_contact.all()
    assert 4.0 < fan.force_min_n and fan.force_max_n < 6.5
    R0 = before.T_world_probe[-1, :3, :3]
    # angle about the probe's array axis (x), relative to the pose before the fan
    rel = np.einsum("ji,njk->nik", R0, fan.T_world_probe[:, :3, :3])
    about_x = np.degrees(np.arctan2(rel[:, 2, 1], rel[:, 1, 1]))
    peak = about_x[np.argmax(np.abs(about_x))]
    assert peak == pytest.approx(tilt_deg, abs=1.5)
    assert abs(about_x[-1]) < 1.5 and np.abs(rel[:, 0, 0] - 1).max() < 2e-3  # x stays put
    # transverse probe: a positive tilt points the beam cranially (world +y)
    dz_y = fan.T_world_probe[:, 1, 2] - R0[1, 2]
    assert np.sign(dz_y[np.argmax(np.abs(dz_y))]) == np.sign(tilt_deg)
    slide = np.linalg.norm(fan.T_world_probe[:, :2, 3] - before.T_world_probe[-1, :2, 3], axis=1)
    assert slide.max() < 3e-3
    after = patient_sim.follow(Trajectory(np.array([[0.0, 0.0, 0.0], [0.0, -0.02, 0.0]]),
                                          ("transverse",)), speed_m_s=0.02,
                               continue_contact=True)
    check_sweep_quality(after)
    assert after.sim_time_s < 1.5  # went on in contact, no new approach


def test_tilt_sweep_rejects_bad_input(patient_sim, flat_robot):
    seg = Trajectory(np.array([[0.0, 0.02, 0.0], [0.0, 0.0, 0.0]]), ("transverse",))
    patient_sim.follow(seg, speed_m_s=0.02)
    for bad in (0.0, MAX_TILT_RAD + 0.01, float("nan")):
        with pytest.raises(ValueError, match="tilt_rad"):
            patient_sim.tilt_sweep(bad)
    with pytest.raises(ValueError, match="rate_rad_s"):
        patient_sim.tilt_sweep(0.3, rate_rad_s=0.0)
    fresh = RobotSim(flat_robot.phantom, T_probe_image=np.eye(4))
    with pytest.raises(ValueError, match="steady contact"):
        fresh.tilt_sweep(0.3)
