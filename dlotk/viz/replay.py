"""Replay logged episodes in the rerun viewer: write an ``.rrd`` file or open a viewer.

Every episode goes into **one** recording, under its own prefix ``episodes/<episode id>/``
(see :class:`dlotk.viz.blueprint.EpisodePaths`). One recording rather than one per episode
because the viewer only plots, scrubs and lays out entities of the same recording
together: with a shared recording the shape-error curves of all episodes overlay in one
plot, and all scene tabs follow one time cursor. Each episode keeps its own clock, so
``sim_time = 0`` is every episode's reset and the curves line up by time since reset.

Coordinates: rerun's 2D views draw +y downwards (image convention) and, in rerun 0.41,
ignore ``ViewCoordinates``. Positions are therefore logged as ``(x, -y)``, which shows the
table frame the right way round (x right, y up, yaw counter-clockwise). The price is that
the viewer's hover read-out shows -y; the gripper arrows carry the pose in true table
coordinates as their label, and the config document says so.

All time-varying data of an episode is sent with ``send_columns``: one call per entity
per episode, indexed by the ``sim_time`` (duration, from the episode clock ``t``) and
``step`` (observation index ``k``) timelines. Styling that never changes (colours, radii,
labels, series names) is logged once as static data on the same entities.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from dlotk.errors import DataError
from dlotk.logs.types import REWARD_TERMS, EpisodeData
from dlotk.outputs import claim_file, is_recording
from dlotk.viz.blueprint import (
    SIM_TIME,
    STEP,
    Bounds2D,
    EpisodePaths,
    replay_blueprint,
)

APPLICATION_ID = "dlotk"

TABLE_TO_VIEW = np.array([1.0, -1.0])
"""Multiplies table-frame ``(x, y)`` into rerun 2D view coordinates (see module docstring)."""

GRIPPER_HALF_SIZE = 0.012
"""Half the side (m) of the square drawn for a gripper: the MuJoCo gripper box of
:func:`dlotk.sim.model.build_mjcf` for the default 1 cm cable."""

HEADING_LENGTH = 0.04
"""Length (m) of the yaw arrow drawn from each gripper centre."""

CABLE_RADIUS = 0.005
"""Radius (m, scene units) of the drawn cable: the default cable diameter is 1 cm."""

GRIPPER_NAMES = ("L", "R")

# Colours as RGB: the cable and keypoints reuse the MJCF colours so the replay looks like
# the simulator; the goal is green and thin so it reads as "where the cable should be".
CABLE_COLOR = (51, 102, 230)
KEYPOINT_COLOR = (255, 128, 0)
GOAL_COLOR = (40, 190, 90)
GRIPPER_COLORS = ((220, 80, 60), (170, 90, 230))
AXES_COLOR = (160, 160, 160)
REWARD_COLORS = {
    "total": (235, 235, 235),
    "error": (70, 130, 230),
    "milestone": (240, 160, 40),
    "success": (60, 190, 90),
    "unsafe": (220, 60, 60),
}
PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)
"""Colours of the episodes' error curves (matplotlib's tab10), and of unknown terms/stages."""

GOAL_DASHES = ((0.0, 0.25), (0.5, 0.75))
"""Fractions of each goal segment drawn, so the target reads as a dashed line."""

# Draw order inside the 2D view: higher is on top. The goal goes under the cable so the
# cable stays visible when it reaches the target.
_ORDER_AXES, _ORDER_GOAL, _ORDER_CABLE, _ORDER_KEYPOINTS, _ORDER_GRIPPERS = 5.0, 10.0, 20.0, 30.0, 40.0


def to_view(xy: np.ndarray) -> np.ndarray:
    """Table-frame points ``(..., 2)`` to rerun 2D view coordinates (y flipped)."""
    return np.asarray(xy, dtype=np.float64)[..., :2] * TABLE_TO_VIEW


def validate_episode(ep: EpisodeData) -> None:
    """Check that an episode's arrays have consistent shapes before anything is logged.

    Args:
        ep: The episode.

    Raises:
        DataError: Naming the first array whose shape does not match ``T = ep.n_steps``.

    """
    n = ep.n_steps
    if ep.dr.ndim != 3:
        raise DataError(f"episode {ep.episode_id}: dr has shape {ep.dr.shape}, expected (T, 2, 3)")
    expected: dict[str, tuple[np.ndarray, tuple[int | None, ...]]] = {
        "t": (ep.t, (n + 1,)),
        "X": (ep.X, (n + 1, None, 2)),
        "goal": (ep.goal, (n + 1, ep.X.shape[1] if ep.X.ndim == 3 else None, 2)),
        "r": (ep.r, (n + 1, len(GRIPPER_NAMES), 3)),
        "error": (ep.error, (n + 1,)),
        "reward": (ep.reward, (n,)),
    }
    expected.update({f"terms[{name!r}]": (np.asarray(v), (n,)) for name, v in ep.terms.items()})
    for name, (arr, shape) in expected.items():
        arr = np.asarray(arr)
        ok = arr.ndim == len(shape) and all(
            s is None or a == s for a, s in zip(arr.shape, shape, strict=True)
        )
        if not ok:
            want = "(" + ", ".join("K" if s is None else str(s) for s in shape) + ")"
            raise DataError(
                f"episode {ep.episode_id}: {name} has shape {arr.shape}, expected {want} for {n} steps"
            )
    if len(ep.stage) != n:
        raise DataError(f"episode {ep.episode_id}: stage has {len(ep.stage)} entries, expected {n}")
    if not np.all(np.isfinite(ep.t)):
        raise DataError(f"episode {ep.episode_id}: the clock t has non-finite values")


def scene_bounds(episodes: Sequence[EpisodeData], margin: float = 0.05) -> Bounds2D:
    """Region of the 2D view that holds every cable, goal and gripper of ``episodes``.

    Args:
        episodes: Episodes to fit.
        margin: Space (m) added on every side, on top of the gripper drawings.

    Returns:
        The bounds in view coordinates (y flipped), as the blueprint expects them.

    """
    bounds = points_bounds([a for ep in episodes for a in (ep.X, ep.goal, ep.r[..., :2])], margin)
    return Bounds2D((-0.5, 0.5), (-0.5, 0.5)) if bounds is None else bounds


def points_bounds(point_sets: Sequence[np.ndarray], margin: float = 0.05) -> Bounds2D | None:
    """Region of the 2D view that holds every finite point of ``point_sets`` (table frame, ``(..., 2)``).

    Args:
        point_sets: Point arrays in the table frame.
        margin: Space (m) added on every side, on top of the gripper drawings.

    Returns:
        The bounds in view coordinates (y flipped), or ``None`` when there is no finite point.
    """
    if not point_sets:
        return None
    pts = np.concatenate([to_view(np.asarray(a, dtype=np.float64)).reshape(-1, 2) for a in point_sets])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        return None
    pad = margin + HEADING_LENGTH
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    return Bounds2D((float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1])))


def _json_default(value: Any) -> Any:
    # numpy scalars and arrays, dataclasses already turned into dicts by the logger.
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _find(config: dict[str, Any], keys: Sequence[str]) -> Any:
    """First value stored under one of ``keys``, searching nested dicts breadth-first."""
    queue: list[dict[str, Any]] = [config]
    while queue:
        level = queue.pop(0)
        for key in keys:
            if key in level:
                return level[key]
        queue.extend(v for v in level.values() if isinstance(v, dict))
    return None


def _short(value: Any, limit: int = 160) -> str:
    if value is None:
        return "—"
    if isinstance(value, dict):
        text = ", ".join(f"{k}={_short(v, limit)}" for k, v in value.items())
    elif isinstance(value, float):
        text = f"{value:g}"
    else:
        text = json.dumps(value, default=_json_default) if not isinstance(value, str) else value
    text = text.replace("|", "\\|").replace("\n", " ")
    return text if len(text) <= limit else text[: limit - 1] + "…"


def end_reason(ep: EpisodeData) -> str:
    """Why ``ep`` ended: its ``end_reason``, else what its last terminated/truncated flag says."""
    if ep.end_reason:
        return ep.end_reason
    if ep.n_steps and bool(ep.terminated[-1]):
        return "terminated"
    if ep.n_steps and bool(ep.truncated[-1]):
        return "truncated"
    return "unknown"


def config_markdown(ep: EpisodeData) -> str:
    """Markdown summary of an episode: seed, material, initial condition, outcome, full config.

    Args:
        ep: The episode; its ``config`` may be nested (``{"env": {"seed": ...}}``).

    Returns:
        A markdown document: a table of the facts a person looks for first, then the whole
        configuration as JSON.

    """
    cfg = ep.config or {}
    final_mm = float(ep.error[-1]) * 1e3 if len(ep.error) else math.nan
    rows = [
        ("episode", ep.episode_id),
        ("steps", f"{ep.n_steps} ({ep.t[-1] - ep.t[0]:.2f} s)" if len(ep.t) else str(ep.n_steps)),
        ("ended", end_reason(ep)),
        ("e start → end", f"{float(ep.error[0]) * 1e3:.1f} → {final_mm:.1f} mm" if len(ep.error) else "—"),
        ("return", f"{float(np.sum(ep.reward)):.3f}"),
        ("seed", _short(_find(cfg, ("seed",)))),
        ("material", _short(_find(cfg, ("material",)))),
        ("init condition", _short(_find(cfg, ("init", "init_condition", "initial_condition", "reset")))),
        ("stages", ", ".join(dict.fromkeys(ep.stage)) or "—"),
    ]
    table = "\n".join(f"| {k} | {_short(v)} |" for k, v in rows)
    body = json.dumps(cfg, indent=2, sort_keys=True, default=_json_default)
    return (
        f"# {ep.episode_id}\n\n| | |\n|---|---|\n{table}\n\n"
        "The scene is drawn in the table frame (x right, y up); the viewer's hover read-out "
        "shows -y because rerun's 2D view points y down. Gripper arrow labels give true poses.\n\n"
        f"## Configuration\n\n```json\n{body}\n```\n"
    )


def _color_for(name: str) -> tuple[int, int, int]:
    # crc32 rather than hash(): Python salts str hashes per process, and a stage should keep
    # its colour from one replay to the next.
    return PALETTE[zlib.crc32(name.encode()) % len(PALETTE)]


def _goal_dashes(goal: np.ndarray) -> np.ndarray:
    """Dashes along each goal polyline: ``(N, K, 2)`` -> ``(N, (K - 1) * len(GOAL_DASHES), 2, 2)``."""
    start, delta = goal[:, :-1], goal[:, 1:] - goal[:, :-1]
    dashes = [
        np.stack([start + a * delta, start + b * delta], axis=-2)  # (N, K-1, 2 ends, 2)
        for a, b in GOAL_DASHES
    ]
    return np.stack(dashes, axis=2).reshape(goal.shape[0], -1, 2, 2)


def _gripper_outlines(r: np.ndarray) -> np.ndarray:
    """Outline each gripper as a closed square turned by its yaw: ``(N, G, 3)`` -> ``(N, G, 5, 2)``."""
    h = GRIPPER_HALF_SIZE
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h], [-h, -h]])
    c, s = np.cos(r[..., 2]), np.sin(r[..., 2])
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (N, G, 2, 2)
    return r[..., None, :2] + np.einsum("ngij,pj->ngpi", rot, corners)


def _log_static_scene(rec: rr.RecordingStream, paths: EpisodePaths, n_keypoints: int) -> None:
    # Table-frame axes at the origin: a person can check at a glance that +y points up.
    rec.log(
        paths.axes,
        rr.Arrows2D(
            origins=[[0.0, 0.0], [0.0, 0.0]],
            vectors=to_view(np.array([[0.1, 0.0], [0.0, 0.1]])),
            colors=[AXES_COLOR, AXES_COLOR],
            labels=["x", "y"],
            radii=-1.0,
            show_labels=True,
            draw_order=_ORDER_AXES,
        ),
        static=True,
    )
    # Static styling; the temporal geometry comes from send_columns below. Negative radii
    # are UI points, so thin lines stay thin however far the user zooms.
    rec.log(
        paths.cable,
        rr.LineStrips2D.from_fields(
            colors=[CABLE_COLOR],
            radii=[CABLE_RADIUS],
            labels=["X"],
            show_labels=False,
            draw_order=_ORDER_CABLE,
        ),
        static=True,
    )
    rec.log(
        paths.keypoints,
        rr.Points2D.from_fields(
            colors=[KEYPOINT_COLOR],
            radii=[-3.0],
            labels=[f"kp {i}" for i in range(n_keypoints)],
            show_labels=False,
            draw_order=_ORDER_KEYPOINTS,
        ),
        static=True,
    )
    rec.log(
        paths.goal,
        rr.LineStrips2D.from_fields(
            colors=[GOAL_COLOR], radii=[-1.0], labels=["goal"], show_labels=False, draw_order=_ORDER_GOAL
        ),
        static=True,
    )
    rec.log(
        paths.goal_keypoints,
        rr.Points2D.from_fields(
            colors=[GOAL_COLOR],
            radii=[-2.0],
            labels=[f"goal kp {i}" for i in range(n_keypoints)],
            show_labels=False,
            draw_order=_ORDER_GOAL,
        ),
        static=True,
    )
    rec.log(
        paths.grippers,
        rr.LineStrips2D.from_fields(
            colors=list(GRIPPER_COLORS),
            radii=[-1.5],
            labels=list(GRIPPER_NAMES),
            show_labels=True,
            draw_order=_ORDER_GRIPPERS,
        ),
        static=True,
    )
    rec.log(
        paths.headings,
        rr.Arrows2D.from_fields(
            colors=list(GRIPPER_COLORS), radii=[-1.5], show_labels=False, draw_order=_ORDER_GRIPPERS
        ),
        static=True,
    )


def _gripper_labels(r: np.ndarray) -> list[str]:
    return [
        f"{GRIPPER_NAMES[g]}: x={pose[0]:+.3f} m, y={pose[1]:+.3f} m, yaw={math.degrees(pose[2]):+.1f}°"
        for row in r
        for g, pose in enumerate(row)
    ]


def log_episode(rec: rr.RecordingStream, ep: EpisodeData, color: tuple[int, int, int] = PALETTE[0]) -> None:
    """Log one episode into ``rec`` under ``episodes/<episode id>/``.

    Args:
        rec: The recording to log into (any sink).
        ep: The episode; validated first, so nothing is logged for a malformed one.
        color: Colour of this episode's error curve, to tell episodes apart in the overlay.

    Raises:
        DataError: If the episode's arrays have inconsistent shapes.

    """
    validate_episode(ep)
    paths = EpisodePaths.of(ep.episode_id)
    n_obs, n_steps = ep.n_steps + 1, ep.n_steps
    n_kp = int(ep.X.shape[1])
    n_grip = int(ep.r.shape[1])
    t = np.asarray(ep.t, dtype=np.float64)
    obs_index = [rr.TimeColumn(SIM_TIME, duration=t), rr.TimeColumn(STEP, sequence=np.arange(n_obs))]

    _log_static_scene(rec, paths, n_kp)
    rec.log(paths.config, rr.TextDocument(config_markdown(ep), media_type=rr.MediaType.MARKDOWN), static=True)

    # --- scene: one row per observation k = 0..T ---------------------------------------
    rec.send_columns(
        paths.cable,
        indexes=obs_index,
        columns=rr.LineStrips2D.columns(strips=to_view(ep.X)).partition([1] * n_obs),
    )
    rec.send_columns(
        paths.keypoints,
        indexes=obs_index,
        columns=rr.Points2D.columns(positions=to_view(ep.X).reshape(-1, 2)).partition([n_kp] * n_obs),
    )
    dashes = to_view(_goal_dashes(np.asarray(ep.goal, dtype=np.float64)))
    rec.send_columns(
        paths.goal,
        indexes=obs_index,
        columns=rr.LineStrips2D.columns(strips=dashes.reshape(-1, 2, 2)).partition([dashes.shape[1]] * n_obs),
    )
    rec.send_columns(
        paths.goal_keypoints,
        indexes=obs_index,
        columns=rr.Points2D.columns(positions=to_view(ep.goal).reshape(-1, 2)).partition([n_kp] * n_obs),
    )
    r = np.asarray(ep.r, dtype=np.float64)
    outlines = to_view(_gripper_outlines(r))
    rec.send_columns(
        paths.grippers,
        indexes=obs_index,
        columns=rr.LineStrips2D.columns(strips=outlines.reshape(-1, 5, 2)).partition([n_grip] * n_obs),
    )
    heading = np.stack([np.cos(r[..., 2]), np.sin(r[..., 2])], axis=-1) * HEADING_LENGTH
    rec.send_columns(
        paths.headings,
        indexes=obs_index,
        columns=rr.Arrows2D.columns(
            origins=to_view(r[..., :2]).reshape(-1, 2),
            vectors=to_view(heading).reshape(-1, 2),
            labels=_gripper_labels(r),
        ).partition([n_grip] * n_obs),
    )

    # --- time series --------------------------------------------------------------------
    rec.log(paths.error_mm, rr.SeriesLines(colors=[color], names=[ep.episode_id], widths=[2.0]), static=True)
    rec.send_columns(
        paths.error_mm, indexes=obs_index, columns=rr.Scalars.columns(scalars=np.asarray(ep.error) * 1e3)
    )
    if n_steps == 0:
        # An episode stopped right after reset has no transitions: nothing per step to log.
        return

    # Per-step values belong to the transition into observation k, so they sit at k = 1..T.
    step_index = [rr.TimeColumn(SIM_TIME, duration=t[1:]), rr.TimeColumn(STEP, sequence=np.arange(1, n_obs))]
    known = [name for name in REWARD_TERMS if name in ep.terms]
    series = {"total": ep.reward, **{n: ep.terms[n] for n in known + sorted(set(ep.terms) - set(known))}}
    for name, values in series.items():
        path = paths.reward_series(name)
        label = "reward (total)" if name == "total" else name
        rec.log(
            path,
            rr.SeriesLines(colors=[REWARD_COLORS.get(name, _color_for(name))], names=[label]),
            static=True,
        )
        rec.send_columns(
            path, indexes=step_index, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))
        )

    texts = [
        stage if k == 0 or stage == ep.stage[k - 1] else f"{stage}  (switched from {ep.stage[k - 1]})"
        for k, stage in enumerate(ep.stage)
    ]
    rec.send_columns(
        paths.stage,
        indexes=step_index,
        columns=rr.TextLog.columns(
            text=texts, level=[rr.TextLogLevel.INFO] * n_steps, color=[_color_for(s) for s in ep.stage]
        ),
    )
    reason = end_reason(ep)
    rec.set_time(SIM_TIME, duration=float(t[-1]))
    rec.set_time(STEP, sequence=n_steps)
    rec.log(
        paths.outcome,
        rr.TextLog(
            f"episode ended: {reason} after {n_steps} steps, e = {float(ep.error[-1]) * 1e3:.1f} mm",
            level=rr.TextLogLevel.INFO if reason == "success" else rr.TextLogLevel.WARN,
        ),
    )
    # The time set above is sticky on this stream; clear it so later log calls don't inherit it.
    rec.reset_time()


def _check_ids(episodes: Sequence[EpisodeData]) -> None:
    seen: set[str] = set()
    for ep in episodes:
        if ep.episode_id in seen:
            raise DataError(f"episode id {ep.episode_id!r} appears twice; replay needs distinct ids")
        seen.add(ep.episode_id)


def log_episodes(rec: rr.RecordingStream, episodes: Sequence[EpisodeData]) -> None:
    """Log several episodes into ``rec``, each under its own prefix and error-curve colour.

    Args:
        rec: The recording to log into.
        episodes: Episodes with distinct ids.

    Raises:
        DataError: If an episode is malformed or two share an id.

    """
    _check_ids(episodes)
    for i, ep in enumerate(episodes):
        log_episode(rec, ep, color=PALETTE[i % len(PALETTE)])


def blueprint_for(episodes: Sequence[EpisodeData]) -> rrb.Blueprint:
    """Build the default layout for ``episodes``, with scene bounds fitted to their data."""
    return replay_blueprint([ep.episode_id for ep in episodes], scene_bounds(episodes))


def viewer_command(rrd: Path) -> list[str]:
    """Command line that opens ``rrd`` in a rerun viewer (the SDK's own executable)."""
    return [sys.executable, "-m", "rerun", str(rrd)]


def episodes_to_recording(
    episodes: Sequence[EpisodeData],
    *,
    out: Path | None = None,
    spawn: bool = False,
    recording_name: str | None = None,
    recording_id: str | None = None,
) -> Path | None:
    """Build one rerun recording of ``episodes``, with its blueprint, and save and/or show it.

    Args:
        episodes: Episodes to replay (at least one, distinct ids).
        out: Write the recording to this ``.rrd`` file (parent folders are created).
        spawn: Open a rerun viewer on it. With ``out`` too, the viewer opens the written
            file; without, the data streams straight into a newly spawned viewer.
        recording_name: Name shown in the viewer's recording list, e.g. the dataset name.
        recording_id: Fixed recording id; ``None`` for a random one. Two files with the same
            id merge into one recording when opened together.

    Returns:
        ``out`` once fully written (footer included), or ``None`` if only a viewer was spawned.

    Raises:
        ValueError: If neither ``out`` nor ``spawn`` is given, ``episodes`` is empty, or
            ``out`` does not end in ``.rrd``.
        DataError: If an episode is malformed or two share an id (nothing is written).

    """
    if not episodes:
        raise ValueError("no episodes to replay")
    if out is None and not spawn:
        raise ValueError("give an output .rrd path, ask to spawn a viewer, or both")
    if out is not None and out.suffix != ".rrd":
        raise ValueError(f"the output file must end in .rrd, got {out}")
    # Validate everything before opening a sink, so a bad episode leaves no half-written file.
    _check_ids(episodes)
    for ep in episodes:
        validate_episode(ep)
    blueprint = blueprint_for(episodes)

    return write_recording(
        blueprint,
        lambda rec: log_episodes(rec, episodes),
        out=out,
        spawn=spawn,
        recording_name=recording_name,
        recording_id=recording_id,
    )


def write_recording(
    blueprint: rrb.Blueprint,
    log: Callable[[rr.RecordingStream], None],
    *,
    out: Path | None,
    spawn: bool,
    recording_name: str | None = None,
    recording_id: str | None = None,
) -> Path | None:
    """Run ``log`` into a new recording saved to ``out`` and/or shown in a spawned viewer.

    The sink is attached before anything is logged (``blueprint`` as its default layout); if
    ``log`` raises, a half-written ``out`` is deleted. With both ``out`` and ``spawn`` the
    viewer opens the finished file and outlives this process.

    Returns:
        ``out`` once fully written (footer included), or ``None`` if only a viewer was spawned.
    """
    rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=recording_id)
    if out is not None:
        claim_file(out, "dlotk replay", own=is_recording)  # an earlier recording is replaced, nothing else
        out.parent.mkdir(parents=True, exist_ok=True)
        # Sinks must be attached before logging; default_blueprint makes the file open laid out.
        rec.save(out, default_blueprint=blueprint)
    else:
        rec.spawn(default_blueprint=blueprint)
    if recording_name:
        rec.send_recording_name(recording_name)
    try:
        log(rec)
    except BaseException:
        rec.disconnect()
        if out is not None:
            out.unlink(missing_ok=True)  # a half-written .rrd would only mislead
        raise
    rec.flush()
    # Dropping the sink is what writes the .rrd footer and closes the file.
    rec.disconnect()
    if out is not None and spawn:
        subprocess.Popen(
            viewer_command(out),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # the viewer outlives this command
        )
    return out
