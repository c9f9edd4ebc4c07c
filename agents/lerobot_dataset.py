"""LeRobotDataset v3.0 on disk, written and read without the lerobot package.

The lerobot package cannot be installed beside this project: lerobot >= 0.5 needs
Python >= 3.12 (the project runs 3.11), lerobot <= 0.4.4 needs torch < 2.11 (the
project pins the CPU build of torch 2.13, ``constraints.txt``). :class:`LeRobotWriter`
therefore writes the format itself, as lerobot 0.4 (``CODEBASE_VERSION = "v3.0"``,
``lerobot.datasets.utils`` / ``lerobot_dataset`` / ``compute_stats``) lays it out, with
pyarrow and imageio-ffmpeg (the ``dataset`` extra); :func:`load_lerobot_dataset` reads
it back from those files only, item by item as ``LeRobotDataset.__getitem__`` does.

Layout of a dataset folder::

    meta/info.json                      codebase_version "v3.0", fps, totals, path templates,
                                        features {name: {dtype, shape, names[, info]}}
    meta/stats.json                     per feature: min, max, mean, std, count, q01..q99
    meta/tasks.parquet                  task string (pandas index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet
                                        one row per episode: episode_index, tasks, length,
                                        data/chunk_index, data/file_index, dataset_from_index,
                                        dataset_to_index, videos/<key>/{chunk_index,
                                        file_index, from_timestamp, to_timestamp},
                                        meta/episodes/{chunk_index, file_index},
                                        stats/<feature>/<stat>, then the caller's columns
    data/chunk-CCC/file-FFF.parquet     one row per frame, episodes one after another
    videos/<key>/chunk-CCC/file-FFF.mp4 the frames of every episode of the file, one after
                                        another (episode e from from_timestamp to
                                        to_timestamp)

Conventions (lerobot's): every frame has the default features ``timestamp`` (float32,
``frame_index / fps``: a constant frame clock, which lerobot's loader checks),
``frame_index`` (in the episode), ``episode_index``, ``index`` (in the dataset) and
``task_index`` (int64). A feature of shape ``(1,)`` is a scalar column, ``(n,)`` a
fixed-size list column of its dtype. A ``"video"`` feature ``(H, W, 3)`` is not in the
parquet: its frame for a row is the one at ``from_timestamp + timestamp`` of the
episode's video file. The videos are H.264, yuv420p, a key frame every ``gop`` frames
(lerobot uses 2, for random access), constant rate ``fps``; grey frames are written as
three equal channels; height and width must be even. An episode lies inside one data
file and one video file; a file is closed for the next episode once it passes
``data_files_size_in_mb`` (uncompressed rows) or ``video_files_size_in_mb`` (what the
encoder has flushed to disk so far: a few frames late), 0 giving one file per episode;
after ``chunks_size`` files the chunk index goes up.

Statistics (lerobot's ``compute_episode_stats`` / ``aggregate_stats``): per episode
(``stats/<feature>/<stat>`` columns) and over the dataset (``meta/stats.json``) the
per-element ``min``, ``max``, ``mean``, ``std`` (population), ``count`` (frames) and the
quantiles ``q01``, ``q10``, ``q50``, ``q90``, ``q99``; bool features count as 0/1; NaN
entries are left out (a float that is NaN on every frame has NaN statistics); string
features have none. Video features have per-channel statistics of shape (3, 1, 1) on
values in [0, 1] (pixel / 255) over every pixel of every frame, from the frames as
given (before compression). The dataset's min, max, mean and std are exact over all
frames; its quantiles are the frame-weighted mean of the episodes' quantiles, as
lerobot aggregates them.

Atomicity: everything is written into ``DIR.tmp-XXXX`` beside ``DIR`` (each file under
a temporary name, then renamed) and that folder is renamed onto ``DIR`` by
:meth:`LeRobotWriter.finalize`; a failed or abandoned export removes it, so ``DIR`` is
never left half-written. An existing non-empty ``DIR`` is refused unless
``overwrite=True``, and is then replaced only once the new dataset is complete.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from envs.core.io import atomic_path, write_json_atomic

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
#: The features every LeRobot frame has (lerobot's ``DEFAULT_FEATURES``).
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
#: Quantiles of the statistics (lerobot's ``DEFAULT_QUANTILES``).
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)
#: Tolerance (s) of a video frame's time against its query (lerobot's ``tolerance_s``).
TOLERANCE_S = 1e-4
_NUMERIC = ("float32", "float64", "int64", "int32", "bool")
_DTYPES = (*_NUMERIC, "string", "video")
#: Episode columns the writer owns (the caller's may not take these names).
_RESERVED_PREFIXES = ("stats/", "data/", "videos/", "meta/")
_RESERVED = ("episode_index", "tasks", "length", "dataset_from_index", "dataset_to_index")


def _pa():
    """pyarrow and pyarrow.parquet (the ``dataset`` extra), or an ImportError saying how."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover - pyarrow is in the dataset extra
        raise ImportError("the LeRobot dataset export needs pyarrow: pip install "
                          "-c constraints.txt -e '.[dataset]'") from exc
    return pa, pq


def _ffmpeg():
    """imageio_ffmpeg (the ``dataset`` extra), or an ImportError saying how."""
    try:
        import imageio_ffmpeg
    except ImportError as exc:  # pragma: no cover - imageio-ffmpeg is in the dataset extra
        raise ImportError("the LeRobot dataset export needs imageio-ffmpeg: pip install "
                          "-c constraints.txt -e '.[dataset]'") from exc
    return imageio_ffmpeg


def check_output_dir(root: Path | str, overwrite: bool = False) -> Path:
    """``root`` as a Path if a dataset may be written there: it does not exist, is an
    empty folder, or (with ``overwrite``) is a folder; else a ValueError naming it."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ValueError(f"--out {root} exists and is not a folder")
    if root.is_dir() and any(root.iterdir()) and not overwrite:
        raise ValueError(f"--out {root} exists and is not empty; choose another folder or "
                         f"pass --overwrite to replace it")
    return root


def _check_features(features: Mapping[str, Mapping]) -> dict[str, dict]:
    """The caller's features, normalised (shape a list), or a ValueError naming the bad one."""
    out = {}
    for name, ft in features.items():
        if "/" in name:
            raise ValueError(f"feature names may not contain '/', got {name!r}")
        if "image" in name and ft.get("dtype") != "video":
            raise ValueError(f"feature {name!r}: lerobot takes every feature with 'image' in "
                             f"its name for an image (per-channel stats); rename it")
        if name in DEFAULT_FEATURES:
            raise ValueError(f"feature {name!r} is a default feature; the writer adds it")
        dtype, shape = ft.get("dtype"), [int(s) for s in ft.get("shape", ())]
        if dtype not in _DTYPES:
            raise ValueError(f"feature {name!r}: dtype must be one of {_DTYPES}, got {dtype!r}")
        if dtype == "video":
            if len(shape) != 3 or shape[2] != 3 or shape[0] % 2 or shape[1] % 2:
                raise ValueError(f"video feature {name!r} needs shape [H, W, 3] with even H "
                                 f"and W (yuv420p), got {shape}")
        elif len(shape) != 1 or shape[0] < 1:
            raise ValueError(f"feature {name!r}: shape must be [n] with n >= 1, got {shape}")
        names = ft.get("names")
        if dtype != "video" and names is not None and len(names) != shape[0]:
            raise ValueError(f"feature {name!r}: {len(names)} names for shape {shape}")
        out[name] = {"dtype": dtype, "shape": shape, "names": names}
        if dtype == "video":
            out[name]["names"] = ["height", "width", "channels"]
    return out


# ----------------------------------------------------------------------------- stats
def _vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per-column statistics of (n, d) values, NaN left out (an all-NaN column: NaN)."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns give NaN
        out = {"min": np.nanmin(x, axis=0), "max": np.nanmax(x, axis=0),
               "mean": np.nanmean(x, axis=0), "std": np.nanstd(x, axis=0),
               "count": np.array([len(x)], dtype=np.int64)}
        q = np.nanquantile(x, QUANTILES, axis=0)
    out.update({k: q[i] for i, k in enumerate(QUANTILE_KEYS)})
    return out


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics (3, 1, 1) of (n, H, W, 3) uint8 frames, values / 255; the
    quantiles exact from the 256-level histogram."""
    out: dict[str, list] = {k: [] for k in STAT_KEYS if k != "count"}
    levels = np.arange(256, dtype=np.float64) / 255.0
    for c in range(frames.shape[-1]):
        hist = np.bincount(frames[..., c].ravel(), minlength=256).astype(np.float64)
        n = hist.sum()
        mean = float((hist * levels).sum() / n)
        nz = np.flatnonzero(hist)
        out["min"].append(levels[nz[0]])
        out["max"].append(levels[nz[-1]])
        out["mean"].append(mean)
        out["std"].append(math.sqrt(max(0.0, float((hist * (levels - mean) ** 2).sum() / n))))
        cdf = np.cumsum(hist) / n
        for q, k in zip(QUANTILES, QUANTILE_KEYS, strict=True):
            out[k].append(levels[min(int(np.searchsorted(cdf, q)), 255)])
    stats = {k: np.asarray(v, dtype=np.float64).reshape(-1, 1, 1) for k, v in out.items()}
    stats["count"] = np.array([len(frames)], dtype=np.int64)
    return stats


class _Pool:
    """The dataset's statistics of one feature from its episodes': min and max, mean and
    std pooled exactly (Chan's parallel variance, per element, NaN left out), and the
    frame-weighted mean of the episodes' quantiles (lerobot's aggregation)."""

    def __init__(self) -> None:
        self.frames = 0
        self.parts: dict[str, Any] = {}

    def add(self, values: np.ndarray | None, stats: dict[str, np.ndarray],
            image: bool) -> None:
        n = int(stats["count"][0])
        if image:  # every frame has the same number of pixels: weigh by frames
            cnt = np.full(stats["mean"].shape, float(n))
        else:
            x = np.asarray(values, dtype=np.float64).reshape(n, -1)
            cnt = (~np.isnan(x)).sum(0).astype(np.float64)
        seen = cnt > 0
        mean = np.where(seen, stats["mean"], 0.0)
        m2 = np.where(seen, stats["std"] ** 2 * cnt, 0.0)
        q = {k: (np.where(seen, stats[k], 0.0) * n, np.where(seen, float(n), 0.0))
             for k in QUANTILE_KEYS}
        self.frames += n
        if not self.parts:
            self.parts = {"cnt": cnt, "mean": mean, "m2": m2, "min": stats["min"],
                          "max": stats["max"], "q": q}
            return
        p = self.parts
        total = p["cnt"] + cnt
        with np.errstate(invalid="ignore", divide="ignore"):
            delta = mean - p["mean"]
            frac = np.where(total > 0, cnt / total, 0.0)
            p["m2"] = p["m2"] + m2 + delta * delta * p["cnt"] * frac
            p["mean"] = p["mean"] + delta * frac
        p["cnt"] = total
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            p["min"], p["max"] = np.fmin(p["min"], stats["min"]), np.fmax(p["max"], stats["max"])
        p["q"] = {k: (p["q"][k][0] + v[0], p["q"][k][1] + v[1]) for k, v in q.items()}

    def result(self) -> dict[str, np.ndarray]:
        p = self.parts
        seen = p["cnt"] > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            out = {"min": p["min"], "max": p["max"],
                   "mean": np.where(seen, p["mean"], np.nan),
                   "std": np.where(seen, np.sqrt(np.maximum(p["m2"], 0.0) / p["cnt"]), np.nan),
                   "count": np.array([self.frames], dtype=np.int64)}
            out.update({k: np.where(w > 0, v / w, np.nan) for k, (v, w) in p["q"].items()})
        return out


def _jsonable(stats: dict[str, np.ndarray], dtype: str) -> dict[str, Any]:
    """Stats as JSON lists (ints for the min and max of integer features and the count)."""
    out = {}
    for k, v in stats.items():
        v = np.asarray(v)
        if k == "count" or (k in ("min", "max") and dtype in ("int64", "int32")):
            out[k] = v.astype(np.int64).tolist()
        else:
            out[k] = v.astype(np.float64).tolist()
    return out


# ----------------------------------------------------------------------------- writer
class _VideoFile:
    """One mp4 being written (H.264, yuv420p) under a temporary name."""

    def __init__(self, path: Path, width: int, height: int, fps: int, crf: int, gop: int):
        self.path, self.frames = path, 0
        self.tmp = path.with_name(f".{path.name}.partial")
        self.tmp.parent.mkdir(parents=True, exist_ok=True)
        self._gen = _ffmpeg().write_frames(
            str(self.tmp), (width, height), pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
            fps=fps, quality=None, codec="libx264", macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=["-crf", str(crf), "-g", str(gop), "-f", "mp4"])
        self._gen.send(None)

    def write(self, rgb: np.ndarray) -> None:
        for frame in rgb:
            self._gen.send(np.ascontiguousarray(frame))
        self.frames += len(rgb)

    def size_mb(self) -> float:
        return self.tmp.stat().st_size / 2**20 if self.tmp.exists() else 0.0

    def close(self) -> None:
        self._gen.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self._gen.close()
        except Exception:  # noqa: BLE001 - the export is being abandoned anyway
            pass


class LeRobotWriter:
    """Write a LeRobotDataset v3.0 folder (see the module docstring for the layout).

    Args:
        root: the dataset folder ``DIR`` (refused when it exists and is not empty, unless
            ``overwrite``).
        features: ``{name: {"dtype", "shape", "names"}}`` of the frames, without the
            default features; dtype one of float32, float64, int64, int32, bool, string,
            video (shape ``[H, W, 3]``, even H and W); only a video may have "image" in
            its name (lerobot takes such features for images).
        fps: the frame rate (int, >= 1) of the timestamps and videos.
        robot_type: ``info.json``'s robot type.
        overwrite: replace an existing ``DIR`` (once the new dataset is complete).
        crf, gop: H.264 constant rate factor (lower: larger files, less loss) and
            frames between key frames.

    Use :meth:`add_episode` per episode and :meth:`finalize` once; as a context manager
    the staging folder is removed when the block ends without :meth:`finalize`.
    """

    def __init__(self, root: Path | str, features: Mapping[str, Mapping], *, fps: int,
                 robot_type: str | None = None, overwrite: bool = False, crf: int = 18,
                 gop: int = 2, chunks_size: int = DEFAULT_CHUNK_SIZE,
                 data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
                 video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB) -> None:
        if int(fps) != fps or fps < 1:
            raise ValueError(f"fps must be a positive integer, got {fps}")
        if not (0 <= int(crf) <= 51) or int(gop) < 1:
            raise ValueError(f"crf must be in [0, 51] and gop >= 1, got {crf} and {gop}")
        if min(data_files_size_in_mb, video_files_size_in_mb) < 0 or chunks_size < 1:
            raise ValueError(f"file sizes must be >= 0 MB and chunks_size >= 1, got "
                             f"{data_files_size_in_mb}, {video_files_size_in_mb}, {chunks_size}")
        _pa()
        self.root = check_output_dir(root, overwrite)
        self.overwrite = overwrite
        self.features = _check_features(features)
        self.fps, self.robot_type, self.crf, self.gop = int(fps), robot_type, int(crf), int(gop)
        self.chunks_size = int(chunks_size)
        self.data_mb, self.video_mb = float(data_files_size_in_mb), float(video_files_size_in_mb)
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.root.parent.mkdir(parents=True, exist_ok=True)
        self.stage = Path(tempfile.mkdtemp(prefix=f"{self.root.name}.tmp-", dir=self.root.parent))
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self.total_frames = 0
        all_features = {**self.features, **DEFAULT_FEATURES}
        self._pools = {k: _Pool() for k, f in all_features.items() if f["dtype"] != "string"}
        self._data_at = (0, 0)  # (chunk, file) of the data file being filled
        self._rows: list[dict[str, np.ndarray]] = []
        self._rows_mb = 0.0
        self._video_at = dict.fromkeys(self.video_keys, (0, 0))
        self._videos: dict[str, _VideoFile] = {}
        self._done = False

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, *exc) -> None:
        if not self._done:
            self.abort()

    # ------------------------------------------------------------------ episodes
    def add_episode(self, frames: Mapping[str, Any], task: str,
                    meta: Mapping[str, Any] | None = None) -> int:
        """Add one episode; returns its episode index.

        Args:
            frames: per feature of the writer, its ``n`` rows: ``(n, *shape)`` (``(n,)``
                also for shape ``[1]``); a video feature ``(n, H, W, 3)`` or grey
                ``(n, H, W)`` uint8.
            task: the episode's task text (``meta/tasks.parquet``).
            meta: more episode columns (str, int, float, lists of them), the same keys
                for every episode; not the writer's own column names.

        Raises:
            ValueError: a missing or unknown feature, a wrong shape or dtype, no frames.
        """
        if self._done:
            raise RuntimeError("the dataset is finalized")
        meta = dict(meta or {})
        self._check_meta(meta)
        cols = self._columns(frames)
        n = len(cols["index"])
        ep = len(self.episodes)
        task_index = self.tasks.setdefault(str(task), len(self.tasks))
        cols["episode_index"][:] = ep
        cols["task_index"][:] = task_index
        cols["index"] += self.total_frames
        row: dict[str, Any] = {"episode_index": ep, "tasks": [str(task)], "length": n,
                               "data/chunk_index": self._data_at[0],
                               "data/file_index": self._data_at[1],
                               "dataset_from_index": self.total_frames,
                               "dataset_to_index": self.total_frames + n}
        for key in self.video_keys:
            video = self._video(key)
            row[f"videos/{key}/chunk_index"] = self._video_at[key][0]
            row[f"videos/{key}/file_index"] = self._video_at[key][1]
            row[f"videos/{key}/from_timestamp"] = video.frames / self.fps
            video.write(cols[key])
            row[f"videos/{key}/to_timestamp"] = video.frames / self.fps
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        for key, pool in self._pools.items():
            image = key in self.video_keys
            stats = _image_stats(cols[key]) if image else _vector_stats(cols[key])
            pool.add(None if image else cols[key], stats, image)
            dtype = {**self.features, **DEFAULT_FEATURES}[key]["dtype"]
            for name, value in _jsonable(stats, dtype).items():
                row[f"stats/{key}/{name}"] = value
        row.update(meta)
        self.episodes.append(row)
        self.total_frames += n
        self._rows.append({k: v for k, v in cols.items() if k not in self.video_keys})
        self._rows_mb += sum(v.nbytes for k, v in cols.items() if k not in self.video_keys) / 2**20
        self._roll_over()
        return ep

    def _check_meta(self, meta: dict[str, Any]) -> None:
        for key in meta:
            if key in _RESERVED or key.startswith(_RESERVED_PREFIXES):
                raise ValueError(f"episode column {key!r} is the writer's own")
        if self.episodes:
            first = [k for k in self.episodes[0] if k not in self._own_columns()]
            if sorted(first) != sorted(meta):
                raise ValueError(f"every episode needs the same meta keys: got {sorted(meta)}, "
                                 f"the first episode had {sorted(first)}")

    def _own_columns(self) -> set[str]:
        row = self.episodes[0]
        return {k for k in row if k in _RESERVED or k.startswith(_RESERVED_PREFIXES)}

    def _columns(self, frames: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The episode's columns (features and defaults), checked and typed."""
        missing = sorted(set(self.features) - set(frames))
        unknown = sorted(set(frames) - set(self.features))
        if missing or unknown:
            raise ValueError(f"frames must hold exactly the writer's features: missing "
                             f"{missing}, unknown {unknown}")
        lengths = {k: len(v) for k, v in frames.items()}
        n = next(iter(lengths.values()))
        if len(set(lengths.values())) != 1:
            raise ValueError(f"features have different frame counts: {lengths}")
        if n < 1:
            raise ValueError("an episode needs at least one frame")
        cols: dict[str, np.ndarray] = {}
        for key, ft in self.features.items():
            value = np.asarray(frames[key])
            if ft["dtype"] == "video":
                h, w, c = ft["shape"]
                if value.dtype != np.uint8:
                    raise ValueError(f"video feature {key!r} needs uint8 frames, got {value.dtype}")
                if value.shape == (n, h, w):
                    value = np.repeat(value[..., None], c, axis=-1)
                if value.shape != (n, h, w, c):
                    raise ValueError(f"video feature {key!r}: frames of shape {value.shape[1:]}, "
                                     f"expected ({h}, {w}, {c}) or ({h}, {w})")
            elif ft["dtype"] == "string":
                value = np.asarray(value, dtype=str).reshape(n)
            else:
                d = ft["shape"][0]
                if d == 1 and value.shape == (n,):
                    value = value.reshape(n, 1)
                if value.shape != (n, d):
                    raise ValueError(f"feature {key!r}: shape {value.shape}, expected ({n}, {d})")
                value = value.astype(ft["dtype"])
            cols[key] = value
        idx = np.arange(n, dtype=np.int64)
        cols.update(timestamp=(idx / self.fps).astype(np.float32).reshape(n, 1),
                    frame_index=idx.reshape(n, 1), episode_index=np.zeros((n, 1), np.int64),
                    index=idx.reshape(n, 1).copy(), task_index=np.zeros((n, 1), np.int64))
        return cols

    def _video(self, key: str) -> _VideoFile:
        if key not in self._videos:
            h, w, _ = self.features[key]["shape"]
            chunk, file = self._video_at[key]
            path = self.stage / VIDEO_PATH.format(video_key=key, chunk_index=chunk,
                                                  file_index=file)
            self._videos[key] = _VideoFile(path, w, h, self.fps, self.crf, self.gop)
        return self._videos[key]

    def _next(self, at: tuple[int, int]) -> tuple[int, int]:
        chunk, file = at
        return (chunk + 1, 0) if file == self.chunks_size - 1 else (chunk, file + 1)

    def _roll_over(self) -> None:
        """Close a data or video file that has passed its size for the next episode."""
        if self._rows_mb >= self.data_mb:
            self._flush_rows()
            self._data_at = self._next(self._data_at)
        for key in self.video_keys:
            video = self._videos.get(key)
            if video is not None and video.size_mb() >= self.video_mb:
                video.close()
                del self._videos[key]
                self._video_at[key] = self._next(self._video_at[key])

    def _flush_rows(self) -> None:
        if not self._rows:
            return
        pa, pq = _pa()
        names = [*[k for k in self.features if k not in self.video_keys], *DEFAULT_FEATURES]
        all_features = {**self.features, **DEFAULT_FEATURES}
        arrays = []
        for name in names:
            value = np.concatenate([r[name] for r in self._rows])
            arrays.append(_arrow_column(pa, value, all_features[name]))
        table = pa.Table.from_arrays(arrays, names=names)
        chunk, file = self._data_at
        path = self.stage / DATA_PATH.format(chunk_index=chunk, file_index=file)
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)
        self._rows, self._rows_mb = [], 0.0

    # ------------------------------------------------------------------ finish
    def finalize(self) -> Path:
        """Write the metadata, close the files and move the dataset onto ``root``."""
        if self._done:
            raise RuntimeError("the dataset is finalized")
        if not self.episodes:
            raise ValueError("no episode was added: nothing to write")
        try:
            self._flush_rows()
            for video in self._videos.values():
                video.close()
            self._videos.clear()
            self._write_meta()
            self._publish()
        except BaseException:
            self.abort()
            raise
        self._done = True
        return self.root

    def _write_meta(self) -> None:
        pa, pq = _pa()
        all_features = {**self.features, **DEFAULT_FEATURES}
        stats = {k: _jsonable(p.result(), all_features[k]["dtype"])
                 for k, p in self._pools.items()}
        write_json_atomic(self.stage / STATS_PATH, stats)
        # Tasks: a pandas frame with the task text as its index (named "task"), as
        # pandas.DataFrame.to_parquet stores it; lerobot reads it with pd.read_parquet.
        tasks = sorted(self.tasks, key=self.tasks.get)
        table = pa.table({"task_index": pa.array([self.tasks[t] for t in tasks], pa.int64()),
                          "task": pa.array(tasks, pa.string())})
        table = table.replace_schema_metadata({b"pandas": json.dumps(_pandas_meta(pa)).encode()})
        with atomic_path(self.stage / TASKS_PATH) as tmp:
            pq.write_table(table, tmp)
        columns = list(self.episodes[0])
        ep_table = pa.table({c: _episode_column(pa, [e[c] for e in self.episodes])
                             for c in columns})
        with atomic_path(self.stage / EPISODES_PATH.format(chunk_index=0, file_index=0)) as tmp:
            pq.write_table(ep_table, tmp)
        features = {}
        for key, ft in all_features.items():
            features[key] = dict(ft)
            if ft["dtype"] == "video":
                h, w, c = ft["shape"]
                features[key]["info"] = {
                    "video.height": h, "video.width": w, "video.codec": "h264",
                    "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                    "video.fps": self.fps, "video.channels": c, "has_audio": False}
            else:
                features[key]["fps"] = self.fps
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": self.robot_type,
                "total_episodes": len(self.episodes), "total_frames": self.total_frames,
                "total_tasks": len(self.tasks), "chunks_size": self.chunks_size,
                "data_files_size_in_mb": _num(self.data_mb),
                "video_files_size_in_mb": _num(self.video_mb),
                "fps": self.fps, "splits": {"train": f"0:{len(self.episodes)}"},
                "data_path": DATA_PATH, "video_path": VIDEO_PATH if self.video_keys else None,
                "features": features}
        write_json_atomic(self.stage / INFO_PATH, info)

    def _publish(self) -> None:
        """Rename the staging folder onto ``root`` (an old ``root`` moved aside first)."""
        check_output_dir(self.root, self.overwrite)
        old = None
        if self.root.exists():
            old = Path(tempfile.mkdtemp(prefix=f"{self.root.name}.old-", dir=self.root.parent))
            os.rmdir(old)
            os.replace(self.root, old)
        try:
            os.replace(self.stage, self.root)
        except BaseException:
            if old is not None:
                os.replace(old, self.root)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def abort(self) -> None:
        """Drop everything written so far (``root`` is untouched)."""
        for video in self._videos.values():
            video.abort()
        self._videos.clear()
        self._done = True
        shutil.rmtree(self.stage, ignore_errors=True)


def _num(value: float) -> int | float:
    """An integral float as int (as lerobot writes the file sizes)."""
    return int(value) if float(value).is_integer() else float(value)


def _arrow_column(pa, value: np.ndarray, ft: Mapping[str, Any]):
    """A frame column: scalars for shape [1], fixed-size lists for [n]."""
    dtype = ft["dtype"]
    if dtype == "string":
        return pa.array(value.reshape(-1).tolist(), pa.string())
    typ = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(),
           "int32": pa.int32(), "bool": pa.bool_()}[dtype]
    d = ft["shape"][0]
    flat = pa.array(np.ascontiguousarray(value).reshape(-1), typ)
    return flat if d == 1 else pa.FixedSizeListArray.from_arrays(flat, d)


def _episode_column(pa, values: list):
    """An episodes column from one Python value per episode (NaN kept as NaN)."""
    return pa.array(values)


def _pandas_meta(pa) -> dict[str, Any]:
    """The ``pandas`` schema metadata of a frame with a ``task_index`` column and a
    string index named ``task`` (what ``DataFrame.to_parquet`` writes)."""
    return {"index_columns": ["task"],
            "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [{"name": "task_index", "field_name": "task_index",
                         "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
                        {"name": "task", "field_name": "task", "pandas_type": "unicode",
                         "numpy_type": "object", "metadata": None}],
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3"}


# ----------------------------------------------------------------------------- reader
class LocalLeRobotDataset:
    """A LeRobotDataset v3.0 folder read from its files (see :func:`load_lerobot_dataset`).

    Attributes:
        root: the folder; info: ``meta/info.json``; features: its features; fps.
        stats: ``meta/stats.json`` (lists as numpy arrays).
        tasks: task_index -> task text (``meta/tasks.parquet``).
        episodes: one dict per episode (``meta/episodes``), in episode order.
        video_keys: the features of dtype ``"video"``.
    """

    def __init__(self, root: Path | str) -> None:
        pa, pq = _pa()
        self.root = Path(root)
        info_path = self.root / INFO_PATH
        if not info_path.is_file():
            raise FileNotFoundError(f"{self.root} is not a LeRobot dataset: no {INFO_PATH}")
        self.info = json.loads(info_path.read_text())
        version = self.info.get("codebase_version")
        if version != CODEBASE_VERSION:
            raise ValueError(f"{self.root}: codebase_version {version!r}; this reader reads "
                             f"{CODEBASE_VERSION!r}")
        self.features = self.info["features"]
        self.fps = int(self.info["fps"])
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        stats = json.loads((self.root / STATS_PATH).read_text())
        self.stats = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in stats.items()}
        self.tasks = _read_tasks(pq, self.root / TASKS_PATH)
        paths = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not paths:
            raise FileNotFoundError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet")
        rows = [r for p in paths for r in pq.read_table(p).to_pylist()]
        self.episodes = sorted(rows, key=lambda r: r["episode_index"])
        files = list(dict.fromkeys((e["data/chunk_index"], e["data/file_index"])
                                   for e in self.episodes))
        tables = [pq.read_table(self.root / self.info["data_path"].format(
            chunk_index=c, file_index=f)) for c, f in files]
        self.table = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
        index = self.column("index")
        if not np.array_equal(index, np.arange(len(index))):
            raise ValueError(f"{self.root}: the data's 'index' column is not 0..{len(index) - 1}")
        self._columns: dict[str, np.ndarray] = {}
        self._decoded: dict[str, tuple[Path, np.ndarray]] = {}

    def __len__(self) -> int:
        return self.table.num_rows

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def column(self, name: str) -> np.ndarray:
        """Every frame's value of a parquet feature: ``(N,)`` for shape [1], ``(N, n)``
        for [n] (numpy, the feature's dtype)."""
        col = self.table.column(name).combine_chunks()
        ft = self.features[name]
        if ft["dtype"] == "string":
            return np.asarray(col.to_pylist(), dtype=object)
        if ft["shape"][0] == 1 and len(ft["shape"]) == 1:
            return col.to_numpy(zero_copy_only=False)
        return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), ft["shape"][0])

    def _cached(self, name: str) -> np.ndarray:
        if name not in self._columns:
            self._columns[name] = self.column(name)
        return self._columns[name]

    def video_frames(self, key: str, chunk: int, file: int) -> np.ndarray:
        """Every frame of one video file, (n, H, W, 3) uint8 (the last file decoded is
        kept)."""
        path = self.root / self.info["video_path"].format(video_key=key, chunk_index=chunk,
                                                          file_index=file)
        cached = self._decoded.get(key)
        if cached is None or cached[0] != path:
            self._decoded[key] = (path, decode_video(path))
        return self._decoded[key][1]

    def frame_image(self, key: str, idx: int) -> np.ndarray:
        """The (H, W, 3) uint8 frame of video feature ``key`` for dataset row ``idx``: the
        one at ``from_timestamp + timestamp`` of its episode's video file."""
        ep = self.episodes[int(self._cached("episode_index")[idx])]
        t = float(ep[f"videos/{key}/from_timestamp"]) + float(self._cached("timestamp")[idx])
        frames = self.video_frames(key, ep[f"videos/{key}/chunk_index"],
                                   ep[f"videos/{key}/file_index"])
        k = round(t * self.fps)
        if abs(k / self.fps - t) > TOLERANCE_S or not 0 <= k < len(frames):
            raise ValueError(f"{key}: no video frame at {t:.4f} s (the file has {len(frames)} "
                             f"frames at {self.fps} fps)")
        return frames[k]

    def __getitem__(self, idx: int) -> dict[str, Any]:
        """Row ``idx`` as ``LeRobotDataset.__getitem__`` gives it: torch tensors (0-d
        for shape [1]), video frames as float32 (3, H, W) in [0, 1], and ``"task"``."""
        import torch

        idx = int(idx)
        if not 0 <= idx < len(self):
            raise IndexError(f"index {idx} out of range for {len(self)} frames")
        item: dict[str, Any] = {}
        for name, ft in self.features.items():
            if ft["dtype"] == "video":
                img = self.frame_image(name, idx)
                item[name] = torch.from_numpy(img.transpose(2, 0, 1).astype(np.float32) / 255.0)
            elif ft["dtype"] == "string":
                item[name] = str(self._cached(name)[idx])
            else:
                item[name] = torch.as_tensor(np.array(self._cached(name)[idx]))
        item["task"] = self.tasks[int(item["task_index"])]
        return item


def _read_tasks(pq, path: Path) -> dict[int, str]:
    """task_index -> task text, the text being the pandas index column."""
    table = pq.read_table(path)
    meta = table.schema.metadata or {}
    index_cols = json.loads(meta[b"pandas"])["index_columns"] if b"pandas" in meta else []
    text_col = next((c for c in index_cols if isinstance(c, str)), None)
    if text_col is None:
        text_col = "task" if "task" in table.column_names else "__index_level_0__"
    return dict(zip(table.column("task_index").to_pylist(), table.column(text_col).to_pylist(),
                    strict=True))


def decode_video(path: Path | str) -> np.ndarray:
    """All frames of a video file, (n, H, W, 3) uint8 (imageio's ffmpeg)."""
    gen = _ffmpeg().read_frames(str(path), pix_fmt="rgb24")
    meta = gen.__next__()
    w, h = meta["size"]
    frames = [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in gen]
    return np.stack(frames) if frames else np.zeros((0, h, w, 3), np.uint8)


def load_lerobot_dataset(root: Path | str) -> LocalLeRobotDataset:
    """Read the LeRobotDataset v3.0 at ``root`` from its documented files: ``info.json``
    (features, fps, path templates), the episodes parquet (data and video file indices,
    from/to indices and timestamps), the data parquet and the videos (decoded with
    imageio's ffmpeg; a row's frame is the one at ``from_timestamp + timestamp``).

    ``len(ds)`` frames; ``ds[i]`` a dict like ``LeRobotDataset.__getitem__``'s.

    Raises:
        FileNotFoundError: no ``meta/info.json`` or episodes parquet.
        ValueError: another codebase version, or an inconsistent index.
    """
    return LocalLeRobotDataset(root)

