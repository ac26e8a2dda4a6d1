"""A live rerun view of a run while it goes: ``dlotk run --live`` and ``dlotk eval --live``.

:class:`LiveView` streams every step of every episode to a rerun viewer, in addition to the
MCAP file the run writes anyway: the camera's frames (on the rig or its twin), the tracked
keypoints and the cable, the target shape, the grippers, the commanded increments and the
shape error as a time series. The entities are the replay's (:class:`~dlotk.viz.blueprint.EpisodePaths`,
the same colours and drawing helpers as :mod:`dlotk.viz.replay`), so a live view looks like
``dlotk replay`` of the same episodes, plus the camera and the commands.

Where it goes:

* by default a rerun viewer is spawned, its gRPC server bound to 127.0.0.1 (the rerun CLI's
  own default is every interface), on port 9876; a viewer already listening there is reused;
* ``--live-url rerun+http://HOST:PORT/proxy`` connects to a viewer (or ``rerun --serve-grpc``)
  that is already open. Only a loopback host is taken unless ``--live-any-host`` is given:
  the stream carries the camera's images, unencrypted, to whoever listens.

Opening fails in one line (:class:`~dlotk.errors.DlotkError`) before anything is written:
no viewer binary, no display to open one on, nothing listening at ``--live-url``. Once
open, the view never stops a run: if logging to it fails (the viewer was closed, the link
dropped), it says so once and the run goes on, its MCAP files complete.
"""

from __future__ import annotations

import contextlib
import ipaddress
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from dlotk.errors import DlotkError

DEFAULT_PORT = 9876
"""The port a spawned viewer listens on (rerun's default; a viewer already there is reused)."""

URL_SCHEMES = ("rerun", "rerun+http", "rerun+https")
"""The schemes of a rerun gRPC URL (``rerun://`` is ``rerun+https://``)."""

LOOPBACK_NAMES = ("localhost",)
"""Host names taken as loopback without resolving them (any 127.0.0.0/8 or ::1 address also is)."""

SPAWN_TIMEOUT_S = 20.0
"""How long a spawned viewer may take to listen (a first start unpacks shaders)."""

CONNECT_TIMEOUT_S = 3.0
"""How long to wait for ``--live-url`` to answer before giving up."""

CLOSE_TIMEOUT_S = 5.0
"""How long closing waits for the viewer to take what is still buffered."""

HIDDEN_COLOR = (150, 150, 150)
"""Colour of a tracked marker that is not visible in the frame (its position is a guess)."""

COMMAND_NAMES = tuple(f"{g} {axis}" for g in ("L", "R") for axis in ("dx [mm]", "dy [mm]", "dyaw [deg]"))
"""Series names of the commanded increment, gripper by gripper: x and y in mm, yaw in degrees."""

COMMAND_SCALE = np.array([1e3, 1e3, math.degrees(1.0)] * 2)
"""Turns a flattened ``(2, 3)`` increment (m, m, rad) into the units of :data:`COMMAND_NAMES`."""

LIVE_FLAGS = "--live, --live-url, --live-any-host"
"""The options of the live view, for messages."""


def viewer_url(host: str, port: int) -> str:
    """The gRPC URL of a viewer at ``host:port``: ``rerun+http://HOST:PORT/proxy``."""
    shown = f"[{host}]" if ":" in host else host
    return f"rerun+http://{shown}:{port}/proxy"


def is_loopback(host: str) -> bool:
    """Whether ``host`` is ``localhost`` or a loopback address (``127.0.0.0/8``, ``::1``); no lookup."""
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_live_url(url: str, any_host: bool = False) -> tuple[str, int]:
    """Check a ``--live-url`` and return its ``(host, port)``; nothing is contacted.

    Args:
        url: ``rerun+http://HOST:PORT/proxy`` (or ``rerun://``, ``rerun+https://``).
        any_host: Take a host that is not loopback.

    Raises:
        ValueError: Not such a URL, or a host that is not loopback without ``any_host``. The
            message names the fields (``live_url=``, ``live_any_host=True``), which the
            command line writes as its flags.
    """
    example = viewer_url("127.0.0.1", DEFAULT_PORT)
    parts = urlsplit(url.strip())
    try:
        port = parts.port
    except ValueError:
        port = -1
    if parts.scheme not in URL_SCHEMES or not parts.hostname or port == -1 or parts.path != "/proxy":
        raise ValueError(f"live_url={url} is not a rerun viewer's URL; give one like {example}")
    host = parts.hostname
    if not any_host and not is_loopback(host):
        raise ValueError(
            f"live_url={url} is not on this machine ({host} is not a loopback address), and the live "
            f"stream carries camera images unencrypted; use 127.0.0.1 (e.g. through an ssh tunnel) or "
            f"pass live_any_host=True to send it there anyway"
        )
    return host, port if port is not None else DEFAULT_PORT


def check_live_settings(live: bool, live_url: str | None, live_any_host: bool) -> bool:
    """Validate a config's live-view fields; return whether the view is on (a URL implies it).

    Raises:
        ValueError: A bad or non-loopback ``live_url`` (see :func:`parse_live_url`), or
            ``live_any_host`` without a ``live_url``.
    """
    if live_url is not None:
        parse_live_url(live_url, live_any_host)
        return True
    if live_any_host:
        raise ValueError(
            "live_any_host=True only applies to a viewer given by live_url=; a spawned viewer is always local"
        )
    return live


def _listening(host: str, port: int, timeout: float) -> OSError | None:
    """``None`` if something accepts TCP connections at ``host:port``, else the error."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        return exc


def viewer_executable() -> Path | None:
    """The rerun viewer binary of the installed ``rerun-sdk`` (its ``rerun_cli``), else ``rerun`` on PATH."""
    with contextlib.suppress(ImportError):
        import rerun_cli

        bundled = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
        if bundled.is_file():
            return bundled
    found = shutil.which("rerun")
    return Path(found) if found else None


def _no_display() -> bool:
    """Whether a native window cannot open here (Linux without X11 or Wayland)."""
    return sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    )


def spawn_viewer(port: int | None = None, timeout: float = SPAWN_TIMEOUT_S) -> str:
    """Make sure a rerun viewer listens on ``127.0.0.1:port`` and return its URL.

    A viewer (or anything) already listening there is taken as it is; otherwise the
    rerun-sdk's viewer is started, bound to 127.0.0.1, in its own session so that it stays
    open after the run.

    Raises:
        DlotkError: No viewer binary, no display, or a viewer that exits or does not listen
            within ``timeout``.
    """
    port = DEFAULT_PORT if port is None else port
    url = viewer_url("127.0.0.1", port)
    if _listening("127.0.0.1", port, 0.5) is None:
        return url
    hint = f"or open a viewer yourself (rerun --bind 127.0.0.1 --port {port}) and pass --live-url {url}"
    if _no_display():
        raise DlotkError(
            "--live spawns a rerun viewer, which needs a display (DISPLAY and WAYLAND_DISPLAY are unset); "
            f"open a viewer where there is one, forward its port here (ssh -R {port}:127.0.0.1:{port}) "
            f"and pass --live-url {url}"
        )
    exe = viewer_executable()
    if exe is None:
        raise DlotkError(
            f"--live: no rerun viewer binary found (rerun-sdk's rerun_cli, or rerun on PATH); reinstall "
            f"rerun-sdk (pip install --force-reinstall rerun-sdk), {hint}"
        )
    argv = [str(exe), "--bind", "127.0.0.1", "--port", str(port), "--expect-data-soon"]
    with tempfile.TemporaryFile() as err:
        try:
            proc = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=err,
                start_new_session=True,  # the viewer stays open after the run
                env={**os.environ, "RERUN_APP_ONLY": "true"},
            )
        except OSError as exc:
            raise DlotkError(
                f"--live: cannot start the rerun viewer {exe} ({exc.strerror}); {hint}"
            ) from None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if _listening("127.0.0.1", port, 0.2) is None:
                return url
            if proc.poll() is not None:
                err.seek(0)
                lines = [ln for ln in err.read().decode(errors="replace").splitlines() if ln.strip()]
                why = f": {lines[-1].strip()}" if lines else ""
                raise DlotkError(
                    f"--live: the rerun viewer exited at once (exit code {proc.returncode}{why}); {hint}"
                )
            time.sleep(0.1)
        proc.terminate()
    raise DlotkError(
        f"--live: the rerun viewer did not listen on 127.0.0.1:{port} within {timeout:g} s; {hint}"
    )


def connect_url(url: str, any_host: bool = False, timeout: float = CONNECT_TIMEOUT_S) -> str:
    """Check that a viewer answers at ``url`` (a ``--live-url``) and return it.

    Raises:
        DlotkError: A bad or non-loopback URL, or nothing listening there.
    """
    try:
        host, port = parse_live_url(url, any_host)
    except ValueError as exc:
        raise DlotkError(str(exc)) from None
    failure = _listening(host, port, timeout)
    if failure is not None:
        reason = failure.strerror or type(failure).__name__
        raise DlotkError(
            f"--live-url {url}: no rerun viewer answers there ({reason}); open one "
            f"(rerun --bind 127.0.0.1 --port {port}) or leave out --live-url to spawn one"
        )
    return url


class LiveEpisode:
    """One episode of a :class:`LiveView`: its reset, frames, steps and end.

    Made by :meth:`LiveView.episode`. Observations sit on the replay's timelines:
    ``sim_time`` (the episode clock) and ``step`` (observation ``k``; a rig's camera frames
    during decision ``k`` are on ``frame`` and ``sim_time``).
    """

    def __init__(self, view: LiveView, episode_id: str) -> None:
        from dlotk.viz.blueprint import EpisodePaths

        self.view = view
        self.episode_id = episode_id
        self.paths = EpisodePaths.of(episode_id)
        self.steps = 0
        self._stage = ""
        self._static = False

    def _at(self, t: float, step: int | None = None, frame: int | None = None) -> None:
        rec = self.view.rec
        rec.reset_time()
        rec.set_time("sim_time", duration=max(0.0, float(t)))
        if step is not None:
            rec.set_time("step", sequence=step)
        if frame is not None:
            rec.set_time("frame", sequence=frame)

    def _styles(self, n_keypoints: int) -> None:
        import rerun as rr

        from dlotk.viz.replay import PALETTE, _log_static_scene

        rec, paths = self.view.rec, self.paths
        _log_static_scene(rec, paths, n_keypoints)
        color = PALETTE[self.view.index(self.episode_id) % len(PALETTE)]
        rec.log(
            paths.error_mm, rr.SeriesLines(colors=[color], names=[self.episode_id], widths=[2.0]), static=True
        )
        rec.log(paths.command, rr.SeriesLines(names=list(COMMAND_NAMES)), static=True)
        self._static = True

    def _shape(self, X: np.ndarray, r: np.ndarray, visible: np.ndarray | None = None) -> None:
        import rerun as rr

        from dlotk.viz.replay import (
            HEADING_LENGTH,
            KEYPOINT_COLOR,
            _gripper_labels,
            _gripper_outlines,
            to_view,
        )

        rec, paths = self.view.rec, self.paths
        X, r = np.asarray(X, dtype=np.float64), np.asarray(r, dtype=np.float64)
        rec.log(paths.cable, rr.LineStrips2D.from_fields(strips=[to_view(X)]))
        colors = None
        if visible is not None:
            colors = [KEYPOINT_COLOR if v else HIDDEN_COLOR for v in np.asarray(visible, dtype=bool)]
        rec.log(paths.keypoints, rr.Points2D.from_fields(positions=to_view(X), colors=colors))
        rec.log(
            paths.grippers, rr.LineStrips2D.from_fields(strips=list(to_view(_gripper_outlines(r[None])[0])))
        )
        heading = np.stack([np.cos(r[:, 2]), np.sin(r[:, 2])], axis=-1) * HEADING_LENGTH
        rec.log(
            paths.headings,
            rr.Arrows2D.from_fields(
                origins=to_view(r[:, :2]), vectors=to_view(heading), labels=_gripper_labels(r[None])
            ),
        )

    def reset(self, t: float, X: np.ndarray, r: np.ndarray, goal: np.ndarray, error: float) -> None:
        """The episode's first observation (``step`` 0): shape, grippers, target and error."""

        def log() -> None:
            import rerun as rr

            from dlotk.viz.replay import _goal_dashes, to_view

            goal_arr = np.asarray(goal, dtype=np.float64)
            if not self._static:
                self._styles(int(goal_arr.shape[0]))
            self._at(t, step=0)
            rec, paths = self.view.rec, self.paths
            dashes = to_view(_goal_dashes(goal_arr[None])[0])
            rec.log(paths.goal, rr.LineStrips2D.from_fields(strips=list(dashes)))
            rec.log(paths.goal_keypoints, rr.Points2D.from_fields(positions=to_view(goal_arr)))
            self._shape(X, r)
            rec.log(paths.error_mm, rr.Scalars(float(error) * 1e3))

        self.view.guard(log)

    def frame(
        self, t: float, index: int, X: np.ndarray, r: np.ndarray, visible: np.ndarray | None = None
    ) -> None:
        """A camera frame's tracking (the rig): keypoints (hidden ones grey), cable, grippers."""

        def log() -> None:
            self._at(t, frame=index)
            self._shape(X, r, visible)

        self.view.guard(log)

    def image(self, t: float, index: int, jpeg: bytes) -> None:
        """A camera frame, as the JPEG the episode file also holds."""

        def log() -> None:
            import rerun as rr

            self._at(t, frame=index)
            self.view.rec.log(self.paths.camera, rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))

        self.view.guard(log)

    def step(self, t: float, X: np.ndarray, r: np.ndarray, error: float, dr: np.ndarray, stage: str) -> None:
        """One decision's outcome (``step`` k = 1, 2, ...): shape, error, the increment commanded, the stage."""
        self.steps += 1
        k = self.steps

        def log() -> None:
            import rerun as rr

            from dlotk.viz.replay import _color_for

            rec, paths = self.view.rec, self.paths
            self._at(t, step=k)
            self._shape(X, r)
            rec.log(paths.error_mm, rr.Scalars(float(error) * 1e3))
            command = np.asarray(dr, dtype=np.float64).reshape(-1) * COMMAND_SCALE
            rec.log(paths.command, rr.Scalars(command))
            if stage != self._stage:
                text = stage if not self._stage else f"{stage}  (switched from {self._stage})"
                rec.log(paths.stage, rr.TextLog(text, level=rr.TextLogLevel.INFO, color=_color_for(stage)))
                self._stage = stage

        self.view.guard(log)

    def end(self, reason: str, error: float | None = None) -> None:
        """The episode ended (its ``outcome`` entry, at its last step)."""

        def log() -> None:
            import rerun as rr

            self.view.rec.set_time("step", sequence=self.steps)
            e = f", e = {error * 1e3:.1f} mm" if error is not None and math.isfinite(error) else ""
            self.view.rec.log(
                self.paths.outcome,
                rr.TextLog(
                    f"episode ended: {reason} after {self.steps} steps{e}",
                    level=rr.TextLogLevel.INFO if reason == "success" else rr.TextLogLevel.WARN,
                ),
            )
            self.view.rec.reset_time()

        self.view.guard(log)


class LiveView:
    """A rerun recording streamed to a viewer while a run goes (see the module docstring).

    Open it with :meth:`open` (spawn or connect), start each episode with :meth:`episode`,
    and :meth:`close` it at the end (it is a context manager too). The viewer stays open.

    Args:
        rec: A recording stream with its sink attached (a viewer, or any other sink).
        camera: Whether the run has a camera, so the layout shows it.
        echo: Where the one warning goes if logging fails mid-run.
        url: Where the stream goes, for messages.
    """

    def __init__(
        self,
        rec: Any,
        camera: bool = False,
        echo: Callable[[str], Any] = print,
        url: str = "",
    ) -> None:
        self.rec = rec
        self.camera = camera
        self.echo = echo
        self.url = url
        self.failed: str | None = None
        self.episode_ids: list[str] = []

    @classmethod
    def open(
        cls,
        url: str | None = None,
        *,
        any_host: bool = False,
        camera: bool = False,
        recording_name: str | None = None,
        echo: Callable[[str], Any] = print,
        port: int | None = None,
    ) -> LiveView:
        """Connect to the viewer at ``url``, or spawn one on ``127.0.0.1:port`` (reusing one there).

        Args:
            url: A ``--live-url`` (``rerun+http://HOST:PORT/proxy``), or ``None`` to spawn.
            any_host: Take a ``url`` whose host is not loopback.
            camera: Whether the run has a camera (the layout shows it).
            recording_name: Name of the recording in the viewer (e.g. the command line).
            echo: Where messages go.
            port: The spawned viewer's port (default :data:`DEFAULT_PORT`).

        Raises:
            DlotkError: See :func:`spawn_viewer` and :func:`connect_url`.
        """
        import rerun as rr

        from dlotk.viz.replay import APPLICATION_ID

        if url is not None:
            target = connect_url(url, any_host)
        else:
            target = spawn_viewer(DEFAULT_PORT if port is None else port)
        rec = rr.RecordingStream(application_id=APPLICATION_ID)
        rec.connect_grpc(target)
        if recording_name:
            rec.send_recording_name(recording_name)
        echo(f"live view: streaming to the rerun viewer at {target}")
        return cls(rec, camera, echo, target)

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def index(self, episode_id: str) -> int:
        """The episode's position in this view (its error curve's colour)."""
        return self.episode_ids.index(episode_id) if episode_id in self.episode_ids else len(self.episode_ids)

    def guard(self, log: Callable[[], None]) -> None:
        """Run ``log``; the first failure is reported once and turns the view off, never the run."""
        if self.failed is not None or self.rec is None:
            return
        try:
            log()
        except Exception as exc:  # the viewer must never stop a run or lose its MCAP data
            self.failed = f"{type(exc).__name__}: {exc}"
            self.echo(f"live view: logging failed ({self.failed}); it stops, the run goes on")

    def episode(self, episode_id: str, bounds_of: Sequence[np.ndarray] = ()) -> LiveEpisode:
        """Start showing episode ``episode_id``: the layout switches to it.

        Args:
            episode_id: The episode's id (its MCAP file's), the prefix of its entities.
            bounds_of: Point sets ``(..., 2)`` in the table frame the scene view should hold
                (the target, the initial shape, the workspace boxes' corners); empty: fit.
        """
        from dlotk.viz.blueprint import live_blueprint
        from dlotk.viz.replay import points_bounds

        if episode_id not in self.episode_ids:
            self.episode_ids.append(episode_id)
        ep = LiveEpisode(self, episode_id)
        blueprint = live_blueprint(episode_id, self.episode_ids, self.camera, points_bounds(bounds_of))
        self.guard(lambda: self.rec.send_blueprint(blueprint, make_active=True, make_default=True))
        return ep

    def close(self) -> None:
        """Send what is buffered (waiting at most :data:`CLOSE_TIMEOUT_S`) and disconnect; the viewer stays."""
        rec, self.rec = self.rec, None
        if rec is None:
            return
        with contextlib.suppress(Exception):
            rec.flush(timeout_sec=CLOSE_TIMEOUT_S)
        with contextlib.suppress(Exception):
            rec.disconnect()


def open_live(
    live: bool,
    live_url: str | None,
    any_host: bool,
    *,
    camera: bool,
    recording_name: str,
    echo: Callable[[str], Any] = print,
) -> LiveView | None:
    """A :class:`LiveView` as a config's ``live``, ``live_url`` and ``live_any_host`` ask, or ``None``."""
    if not (live or live_url is not None):
        return None
    return LiveView.open(live_url, any_host=any_host, camera=camera, recording_name=recording_name, echo=echo)
