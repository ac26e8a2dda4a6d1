"""Configurations of the commands that show what was logged: ``dlotk replay`` and ``dlotk plot``.

Light to import (no rerun, matplotlib or MCAP), so that ``dlotk --help`` builds their options
from these fields without loading what draws them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dlotk.logs import SKIP_BAD_HELP
from dlotk.settings import check_settings, setting


@dataclass(frozen=True)
class ReplayConfig:
    """Configuration of ``dlotk replay`` (the episode ids are checked against the dataset when read).

    Attributes:
        path: A dataset folder, one ``.mcap`` episode file, or a run's curriculum folder.
        episodes: Episode ids to replay (empty: every episode).
        out: The ``.rrd`` file to write, or ``None`` (next to ``path``, unless ``spawn``).
        spawn: Open a rerun viewer on the recording.
        skip_bad: Leave unreadable episode files out, with a warning each, instead of refusing.
    """

    path: Path
    episodes: tuple[str, ...] = ()
    out: Path | None = None
    spawn: bool = setting(False, "--spawn", "Open a rerun viewer on the recording.")
    skip_bad: bool = setting(False, "--skip-bad", SKIP_BAD_HELP)


@dataclass(frozen=True)
class CurriculumPlotConfig:
    """Configuration of ``dlotk plot curriculum``; validated on creation.

    Attributes:
        run: The run directory of a curriculum run.
        out: Output stem (``None``: ``RUN/curriculum``).
        panels: Epochs drawn as goal panels.
        title: Figure title.
    """

    run: Path
    out: Path | None = None
    panels: int = setting(4, "--panels", "Epochs drawn as goal panels (1-12).", lo=1, hi=12)
    title: str = setting("", "--title", "Figure title.")

    def __post_init__(self) -> None:
        check_settings(self)

    @property
    def stem(self) -> Path:
        """Where the PNG, CSV and Markdown go (without their suffixes)."""
        return self.out if self.out is not None else self.run / "curriculum"


@dataclass(frozen=True)
class CurvesPlotConfig:
    """Configuration of ``dlotk plot curves``; validated on creation.

    Attributes:
        runs: Run directories; the first names the baseline method.
        out: Output stem: ``OUT.png``, ``OUT.md``, ``OUT.csv``, ``OUT-*.csv``.
        budget: Environment steps to compare at (``None``: the most every run has reached).
        title: Figure title.
    """

    runs: tuple[Path, ...]
    out: Path
    budget: int | None = setting(
        None,
        "--budget",
        "Environment steps to compare at (default: the most every run has reached).",
        lo=1,
        hi=10**12,
    )
    title: str = setting("", "--title", "Figure title.")

    def __post_init__(self) -> None:
        check_settings(self)
        if not self.runs:
            raise ValueError("no runs given; give at least one run directory")
