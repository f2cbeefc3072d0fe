"""Behaviour cloning: the loss, temporal ensembling, and record -> train -> eval."""

import json

import numpy as np
import pytest
import torch

from physiflow.cli import main
from physiflow.errors import UserError
from physiflow.il.bc import BCPolicy, BCSpec, TemporalEnsembler, bc_loss
from tests.helpers import torchrun_two_ranks


def test_bc_loss_is_the_texts_squared_l2():
    pred = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    target = torch.tensor([[0.0, 0.0], [0.0, 3.0]])
    assert bc_loss(pred, target).item() == pytest.approx(((1 + 4) + 9) / 2)


def test_temporal_ensembling_of_consistent_chunks_is_exact():
    ens = TemporalEnsembler(num_envs=1, chunk=4, action_dim=1, m=0.1)
    for t in range(8):
        pred = torch.tensor([[[float(t + j)] for j in range(4)]])
        assert ens(pred).item() == pytest.approx(t)


def test_temporal_ensembling_weights_older_predictions_more():
    ens = TemporalEnsembler(num_envs=1, chunk=2, action_dim=1, m=1.0)
    ens(torch.tensor([[[0.0], [0.0]]]))  # predicts 0 for the next step
    got = ens(torch.tensor([[[1.0], [1.0]]])).item()  # the newer one says 1
    assert got == pytest.approx(np.exp(-1.0) / (1 + np.exp(-1.0)))


def test_policy_keeps_its_normalisation():
    model = BCPolicy(BCSpec(obs_dim=3, action_dim=2))
    model.set_normalization([1, 2, 3], [2, 2, 2], [10, 20], [0.5, 0.5])
    state = model.state_dict()
    assert torch.equal(state["action_mean"], torch.tensor([10.0, 20.0]))


def test_record_train_eval(tmp_path, pendulum_demos, capsys):
    assert (
        main(
            [
                "train",
                "bc",
                "--dataset",
                str(pendulum_demos),
                "--env",
                "Pendulum-v1",
                "--out",
                str(tmp_path / "bc"),
                "--epochs",
                "3",
                "--chunk",
                "4",
                "--no-progress",
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert main(["eval", str(tmp_path / "bc"), "--episodes", "2"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 2 and result["mean_length"] == 200
    with pytest.raises(SystemExit):
        main(
            [
                "train",
                "bc",
                "--dataset",
                str(pendulum_demos),
                "--env",
                "Pendulum-v1",
                "--out",
                str(tmp_path / "bc2"),
                "--epochs",
                "x",
            ]
        )


def test_dataset_that_does_not_fit_the_env(tmp_path, pendulum_demos, capsys):
    capsys.readouterr()
    code = main(
        [
            "train",
            "bc",
            "--dataset",
            str(pendulum_demos),
            "--env",
            "MountainCarContinuous-v0",
            "--out",
            str(tmp_path / "bc"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "observation.state" in err and len(err.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def g1_teacher(tmp_path_factory):
    """A PPO policy on g1-stand reading the privileged group, trained for 256 steps."""
    teacher = tmp_path_factory.mktemp("teacher") / "run"
    args = ["train", "ppo", "--preset", "debug", "--env", "g1-stand", "--num-envs", "4"]
    args += ["--actor-obs", "policy", "privileged", "--total-steps", "256", "--out", str(teacher)]
    assert main(args) == 0
    return teacher


def _distill(out, *flags) -> int:
    args = ["train", "distill", "--out", str(out), "--num-envs", "4"]
    args += ["--steps-per-iteration", "10", "--teacher-iterations", "1", "--history", "3"]
    return main([*args, "--no-progress", *flags])


def test_stack_history_is_what_the_student_saw():
    from physiflow.il.distill import History, stack_history

    rng = np.random.default_rng(0)
    steps, envs, dim, k = 12, 3, 2, 4
    obs = rng.normal(size=(steps, envs, dim)).astype(np.float32)
    first = rng.random((steps, envs)) < 0.2
    first[0] = True
    hist, seen = History(envs, dim, k), []
    for t in range(steps):
        hist.reset(obs[t], first[t])
        seen.append(hist.push(obs[t]).copy())
    np.testing.assert_array_equal(stack_history(obs, first, k), np.stack(seen))
    # by hand: env 0 with an episode starting at step 2 sees [o2, o2, o2, o2], then [o2, o2, o2, o3]
    one = np.zeros((4, 1, 1), np.float32) + np.arange(4, dtype=np.float32)[:, None, None]
    starts = np.array([[True], [False], [True], [False]])
    got = stack_history(one, starts, 4)[:, 0]
    np.testing.assert_array_equal(got, [[0, 0, 0, 0], [0, 0, 0, 1], [2, 2, 2, 2], [2, 2, 2, 3]])


def test_distill_killed_then_resumed_keeps_its_aggregate(tmp_path, g1_teacher, caplog):
    from physiflow.utils import checkpoint as ckpt

    part = tmp_path / "part"
    flags = ["--teacher", str(g1_teacher), "--save-interval", "1"]
    assert _distill(part, *flags, "--iterations", "2") == 0  # as if killed after iteration 2
    saved = ckpt.load_data(ckpt.latest_checkpoint(part / "checkpoints"))
    assert tuple(saved["obs"].shape[:2]) == (20, 4) and int(saved["rows"]) == 80
    assert main(["train", "distill", "--resume", str(part), "--iterations", "3",
                 "--no-progress"]) == 0  # fmt: skip
    rows = [json.loads(line) for line in (part / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    assert [r["buffer"] for r in rows] == [40, 80, 120]  # the aggregate carried on
    assert [r["actor"] for r in rows] == ["teacher", "student", "student"]
    last = ckpt.latest_checkpoint(part / "checkpoints")
    data = ckpt.load_data(last)
    assert torch.equal(data["obs"][:20], saved["obs"]) and torch.equal(
        data["labels"][:20], saved["labels"]
    )
    assert json.loads((part / "config.json").read_text())["iterations"] == 3
    # a checkpoint shipped without its aggregate resumes with a warning, from the student's states
    (last / ckpt.DATA).unlink()
    with caplog.at_level("WARNING", logger="physiflow"):
        assert main(["train", "distill", "--resume", str(part), "--iterations", "4",
                     "--no-progress"]) == 0  # fmt: skip
    assert "aggregate starts again" in caplog.text
    rows = [json.loads(line) for line in (part / "metrics.jsonl").read_text().splitlines()]
    assert [r["buffer"] for r in rows] == [40, 80, 120, 40]
    # the shipped form has no aggregate
    main(["export", "checkpoint", str(part), "-o", str(tmp_path / "shipped")])
    assert ckpt.load_data(tmp_path / "shipped") is None


def test_distill_a_privileged_teacher_into_a_student(tmp_path, g1_teacher, capsys):
    teacher = g1_teacher
    student = tmp_path / "student"
    assert _distill(student, "--teacher", str(teacher), "--iterations", "3") == 0
    rows = [json.loads(line) for line in (student / "metrics.jsonl").read_text().splitlines()]
    assert [r["actor"] for r in rows] == ["teacher", "student", "student"]
    assert rows[-1]["buffer"] == 3 * 10 * 4  # every visited state labelled and kept
    capsys.readouterr()
    assert main(["eval", str(student), "--episodes", "2"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 2 and "success_rate" in result
    # a new episode in the same env starts the history again: the first action is the same
    from physiflow.utils.loaders import load_policy

    act = load_policy(student).actor(None)
    first, later = (
        {"policy": np.full((1, act.model.spec.obs_dim // 3), v, np.float32)} for v in (0.1, 2.0)
    )
    a = act(first)
    assert not np.allclose(act(later), act(first))  # the history is in what it reads
    act.reset()
    np.testing.assert_allclose(act(first), a)


def test_a_student_may_read_the_estimated_velocity_too(tmp_path, g1_teacher, capsys):
    from physiflow.envs import make
    from physiflow.utils.loaders import load_policy

    student = tmp_path / "student"
    assert _distill(student, "--teacher", str(g1_teacher), "--iterations", "2",
                    "--student-obs", "policy", "velocity") == 0  # fmt: skip
    loaded = load_policy(student)
    env = make("g1-stand", num_envs=1)
    policy_dim = env.spec.obs_shapes["policy"][0]
    assert loaded.groups == ("policy", "velocity")
    assert loaded.model.spec.obs_dim == 3 * (policy_dim + 3)
    loaded.check_env(env.spec, "g1-stand")
    obs = env.reset(seed=0)
    act = loaded.actor(env)
    a = act(obs)
    act.reset()
    np.testing.assert_allclose(act(obs), a)
    act.reset()
    assert not np.allclose(act({**obs, "velocity": obs["velocity"] + 1.0}), a)  # it reads it
    env.close()
    # an env without the group is refused in one line naming it
    with pytest.raises(UserError, match="velocity") as e:
        loaded.check_env(make("Pendulum-v1").spec, "Pendulum-v1")
    assert "\n" not in str(e.value)
    capsys.readouterr()
    assert main(["eval", str(student), "--episodes", "1"]) == 0


@pytest.mark.parametrize("groups", [("policy", "privileged"), ("policy", "sonar")])
def test_a_student_refuses_privileged_and_unknown_groups(tmp_path, g1_teacher, groups, capsys):
    code = _distill(tmp_path / "s", "--teacher", str(g1_teacher), "--iterations", "1",
                    "--student-obs", *groups)  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2 and groups[1] in err and len(err.splitlines()) == 1
    assert not (tmp_path / "s" / "checkpoints").exists()


def test_ppo_starts_from_a_bc_policy_and_warms_up_the_critic(tmp_path, pendulum_demos):
    import dataclasses

    from physiflow.il.policy import load_bc
    from physiflow.rl.config import preset
    from physiflow.rl.runner import PPORunner
    from physiflow.utils.checkpoint import latest_checkpoint, load_checkpoint

    assert (
        main(
            [
                "train",
                "bc",
                "--dataset",
                str(pendulum_demos),
                "--env",
                "Pendulum-v1",
                "--out",
                str(tmp_path / "bc"),
                "--epochs",
                "2",
                "--hidden-sizes",
                "16",
                "--activation",
                "tanh",
                "--no-progress",
            ]
        )
        == 0
    )
    bc = load_bc(load_checkpoint(latest_checkpoint(tmp_path / "bc" / "checkpoints")))
    base = preset("debug", "Pendulum-v1")
    cfg = dataclasses.replace(
        base,
        init_actor=tmp_path / "bc",
        out=tmp_path / "ppo",
        ppo=dataclasses.replace(
            base.ppo, normalize_obs=True, critic_warmup_iterations=2, lr_schedule="kl"
        ),
    )
    runner = PPORunner(cfg, tmp_path / "ppo")
    obs = torch.randn(5, 3)
    torch.testing.assert_close(
        runner.model.policy({"policy": obs}), bc(obs)[:, 0], rtol=1e-4, atol=1e-4
    )
    actor_before = [p.detach().clone() for p in runner.model.actor.parameters()]
    stats_before = runner.model.obs_norm["policy"].mean.clone()
    runner.train(callback=lambda r: r.iteration == 2)
    for p, q in zip(runner.model.actor.parameters(), actor_before, strict=True):
        assert torch.equal(p, q)  # two warm-up updates moved only the critic
    # The KL-adaptive step size must not grow while the actor is held (KL = 0 there).
    assert runner.algo.lr == cfg.ppo.lr
    # ... and the cloned actor keeps the observation statistics it was fitted with.
    assert torch.equal(runner.model.obs_norm["policy"].mean, stats_before)
    with pytest.raises(Exception, match="the PPO actor needs"):
        bad = dataclasses.replace(
            cfg, out=tmp_path / "ppo2", ppo=dataclasses.replace(cfg.ppo, hidden_sizes=(32,))
        )
        PPORunner(bad, tmp_path / "ppo2")


def test_two_ranks_with_torchrun_fit_like_one(tmp_path, pendulum_demos):
    """``torchrun --nproc_per_node 2 physiflow train bc``: DDP over gloo, both ranks end with
    the same weights, and the fit is as good as one process's (same global batch)."""

    args = ["train", "bc", "--dataset", str(pendulum_demos), "--env", "Pendulum-v1"]
    args += ["--epochs", "4", "--batch-size", "64", "--no-progress"]
    one = tmp_path / "one"
    assert main([*args, "--out", str(one)]) == 0
    two = tmp_path / "two"
    torchrun_two_ranks(*args, "--out", str(two), timeout=240)
    single = json.loads((one / "summary.json").read_text())
    double = json.loads((two / "summary.json").read_text())
    # each rank takes half of every batch, so both runs take the same number of steps
    assert double["final_step"] == single["final_step"]
    assert double["world_size"] == 2 and not (two / "tensorboard").exists()
    assert double["final_loss"] < 1.5 * single["final_loss"] + 0.05


def test_a_teacher_with_the_posture_prior_is_distilled_and_run_only_with_it(tmp_path, capsys):
    """Actions that are offsets from g1-wholebody's posture prior: the teacher and its student
    refuse, in one line, an env without it, before anything is written or run."""
    from physiflow.envs import make
    from physiflow.utils.loaders import load_policy

    teacher, prior = tmp_path / "teacher", "posture_prior=true"
    args = ["train", "ppo", "--preset", "debug", "--env", "g1-wholebody", "--num-envs", "2"]
    args += ["--env-option", prior, "--total-steps", "128", "--out", str(teacher)]
    assert main(args) == 0
    capsys.readouterr()
    assert main(["eval", str(teacher), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert prior in err and len(err.splitlines()) == 1
    assert _distill(tmp_path / "s0", "--teacher", str(teacher), "--iterations", "1") == 2
    err = capsys.readouterr().err.strip()
    assert prior in err and len(err.splitlines()) == 1
    assert not (tmp_path / "s0" / "checkpoints").exists()
    student = tmp_path / "s1"
    flags = ("--teacher", str(teacher), "--iterations", "1", "--env-option", prior)
    assert _distill(student, *flags) == 0
    loaded = load_policy(student)
    assert loaded.reference == prior
    loaded.check_env(make("g1-wholebody", num_envs=1, options=(prior,)).spec, "g1-wholebody")
    with pytest.raises(UserError, match=f"trained with --env-option {prior}"):
        loaded.check_env(make("g1-wholebody", num_envs=1).spec, "g1-wholebody")
