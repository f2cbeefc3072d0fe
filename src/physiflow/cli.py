"""The ``physiflow`` command: train (ppo, bc, distill, vla), record, eval, plot, export,
bench and demo.

Each subcommand is a typed dataclass; tyro turns its fields and docstrings into flags and
``--help``. Errors in user input print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from physiflow.errors import UserError

USAGE = """usage: physiflow <command> [options]

commands:
  train ppo   train PPO on an env (CartPole-v1, any Gymnasium id, physiflow envs)
  train bc    behaviour cloning from a dataset
  train distill  DAgger: a privileged teacher distilled into a student
  train vla   a vision-language-action model on a g1-reach dataset
  record      roll out an expert policy into a LeRobot-layout dataset
  eval DIR    evaluate a run or checkpoint directory; prints one JSON object
  plot DIR... plot learning curves to a PNG
  export onnx DIR -o FILE.onnx   the actor and its normaliser as ONNX
  bench env   env control steps/s against the bare physics rate
  bench vla   action-chunk latency of the VLA (flow or token head)
  bench render  head-camera frames per second of g1-reach
  demo        train PPO on CartPole-v1, evaluate it and plot its learning curve

Run `physiflow <command> --help` for the options of each."""


@dataclass(frozen=True)
class EvalArgs:
    """Evaluate a trained policy; prints one JSON object on stdout."""

    path: tyro.conf.Positional[Path | None] = None
    """A run directory (its latest checkpoint) or a checkpoint directory."""
    episodes: int = 20
    baseline: Literal["pd"] | None = None
    """Evaluate a baseline instead of a policy: ``pd`` sends action 0, so the PD loop holds
    the default pose (needs --env)."""
    env: str | None = None
    """Env to evaluate on; defaults to the env the policy was trained on."""
    env_option: tuple[str, ...] = ()
    """Task options PATH=VALUE for the g1-* envs (as for training); default: the task's
    own settings, whatever the policy was trained with."""
    seed: int = 10_000
    stochastic: bool = False
    """Sample actions instead of taking the most likely one."""
    video: Path | None = None
    """Also render one episode to this .mp4 (or .gif) file."""
    device: str = "cpu"
    instructions: Path | None = None
    """VLA on g1-reach: instruction templates ({color}, {hand}), one a line, used instead of
    the training templates."""
    replan: int = 10
    """VLA: steps between chunk predictions (overlaps are blended)."""
    compositions: tuple[str, ...] = ()
    """g1-reach: the (colour, hand) pairs of touch/point instructions, as COLOR:HAND pairs
    or a named split: ``train`` or ``held-out`` (red:left, blue:right); default every pair."""
    max_parallel: int = 32


@dataclass(frozen=True)
class PlotArgs:
    """Plot episode return against environment steps for one or more runs."""

    runs: tyro.conf.Positional[tuple[Path, ...]]
    output: Annotated[Path, tyro.conf.arg(aliases=("-o",))] = Path("curve.png")
    """PNG file to write."""
    metric: tuple[str, ...] = ("episode_return",)
    """One panel per metric (any key of metrics.jsonl, e.g. episode_return_100,
    reward/tracking_lin_vel)."""
    title: str | None = None


@dataclass(frozen=True)
class RecordArgs:
    """Roll out an expert and record its episodes as a LeRobot-layout dataset."""

    env: str = "g1-stand"
    episodes: int = 50
    out: Path | None = None
    policy: Path | None = None
    """A PPO run or checkpoint directory to use as the expert (deterministic actions)."""
    scripted: str | None = None
    """A scripted expert that the task provides (by task name)."""
    seed: int = 0
    num_envs: int = 16
    task: str | None = None
    """The language instruction stored with every frame (defaults to the task's)."""
    compositions: tuple[str, ...] = ()
    """g1-reach: record only these (colour, hand) pairs (COLOR:HAND, or ``train`` for every
    pair but the held-out red:left and blue:right)."""


@dataclass(frozen=True)
class ExportArgs:
    """Write the actor (with its observation normaliser) as an ONNX graph: obs -> action."""

    path: tyro.conf.Positional[Path]
    """A run directory or a checkpoint directory."""
    output: Annotated[Path, tyro.conf.arg(aliases=("-o",))] = Path("policy.onnx")


@dataclass(frozen=True)
class BenchEnvArgs:
    """Env control steps per second, beside the bare physics rate of the same model."""

    env: str = "g1-stand"
    num_envs: int = 64
    seconds: float = 3.0


@dataclass(frozen=True)
class BenchRenderArgs:
    """Head-camera frames per second (offscreen; MUJOCO_GL=egl on a machine without display)."""

    env: str = "g1-reach"
    frames: int = 200


@dataclass(frozen=True)
class BenchVLAArgs:
    """Latency of one action chunk (50 steps) at the default VLA size, batch 1."""

    head: Literal["flow", "tokens"] = "flow"
    repeats: int = 30
    threads: int | None = None


@dataclass(frozen=True)
class DemoArgs:
    """The main job: train PPO on CartPole-v1, evaluate it, write a learning-curve PNG."""

    out: Path = Path("runs/cartpole")
    seed: int = 0
    episodes: int = 20


def _train_ppo(argv: list[str]) -> int:
    from physiflow.rl.config import TrainConfig, from_dict, preset
    from physiflow.rl.runner import PPORunner

    # --preset and --resume choose the defaults that the other flags then override.
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default="auto")
    pre.add_argument("--env", default=None)
    pre.add_argument("--resume", type=Path, default=None)
    known, _ = pre.parse_known_args(argv)
    if known.resume is not None:
        run = known.resume
        if not (run / "config.json").is_file():
            raise UserError(
                f"--resume {run} is not a run directory (expected {run}/config.json and "
                f"{run}/checkpoints/ written by `physiflow train`)"
            )
        try:
            base = from_dict(json.loads((run / "config.json").read_text()))
        except (json.JSONDecodeError, TypeError, KeyError) as e:
            raise UserError(
                f"--resume {run}: config.json is not a physiflow config ({e})"
            ) from None
        base = dataclasses.replace(base, resume=run, out=run)
    else:
        base = preset(known.preset, known.env)
    cfg = tyro.cli(
        TrainConfig,
        args=argv,
        default=base,
        prog="physiflow train ppo",
        config=(tyro.conf.OmitArgPrefixes,),
    )
    if cfg.out is None:
        raise UserError("--out is required: the run directory to write")
    resume = cfg.resume is not None
    if resume and cfg.out != cfg.resume:
        raise UserError(
            f"--out {cfg.out} differs from --resume {cfg.resume}; a resumed run "
            "continues in its own directory"
        )
    if not resume and (cfg.out / "config.json").exists():
        raise UserError(
            f"{cfg.out} already holds a run; pass --resume {cfg.out} to continue it "
            "or choose another --out"
        )
    summary = PPORunner(cfg, cfg.out, resume=resume).train()
    print(json.dumps(summary))
    return 0


def _record(argv: list[str]) -> int:
    from physiflow.il.record import record
    from physiflow.rl.evaluate import load_policy, policy_actor

    args = tyro.cli(RecordArgs, args=argv, prog="physiflow record")
    if args.out is None:
        raise UserError("--out is required: the dataset directory to write")
    if (args.policy is None) == (args.scripted is None):
        raise UserError("record needs exactly one expert: --policy DIR or --scripted NAME")
    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    if args.scripted is not None:
        from physiflow.il.record import scripted_expert

        factory = scripted_expert(args.scripted)
        if factory is None:
            raise UserError(f"no scripted expert named {args.scripted!r}; expected g1-reach")
        expert, bind = factory, True
    else:
        model, _ = load_policy(args.policy)
        expert, bind = policy_actor(model), False
    try:
        result = record(
            expert,
            args.env,
            args.episodes,
            args.out,
            seed=args.seed,
            num_envs=args.num_envs,
            task=args.task,
            bind_to_env=bind,
            env_kwargs=_reach_kwargs(args.env, args.compositions),
        )
    except KeyboardInterrupt:
        print(json.dumps({"dataset": str(args.out), "interrupted": True}))
        return 130
    print(json.dumps(result))
    return 0


def _reach_kwargs(env: str, compositions: tuple[str, ...]) -> dict | None:
    if not compositions:
        return None
    if env != "g1-reach":
        raise UserError(f"--compositions applies to g1-reach only, not {env}")
    from physiflow.envs.g1.reach import parse_compositions

    return {"compositions": parse_compositions(compositions)}


def _train_bc(argv: list[str]) -> int:
    from physiflow.il.train_bc import BCConfig, train_bc

    cfg = tyro.cli(BCConfig, args=argv, prog="physiflow train bc")
    print(json.dumps(train_bc(cfg)))
    return 0


def _train_distill(argv: list[str]) -> int:
    from physiflow.il.distill import DistillConfig, distill

    cfg = tyro.cli(DistillConfig, args=argv, prog="physiflow train distill")
    print(json.dumps(distill(cfg)))
    return 0


def _train_vla(argv: list[str]) -> int:
    from physiflow.vla.train import VLATrainConfig, train_vla

    cfg = tyro.cli(VLATrainConfig, args=argv, prog="physiflow train vla")
    print(json.dumps(train_vla(cfg)))
    return 0


def _eval(argv: list[str]) -> int:
    from physiflow.rl.evaluate import evaluate_policy, load_policy, record_video

    args = tyro.cli(EvalArgs, args=argv, prog="physiflow eval")
    options = {"options": args.env_option} if args.env_option else {}
    if args.baseline is not None:
        from physiflow.envs import make
        from physiflow.rl.evaluate import evaluate, zero_action

        if args.env is None or args.path is not None:
            raise UserError("--baseline needs --env NAME and no policy directory")
        probe = make(args.env, num_envs=1, **options)
        spec = probe.spec
        probe.close()
        result = evaluate(
            zero_action(spec), args.env, args.episodes, seed=args.seed, env_kwargs=options
        )
        result["baseline"] = args.baseline
        print(json.dumps(result))
        return 0
    if args.path is None:
        raise UserError("eval needs a run or checkpoint directory (or --baseline pd --env NAME)")
    from physiflow.rl.evaluate import evaluate, resolve_checkpoint
    from physiflow.utils.checkpoint import load_checkpoint

    probe = load_checkpoint(resolve_checkpoint(args.path))
    env = args.env or probe.meta.get("env") or probe.config.get("env")
    if probe.meta.get("kind") == "vla":
        from physiflow.vla.policy import load_vla, read_templates, vla_actor

        model, language = load_vla(probe)
        kwargs = {**(_reach_kwargs(env, args.compositions) or {}), **options}
        if args.instructions is not None:
            kwargs["templates"] = read_templates(args.instructions)
        result = evaluate(
            vla_actor(model, language, probe.meta, args.replan),
            env,
            args.episodes,
            seed=args.seed,
            max_parallel=args.max_parallel,
            bind_to_env=True,
            env_kwargs=kwargs,
        )
        result.update(checkpoint=str(probe.path), step=probe.meta.get("step"))
        print(json.dumps(result))
        return 0
    if probe.meta.get("kind") in ("bc", "student"):
        from physiflow.il.distill import student_actor
        from physiflow.il.train_bc import bc_actor, load_bc

        c = probe
        bc = load_bc(c)

        def fresh_actor(_env):  # per batch of envs: history and chunk queues start empty
            if c.meta["kind"] == "student":
                return student_actor(bc, c.meta["history"])
            return bc_actor(bc, 1)

        result = evaluate(
            fresh_actor, env, args.episodes, seed=args.seed, bind_to_env=True, env_kwargs=options
        )
        result.update(checkpoint=str(c.path), step=c.meta.get("step"))
        print(json.dumps(result))
        return 0
    model, c = load_policy(args.path, device=args.device)
    result = evaluate_policy(
        model,
        env,
        args.episodes,
        seed=args.seed,
        deterministic=not args.stochastic,
        env_kwargs=options,
    )
    result["checkpoint"] = str(c.path)
    result["step"] = c.meta.get("step")
    if args.video is not None:
        result["video"] = str(args.video)
        result["video_frames"] = record_video(model, env, args.video, args.seed, options)
    print(json.dumps(result))
    return 0


def _plot(argv: list[str]) -> int:
    from physiflow.utils.plot import plot_runs

    args = tyro.cli(PlotArgs, args=argv, prog="physiflow plot")
    plot_runs(list(args.runs), args.output, metric=args.metric, title=args.title)
    print(json.dumps({"plot": str(args.output)}))
    return 0


def _demo(argv: list[str]) -> int:
    from physiflow.rl.config import preset
    from physiflow.rl.evaluate import evaluate_policy, load_policy
    from physiflow.rl.runner import PPORunner
    from physiflow.utils.plot import plot_runs

    args = tyro.cli(DemoArgs, args=argv, prog="physiflow demo")
    out, n = args.out, 1
    while (out / "config.json").exists():  # never overwrite an earlier demo
        n += 1
        out = args.out.with_name(f"{args.out.name}-{n}")
    cfg = dataclasses.replace(preset("default"), out=out, seed=args.seed)
    summary = PPORunner(cfg, out).train()
    model, _ = load_policy(out)
    result = evaluate_policy(model, cfg.env, args.episodes)
    plot_runs([out], out / "learning_curve.png")
    result.update(
        train_wall_s=summary["wall_s"],
        train_steps=summary["final_step"],
        plot=str(out / "learning_curve.png"),
        run=str(out),
    )
    print(json.dumps(result))
    return 0


def _export(argv: list[str]) -> int:
    formats = {"onnx": None}
    if not argv or argv[0] not in formats:
        got = argv[0] if argv else "nothing"
        raise UserError(f"`physiflow export` needs a format, one of {sorted(formats)}; got {got}")
    from physiflow.rl.evaluate import load_policy
    from physiflow.rl.export import export_onnx

    args = tyro.cli(ExportArgs, args=argv[1:], prog="physiflow export onnx")
    model, c = load_policy(args.path)
    export_onnx(model, args.output)
    print(json.dumps({"onnx": str(args.output), "checkpoint": str(c.path)}))
    return 0


def _bench(argv: list[str]) -> int:
    benches = {"env": _bench_env, "vla": _bench_vla, "render": _bench_render}
    if not argv or argv[0] not in benches:
        got = argv[0] if argv else "nothing"
        raise UserError(f"`physiflow bench` needs one of {sorted(benches)}; got {got}")
    return benches[argv[0]](argv[1:])


def _bench_render(argv: list[str]) -> int:
    import time

    import numpy as np

    from physiflow.envs import make

    args = tyro.cli(BenchRenderArgs, args=argv, prog="physiflow bench render")
    env = make(args.env, num_envs=1)
    if not hasattr(env, "camera_images"):
        raise UserError(f"env {args.env} has no camera; expected g1-reach")
    env.reset()
    env.camera_images()
    start = time.perf_counter()
    for _ in range(args.frames):
        env.step(np.zeros((1, *env.spec.action_space.shape)))
        env.camera_images()
    total = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(args.frames):
        env.camera_images()
    render_only = time.perf_counter() - start
    env.close()
    shape = env.spec.extras["image_shape"]
    print(
        json.dumps(
            {
                "env": args.env,
                "image": list(shape),
                "frames": args.frames,
                "frames_per_s": round(args.frames / render_only, 1),
                "steps_with_frames_per_s": round(args.frames / total, 1),
            }
        )
    )
    return 0


def _bench_vla(argv: list[str]) -> int:
    from physiflow.vla.bench import bench_vla

    args = tyro.cli(BenchVLAArgs, args=argv, prog="physiflow bench vla")
    print(json.dumps(bench_vla(args.head, args.repeats, args.threads)))
    return 0


def _bench_env(argv: list[str]) -> int:
    from physiflow.envs.bench import bench_env

    args = tyro.cli(BenchEnvArgs, args=argv, prog="physiflow bench env")
    if args.num_envs < 1 or args.seconds <= 0:
        raise UserError("--num-envs must be >= 1 and --seconds > 0")
    print(json.dumps(bench_env(args.env, args.num_envs, args.seconds)))
    return 0


COMMANDS = {
    "record": _record,
    "eval": _eval,
    "plot": _plot,
    "demo": _demo,
    "bench": _bench,
    "export": _export,
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if not argv or argv[0] in ("-h", "--help"):
            print(USAGE)
            return 0 if argv else 2
        command, rest = argv[0], argv[1:]
        if command == "train":
            algos = {
                "ppo": _train_ppo,
                "bc": _train_bc,
                "distill": _train_distill,
                "vla": _train_vla,
            }
            if not rest or rest[0] not in algos:
                got = rest[0] if rest else "nothing"
                raise UserError(
                    f"`physiflow train` needs an algorithm, one of {sorted(algos)}; got {got}"
                )
            return algos[rest[0]](rest[1:])
        if command not in COMMANDS:
            raise UserError(
                f"unknown command {command!r}; expected one of train, {', '.join(COMMANDS)}"
            )
        return COMMANDS[command](rest)
    except UserError as e:
        print(f"physiflow: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("physiflow: interrupted", file=sys.stderr)
        return 130
