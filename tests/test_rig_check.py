"""``dlotk rig check`` and ``--tune-markers`` end to end on the twin, through the command line.

The twin's camera renders with the real tracker behind it; a twin rig file (``camera.kind =
"sim"``) sets its markers' colour and its light, so a wrong tracker setting, an occluded marker
or dropped frames are a rig file away. The viewer is a loopback rerun server saving to an
``.rrd`` (tests/test_live.py's), never a window.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from helpers import LoopbackServer, free_port, invoke, one_line_error

from dlotk.hw.check import TWIN_RMS_MM, RigCheckConfig, arm_problem, verdict, write_tuned
from dlotk.hw.config import TUNED_KEYS, load_rig_config
from dlotk.hw.session import sim_twin_config
from dlotk.hw.sim_camera import SimCameraConfig
from dlotk.viz import live as lv

# The server saving to --save writes a stream without the footer that `rr.save` adds.
pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")

REPO = Path(__file__).resolve().parents[1]
TWIN_FILE = REPO / "datasets" / "rigs" / "twin.toml"

GREEN_DIM = {
    "marker_rgba": "[0.1, 0.75, 0.2, 1.0]",
    "light_diffuse": "[0.35, 0.3, 0.22]",
    "headlight_diffuse": "[0.2, 0.2, 0.25]",
}
"""Green markers under a dim, warm lamp: nothing like the default red thresholds expect."""

TUNED_RMS_MM = 0.5
"""The tuned tracker's RMS against the twin's true markers (0.14 mm measured; the default
red markers with the default settings track to the same 0.14 mm)."""


def twin_file(tmp_path: Path, name: str = "twin.toml", **camera: str) -> Path:
    """A copy of the shipped twin rig file with ``[camera]`` keys set (commented ones uncommented)."""
    text = TWIN_FILE.read_text()
    for key, value in camera.items():
        pattern = re.compile(rf"^#? ?{key} = .*$", re.MULTILINE)
        if pattern.search(text):
            text = pattern.sub(f"{key} = {value}", text, count=1)
        else:
            text = text.replace('kind = "sim"\n', f'kind = "sim"\n{key} = {value}\n', 1)
    path = tmp_path / name
    path.write_text(text)
    return path


def check(*args: str) -> Any:
    return invoke("rig", "check", *args, "-q")


def verdict_line(result: Any) -> str:
    return [ln for ln in result.output.splitlines() if ln.startswith(("ready:", "not ready:"))][-1]


def report(out: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((out / "check.json").read_text())
    return data


# -- the twin: ready, streamed ---------------------------------------------------------------------


def test_check_on_the_twin_is_ready_and_streams_every_annotated_frame(
    server: LoopbackServer,
    tmp_path: Path,
) -> None:
    frames = 12
    out = tmp_path / "check"
    result = check("--rig", "sim-twin", "--frames", str(frames), "--live-url", server.url, "--out", str(out))
    assert result.exit_code == 0, result.output
    assert verdict_line(result).startswith("ready: at least 13/13 markers"), result.output
    assert (
        "camera: twin (MuJoCo render)" in result.output and "arm left: twin left, mode twin" in result.output
    )
    counts = server.stop()["temporal"]
    # Every frame reached the viewer, annotated (one JPEG each) with its counts and timings.
    assert counts["check/camera"] == frames
    assert counts["check/markers/found"] == counts["check/markers/blobs"] == frames
    assert counts["check/latency_ms/capture"] == counts["check/latency_ms/track"] == frames
    assert counts["check/verdict"] == 1
    rep = report(out)
    assert rep["ready"] and rep["verdict"] == verdict_line(result)
    assert rep["markers"]["found_per_frame"] == {"min": 13, "median": 13, "max": 13}
    assert rep["markers"]["all_found_fraction"] == 1.0
    assert rep["frames"]["read"] == frames and rep["frames"]["dropped"] == 0
    assert rep["frames"]["tracking_lost"] == 0 and not rep["frames"]["watchdog_stops"]
    # The twin's markers are 32-38 px blobs (6 mm radius seen from 1 m at 640x480).
    assert 25 <= rep["markers"]["blob_area_px"]["min"] <= rep["markers"]["blob_area_px"]["max"] <= 45
    assert rep["tracking_rms_mm"] < TWIN_RMS_MM
    assert rep["latency"]["frames"] == frames and rep["latency"]["track_p99_ms"] > 0
    assert {p.name for p in out.iterdir()} == {"check.json", "check.md", "check.png", "frames.png"}
    assert "## Latency budget" in (out / "check.md").read_text()


def test_the_shipped_twin_file_is_the_twin() -> None:
    cfg, ref = load_rig_config(TWIN_FILE), sim_twin_config()
    assert cfg.is_twin and cfg.calibration is None
    for name in ("arms", "camera", "tracker", "loop", "dlo_length", "stretch_limit", "camera_kind"):
        assert getattr(cfg, name) == getattr(ref, name), name


def test_run_takes_a_twin_rig_file(tmp_path: Path) -> None:
    rig = twin_file(tmp_path, noise_std="2.0")
    out = tmp_path / "run"
    result = invoke(
        "run", "--rig", str(rig), "--target", "straight", "--cases", "1", "--max-steps", "3",
        "--no-plots", "--no-replay", "--out", str(out), "-q",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    run = json.loads((out / "run.json").read_text())
    assert run["rig"]["camera_kind"] == "sim" and run["rig"]["camera"]["noise_std"] == 2.0
    assert run["summary"]["tracking_rms_mm"] < TWIN_RMS_MM


# -- the twin: not ready, and why ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("camera", "needle"),
    [
        (
            GREEN_DIM,
            "all 13 markers found in 0 % of frames (median 0/13, fewest 0/13); run with --tune-markers",
        ),
        ({"occlude": "[6]"}, "all 13 markers found in 0 % of frames (median 12/13, fewest 12/13)"),
        ({"drop_prob": "0.4", "seed": "3"}, "camera frames dropped"),
    ],
    ids=["green-markers", "occluded-marker", "dropped-frames"],
)
def test_a_faulty_twin_is_not_ready_with_the_reason(
    tmp_path: Path, camera: dict[str, str], needle: str
) -> None:
    rig = twin_file(tmp_path, **camera)
    out = tmp_path / "check"
    result = check("--rig", str(rig), "--frames", "20", "--no-view", "--out", str(out))
    assert result.exit_code == 1, result.output
    line = verdict_line(result)
    assert line.startswith("not ready: ") and needle in line, result.output
    assert not report(out)["ready"] and (out / "check.png").is_file()


def test_verdict_on_hardware_judges_the_arms_and_the_camera_rate(tmp_path: Path) -> None:
    out = tmp_path / "check"
    assert check("--rig", "sim-twin", "--frames", "3", "--no-view", "--out", str(out)).exit_code == 0
    good = report(out)
    # The same report as a hardware rig's: the camera's measured rate now counts.
    hw = {**good, "twin": False, "camera": {**good["camera"], "fps": 30, "measured_fps": 14.2}}
    assert verdict(hw) == (False, "not ready: the camera delivers 14.2 fps, not the configured 30")
    stopped = {
        **hw,
        "arms": {**hw["arms"], "right": {**hw["arms"]["right"], "mode": "RUNNING, PROTECTIVE STOP"}},
    }
    ok, line = verdict(stopped)
    assert not ok and line == "not ready: the right arm: safety mode protective stop; clear it on the pendant"
    outside = {**good, "workspace": {**good["workspace"], "outside": ["left"]}}
    assert "left gripper" in verdict(outside)[1] and "outside its workspace box" in verdict(outside)[1]


def test_arm_problems() -> None:
    assert arm_problem({"mode": "RUNNING, NORMAL", "teach_mode": False, "program_running": True}) == ""
    assert arm_problem({"mode": "twin", "teach_mode": False}) == ""
    assert "power it on" in arm_problem({"mode": "POWER OFF, NORMAL"})
    assert "teach" in arm_problem({"mode": "RUNNING, NORMAL", "teach_mode": True})
    assert "control script" in arm_problem({"mode": "RUNNING, NORMAL", "program_running": False})
    assert "cannot read" in arm_problem({"error": "timed out"})


# -- tune-markers ----------------------------------------------------------------------------------


def test_tune_markers_recovers_green_markers_under_a_dim_light(tmp_path: Path) -> None:
    rig = twin_file(tmp_path, **GREEN_DIM)
    out = tmp_path / "check"
    result = check("--rig", str(rig), "--tune-markers", "--frames", "10", "--no-view", "--out", str(out))
    assert result.exit_code == 0, result.output
    tuned = tmp_path / "twin.tuned.toml"
    assert f"wrote {tuned}" in result.output
    assert "with the old settings: 0 0 0 0 0 (fewest 0/13); with the new: 13 13 13 13 13 (fewest 13/13)" in (
        result.output
    )
    rep = report(out)
    assert rep["tune"]["found_before"] == [0] * 5 and rep["tune"]["found_after"] == [13] * 5
    assert rep["ready"] and rep["markers"]["found_per_frame"]["min"] == 13
    assert rep["tracking_rms_mm"] < TUNED_RMS_MM
    assert (out / "tune.png").is_file()
    # The tuned file loads, holds a green range (OpenCV hue 60 = 120 degrees), and is ready alone.
    cfg = load_rig_config(tuned)
    ((lo, hi),) = cfg.tracker.hsv_ranges
    assert 50 <= lo[0] <= 64 <= hi[0] <= 75
    assert cfg.camera == load_rig_config(rig).camera and cfg.arms == load_rig_config(rig).arms
    again = tmp_path / "again"
    result = check("--rig", str(tuned), "--frames", "10", "--no-view", "--out", str(again))
    assert result.exit_code == 0 and verdict_line(result).startswith("ready: at least 13/13"), result.output
    assert report(again)["tracking_rms_mm"] < TUNED_RMS_MM
    # The original file is untouched, and a second tune does not overwrite the copy unasked.
    assert rig.read_text() == twin_file(tmp_path, "same.toml", **GREEN_DIM).read_text()
    refused = check("--rig", str(rig), "--tune-markers", "--frames", "2", "--no-view")
    one_line_error(refused, "exists; pass --force")


def test_tune_write_rewrites_only_the_tracker_keys(tmp_path: Path) -> None:
    rig = twin_file(tmp_path, marker_rgba="[0.9, 0.1, 0.8, 1.0]", light_diffuse="[0.3, 0.3, 0.45]")
    before = rig.read_text()
    result = check("--rig", str(rig), "--tune-markers", "--write", "--frames", "4", "--no-view")
    assert result.exit_code == 0, result.output
    after = rig.read_text()
    old, new = before.splitlines(), after.splitlines()
    assert len(old) == len(new)
    changed = [(a, b) for a, b in zip(old, new, strict=True) if a != b]
    assert changed and all(a.split(" = ")[0] in TUNED_KEYS for a, _ in changed), changed
    # Comments after a value keep their column; every other line is the same.
    assert all(("#" in a) == ("#" in b) for a, b in changed)
    assert [ln for ln in new if ln.lstrip().startswith("#")] == [
        ln for ln in old if ln.lstrip().startswith("#")
    ]
    assert not (tmp_path / "twin.tuned.toml").exists()
    assert load_rig_config(rig).tracker.hsv_ranges != sim_twin_config().tracker.hsv_ranges


def test_a_tuned_copy_of_a_hardware_rig_file_keeps_its_calibration(tmp_path: Path) -> None:
    # No devices: the file writing alone, on the example rig (a copy in another folder).
    example = REPO / "datasets" / "rigs" / "example.toml"
    dest = tmp_path / "copies" / "lab.toml"
    cfg = RigCheckConfig(rig=str(example), tune_markers=True, tuned_out=dest, view=False)
    rig_cfg = load_rig_config(example)
    tracker = replace(rig_cfg.tracker, hsv_ranges=(((100, 80, 50), (120, 255, 255)),), min_fill=0.5)
    what = write_tuned(cfg, rig_cfg, tracker, dest)
    assert "hsv_ranges" in what and "calibration = '../../" in what
    tuned = load_rig_config(dest)
    assert tuned.tracker == tracker and tuned.calibration == rig_cfg.calibration
    assert tuned.arms == rig_cfg.arms and tuned.camera == rig_cfg.camera and tuned.loop == rig_cfg.loop
    changed = [
        a
        for a, b in zip(example.read_text().splitlines(), dest.read_text().splitlines(), strict=True)
        if a != b
    ]
    assert [ln.split(" = ")[0] for ln in changed] == ["calibration", "hsv_ranges", "min_fill"]
    assert RigCheckConfig(rig=str(example), tune_markers=True, view=False).tuned_path() == example.with_name(
        "example.tuned.toml"
    )


def test_tune_on_sim_twin_writes_a_twin_rig_file(tmp_path: Path) -> None:
    tuned = tmp_path / "tuned.toml"
    result = check(
        "--rig", "sim-twin", "--tune-markers", "--tuned-out", str(tuned), "--frames", "4", "--no-view"
    )
    assert result.exit_code == 0, result.output
    cfg = load_rig_config(tuned)
    assert cfg.is_twin and cfg.name == "sim-twin-tuned"
    assert cfg.arms == sim_twin_config().arms and cfg.camera == SimCameraConfig()
    # Red wraps round hue 0: two ranges.
    assert len(cfg.tracker.hsv_ranges) == 2
    first = tuned.read_text()
    one_line_error(
        check("--rig", "sim-twin", "--tune-markers", "--tuned-out", str(tuned), "--no-view"), "pass --force"
    )
    assert tuned.read_text() == first
    forced = check(
        "--rig",
        "sim-twin",
        "--tune-markers",
        "--tuned-out",
        str(tuned),
        "--force",
        "--frames",
        "2",
        "--no-view",
    )
    assert forced.exit_code == 0, forced.output


# -- bad input -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--rig", "nowhere.toml"], "nowhere.toml: no such rig file"),
        (["--rig", "sim-twin", "--frames", "0"], "--frames 0 is out of range [1, 1000000]"),
        (["--rig", "sim-twin", "--tune-frames", "0"], "--tune-frames 0 is out of range [1, 100]"),
        (["--rig", "sim-twin", "--seconds", "nan"], "--seconds nan is out of range"),
        (["--rig", "sim-twin", "--write"], "only applies with --tune-markers"),
        (["--rig", "sim-twin", "--tune-markers"], "give its path as --tuned-out"),
        (["--rig", "sim-twin", "--tune-markers", "--write"], "--write needs a rig file"),
        (["--rig", "sim-twin", "--live-url", "http://example.com"], "is not a rerun viewer's URL"),
        (["--rig", "sim-twin", "--no-view", "--live-url", "rerun+http://127.0.0.1:9/proxy"], "contradict"),
    ],
)
def test_bad_input_is_one_line(args: list[str], needle: str) -> None:
    one_line_error(check(*args), needle, alone=True)


def test_no_display_for_the_viewer_is_one_line_before_anything(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(lv, "DEFAULT_PORT", free_port())  # nothing listens there to be reused
    out = tmp_path / "check"
    result = check("--rig", "sim-twin", "--frames", "2", "--out", str(out))
    one_line_error(result, "needs a display", alone=True)
    assert "--no-view" in result.output and not out.exists()


def test_no_markers_in_view_is_refused_and_writes_nothing(tmp_path: Path) -> None:
    # Markers the table's grey: no colour to fit.
    rig = twin_file(tmp_path, marker_rgba="[0.85, 0.85, 0.85, 1.0]")
    out = tmp_path / "check"
    result = check("--rig", str(rig), "--tune-markers", "--frames", "3", "--no-view", "--out", str(out))
    one_line_error(result, "no colour range finds exactly 13 compact blobs")
    assert "check that all 13 markers are in view" in result.output
    assert not (tmp_path / "twin.tuned.toml").exists() and not out.exists()


def test_an_earlier_report_is_kept_unless_forced(tmp_path: Path) -> None:
    out = tmp_path / "check"
    assert check("--rig", "sim-twin", "--frames", "2", "--no-view", "--out", str(out)).exit_code == 0
    first = (out / "check.json").read_text()
    one_line_error(check("--rig", "sim-twin", "--frames", "2", "--no-view", "--out", str(out)), "--force")
    assert (out / "check.json").read_text() == first
    assert (
        check("--rig", "sim-twin", "--frames", "3", "--no-view", "--out", str(out), "--force").exit_code == 0
    )
    assert report(out)["frames"]["read"] == 3
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    one_line_error(check("--rig", "sim-twin", "--no-view", "--out", str(other)), "not the output of")


def test_a_bad_twin_file_names_the_field(tmp_path: Path) -> None:
    cases = {
        "marker_rgba": (
            "[1.5, 0, 0, 1]",
            "camera: sim camera marker_rgba=(1.5, 0.0, 0.0, 1.0) must be 4 numbers in [0, 1]",
        ),
        "light_diffuse": ("[0.5, 0.5]", "camera.light_diffuse: expected 3 values, got 2"),
        "colour": ("1", "camera: unknown key 'colour'"),
    }
    for key, (value, needle) in cases.items():
        rig = twin_file(tmp_path, f"{key}.toml", **{key: value})
        one_line_error(check("--rig", str(rig), "--no-view"), needle, alone=True)
    mixed = tmp_path / "mixed.toml"
    mixed.write_text(
        TWIN_FILE.read_text().replace(
            '[arms.right]\ndriver = "sim"', '[arms.right]\ndriver = "ur"\nhost = "10.0.0.2"'
        )
    )
    one_line_error(
        check("--rig", str(mixed), "--no-view"),
        "arms.right.driver: 'ur' does not go with camera.kind = 'sim'",
    )
