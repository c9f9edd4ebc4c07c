"""Replay a finished scan: the robot repeats its trajectory under force control while the
completed vertebrae are drawn on every live B-mode frame (the paper's real-time view).

A :class:`ScanRecord` is what the first pass leaves: its trajectory and sweep settings,
the completed shape per level (and the partial clouds it came from). :func:`iter_replay`
runs the trajectory again on the :class:`envs.world.robot.RobotSim`, simulates each live frame
at the *physical* probe pose (the calibrated pose times the calibration error) and
overlays the shapes at the *tracked* pose, as a real system would; it yields the frames
chunk by chunk. :func:`replay` collects them with per-stage timings.

World frame (DESIGN.md), metres; images: rows depth, columns lateral.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from envs.render.overlay import Overlay, echo_distances_m
from envs.world.ultrasound import CurvilinearProbe, simulate_bmode


@dataclass
class ScanRecord:
    """A finished scan, enough to repeat it and show its result.

    Attributes:
        trajectory: the :class:`envs.world.robot.Trajectory` that was swept.
        shapes: level -> completed shape (``(N, 3)`` world metres cloud or a trimesh).
        partial: level -> (M, 3) world metres observed points of that level (may be
            empty).
        crops: level -> (K, 3) world metres, the completion's input: the level's
            points with the neighbours' points inside its box (empty when unknown).
        completion_source: what made ``shapes`` (``"network"``, ``"truth"``, ...);
            shown in every output so the truth is never passed off as a completion.
        speed_m_s, frame_rate_hz, force_n: the sweep settings (m/s, Hz, N).
        sweep: the first pass's :class:`envs.world.robot.Sweep`, when kept.
    """

    trajectory: object
    shapes: dict
    partial: dict = field(default_factory=dict)
    crops: dict = field(default_factory=dict)
    completion_source: str = "network"
    speed_m_s: float = 0.01
    frame_rate_hz: float = 20.0
    force_n: float = 5.0
    sweep: object = None


@dataclass
class ReplayFrame:
    """One live frame of the replay.

    Attributes:
        index: frame number; time_s: time (s) since the motion started.
        image: (H, W) uint8 B-mode; rgb: (H, W, 3) uint8 with the contours drawn.
        contours: level -> pixel segments (M, 2, 2) or section points (K, 2).
        T_world_image: (4, 4) tracked image pose (pixels -> world metres).
        T_world_probe: (4, 4) tracked probe pose; qpos: (7,) joint angles (rad).
        force_n: measured axial force (N); in_contact: the image is coupled.
        bone_depth_m: (n_lines,) true first bone hit per scan line (m), NaN none.
    """

    index: int
    time_s: float
    image: np.ndarray
    rgb: np.ndarray
    contours: dict
    T_world_image: np.ndarray
    T_world_probe: np.ndarray
    qpos: np.ndarray
    force_n: float
    in_contact: bool
    bone_depth_m: np.ndarray


@dataclass
class ReplayResult:
    """All frames of a replay and where the time went.

    Attributes:
        frames: the :class:`ReplayFrame` list (empty with ``keep_frames=False``).
        sweep: the replay's :class:`envs.world.robot.Sweep`.
        timings_s: wall seconds of ``robot``, ``bmode``, ``overlay`` (totals), and
            ``total``; ``n_frames``; ``frames_per_s`` (frames / total) and
            ``overlay_ms_per_frame``.
    """

    frames: list
    sweep: object
    timings_s: dict


def physical_probe_poses(sim, sweep) -> np.ndarray:
    """(N, 4, 4) where the probe really was: ``T_world_base @ T_base_ee @ T_ee_probe @
    calibration_error`` (the tracked poses leave out the calibration error and add
    tracking noise)."""
    return sim.T_world_base @ sweep.T_base_ee @ sim.T_ee_probe @ sim.calibration_error


def iter_replay(sim, phantom, record: ScanRecord, overlay: Overlay | None = None, probe=None,
                *, chunk_frames: int = 8, device: str | None = "cpu", seed: int = 0,
                timings: dict | None = None) -> Iterator[ReplayFrame]:
    """Repeat ``record.trajectory`` with the robot and yield live frames with overlay.

    Args:
        sim: the :class:`envs.world.robot.RobotSim` over ``phantom``.
        phantom: the :class:`envs.world.phantom.Phantom` imaged.
        record: the finished scan.
        overlay: drawing of the shapes; default ``Overlay(record.shapes)`` on the fan.
        probe: :class:`envs.world.ultrasound.CurvilinearProbe` (default geometry when None);
            its ``T_probe_image`` must be the robot's.
        chunk_frames: frames simulated together (batching pays off on every device).
        device: torch device of the simulator.
        seed: speckle seed.
        timings: a dict that receives the running stage totals (s).

    Raises:
        ValueError: a bad record, or a probe whose image map differs from the robot's.
    """
    if not isinstance(record, ScanRecord):
        raise ValueError(f"record must be a ScanRecord, got {type(record).__name__}")
    if int(chunk_frames) < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
    probe = CurvilinearProbe() if probe is None else probe
    if not np.allclose(probe.T_probe_image, sim.T_probe_image):
        raise ValueError("the probe's T_probe_image differs from the robot's: the overlay "
                         "would be drawn at the wrong pixels")
    if overlay is None:
        if not record.shapes:
            raise ValueError("record.shapes is empty: nothing to overlay")
        overlay = Overlay(record.shapes, fan_mask=probe.fan_mask)
    tm = timings if timings is not None else {}
    for k in ("robot", "bmode", "overlay"):
        tm.setdefault(k, 0.0)
    t0 = time.perf_counter()
    sweep = sim.follow(record.trajectory, speed_m_s=record.speed_m_s,
                       frame_rate_hz=record.frame_rate_hz, force_n=record.force_n)
    tm["robot"] += time.perf_counter() - t0
    tm["sweep"] = sweep
    phys = physical_probe_poses(sim, sweep)
    for a in range(0, sweep.n_frames, int(chunk_frames)):
        b = min(sweep.n_frames, a + int(chunk_frames))
        t0 = time.perf_counter()
        res = simulate_bmode(phantom, phys[a:b], probe, seed=seed, device=device,
                             chunk_frames=int(chunk_frames))
        tm["bmode"] += time.perf_counter() - t0
        for j in range(b - a):
            i = a + j
            t0 = time.perf_counter()
            fo = overlay.draw(res.images[j], sweep.T_world_image[i])
            tm["overlay"] += time.perf_counter() - t0
            yield ReplayFrame(index=i, time_s=float(sweep.times_s[i]), image=res.images[j],
                              rgb=fo.rgb, contours=fo.contours,
                              T_world_image=sweep.T_world_image[i],
                              T_world_probe=sweep.T_world_probe[i], qpos=sweep.qpos[i],
                              force_n=float(sweep.forces[i]),
                              in_contact=bool(res.in_contact[j]),
                              bone_depth_m=res.bone_depth_m[j])


def replay(sim, phantom, record: ScanRecord, overlay: Overlay | None = None, probe=None, *,
           chunk_frames: int = 8, device: str | None = "cpu", seed: int = 0,
           keep_frames: bool = True,
           on_frame: Callable[[ReplayFrame], None] | None = None) -> ReplayResult:
    """Run :func:`iter_replay` to the end; ``on_frame`` sees every frame as it comes
    (e.g. a live viewer). Returns the frames (unless ``keep_frames`` is False) and the
    timings."""
    tm: dict = {}
    frames = []
    t0 = time.perf_counter()
    for fr in iter_replay(sim, phantom, record, overlay, probe, chunk_frames=chunk_frames,
                          device=device, seed=seed, timings=tm):
        if on_frame is not None:
            on_frame(fr)
        if keep_frames:
            frames.append(fr)
    total = time.perf_counter() - t0
    sweep = tm.pop("sweep")
    n = int(sweep.n_frames)
    tm.update(total=total, n_frames=n, frames_per_s=n / total if total > 0 else float("nan"),
              overlay_ms_per_frame=1e3 * tm["overlay"] / max(n, 1))
    return ReplayResult(frames=frames, sweep=sweep, timings_s=tm)


def overlay_echo_distances_m(frames: list[ReplayFrame], probe=None) -> np.ndarray:
    """Distances (m) from every live frame's true bone echoes (scan lines in contact)
    to the drawn contours, all frames pooled (see :func:`envs.render.overlay.echo_distances_m`)."""
    probe = CurvilinearProbe() if probe is None else probe
    parts = [echo_distances_m(f.contours, f.bone_depth_m, probe) for f in frames if f.in_contact]
    parts = [p for p in parts if len(p)]
    return np.concatenate(parts) if parts else np.zeros(0)
