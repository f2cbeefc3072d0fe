"""The run directory every trainer writes, and the policy-loader registry every consumer reads."""

import json

import pytest
import torch

from physiflow.errors import UserError
from physiflow.utils import loaders
from physiflow.utils.logging import read_metrics
from physiflow.utils.run import Run


def _tiny_run(out, resume=False, config=None):
    return Run(out, config or {"lr": 1.0}, resume=resume, device="cpu", tensorboard=False, keep=2)


def test_create_log_save_finish(tmp_path):
    run = _tiny_run(tmp_path / "r")
    assert run.latest() is None  # a fresh run has nothing to continue from
    assert not (tmp_path / "r" / "config.json").exists()  # not before set-up succeeded
    run.begin()
    assert json.loads((tmp_path / "r" / "config.json").read_text()) == {"lr": 1.0}
    for step in (1, 2, 3):
        run.log({"step": step, "wall_s": 0.0})
        run.save(step, model={"w": torch.full((2,), float(step))}, meta={"kind": "test"})
    run.finish({"final_step": 3})
    root = tmp_path / "r" / "checkpoints"
    assert sorted(p.name for p in root.iterdir() if not p.name.startswith(".")) == [
        "2",
        "3",
        "latest",
    ]  # keep=2 prunes the oldest
    meta = json.loads((root / "latest" / "meta.json").read_text())
    assert meta["kind"] == "test" and meta["step"] == 3 and "physiflow_version" in meta
    assert json.loads((tmp_path / "r" / "summary.json").read_text()) == {"final_step": 3}


def test_resume_drops_metrics_past_the_last_checkpoint(tmp_path):
    run = _tiny_run(tmp_path)
    run.begin()
    run.log({"step": 1})
    run.save(1, model={"w": torch.zeros(1)}, meta={"kind": "test"})
    run.log({"step": 2})  # work done after the last checkpoint, then the process dies
    run.close()
    again = _tiny_run(tmp_path, resume=True, config={"lr": 0.5})
    c = again.latest()
    assert c is not None and c.meta["step"] == 1
    again.begin()
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1]
    # the overrides of a resume are what config.json says afterwards
    assert json.loads((tmp_path / "config.json").read_text()) == {"lr": 0.5}
    again.close()


def test_the_same_checks_for_every_trainer(tmp_path):
    with pytest.raises(UserError, match="--out is required"):
        _tiny_run(None)
    with pytest.raises(UserError, match="is not a run directory"):
        _tiny_run(tmp_path / "nothing", resume=True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="is a file; expected a directory"):
        _tiny_run(tmp_path / "file")
    run = _tiny_run(tmp_path / "r")
    run.begin()
    with pytest.raises(UserError, match="already holds a run; pass --resume"):
        _tiny_run(tmp_path / "r")
    with pytest.raises(UserError, match="being written by another process"):
        _tiny_run(tmp_path / "r", resume=True)
    run.close()
    _tiny_run(tmp_path / "r", resume=True).close()  # released: a resume may take it now


def test_a_failed_set_up_leaves_the_directory_usable(tmp_path):
    """A bad flag found after the run directory was opened must not turn it into a run."""
    from physiflow.cli import main

    out = tmp_path / "r"
    args = ["train", "ppo", "--preset", "debug", "--out", str(out), "--no-progress"]
    assert main([*args, "--critic-obs", "nope"]) == 2
    assert main(args) == 0


def test_every_kind_is_registered_and_loads(tmp_path):
    assert loaders.kinds() == ["bc", "physiflow", "ppo", "student", "vla"]
    policy = loaders.load_policy("checkpoints/g1-stand")
    assert policy.kind == "ppo" and policy.env == "g1-stand"
    with pytest.raises(UserError, match="holds a 'ppo' policy; expected vla"):
        loaders.load_policy("checkpoints/g1-stand", expect=("vla",))
    with pytest.raises(ValueError, match="already registered"):
        loaders.register_kind("ppo", "x:y")


def test_a_new_kind_plugs_in_everywhere(tmp_path, capsys):
    """A checkpoint kind registered from outside is evaluated by ``physiflow eval`` with no
    change to the CLI."""
    import numpy as np

    from physiflow.cli import main
    from physiflow.utils import checkpoint as ckpt

    class AlwaysLeft:
        kind, eval_batch = "always-left", 8

        def __init__(self, c, device="cpu"):
            self.checkpoint = c

        env = property(lambda self: "CartPole-v1")

        def check_env(self, spec, env_name):
            loaders.check_obs(spec, env_name, "policy", (4,), "always-left")

        def actor(self, env, options=loaders.DEFAULT_OPTIONS):
            return lambda obs: np.zeros(len(obs["policy"]), dtype=np.int64)

    import sys
    import types

    module = types.ModuleType("always_left_kind")
    module.AlwaysLeft = AlwaysLeft
    sys.modules["always_left_kind"] = module
    loaders._KINDS["always-left"] = "always_left_kind:AlwaysLeft"
    try:
        path = ckpt.save_checkpoint(
            tmp_path,
            "1",
            config={},
            model={},
            trainer={},
            trainer_extra={},
            meta={"kind": "always-left"},
            link_latest=False,
        )
        capsys.readouterr()
        assert main(["eval", str(path), "--episodes", "3"]) == 0
        result = json.loads(capsys.readouterr().out)
        # pushing left only: CartPole falls within 8-11 steps from its initial state
        assert result["episodes"] == 3 and result["mean_return"] < 12
    finally:
        del loaders._KINDS["always-left"]


def test_export_checkpoint_keeps_what_inference_needs(tmp_path, capsys):
    from physiflow.cli import main
    from physiflow.utils import checkpoint as ckpt

    run = tmp_path / "run"
    assert main(["train", "ppo", "--preset", "debug", "--out", str(run), "--no-progress"]) == 0
    shipped = tmp_path / "shipped"
    capsys.readouterr()
    assert main(["export", "checkpoint", str(run), "-o", str(shipped)]) == 0
    c = ckpt.load_checkpoint(shipped)
    assert c.trainer == {} and c.trainer_extra == {} and c.meta["inference_only"]
    full = ckpt.load_checkpoint(ckpt.latest_checkpoint(run / "checkpoints"))
    assert full.trainer and all(torch.equal(c.model[k], full.model[k]) for k in full.model)
    results = []
    for path in (run, shipped):
        capsys.readouterr()
        assert main(["eval", str(path), "--episodes", "3"]) == 0
        results.append(json.loads(capsys.readouterr().out)["mean_return"])
    assert results[0] == results[1]
    assert main(["export", "checkpoint", str(run), "-o", str(shipped)]) == 2  # never overwrites
