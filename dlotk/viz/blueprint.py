"""Entity paths and the default viewer layout of a dlotk replay recording.

The paths and the blueprint live together because the blueprint addresses entities by
path: keeping both in one module means a renamed entity cannot silently leave a view
empty.

Layout (one recording, every episode under its own prefix)::

    +------------------------------------+---------------------------+
    | tabs, one per episode:             | shape error e [mm]        |
    |   scene (Spatial2DView)            |   (all episodes overlaid) |
    |   reward terms | configuration     +---------------------------+
    |   (TimeSeries) | (TextDocument)    | stage (TextLogView)       |
    +------------------------------------+---------------------------+
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import rerun as rr
import rerun.blueprint as rrb

ROOT = "episodes"
"""Every episode's entities live under ``episodes/<episode id>/``."""

SIM_TIME = "sim_time"
"""Timeline of the episode clock ``t`` (a duration, seconds from the episode's own clock)."""

STEP = "step"
"""Timeline of the observation index ``k`` (0 = after reset, ``k`` = after action ``k - 1``)."""

MAX_SCENE_TABS = 12
"""Episodes beyond this many still get logged and plotted, but no tab of their own: a
blueprint with hundreds of tabs is unusable and slow to open. A user can still add a view
for any episode from the viewer's blueprint panel."""


@dataclass(frozen=True)
class EpisodePaths:
    """Entity paths of one episode.

    Attributes:
        root: ``episodes/<id>``.
        scene: Parent of everything drawn in the 2D view (origin of its Spatial2DView).
        axes: Static table-frame axes, so a viewer can see x right and y up.
        cable: Current shape X as one line strip per observation.
        keypoints: The 13 keypoints of X.
        goal: Target shape X^d, drawn as dashes.
        goal_keypoints: The 13 target keypoints.
        grippers: Gripper outlines (rotated squares) showing position and yaw.
        headings: Gripper yaw as arrows, labelled with the pose in table coordinates.
        error_mm: Shape error e in millimetres, one value per observation.
        reward: Parent of the reward series (``total`` plus one per term).
        stage: Controller or stage that acted at each step (TextLog).
        outcome: One TextLog entry at the last step saying why the episode ended.
        config: The episode configuration as a markdown TextDocument (static).
        camera: The camera's frames (JPEG), in a live view of a rig run (:mod:`dlotk.viz.live`).
        command: The increment commanded at each step, one series per gripper and axis
            (live view).

    """

    root: str
    scene: str
    axes: str
    cable: str
    keypoints: str
    goal: str
    goal_keypoints: str
    grippers: str
    headings: str
    error_mm: str
    reward: str
    stage: str
    outcome: str
    config: str
    camera: str
    command: str

    @classmethod
    def of(cls, episode_id: str) -> EpisodePaths:
        """Paths of the episode with this id (escaped, so any id makes one path part)."""
        root = f"{ROOT}/{rr.escape_entity_path_part(episode_id)}"
        scene = f"{root}/scene"
        return cls(
            root=root,
            scene=scene,
            axes=f"{scene}/axes",
            cable=f"{scene}/cable",
            keypoints=f"{scene}/keypoints",
            goal=f"{scene}/goal",
            goal_keypoints=f"{scene}/goal_keypoints",
            grippers=f"{scene}/grippers",
            headings=f"{scene}/gripper_yaw",
            error_mm=f"{root}/error_mm",
            reward=f"{root}/reward",
            stage=f"{root}/stage",
            outcome=f"{root}/outcome",
            config=f"{root}/config",
            camera=f"{root}/camera",
            command=f"{root}/command",
        )

    def reward_series(self, name: str) -> str:
        """Path of the reward series ``name`` (``"total"`` or a term name)."""
        return f"{self.reward}/{rr.escape_entity_path_part(name)}"


@dataclass(frozen=True)
class Bounds2D:
    """Axis-aligned region of the 2D view, in view coordinates (y already flipped).

    Attributes:
        x_range: ``(min, max)`` in metres.
        y_range: ``(min, max)`` in metres.

    """

    x_range: tuple[float, float]
    y_range: tuple[float, float]


def _scene_view(episode_id: str, bounds: Bounds2D | None) -> rrb.Spatial2DView:
    """The 2D scene of one episode, in the table frame, within ``bounds`` (``None``: fitted)."""
    return rrb.Spatial2DView(
        origin=EpisodePaths.of(episode_id).scene,
        name=f"{episode_id}: scene (table frame, x right, y up)",
        # Fixed bounds: the camera would otherwise auto-fit to the first frame and cut off a
        # cable that later swings outside it. All episodes share them, so tabs compare 1:1.
        visual_bounds=(
            rrb.VisualBounds2D(x_range=list(bounds.x_range), y_range=list(bounds.y_range))
            if bounds is not None
            else None
        ),
    )


def _scene_tab(episode_id: str, bounds: Bounds2D | None) -> rrb.Container:
    paths = EpisodePaths.of(episode_id)
    scene = _scene_view(episode_id, bounds)
    rewards = rrb.TimeSeriesView(
        origin=paths.reward,
        name=f"{episode_id}: reward terms",
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftBottom),
    )
    config = rrb.TextDocumentView(origin=paths.config, name=f"{episode_id}: configuration")
    return rrb.Vertical(
        scene,
        rrb.Horizontal(rewards, config, column_shares=[3, 2]),
        row_shares=[3, 2],
        name=episode_id,
    )


def replay_blueprint(
    episode_ids: Sequence[str],
    bounds: Bounds2D | None = None,
    max_scene_tabs: int = MAX_SCENE_TABS,
) -> rrb.Blueprint:
    """Default layout for a replay of ``episode_ids``.

    Args:
        episode_ids: Episodes in the recording, in display order.
        bounds: Region every scene view shows; ``None`` lets the viewer fit the data.
        max_scene_tabs: At most this many episodes get a scene tab (the first ones).

    Returns:
        A blueprint with one scene tab per episode (scene, reward terms, configuration) on
        the left and, on the right, the shape error of all episodes overlaid above a text
        log of the acting stage. The time panel starts on the :data:`SIM_TIME` timeline.

    Raises:
        ValueError: If ``episode_ids`` is empty.

    """
    if not episode_ids:
        raise ValueError("a replay blueprint needs at least one episode")
    all_paths = [EpisodePaths.of(i) for i in episode_ids]
    tabs = rrb.Tabs(*(_scene_tab(i, bounds) for i in episode_ids[:max_scene_tabs]), active_tab=0)
    # Listing each error entity (rather than one `episodes/**` query) keeps the reward
    # series, which are scalars too, out of the error plot.
    error = rrb.TimeSeriesView(
        origin="/",
        contents=[f"+ /{p.error_mm}" for p in all_paths],
        name="shape error e [mm]",
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightTop),
    )
    stage = rrb.TextLogView(
        origin="/",
        contents=[c for p in all_paths for c in (f"+ /{p.stage}", f"+ /{p.outcome}")],
        name="stage",
    )
    return rrb.Blueprint(
        rrb.Horizontal(tabs, rrb.Vertical(error, stage, row_shares=[3, 2]), column_shares=[3, 2]),
        rrb.TimePanel(timeline=SIM_TIME),
        # Without this the viewer adds its own views for every entity on top of ours.
        auto_views=False,
    )


def live_blueprint(
    episode_id: str, episode_ids: Sequence[str], camera: bool, bounds: Bounds2D | None = None
) -> rrb.Blueprint:
    """Layout of a live view (:mod:`dlotk.viz.live`) while episode ``episode_id`` runs.

    Args:
        episode_id: The episode running now: its camera, scene, commands and stage are shown.
        episode_ids: Every episode so far (this one included): their error curves overlay.
        camera: Whether the run has a camera (``dlotk run``) to show beside the scene.
        bounds: Region the scene view shows; ``None`` lets the viewer fit the data.

    Returns:
        A blueprint with the camera (if any) above the scene on the left and, on the right,
        the shape error of every episode so far above the current episode's commands and
        stage. The time panel follows the :data:`SIM_TIME` timeline as data comes in.
    """
    paths = EpisodePaths.of(episode_id)
    scene = _scene_view(episode_id, bounds)
    left: rrb.Container | rrb.View = scene
    if camera:
        image = rrb.Spatial2DView(origin=paths.camera, name=f"{episode_id}: camera")
        left = rrb.Vertical(image, scene, row_shares=[1, 1])
    error = rrb.TimeSeriesView(
        origin="/",
        contents=[f"+ /{EpisodePaths.of(i).error_mm}" for i in episode_ids],
        name="shape error e [mm]",
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightTop),
    )
    command = rrb.TimeSeriesView(
        origin=paths.command,
        name=f"{episode_id}: commands [mm, deg per step]",
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftBottom),
    )
    stage = rrb.TextLogView(
        origin="/", contents=[f"+ /{paths.stage}", f"+ /{paths.outcome}"], name=f"{episode_id}: stage"
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(error, command, stage, row_shares=[3, 2, 1]), column_shares=[3, 2]),
        rrb.TimePanel(timeline=SIM_TIME, play_state="following"),
        auto_views=False,
    )
