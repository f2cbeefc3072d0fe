"""Psi_0's assembly and PhysiFlow's side by side, on the same seeds and suites.

``run`` evaluates both with ``benchmarks/triple_system.py``'s sections (the same scenes, seeds,
faults and System 0 for both; each section's JSON in ``results/triple_system/``, PhysiFlow's
suffixed ``_physiflow``); ``table`` reads what exists into ``results/assemblies.json`` and
prints the comparison: success, falls, completion time, each system's latency and its compute
per second of robot time, chunk-boundary jump, the arm targets' mean squared jerk, and what
each assembly's upper systems cost to train (from their runs' ``summary.json``).

    python benchmarks/assemblies.py run single twostep stalls delays
    python benchmarks/assemblies.py run walk   # the walking models; System 0 the student
    python benchmarks/assemblies.py table
    python benchmarks/assemblies.py video      # docs/assemblies.mp4: both on one episode
    python benchmarks/assemblies.py gap        # System 1's flow loss, prior's z vs posterior's
    python benchmarks/assemblies.py approach --episodes 30  # how near failed palms came
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
ROOT = HERE.parent
RESULTS = HERE / "results" / "triple_system"
ASSEMBLIES = ("psi0", "physiflow")
TRAINING = {
    "psi0": [
        ROOT / "training" / name
        for name in (
            "psi0-vla-wide-base",
            "psi0-vla-wide",
            "psi0-vla-clause",
            "psi0-vla-split",
            "psi0-vla-done-head",
            "psi0-vla-refuse",
        )
    ],
    "physiflow": [ROOT / "training" / "physiflow-siglip", ROOT / "training" / "physiflow-film"],
}
"""The runs that trained each assembly's System 2 and System 1."""
WALK = {
    "psi0": ROOT / "training" / "psi0-vla-walk-student3",
    "physiflow": ROOT / "training" / "physiflow-walk-student4",
}
"""The ``walk`` section's upper systems: each assembly's model continued on the walking scene's
demonstrations, whose actions carry the walk (the shipped ones send arm targets only, which
that scene refuses), the last of them recorded under the section's System 0, the shipped
student; ``--walk-vla`` / ``--walk-physiflow`` name others."""
WALK_TRAINING = {
    "psi0": [ROOT / "training" / f"psi0-vla-walk{k}" for k in ("", "-student", "-student3")],
    "physiflow": [
        ROOT / "training" / f"physiflow-walk{k}"
        for k in ("", "2", "3", "5", "-student", "-student2", "-student3")
    ],
}
"""The runs that continued them there (each from the one before)."""
ROWS = {
    "single": ("pushes_off", "pushes_on"),
    "twostep": ("train_compositions", "held_out_compositions", "unseen_phrasings"),
    "refusal": ("1_step", "2_step"),
    "stalls": (
        "none",
        "system2_stall_0.5s",
        "system2_stall_2s",
        "system2_stall_10s",
        "system2_crash",
        "none_first_20",
        "system1_stall_2s",
    ),
    "walk": ("pushes_off", "pushes_on", "two_touches", "two_touches_system2_stall_10s"),
}


def _result(section: str, assembly: str) -> dict | None:
    path = RESULTS / (section + ("_physiflow" if assembly == "physiflow" else "") + ".json")
    return json.loads(path.read_text()) if path.exists() else None


def _row(r: dict) -> dict:
    """The comparison's columns of one evaluation."""
    lat = r.get("latency", {})
    robot_s = max(r.get("sim_s", 0.0), 1e-9)
    compute = {
        f"{name}_compute_s_per_robot_s": round(v["p50_ms"] * v["calls"] / 1e3 / robot_s, 4)
        for name, v in lat.items()
        if v.get("calls")
    }
    return {
        "episodes": r["episodes"],
        "success": r["success_rate"],
        "refused": r.get("impossible_refused"),
        "falls": r["falls"],
        "mean_length_s": r["mean_length_s"],
        "chunk_jump_rad": r.get("chunk_jump_rad"),
        "arm_jerk_rad2_s6": r.get("arm_jerk_rad2_s6"),
        **{f"{name}_p50_ms": v["p50_ms"] for name, v in lat.items()},
        **compute,
    }


def _share(c: dict) -> str:
    if c["success"] is None:  # impossible instructions: what counts is the refusal
        return f"{c['refused']:.2f} refused"
    return f"{c['success']:.2f} success"


def _training_cost(runs: list[Path]) -> dict:
    out = {}
    for run in runs:
        summary = run / "summary.json"
        if summary.exists():
            s = json.loads(summary.read_text())
            out[run.name] = {"steps": s.get("final_step"), "wall_s": s.get("wall_s")}
    return out


def table() -> dict:
    result: dict = {
        "training": {a: _training_cost(TRAINING[a]) for a in ASSEMBLIES},
        "training_walk": {a: _training_cost(WALK_TRAINING[a]) for a in ASSEMBLIES},
    }
    for section, rows in ROWS.items():
        for row in rows:
            cells = {}
            for a in ASSEMBLIES:
                r = _result(section, a)
                if r is not None and row in r:
                    cells[a] = _row(r[row])
            if cells:
                result[f"{section}/{row}"] = cells
    delays = {}
    for a in ASSEMBLIES:
        r = _result("delays", a)
        if r is not None:
            delays[a] = {k: v["success_rate"] for k, v in r.items() if "success_rate" in v}
    result["delays_success"] = delays
    out = HERE / "results" / "assemblies.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(markdown(result))
    return result


def _cell(c: dict | None) -> str:
    if c is None:
        return "—"
    return f"{_share(c)}, {c['falls']} falls, {c['mean_length_s']:.1f} s"


def markdown(result: dict) -> str:
    """The comparison as the docs' table: one row per suite, one column per assembly."""
    lines = ["| suite | episodes (Ψ₀ / PhysiFlow) | Ψ₀ | PhysiFlow |", "|---|---|---|---|"]
    for key, cells in result.items():
        if "/" not in key:
            continue
        counts = sorted({c["episodes"] for c in cells.values()})
        n = " / ".join(str(c["episodes"]) for c in cells.values()) if len(counts) > 1 else counts[0]
        lines.append(
            f"| {key} | {n} | {_cell(cells.get('psi0'))} | {_cell(cells.get('physiflow'))} |"
        )
    return "\n".join(lines)


def video(seed: int = 20_000) -> Path:
    """``physiflow demo`` of each assembly on the same scene, instruction, pushes and System 2
    stall, the two videos side by side (Psi0 left, PhysiFlow right) in docs/assemblies.mp4."""
    import imageio.v2 as imageio
    import numpy as np

    clips = []
    for a in ASSEMBLIES:
        out = ROOT / "runs" / "assemblies-video" / a
        if (out / "result.json").exists():
            (out / "result.json").unlink()  # the demo never overwrites: this one is ours
        cmd = ["physiflow", "demo", "--assembly", a, "--seed", str(seed), "--out", str(out)]
        subprocess.run([*cmd, "--no-progress"], check=True)
        clips.append(imageio.mimread(str(out / "demo.mp4"), memtest=False))
    n = max(len(c) for c in clips)
    frames = [np.concatenate([c[min(i, len(c) - 1)] for c in clips], axis=1) for i in range(n)]
    path = ROOT / "docs" / "assemblies.mp4"
    imageio.mimwrite(str(path), frames, fps=25, macro_block_size=1)
    print(f"wrote {path} ({n} frames)")
    return path


def approach(checkpoint: Path, episodes: int = 30, seed: int = 30_000) -> dict:
    """PhysiFlow's single-step episodes (validation scenes from ``seed``): in each failed one,
    the named palm's closest approach to its target and its distance at the end (metres)."""
    import numpy as np

    from physiflow.hierarchy.assembly import Assembly, make_env, upper_options
    from physiflow.hierarchy.commands import EvalArgs, assembly_config, scene_options

    args = EvalArgs(assembly="physiflow", physiflow=checkpoint, episode_s=6.0, seed=seed)
    cfg = assembly_config(args)
    env = make_env((*scene_options(args), *upper_options(cfg)), seed)
    assembly = Assembly(cfg, env)
    failed = []
    for i in range(episodes):
        distance: list[float] = []

        def on_step(k: int, t: float, distance=distance) -> None:
            distance.append(float(env.target_distance()[0]))

        episode = assembly.run(seed + i, on_step)
        if not episode.success and distance:
            failed.append({"seed": seed + i, "closest_m": min(distance), "end_m": distance[-1]})
    closest = np.array([f["closest_m"] for f in failed])
    end = np.array([f["end_m"] for f in failed])
    result = {
        "episodes": episodes,
        "failed": len(failed),
        "closest_median_m": round(float(np.median(closest)), 3) if failed else None,
        "came_within_5cm": int((closest < 0.05).sum()),
        "ended_2cm_farther": int((end > closest + 0.02).sum()),
        "per_episode": failed,
    }
    print(json.dumps({k: v for k, v in result.items() if k != "per_episode"}))
    return result


def _keep(name: str, checkpoint: Path, result: dict) -> None:
    """``result`` as the entry of ``checkpoint`` in ``results/name`` (one entry per checkpoint
    measured)."""
    path = HERE / "results" / name
    known = json.loads(path.read_text()) if path.exists() else {}
    known[str(checkpoint)] = result
    path.write_text(json.dumps(known, indent=1) + "\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("action", choices=("run", "table", "video", "gap", "approach"))
    p.add_argument("sections", nargs="*", default=["single", "twostep", "stalls", "delays"])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument(
        "--assembly",
        choices=ASSEMBLIES,
        action="append",
        help="run only this assembly (repeatable; default both): the virtual clock is "
        "deterministic, so the other's results from the same seeds stand",
    )
    p.add_argument("--physiflow", type=Path, default=ROOT / "checkpoints" / "physiflow")
    p.add_argument("--dataset", type=Path, default=ROOT / "data" / "reach-standing-plan")
    p.add_argument("--walk-vla", type=Path, default=WALK["psi0"])
    p.add_argument("--walk-physiflow", type=Path, default=WALK["physiflow"])
    p.add_argument("--workers", type=int, default=0, help="per evaluation (0: one per core)")
    a = p.parse_args()
    if a.action == "gap":
        from physiflow.motion.train import latent_gap

        result = latent_gap(a.physiflow, a.dataset)
        print(json.dumps(result))
        _keep("physiflow_gap.json", a.physiflow, result)
        return
    if a.action == "approach":
        _keep("physiflow_approach.json", a.physiflow, approach(a.physiflow, a.episodes))
        return
    if a.action == "video":
        video()
        return
    if a.action == "run":
        for section in a.sections:
            for assembly in a.assembly or ASSEMBLIES:
                cmd = [sys.executable, str(HERE / "triple_system.py"), section]
                cmd += ["--assembly", assembly, "--episodes", str(a.episodes)]
                cmd += ["--workers", str(a.workers)]
                if section == "walk" and assembly == "psi0":
                    cmd += ["--vla", str(a.walk_vla)]
                elif section == "walk":
                    cmd += ["--physiflow", str(a.walk_physiflow)]
                subprocess.run(cmd, check=True)
    table()


if __name__ == "__main__":
    main()
