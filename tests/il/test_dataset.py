"""The LeRobot-layout dataset: round trip, stats, windows, atomic episodes, bad input."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from physiflow.errors import UserError
from physiflow.il.dataset import Dataset, DatasetWriter, Feature

FEATURES = {
    "observation.state": Feature("float32", (4,)),
    "action": Feature("float32", (2,)),
    "observation.images.head": Feature("image", (8, 8, 3)),
}


def _write(root, episodes=3, seed=0):
    rng = np.random.default_rng(seed)
    w = DatasetWriter(root, fps=50, features=FEATURES)
    written = []
    for e in range(episodes):
        t = 5 + e
        ep = {
            "observation.state": rng.normal(size=(t, 4)).astype(np.float32),
            "action": rng.normal(size=(t, 2)).astype(np.float32),
            "observation.images.head": rng.integers(0, 256, size=(t, 8, 8, 3), dtype=np.uint8),
        }
        w.add_episode(ep, task=f"task {e % 2}")
        written.append(ep)
    return written


def test_round_trip_is_exact(tmp_path):
    written = _write(tmp_path / "ds")
    d = Dataset(tmp_path / "ds")
    assert len(d) == 5 + 6 + 7 and d.num_episodes == 3
    np.testing.assert_array_equal(d.arrays["action"][5:11], written[1]["action"])
    assert np.array_equal(
        d.image("observation.images.head", 5), written[1]["observation.images.head"][0]
    )
    assert d.task(0) == "task 0" and d.task(5) == "task 1"
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 18
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(
        info["features"]
    )


def test_stats_match_numpy(tmp_path):
    written = _write(tmp_path / "ds")
    d = Dataset(tmp_path / "ds")
    actions = np.concatenate([e["action"] for e in written]).astype(np.float64)
    s = d.stats["action"]
    np.testing.assert_allclose(s["mean"], actions.mean(0), rtol=1e-6)
    np.testing.assert_allclose(s["std"], actions.std(0), rtol=1e-6)
    np.testing.assert_allclose(s["q50"], np.quantile(actions, 0.5, axis=0), rtol=1e-6)
    assert {"min", "max", "q01", "q10", "q90", "q99", "count"} <= set(s)
    pixels = np.concatenate([e["observation.images.head"].reshape(-1, 3) for e in written]) / 255
    img = d.stats["observation.images.head"]
    assert np.asarray(img["mean"]).shape == (3, 1, 1) and img["count"] == [18]
    for key, ref in (
        ("mean", pixels.mean(0)),
        ("std", pixels.std(0)),
        ("min", pixels.min(0)),
        ("max", pixels.max(0)),
        *((f"q{int(p * 100):02d}", np.quantile(pixels, p, axis=0)) for p in (0.01, 0.1, 0.5, 0.99)),
    ):  # exact over every pixel, though the writer keeps only histograms
        np.testing.assert_allclose(np.asarray(img[key]).reshape(3), ref, rtol=1e-9, err_msg=key)


def test_close_makes_lazily_refreshed_stats_exact(tmp_path):
    rng = np.random.default_rng(1)
    w = DatasetWriter(tmp_path / "ds", fps=50, features=FEATURES)
    actions = []
    for _ in range(120):  # past 50 frames one more frame is < 2 % growth: quantiles lag
        ep = {
            "observation.state": rng.normal(size=(1, 4)).astype(np.float32),
            "action": rng.normal(size=(1, 2)).astype(np.float32),
            "observation.images.head": rng.integers(0, 256, size=(1, 8, 8, 3), dtype=np.uint8),
        }
        w.add_episode(ep, task="t")
        actions.append(ep["action"])
    a = np.concatenate(actions).astype(np.float64)
    lagging = Dataset(tmp_path / "ds").stats["action"]
    assert 0.98 * 120 <= lagging["count"][0] < 120
    w.close()
    s = Dataset(tmp_path / "ds").stats
    assert s["action"]["count"] == [120] and s["frame_index"]["max"] == [0.0]
    np.testing.assert_allclose(s["action"]["q99"], np.quantile(a, 0.99, axis=0), rtol=1e-6)
    np.testing.assert_allclose(s["action"]["mean"], a.mean(0), rtol=1e-6)


def test_windows_pad_at_episode_edges(tmp_path):
    _write(tmp_path / "ds")
    d = Dataset(tmp_path / "ds")
    w = d.windows(np.array([0, 4]), history=2, horizon=3)
    # Index 0: history repeats the first frame; index 4 (last of episode 0): actions padded.
    np.testing.assert_array_equal(w["observation.state"][0, 0], w["observation.state"][0, 1])
    assert w["action_is_pad"].tolist() == [[False, False, False], [False, True, True]]
    np.testing.assert_array_equal(w["action"][1, 1], w["action"][1, 0])


@pytest.mark.parametrize(
    ("damage", "expected"),
    [
        (lambda r: (r / "meta" / "stats.json").unlink(), "meta/stats.json is missing"),
        (
            lambda r: (r / "data" / "chunk-000" / "file-001.parquet").unlink(),
            "file-001.parquet is missing",
        ),
        (lambda r: (r / "meta" / "info.json").write_text("{"), "not readable"),
    ],
)
def test_damaged_dataset_is_a_one_line_error(tmp_path, damage, expected):
    _write(tmp_path / "ds")
    damage(tmp_path / "ds")
    with pytest.raises(UserError, match=expected):
        Dataset(tmp_path / "ds")


def test_wrong_schema_and_non_finite_actions_are_named(tmp_path):
    _write(tmp_path / "ds")
    path = tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.drop_columns(["action"]), path)
    with pytest.raises(UserError, match=r"file-000.parquet has no column 'action'"):
        Dataset(tmp_path / "ds")
    bad = table.to_pydict()
    bad["action"][3] = [float("nan"), 0.0]
    pq.write_table(pa.table(bad, schema=table.schema), path)
    with pytest.raises(
        UserError, match=r"'action' has NaN or infinite values \(first at frame 3\)"
    ):
        Dataset(tmp_path / "ds")
    writer = DatasetWriter(tmp_path / "other", fps=50, features=FEATURES)
    with pytest.raises(UserError, match="NaN or infinite"):
        writer.add_episode(
            {
                "observation.state": np.zeros((2, 4)),
                "action": np.array([[np.inf, 0], [0, 0]]),
                "observation.images.head": np.zeros((2, 8, 8, 3), np.uint8),
            },
            "t",
        )


def test_features_must_match_the_env(tmp_path):
    _write(tmp_path / "ds")
    d = Dataset(tmp_path / "ds")
    with pytest.raises(
        UserError, match=r"'observation.state' has shape \[4\], env g1-stand observes \[79\]"
    ):
        d.check_env(79, 2, "g1-stand")


def test_an_unlisted_data_file_is_ignored(tmp_path):
    _write(tmp_path / "ds")
    # As if a recording died after writing episode 3's data but before its metadata.
    shutil.copy(
        tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet",
        tmp_path / "ds" / "data" / "chunk-000" / "file-003.parquet",
    )
    assert Dataset(tmp_path / "ds").num_episodes == 3


def test_killing_record_keeps_finished_episodes(tmp_path, pendulum_expert):
    out = tmp_path / "demos"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "physiflow",
            "record",
            "--policy",
            str(pendulum_expert),
            "--env",
            "Pendulum-v1",
            "--episodes",
            "400",
            "--num-envs",
            "2",
            "--out",
            str(out),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while time.time() < deadline:
        info = out / "meta" / "info.json"
        if info.exists() and json.loads(info.read_text())["total_episodes"] >= 4:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    d = Dataset(out)
    assert 4 <= d.num_episodes < 400
    assert len(d) == 200 * d.num_episodes  # Pendulum episodes are 200 steps, all complete


def test_lerobot_loads_a_physiflow_dataset(tmp_path):
    pytest.importorskip("lerobot")  # LeRobot pins an older torch; see benchmarks/lerobot_compat.py
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[2] / "benchmarks" / "lerobot_compat.py"
    spec = importlib.util.spec_from_file_location("lerobot_compat", path)
    compat = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compat)
    compat.write(tmp_path / "ds")
    result = compat.check(tmp_path / "ds")
    assert result["mismatched_frames"] == 0 and result["frames"] == 45


def test_shape_one_features_are_scalar_columns(tmp_path):
    w = DatasetWriter(
        tmp_path / "ds",
        fps=50,
        features={
            "observation.state": Feature("float32", (3,)),
            "action": Feature("float32", (1,)),
        },
    )
    w.add_episode({"observation.state": np.zeros((4, 3)), "action": np.ones((4, 1))}, "t")
    table = pq.read_table(tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet")
    assert pa.types.is_floating(table.schema.field("action").type)  # LeRobot needs a scalar
    np.testing.assert_array_equal(Dataset(tmp_path / "ds").arrays["action"], np.ones((4, 1)))
