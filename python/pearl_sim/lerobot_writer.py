"""A LeRobot v3.0 dataset writer on pyarrow only (no `datasets`, no `lerobot`, no torch).

Layout, as lerobot's `LeRobotDatasetMetadata` / `DatasetWriter` (codebase v3.0) produce it:

    meta/info.json
    meta/stats.json
    meta/tasks.parquet                               (task string is the pandas index, column task_index)
    meta/episodes/chunk-000/file-000.parquet         (one row per episode)
    data/chunk-000/file-000.parquet                  (one row per frame; images embedded as PNG)

Image features are stored in the parquet (dtype `image`: struct {bytes: PNG, path: null}),
not as videos, so `video_path` is null. Data files roll over to file-001, ... once they reach
`data_files_size_in_mb` (100 MB by default, lerobot's DEFAULT_DATA_FILE_SIZE_IN_MB), and
chunks after `chunks_size` (1000) files, exactly as lerobot's `update_chunk_file_indices`.

Statistics: every numeric feature gets min / max / mean / std / count / q01 / q10 / q50 /
q90 / q99 (lerobot's DEFAULT_QUANTILES). Images are per channel on a 0-1 scale with shape
(3, 1, 1). Per-episode stats go to the episodes table (`stats/<feature>/<stat>` columns);
`meta/stats.json` holds *exact* statistics over all frames (the dataset is written in one
pass, so there is no need for lerobot's aggregation of per-episode summaries). Image stats
use every pixel of every frame (lerobot samples and downsamples); for uint8 pixels a
256-bin histogram gives exact quantiles.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .common import PearlSimError, encode_png, write_json

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
QUANTILES = [0.01, 0.10, 0.50, 0.90, 0.99]
QUANTILE_KEYS = [f"q{int(round(q * 100)):02d}" for q in QUANTILES]

DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _arrow_type(ft: dict) -> pa.DataType:
    dtype, shape = ft["dtype"], list(ft["shape"])
    if dtype == "image":
        return IMAGE_STRUCT
    base = pa.from_numpy_dtype(np.dtype(dtype))
    if shape == [1]:
        return base
    if len(shape) == 1:
        return pa.list_(base, shape[0])  # HF datasets Sequence(length=n) -> fixed_size_list
    raise PearlSimError(f"unsupported feature shape {shape} (only scalars, vectors and images)")


def _hf_feature(ft: dict) -> dict:
    """HF `datasets` feature JSON, stored in the parquet schema metadata as datasets does."""
    dtype, shape = ft["dtype"], list(ft["shape"])
    if dtype == "image":
        return {"_type": "Image"}
    if shape == [1]:
        return {"dtype": dtype, "_type": "Value"}
    return {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "Sequence"}


def _quantile_sorted(x: np.ndarray, q: float) -> np.ndarray:
    return np.quantile(x, q, axis=0)


def vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Stats over axis 0 of an (N,) or (N, D) array; (N,) features give shape-(1,) stats."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    n = x.shape[0]
    if n == 0:
        raise PearlSimError("cannot compute statistics of an empty feature")
    out = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([n], dtype=np.int64),
    }
    for q, k in zip(QUANTILES, QUANTILE_KEYS):
        out[k] = _quantile_sorted(x, q) if n >= 2 else out["mean"].copy()
    return out


def _hist_quantile(hist: np.ndarray, q: float) -> float:
    """numpy's default (linear) quantile of integer data 0..255 given its histogram."""
    n = int(hist.sum())
    pos = q * (n - 1)
    lo_i, hi_i = int(np.floor(pos)), int(np.ceil(pos))
    cum = np.cumsum(hist)
    lo_v = int(np.searchsorted(cum, lo_i, side="right"))
    hi_v = int(np.searchsorted(cum, hi_i, side="right"))
    return lo_v + (hi_v - lo_v) * (pos - lo_i)


def image_hist(frames: np.ndarray) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (3, 256) pixel histograms."""
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise PearlSimError(f"images must be uint8 (N, H, W, 3), got {frames.dtype} {frames.shape}")
    return np.stack([np.bincount(frames[..., c].reshape(-1), minlength=256) for c in range(3)]).astype(np.int64)


def image_stats_from_hist(hist: np.ndarray, n_images: int) -> dict[str, np.ndarray]:
    """Per-channel stats on a 0-1 scale, each of shape (3, 1, 1); count = number of images."""
    vals = np.arange(256, dtype=np.float64)
    out: dict[str, list] = {k: [] for k in ["min", "max", "mean", "std", *QUANTILE_KEYS]}
    for c in range(3):
        h = hist[c]
        n = h.sum()
        nz = np.nonzero(h)[0]
        mean = float((h * vals).sum() / n)
        var = float((h * (vals - mean) ** 2).sum() / n)
        out["min"].append(nz[0])
        out["max"].append(nz[-1])
        out["mean"].append(mean)
        out["std"].append(np.sqrt(var))
        for q, k in zip(QUANTILES, QUANTILE_KEYS):
            out[k].append(_hist_quantile(h, q))
    res = {k: (np.asarray(v, dtype=np.float64) / 255.0).reshape(3, 1, 1) for k, v in out.items()}
    res["count"] = np.array([n_images], dtype=np.int64)
    return res


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in stats.items()}


class LeRobotWriter:
    """Write episodes one at a time; call `finalize()` at the end (or use as a context manager).

    `features` maps names to {dtype, shape, names} for the user features; lerobot's default
    features (timestamp, frame_index, episode_index, index, task_index) are added here.
    """

    def __init__(self, root: str | Path, fps: int, features: dict[str, dict], robot_type: str | None = None,
                 overwrite: bool = False, data_files_size_in_mb: int = DEFAULT_DATA_FILE_SIZE_IN_MB,
                 chunks_size: int = DEFAULT_CHUNK_SIZE):
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise PearlSimError(f"output directory {self.root} exists and is not empty (use --overwrite)")
            shutil.rmtree(self.root)
        if fps <= 0:
            raise PearlSimError(f"fps must be positive, got {fps}")
        for k in DEFAULT_FEATURES:
            if k in features:
                raise PearlSimError(f"feature {k!r} is added by the writer; do not pass it")
        self.root.mkdir(parents=True, exist_ok=True)
        self.fps = int(fps)
        self.features = {**{k: dict(v, shape=list(v["shape"])) for k, v in features.items()}, **DEFAULT_FEATURES}
        self.robot_type = robot_type
        self.data_files_size_in_mb = data_files_size_in_mb
        self.chunks_size = chunks_size
        self.schema = pa.schema(
            [(k, _arrow_type(ft)) for k, ft in self.features.items()],
            metadata={"huggingface": json.dumps({"info": {"features": {k: _hf_feature(ft) for k, ft in self.features.items()}}})},
        )
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self.total_frames = 0
        self._chunk, self._file = 0, 0
        self._file_bytes = 0
        self._writer: pq.ParquetWriter | None = None
        self._numeric: dict[str, list[np.ndarray]] = {k: [] for k, ft in self.features.items() if ft["dtype"] != "image"}
        self._img_hist: dict[str, np.ndarray] = {k: np.zeros((3, 256), np.int64) for k, ft in self.features.items() if ft["dtype"] == "image"}
        self._finalized = False
        write_json(self._info(), self.root / "meta/info.json")

    # -- info -------------------------------------------------------------------------
    def _info(self) -> dict:
        n = len(self.episodes)
        return {
            "codebase_version": CODEBASE_VERSION,
            "fps": self.fps,
            "features": self.features,
            "total_episodes": n,
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_files_size_in_mb,
            "video_files_size_in_mb": DEFAULT_VIDEO_FILE_SIZE_IN_MB,
            "data_path": DATA_PATH,
            "video_path": None,
            "robot_type": self.robot_type,
            "splits": {"train": f"0:{n}"} if n else {},
        }

    # -- episodes ---------------------------------------------------------------------
    def add_episode(self, frames: dict[str, np.ndarray], task: str) -> int:
        """Append one episode. `frames[key]` is (T, ...) for every user feature. Returns its index."""
        if self._finalized:
            raise PearlSimError("writer already finalized")
        if not isinstance(task, str) or not task:
            raise PearlSimError("each episode needs a non-empty task string")
        user_keys = [k for k in self.features if k not in DEFAULT_FEATURES]
        missing = set(user_keys) - set(frames)
        extra = set(frames) - set(user_keys)
        if missing or extra:
            raise PearlSimError(f"episode features mismatch: missing {sorted(missing)}, unexpected {sorted(extra)}")
        lengths = {k: len(frames[k]) for k in user_keys}
        T = next(iter(lengths.values()))
        if T == 0 or any(v != T for v in lengths.values()):
            raise PearlSimError(f"episode features must share a non-zero length, got {lengths}")

        ep_index = len(self.episodes)
        if task not in self.tasks:
            self.tasks[task] = len(self.tasks)
        task_index = self.tasks[task]
        cols: dict[str, Any] = {}
        ep_stats: dict[str, dict[str, np.ndarray]] = {}
        for k in user_keys:
            ft = self.features[k]
            if ft["dtype"] == "image":
                imgs = np.asarray(frames[k])
                exp = tuple(ft["shape"])
                if imgs.dtype != np.uint8 or imgs.shape[1:] != exp:
                    raise PearlSimError(f"{k}: expected uint8 (T, {exp}), got {imgs.dtype} {imgs.shape}")
                cols[k] = pa.array([{"bytes": encode_png(im), "path": None} for im in imgs], type=IMAGE_STRUCT)
                h = image_hist(imgs)
                self._img_hist[k] += h
                ep_stats[k] = image_stats_from_hist(h, T)
            else:
                arr = np.asarray(frames[k], dtype=np.dtype(ft["dtype"]))
                shape = ft["shape"]
                if (shape == [1] and arr.shape not in ((T,), (T, 1))) or (shape != [1] and arr.shape != (T, *shape)):
                    raise PearlSimError(f"{k}: expected shape (T, {shape}), got {arr.shape}")
                if not np.all(np.isfinite(arr)):
                    raise PearlSimError(f"{k}: non-finite values in episode {ep_index}")
                cols[k] = self._arrow_column(arr.reshape(T, -1) if shape != [1] else arr.reshape(T), ft)
                self._numeric[k].append(arr.reshape(T, -1) if shape != [1] else arr.reshape(T))
                ep_stats[k] = vector_stats(arr.reshape(T, -1) if shape != [1] else arr.reshape(T))

        defaults = {
            "timestamp": (np.arange(T, dtype=np.float64) / self.fps).astype(np.float32),
            "frame_index": np.arange(T, dtype=np.int64),
            "episode_index": np.full(T, ep_index, dtype=np.int64),
            "index": np.arange(self.total_frames, self.total_frames + T, dtype=np.int64),
            "task_index": np.full(T, task_index, dtype=np.int64),
        }
        for k, v in defaults.items():
            cols[k] = pa.array(v, type=_arrow_type(self.features[k]))
            self._numeric[k].append(v)
            ep_stats[k] = vector_stats(v)

        table = pa.table([cols[k] for k in self.features], schema=self.schema)
        self._maybe_roll(table.nbytes)
        if self._writer is None:
            path = self.root / DATA_PATH.format(chunk_index=self._chunk, file_index=self._file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(path, schema=self.schema, compression="snappy", use_dictionary=True)
        self._writer.write_table(table)  # one row group per episode
        self._file_bytes += table.nbytes

        ep = {
            "episode_index": ep_index,
            "tasks": [task],
            "length": T,
            "data/chunk_index": self._chunk,
            "data/file_index": self._file,
            "dataset_from_index": self.total_frames,
            "dataset_to_index": self.total_frames + T,
        }
        for f, s in ep_stats.items():
            for sk, sv in s.items():
                ep[f"stats/{f}/{sk}"] = np.asarray(sv).tolist()
        ep["meta/episodes/chunk_index"] = 0
        ep["meta/episodes/file_index"] = 0
        self.episodes.append(ep)
        self.total_frames += T
        return ep_index

    @staticmethod
    def _arrow_column(arr: np.ndarray, ft: dict) -> pa.Array:
        typ = _arrow_type(ft)
        if pa.types.is_fixed_size_list(typ):
            flat = pa.array(arr.reshape(-1), type=typ.value_type)
            return pa.FixedSizeListArray.from_arrays(flat, typ.list_size)
        return pa.array(arr, type=typ)

    def _maybe_roll(self, incoming_bytes: int) -> None:
        limit = self.data_files_size_in_mb * 1024 * 1024
        if self._writer is not None and self._file_bytes + incoming_bytes >= limit:
            self._writer.close()
            self._writer = None
            self._file_bytes = 0
            if self._file == self.chunks_size - 1:
                self._chunk, self._file = self._chunk + 1, 0
            else:
                self._file += 1

    # -- finalize ---------------------------------------------------------------------
    def finalize(self) -> dict:
        if self._finalized:
            return self._info()
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if not self.episodes:
            raise PearlSimError("no episodes were written (all failed?); nothing to finalize")
        self._write_tasks()
        self._write_episodes()
        self._write_stats()
        info = self._info()
        write_json(info, self.root / "meta/info.json")
        self._finalized = True
        return info

    def _write_tasks(self) -> None:
        names = sorted(self.tasks, key=self.tasks.get)
        pandas_meta = {
            "index_columns": ["task"],
            "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                                "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
            ],
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3",
        }
        schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                           metadata={"pandas": json.dumps(pandas_meta)})
        table = pa.table([pa.array([self.tasks[t] for t in names], pa.int64()), pa.array(names, pa.string())], schema=schema)
        (self.root / TASKS_PATH).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, self.root / TASKS_PATH)

    def _write_episodes(self) -> None:
        keys = list(self.episodes[0].keys())
        table = pa.Table.from_pydict({k: [ep[k] for ep in self.episodes] for k in keys})
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path, compression="snappy")

    def _write_stats(self) -> None:
        stats: dict[str, dict[str, np.ndarray]] = {}
        for k, parts in self._numeric.items():
            stats[k] = vector_stats(np.concatenate(parts, axis=0))
        for k, h in self._img_hist.items():
            stats[k] = image_stats_from_hist(h, self.total_frames)
        write_json(_jsonable(stats), self.root / "meta/stats.json")

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.finalize()
        elif self._writer is not None:
            self._writer.close()
            self._writer = None


def read_lerobot_dataset(root: str | Path) -> dict[str, Any]:
    """Read back a dataset written here (or by lerobot, image-in-parquet flavour) with pyarrow."""
    root = Path(root)
    info_path = root / "meta/info.json"
    if not info_path.is_file():
        raise PearlSimError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    info = json.loads(info_path.read_text())
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise PearlSimError(f"{root}: codebase_version {info.get('codebase_version')!r}, expected {CODEBASE_VERSION}")
    episodes = pa.concat_tables([pq.read_table(p) for p in sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))])
    data_files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    data = pa.concat_tables([pq.read_table(p) for p in data_files])
    tasks = pq.read_table(root / TASKS_PATH)
    stats = json.loads((root / "meta/stats.json").read_text())
    return {"info": info, "episodes": episodes, "data": data, "tasks": tasks, "stats": stats, "data_files": data_files}


def read_episodes(root: str | Path):
    """Yield `(frames, task)` for every episode of a dataset written here, in episode order:
    `frames` as `LeRobotWriter.add_episode` takes it (user features only, images decoded from
    PNG to uint8 arrays), so `add_episode(*ep)` copies an episode losslessly."""
    from .common import decode_png

    ds = read_lerobot_dataset(root)
    features = ds["info"]["features"]
    user = [k for k in features if k not in DEFAULT_FEATURES]
    data = ds["data"]
    tasks = ds["episodes"].column("tasks").to_pylist()
    starts = ds["episodes"].column("dataset_from_index").to_pylist()
    ends = ds["episodes"].column("dataset_to_index").to_pylist()
    first = int(data.column("index")[0].as_py()) if data.num_rows else 0
    for ep_tasks, lo, hi in zip(tasks, starts, ends):
        rows = data.slice(lo - first, hi - lo)
        frames: dict[str, np.ndarray] = {}
        for k in user:
            col = rows.column(k).to_pylist()
            if features[k]["dtype"] == "image":
                frames[k] = np.stack([decode_png(c["bytes"]) for c in col])
            else:
                frames[k] = np.asarray(col, dtype=np.dtype(features[k]["dtype"]))
        yield frames, ep_tasks[0]
