"""Comparing runs at one step budget (``dlotk plot curves``)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dlotk.cli.main import app
from dlotk.errors import DlotkError
from dlotk.rl.compare import compare_runs, load_run_curve, method_of
from dlotk.rl.curves import write_curve_table


def _run(
    root: Path, name: str, algo: str, gen: str, seed: int, success: list[float], init: str = "straight"
) -> Path:
    """A run directory as `dlotk train` leaves it: config.json and curves.csv (evals at 1k, 3k, ...)."""
    d = root / name
    d.mkdir(parents=True)
    cfg = {"run": {"algo": algo, "goal_generator": gen, "seed": seed, "init": init}}
    (d / "config.json").write_text(json.dumps(cfg))
    rows = [
        {
            "epoch": i,
            "env_steps": 1000 + 2000 * i,
            "wall_s": 60.0 * (i + 1),
            "updates": 0,
            "success_rate": s,
            "mean_min_error_mm": 100 - 100 * s,
            "mean_final_error_mm": 0,
            "eval_s": 1,
        }
        for i, s in enumerate(success)
    ]
    write_curve_table(rows, d / "curves")
    return d


def test_method_labels() -> None:
    assert method_of({"algo": "sac", "goal_generator": "uniform"}) == "model-free SAC"
    assert method_of({"algo": "mbpo", "goal_generator": "uniform"}) == "MBPO, no curriculum"
    assert method_of({"algo": "mbpo", "goal_generator": "full"}) == "MBPO + self-curriculum"


def test_runs_that_learn_differently_are_never_seeds_of_one_method(tmp_path: Path) -> None:
    assert method_of({"algo": "mbpo", "goal_generator": "uniform", "unsafe_cost": "hold"}) == (
        "MBPO, no curriculum, unsafe cost hold"
    )
    scaled = {"algo": "mbpo", "goal_generator": "full", "unsafe_cost": "hold", "unsafe_scale": 2.0}
    assert method_of(scaled) == "MBPO + self-curriculum, unsafe cost hold x2"
    wide = {"algo": "mbpo", "goal_generator": "full", "curriculum_upper": 0.06}
    assert method_of(wide) == "MBPO + self-curriculum, band 20-60 mm"
    assert method_of({"algo": "sac", "train_shield": True, "eps_rl": 0.003}) == (
        "model-free SAC, shielded exploration, eps_RL 3 mm"
    )
    assert method_of({"algo": "sac", "unsafe_cost": "none", "train_shield": False, "eps_rl": 0.02}) == (
        "model-free SAC"
    )
    runs = []
    for name, cost, unsafe in (("none", "none", [0.9, 0.8]), ("hold", "hold", [0.9, 0.2])):
        d = _run(tmp_path, name, "mbpo", "uniform", 0, [0.0, 0.1])
        cfg = json.loads((d / "config.json").read_text())
        cfg["run"]["unsafe_cost"] = cost
        (d / "config.json").write_text(json.dumps(cfg))
        rows = list(csv.DictReader((d / "curves.csv").read_text().splitlines()))
        for row, u in zip(rows, unsafe, strict=True):
            row["eval_unsafe_rate"], row["train_unsafe_rate"] = u, u / 2
        write_curve_table([{k: float(v) for k, v in r.items()} for r in rows], d / "curves")
        runs.append(load_run_curve(d))
    comp = compare_runs(runs)
    by = {r["method"]: r for r in comp.summary}
    assert set(by) == {"MBPO, no curriculum", "MBPO, no curriculum, unsafe cost hold"}
    assert by["MBPO, no curriculum, unsafe cost hold"]["eval_unsafe"] == pytest.approx(0.2)
    assert by["MBPO, no curriculum"]["train_unsafe"] == pytest.approx(0.4)
    # Each run names the machine its wall-clock was measured on (a run without a record says so).
    assert all("CPU not recorded" in r["machine"] for r in comp.per_run)
    # Curves written before the unsafe-end columns compare too, those cells left empty.
    old = compare_runs([load_run_curve(_run(tmp_path, "old", "sac", "uniform", 0, [0.0, 0.1]))])
    assert math.isnan(old.summary[0]["eval_unsafe"])


def test_groups_seeds_reads_one_budget_and_times_against_the_baseline(tmp_path: Path) -> None:
    runs = [
        _run(tmp_path, "sac-s0", "sac", "uniform", 0, [0.0, 0.1, 0.1, 0.2]),
        _run(tmp_path, "sac-s1", "sac", "uniform", 1, [0.0, 0.0, 0.1, 0.2]),
        _run(tmp_path, "full-s0", "mbpo", "full", 0, [0.0, 0.2, 0.4, 0.6, 0.8]),  # one eval further
        _run(tmp_path, "full-s1", "mbpo", "full", 1, [0.0, 0.0, 0.2, 0.4, 0.9]),
        _run(tmp_path, "none-div", "mbpo", "uniform", 0, [0.0, 0.3, 0.0, 0.3], init="diverse"),
    ]
    curves = [load_run_curve(r) for r in runs]
    comp = compare_runs([*curves, curves[0]])  # the same run twice counts once
    assert comp.budget == 7000  # the most every run has reached: full's fifth eval is cut
    by = {(r["init"], r["method"]): r for r in comp.summary}
    sac = by[("straight", "model-free SAC")]
    full = by[("straight", "MBPO + self-curriculum")]
    assert sac["seeds"] == "0 1" and sac["success"] == pytest.approx(0.2)
    assert full["success"] == pytest.approx(0.5) and full["success_per_seed"] == "60%/40%"
    # Baseline (the first group) reaches its own 20 % at 7000 steps; full at 3000 and 5000.
    assert sac["steps_to_baseline"] == "7000" and sac["speedup"] == "1.00"
    assert full["steps_to_baseline"] == "4000" and full["speedup"] == "1.75"
    assert full["wall_min"] == pytest.approx(4.0) and full["best_success"] == pytest.approx(0.5)
    # Another initial condition has its own baseline (itself here).
    assert by[("diverse", "MBPO, no curriculum")]["speedup"] == "1.00"
    assert len(comp.per_run) == 5
    mean = [c for c in comp.curves if c["method"] == "MBPO + self-curriculum"]
    assert [c["env_steps"] for c in mean] == [1000, 3000, 5000, 7000]
    assert mean[1]["success_mean"] == pytest.approx(0.1) and mean[1]["success_max"] == pytest.approx(0.2)

    # An earlier budget cuts every curve there.
    early = compare_runs(curves, budget=3000)
    e = {(r["init"], r["method"]): r for r in early.summary}
    assert e[("straight", "MBPO + self-curriculum")]["success"] == pytest.approx(0.1)
    # A budget some run has not reached is refused, not shortened; so is a non-positive one.
    with pytest.raises(DlotkError, match="reached only 7000 env steps"):
        compare_runs(curves, budget=9000)
    with pytest.raises(DlotkError, match="positive"):
        compare_runs(curves, budget=0)


def test_a_baseline_at_zero_success_defines_no_speedup(tmp_path: Path) -> None:
    base = load_run_curve(_run(tmp_path, "sac", "sac", "uniform", 0, [0.02, 0.0, 0.0], init="diverse"))
    full = load_run_curve(_run(tmp_path, "full", "mbpo", "full", 0, [0.0, 0.1, 0.2], init="diverse"))
    by = {r["method"]: r for r in compare_runs([base, full]).summary}
    # Every run "reaches" 0 % at its first evaluation: no steps or speed-up, not a 1.00.
    assert by["model-free SAC"]["steps_to_baseline"] == "-" and by["model-free SAC"]["speedup"] == "-"
    assert by["MBPO + self-curriculum"]["steps_to_baseline"] == "-"
    assert by["MBPO + self-curriculum"]["speedup"] == "-"


def test_baseline_never_reached_is_reported(tmp_path: Path) -> None:
    a = load_run_curve(_run(tmp_path, "a", "mbpo", "full", 0, [0.1, 0.5]))
    b = load_run_curve(_run(tmp_path, "b", "sac", "uniform", 0, [0.0, 0.1]))
    c = load_run_curve(_run(tmp_path, "c", "sac", "uniform", 1, [0.0, 0.6]))
    s = {r["method"]: r for r in compare_runs([a, b, c]).summary}
    assert s["model-free SAC"]["steps_to_baseline"] == "3000 (1 of 2 seeds)"
    assert s["MBPO + self-curriculum"]["speedup"] == "1.00"
    d = load_run_curve(_run(tmp_path, "d", "sac", "uniform", 2, [0.0, 0.0]))
    never = {r["method"]: r for r in compare_runs([a, d]).summary}["model-free SAC"]
    assert never["steps_to_baseline"] == "never" and never["speedup"] == "-"


def test_plot_curves_cli_writes_png_and_tables(tmp_path: Path) -> None:
    r1 = _run(tmp_path, "sac-s0", "sac", "uniform", 0, [0.0, 0.1, 0.2])
    r2 = _run(tmp_path, "full-s0", "mbpo", "full", 0, [0.0, 0.3, 0.5])
    out = tmp_path / "fig" / "ablation"
    res = CliRunner().invoke(app, ["plot", "curves", str(r1), str(r2), "--budget", "3000", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "| straight | MBPO + self-curriculum | 0 | 3000 | 30% |" in res.output
    for suffix in (".png", ".md", ".csv"):
        assert out.with_suffix(suffix).stat().st_size > 0
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out.with_name("ablation-curves.csv"), newline="") as f:
        assert len(list(csv.DictReader(f))) == 4  # two evaluations (1k, 3k) for each of two methods
    with open(out.with_name("ablation-runs.csv"), newline="") as f:
        assert [r["run"] for r in csv.DictReader(f)] == [str(r1), str(r2)]
    # Bad input: one line each, exit 2.
    for args, needle in (
        (["--budget", "9000"], "reached only 5000 env steps"),
        (["--budget", "0"], "--budget 0 is out of range [1, 1000000000000]"),
        ([str(tmp_path / "nothing")], "is not a training run"),
    ):
        bad = CliRunner().invoke(app, ["plot", "curves", str(r1), *args, "--out", str(out)])
        assert bad.exit_code == 2 and bad.output.count("error: ") == 1 and needle in bad.output, bad.output


def test_evaluations_a_few_steps_past_their_point_still_line_up(tmp_path: Path) -> None:
    # A resumed run counts one more step per resume: its evaluations land at 1001, 3001, ...
    a = load_run_curve(_run(tmp_path, "a", "mbpo", "uniform", 0, [0.0, 0.2, 0.4]))
    b_dir = _run(tmp_path, "b", "mbpo", "uniform", 1, [0.0, 0.4, 0.6])
    with open(b_dir / "curves.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["env_steps"] = str(int(r["env_steps"]) + 2)
    write_curve_table([{k: float(v) for k, v in r.items()} for r in rows], b_dir / "curves")
    comp = compare_runs([a, load_run_curve(b_dir)])
    assert comp.budget == 5000
    (row,) = comp.summary
    assert row["success"] == pytest.approx(0.5) and row["success_per_seed"] == "40%/60%"
    assert [c["env_steps"] for c in comp.curves] == [1000, 3000, 5000]
