"""VLA heads side by side on g1-reach: OpenVLA-style action tokens, the pi0.5-style flow
expert, and both (L = CE + 10 L_flow), trained on the same data with the same time budget.

Sub-commands (results in ``benchmarks/results/vla_g1_reach.json``):

- ``record``: scripted-expert demonstrations of the ``train`` split (every colour x hand pair
  but red:left and blue:right) into ``runs/bench/vla/reach``.
- ``train --head H --minutes M``: ``physiflow train vla`` on that dataset for M minutes of
  this machine into ``runs/bench/vla/H`` (run again to resume a run cut short).
- ``eval [--only NAME ...]``: for every trained head and the shipped flow run
  (``training/vla-g1-reach-flow``, named ``flow-shipped``), closed-loop success over 100
  held-out scenes (new seeds, training compositions) and 100 episodes of the held-out
  compositions; chunk latency (median, p95, batch of one); action smoothness (mean squared
  jerk of the executed joint targets, rad^2/s^6). Writes the table and ``docs/vla_heads.png``.
- ``video``: a successful episode of the shipped run, scene view beside the head camera.
- ``ship``: the shipped run's latest checkpoint, inference-only, to
  ``checkpoints/vla-g1-reach-flow``.

    python benchmarks/vla_g1_reach.py record --episodes 4000
    OMP_NUM_THREADS=1 python benchmarks/vla_g1_reach.py train --head tokens --minutes 10
    python benchmarks/vla_g1_reach.py eval
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from physiflow.envs.g1.reach import SPLITS
from physiflow.rl.evaluate import evaluate

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "runs" / "bench" / "vla"
DATA = WORK / "reach"
RESULT = Path(__file__).parent / "results" / "vla_g1_reach.json"
HEADS = ("tokens", "flow", "both")
SHIPPED_RUN = ROOT / "training" / "vla-g1-reach-flow"
SHIPPED_NAME = "flow-shipped"
EVAL_SEED = 10_000


def record_demos(episodes: int) -> None:
    from physiflow.envs.g1.reach import ReachExpert
    from physiflow.il.record import record

    result = record(
        ReachExpert,
        "g1-reach",
        episodes,
        DATA,
        seed=0,
        num_envs=16,
        bind_to_env=True,
        env_kwargs={"compositions": SPLITS["train"]},
    )
    print(json.dumps(result))


def train(head: str, minutes: float, steps: int) -> None:
    from physiflow.vla.model import VLAConfig
    from physiflow.vla.train import VLATrainConfig, train_vla

    run = WORK / head
    if (run / "config.json").exists():
        cfg = VLATrainConfig(resume=run, steps=steps, minutes=minutes)
    else:
        cfg = VLATrainConfig(
            dataset=DATA, out=run, steps=steps, minutes=minutes, model=VLAConfig(head=head)
        )
    print(json.dumps(train_vla(cfg)))


class Recorder:
    """Wraps a VLA actor factory; keeps the executed actions of each env's first episode."""

    def __init__(self, factory):
        self.factory, self.episodes = factory, []

    def __call__(self, env):
        act = self.factory(env)
        actions = [[] for _ in range(env.num_envs)]
        started = np.zeros(env.num_envs, dtype=bool)
        done = np.zeros(env.num_envs, dtype=bool)
        self.episodes.append(actions)

        def step(obs):
            a = act(obs)
            fresh = env.elapsed == 0
            done[fresh & started] = True  # a second episode began
            started[fresh] = True
            for i in np.flatnonzero(~done):
                actions[i].append(a[i].copy())
            return a

        return step

    def mean_squared_jerk(self, dt: float) -> float:
        from physiflow.hierarchy.execution import mean_squared_jerk

        values = [mean_squared_jerk(np.stack(seq), dt) for b in self.episodes for seq in b if seq]
        return float(np.mean([v for v in values if v is not None]))


def evaluate_run(run: Path, episodes: int) -> dict:
    from physiflow.utils.checkpoint import latest_checkpoint, load_checkpoint
    from physiflow.vla.bench import chunk_latency
    from physiflow.vla.policy import load_vla, vla_actor

    c = load_checkpoint(latest_checkpoint(run / "checkpoints"))
    model, language = load_vla(c)
    out = {"run": str(run.relative_to(ROOT)), "step": c.meta["step"]}
    summary = (
        json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    )
    out["train_minutes"] = round(summary.get("wall_s", float("nan")) / 60, 1)
    out["parameters"] = sum(p.numel() for p in model.parameters())
    for name, split in (("held_out_scenes", "train"), ("held_out_compositions", "held-out")):
        rec = Recorder(vla_actor(model, language, c.meta))
        r = evaluate(
            rec,
            "g1-reach",
            episodes,
            seed=EVAL_SEED,
            max_parallel=50,
            bind_to_env=True,
            env_kwargs={"compositions": SPLITS[split]},
        )
        out[f"success_{name}"] = r["success_rate"]
        if name == "held_out_scenes":
            out["mean_squared_jerk"] = round(rec.mean_squared_jerk(0.02), 1)
        print(name, r["success_rate"], flush=True)
    from physiflow.envs import make

    env = make("g1-reach", num_envs=1, seed=EVAL_SEED)
    obs = env.reset()
    image = torch.from_numpy(env.camera_images()).permute(0, 3, 1, 2).float() / 255
    state = (obs["policy"] - np.asarray(c.meta["state_mean"])) / np.asarray(c.meta["state_std"])
    lang, mask = language(env.instructions)
    batch = {
        "image": image,
        "lang": lang,
        "lang_mask": mask,
        "state": torch.from_numpy(state).float(),
    }
    env.close()
    head = model.cfg.head
    with torch.no_grad():
        out["latency"] = {
            h: chunk_latency(model, batch, h, repeats=30 if h != "tokens" else 5)
            for h in (("tokens", "flow") if head == "both" else (head,))
        }
    return out


def eval_all(episodes: int, only: list[str] | None = None) -> None:
    """Every trained comparison run (runs/bench/vla/HEAD) and the shipped flow run."""
    results = json.loads(RESULT.read_text()) if RESULT.exists() else {}
    runs = {h: WORK / h for h in HEADS} | {SHIPPED_NAME: SHIPPED_RUN}
    for name, run in runs.items():
        if (run / "checkpoints").is_dir() and (not only or name in only):
            results[name] = evaluate_run(run, episodes)
            print(json.dumps({name: results[name]}), flush=True)
    RESULT.parent.mkdir(parents=True, exist_ok=True)
    RESULT.write_text(json.dumps(results, indent=2) + "\n")
    plot(results, ROOT / "docs" / "vla_heads.png")


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    heads = [h for h in (*HEADS, SHIPPED_NAME) if h in results]
    fig, (a, b, c) = plt.subplots(1, 3, figsize=(12, 3.8), dpi=120)
    x = np.arange(len(heads))
    for offset, key, label in (
        (-0.2, "success_held_out_scenes", "held-out scenes"),
        (0.2, "success_held_out_compositions", "held-out compositions"),
    ):
        a.bar(x + offset, [results[h][key] for h in heads], 0.4, label=label)
    labels = [
        f"{h}\n{results[h].get('train_minutes', '?')} min\n{results[h]['step']} steps"
        for h in heads
    ]
    a.set_ylim(0, 1.15)
    a.set_ylabel("success rate (100 episodes)")
    a.legend(fontsize=8, loc="upper left", ncol=2)
    a.set_title("closed-loop success", fontsize=10)
    # Each run's actions come from its flow expert unless it has only the token head.
    lat = [
        results[h]["latency"]["tokens" if h == "tokens" else "flow"]["chunk_latency_ms_median"]
        for h in heads
    ]
    b.bar(x, lat, 0.5, color="tab:gray")
    b.set_ylabel("ms per 50-step chunk (median, log)")
    b.set_title("chunk latency, batch of one", fontsize=10)
    c.bar(x, [results[h]["mean_squared_jerk"] for h in heads], 0.5, color="tab:green")
    c.set_ylabel("mean squared jerk, rad²/s⁶ (log)")
    c.set_title("smoothness of executed actions", fontsize=10)
    for ax in (a, b, c):
        ax.set_xticks(x, labels, fontsize=7)
        ax.grid(alpha=0.3, axis="y")
    for ax in (b, c):
        ax.set_yscale("log")
    fig.suptitle("g1-reach: action tokens vs flow matching vs both, same data and training minutes")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def video(run: Path, path: Path, tries: int = 10) -> None:
    import imageio.v2 as imageio

    from physiflow.envs import make
    from physiflow.utils.checkpoint import latest_checkpoint, load_checkpoint
    from physiflow.vla.policy import load_vla, vla_actor

    c = (
        load_checkpoint(latest_checkpoint(run / "checkpoints"))
        if (run / "checkpoints").is_dir()
        else load_checkpoint(run)
    )
    model, language = load_vla(c)
    for k in range(tries):  # the first successful episode
        env = make("g1-reach", num_envs=1, seed=EVAL_SEED + k)
        act = vla_actor(model, language, c.meta)(env)
        obs = env.reset()
        instruction = env.instructions[0]
        frames = []
        for _ in range(env.spec.max_episode_steps):
            scene = env.render_scene(0, 192)
            head = np.kron(env.render(0), np.ones((3, 3, 1), dtype=np.uint8))
            frames.append(np.concatenate([scene, head], axis=1))
            obs, _, term, trunc, info = env.step(act(obs))
            if term[0] or trunc[0]:
                break
        env.close()
        if info["success"][0]:
            path.parent.mkdir(parents=True, exist_ok=True)
            imageio.mimwrite(str(path), frames, fps=25, macro_block_size=1)
            print(
                json.dumps({"video": str(path), "instruction": instruction, "frames": len(frames)})
            )
            return
    raise SystemExit(f"no successful episode in {tries} tries")


def ship(run: Path, dst: Path) -> None:
    """The run's latest checkpoint, for inference: weights, config and meta in full; the
    trainer state cut to its step and training time (Adam's moments would triple the size;
    ``--resume`` the run directory itself to train on)."""
    from physiflow.utils.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint

    c = load_checkpoint(latest_checkpoint(run / "checkpoints"))
    trainer = {k: c.trainer[k] for k in ("step", "wall_s") if k in c.trainer}
    meta = {**c.meta, "inference_only": True, "trained_in": str(run.relative_to(ROOT))}
    save_checkpoint(
        dst.parent,
        dst.name,
        config=c.config,
        model=c.model,
        trainer=trainer,
        trainer_extra={},
        meta=meta,
        link_latest=False,
    )
    size = sum(f.stat().st_size for f in dst.iterdir()) / 1e6
    print(json.dumps({"shipped": str(dst), "step": c.meta["step"], "megabytes": round(size, 2)}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("--episodes", type=int, default=1500)
    t = sub.add_parser("train")
    t.add_argument("--head", choices=HEADS, required=True)
    t.add_argument("--minutes", type=float, required=True)
    t.add_argument("--steps", type=int, default=10**9)
    e = sub.add_parser("eval")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--only", nargs="*", help=f"runs to (re-)evaluate: {HEADS}, {SHIPPED_NAME}")
    sub.add_parser("plot", help="redraw docs/vla_heads.png from the result file")
    v = sub.add_parser("video")
    v.add_argument("--run", type=Path, default=SHIPPED_RUN)
    v.add_argument("--out", type=Path, default=ROOT / "docs" / "vla-g1-reach-flow.mp4")
    sh = sub.add_parser("ship")
    sh.add_argument("--run", type=Path, default=SHIPPED_RUN)
    sh.add_argument("--out", type=Path, default=ROOT / "checkpoints" / "vla-g1-reach-flow")
    args = ap.parse_args()
    if args.cmd == "record":
        record_demos(args.episodes)
    elif args.cmd == "train":
        train(args.head, args.minutes, args.steps)
    elif args.cmd == "eval":
        eval_all(args.episodes, args.only)
    elif args.cmd == "plot":
        plot(json.loads(RESULT.read_text()), ROOT / "docs" / "vla_heads.png")
    elif args.cmd == "ship":
        ship(args.run, args.out)
    else:
        video(args.run, args.out)


if __name__ == "__main__":
    main()
