"""The MuJoCo suite's aggregate statistics, against numbers worked out by hand."""

import importlib.util
import json
import time
from pathlib import Path

import numpy as np
import pytest

_path = Path(__file__).resolve().parents[1] / "benchmarks" / "mujoco_suite.py"
_spec = importlib.util.spec_from_file_location("mujoco_suite", _path)
suite = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(suite)


def test_interquartile_mean_by_hand():
    assert suite.iqm([8, 1, 2, 7, 3, 6, 4, 5]) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert suite.iqm([1, 2, 3, 100]) == pytest.approx(2.5)  # the outlier is trimmed
    assert suite.iqm([5.0]) == 5.0
    from scipy import stats

    x = np.random.default_rng(0).normal(size=15)  # 5 tasks x 3 seeds
    assert suite.iqm(x) == pytest.approx(stats.trim_mean(x, 0.25))


def test_stratified_bootstrap_brackets_the_point_estimate():
    scores = {"a": [0.9, 1.0, 1.1], "b": [1.9, 2.0, 2.1], "c": [0.0, 0.1, 0.2]}
    point, lo, hi = suite.stratified_bootstrap(scores, reps=500)
    assert point == pytest.approx(suite.iqm(np.concatenate(list(scores.values()))))
    assert lo <= point <= hi
    same = {"a": [1.0, 1.0], "b": [1.0, 1.0]}
    assert suite.stratified_bootstrap(same, reps=50) == (1.0, 1.0, 1.0)


def test_scores_are_normalised_to_random_and_sb3():
    run = lambda seed, ret: {"seed": seed, "eval_return": ret, "wall_s": 10.0}  # noqa: E731
    runs = {
        "T": {
            "sb3": [run(0, 100.0), run(1, 300.0), run(2, 200.0)],
            "physiflow": [run(0, 400.0), run(1, 200.0), run(2, 300.0)],
        }
    }
    summary = suite.summarize(runs, {"T": 0.0})
    row = summary["table"]["T"]
    assert row["sb3"]["median_return"] == 200.0 and row["physiflow"]["median_return"] == 300.0
    assert row["physiflow_at_least_sb3"] and row["wall_ratio"] == 1.0
    # physiflow's normalised scores are 2, 1, 1.5: their IQM over three runs is the middle one
    assert summary["aggregate_iqm"]["physiflow"]["iqm"] == pytest.approx(1.5)
    assert "cpu_ratio" not in row  # runs without CPU times (older files)
    for learner, cpus in (("sb3", (40.0, 20.0, 30.0)), ("physiflow", (9.0, 12.0, 6.0))):
        for r, cpu in zip(runs["T"][learner], cpus, strict=True):
            r["cpu_s"] = cpu
    assert suite.summarize(runs, {"T": 0.0})["table"]["T"]["cpu_ratio"] == 0.3  # 9 / 30


def test_the_clock_leaves_out_what_runs_while_paused():
    clock = suite.Clock()
    with clock.pause():
        end = time.process_time() + 0.1
        while time.process_time() < end:  # an evaluation's CPU and wall time
            pass
    assert clock.cpu() < 0.05 and clock.elapsed() < 0.05


def test_a_run_counts_against_the_preset_it_effectively_ran():
    """An lr annealing horizon no longer than the run is the run's own: files made before the
    field existed still count, a longer horizon (a different schedule) does not."""
    old = {"ppo": {"lr": 3e-4}}
    d = {"steps": 1_000_000, "task": "Hopper-v5", "physiflow_preset": old}
    for horizon, counts in ((1_000_000, True), (None, True), (2_000_000, False)):
        now = {"ppo": {"lr": 3e-4, "lr_anneal_steps": horizon}}
        key = suite._key("Hopper-v5", "physiflow", 1_000_000, {"Hopper-v5": now})
        assert suite._matches(d, key) is counts
    short = suite._key("Hopper-v5", "physiflow", 300_000, {"Hopper-v5": now})
    assert not suite._matches({**d, "steps": 300_000}, short)


def test_a_field_added_after_a_run_counts_at_its_default_only():
    """A file from before a config field existed ran as the field's default does: it counts
    against a preset that leaves the field at its default, and not against one that sets it."""
    d = {"steps": 1_000_000, "task": "Hopper-v5", "physiflow_preset": {"ppo": {"lr": 3e-4}}}
    for init_actor_norm, counts in (("adapt", True), ("freeze", False)):
        now = {"init_actor_norm": init_actor_norm, "ppo": {"lr": 3e-4}}
        key = suite._key("Hopper-v5", "physiflow", 1_000_000, {"Hopper-v5": now})
        assert suite._matches(d, key) is counts


class _Stop(Exception):
    """Stands for the process being killed."""


def _stop_at_second_eval(monkeypatch, name: str, module=suite):
    """Make ``module.name`` (an evaluation) raise on its second call, as a kill would."""
    real, calls = getattr(module, name), []

    def evaluate(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise _Stop
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, evaluate)


@pytest.mark.parametrize("learner", ["physiflow", "sb3"])
def test_a_run_stopped_mid_way_resumes_from_its_last_evaluation(tmp_path, monkeypatch, learner):
    """Killed after its second evaluation, a run continues from the snapshot of its first:
    its evaluations and clock carry on, it records where it resumed, and the snapshot is gone
    once the run has finished."""
    if learner == "sb3":
        pytest.importorskip("stable_baselines3")
        import stable_baselines3.common.evaluation as sb3_eval

        _stop_at_second_eval(monkeypatch, "evaluate_policy", sb3_eval)
    else:
        _stop_at_second_eval(monkeypatch, "_eval_physiflow")
    monkeypatch.setattr(suite, "EVAL_EVERY", 2048)
    monkeypatch.setattr(suite, "EVAL_EPISODES", 1)
    snapshot, steps = tmp_path / "snap", 3 * 2048
    with pytest.raises(_Stop):
        suite.LEARNERS[learner]("Hopper-v5", 0, steps, snapshot=snapshot)
    state = json.loads((snapshot / "state.json").read_text())
    first = state["evals"][0][0]
    assert len(state["evals"]) == 1 and 2048 <= first < 2 * 2048 + 2048
    assert state["cpu_s"] > 0
    monkeypatch.undo()
    monkeypatch.setattr(suite, "EVAL_EVERY", 2048)
    monkeypatch.setattr(suite, "EVAL_EPISODES", 1)
    run = suite.LEARNERS[learner]("Hopper-v5", 0, steps, snapshot=snapshot)
    assert run["resumed_at"] == [state["step"]]
    assert list(run["evals"][0]) == state["evals"][0] and run["evals"][-1][0] >= steps
    assert [s for s, _ in run["evals"]] == sorted(s for s, _ in run["evals"])
    assert run["cpu_s"] > state["cpu_s"]
    assert not snapshot.exists()


def test_a_snapshot_made_with_other_settings_is_discarded(tmp_path):
    snap = suite.Snapshot(tmp_path / "s", {"steps": 10})
    snap.write((1.0, 1.0), 5, [(5, 1.0)])
    assert suite.Snapshot(tmp_path / "s", {"steps": 10}).resumed
    fresh = suite.Snapshot(tmp_path / "s", {"steps": 20})
    assert not fresh.resumed and not (tmp_path / "s" / "state.json").exists()
