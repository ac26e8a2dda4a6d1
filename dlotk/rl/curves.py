"""Learning curves: tables (CSV and Markdown) and plots (PNG) of periodic evaluations."""

from __future__ import annotations

import csv
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

CURVE_COLUMNS = (
    "epoch",
    "env_steps",
    "wall_s",
    "updates",
    "success_rate",
    "mean_min_error_mm",
    "mean_final_error_mm",
    "eval_s",
)


def _fmt(v: float) -> str:
    return f"{int(v)}" if float(v).is_integer() else f"{v:.4g}"


def write_curve_table(rows: Sequence[Mapping[str, float]], stem: Path) -> tuple[Path, Path]:
    """Write ``stem.csv`` and ``stem.md`` (atomically) with one row per evaluation.

    Returns:
        The two paths.
    """
    stem = Path(stem)
    csv_path, md_path = stem.with_suffix(".csv"), stem.with_suffix(".md")
    tmp = csv_path.with_name(csv_path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CURVE_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow({k: row.get(k, "") for k in CURVE_COLUMNS})
    os.replace(tmp, csv_path)
    lines = ["| " + " | ".join(CURVE_COLUMNS) + " |", "|" + " --- |" * len(CURVE_COLUMNS)]
    lines += ["| " + " | ".join(_fmt(row.get(k, float("nan"))) for k in CURVE_COLUMNS) + " |" for row in rows]
    tmp = md_path.with_name(md_path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, md_path)
    return csv_path, md_path


def plot_curves(runs: Mapping[str, Sequence[Mapping[str, float]]], path: Path, title: str = "") -> Path:
    """A 2x2 PNG: success rate and mean minimum error, against environment steps and wall-clock.

    Args:
        runs: Curve rows by label (one line per label).
        path: The PNG to write.
        title: Figure title.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharey="row")
    for label, rows in runs.items():
        if not rows:
            continue
        steps = np.array([r["env_steps"] for r in rows]) / 1e3
        wall = np.array([r["wall_s"] for r in rows]) / 60
        succ = np.array([r["success_rate"] for r in rows]) * 100
        err = np.array([r["mean_min_error_mm"] for r in rows])
        for ax, x, y in (
            (axes[0, 0], steps, succ),
            (axes[0, 1], wall, succ),
            (axes[1, 0], steps, err),
            (axes[1, 1], wall, err),
        ):
            ax.plot(x, y, marker="o", markersize=3, label=label)
    axes[0, 0].set_ylim(-3, 103)  # shared by the row: always the whole 0-100 % range
    axes[0, 0].set_ylabel("success rate (%), eps_RL = 20 mm")
    axes[1, 0].set_ylabel("mean minimum error (mm)")
    axes[1, 0].set_xlabel("environment steps (thousands)")
    axes[1, 1].set_xlabel("training wall-clock (min, evaluation excluded)")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def steps_to_reach(rows: Sequence[Mapping[str, float]], success_rate: float) -> float | None:
    """Environment steps of the first evaluation at or above ``success_rate`` (``None``: never)."""
    for r in rows:
        if r["success_rate"] >= success_rate - 1e-12:
            return float(r["env_steps"])
    return None
