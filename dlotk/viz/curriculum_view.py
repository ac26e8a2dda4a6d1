"""The self-curriculum's evolution in rerun: one ``epoch`` timeline step per curriculum record.

Under ``curriculum/``: the candidates' keypoints coloured by difficulty (blue too easy, green in
the band, red too hard), the chosen goals as line strips, the initial shape(s), and per epoch
the number of candidates in the band and the chosen goals' mean distance from the start and
mean imagined ``e_min`` (mm) as time series. Scrubbing the ``epoch`` timeline plays Fig. 6.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from dlotk.logs.curriculum_record import CurriculumRecord, curriculum_rows
from dlotk.viz.replay import to_view, write_recording

EPOCH = "epoch"
"""The timeline: the epoch each record chose goals for."""

_EASY, _BAND, _HARD = (70, 130, 230, 140), (40, 180, 60, 220), (220, 60, 50, 90)
_CHOSEN, _INITIAL = (255, 170, 0, 255), (20, 20, 20, 255)


def _blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="curriculum", origin="curriculum/scene"),
            rrb.TimeSeriesView(name="goals (mm) and candidates in band", origin="curriculum/stats"),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def log_curriculum(rec: rr.RecordingStream, records: Sequence[CurriculumRecord]) -> None:
    """Log ``records`` (any order) on the ``epoch`` timeline of ``rec``."""
    for r, row in zip(sorted(records, key=lambda x: x.epoch), curriculum_rows(records), strict=True):
        rec.set_time(EPOCH, sequence=r.epoch)
        e = r.e_min
        colours = np.where(
            (e <= r.eps_rl)[:, None], _EASY, np.where((e < r.eps_upper)[:, None], _BAND, _HARD)
        ).astype(np.uint8)
        rec.log(
            "curriculum/scene/candidates",
            rr.Points2D(
                to_view(r.candidates).reshape(-1, 2),
                colors=np.repeat(colours, r.candidates.shape[1], 0),
                radii=0.0015,
            ),
        )
        ch = np.asarray(r.chosen, dtype=np.int64)
        rec.log(
            "curriculum/scene/chosen",
            rr.LineStrips2D(
                list(to_view(r.candidates[ch])),
                colors=_CHOSEN,
                radii=0.002,
                labels=[f"e_min {1e3 * v:.0f} mm" for v in e[ch]],
            ),
        )
        starts = np.unique(r.init_X[ch] if len(ch) else r.init_X[:1], axis=0)[:20]
        rec.log(
            "curriculum/scene/initial", rr.LineStrips2D(list(to_view(starts)), colors=_INITIAL, radii=0.004)
        )
        rec.log("curriculum/stats/goal_distance_mm", rr.Scalars(row["goal_distance_mm"]))
        rec.log("curriculum/stats/goal_e_min_mm", rr.Scalars(row["goal_e_min_mm"]))
        rec.log("curriculum/stats/in_band", rr.Scalars(row["in_band"]))


def curriculum_to_recording(
    records: Sequence[CurriculumRecord],
    out: Path | None,
    spawn: bool = False,
    recording_name: str | None = None,
) -> Path | None:
    """A laid-out rerun recording of a run's curriculum, saved to ``out`` and/or shown in a viewer.

    Returns:
        ``out`` once written, or ``None`` if only a viewer was spawned.

    Raises:
        ValueError: No records, neither ``out`` nor ``spawn``, or ``out`` not ending in ``.rrd``.
    """
    if not records:
        raise ValueError("no curriculum records to replay")
    if out is None and not spawn:
        raise ValueError("give an output .rrd path, ask to spawn a viewer, or both")
    if out is not None and out.suffix != ".rrd":
        raise ValueError(f"the output file must end in .rrd, got {out}")
    return write_recording(
        _blueprint(),
        lambda rec: log_curriculum(rec, records),
        out=out,
        spawn=spawn,
        recording_name=recording_name,
    )
