"""Typed configs end to end: task configs as typed flags, nested model configs, saved configs
that rebuild exactly, and one module per bench subcommand."""

import json

import pytest

from physiflow.cli import main


def test_task_options_are_typed_flags_saved_with_the_run(tmp_path, capsys):
    from physiflow.rl.config import from_dict
    from physiflow.rl.runner import PPORunner

    out = tmp_path / "run"
    args = ["train", "ppo", "--env", "g1-stand", "--preset", "debug", "--total-steps", "128"]
    args += ["--task.push.force-n", "10", "20", "--task.randomization.no-enabled"]
    assert main([*args, "--out", str(out), "--no-progress"]) == 0
    saved = json.loads((out / "config.json").read_text())
    assert saved["task"]["push"]["force_n"] == [10.0, 20.0]
    assert saved["task"]["randomization"]["enabled"] is False
    cfg = from_dict(saved)  # rebuilt as the task's own typed config
    assert type(cfg.task).__name__ == "StandConfig" and cfg.task.push.force_n == (10.0, 20.0)
    runner = PPORunner(cfg, out, resume=True)  # the env the resumed run steps uses it
    try:
        assert runner.env.cfg.push.force_n == (10.0, 20.0)
        assert runner.env.cfg.randomization.enabled is False
    finally:
        runner.close()


def test_a_typed_task_flag_with_a_bad_value_is_one_line(tmp_path, capsys):
    code = main(
        [
            "train",
            "ppo",
            "--env",
            "g1-stand",
            "--task.sim-dt",
            "0.003",
            "--out",
            str(tmp_path / "r"),
        ]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and err == "physiflow: error: ctrl_dt 0.02 must be a multiple of sim_dt 0.003"


def test_envs_without_a_task_config_have_no_task_flags():
    from physiflow.envs.registry import task_config
    from physiflow.rl.config import preset, with_task_flags

    assert task_config("CartPole-v1") is None and task_config("Pendulum-v1") is None
    cfg = preset("default")
    assert with_task_flags(cfg) is cfg


def test_the_vla_training_config_contains_the_model_config():
    import dataclasses

    import tyro

    from physiflow.vla.model import VLAConfig
    from physiflow.vla.train import VLATrainConfig

    own = {f.name for f in dataclasses.fields(VLATrainConfig)}
    assert not own & {f.name for f in dataclasses.fields(VLAConfig)}  # nothing mirrored
    cfg = tyro.cli(
        VLATrainConfig,
        args=["--width", "32", "--head", "both", "--lr", "1e-3"],
        config=(tyro.conf.OmitArgPrefixes,),
    )
    assert cfg.model.width == 32 and cfg.model.head == "both" and cfg.lr == 1e-3
    # a run saved when the architecture fields were flat still resumes
    old = {"dataset": "d", "out": "o", "width": 64, "head": "tokens", "film": True, "steps": 9}
    rebuilt = VLATrainConfig.from_dict(old)
    assert (rebuilt.model.width, rebuilt.model.head, rebuilt.steps) == (64, "tokens", 9)
    assert VLATrainConfig.from_dict(json.loads(json.dumps(dataclasses.asdict(cfg), default=str)))


@pytest.mark.parametrize("name", ["env", "vla", "render"])
def test_every_bench_subcommand_has_its_own_module(name):
    import importlib

    from physiflow.cli import BENCHES

    module = importlib.import_module(BENCHES[name])
    assert callable(module.run) and module.Args.__module__ == module.__name__


def test_bench_env_runs(capsys):
    assert (
        main(["bench", "env", "--env", "CartPole-v1", "--num-envs", "4", "--seconds", "0.1"]) == 0
    )
    assert json.loads(capsys.readouterr().out)["control_steps_per_s"] > 0


def test_a_resumed_dataset_run_keeps_its_own_length_unless_given_one():
    """--resume without --steps or --minutes continues to the run's own end (its cosine
    schedule keeps its length); with either, the new ones apply."""
    from pathlib import Path

    from physiflow.utils.fit import UNLIMITED, FitConfig, resumed

    saved = FitConfig(steps=21_911)
    assert FitConfig().steps == 4000 and FitConfig(minutes=5.0).steps == UNLIMITED
    again = resumed(FitConfig(resume=Path("r")), saved)
    assert (again.steps, again.minutes) == (21_911, None)
    assert resumed(FitConfig(resume=Path("r"), steps=30), saved).steps == 30
    timed = resumed(FitConfig(resume=Path("r"), minutes=5.0), saved)
    assert (timed.steps, timed.minutes) == (UNLIMITED, 5.0)
    by_time = resumed(FitConfig(resume=Path("r")), FitConfig(minutes=70.0))
    assert (by_time.steps, by_time.minutes) == (UNLIMITED, 70.0)


def test_a_resumed_bc_run_keeps_its_own_epochs_unless_given_them(tmp_path):
    from physiflow.il.train_bc import BCConfig
    from physiflow.utils.run import resumed_flat

    def resumed(cfg):
        return resumed_flat(cfg, ("dataset", "out", "resume"), "epochs")

    run = tmp_path / "run"
    run.mkdir()
    cfg = BCConfig(dataset=tmp_path, env="g1-stand", out=run, epochs=100)
    (run / "config.json").write_text(json.dumps({**cfg.__dict__, "dataset": str(tmp_path),
                                                 "out": str(run), "resume": None}))  # fmt: skip
    assert BCConfig().epochs == 30
    assert resumed(BCConfig(resume=run)).epochs == 100
    assert resumed(BCConfig(resume=run, epochs=7)).epochs == 7
