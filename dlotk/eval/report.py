"""What ``dlotk eval`` writes: the comparison table (Markdown and CSV), error-curve PNGs, a replay."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dlotk.constants import EPS_HANDOVER
from dlotk.eval.metrics import CaseResult, Summary, summarize

COLUMNS = (
    "suite",
    "controller",
    "stiffness",
    "protocol",
    "cases",
    "success",
    "avg min error (mm)",
    "avg min error, successes (mm)",
    "avg time to 10 mm, successes (s)",
    "unsafe ends",
    "decision p99 (ms)",
    "wall-clock (s)",
)


# Both minimum-error columns are the same quantity (mm) and get the same precision: with one
# decimal for all cases and two for the successes, a reader compared 5.7 with 3.00.
ERROR_DIGITS = 2


def _fmt(x: float, digits: int = 1) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def table_rows(groups: Sequence[tuple[str, str, float, str, list[CaseResult], float]]) -> list[list[str]]:
    """Rows of the comparison table, one per ``(suite, controller, stiffness, protocol, results, wall_s)``."""
    rows = []
    for suite, controller, stiffness, protocol, results, wall in groups:
        s: Summary = summarize(results)
        decide = np.concatenate([r.decide_s for r in results]) if results else np.zeros(0)
        p99 = float(np.percentile(decide, 99)) * 1e3 if len(decide) else float("nan")
        unsafe = ", ".join(f"{v} {k}" for k, v in sorted(s.failures.items())) or "0"
        rows.append(
            [
                suite,
                controller,
                f"{stiffness:g}x",
                protocol,
                str(s.n),
                f"{s.successes}/{s.n}",
                _fmt(s.mean_min_error * 1e3, ERROR_DIGITS),
                _fmt(s.mean_min_error_success * 1e3, ERROR_DIGITS),
                _fmt(s.mean_time_success),
                unsafe,
                _fmt(p99, 2),
                _fmt(wall, 0),
            ]
        )
    return rows


def markdown_table(rows: list[list[str]]) -> str:
    """The rows as a Markdown table with :data:`COLUMNS` as header."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "|".join(" --- " for _ in COLUMNS) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_tables(rows: list[list[str]], out: Path) -> tuple[Path, Path]:
    """``out/results.md`` and ``out/results.csv``."""
    out.mkdir(parents=True, exist_ok=True)
    md = out / "results.md"
    md.write_text(markdown_table(rows))
    path = out / "results.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        w.writerows(rows)
    return md, path


def plot_case(
    case_id: str, results: Sequence[CaseResult], out: Path, eps: float | None = EPS_HANDOVER
) -> Path:
    """One case's error against time for each controller (paper Fig. 7 style) as a PNG.

    See :func:`case_figure` for what it shows.
    """
    import matplotlib.pyplot as plt

    fig = case_figure(case_id, results, eps)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def case_figure(case_id: str, results: Sequence[CaseResult], eps: float | None = EPS_HANDOVER) -> Any:
    """The figure of :func:`plot_case` (a matplotlib ``Figure``; the caller closes it).

    A marker shows where the two-stage controller's servo took over; dashed lines mark the
    success threshold and the switching threshold. All three are in the legend.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 3.4), dpi=110)
    handover = False
    for r in results:
        t = np.arange(len(r.errors)) * r.dt
        (line,) = ax.plot(t, np.asarray(r.errors) * 1e3, lw=1.6, label=f"{r.controller} ({r.end_reason})")
        ts = r.switch_time if r.controller == "two-stage" else None
        if ts is not None:
            k = round(ts / r.dt)
            # One legend entry for the hand-over however many two-stage curves there are.
            label = "_nolegend_" if handover else "servo takes over"
            ax.plot([ts], [r.errors[k] * 1e3], "o", color=line.get_color(), ms=5, label=label)
            handover = True
    thr = results[0].threshold * 1e3 if results else 10.0
    ax.axhline(thr, color="0.3", ls="--", lw=0.8, label=f"success ({thr:g} mm)")
    if eps is not None:
        ax.axhline(eps * 1e3, color="0.6", ls=":", lw=0.8, label=f"switch to servo ({eps * 1e3:g} mm)")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("shape error e (mm)")
    tags = f" [{', '.join(results[0].tags)}]" if results and results[0].tags else ""
    ax.set_title(f"{case_id}{tags}", fontsize=9)
    ax.grid(alpha=0.3, which="both", lw=0.4)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig
