"""The triple-system hierarchy on the free-standing G1 (Psi_0's assembly, or PhysiFlow's with
``--assembly physiflow``): every number of ``docs/results/hierarchy.md``, one section at a
time, each into ``benchmarks/results/triple_system/<section>[_physiflow or _TAG].json``; ``plot``
draws the figures from them; ``benchmarks/assemblies.py`` sets the two side by side.

Sections (all under the virtual clock unless named ``real``):

- ``single``: 100 held-out single-step scenes, pushes off and on.
- ``twostep``: 100 two-step episodes (training compositions), 100 of the held-out
  compositions, 100 with instruction phrasings the model never saw
  (``benchmarks/instructions/reach_unseen.txt``).
- ``refusal``: 100 impossible instructions (absent colours, unknown actions; one and two
  steps).
- ``stalls``: System 2 stalls of 0.5, 1, 2, 5 and 10 s and a System 2 crash (50 two-step
  episodes each, pushes off), and System 1 stalls of 0.5, 1 and 2 s (20 each): falls,
  success and how much later the instruction was done than without the fault.
- ``walk``: walk-to-reach, the table out of reach (``g1-reach-wholebody``): 100 touch
  episodes with pushes off and on under the whole-body System 0 (``--wholebody``), 20 with
  System 1 stalled 2 s while the robot walks, 20 two-touch episodes with System 2 stalled
  10 s or crashed, and (``--scripted``) 100 under the standing scene's System 0.
- ``expert``: what the scripted expert's walk-to-reach demonstrations carry beyond the scene:
  the size of its integral palm correction at the touch, and how far the real palm is from
  where its planned arm pose puts it, with the scene's domain randomisation and without.
- ``delays``: success and chunk-boundary jump against System 1's delay d in {0, 1, 2, 5, 10,
  20} control steps for the four execution modes (20 single-step episodes each).
- ``ablations``: the triple system, the dual system (no System 0) and the coupled loop under
  the same System 1 delays, pushes on: fall rates.
- ``real``: 10 minutes with all three systems live (one process each), and the virtual
  clock's speed on the same episodes.

    python benchmarks/triple_system.py single
    python benchmarks/triple_system.py plot

Each condition of a section is kept in ``<section>.partial.json`` as it finishes; an
interrupted section, run again with the same settings, continues from there. With
``--only-missing``, a finished section runs only the conditions its result lacks.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from physiflow.hierarchy.commands import EvalArgs, Faults, run_eval

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results" / "triple_system"
UNSEEN = Path(__file__).parent / "instructions" / "reach_unseen.txt"
SEED = 20_000  # held-out scenes: demonstrations were recorded from seed 1


SCRIPTED = False
COMMON: dict = {}
"""Set from the command line: the VLA checkpoint and the number of worker processes."""
PARTIAL: dict = {}
"""The finished conditions of the section being run, by label, and the file that keeps them
(``<section>.partial.json``), so that an interrupted section continues where it stopped."""

# What a condition's result depends on; a partial file made with other values is refused.
DEFAULTS = {"seed": SEED, "wholebody": "checkpoints/g1-wholebody"}
"""Values of settings that results files made before the setting existed did not record."""
RESUME_KEYS = (
    "section",
    "episodes",
    "stall_episodes",
    "delay_episodes",
    "mode",
    "scripted",
    "vla",
    "assembly",
    "physiflow",
    "seed",
    "wholebody",
)


def _eval(label: str, **kw) -> dict:
    rows = PARTIAL.get("rows")
    if rows is not None and label in rows:
        print(f"kept from {PARTIAL['source']}: {label}", flush=True)
        return rows[label]
    kw = {**COMMON, **kw}
    if SCRIPTED:
        kw["vla"] = None
    args = EvalArgs(**{"seed": SEED, "progress": False, **kw})
    start = time.perf_counter()
    result = run_eval(args)
    result["wall_s"] = round(time.perf_counter() - start, 1)
    result["sim_s"] = round(result["mean_length_s"] * result["episodes"], 1)
    result["label"] = label
    print(json.dumps(result), flush=True)
    if rows is not None:
        rows[label] = result
        _write(PARTIAL["path"], {"args": PARTIAL["args"], "rows": rows})
    return result


def _write(path: Path, obj: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    tmp.replace(path)


def _resume(path: Path, args: dict, finished: Path | None) -> None:
    """Load the conditions an interrupted run of the same section and settings finished, or,
    with no interrupted run, those of the section's ``finished`` result if it was made with
    the same settings (so that a condition added to a section runs alone)."""
    PARTIAL.update(path=path, args=args, rows={}, source=path.name, kept_date=None)
    if not path.exists():
        if finished is not None and finished.exists():
            done = json.loads(finished.read_text())
            made = {k: str(done["args"].get(k, DEFAULTS.get(k))) for k in args}
            if made == args:
                PARTIAL["source"] = finished.name
                PARTIAL["kept_date"] = done.get("date")
                PARTIAL["rows"] = {
                    v["label"]: {k: x for k, x in v.items() if k != "delay_vs_no_fault_s"}
                    for v in done.values()
                    if isinstance(v, dict) and "label" in v
                }
        return
    kept = json.loads(path.read_text())
    if kept["args"] != args:
        diff = {k: (kept["args"].get(k), v) for k, v in args.items() if kept["args"].get(k) != v}
        raise SystemExit(
            f"{path} was made with other settings {diff} (kept, new): run with the same "
            "settings to continue it, or delete it to start over"
        )
    PARTIAL["rows"] = kept["rows"]


def single(a) -> dict:
    return {
        "pushes_off": _eval("single, pushes off", episodes=a.episodes, mode=a.mode, episode_s=6.0),
        "pushes_on": _eval(
            "single, pushes on", episodes=a.episodes, push=True, mode=a.mode, episode_s=6.0
        ),
    }


def twostep(a) -> dict:
    kw = {"episodes": a.episodes, "steps": 2, "episode_s": 10.0, "mode": a.mode}
    return {
        "train_compositions": _eval("two steps", compositions=("train",), **kw),
        "held_out_compositions": _eval("two steps, held out", compositions=("held-out",), **kw),
        "unseen_phrasings": _eval(
            "two steps, unseen phrasings", compositions=("train",), instructions=UNSEEN, **kw
        ),
    }


def refusal(a) -> dict:
    n = a.episodes // 2
    return {
        f"{s}_step": _eval(f"impossible, {s} step", episodes=n, steps=s, impossible=True)
        for s in (1, 2)
    }


def stalls(a) -> dict:
    n = a.stall_episodes
    kw = {"episodes": n, "steps": 2, "mode": a.mode}
    out = {"none": _eval("no fault", episode_s=24.0, **kw)}
    for s in (0.5, 1.0, 2.0, 5.0, 10.0):
        out[f"system2_stall_{s:g}s"] = _eval(
            f"System 2 stall {s:g} s", episode_s=24.0, faults=Faults(stall2=(0.5, s)), **kw
        )
    out["system2_crash"] = _eval("System 2 crash", episode_s=24.0, faults=Faults(crash2=0.5), **kw)
    kw1 = {**kw, "episodes": a.delay_episodes}
    # System 1's stalls run on the first ``delay_episodes`` scenes: their delay is measured
    # against those scenes without a fault, not against all of them.
    out1 = {"none": _eval(f"no fault, first {kw1['episodes']}", episode_s=24.0, **kw1)}
    for s in (0.5, 1.0, 2.0):
        out1[f"system1_stall_{s:g}s"] = _eval(
            f"System 1 stall {s:g} s", episode_s=24.0, faults=Faults(stall1=(0.5, s)), **kw1
        )
    for rows in (out, out1):
        base = rows["none"]["mean_length_s"]
        for v in rows.values():
            v["delay_vs_no_fault_s"] = round(v["mean_length_s"] - base, 3)
    out[f"none_first_{kw1['episodes']}"] = out1.pop("none")
    return {**out, **out1}


def walk(a) -> dict:
    """Walk-to-reach: the table 0.4 m beyond the palms' reach, touch instructions only ("walk
    to the table and touch the red ball with your left hand" among the phrasings), System 0
    the whole-body controller (``--wholebody``). Pushes off; pushes on, every 0.5-2 s (the
    usual 3-6 s would mostly come after the episode is over); System 1 stalled while the
    robot walks; System 2 stalled 10 s or crashed in two-touch episodes (where System 2
    must move the step on); and, with the scripted stack, the standing scene's System 0,
    which cannot walk, on the same far tables."""
    kw = {
        "episodes": a.episodes,
        "mode": a.mode,
        "episode_s": 12.0,
        "scene": "g1-reach-wholebody",
        "system0": a.wholebody,
        "option": ("task_weights=1,0,0",),
    }
    few = {**kw, "episodes": a.delay_episodes}
    two = {**few, "steps": 2, "episode_s": 24.0}
    out = {
        "pushes_off": _eval("walk to reach, pushes off", **kw),
        "pushes_on": _eval(
            "walk to reach, pushes every 0.5-2 s",
            push=True,
            **{**kw, "option": (*kw["option"], "push.interval_s=0.5,2")},
        ),
        "system1_stall_2s": _eval(
            "walk to reach, System 1 stall 2 s", faults=Faults(stall1=(0.5, 2.0)), **few
        ),
        "two_touches": _eval("walk to reach, two touches", **two),
        "two_touches_system2_stall_10s": _eval(
            "walk to reach, two touches, System 2 stall 10 s",
            faults=Faults(stall2=(0.5, 10.0)),
            **two,
        ),
        "two_touches_system2_crash": _eval(
            "walk to reach, two touches, System 2 crash", faults=Faults(crash2=0.5), **two
        ),
    }
    if SCRIPTED:  # (what the scene asks of System 0, whatever the upper systems)
        standing = {**kw, "scene": "g1-reach-standing"}
        standing["option"] = (*kw["option"], "table_distance=0.4")
        standing.pop("system0")
        out["standing_system0"] = _eval("walk to reach, the standing System 0", **standing)
    return out


def expert(a) -> dict:
    """What the scripted expert's demonstrations ask a learned System 1 to reproduce on
    walk-to-reach, at the touch (or the episode's end): the size of ``ReachExpert``'s integral
    palm correction (capped at 6 cm); the distance between the palm where the expert's
    planned arm pose puts it (kinematics at the measured body) and the real palm; and the
    largest joint's gap between that pose and the real arm, between System 0's commanded arm
    targets (the executor's rows) and the expert's newest targets, and between the real arm
    and its command. With the scene's domain randomisation and without; scripted upper
    systems over the whole-body System 0 executed by ``--mode``, pushes off, ``--episodes``
    scenes in one process."""
    return {
        "randomised": _expert_touches(a, ()),
        "not_randomised": _expert_touches(a, ("randomization.enabled=false",)),
    }


def _expert_touches(a, options: tuple[str, ...]) -> dict:
    from physiflow.hierarchy.assembly import Assembly, make_env, upper_options
    from physiflow.hierarchy.commands import assembly_config, scene_options

    args = EvalArgs(
        vla=None,
        seed=a.seed,
        mode=a.mode,
        episode_s=12.0,
        scene="g1-reach-wholebody",
        system0=a.wholebody,
        option=("task_weights=1,0,0", *options),
    )
    cfg = assembly_config(args)
    env = make_env((*scene_options(args), *upper_options(cfg)), a.seed, scene=args.scene)
    asm = Assembly(cfg, env)
    s1 = asm.system1.role
    exp, dt = s1.expert, env.spec.control_dt
    plan, newest, last = exp.plan, {}, {}

    def keep_targets(*args, **kw):  # the expert's newest PD targets, beside its poses
        poses, newest["targets"] = plan(*args, **kw)
        return poses, newest["targets"]

    def on_step(k, t):
        if s1.poses is None:
            return
        j = min(int(round((t - s1.t0) / dt)), s1.horizon - 1)
        pose, hand, q = s1.poses[j], env.hand[0], env.sim.qpos[0].copy()
        arm, command = q[exp.qadr] - exp.default, env.arm_now[0]  # (what System 0 was given)
        exp._pose(q, pose)
        planned = exp.data.site_xpos[exp.site[hand]]
        last.update(
            correction_cm=100 * float(np.linalg.norm(exp.bias[0])),
            pose_gap_cm=100 * float(np.linalg.norm(planned - env.palms()[hand][0])),
            joint_gap_rad=float(np.abs(pose - arm).max()),
            command_gap_rad=float(np.abs(command - newest["targets"][j]).max()),
            tracking_gap_rad=float(np.abs(command - arm).max()),
        )

    exp.plan = keep_targets
    rows = []
    for seed in range(a.seed, a.seed + a.episodes):
        last.clear()
        ep = asm.run(seed, on_step)
        rows.append({"seed": seed, "success": bool(ep.success), **last})
        print(json.dumps(rows[-1]), flush=True)
    touched = [r for r in rows if r["success"]]
    keys = [k for k in rows[0] if k not in ("seed", "success")]
    return {
        "episodes": len(rows),
        "success_rate": len(touched) / len(rows),
        **{f"median_{k}": float(np.median([r[k] for r in touched])) for k in keys},
        "correction_at_cap": float(np.mean([r["correction_cm"] > 5.95 for r in touched])),
        "rows": rows,
    }


def delays(a) -> dict:
    out = {}
    for mode in ("sync", "latest", "ensemble", "rtc"):
        for d in (0, 1, 2, 5, 10, 20):
            out[f"{mode}_d{d}"] = _eval(
                f"{mode}, d={d}",
                episodes=a.delay_episodes,
                mode=mode,
                faults=Faults(delay1=d),
                episode_s=6.0,
            )
    return out


def ablations(a) -> dict:
    out = {}
    for d in (2, 5, 10):
        for name in ("none", "dual", "coupled"):
            out[f"{name}_d{d}"] = _eval(
                f"{name}, d={d}",
                episodes=a.delay_episodes,
                push=True,
                ablation=name,
                faults=Faults(delay1=d),
                mode=a.mode,
                episode_s=6.0,
            )
    return out


def real(a) -> dict:
    from physiflow.hierarchy.real import RealArgs, run_real

    upper = {"assembly": a.assembly, "vla": a.vla, "physiflow": a.physiflow}
    result = run_real(RealArgs(**upper, minutes=a.minutes, seed=a.seed, mode=a.mode))
    print(json.dumps(result), flush=True)
    virtual = _eval("virtual, same episodes", episodes=result["episodes"], mode=a.mode)
    # Simulated seconds per wall-clock second of the whole evaluation, worker start-up included.
    result["virtual_speed_x_real_time"] = round(virtual["sim_s"] / max(virtual["wall_s"], 1e-9), 2)
    result["virtual_workers"] = a.workers or len(os.sched_getaffinity(0))
    result["virtual_success_rate"] = virtual["success_rate"]
    n, p = virtual["episodes"], virtual["success_rate"]
    half = 1.96 * np.sqrt(max(p * (1 - p), 1e-9) / max(n, 1))
    result["virtual_95ci"] = [round(max(0.0, p - half), 3), round(min(1.0, p + half), 3)]
    crash = run_real(
        RealArgs(**upper, minutes=0.5, seed=a.seed + 500, mode=a.mode, steps=2, crash2=1.0)
    )
    print(json.dumps(crash), flush=True)
    result["system2_process_killed"] = crash
    return result


def plot(a) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suffix = "_scripted" if a.scripted else ""
    suffix += f"_{a.tag}" if a.tag else ("_physiflow" if a.assembly == "physiflow" else "")
    path = RESULTS / f"delays{suffix}.json"
    if not path.exists():
        raise SystemExit(
            f"{path} is missing: run `python benchmarks/triple_system.py delays` with the same "
            "flags"
        )
    res = json.loads(path.read_text())
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    ds = (0, 1, 2, 5, 10, 20)
    for mode in ("sync", "latest", "ensemble", "rtc"):
        axes[0].plot(ds, [res[f"{mode}_d{d}"]["success_rate"] for d in ds], "o-", label=mode)
        jump = [res[f"{mode}_d{d}"]["chunk_jump_rad"] or 0.0 for d in ds]
        axes[1].plot(ds, jump, "o-", label=mode)
    axes[0].set(xlabel="System 1 delay (control steps)", ylabel="success rate", ylim=(0, 1.02))
    axes[1].set(xlabel="System 1 delay (control steps)", ylabel="chunk-boundary jump (rad)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    out = ROOT / "docs" / f"hierarchy_delays{suffix}.png"
    fig.savefig(out, dpi=120)
    return {"plot": str(out)}


SECTIONS = {
    f.__name__: f
    for f in (single, twostep, refusal, stalls, walk, expert, delays, ablations, real, plot)
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("section", choices=sorted(SECTIONS))
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--stall-episodes", type=int, default=50)
    p.add_argument("--delay-episodes", type=int, default=20)
    p.add_argument("--mode", default="ensemble")
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument(
        "--scripted",
        action="store_true",
        help="the scripted expert as System 1 and the env's step as System 2 (results *_scripted)",
    )
    p.add_argument("--vla", type=Path, default=Path("checkpoints/psi0-vla"))
    p.add_argument(
        "--assembly",
        choices=("psi0", "physiflow"),
        default="psi0",
        help="whose System 2 and System 1 (results of physiflow's: *_physiflow)",
    )
    p.add_argument("--physiflow", type=Path, default=Path("checkpoints/physiflow"))
    p.add_argument(
        "--wholebody",
        type=Path,
        default=Path("checkpoints/g1-wholebody"),
        help="walk: the whole-body System 0 (a g1-wholebody checkpoint)",
    )
    p.add_argument(
        "--workers", type=int, default=0, help="evaluation processes (default: one per core)"
    )
    p.add_argument(
        "--seed",
        type=int,
        default=SEED,
        help=f"the first scene's seed (default {SEED}; another gives other held-out scenes, "
        "results *_seedN, e.g. to confirm a checkpoint chosen on the default ones)",
    )
    p.add_argument(
        "--tag",
        help="the results file's suffix instead of the assembly's, for a checkpoint other than "
        "the shipped one (e.g. --physiflow training/physiflow-goal --tag physiflow-goal)",
    )
    p.add_argument(
        "--only-missing",
        action="store_true",
        help="keep the conditions of the section's finished result (made with the same settings "
        "and checkpoints) and run only those it lacks",
    )
    a = p.parse_args()
    global SCRIPTED
    SCRIPTED = a.scripted
    COMMON.update(
        vla=a.vla, workers=a.workers, assembly=a.assembly, physiflow=a.physiflow, seed=a.seed
    )
    name = a.section + ("_scripted" if a.scripted else "")
    if a.tag:
        name += f"_{a.tag}"
    elif a.assembly == "physiflow":
        name += "_physiflow"
    name += f"_seed{a.seed}" if a.seed != SEED else ""
    partial = RESULTS / f"{name}.partial.json"
    if a.section not in ("plot", "real"):
        RESULTS.mkdir(parents=True, exist_ok=True)
        args = {k: str(v) for k, v in vars(a).items() if k in RESUME_KEYS}
        _resume(partial, args, RESULTS / f"{name}.json" if a.only_missing else None)
    result = SECTIONS[a.section](a)
    if a.section != "plot":
        meta = {"args": vars(a), "date": time.strftime("%Y-%m-%d %H:%M")}
        if PARTIAL.get("kept_date"):  # --only-missing: when the kept conditions ran
            meta["kept_conditions_date"] = PARTIAL["kept_date"]
        _write(RESULTS / f"{name}.json", {**meta, **result})
        partial.unlink(missing_ok=True)


if __name__ == "__main__":
    main()
