"""Training plots: the learning curve of Fig. 2 (success rate and episode reward, curriculum switches)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any


def _column(rows: list[dict[str, str]], key: str) -> tuple[list[float], list[float]]:
    xs, ys = [], []
    for row in rows:
        x, y = row.get("time/total_timesteps", ""), row.get(key, "")
        if x and y:
            xs.append(float(x))
            ys.append(float(y))
    return xs, ys


def learning_curve(csv_path: Path, switches: list[dict[str, Any]], out: Path, title: str = "") -> None:
    """Success rate (reachable targets, current level) and mean episode reward against steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    fig, (ax_s, ax_r) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ax_s.plot(*_column(rows, "curriculum/success_rate"), color="tab:blue")
    ax_s.set_ylabel("success rate\n(current tolerance)")
    ax_s.set_ylim(-0.02, 1.02)
    ax_r.plot(*_column(rows, "rollout/ep_rew_mean"), color="tab:green")
    ax_r.set_ylabel("mean episode reward")
    ax_r.set_xlabel("environment steps")
    for i, s in enumerate(switches):
        for ax in (ax_s, ax_r):
            ax.axvline(s["timesteps"], color="gray", ls="--", lw=0.8)
        label = f"({chr(ord('a') + i)}) {s['to'][0]:g} mm / {s['to'][1]:g}°"
        ax_s.annotate(label, (s["timesteps"], 0.05 + 0.12 * (i % 4)), fontsize=7, rotation=0, ha="left")
    for ax in (ax_s, ax_r):
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"learning curve {title}: curriculum switches dashed")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
