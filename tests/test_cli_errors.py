"""Bad input: one line on stderr naming the problem, exit status 2, no traceback."""

import json
import shutil
from pathlib import Path

import pytest

from physiflow.cli import main


def _error(capsys, argv) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "run"
    assert main(["train", "ppo", "--preset", "debug", "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--env", "NoSuchEnv-v0"], "unknown env id 'NoSuchEnv-v0'"),
        (["--lr", "0"], "--lr must be > 0"),
        (["--lr", "-1e-3"], "--lr must be > 0"),
        (["--clip-eps", "0"], "--clip-eps must be > 0"),
        (["--gamma", "1.5"], "--gamma must lie in [0, 1]"),
        (["--gamma", "-0.1"], "--gamma must lie in [0, 1]"),
        (["--gae-lambda", "2"], "--gae-lambda must lie in [0, 1]"),
        (["--minibatch-size", "100"], "--minibatch-size 100 must divide the batch"),
        (["--epochs", "0"], "--epochs must be >= 1"),
        (["--preset", "nope"], "unknown preset 'nope'"),
        (["--symmetry-coef", "-1"], "--symmetry-coef must be >= 0"),
        (["--symmetry-coef", "1"], "--symmetry-coef needs an env with a left-right mirror"),
        (["--num-envs", "0"], "--num-envs must be >= 1, got 0"),
        (
            ["--symmetry-coef", "0.1", "--obs-norm-update", "step", "--rollout", "steps"],
            "--symmetry-coef needs --obs-norm-update rollout",
        ),
        (["--env", "g1-stand", "--env-option", "push.force_n=-1,5"], "push.force_n must be"),
        (["--env-option", "push.enabled=false"], "'CartPole-v1' has no task options"),
    ],
)
def test_bad_training_flags(capsys, tmp_path, flags, expected):
    err = _error(
        capsys, ["train", "ppo", "--preset", "debug", "--out", str(tmp_path / "r"), *flags]
    )
    assert expected in err


def test_eval_takes_task_options(capsys):
    pd = ["eval", "--baseline", "pd", "--env", "g1-stand", "--episodes", "2"]
    assert main([*pd, "--env-option", "push.enabled=false", "randomization.enabled=false"]) == 0
    calm = json.loads(capsys.readouterr().out)
    assert calm["episodes"] == 2 and calm["success_rate"] == 0.0
    assert "push.force_n must be" in _error(capsys, [*pd, "--env-option", "push.force_n=-1,5"])


def test_missing_checkpoint(capsys, tmp_path):
    assert "does not exist" in _error(capsys, ["eval", str(tmp_path / "nothing")])


def test_not_a_checkpoint(capsys, tmp_path):
    assert "neither a run directory" in _error(capsys, ["eval", str(tmp_path)])


def test_truncated_checkpoint(capsys, trained, tmp_path):
    src = trained / "checkpoints" / "latest"
    bad = tmp_path / "ckpt"
    shutil.copytree(src.resolve(), bad)
    data = (bad / "model.safetensors").read_bytes()
    (bad / "model.safetensors").write_bytes(data[: len(data) // 2])
    assert "truncated or corrupt" in _error(capsys, ["eval", str(bad)])


def test_checkpoint_missing_a_file(capsys, trained, tmp_path):
    bad = tmp_path / "ckpt"
    shutil.copytree((trained / "checkpoints" / "latest").resolve(), bad)
    (bad / "trainer_state.safetensors").unlink()
    err = _error(capsys, ["eval", str(bad)])
    assert "incomplete" in err and "trainer_state.safetensors" in err


def test_checkpoint_from_a_different_model_shape(capsys, trained, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    err = _error(capsys, ["train", "ppo", "--resume", str(run), "--hidden-sizes", "32"])
    assert "does not match the model" in err and "shape" in err


def test_resume_of_a_directory_that_is_not_a_run(capsys, tmp_path):
    assert "is not a run directory" in _error(capsys, ["train", "ppo", "--resume", str(tmp_path)])


def test_refuses_to_overwrite_a_run(capsys, trained):
    assert "already holds a run" in _error(capsys, ["train", "ppo", "--out", str(trained)])


def test_unknown_command(capsys):
    assert "unknown command" in _error(capsys, ["fly"])


def test_export_without_onnx_names_the_extra(capsys, monkeypatch, trained, tmp_path):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "onnx" else real(name, *a)
    )
    err = _error(capsys, ["export", "onnx", str(trained), "-o", str(tmp_path / "p.onnx")])
    assert "pip install 'physiflow[export]'" in err
    assert not (tmp_path / "p.onnx").exists()


def test_export_of_a_kind_without_export(capsys, tmp_path):
    err = _error(capsys, ["export", "onnx", "checkpoints/vla-g1-reach-flow", "-o", "x.onnx"])
    assert "'vla' policy, which has no ONNX export; expected a PPO checkpoint" in err


def test_a_policy_on_an_env_it_cannot_drive(capsys):
    err = _error(capsys, ["eval", "checkpoints/vla-g1-reach-flow", "--env", "g1-stand"])
    assert "needs an env with a head camera and language instructions (g1-reach)" in err
    err = _error(capsys, ["eval", "checkpoints/g1-stand", "--env", "CartPole-v1"])
    assert "policy expects observation 'policy' of shape (" in err


def test_instructions_that_are_not_utf8(capsys, tmp_path):
    bad = tmp_path / "latin1.txt"
    bad.write_bytes("touch the {color} ball with your {hand} hand, s\xe9\n".encode("latin-1"))
    err = _error(capsys, ["eval", "checkpoints/vla-g1-reach-flow", "--instructions", str(bad)])
    assert "is not UTF-8 text" in err
    err = _error(capsys, ["eval", "checkpoints/g1-stand", "--instructions", str(bad)])
    assert "--instructions applies to g1-reach only" in err


def test_hierarchy_phrasing_files_are_checked_before_anything_runs(capsys, tmp_path):
    missing = str(tmp_path / "missing.txt")
    out = tmp_path / "demos"
    err = _error(capsys, ["hierarchy", "record", "--out", str(out), "--instructions", missing])
    assert "missing.txt" in err and not out.exists()
    bad = tmp_path / "bad.txt"
    bad.write_text("{0} and {1}\n")
    err = _error(capsys, ["hierarchy", "eval", "--vla", "None", "--instructions", str(bad)])
    assert "has joiners but no step templates" in err


def test_record_out_names_a_file(capsys, tmp_path):
    target = tmp_path / "existing.txt"
    target.write_text("keep me")
    err = _error(
        capsys,
        ["record", "--scripted", "g1-reach", "--env", "g1-reach", "--out", str(target)],
    )
    assert "is a file; expected a directory for the dataset" in err
    assert target.read_text() == "keep me"


def test_training_says_once_which_gradient_path_ppo_takes(capsys, tmp_path):
    out = tmp_path / "r"
    assert main(["train", "ppo", "--preset", "debug", "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "physiflow: preset debug: named by --preset",
        "physiflow: PPO gradients: closed form (physiflow.rl.analytic)",
    ]
    args = ["--out", str(out / "b"), "--no-progress", "--gradients", "autograd"]
    assert main(["train", "ppo", "--preset", "debug", *args]) == 0
    assert capsys.readouterr().err.strip().splitlines()[-1] == "physiflow: PPO gradients: autograd"


def test_training_says_which_preset_it_chose_and_why(capsys, tmp_path):
    args = [
        "--total-steps",
        "256",
        "--num-envs",
        "2",
        "--num-steps",
        "32",
        "--minibatch-size",
        "64",
    ]
    out = ["--out", str(tmp_path / "p"), "--no-progress", "--no-tensorboard"]
    assert main(["train", "ppo", "--env", "Pendulum-v1", *args, *out]) == 0
    err = capsys.readouterr().err
    assert "physiflow: preset continuous: Pendulum-v1 has continuous actions" in err
