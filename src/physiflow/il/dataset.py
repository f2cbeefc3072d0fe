"""Demonstration datasets in the LeRobotDataset v3.0 layout, written and read with pyarrow.

    meta/info.json                       codebase_version "v3.0", fps, features, totals, paths
    meta/stats.json                      min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/tasks.parquet                   task strings (the index) and their task_index
    meta/episodes/chunk-000/file-000.parquet
    data/chunk-000/file-NNN.parquet      one file per episode

Each episode is written to its own data file (through a temporary file and a rename), and then
all of ``meta/`` is rewritten the same way, so an interrupted recording leaves every finished
episode in a dataset that loads; a data file that the metadata does not list is ignored.
Frames carry ``observation.state``, ``action``, ``task`` (through ``task_index``) and
optionally ``observation.images.<camera>`` (PNG bytes, bit-exact on reload).
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from physiflow.errors import UserError

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
META_FILES = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet", EPISODES_PATH)
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


@dataclass(frozen=True)
class Feature:
    """A per-frame feature: ``float32`` vectors or ``image`` (H, W, 3 uint8)."""

    dtype: str
    shape: tuple[int, ...]
    names: tuple[str, ...] | None = None

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"dtype": self.dtype, "shape": list(self.shape), "names": None}
        if self.names is not None:
            d["names"] = list(self.names)
        elif self.dtype == "image":
            d["names"] = ["height", "width", "channels"]
        return d


# -- small I/O helpers --------------------------------------------------------------------


def _atomic_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _atomic_table(path: Path, table: pa.Table) -> None:
    sink = io.BytesIO()
    pq.write_table(table, sink)
    _atomic_bytes(path, sink.getvalue())


def _atomic_json(path: Path, obj: Any) -> None:
    _atomic_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def encode_png(image: np.ndarray) -> bytes:
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", np.asarray(image, dtype=np.uint8), extension=".png")


def decode_png(data: bytes) -> np.ndarray:
    import imageio.v3 as iio

    return np.asarray(iio.imread(data, extension=".png"))


def _vector_type(dim: int) -> pa.DataType:
    return pa.list_(pa.float32(), dim)


def _stats(values: np.ndarray) -> dict[str, list]:
    """Per-dimension statistics of [N, d] values (images: per channel, shaped [C, 1, 1])."""
    v = values.astype(np.float64)
    q = np.quantile(v, QUANTILES, axis=0)
    out = {
        "min": v.min(0),
        "max": v.max(0),
        "mean": v.mean(0),
        "std": v.std(0),
        **{f"q{int(round(p * 100)):02d}": q[i] for i, p in enumerate(QUANTILES)},
    }
    out = {k: np.asarray(x).tolist() for k, x in out.items()}
    out["count"] = [int(v.shape[0])]
    return out


def _histogram_stats(counts: np.ndarray, images: int) -> dict[str, list]:
    """Per-channel statistics of uint8 pixels from their histograms ``counts`` [C, 256], scaled
    to [0, 1] and shaped [C, 1, 1] as LeRobot stores image stats. Exact over every pixel seen
    (quantiles interpolate linearly, as ``np.quantile``), at O(256) cost however many frames
    the dataset holds."""
    levels = np.arange(256) / 255.0
    out: dict[str, list] = {k: [] for k in ("min", "max", "mean", "std")}
    out.update({f"q{int(round(p * 100)):02d}": [] for p in QUANTILES})
    for c in counts:
        n = c.sum()
        cum = np.cumsum(c)
        present = np.flatnonzero(c)
        mean = (c * levels).sum() / n
        out["min"].append(levels[present[0]])
        out["max"].append(levels[present[-1]])
        out["mean"].append(mean)
        out["std"].append(np.sqrt(max((c * (levels - mean) ** 2).sum() / n, 0.0)))
        for p in QUANTILES:
            pos = p * (n - 1)  # position in the sorted pixels
            lo, frac = int(np.floor(pos)), pos - np.floor(pos)
            v_lo = levels[np.searchsorted(cum, lo, side="right")]
            v_hi = levels[np.searchsorted(cum, min(lo + 1, n - 1), side="right")]
            out[f"q{int(round(p * 100)):02d}"].append(v_lo + frac * (v_hi - v_lo))
    shaped = {k: [[[float(x)]] for x in v] for k, v in out.items()}
    shaped["count"] = [int(images)]
    return shaped


# -- writer -------------------------------------------------------------------------------


class DatasetWriter:
    """Create a dataset and append whole episodes to it."""

    def __init__(
        self,
        root: Path,
        fps: float,
        features: dict[str, Feature],
        robot_type: str | None = None,
        env_options: tuple[str, ...] = (),
    ):
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise UserError(f"--out {self.root} is a file; expected a directory for the dataset")
        if (self.root / "meta" / "info.json").exists():
            raise UserError(f"{self.root} already holds a dataset; choose another --out")
        for name in ("observation.state", "action"):
            if name not in features:
                raise UserError(f"a dataset needs a {name!r} feature")
        self.fps, self.features, self.robot_type = fps, dict(features), robot_type
        self.env_options = tuple(env_options)
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self._vectors: dict[str, list[np.ndarray]] = {
            k: [] for k, f in features.items() if f.dtype != "image"
        }
        # Images are not kept: their stats come from per-channel pixel histograms.
        self._histograms: dict[str, np.ndarray] = {
            k: np.zeros((f.shape[-1], 256), dtype=np.int64)
            for k, f in features.items()
            if f.dtype == "image"
        }
        self.total_frames = 0
        self._stats_frames, self._stats_cache = 0, {}

    def add_episode(self, frames: dict[str, np.ndarray], task: str) -> int:
        """Write one episode: ``frames[name]`` is [T, *shape] for every feature."""
        lengths = {k: len(frames[k]) for k in self.features if k in frames}
        missing = [k for k in self.features if k not in frames]
        if missing:
            raise UserError(f"episode is missing features {missing}")
        if len(set(lengths.values())) != 1:
            raise UserError(f"episode features have different lengths {lengths}")
        t = next(iter(lengths.values()))
        if t == 0:
            raise UserError("an episode needs at least one frame")
        for name, feat in self.features.items():
            arr = np.asarray(frames[name])
            if tuple(arr.shape[1:]) != feat.shape:
                raise UserError(
                    f"feature {name!r} has shape {arr.shape[1:]}, expected {feat.shape}"
                )
            if feat.dtype != "image" and not np.isfinite(arr).all():
                raise UserError(f"feature {name!r} has NaN or infinite values")

        ep = len(self.episodes)
        task_index = self.tasks.setdefault(task, len(self.tasks))
        start = self.total_frames
        columns: dict[str, pa.Array] = {}
        for name, feat in self.features.items():
            arr = np.asarray(frames[name])
            if feat.dtype == "image":
                images = np.asarray(arr, dtype=np.uint8)
                pixels = images.reshape(-1, feat.shape[-1])
                for ch in range(feat.shape[-1]):
                    self._histograms[name][ch] += np.bincount(pixels[:, ch], minlength=256)
                columns[name] = pa.array(
                    [{"bytes": encode_png(im), "path": None} for im in images],
                    type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
                )
            else:
                flat = arr.reshape(t, -1).astype(np.float32)
                self._vectors[name].append(flat)
                if feat.shape == (1,):  # LeRobot reads shape-[1] features as scalar columns
                    columns[name] = pa.array(flat[:, 0])
                else:
                    columns[name] = pa.FixedSizeListArray.from_arrays(
                        pa.array(flat.reshape(-1)), flat.shape[1]
                    )
        frame_index = np.arange(t, dtype=np.int64)
        columns["timestamp"] = pa.array((frame_index / self.fps).astype(np.float32))
        columns["frame_index"] = pa.array(frame_index)
        columns["episode_index"] = pa.array(np.full(t, ep, dtype=np.int64))
        columns["index"] = pa.array(np.arange(start, start + t, dtype=np.int64))
        columns["task_index"] = pa.array(np.full(t, task_index, dtype=np.int64))
        file_index = ep % CHUNK_SIZE
        chunk_index = ep // CHUNK_SIZE
        data_path = DATA_PATH.format(chunk_index=chunk_index, file_index=file_index)
        _atomic_table(self.root / data_path, pa.table(columns))

        self.total_frames += t
        self.episodes.append(
            {
                "episode_index": ep,
                "tasks": [task],
                "length": t,
                "data/chunk_index": chunk_index,
                "data/file_index": file_index,
                "dataset_from_index": start,
                "dataset_to_index": start + t,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
        )
        self._write_meta(exact=False)
        return ep

    def close(self) -> None:
        """Rewrite ``meta/`` with exact statistics (``add_episode`` refreshes the vector
        quantiles only when the frame count has grown by 2 %, so that recording stays linear
        in the number of frames; a recording killed before ``close`` keeps stats over at least
        98 % of its frames)."""
        if self.episodes:
            self._write_meta(exact=True)

    def _vector_stats(self, exact: bool) -> dict[str, dict]:
        if exact or self.total_frames >= 1.02 * self._stats_frames:
            self._stats_cache = {k: _stats(np.concatenate(v)) for k, v in self._vectors.items()}
            frame_index = np.concatenate([np.arange(e["length"]) for e in self.episodes])
            self._stats_cache["frame_index"] = _stats(frame_index[:, None].astype(np.float64))
            self._stats_cache["index"] = _stats(np.arange(self.total_frames)[:, None] * 1.0)
            self._stats_frames = self.total_frames
        return dict(self._stats_cache)

    def _write_meta(self, exact: bool) -> None:
        features = {k: f.to_json() for k, f in self.features.items()}
        features.update(INDEX_FEATURES)
        n = len(self.episodes)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": n,
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNK_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": self.fps,
            "splits": {"train": f"0:{n}"},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": features,
        }
        if self.env_options:  # what the observations depend on (a policy trained on them too)
            info["env_options"] = list(self.env_options)
        stats = self._vector_stats(exact)
        for k, h in self._histograms.items():
            stats[k] = _histogram_stats(h, self.total_frames)
        tasks = pa.table(
            {
                "task_index": pa.array(list(self.tasks.values()), type=pa.int64()),
                "task": pa.array(list(self.tasks.keys()), type=pa.string()),
            }
        )
        # pandas reads "task" back as the index, as LeRobot expects.
        tasks = tasks.replace_schema_metadata(
            {
                b"pandas": json.dumps(
                    {
                        "index_columns": ["task"],
                        "column_indexes": [],
                        "columns": [
                            {
                                "name": "task_index",
                                "field_name": "task_index",
                                "pandas_type": "int64",
                                "numpy_type": "int64",
                                "metadata": None,
                            },
                            {
                                "name": "task",
                                "field_name": "task",
                                "pandas_type": "unicode",
                                "numpy_type": "object",
                                "metadata": None,
                            },
                        ],
                        "pandas_version": "2.2.0",
                    }
                ).encode()
            }
        )
        episodes = pa.Table.from_pylist(self.episodes)
        _atomic_table(self.root / "meta" / "tasks.parquet", tasks)
        _atomic_table(self.root / EPISODES_PATH, episodes)
        _atomic_json(self.root / "meta" / "stats.json", stats)
        # info.json last: it is what makes the new episode count.
        _atomic_json(self.root / "meta" / "info.json", info)


# -- reader -------------------------------------------------------------------------------


def _column_array(col: pa.ChunkedArray) -> np.ndarray | None:
    """A numeric column as [N] or [N, d] float64 without going through Python objects."""
    arr = col.combine_chunks()
    t = arr.type
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t):
        if not (pa.types.is_floating(t.value_type) or pa.types.is_integer(t.value_type)):
            return None
        values = np.asarray(arr.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
        return values.reshape(len(arr), -1) if len(arr) else values.reshape(0, 0)
    if pa.types.is_floating(t) or pa.types.is_integer(t):
        return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64)
    return None


class Dataset:
    """A physiflow/LeRobot v3 dataset in memory, validated on load."""

    def __init__(self, root: Path):
        self.root = root = Path(root)
        if not root.is_dir():
            raise UserError(f"dataset {root} does not exist")
        for rel in META_FILES:
            if not (root / rel).is_file():
                raise UserError(f"dataset {root}: {rel} is missing")
        try:
            self.info = json.loads((root / "meta" / "info.json").read_text())
            self.stats = json.loads((root / "meta" / "stats.json").read_text())
        except json.JSONDecodeError as e:
            raise UserError(f"dataset {root}: meta JSON is not readable ({e})") from None
        for key in ("codebase_version", "fps", "features", "total_episodes", "data_path"):
            if key not in self.info:
                raise UserError(f"dataset {root}: meta/info.json has no {key!r}")
        self.features = self.info["features"]
        for name in ("observation.state", "action"):
            if name not in self.features:
                raise UserError(f"dataset {root}: meta/info.json has no feature {name!r}")
        self.fps = float(self.info["fps"])
        self.env_options = tuple(self.info.get("env_options", ()))
        """The scene options the recorded observations depend on (e.g. ``palm_frame=head``):
        a policy trained on them needs its env made with them."""
        tasks = pq.read_table(root / "meta" / "tasks.parquet").to_pydict()
        self.tasks = dict(zip(tasks["task_index"], tasks["task"], strict=True))
        self.episodes = pq.read_table(root / EPISODES_PATH).to_pylist()
        self._load_data()

    def _load_data(self) -> None:
        vectors: dict[str, list[np.ndarray]] = {}
        images: dict[str, list] = {}
        ep_index, frame_index, task_index = [], [], []
        for ep in self.episodes:
            rel = self.info["data_path"].format(
                chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"]
            )
            path = self.root / rel
            if not path.is_file():
                raise UserError(f"dataset {self.root}: {rel} is missing")
            try:
                table = pq.read_table(path)
            except (pa.ArrowInvalid, OSError) as e:
                raise UserError(f"dataset {self.root}: {rel} is not a parquet file ({e})") from None
            if table.num_rows != ep["length"]:
                raise UserError(
                    f"dataset {self.root}: {rel} has {table.num_rows} frames, "
                    f"meta/episodes says {ep['length']}"
                )
            for name, feat in self.features.items():
                if name not in table.column_names:
                    raise UserError(f"dataset {self.root}: {rel} has no column {name!r}")
                col = table.column(name)
                if feat["dtype"] == "image":
                    images.setdefault(name, []).extend(v["bytes"] for v in col.to_pylist())
                    continue
                arr = _column_array(col)
                if arr is None:
                    raise UserError(
                        f"dataset {self.root}: {rel}: column {name!r} is not "
                        f"numeric (type {col.type})"
                    )
                shape = tuple(feat["shape"])
                if arr.shape[1:] != shape and not (arr.ndim == 1 and shape == (1,)):
                    raise UserError(
                        f"dataset {self.root}: {rel}: column {name!r} has shape "
                        f"{arr.shape[1:]}, meta/info.json says {shape}"
                    )
                arr = arr.reshape(len(arr), *shape)
                if not np.isfinite(arr).all():
                    bad = int(np.argwhere(~np.isfinite(arr))[0][0])
                    raise UserError(
                        f"dataset {self.root}: {rel}: column {name!r} has NaN or "
                        f"infinite values (first at frame {bad})"
                    )
                vectors.setdefault(name, []).append(arr)
        self.arrays = {k: np.concatenate(v).astype(np.float32) for k, v in vectors.items()}
        self._image_bytes = images
        self.episode_index = self.arrays["episode_index"][:, 0].astype(np.int64)
        self.frame_index = self.arrays["frame_index"][:, 0].astype(np.int64)
        self.task_index = self.arrays["task_index"][:, 0].astype(np.int64)
        del ep_index, frame_index, task_index

    def __len__(self) -> int:
        return len(self.episode_index)

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def image(self, key: str, i: int) -> np.ndarray:
        return decode_png(self._image_bytes[key][i])

    def task(self, i: int) -> str:
        return self.tasks[int(self.task_index[i])]

    def check_env(self, obs_dim: int, action_dim: int, env_name: str) -> None:
        """One-line errors when the dataset's features do not fit an env."""
        state = tuple(self.features["observation.state"]["shape"])
        action = tuple(self.features["action"]["shape"])
        if state != (obs_dim,):
            raise UserError(
                f"dataset {self.root}: feature 'observation.state' has shape "
                f"{list(state)}, env {env_name} observes [{obs_dim}]"
            )
        if action != (action_dim,):
            raise UserError(
                f"dataset {self.root}: feature 'action' has shape {list(action)}, "
                f"env {env_name} acts with [{action_dim}]"
            )

    def windows(
        self,
        indices: np.ndarray,
        history: int = 1,
        horizon: int = 1,
        until: np.ndarray | None = None,
    ) -> dict:
        """What a consumer declares it needs: ``history`` past states (ending at each index) and
        ``horizon`` future actions (starting at it), padded with the episode's edge frames;
        ``action_is_pad`` marks the padded actions. ``until`` [len(dataset)]: for each frame,
        an earlier end (exclusive) for its actions than its episode's, e.g. where a segment of
        the episode ends; the actions are padded from there on."""
        indices = np.asarray(indices)
        ep = self.episode_index[indices]
        starts = np.array([self.episodes[e]["dataset_from_index"] for e in ep])
        ends = np.array([self.episodes[e]["dataset_to_index"] for e in ep])
        if until is not None:
            ends = np.minimum(ends, until[indices])
        past = indices[:, None] + np.arange(-history + 1, 1)[None, :]
        future = indices[:, None] + np.arange(horizon)[None, :]
        pad = future >= ends[:, None]
        past = np.clip(past, starts[:, None], None)
        future = np.minimum(future, ends[:, None] - 1)
        return {
            "observation.state": self.arrays["observation.state"][past],
            "action": self.arrays["action"][future],
            "action_is_pad": pad,
        }

    def normalization(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        s = self.stats[key]
        return np.asarray(s["mean"], dtype=np.float32), np.asarray(s["std"], dtype=np.float32)
