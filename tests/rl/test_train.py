"""Train tiny presets end to end: CLI, determinism, kill-and-resume, every preset, eval."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from physiflow.cli import main
from physiflow.rl.config import PRESETS
from physiflow.rl.runner import PPORunner
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.logging import read_metrics
from tests.helpers import torchrun_two_ranks

TIMING_KEYS = {"wall_s", "steps_per_s"}


def _train(out: Path, *extra: str) -> int:
    return main(["train", "ppo", "--preset", "debug", "--out", str(out), *extra])


def _rows(out: Path) -> list[dict]:
    return [
        {k: v for k, v in r.items() if k not in TIMING_KEYS}
        for r in read_metrics(out / "metrics.jsonl")
    ]


def test_debug_run_writes_the_run_directory(tmp, capsys):
    assert _train(tmp / "run") == 0
    run = tmp / "run"
    for f in ("config.json", "metrics.jsonl", "summary.json"):
        assert (run / f).is_file()
    latest = ckpt.latest_checkpoint(run / "checkpoints")
    assert latest is not None and latest.name == "2048"
    assert sorted(p.name for p in latest.iterdir()) == sorted(ckpt.FILES)
    rows = read_metrics(run / "metrics.jsonl")
    for key in (
        "step",
        "wall_s",
        "approx_kl",
        "clip_fraction",
        "explained_variance",
        "entropy",
        "loss/policy",
        "loss/value",
        "steps_per_s",
    ):
        assert key in rows[-1]
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "3"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert main(["eval", str(run), "--episodes", "3"]) == 0
    assert json.loads(capsys.readouterr().out) == result  # deterministic policy, fixed seeds
    assert result["episodes"] == 3 and result["step"] == 2048
    # CartPole pays 1 per step, so each return is its episode's length: the mean is a whole
    # number of steps over 3 episodes, between a pole that falls at once (the always-push-left
    # policy lasts 9 or 10 steps) and the 500-step limit.
    assert result["mean_return"] == result["mean_length"]
    assert 3 * result["mean_return"] == pytest.approx(round(3 * result["mean_return"]))
    assert 8 <= result["mean_return"] <= 500
    assert result["std_return"] <= (500 - 8) / 2  # |G - mean| <= 492 / 2 for 3 such episodes


@pytest.mark.parametrize("norm", ["adapt", "freeze"])
def test_a_ppo_warm_start_adapts_or_freezes_its_observation_statistics(tmp, norm):
    """``--init-actor-norm``: a PPO run started from another's actor keeps the loaded
    observation statistics exactly (``freeze``), or lets them follow its own rollouts."""
    assert _train(tmp / "a", "--normalize-obs", "--total-steps", "512") == 0
    b = tmp / f"b-{norm}"
    flags = ("--normalize-obs", "--total-steps", "512", "--seed", "1")
    assert _train(b, *flags, "--init-actor", str(tmp / "a"), "--init-actor-norm", norm) == 0

    def stats(run: Path) -> dict:
        model = ckpt.load_checkpoint(ckpt.latest_checkpoint(run / "checkpoints")).model
        return {
            k: v for k, v in model.items() if k in ("obs_norm.policy.mean", "obs_norm.policy.var")
        }

    stats = [stats(tmp / "a"), stats(b)]
    assert len(stats[0]) == 2
    same = all(torch.equal(stats[0][k], stats[1][k]) for k in stats[0])
    assert same == (norm == "freeze")


def test_same_seed_same_metrics(tmp):
    assert _train(tmp / "a", "--seed", "3") == 0
    assert _train(tmp / "b", "--seed", "3") == 0
    assert _train(tmp / "c", "--seed", "4") == 0
    assert _rows(tmp / "a") == _rows(tmp / "b")
    assert _rows(tmp / "a") != _rows(tmp / "c")


@pytest.mark.parametrize("running_advantages", [False, True])
def test_resume_continues_exactly(tmp, running_advantages):
    # Stop after 7 of 16 iterations (as if killed right after a checkpoint), then resume.
    # The running advantage scale is state too, saved with the checkpoint.
    flags = ["--advantage-norm", "running", "--normalize-obs"] if running_advantages else []
    assert _train(tmp / "full", *flags) == 0
    cfg = dataclasses.replace(PRESETS["debug"](), out=tmp / "part")
    if running_advantages:
        ppo = dataclasses.replace(cfg.ppo, advantage_norm="running", normalize_obs=True)
        cfg = dataclasses.replace(cfg, ppo=ppo)
    PPORunner(cfg, tmp / "part").train(callback=lambda runner: runner.iteration == 7)
    assert ckpt.latest_checkpoint(tmp / "part" / "checkpoints").name == str(7 * 128)
    assert main(["train", "ppo", "--resume", str(tmp / "part")]) == 0
    assert _rows(tmp / "part") == _rows(tmp / "full")


def test_resume_with_an_override_records_it(tmp):
    """A flag given with --resume applies from there on, and config.json says so (a second
    resume keeps it)."""
    cfg = dataclasses.replace(PRESETS["debug"](), out=tmp / "run")
    PPORunner(cfg, tmp / "run").train(callback=lambda runner: runner.iteration == 4)
    assert json.loads((tmp / "run" / "config.json").read_text())["ppo"]["lr"] == 3e-4
    assert main(["train", "ppo", "--resume", str(tmp / "run"), "--lr", "1e-4"]) == 0
    saved = json.loads((tmp / "run" / "config.json").read_text())
    assert saved["ppo"]["lr"] == 1e-4 and saved["resume"] is None
    assert read_metrics(tmp / "run" / "metrics.jsonl")[-1]["step"] == 2048


@pytest.mark.parametrize("schedule", ["constant", "kl"])
def test_resume_with_a_new_lr_uses_it(tmp, schedule):
    """--lr on resume takes effect for every schedule (the KL schedule restarts from it);
    without it, the KL schedule's adapted step size carries on."""
    flags = ["--lr-schedule", schedule, "--lr", "1e-3", "--save-interval", "1"]
    cfg = dataclasses.replace(PRESETS["debug"](), out=tmp / "run")
    cfg = dataclasses.replace(
        cfg, ppo=dataclasses.replace(cfg.ppo, lr_schedule=schedule, lr=1e-3), save_interval=1
    )
    PPORunner(cfg, tmp / "run").train(callback=lambda runner: runner.iteration == 4)
    adapted = read_metrics(tmp / "run" / "metrics.jsonl")[-1]["lr"]
    resumed = PPORunner(cfg, tmp / "run", resume=True)
    assert resumed.algo.lr == adapted
    resumed.close()
    assert main(["train", "ppo", "--resume", str(tmp / "run"), *flags[:2], "--lr", "2e-4"]) == 0
    rows = read_metrics(tmp / "run" / "metrics.jsonl")
    if schedule == "constant":
        assert rows[4]["lr"] == 2e-4
    else:  # restarted from 2e-4, then adapted once per epoch (2 epochs) at most
        assert any(abs(rows[4]["lr"] - 2e-4 * 1.5**k) < 1e-12 for k in range(-2, 3))


@pytest.mark.parametrize("anneal_steps, horizon", [(None, 4), (1024, 8), (256, 4)])
def test_linear_lr_anneals_over_the_run_or_lr_anneal_steps_if_longer(tmp, anneal_steps, horizon):
    """4 updates of 128 steps: the rate falls by lr / horizon per update, horizon in updates
    being max(total steps, --lr-anneal-steps) / 128."""
    flags = ["--total-steps", "512", "--lr", "1e-3", "--log-interval", "1"]
    if anneal_steps is not None:
        flags += ["--lr-anneal-steps", str(anneal_steps)]
    assert _train(tmp / "run", *flags) == 0
    lrs = [r["lr"] for r in read_metrics(tmp / "run" / "metrics.jsonl")]
    assert lrs == pytest.approx([1e-3 * (1 - i / horizon) for i in range(4)])


def test_sigkill_midway_then_resume_reaches_the_same_step(tmp):
    run = tmp / "killed"
    flags = ["train", "ppo", "--preset", "debug", "--total-steps", "40000", "--save-interval", "3"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "physiflow", *flags, "--out", str(run)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while time.time() < deadline:
        found = ckpt.list_checkpoints(run / "checkpoints")
        if found and int(found[-1].name) >= 6000:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = int(ckpt.latest_checkpoint(run / "checkpoints").name)
    assert killed_at < 40000, "the run finished before it could be killed"
    for p in ckpt.list_checkpoints(run / "checkpoints"):  # all complete and loadable
        ckpt.load_checkpoint(p)

    assert main(["train", "ppo", "--resume", str(run)]) == 0
    assert main([*flags, "--out", str(tmp / "straight")]) == 0
    resumed = json.loads((run / "summary.json").read_text())
    straight = json.loads((tmp / "straight" / "summary.json").read_text())
    assert resumed["final_step"] == straight["final_step"] == 40064
    assert _rows(run) == _rows(tmp / "straight")


def test_a_crash_while_writing_a_checkpoint_keeps_the_previous_one(tmp, monkeypatch):
    root = tmp / "checkpoints"
    state = {"w": torch.ones(3)}
    kwargs = dict(config={}, trainer=state, trainer_extra={}, meta={})
    ckpt.save_checkpoint(root, "100", model=state, **kwargs)

    def crash(*args, **kw):
        raise OSError("disk full")

    monkeypatch.setattr(ckpt, "_write_json", crash)
    with pytest.raises(OSError):
        ckpt.save_checkpoint(root, "200", model={"w": torch.zeros(3)}, **kwargs)
    assert [p.name for p in ckpt.list_checkpoints(root)] == ["100"]
    assert ckpt.latest_checkpoint(root).name == "100"
    assert not (root / "200").exists()
    assert torch.equal(ckpt.load_checkpoint(root / "100").model["w"], torch.ones(3))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_trains_briefly(tmp, name):
    out = tmp / name
    assert (
        main(
            [
                "train",
                "ppo",
                "--preset",
                name,
                "--total-steps",
                "600",
                "--out",
                str(out),
                "--no-progress",
                "--no-tensorboard",
            ]
        )
        == 0
    )
    assert ckpt.latest_checkpoint(out / "checkpoints") is not None


@pytest.mark.parametrize(
    "flags",
    [
        ["--lr-schedule", "kl", "--target-kl", "0.02"],
        ["--clip-value", "--entropy-coef", "0.01", "--lr-schedule", "constant"],
        ["--env", "Pendulum-v1", "--layout", "shared", "--hidden-sizes", "32"],
        ["--advantage-norm", "none", "--max-grad-norm", "None"],
    ],
)
def test_algorithm_options_train(tmp, flags):
    assert _train(tmp / "run", "--total-steps", "512", *flags) == 0
    row = read_metrics(tmp / "run" / "metrics.jsonl")[-1]
    assert row["step"] == 512 and row["loss/value"] == row["loss/value"]  # not NaN


def test_continuous_control_trains_and_evaluates(tmp, capsys):
    out = tmp / "pendulum"
    assert _train(out, "--env", "Pendulum-v1", "--normalize-obs", "--scale-rewards") == 0
    capsys.readouterr()
    assert main(["eval", str(out), "--episodes", "2"]) == 0
    assert json.loads(capsys.readouterr().out)["mean_length"] == 200


def test_eval_video_and_plot(tmp, capsys):
    assert _train(tmp / "run") == 0
    video = tmp / "ep.mp4"
    assert main(["eval", str(tmp / "run"), "--episodes", "1", "--video", str(video)]) == 0
    assert video.stat().st_size > 0
    png = tmp / "curve.png"
    assert main(["plot", str(tmp / "run"), "-o", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_seed_preset_is_the_texts_algorithm(tmp_path, monkeypatch):
    """What a run of the ``seed`` preset does, against the text's code: a shared Linear-128 +
    ReLU trunk, value targets that are the episode's normalised Monte-Carlo returns (each
    epoch's advantages are these minus V(s_t)), Adam at a constant lr 0.002, and no gradient
    clipping."""
    import numpy as np

    cfg = dataclasses.replace(PRESETS["seed"](), out=tmp_path / "seed", log_interval=1)
    cfg = dataclasses.replace(cfg, progress=False, tensorboard=False)
    runner = PPORunner(cfg, cfg.out)

    # ReLU: V(s) = c . max(0, W s + b) + d with the network's own weights, and every activation
    # module a ReLU (tanh would give a different V for any input with W s + b != 0).
    model = runner.model
    linears = [m for m in model.modules() if isinstance(m, torch.nn.Linear)]
    trunk = next(m for m in linears if m.in_features == 4)
    critic = next(m for m in linears if m.out_features == 1)
    assert trunk.out_features == 128 and critic.in_features == 128
    s = 3.0 * torch.randn(16, 4, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        hidden = (s @ trunk.weight.T + trunk.bias).clamp(min=0.0)
        assert (hidden == 0).any() and (hidden > 0).any()
        by_hand = hidden @ critic.weight[0] + critic.bias[0]
        torch.testing.assert_close(model.value({"policy": s}), by_hand)
    activations = {
        type(m) for m in model.modules() if type(m).__module__ == "torch.nn.modules.activation"
    }
    assert activations == {torch.nn.ReLU}

    # One episode per update, reward 1 per step: G_t = sum_{k < L - t} 0.99^k
    # = (1 - 0.99^(L - t)) / (1 - 0.99), no bootstrap, then (G - mean) / (sample std + 1e-7).
    runner._rollout()
    st = runner.storage
    n = st.size
    assert bool(st.terminated[n - 1, 0]) or n == 300
    g = (1.0 - 0.99 ** np.arange(n, 0, -1)) / (1.0 - 0.99)
    expected = (g - g.mean()) / (g.std(ddof=1) + 1e-7)
    np.testing.assert_allclose(st.returns[:n, 0].numpy(), expected, rtol=0, atol=1e-5)
    st.clear()

    # No gradient clipping: count calls to any clip function the update could reach. The spy
    # is first shown to see the clipping of a run that has it.
    calls = []

    def spy(params, max_norm, *args, **kwargs):
        calls.append(max_norm)
        return torch.zeros(())

    for name, module in list(sys.modules.items()):
        if name.startswith("physiflow"):
            for attr in ("clip_grad_norm", "clip_grad_norm_"):
                if hasattr(module, attr):
                    monkeypatch.setattr(module, attr, spy)
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", spy)
    clipped = dataclasses.replace(cfg, out=tmp_path / "clipped")
    clipped = dataclasses.replace(clipped, ppo=dataclasses.replace(cfg.ppo, max_grad_norm=0.5))
    PPORunner(clipped, clipped.out).train(callback=lambda r: r.iteration == 1)
    assert calls and calls[0] == 0.5
    calls.clear()

    # Five updates (4 full-batch epochs each) at lr 0.002 throughout: a linear schedule over
    # this run's 1,000 planned updates would already log 0.002 * (1 - 4/1000) = 0.001992.
    runner.train(callback=lambda r: r.iteration == 5)
    assert calls == []
    rows = read_metrics(cfg.out / "metrics.jsonl")
    assert [r["lr"] for r in rows] == [0.002] * 5
    opt = runner.algo.optimizer
    lrs = [g["lr"] for g in opt.param_groups] if hasattr(opt, "param_groups") else [opt.lr]
    assert lrs and all(lr == 0.002 for lr in lrs)


def test_two_ranks_with_torchrun_keep_identical_weights(tmp):
    out = tmp / "ddp"
    args = ["train", "ppo", "--preset", "debug", "--normalize-obs", "--out", str(out)]
    summaries = torchrun_two_ranks(*args, timeout=240)
    assert summaries[0]["final_step"] == 2048  # steps of both ranks together
    assert ckpt.latest_checkpoint(out / "checkpoints").name == "2048"


@pytest.mark.parametrize(
    ("env", "flags"),
    [
        ("Pendulum-v1", ()),
        ("Pendulum-v1", ("--action-bounds", "clip", "--init-std", "1")),
        ("Pendulum-v1", ("--action-bounds", "tanh")),
        ("CartPole-v1", ()),
    ],
)
def test_onnx_export_matches_torch(tmp, env, flags, capsys):
    import numpy as np
    import onnxruntime as ort

    from physiflow.utils.loaders import load_policy

    assert _train(tmp / "run", "--env", env, "--normalize-obs", "--total-steps", "512", *flags) == 0
    onnx_path = tmp / "policy.onnx"
    assert main(["export", "onnx", str(tmp / "run"), "-o", str(onnx_path)]) == 0
    model = load_policy(tmp / "run").model
    obs = (
        np.random.default_rng(0).normal(size=(7, model.spec.in_dim(("policy",)))).astype(np.float32)
    )
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    (got,) = session.run(None, {"obs": obs})
    expected = model.policy({"policy": torch.from_numpy(obs)}).detach().numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_a_run_directory_takes_one_writer_at_a_time(tmp_path):
    """A second runner on a directory in use (a --resume while the first still trains) is
    refused before it touches metrics or checkpoints."""
    import dataclasses

    from physiflow.errors import UserError
    from physiflow.rl.config import preset
    from physiflow.rl.runner import PPORunner

    cfg = dataclasses.replace(preset("debug", "CartPole-v1"), out=tmp_path, total_steps=64)
    first = PPORunner(cfg, tmp_path)
    with pytest.raises(UserError, match="being written by another process"):
        PPORunner(cfg, tmp_path, resume=True)
    with pytest.raises(UserError, match="already holds a run; pass --resume"):
        PPORunner(cfg, tmp_path)
    first.train()  # releases the directory when done
    PPORunner(cfg, tmp_path, resume=True).close()


@pytest.mark.parametrize("mode", ["rollout", "minibatch"])
def test_advantage_normalisation_per_rollout_or_per_minibatch(tmp_path, mode):
    """``rollout`` normalises the stored advantages once; ``minibatch`` leaves them raw in the
    storage (each minibatch is normalised inside the update instead)."""
    import dataclasses

    from physiflow.rl.config import preset

    base = preset("debug", "CartPole-v1")
    cfg = dataclasses.replace(
        base, out=tmp_path, ppo=dataclasses.replace(base.ppo, advantage_norm=mode)
    )
    runner = PPORunner(cfg, tmp_path)
    runner._rollout()
    adv = runner.storage.advantages
    normalised = abs(float(adv.mean())) < 1e-4 and abs(float(adv.std()) - 1.0) < 1e-2
    assert normalised == (mode == "rollout")
    runner.algo.update()  # and the update runs in both modes
    runner.close()


@pytest.mark.parametrize("mode", ["rollout", "step"])
def test_observation_statistics_per_rollout_or_per_step(tmp_path, mode):
    """``step`` folds each step's observations into the statistics at once, ``rollout`` only
    after the update; either way the stored (normalised) observations reproduce the rollout's
    log-probabilities exactly, so PPO's ratio starts at 1."""
    import dataclasses

    import torch

    from physiflow.rl.config import preset

    base = preset("debug", "CartPole-v1")
    ppo = dataclasses.replace(base.ppo, normalize_obs=True, obs_norm_update=mode)
    cfg = dataclasses.replace(base, out=tmp_path, ppo=ppo)
    runner = PPORunner(cfg, tmp_path)
    runner._rollout()
    norm = runner.model.obs_norm["policy"]
    committed = float(norm.count)
    assert committed == (ppo.num_steps * ppo.num_envs if mode == "step" else 0.0)
    s = runner.storage
    with torch.no_grad():
        log_prob, _, _ = runner.model.evaluate(
            {g: x.flatten(0, 1) for g, x in s.obs.items()}, s.actions.flatten(0, 1)
        )
    torch.testing.assert_close(log_prob, s.log_probs.flatten(), rtol=0, atol=1e-6)
    runner.close()


def test_per_step_statistics_need_fixed_length_rollouts():
    from physiflow.errors import UserError
    from physiflow.rl.config import PPOConfig

    with pytest.raises(UserError, match="--obs-norm-update step needs --rollout steps"):
        PPOConfig(num_envs=1, rollout="episode", obs_norm_update="step")


def test_symmetry_loss_trains_on_g1_balance(tmp_path):
    """The mirror loss runs through the runner on a task that declares a mirror, and is logged."""
    import dataclasses

    from physiflow.rl.config import preset
    from physiflow.utils.logging import read_metrics

    base = preset("g1-balance")
    ppo = dataclasses.replace(
        base.ppo, num_envs=4, num_steps=16, minibatch_size=32, epochs=1, symmetry_coef=1.0
    )
    cfg = dataclasses.replace(
        base, out=tmp_path, total_steps=64, progress=False, tensorboard=False, ppo=ppo
    )
    PPORunner(cfg, tmp_path).train()
    row = read_metrics(tmp_path / "metrics.jsonl")[-1]
    assert row["loss/symmetry"] > 0.0


def test_resume_on_g1_wholebody_keeps_the_level_and_counts_fresh_episodes(tmp_path):
    """The env saves only its curriculum's level, so a resumed run starts fresh episodes: its
    observation is the new episodes' and their tallies start at 0 (restoring the saved ones
    counted episodes of over 20 s)."""
    from physiflow.rl.config import preset

    base = preset("g1-wholebody")
    ppo = dataclasses.replace(base.ppo, num_envs=2, num_steps=8, minibatch_size=16, epochs=1)
    cfg = dataclasses.replace(
        base,
        out=tmp_path,
        total_steps=64,
        save_interval=1,
        progress=False,
        tensorboard=False,
        ppo=ppo,
    )
    first = PPORunner(cfg, tmp_path)
    first.env.level = 0.45
    first.train(callback=lambda runner: runner.iteration == 2)
    assert first.ep_length.max() == 16  # no 20 s episode has ended
    first.close()
    resumed = PPORunner(cfg, tmp_path, resume=True)
    assert resumed.env.level == pytest.approx(0.45)
    assert resumed.ep_length.tolist() == [0, 0] and resumed.ep_return.tolist() == [0.0, 0.0]
    assert resumed.env.elapsed.tolist() == [0, 0]
    resumed.close()


def test_task_options_are_recorded_in_the_run_config(tmp_path):
    from physiflow.rl.config import from_dict, to_dict

    cfg = dataclasses.replace(PRESETS["debug"](), env_option=("push.force_n=30,120",))
    back = from_dict(json.loads(json.dumps(to_dict(cfg))))
    assert back == cfg and back.env_option == ("push.force_n=30,120",)
    old = to_dict(cfg)
    del old["env_option"]  # a config.json written before task options existed
    assert from_dict(old).env_option == ()
    g1 = dataclasses.replace(PRESETS["g1-stand"](), env_option=("push.force_n=40,50",))
    g1 = dataclasses.replace(g1, ppo=dataclasses.replace(g1.ppo, num_envs=2, minibatch_size=64))
    runner = PPORunner(g1, tmp_path / "run")  # the env the runner trains on has them
    assert runner.env.cfg.push.force_n == (40.0, 50.0)
    runner.env.close()
