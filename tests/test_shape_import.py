"""Target shapes from other tools: reading, arc-length resampling, placement, reachability (issue 22)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dlotk.errors import GoalError
from dlotk.eval.shape_import import (
    ShapeTransform,
    arc_length,
    file_sha256,
    import_shapes,
    read_polylines,
    resample,
)
from dlotk.sim.shapes import straight_shape

L = 0.5  # the default DLO's length


def test_a_straight_line_sampled_unevenly_resamples_to_equal_spacing() -> None:
    t = np.array([0.0, 0.01, 0.02, 0.3, 0.31, 0.5])  # crowded at both ends, one long gap
    P = np.stack([t - 0.25, np.zeros_like(t)], 1)
    np.testing.assert_allclose(resample(P), straight_shape(L), atol=1e-12)


def test_an_l_shaped_polyline_resamples_at_known_arc_lengths() -> None:
    P = np.array([[0.0, 0.0], [0.3, 0.0], [0.3, 0.2]])  # 0.3 along x, then 0.2 along y
    X = resample(P)
    s = np.linspace(0, 0.5, 13)
    want = np.where(s[:, None] <= 0.3, np.stack([s, 0 * s], 1), np.stack([0 * s + 0.3, s - 0.3], 1))
    np.testing.assert_allclose(X, want, atol=1e-12)
    # Repeated samples (zero-length segments) change nothing.
    np.testing.assert_allclose(resample(np.repeat(P, 3, axis=0)), want, atol=1e-12)
    with pytest.raises(GoalError, match="zero length"):
        resample(np.zeros((4, 2)))


def test_a_finely_sampled_circle_arc_resamples_to_equal_angles_on_the_circle() -> None:
    R, span = 0.2, 2.5  # radius (m) and angle (rad): arc length 0.5
    phi = np.sort(np.random.default_rng(0).uniform(0, span, 400))
    phi[0], phi[-1] = 0.0, span
    P = R * np.stack([np.cos(phi), np.sin(phi)], 1)
    X = resample(P)
    np.testing.assert_allclose(
        np.linalg.norm(X, axis=1), R, atol=3e-5
    )  # on the circle (its chords sag < 3e-5)
    np.testing.assert_allclose(np.arctan2(X[:, 1], X[:, 0]), np.linspace(0, span, 13), atol=1e-3)
    assert arc_length(P) == pytest.approx(R * span, rel=1e-4)


def test_placement_turns_centres_and_scales() -> None:
    # A 0.25 m straight line at 45 degrees, far from the table's centre, in millimetres.
    t = np.linspace(0, 250, 7)
    P = np.stack([1000 + t / np.sqrt(2), 2000 + t / np.sqrt(2)], 1)
    X, notes = ShapeTransform(units="mm", align="ends-on-x", scale_to_length=True).apply(P, L)
    np.testing.assert_allclose(X, straight_shape(L), atol=1e-12)
    assert notes == []
    X, _ = ShapeTransform(units="mm", align="ends-on-x", center=(0.01, -0.02)).apply(P, L)
    np.testing.assert_allclose(X, straight_shape(0.25, center=(0.01, -0.02)), atol=1e-12)
    X, notes = ShapeTransform(units="mm", center=(0.0, 0.0)).apply(P, L)  # moved, not turned
    d = X[-1] - X[0]
    assert d[0] == pytest.approx(d[1]) and np.allclose(0.5 * (X[0] + X[-1]), 0.0)
    assert notes and "250 mm" in notes[0]  # shorter than the DLO and not scaled: said so
    with pytest.raises(ValueError, match="align='sideways'"):
        ShapeTransform(align="sideways")
    with pytest.raises(ValueError, match="units='inch'"):
        ShapeTransform(units="inch")


def test_a_3d_shape_uses_its_planar_part_and_says_when_z_varies(tmp_path: Path) -> None:
    x = np.linspace(-0.25, 0.25, 30)
    flat = np.stack([x, 0.02 * np.sin(3 * x), np.full(30, 0.7)], 1)  # on a plane 0.7 m up
    bumpy = flat + np.stack([0 * x, 0 * x, 0.01 * np.sin(10 * x)], 1)
    np.save(tmp_path / "s.npy", np.stack([flat, bumpy]))
    got = import_shapes(tmp_path / "s.npy", transform=ShapeTransform(scale_to_length=True))
    assert got.indices == [0, 1] and not got.skipped
    np.testing.assert_allclose(got.targets[0], got.targets[1], atol=1e-12)  # z plays no part
    assert [i for i, _ in got.notes] == [1] and "z varies by" in got.notes[0][1]


def test_unreachable_shapes_are_skipped_with_their_reason_or_refuse_the_file(tmp_path: Path) -> None:
    x = np.linspace(-250, 250, 30)  # mm
    ok = np.stack([x, 40 * np.sin(np.pi * (x + 250) / 500)], 1)
    too_long = np.stack([1.6 * x, 0 * x], 1)
    off_table = ok + np.array([0.0, 900.0])
    f = tmp_path / "mocap.csv"
    f.write_text(
        "# 3 shapes, 30 points each, mm\n"
        + "\n".join(",".join(f"{v:.3f}" for v in s.ravel()) for s in (ok, too_long, off_table))
    )
    got = import_shapes(f, transform=ShapeTransform(units="mm"))
    assert got.indices == [0] and got.total == 3 and got.targets.shape == (1, 13, 2)
    reasons = dict(got.skipped)
    assert set(reasons) == {1, 2}
    assert "cannot be reached" in reasons[1] and "mm apart" in reasons[1]  # longer than the DLO
    assert "workspace box" in reasons[2]
    rec = got.record()
    assert rec["sha256"] == file_sha256(f) and rec["kept"] == 1 and len(rec["skipped"]) == 2
    assert rec["transform"]["units"] == "mm"
    with pytest.raises(GoalError, match=r"shape 1 of mocap\.csv cannot be reached"):
        import_shapes(f, transform=ShapeTransform(units="mm"), strict=True)
    f.write_text(",".join(f"{v:.3f}" for v in too_long.ravel()))
    with pytest.raises(GoalError, match=r"no shape of .* can be held"):
        import_shapes(f, transform=ShapeTransform(units="mm"))


def test_a_long_table_with_a_header_groups_points_by_shape(tmp_path: Path) -> None:
    x = np.linspace(-0.25, 0.25, 10)
    rows = ["frame,shape,x,y,z"]
    for k, name in enumerate(("a", "b")):
        rows += [f"{j},{name},{xi:.6f},{0.01 * k:.6f},0" for j, xi in enumerate(x)]
    f = tmp_path / "tracked.csv"
    f.write_text("\n".join(rows))
    shapes = read_polylines(f)
    assert [s.shape for s in shapes] == [(10, 3), (10, 3)]
    # A spreadsheet's export: a byte-order mark, capitals, semicolons and CRLF line ends.
    swapped = [",".join([c[1], c[0], *c[2:]]) for c in (r.split(",") for r in rows)]  # SHAPE first
    f.write_bytes(b"\xef\xbb\xbf" + "\r\n".join(r.upper().replace(",", ";") for r in swapped).encode())
    assert [s.shape for s in read_polylines(f)] == [(10, 3), (10, 3)]
    got = import_shapes(f)
    np.testing.assert_allclose(got.targets[1] - got.targets[0], np.tile([0.0, 0.01], (13, 1)), atol=1e-9)


def test_bad_files_get_one_line_reasons(tmp_path: Path) -> None:
    f = tmp_path / "odd.txt"
    f.write_text("0 0 0.1 0 0.2\n")
    with pytest.raises(GoalError, match="5 numbers, not a multiple of 2"):
        read_polylines(f)
    f.write_text("0 0 0 0.1 0 0 0.2 0 0\n")
    assert read_polylines(f, dims=3)[0].shape == (3, 3)
    f.write_text("0 0 x 0\n")
    with pytest.raises(GoalError, match="not a number"):
        read_polylines(f)
    with pytest.raises(GoalError, match="does not exist"):
        read_polylines(tmp_path / "nope.csv")
    (tmp_path / "s.json").write_text("[]")
    with pytest.raises(GoalError, match=r"unknown format '\.json'"):
        read_polylines(tmp_path / "s.json")
    np.save(tmp_path / "one.npy", np.zeros((1, 2)))
    with pytest.raises(GoalError, match=r"shape \(1, 1, 2\)"):
        read_polylines(tmp_path / "one.npy")
    np.save(tmp_path / "nan.npy", np.full((5, 2), np.nan))
    with pytest.raises(GoalError, match="NaN"):
        import_shapes(tmp_path / "nan.npy")


def test_dataset_suite_from_shapes_imports_lists_skips_and_writes_a_card(tmp_path: Path) -> None:
    import json

    from helpers import invoke, one_line_error

    from dlotk.eval.suites import EvalSuite

    # A "motion capture" export: a long table in mm, 3D, 40 points a shape, off the table's frame.
    rows = ["frame,shape,x,y,z"]
    s = np.linspace(0, 1, 40)
    for k, (bulge, length) in enumerate(((60.0, 480.0), (-45.0, 500.0), (30.0, 900.0))):
        x, y = 2000 + length * s, 1000 + bulge * np.sin(np.pi * s)
        rows += [f"7,cable{k},{a:.2f},{b:.2f},{850 + 0.5 * a / 1000:.2f}" for a, b in zip(x, y, strict=True)]
    src = tmp_path / "mocap.csv"
    src.write_text("\n".join(rows) + "\n")
    out = tmp_path / "suite"
    args = ["dataset", "suite", "--from-shapes", str(src), "--units", "mm", "--align", "ends-on-x", "-q"]
    res = invoke(*args, "--out", str(out))
    assert res.exit_code == 0, res.output
    # The 900 mm cable cannot be held by the 500 mm DLO: skipped with its reason, the rest kept.
    assert "skipped shape 2:" in res.output and "cannot be reached" in res.output
    assert "wrote 2 of 3 shapes" in res.output
    suite = EvalSuite.load(out)
    assert [c.case_id for c in suite.cases] == ["mocap-00", "mocap-01"] and suite.init == "straight"
    assert (
        suite.meta["command"]
        == "dlotk dataset suite --from-shapes mocap.csv --units mm --align ends-on-x --out suite"
    )
    rec = suite.meta["import"]
    assert rec["sha256"] == file_sha256(src) and [d["index"] for d in rec["skipped"]] == [2]
    assert rec["transform"] == {
        "units": "mm",
        "dims": 2,
        "scale_to_length": False,
        "align": "ends-on-x",
        "center": None,
        "keep_keypoints": False,
    }
    card = (out / "README.md").read_text()
    assert f'source_sha256: "{file_sha256(src)}"' in card and "| 2 |" in card
    from dlotk.logs.card import read_card

    front = read_card(out)  # the dataset cards' own reader parses it
    assert front["skipped"] == 1 and front["transform"]["units"] == "mm" and front["cases"] == 2
    # The targets are the cables' shapes, placed: ends on the x axis, centred, bulging as they did.
    g = suite.cases[0].goal
    assert abs(g[0, 1]) < 1e-9 and abs(g[-1, 1]) < 1e-9 and np.allclose(0.5 * (g[0] + g[-1]), 0)
    assert g[6, 1] == pytest.approx(0.06, abs=2e-3) and suite.cases[1].goal[6, 1] < -0.04
    # An existing suite is not written over; --strict refuses the file and writes nothing.
    one_line_error(invoke(*args, "--out", str(out)), "already holds a suite")
    strict = tmp_path / "strict"
    one_line_error(invoke(*args, "--strict", "--out", str(strict)), "shape 2 of mocap.csv cannot be reached")
    assert not strict.exists()
    # From another initial state: a case of the shipped diverse suite (and its policy's kind).
    div = tmp_path / "from-diverse"
    res = invoke(*args, "--init", "diverse:diverse-03", "--out", str(div))
    assert res.exit_code == 0, res.output
    d = EvalSuite.load(div)
    from dlotk.eval.suites import resolve_suite

    start = next(c for c in resolve_suite("diverse").cases if c.case_id == "diverse-03")
    assert d.init == "diverse" and np.array_equal(d.cases[0].init_X, start.init_X)
    assert 'init: "diverse:diverse-03"' in (div / "README.md").read_text()
    one_line_error(
        invoke(*args, "--init", "diverse:nope", "--out", str(tmp_path / "n")), "has no case 'nope'"
    )
    one_line_error(
        invoke(*args, "--init", "curled", "--out", str(tmp_path / "n")), "neither straight nor SUITE:CASE"
    )
    assert not (tmp_path / "n").exists()
    # The suite runs as any other.
    ev = invoke(
        "eval",
        "-c",
        "servo",
        "--suite",
        str(out),
        "--cases",
        "1",
        "--workers",
        "1",
        "--no-plots",
        "--no-replay",
        "-q",
        "--out",
        str(tmp_path / "ev"),
    )
    assert ev.exit_code == 0, ev.output
    (row,) = [json.loads(ln) for ln in (tmp_path / "ev" / "results.jsonl").read_text().splitlines()]
    assert row["case_id"] == "mocap-00" and row["initial_error_mm"] > 20


def test_eval_suite_file_resamples_foreign_shapes_and_skips_what_cannot_be_held(tmp_path: Path) -> None:
    import json

    from helpers import invoke, one_line_error

    from dlotk.eval.suites import resolve_suite

    # dlotk's own format (13 keypoints a line) is taken as it is: one good target, one far away.
    good = straight_shape(L) + np.array([[0.0, 0.03 * np.sin(np.pi * k / 12)] for k in range(13)])
    far = straight_shape(L) + np.array([0.0, 0.5])
    own = tmp_path / "own.csv"
    own.write_text("\n".join(",".join(f"{v:.6f}" for v in g.ravel()) for g in (far, good)) + "\n")
    s = resolve_suite(own)
    assert [c.case_id for c in s.cases] == ["own-01"] and np.array_equal(s.cases[0].goal, np.round(good, 6))
    assert s.meta["import"]["skipped"][0]["index"] == 0 and s.meta["import"]["transform"]["keep_keypoints"]
    # Another tool's 3D polyline of 25 points is resampled to the 13 keypoints.
    x = np.linspace(-0.25, 0.25, 25)
    np.save(tmp_path / "sim.npy", np.stack([x, 0.02 * np.sin(np.pi * (x + 0.25) / 0.5), 0 * x], 1))
    (case,) = resolve_suite(tmp_path / "sim.npy").cases
    assert case.goal.shape == (13, 2) and case.goal[6, 1] == pytest.approx(0.02, abs=1e-4)
    # Through the command: the skipped target is listed with its reason; --strict refuses the file.
    base = ["eval", "-c", "servo", "--suite", str(own), "--workers", "1", "--no-plots", "--no-replay", "-q"]
    res = invoke(*base, "--out", str(tmp_path / "ev"))
    assert res.exit_code == 0, res.output
    assert "warning: skipped target 0 of own.csv: cannot be reached" in res.output
    rows = [json.loads(ln) for ln in (tmp_path / "ev" / "results.jsonl").read_text().splitlines()]
    assert [r["case_id"] for r in rows] == ["own-01"]
    one_line_error(
        invoke(*base, "--strict", "--out", str(tmp_path / "ev2")), "target 0 of own.csv cannot be reached"
    )
    assert not (tmp_path / "ev2").exists()


def test_harder_tiers_generate_what_they_promise(tmp_path: Path) -> None:
    from dlotk.eval.suites import CURL_SPAN, LARGE_ERROR, SuiteConfig, generate_suite

    large = generate_suite(SuiteConfig(out=tmp_path / "large", tier="large", cases=2, seed=5))
    assert large.name == "straight-large" and [c.case_id for c in large.cases] == [
        "straight-large-00",
        "straight-large-01",
    ]
    assert all(LARGE_ERROR[0] <= c.initial_error <= LARGE_ERROR[1] for c in large.cases)
    assert "--tier large" in large.meta["command"] and large.meta["config"]["tier"] == "large"
    curled = generate_suite(SuiteConfig(out=tmp_path / "curled", tier="curled", cases=3, seed=5))
    for c in curled.cases:
        span = float(np.linalg.norm(c.goal[-1] - c.goal[0]))
        assert span < (CURL_SPAN[1] + 0.1) * L, c.case_id  # the ends close together
    with pytest.raises(ValueError, match="tier='curled' starts from the straight DLO"):
        SuiteConfig(out=tmp_path / "x", tier="curled", kind="diverse")
    with pytest.raises(ValueError, match="tier='hard'"):
        SuiteConfig(out=tmp_path / "x", tier="hard")
    # The standard tier's manifest is the shipped suites' (no tier key).
    std = generate_suite(SuiteConfig(out=tmp_path / "std", cases=1, seed=5))
    assert "tier" not in std.meta["config"] and std.cases[0].case_id == "straight-00"
