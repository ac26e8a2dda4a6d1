"""Per-case results and the paper's Table I metrics.

For each controller and suite (paper, Section V-C): the average minimum error over all cases,
the number of successes (the error drops below the threshold, 10 mm, within the step limit),
the average minimum error over the successful cases, and the average time to first reach the
threshold over the successful cases. Time is the episode clock, steps times the control
period (0.2 s), as on the rig; the wall-clock the controller took is reported beside it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class CaseResult:
    """One controller on one case.

    Attributes:
        case_id: The case.
        controller: The controller's name.
        errors: Shape error at every observation ``(T + 1,)`` (m), from the reset on.
        stages: The acting stage of each step ``(T,)``.
        end_reason: Why the episode ended.
        dt: Control period (s).
        threshold: Success threshold (m).
        tags: The case's tags.
        decide_s: Wall-clock the controller spent deciding, per step (s).
        episode_id: The logged episode.
    """

    case_id: str
    controller: str
    errors: np.ndarray
    stages: list[str]
    end_reason: str
    dt: float
    threshold: float
    tags: tuple[str, ...] = ()
    decide_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    episode_id: str = ""

    @property
    def min_error(self) -> float:
        """Smallest error of the episode (m)."""
        return float(np.min(self.errors))

    @property
    def success(self) -> bool:
        """Whether the error ever dropped below the threshold."""
        return self.min_error < self.threshold

    @property
    def time_to_threshold(self) -> float | None:
        """Episode time (s) at the first observation below the threshold, ``None`` if never."""
        below = np.flatnonzero(np.asarray(self.errors) < self.threshold)
        return float(below[0] * self.dt) if len(below) else None

    @property
    def switch_time(self) -> float | None:
        """Episode time (s) at which the servo first acted (two-stage), ``None`` if never."""
        for k, s in enumerate(self.stages):
            if s in ("servo", "probe"):
                return float(k * self.dt)
        return None

    def to_json(self) -> dict[str, Any]:
        """Summary numbers for ``results.jsonl``."""
        t = self.time_to_threshold
        return {
            "case_id": self.case_id,
            "controller": self.controller,
            "success": self.success,
            "min_error_mm": round(self.min_error * 1e3, 3),
            "final_error_mm": round(float(self.errors[-1]) * 1e3, 3),
            "initial_error_mm": round(float(self.errors[0]) * 1e3, 3),
            "time_to_threshold_s": None if t is None else round(t, 2),
            "steps": len(self.stages),
            "end_reason": self.end_reason,
            "stages": {s: self.stages.count(s) for s in sorted(set(self.stages))},
            "tags": list(self.tags),
            "decide_ms_p50": round(float(np.median(self.decide_s)) * 1e3, 3) if len(self.decide_s) else None,
            "episode_id": self.episode_id,
        }


@dataclass(frozen=True)
class Summary:
    """Table I's row of one controller on one suite.

    Attributes:
        n: Cases.
        successes: Cases below the threshold.
        mean_min_error: Average minimum error over all cases (m).
        mean_min_error_success: Average minimum error over the successful cases (m; NaN if none).
        mean_time_success: Average time to first reach the threshold over the successful cases (s; NaN if none).
        failures: Count of each unsafe end (overstretch, out of bounds, ...).
    """

    n: int
    successes: int
    mean_min_error: float
    mean_min_error_success: float
    mean_time_success: float
    failures: dict[str, int]


def summarize(results: list[CaseResult]) -> Summary:
    """Table I's metrics over ``results`` (see the module docstring)."""
    if not results:
        return Summary(0, 0, float("nan"), float("nan"), float("nan"), {})
    ok = [r for r in results if r.success]
    failures: dict[str, int] = {}
    for r in results:
        if r.end_reason not in ("success", "time_limit", "stopped", ""):
            failures[r.end_reason] = failures.get(r.end_reason, 0) + 1
    times = [r.time_to_threshold for r in ok]
    return Summary(
        n=len(results),
        successes=len(ok),
        mean_min_error=float(np.mean([r.min_error for r in results])),
        mean_min_error_success=float(np.mean([r.min_error for r in ok])) if ok else float("nan"),
        mean_time_success=float(np.mean([t for t in times if t is not None])) if ok else float("nan"),
        failures=failures,
    )
