"""An episode's timeline as a picture: one row per system, each request drawn as a bar from
its start to its release, stalls shaded, System 2's step changes, refusals, the env's
completed steps and falls marked."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from physiflow.hierarchy.clock import Event

ROWS = ("system2", "system1", "system0")
COLORS = {"system2": "#4c72b0", "system1": "#dd8452", "system0": "#55a868"}


def draw(events: list[Event], duration_s: float, width_px: int = 720, height_px: int = 180):
    """The timeline as an RGB array [height, width, 3] and the x pixel range of its time
    axis (so a video can draw a moving cursor on it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dpi = 100
    fig, ax = plt.subplots(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    y = {name: len(ROWS) - 1 - i for i, name in enumerate(ROWS)}
    # System 0 acts every control step, whatever happens above it.
    end = next((e.t for e in events if e.kind == "fall"), duration_s)
    ax.barh(y["system0"], end, left=0.0, height=0.2, color=COLORS["system0"])
    for e in events:
        row = y.get(e.system)
        if e.kind == "request" and row is not None:
            ax.barh(row, e.detail["release"] - e.t, left=e.t, height=0.5, color=COLORS[e.system])
        elif e.kind == "stall" and row is not None:
            ax.axvspan(e.t, e.t + e.detail["duration_s"], color="0.85", zorder=0)
            ax.text(e.t, row + 0.3, f"stall {e.detail['duration_s']:g} s", fontsize=6)
        elif e.kind == "crash" and row is not None:
            ax.axvspan(e.t, duration_s, color="#f2b8b8", zorder=0)
            ax.text(e.t, row + 0.3, "crash", fontsize=6)
        elif e.kind == "step":
            ax.axvline(e.t, color=COLORS["system2"], lw=0.8, ls="--")
            ax.text(e.t, len(ROWS) - 0.45, f"step {e.detail['step'] + 1}", fontsize=6)
        elif e.kind == "step_done":
            ax.plot([e.t], [y["system0"]], marker="v", color="k", ms=4)
        elif e.kind == "refuse":
            ax.text(e.t, y["system2"] - 0.4, "refused", fontsize=6, color="r")
        elif e.kind == "fall":
            ax.axvline(e.t, color="r", lw=1.5)
            ax.text(e.t, y["system0"] - 0.4, "fall", fontsize=6, color="r")
    ax.set_yticks([y[r] for r in ROWS], ["System 2", "System 1", "System 0"], fontsize=7)
    ax.set_xlim(0, max(duration_s, 1e-3))
    ax.set_ylim(-0.6, len(ROWS) - 0.3)
    ax.tick_params(axis="x", labelsize=6)
    ax.set_xlabel("simulated time (s)", fontsize=7)
    fig.tight_layout(pad=0.3)
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    x0, x1 = ax.transData.transform([(0, 0), (max(duration_s, 1e-3), 0)])[:, 0]
    plt.close(fig)
    return image, (int(round(x0)), int(round(x1)))


def save(events: list[Event], duration_s: float, path: Path) -> Path:
    """The timeline as a PNG."""
    import imageio.v3 as iio

    image, _ = draw(events, duration_s)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, image)
    return path
