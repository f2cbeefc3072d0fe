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
    against a preset that leaves the field at its default, and not against one that sets it
    (top-level and nested fields alike)."""
    from physiflow.rl.config import TrainConfig, to_dict

    now = to_dict(TrainConfig())
    old = json.loads(json.dumps(now))
    del old["init_actor_norm"], old["ppo"]["bound_coef"]
    d = {"steps": 1_000_000, "task": "Hopper-v5", "physiflow_preset": old}
    for field, value, counts in (
        (None, None, True),
        ("init_actor_norm", "freeze", False),
        ("bound_coef", 0.5, False),
    ):
        preset = json.loads(json.dumps(now))
        if field == "bound_coef":
            preset["ppo"][field] = value
        elif field is not None:
            preset[field] = value
        key = suite._key("Hopper-v5", "physiflow", 1_000_000, {"Hopper-v5": preset})
        assert suite._matches(d, key) is counts, field


class _Stop(Exception):
    """Stands for the process being killed."""


def _stop_at_eval(monkeypatch, name: str, at: int, module=suite):
    """Make ``module.name`` (an evaluation) raise on call ``at``, as a kill would."""
    real, calls = getattr(module, name), []

    def evaluate(*args, **kwargs):
        calls.append(1)
        if len(calls) == at:
            raise _Stop
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, evaluate)


def _first_rollout_steps(monkeypatch, learner: str) -> list[int]:
    """The step count at each rollout the learner starts (physiflow's or SB3's)."""
    seen: list[int] = []
    if learner == "sb3":
        from stable_baselines3 import PPO

        real = PPO.collect_rollouts

        def collect(self, *args, **kwargs):
            seen.append(int(self.num_timesteps))
            return real(self, *args, **kwargs)

        monkeypatch.setattr(PPO, "collect_rollouts", collect)
    else:
        real = suite.PPORunner._rollout

        def rollout(self):
            seen.append(int(self.global_step))
            return real(self)

        monkeypatch.setattr(suite.PPORunner, "_rollout", rollout)
    return seen


@pytest.mark.parametrize(
    "learner, stop_at", [("physiflow", 2), ("physiflow", 3), ("sb3", 2)], ids=str
)
def test_a_run_stopped_mid_way_resumes_from_its_last_evaluation(
    tmp_path, monkeypatch, learner, stop_at
):
    """Killed at an evaluation (the second of three, or the final one), a run continues from
    its snapshot: its first rollout after the resume starts at the snapshot's step (none
    when training had ended), its evaluations and its clock carry on, and it records where it
    resumed."""
    if learner == "sb3":
        pytest.importorskip("stable_baselines3")
        import stable_baselines3.common.evaluation as sb3_eval

        _stop_at_eval(monkeypatch, "evaluate_policy", stop_at, sb3_eval)
    else:
        _stop_at_eval(monkeypatch, "_eval_physiflow", stop_at)
    monkeypatch.setattr(suite, "EVAL_EVERY", 2048)
    monkeypatch.setattr(suite, "EVAL_EPISODES", 1)
    snapshot, steps = tmp_path / "snap", 3 * 2048
    with pytest.raises(_Stop):
        suite.LEARNERS[learner]("Hopper-v5", 0, steps, snapshot=snapshot)
    state = json.loads((snapshot / "state.json").read_text())
    assert len(state["evals"]) == min(stop_at, 3) - 1 and state["evals"][0][0] >= 2048
    assert state["step"] == (steps if stop_at == 3 else state["evals"][-1][0])
    state.update(wall_s=1000.0, cpu_s=1000.0)  # the clock must go on from the snapshot's
    (snapshot / "state.json").write_text(json.dumps(state))
    monkeypatch.undo()
    monkeypatch.setattr(suite, "EVAL_EVERY", 2048)
    monkeypatch.setattr(suite, "EVAL_EPISODES", 1)
    rollouts = _first_rollout_steps(monkeypatch, learner)
    run = suite.LEARNERS[learner]("Hopper-v5", 0, steps, snapshot=snapshot)
    assert rollouts[:1] == ([] if state["step"] >= steps else [state["step"]])
    assert run["resumed_at"] == [state["step"]]
    assert [list(e) for e in run["evals"][: len(state["evals"])]] == state["evals"]
    assert run["evals"][-1][0] >= steps and len(run["evals"]) == 3
    assert 1000.0 <= run["cpu_s"] < 1000.0 + 600 and run["wall_s"] >= 1000.0


def test_a_snapshot_made_with_other_settings_is_discarded(tmp_path):
    snap = suite.Snapshot(tmp_path / "s", {"steps": 10})
    (tmp_path / "s" / "model-5.zip").write_text("weights")
    (tmp_path / "s" / "model-3.zip").write_text("older weights")
    snap.write((1.0, 1.0), 5, [(5, 1.0)], files=("model-5.zip",))
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == ["model-5.zip", "state.json"]
    assert suite.Snapshot(tmp_path / "s", {"steps": 10}).resumed
    fresh = suite.Snapshot(tmp_path / "s", {"steps": 20})
    assert not fresh.resumed and not any((tmp_path / "s").iterdir())
