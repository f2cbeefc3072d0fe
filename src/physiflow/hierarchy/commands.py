"""The hierarchy's commands: ``physiflow hierarchy eval`` (an assembly over many episodes,
with faults and delays injected), ``physiflow hierarchy record`` (demonstrations for System
2/1 on the free-standing G1) and ``physiflow demo`` (the main job: the triple system from
shipped checkpoints, one episode, a JSON line and a video)."""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from physiflow.errors import UserError
from physiflow.hierarchy.assembly import SYSTEM0, AssemblyConfig, evaluate
from physiflow.hierarchy.runtime import Timings

VLA = Path("checkpoints/psi0-vla")
PHYSIFLOW = Path("checkpoints/physiflow")


@dataclass(frozen=True)
class Faults:
    """What goes wrong, in simulated seconds from the start of each episode."""

    stall2: tuple[float, float] | None = None
    """System 2 freezes: (start, duration)."""
    crash2: float | None = None
    """System 2 is gone from this time on."""
    stall1: tuple[float, float] | None = None
    crash1: float | None = None
    delay1: int | None = None
    """System 1's latency fixed at this many control steps (the delay sweep)."""

    def apply(self, timings: Timings, dt: float) -> Timings:
        s2, s1 = timings.system2, timings.system1
        if self.stall2 is not None:
            s2 = dataclasses.replace(s2, stalls=(tuple(self.stall2),))
        if self.crash2 is not None:
            s2 = dataclasses.replace(s2, crash_s=self.crash2)
        if self.stall1 is not None:
            s1 = dataclasses.replace(s1, stalls=(tuple(self.stall1),))
        if self.crash1 is not None:
            s1 = dataclasses.replace(s1, crash_s=self.crash1)
        if self.delay1 is not None:
            if self.delay1 < 0:
                raise UserError(f"--delay1 must be >= 0 control steps, got {self.delay1}")
            d = self.delay1 * dt
            s1 = dataclasses.replace(s1, latency_s=(d, d), period_s=max(s1.period_s, d + dt))
        return Timings(system2=s2, system1=s1)


@dataclass(frozen=True)
class EvalArgs:
    """Run an assembly on a hierarchy scene under the virtual clock; one JSON object."""

    assembly: Literal["psi0", "physiflow"] = "psi0"
    """Whose System 2 and System 1: Psi0's (``--vla``) or PhysiFlow's (``--physiflow``)."""
    vla: Path | None = VLA
    """Psi0: the VLA checkpoint (System 2 and System 1); None: the scripted expert and an
    oracle."""
    physiflow: Path = PHYSIFLOW
    """PhysiFlow: the CVAE / latent-flow checkpoint (``physiflow train physiflow``)."""
    system0: Path | None = None
    """None: the scene's own (``checkpoints/system0-reach``, ``checkpoints/g1-wholebody``)."""
    mode: Literal["sync", "latest", "ensemble", "rtc"] = "ensemble"
    episodes: int = 100
    seed: int = 10_000
    steps: int = 1
    """Steps per instruction (1-3)."""
    push: bool = False
    """g1-balance's pushes (30-100 N every 3-6 s)."""
    impossible: bool = False
    """Only instructions that cannot be carried out (the refusal test)."""
    compositions: tuple[str, ...] = ()
    """(colour, hand) pairs: ``train``, ``held-out`` or COLOR:HAND pairs."""
    instructions: Path | None = None
    """Instruction templates ({color}, {hand}; joiners {0}, {1}), one a line, instead of the
    training ones."""
    episode_s: float = 10.0
    scene: Literal["g1-reach-standing", "g1-reach-wholebody"] = "g1-reach-standing"
    """The robot and scene: the standing G1 with the balls in reach, or the whole-body
    System 0 (``--system0`` a ``g1-wholebody`` checkpoint) with the table out of reach."""
    option: tuple[str, ...] = ()
    """Scene options PATH=VALUE on top of the evaluation's own, e.g. ``task_weights=1,0,0``
    (touches only) or ``table_distance=0.4``."""
    ablation: Literal["none", "coupled", "dual"] = "none"
    faults: Faults = dataclasses.field(default_factory=Faults)
    events: Path | None = None
    """Write every episode's timeline here (JSON lines)."""
    workers: int = 0
    """Processes running episodes side by side (one torch thread each); 0: one per core.
    Results do not depend on it: each episode is a function of its seed."""
    progress: bool = True


def scene_options(args) -> tuple[str, ...]:
    if not 1 <= args.steps <= 3:
        raise UserError(f"--steps must be 1, 2 or 3, got {args.steps}")
    return (
        f"num_steps={args.steps},{args.steps}",
        f"push.enabled={str(args.push).lower()}",
        f"impossible_prob={1.0 if args.impossible else 0.0}",
        f"episode_s={args.episode_s}",
        *getattr(args, "option", ()),
    )


def assembly_config(args) -> AssemblyConfig:
    cfg = AssemblyConfig.from_args(
        args, coupled=args.ablation == "coupled", dual=args.ablation == "dual"
    )
    return dataclasses.replace(cfg, timings=args.faults.apply(cfg.timings, 0.02))


def _compositions(items):
    from physiflow.envs.g1.reach import parse_compositions

    return parse_compositions(items)


def _phrasings(path: Path | None):
    """``--instructions FILE`` -> (templates, joiners), or (None, None) for the scene's own."""
    if path is None:
        return None, None
    from physiflow.vla.policy import read_instructions

    templates, connectors = read_instructions(path)
    return templates, connectors or None


def run_eval(args: EvalArgs) -> dict:
    AssemblyConfig.from_args(args).check_paths()
    templates, connectors = _phrasings(args.instructions)
    result = evaluate(
        assembly_config(args),
        args.episodes,
        args.seed,
        scene_options(args),
        compositions=_compositions(args.compositions),
        templates=templates,
        connectors=connectors,
        events=args.events,
        progress=args.progress,
        workers=args.workers or len(os.sched_getaffinity(0)),
    )
    result.update(mode=args.mode, ablation=args.ablation, steps=args.steps, push=args.push)
    return result


@dataclass(frozen=True)
class RecordArgs:
    """Demonstrations on the free-standing G1: the scripted expert as System 1 over a
    System 0 checkpoint (fallen episodes dropped)."""

    out: Path
    episodes: int = 3000
    system0: Path | None = None
    """None: the scene's own (``checkpoints/system0-reach``, ``checkpoints/g1-wholebody``)."""
    seed: int = 1
    num_envs: int = 16
    compositions: tuple[str, ...] = ("train",)
    option: tuple[str, ...] = ()
    """Scene options PATH=VALUE on top of the recording's own, e.g. ``palm_frame=head``
    (the palms in the head camera's frame; kept with the dataset, and with what trains on it,
    so the hierarchy makes its scene the same way)."""
    instructions: Path | None = None
    """Instruction templates and joiners, one a line (the format of ``hierarchy eval
    --instructions``), instead of the scene's own: a wider set of phrasings to train on,
    e.g. ``benchmarks/instructions/reach_train_wide.txt``."""
    scene: Literal["g1-reach-standing", "g1-reach-wholebody"] = "g1-reach-standing"
    """``g1-reach-wholebody``: the table out of reach, the expert walking there, ``--system0``
    a ``g1-wholebody`` checkpoint; the action records the walk too."""


def run_record(args: RecordArgs) -> dict:
    from physiflow.hierarchy.demos import DEMO_OPTIONS, record_demos

    templates, connectors = _phrasings(args.instructions)
    return record_demos(
        args.out,
        args.episodes,
        args.system0 or SYSTEM0[args.scene],
        seed=args.seed,
        num_envs=args.num_envs,
        options=(*DEMO_OPTIONS, *args.option),
        compositions=_compositions(args.compositions),
        templates=templates,
        connectors=connectors,
        scene=args.scene,
    )


# -- the demo --------------------------------------------------------------------------------

DEMO_INSTRUCTION = "touch the red ball with your right hand, then raise your left arm"


@dataclass(frozen=True)
class DemoArgs:
    """The main job: Psi0's triple system from the shipped checkpoints, no training. A
    free-standing G1 carries out a two-step instruction while pushes hit its torso and
    System 2 stalls for a second; prints one JSON object and writes an MP4 (scene, head
    camera, the systems' timeline)."""

    out: Path = Path("runs/demo")
    seed: int = 20_000
    """The scene: 20000 is the first of the benchmark's held-out scenes (demonstrations were
    recorded from seed 1), and the default instruction's colour-hand pairs are of the
    training compositions."""
    instruction: str = DEMO_INSTRUCTION
    """Any instruction in the scene's language (one to three steps)."""
    stall2: tuple[float, float] = (1.0, 1.0)
    """System 2's injected stall: (start, duration) in seconds."""
    push: bool = True
    mode: Literal["sync", "latest", "ensemble", "rtc"] = "ensemble"
    assembly: Literal["psi0", "physiflow"] = "psi0"
    vla: Path | None = VLA
    """Psi0: None: the scripted expert as System 1 and an oracle System 2."""
    physiflow: Path = PHYSIFLOW
    system0: Path | None = None
    """None: the scene's own (``checkpoints/system0-reach``, ``checkpoints/g1-wholebody``)."""
    scene: Literal["g1-reach-standing", "g1-reach-wholebody"] = "g1-reach-standing"
    """``g1-reach-wholebody``: the table out of reach, ``--system0`` a ``g1-wholebody``
    checkpoint, and an instruction such as "walk to the table and touch the red ball with
    your right hand"."""
    video: bool = True
    progress: bool = True


def run_demo(args: DemoArgs) -> dict:
    from tqdm import tqdm

    from physiflow.hierarchy.assembly import Assembly, make_env, summarize, trained_options
    from physiflow.hierarchy.timeline import save

    text = args.instruction.strip()
    if not text:
        raise UserError("--instruction is empty; expected e.g. " + repr(DEMO_INSTRUCTION))
    cfg = AssemblyConfig.from_args(args)
    cfg.check_paths(" (the shipped checkpoints are in checkpoints/)")
    out, n = args.out, 1
    while (out / "result.json").exists():  # never overwrite an earlier demo
        n += 1
        out = args.out.with_name(f"{args.out.name}-{n}")
    out.mkdir(parents=True, exist_ok=True)
    scene = (f"push.enabled={str(args.push).lower()}", "episode_s=12", "num_steps=1,3")
    env = make_env((*scene, *trained_options(cfg)), args.seed, scene=cfg.scene)
    cfg = dataclasses.replace(cfg, timings=Faults(stall2=args.stall2).apply(cfg.timings, 0.02))
    assembly = Assembly(cfg, env)
    frames: list[np.ndarray] = []
    bar = tqdm(
        total=env.spec.max_episode_steps, desc="demo", unit="step", disable=not args.progress
    )

    def on_step(k: int, t: float) -> None:
        bar.update(1)
        if args.video and k % 2 == 0:  # 25 frames/s
            frames.append(_frame(env))

    episode = assembly.run(args.seed, on_step, instruction=text)
    bar.close()
    result = summarize([assembly.outcome(episode)])
    duration = episode.steps * env.spec.control_dt
    (out / "events.jsonl").write_text(
        "".join(
            json.dumps({"t": round(e.t, 4), "system": e.system, "kind": e.kind, **e.detail}) + "\n"
            for e in episode.events
        )
    )
    save(episode.events, duration, out / "timeline.png")
    result.update(
        instruction=text,
        success=episode.success,
        refused=episode.refused,
        system0_deadline_misses=int(
            np.sum(np.asarray(assembly.system0.seconds) > env.spec.control_dt)
        ),
        steps_done=[e.detail["step"] + 1 for e in episode.events if e.kind == "step_done"],
        stall2=list(args.stall2),
        timeline=str(out / "timeline.png"),
        events=str(out / "events.jsonl"),
    )
    if args.video and frames:
        result["video"] = str(_write_video(frames, episode, duration, out / "demo.mp4"))
    env.close()
    (out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def _frame(env) -> np.ndarray:
    scene = env.render_scene(0, size=256)
    head = env.camera_images(np.array([0]))[0]
    head = np.repeat(np.repeat(head, 256 // head.shape[0], 0), 256 // head.shape[1], 1)
    return np.concatenate([scene, head], axis=1)


def _write_video(frames, episode, duration: float, path: Path) -> Path:
    import imageio.v2 as imageio

    from physiflow.hierarchy.timeline import draw

    width = frames[0].shape[1]
    timeline, (x0, x1) = draw(episode.events, duration, width_px=width, height_px=160)
    timeline = timeline[:, :width]
    out = []
    for i, f in enumerate(frames):
        t = (2 * i + 1) * 0.02
        row = timeline.copy()
        x = int(round(x0 + (x1 - x0) * min(t / max(duration, 1e-9), 1.0)))
        row[:, max(0, x - 1) : x + 1] = (200, 0, 0)
        out.append(np.concatenate([f, row], axis=0))
    imageio.mimwrite(str(path), out, fps=25, macro_block_size=1)
    return path
