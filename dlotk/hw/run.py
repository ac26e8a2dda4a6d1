"""``dlotk run`` as a library call: a controller on the rig or its twin, every frame logged.

The loop runs at the camera's rate. Every frame is tracked, checked by the watchdog and
logged; the controller decides once per ``decision_period`` (the simulator's control period,
0.2 s, so a policy trained there sees the steps it was trained on), and each decision's
increment, made safe for both grippers together, is streamed to the arms in equal shares
over the frames of that period (6 at 30 Hz), each share clipped by the arm's own limits.

One episode is one MCAP file, readable like a simulated one:

* ``/dlotk/step`` once per decision: the tracked keypoints, the measured poses, the target,
  the error, the increment actually commanded over the decision, reward terms and the
  acting stage, so ``dlotk replay``, the dataset tools and the metrics treat it like a
  simulated episode;
* ``/rig/frame`` once per camera frame (``dlotk.RigFrame``): tracking with visibility and
  pixels, the command requested and sent, timings, wall-clock, and in the twin the true
  keypoints;
* ``/camera/image``: the frames as JPEG (every ``image_every``-th);
* attachments: the calibration and the rig configuration.

An episode ends on success (``e < threshold``, unless ``stop_on_success`` is off), on the
step limit, on a safety rule broken by the measured poses (out of the boxes, past the
stretch limit), on a safety stop (tracking lost, a refused command), or on Ctrl-C. Every
way out stops both arms and closes the episode file with its reason, so nothing already
recorded is lost.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from dlotk.control.base import Controller
from dlotk.errors import DlotkError
from dlotk.eval.metrics import CaseResult
from dlotk.eval.suites import EvalCase
from dlotk.hw.base import HardwareError, SafetyStopError
from dlotk.hw.config import LoopConfig
from dlotk.hw.rig import Rig, RigObservation, Watchdog
from dlotk.hw.twin import TwinWorld
from dlotk.logs import schema
from dlotk.logs.writer import EpisodeWriter
from dlotk.progress import Progress, ProgressFn
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import make_observation
from dlotk.sim.rules import EpisodeRules
from dlotk.sim.shapes import shape_error

if TYPE_CHECKING:
    from dlotk.viz.live import LiveEpisode


@dataclass
class RigEpisode:
    """What one episode on the rig produced.

    Attributes:
        result: The Table I record over the tracked errors (one per decision).
        true_errors: In the twin, the error of the simulator's true shape at each decision.
        end_reason: Why it ended.
        message: The safety stop's or error's message, if any.
        frame_times: Per frame: capture, tracking, control and send time (s), ``(n, 4)``.
        tracking_rms: In the twin, RMS distance of tracked to true keypoints per frame (m).
        path: The episode file.
    """

    result: CaseResult
    true_errors: np.ndarray
    end_reason: str
    message: str = ""
    frame_times: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    tracking_rms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    path: Path | None = None


class FrameRecorder:
    """What one rig episode records, frame by frame and step by step.

    The episode file (when a writer is given), the error curves, stages, decision and frame
    timings, and, on the twin, the true shape and the tracker's error against it.

    Args:
        rig: The connected rig (its ``dry_run`` is logged with every frame).
        cfg: The loop settings (which frames carry a JPEG).
        goal: The target shape.
        writer: The episode's writer, or ``None``.
        world: The twin's world (true shapes, the simulated clock), or ``None``.
        status: Called every frame: the decisions done of ``max_steps``, the stage as the phase,
            and ``error`` (m), ``lost`` and the frame's index as live figures.
        shown: The episode in a live view (:mod:`dlotk.viz.live`), or ``None``: it gets the
            reset, every frame's tracking, the JPEGs the file gets and every decision.
    """

    def __init__(
        self,
        rig: Rig,
        cfg: LoopConfig,
        goal: np.ndarray,
        writer: EpisodeWriter | None,
        world: TwinWorld | None,
        status: ProgressFn | None,
        shown: LiveEpisode | None = None,
    ) -> None:
        self.rig, self.cfg, self.goal, self.writer, self.world, self.status = (
            rig,
            cfg,
            goal,
            writer,
            world,
            status,
        )
        self.shown = shown
        self.errors: list[float] = []
        self.true_errors: list[float] = []
        self.stages: list[str] = []
        self.decide: list[float] = []
        self.times: list[tuple[float, float, float, float]] = []
        self.rms: list[float] = []
        self.n_frames = 0
        self.clock0: float | None = None

    def clock(self, obs: RigObservation) -> float:
        """Seconds since the episode's first frame (the twin's simulated clock on the twin)."""
        now = self.world.time if self.world is not None else obs.frame.stamp
        if self.clock0 is None:
            self.clock0 = now
        return max(0.0, now - self.clock0)

    def _errors(self, e: float) -> None:
        self.errors.append(e)
        if self.world is not None:
            self.true_errors.append(float(shape_error(self.world.X, self.goal)))

    def start(self, obs: RigObservation) -> None:
        """The first observation: the episode's reset and its frame 0."""
        X, r = obs.tracking.X, obs.r
        self._errors(float(shape_error(X, self.goal)))
        if self.writer is not None:
            self.writer.reset(self.clock(obs), X, r, self.goal, self.errors[-1])
        if self.shown is not None:
            self.shown.reset(self.clock(obs), X, r, self.goal, self.errors[-1])
        zero = np.zeros((2, 3))
        self.frame(0, obs, zero, zero, 0.0, 0.0, "")

    def frame(
        self,
        step: int,
        obs: RigObservation,
        requested: np.ndarray,
        sent: np.ndarray,
        control_s: float,
        send_s: float,
        stage: str,
    ) -> None:
        """One camera frame: its tracking, the command shares requested and sent, the timings."""
        tr = obs.tracking
        t = self.clock(obs)
        self.times.append((obs.capture_s, obs.track_s, control_s, send_s))
        fields: dict[str, Any] = {
            "step": step,
            "wall_time": obs.frame.wall_time,
            "frame_index": obs.frame.index,
            "X": tr.X,
            "visible": tr.visible,
            "pixels": tr.pixels,
            "lost": bool(tr.lost),
            "lost_reason": tr.reason,
            "r": obs.r,
            "requested": requested,
            "sent": sent,
            "capture_s": obs.capture_s,
            "track_s": obs.track_s,
            "control_s": control_s,
            "send_s": send_s,
            "stage": stage,
            "dry_run": self.rig.dry_run,
        }
        if self.world is not None:
            fields["true_X"] = self.world.X
            self.rms.append(float(np.sqrt(np.mean(np.sum((tr.X - self.world.X) ** 2, axis=1)))))
        if self.writer is not None:
            self.writer.rig_frame(t, fields)
        if self.shown is not None:
            self.shown.frame(t, obs.frame.index, tr.X, obs.r, tr.visible)
        if (self.writer is not None or self.shown is not None) and (
            self.cfg.image_every and self.n_frames % self.cfg.image_every == 0
        ):
            quality = [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality]
            ok, jpg = cv2.imencode(".jpg", obs.frame.image, quality)
            if ok:
                if self.writer is not None:
                    self.writer.image(t, jpg.tobytes())
                if self.shown is not None:
                    self.shown.image(t, obs.frame.index, jpg.tobytes())
        self.n_frames += 1
        if self.status is not None:
            live = {
                "error": self.errors[-1] if self.errors else math.nan,
                "lost": bool(tr.lost),
                "frame": obs.frame.index,
            }
            self.status(Progress(step, self.cfg.max_steps, stage, live))

    def step(
        self,
        obs: RigObservation,
        e: float,
        total: np.ndarray,
        reward: float,
        terms: dict[str, float],
        term: bool,
        trunc: bool,
        stage: str,
    ) -> None:
        """One decision's outcome: the tracked error after it and the episode's step record."""
        self._errors(e)
        self.stages.append(stage)
        if self.writer is not None:
            self.writer.step(
                self.clock(obs), obs.tracking.X, obs.r, self.goal, e, total, reward, terms, term, trunc, stage
            )
        if self.shown is not None:
            self.shown.step(self.clock(obs), obs.tracking.X, obs.r, e, total, stage)

    def finish(self, case: EvalCase, name: str, end: str, message: str) -> RigEpisode:
        """Close the episode file with ``end`` and sum the episode up."""
        cfg, writer = self.cfg, self.writer
        path = writer.close(end) if writer is not None else None
        if self.shown is not None:
            self.shown.end(end, self.errors[-1] if self.errors else None)
        result = CaseResult(
            case.case_id,
            name,
            np.asarray(self.errors),
            self.stages,
            end,
            cfg.decision_period,
            cfg.threshold,
            case.tags,
            np.asarray(self.decide),
            writer.episode_id if writer is not None else "",
        )
        return RigEpisode(
            result,
            np.asarray(self.true_errors),
            end,
            message,
            np.asarray(self.times).reshape(-1, 4),
            np.asarray(self.rms),
            path,
        )


def run_episode(
    rig: Rig,
    controller: Controller,
    case: EvalCase,
    env: EnvConfig,
    cfg: LoopConfig,
    writer: EpisodeWriter | None = None,
    world: TwinWorld | None = None,
    status: ProgressFn | None = None,
    name: str = "rig",
    shown: LiveEpisode | None = None,
) -> RigEpisode:
    """One episode of ``controller`` towards ``case.goal`` on a connected rig.

    On the twin (``world`` given) the DLO is first put in the case's initial state; on the
    rig it starts wherever it is. ``shown`` (a live view's episode, :mod:`dlotk.viz.live`)
    gets every frame and decision too; the episode file is written the same either way.

    Raises:
        DlotkError: Ctrl-C (after both arms stopped and the episode was saved).
        Exception: Anything unexpected, after both arms stopped and the episode was saved
            with end reason ``"error"``.
    """
    goal = case.goal
    k = cfg.frames_per_decision
    # The rules judge safety and the time limit; success is this loop's own threshold (the
    # env's success threshold is the policy's training eps_RL).
    rules = EpisodeRules(replace(env, terminate_on_success=False, max_steps=cfg.max_steps))
    ep = rules.new_episode(goal)
    watchdog = Watchdog(cfg.max_lost_frames)
    if world is not None:
        world.place(case.init_X, case.init_r)
    # Each episode orders the markers from scratch: continuity from the last episode's final
    # frame would reject a cable that moved in between (the twin places each case's initial
    # state; on the rig a person may have moved it), and act on stale markers meanwhile.
    rig.tracker.reset()
    executed = getattr(controller, "executed", None)
    rec = FrameRecorder(rig, cfg, goal, writer, world, status, shown)
    end, message = "time_limit", ""
    try:
        obs = rig.observe(cfg.frame_timeout)
    except BaseException:
        # Nothing was recorded and nothing moved: drop the empty episode file, stop, re-raise.
        rig.stop()
        if writer is not None:
            writer.abort(keep=False)
        raise
    try:
        X, r = obs.tracking.X, obs.r
        rec.start(obs)
        # Checked after observation 0 is logged: a stop on the first frame (max_lost_frames = 0
        # and no tracking) left a writer with nothing to close, which raised ValueError
        # ("close() before reset()") in place of the safety stop and kept no episode.
        usable = watchdog.check(obs)
        controller.reset(goal)
        if cfg.stop_on_success and rec.errors[-1] < cfg.threshold:
            end = "success"
        for step in range(cfg.max_steps if end != "success" else 0):
            t0 = time.perf_counter()
            if usable:
                dr, ainfo = controller.act(make_observation(X, r, goal))
                stage = str(ainfo.get("stage", name))
            else:
                # Hold still rather than act on a frame whose markers are guesses; the watchdog
                # stops the rig if no usable frame comes in time.
                dr, stage = np.zeros((2, 3)), "hold"
            control_s = time.perf_counter() - t0
            rec.decide.append(control_s)
            # A hold sends nothing at all (the shield would add its inward push near the limit).
            safe = rig.shield(r, dr) if stage != "hold" else np.zeros((2, 3))
            share = safe / k
            total = np.zeros((2, 3))
            for j in range(k):
                t1 = time.perf_counter()
                sent = rig.send(share)
                send_s = time.perf_counter() - t1
                total += sent
                obs = rig.observe(cfg.frame_timeout)
                rec.frame(step, obs, share, sent, control_s if j == 0 else 0.0, send_s, stage)
                usable = watchdog.check(obs)
            if executed is not None and stage != "hold":
                executed(total)
            X, r = obs.tracking.X, obs.r
            e = float(shape_error(X, goal))
            reward, term, trunc, infos = rules.outcomes(np.array([e]), r[None], None, [ep])
            info = infos[0]
            rec.step(
                obs, e, total, float(reward[0]), info["reward_terms"], bool(term[0]), bool(trunc[0]), stage
            )
            if term[0] or trunc[0]:
                end = info["end_reason"] or "time_limit"
                break
            if cfg.stop_on_success and e < cfg.threshold:
                end = "success"
                break
    except SafetyStopError as exc:
        end, message = "safety_stop", str(exc)
        if writer is not None:
            writer.flush()  # the rig has stopped both arms; every step up to here goes to the disk now
    except HardwareError as exc:
        end, message = "hardware_error", str(exc)
    except KeyboardInterrupt:
        end, message = "interrupted", "interrupted by Ctrl-C"
    except BaseException as exc:
        end, message = "error", f"{type(exc).__name__}: {exc}"
        rig.stop()
        if writer is not None:
            writer.close(end)
        raise
    finally:
        rig.stop()
    out = rec.finish(case, name, end, message)
    path = out.path
    if end == "interrupted":
        raise DlotkError(f"interrupted by Ctrl-C; both arms stopped and the episode was saved to {path}")
    return out


def calibration_bytes(calibration: Any) -> bytes:
    """The calibration as the JSON stored in each episode."""
    body = calibration.to_dict()
    return json.dumps(body, indent=1, default=lambda o: np.asarray(o).tolist()).encode()


def twin_result(ep: RigEpisode) -> CaseResult:
    """The episode's record over the twin's true errors instead of the tracked ones."""
    r = ep.result
    return replace(r, errors=ep.true_errors) if len(ep.true_errors) else r


__all__ = ["LoopConfig", "RigEpisode", "calibration_bytes", "run_episode", "schema", "twin_result"]
