"""``physiflow hierarchy calibrate``: a learned System 2's refusal threshold, chosen on
validation scenes.

System 2 refuses an instruction when the mean of its first refusal votes exceeds a threshold
(``StepDecider``). A refuse head's probabilities are not calibrated: trained on one scene's
demonstrations, one in ten of them impossible, the same head can sit above 0.5 on a feasible
instruction it sees from afar. Calibration asks the head on ``episodes`` feasible and
``episodes`` impossible validation scenes (seeds of their own, not the evaluation's), at the
robot's start pose, for the votes the decider reads; runs the decider on them at every
candidate threshold; and keeps the one that maximises the refused share of impossible
instructions minus that of feasible ones (Youden's J; on a tie, the candidate nearest 0.5).
``--write`` stores it, with what it was measured on, in the checkpoint's ``meta.json``,
which both assemblies read (``UpperModel.refuse_threshold``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from physiflow.errors import UserError
from physiflow.utils.checkpoint import write_json_atomic

CANDIDATES = tuple(round(0.05 * k, 2) for k in range(2, 20))
"""Thresholds tried: 0.10, 0.15, ..., 0.95."""


@dataclass(frozen=True)
class CalibrateArgs:
    """Choose a learned System 2's refusal threshold on validation scenes (feasible and
    impossible instructions at the start pose); ``--write`` stores it in the checkpoint."""

    assembly: Literal["psi0", "physiflow"] = "psi0"
    vla: Path = Path("checkpoints/psi0-vla")
    """Psi0: the VLA checkpoint whose System 2 is calibrated."""
    physiflow: Path = Path("checkpoints/physiflow")
    """PhysiFlow: the CVAE / latent-flow checkpoint whose System 2 is calibrated."""
    scene: Literal["g1-reach-standing", "g1-reach-wholebody"] = "g1-reach-standing"
    episodes: int = 100
    """Scenes of each kind (feasible, impossible)."""
    seed: int = 50_000
    """The first validation seed: keep it apart from the evaluation's (10000, 20000)."""
    steps: int = 1
    """Steps per instruction (1-3), as in ``hierarchy eval``."""
    option: tuple[str, ...] = ()
    """Scene options PATH=VALUE, as in ``hierarchy eval``."""
    write: bool = False
    """Store the chosen threshold in the checkpoint's ``meta.json``."""
    progress: bool = True


def decided_refusal(votes: list[float], threshold: float, calls: int) -> bool:
    """Whether ``StepDecider`` refuses on these votes (one per System 2 call) at ``threshold``."""
    from physiflow.hierarchy.psi0 import StepDecider

    d = StepDecider(refuse_calls=calls, refuse_threshold=threshold)
    for k, p in enumerate(votes):
        d.update(0.1 * k, 0.0, p, 1)
    return d.refused is not None


def choose_threshold(
    feasible: list[list[float]], impossible: list[list[float]], calls: int = 3
) -> dict:
    """The candidate threshold of largest J = refused(impossible) - refused(feasible), with
    each candidate's two rates."""
    if not feasible or not impossible:
        raise UserError("calibration needs votes on feasible and on impossible scenes")
    rows = []
    for th in CANDIDATES:
        wrong = float(np.mean([decided_refusal(v, th, calls) for v in feasible]))
        right = float(np.mean([decided_refusal(v, th, calls) for v in impossible]))
        rows.append({"threshold": th, "refused_feasible": wrong, "refused_impossible": right})
    best = max(
        rows,
        key=lambda r: (r["refused_impossible"] - r["refused_feasible"], -abs(r["threshold"] - 0.5)),
    )
    return {"threshold": best["threshold"], "candidates": rows}


def refusal_votes(system2, env, seed: int, calls: int, period: float) -> list[float]:
    """System 2's refusal answers on the scene of ``seed`` at the start pose, one per call,
    with its own decision held off so that every call is asked as in the deciding window."""
    from physiflow.hierarchy.psi0 import observe

    env.reset(seed=seed)
    system2.reset()
    system2.decider.refuse_threshold = math.inf  # keep collecting votes
    votes = []
    for k in range(calls):
        obs = observe(env, image=True)
        obs["t"] = k * period
        system2(obs)
        votes.append(float(system2.last["p_refuse"]))
    return votes


def run_calibrate(args: CalibrateArgs) -> dict:
    from tqdm import tqdm

    from physiflow.hierarchy.assembly import ASSEMBLY_TIMINGS, make_env, upper_systems
    from physiflow.hierarchy.commands import EvalArgs, scene_options
    from physiflow.utils.loaders import resolve_checkpoint

    checkpoint = args.vla if args.assembly == "psi0" else args.physiflow
    if not Path(checkpoint).exists():
        raise UserError(f"{checkpoint} does not exist: give a trained {args.assembly} checkpoint")
    if args.episodes < 1:
        raise UserError(f"--episodes {args.episodes}: expected at least 1 scene of each kind")
    period = ASSEMBLY_TIMINGS[args.assembly]().system2.period_s
    votes = {}
    for kind, impossible in (("feasible", False), ("impossible", True)):
        scene = EvalArgs(steps=args.steps, impossible=impossible, option=tuple(args.option))
        options = (*scene_options(scene), *upper_options_for(args.assembly, checkpoint))
        env = make_env(options, args.seed, scene=args.scene)
        s2, _ = upper_systems(args.assembly, checkpoint, env.spec.control_dt, env=env)
        calls = s2.decider.refuse_calls
        seeds = range(args.seed, args.seed + args.episodes)
        bar = tqdm(seeds, desc=f"calibrate {kind}", disable=not args.progress)
        votes[kind] = [refusal_votes(s2, env, s, calls, period) for s in bar]
        env.close()
    result = choose_threshold(votes["feasible"], votes["impossible"], calls)
    default = next(r for r in result["candidates"] if r["threshold"] == 0.5)
    chosen = next(r for r in result["candidates"] if r["threshold"] == result["threshold"])
    result.update(
        checkpoint=str(checkpoint),
        scene=args.scene,
        seed=args.seed,
        episodes=args.episodes,
        steps=args.steps,
        at_default=default,
        at_chosen=chosen,
    )
    if args.write:
        result["written"] = str(write_threshold(resolve_checkpoint(checkpoint), result))
    return result


def write_threshold(checkpoint_dir: Path, result: dict) -> Path:
    """Store ``result``'s threshold, with what it was measured on, in the checkpoint's
    ``meta.json`` (every other key kept; written whole or not at all)."""
    meta_path = Path(checkpoint_dir) / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["refuse_threshold"] = result["threshold"]
    keys = ("scene", "seed", "episodes", "steps", "at_default", "at_chosen")
    meta["refuse_calibration"] = {k: result[k] for k in keys if k in result}
    write_json_atomic(meta_path, meta)
    return meta_path


def upper_options_for(name: str, checkpoint: Path) -> tuple[str, ...]:
    """The scene options the upper systems were trained with (``palm_frame``...)."""
    from physiflow.hierarchy.assembly import AssemblyConfig, trained_options

    kw = {"vla": checkpoint} if name == "psi0" else {"physiflow": checkpoint}
    return trained_options(AssemblyConfig(name=name, **kw))
