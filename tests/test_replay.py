"""Replay with overlay on a small bone-block phantom; 3D view, video and .rrd outputs."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from agents.render3d import qualitative_figure
from agents.replay import ScanRecord, overlay_echo_distances_m, replay
from agents.rerun_scan import ScanRecording
from envs.render.rerun_log import verify_rrd
from envs.render.robot_video import write_video
from envs.render.scene import fan_outline_m
from envs.render.spine_view import SpineView
from envs.world.robot import RobotSim, Trajectory
from envs.world.ultrasound import CurvilinearProbe

PROBE = CurvilinearProbe(n_lines=64, n_samples=128, image_shape=(128, 128))


@pytest.fixture(scope="module")
def scene(gel_block_phantom):
    """A replay of a 24 mm transverse sweep over the L3 block of ``gel_block_phantom``."""
    phantom, mesh = gel_block_phantom
    sim = RobotSim(phantom, T_probe_image=PROBE.T_probe_image)
    traj = Trajectory(np.array([[0.0, 0.012, 0.0], [0.0, -0.012, 0.0]]), ("transverse",))
    record = ScanRecord(traj, shapes={"L3": mesh}, completion_source="truth",
                        speed_m_s=0.02, frame_rate_hz=20.0)
    result = replay(sim, phantom, record, probe=PROBE)
    return sim, phantom, mesh, record, result


def test_replay_frames_and_timings(scene):
    sim, _, _, _, result = scene
    n = result.sweep.n_frames
    assert n >= 15 and len(result.frames) == n
    assert result.sweep.stopped_reason is None
    f = result.frames[n // 2]
    assert f.image.shape == PROBE.image_shape and f.rgb.shape == (*PROBE.image_shape, 3)
    assert f.in_contact and "L3" in f.contours
    assert abs(f.force_n - 5.0) < 1.0
    assert np.allclose(f.T_world_image, f.T_world_probe @ PROBE.T_probe_image)
    tm = result.timings_s
    assert tm["n_frames"] == n and tm["frames_per_s"] > 0 and tm["overlay_ms_per_frame"] > 0
    assert tm["total"] >= tm["robot"] + tm["bmode"] + tm["overlay"] - 1e-6


def test_overlay_lies_on_the_true_bone_echo(scene):
    d = overlay_echo_distances_m(scene[4].frames, PROBE)
    assert len(d) > 100
    assert np.median(d) < 1.0e-3  # metres; the issue asks for <= 2 mm


def test_replay_rejects_bad_input(scene):
    sim, phantom, mesh, record, _ = scene
    with pytest.raises(ValueError, match="ScanRecord"):
        replay(sim, phantom, object())
    with pytest.raises(ValueError, match="T_probe_image"):
        replay(sim, phantom, record, probe=CurvilinearProbe())
    with pytest.raises(ValueError, match="empty"):
        replay(sim, phantom, ScanRecord(record.trajectory, shapes={}), probe=PROBE)


@pytest.mark.slow
def test_spine_view_draws_surfaces_points_and_the_live_image(scene):
    sim, _, mesh, _, result = scene
    f = result.frames[len(result.frames) // 2]
    pts = trimesh.sample.sample_surface(mesh, 400, seed=0)[0]
    with SpineView(sim, PROBE, completed={"L3": mesh}, truth={"L3": mesh}, width=160,
                   height=120) as sv:
        dark = sv.render(f.qpos, f.T_world_probe, np.zeros(PROBE.image_shape, np.uint8))
        bright = sv.render(f.qpos, f.T_world_probe, np.full(PROBE.image_shape, 255, np.uint8))
        dotted = sv.render(f.qpos, f.T_world_probe, None, points_m=pts + [0, 0, 0.02])
        with pytest.raises(ValueError, match="image must be"):
            sv.render(f.qpos, f.T_world_probe, np.zeros((3, 3), np.uint8))
        with pytest.raises(ValueError, match="T_world_probe"):
            sv.render(f.qpos, np.eye(3), None)
    assert dark.shape == (120, 160, 3) and dark.dtype == np.uint8
    # the image plane carries the texture: a white image brightens the fan's pixels
    changed = np.abs(bright.astype(int) - dark).sum(axis=2) > 30
    assert changed.sum() > 100
    # the completed L3 in its level colour (yellow: red and green high, blue low)
    r, g, b = (bright[..., i].astype(int) for i in range(3))
    assert ((r > 120) & (g > 110) & (b < 0.6 * g)).sum() > 50
    assert np.abs(dotted.astype(int) - dark).sum() > 0  # the points are drawn
    with SpineView(sim, PROBE, completed={"L3": mesh}, partial_m=pts + [0, 0, 0.02],
                   width=160, height=120) as sv:
        baked = sv.render(f.qpos, f.T_world_probe, np.zeros(PROBE.image_shape, np.uint8))
    r, g, b = (baked[..., i].astype(int) for i in range(3))
    assert ((r > 150) & (g < 80) & (b < 80)).sum() > 20  # the red observed points
    with pytest.raises(ValueError, match="completed surfaces"):
        SpineView(sim, PROBE)
    loop = fan_outline_m(f.T_world_probe, PROBE)
    assert np.allclose(loop[0], loop[-1]) and loop.shape[1] == 3


@pytest.mark.slow
def test_rrd_and_video_load_back(scene, tmp_path):
    import imageio.v2 as imageio  # optional: imageio's ffmpeg reader (viz extra)

    _, _, mesh, record, result = scene
    rec = ScanRecording(tmp_path / "scan.rrd")
    rec.log_scene({"L3": mesh}, {"L3": np.asarray(mesh.vertices)},
                  {"L3": np.asarray(mesh.vertices)}, record.completion_source)
    for f in result.frames[:5]:
        rec.log_frame(f, PROBE)
    path = rec.close()
    listing = verify_rrd(path)
    for entity in ("/bmode/image", "/world/probe", "/bmode/contours/L3", "/world/truth/L3"):
        assert entity in listing
    video = write_video([f.rgb for f in result.frames[:6]], tmp_path / "r.mp4", fps=10)
    with imageio.get_reader(video) as reader:
        first = reader.get_data(0)
    assert first.shape[:2] == (128, 128)
    qualitative_figure(tmp_path / "q.png", {"L3": pts_of(mesh)}, {"L3": pts_of(mesh)},
                       {"L3": pts_of(mesh)})
    assert imageio.imread(tmp_path / "q.png").ndim == 3
    with pytest.raises(ValueError, match="rrd"):
        ScanRecording(tmp_path / "scan.txt")


def pts_of(mesh) -> np.ndarray:
    return trimesh.sample.sample_surface(mesh, 300, seed=0)[0]


def test_spawn_starts_the_viewer_and_streams_to_it(tmp_path, monkeypatch):
    """--spawn: the viewer process is started and gets a live gRPC sink beside the file.
    (The viewer and its socket are replaced by a record of the calls and a second file.)"""
    import rerun as rr  # optional: rerun-sdk (viz extra)

    calls = []
    monkeypatch.setattr(rr.RecordingStream, "spawn",
                        lambda self, **kw: calls.append(("spawn", kw)))
    monkeypatch.setattr(rr, "GrpcSink", lambda *a, **kw: rr.FileSink(str(tmp_path / "live.rrd")))
    rec = ScanRecording(tmp_path / "scan.rrd", spawn=True)
    rec.log_scene(completion={"L3": np.zeros((10, 3))})
    path = rec.close()
    assert calls == [("spawn", {"connect": False})]
    assert "/world/completion/L3" in verify_rrd(path)
    assert "/world/completion/L3" in verify_rrd(tmp_path / "live.rrd")
    with pytest.raises(ValueError, match="spawn"):
        ScanRecording(None, spawn=False)
