"""Learning curves from run directories."""

from __future__ import annotations

from pathlib import Path

from physiflow.errors import UserError
from physiflow.utils.logging import read_metrics


def plot_runs(
    runs: list[Path],
    output: Path,
    metric: str | tuple[str, ...] = "episode_return",
    title: str | None = None,
) -> Path:
    """One panel per metric, one line per run, against environment steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = (metric,) if isinstance(metric, str) else tuple(metric)
    fig, axes = plt.subplots(1, len(metrics), figsize=(6 * len(metrics), 4), dpi=120)
    axes = [axes] if len(metrics) == 1 else list(axes)
    for run in runs:
        path = Path(run) / "metrics.jsonl"
        if not path.is_file():
            raise UserError(f"{run} is not a run directory: {path} is missing")
        all_rows = read_metrics(path)
        for ax, m in zip(axes, metrics, strict=True):
            rows = [r for r in all_rows if r.get(m) is not None]
            if not rows:
                raise UserError(f"{path} has no rows with {m!r}")
            ax.plot(
                [r["step"] for r in rows],
                [r[m] for r in rows],
                label=Path(run).name,
                lw=1.2,
                alpha=0.9,
            )
    for ax, m in zip(axes, metrics, strict=True):
        ax.set_xlabel("environment steps")
        ax.set_ylabel(m.replace("_", " "))
        ax.grid(alpha=0.3)
        ax.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output)
    plt.close(fig)
    return Path(output)
