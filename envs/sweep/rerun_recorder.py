"""``RerunRecorder``: a Gymnasium wrapper that records every episode of a sweep env to
a rerun file (.rrd).

Per acquired frame (timelines ``frame``, a count over the whole recording, ``time``,
scan time in seconds added up over the recording's episodes, and ``step``, the step
that acquired it, a count over the recording): the B-mode image (``bmode/image``), the
probe pose (``world/probe``, with the image plane's outline), the B-mode as a texture
on its image plane (``world/image_plane``), the axial force (``force``, N). Per step
(timeline ``step``, a count over the recording): the compounded surface points
(``world/partial``, coloured by level), the completed vertebrae as surfaces in their
level colours (``world/completion_mesh/<level>``, meshed by
:func:`envs.render.cloud_mesh.mesh_cloud` whenever a level's estimate is new),
the reward and its terms (``reward/*``), the total quality and each level's CD and F1
(``metrics/<level>/*``). Per episode: the patient's true vertebra meshes, translucent
(``world/truth/<level>``), and a text line (``episode``: patient, protocol, seed; at
the end the end reason and the final figures), logged at the episode's first step,
where the previous patient's shapes are cleared.

The file is written to a temporary name and renamed into place by :meth:`close`
(``env.close()`` closes it). World frame of DESIGN.md, metres. rerun-sdk is optional
(the ``viz`` extra). Recording costs a second B-mode simulation of every frame (for
display only) and the meshing; the episode itself computes exactly what it would
unrecorded.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from envs.core.labels import LUMBAR
from envs.render.cloud_mesh import mesh_cloud
from envs.render.overlay import LEVEL_COLORS
from envs.render.rerun_log import RerunFile, rr

_OTHER = (170, 170, 170)


class RerunRecorder(gym.Wrapper):
    """Record the wrapped sweep env's episodes to ``path`` (an ``.rrd`` file).

    Args:
        env: a :class:`envs.sweep.env.LumbarSweepEnv`, possibly wrapped (e.g. by
            ``gym.make``'s TimeLimit).
        path: output ``.rrd``.
        truth: also log the true vertebra meshes (translucent), when the patient has them.
        textured_plane: log the B-mode as a texture on its image plane per frame.
        spawn: also stream to a live viewer.
    """

    def __init__(self, env: gym.Env, path: Path | str, *, truth: bool = True,
                 textured_plane: bool = True, spawn: bool = False) -> None:
        super().__init__(env)
        if not hasattr(env.unwrapped, "keep_frames"):
            raise ValueError(f"RerunRecorder records a LumbarSweepEnv, got "
                             f"{type(env.unwrapped).__name__}")
        self.file = RerunFile(path, spawn=spawn)
        self.truth, self.textured_plane = bool(truth), bool(textured_plane)
        self.env.unwrapped.keep_frames = True
        self.frame_count = self.step_count = self.episode_count = 0
        self._episode_seed: int | None = None
        self._time0 = 0.0  # scan time of the episodes before this one (s)
        self._meshed: dict = {}  # level -> the LevelEstimate last meshed and logged

    @property
    def path(self) -> Path | None:
        return self.file.path

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        base = self.env.unwrapped
        if base.patient is not None:  # an episode before: its scan time is behind us
            self._time0 += float(base.scan_time_s)
        obs, info = self.env.reset(seed=seed, options=options)
        self.episode_count += 1
        self._episode_seed = seed
        self._meshed = {}
        self._log_episode_start(info)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.step_count += 1
        self._at_step()
        self._log_frames()
        self._log_step(float(reward), info)
        if terminated or truncated:
            self._log_episode_end(info)
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        try:
            self.file.close()
        finally:
            super().close()

    # ------------------------------------------------------------------ logging
    def _at_step(self) -> None:
        self.file.rec.set_time("step", sequence=self.step_count)

    def _log_episode_start(self, info: dict) -> None:
        """At the episode's first step (the previous episode keeps its last one): the
        last patient's shapes cleared, this patient's true meshes, a text line."""
        base, r = self.env.unwrapped, rr()
        self.file.rec.set_time("step", sequence=self.step_count + 1)
        self.file.rec.set_time("frame", sequence=self.frame_count)
        self.file.rec.set_time("time", duration=self._time0)
        self.file.rec.log("episode", r.TextLog(
            f"episode {self.episode_count}: patient {info['patient']}, protocol "
            f"{info['protocol']}, seed {self._episode_seed}"))
        for lv in LUMBAR:
            for base_path in ("world/completion_mesh", "world/truth"):
                self.file.rec.log(f"{base_path}/{lv}", r.Clear(recursive=False))
        self.file.rec.log("world/partial", r.Clear(recursive=False))
        spine = getattr(base.patient.phantom, "spine", None)
        if self.truth and spine is not None:
            meshes = {lv: m for lv, m in spine.meshes.items() if lv in LUMBAR}
            self.file.log_meshes("world/truth", meshes, alpha=70)

    def _log_frames(self) -> None:
        """The frames the step acquired, on the ``frame`` and ``time`` timelines (and
        the step's ``step``)."""
        base = self.env.unwrapped
        log = base.step_frames
        if log is None:
            return
        rec = self.file.rec
        for i in range(len(log)):
            rec.set_time("frame", sequence=self.frame_count)
            rec.set_time("time", duration=self._time0 + float(log.time_s[i]))
            self.file.log_probe(log.T_world_probe[i], base.probe)
            self.file.log_bmode(log.images[i])
            if self.textured_plane:
                self.file.log_image_plane(log.images[i], log.T_world_probe[i], base.probe)
            self.file.log_scalar("force", log.force_n[i])
            self.frame_count += 1

    def _log_step(self, reward: float, info: dict) -> None:
        base = self.env.unwrapped
        est = base.estimate
        if len(est.points_m):
            colors = np.array([LEVEL_COLORS.get(LUMBAR[k - 1], _OTHER) if 1 <= k <= 5
                               else _OTHER for k in est.labels], np.uint8)
            self.file.log_points("world/partial", est.points_m, colors, radius_m=0.0006)
        meshes = {}
        for name, level in est.levels.items():  # every estimate not yet drawn
            if self._meshed.get(name) is level:
                continue
            self._meshed[name] = level
            try:
                meshes[name] = mesh_cloud(level.completion_m)
            except ValueError:  # too few points to mesh: keep the level's last surface
                continue
        self.file.log_meshes("world/completion_mesh", meshes)
        for key, value in (("reward/total", reward), ("reward/quality", info["reward_quality"]),
                           ("reward/path", info["reward_path"]), ("quality", info["quality"]),
                           ("path_m", info["path_m"])):
            self.file.log_scalar(key, value)
        for lv, m in info["levels"].items():
            for key in ("cd", "f1"):
                if np.isfinite(m[key]):
                    self.file.log_scalar(f"metrics/{lv}/{key}", m[key])

    def _log_episode_end(self, info: dict) -> None:
        final = info.get("final", {})
        figures = ", ".join(f"{k} {float(final[k]):.3g}" for k in ("cd", "f1", "path_m", "return")
                            if k in final and np.isfinite(float(final[k])))
        self.file.rec.log("episode", rr().TextLog(
            f"episode {self.episode_count} ended ({info['end_reason']}): {figures}"))
