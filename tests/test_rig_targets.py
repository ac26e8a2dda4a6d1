"""`dlotk rig record-targets` end to end on the twin, and its confirmation step on a faked UR.

A scripted walk records targets through the CLI; the target file loads as a suite, the
tracked keypoints match the simulator's, the episodes pass ``dlotk dataset check`` and
replay, and the two-stage controller reaches every target with ``dlotk run``. The key
path (jog, record, undo, a refused frame) runs through the CLI with typed input. On a
hardware path (UR arms over faked RTDE, the twin's rendered camera) a "no" at the
confirmation ends the command before any motion or teach mode.
"""

from __future__ import annotations

import json
from dataclasses import replace
from functools import partial
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from helpers import command_options, invoke, one_line_error, runner
from test_hw_drivers import FakeControl, FakeReceive, FakeRobot
from test_hw_run import _rig_frames

from dlotk.cli.main import app
from dlotk.constants import N_KEYPOINTS
from dlotk.errors import DlotkError
from dlotk.eval.suites import EvalSuite, resolve_suite
from dlotk.hw.config import load_rig_config
from dlotk.hw.prompt import PromptError, ScriptedPrompter
from dlotk.hw.rig import Rig
from dlotk.hw.session import sim_twin_config
from dlotk.hw.sim_camera import SimCamera, SimCameraConfig
from dlotk.hw.targets import (
    MAX_KEYS,
    SIDECAR_FORMAT,
    RecordTargetsConfig,
    TargetSession,
    parse_keys,
    record_targets,
)
from dlotk.hw.tracker import MarkerTracker, Tracking
from dlotk.hw.twin import TwinWorld
from dlotk.hw.ur import URArm, table_to_tcp_pose
from dlotk.logs.dataset import Dataset
from dlotk.settings import flags_of
from dlotk.sim.env import straight_pose
from dlotk.sim.shapes import straight_shape

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "datasets" / "rigs" / "example.toml"

N = 3
TRACKING_TOL_MM = 1.0
"""Largest distance of a recorded keypoint from the twin's true marker position (measured: 0.4 mm)."""


def _csv_targets(path: Path) -> np.ndarray:
    rows = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    return np.array([[float(v) for v in ln.split(",")] for ln in rows]).reshape(-1, N_KEYPOINTS, 2)


@pytest.fixture(scope="module")
def walk(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scripted walk of N targets on the twin, through the CLI: the target file's path."""
    out = tmp_path_factory.mktemp("targets") / "targets.csv"
    result = invoke(
        "rig",
        "record-targets",
        "--rig",
        "sim-twin",
        "--script-walk",
        str(N),
        "--seed",
        "0",
        "--out",
        str(out),
    )
    assert result.exit_code == 0, result.output
    assert f"recorded {N} targets" in result.output
    return out


def test_the_walk_writes_targets_poses_and_a_suite(walk: Path) -> None:
    targets = _csv_targets(walk)
    assert targets.shape == (N, N_KEYPOINTS, 2)
    env = sim_twin_config().env()
    from_file = resolve_suite(str(walk), env)  # what dlotk run --target and dlotk eval --suite read
    assert len(from_file) == N and from_file.init == "custom"
    np.testing.assert_allclose(np.stack([c.goal for c in from_file.cases]), targets)
    # Each target is a real deformation: more than the 10 mm success threshold from the straight
    # start, so that reaching it is not counted at step 0.
    assert min(c.initial_error for c in from_file.cases) > 0.02

    assert walk.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    side = json.loads(walk.with_suffix(".json").read_text())
    assert side["format"] == SIDECAR_FORMAT and side["n_targets"] == N and side["undone"] == []
    assert [t["case_id"] for t in side["targets"]] == [c.case_id for c in from_file.cases]

    folder = walk.with_suffix("")
    suite = EvalSuite.load(folder)
    assert [c.case_id for c in suite.cases] == [c.case_id for c in from_file.cases]
    ds = Dataset.open(folder)
    for j, (case, entry) in enumerate(zip(suite.cases, side["targets"], strict=True)):
        np.testing.assert_allclose(case.goal, targets[j], atol=1e-6)
        ep = ds.read(str(case.episode_id))
        assert ep.end_reason == "recorded" and ep.stage[-1] == "record"
        # The episode ends at the target and starts where the case starts (the previous target's state).
        np.testing.assert_allclose(ep.X[-1], targets[j], atol=1e-6)
        np.testing.assert_allclose(ep.X[0], case.init_X, atol=1e-6)
        np.testing.assert_allclose(
            ep.r[-1], [entry["grippers"]["left"], entry["grippers"]["right"]], atol=1e-6
        )
        if j:
            np.testing.assert_allclose(case.init_X, targets[j - 1], atol=1e-6)
        # The walk went through the arms: each step's logged increment is how far the grippers moved.
        walked = [k for k, s in enumerate(ep.stage) if s == "walk"]
        assert len(walked) == 8
        np.testing.assert_allclose(ep.dr[walked], (ep.r[1:] - ep.r[:-1])[walked], atol=1e-6)
        assert np.abs(ep.dr[walked]).max() > 1e-3
        assert np.all(np.abs(ep.dr[walked]) <= env.step_bounds() + 1e-9)


def test_recorded_keypoints_match_the_twins_true_markers(walk: Path) -> None:
    targets = _csv_targets(walk)
    ds = Dataset.open(walk.with_suffix(""))
    worst = 0.0
    for j, eid in enumerate(ds.episode_ids()):
        frame = _rig_frames(ds.episode_path(eid))[-1]  # the recorded frame
        tracked = np.array(frame.X).reshape(N_KEYPOINTS, 2)
        true = np.array(frame.true_X).reshape(N_KEYPOINTS, 2)
        np.testing.assert_allclose(tracked, targets[j], atol=1e-6)  # the tracker's, not the truth
        assert all(frame.visible) and not frame.lost
        worst = max(worst, float(np.max(np.linalg.norm(tracked - true, axis=1))) * 1e3)
    assert 0.0 < worst < TRACKING_TOL_MM
    side = json.loads(walk.with_suffix(".json").read_text())
    assert max(t["tracking_error_mm"] for t in side["targets"]) == pytest.approx(worst, abs=1e-3)


def test_the_dataset_checks_and_replays(walk: Path, tmp_path: Path) -> None:
    folder = walk.with_suffix("")
    result = invoke("dataset", "check", str(folder))
    assert result.exit_code == 0 and f"OK: {N} episode files" in result.output, result.output
    result = invoke("dataset", "info", str(folder))
    assert result.exit_code == 0 and "dlotk rig record-targets" in result.output, result.output
    result = invoke("replay", str(folder), "--out", str(tmp_path / "targets.rrd"))
    assert result.exit_code == 0 and (tmp_path / "targets.rrd").stat().st_size > 0, result.output


def test_the_two_stage_controller_reaches_every_recorded_target_on_the_twin(
    walk: Path, tmp_path: Path
) -> None:
    # Every target from the straight start, where the walk began (the target file's rule).
    out = tmp_path / "run"
    result = invoke(
        "run", "--rig", "sim-twin", "--controller", "two-stage", "--target", str(walk),
        "--max-steps", "120", "--no-plots", "--no-replay", "--out", str(out), "-q",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert f"{N}/{N} targets reached" in result.output, result.output
    summary = json.loads((out / "run.json").read_text())["summary"]
    assert summary["true_successes"] == N  # within 10 mm of the simulator's shape too


def test_dlotk_eval_takes_the_recorded_suite(walk: Path, tmp_path: Path) -> None:
    # The dataset folder as a suite: each target from the state its episode started in.
    out = tmp_path / "eval"
    result = invoke(
        "eval", "-c", "two-stage", "--suite", str(walk.with_suffix("")), "--workers", "1", "--max-steps", "80",
        "--no-plots", "--no-replay", "--out", str(out),
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    rows = [json.loads(ln) for ln in (out / "results.jsonl").read_text().splitlines()]
    assert [r["case_id"] for r in rows] == [f"targets-{j:02d}" for j in range(N)]
    assert all(r["success"] for r in rows), rows


def test_keys_jog_record_refuse_and_undo_through_the_cli(tmp_path: Path) -> None:
    out = tmp_path / "jogged.csv"
    # Marker 6 is hidden for the first 20 frames: the first record is refused. Six +y steps of
    # the left gripper (36 frames) later it is seen again and the shape is recorded; a second
    # shape is recorded and undone; a bad key moves nothing.
    keys = ["r", "1wwwwww", "r", "2ss", "r", "u", "1kk", "q"]
    args = [
        "rig",
        "record-targets",
        "--rig",
        "sim-twin",
        "--occlude",
        "6",
        "--occlude-until",
        "20",
        "--out",
        str(out),
    ]
    result = runner.invoke(app, args, input="\n".join(keys) + "\n")
    assert result.exit_code == 0, result.output
    assert "not recorded: only 12 of 13 markers measured (not seen: 6)" in result.output
    assert "unknown key 'k' in '1kk'; nothing moved" in result.output
    assert "recorded 1 target (1 undone)" in result.output
    kept = _csv_targets(out)
    assert kept.shape == (1, N_KEYPOINTS, 2)
    side = json.loads(out.with_suffix(".json").read_text())
    assert [t["episode_id"] for t in side["targets"]] == ["ep-000000"]
    assert [t["episode_id"] for t in side["undone"]] == ["ep-000001"]
    # The left gripper went 30 mm in +y (the shield's inward push at the straight start adds x).
    start = straight_pose(sim_twin_config().dlo_length)
    left = np.array(side["targets"][0]["grippers"]["left"])
    assert left[1] - start[0, 1] == pytest.approx(0.030, abs=1e-3)
    ds = Dataset.open(out.with_suffix(""))
    assert ds.episode_ids() == ["ep-000000", "ep-000001"]  # the undone episode is kept
    assert len(EvalSuite.load(out.with_suffix(""))) == 1
    assert invoke("dataset", "check", str(out.with_suffix(""))).exit_code == 0


def test_existing_outputs_are_kept_without_force_and_replaced_with_it(tmp_path: Path) -> None:
    out = tmp_path / "t.csv"
    out.write_text("mine\n")
    result = invoke("rig", "record-targets", "--script-walk", "1", "--out", str(out))
    one_line_error(result, "exists; choose another --out or pass --force", alone=True)
    assert out.read_text() == "mine\n" and sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]
    result = invoke("rig", "record-targets", "--script-walk", "1", "--force", "--out", str(out), "-q")
    assert result.exit_code == 0, result.output
    assert _csv_targets(out).shape == (1, N_KEYPOINTS, 2)
    # Its own dataset is replaced with --force, refused without.
    for suffix in (".json", ".png", ".csv"):
        out.with_suffix(suffix).unlink()
    result = invoke("rig", "record-targets", "--script-walk", "1", "--out", str(out))
    one_line_error(result, "already holds recorded targets", alone=True)
    result = invoke("rig", "record-targets", "--script-walk", "2", "--force", "--out", str(out), "-q")
    assert result.exit_code == 0, result.output
    assert len(Dataset.open(out.with_suffix(""))) == 2


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--script-walk", "0"], "--script-walk 0 is out of range [1, 1000]"),
        (["--script-walk", "-2"], "--script-walk -2 is out of range [1, 1000]"),
        (["--rig", str(EXAMPLE), "--script-walk", "2"], "replaces the user on the twin only"),
        (["--rig", str(EXAMPLE), "--occlude", "3"], "--occlude 3 is a twin fault"),
        (["--rig", "missing.toml"], "no such rig file"),
        (["--jog-step", "0.05"], "--jog-step 0.05 is out of range"),
        (["--walk-every", "0", "--script-walk", "1"], "--walk-every 0 is out of range"),
    ],
)
def test_bad_input_is_refused_in_one_line_before_anything_is_written(
    tmp_path: Path, args: list[str], needle: str
) -> None:
    result = invoke("rig", "record-targets", *args, "--out", str(tmp_path / "t.csv"))
    one_line_error(result, needle, alone=True)
    assert list(tmp_path.iterdir()) == []


def test_a_twin_rig_file_takes_a_scripted_walk(tmp_path: Path) -> None:
    out = tmp_path / "t.csv"
    twin = REPO / "datasets" / "rigs" / "twin.toml"
    result = invoke(
        "rig", "record-targets", "--rig", str(twin), "--script-walk", "1", "--out", str(out), "-q"
    )
    assert result.exit_code == 0, result.output
    assert _csv_targets(out).shape == (1, N_KEYPOINTS, 2)


def test_bad_output_paths_are_refused(tmp_path: Path) -> None:
    result = invoke("rig", "record-targets", "--script-walk", "1", "--out", str(tmp_path / "t.txt"))
    one_line_error(result, "must be a .csv file", alone=True)
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "notes.md").write_text("mine")
    result = invoke("rig", "record-targets", "--script-walk", "1", "--out", str(tmp_path / "t.csv"))
    one_line_error(result, "not the output of dlotk rig", alone=True)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["notes.md", "t"]


def test_a_lost_or_unholdable_frame_is_not_a_target() -> None:
    env = sim_twin_config().env()
    X = straight_shape(env.material.length)
    n = N_KEYPOINTS

    def obs(X: np.ndarray, lost: bool = False, seen: int = n) -> Any:
        visible = np.arange(n) < seen
        tracking = Tracking(X, visible, np.zeros(n, int), np.zeros((n, 2)), np.zeros(n, bool), lost,
                            "marker 4 unseen for 5 frames" if lost else "", 0.0, 0.0, 0, seen)  # fmt: skip
        return SimpleNamespace(tracking=tracking)

    session: Any = SimpleNamespace(env=env)  # why_not reads only the env's boxes and stretch limit
    why = TargetSession.why_not
    assert why(session, obs(X)) == ""
    assert why(session, obs(X, lost=True)) == "tracking lost (marker 4 unseen for 5 frames)"
    assert why(session, obs(X, seen=11)) == "only 11 of 13 markers measured (not seen: 11, 12)"
    far = X + np.array([0.0, 0.25])  # both ends beyond the boxes' y = 0.2
    assert "the shape cannot be reached: its left end" in why(session, obs(far))


def test_every_setting_is_an_option_of_the_command() -> None:
    opts = command_options("rig", "record-targets")
    flags = flags_of(RecordTargetsConfig)
    assert {"--out", "--quiet"} <= opts and len(flags) >= 10
    assert {f.name for f in flags.values()} <= opts


def test_parse_keys() -> None:
    assert parse_keys("").kind == parse_keys(" R ").kind == "record"
    assert [parse_keys(k).kind for k in "ufqh?"] == ["undo", "free", "quit", "help", "help"]
    cmd = parse_keys("1dd 2w3z", (1,))
    assert cmd.kind == "jog" and cmd.select == (0, 1)
    assert cmd.moves == (((0,), 0, 1.0), ((0,), 0, 1.0), ((1,), 1, 1.0), ((0, 1), 2, 1.0))
    assert parse_keys("2").moves == () and parse_keys("2").select == (1,)
    assert parse_keys("sax", (1,)).moves == (((1,), 1, -1.0), ((1,), 0, -1.0), ((1,), 2, -1.0))
    with pytest.raises(ValueError, match="unknown key 'r' in 'dr'"):
        parse_keys("dr")  # r records only alone: a typo must not move an arm
    with pytest.raises(ValueError, match="at most"):
        parse_keys("d" * (MAX_KEYS + 1))


# -- the hardware path: UR arms over faked RTDE -----------------------------------------------


MOTION = {"control.servoL", "control.speedL", "control.teachMode"}


def _hardware(tmp_path: Path) -> tuple[RecordTargetsConfig, tuple[Rig, None, Any], list[FakeRobot]]:
    """The example rig's UR arms on faked RTDE, holding the twin's straight DLO, seen by its camera."""
    rig_cfg = load_rig_config(EXAMPLE)
    env = rig_cfg.env()
    world = TwinWorld(env, rig_cfg.loop.frame_period)
    camera = SimCamera(world.model, world.render_data, SimCameraConfig(), name="overhead")
    calibration = camera.calibration()
    start = straight_pose(rig_cfg.dlo_length)
    robots, arms = [], []
    for i, (name, spec) in enumerate(zip(("left", "right"), rig_cfg.arms, strict=True)):
        assert spec.ur is not None
        cfg = replace(spec.ur, base_pose=(0.0, 0.0, 0.0))
        robot = FakeRobot(table_to_tcp_pose(start[i], np.zeros(3), cfg.tool_z, np.array(cfg.tool_tilt)))
        robots.append(robot)
        arms.append(
            URArm(
                name,
                cfg,
                spec.limits,
                rig_cfg.loop.frame_period,
                control_factory=partial(FakeControl, robot),
                receive_factory=partial(FakeReceive, robot),
            )
        )
    tracker = MarkerTracker(rig_cfg.tracker, calibration, rig_cfg.dlo_length)
    rig = Rig((arms[0], arms[1]), camera, tracker, env)
    config = RecordTargetsConfig(out=tmp_path / "t.csv", rig=str(EXAMPLE))
    return config, (rig, None, calibration), robots


@pytest.mark.parametrize("keys", [["1d", "no"], ["f", "n"], ["3ww", ""]])
def test_on_hardware_anything_but_yes_stops_before_any_motion_or_teach_mode(
    tmp_path: Path, keys: list[str]
) -> None:
    config, devices, robots = _hardware(tmp_path)
    prompter = ScriptedPrompter(keys)
    with pytest.raises(PromptError, match=r"not confirmed.*nothing moved"):
        record_targets(config, prompter, echo=lambda m: None, devices=devices)
    assert "Type yes" in prompter.asked[1]
    for robot in robots:
        assert not MOTION & set(robot.names()), robot.names()
        assert "control.disconnect" in robot.names()  # and the session closed the arms
    assert list(tmp_path.iterdir()) == []


def test_on_hardware_yes_lets_the_jog_and_free_drive_through(tmp_path: Path) -> None:
    # The other side of the test above: confirmed, the same keys do reach the robots.
    config, devices, robots = _hardware(tmp_path)
    prompter = ScriptedPrompter(["1d", "yes", "1d", "f", "yes", "q"])
    with pytest.raises(DlotkError, match="no target was recorded; nothing was written"):
        record_targets(config, prompter, echo=lambda m: None, devices=devices)
    assert sum("Type yes" in m for m in prompter.asked) == 2  # jogging once a session, free-drive each time
    left, right = (robot.names() for robot in robots)
    assert left.count("control.servoL") == 2 * 6  # two steps of six frames
    assert robots[0].tcp[0] - straight_pose(0.5)[0, 0] > 0.005  # the left tool went +x (base at the origin)
    for names in (left, right):
        assert names.index("control.teachMode") < names.index("control.endTeachMode")
