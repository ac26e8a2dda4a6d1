"""One shape for every progress report: collection, evaluation, suites, training, LeRobot, the rig.

Every long-running function of dlotk takes ``progress: ProgressFn | None`` and calls it with a
:class:`Progress`, so a caller (the command line's progress bars, a notebook, a job runner)
handles all of them with one function.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Progress:
    """One report of a job under way.

    Attributes:
        done: Units finished (episodes, cases, attempts, environment steps, frames).
        total: Units in all, or ``None`` when not known ahead.
        phase: What runs now (``"collect"``, ``"eval"``, a trainer phase, a rig stage).
        live: Live figures to show beside a bar, by name (numbers, or a count by reason).
        item: What has just finished, when there is one thing (an evaluation's
            :class:`~dlotk.eval.metrics.CaseResult`; the trainer's run state).
    """

    done: int
    total: int | None = None
    phase: str = ""
    live: Mapping[str, Any] = field(default_factory=dict)
    item: Any = None


ProgressFn = Callable[[Progress], None]
"""What every long-running function of dlotk calls with its :class:`Progress`."""
