"""Training runs: goal generator, periodic evaluation, MBPO and SAC end to end, resume after SIGKILL."""

from __future__ import annotations

import csv
import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from helpers import TINY_MBPO as TINY_MBPO_SETTINGS
from helpers import TINY_TRAIN, command_options, invoke, one_line_error, train_flags

from dlotk.logs.dataset import Dataset
from dlotk.models.ensemble import Ensemble
from dlotk.provenance import describe_machine, provenance
from dlotk.rl.buffers import ReplayBuffer
from dlotk.rl.curriculum import curriculum_config
from dlotk.rl.goals import UniformBufferGoals
from dlotk.rl.periodic import PeriodicTargets, evaluate_policy, periodic_targets
from dlotk.rl.run_config import TrainRunConfig
from dlotk.rl.sac import load_policy
from dlotk.sim.bank import load_shape_bank
from dlotk.sim.config import EnvConfig
from dlotk.sim.shapes import shape_error, straight_shape

# The shared tiny run (tests/helpers.py), evaluated every epoch, with two updates per step.
TINY = [*train_flags(**{**TINY_TRAIN, "eval_every": 1}), "--quiet"]
TINY_MBPO = train_flags(**{**TINY_MBPO_SETTINGS, "updates_per_step": 2})


def _buffer_with_shapes(shapes: np.ndarray) -> ReplayBuffer:
    buf = ReplayBuffer(16, grow=True)
    n = len(shapes)
    obs = np.zeros((n, 58))
    nxt = np.zeros((n, 58))
    nxt[:, :26] = shapes.reshape(n, -1)
    buf.add(obs, np.zeros((n, 6)), np.zeros(n), nxt, np.zeros(n, bool), np.zeros(n, bool))
    return buf


def test_uniform_goals_come_from_reached_shapes() -> None:
    gen = UniformBufferGoals()
    rng = np.random.default_rng(0)
    assert gen.sample(ReplayBuffer(4), rng) is None  # empty buffer: the initial shape
    shapes = np.stack([straight_shape(0.5) + 0.01 * k for k in range(5)])
    buf = _buffer_with_shapes(shapes)
    drawn = np.stack([gen.sample(buf, rng) for _ in range(200)])
    matches = [int(np.argmin(shape_error(shapes, g[None]))) for g in drawn]
    assert all(shape_error(shapes[m], g) < 1e-6 for m, g in zip(matches, drawn, strict=True))
    assert set(matches) == set(range(5))  # uniform: every shape turns up in 200 draws
    gen.load_state_dict(gen.state_dict())
    with pytest.raises(Exception, match="goal generator"):
        gen.load_state_dict({"name": "curriculum"})


def test_periodic_targets_are_fixed_and_valid(tmp_path: Path) -> None:
    bank = load_shape_bank()
    a = periodic_targets("straight", bank)
    b = periodic_targets("straight", bank)
    assert len(a) == 50 and np.array_equal(a.goals, b.goals) and a.init_X is None
    d = periodic_targets("diverse", bank)
    assert d.init_X is not None and d.init_r is not None
    assert np.all(shape_error(d.init_X, d.goals) > 0)  # never the start itself
    assert not np.array_equal(a.goals, d.goals)
    d.save(tmp_path / "t.npz")
    e = PeriodicTargets.load(tmp_path / "t.npz")
    assert e.init == "diverse" and np.array_equal(e.goals, d.goals) and np.array_equal(e.init_r, d.init_r)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(Exception, match="delete it to redraw"):
        PeriodicTargets.load(tmp_path / "bad.npz")


def test_evaluation_counts_successes_and_logs_episodes(tmp_path: Path) -> None:
    # Goals: the straight start itself (reached by standing still) and a far bank shape (not).
    bank = load_shape_bank()
    far = bank.X[int(np.argmax(shape_error(bank.X, straight_shape(0.5)[None])))]
    targets = PeriodicTargets("straight", np.stack([straight_shape(0.5), far, straight_shape(0.5)]))
    ds = Dataset.create(tmp_path / "eval")
    res = evaluate_policy(
        lambda o: np.zeros((len(o), 6)), targets, EnvConfig(max_steps=5), n_envs=2, dataset=ds
    )
    assert res.successes == [True, False, True] and res.success_rate == pytest.approx(2 / 3)
    assert res.min_errors[1] > 0.1 and res.min_errors[0] < 0.02
    assert res.end_reasons == {"success": 2, "time_limit": 1}
    assert len(Dataset.open(tmp_path / "eval")) == 3 and Dataset.open(tmp_path / "eval").check().ok


def test_run_config_validation_and_profiles(tmp_path: Path) -> None:
    cpu = TrainRunConfig.from_profile("mbpo", "cpu", tmp_path)
    paper = TrainRunConfig.from_profile("mbpo", "paper", tmp_path)
    sac = TrainRunConfig.from_profile("sac", "cpu", tmp_path)
    assert (cpu.epoch_steps, paper.epoch_steps) == (1000, 3000)
    assert paper.updates_per_step == 20 and sac.updates_per_step == 1
    # MBPO's goals come from the self-curriculum by default; model-free SAC's from the buffer.
    assert cpu.goal_generator == paper.goal_generator == "full" and sac.goal_generator == "uniform"
    assert TrainRunConfig.from_profile("sac", "cpu", tmp_path, updates_per_step=3).updates_per_step == 3
    # A profile is a whole configuration; the cpu one is the dataclass defaults themselves.
    from dlotk.rl.run_config import PROFILES

    assert all(isinstance(p, TrainRunConfig) for p in PROFILES.values())
    assert cpu == TrainRunConfig(algo="mbpo", run_dir=tmp_path)
    for bad, needle in (
        ({"epochs": 0}, "epochs"),
        ({"synthetic_fraction": 1.5}, "synthetic_fraction"),
        ({"model_elites": 9}, "model_elites"),
        ({"init": "curly"}, "init='curly' is not one of straight, diverse"),
        ({"model_time_limit_s": -1.0}, "model_time_limit_s"),
        ({"eps_rl": 0.03}, "eps_rl=0.03 must stay below"),
        ({"eps_rl": float("nan")}, "eps_rl=nan is out of range"),
    ):
        with pytest.raises(ValueError, match=needle):
            TrainRunConfig.from_profile("mbpo", "cpu", tmp_path, **bad)
    with pytest.raises(ValueError, match="profile='gpu' is not one of cpu, paper"):
        TrainRunConfig.from_profile("mbpo", "gpu", tmp_path)  # type: ignore[arg-type]
    # eps_RL is the env's success threshold and the curriculum band's lower end.
    fine = TrainRunConfig.from_profile("mbpo", "cpu", tmp_path, eps_rl=0.003)
    assert (
        fine.env_config().reward.success_threshold
        == 0.003
        == curriculum_config(fine, fine.env_config()).eps_rl
    )
    assert cpu.env_config().reward.success_threshold == 0.02


def _check_run(run: Path, epochs: int) -> dict:  # type: ignore[type-arg]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["run"]["epochs"] == epochs and cfg["provenance"]
    assert cfg["eval_targets"]["n"] == 50 and cfg["eval_targets"]["initial_error_mm"]["median"] > 20
    ds = Dataset.open(run / "episodes")
    assert len(ds) > 0 and ds.check().ok
    meta_stages = {ds.read(e).config.get("stage") for e in ds.episode_ids()}
    assert {"random", "rl"} <= meta_stages
    assert Dataset.open(run / "eval").check().ok
    curve = (run / "curves.csv").read_text().splitlines()
    assert (
        curve[0].startswith("epoch,env_steps,wall_s") and len(curve) == 1 + 1 + epochs
    )  # eval 0, then each epoch
    assert (run / "curves.md").exists() and (run / "curves.png").read_bytes()[:4] == b"\x89PNG"
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == list(range(epochs))
    # Each epoch's training episodes by how they ended, and the rate of unsafe ends among them.
    unsafe = ("out_of_bounds", "overstretch", "sim_unstable")
    for x in lines:
        ends = x["train_end_reasons"]
        assert sum(ends.values()) == x["episodes"]
        if x["episodes"]:
            assert x["train_unsafe_rate"] == sum(ends.get(k, 0) for k in unsafe) / x["episodes"]
    # The curve carries the unsafe-end rates: each evaluation's (all its episodes are in
    # RUN/eval) and the training episodes' of the epoch before it (the random phase's at
    # evaluation 0).
    rows = list(csv.DictReader(io.StringIO("\n".join(curve))))
    by_epoch = {x["epoch"]: x for x in lines}
    random_ends = [
        ds.read(e).end_reason for e in ds.episode_ids() if ds.read(e).config.get("stage") == "random"
    ]
    random_ends = [r for r in random_ends if r != "stopped"]  # the phase's cut last episode
    assert float(rows[0]["train_unsafe_rate"]) == pytest.approx(
        sum(r in unsafe for r in random_ends) / len(random_ends)
    )
    for row in rows[1:]:
        done = by_epoch[int(float(row["epoch"])) - 1]
        if done["episodes"]:
            assert float(row["train_unsafe_rate"]) == pytest.approx(done["train_unsafe_rate"])
    evals = Dataset.open(run / "eval").entries().values()
    unsafe_evals = sum(e["end_reason"] in unsafe for e in evals)
    assert sum(float(r["eval_unsafe_rate"]) for r in rows) * 50 == pytest.approx(unsafe_evals)
    logged: dict[str, int] = {}
    for e in ds.entries().values():  # but the episode in flight when the run stopped
        if e["end_reason"] != "stopped":
            logged[e["end_reason"]] = logged.get(e["end_reason"], 0) + 1
    counted: dict[str, int] = {}
    for x in lines:
        for k, v in x["train_end_reasons"].items():
            counted[k] = counted.get(k, 0) + v
    assert counted == logged, (counted, logged)
    assert (run / "checkpoints" / "latest.pt").exists() and (run / "checkpoints" / "agent.pt").exists()
    blob = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
    assert blob["state"]["epoch"] == epochs
    # Every logged step is in the real buffer the run trained from: the counts agree.
    assert blob["state"]["env_steps"] == len(ds.transitions()) == 40 + 30 * epochs
    return lines[-1]


def test_mbpo_end_to_end_through_the_cli(tmp_path: Path) -> None:
    run = tmp_path / "mbpo"
    result = invoke("train", "mbpo", "--run-dir", str(run), *TINY, *TINY_MBPO)
    assert result.exit_code == 0, result.output
    assert "trained mbpo to epoch 2/2: 100 env steps" in result.output
    last = _check_run(run, 2)
    assert len(last["model"]["elites"]) == 5 and len(last["model"]["holdout_nll"]) == 7
    assert last["rollouts"]["transitions"] > 0 and last["sac"]["q_loss"] > 0
    assert (run / "checkpoints" / "model.pt").exists()
    # Running it again with more epochs resumes where it ended.
    result = invoke("train", "mbpo", "--run-dir", str(run), *TINY, *TINY_MBPO, "--epochs", "3")
    assert result.exit_code == 0, result.output
    assert "resumed mbpo to epoch 3/3: 130 env steps" in result.output
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["run"]["epochs"] == 3 and len(cfg["resumed_with"]) == 1 and cfg["provenance"]
    # Its best ensemble member alone, for MPC: predicts exactly like that member.
    result = invoke("train", "export", str(run), "--model", "--out", str(tmp_path / "m.pt"))
    assert result.exit_code == 0, result.output
    full, one = Ensemble.load(run / "checkpoints" / "model.pt"), Ensemble.load(tmp_path / "m.pt")
    X = np.random.default_rng(0).normal(size=(4, 13, 2)) * 0.1
    dr = np.random.default_rng(1).normal(size=(4, 6)) * 0.005
    best = torch.tensor([int(full.elites[0])])
    torch.testing.assert_close(full.predict(X, dr, best)[0], one.predict(X, dr)[0], rtol=0, atol=0)


def test_sac_end_to_end_and_plot(tmp_path: Path) -> None:
    run = tmp_path / "sac"
    result = invoke("train", "sac", "--run-dir", str(run), *TINY)
    assert result.exit_code == 0, result.output
    last = _check_run(run, 2)
    assert "model" not in last and "rollouts" not in last
    assert not (run / "checkpoints" / "model.pt").exists()
    # A different run in the same directory is refused, not mixed in.
    result = invoke("train", "sac", "--run-dir", str(run), *TINY, "--seed", "3")
    one_line_error(result, "holds another run")
    one_line_error(invoke("train", "sac", "--run-dir", str(run), *TINY, "--eps-rl", "0.003"), "eps_rl")
    # A run written before a setting existed resumes as if it had the setting's default.
    cfg = json.loads((run / "config.json").read_text())
    del cfg["run"]["eps_rl"]
    (run / "config.json").write_text(json.dumps(cfg))
    result = invoke("train", "sac", "--run-dir", str(run), *TINY, "--epochs", "3")
    assert result.exit_code == 0 and "resumed sac to epoch 3/3" in result.output, result.output
    # Run again when it is done: said so, nothing trained or written.
    before = sorted((p, p.stat().st_size, p.stat().st_mtime_ns) for p in run.rglob("*"))
    result = invoke("train", "sac", "--run-dir", str(run), *TINY, "--epochs", "3")
    assert result.exit_code == 0 and "already complete (3/3 epochs" in result.output, result.output
    assert sorted((p, p.stat().st_size, p.stat().st_mtime_ns) for p in run.rglob("*")) == before
    # The policy exported as a small file with the record that reproduces it.
    result = invoke("train", "export", str(run), "--out", str(tmp_path / "p.pt"))
    assert result.exit_code == 0, result.output
    record = json.loads((tmp_path / "p.pt.json").read_text())
    assert record["command"].startswith("dlotk train sac --init straight --epochs 3 --seed 0")
    assert record["env_steps"] == 40 + 3 * 30 and record["provenance"]["git_revision"]
    # The machine it trained on, from the run's own record (resumed once here: the same one).
    assert (
        record["machine"] == describe_machine(provenance())
        and provenance()["cpu"]["model"] in record["machine"]
    )
    assert record["machines_resumed_on"] == [record["machine"]]
    _, meta = load_policy(tmp_path / "p.pt")
    assert meta["command"] == record["command"]
    # An earlier export is replaced; any other file is not.
    assert invoke("train", "export", str(run), "--out", str(tmp_path / "p.pt")).exit_code == 0
    (tmp_path / "notes.pt").write_text("mine")
    one_line_error(invoke("train", "export", str(run), "--out", str(tmp_path / "notes.pt")), "not written by")
    one_line_error(
        invoke("train", "export", str(run), "--model", "--out", str(tmp_path / "m.pt")), "model.pt"
    )
    result = invoke("plot", "curves", str(run), str(run), "--out", str(tmp_path / "cmp"))
    assert result.exit_code == 0, result.output
    assert (tmp_path / "cmp.png").exists() and "| run |" in (tmp_path / "cmp.md").read_text()


def test_train_model_reports_members_and_elites(tmp_path: Path) -> None:
    src = tmp_path / "explore"
    assert invoke("collect", "--episodes", "4", "--steps", "15", "--out", str(src), "--quiet").exit_code == 0
    out = tmp_path / "model"
    result = invoke(
        "train",
        "model",
        str(src),
        "--out",
        str(out),
        "--members",
        "3",
        "--elites",
        "2",
        "--hidden",
        "16",
        "--max-epochs",
        "2",
        "--device",
        "cpu",
        "--quiet",
    )
    assert result.exit_code == 0, result.output
    assert result.output.count("| yes (#") == 2 and result.output.count("| no |") == 1
    report = json.loads((out / "report.json").read_text())
    assert report["n_transitions"] == 60 and len(report["members"]) == 3
    from dlotk.models.ensemble import Ensemble

    assert Ensemble.load(out / "model.pt").elites.tolist() == report["report"]["elites"]
    one_line_error(invoke("train", "model", str(tmp_path / "nope"), "--out", str(out)), "does not exist")


def test_train_model_options_are_its_config_and_name_the_flags(tmp_path: Path) -> None:
    """``dlotk train model`` is built from FitDatasetConfig; its defaults are the model configs' own."""
    from dlotk.models.config import EnsembleConfig, FitConfig, FitDatasetConfig
    from dlotk.settings import flags_of

    cfg = FitDatasetConfig(datasets=(tmp_path,), out=tmp_path / "m")
    assert cfg.ensemble == EnsembleConfig() and cfg.train == FitConfig()
    assert {flag.name for flag in flags_of(FitDatasetConfig).values()} <= command_options("train", "model")
    src = str(tmp_path)
    one_line_error(invoke("train", "model", src, "--out", str(tmp_path / "m"), "--elites", "9"), "--elites 9")
    one_line_error(invoke("train", "model", src, "--out", str(tmp_path / "m"), "--precision", "fp8"), "'fp8'")
    assert not (tmp_path / "m").exists()


def test_train_backend_options_are_checked(tmp_path: Path) -> None:
    run = str(tmp_path / "r")
    one_line_error(
        invoke("train", "mbpo", "--run-dir", run, "--quiet", "--backend", "dask"), "--backend 'dask'"
    )
    one_line_error(
        invoke("train", "mbpo", "--run-dir", run, "--quiet", "--backend", "ray", "--curriculum", "none"),
        "'uniform' goals have none",
    )
    one_line_error(
        invoke("train", "mbpo", "--run-dir", run, "--quiet", "--address", "127.0.0.1:6379"), "--address"
    )
    one_line_error(
        invoke("train", "mbpo", "--run-dir", run, "--quiet", "--task-candidates", "0"), "--task-candidates 0"
    )
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--epochs", "0"], "epochs"),
        (["--profile", "fast"], "--profile"),
        (["--init", "curly"], "--init"),
        (["--init-dataset", "/nonexistent/ds"], "/nonexistent/ds"),
        (["--eps-rl", "0.5"], "--eps-rl"),
    ],
)
def test_train_rejects_bad_options(tmp_path: Path, args: list[str], needle: str) -> None:
    one_line_error(invoke("train", "sac", "--run-dir", str(tmp_path / "r"), "--quiet", *args), needle)


@pytest.mark.parametrize(
    "command", [["train"], ["train", "model"], ["train", "mbpo"], ["train", "sac"], ["train", "export"]]
)
def test_train_commands_have_help_with_examples(command: list[str]) -> None:
    result = invoke(*command, "--help")
    assert result.exit_code == 0 and "Usage" in result.output
    assert "dlotk train" in result.output


def _sac_args(
    run: Path, epochs: int, epoch_steps: int, random_steps: int, max_episode_steps: int
) -> list[str]:
    return [
        "train",
        "sac",
        "--run-dir",
        str(run),
        "--epochs",
        str(epochs),
        "--epoch-steps",
        str(epoch_steps),
        "--random-steps",
        str(random_steps),
        "--max-episode-steps",
        str(max_episode_steps),
        "--device",
        "cpu",
        "--eval-every",
        "0",
        "--quiet",
    ]


def _in_background(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "dlotk.cli.main", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_resume_after_sigkill_loses_at_most_the_episode_in_flight(tmp_path: Path) -> None:
    run = tmp_path / "killed"
    # Checkpoints at (almost) every episode end, so the kill lands after one taken mid-epoch.
    args = [
        *_sac_args(run, epochs=4, epoch_steps=60, random_steps=40, max_episode_steps=15),
        "--checkpoint-every",
        "0.001",
    ]
    proc = _in_background(args)
    ckpt = run / "checkpoints" / "latest.pt"
    deadline = time.monotonic() + 180
    killed_at = None
    while time.monotonic() < deadline and proc.poll() is None:
        if ckpt.exists():
            state = torch.load(ckpt, weights_only=True)["state"]
            if state["random_done"] and state["epoch_step"] > 0:  # mid-epoch, past the random phase
                proc.send_signal(signal.SIGKILL)
                killed_at = state["env_steps"]
                break
        time.sleep(0.05)
    proc.communicate()
    assert killed_at is not None, "the run finished or stalled before it could be killed"
    logged = len(Dataset.open(run / "episodes").transitions())
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    assert "resumed sac to epoch 4/4" in result.output
    ds = Dataset.open(run / "episodes")
    assert ds.check().ok  # the unfinished episode went to lost/, nothing is half-written
    lost = list((run / "lost").glob("*")) if (run / "lost").exists() else []
    assert len(lost) <= 1
    blob = torch.load(ckpt, weights_only=True)
    assert blob["state"]["epoch"] == 4 and blob["state"]["sessions"] == 2
    # Nothing logged before the kill was dropped, and every epoch got its steps.
    n = len(ds.transitions())
    assert n >= logged and n >= 40 + 4 * 60 - 15
    # Exactly the budget: the checkpoint the run resumed from counted its last step in the
    # epoch too (one taken in env_steps but not in epoch_step ran one step more per resume).
    assert blob["state"]["env_steps"] == 40 + 4 * 60 and blob["state"]["epoch_step"] == 0


def test_ctrl_c_closes_the_episode_in_flight_and_the_run_resumes(tmp_path: Path) -> None:
    run = tmp_path / "interrupted"
    args = _sac_args(run, epochs=50, epoch_steps=100, random_steps=30, max_episode_steps=200)
    proc = _in_background(args)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None:
        ckpt = run / "checkpoints" / "latest.pt"
        if ckpt.exists() and torch.load(ckpt, weights_only=True)["state"]["random_done"]:
            time.sleep(1.0)  # into the first epoch
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    # (MuJoCo may print its own "simulation is unstable" warning first: see test_sim's re-simulation test.)
    assert err.strip().splitlines()[-1].startswith("interrupted: trained sac") and "Traceback" not in err
    ds = Dataset.open(run / "episodes")
    assert ds.check().ok and not (run / "lost").exists()
    episodes = [ds.read(e) for e in ds.episode_ids()]
    ends = [e.end_reason for e in episodes if e.config.get("stage") == "rl"]
    # The episode in flight (if Ctrl-C did not fall between two episodes) ends "stopped"; so
    # may the random phase's last one, cut where the phase ends, but no other.
    assert ends.count("stopped") <= 1 and ("stopped" not in ends or ends[-1] == "stopped")
    random_ends = [e.end_reason for e in episodes if e.config.get("stage") == "random"]
    assert "stopped" not in random_ends[:-1]
    state = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)["state"]
    assert state["env_steps"] == len(ds.transitions())  # the checkpoint matches the logs exactly
    args[args.index("50")] = "1"  # resume, finishing the first epoch only
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    assert "resumed sac to epoch 1/1: 130 env steps" in result.output


def test_an_initial_dataset_replaces_the_random_phase(tmp_path: Path) -> None:
    src = tmp_path / "explore"
    assert invoke("collect", "--episodes", "6", "--steps", "12", "--out", str(src), "-q").exit_code == 0
    n_init = len(Dataset.open(src).transitions())
    run = tmp_path / "from-dataset"
    args = [
        *_sac_args(run, epochs=1, epoch_steps=20, random_steps=500, max_episode_steps=10),
        "--init-dataset",
        str(src),
    ]
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    ds = Dataset.open(run / "episodes")
    assert {ds.read(e).config["stage"] for e in ds.episode_ids()} == {"rl"}  # no random phase of its own
    blob = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
    assert blob["state"]["env_steps"] == len(ds.transitions()) == 20
    assert n_init == 72 and blob["agent"]["n_updates"] == 20  # real buffer >= 64 rows from the first step


def test_unsafe_cost_hold_is_logged_on_every_unsafe_end(tmp_path: Path) -> None:
    # Issue 19: an unsafe end cost nothing; --unsafe-cost hold charges holding the error to
    # the time limit (20 steps here), discounted by SAC's gamma, as the reward term "unsafe".
    run = tmp_path / "sac"
    result = invoke("train", "sac", "--run-dir", str(run), *TINY, "--epochs", "1", "--unsafe-cost", "hold")
    assert result.exit_code == 0, result.output
    assert json.loads((run / "config.json").read_text())["run"]["unsafe_cost"] == "hold"
    ds = Dataset.open(run / "episodes")
    seen = 0
    for eid in ds.episode_ids():
        ep = ds.read(eid)
        unsafe = ep.terms["unsafe"]
        if ep.end_reason in ("overstretch", "out_of_bounds"):
            left = 20 - ep.n_steps
            want = -10 * ep.error[-1] * sum(0.99**k for k in range(1, left + 1))
            assert unsafe[-1] == pytest.approx(want, rel=1e-12, abs=1e-12)
            assert not unsafe[:-1].any()
            seen += 1
        else:
            assert not unsafe.any()
        np.testing.assert_allclose(ep.reward, sum(ep.terms.values()))
    assert seen > 0
    one_line_error(
        invoke("train", "sac", "--run-dir", str(tmp_path / "x"), *TINY, "--unsafe-cost", "always"),
        "--unsafe-cost",
    )
    # --unsafe-scale multiplies the cost; it means nothing without it, and a scale below 1
    # would make quitting pay again.
    one_line_error(
        invoke("train", "sac", "--run-dir", str(tmp_path / "y"), *TINY, "--unsafe-scale", "2"),
        "add --unsafe-cost hold",
    )
    one_line_error(
        invoke(
            "train",
            "sac",
            "--run-dir",
            str(tmp_path / "z"),
            *TINY,
            "--unsafe-cost",
            "hold",
            "--unsafe-scale",
            "0.5",
        ),
        "--unsafe-scale 0.5 is out of range",
    )
    assert not (tmp_path / "y").exists() and not (tmp_path / "z").exists()
    # "forever" (holding the error for ever) takes a scale too, and reaches the env's reward.
    cfg = TrainRunConfig.from_profile("sac", "cpu", tmp_path / "f", unsafe_cost="forever", unsafe_scale=2.0)
    assert cfg.env_config().reward.unsafe_cost == "forever" and cfg.env_config().reward.unsafe_scale == 2.0


def test_shielded_exploration_sends_every_training_command_through_the_safety_layer(tmp_path: Path) -> None:
    def ends(run: Path) -> list[tuple[str, bool]]:
        ds = Dataset.open(run / "episodes")
        return [(ds.read(e).end_reason, ds.read(e).config["shield"]) for e in ds.episode_ids()]

    unsafe = ("out_of_bounds", "overstretch", "sim_unstable")
    raw, shielded = tmp_path / "raw", tmp_path / "shielded"
    for run, flag in ((raw, "--no-train-shield"), (shielded, "--train-shield")):
        args = _sac_args(run, epochs=1, epoch_steps=60, random_steps=60, max_episode_steps=30)
        assert invoke(*args, "--threads", "1", flag).exit_code == 0
    # From the taut straight start half of all random first steps overstretch the DLO; the
    # layer lets none of them through, in the random phase or the policy's.
    assert sum(r in unsafe for r, _ in ends(raw)) >= 5 and not any(s for _, s in ends(raw))
    assert not any(r in unsafe for r, _ in ends(shielded)) and all(s for _, s in ends(shielded))
    # It changes what is learned, so a run cannot be resumed with the other setting.
    args = _sac_args(shielded, epochs=2, epoch_steps=60, random_steps=60, max_episode_steps=30)
    result = invoke(*args, "--threads", "1", "--no-train-shield")
    one_line_error(result, "train_shield: True -> False")


def test_a_moved_run_resumes_but_not_on_another_simulated_dlo(tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = _sac_args(run, epochs=1, epoch_steps=30, random_steps=30, max_episode_steps=15)
    assert invoke(*args, "--threads", "1").exit_code == 0
    moved = tmp_path / "moved"
    run.rename(moved)
    args = _sac_args(moved, epochs=2, epoch_steps=30, random_steps=30, max_episode_steps=15)
    result = invoke(*args, "--threads", "1")
    assert result.exit_code == 0 and "resumed sac to epoch 2/2" in result.output
    # A run recorded before MaterialParams.imperfection existed trained on the straight chain:
    # continuing it on the buckling one would mix two simulators in one buffer.
    cfg_path = moved / "config.json"
    cfg = json.loads(cfg_path.read_text())
    del cfg["env"]["material"]["imperfection"]
    cfg_path.write_text(json.dumps(cfg))
    args = _sac_args(moved, epochs=3, epoch_steps=30, random_steps=30, max_episode_steps=15)
    result = invoke(*args, "--threads", "1")
    one_line_error(result, "another simulated setup (env.material.imperfection is 0.0 vs 1e-05")


def test_the_exported_command_trains_the_same_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """reproduce_command names every setting that differs from the profile; parsed back, it is the run."""
    import shlex

    import dlotk.rl.trainer as trainer_mod
    from dlotk.rl.export import reproduce_command, unreproducible_settings
    from dlotk.rl.run_config import TrainRunConfig

    seen: list[TrainRunConfig] = []

    class CapturedError(Exception):
        pass

    class Spy:
        def __init__(self, cfg: TrainRunConfig) -> None:
            seen.append(cfg)
            raise CapturedError

    monkeypatch.setattr(trainer_mod, "Trainer", Spy)
    cases = [
        TrainRunConfig.from_profile(
            "mbpo",
            "cpu",
            tmp_path / "a",
            init="diverse",
            seed=3,
            curriculum_candidates=1000,
            curriculum_upper=0.06,
            unsafe_cost="hold",
            unsafe_scale=2.0,
            train_shield=True,
            updates_per_step=10,
            eps_rl=0.003,
            visuals=False,
            rollout_length=3,
            epochs=7,
        ),
        TrainRunConfig.from_profile(
            "mbpo", "paper", tmp_path / "b", goal_generator="uniform", curriculum_budget_s=90.0
        ),
        TrainRunConfig.from_profile("sac", "cpu", tmp_path / "c", epoch_steps=300, max_episode_steps=120),
    ]
    for cfg in cases:
        run = cfg.to_dict()
        cmd = reproduce_command(run)
        assert unreproducible_settings(run) == []
        args = shlex.split(cmd)
        assert args[:3] == ["dlotk", "train", cfg.algo]
        with pytest.raises(CapturedError):
            from typer.testing import CliRunner

            from cli.main import app

            CliRunner().invoke(app, args[1:], catch_exceptions=False)
        back = seen[-1].to_dict()
        assert {k: v for k, v in back.items() if k != "run_dir"} == {
            k: v for k, v in run.items() if k != "run_dir"
        }, cmd
    # A setting no flag sets is named, not silently dropped.
    import dataclasses

    odd = dataclasses.replace(
        TrainRunConfig.from_profile("mbpo", "cpu", tmp_path / "d", batch_size=64), model_time_limit_s=None
    )
    assert unreproducible_settings(odd.to_dict()) == ["batch_size", "model_time_limit_s"]


def _setting_values(algo: str) -> Any:
    """A hypothesis strategy of random overrides of every learned setting ``dlotk train ALGO`` has a flag for."""
    from hypothesis import strategies as st

    from dlotk.rl.run_config import FLAGS

    draws: dict[str, Any] = {}
    for name, flag in FLAGS.items():
        if not flag.learned or (flag.commands and algo not in flag.commands) or name == "profile":
            continue
        if flag.off:
            draws[name] = st.booleans()
        elif name == "curriculum_candidates":
            draws[name] = st.one_of(st.just("auto"), st.integers(1, 20_000))
        elif flag.choices:
            draws[name] = st.sampled_from(flag.choices).map(flag.parse or (lambda v: v))
        elif name == "device":  # free text (cuda:N allowed), checked where the agent is built
            draws[name] = st.sampled_from(["auto", "cpu", "cuda", "cuda:1"])
        elif name == "init_dataset":
            draws[name] = st.just(Path("data/init"))
        elif isinstance(TrainRunConfig.__dataclass_fields__[name].default, int):
            draws[name] = st.integers(int(flag.lo or 0), int(min(flag.hi or 1e6, 1e6)))
        else:
            draws[name] = st.floats(flag.lo or 1e-3, min(flag.hi or 1e6, 1e6), allow_nan=False)
    return st.fixed_dictionaries({}, optional=draws)


def test_the_recorded_command_parses_back_to_the_run_for_random_overrides(tmp_path: Path) -> None:
    """The property of issue 21: for random overrides, the export's command parsed back is the run's config."""
    import shlex

    from hypothesis import given, settings
    from hypothesis import strategies as st
    from typer.testing import CliRunner

    import dlotk.rl.trainer as trainer_mod
    from cli.main import app
    from dlotk.errors import DlotkError
    from dlotk.rl.export import reproduce_command, unreproducible_settings

    seen: list[TrainRunConfig] = []

    class CapturedError(Exception):
        pass

    class Spy:
        def __init__(self, cfg: TrainRunConfig) -> None:
            seen.append(cfg)
            raise CapturedError

    tried = {"valid": 0}

    @settings(max_examples=80, deadline=None, derandomize=True)
    @given(
        st.sampled_from(["mbpo", "sac"]).flatmap(
            lambda a: st.tuples(st.just(a), st.sampled_from(["cpu", "paper"]), _setting_values(a))
        )
    )
    def check(case: tuple[str, str, dict[str, Any]]) -> None:
        algo, profile, overrides = case
        try:
            cfg = TrainRunConfig.from_profile(algo, profile, tmp_path / "run", **overrides)  # type: ignore[arg-type]
        except (ValueError, DlotkError):
            return  # an invalid combination (e.g. eps_RL above the band): the config refuses it
        tried["valid"] += 1
        run = cfg.to_dict()
        assert unreproducible_settings(run) == []
        args = shlex.split(reproduce_command(run))
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(trainer_mod, "Trainer", Spy)
            with pytest.raises(CapturedError):
                CliRunner().invoke(app, args[1:], catch_exceptions=False)
        back = seen[-1].to_dict()
        assert {k: v for k, v in back.items() if k != "run_dir"} == {
            k: v for k, v in run.items() if k != "run_dir"
        }

    check()
    assert tried["valid"] >= 20  # the property was checked on many valid configs, not vacuously
