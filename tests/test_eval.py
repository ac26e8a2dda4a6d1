"""Evaluation: Table I's metrics, the suites, `dlotk eval` and `dlotk demo` through the CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import invoke, one_line_error

from dlotk.errors import DlotkError, GoalError
from dlotk.eval.metrics import CaseResult, summarize
from dlotk.eval.report import markdown_table, table_rows
from dlotk.eval.suites import (
    EvalSuite,
    SuiteConfig,
    bend,
    check_reachable,
    generate_suite,
    opposite_curvature,
    resolve_suite,
)
from dlotk.logs.dataset import Dataset
from dlotk.rl.sac import SAC, SACConfig, load_policy, save_policy
from dlotk.sim.config import EnvConfig
from dlotk.sim.shapes import straight_shape


def _result(errors_mm: list[float], end: str = "time_limit", name: str = "c") -> CaseResult:
    e = np.asarray(errors_mm) / 1e3
    return CaseResult(name, "x", e, ["rl"] * (len(e) - 1), end, dt=0.2, threshold=0.01)


def test_metrics_match_hand_computed_values() -> None:
    a = _result([50, 20, 9, 4, 6])  # first below 10 mm at observation 2: 0.4 s; minimum 4 mm
    b = _result([30, 12, 11], end="overstretch")  # never below: a failure, unsafe
    c = _result([8, 2, 3])  # below from the start: time 0; minimum 2 mm
    assert a.success and a.time_to_threshold == pytest.approx(0.4) and a.min_error == pytest.approx(0.004)
    assert not b.success and b.time_to_threshold is None
    s = summarize([a, b, c])
    assert (s.n, s.successes) == (3, 2)
    assert s.mean_min_error == pytest.approx((0.004 + 0.011 + 0.002) / 3)
    assert s.mean_min_error_success == pytest.approx(0.003)
    assert s.mean_time_success == pytest.approx(0.2)
    assert s.failures == {"overstretch": 1}
    row = table_rows([("straight", "x", 1.0, "toolkit", [a, b, c], 12.0)])[0]
    # Both minimum-error columns in the same precision (5.7 beside 3.00 before).
    assert row[5:9] == ["2/3", "5.67", "3.00", "0.2"]
    assert "| straight | x | 1x | toolkit |" in markdown_table([row])
    empty = summarize([])
    assert empty.n == 0 and np.isnan(empty.mean_min_error)


def test_case_plot_legend_names_thresholds_and_handover() -> None:
    import matplotlib.pyplot as plt

    from dlotk.eval.report import case_figure

    e = np.asarray([80, 40, 25, 12, 8]) / 1e3
    two = CaseResult("c", "two-stage", e, ["rl", "rl", "servo", "servo"], "success", dt=0.2, threshold=0.01)
    servo = CaseResult("c", "servo", e, ["servo"] * 4, "success", dt=0.2, threshold=0.01)
    assert two.switch_time is not None
    fig = case_figure("c", [two, servo], eps=0.03)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    plt.close(fig)
    assert labels == [
        "two-stage (success)",
        "servo takes over",
        "servo (success)",
        "success (10 mm)",
        "switch to servo (30 mm)",
    ]


def test_suite_generation_is_reproducible_and_reachable(tmp_path: Path) -> None:
    cfg = SuiteConfig(out=tmp_path / "a", kind="diverse", cases=4, seed=5, opposite_every=2)
    suite = generate_suite(cfg)
    again = generate_suite(SuiteConfig(out=tmp_path / "b", kind="diverse", cases=4, seed=5, opposite_every=2))
    for x, y in zip(suite.cases, again.cases, strict=True):
        np.testing.assert_array_equal(x.goal, y.goal)
        np.testing.assert_array_equal(x.init_X, y.init_X)
    loaded = EvalSuite.load(tmp_path / "a")
    assert [c.case_id for c in loaded.cases] == [c.case_id for c in suite.cases]
    ds = Dataset.open(tmp_path / "a")
    assert ds.check().ok and len(ds) == 4
    for case in loaded.cases:
        assert case.initial_error >= 0.04
        ep = ds.read(case.episode_id)
        # The logged episode reaches the target, and passes through the initial state.
        np.testing.assert_allclose(ep.X[-1], case.goal, atol=1e-6)
        np.testing.assert_allclose(ep.X[case.init_step], case.init_X, atol=1e-6)
        assert ("opposite_curvature" in case.tags) == opposite_curvature(case.init_X, case.goal)
    # Cases 1 and 3 were driven to the opposite bend.
    assert {"opposite_curvature"} <= set(loaded.cases[1].tags) | set(loaded.cases[3].tags)
    with pytest.raises(Exception, match="already holds a suite"):
        generate_suite(cfg)


def test_bend_sign_and_reachability_checks() -> None:
    X = straight_shape(0.5)
    up = X.copy()
    up[:, 1] = 0.05 * np.sin(np.linspace(0, np.pi, 13))
    assert bend(X) == 0.0 and bend(up) > 0.02 and bend(up * [1, -1]) < -0.02
    assert opposite_curvature(up, up * [1, -1]) and not opposite_curvature(up, up)
    cfg = EnvConfig()
    check_reachable(X, cfg)
    with pytest.raises(GoalError, match="left end"):
        check_reachable(X + np.array([-0.3, 0.0]), cfg)
    with pytest.raises(GoalError, match="NaN"):
        check_reachable(np.full((13, 2), np.nan), cfg)


def test_shipped_suites_are_complete() -> None:
    straight, diverse = resolve_suite("straight"), resolve_suite("diverse")
    assert len(straight) == len(diverse) == 50 and straight.init == "straight"
    assert all(np.allclose(c.init_X, straight_shape(0.5)) for c in straight.cases)
    n_opp = sum("opposite_curvature" in c.tags for c in diverse.cases)
    assert n_opp >= 12
    assert "--seed 20261214" in diverse.meta["command"]


def test_shipped_tiers_are_complete_and_regenerate_from_their_seeds(tmp_path: Path) -> None:
    from dlotk.eval.suites import LARGE_ERROR, S_LOBE, SHIPPED_SEEDS, STRONG_BEND, chord_lobes

    for name, kind, tier in (
        ("straight-large", "straight", "large"),
        ("straight-curled", "straight", "curled"),
        ("straight-s-shape", "straight", "s-shape"),
        ("diverse-opposite", "diverse", "opposite"),
    ):
        suite = resolve_suite(name)
        assert suite.name == name and len(suite) == 50 and suite.init == kind
        assert f"--tier {tier} --cases 50 --seed {SHIPPED_SEEDS[name]}" in suite.meta["command"]
        # The first case again from the recorded seed: the same draw, the same target.
        again = generate_suite(
            SuiteConfig(out=tmp_path / name, kind=kind, tier=tier, cases=1, seed=SHIPPED_SEEDS[name])
        )
        np.testing.assert_allclose(again.cases[0].goal, suite.cases[0].goal, atol=1e-6)  # manifest: 1 um
        np.testing.assert_allclose(again.cases[0].init_X, suite.cases[0].init_X, atol=1e-6)
        if tier == "large":
            assert all(LARGE_ERROR[0] <= c.initial_error <= LARGE_ERROR[1] for c in suite.cases)
        if tier == "s-shape":  # a lobe of at least 40 mm on each side of the chord
            assert all(min(chord_lobes(c.goal)) >= S_LOBE for c in suite.cases)
        if tier == "opposite":
            for c in suite.cases:
                a, b = bend(c.init_X), bend(c.goal)
                assert min(abs(a), abs(b)) >= STRONG_BEND and a * b < 0, c.case_id
                assert "opposite_curvature" in c.tags


def test_opposite_tier_snaps_through_in_its_logged_episode(tmp_path: Path) -> None:
    from dlotk.eval.suites import STRONG_BEND, chord_lobes

    suite = generate_suite(
        SuiteConfig(out=tmp_path / "opp", kind="diverse", tier="opposite", cases=2, seed=3)
    )
    ds = Dataset.open(tmp_path / "opp")
    assert ds.check().ok and suite.name == "diverse-opposite"
    for case in suite.cases:
        ep = ds.read(case.episode_id)
        np.testing.assert_allclose(ep.X[-1], case.goal, atol=1e-6)
        np.testing.assert_allclose(ep.X[case.init_step], case.init_X, atol=1e-6)
        # The episode passes from one strong bend to the other: its bend changes sign on the way.
        bends = np.array([bend(X) for X in ep.X[case.init_step :]])
        assert bends[0] * bends[-1] < 0 and min(abs(bends[0]), abs(bends[-1])) >= STRONG_BEND
        assert case.tags == ("opposite_curvature",)
    with pytest.raises(ValueError, match="tier='opposite' starts from a curved DLO"):
        SuiteConfig(out=tmp_path / "x", tier="opposite")
    with pytest.raises(ValueError, match="tier='s-shape' starts from the straight DLO"):
        SuiteConfig(out=tmp_path / "x", tier="s-shape", kind="diverse")
    # chord_lobes: an S has a lobe on each side, an arc on one only.
    s_shape = straight_shape(0.5)
    s_shape[:, 1] = 0.05 * np.sin(np.linspace(0, 2 * np.pi, 13))
    left, right = chord_lobes(s_shape)
    assert left == pytest.approx(right) and left > 0.045
    assert chord_lobes(s_shape * [1, 0])[0] == 0.0 and min(chord_lobes(np.abs(s_shape))) == 0.0


def test_policy_file_round_trip(tmp_path: Path) -> None:
    agent = SAC(SACConfig(hidden=(32, 32), seed=3))
    path = save_policy(agent, tmp_path / "p.pt", {"command": "dlotk train sac"})
    back, meta = load_policy(path)
    obs = np.random.default_rng(0).normal(size=(5, 58)) * 0.1
    np.testing.assert_array_equal(agent.act(obs, deterministic=True), back.act(obs, deterministic=True))
    assert meta == {"command": "dlotk train sac"}
    (tmp_path / "junk.pt").write_bytes(b"not a policy")
    # One line that says what to pass, not torch's paragraph about weights_only.
    np.save(tmp_path / "good.npy", np.zeros(3))
    for bad in ("junk.pt", "good.npy"):
        with pytest.raises(DlotkError, match=r"is not a dlotk policy; pass a \.pt file") as info:
            load_policy(tmp_path / bad)
        assert "\n" not in str(info.value) and "weights_only" not in str(info.value)


def _targets_file(tmp_path: Path) -> Path:
    suite = resolve_suite("straight")
    rows = [",".join(f"{v:.6f}" for v in c.goal.reshape(-1)) for c in suite.cases[:2]]
    path = tmp_path / "targets.csv"
    path.write_text("# two shipped targets\n" + "\n".join(rows) + "\n")
    return path


def test_eval_end_to_end_through_the_cli(tmp_path: Path) -> None:
    out = tmp_path / "ev"
    targets = _targets_file(tmp_path)
    result = invoke(
        "eval",
        "-c",
        "two-stage",
        "-c",
        "servo",
        "--suite",
        str(targets),
        "--max-steps",
        "15",
        "--workers",
        "1",
        "--out",
        str(out),
        "--quiet",
    )
    assert result.exit_code == 0, result.output
    assert (
        "| targets | two-stage | 1x | toolkit | 2 |" in result.output
        and "| targets | servo |" in result.output
    )
    assert (out / "results.md").exists() and (out / "results.csv").read_text().startswith("suite,controller")
    lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert len(lines) == 4 and {x["controller"] for x in lines} == {"two-stage", "servo"}
    ds = Dataset.open(out / "episodes")
    assert ds.check().ok and len(ds) == 4
    ep = ds.read(lines[0]["episode_id"])
    assert (
        ep.n_steps == 15
        and ep.config["controller"] == "two-stage"
        and set(ep.stage) <= {"rl", "servo", "probe"}
    )
    assert len(list((out / "curves" / "targets").glob("*.png"))) == 2
    assert (out / "replay.rrd").stat().st_size > 0
    # The same folder again is refused; nothing is overwritten.
    one_line_error(
        invoke("eval", "-c", "servo", "--suite", str(targets), "--out", str(out)), "already holds", alone=True
    )


def test_eval_runs_cases_in_two_processes(tmp_path: Path) -> None:
    out = tmp_path / "ev2"
    result = invoke(
        "eval",
        "-c",
        "servo",
        "--suite",
        "diverse",
        "--cases",
        "2",
        "--max-steps",
        "10",
        "--workers",
        "2",
        "--stiffness-scale",
        "1",
        "--stiffness-scale",
        "10",
        "--no-replay",
        "--no-plots",
        "--out",
        str(out),
        "-q",
    )
    assert result.exit_code == 0, result.output
    assert "| diverse | servo | 10x | toolkit | 2 |" in result.output
    ds = Dataset.open(out / "episodes")
    assert len(ds) == 4 and ds.check().ok
    scales = sorted(ds.read(e).config["stiffness_scale"] for e in ds.episode_ids())
    assert scales == [1.0, 1.0, 10.0, 10.0]


def _two_cases(out: Path, *flags: str) -> list[dict[str, Any]]:
    """Two-stage and servo on two straight cases, 12 steps each; the results.jsonl lines."""
    result = invoke(
        "eval",
        "-c",
        "two-stage",
        "-c",
        "servo",
        "--suite",
        "straight",
        "--cases",
        "2",
        "--max-steps",
        "12",
        "--workers",
        "1",
        "--no-replay",
        *flags,
        "--out",
        str(out),
        "-q",
    )
    assert result.exit_code == 0, result.output
    return [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]


def test_both_protocols_in_one_table(tmp_path: Path) -> None:
    out = tmp_path / "both"
    lines = _two_cases(out, "--protocol", "toolkit", "--protocol", "paper")
    table = (out / "results.md").read_text()
    for c in ("two-stage", "servo"):
        for p in ("toolkit", "paper"):
            assert f"| straight | {c} | 1x | {p} | 2 |" in table
    assert len(lines) == 8 and sorted({x["protocol"] for x in lines}) == ["paper", "toolkit"]
    ds = Dataset.open(out / "episodes")
    assert len(ds) == 8 and ds.check().ok
    assert sorted(ds.read(e).config["protocol"] for e in ds.episode_ids()) == ["paper"] * 4 + ["toolkit"] * 4
    record = json.loads((out / "eval.json").read_text())
    assert record["protocols"] == {
        "toolkit": {"shield": True, "stall_steps": 20},
        "paper": {"shield": False, "stall_steps": 0},
    }
    assert {p.parent.name for p in (out / "curves").rglob("*.png")} == {"straight-toolkit", "straight-paper"}
    # The paper's protocol is the same as --no-shield --stall-steps 0, episode for episode.
    raw = _two_cases(tmp_path / "raw", "--no-shield", "--stall-steps", "0", "--no-plots")
    assert all(x["protocol"] == "paper" for x in raw)
    paper = [x for x in lines if x["protocol"] == "paper"]
    assert [(x["controller"], x["case_id"], x["min_error_mm"]) for x in paper] == [
        (x["controller"], x["case_id"], x["min_error_mm"]) for x in raw
    ]
    one_line_error(
        invoke("eval", "-c", "servo", "--protocol", "paper", "--no-shield", "--out", str(tmp_path / "x")),
        "--protocol sets the safety layer and the stall handover itself",
    )
    one_line_error(
        invoke("eval", "-c", "servo", "--protocol", "lab", "--out", str(tmp_path / "y")),
        "is not one of toolkit, paper",
    )


def test_a_terminated_eval_stops_its_workers(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "term"
    cmd = [
        sys.executable,
        "-m",
        "dlotk.cli.main",
        "eval",
        "-c",
        "servo",
        "--suite",
        "straight",
        "--cases",
        "8",
        "--workers",
        "2",
        "--no-plots",
        "--no-replay",
        "-q",
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(
        cmd, env={**os.environ, "MUJOCO_GL": "egl"}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    episodes = out / "episodes" / "episodes"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (episodes.is_dir() and any(episodes.iterdir())):
        time.sleep(0.2)
    assert episodes.is_dir(), "no episode started"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    # The workers went with it: nothing is written after the command has exited.
    before = sorted((p.name, p.stat().st_size) for p in episodes.iterdir())
    time.sleep(3)
    assert sorted((p.name, p.stat().st_size) for p in episodes.iterdir()) == before


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["-c", "pid"], "--controller"),
        (["--stiffness-scale", "0"], "--stiffness-scale"),
        (["--suite", "/nonexistent.csv"], "/nonexistent.csv"),
        (["-c", "two-stage", "--policy", "/nonexistent.pt"], "/nonexistent.pt"),
    ],
)
def test_eval_rejects_bad_options(tmp_path: Path, args: list[str], needle: str) -> None:
    one_line_error(invoke("eval", *args, "--out", str(tmp_path / "o")), needle, alone=True)
    assert not (tmp_path / "o").exists()


def test_eval_rejects_unreachable_and_nan_targets(tmp_path: Path) -> None:
    far = straight_shape(0.5) + np.array([0.0, 0.5])  # both ends far outside the grippers' boxes
    (tmp_path / "far.csv").write_text(",".join(f"{v}" for v in far.reshape(-1)) + "\n")
    one_line_error(
        invoke("eval", "-c", "servo", "--suite", str(tmp_path / "far.csv"), "--out", str(tmp_path / "o")),
        "cannot be reached",
        alone=True,
    )
    np.save(tmp_path / "nan.npy", np.full((13, 2), np.nan))
    one_line_error(
        invoke("eval", "-c", "servo", "--suite", str(tmp_path / "nan.npy"), "--out", str(tmp_path / "o")),
        "NaN",
        alone=True,
    )
    assert not (tmp_path / "o").exists()


def test_demo_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = invoke("demo", "--out", str(out), "--cases", "1", "--workers", "1", "-q")
    assert result.exit_code == 0, result.output
    assert "| straight | two-stage |" in result.output and "| diverse-opposite | servo |" in result.output
    assert (out / "replay.rrd").exists() and len(list(out.glob("curves/*/*.png"))) == 2
    ds = Dataset.open(out / "episodes")
    assert len(ds) == 4 and ds.check().ok
    # Running it again replaces the earlier demo.
    assert invoke("demo", "--out", str(out), "--cases", "1", "--workers", "1", "-q").exit_code == 0


@pytest.mark.parametrize("command", [["eval"], ["demo"], ["dataset", "suite"], ["train", "export"]])
def test_commands_have_help_with_examples(command: list[str]) -> None:
    result = invoke(*command, "--help")
    assert result.exit_code == 0 and "Examples" in result.output
