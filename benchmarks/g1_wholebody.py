"""The whole-body System 0 (``g1-wholebody``): learning curves, the tracking table beside
``g1-walk``'s and ``g1-balance``'s policies on the same episodes, walking while the arms reach,
and a video.

The policies are trained with the CLI (both runs resumable: kill and ``--resume`` at will):

    physiflow train ppo --preset g1-wholebody --out training/g1-wholebody-teacher
    physiflow train distill --teacher training/g1-wholebody-teacher --num-envs 64 \\
        --iterations 100 --epochs-per-iteration 2 --history 10 --hidden-sizes 512 512 256 \\
        --out training/g1-wholebody-student
    physiflow export checkpoint training/g1-wholebody-student -o checkpoints/g1-wholebody

then measured here:

    python benchmarks/g1_wholebody.py [--episodes 100] [--seeds 3] [--sections ...]

Another student or teacher is measured on the same episodes with ``--student PATH`` /
``--teacher PATH``; ``--policies`` names the rows to run and ``--tag NAME`` writes them to
``results/g1_wholebody_NAME.json`` instead of the main result file.

Sections: ``table`` (every policy on the same 20 s episodes of the full command ranges, with
pushes of 30-100 N, domain randomisation, random arm motions, gestures and reaches;
evaluation seeds 10,000 + 100,000 k, never used in training), ``walk-reach`` (velocity
commands up to 0.5 m/s, every episode reaching), ``causes`` (what makes each policy fall:
the same episodes with one disturbance taken away at a time, and standing still),
``causes-full`` (the same on the evaluation's episodes, torso commands taken away too),
``crouch`` (the pelvis height kept for each of three height commands), ``speed`` (the
forward speed walked for each of the slow forward commands an upper system sends), ``torso``
(each torso axis's error, signed, and its slope on the command, without pushes),
``curves`` (docs/g1_wholebody.png) and ``video`` (docs/g1-wholebody.mp4). ``g1-walk`` and
``g1-balance`` read their own columns of the same observation (``G1WholeBody.policy_view``);
they were trained at 500 Hz physics and run here at the task's 1 kHz. Results:
``results/g1_wholebody.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from physiflow.rl.evaluate import evaluate, policy_actor, record_video
from physiflow.utils.loaders import load_policy
from physiflow.utils.logging import read_metrics

HERE = Path(__file__).parent
ROOT = HERE.parent
RESULT = HERE / "results" / "g1_wholebody.json"
TEACHER_RUN = ROOT / "training" / "g1-wholebody-teacher"
POLICIES = {
    "wholebody (student)": ROOT / "checkpoints" / "g1-wholebody",
    "wholebody (teacher)": TEACHER_RUN,
    "g1-walk": ROOT / "training" / "g1-walk",
    "g1-balance": ROOT / "checkpoints" / "g1-balance",
}
EVAL = ("curriculum.enabled=false",)
"""Evaluation: every command range at its full span."""
WALK_REACH = (
    *EVAL,
    "reach_prob=1",
    "zero_command_prob=0",
    "command_vx=-0.5,0.5",
    "command_vy=-0.3,0.3",
)
METRICS = (
    "lin_vel_error",
    "yaw_rate_error",
    "heading_rate_error",
    "torso_error_rad",
    "height_error_m",
    "arm_tracking_error_rad",
)
AXES = ("roll", "pitch", "yaw")
"""The torso section's axes, in ``torso_angles`` order."""
STILL = ("zero_command_prob=1", "neutral_torso_prob=1", "reach_prob=0")
"""Standing still, upright at standing height, the arms in random motions and gestures: the
episodes of ``g1-balance``'s task, on which that policy is the reference."""
CAUSES = {
    "as trained": (),
    "no pushes": ("push.enabled=false",),
    "no randomisation": ("randomization.enabled=false",),
    "no reaching, no gestures": ("reach_prob=0", "gesture_prob=0"),
    "standing still": STILL,
    "standing still, no pushes": (*STILL, "push.enabled=false"),
}
"""``causes``: at the curriculum's first level (the commands the teacher trains on most), each
condition takes one thing away; the no-fall rate that rises most names the main cause."""
CAUSES_FULL = {
    "as evaluated": EVAL,
    "no pushes": (*EVAL, "push.enabled=false"),
    "no torso commands": (*EVAL, "neutral_torso_prob=1"),
    "standing still": (*EVAL, "zero_command_prob=1"),
    "no randomisation": (*EVAL, "randomization.enabled=false"),
}
"""``causes-full``: the same question on the evaluation's episodes (every range at its full
span), with the torso commands (upright at standing height instead) taken away as well."""
CROUCH_HEIGHTS = (0.60, 0.68, 0.76)
"""``crouch``: pelvis heights commanded while standing still, upright, no pushes."""
SPEED_COMMANDS = (0.1, 0.2, 0.25, 0.3, 0.4, 0.5)
"""``speed``: forward commands (m/s) held from standing, the walk-to-reach expert's range."""
GOALS = {
    "no_fall": 0.97,
    "lin_vel_error": 0.15,
    "heading_rate_error": 0.3,
    "torso_error_rad": 0.1,
    "height_error_m": 0.03,
    "arm_tracking_error_rad": 0.05,
}
"""The task's targets: no fall in at least 97 % of episodes, errors at most these. The
yaw-rate goal is read on the error averaged over one second (``heading_rate_error``, the
gait's wobble cancelled; ``HEADING_WINDOW_S``); the instantaneous one is reported beside it."""


EXTRA: tuple[str, ...] = ()
"""``--env-option``: task options added to every section's episodes."""


def needs(path: Path) -> tuple[str, ...]:
    """``EXTRA``, and the task options the policy at ``path`` acts under
    (``posture_prior=true``, ...), if any: the same episodes, its actions meaning what they
    meant in training."""
    reference = getattr(load_policy(path), "reference", "")
    return (*EXTRA, *reference.split())


def actor_for(name: str, path: Path):
    """A factory env -> act for the policy at ``path`` on g1-wholebody episodes: its own
    actor, or, for the other tasks' policies, their view of the observation."""
    loaded = load_policy(path)
    if name in ("g1-walk", "g1-balance"):
        act = policy_actor(loaded.model)

        def factory(env):
            cols = env.policy_view(name)
            return lambda obs: act({**obs, "policy": obs["policy"][:, cols]})

        return factory
    return loaded.actor


def measure(
    options: tuple[str, ...], episodes: int, seeds: int, policies: tuple[str, ...] = ()
) -> dict:
    """Every available policy (or those named) on the same episodes (``seeds`` evaluation
    seeds)."""
    out = {}
    for name, path in POLICIES.items():
        if policies and name not in policies:
            continue
        if not path.exists():
            out[name] = {"missing": str(path.relative_to(ROOT))}
            continue
        factory, own = actor_for(name, path), needs(path)
        per_seed = []
        start = time.perf_counter()
        for k in range(seeds):
            r = evaluate(
                factory,
                "g1-wholebody",
                episodes,
                seed=10_000 + 100_000 * k,
                bind_to_env=True,
                env_kwargs={"options": (*options, *own)},
            )
            per_seed.append({"no_fall": r["success_rate"], **{m: r[m] for m in METRICS}})
        row = {key: round(float(np.mean([s[key] for s in per_seed])), 4) for key in per_seed[0]}
        row["no_fall_per_seed"] = [s["no_fall"] for s in per_seed]
        row["wall_s"] = round(time.perf_counter() - start, 1)
        out[name] = row
        print(name, json.dumps(row), flush=True)
    return out


def watched(name: str, options: tuple[str, ...], episodes: int, hook_for) -> dict:
    """``evaluate`` of the policy ``name`` on ``options``' episodes (seed 10,000, its own task
    options added), calling ``hook_for(env)``'s hook before each of its steps."""
    path = POLICIES[name]
    make_actor, own = actor_for(name, path), needs(path)

    def factory(env):
        act, hook = make_actor(env), hook_for(env)

        def step(obs):
            hook()
            return act(obs)

        return step

    return evaluate(
        factory,
        "g1-wholebody",
        episodes,
        seed=10_000,
        bind_to_env=True,
        env_kwargs={"options": (*options, *own)},
    )


def held_command(
    episodes: int,
    policies: tuple[str, ...],
    values: tuple[float, ...],
    command,
    reading,
    key: str,
) -> dict:
    """For each policy and value: 20 s episodes that start standing (no pushes, no arm
    reaches or gestures) with ``command(env, value)`` set before every step (the policy sees
    it from the second step on); the mean of ``reading(env)`` over the last 10 s."""
    options = (*EVAL, "push.enabled=false", "reach_prob=0", "gesture_prob=0")
    out = {}
    for name in policies:
        if not POLICIES[name].exists():
            continue
        rows = {}
        for value in values:
            readings: list[np.ndarray] = []

            def hook_for(env, value=value, readings=readings):
                def hook():
                    command(env, value)
                    readings.append(reading(env))

                return hook

            r = watched(name, options, episodes, hook_for)
            late = np.stack(readings[len(readings) // 2 :])
            rows[f"{value:.2f}"] = {key: round(float(late.mean()), 4), "no_fall": r["success_rate"]}
        out[name] = rows
        print(name, json.dumps(rows), flush=True)
    return out


def crouch(episodes: int, policies: tuple[str, ...]) -> dict:
    """The pelvis height each policy keeps standing still, upright, with one height command
    held the whole episode."""

    def command(env, h):
        env.set_commands(velocity=[0.0, 0.0, 0.0], torso=[0.0, 0.0, 0.0, h])

    def height(env):
        return env.sim.qpos[:, 2].copy()

    return held_command(episodes, policies, CROUCH_HEIGHTS, command, height, "pelvis_height_m")


def speed(episodes: int, policies: tuple[str, ...]) -> dict:
    """The forward speed each policy walks at, upright at standing height, with one forward
    command held the whole episode: what an upper system's slow commands do."""

    def command(env, vx):
        env.set_commands(velocity=[vx, 0.0, 0.0], torso=[0.0, 0.0, 0.0, env.cfg.command_height[1]])

    def forward(env):
        from physiflow.envs.g1.wholebody import _yaw

        yaw = _yaw(env.sim.qpos[:, 3:7])
        v = env.sim.qvel[:, :2]  # the free joint's world-frame velocity
        return np.cos(yaw) * v[:, 0] + np.sin(yaw) * v[:, 1]

    return held_command(episodes, policies, SPEED_COMMANDS, command, forward, "forward_speed_m_s")


def torso(episodes: int, policies: tuple[str, ...]) -> dict:
    """How each policy's torso follows its commands on the evaluation's episodes without
    pushes: per axis (roll, pitch, yaw) the mean absolute and signed error, and the slope of
    the error on the command (0: tracked; +1: twice the command; -1: not turned at all; None
    where the command did not vary), over each env's first episode."""
    out = {}
    for name in policies:
        if not POLICIES[name].exists():
            continue
        rows: list[np.ndarray] = []

        def hook_for(env, rows=rows):
            first, previous = np.ones(env.num_envs, dtype=bool), env.elapsed.copy()

            def hook():
                # only each env's first episode: evaluate() steps every env until the last
                # has ended, and an env's next episode has other commands
                first[env.elapsed < previous] = False
                previous[:] = env.elapsed
                rows.append(np.c_[env._errors()["torso"], env.torso_command[:, :3]][first])

            return hook

        r = watched(name, (*EVAL, "push.enabled=false"), episodes, hook_for)
        x = np.concatenate(rows)
        e, c = x[:, :3], x[:, 3:] - x[:, 3:].mean(0)
        spread = (c * c).sum(0)
        slope = (c * (e - e.mean(0))).sum(0) / np.maximum(spread, 1e-12)
        row = {
            "no_fall": r["success_rate"],
            "torso_error_rad": round(float(np.linalg.norm(e, axis=1).mean()), 4),
        }
        for i, axis in enumerate(AXES):
            row[f"{axis}_abs"] = round(float(np.abs(e[:, i]).mean()), 4)
            row[f"{axis}_signed"] = round(float(e[:, i].mean()), 4)
            row[f"{axis}_slope"] = round(float(slope[i]), 3) if spread[i] > 1e-9 else None
        out[name] = row
        print(name, json.dumps(row), flush=True)
    return out


def curves(png: Path) -> dict:
    """The teacher's episode return, no-fall share and curriculum level; the student's DAgger
    loss."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    teacher = Path(POLICIES["wholebody (teacher)"])
    teacher = (teacher if (teacher / "metrics.jsonl").exists() else TEACHER_RUN) / "metrics.jsonl"
    student = ROOT / "training" / "g1-wholebody-student" / "metrics.jsonl"
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    drawn = {}
    if teacher.exists():
        rows = read_metrics(teacher)
        steps = np.array([r["step"] / 1e6 for r in rows])
        axes[0].plot(steps, [r.get("episode_return_100", np.nan) for r in rows])
        axes[0].set(xlabel="teacher env steps (M)", ylabel="episode return (last 100)")
        # Each update's share of ended episodes that did not fall, averaged over 20 updates
        # (those in which some episode ended).
        ended = np.array([r.get("success_rate") is not None for r in rows], dtype=float)
        rate = np.array([r.get("success_rate") or 0.0 for r in rows])
        window = np.ones(20)
        count = np.maximum(np.convolve(ended, window, "same"), 1)
        share = np.convolve(rate, window, "same") / count
        axes[1].plot(steps, share)
        axes[1].set(xlabel="teacher env steps (M)", ylabel="no fall (training, 20 updates)")
        axes[1].set_ylim(0, 1.02)
        axes[2].plot(steps, [r.get("metrics/curriculum_level", np.nan) for r in rows])
        axes[2].set(xlabel="teacher env steps (M)", ylabel="command curriculum level")
        drawn["teacher_steps"] = rows[-1]["step"]
    if student.exists():
        rows = read_metrics(student)
        it = [r["iteration"] for r in rows]
        axes[3].plot(it, [r["loss/distill"] for r in rows], label="DAgger loss")
        axes[3].set(xlabel="DAgger iteration", ylabel="loss (normalised actions)")
        drawn["student_iterations"] = rows[-1]["iteration"]
    else:
        axes[3].text(0.5, 0.5, "no student yet", ha="center", va="center")
        axes[3].set(xticks=[], yticks=[])
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle("g1-wholebody: the privileged teacher (PPO) and its student (DAgger)")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return {"png": str(png.relative_to(ROOT)), **drawn}


def _where(path: Path) -> str:
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument(
        "--sections",
        nargs="+",
        default=["table", "walk-reach", "curves", "video"],
        choices=[
            "table",
            "walk-reach",
            "causes",
            "causes-full",
            "crouch",
            "speed",
            "torso",
            "curves",
            "video",
        ],
    )
    parser.add_argument(
        "--teacher",
        type=Path,
        default=POLICIES["wholebody (teacher)"],
        help="the teacher's run or checkpoint directory (a copy of one checkpoint keeps a run "
        "that is still training from changing it between sections)",
    )
    parser.add_argument(
        "--student",
        type=Path,
        default=POLICIES["wholebody (student)"],
        help="the student's run or checkpoint directory",
    )
    parser.add_argument(
        "--policies",
        nargs="+",
        choices=["student", "teacher", "g1-walk", "g1-balance"],
        help="the rows of the table and walk-reach sections to run (default: all)",
    )
    parser.add_argument(
        "--tag", help="write to results/g1_wholebody_TAG.json, not the main result file"
    )
    parser.add_argument(
        "--env-option",
        nargs="+",
        default=[],
        metavar="PATH=VALUE",
        help="task options added to every section's episodes (a policy's own, such as "
        "posture_prior=true, are added for it anyway)",
    )
    args = parser.parse_args()
    global EXTRA
    EXTRA = tuple(args.env_option)
    POLICIES["wholebody (teacher)"] = args.teacher.resolve()
    POLICIES["wholebody (student)"] = args.student.resolve()
    short = {"student": "wholebody (student)", "teacher": "wholebody (teacher)"}
    rows = tuple(short.get(p, p) for p in args.policies or ())
    out = RESULT if args.tag is None else RESULT.with_name(f"g1_wholebody_{args.tag}.json")
    torch.set_num_threads(1)
    result = json.loads(out.read_text()) if out.exists() else {}
    result["goals"] = GOALS
    for section in args.sections:  # what each section's numbers were measured with
        result.setdefault("measured", {})[section] = {
            "date": time.strftime("%Y-%m-%d %H:%M"),
            "episodes": args.episodes,
            "seeds": args.seeds if section == "table" else 1,
            "teacher": _where(args.teacher),
            "student": _where(args.student),
            **({"env_option": list(EXTRA)} if EXTRA else {}),
        }
    if "table" in args.sections:
        result["table"] = measure(EVAL, args.episodes, args.seeds, rows)
    if "walk-reach" in args.sections:
        result["walk_reach"] = measure(WALK_REACH, args.episodes, 1, rows)
    if "causes" in args.sections:
        result["causes"] = {}
        for label, opts in CAUSES.items():
            print(f"-- {label}", flush=True)
            result["causes"][label] = measure(
                opts, args.episodes, 1, ("wholebody (teacher)", "g1-balance")
            )
    wholebody = ("wholebody (teacher)", "wholebody (student)")
    if "causes-full" in args.sections:
        result["causes_full"] = {}
        for label, opts in CAUSES_FULL.items():
            print(f"-- {label}", flush=True)
            result["causes_full"][label] = measure(opts, args.episodes, 1, wholebody)
    if "crouch" in args.sections:
        result["crouch"] = crouch(min(args.episodes, 16), wholebody)
    if "speed" in args.sections:
        result["speed"] = speed(min(args.episodes, 8), wholebody)
    if "torso" in args.sections:
        result["torso"] = torso(min(args.episodes, 16), wholebody)
    if "curves" in args.sections:
        result["curves"] = curves(ROOT / "docs" / "g1_wholebody.png")
    if "video" in args.sections:
        name = next((n for n, p in POLICIES.items() if p.exists() and "wholebody" in n), None)
        if name is not None:
            mp4 = ROOT / "docs" / "g1-wholebody.mp4"
            frames = record_video(
                actor_for(name, POLICIES[name]),
                "g1-wholebody",
                mp4,
                seed=10_001,
                env_kwargs={"options": (*EVAL, "reach_prob=1", *needs(POLICIES[name]))},
            )
            result["video"] = {"policy": name, "path": str(mp4.relative_to(ROOT)), "frames": frames}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    tables = ("table", "walk_reach", "causes", "causes_full", "crouch", "speed", "torso")
    print(json.dumps({k: v for k, v in result.items() if k not in tables}))


if __name__ == "__main__":
    main()
