"""Imitation on g1-stand from the shipped PPO expert (``checkpoints/g1-stand``).

Three experiments, each a sub-command, each adding its part to
``benchmarks/results/bc_g1_stand.json`` and drawing a PNG into ``docs/``:

- ``demos``: record 50 expert episodes, train behaviour cloning (the text's L2 loss) on the
  first 5, 10, 25 and 50 of them, and evaluate each policy closed-loop over the same 100
  episodes of 20 s with pushes as the expert (``eval`` seed 10000). The PD-only baseline
  is drawn too.
- ``init``: PPO started from the 50-demonstration BC policy (critic warmed up first)
  against PPO from scratch, same preset, same seeds, same budget; reported: the env steps at
  which the training return (mean of the last 100 episodes) first reaches ``THRESHOLD``.
- ``distill``: a privileged teacher (the expert widened to read the ``privileged`` group as
  well and trained on with PPO) distilled into a student that sees only ``policy``
  observations and a short history (DAgger); both evaluated on the same pushes.

    python benchmarks/bc_g1_stand.py demos|init|distill [--work runs/bench/bc]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from physiflow.envs import make
from physiflow.il.policy import StudentActor, bc_actor, load_bc
from physiflow.il.record import record
from physiflow.il.train_bc import BCConfig, train_bc
from physiflow.rl.config import preset
from physiflow.rl.evaluate import evaluate, evaluate_policy, policy_actor, zero_action
from physiflow.utils.checkpoint import latest_checkpoint, load_checkpoint
from physiflow.utils.loaders import load_policy
from physiflow.utils.logging import read_metrics

ROOT = Path(__file__).resolve().parents[1]
EXPERT = ROOT / "checkpoints" / "g1-stand"
RESULT = Path(__file__).parent / "results" / "bc_g1_stand.json"
ENV = "g1-stand"
EVAL_EPISODES, EVAL_SEED = 100, 10_000
DEMOS = (5, 10, 25, 50)
ACTOR = preset(ENV, ENV).ppo  # the g1 PPO preset (its hidden sizes and activation)
THRESHOLD = 500.0
"""Training return (mean of the last 100 episodes) that ``init`` times both runs to."""


def save(part: str, value: dict) -> None:
    results = json.loads(RESULT.read_text()) if RESULT.exists() else {}
    results[part] = value
    RESULT.parent.mkdir(parents=True, exist_ok=True)
    RESULT.write_text(json.dumps(results, indent=2) + "\n")


def brief(result: dict) -> dict:
    keys = ("mean_return", "std_return", "mean_length", "success_rate")
    return {k: round(result[k], 4) for k in keys}


def expert_eval() -> dict:
    results = json.loads(RESULT.read_text()) if RESULT.exists() else {}
    if "expert" not in results:
        model = load_policy(EXPERT).model
        save("expert", brief(evaluate_policy(model, ENV, EVAL_EPISODES, seed=EVAL_SEED)))
    return json.loads(RESULT.read_text())["expert"]


def bc_policy(run: Path):
    return load_bc(load_checkpoint(latest_checkpoint(run / "checkpoints")))


def demos(work: Path) -> None:
    data = work / "g1-stand-demos"
    if not (data / "meta" / "info.json").exists():
        model = load_policy(EXPERT).model
        print(json.dumps(record(policy_actor(model), ENV, max(DEMOS), data, seed=0)))
    expert = expert_eval()
    env = make(ENV, num_envs=1)
    pd = brief(evaluate(zero_action(env.spec), ENV, EVAL_EPISODES, seed=EVAL_SEED))
    env.close()
    rows = []
    for n in DEMOS:
        run = work / f"bc-{n}"
        if not (run / "summary.json").exists():
            train_bc(
                BCConfig(
                    dataset=data,
                    env=ENV,
                    out=run,
                    max_episodes=n,
                    # The g1 PPO preset's actor, so ``init`` can start PPO from it.
                    hidden_sizes=ACTOR.hidden_sizes,
                    activation=ACTOR.activation,
                )
            )
        summary = json.loads((run / "summary.json").read_text())
        result = brief(evaluate(bc_actor(bc_policy(run)), ENV, EVAL_EPISODES, EVAL_SEED))
        result.update(demos=n, frames=summary["frames"], train_s=summary["wall_s"])
        result["fraction_of_expert_return"] = round(
            result["mean_return"] / expert["mean_return"], 4
        )
        rows.append(result)
        print(json.dumps(result))
    save("demos", {"expert": expert, "pd_baseline": pd, "bc": rows})
    plot_demos(expert, pd, rows, ROOT / "docs" / "bc_demos.png")


def plot_demos(expert: dict, pd: dict, rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["demos"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6), dpi=120)
    a.errorbar(
        n,
        [r["mean_return"] for r in rows],
        [r["std_return"] for r in rows],
        marker="o",
        capsize=3,
        label="BC",
    )
    a.axhline(expert["mean_return"], color="k", lw=1, label="expert (PPO)")
    a.axhline(0.9 * expert["mean_return"], color="k", ls="--", lw=1, label="90 % of expert")
    a.axhline(pd["mean_return"], color="tab:red", ls=":", lw=1, label="PD only")
    a.set_ylabel("evaluation return (100 episodes)")
    b.plot(n, [r["success_rate"] for r in rows], marker="o", label="BC")
    b.axhline(expert["success_rate"], color="k", lw=1, label="expert")
    b.axhline(pd["success_rate"], color="tab:red", ls=":", lw=1, label="PD only")
    b.set_ylabel("no-fall rate")
    b.set_ylim(-0.05, 1.05)
    for ax in (a, b):
        ax.set_xscale("log")
        ax.set_xticks(n, [str(k) for k in n])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.set_xlabel("demonstrations (20 s episodes)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("g1-stand: behaviour cloning from the PPO expert, 100 episodes with pushes")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def first_step_at(run: Path, threshold: float) -> int | None:
    for row in read_metrics(run / "metrics.jsonl"):
        if (row.get("episode_return_100") or -np.inf) >= threshold:
            return int(row["step"])
    return None


def init(work: Path, seeds: tuple[int, ...], budget: int, warmup: int) -> None:
    from physiflow.rl.runner import PPORunner

    bc = work / "bc-50"
    if not (bc / "summary.json").exists():
        raise SystemExit(f"{bc} is missing: run the demos experiment first")
    base = preset(ENV, ENV)
    rows = []
    for seed in seeds:
        for name, extra in (
            ("scratch", {}),
            ("bc_init", {"init_actor": bc}),
        ):
            run = work / f"ppo-{name}-{seed}"
            # The BC policy reads ``policy`` only (the preset's actor also reads ``velocity``);
            # both runs use that actor so they differ in the start alone.
            ppo = dataclasses.replace(base.ppo, actor_obs=("policy",))
            if name == "bc_init":
                ppo = dataclasses.replace(ppo, critic_warmup_iterations=warmup)
            cfg = dataclasses.replace(
                base, seed=seed, total_steps=budget, out=run, ppo=ppo, progress=False, **extra
            )
            if not (run / "summary.json").exists():
                start = time.perf_counter()
                resume = (run / "checkpoints").is_dir()
                PPORunner(cfg, run, resume=resume).train()
                print(f"{run.name}: {time.perf_counter() - start:.0f} s")
            metrics = read_metrics(run / "metrics.jsonl")
            rows.append(
                {
                    "run": name,
                    "seed": seed,
                    "steps_to_threshold": first_step_at(run, THRESHOLD),
                    "final_return_100": metrics[-1].get("episode_return_100"),
                    "budget": budget,
                }
            )
            print(json.dumps(rows[-1]))
    save("init", {"threshold": THRESHOLD, "critic_warmup_iterations": warmup, "runs": rows})
    plot_init(work, seeds, ROOT / "docs" / "bc_init_ppo.png")


def plot_init(work: Path, seeds: tuple[int, ...], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for name, color in (("scratch", "tab:gray"), ("bc_init", "tab:blue")):
        for i, seed in enumerate(seeds):
            rows = [
                r
                for r in read_metrics(work / f"ppo-{name}-{seed}" / "metrics.jsonl")
                if r.get("episode_return_100") is not None
            ]
            label = "PPO from scratch" if name == "scratch" else "PPO from BC (50 demos)"
            ax.plot(
                [r["step"] for r in rows],
                [r["episode_return_100"] for r in rows],
                color=color,
                lw=1.2,
                label=label if i == 0 else None,
            )
    ax.axhline(THRESHOLD, color="k", ls="--", lw=1, label=f"threshold {THRESHOLD:g}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("training return (last 100 episodes)")
    ax.set_title(f"g1-stand, seeds {', '.join(map(str, seeds))}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def distill(work: Path, teacher_steps: int, iterations: int) -> None:
    from physiflow.il.distill import DistillConfig
    from physiflow.il.distill import distill as run_distill
    from physiflow.rl.runner import PPORunner

    teacher = work / "teacher"
    base = preset(ENV, ENV)
    cfg = dataclasses.replace(
        base,
        init_actor=EXPERT,
        total_steps=teacher_steps,
        out=teacher,
        progress=False,
        # A trained actor: a gentler first step size than training from scratch (the KL rule
        # raises it again if the policy barely moves).
        ppo=dataclasses.replace(base.ppo, actor_obs=("policy", "privileged"), lr=3e-4),
    )
    if not (teacher / "summary.json").exists():
        PPORunner(cfg, teacher, resume=(teacher / "checkpoints").is_dir()).train()
    model = load_policy(teacher).model
    teacher_result = brief(evaluate_policy(model, ENV, EVAL_EPISODES, seed=EVAL_SEED))
    print(json.dumps({"teacher": teacher_result}))
    student = work / "student"
    if not (student / "summary.json").exists():
        run_distill(
            DistillConfig(
                teacher=teacher,
                env=ENV,
                out=student,
                iterations=iterations,
                hidden_sizes=ACTOR.hidden_sizes,
            )
        )
    c = load_checkpoint(latest_checkpoint(student / "checkpoints"))
    policy = load_bc(c)
    student_result = brief(
        evaluate(
            lambda _env: StudentActor(policy, c.meta["history"]),
            ENV,
            EVAL_EPISODES,
            EVAL_SEED,
            bind_to_env=True,
        )
    )
    summary = json.loads((student / "summary.json").read_text())
    value = {
        "teacher": teacher_result,
        "teacher_steps": teacher_steps,
        "student": student_result,
        "student_history": c.meta["history"],
        "distill_iterations": iterations,
        "distill_wall_s": summary["wall_s"],
        "student_fraction_of_teacher_no_fall": round(
            student_result["success_rate"] / max(teacher_result["success_rate"], 1e-9), 4
        ),
    }
    print(json.dumps(value))
    save("distill", value)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", choices=("demos", "init", "distill"))
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "bench" / "bc")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--budget", type=int, default=800_000, help="env steps per PPO run (init)")
    ap.add_argument("--warmup", type=int, default=50, help="critic-only PPO updates (init)")
    ap.add_argument("--teacher-steps", type=int, default=1_000_000)
    ap.add_argument("--distill-iterations", type=int, default=20)
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    if args.experiment == "demos":
        demos(args.work)
    elif args.experiment == "init":
        init(args.work, tuple(args.seeds), args.budget, args.warmup)
    else:
        distill(args.work, args.teacher_steps, args.distill_iterations)


if __name__ == "__main__":
    main()
