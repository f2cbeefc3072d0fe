"""PhysiFlow's trainers on a tiny synthetic multi-step dataset: SigLIP pre-training, then
System 2/1 from its ViT; killed and resumed, a run ends where an uninterrupted one does."""

import numpy as np
import pytest
import torch

from physiflow.cli import main
from physiflow.utils import checkpoint as ckpt

TINY = ["--chunk", "4", "--width", "16", "--heads", "2", "--vit-depth", "1", "--depth", "1"]
TINY += ["--latent", "4", "--flow-depth", "1", "--embed", "8", "--no-progress"]
TINY += ["--batch-size", "8", "--log-every", "2", "--save-every", "2", "--lr-schedule", "constant"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from physiflow.il.dataset import DatasetWriter, Feature

    features = {
        "observation.state": Feature("float32", (3,)),
        "action": Feature("float32", (2,)),
        "observation.images.head": Feature("image", (16, 16, 3)),
        "observation.step": Feature("float32", (1,)),
        "observation.at_goal": Feature("float32", (1,)),
        "observation.possible": Feature("float32", (1,)),
        "observation.num_steps": Feature("float32", (1,)),
    }
    out = tmp_path_factory.mktemp("motion") / "ds"
    w = DatasetWriter(out, fps=50, features=features)
    rng = np.random.default_rng(0)
    tasks = [
        "touch the red ball with your left hand",
        "raise your right arm, then raise your left arm",
    ]
    for e in range(6):
        n_steps = 1 + e % 2
        t = 12
        steps = np.minimum(np.arange(t) // (t // n_steps), n_steps - 1)
        w.add_episode(
            {
                "observation.state": rng.normal(size=(t, 3)).astype(np.float32),
                "action": rng.normal(size=(t, 2)).astype(np.float32),
                "observation.images.head": rng.integers(0, 255, (t, 16, 16, 3), dtype=np.uint8),
                "observation.step": steps.astype(np.float32)[:, None],
                "observation.at_goal": (np.arange(t) % 6 > 3).astype(np.float32)[:, None],
                "observation.possible": np.full((t, 1), float(e != 4), np.float32),
                "observation.num_steps": np.full((t, 1), float(n_steps), np.float32),
            },
            task=tasks[n_steps - 1],
        )
    w.close()
    return out


def _run(*args) -> int:
    return main(["train", *args])


def test_siglip_then_physiflow_train_kill_and_resume(tmp_path, dataset):
    assert _run("siglip", "--dataset", str(dataset), "--out", str(tmp_path / "sig"),
                "--steps", "4", *TINY) == 0  # fmt: skip
    sig = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "sig" / "checkpoints"))
    assert sig.meta["kind"] == "siglip" and any(k.startswith("siglip.vit.") for k in sig.model)
    common = ["--dataset", str(dataset), "--vit", str(tmp_path / "sig"), *TINY]
    common += ["--kl-start", "1", "--kl-warmup", "2"]
    common += ["--steps-schedule", "0", "3"]
    assert _run("physiflow", *common, "--out", str(tmp_path / "full"), "--steps", "6") == 0
    # the same run, killed after 4 steps and resumed to 6
    assert _run("physiflow", *common, "--out", str(tmp_path / "part"), "--steps", "4") == 0
    assert _run("physiflow", "--resume", str(tmp_path / "part"), "--steps", "6",
                "--no-progress") == 0  # fmt: skip
    a = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "full" / "checkpoints"))
    b = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "part" / "checkpoints"))
    assert a.meta["step"] == b.meta["step"] == 6 and a.meta["kind"] == "physiflow"
    differ = [k for k in a.model if not torch.equal(a.model[k], b.model[k])]
    assert not differ, differ
    # the ViT starts from the SigLIP run (one step at a negligible lr moves nothing)
    assert a.meta["vit"] == str(tmp_path / "sig")
    assert _run("physiflow", *common, "--out", str(tmp_path / "one"), "--steps", "1",
                "--lr", "1e-12", "--goal", "0") == 0  # fmt: skip
    one = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "one" / "checkpoints"))
    # a checkpoint from before the goal readout (no such field) loads without one
    from physiflow.motion.policy import PhysiFlowLoaded

    assert a.meta["physiflow_config"]["goal"] == 1.0 and "model.goal_head.weight" in a.model
    del one.meta["physiflow_config"]["goal"]
    assert PhysiFlowLoaded(one).model.cfg.goal == 0.0
    for key in ("vit.patch_embed.weight", "image_head.weight", "text_head.0.weight"):
        torch.testing.assert_close(one.model[f"model.siglip.{key}"], sig.model[f"siglip.{key}"])
    rows = [
        __import__("json").loads(line)
        for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    ]
    betas = [r["loss/beta"] for r in rows if "loss/beta" in r]
    assert betas[0] < betas[-1]  # the KL weight warms up
    from physiflow.motion.train import latent_gap

    gap = latent_gap(tmp_path / "full", dataset, frames=64)
    assert gap["frames"] > 0 and all(np.isfinite(v) and v > 0 for k, v in gap.items())
    from physiflow.errors import UserError

    with pytest.raises(UserError, match="siglip.*expected"):  # a one-line error
        latent_gap(tmp_path / "sig", dataset)


def test_physiflow_init_starts_from_a_runs_weights(tmp_path, dataset, capsys):
    """``--init RUN``: a new run (here with ``--refuse-over-steps`` and a fresh schedule) starts
    from RUN's weights; one step at a negligible lr moves nothing. With --vit, or from a run of
    another kind, a one-line error and no run."""
    common = ["--dataset", str(dataset), *TINY, "--steps-schedule", "0", "1"]
    assert _run("physiflow", *common, "--out", str(tmp_path / "base"), "--steps", "2") == 0
    tuned_args = ["--init", str(tmp_path / "base"), "--lr", "1e-12", "--refuse-over-steps"]
    assert _run("physiflow", *common, "--out", str(tmp_path / "tuned"), "--steps", "1",
                *tuned_args) == 0  # fmt: skip
    base = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "base" / "checkpoints"))
    tuned = ckpt.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "tuned" / "checkpoints"))
    assert tuned.meta["physiflow_config"]["refuse_over_steps"] is True
    for key, value in base.model.items():
        torch.testing.assert_close(tuned.model[key], value, atol=1e-8, rtol=0)
    capsys.readouterr()
    for bad, message in (
        (["--vit", str(tmp_path / "base")], "--init and --vit do not combine"),
        ([], "expected a physiflow checkpoint"),
    ):
        source = tmp_path / "base" if bad else tmp_path / "sig"
        if not bad:  # a SigLIP run
            assert _run("siglip", "--dataset", str(dataset), "--out", str(source),
                        "--steps", "1", *TINY) == 0  # fmt: skip
            capsys.readouterr()
        out = tmp_path / f"bad{len(bad)}"
        code = _run("physiflow", *common, "--out", str(out), "--init", str(source), *bad)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and message in err[0], err
        assert not out.exists()


def test_the_goal_label_is_the_last_target_of_the_step(dataset):
    """``VLAData``'s goal: the action at the last frame of the sample's step segment (the
    second step of a two-step episode has its own), in the unit range."""
    from physiflow.vla.train import VLAData

    data = VLAData(dataset, 4)
    ds = data.ds
    for i in (0, 5, 11, 12, 17, 18, 23):  # episode 0: one step; episode 1: two of 6 frames
        e = ds.episode_index[i]
        same = np.flatnonzero((ds.episode_index == e) & (data.step == data.step[i]))
        want = data.to_unit(ds.arrays["action"][same[-1]])
        np.testing.assert_allclose(data.batch(np.array([i]))["goal"][0].numpy(), want)


def test_goal_travel_is_the_walk_left_in_the_step(tmp_path, capsys):
    """``--goal-travel``: the goal's base-velocity columns are the velocities summed to the end
    of the step, times the frame time, in units of 0.5 m; the arm columns stay the held
    target. Worked by hand: steps 0,0,0,1,1,1 with vx 0.5,0.5,0,0.25,0.25,0.25 at 50 fps."""
    from physiflow.motion.model import PhysiFlowConfig
    from physiflow.motion.train import PhysiFlowTrainConfig, _data
    from tests.vla.test_train import _multistep_dataset

    vx = np.array([0.5, 0.5, 0.0, 0.25, 0.25, 0.25], np.float32)

    def action(e, t):
        a = np.zeros((t, 21), np.float32)
        a[:, 14] = vx[:t]
        a[:, 0] = np.arange(t)
        return a

    root = _multistep_dataset(tmp_path / "w", [([0, 0, 0, 1, 1, 1], 1, 1, 2)], action=action)
    cfg = PhysiFlowTrainConfig(dataset=root, model=PhysiFlowConfig(chunk=2, goal_travel=True))
    data = _data(cfg)
    goal = data.batch(np.arange(6))["goal"].numpy()
    np.testing.assert_allclose(goal[:, 14], [0.04, 0.02, 0.0, 0.03, 0.02, 0.01], atol=1e-6)
    np.testing.assert_allclose(goal[:, 0], data.to_unit(action(0, 6)[[2, 2, 2, 5, 5, 5]])[:, 0])
    narrow = _multistep_dataset(tmp_path / "n", [([0] * 4, 1, 1, 1)])
    assert (
        _run(
            "physiflow",
            "--dataset",
            str(narrow),
            "--goal-travel",
            "--out",
            str(tmp_path / "r"),
            *TINY,
        )
        == 2
    )
    assert "--goal-travel needs walking demonstrations" in capsys.readouterr().err


def test_a_dataset_without_step_labels_is_a_one_line_error(tmp_path, capsys):
    from physiflow.il.dataset import DatasetWriter, Feature

    features = {
        "observation.state": Feature("float32", (3,)),
        "action": Feature("float32", (2,)),
        "observation.images.head": Feature("image", (16, 16, 3)),
    }
    w = DatasetWriter(tmp_path / "ds", fps=50, features=features)
    w.add_episode(
        {
            "observation.state": np.zeros((6, 3), np.float32),
            "action": np.zeros((6, 2), np.float32),
            "observation.images.head": np.zeros((6, 16, 16, 3), np.uint8),
        },
        task="raise your right arm",
    )
    w.close()
    code = _run("physiflow", "--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "r"))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "has no step labels" in err[0]
    assert not (tmp_path / "r").exists()
