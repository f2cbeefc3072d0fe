"""Learning curves from run directories."""

from __future__ import annotations

from pathlib import Path

from physiflow.errors import UserError
from physiflow.utils.logging import read_metrics


def plot_runs(runs: list[Path], output: Path, metric: str = "episode_return") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for run in runs:
        path = Path(run) / "metrics.jsonl"
        if not path.is_file():
            raise UserError(f"{run} is not a run directory: {path} is missing")
        rows = [r for r in read_metrics(path) if r.get(metric) is not None]
        if not rows:
            raise UserError(f"{path} has no rows with {metric!r}")
        ax.plot(
            [r["step"] for r in rows],
            [r[metric] for r in rows],
            label=Path(run).name,
            lw=1.2,
            alpha=0.9,
        )
    ax.set_xlabel("environment steps")
    ax.set_ylabel(metric.replace("_", " "))
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output)
    plt.close(fig)
    return Path(output)
