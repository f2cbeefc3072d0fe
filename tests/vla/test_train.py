"""Record g1-reach demos, train a tiny VLA, resume it, and run it in closed loop."""

import json

import numpy as np
import pytest

from physiflow.cli import main
from physiflow.errors import UserError
from physiflow.utils.logging import read_metrics
from physiflow.vla.policy import ChunkQueue, read_templates
from tests.helpers import torchrun_two_ranks

TINY = [
    "--batch-size",
    "4",
    "--width",
    "32",
    "--depth",
    "1",
    "--vit-depth",
    "1",
    "--chunk",
    "8",
    "--log-every",
    "5",
    "--save-every",
    "10",
    "--no-progress",
]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("vla") / "demos"
    assert (
        main(
            [
                "record",
                "--scripted",
                "g1-reach",
                "--env",
                "g1-reach",
                "--episodes",
                "4",
                "--num-envs",
                "4",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    return out


@pytest.mark.parametrize("head", ["flow", "tokens", "both"])
def test_tiny_train_then_resume(tmp_path, demos, head):
    run = tmp_path / head
    extra = ["--token-pretrain-steps", "5"] if head == "both" else []
    assert (
        main(
            [
                "train",
                "vla",
                "--dataset",
                str(demos),
                "--out",
                str(run),
                "--head",
                head,
                "--language",
                "learned",
                "--steps",
                "10",
                *TINY,
                *extra,
            ]
        )
        == 0
    )
    assert main(["train", "vla", "--resume", str(run), "--steps", "20"]) == 0
    rows = read_metrics(run / "metrics.jsonl")
    assert [r["step"] for r in rows] == [5, 10, 15, 20]
    if head == "both":
        assert "loss/flow" not in rows[0] and "loss/flow" in rows[-1]  # hybrid schedule


def test_time_budget_stops_training_and_saves(tmp_path, demos):
    from physiflow.utils.checkpoint import latest_checkpoint

    run = tmp_path / "budget"
    args = ["train", "vla", "--dataset", str(demos), "--out", str(run), "--steps", "100000"]
    assert main([*args, "--minutes", "0.002", *TINY]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert 1 <= summary["final_step"] < 100000
    assert latest_checkpoint(run / "checkpoints").name == str(summary["final_step"])


def test_closed_loop_eval_with_new_instructions(tmp_path, demos, capsys):
    run = tmp_path / "flow"
    assert (
        main(["train", "vla", "--dataset", str(demos), "--out", str(run), "--steps", "10", *TINY])
        == 0
    )
    templates = tmp_path / "paraphrases.txt"
    templates.write_text("tap the {color} sphere using your {hand} hand\n")
    capsys.readouterr()
    assert (
        main(
            ["eval", str(run), "--episodes", "2", "--instructions", str(templates), "--replan", "4"]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 2 and 0.0 <= result["success_rate"] <= 1.0
    # the flow expert samples noise: the same --seed must still give the same result
    main(["eval", str(run), "--episodes", "2", "--instructions", str(templates), "--replan", "4"])
    assert json.loads(capsys.readouterr().out) == result


def test_instruction_files_are_validated(tmp_path):
    bad = tmp_path / "t.txt"
    bad.write_text("touch the ball\n")
    with pytest.raises(UserError, match="no {hand}"):
        read_templates(bad)
    bad.write_text("point with your {hand} hand\n")
    with pytest.raises(UserError, match="no {color}"):
        read_templates(bad)


def test_chunk_queue_blends_overlapping_chunks():
    q = ChunkQueue(1, m=0.0)
    q.add(0, 0, np.zeros((4, 1)))
    q.add(0, 2, np.ones((4, 1)))
    assert q.action(0, 1)[0] == 0.0  # only the first chunk covers step 1
    assert q.action(0, 3)[0] == pytest.approx(0.5)  # both cover step 3: equal weights at m = 0
    assert q.action(0, 5)[0] == 1.0


def test_cosine_schedule_warms_up_and_ends_at_a_tenth():
    from physiflow.utils.fit import learning_rate
    from physiflow.vla.train import VLATrainConfig

    cfg = VLATrainConfig(lr=1e-3, steps=1000)
    assert learning_rate(cfg, 0, 0.0) == pytest.approx(1e-3 / 200)
    assert learning_rate(cfg, 199, 0.0) == pytest.approx(
        1e-3 * (0.1 + 0.45 * (1 + np.cos(0.199 * np.pi)))
    )
    assert learning_rate(cfg, 1000, 0.0) == pytest.approx(1e-4)
    assert learning_rate(cfg, 300, 1.0) == pytest.approx(1e-4)  # the time budget is spent


def test_two_ranks_with_torchrun(tmp_path, demos):
    """``torchrun --nproc_per_node 2 physiflow train vla``: DDP over gloo; both ranks end
    with the same weights, rank 0 writes the run, and it resumes in one process."""

    run = tmp_path / "ddp"
    args = ["train", "vla", "--dataset", str(demos), "--out", str(run), "--steps", "10"]
    torchrun_two_ranks(*args, "--language", "learned", *TINY)
    assert [r["step"] for r in read_metrics(run / "metrics.jsonl")] == [5, 10]
    assert main(["train", "vla", "--resume", str(run), "--steps", "15"]) == 0
    assert [r["step"] for r in read_metrics(run / "metrics.jsonl")] == [5, 10, 15]


def test_resume_is_exact(tmp_path, demos):
    """Stopped after 10 steps and resumed to 20: the same weights as 20 steps at once (the
    batches and the flow noise are functions of (seed, rank, step)). A constant lr: the
    cosine schedule is defined over the run's --steps, which the first session set to 10."""
    import torch

    from physiflow.utils.checkpoint import latest_checkpoint, load_checkpoint

    base = ["train", "vla", "--dataset", str(demos), "--language", "learned", *TINY]
    base += ["--lr-schedule", "constant"]
    assert main([*base, "--out", str(tmp_path / "a"), "--steps", "20"]) == 0
    assert main([*base, "--out", str(tmp_path / "b"), "--steps", "10"]) == 0
    assert main(["train", "vla", "--resume", str(tmp_path / "b"), "--steps", "20"]) == 0
    a, b = (load_checkpoint(latest_checkpoint(tmp_path / r / "checkpoints")) for r in "ab")
    assert a.meta["step"] == b.meta["step"] == 20
    for key in a.model:
        torch.testing.assert_close(a.model[key], b.model[key], rtol=0, atol=0)


def test_init_starts_from_another_runs_weights(tmp_path, demos, capsys):
    """``--init A``: a new run starts from A's weights (one step at a negligible lr keeps
    them); a checkpoint of another kind is a one-line error."""
    import torch

    from physiflow.utils.checkpoint import latest_checkpoint, load_checkpoint

    base = ["train", "vla", "--dataset", str(demos), "--language", "learned", *TINY]
    assert main([*base, "--out", str(tmp_path / "a"), "--steps", "10"]) == 0
    init = ["--init", str(tmp_path / "a"), "--lr", "1e-12", "--steps", "1"]
    assert main([*base, "--out", str(tmp_path / "b"), *init]) == 0
    assert "0 new tensors" in capsys.readouterr().out
    a, b = (load_checkpoint(latest_checkpoint(tmp_path / r / "checkpoints")) for r in "ab")
    for key in a.model:
        torch.testing.assert_close(a.model[key], b.model[key], rtol=0, atol=1e-6)
    wrong = ["--init", "checkpoints/g1-balance", "--steps", "1"]
    assert main([*base, "--out", str(tmp_path / "c"), *wrong]) != 0
    assert "expected a VLA checkpoint" in capsys.readouterr().err


def _multistep_dataset(root, episodes, action=None):
    """A tiny hierarchy dataset: ``episodes`` of (steps, at_goal, possible, num_steps), each
    a per-frame list or a scalar; ``action(e, t)`` [t, 1] per episode (default zeros)."""
    from physiflow.il.dataset import DatasetWriter, Feature

    keys = ("step", "at_goal", "possible", "num_steps")
    features = {
        "observation.state": Feature("float32", (2,)),
        "action": Feature("float32", (1 if action is None else action(0, 1).shape[1],)),
        "observation.images.head": Feature("image", (8, 8, 3)),
        **{f"observation.{k}": Feature("float32", (1,)) for k in keys},
    }
    w = DatasetWriter(root, fps=50, features=features)
    for e, values in enumerate(episodes):
        t = len(values[0])
        frames = {
            f"observation.{k}": np.broadcast_to(np.asarray(v, np.float32), (t,))[:, None].copy()
            for k, v in zip(keys, values, strict=True)
        }
        w.add_episode(
            {
                "observation.state": np.zeros((t, 2), np.float32),
                "action": np.zeros((t, 1), np.float32) if action is None else action(e, t),
                "observation.images.head": np.zeros((t, 8, 8, 3), np.uint8),
                **frames,
            },
            task="first a, then b",
        )
    w.close()
    return root


def test_init_reshaped_continues_on_wider_actions(tmp_path, capsys):
    """``--init-reshaped``: a VLA continued on demonstrations whose actions are wider (the
    whole-body scene's walk after the arm targets) keeps every tensor but the action layers,
    which start afresh and are named; without it the mismatch is a one-line error."""
    import torch

    from physiflow.utils.checkpoint import latest_checkpoint, load_checkpoint

    episodes = [([0] * 6, [0, 0, 0, 1, 1, 1], 1, 1)] * 2  # each reaches its goal
    narrow = _multistep_dataset(tmp_path / "n", episodes)
    wide = _multistep_dataset(
        tmp_path / "w", episodes, action=lambda e, t: np.zeros((t, 3), np.float32)
    )
    base = ["train", "vla", "--language", "learned", *TINY, "--chunk", "2", "--steps", "1"]
    base += ["--lr", "1e-12"]
    assert main([*base, "--dataset", str(narrow), "--out", str(tmp_path / "a")]) == 0
    init = ["--dataset", str(wide), "--init", str(tmp_path / "a")]
    assert main([*base, *init, "--out", str(tmp_path / "b")]) != 0
    assert "does not match the model" in capsys.readouterr().err
    assert main([*base, *init, "--init-reshaped", "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "model.action_in.weight" in out and "the shared block kept" in out
    assert "0 new tensors" in out
    a, c = (load_checkpoint(latest_checkpoint(tmp_path / r / "checkpoints")) for r in "ac")
    assert c.model["model.action_out.weight"].shape[0] == 3
    reshaped = [k for k in a.model if a.model[k].shape != c.model[k].shape]
    assert sorted(reshaped) == [
        "model.action_in.weight",
        "model.action_out.bias",
        "model.action_out.weight",
    ]
    # (one step at a negligible lr: the checkpoint's values where the shapes overlap)
    for k in reshaped:
        old = a.model[k]
        block = tuple(slice(0, n) for n in old.shape)
        torch.testing.assert_close(c.model[k][block], old, rtol=0, atol=1e-6)


def test_a_chunk_label_ends_with_its_step(tmp_path):
    """Multi-step demos: the actions of a frame's chunk stop at the end of its step (padded
    with that step's last action), so the expert never learns to leave a goal on its own."""
    from physiflow.vla.train import VLAData

    episodes = [(steps, 0, 1, 2) for steps in ([0, 0, 0, 1, 1], [0, 0, 1, 1, 1, 1])]
    root = _multistep_dataset(
        tmp_path / "ds", episodes, action=lambda e, t: np.arange(t, dtype=np.float32)[:, None] * 10
    )
    data = VLAData(root, chunk=3)
    w = data.ds.windows(np.arange(len(data.ds)), horizon=3, until=data.until)
    raw = (w["action"][..., 0] / 10.0).astype(int).tolist()
    assert raw == [
        [0, 1, 2],
        [1, 2, 2],
        [2, 2, 2],
        [3, 4, 4],
        [4, 4, 4],  # episode 0: step 0 | 1
        [0, 1, 1],
        [1, 1, 1],
        [2, 3, 4],
        [3, 4, 5],
        [4, 5, 5],
        [5, 5, 5],  # episode 1
    ]
    assert w["action_is_pad"][1].tolist() == [False, False, True]


def test_failed_demonstrations_are_dropped(tmp_path):
    """A multi-step episode counts when its last frame is on its last step with the goal
    holding, or when its instruction was impossible; the others' frames are not sampled."""
    from physiflow.vla.train import VLAData

    # (steps, at_goal at the end, possible): done; stopped on step 0 of 2; on the last step
    # but the hand left; impossible (refused).
    cases = [([0, 0, 1, 1], 1, 1), ([0, 0, 0], 0, 1), ([0, 1, 1], 0, 1), ([0, 0], 0, 0)]
    episodes = [(steps, [0] * (len(steps) - 1) + [goal], p, 2) for steps, goal, p in cases]
    root = _multistep_dataset(tmp_path / "ds", episodes)
    data = VLAData(root, chunk=2, failed_demos="drop")
    assert data.episode_succeeded().tolist() == [True, False, False, True]
    assert data.failed_episodes == 2
    assert data.frames.tolist() == [0, 1, 2, 3, 10, 11]
    # Samples are positions in ``frames``: sample 4 is the refused episode's first frame.
    assert data.batch(np.array([4]))["refuse"].tolist() == [1.0]
    assert len(VLAData(root, chunk=2).frames) == 12  # the default keeps them all


def test_a_dataset_of_failed_demonstrations_only_is_a_one_line_error(tmp_path):
    from physiflow.vla.train import VLAData

    root = _multistep_dataset(tmp_path / "ds", [([0, 0, 0], 0, 1, 1)])
    with pytest.raises(UserError, match="none of the 1 demonstrations .* --failed-demos keep"):
        VLAData(root, chunk=2, failed_demos="drop")


def test_minutes_alone_lift_the_step_limit():
    from physiflow.utils.fit import UNLIMITED
    from physiflow.vla.train import VLATrainConfig

    assert VLATrainConfig().steps == 4000
    assert VLATrainConfig(minutes=30).steps == UNLIMITED  # the time budget ends the run
    assert VLATrainConfig(minutes=30, steps=100).steps == 100  # whichever comes first
    with pytest.raises(UserError, match="--steps must be >= 1"):
        VLATrainConfig(steps=0)


def test_the_task_curriculum_admits_single_steps_first(tmp_path):
    """``--steps-schedule 0 2``: until step 2 every sample comes from a single-step episode;
    from then on from any."""
    from physiflow.utils.fit import admitted_steps
    from physiflow.vla.train import VLAData, VLATrainConfig

    episodes = [(np.repeat(np.arange(n), 2), 1, 1, n) for n in (1, 2, 3)]
    data = VLAData(_multistep_dataset(tmp_path / "ds", episodes), chunk=2)
    rng = np.random.default_rng(0)
    idx = np.arange(len(data.frames))
    assert admitted_steps((0, 2), 1) == 1 and admitted_steps((0, 2), 2) is None
    first = data.admit(idx, admitted_steps((0, 2), 1), rng)
    assert set(data.count[data.frames[first]].tolist()) == {1}
    assert data.admit(idx, admitted_steps((0, 2), 2), rng).tolist() == idx.tolist()
    with pytest.raises(UserError, match="steps-schedule must start at 0"):
        VLATrainConfig(steps_schedule=(5,))
