"""The LeRobot dataset export (``python -m agents.record``) and its reader: a tiny export
read back against the episode's own frames, multi-file datasets, atomic writes, bad input.

The lerobot package cannot be installed beside the project (see agents.lerobot_dataset),
so the dataset is read back with :func:`agents.lerobot_dataset.load_lerobot_dataset`,
which uses only the documented files of the v3.0 format.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

pa = pytest.importorskip("pyarrow", reason="the dataset extra (pyarrow) is not installed")
pytest.importorskip("imageio_ffmpeg", reason="the dataset extra (imageio-ffmpeg) is missing")
import pyarrow.parquet as pq  # noqa: E402

from agents import record  # noqa: E402
from agents.lerobot_dataset import (  # noqa: E402
    DEFAULT_FEATURES,
    STAT_KEYS,
    LeRobotWriter,
    load_lerobot_dataset,
)

#: Largest mean absolute error (grey levels of 255) the H.264 video may add to a B-mode
#: frame (measured: about 0.8 at the default crf 18 on the Linear scan).
MAX_VIDEO_MAE = 3.0


def _arrow_type(ft: dict):
    typ = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(),
           "bool": pa.bool_(), "string": pa.string()}[ft["dtype"]]
    return typ if ft["shape"] == [1] else pa.list_(typ, ft["shape"][0])


def _check_schema(root, info: dict) -> None:
    """info.json's features are the data parquet's columns (videos aside), same types."""
    schema = pq.read_schema(root / info["data_path"].format(chunk_index=0, file_index=0))
    stored = {k: f for k, f in info["features"].items() if f["dtype"] != "video"}
    assert set(schema.names) == set(stored)
    for name, ft in stored.items():
        assert schema.field(name).type == _arrow_type(ft), name
    assert set(DEFAULT_FEATURES) <= set(stored)


def _check_stats(ds) -> None:
    """meta/stats.json against the data: exact min, max, mean, std, count per element."""
    assert not {k for k, f in ds.features.items() if f["dtype"] == "string"} & set(ds.stats)
    for name, ft in ds.features.items():
        if ft["dtype"] == "string":
            continue
        st = ds.stats[name]
        assert set(st) == set(STAT_KEYS), name
        assert st["count"].tolist() == [len(ds)]
        if ft["dtype"] == "video":
            continue
        x = ds.column(name).astype(np.float64).reshape(len(ds), -1)
        with warnings.catch_warnings():  # a level never seen is NaN on every frame
            warnings.simplefilter("ignore", RuntimeWarning)
            expect = {"min": np.nanmin(x, 0), "max": np.nanmax(x, 0), "mean": np.nanmean(x, 0),
                      "std": np.nanstd(x, 0)}
        for k, v in expect.items():
            np.testing.assert_allclose(st[k].astype(np.float64), v, rtol=1e-9, atol=1e-12,
                                       equal_nan=True, err_msg=f"{name} {k}")
        assert np.all((st["q01"] <= st["q99"]) | np.isnan(st["q01"])), name


@pytest.mark.slow
def test_tiny_export_reads_back_as_the_episode(tmp_path, capsys):
    out = tmp_path / "ds"
    episodes: list[record.RecordedEpisode] = []
    summary = record.main(["--policy", "linear", "--patients", "1", "--max-steps", "3",
                           "--out", str(out)], on_episode=episodes.append)
    assert len(episodes) == 1 and not list(tmp_path.glob("ds.tmp-*"))
    ep = episodes[0]
    logs = [s.frames for s in ep.steps if len(s.frames)]
    n = ep.n_frames
    assert n == sum(len(f) for f in logs) > 0 and summary["frames"] == n
    assert "1 episodes" in capsys.readouterr().out

    ds = load_lerobot_dataset(out)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert len(ds) == n == info["total_frames"] and info["total_episodes"] == 1
    assert info["codebase_version"] == "v3.0" and info["fps"] == summary["fps"] == 15
    _check_schema(out, info)

    # Frames, actions, poses, forces: the episode's own, exact in float32.
    T = np.concatenate([f.T_world_probe for f in logs])
    state = ds.column("observation.state")
    assert state.dtype == np.float32 and state.shape == (n, 8)
    np.testing.assert_array_equal(state[:, :3], T[:, :3, 3].astype(np.float32))
    np.testing.assert_array_equal(state[:, 7], np.concatenate([f.force_n for f in logs])
                                  .astype(np.float32))
    R = Rotation.from_quat(state[:, 3:7].astype(np.float64)).as_matrix()
    np.testing.assert_allclose(R, T[:, :3, :3], atol=1e-6)
    assert np.all(state[:, 3] >= 0)  # one hemisphere: continuous from frame to frame
    assert np.linalg.norm(np.diff(state[:, 3:7], axis=0), axis=1).max() < 0.1
    np.testing.assert_array_equal(ds.column("observation.joints"),
                                  np.concatenate([f.qpos for f in logs]).astype(np.float32))
    np.testing.assert_array_equal(
        ds.column("observation.plane_pose"),
        np.concatenate([f.T_world_image[:, :3].reshape(-1, 12) for f in logs]).astype(np.float32))
    np.testing.assert_array_equal(ds.column("observation.scan_time_s"),
                                  np.concatenate([f.time_s for f in logs]).astype(np.float32))
    steps = [i + 1 for i, s in enumerate(ep.steps) for _ in range(len(s.frames))]
    np.testing.assert_array_equal(ds.column("step_index"), steps)
    actions = np.concatenate([np.repeat(s.action[None], len(s.frames), 0) for s in ep.steps])
    np.testing.assert_array_equal(ds.column("action"), actions)
    # the action decided after each step, and the frame it was decided from
    nxt = [ep.steps[i + 1].action if i + 1 < len(ep.steps) else s.action
           for i, s in enumerate(ep.steps)]
    np.testing.assert_array_equal(ds.column("action.next"), np.concatenate(
        [np.repeat(a[None], len(s.frames), 0) for a, s in zip(nxt, ep.steps, strict=True)]))
    decision = ds.column("step.decision").astype(bool)
    assert decision.sum() == len(logs) and decision[-1]
    assert np.all(np.diff(ds.column("step_index"))[decision[:-1]] > 0)
    step_actions = np.asarray([s.action for s in ep.steps])  # as the env acted on them
    assert np.all(step_actions[:, 3] < 0.8)  # the Linear scan's segments (no stop yet)
    # Rewards: next.reward on each step's last frame, summing to the return.
    final = ep.steps[-1].info["final"]
    assert ds.column("next.reward").sum() == pytest.approx(final["return"], abs=1e-6)
    assert ds.column("next.done").tolist() == [False] * (n - 1) + [True]
    np.testing.assert_array_equal(
        ds.column("step.reward_quality"),
        np.concatenate([np.full(len(s.frames), s.info["reward_quality"], np.float32)
                        for s in ep.steps]))
    cd = np.concatenate([np.repeat([[s.info["levels"][lv]["cd"] for lv in record.LEVELS]],
                                   len(s.frames), 0) for s in ep.steps]).astype(np.float32)
    np.testing.assert_array_equal(ds.column("step.cd"), cd)
    np.testing.assert_array_equal(ds.column("frame_index"), np.arange(n))
    np.testing.assert_array_equal(ds.column("timestamp"), (np.arange(n) / 15).astype(np.float32))

    # Items as LeRobotDataset gives them; images within the codec's loss.
    item = ds[0]
    assert set(item) == set(info["features"]) | {"task"}
    assert item["task"] == record.TASKS["linear"]
    assert item["observation.state"].dtype == torch.float32 and item["index"].shape == ()
    images = np.concatenate([f.images for f in logs]).astype(np.float64)
    decoded = np.stack([ds[i]["observation.images.bmode"].numpy() for i in range(n)])
    assert decoded.shape == (n, 3, 128, 128) and decoded.dtype == np.float32
    assert 0.0 <= decoded.min() and decoded.max() <= 1.0
    mae = np.abs(decoded * 255.0 - images[:, None]).mean()
    print(f"B-mode through H.264: mean abs error {mae:.2f} grey levels")
    assert mae < MAX_VIDEO_MAE
    assert images.std() > 10  # real images, not a blank video

    # Episode metadata and indices.
    row = ds.episodes[0]
    assert (row["episode_index"], row["length"], row["dataset_from_index"],
            row["dataset_to_index"]) == (0, n, 0, n)
    key = "videos/observation.images.bmode"
    assert row[f"{key}/from_timestamp"] == 0.0
    assert row[f"{key}/to_timestamp"] == pytest.approx(n / 15)
    assert row["tasks"] == [record.TASKS["linear"]] and ds.tasks == {0: record.TASKS["linear"]}
    assert row["episode/patient"] == "seed-300000" and row["episode/policy"] == "linear"
    assert row["episode/protocol"] == "linear" and row["episode/seed"] == 0
    assert row["episode/end_reason"] == "step_budget" == str(final["end_reason"])
    assert row["final/cd"] == pytest.approx(final["cd"]) and row["final/steps"] == 3
    np.testing.assert_array_equal(np.asarray(row["steps/action"], np.float32), step_actions)
    assert row["steps/frames"] == [len(s.frames) for s in ep.steps]
    _check_stats(ds)
    # One episode: its stats are the dataset's.
    for k in ("mean", "std", "min", "max"):
        np.testing.assert_allclose(np.asarray(row[f"stats/action/{k}"]), ds.stats["action"][k])
    img_mean = ds.stats["observation.images.bmode"]["mean"]
    assert img_mean.shape == (3, 1, 1)
    np.testing.assert_allclose(img_mean.ravel(), images.mean() / 255.0, rtol=1e-9)
    _check_with_rerun_reader(out, ds)


def _check_with_rerun_reader(root, ds) -> None:
    """A second, independent reader of the format: rerun's LeRobot loader (v2/v3)
    streams the episode; its actions, states and forces are ours (video skipped: its
    re-encoding needs a system ffmpeg)."""
    ex = pytest.importorskip("rerun.experimental")
    reader = ex.LeRobotReader(root)
    assert reader.episodes() == [0]
    chunks: dict[str, list] = {}
    for c in reader.stream(0, video_mode="skip").to_chunks():
        chunks.setdefault(c.entity_path, []).append(c.to_record_batch())
    for key in ("action", "observation.state", "observation.joints"):
        rows = [v for b in chunks[f"/{key}"] if "Scalars:scalars" in b.schema.names
                for v in b.column("Scalars:scalars").to_pylist()]
        np.testing.assert_allclose(np.asarray(rows, np.float64), ds.column(key), rtol=1e-6,
                                   err_msg=key)


def _synthetic(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:32, 0:48]
    base = 120 + 80 * np.sin(xx / 7.0 + yy / 11.0)
    images = np.stack([np.clip(base + 30 * np.sin(k / 3.0 + xx / 5.0), 0, 255)
                       for k in range(n)]).astype(np.uint8)
    return {"observation.images.cam": images,
            "observation.state": rng.normal(size=(n, 3)).astype(np.float32),
            "action": rng.uniform(-1, 1, size=(n, 2)),
            "flag": rng.random(n) < 0.5,
            "label": np.array([f"f{i}" for i in range(n)])}


FEATURES = {"observation.images.cam": {"dtype": "video", "shape": [32, 48, 3], "names": None},
            "observation.state": {"dtype": "float32", "shape": [3], "names": ["a", "b", "c"]},
            "action": {"dtype": "float32", "shape": [2], "names": ["u", "v"]},
            "flag": {"dtype": "bool", "shape": [1], "names": None},
            "label": {"dtype": "string", "shape": [1], "names": None}}


@pytest.mark.parametrize("file_mb", [None, 0])
def test_writer_episodes_across_files(tmp_path, file_mb):
    """Three episodes in one data and video file, or (file sizes 0) one file each:
    indices, timestamps and frames come back per episode."""
    sizes = {} if file_mb is None else {"data_files_size_in_mb": file_mb,
                                         "video_files_size_in_mb": file_mb, "chunks_size": 2}
    eps = [_synthetic(n, s) for s, n in enumerate((7, 1, 12))]
    with LeRobotWriter(tmp_path / "ds", FEATURES, fps=10, robot_type="test", **sizes) as w:
        for i, frames in enumerate(eps):
            w.add_episode(frames, "task A" if i != 1 else "task B", {"ep/name": f"e{i}"})
        w.finalize()
    ds = load_lerobot_dataset(tmp_path / "ds")
    assert len(ds) == 20 and ds.num_episodes == 3 and ds.tasks == {0: "task A", 1: "task B"}
    videos = sorted((tmp_path / "ds" / "videos").rglob("*.mp4"))
    data = sorted((tmp_path / "ds" / "data").rglob("*.parquet"))
    assert len(data) == len(videos) == (1 if file_mb is None else 3)
    if file_mb is not None:  # two files per chunk: the third opens chunk 1
        assert [(e["data/chunk_index"], e["data/file_index"]) for e in ds.episodes] == [
            (0, 0), (0, 1), (1, 0)]
        assert data[-1].relative_to(tmp_path / "ds").as_posix() == \
            "data/chunk-001/file-000.parquet"
    start = 0
    for i, (frames, row) in enumerate(zip(eps, ds.episodes, strict=True)):
        n = len(frames["action"])
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (start, start + n)
        assert row["ep/name"] == f"e{i}" and row["length"] == n
        key = "videos/observation.images.cam"
        at = [(e[f"{key}/chunk_index"], e[f"{key}/file_index"]) for e in ds.episodes]
        first = at.index(at[i])
        t0 = sum(len(e["action"]) for e in eps[first:i]) / 10
        assert row[f"{key}/from_timestamp"] == pytest.approx(t0)
        assert row[f"{key}/to_timestamp"] == pytest.approx(t0 + n / 10)
        for j in range(n):
            item = ds[start + j]
            assert int(item["episode_index"]) == i and int(item["frame_index"]) == j
            assert item["task"] == ("task B" if i == 1 else "task A")
            assert torch.equal(item["action"], torch.from_numpy(frames["action"][j]
                                                               .astype(np.float32)))
            assert bool(item["flag"]) == frames["flag"][j] and item["label"] == f"f{j}"
            img = item["observation.images.cam"].numpy() * 255.0
            assert np.abs(img - frames["observation.images.cam"][j][None]).mean() < MAX_VIDEO_MAE
        start += n
    np.testing.assert_array_equal(ds.column("index"), np.arange(20))
    _check_stats(ds)
    pooled = np.concatenate([e["observation.state"] for e in eps]).astype(np.float64)
    np.testing.assert_allclose(ds.stats["observation.state"]["std"], pooled.std(0), rtol=1e-9)


def test_writer_is_atomic_and_refuses_a_full_folder(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="boom"):
        with LeRobotWriter(root, FEATURES, fps=10) as w:
            w.add_episode(_synthetic(3, 0), "t")
            raise RuntimeError("boom")
    assert not root.exists() and list(tmp_path.iterdir()) == []
    root.mkdir()
    (root / "old.txt").write_text("keep")
    with pytest.raises(ValueError, match="not empty"):
        LeRobotWriter(root, FEATURES, fps=10)
    bad = {"observation.image_pose": {"dtype": "float32", "shape": [12], "names": None}}
    with pytest.raises(ValueError, match="'observation.image_pose'"):
        LeRobotWriter(tmp_path / "other", bad, fps=10)
    with LeRobotWriter(root, FEATURES, fps=10, overwrite=True) as w:
        w.add_episode(_synthetic(3, 0), "t")
        with pytest.raises(ValueError, match="missing"):
            w.add_episode({"action": np.zeros((2, 2))}, "t")
        assert (root / "old.txt").read_text() == "keep"  # untouched until finalize
        w.finalize()
    assert not (root / "old.txt").exists() and len(load_lerobot_dataset(root)) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


@pytest.mark.parametrize("argv, needle", [
    (["--policy", "spiral"], "unknown --policy 'spiral'"),
    (["--policy", "linear,spiral"], "'spiral'"),
    (["--policy", "runs/none/missing.zip"], "runs/none/missing.zip"),
    (["--policy", "linear", "--patients", "0"], "--patients must be >= 1, got 0"),
    (["--policy", "linear", "--max-steps", "0"], "--max-steps must be >= 1, got 0"),
])
def test_cli_rejects_bad_input(tmp_path, capsys, argv, needle):
    with pytest.raises(SystemExit) as exc:
        record.main([*argv, "--out", str(tmp_path / "ds")])
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


def test_cli_refuses_an_existing_out(tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "x").write_text("x")
    with pytest.raises(SystemExit) as exc:
        record.main(["--policy", "linear", "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert str(out) in err and "--overwrite" in err
    assert (out / "x").read_text() == "x"


def test_policy_list():
    assert record.parse_policies("linear, zigzag,linear_fan") == [
        ("linear", None), ("zigzag", None), ("linear_fan", None)]
    assert record.parse_policies("u_shape,a/b.zip") == [("u_shape", None), ("ppo", "a/b.zip")]
    with pytest.raises(ValueError, match="twice"):
        record.parse_policies("a.zip,b.zip")
