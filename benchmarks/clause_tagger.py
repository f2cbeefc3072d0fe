"""How well a VLA's clause tagger (``--split-clauses``) cuts instructions into their steps:
instructions composed from an instructions file's templates and joiners, for the training
and the held-out (colour, hand) pairs, each split by the tagger and compared clause by
clause with the parts it was composed from (letters and spaces compared, punctuation not).
Writes ``results/triple_system/clause_tagger[_MODEL].json``.

    python benchmarks/clause_tagger.py --vla runs/psi0-vla-split
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

from physiflow.envs.g1.reach import HANDS, SPLITS
from physiflow.utils.loaders import load_policy
from physiflow.vla.language import split_instruction
from physiflow.vla.policy import read_instructions

HERE = Path(__file__).parent
FILES = (HERE / "instructions" / "reach_train_wide.txt", HERE / "instructions" / "reach_unseen.txt")


def normal(text: str) -> str:
    return " ".join(re.findall(r"[a-z]+", text.lower()))


def compose(path: Path, pairs, steps: int, n: int, rng: np.random.Generator):
    """``n`` instructions of ``steps`` steps from the file's templates and joiners, each with
    the clauses it was made of; touches and points name a (colour, hand) of ``pairs``."""
    templates, joiners = read_instructions(path)
    kinds = sorted(templates)
    pairs = sorted(pairs)
    out = []
    for _ in range(n):
        parts = []
        for _ in range(steps):
            kind = kinds[rng.integers(len(kinds))]
            t = templates[kind][rng.integers(len(templates[kind]))]
            color, hand = pairs[rng.integers(len(pairs))]
            if kind == "raise":
                hand = HANDS[rng.integers(2)]
            parts.append(t.format(color=color, hand=hand))
        joiner = joiners[steps][rng.integers(len(joiners[steps]))]
        out.append((joiner.format(*parts), parts))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vla", type=Path, required=True)
    p.add_argument("--instructions", type=Path, nargs="*", default=list(FILES))
    p.add_argument("--per-suite", type=int, default=200, help="instructions per suite")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    loaded = load_policy(a.vla)
    if not hasattr(loaded.model, "tag_out"):
        raise SystemExit(f"{a.vla} has no clause tagger (train it with --split-clauses)")
    rng = np.random.default_rng(a.seed)
    result: dict = {"vla": str(a.vla), "per_suite": a.per_suite, "suites": {}}
    print("| instructions | pairs | steps | split exactly | right number of steps |")
    print("|---|---|---|---|---|")
    for path in a.instructions:
        for split in ("train", "held-out"):
            for steps in (2, 3):
                exact = count = 0
                wrong = []
                for text, parts in compose(path, SPLITS[split], steps, a.per_suite, rng):
                    got = split_instruction(loaded.language, loaded.model, text)
                    count += len(got) == steps
                    ok = [normal(g) for g in got] == [normal(t) for t in parts]
                    exact += ok
                    if not ok and len(wrong) < 5:
                        wrong.append({"instruction": text, "clauses": got})
                key = f"{path.stem}/{split}/{steps}"
                result["suites"][key] = {
                    "exact": exact / a.per_suite,
                    "steps_right": count / a.per_suite,
                    "examples_wrong": wrong,
                }
                print(
                    f"| {path.name} | {split} | {steps} | {exact / a.per_suite:.3f} "
                    f"| {count / a.per_suite:.3f} |",
                    flush=True,
                )
    name = a.vla.name
    out = HERE / "results" / "triple_system" / f"clause_tagger_{name}.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
