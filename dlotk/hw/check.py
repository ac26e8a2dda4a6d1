"""``dlotk rig check``: is the rig ready? Every device connected, the markers tracked, the loop on time.

:func:`check_rig` builds the rig's devices as ``dlotk run`` does (:func:`~dlotk.hw.session.open_rig`),
connects them and uses them read-only: nothing is sent to an arm. It reports what it found (the
camera's serial number and mode, each arm's mode, pose and clock offset), then reads the camera
for a few seconds, tracks every frame with the rig's own :class:`~dlotk.hw.tracker.MarkerTracker`
and, unless told not to, streams each frame with the tracked markers drawn on it to a rerun
viewer on this machine (:mod:`dlotk.viz.live`'s: spawned bound to 127.0.0.1, or ``--live-url``).

What it measures, frame by frame: the markers found (measured, not estimated), their blob sizes,
frames dropped by the camera and frames whose tracking is lost (the run's own
:class:`~dlotk.hw.rig.Watchdog` judges them), and the loop's latency budget (waiting for the
frame, tracking it, against the camera period, as ``run.json`` reports it). On the twin it also
compares the tracked markers with the simulator's true ones.

The verdict is one line, ``ready: ...`` or ``not ready: <the first reason>``, from the rules in
:func:`verdict` (its thresholds are this module's constants). ``--tune-markers`` first fits the
tracker's colour ranges and blob filters (:mod:`dlotk.hw.tune`) from a few frames, writes them to
a copy of the rig file (or the file itself), and checks with them.

With ``--out`` the report is written as ``check.json`` and ``check.md``, with ``check.png`` (the
frame with the fewest markers found, annotated), ``frames.png`` (markers found and latency per
frame) and, after a tune, ``tune.png`` (one frame with the old and the new settings).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from dlotk.errors import DlotkError
from dlotk.eval.episode_settings import live_any_host_setting
from dlotk.hw.base import Frame, HardwareError, SafetyStopError, StaleFrameError
from dlotk.hw.config import (
    SIM_TWIN,
    TUNED_KEYS,
    RigConfig,
    RigConfigError,
    TrackerConfig,
    load_rig_config,
    plain,
    replace_table_keys,
    tracker_values,
    twin_rig_toml,
)
from dlotk.hw.tracker import BlobDetector, MarkerTracker, Tracking
from dlotk.outputs import check_parents, claim_folder, write_atomic
from dlotk.progress import Progress, ProgressFn
from dlotk.settings import check_settings, setting

if TYPE_CHECKING:
    from dlotk.hw.rig import Rig, RigObservation
    from dlotk.hw.tune import MarkerFit
    from dlotk.hw.twin import TwinWorld
    from dlotk.viz.live import LiveView

READY_FOUND_FRACTION = 0.95
"""Ready: every marker found in at least this share of the frames."""

MAX_LOST_FRACTION = 0.05
"""Ready: the tracking lost in at most this share of the frames."""

MAX_DROPPED_FRACTION = 0.05
"""Ready: at most this share of the camera's frames dropped."""

MAX_TRACK_FRACTION = 0.5
"""Ready: tracking a frame takes (99th percentile) at most this share of the camera period,
leaving the rest to the controller and the commands."""

MIN_FPS_FRACTION = 0.9
"""Ready (hardware): the camera delivers at least this share of its configured rate."""

TWIN_RMS_MM = 1.0
"""Ready (twin): the tracked markers within this RMS of the simulator's true ones (mm). The
twin's markers are tracked to 0.1-0.4 mm (tests/test_tracker.py); a millimetre means the
settings find something else."""

MADE_BY = "dlotk rig check"
"""What ``check.json`` says made it (``made_by``), so that a later check knows its own report."""

MAX_TIMEOUTS = 3
"""Frame timeouts in a row after which the check stops reading the camera."""

ENTITY = "check"
"""Root of the check's rerun entities: ``check/camera`` (annotated frames), ``check/markers``
(found and blobs per frame), ``check/latency_ms`` (capture and tracking), ``check/verdict``."""

COLORS = {"seen": (60, 220, 60), "from_end": (0, 170, 255), "unseen": (150, 150, 150), "lost": (40, 40, 230)}
"""BGR colours of the annotations: measured markers, end markers filled from a gripper, estimates, a lost frame's header."""


@dataclass(frozen=True)
class RigCheckConfig:
    """Configuration of ``dlotk rig check``; validated on creation.

    Attributes:
        rig: ``"sim-twin"`` or a rig TOML file.
        seconds: How long to stream and track (on the twin its clock, frames / fps).
        frames: Frames to stream and track instead of ``seconds``.
        view: Stream the annotated frames to a rerun viewer (spawned unless ``live_url``).
        live_url: The viewer to stream to (``rerun+http://HOST:PORT/proxy``); ``None``: spawn one.
        live_any_host: Take a ``live_url`` whose host is not loopback.
        out: Folder for the report files (new, empty, or an earlier check's with ``force``).
        tune_markers: Fit the tracker's colour ranges and blob filters before the check.
        tune_frames: Frames the fit uses.
        write: Write the tuned ``[tracker]`` into the rig file itself, instead of a copy.
        tuned_out: Where the tuned rig file goes (default: ``RIG.tuned.toml`` beside the rig file;
            needed with the twin, which has no file).
        force: Replace an existing ``tuned_out`` file, or an ``out`` folder of an earlier check.
        command: The command line, recorded in the report.
    """

    rig: str = setting(SIM_TWIN, "--rig", "sim-twin, or a rig TOML file.")
    seconds: float = setting(
        5.0, "--seconds", "Stream and track for this long (s; on the twin, its own clock).", lo=0.1, hi=3600.0
    )
    frames: int | None = setting(
        None, "--frames", "Stream and track this many frames instead of --seconds.", lo=1, hi=1_000_000
    )
    view: bool = setting(
        True,
        "--view",
        "Stream the camera, tracked markers drawn on it, to a rerun viewer (spawned, bound to 127.0.0.1).",
        off="--no-view",
    )
    live_url: str | None = setting(
        None,
        "--live-url",
        "Stream to the rerun viewer already open at this URL, e.g. rerun+http://127.0.0.1:9876/proxy (loopback only).",
    )
    live_any_host: bool = live_any_host_setting()
    out: Path | None = setting(
        None, "--out", "Write check.md, check.json and PNGs to this folder (new or empty).", short="-o"
    )
    tune_markers: bool = setting(
        False,
        "--tune-markers",
        "First fit the tracker's colour ranges and blob filters from --tune-frames frames showing every marker.",
    )
    tune_frames: int = setting(5, "--tune-frames", "Frames the --tune-markers fit uses.", lo=1, hi=100)
    write: bool = setting(
        False, "--write", "With --tune-markers: write the tuned tracker settings into the rig file itself."
    )
    tuned_out: Path | None = setting(
        None,
        "--tuned-out",
        "With --tune-markers: the tuned rig file (default: RIG.tuned.toml beside RIG.toml; needed with sim-twin).",
    )
    force: bool = setting(
        False, "--force", "Replace an existing --tuned-out file or an earlier check's --out."
    )
    command: str = "dlotk rig check"

    def __post_init__(self) -> None:
        from dlotk.viz.live import check_live_settings  # no rerun import: only the URL is parsed

        check_settings(self)
        if self.live_url is not None and not self.view:
            raise ValueError("view=False and live_url= contradict each other; give one of them")
        object.__setattr__(self, "view", check_live_settings(self.view, self.live_url, self.live_any_host))
        for name in ("write", "tuned_out"):
            if getattr(self, name) not in (False, None) and not self.tune_markers:
                raise ValueError(f"{name}={getattr(self, name)} only applies with tune_markers=True")
        if self.write and self.tuned_out is not None:
            raise ValueError(
                "write=True writes the rig file itself; leave out tuned_out=, or leave out write=True"
            )
        if self.tune_markers and self.is_twin and self.write:
            raise ValueError(
                f"write=True needs a rig file to write into; with rig={SIM_TWIN} give tuned_out= for a new twin rig file"
            )
        if self.tune_markers and self.is_twin and self.tuned_out is None:
            raise ValueError(
                f"tune_markers=True with rig={SIM_TWIN} writes a new twin rig file; give its path as tuned_out="
            )

    @property
    def is_twin(self) -> bool:
        """Whether the check runs on the twin with no rig file."""
        return self.rig == SIM_TWIN

    def tuned_path(self) -> Path | None:
        """Where a tune writes its rig file (``None`` without ``tune_markers``)."""
        if not self.tune_markers:
            return None
        if self.write:
            return Path(self.rig)
        if self.tuned_out is not None:
            return self.tuned_out
        source = Path(self.rig)
        return source.with_name(f"{source.stem}.tuned{source.suffix or '.toml'}")


@dataclass
class FrameRecord:
    """What the check measured on one frame."""

    index: int
    found: int
    blobs: int
    lost: bool
    reason: str
    usable: bool
    capture_s: float
    track_s: float
    age_s: float
    areas: np.ndarray
    rms_m: float | None = None


@dataclass
class CheckReport:
    """What ``dlotk rig check`` found.

    Attributes:
        ready: Whether the rig is ready.
        verdict: The one line: ``ready: ...`` or ``not ready: <first reason>``.
        summary: The JSON report (``check.json``).
        markdown: The same as markdown (``check.md``).
        tuned: The tuned rig file written, if any.
        files: The report files written under ``out``.
    """

    ready: bool
    verdict: str
    summary: dict[str, Any]
    markdown: str
    tuned: Path | None = None
    files: list[Path] = field(default_factory=list)


# -- devices ---------------------------------------------------------------------------------------


def describe_camera(camera: Any) -> dict[str, Any]:
    """The camera's ``describe()`` (kind, serial, mode, exposure), or what the protocol gives."""
    describe = getattr(camera, "describe", None)
    if callable(describe):
        return dict(describe())
    return {"kind": type(camera).__name__, "name": getattr(camera, "name", "")}


def arm_status(arm: Any) -> dict[str, Any]:
    """What the arm reports of itself without moving (its ``status()``; else its observation).

    A failure to read is reported under ``"error"``, not raised: the check says so and goes on.
    """
    try:
        status = getattr(arm, "status", None)
        if callable(status):
            st = dict(status())
        else:
            obs = arm.get_observation()
            st = {"mode": "unknown", "pose": obs["pose"], "clock_offset_s": None, "model": type(arm).__name__}
        st["pose"] = np.asarray(st["pose"], dtype=np.float64).reshape(3)
        return st
    except Exception as exc:
        return {"error": " ".join(str(exc).split()) or type(exc).__name__}


def arm_problem(status: dict[str, Any]) -> str:
    """Why an arm's status makes the rig not ready (``""``: none).

    The UR driver's mode reads ``"ROBOT MODE, SAFETY MODE"`` (``"RUNNING, NORMAL"``); a robot
    that is not running, a safety mode other than normal or reduced, a control script that is
    not running or free-drive (teach) mode each mean that ``dlotk run`` could not stream to it.
    """
    if "error" in status:
        return f"cannot read it ({status['error']})"
    if status.get("teach_mode"):
        return "it is in free-drive (teach) mode; leave it"
    if status.get("program_running") is False:
        return "its control script is not running (stopped by a protective stop or the pendant?)"
    mode = str(status.get("mode", ""))
    if "," in mode:
        robot, safety = (part.strip().upper() for part in mode.split(",", 1))
        if robot not in ("RUNNING", "UNKNOWN"):
            return f"robot mode {robot.lower()}; power it on and release the brakes"
        if safety not in ("NORMAL", "REDUCED", "UNKNOWN"):
            return f"safety mode {safety.lower()}; clear it on the pendant"
    return ""


def _pose_text(pose: np.ndarray) -> str:
    return f"x {pose[0]:+.3f} m, y {pose[1]:+.3f} m, yaw {np.degrees(pose[2]):+.1f} deg"


def _camera_text(info: dict[str, Any]) -> str:
    parts = [f"{info.get('kind', 'camera')} {info.get('name', '')!r}"]
    for key in ("product", "serial", "firmware"):
        if info.get(key):
            parts.append(f"{key} {info[key]}")
    mode = f"{info.get('width')}x{info.get('height')} at {info.get('fps'):g} fps"
    if info.get("measured_fps"):
        mode += f" (measured {info['measured_fps']:.1f})"
    parts.append(mode)
    if info.get("exposure") is not None:
        auto = info.get("auto_exposure")
        parts.append(
            f"exposure {info['exposure']:g}" + ("" if auto is None else (" (auto)" if auto else " (manual)"))
        )
    elif info.get("auto_exposure") is not None:
        parts.append("auto-exposure" if info["auto_exposure"] else "manual exposure")
    # The twin's appearance settings, where set (dlotk.hw.sim_camera.APPEARANCE).
    extra = ("marker_rgba", "light_diffuse", "light_ambient", "headlight_diffuse", "headlight_ambient")
    parts += [f"{k} {list(info[k])}" for k in extra if k in info]
    return ", ".join(parts)


def _arm_text(name: str, st: dict[str, Any]) -> str:
    if "error" in st:
        return f"arm {name}: cannot read its status: {st['error']}"
    offset = st.get("clock_offset_s")
    clock = "one clock (no offset)" if offset is None else f"clock offset {offset * 1e3:+.2f} ms"
    return f"arm {name}: {st.get('model', '')}, mode {st.get('mode', '?')}; {_pose_text(st['pose'])}; {clock}"


# -- drawing ---------------------------------------------------------------------------------------


def annotate(image: np.ndarray, tracking: Tracking, n: int, title: str = "") -> np.ndarray:
    """A copy of a BGR frame with the tracked markers drawn on it, and a header line.

    Measured markers are green circles, end markers filled from a gripper orange, estimates
    grey, each with its index; the chain is drawn through them. The header says how many
    markers were found and, when the tracking is lost, why (red).
    """
    out = image.copy()
    pts = tracking.pixels
    finite = np.all(np.isfinite(pts), axis=1)
    if np.count_nonzero(finite) >= 2:
        chain = np.round(pts[finite]).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [chain], False, (255, 255, 255), 1, cv2.LINE_AA)
    for i, (u, v) in enumerate(pts):
        if not finite[i]:
            continue
        key = "seen" if tracking.visible[i] else ("from_end" if tracking.from_ends[i] else "unseen")
        centre = (round(float(u)), round(float(v)))
        cv2.circle(out, centre, 7, COLORS[key], 2 if key == "seen" else 1, cv2.LINE_AA)
        cv2.putText(
            out,
            str(i),
            (centre[0] + 6, centre[1] - 8),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            COLORS[key],
            1,
            cv2.LINE_AA,
        )
    found = int(np.count_nonzero(tracking.visible))
    text = f"{title}frame {tracking.index}: {found}/{n} markers found, {tracking.n_blobs} blobs"
    if tracking.lost:
        text += f"; LOST: {tracking.reason}"
    cv2.rectangle(out, (0, 0), (out.shape[1], 22), (0, 0, 0), -1)
    color = COLORS["lost"] if tracking.lost else (255, 255, 255)
    cv2.putText(out, text[:110], (6, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
    return out


def _jpeg(image: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY), quality])
    if not ok:
        raise HardwareError("cannot encode the annotated frame as JPEG")
    return buf.tobytes()


class _View:
    """The check's rerun stream: annotated frames, markers found, latency, the verdict."""

    def __init__(self, live: LiveView) -> None:
        import rerun.blueprint as rrb

        self.live = live
        blueprint = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial2DView(origin=f"{ENTITY}/camera", name="camera, tracked markers"),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin=f"{ENTITY}/markers", name="markers found, blobs"),
                    rrb.TimeSeriesView(origin=f"{ENTITY}/latency_ms", name="latency [ms]"),
                    rrb.TextLogView(origin=f"{ENTITY}/verdict", name="verdict"),
                    row_shares=[2, 2, 1],
                ),
                column_shares=[3, 2],
            ),
            rrb.TimePanel(timeline="frame", play_state="following"),
            auto_views=False,
        )
        live.guard(lambda: live.rec.send_blueprint(blueprint, make_active=True, make_default=True))

    def frame(self, rec: FrameRecord, annotated: np.ndarray, quality: int) -> None:
        def log() -> None:
            import rerun as rr

            r = self.live.rec
            r.set_time("frame", sequence=rec.index)
            r.log(
                f"{ENTITY}/camera",
                rr.EncodedImage(contents=_jpeg(annotated, quality), media_type="image/jpeg"),
            )
            r.log(f"{ENTITY}/markers/found", rr.Scalars(float(rec.found)))
            r.log(f"{ENTITY}/markers/blobs", rr.Scalars(float(rec.blobs)))
            r.log(f"{ENTITY}/latency_ms/capture", rr.Scalars(rec.capture_s * 1e3))
            r.log(f"{ENTITY}/latency_ms/track", rr.Scalars(rec.track_s * 1e3))

        self.live.guard(log)

    def verdict(self, line: str, ready: bool) -> None:
        def log() -> None:
            import rerun as rr

            level = rr.TextLogLevel.INFO if ready else rr.TextLogLevel.WARN
            self.live.rec.log(f"{ENTITY}/verdict", rr.TextLog(line, level=level))

        self.live.guard(log)


# -- the check -------------------------------------------------------------------------------------


def _claim_out(config: RigCheckConfig) -> None:
    """Refuse an ``out`` folder that holds anything but an earlier check's report (that, only with ``force``)."""
    out = config.out
    if out is None:
        return
    earlier = out / "check.json"
    if earlier.is_file():
        try:
            made_by = str(json.loads(earlier.read_text()).get("made_by", ""))
        except (OSError, ValueError, AttributeError):
            made_by = ""
        if made_by == MADE_BY:
            if config.force:
                return
            raise DlotkError(f"out={out} already holds a rig check's report; pass force=True to replace it")
    claim_folder(out, "dlotk rig check", field="out")


def _claim_tuned(config: RigCheckConfig) -> Path | None:
    dest = config.tuned_path()
    if dest is None or config.write:
        return dest
    check_parents(dest, "tuned_out")
    if dest.is_dir():
        raise DlotkError(f"tuned_out={dest} is a folder; give the tuned rig file's name")
    if dest.exists() and not config.force:
        raise DlotkError(f"tuned_out={dest} exists; pass force=True to replace it, or give another file")
    if not config.is_twin and dest.resolve() == Path(config.rig).resolve():
        raise DlotkError(f"tuned_out={dest} is the rig file itself; pass write=True to tune it in place")
    return dest


def check_rig(
    config: RigCheckConfig, status: ProgressFn | None = None, echo: Callable[[str], Any] = print
) -> CheckReport:
    """Run ``config`` (see :class:`RigCheckConfig` and the module docstring).

    Every input (the rig file, the output folder, the tuned file's path, the viewer) is checked
    before any device is touched; the devices are then connected, used read-only and
    disconnected, whatever happens.

    Raises:
        DlotkError: Bad input; a device that cannot be reached; a viewer that cannot open;
            ``--tune-markers`` finding no setting that shows every marker
            (:class:`~dlotk.hw.tune.MarkerFitError`).
    """
    from dlotk.hw.session import open_rig, sim_twin_config  # MuJoCo, OpenCV, the drivers: only now

    rig_cfg = sim_twin_config() if config.is_twin else load_rig_config(config.rig)
    _claim_out(config)
    tuned_dest = _claim_tuned(config)
    rig, world, calibration = open_rig(rig_cfg, echo=echo)
    from dlotk.viz.live import open_live  # rerun: loaded only when the view opens

    # Opened before any device is connected: a viewer that cannot be reached fails the command
    # with nothing touched.
    try:
        live = open_live(
            config.view,
            config.live_url,
            config.live_any_host,
            camera=True,
            recording_name=config.command,
            echo=echo,
        )
    except DlotkError as exc:
        raise DlotkError(f"{exc}; or check without a viewer: --no-view") from None
    try:
        rig.connect()
        try:
            return _check_connected(config, rig_cfg, rig, world, calibration, tuned_dest, live, status, echo)
        finally:
            rig.disconnect()
    finally:
        if live is not None:
            live.close()


def _check_connected(
    config: RigCheckConfig,
    rig_cfg: RigConfig,
    rig: Rig,
    world: TwinWorld | None,
    calibration: Any,
    tuned_dest: Path | None,
    live: LiveView | None,
    status: ProgressFn | None,
    echo: Callable[[str], Any],
) -> CheckReport:
    camera_info = describe_camera(rig.camera)
    arms = {a.name: arm_status(a) for a in rig.arms}
    echo(f"camera: {_camera_text(camera_info)}")
    for name, st in arms.items():
        echo(_arm_text(name, st))
    view = _View(live) if live is not None else None
    tune: dict[str, Any] | None = None
    tune_images: tuple[np.ndarray, np.ndarray] | None = None
    if config.tune_markers:
        assert tuned_dest is not None
        fit, tune, tune_images = _tune(config, rig_cfg, rig, calibration, tuned_dest, status, echo)
        rig_cfg = replace(rig_cfg, tracker=fit.tracker)
        rig.tracker = MarkerTracker(fit.tracker, calibration, rig_cfg.dlo_length)
    records, worst, stop_reason, stops, t_wall = _stream(config, rig_cfg, rig, world, view, status)
    camera_info["measured_fps"] = _measured_fps(records, t_wall)
    arms_end = {a.name: arm_status(a) for a in rig.arms}
    for name, st in arms_end.items():
        before = arms[name].get("clock_offset_s")
        after = st.get("clock_offset_s")
        if before is not None and after is not None:
            arms[name]["clock_drift_s"] = float(after) - float(before)
    summary = _summary(config, rig_cfg, world is not None, camera_info, arms, records, stop_reason, stops)
    if tune is not None:
        summary["tune"] = tune
    ready, line = verdict(summary)
    summary["ready"], summary["verdict"] = ready, line
    if view is not None:
        view.verdict(line, ready)
    markdown = report_markdown(summary)
    files = (
        _write_out(config.out, summary, markdown, worst, records, tune_images, rig_cfg) if config.out else []
    )
    return CheckReport(ready, line, summary, markdown, tuned_dest if tune else None, files)


def _read_frames(rig: Rig, count: int, timeout: float) -> list[Frame]:
    frames: list[Frame] = []
    misses = 0
    while len(frames) < count:
        try:
            frames.append(rig.camera.read(timeout))
            misses = 0
        except StaleFrameError:
            misses += 1
            if misses >= MAX_TIMEOUTS:
                raise HardwareError(
                    f"the camera gave {len(frames)} of the {count} frames asked for ({MAX_TIMEOUTS} timeouts of "
                    f"{timeout:g} s in a row)"
                ) from None
    return frames


def _found_counts(tracker: MarkerTracker, frames: list[Frame], ends: np.ndarray) -> list[Tracking]:
    tracker.reset()
    return [tracker.track(f, ends=ends) for f in frames]


def _tune(
    config: RigCheckConfig,
    rig_cfg: RigConfig,
    rig: Rig,
    calibration: Any,
    dest: Path,
    status: ProgressFn | None,
    echo: Callable[[str], Any],
) -> tuple[MarkerFit, dict[str, Any], tuple[np.ndarray, np.ndarray]]:
    """Fit the tracker to ``tune_frames`` frames, show before/after, write the tuned rig file."""
    from dlotk.hw.tune import fit_markers

    n = rig_cfg.tracker.n_markers
    if status is not None:
        status(Progress(0, config.tune_frames, "tune"))
    frames = _read_frames(rig, config.tune_frames, rig_cfg.loop.frame_timeout)
    ends = rig.poses()[:, :2]
    before = _found_counts(MarkerTracker(rig_cfg.tracker, calibration, rig_cfg.dlo_length), frames, ends)
    blobs_before = [len(BlobDetector(rig_cfg.tracker).detect_blobs(f.image)) for f in frames]
    fit = fit_markers([f.image for f in frames], rig_cfg.tracker)
    after = _found_counts(MarkerTracker(fit.tracker, calibration, rig_cfg.dlo_length), frames, ends)
    if status is not None:
        status(Progress(len(frames), config.tune_frames, "tune"))
    found_before = [int(np.count_nonzero(t.visible)) for t in before]
    found_after = [int(np.count_nonzero(t.visible)) for t in after]
    text = write_tuned(config, rig_cfg, fit.tracker, dest)
    echo(f"tune-markers: fitted from {len(frames)} frames: {fit.summary()}")
    echo(
        f"  markers found per frame with the old settings: {' '.join(map(str, found_before))} "
        f"(fewest {min(found_before)}/{n}); with the new: {' '.join(map(str, found_after))} "
        f"(fewest {min(found_after)}/{n})"
    )
    echo(f"  wrote {dest} ({text})")
    record = {
        "frames": len(frames),
        "fit": fit.summary(),
        "tracker": tracker_values(fit.tracker),
        "found_before": found_before,
        "blobs_before": blobs_before,
        "found_after": found_after,
        "blobs_after": [t.n_blobs for t in after],
        "s_plateau": list(fit.s_plateau),
        "settings_tried": fit.tried,
        "written": str(dest),
        "in_place": config.write,
    }
    images = (
        annotate(frames[0].image, before[0], n, "old settings: "),
        annotate(frames[0].image, after[0], n, "tuned: "),
    )
    return fit, record, images


def write_tuned(config: RigCheckConfig, rig_cfg: RigConfig, tracker: TrackerConfig, dest: Path) -> str:
    """Write the tuned rig file atomically (checked by loading it first); what was written, in words.

    A rig file gets only its ``[tracker]`` keys of :data:`~dlotk.hw.config.TUNED_KEYS`
    rewritten (every other line, comments included, is kept; a copy in another folder has its
    ``calibration`` path rewritten to still point at the same file). The twin, which has no
    file, gets a whole new twin rig file.

    Raises:
        RigConfigError: The rig file's ``[tracker]`` table cannot be rewritten in place.
    """
    if config.is_twin:
        tuned = replace(rig_cfg, tracker=tracker, name=f"{rig_cfg.name}-tuned")
        header = (
            f"The simulated twin with marker settings fitted by `{config.command}`.\n"
            "Use it as any rig file: dlotk run --rig THIS, dlotk rig check --rig THIS."
        )
        text, what = twin_rig_toml(tuned, header), "a twin rig file with the tuned [tracker]"
    else:
        source = Path(config.rig)
        text = replace_table_keys(source.read_text(), "tracker", tracker_values(tracker))
        what = f"[tracker] {', '.join(TUNED_KEYS)}; the rest unchanged"
        calib = rig_cfg.calibration
        if calib is not None and dest.resolve().parent != source.resolve().parent:
            rel = os.path.relpath(calib, dest.resolve().parent)
            text = replace_table_keys(text, "", {"calibration": rel})
            what += f"; calibration = {rel!r} (the same file, from the copy's folder)"
    tmp = dest.with_name(dest.name + ".tmp")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp.write_text(text)
    try:
        load_rig_config(tmp, need_calibration=False)
    except RigConfigError as exc:
        tmp.unlink()
        raise RigConfigError(f"the tuned rig file would not load ({exc}); nothing was written") from None
    os.replace(tmp, dest)
    return what


def _stream(
    config: RigCheckConfig,
    rig_cfg: RigConfig,
    rig: Rig,
    world: TwinWorld | None,
    view: _View | None,
    status: ProgressFn | None,
) -> tuple[list[FrameRecord], tuple[np.ndarray, Tracking] | None, str, list[str], float]:
    """Read, track and stream frames; the records, the worst frame, why it stopped early, the watchdog's stops, the wall time."""
    from dlotk.hw.rig import Watchdog

    loop = rig_cfg.loop
    n = rig_cfg.tracker.n_markers
    fps = 1.0 / loop.frame_period
    total = config.frames if config.frames is not None else max(1, round(config.seconds * fps))
    # On hardware --seconds is wall-clock time; on the twin, which renders as fast as it can,
    # it is the twin's own clock: total frames at the camera's rate.
    deadline = None if (world is not None or config.frames is not None) else time.monotonic() + config.seconds
    watchdog = Watchdog(loop.max_lost_frames)
    records: list[FrameRecord] = []
    stops: list[str] = []
    worst: tuple[np.ndarray, Tracking] | None = None
    stop_reason = ""
    misses = 0
    t0 = time.monotonic()
    while len(records) < total and (deadline is None or time.monotonic() < deadline):
        try:
            obs = rig.observe(loop.frame_timeout)
        except StaleFrameError as exc:
            misses += 1
            if misses >= MAX_TIMEOUTS:
                stop_reason = f"the camera stopped delivering frames ({exc})"
                break
            continue
        except HardwareError as exc:
            stop_reason = str(exc)
            break
        misses = 0
        rec = _record(obs, world)
        try:
            rec.usable = watchdog.check(obs)
        except SafetyStopError as exc:
            # The run would have stopped both arms here; the check notes it and goes on counting.
            rec.usable = False
            stops.append(f"frame {obs.frame.index}: {exc}")
            watchdog = Watchdog(loop.max_lost_frames)
        records.append(rec)
        if worst is None or rec.found < int(np.count_nonzero(worst[1].visible)):
            worst = (obs.frame.image, obs.tracking)
        if view is not None:
            view.frame(rec, annotate(obs.frame.image, obs.tracking, n), loop.jpeg_quality)
        if status is not None:
            status(
                Progress(
                    len(records),
                    total if deadline is None else None,
                    "check",
                    {"found": rec.found, "n": n, "lost": sum(r.lost for r in records)},
                )
            )
    if worst is not None:
        worst = (annotate(worst[0], worst[1], n), worst[1])
    return records, worst, stop_reason, stops, time.monotonic() - t0


def _record(obs: RigObservation, world: TwinWorld | None) -> FrameRecord:
    tr = obs.tracking
    rms = None
    if world is not None and np.all(np.isfinite(tr.X)):
        rms = float(np.sqrt(np.mean(np.sum((tr.X - world.X) ** 2, axis=1))))
    return FrameRecord(
        index=obs.frame.index,
        found=int(np.count_nonzero(tr.visible)),
        blobs=tr.n_blobs,
        lost=tr.lost,
        reason=tr.reason,
        usable=True,
        capture_s=obs.capture_s,
        track_s=obs.track_s,
        age_s=tr.latency_s,
        areas=tr.areas,
        rms_m=rms,
    )


def _measured_fps(records: list[FrameRecord], wall_s: float) -> float | None:
    if len(records) < 2 or wall_s <= 0:
        return None
    span = records[-1].index - records[0].index
    return round(span / wall_s, 2) if span > 0 else None


def _stats(values: np.ndarray, digits: int = 1) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not len(v):
        return {}
    return {
        "min": round(float(np.min(v)), digits),
        "median": round(float(np.median(v)), digits),
        "max": round(float(np.max(v)), digits),
    }


def _ms(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64) * 1e3
    return {"p50_ms": round(float(np.percentile(v, 50)), 3), "p99_ms": round(float(np.percentile(v, 99)), 3)}


def _summary(
    config: RigCheckConfig,
    rig_cfg: RigConfig,
    twin: bool,
    camera: dict[str, Any],
    arms: dict[str, dict[str, Any]],
    records: list[FrameRecord],
    stop_reason: str,
    stops: list[str],
) -> dict[str, Any]:
    """The report as JSON-ready data (see :func:`verdict` for how it is judged)."""
    n = rig_cfg.tracker.n_markers
    period = rig_cfg.loop.frame_period
    found = np.array([r.found for r in records])
    indices = np.array([r.index for r in records])
    dropped = int(np.sum(np.maximum(np.diff(indices) - 1, 0))) if len(indices) > 1 else 0
    areas = np.stack([r.areas for r in records]) if records else np.zeros((0, n))
    summary: dict[str, Any] = {
        "made_by": MADE_BY,
        "command": config.command,
        "rig": rig_cfg.name,
        "source": rig_cfg.source or None,
        "twin": twin,
        "camera": {k: plain(v) for k, v in camera.items()},
        "arms": {
            name: {k: (np.round(v, 5).tolist() if isinstance(v, np.ndarray) else v) for k, v in st.items()}
            for name, st in arms.items()
        },
        "workspace": _workspace(rig_cfg, arms),
        "tracker": plain(rig_cfg.tracker),
        "frames": {
            "read": len(records),
            "camera_frames": int(indices[-1] - indices[0] + 1) if len(indices) else 0,
            "dropped": dropped,
            "tracking_lost": int(sum(r.lost for r in records)),
            "unusable": int(sum(not r.usable for r in records)),
            "watchdog_stops": stops,
            "stopped_early": stop_reason,
            "lost_reasons": sorted({r.reason for r in records if r.lost})[:5],
        },
        "markers": {
            "n": n,
            "found_per_frame": _stats(found, 0),
            "all_found_fraction": round(float(np.mean(found == n)), 4) if len(found) else 0.0,
            "per_marker_found_fraction": np.round(np.mean(np.isfinite(areas), axis=0), 3).tolist()
            if len(areas)
            else [],
            "blob_area_px": _stats(areas.ravel(), 1),
            "per_marker_area_px": [_stats(col, 1).get("median") for col in areas.T] if len(areas) else [],
        },
        "latency": {"frame_period_ms": round(period * 1e3, 2), "frames": len(records)},
    }
    if records:
        lat = summary["latency"]
        capture = np.array([r.capture_s for r in records])
        track = np.array([r.track_s for r in records])
        age = np.array([r.age_s for r in records])
        lat.update({f"capture_{k}": v for k, v in _ms(capture).items()})
        lat.update({f"track_{k}": v for k, v in _ms(track).items()})
        lat.update({f"frame_age_{k}": v for k, v in _ms(age).items()})
        lat["track_p99_fraction_of_period"] = round(float(np.percentile(track, 99)) / period, 3)
    if twin:
        rms = np.array([r.rms_m for r in records if r.rms_m is not None])
        summary["tracking_rms_mm"] = round(float(np.sqrt(np.mean(rms**2))) * 1e3, 3) if len(rms) else None
        summary["tracking_max_rms_mm"] = round(float(np.max(rms)) * 1e3, 3) if len(rms) else None
    return summary


def _workspace(rig_cfg: RigConfig, arms: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Whether the grippers are where ``dlotk run`` can start: in their boxes, within the stretch limit."""
    out: dict[str, Any] = {
        "outside": [],
        "distance_m": None,
        "limit_m": rig_cfg.stretch_limit * rig_cfg.dlo_length,
    }
    poses = []
    for spec, (name, st) in zip(rig_cfg.arms, arms.items(), strict=True):
        if "pose" not in st:
            continue
        pose = np.asarray(st["pose"], dtype=np.float64)
        poses.append(pose)
        if not spec.box.contains(pose):
            out["outside"].append(name)
    if len(poses) == 2:
        out["distance_m"] = round(float(np.linalg.norm(poses[0][:2] - poses[1][:2])), 4)
    return out


def verdict(summary: dict[str, Any]) -> tuple[bool, str]:
    """Whether the rig is ready, and the one line saying so (or the first reason it is not).

    In order: frames read at all; each arm's status (:func:`arm_problem`); the grippers in
    their boxes and within the stretch limit; every marker found in
    :data:`READY_FOUND_FRACTION` of the frames; the tracking lost in at most
    :data:`MAX_LOST_FRACTION` and never long enough for the run's watchdog to stop the arms;
    at most :data:`MAX_DROPPED_FRACTION` frames dropped; on hardware the camera's rate; tracking
    within :data:`MAX_TRACK_FRACTION` of the camera period; on the twin the tracking error
    within :data:`TWIN_RMS_MM`.
    """
    frames, markers, lat = summary["frames"], summary["markers"], summary["latency"]
    n = markers["n"]
    read = frames["read"]
    if read == 0:
        return False, f"not ready: no frame tracked ({frames['stopped_early'] or 'the camera gave none'})"
    for name, st in summary["arms"].items():
        problem = arm_problem(st)
        if problem:
            return False, f"not ready: the {name} arm: {problem}"
    ws = summary["workspace"]
    if ws["outside"]:
        name = ws["outside"][0]
        pose = np.asarray(summary["arms"][name]["pose"])
        return (
            False,
            f"not ready: the {name} gripper ({_pose_text(pose)}) is outside its workspace box; jog it inside",
        )
    if ws["distance_m"] is not None and ws["distance_m"] > ws["limit_m"]:
        return False, (
            f"not ready: the grippers are {ws['distance_m'] * 1e3:.0f} mm apart, past the stretch limit "
            f"({ws['limit_m'] * 1e3:.0f} mm); bring them closer"
        )
    share = markers["all_found_fraction"]
    if share < READY_FOUND_FRACTION:
        f = markers["found_per_frame"]
        return False, (
            f"not ready: all {n} markers found in {share * 100:.0f} % of frames (median {f['median']:.0f}/{n}, "
            f"fewest {f['min']:.0f}/{n}); run with --tune-markers, or check that every marker is in view"
        )
    lost = frames["tracking_lost"]
    if frames["watchdog_stops"] or lost > MAX_LOST_FRACTION * read:
        why = frames["lost_reasons"][0] if frames["lost_reasons"] else "frames dropped"
        return False, f"not ready: tracking lost in {lost} of {read} frames ({why})"
    dropped, camera_frames = frames["dropped"], max(1, frames["camera_frames"])
    if dropped > MAX_DROPPED_FRACTION * camera_frames:
        return False, (
            f"not ready: {dropped} of {camera_frames} camera frames dropped ({dropped / camera_frames * 100:.0f} %); "
            "check the camera's connection (USB 3) and the machine's load"
        )
    cam = summary["camera"]
    measured = cam.get("measured_fps")
    if not summary["twin"] and measured is not None and measured < MIN_FPS_FRACTION * float(cam["fps"]):
        return False, f"not ready: the camera delivers {measured:.1f} fps, not the configured {cam['fps']:g}"
    if frames["stopped_early"]:
        return False, f"not ready: the check stopped after {read} frames: {frames['stopped_early']}"
    fraction = lat.get("track_p99_fraction_of_period", 0.0)
    if fraction > MAX_TRACK_FRACTION:
        return False, (
            f"not ready: tracking takes {lat['track_p99_ms']:.1f} ms (p99) of the {lat['frame_period_ms']:.1f} ms "
            "camera period; lower the resolution or free the CPU"
        )
    rms = summary.get("tracking_rms_mm")
    if summary["twin"] and rms is not None and rms > TWIN_RMS_MM:
        return (
            False,
            f"not ready: the tracked markers are {rms:.2f} mm RMS from the twin's true ones (at most {TWIN_RMS_MM:g})",
        )
    f = markers["found_per_frame"]
    tail = f"; tracking RMS {rms:.2f} mm against the twin" if rms is not None else ""
    return True, (
        f"ready: at least {f['min']:.0f}/{n} markers in every frame of {read}, {lost} lost, {dropped} dropped; "
        f"tracking p99 {lat['track_p99_ms']:.1f} ms of a {lat['frame_period_ms']:.1f} ms frame{tail}"
    )


def report_markdown(summary: dict[str, Any]) -> str:
    """The report as markdown (``check.md``)."""
    cam, frames, markers, lat = summary["camera"], summary["frames"], summary["markers"], summary["latency"]
    n = markers["n"]
    lines = [
        f"# Rig check: {summary['rig']}",
        "",
        f"**{summary['verdict']}**",
        "",
        f"`{summary['command']}`",
        "",
        "## Devices",
        "",
        f"- camera: {_camera_text(cam)}",
    ]
    for name, st in summary["arms"].items():
        arm = dict(st)
        if "pose" in arm:
            arm["pose"] = np.asarray(arm["pose"])
        lines.append(f"- {_arm_text(name, arm)}")
        if "clock_drift_s" in st:
            lines[-1] += f" (drift {st['clock_drift_s'] * 1e3:+.2f} ms over the check)"
    f = markers["found_per_frame"]
    area = markers["blob_area_px"]
    lines += [
        "",
        "## Tracking",
        "",
        "| | |",
        "|---|---|",
        f"| frames tracked | {frames['read']} (of {frames['camera_frames']} the camera counted) |",
        f"| markers found per frame | min {f.get('min', 0):.0f}, median {f.get('median', 0):.0f}, max {f.get('max', 0):.0f} of {n} |",
        f"| frames with all {n} | {markers['all_found_fraction'] * 100:.1f} % |",
        "| blob area (px) | "
        + (f"min {area['min']}, median {area['median']}, max {area['max']}" if area else "-")
        + " |",
        f"| dropped frames | {frames['dropped']} |",
        f"| tracking lost | {frames['tracking_lost']} frames"
        + (f" ({'; '.join(frames['lost_reasons'])})" if frames["lost_reasons"] else "")
        + " |",
        f"| watchdog stops | {len(frames['watchdog_stops'])} |",
    ]
    if summary.get("tracking_rms_mm") is not None:
        lines.append(
            f"| tracking RMS vs the twin | {summary['tracking_rms_mm']} mm (worst frame {summary['tracking_max_rms_mm']} mm) |"
        )
    if markers["per_marker_area_px"]:
        lines += ["", "Per marker (0 = left gripper): found in share of frames, median blob area (px):", ""]
        lines.append("| marker | " + " | ".join(str(i) for i in range(n)) + " |")
        lines.append("|---" * (n + 1) + "|")
        lines.append(
            "| found | " + " | ".join(f"{v:.2f}" for v in markers["per_marker_found_fraction"]) + " |"
        )
        lines.append(
            "| area | "
            + " | ".join("-" if v is None else f"{v:.0f}" for v in markers["per_marker_area_px"])
            + " |"
        )
    if "capture_p50_ms" in lat:
        # The twin renders each frame when it is read, as fast as it can: its wait is the rendering.
        wait = "rendering the frame (the twin)" if summary["twin"] else "waiting for the frame"
        lines += [
            "",
            "## Latency budget",
            "",
            f"Camera period {lat['frame_period_ms']} ms.",
            "",
            "| | p50 (ms) | p99 (ms) |",
            "|---|---|---|",
            f"| {wait} | {lat['capture_p50_ms']} | {lat['capture_p99_ms']} |",
            f"| tracking | {lat['track_p50_ms']} | {lat['track_p99_ms']} |",
            f"| capture to tracked | {lat['frame_age_p50_ms']} | {lat['frame_age_p99_ms']} |",
        ]
    tune = summary.get("tune")
    if tune:
        lines += [
            "",
            "## Marker tuning",
            "",
            f"Fitted from {tune['frames']} frames: {tune['fit']}.",
            "",
            f"Markers found per frame with the old settings: {' '.join(map(str, tune['found_before']))}; "
            f"with the new: {' '.join(map(str, tune['found_after']))}.",
            "",
            f"Written to `{tune['written']}`: `{json.dumps(tune['tracker'])}`.",
        ]
    return "\n".join(lines) + "\n"


def _write_out(
    out: Path | None,
    summary: dict[str, Any],
    markdown: str,
    worst: tuple[np.ndarray, Tracking] | None,
    records: list[FrameRecord],
    tune_images: tuple[np.ndarray, np.ndarray] | None,
    rig_cfg: RigConfig,
) -> list[Path]:
    """Write the report files, each atomically."""
    assert out is not None
    out.mkdir(parents=True, exist_ok=True)
    files = [
        write_atomic(out / "check.json", (json.dumps(summary, indent=1, default=str) + "\n").encode()),
        write_atomic(out / "check.md", markdown.encode()),
    ]
    if worst is not None:
        files.append(write_atomic(out / "check.png", _png(worst[0])))
    if tune_images is not None:
        files.append(write_atomic(out / "tune.png", _png(np.hstack(tune_images))))
    if records:
        files.append(write_atomic(out / "frames.png", _frames_plot(records, rig_cfg)))
    return files


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise DlotkError("cannot encode the PNG")
    return buf.tobytes()


def _frames_plot(records: list[FrameRecord], rig_cfg: RigConfig) -> bytes:
    """Markers found and blobs per frame above the capture and tracking times, as PNG bytes."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = rig_cfg.tracker.n_markers
    idx = np.array([r.index for r in records])
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.0, 4.6), dpi=100, sharex=True)
    top.step(idx, [r.found for r in records], where="mid", label="markers found")
    top.step(idx, [r.blobs for r in records], where="mid", label="blobs", alpha=0.6)
    lost = [r.index for r in records if r.lost]
    if lost:
        top.plot(lost, [0] * len(lost), "rx", label="tracking lost")
    top.axhline(n, color="k", lw=0.8, ls="--")
    top.set_ylabel("per frame")
    top.set_ylim(-0.5, max(n, *(r.blobs for r in records)) + 1.5)
    top.legend(loc="lower right", fontsize=8)
    bottom.plot(idx, [r.capture_s * 1e3 for r in records], label="waiting for the frame")
    bottom.plot(idx, [r.track_s * 1e3 for r in records], label="tracking")
    bottom.axhline(rig_cfg.loop.frame_period * 1e3, color="k", lw=0.8, ls="--", label="camera period")
    bottom.set_xlabel("frame")
    bottom.set_ylabel("ms")
    bottom.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
