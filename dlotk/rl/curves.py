"""Learning curves: tables (CSV and Markdown) and plots (PNG) of periodic evaluations."""

from __future__ import annotations

import csv
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dlotk.logs.curriculum_record import curriculum_rows

CURVE_COLUMNS = (
    "epoch",
    "env_steps",
    "wall_s",
    "updates",
    "success_rate",
    "mean_min_error_mm",
    "mean_final_error_mm",
    "eval_s",
    "eval_unsafe_rate",
    "train_unsafe_rate",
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
            # nan for a column the row lacks (a row recorded before the column existed).
            w.writerow({k: row.get(k, float("nan")) for k in CURVE_COLUMNS})
    os.replace(tmp, csv_path)
    lines = ["| " + " | ".join(CURVE_COLUMNS) + " |", "|" + " --- |" * len(CURVE_COLUMNS)]
    lines += ["| " + " | ".join(_fmt(row.get(k, float("nan"))) for k in CURVE_COLUMNS) + " |" for row in rows]
    tmp = md_path.with_name(md_path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, md_path)
    return csv_path, md_path


def plot_curves(runs: Mapping[str, Sequence[Mapping[str, float]]], path: Path, title: str = "") -> Path:
    """A 3x2 PNG: success, mean minimum error and unsafe-end rate against steps and wall-clock.

    The unsafe-end rate is drawn for the evaluation episodes (solid) and the training episodes
    of the epoch before each evaluation (dashed, the same colour); curves written before those
    columns existed leave that row empty.

    Args:
        runs: Curve rows by label (one line per label).
        path: The PNG to write.
        title: Figure title.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt

    def column(rows: Sequence[Mapping[str, float]], key: str, scale: float = 1.0) -> np.ndarray:
        return np.array([float(r.get(key, float("nan"))) for r in rows]) * scale

    fig, axes = plt.subplots(3, 2, figsize=(11, 10), sharey="row")
    for label, rows in runs.items():
        if not rows:
            continue
        steps = column(rows, "env_steps", 1e-3)
        wall = column(rows, "wall_s", 1 / 60)
        succ = column(rows, "success_rate", 100)
        err = column(rows, "mean_min_error_mm")
        unsafe_eval = column(rows, "eval_unsafe_rate", 100)
        unsafe_train = column(rows, "train_unsafe_rate", 100)
        for col, x in enumerate((steps, wall)):
            (line,) = axes[0, col].plot(x, succ, marker="o", markersize=3, label=label)
            axes[1, col].plot(x, err, marker="o", markersize=3, color=line.get_color())
            axes[2, col].plot(x, unsafe_eval, marker="o", markersize=3, color=line.get_color())
            axes[2, col].plot(x, unsafe_train, linestyle="--", color=line.get_color(), alpha=0.7)
    axes[0, 0].set_ylim(-3, 103)  # shared by the row: always the whole 0-100 % range
    axes[2, 0].set_ylim(-3, 103)
    axes[0, 0].set_ylabel("success rate (%), eps_RL = 20 mm")
    axes[1, 0].set_ylabel("mean minimum error (mm)")
    axes[2, 0].set_ylabel("unsafe ends (%): evaluation, - - training")
    axes[2, 0].set_xlabel("environment steps (thousands)")
    axes[2, 1].set_xlabel("training wall-clock (min, evaluation excluded)")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def save_figure(fig: Any, path: Path) -> Path:
    """Write a matplotlib figure to ``path`` (PNG) atomically and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")  # savefig picks the format from the suffix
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


CURRICULUM_COLUMNS = (
    "epoch",
    "candidates",
    "in_band",
    "goals",
    "goal_distance_mm",
    "goal_e_min_mm",
    "goal_sigma2_mm2",
)


def write_curriculum_table(rows: Sequence[Mapping[str, float]], stem: Path) -> tuple[Path, Path]:
    """``stem.csv`` and ``stem.md`` of :func:`~dlotk.logs.curriculum_record.curriculum_rows` (atomically)."""
    stem = Path(stem)
    csv_path, md_path = stem.with_suffix(".csv"), stem.with_suffix(".md")
    tmp = csv_path.with_name(csv_path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CURRICULUM_COLUMNS)
        w.writeheader()
        for row in rows:
            w.writerow({k: row[k] for k in CURRICULUM_COLUMNS})
    os.replace(tmp, csv_path)
    lines = ["| " + " | ".join(CURRICULUM_COLUMNS) + " |", "|" + " --- |" * len(CURRICULUM_COLUMNS)]
    lines += ["| " + " | ".join(_fmt(row[k]) for k in CURRICULUM_COLUMNS) + " |" for row in rows]
    tmp = md_path.with_name(md_path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, md_path)
    return csv_path, md_path


def plot_curriculum(records: Sequence[Any], path: Path, panels: int = 4, title: str = "") -> Path:
    """A PNG like the paper's Fig. 6: the chosen goals over the initial shape, and their distance.

    The top row draws the chosen goals over the initial shape at a few epochs; the bottom plot
    gives, per epoch, the goals' mean distance from the initial shape and their imagined
    ``e_min``, with the number of candidates in the difficulty band as bars.

    Args:
        records: :class:`~dlotk.logs.curriculum_record.CurriculumRecord` of a run, any order.
        path: The PNG to write.
        panels: How many epochs to draw (evenly spread from the first to the last).
        title: Figure title.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    recs = sorted(records, key=lambda r: r.epoch)
    if not recs:
        raise ValueError("no curriculum records to plot")
    pick = sorted({round(float(i)) for i in np.linspace(0, len(recs) - 1, min(panels, len(recs)))})
    fig = plt.figure(figsize=(3.2 * len(pick), 6.2), constrained_layout=True)
    grid = fig.add_gridspec(2, len(pick), height_ratios=[1.2, 1])
    for k, i in enumerate(pick):
        rec = recs[i]
        ax = fig.add_subplot(grid[0, k])
        ch = np.asarray(rec.chosen, dtype=np.int64)
        for X in np.unique(rec.init_X[ch] if len(ch) else rec.init_X[:1], axis=0)[:5]:
            ax.plot(X[:, 0], X[:, 1], color="black", lw=2.5, label="initial")
        for j, g in enumerate(rec.candidates[ch]):
            ax.plot(g[:, 0], g[:, 1], color="tab:orange", lw=1, alpha=0.8, label="goals" if j == 0 else None)
        ax.set_title(f"epoch {rec.epoch}: {len(ch)} goals")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        if k == 0:
            ax.set_ylabel("y (m)")
            handles, labels = ax.get_legend_handles_labels()
            uniq = dict(zip(labels, handles, strict=False))
            ax.legend(uniq.values(), uniq.keys(), loc="best", fontsize=8)
    rows = curriculum_rows(recs)
    ax = fig.add_subplot(grid[1, :])
    ep = [r["epoch"] for r in rows]
    ax.plot(
        ep,
        [r["goal_distance_mm"] for r in rows],
        "o-",
        color="tab:orange",
        label="goals' distance from start",
    )
    ax.plot(ep, [r["goal_e_min_mm"] for r in rows], "s--", color="tab:green", label="goals' imagined e_min")
    ax.set_xlabel("epoch")
    ax.set_ylabel("mm")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole numbers
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.bar(ep, [r["in_band"] for r in rows], alpha=0.15, color="tab:blue", label="candidates in band")
    ax2.set_ylabel("candidates in band")
    lines = ax.get_legend_handles_labels()
    bars = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + bars[0], lines[1] + bars[1], loc="upper left", fontsize=8)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)
