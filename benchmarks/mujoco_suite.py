"""Gymnasium's MuJoCo suite: physiflow's default PPO against Stable-Baselines3's PPO.

Learners, each with one torch thread, run one after the other in this process, which is
pinned to one CPU core (``--core``), seed by seed, so that their wall times compare:

- ``physiflow``: ``physiflow train ppo --env TASK`` with nothing else, i.e. the preset
  ``auto`` chooses for the task (``continuous`` for these five);
- ``sb3``: SB3's PPO with its defaults, wrapped in ``VecNormalize`` (observation and reward
  normalisation, its defaults);
- ``sb3-zoo`` (with ``--zoo``): SB3 with rl-baselines3-zoo's tuned settings for the task's v4
  version, where the zoo has them (Hopper, Walker2d, HalfCheetah, Humanoid; its Ant entry is
  SB3's defaults plus ``VecNormalize``, i.e. ``sb3``).

Every 100k steps and at the end, the policy plays 10 deterministic episodes (seeds 10,000 +
seed on; SB3 with its ``VecNormalize`` statistics frozen); the clock is paused while it does,
so wall times are training alone. Each finished run is kept as one file under
``results/mujoco_suite/runs/`` as it ends; an interrupted benchmark continues from them, and
an unfinished run from its state at its last evaluation (kept under ``runs/mujoco_suite/``).
Several processes, each pinned to its own core, can share the work: each claims a task and
seed at a time. The table, the curves and the
aggregate (scores normalised per task to 0 for a uniformly random policy and 1 for SB3's
median at the end, the interquartile mean over all runs with 95 % stratified-bootstrap
intervals, as in Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice") are
written when every run has finished, or on ``--report`` from what has.

    pip install -e '.[bench]' && python benchmarks/mujoco_suite.py [--seeds 3] [--zoo]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import pickle
import random
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from physiflow.rl.config import TrainConfig, choose_preset, preset, to_dict
from physiflow.rl.evaluate import evaluate_policy
from physiflow.rl.runner import PPORunner
from physiflow.utils.logging import read_metrics

TASKS = ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5", "Humanoid-v5")
STEPS = 1_000_000
EVAL_EPISODES = 10
EVAL_EVERY = 100_000
HERE = Path(__file__).parent
RESULT = HERE / "results" / "mujoco_suite.json"
RUNS = HERE / "results" / "mujoco_suite" / "runs"
DOCS = HERE.parent / "docs"
SNAPSHOTS = HERE.parent / "runs" / "mujoco_suite"  # unfinished runs' states (not tracked)

# rl-baselines3-zoo, hyperparams/ppo.yml (commit 22e3ff2), the v4 entries; all with
# normalize: true (VecNormalize with gamma = the algorithm's gamma) and n_envs 1.
_ZOO_NET = {"log_std_init": -2, "ortho_init": False, "activation_fn": "relu", "net_arch": 256}
ZOO = {
    "Hopper-v5": dict(
        batch_size=32, n_steps=512, gamma=0.999, learning_rate=9.80828e-05,
        ent_coef=0.00229519, clip_range=0.2, n_epochs=5, gae_lambda=0.99,
        max_grad_norm=0.7, vf_coef=0.835671, policy=_ZOO_NET,
    ),
    "Walker2d-v5": dict(
        batch_size=32, n_steps=512, gamma=0.99, learning_rate=5.05041e-05,
        ent_coef=0.000585045, clip_range=0.1, n_epochs=20, gae_lambda=0.95,
        max_grad_norm=1, vf_coef=0.871923, policy=None,
    ),
    "HalfCheetah-v5": dict(
        batch_size=64, n_steps=512, gamma=0.98, learning_rate=2.0633e-05,
        ent_coef=0.000401762, clip_range=0.1, n_epochs=20, gae_lambda=0.92,
        max_grad_norm=0.8, vf_coef=0.58096, policy=_ZOO_NET,
    ),
    "Humanoid-v5": dict(
        batch_size=256, n_steps=512, gamma=0.95, learning_rate=3.56987e-05,
        ent_coef=0.00238306, clip_range=0.3, n_epochs=5, gae_lambda=0.9,
        max_grad_norm=2, vf_coef=0.431892, policy=_ZOO_NET,
    ),
}  # fmt: skip


class Clock:
    """Wall clock and this process's CPU time, with the evaluation time taken out. On a core
    of its own the two agree; the CPU time also holds when something else shares the core.
    A resumed run's clock starts at the times its snapshot had (``wall``, ``cpu``)."""

    def __init__(self, wall: float = 0.0, cpu: float = 0.0) -> None:
        self.start = (time.perf_counter(), time.process_time())
        self.before = (wall, cpu)
        self.paused = [0.0, 0.0]

    @contextlib.contextmanager
    def pause(self):
        t = (time.perf_counter(), time.process_time())
        try:
            yield
        finally:
            self.paused[0] += time.perf_counter() - t[0]
            self.paused[1] += time.process_time() - t[1]

    def elapsed(self) -> float:
        return self.before[0] + time.perf_counter() - self.start[0] - self.paused[0]

    def cpu(self) -> float:
        return self.before[1] + time.process_time() - self.start[1] - self.paused[1]


# -- learners -------------------------------------------------------------------------------
#
# A learner given a ``snapshot`` directory saves its state there at every evaluation (every
# 100k steps): the model and optimiser, the normalisers, the random streams, the evaluations
# and curve so far and the clock. Run again, it continues from there, so a process stopped
# mid-run loses at most 100k steps; a run that did records the steps it resumed at
# (``resumed_at``). The episodes under way at the snapshot are not continued: the resumed run
# starts fresh ones. A snapshot that does not load, or was made with other settings or
# package versions, is discarded and the run starts over.


class Snapshot:
    """A run's snapshot directory: ``state.json`` (what the run was made with, its step,
    evaluations, curve and clock, and the learner's files for that step) beside those files."""

    def __init__(self, path: Path | None, key: dict):
        self.path, self.key = path, json.loads(json.dumps(key, default=str))
        self.state: dict = {}
        if path is None:
            return
        try:
            state = json.loads((path / "state.json").read_text())
        except (OSError, json.JSONDecodeError):
            state = {}
        if state.get("key") == self.key:
            self.state = state
        else:
            self.reset()

    def reset(self) -> None:
        """Start over: an empty directory."""
        self.state = {}
        if self.path is not None:
            shutil.rmtree(self.path, ignore_errors=True)
            self.path.mkdir(parents=True)

    @property
    def resumed(self) -> bool:
        return bool(self.state)

    def clock(self) -> Clock:
        return Clock(self.state.get("wall_s", 0.0), self.state.get("cpu_s", 0.0))

    def write(self, times: tuple, step: int, evals: list, curve=(), files=()) -> None:
        """Record the run at ``step``: ``times``, its clock's (wall, cpu) there, and ``files``,
        the learner's files for that step (written before; the older ones are removed)."""
        if self.path is None:
            return
        self.state = {
            "key": self.key,
            "step": step,
            "wall_s": times[0],
            "cpu_s": times[1],
            "evals": [list(e) for e in evals],
            "curve": [list(c) for c in curve],
            "files": list(files),
            "resumed_at": self.state.get("resumed_at", []),
        }
        _write_atomic(self.path / "state.json", json.dumps(self.state))
        for old in self.path.iterdir():
            if old.is_file() and old.name != "state.json" and old.name not in files:
                old.unlink()

    def resuming(self) -> list[int]:
        """The steps this run has resumed at, this one included."""
        if not self.resumed:
            return []
        self.state["resumed_at"] = [*self.state.get("resumed_at", []), self.state["step"]]
        return self.state["resumed_at"]


def run_physiflow(
    task: str, seed: int, steps: int, ppo: dict | None = None, snapshot: Path | None = None
) -> dict:
    """physiflow's default for the task; ``ppo`` replaces fields of its PPO config (for
    ``benchmarks/ppo_variants.py``)."""
    name, reason = choose_preset("auto", task)
    base = preset(name, task)
    cfg = dataclasses.replace(
        base,
        ppo=dataclasses.replace(base.ppo, **(ppo or {})),
        seed=seed,
        total_steps=steps,
        progress=False,
        tensorboard=False,
        save_interval=10**9,  # checkpoints at the evaluations (and the end) only
        out=Path(tempfile.mkdtemp()) if snapshot is None else snapshot / "run",
    )
    key = {"steps": steps, "seed": seed, "config": to_dict(cfg)}
    snap = Snapshot(snapshot, {**key, "versions": _versions()} if snapshot else key)
    runner = None
    if snap.resumed:  # the run's checkpoint must be the snapshot's step
        try:
            runner = PPORunner(cfg, cfg.out, resume=True)
            if runner.global_step != snap.state["step"]:
                raise ValueError(f"checkpoint at {runner.global_step}, not {snap.state['step']}")
        except Exception as e:  # any failure to continue means starting over
            print(f"discarding the snapshot {snapshot} ({e})", flush=True)
            if runner is not None:
                runner.close()
            runner = None
            snap.reset()
    if runner is None:
        runner = PPORunner(cfg, cfg.out)
    resumed_at = snap.resuming()
    evals: list[tuple[int, float]] = [tuple(e) for e in snap.state.get("evals", [])]
    clock = snap.clock()

    def every(runner: PPORunner) -> bool:
        if runner.global_step // EVAL_EVERY > len(evals) and runner.global_step < steps:
            times = (clock.elapsed(), clock.cpu())
            with clock.pause():
                evals.append((runner.global_step, _eval_physiflow(runner.model, task, seed)))
                if snapshot is not None:
                    runner.save(times[0])
                    snap.write(times, runner.global_step, evals)
        return False

    try:
        runner.train(callback=every)  # (ends with a checkpoint at the last step)
        wall, cpu = clock.elapsed(), clock.cpu()
        snap.write((wall, cpu), runner.global_step, evals)
        final = _eval_physiflow(runner.model, task, seed)
    finally:
        runner.close()
    curve = [
        (r["step"], round(r["episode_return_100"], 1))
        for r in read_metrics(cfg.out / "metrics.jsonl")
        if r.get("episode_return_100") is not None
    ]
    out = {
        "seed": seed,
        "preset": name,
        "why": reason,
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "eval_return": final,
        "evals": [*evals, (runner.global_step, final)],
        "curve": curve[:: max(1, len(curve) // 200)],
    }
    return {**out, "resumed_at": resumed_at} if resumed_at else out


def _eval_physiflow(model, task: str, seed: int) -> float:
    result = evaluate_policy(model, task, episodes=EVAL_EPISODES, seed=10_000 + seed)
    return round(float(result["mean_return"]), 1)


def run_sb3(
    task: str, seed: int, steps: int, zoo: bool = False, snapshot: Path | None = None
) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate
    from stable_baselines3.common.vec_env import VecNormalize

    kwargs: dict = {}
    if zoo:
        z = dict(ZOO[task])
        net = z.pop("policy")
        kwargs = z
        if net is not None:
            kwargs["policy_kwargs"] = {
                "log_std_init": net["log_std_init"],
                "ortho_init": net["ortho_init"],
                "activation_fn": torch.nn.ReLU,
                "net_arch": {"pi": [net["net_arch"]] * 2, "vf": [net["net_arch"]] * 2},
            }
    key = {"steps": steps, "seed": seed, "zoo": zoo, "kwargs": kwargs, "versions": _versions()}
    snap = Snapshot(snapshot, key)
    model = None
    if snap.resumed:
        step = snap.state["step"]
        try:
            venv = make_vec_env(task, n_envs=1, seed=seed)
            env = VecNormalize.load(str(snapshot / f"vecnormalize-{step}.pkl"), venv)
            model = PPO.load(snapshot / f"model-{step}.zip", env=env, device="cpu")
            if model.num_timesteps != step:
                raise ValueError(f"model at {model.num_timesteps} steps, not {step}")
            # PPO.load re-seeds every stream from the run's seed: carry on from the saved ones
            rng = pickle.loads((snapshot / f"rng-{step}.pkl").read_bytes())
            torch.set_rng_state(rng["torch"])
            np.random.set_state(rng["numpy"])  # noqa: NPY002 - the stream SB3 draws from
            random.setstate(rng["random"])
        except Exception as e:  # any failure to continue means starting over
            print(f"discarding the snapshot {snapshot} ({e})", flush=True)
            model = None
            snap.reset()
    if model is None:
        env = VecNormalize(make_vec_env(task, n_envs=1, seed=seed), gamma=kwargs.get("gamma", 0.99))
        model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **kwargs)
    resumed_at = snap.resuming()
    clock = snap.clock()

    def evaluate() -> float:
        eval_env = VecNormalize(
            make_vec_env(task, n_envs=1, seed=10_000 + seed), training=False, norm_reward=False
        )
        eval_env.obs_rms = env.obs_rms
        mean, _ = sb3_evaluate(model, eval_env, n_eval_episodes=EVAL_EPISODES, deterministic=True)
        eval_env.close()
        return round(float(mean), 1)

    curve: list[tuple[int, float]] = [tuple(c) for c in snap.state.get("curve", [])]
    evals: list[tuple[int, float]] = [tuple(e) for e in snap.state.get("evals", [])]

    class Progress(BaseCallback):
        due = False

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            # After the update on the rollout the evaluation saw: the model has learned from
            # every step it has counted, and nothing collected is lost.
            if self.due and snapshot is not None:
                times, n = (clock.elapsed(), clock.cpu()), int(self.num_timesteps)
                with clock.pause():
                    files = (f"model-{n}.zip", f"vecnormalize-{n}.pkl", f"rng-{n}.pkl")
                    self.model.save(snapshot / files[0])
                    env.save(str(snapshot / files[1]))
                    rng = {
                        "torch": torch.get_rng_state(),
                        "numpy": np.random.get_state(),  # noqa: NPY002
                        "random": random.getstate(),
                    }
                    (snapshot / files[2]).write_bytes(pickle.dumps(rng))
                    snap.write(times, n, evals, curve, files)
            self.due = False

        def _on_rollout_end(self) -> None:
            n = int(self.num_timesteps)
            if len(self.model.ep_info_buffer):
                mean = float(np.mean([e["r"] for e in self.model.ep_info_buffer]))
                curve.append((n, round(mean, 1)))
            if n // EVAL_EVERY > len(evals) and n < steps:
                with clock.pause():
                    evals.append((n, evaluate()))
                self.due = True

    model.learn(
        steps - int(model.num_timesteps), callback=Progress(), reset_num_timesteps=not snap.resumed
    )
    wall, cpu = clock.elapsed(), clock.cpu()
    final = evaluate()
    out = {
        "seed": seed,
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "eval_return": final,
        "evals": [*evals, (int(model.num_timesteps), final)],
        "curve": curve[:: max(1, len(curve) // 200)],
    }
    return {**out, "resumed_at": resumed_at} if resumed_at else out


def random_score(task: str, seed: int = 10_000) -> float:
    """Mean return of 10 episodes of uniformly random actions (the 0 of the normalised score)."""
    import gymnasium as gym

    env = gym.make(task)
    env.action_space.seed(seed)
    total = 0.0
    for i in range(EVAL_EPISODES):
        env.reset(seed=seed + i)
        done = False
        while not done:
            _, r, term, trunc, _ = env.step(env.action_space.sample())
            total += float(r)
            done = term or trunc
    env.close()
    return round(total / EVAL_EPISODES, 1)


LEARNERS = {
    "physiflow": run_physiflow,
    "sb3": run_sb3,
    "sb3-zoo": lambda task, seed, steps, **kw: run_sb3(task, seed, steps, zoo=True, **kw),
}


# -- statistics -----------------------------------------------------------------------------


def iqm(x: np.ndarray) -> float:
    """The interquartile mean: the mean of the middle 50 % of the scores."""
    x = np.sort(np.asarray(x, dtype=float).ravel())
    n = len(x)
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(x[lo:hi].mean()) if hi > lo else float(x.mean())


def stratified_bootstrap(scores: dict[str, list[float]], reps: int = 2000, seed: int = 0):
    """(IQM, 2.5 %, 97.5 %) over all runs, resampling runs with replacement within each task."""
    rng = np.random.default_rng(seed)
    tasks = [np.asarray(v, dtype=float) for v in scores.values() if len(v)]
    point = iqm(np.concatenate(tasks))
    boot = [
        iqm(np.concatenate([t[rng.integers(0, len(t), len(t))] for t in tasks]))
        for _ in range(reps)
    ]
    return point, float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def summarize(runs: dict, randoms: dict[str, float]) -> dict:
    table, normalised = {}, {}
    for task, by_learner in runs.items():
        # Seeds that both physiflow and SB3 finished: wall times compare within a seed.
        seeds = [{r["seed"] for r in by_learner.get(n, [])} for n in ("physiflow", "sb3")]
        paired = seeds[0] & seeds[1]
        by_learner = {n: [r for r in rs if r["seed"] in paired] for n, rs in by_learner.items()}
        sb3 = [r["eval_return"] for r in by_learner.get("sb3", [])]
        if not sb3:
            continue
        ref, zero = statistics.median(sb3), randoms[task]
        row = {}
        for learner, rs in by_learner.items():
            if not rs:
                continue
            returns = [r["eval_return"] for r in rs]
            row[learner] = {
                "seeds": [r["seed"] for r in rs],
                "eval_returns": returns,
                "median_return": statistics.median(returns),
                "median_wall_s": statistics.median(r["wall_s"] for r in rs),
            }
            if all("cpu_s" in r for r in rs):  # runs from before 2026-12-25 lack it
                row[learner]["median_cpu_s"] = statistics.median(r["cpu_s"] for r in rs)
            normalised.setdefault(learner, {})[task] = [(x - zero) / (ref - zero) for x in returns]
        if "physiflow" in row:
            row["wall_ratio"] = round(
                row["physiflow"]["median_wall_s"] / row["sb3"]["median_wall_s"], 3
            )
            if "median_cpu_s" in row["physiflow"] and "median_cpu_s" in row["sb3"]:
                row["cpu_ratio"] = round(
                    row["physiflow"]["median_cpu_s"] / row["sb3"]["median_cpu_s"], 3
                )
            row["physiflow_at_least_sb3"] = (
                row["physiflow"]["median_return"] >= row["sb3"]["median_return"]
            )
        table[task] = row
    aggregate = {}
    for learner, by_task in normalised.items():
        point, lo, hi = stratified_bootstrap(by_task)
        aggregate[learner] = {"iqm": round(point, 3), "ci95": [round(lo, 3), round(hi, 3)]}
    return {"table": table, "aggregate_iqm": aggregate}


# -- plots ----------------------------------------------------------------------------------

COLORS = {"physiflow": "tab:blue", "sb3": "tab:orange", "sb3-zoo": "tab:green"}


def plot(runs: dict, summary: dict, curves_png: Path, aggregate_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in TASKS if t in runs]
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.2 * len(tasks), 3.0), dpi=120)
    for ax, task in zip(np.atleast_1d(axes), tasks, strict=True):
        for learner, rs in runs[task].items():
            if not rs:
                continue
            steps = [s for s, _ in rs[0]["evals"]]
            ys = np.array([[v for _, v in r["evals"]][: len(steps)] for r in rs])
            med = np.median(ys, axis=0)
            ax.plot(steps, med, color=COLORS[learner], lw=1.5, label=f"{learner} ({len(rs)})")
            ax.fill_between(steps, ys.min(0), ys.max(0), color=COLORS[learner], alpha=0.15)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("steps", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("evaluation return (median, min-max)", fontsize=8)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    curves_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(curves_png)
    plt.close(fig)

    agg = summary["aggregate_iqm"]
    fig, ax = plt.subplots(figsize=(4.5, 2.2), dpi=120)
    names = list(agg)
    for i, name in enumerate(names):
        point, (lo, hi) = agg[name]["iqm"], agg[name]["ci95"]
        ax.errorbar(point, i, xerr=[[point - lo], [hi - point]], fmt="o", color=COLORS[name])
    ax.set_yticks(range(len(names)), names)
    ax.axvline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("IQM of normalised score (1 = SB3's median), 95 % CI")
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    fig.savefig(aggregate_png)
    plt.close(fig)


# -- driver ---------------------------------------------------------------------------------


def _versions() -> dict[str, str]:
    """What a run's numbers depend on besides the code: the same seed lands elsewhere under
    another MuJoCo (docs/results/ppo.md, the must-show command)."""
    from importlib.metadata import PackageNotFoundError, version

    import gymnasium
    import mujoco

    try:
        sb3 = version("stable-baselines3")
    except PackageNotFoundError:  # (physiflow's runs alone: ppo_variants, the tests)
        sb3 = None
    return {
        "stable_baselines3": sb3,
        "mujoco": mujoco.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": np.__version__,
        "torch": torch.__version__,
        "python": sys.version.split()[0],
    }


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _run_file(task: str, learner: str, seed: int, steps: int) -> Path:
    """One finished run's file; runs of another length than the suite's 1M steps (``--steps``)
    have their own, so that a short run never replaces a full one."""
    length = "" if steps == STEPS else f".{steps}steps"
    return RUNS / f"{task}.{learner}.seed{seed}{length}.json"


def _key(task: str, learner: str, steps: int, presets: dict) -> dict:
    """What a run must have been made with to count: the step count, and for physiflow its
    preset for that task (a change to one task's preset reruns physiflow on that task only;
    SB3's runs stand)."""
    key: dict = {"steps": steps}
    if learner == "physiflow":
        key["physiflow_preset"] = _effective(presets[task], steps)
    return json.loads(json.dumps(key))


def _with_defaults(p: dict, defaults: dict) -> dict:
    """``p`` with the fields it lacks taken from ``defaults``: a file written before a config
    field existed ran as that field's default does (a new field's default keeps the old
    behaviour)."""
    out = dict(p)
    for k, v in defaults.items():
        if k not in out:
            out[k] = v
        elif isinstance(v, dict) and isinstance(out[k], dict):
            out[k] = _with_defaults(out[k], v)
    return out


def _effective(p: dict | None, steps: int) -> dict | None:
    """A preset as a run of ``steps`` steps sees it: the fields of later versions at their
    defaults, and an lr annealing horizon no longer than the run anneals over the run, as no
    horizon does (files from before the field lack it)."""
    if p is None:
        return None
    p = _with_defaults(json.loads(json.dumps(p)), to_dict(TrainConfig()))
    if (p.get("ppo", {}).get("lr_anneal_steps") or 0) <= steps:
        p.get("ppo", {}).pop("lr_anneal_steps", None)
    return p


def _matches(d: dict, key: dict) -> bool:
    if "physiflow_preset" in key:
        if "physiflow_preset" not in d:  # older files: every task's
            d = {**d, "physiflow_preset": d.get("physiflow_presets", {}).get(d.get("task"))}
        d = {**d, "physiflow_preset": _effective(d["physiflow_preset"], key["steps"])}
    return all(d.get(k) == v for k, v in key.items())


def _finished(task: str, learner: str, seed: int, key: dict) -> bool:
    try:
        d = json.loads(_run_file(task, learner, seed, key["steps"]).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return _matches(d, key)


def _claim_file(task: str, seed: int, steps: int) -> Path:
    length = "" if steps == STEPS else f".{steps}steps"
    return RUNS / f"{task}.seed{seed}{length}.running"


def _claim(task: str, seed: int, steps: int) -> bool:
    """Take a task and seed for this process, unless another live process has it (a
    ``.running`` file holding its pid; a dead process's claim is taken over)."""
    RUNS.mkdir(parents=True, exist_ok=True)
    claim = _claim_file(task, seed, steps)
    for _ in range(2):
        try:
            fd = os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(claim.read_text() or 0)
                os.kill(pid, 0)
                return False  # alive
            except (ProcessLookupError, ValueError, FileNotFoundError):
                claim.unlink(missing_ok=True)  # its process died: take it over
                continue
            except PermissionError:
                return False
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return True
    return False


def _release(task: str, seed: int, steps: int) -> None:
    _claim_file(task, seed, steps).unlink(missing_ok=True)


def _load_runs(steps: int, presets: dict) -> tuple[dict, dict]:
    """The finished runs made with this step count (and physiflow's with its present preset),
    and the random-policy scores."""
    runs: dict = {}
    randoms: dict = {}
    skipped = 0
    for path in sorted(RUNS.glob("*.json")):
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            print(f"ignoring {path} ({e})", flush=True)
            continue
        if d.get("task") not in presets or not _matches(
            d, _key(d["task"], d.get("learner"), steps, presets)
        ):
            skipped += 1
            continue
        runs.setdefault(d["task"], {}).setdefault(d["learner"], []).append(d["run"])
        randoms[d["task"]] = d["random"]
    if skipped:
        print(f"ignoring {skipped} runs of another step count or physiflow preset", flush=True)
    for by_learner in runs.values():
        for rs in by_learner.values():
            rs.sort(key=lambda r: r["seed"])
    return runs, randoms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--zoo", action="store_true", help="also run SB3 with rl-zoo's settings")
    parser.add_argument("--core", type=int, default=0, help="the CPU core to pin this process to")
    parser.add_argument("--report", action="store_true", help="summarise the finished runs only")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.core})
    torch.set_num_threads(1)
    learners = ["physiflow", "sb3"] + (["sb3-zoo"] if args.zoo else [])
    presets = {t: to_dict(preset(choose_preset("auto", t)[0], t)) for t in TASKS}
    runs, randoms = _load_runs(args.steps, presets)
    for task in args.tasks:
        runs.setdefault(task, {})
        if task not in randoms:
            randoms[task] = random_score(task)
    if not args.report:
        # Seed-major: an interrupted benchmark has every task at the same number of seeds.
        # A process claims a task and seed and runs every learner on it, one after the other.
        for seed in range(args.seeds):
            for task in args.tasks:
                todo = [
                    n
                    for n in learners
                    if not (n == "sb3-zoo" and task not in ZOO)
                    and not _finished(task, n, seed, _key(task, n, args.steps, presets))
                ]
                if not todo or not _claim(task, seed, args.steps):
                    continue
                try:
                    for learner in todo:
                        snapshot = SNAPSHOTS / _run_file(task, learner, seed, args.steps).stem
                        r = LEARNERS[learner](task, seed, args.steps, snapshot=snapshot)
                        key = _key(task, learner, args.steps, presets)
                        record = {**key, "task": task, "learner": learner}
                        record["random"] = randoms[task]
                        record["versions"] = _versions()
                        path = _run_file(task, learner, seed, args.steps)
                        _write_atomic(path, json.dumps({**record, "run": r}))
                        shutil.rmtree(snapshot, ignore_errors=True)  # kept until the file is
                        brief = {k: v for k, v in r.items() if k not in ("curve", "evals")}
                        print(task, learner, json.dumps(brief), flush=True)
                finally:
                    _release(task, seed, args.steps)
    if not args.report:  # this process's runs and what other processes finished meanwhile
        runs, found = _load_runs(args.steps, presets)
        randoms = {**randoms, **found}
    runs = {t: runs[t] for t in TASKS if t in runs}
    summary = summarize(runs, randoms)
    complete = all(
        len(runs.get(t, {}).get(n, [])) >= args.seeds
        for t in TASKS
        for n in learners
        if not (n == "sb3-zoo" and t not in ZOO)
    )
    out = {
        "steps": args.steps,
        "complete": complete,
        **summary,
        "random": randoms,
        "runs": runs,
        **_versions(),
    }
    # A shorter suite (--steps) has its own result file and plots, beside the 1M-step ones.
    length = "" if args.steps == STEPS else f"_{args.steps}steps"
    target = RESULT.with_name(f"mujoco_suite{length}{'' if complete else '.report'}.json")
    _write_atomic(target, json.dumps(out, indent=1))
    plot(runs, summary, DOCS / f"mujoco_suite{length}.png", DOCS / f"mujoco_suite{length}_iqm.png")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
