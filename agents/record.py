"""Export scans as a LeRobot dataset: every frame the probe acquired, with its B-mode
image, probe pose, force, joints and the action of its step.

    python -m agents.record --policy linear --patients 2 --out /tmp/robous_dataset
    python -m agents.record --policy linear,u_shape,zigzag --patients 2 --out DIR
    python -m agents.record --policy runs/ppo/best.zip --patients 4 --perception learned --out DIR

Each policy of ``--policy`` (comma-separated: ``linear``, ``u_shape``, ``zigzag``,
``linear_fan`` (:class:`agents.scripted.FanFirst`) or one PPO checkpoint ``PATH.zip``
with its ``.json`` sidecar) scans each of ``--patients`` held-out synthetic patients
(seeds from :data:`agents.evaluate.EVAL_SEED0`, which no network was trained on) with
reset seed ``--seed``, exactly as ``python -m agents.evaluate`` runs them
(:func:`agents.evaluate.build_eval`, :func:`agents.rollout.named_episode`): one episode
per (patient, policy), all in one dataset. With a checkpoint, every episode runs under
the env settings of its sidecar (``env_kwargs``) and the PPO episode starts from the
operator points of its ``start_protocol``, as in the evaluation. Needs the ``dataset``
extra (pyarrow, imageio-ffmpeg).

Format: LeRobotDataset v3.0 (lerobot 0.4's layout), written by
:class:`agents.lerobot_dataset.LeRobotWriter` (the lerobot package itself cannot be
installed beside this project; see that module), read back by
:func:`agents.lerobot_dataset.load_lerobot_dataset`. ``robot_type`` ``"kuka_iiwa14"``;
``fps`` is the nominal frame rate ``speed_m_s / frame_spacing_m`` (15 Hz by default):
``timestamp = frame_index / fps`` is the constant frame clock LeRobot requires, while
the probe's real acquisition time (frames are acquired every ``frame_spacing_m`` of
travel, so they bunch where the probe slows) is ``observation.scan_time_s``.

Units and frames: world frame of DESIGN.md, metres: patient prone on the table (top
z = 0), x to the patient's right, y cranial, z up (posterior); forces in N, angles in
rad, times in s. Per frame (``FRAME_FEATURES``):

- ``observation.images.bmode`` video ``[128, 128, 3]``: the B-mode image as the probe
  showed it (rows depth, columns lateral; grey in three equal channels; black where the
  face was not coupled), H.264 (the codec's loss: see the test's figure).
- ``observation.state`` float32 (8): probe pose ``x_m, y_m, z_m`` (the tracked probe
  origin) and orientation quaternion ``qx, qy, qz, qw`` (scalar last, probe axes in the
  world; of the two signs the one with ``qx >= 0``, the hemisphere of the probe pointing
  straight down, ``(1, 0, 0, 0)``, so that it is continuous over every pose of a scan: a
  ``qw >= 0`` rule would flip sign between frames, the down-pointing probe having
  ``qw`` near 0), then ``force_n`` (axial contact force, positive pushing in).
- ``observation.joints`` float32 (7): iiwa joint angles ``a1_rad .. a7_rad``.
- ``observation.plane_pose`` float32 (12): the image plane's pose, rows 0-2 of
  ``T_world_image`` (maps homogeneous pixel ``(col, row, 0, 1)`` to world m), row-major
  (no feature but the video has "image" in its name: lerobot takes any such feature for
  an image).
- ``observation.scan_time_s`` float32; ``observation.in_contact`` bool (the image had
  acoustic contact); ``observation.fan`` bool (acquired while the probe fanned in place).
- ``action`` float32 (5): ``dx, dy, orientation, stop, tilt``, the env action of the step
  that acquired the frame, clipped to [-1, 1] as the env acts on it
  (:class:`envs.sweep.env.LumbarSweepEnv`'s Action Space).
- ``action.next`` float32 (5) and ``step.decision`` bool: the policy decides an action
  only between steps, from the observation after a step's last frame. ``action`` is the
  command being executed while the frame was acquired; ``action.next`` is the action
  decided after the frame's step (the next step's; the step's own on the episode's last
  step), and ``step.decision`` marks the frame it was decided from (each step's last).
  For behaviour cloning, learn ``action.next`` on the ``step.decision`` frames.
- ``step_index`` int64: the env step (1 = first step after reset).
- the step's figures, repeated on each of its frames: ``step.reward``,
  ``step.reward_quality``, ``step.reward_path``, ``step.quality`` (Q after the step),
  ``step.path_m`` (path of the step), and per level L1..L5 after the step (NaN while a
  level is unseen): ``step.cd`` and ``step.f1`` (paper units), ``step.cd_mm``,
  ``step.uncertainty_mm`` (calibrated expected error), ``step.n_points`` (int64).
- ``next.reward`` float32 (LeRobot's convention): each step's reward on one frame, the
  step's last; the reward of a step without frames (a stop, the final re-completion)
  goes to the last frame of the nearest step before it that has frames (of the first
  one, for steps before any), so ``next.reward`` sums to the episode's return; 0 on the
  other frames. ``next.done`` bool: True on the episode's last frame.

Per episode (columns of ``meta/episodes``): ``episode/patient``, ``episode/policy``,
``episode/protocol`` (the operator points it started from), ``episode/seed``,
``episode/end_reason``, ``episode/perception``, ``episode/env_kwargs`` (JSON),
``episode/wall_s``, ``final/<figure>`` (the env's ``info["final"]``: per level and mean
CD, EMD, F1, ``levels_unseen``, ``quality``, ``return``, ``path_m``, ``scan_time_s``,
``frames``, ``steps``, ``force_max_n``), and every step, frames or not, as lists:
``steps/action`` (n, 5), ``steps/reward``, ``steps/reward_quality``,
``steps/reward_path``, ``steps/quality``, ``steps/path_m``, ``steps/frames``. The task
text names the policy (:data:`TASKS`). The reset only makes contact (no frames); an
episode without frames (a policy that stops at once) is left out and reported.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from agents.evaluate import EVAL_SEED0, build_eval, policy_meta
from agents.lerobot_dataset import LeRobotWriter, check_output_dir
from agents.rollout import named_episode
from agents.scripted import PROTOCOLS
from envs.core.labels import LUMBAR
from envs.sweep.actions import check_action
from envs.sweep.frame_log import FrameLog
from envs.world.patients import SyntheticPatients

#: The scripted policies by name (a ``.zip`` path is a PPO checkpoint).
SCRIPTED = (*PROTOCOLS, "linear_fan")
#: The task text of each policy's episodes.
TASKS = {"linear": "Linear scan of the lumbar spine L1-L5",
         "u_shape": "U-shape scan of the lumbar spine L1-L5",
         "zigzag": "Zig-Zag scan of the lumbar spine L1-L5",
         "linear_fan": "Linear scan of the lumbar spine L1-L5 with a cranial fan first",
         "ppo": "Learned (PPO) scan of the lumbar spine L1-L5"}
ROBOT_TYPE = "kuka_iiwa14"
ACTION_NAMES = ["dx", "dy", "orientation", "stop", "tilt"]
STATE_NAMES = ["x_m", "y_m", "z_m", "qx", "qy", "qz", "qw", "force_n"]
JOINT_NAMES = [f"a{i}_rad" for i in range(1, 8)]
PLANE_POSE_NAMES = [f"T{r}{c}" for r in range(3) for c in range(4)]
LEVELS = list(LUMBAR)
#: Per-level step figures: feature -> (key of ``info["levels"][lv]``, dtype).
LEVEL_FIGURES = {"step.cd": ("cd", "float32"), "step.cd_mm": ("cd_mm", "float32"),
                 "step.f1": ("f1", "float32"), "step.uncertainty_mm": ("uncertainty_mm", "float32"),
                 "step.n_points": ("n_points", "int64")}
#: Scalar step figures: feature -> key of the step's ``info``.
STEP_FIGURES = {"step.reward_quality": "reward_quality", "step.reward_path": "reward_path",
                "step.quality": "quality", "step.path_m": "step_path_m"}


def frame_features(image_shape: tuple[int, int]) -> dict[str, dict]:
    """The dataset's frame features (``info.json`` ``features`` less the defaults)."""
    h, w = (int(v) for v in image_shape)

    def vec(names, dtype="float32"):
        return {"dtype": dtype, "shape": [len(names)], "names": list(names)}

    out = {
        "observation.images.bmode": {"dtype": "video", "shape": [h, w, 3],
                                     "names": ["height", "width", "channels"]},
        "observation.state": vec(STATE_NAMES),
        "observation.joints": vec(JOINT_NAMES),
        "observation.plane_pose": vec(PLANE_POSE_NAMES),
        "observation.scan_time_s": vec(["scan_time_s"]),
        "observation.in_contact": vec(["in_contact"], "bool"),
        "observation.fan": vec(["fan"], "bool"),
        "action": vec(ACTION_NAMES),
        "action.next": vec(ACTION_NAMES),
        "step.decision": vec(["decision"], "bool"),
        "step_index": vec(["step_index"], "int64"),
        "step.reward": vec(["reward"]),
        **{k: vec([v]) for k, v in STEP_FIGURES.items()},
        **{k: vec(LEVELS, dtype) for k, (_, dtype) in LEVEL_FIGURES.items()},
        "next.reward": vec(["reward"]),
        "next.done": vec(["done"], "bool"),
    }
    return out


# ----------------------------------------------------------------------------- recording
@dataclass
class StepRecord:
    """One env step: the action as the env acted on it, its frames, reward and info."""

    action: np.ndarray
    frames: FrameLog
    reward: float
    terminated: bool
    truncated: bool
    info: dict


@dataclass
class RecordedEpisode:
    """Everything one episode gave, as the env handed it out (kept for the writer and
    for callers of :func:`main` that check the dataset against it)."""

    policy: str
    patient: str
    seed: int
    reset_frames: FrameLog
    reset_info: dict
    steps: list[StepRecord] = field(default_factory=list)
    row: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.reset_frames) + sum(len(s.frames) for s in self.steps)


class FrameRecorder(gym.Wrapper):
    """Keeps every step's :class:`envs.sweep.frame_log.FrameLog` (``keep_frames``), action,
    reward and info of the episode running through it (``self.episode``)."""

    def __init__(self, env) -> None:
        super().__init__(env)
        env.unwrapped.keep_frames = True
        self.episode: RecordedEpisode | None = None

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.episode = RecordedEpisode(policy="", patient=str(info["patient"]), seed=seed,
                                       reset_frames=self.env.unwrapped.step_frames,
                                       reset_info=info)
        return obs, info

    def step(self, action):
        acted = check_action(action).astype(np.float32)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.episode.steps.append(StepRecord(acted, self.env.unwrapped.step_frames,
                                             float(reward), bool(terminated), bool(truncated),
                                             info))
        return obs, reward, terminated, truncated, info


def probe_state(frames: FrameLog) -> np.ndarray:
    """(n, 8) float32: position (m), quaternion ``qx, qy, qz, qw`` (``qx >= 0``), force (N)."""
    quat = Rotation.from_matrix(frames.T_world_probe[:, :3, :3]).as_quat()
    quat *= np.where(quat[:, :1] < 0, -1.0, 1.0)
    return np.concatenate([frames.T_world_probe[:, :3, 3], quat, frames.force_n[:, None]],
                          axis=1).astype(np.float32)


def _level_values(info: dict, key: str) -> list:
    return [info["levels"][lv][key] for lv in LEVELS]


def episode_frames(ep: RecordedEpisode) -> dict[str, np.ndarray]:
    """The episode's frames as the writer's columns (:func:`frame_features`)."""
    parts = [(0, np.zeros(5, np.float32), 0.0, ep.reset_info, ep.reset_frames)]
    parts += [(i + 1, s.action, s.reward, s.info, s.frames) for i, s in enumerate(ep.steps)]
    # next.reward: each step's reward on the last frame of it or of the nearest step
    # with frames before it (of the first step with frames, for steps before any).
    with_frames = [k for k, p in enumerate(parts) if len(p[4])]
    owner = {}
    for k in range(len(parts)):
        before = [j for j in with_frames if j <= k]
        owner[k] = before[-1] if before else with_frames[0]
    pending = {j: 0.0 for j in with_frames}
    for k, p in enumerate(parts):
        pending[owner[k]] += p[2]
    cols: dict[str, list] = {k: [] for k in frame_features((1, 1))}
    for k in with_frames:
        step, action, reward, info, fl = parts[k]
        n = len(fl)
        cols["observation.images.bmode"].append(fl.images)
        cols["observation.state"].append(probe_state(fl))
        cols["observation.joints"].append(fl.qpos)
        cols["observation.plane_pose"].append(fl.T_world_image[:, :3, :].reshape(n, 12))
        cols["observation.scan_time_s"].append(fl.time_s)
        cols["observation.in_contact"].append(fl.in_contact)
        cols["observation.fan"].append(fl.motion == "tilt")
        cols["action"].append(np.repeat(action[None], n, axis=0))
        nxt_action = ep.steps[step].action if step < len(ep.steps) else action
        cols["action.next"].append(np.repeat(np.asarray(nxt_action)[None], n, axis=0))
        decision = np.zeros(n, bool)
        decision[-1] = True
        cols["step.decision"].append(decision)
        cols["step_index"].append(np.full(n, step))
        cols["step.reward"].append(np.full(n, reward))
        for feat, key in STEP_FIGURES.items():
            cols[feat].append(np.full(n, info[key] if step else 0.0))
        for feat, (key, _) in LEVEL_FIGURES.items():
            cols[feat].append(np.repeat([_level_values(info, key)], n, axis=0))
        nxt = np.zeros(n)
        nxt[-1] = pending[k]
        cols["next.reward"].append(nxt)
        cols["next.done"].append(np.zeros(n, bool))
    out = {k: np.concatenate(v) for k, v in cols.items()}
    out["next.done"][-1] = True
    return out


def episode_meta(ep: RecordedEpisode, perception: str, env_kwargs: dict) -> dict[str, Any]:
    """The episode's columns of ``meta/episodes`` (see the module docstring)."""
    last = ep.steps[-1].info
    final = last["final"]
    meta: dict[str, Any] = {
        "episode/patient": ep.patient, "episode/policy": ep.policy,
        "episode/protocol": str(ep.reset_info["protocol"]), "episode/seed": int(ep.seed),
        "episode/end_reason": str(final["end_reason"]), "episode/perception": perception,
        "episode/env_kwargs": json.dumps(env_kwargs, sort_keys=True, default=str),
        "episode/wall_s": float(ep.row.get("wall_s", float("nan")))}
    for key, value in final.items():
        if key == "end_reason":
            continue
        meta[f"final/{key}"] = int(value) if isinstance(value, int | np.integer) \
            else float(value)
    meta.update({
        "steps/action": [s.action.astype(np.float64).tolist() for s in ep.steps],
        "steps/reward": [s.reward for s in ep.steps],
        "steps/reward_quality": [float(s.info["reward_quality"]) for s in ep.steps],
        "steps/reward_path": [float(s.info["reward_path"]) for s in ep.steps],
        "steps/quality": [float(s.info["quality"]) for s in ep.steps],
        "steps/path_m": [float(s.info["step_path_m"]) for s in ep.steps],
        "steps/frames": [len(s.frames) for s in ep.steps]})
    return meta


# ----------------------------------------------------------------------------- CLI
def parse_policies(text: str) -> list[tuple[str, str | None]]:
    """``[(name, checkpoint path or None)]`` of a comma-separated ``--policy``; a
    ValueError naming an unknown entry (or a second checkpoint)."""
    out, seen = [], set()
    for raw in str(text).split(","):
        item = raw.strip()
        if not item:
            continue
        if item in SCRIPTED:
            entry = (item, None)
        elif item.endswith(".zip"):
            entry = ("ppo", item)
        else:
            raise ValueError(f"unknown --policy {item!r}; choose from {', '.join(SCRIPTED)} "
                             f"or a PPO checkpoint PATH.zip")
        if entry[0] in seen:
            raise ValueError(f"--policy names {entry[0]!r} twice (at most one checkpoint)")
        seen.add(entry[0])
        out.append(entry)
    if not out:
        raise ValueError(f"--policy {text!r} names no policy")
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m agents.record",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--policy", required=True,
                   help=f"comma-separated: {', '.join(SCRIPTED)} or a PPO checkpoint PATH.zip")
    p.add_argument("--patients", type=int, default=1, help="held-out synthetic patients")
    p.add_argument("--out", type=Path, required=True, help="dataset folder (must not exist "
                   "or be empty, unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument("--seed", type=int, default=0, help="reset seed of every episode")
    p.add_argument("--patient-seed0", type=int, default=EVAL_SEED0,
                   help="anatomy seed of the first patient (default: the held-out "
                   "evaluation patients)")
    p.add_argument("--perception", default="oracle", choices=("oracle", "learned"))
    p.add_argument("--max-steps", type=int, default=None,
                   help="step budget per episode (default: the env's, 50)")
    p.add_argument("--crf", type=int, default=18, help="H.264 constant rate factor of "
                   "the B-mode video (0 lossless-ish .. 51; lower is larger)")
    return p


def _check_args(parser: argparse.ArgumentParser, args) -> list[tuple[str, str | None]]:
    """The policies, or ``parser.error`` naming the bad value (nothing has run yet)."""
    try:
        policies = parse_policies(args.policy)
    except ValueError as exc:
        parser.error(str(exc))
    if args.patients < 1:
        parser.error(f"--patients must be >= 1, got {args.patients}")
    if args.max_steps is not None and args.max_steps < 1:
        parser.error(f"--max-steps must be >= 1, got {args.max_steps}")
    if args.patient_seed0 < 0:
        parser.error(f"--patient-seed0 must be >= 0, got {args.patient_seed0}")
    if not 0 <= args.crf <= 51:
        parser.error(f"--crf must be in [0, 51], got {args.crf}")
    try:
        check_output_dir(args.out, args.overwrite)
    except ValueError as exc:
        parser.error(str(exc))
    for _, path in policies:
        if path is not None:
            try:
                policy_meta(path)
            except FileNotFoundError as exc:
                parser.error(f"--policy {path}: {exc}")
    return policies


def record(args, policies: list[tuple[str, str | None]],
           on_episode: Callable[[RecordedEpisode], None] | None = None) -> dict[str, Any]:
    """Run every (patient, policy) episode and write the dataset; returns the summary."""
    t0 = time.perf_counter()
    ckpt = next((p for _, p in policies if p is not None), None)
    meta = policy_meta(ckpt) if ckpt is not None else {}
    env_kwargs = dict(meta.get("env_kwargs", {}))
    if args.max_steps is not None:
        env_kwargs["max_steps"] = int(args.max_steps)
    start = meta.get("start_protocol", "linear")
    names = [n for n, _ in policies]
    source = SyntheticPatients([args.patient_seed0 + i for i in range(args.patients)])
    env, built = build_eval(source, args.perception, env_kwargs,
                            tuple(n for n in names if n in PROTOCOLS), ckpt,
                            "linear_fan" in names)
    recorder = FrameRecorder(env)
    cfg = env.config
    fps = max(1, round(cfg.speed_m_s / cfg.frame_spacing_m))
    skipped, n_frames = [], 0
    with LeRobotWriter(args.out, frame_features(env.probe.image_shape), fps=fps,
                       robot_type=ROBOT_TYPE, overwrite=args.overwrite, crf=args.crf) as writer:
        for i, key in enumerate(source.keys()):
            for name in names:
                row = named_episode(recorder, built[name], name, patient=key, seed=args.seed,
                                    start_protocol=start)
                ep = recorder.episode
                ep.policy, ep.row = (name if name != "ppo" else f"ppo:{ckpt}"), row
                if on_episode is not None:
                    on_episode(ep)
                if ep.n_frames == 0:
                    skipped.append(f"{key}/{name}")
                    print(f"[{i + 1}/{len(source.keys())}] {key} {name}: no frames, left out",
                          flush=True)
                    continue
                writer.add_episode(episode_frames(ep), TASKS[name],
                                   episode_meta(ep, args.perception, env_kwargs))
                n_frames += ep.n_frames
                print(f"[{i + 1}/{len(source.keys())}] {key} {name:10s} {ep.n_frames:4d} frames "
                      f"{len(ep.steps):3d} steps  CD {row['cd']:8.2f}  {row['end_reason']}  "
                      f"({row['wall_s']:.1f} s)", flush=True)
        episodes = len(writer.episodes)
        root = writer.finalize()
    return {"out": str(root), "episodes": episodes, "frames": n_frames, "fps": fps,
            "skipped": skipped, "wall_s": round(time.perf_counter() - t0, 1),
            "size": _disk_size(root)}


def _disk_size(root: Path) -> str:
    """``du -sh`` of ``root`` (bytes summed where ``du`` is missing)."""
    if shutil.which("du"):
        out = subprocess.run(["du", "-sh", str(root)], capture_output=True, text=True)
        if out.returncode == 0:
            return out.stdout.split()[0]
    total = sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file())
    return f"{total / 2**20:.1f}M"


def main(argv: list[str] | None = None,
         on_episode: Callable[[RecordedEpisode], None] | None = None) -> dict[str, Any]:
    """The CLI; ``on_episode`` sees each episode's :class:`RecordedEpisode` as recorded
    (for checks against the written dataset)."""
    parser = _parser()
    args = parser.parse_args(argv)
    policies = _check_args(parser, args)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as agents.evaluate: the small networks run fastest so
    try:
        summary = record(args, policies, on_episode)
    finally:
        torch.set_num_threads(threads)
    print(f"wrote {summary['out']}: {summary['episodes']} episodes, {summary['frames']} "
          f"frames at {summary['fps']} fps, {summary['size']} on disk, "
          f"{summary['wall_s']:.0f} s" + (f"; left out (no frames): {summary['skipped']}"
                                          if summary["skipped"] else ""))
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
