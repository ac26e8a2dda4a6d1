"""`dlotk run` and its loop on the simulated twin: logs, faults, dry runs, the watchdog, rig files.

Every command a twin arm sends is checked against its limits (the box of the next pose, the
planar speed and the yaw rate per frame), whatever the fault. Nothing here touches hardware:
the example rig file is loaded and its devices are built, never connected.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from helpers import command_options, invoke, one_line_error
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from dlotk.errors import DlotkError
from dlotk.eval.runner import ControllerSpec, RunConfig, run_case
from dlotk.eval.suites import EvalCase, resolve_suite
from dlotk.hw.base import HardwareError, SafetyStopError
from dlotk.hw.calibration import Calibration
from dlotk.hw.config import RigConfigError, load_rig_config
from dlotk.hw.limits import ArmLimits
from dlotk.hw.rig import Rig, Watchdog
from dlotk.hw.run import RigEpisode, run_episode
from dlotk.hw.session import (
    TWIN_MAX_SPEED,
    RigRunConfig,
    TwinFaults,
    open_rig,
    sim_twin_config,
    twin_arms,
)
from dlotk.hw.twin import SimArm, TwinWorld
from dlotk.logs import schema
from dlotk.logs.dataset import Dataset
from dlotk.logs.reader import read_episode
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import DLOShapeEnv
from dlotk.sim.rules import EpisodeRules

REPO = Path(__file__).resolve().parents[1]
RIGS = REPO / "datasets" / "rigs"
EXAMPLE = RIGS / "example.toml"
RERUN = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")


# -- helpers -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def case() -> EvalCase:
    """The first straight-suite case (114 mm from its target)."""
    return resolve_suite("straight", sim_twin_config().env()).cases[0]


class Twin:
    """A twin rig built like ``dlotk run`` builds it, with every command recorded with the pose it left from."""

    def __init__(
        self, faults: TwinFaults | None = None, dry_run: bool = False, max_speed: float | None = None
    ) -> None:
        self.cfg = sim_twin_config(faults)
        if max_speed is not None:
            self.cfg = replace(self.cfg, arms=tuple(replace(a, max_speed=max_speed) for a in self.cfg.arms))
        self.env = self.cfg.env()
        self.echoed: list[str] = []
        rig, world, self.calibration = open_rig(self.cfg, faults, dry_run, self.echoed.append)
        assert world is not None
        self.rig, self.world = rig, world
        self.records: list[tuple[SimArm, np.ndarray, np.ndarray]] = []
        self.stops = {"left": 0, "right": 0}
        self.stopped = dict(self.stops)
        """``stop()`` calls per arm by the time the episode ended (before the rig's disconnect)."""
        for arm in rig.arms:
            assert isinstance(arm, SimArm)
            send, stop = arm.send_action, arm.stop

            def recorded(
                dr: np.ndarray, arm: SimArm = arm, send: Callable[..., np.ndarray] = send
            ) -> np.ndarray:
                pose = arm.get_pose()
                out = send(dr)
                self.records.append((arm, pose, np.asarray(out)))
                return out

            def counted(stop: Callable[[], None] = stop, name: str = arm.name) -> None:
                self.stops[name] += 1
                stop()

            arm.send_action = recorded  # type: ignore[method-assign]
            arm.stop = counted  # type: ignore[method-assign]

    def run(self, controller: Any, case: EvalCase, steps: int, writer: Any = None, **loop: Any) -> RigEpisode:
        cfg = replace(self.cfg.loop, max_steps=steps, image_every=loop.pop("image_every", 0), **loop)
        self.rig.connect()
        try:
            return run_episode(self.rig, controller, case, self.env, cfg, writer, self.world)
        finally:
            self.stopped = dict(self.stops)
            self.rig.disconnect()

    @property
    def both_stopped(self) -> bool:
        """Whether the loop itself stopped each arm (the disconnect after it not counted)."""
        return all(n >= 1 for n in self.stopped.values())

    def check_commands(self) -> None:
        """Every command within its arm's box, speed and yaw rate; ``.sent`` is what was recorded."""
        for arm in self.rig.arms:
            assert isinstance(arm, SimArm)
            mine = [sent for a, _, sent in self.records if a is arm]
            assert len(arm.sent) == len(mine)
            for logged, sent in zip(arm.sent, mine, strict=True):
                np.testing.assert_array_equal(logged, sent)
        for arm, pose, sent in self.records:
            lim = arm.limits
            assert lim.box.contains(pose + sent), (arm.name, pose, sent)
            assert math.hypot(sent[0], sent[1]) <= lim.max_speed * arm.period
            assert abs(sent[2]) <= lim.max_yaw_rate * arm.period
        for i, box in enumerate(self.env.boxes):
            assert box.contains(self.world.r[i])


BEND = [[0.0, 0.004, 0.0], [0.0, -0.004, 0.0]]
"""Ends moved apart sideways: bends the straight DLO. (Compressing a perfectly straight one
along its length does not buckle it in the simulator; the clamp gap then reads as overstretch.)"""


class Const:
    """A controller asking for the same increment every decision; ``fail`` raises at decision ``at``."""

    def __init__(self, dr: Any, fail: BaseException | None = None, at: int = 0) -> None:
        self.dr = np.asarray(dr, dtype=np.float64).reshape(2, 3)
        self.fail, self.at, self.calls = fail, at, 0

    def reset(self, goal: np.ndarray) -> None:
        self.calls = 0

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        if self.fail is not None and self.calls == self.at:
            raise self.fail
        self.calls += 1
        return self.dr.copy(), {"stage": "const"}


def _writer(tmp_path: Path) -> Any:
    ds = Dataset.create(tmp_path / "episodes", exist_ok=True)
    (eid,) = ds.allocate_ids(1)
    return ds.writer(eid, {"test": "hw_run"}, visuals=False)


def _servo(env: EnvConfig) -> Any:
    return ControllerSpec("servo").build(env)


def _rig_frames(path: Path) -> list[Any]:
    with open(path, "rb") as f:
        out, cls = [], None
        for sch, _, msg in make_reader(f).iter_messages(topics=[schema.TOPIC_RIG_FRAME]):
            cls = cls or schema.class_from_schema(sch.name, sch.data)
            out.append(cls.FromString(msg.data))
    return out


def _topic_counts(path: Path) -> tuple[dict[str, int], dict[str, bytes]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {
            summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()
        }
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    return counts, attachments


# -- end to end through the CLI ----------------------------------------------------------------


def test_run_sim_twin_end_to_end(tmp_path: Path) -> None:
    assert RERUN is not None, "the rerun CLI belongs in the venv (rerun-sdk)"
    out = tmp_path / "run"
    result = invoke(
        "run",
        "--rig",
        "sim-twin",
        "--target",
        "straight",
        "--cases",
        "2",
        "--out",
        str(out),
        "--image-every",
        "2",
        "-q",
    )
    assert result.exit_code == 0, result.output
    lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert len(lines) == 2 and all(x["success"] and x["end_reason"] == "success" for x in lines), lines
    files = sorted((out / "episodes").glob("episodes/*.mcap"))
    assert len(files) == 2
    for line, path in zip(lines, files, strict=True):
        ep = read_episode(path)
        assert ep.n_steps == line["steps"] and ep.end_reason == "success" and ep.error[-1] < 0.01
        counts, attachments = _topic_counts(path)
        # One frame per decision's share (6 at 30 Hz) plus the first; every other one as JPEG.
        assert counts[schema.TOPIC_RIG_FRAME] == 6 * ep.n_steps + 1
        assert counts[schema.TOPIC_IMAGE] == math.ceil(counts[schema.TOPIC_RIG_FRAME] / 2)
        calibration = json.loads(attachments[schema.CALIBRATION_ATTACHMENT])
        assert calibration["format"] == "dlotk-calibration" and "rig.json" in attachments
        check = subprocess.run([RERUN, "mcap", "check", str(path)], capture_output=True, text=True)
        assert check.returncode == 0, check.stdout + check.stderr
    verify = subprocess.run([RERUN, "rrd", "verify", str(out / "replay.rrd")], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert "two-stage on sim-twin (tracked)" in (out / "results.md").read_text()
    summary = json.loads((out / "run.json").read_text())["summary"]
    assert summary["successes"] == 2 and 0 < summary["tracking_rms_mm"] < 2.0
    # Every frame, the second episode's first ones included (the tracker starts afresh per target).
    assert summary["tracking_max_mm"] < 3.0
    lat = summary["latency"]
    assert lat["frames"] == sum(6 * x["steps"] + 1 for x in lines)
    assert (
        lat["frame_period_ms"] == pytest.approx(33.33) and lat["work_p99_ms"] > 0 and lat["track_p50_ms"] > 0
    )


def test_run_help_shows_examples() -> None:
    result = invoke("run", "--help")
    assert result.exit_code == 0 and "Examples" in result.output and "--rig sim-twin" in result.output


# -- the twin against plain simulation -----------------------------------------------------------


def test_twin_tracks_the_simulated_dlo_like_plain_simulation(case: EvalCase) -> None:
    twin = Twin()
    steps = 12
    ep = twin.run(_servo(twin.env), case, steps)
    assert ep.end_reason == "time_limit" and len(ep.result.errors) == steps + 1
    # What the tracker saw against the simulator's truth, on every decision and frame.
    assert np.max(np.abs(ep.result.errors - ep.true_errors)) < 0.002
    assert np.max(ep.tracking_rms) < 0.001 and len(ep.tracking_rms) == 6 * steps + 1
    # The same controller in plain simulation: the twin's streamed shares end each decision
    # where the simulator's one step does.
    env = DLOShapeEnv(replace(twin.env, terminate_on_success=False))
    plain = run_case(_servo(twin.env), "servo", case, RunConfig(twin.env, max_steps=steps), env)
    assert len(plain.errors) == len(ep.true_errors)
    assert np.max(np.abs(plain.errors - ep.true_errors)) < 0.003
    assert ep.true_errors[-1] < ep.true_errors[0] - 0.005  # and it made progress
    twin.check_commands()


def test_each_episode_tracks_afresh_after_the_cable_moved() -> None:
    # Two targets in a row on one rig: the twin puts the second case's initial shape in place,
    # far from where the first episode left the cable; continuity carried over from the last
    # frame would reject those markers (and act on stale ones) for the first frames.
    from dlotk.eval.suites import resolve_suite

    twin = Twin()
    # diverse-21 (grippers close, ends turned) then straight-04: without the per-episode reset
    # the second episode's first frames were 109 mm off.
    first, second = resolve_suite("diverse").cases[21], resolve_suite("straight").cases[4]
    twin.run(_servo(twin.env), first, 1)
    ep = twin.run(_servo(twin.env), second, 1)
    assert np.max(ep.tracking_rms) < 0.001, ep.tracking_rms


# -- faults --------------------------------------------------------------------------------------


def test_the_loop_holds_still_on_a_frame_with_most_markers_hidden(case: EvalCase, tmp_path: Path) -> None:
    # Four markers hidden on frame 6, the one decision 1 is made from: that decision holds
    # (nothing sent), and the next ones act again.
    twin = Twin(TwinFaults(occlude=(3, 4, 5, 6), occlude_from=6, occlude_until=7))
    writer = _writer(tmp_path)
    ep = twin.run(_servo(twin.env), case, 4, writer)
    assert ep.end_reason == "time_limit" and ep.result.stages[1] == "hold"
    assert "hold" not in ep.result.stages[2:]
    held = [f for f in _rig_frames(ep.path) if f.step == 1]  # type: ignore[arg-type]
    assert len(held) == 6 and all(not any(f.sent) or max(abs(v) for v in f.sent) == 0 for f in held)
    twin.check_commands()


def test_brief_occlusion_recovers(case: EvalCase, tmp_path: Path) -> None:
    # Marker 6 hidden for 8 frames: the tracker calls it lost after 5, the watchdog allows 5
    # lost frames in a row, so the episode goes on.
    twin = Twin(TwinFaults(occlude=(6,), occlude_from=10, occlude_until=18))
    writer = _writer(tmp_path)
    ep = twin.run(_servo(twin.env), case, 6, writer)
    assert ep.end_reason == "time_limit" and ep.message == ""
    frames = _rig_frames(ep.path)  # type: ignore[arg-type]
    hidden = [f for f in frames if 10 <= f.frame_index < 18]
    assert hidden and not any(f.visible[6] for f in hidden) and any(f.lost for f in hidden)
    assert all(f.visible[6] and not f.lost for f in frames if f.frame_index >= 19)
    assert np.max(np.abs(ep.result.errors - ep.true_errors)) < 0.003
    twin.check_commands()


def test_permanent_occlusion_is_a_safety_stop(case: EvalCase, tmp_path: Path) -> None:
    twin = Twin(TwinFaults(occlude=(6,), occlude_from=10))
    writer = _writer(tmp_path)
    ep = twin.run(_servo(twin.env), case, 20, writer)
    assert ep.end_reason == "safety_stop" and "tracking lost" in ep.message and "marker 6" in ep.message
    assert twin.both_stopped
    saved = read_episode(ep.path)  # type: ignore[arg-type]
    assert saved.end_reason == "safety_stop" and saved.n_steps == len(ep.result.errors) - 1
    frames = _rig_frames(ep.path)  # type: ignore[arg-type]
    # Stopped within the tracker's and the watchdog's allowances of the occlusion's start.
    assert frames[-1].lost and frames[-1].frame_index <= 10 + 5 + 5 + 1
    twin.check_commands()


def test_safety_stop_on_the_first_frame_saves_the_episode(case: EvalCase, tmp_path: Path) -> None:
    # Every marker hidden from the start and no lost frame allowed: the watchdog stops the
    # rig on frame 0, before any decision, and the episode still closes with its reason.
    twin = Twin(TwinFaults(occlude=tuple(range(13)), occlude_from=0))
    writer = _writer(tmp_path)
    ep = twin.run(_servo(twin.env), case, 5, writer, max_lost_frames=0)
    assert ep.end_reason == "safety_stop" and "tracking lost for 1 frames (limit 0)" in ep.message
    assert twin.records == [] and twin.both_stopped
    saved = read_episode(ep.path)  # type: ignore[arg-type]
    assert saved.end_reason == "safety_stop" and saved.n_steps == 0
    assert [f.lost for f in _rig_frames(ep.path)] == [True]  # type: ignore[arg-type]


def test_dropped_frames_recover(case: EvalCase, tmp_path: Path) -> None:
    twin = Twin(TwinFaults(drop_prob=0.2))
    writer = _writer(tmp_path)
    ep = twin.run(_servo(twin.env), case, 8, writer)
    assert ep.end_reason == "time_limit"
    camera: Any = twin.rig.camera
    assert camera.dropped >= 5
    index = np.array([f.frame_index for f in _rig_frames(ep.path)])  # type: ignore[arg-type]
    assert np.all(np.diff(index) >= 1) and np.any(np.diff(index) > 1)  # the gaps are in the log
    assert np.max(np.abs(ep.result.errors - ep.true_errors)) < 0.003
    twin.check_commands()


def test_image_noise_recovers(case: EvalCase) -> None:
    twin = Twin(TwinFaults(noise_std=8.0))
    ep = twin.run(_servo(twin.env), case, 4)
    assert ep.end_reason == "time_limit"
    assert float(np.sqrt(np.mean(ep.tracking_rms**2))) < 0.001
    assert np.max(np.abs(ep.result.errors - ep.true_errors)) < 0.003
    twin.check_commands()


def test_refused_command_ends_with_both_arms_stopped(case: EvalCase, tmp_path: Path) -> None:
    twin = Twin(TwinFaults(refuse_at=(8,)))
    writer = _writer(tmp_path)
    ep = twin.run(_servo(twin.env), case, 10, writer)
    assert ep.end_reason == "hardware_error" and "refused command 8" in ep.message
    assert twin.both_stopped
    left = twin.rig.arms[0]
    assert len(left.sent) == 8  # type: ignore[attr-defined]
    assert read_episode(ep.path).end_reason == "hardware_error"  # type: ignore[arg-type]
    twin.check_commands()


def test_ctrl_c_stops_saves_and_raises(case: EvalCase, tmp_path: Path) -> None:
    twin = Twin()
    writer = _writer(tmp_path)
    with pytest.raises(DlotkError, match=r"interrupted by Ctrl-C.*saved"):
        twin.run(Const(BEND, KeyboardInterrupt(), at=2), case, 10, writer)
    assert twin.both_stopped
    saved = read_episode(writer.path)
    assert saved.end_reason == "interrupted" and saved.n_steps == 2
    twin.check_commands()


def test_controller_exception_is_saved_and_propagates(case: EvalCase, tmp_path: Path) -> None:
    twin = Twin()
    writer = _writer(tmp_path)
    with pytest.raises(RuntimeError, match="boom"):
        twin.run(Const(BEND, RuntimeError("boom"), at=1), case, 10, writer)
    assert twin.both_stopped
    saved = read_episode(writer.path)
    assert saved.end_reason == "error" and saved.n_steps == 1
    twin.check_commands()


def test_controller_asking_for_nan_is_a_hardware_error(case: EvalCase) -> None:
    twin = Twin()
    ep = twin.run(Const(np.full(6, np.nan)), case, 3)
    assert ep.end_reason == "hardware_error" and "non-finite" in ep.message
    assert twin.records == [] and twin.both_stopped


def test_greedy_controller_is_held_to_the_limits(case: EvalCase) -> None:
    # Pulling the grippers apart as fast as it can: the stretch-limit shield and the arms'
    # clipping keep every command in bounds, and the DLO is never overstretched.
    twin = Twin()
    ep = twin.run(Const([[-1.0, 0.3, 1.0], [1.0, -0.3, -1.0]]), case, 15)
    assert ep.end_reason == "time_limit", ep.message
    span = float(np.linalg.norm(twin.world.r[1, :2] - twin.world.r[0, :2]))
    assert span <= twin.env.stretch_limit * twin.env.material.length
    assert twin.world.failure == ""
    twin.check_commands()


# -- dry run -------------------------------------------------------------------------------------


def test_dry_run_prints_clipped_commands_and_moves_nothing(case: EvalCase, tmp_path: Path) -> None:
    # A slow arm limit (20 mm/s: 0.67 mm a frame) so that each frame's share is clipped.
    twin = Twin(dry_run=True, max_speed=0.02)
    writer = _writer(tmp_path)
    twin.world.place(case.init_X, case.init_r)
    r0, X0 = twin.world.r.copy(), twin.world.X
    dr = [[0.008, 0.008, 0.05], [0.008, -0.008, -0.05]]
    ep = twin.run(Const(dr), case, 3, writer)
    assert ep.end_reason == "time_limit"
    assert twin.records == [] and all(len(a.sent) == 0 for a in twin.rig.arms)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(twin.world.r, r0)
    assert np.max(np.abs(twin.world.X - X0)) < 1e-4
    assert len(twin.echoed) == 3 * 6 and all(m.startswith("dry-run: left [") for m in twin.echoed)
    frames = [f for f in _rig_frames(writer.path) if f.step > 0 or any(f.requested)]
    assert len(frames) == 3 * 6
    for f in frames:
        assert f.dry_run
        requested = np.array(f.requested).reshape(2, 3)
        sent = np.array(f.sent).reshape(2, 3)
        scaled = twin.rig.within_speed(requested)
        for i, arm in enumerate(twin.rig.arms):
            lim = arm.limits  # type: ignore[attr-defined]
            np.testing.assert_array_equal(sent[i], lim.clip(r0[i], scaled[i], arm.period))  # type: ignore[attr-defined]
            assert math.hypot(*sent[i, :2]) <= lim.max_speed * arm.period  # type: ignore[attr-defined]
            assert abs(sent[i, 2]) <= lim.max_yaw_rate * arm.period  # type: ignore[attr-defined]
        assert math.hypot(*requested[0, :2]) > math.hypot(*sent[0, :2]) + 1e-4  # really clipped
        # Both arms slowed by one factor: the grippers' relative motion keeps its direction.
        factor = sent[0, 0] / requested[0, 0]
        assert 0.3 < factor < 0.4
        np.testing.assert_allclose(sent, factor * requested, rtol=1e-9)
    # What the decision log calls executed is the sum of the clipped shares.
    saved = read_episode(writer.path)
    np.testing.assert_allclose(saved.dr[0], 6 * np.array(frames[0].sent).reshape(2, 3), atol=1e-12)
    first = np.array(frames[0].sent).reshape(2, 3)
    assert f"left {np.round(first[0] * 1e3, 2).tolist()}" in twin.echoed[0]  # mm, as printed


# -- the watchdog ------------------------------------------------------------------------------


def _obs(index: int, lost: bool = False, seen: int = 13) -> Any:
    reason = "marker 3 unseen for 5 frames" if lost else ""
    visible = np.arange(13) < seen
    tracking = SimpleNamespace(lost=lost, reason=reason, visible=visible, from_ends=np.zeros(13, dtype=bool))
    return SimpleNamespace(frame=SimpleNamespace(index=index), tracking=tracking)


def test_watchdog_refuses_frames_with_most_markers_unseen() -> None:
    # Estimates of 10 unseen markers are guesses (an episode's first frames once were 109 mm
    # off): such a frame is not usable, though the tracker has not yet called it lost.
    dog = Watchdog(2)
    assert dog.check(_obs(0)) and dog.check(_obs(1, seen=10))
    assert not dog.check(_obs(2, seen=9)) and dog.lost == 1
    assert not dog.check(_obs(3, seen=3))
    with pytest.raises(SafetyStopError, match="only 3 markers seen"):
        dog.check(_obs(4, seen=3))


def test_watchdog_counts_lost_frames_in_a_row() -> None:
    dog = Watchdog(3)
    for i, lost in enumerate([False, True, True, True, False, True, True, True]):
        dog.check(_obs(i, lost))
    assert dog.lost == 3
    with pytest.raises(SafetyStopError, match=r"tracking lost for 4 frames \(limit 3\): marker 3 unseen"):
        dog.check(_obs(8, True))
    strict = Watchdog(0)
    strict.check(_obs(0))
    with pytest.raises(SafetyStopError):
        strict.check(_obs(1, True))
    with pytest.raises(ValueError, match="max_lost_frames"):
        Watchdog(-1)


def test_watchdog_counts_dropped_frames() -> None:
    dog = Watchdog(3)
    dog.check(_obs(0))
    dog.check(_obs(3))  # frames 1 and 2 dropped
    assert dog.lost == 2
    dog.check(_obs(4))  # a good frame in sequence clears it
    assert dog.lost == 0
    dog.check(_obs(6, True))  # one dropped, then a lost one
    assert dog.lost == 2
    with pytest.raises(SafetyStopError, match="tracking lost for 4 frames"):
        dog.check(_obs(8, True))
    dog = Watchdog(3)
    dog.check(_obs(10))
    with pytest.raises(SafetyStopError, match="4 frames dropped"):
        dog.check(_obs(15))


# -- rig files ------------------------------------------------------------------------------------


def test_example_rig_file_loads_and_builds() -> None:
    cfg = load_rig_config(EXAMPLE)
    assert cfg.name == "ur5-ur5e-d415" and not cfg.is_twin and cfg.camera_kind == "realsense"
    assert (cfg.camera.width, cfg.camera.height, cfg.camera.fps) == (640, 480, 30)
    assert cfg.loop.frame_period == pytest.approx(1 / 30) and cfg.loop.frames_per_decision == 6
    assert cfg.calibration == (RIGS / "example_calibration.json").resolve()
    assert [a.ur.host for a in cfg.arms] == ["192.168.1.101", "192.168.1.102"]
    assert cfg.env().boxes == EnvConfig().boxes
    calibration = Calibration.load(cfg.calibration)
    assert calibration.image_size == (640, 480)
    # The centre of the image looks at the table's origin; the bases face each other.
    np.testing.assert_allclose(calibration.pixel_to_table(np.array([319.5, 239.5])), [0, 0], atol=2e-3)
    assert calibration.arm_bases[0, 0] < -0.5 < 0.5 < calibration.arm_bases[1, 0]
    # open_rig builds the UR arms and the camera from it (nothing is connected).
    rig, world, built = open_rig(cfg)
    assert world is None and not any(a.is_connected for a in rig.arms) and not rig.camera.is_connected
    np.testing.assert_array_equal(built.homography, calibration.homography)
    assert [a.config.base_pose for a in rig.arms] == [tuple(b) for b in calibration.arm_bases]  # type: ignore[attr-defined]


def _rig_file(tmp_path: Path, edit: Callable[[str], str], name: str = "rig.toml") -> Path:
    shutil.copy(RIGS / "example_calibration.json", tmp_path)
    text = EXAMPLE.read_text()
    changed = edit(text)
    assert changed != text, "the edit did not apply"
    path = tmp_path / name
    path.write_text(changed)
    return path


BAD_FILES: dict[str, tuple[Callable[[str], str], str]] = {
    "unknown top-level key": (lambda s: "colour = 'red'\n" + s, "unknown key 'colour'"),
    "unknown arm key": (
        lambda s: s.replace("gain = 300.0            #", "gian = 300.0 #"),
        "arms.left: unknown key 'gian'",
    ),
    "unknown camera key": (
        lambda s: s.replace("stall_timeout", "stall_time"),
        "camera: unknown key 'stall_time'",
    ),
    "max_speed out of range": (
        lambda s: s.replace("max_speed = 0.05\n", "max_speed = 2.0\n"),
        "arms.right: max_speed=2.0",
    ),
    "no calibration key": (
        lambda s: s.replace('calibration = "example_calibration.json"', ""),
        "calibration: expected",
    ),
    "calibration file missing": (
        lambda s: s.replace("example_calibration.json", "nowhere.json"),
        "calibration: no such file",
    ),
    "wrong type": (lambda s: s.replace("width = 640", 'width = "640"'), "camera.width: expected an integer"),
    "wrong type in an arm": (
        lambda s: s.replace("max_yaw_rate = 0.25     #", 'max_yaw_rate = "fast" #'),
        "arms.left.max_yaw_rate: expected a number",
    ),
    "missing [arms.right]": (lambda s: s.split("[arms.right]")[0], "[arms.right]"),
    "bad TOML": (lambda s: s.replace('name = "ur5-ur5e-d415"', "name = ur5"), "not a valid TOML file"),
    "bad box": (lambda s: s.replace("x = [-0.40, -0.05]", "x = [-0.05, -0.40]"), "arms.left.box"),
    "loop value": (
        lambda s: s.replace("max_lost_frames = 5", "max_lost_frames = -1"),
        "loop: max_lost_frames=-1",
    ),
    "frame period against the camera": (
        lambda s: s.replace("fps = 30 ", "fps = 60 ").replace(
            "# frame_period:", "frame_period = 0.0333333 #"
        ),
        "loop.frame_period",
    ),
    "tracker value": (
        lambda s: s.replace("lost_after = 5", "lost_after = 0"),
        "tracker: tracker lost_after=0",
    ),
    "no driver": (lambda s: s.replace('[arms.left]\ndriver = "ur"', "[arms.left]"), "arms.left.driver"),
}


@pytest.mark.parametrize("what", list(BAD_FILES))
def test_bad_rig_files_name_the_field(tmp_path: Path, what: str) -> None:
    edit, needle = BAD_FILES[what]
    path = _rig_file(tmp_path, edit)
    with pytest.raises(RigConfigError) as info:
        load_rig_config(path)
    message = str(info.value)
    assert needle in message and "\n" not in message and message.startswith(("rig.toml: ", str(path)))


def test_frame_period_follows_the_camera(tmp_path: Path) -> None:
    # The arms' speed limits are per frame: a 60 Hz camera must halve the frame period.
    cfg = load_rig_config(_rig_file(tmp_path, lambda s: s.replace("fps = 30 ", "fps = 60 ")))
    assert cfg.loop.frame_period == pytest.approx(1 / 60) and cfg.loop.frames_per_decision == 12


def test_missing_rig_file_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(RigConfigError, match="no such rig file"):
        load_rig_config(tmp_path / "absent.toml")


@pytest.mark.parametrize("what", ["max_speed out of range", "missing [arms.right]", "bad TOML"])
def test_bad_rig_file_through_the_cli(tmp_path: Path, what: str) -> None:
    edit, needle = BAD_FILES[what]
    path = _rig_file(tmp_path, edit)
    result = invoke("run", "--rig", str(path), "--target", "straight", "--out", str(tmp_path / "out"), "-q")
    one_line_error(result, needle, alone=True)
    assert not (tmp_path / "out").exists()


def test_fault_options_need_the_twin(tmp_path: Path) -> None:
    for flags in (["--drop", "0.1"], ["--occlude", "3"], ["--noise", "5"], ["--refuse", "2"]):
        result = invoke(
            "run", "--rig", str(EXAMPLE), "--target", "straight", "--out", str(tmp_path / "o"), "-q", *flags
        )
        one_line_error(result, "only with --rig sim-twin", alone=True)
    with pytest.raises(ValueError, match="sim-twin"):
        RigRunConfig(out=tmp_path, rig=str(EXAMPLE), drop_prob=0.1)


def test_run_options_are_its_config_and_share_evals_declarations(tmp_path: Path) -> None:
    """``dlotk run`` is built from RigRunConfig; the settings it shares with ``dlotk eval`` are one declaration."""
    from dlotk.eval.evaluate import EvalConfig
    from dlotk.settings import flags_of

    run_flags, eval_flags = flags_of(RigRunConfig), flags_of(EvalConfig)
    for name in ("max_steps", "eps", "stall_steps", "plots", "replay"):
        assert run_flags[name] == eval_flags[name], name
    assert {flag.name for flag in run_flags.values()} <= command_options("run")
    cfg = RigRunConfig(out=tmp_path, occlude=(3,), occlude_from=5, noise_std=2.0)
    assert cfg.faults == TwinFaults(occlude=(3,), occlude_from=5, noise_std=2.0)
    assert cfg.record()["faults"]["occlude"] == [3] and "occlude" not in cfg.record()
    out = str(tmp_path / "o")
    one_line_error(invoke("run", "--target", "straight", "--out", out, "--occlude", "13"), "--occlude 13")
    one_line_error(invoke("run", "--target", "straight", "--out", out, "--eps", "0"), "--eps 0")
    assert not (tmp_path / "o").exists()


def test_mpc_is_refused_on_a_hardware_rig(tmp_path: Path) -> None:
    result = invoke(
        "run", "--rig", str(EXAMPLE), "-c", "mpc", "--target", "straight", "--out", str(tmp_path / "o")
    )
    one_line_error(result, "too slow for a hardware rig", alone=True)
    RigRunConfig(out=tmp_path, controller="mpc")  # the twin is not paced by a clock: allowed


# -- the safety property ---------------------------------------------------------------------------


class _World:
    """What a SimArm needs of a TwinWorld: poses moved by the commanded increments."""

    def __init__(self, r: np.ndarray) -> None:
        self.r = np.array(r, dtype=np.float64)
        self.failure = ""
        self._pending = np.zeros((2, 3))

    def command(self, index: int, dr: np.ndarray) -> None:
        self._pending[index] += dr

    def advance(self) -> None:
        self.r += self._pending
        self._pending[:] = 0.0


_TWIN = sim_twin_config()
_ENV = _TWIN.env()
_K = _TWIN.loop.frames_per_decision
_LIMIT = _ENV.stretch_limit * _ENV.material.length
_huge = st.one_of(
    st.floats(-0.02, 0.02),
    st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False),
    st.sampled_from([0.0, 1e-300, -1e-300, 1.7e308, -1.7e308]),
)


def _in_box(k: int, axis: int) -> st.SearchStrategy[float]:
    lo, hi = (_ENV.boxes[k].x, _ENV.boxes[k].y, _ENV.boxes[k].yaw)[axis]
    return st.floats(lo, hi)


_speed = st.one_of(st.sampled_from([TWIN_MAX_SPEED, 0.05]), st.floats(0.005, 0.2))
"""Arm speed limits (m/s): the twin's, the example rig's, and any, down to ones that cut every share."""


@settings(max_examples=80, deadline=None)
@given(
    r=st.tuples(*(_in_box(k, a) for k in range(2) for a in range(3))),
    dr=st.lists(st.lists(_huge, min_size=6, max_size=6), min_size=1, max_size=3),
    speeds=st.tuples(_speed, _speed),
    yaw_rates=st.tuples(st.floats(0.02, 0.5), st.floats(0.02, 0.5)),
)
# Found by this test: at 0.05 m/s, the right arm's share (closing in, and sideways) was cut
# harder than the left's (moving away), and the span passed the limit (Rig.within_speed).
@example(
    r=(-0.3359375, 0.0, 0.0, 0.16796875, 0.0, 0.0),
    dr=[[-0.015625, 0.0, 0.0, -0.015625, 0.015625, 0.0]],
    speeds=(0.05, 0.05),
    yaw_rates=(0.25, 0.25),
)
def test_shield_and_arm_limits_never_leave_the_box_or_overstretch(
    r: tuple[float, ...], dr: list[list[float]], speeds: tuple[float, float], yaw_rates: tuple[float, float]
) -> None:
    poses = np.array(r).reshape(2, 3)
    span0 = float(np.linalg.norm(poses[1, :2] - poses[0, :2]))
    assume(span0 <= _LIMIT)  # start from a state the rules call safe
    world = _World(poses)
    period = _TWIN.loop.frame_period
    arms = tuple(
        SimArm(name, i, world, ArmLimits(box, speed, yaw), period)  # type: ignore[arg-type]
        for i, (name, box, speed, yaw) in enumerate(
            zip(("left", "right"), _ENV.boxes, speeds, yaw_rates, strict=True)
        )
    )
    rig = Rig(arms, None, None, _ENV)  # type: ignore[arg-type]
    rules = EpisodeRules(_ENV)
    for arm in arms:
        arm.connect()
    for request in dr:  # a few decisions in a row, each streamed over its frames
        safe = rig.shield(world.r, np.array(request))
        assert np.all(np.abs(safe) <= _ENV.step_bounds())
        for _ in range(_K):
            before = world.r.copy()
            sent = rig.send(safe / _K)
            world.advance()
            for i, arm in enumerate(arms):
                lim = arm.limits
                assert lim.box.contains(world.r[i])
                assert math.hypot(*sent[i, :2]) <= lim.max_speed * period
                assert abs(sent[i, 2]) <= lim.max_yaw_rate * period
                np.testing.assert_array_equal(world.r[i], before[i] + sent[i])
            span = float(np.linalg.norm(world.r[1, :2] - world.r[0, :2]))
            assert span <= _LIMIT, (poses, request, speeds, span)
            assert rules.safety(world.r) == ""


def test_shield_rejects_non_finite_requests() -> None:
    rig = Rig((None, None), None, None, _ENV)  # type: ignore[arg-type]
    r = np.array([[-0.25, 0, 0], [0.25, 0, 0]])
    for bad in (np.nan, np.inf, -np.inf):
        dr = np.zeros((2, 3))
        dr[1, 2] = bad
        with pytest.raises(HardwareError, match="non-finite"):
            rig.shield(r, dr)


# -- the twin's arms when a rig is brought up -------------------------------------------------------


def test_twin_arm_reports_its_tool_in_its_own_base_frame() -> None:
    cfg = sim_twin_config()
    world = TwinWorld(cfg.env(), cfg.loop.frame_period)
    bases = np.array([[-0.75, 0.0, 0.0], [0.75, 0.1, math.pi / 2]])
    left, right = twin_arms(cfg, world, bases=bases)
    for arm in (left, right):
        arm.connect()
    # The straight cable's ends at (-0.25, 0) and (0.25, 0): 0.5 m along the left base's +x; the
    # right base stands at (0.75, 0.1) turned by 90 degrees, so the point is at its (-0.1, 0.5).
    np.testing.assert_allclose(left.tool_point_in_base(), [0.5, 0.0], atol=1e-9)
    np.testing.assert_allclose(right.tool_point_in_base(), [-0.1, 0.5], atol=1e-9)
    # Poses and commands stay in the table frame.
    np.testing.assert_allclose(right.get_pose()[:2], [0.25, 0.0], atol=1e-9)
    status = left.status()
    assert status["mode"] == "twin" and status["clock_offset_s"] is None and status["model"] == "twin left"


def test_twin_free_drive_moves_only_the_reading_and_refuses_commands() -> None:
    cfg = sim_twin_config()
    world = TwinWorld(cfg.env(), cfg.loop.frame_period)
    arm = twin_arms(cfg, world, bases=np.array([[-0.75, 0.0, 0.0], [0.75, 0.0, math.pi]]))[1]
    arm.connect()
    with pytest.raises(HardwareError, match="not in teach mode"):
        arm.free_drive([0.2, 0.1])
    arm.teach_mode(True)
    arm.free_drive([0.2, 0.1])
    # The right base faces -x from (0.75, 0): the point is 0.55 m ahead of it and 0.1 m to its right.
    np.testing.assert_allclose(arm.tool_point_in_base(), [0.55, -0.1], atol=1e-9)
    np.testing.assert_allclose(world.r[1, :2], [0.25, 0.0], atol=1e-9)  # the simulated cable did not move
    with pytest.raises(HardwareError, match="teach"):
        arm.send_action(np.zeros(3))
    assert arm.sent == []
    arm.teach_mode(False)  # the tool is back at the simulated gripper
    np.testing.assert_allclose(arm.tool_point_in_base(), [0.5, 0.0], atol=1e-9)
    arm.send_action(np.zeros(3))
    arm.teach_mode(True)
    with pytest.raises(HardwareError, match="finite"):
        arm.free_drive([float("nan"), 0.0])


def test_twin_touch_noise_is_seeded_and_of_the_stated_size() -> None:
    cfg = sim_twin_config()
    world = TwinWorld(cfg.env(), cfg.loop.frame_period)

    def readings(seed: int) -> np.ndarray:
        arm = twin_arms(cfg, world, touch_noise=0.002, seed=seed)[0]
        arm.connect()
        return np.array([arm.tool_point_in_base() for _ in range(400)])

    a, b = readings(3), readings(3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, readings(4))
    np.testing.assert_allclose(a.mean(axis=0), [-0.25, 0.0], atol=4e-4)  # 4 standard errors
    assert 0.0017 < a.std(axis=0).min() <= a.std(axis=0).max() < 0.0023
    with pytest.raises(HardwareError, match="touch_noise"):
        SimArm("left", 0, world, cfg.arms[0].limits, 0.1, touch_noise=-1.0)
