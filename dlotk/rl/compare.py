"""Comparing training runs, the paper's Fig. 5: seeds grouped by method, read at one step budget.

Each run directory of ``dlotk train`` holds its resolved ``config.json`` and its periodic
evaluations in ``curves.csv``. :func:`load_run_curve` reads both; :func:`compare_runs` groups
the runs by initial condition and method (``model-free SAC``, or MBPO with its goal generator),
cuts every curve at one environment-step budget, and summarises each group over its seeds;
:func:`write_comparison` writes the PNG (one row of panels per initial condition, the mean of
each group's seeds with their range shaded) and the tables (Markdown and CSV).

A comparison is only fair at one budget: by default the largest one every run has reached,
and an explicit budget that some run has not reached is refused, not silently shortened.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dlotk.constants import EPS_HANDOVER, EPS_RL
from dlotk.errors import DlotkError
from dlotk.provenance import describe_machine
from dlotk.rl.curves import save_figure, steps_to_reach

METHODS = {
    "sac": "model-free SAC",
    "uniform": "MBPO, no curriculum",
    "full": "MBPO + self-curriculum",
    "no-difficulty": "MBPO + curriculum, no difficulty filter",
    "no-diversity": "MBPO + curriculum, no diversity (FPS)",
}
"""Method labels: ``sac`` for model-free runs, else MBPO's goal generator."""

SUMMARY_COLUMNS = (
    "init",
    "method",
    "seeds",
    "budget",
    "success",
    "success_per_seed",
    "best_success",
    "min_error_mm",
    "eval_unsafe",
    "train_unsafe",
    "wall_min",
    "steps_to_baseline",
    "speedup",
)
RUN_COLUMNS = (
    "init",
    "method",
    "seed",
    "run",
    "budget",
    "success",
    "best_success",
    "min_error_mm",
    "eval_unsafe",
    "train_unsafe",
    "wall_min",
    "machine",
)
CURVE_COLUMNS = (
    "init",
    "method",
    "env_steps",
    "seeds",
    "success_mean",
    "success_min",
    "success_max",
    "min_error_mm_mean",
    "wall_min_mean",
)


SLACK = 0.01
"""Evaluations this close (relative) to a step count count as at it: a run's evaluation can land
a few steps past the nominal point (runs resumed before 9477780 counted one more step per resume), and two
runs' evaluations of the same epoch are then still compared with each other."""


def method_of(run: Mapping[str, Any]) -> str:
    """The method label of a run's ``config.json["run"]`` (see :data:`METHODS`).

    Settings that change what is learned beyond the algorithm and its goals are named after it
    (an unsafe-end cost, shielded exploration, another eps_RL), so that runs which differ in
    them are never averaged as seeds of one method.
    """
    if run.get("algo") == "sac":
        label = METHODS["sac"]
    else:
        gen = str(run.get("goal_generator", "uniform"))
        label = METHODS.get(gen, f"MBPO + {gen}")
    if run.get("unsafe_cost", "none") != "none":
        label += f", unsafe cost {run['unsafe_cost']}"
        scale = float(run.get("unsafe_scale", 1.0))
        if scale != 1.0:
            label += f" x{scale:g}"
    if run.get("train_shield"):
        label += ", shielded exploration"
    eps = float(run.get("eps_rl", EPS_RL))
    upper = float(run.get("curriculum_upper", EPS_HANDOVER))
    if run.get("goal_generator") in ("full", "no-diversity") and abs(upper - EPS_HANDOVER) > 1e-12:
        label += f", band {eps * 1e3:g}-{upper * 1e3:g} mm"
    if abs(eps - EPS_RL) > 1e-12:
        label += f", eps_RL {eps * 1e3:g} mm"
    return label


@dataclass(frozen=True)
class RunCurve:
    """One run's learning curve and what it is a run of.

    Attributes:
        path: The run directory.
        init: Initial condition (``straight`` or ``diverse``).
        method: See :func:`method_of`.
        seed: The run's seed.
        rows: ``curves.csv`` rows in step order (``env_steps``, ``success_rate``, ...).
        machine: The machine it started on (:func:`~dlotk.provenance.describe_machine`):
            its wall-clock is that machine's.
    """

    path: Path
    init: str
    method: str
    seed: int
    rows: tuple[Mapping[str, float], ...]
    machine: str = ""

    def until(self, budget: float) -> list[Mapping[str, float]]:
        """The evaluations at or below ``budget`` environment steps (within :data:`SLACK`)."""
        return [r for r in self.rows if r["env_steps"] <= budget * (1 + SLACK)]


def load_run_curve(run_dir: Path) -> RunCurve:
    """Read a run directory's ``config.json`` and ``curves.csv``.

    Raises:
        DlotkError: Not a run directory, or no evaluation written yet.
    """
    from dlotk.rl.trainer import load_run_config, read_curve  # the trainer's torch: only to read a run

    cfg = load_run_config(run_dir)
    run = cfg["run"]
    rows = sorted(read_curve(run_dir), key=lambda r: r["env_steps"])
    if not rows:
        raise DlotkError(f"{run_dir} has no evaluations in curves.csv yet; wait for its first")
    return RunCurve(
        Path(run_dir),
        str(run.get("init", "straight")),
        method_of(run),
        int(run["seed"]),
        tuple(rows),
        describe_machine(cfg.get("provenance", {})),
    )


@dataclass
class Group:
    """The runs (seeds) of one method under one initial condition, and their mean curve.

    ``mean`` (``steps``, ``succ``, ``err``, ``wall``) is filled in by :func:`compare_runs`.
    """

    init: str
    method: str
    runs: list[RunCurve] = field(default_factory=list)
    mean: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class Comparison:
    """What :func:`compare_runs` found: groups, the budget, and the tables' rows."""

    budget: float
    groups: list[Group]
    summary: list[dict[str, Any]]
    per_run: list[dict[str, Any]]
    curves: list[dict[str, Any]]


def _mean_curve(group: Group, budget: float) -> dict[str, np.ndarray]:
    """The group's curve at the evaluation steps all its runs share, within :data:`SLACK` (up to the budget).

    The steps are the first run's; each other run contributes its evaluation nearest to each.
    """
    per_run = [run.until(budget) for run in group.runs]
    steps, rows = [], []
    for ref in per_run[0]:
        s = ref["env_steps"]
        match = [min(rs, key=lambda r: abs(r["env_steps"] - s)) for rs in per_run]
        if all(abs(m["env_steps"] - s) <= SLACK * s for m in match):
            steps.append(s)
            rows.append(match)

    def col(key: str) -> np.ndarray:
        # nan where a curve predates the column (the unsafe-end rates)
        values = [[m.get(key, float("nan")) for m in match] for match in rows]
        return np.array(values, dtype=float).reshape(len(rows), len(per_run)).T

    return {
        "steps": np.array(steps),
        "succ": col("success_rate"),
        "err": col("mean_min_error_mm"),
        "wall": col("wall_s"),
        "unsafe": col("eval_unsafe_rate"),
    }


def compare_runs(runs: Sequence[RunCurve], budget: float | None = None) -> Comparison:
    """Group ``runs`` by (initial condition, method) and summarise them at one budget.

    The first group of each initial condition (in the order given) is its baseline: every
    group is also timed by the steps its seeds need to reach the baseline's mean success at
    the budget (``steps_to_baseline``, the mean over seeds that got there) and the resulting
    ``speedup``.

    Args:
        runs: The runs; the same directory given twice counts once.
        budget: Environment steps; default: the largest budget every run has reached.

    Raises:
        DlotkError: No runs, a non-positive budget, or a run that has not reached it.
    """
    uniq = list({r.path.resolve(): r for r in runs}.values())
    if not uniq:
        raise DlotkError("no runs to compare; give one or more run directories")
    reached = min(r.rows[-1]["env_steps"] for r in uniq)
    b = float(reached if budget is None else budget)
    if b <= 0:
        raise DlotkError(f"budget={budget} must be a positive number of environment steps")
    for r in uniq:
        if r.rows[-1]["env_steps"] * (1 + SLACK) < b:
            raise DlotkError(
                f"{r.path} has reached only {int(r.rows[-1]['env_steps'])} env steps, short of the budget "
                f"{int(b)}: lower --budget (at most {int(reached)} for these runs), leave it out, or train it on"
            )
        if not r.until(b):
            raise DlotkError(f"{r.path} has no evaluation at or below {int(b)} env steps; raise --budget")
    groups: dict[tuple[str, str], Group] = {}
    for r in uniq:
        groups.setdefault((r.init, r.method), Group(r.init, r.method)).runs.append(r)
    for g in groups.values():
        g.runs.sort(key=lambda r: r.seed)

    summary: list[dict[str, Any]] = []
    per_run: list[dict[str, Any]] = []
    curve_rows: list[dict[str, Any]] = []
    baseline: dict[str, tuple[float, float | None]] = {}  # init -> (target success, its mean steps)
    for g in groups.values():
        last = [run.until(b)[-1] for run in g.runs]
        succ = [x["success_rate"] for x in last]
        first = g.init not in baseline
        target = float(np.mean(succ)) if first else baseline[g.init][0]
        reach = [steps_to_reach(run.until(b), target) for run in g.runs]
        got = [s for s in reach if s is not None]
        mean_steps = float(np.mean(got)) if got else None
        if first:
            baseline[g.init] = (target, mean_steps)
        base_steps = baseline[g.init][1]
        if target <= 0.0:
            # A baseline that ends at 0 % is "reached" by every run at its first evaluation:
            # no steps-to-baseline or speed-up is defined.
            steps_txt, mean_steps = "-", None
        elif mean_steps is None:
            steps_txt = "never"
        elif len(got) < len(reach):
            steps_txt = f"{mean_steps:.0f} ({len(got)} of {len(reach)} seeds)"
        else:
            steps_txt = f"{mean_steps:.0f}"
        speed = f"{base_steps / mean_steps:.2f}" if base_steps and mean_steps else "-"
        summary.append(
            {
                "init": g.init,
                "method": g.method,
                "seeds": " ".join(str(r.seed) for r in g.runs),
                "budget": int(b),
                "success": float(np.mean(succ)),
                "success_per_seed": "/".join(f"{s:.0%}" for s in succ),
                "best_success": float(
                    np.mean([max(x["success_rate"] for x in run.until(b)) for run in g.runs])
                ),
                "min_error_mm": float(np.mean([x["mean_min_error_mm"] for x in last])),
                "eval_unsafe": _mean_of(last, "eval_unsafe_rate"),
                "train_unsafe": _mean_of(last, "train_unsafe_rate"),
                "wall_min": float(np.mean([x["wall_s"] for x in last]) / 60),
                "steps_to_baseline": steps_txt,
                "speedup": speed,
                "_target": target,
            }
        )
        for run, x in zip(g.runs, last, strict=True):
            per_run.append(
                {
                    "init": g.init,
                    "method": g.method,
                    "seed": run.seed,
                    "run": str(run.path),
                    "budget": int(b),
                    "success": x["success_rate"],
                    "best_success": max(y["success_rate"] for y in run.until(b)),
                    "min_error_mm": x["mean_min_error_mm"],
                    "eval_unsafe": _mean_of([x], "eval_unsafe_rate"),
                    "train_unsafe": _mean_of([x], "train_unsafe_rate"),
                    "wall_min": x["wall_s"] / 60,
                    "machine": run.machine,
                }
            )
        c = g.mean = _mean_curve(g, b)
        for j, s in enumerate(c["steps"]):
            curve_rows.append(
                {
                    "init": g.init,
                    "method": g.method,
                    "env_steps": int(s),
                    "seeds": len(g.runs),
                    "success_mean": float(c["succ"][:, j].mean()),
                    "success_min": float(c["succ"][:, j].min()),
                    "success_max": float(c["succ"][:, j].max()),
                    "min_error_mm_mean": float(c["err"][:, j].mean()),
                    "wall_min_mean": float(c["wall"][:, j].mean() / 60),
                }
            )
    return Comparison(b, list(groups.values()), summary, per_run, curve_rows)


def _mean_of(rows: Sequence[Mapping[str, float]], key: str) -> float:
    """Mean of a curve column over rows; nan where no row has it (curves written before it)."""
    values = [float(r[key]) for r in rows if key in r and not np.isnan(r[key])]
    return float(np.mean(values)) if values else float("nan")


def _cell(v: Any, key: str) -> str:
    if isinstance(v, float):
        if np.isnan(v):
            return "-"
        return f"{v:.0%}" if "success" in key or "unsafe" in key else f"{v:.1f}"
    return str(v)


def _markdown(rows: Sequence[Mapping[str, Any]], cols: Sequence[str]) -> list[str]:
    lines = ["| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    return lines + ["| " + " | ".join(_cell(r[c], c) for c in cols) + " |" for r in rows]


def _write_csv(path: Path, rows: Sequence[Mapping[str, Any]], cols: Sequence[str]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(cols), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def comparison_paths(stem: Path) -> list[Path]:
    """The files :func:`write_comparison` writes for ``stem``, the PNG first."""
    stem = Path(stem)
    return [
        *(stem.with_suffix(s) for s in (".png", ".md", ".csv")),
        *(stem.with_name(stem.name + s) for s in ("-runs.csv", "-curves.csv")),
    ]


def write_comparison(comp: Comparison, stem: Path, title: str = "") -> list[Path]:
    """Write the comparison's picture and tables, each atomically.

    ``stem.png``; ``stem.md`` (summary and per-run tables); ``stem.csv`` (the summary);
    ``stem-runs.csv`` (per run); ``stem-curves.csv`` (each group's mean curve).

    Returns:
        The paths written, the PNG first.
    """
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    png = plot_comparison(comp, stem.with_suffix(".png"), title)
    md = stem.with_suffix(".md")
    targets = {r["init"]: r["_target"] for r in comp.summary}
    lines = [
        f"Success rate (eps_RL = 20 mm) at {comp.budget:.0f} environment steps, mean over seeds; "
        "`steps_to_baseline`: steps to reach the first method's success under the same initial "
        "condition (" + ", ".join(f"{k}: {v:.0%}" for k, v in targets.items()) + "; `-` where that "
        "success is 0 %, which every run has at its first evaluation); wall-clock "
        "is training time (evaluation excluded) to the budget, on "
        + "; ".join(
            dict.fromkeys(g_run.machine or "an unrecorded machine" for g in comp.groups for g_run in g.runs)
        )
        + ".",
        "",
        *_markdown(comp.summary, SUMMARY_COLUMNS),
        "",
        "Per run:",
        "",
        *_markdown(comp.per_run, RUN_COLUMNS),
    ]
    tmp = md.with_name(md.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, md)
    paths = [png, md]
    for path, rows, cols in (
        (stem.with_suffix(".csv"), comp.summary, SUMMARY_COLUMNS),
        (stem.with_name(stem.name + "-runs.csv"), comp.per_run, RUN_COLUMNS),
        (stem.with_name(stem.name + "-curves.csv"), comp.curves, CURVE_COLUMNS),
    ):
        _write_csv(path, rows, cols)
        paths.append(path)
    return paths


def plot_comparison(comp: Comparison, path: Path, title: str = "") -> Path:
    """Draw the comparison as a PNG, one row of three panels per initial condition.

    Success against steps and against wall-clock, the mean minimum error and the evaluation
    episodes' unsafe-end rate against steps; each group's mean over seeds, with their range shaded.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt

    inits = list(dict.fromkeys(g.init for g in comp.groups))
    fig, axes = plt.subplots(len(inits), 4, figsize=(20, 4.2 * len(inits)), squeeze=False)
    colours = {m: f"C{i}" for i, m in enumerate(dict.fromkeys(g.method for g in comp.groups))}
    for g in comp.groups:
        ax = axes[inits.index(g.init)]
        c = g.mean  # computed once, by compare_runs
        k, col = c["steps"] / 1e3, colours[g.method]
        label = f"{g.method} ({len(g.runs)} seed{'s' if len(g.runs) > 1 else ''})"
        succ = c["succ"] * 100
        ax[0].plot(k, succ.mean(0), "o-", ms=3, color=col, label=label)
        ax[0].fill_between(k, succ.min(0), succ.max(0), color=col, alpha=0.15)
        ax[1].plot(c["wall"].mean(0) / 60, succ.mean(0), "o-", ms=3, color=col)
        ax[2].plot(k, c["err"].mean(0), "o-", ms=3, color=col)
        ax[2].fill_between(k, c["err"].min(0), c["err"].max(0), color=col, alpha=0.15)
        unsafe = c["unsafe"] * 100
        if np.isfinite(unsafe).any():  # curves written before the column leave the panel empty
            ax[3].plot(k, unsafe.mean(0), "o-", ms=3, color=col)
            ax[3].fill_between(k, unsafe.min(0), unsafe.max(0), color=col, alpha=0.15)
    for i, init in enumerate(inits):
        ax = axes[i]
        ax[0].set_ylabel(f"{init} initial shape\nsuccess rate (%), eps_RL = 20 mm")
        ax[1].set_ylabel("success rate (%)")
        ax[2].set_ylabel("mean minimum error (mm)")
        ax[0].set_xlabel("environment steps (thousands)")
        machines = list(dict.fromkeys(run.machine for g in comp.groups if g.init == init for run in g.runs))
        if len(machines) == 1:
            on = f"\non {machines[0]}" if machines[0] else ""
        else:
            on = "\n(runs on several machines: wall-clocks differ in kind)"
        ax[1].set_xlabel("training wall-clock (min, evaluation excluded)" + on)
        ax[2].set_xlabel("environment steps (thousands)")
        ax[3].set_ylabel("unsafe ends of evaluation episodes (%)")
        ax[3].set_xlabel("environment steps (thousands)")
        for a in (ax[0], ax[1], ax[3]):
            a.set_ylim(-3, 103)
        for a in ax:
            a.grid(alpha=0.3)
        ax[0].legend(loc="upper left", fontsize=8)
    fig.suptitle(
        title or f"learning curves to {comp.budget:.0f} environment steps (mean over seeds, range shaded)"
    )
    fig.tight_layout()
    return save_figure(fig, path)


__all__ = [
    "METHODS",
    "SLACK",
    "Comparison",
    "Group",
    "RunCurve",
    "compare_runs",
    "load_run_curve",
    "method_of",
    "plot_comparison",
    "write_comparison",
]
