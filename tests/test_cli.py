"""Every dlotk command through the real typer app, and every bad input it must refuse."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import pytest
import typer
from helpers import command_options, invoke, one_line_error
from typer.testing import CliRunner

from dlotk.cli.main import app
from dlotk.logs.dataset import Dataset
from dlotk.sim.shapes import straight_shape

runner = CliRunner()


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "explore"
    result = invoke(
        "collect", "--episodes", "3", "--steps", "12", "--seed", "5", "--out", str(out), "--quiet"
    )
    assert result.exit_code == 0, result.output
    assert "wrote 3 episodes" in result.output
    return out


@pytest.mark.parametrize(
    "command", [[], ["collect"], ["replay"], ["dataset"], ["dataset", "info"], ["dataset", "check"]]
)
def test_every_command_has_help_with_examples(command: list[str]) -> None:
    result = invoke(*command, "--help")
    assert result.exit_code == 0
    assert "Usage" in result.output
    if command:
        assert "dlotk " in result.output  # an example line


def _command_paths() -> list[list[str]]:
    import typer.main

    out: list[list[str]] = []

    def walk(cmd: Any, path: list[str]) -> None:
        out.append(path)
        for name, sub in sorted(getattr(cmd, "commands", {}).items()):  # a group's subcommands
            walk(sub, [*path, name])

    walk(typer.main.get_command(app), [])
    return out


def test_help_texts_keep_their_square_brackets() -> None:
    # Rich markup reads "[ray]" as a style tag and drops it: "pip install 'dlotk[ray]'" came out
    # as "pip install 'dlotk'". Every help text, wide enough not to wrap the extras' names.
    paths = _command_paths()
    assert len(paths) > 20
    seen = 0
    for path in paths:
        result = runner.invoke(app, [*path, "--help"], terminal_width=400, env={"COLUMNS": "400"})
        assert result.exit_code == 0, path
        assert "'dlotk'" not in result.output, path
        seen += result.output.count("'dlotk[")
    assert seen >= 4  # collect, eval, train mbpo (ray) and run (hardware)


def test_an_unreachable_ray_address_fails_fast_and_writes_nothing(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="the [ray] extra; .ci/run installs it")
    for args in (
        ["collect", "-n", "1", "--steps", "3", "--out", str(tmp_path / "c")],
        ["eval", "-c", "servo", "--cases", "1", "--out", str(tmp_path / "e")],
        ["train", "mbpo", "--run-dir", str(tmp_path / "t")],
    ):
        # Port 1 of the loopback refuses at once; nothing listens and nothing is started.
        one_line_error(
            invoke(*args, "--backend", "ray", "--address", "127.0.0.1:1", "-q"),
            "no Ray cluster answers at 127.0.0.1:1",
        )
    assert not any((tmp_path / d).exists() for d in "cet")


def test_reflow_joins_prose_and_keeps_examples_and_lists() -> None:
    from dlotk.cli.common import reflow

    text = "One two\nthree --four\n\n  dlotk x --a\n  dlotk y\n\n- item\n- item"
    assert reflow(text) == "One two three --four\n\n  dlotk x --a\n  dlotk y\n\n- item\n- item"


def test_collect_writes_a_checked_dataset(small_dataset: Path) -> None:
    ds = Dataset.open(small_dataset)
    assert len(ds) == 3
    tr = ds.transitions()
    assert tr.X.shape == (36, 13, 2)
    result = invoke("dataset", "check", str(small_dataset))
    assert result.exit_code == 0, result.output
    result = invoke("dataset", "info", str(small_dataset))
    assert result.exit_code == 0
    assert "36" in result.output


def test_collect_is_reproducible_and_independent_of_workers(tmp_path: Path) -> None:
    runs = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        result = invoke(
            "collect",
            "--episodes",
            "3",
            "--steps",
            "8",
            "--seed",
            "11",
            "--workers",
            str(workers),
            "--out",
            str(out),
            "-q",
        )
        assert result.exit_code == 0, result.output
        runs.append(Dataset.open(out).transitions())
    np.testing.assert_array_equal(runs[0].X_next, runs[1].X_next)
    np.testing.assert_array_equal(runs[0].dr, runs[1].dr)


def test_collect_appends_to_an_existing_dataset(tmp_path: Path) -> None:
    out = tmp_path / "grow"
    for _ in range(2):
        assert invoke("collect", "--episodes", "2", "--steps", "3", "--out", str(out), "-q").exit_code == 0
    assert len(Dataset.open(out)) == 4


def test_collect_towards_goals_from_a_file(tmp_path: Path) -> None:
    up = np.array([0.0, 0.01])
    goals = np.stack([straight_shape(0.5) + up, straight_shape(0.5) - up])
    np.save(tmp_path / "goals.npy", goals)
    out = tmp_path / "towards"
    result = invoke(
        "collect",
        "--episodes",
        "2",
        "--steps",
        "3",
        "--goals",
        str(tmp_path / "goals.npy"),
        "--out",
        str(out),
        "-q",
    )
    assert result.exit_code == 0, result.output
    ds = Dataset.open(out)
    logged = np.stack([ds.read(i).goal[0] for i in ds.episode_ids()])
    np.testing.assert_array_equal(logged, goals)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--episodes", "0"], "--episodes"),
        (["--steps", "-3"], "--steps"),
        (["--workers", "0"], "--workers"),
        (["--init", "curly"], "--init"),
        (["--explorer", "lazy"], "--explorer"),
        (["--stiffness-scale", "-1"], "--stiffness-scale"),
    ],
)
def test_collect_rejects_out_of_range_options(tmp_path: Path, args: list[str], needle: str) -> None:
    result = invoke("collect", *args, "--out", str(tmp_path / "x"), "-q")
    one_line_error(result, needle)
    assert not (tmp_path / "x").exists()


def test_collect_diverse_without_a_bank_says_what_to_do(tmp_path: Path) -> None:
    result = invoke(
        "collect",
        "--init",
        "diverse",
        "--shape-bank",
        str(tmp_path / "nope"),
        "--out",
        str(tmp_path / "x"),
        "-q",
    )
    one_line_error(result, "does not exist")
    assert not (tmp_path / "x").exists()


def test_collect_diverse_from_the_shipped_bank(tmp_path: Path) -> None:
    out = tmp_path / "div"
    result = invoke(
        "collect", "--init", "diverse", "--episodes", "2", "--steps", "3", "--out", str(out), "-q"
    )
    assert result.exit_code == 0, result.output
    ds = Dataset.open(out)
    ep = ds.read(ds.episode_ids()[0])
    assert ep.config["init"] == "diverse" and ep.config["bank_index"] >= 0


def test_collect_into_a_folder_that_is_not_a_dataset(tmp_path: Path) -> None:
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    result = invoke("collect", "--episodes", "1", "--steps", "2", "--out", str(tmp_path / "mine"), "-q")
    one_line_error(result, "holds 1 entry not made by dlotk (notes.txt)", alone=True)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def _goal_file(tmp_path: Path, name: str, goal: np.ndarray) -> Path:
    p = tmp_path / name
    np.save(p, goal)
    return p


@pytest.mark.parametrize(
    ("goal", "needle"),
    [
        (np.zeros((12, 2)), "shape"),
        (np.where(np.arange(26).reshape(13, 2) == 7, np.nan, straight_shape(0.5)), "NaN"),
        (straight_shape(0.8), "cannot be reached"),
    ],
    ids=["wrong-shape", "nan", "too-long"],
)
def test_bad_goal_files_are_refused(tmp_path: Path, goal: np.ndarray, needle: str) -> None:
    path = _goal_file(tmp_path, "goal.npy", goal)
    result = invoke(
        "collect", "--goals", str(path), "--episodes", "1", "--steps", "2", "--out", str(tmp_path / "x"), "-q"
    )
    one_line_error(result, needle)
    assert not (tmp_path / "x").exists()


def test_missing_goal_file(tmp_path: Path) -> None:
    result = invoke("collect", "--goals", str(tmp_path / "none.csv"), "--out", str(tmp_path / "x"), "-q")
    one_line_error(result, "does not exist")


def test_replay_of_a_dataset_verifies(small_dataset: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "replay.rrd"
    result = invoke("replay", str(small_dataset), "--out", str(rrd))
    assert result.exit_code == 0, result.output
    verify = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_replay_of_one_episode(small_dataset: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "one.rrd"
    result = invoke("replay", str(small_dataset), "--episode", "ep-000001", "--out", str(rrd))
    assert result.exit_code == 0, result.output
    assert rrd.stat().st_size > 0


def _corrupt_copy(src: Path, dst: Path, how: str) -> Path:
    shutil.copytree(src, dst)
    victim = sorted((dst / "episodes").glob("*.mcap"))[0]
    data = bytearray(victim.read_bytes())
    if how == "truncated":
        victim.write_bytes(bytes(data[: len(data) // 2]))
    else:
        mid = len(data) // 2
        data[mid : mid + 64] = bytes(64)
        victim.write_bytes(bytes(data))
    return victim


@pytest.mark.parametrize("how", ["truncated", "corrupt"])
def test_bad_mcap_files_are_reported_without_losing_the_rest(
    small_dataset: Path, tmp_path: Path, how: str
) -> None:
    root = tmp_path / how
    victim = _corrupt_copy(small_dataset, root, how)
    result = invoke("dataset", "check", str(root))
    assert result.exit_code == 1
    assert victim.name in result.output
    result = invoke("replay", str(victim), "--out", str(tmp_path / "bad.rrd"))
    one_line_error(result, victim.name)
    # The other episodes are untouched and still replay.
    good = [e for e in Dataset.open(root).episode_ids() if e not in victim.name]
    result = invoke("replay", str(root), "--episode", good[0], "--out", str(tmp_path / "good.rrd"))
    assert result.exit_code == 0, result.output


def test_missing_paths(tmp_path: Path) -> None:
    for cmd in (["dataset", "info"], ["dataset", "check"], ["replay"]):
        result = invoke(*cmd, str(tmp_path / "nowhere"))
        one_line_error(result, "nowhere")


def test_console_script_runs(small_dataset: Path) -> None:
    exe = Path(sys.executable).parent / "dlotk"
    assert exe.exists(), "install the package (pip install -e .) so that the dlotk command exists"
    result = subprocess.run(
        [str(exe), "dataset", "check", str(small_dataset)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr


def _collect_in_background(out: Path, capture: bool) -> subprocess.Popen[str]:
    """Start a long `dlotk collect` in a subprocess and return once 3 episodes are complete."""
    import time

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dlotk.cli.main",
            "collect",
            "--episodes",
            "400",
            "--steps",
            "40",
            "--out",
            str(out),
            "-q",
        ],
        stdout=subprocess.PIPE if capture else subprocess.DEVNULL,
        stderr=subprocess.PIPE if capture else subprocess.DEVNULL,
        text=True,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if (out / "episodes").exists() and len(list((out / "episodes").glob("*.mcap"))) >= 3:
            break
        time.sleep(0.05)
    return proc


def test_sigkill_during_collect_keeps_every_finished_episode(tmp_path: Path) -> None:
    import signal

    out = tmp_path / "killed"
    proc = _collect_in_background(out, capture=False)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    ds = Dataset.open(out)
    assert len(ds) >= 3
    for eid in ds.episode_ids():
        assert ds.read(eid).n_steps == 40
    result = invoke("dataset", "check", str(out))
    assert result.exit_code == 1  # the episodes in flight are reported as unfinished
    assert "unfinished" in result.output
    assert len(ds.transitions()) == 40 * len(ds)


def test_ctrl_c_during_collect_closes_the_episodes_in_flight(tmp_path: Path) -> None:
    import signal

    out = tmp_path / "interrupted"
    proc = _collect_in_background(out, capture=True)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.startswith("interrupted: wrote") and "Traceback" not in err
    assert invoke("dataset", "check", str(out)).exit_code == 0  # no .partial left behind
    ds = Dataset.open(out)
    ends = [ds.read(e).end_reason for e in ds.episode_ids()]
    assert "stopped" in ends and ends.count("time_limit") >= 3


def test_field_names_in_library_errors_read_as_the_commands_flags() -> None:
    from dlotk.cli.common import command_flags, flag_names

    def cmd(
        members: int = typer.Option(5, "--members"),
        video: bool = typer.Option(True, "--video/--no-video"),
        skip_bad: Annotated[bool, typer.Option("--skip-bad")] = False,
    ) -> None: ...

    flags = command_flags(cmd)
    own = {"members": "--members", "video": "--video/--no-video", "skip_bad": "--skip-bad"}
    assert flags == {**own, "n_members": "--members"}  # the field of EnsembleConfig behind --members
    cases = {
        "members=0 must be in [1, 1024]": "--members 0 must be in [1, 1024]",
        "or set skip_bad=True to go on": "or set --skip-bad to go on",
        "export with video=False": "export with --no-video",
        "video=True": "--video",
        "members=Trueish": "--members Trueish",  # not a switch value: only whole words are
        "e.g. init=diverse": "e.g. init=diverse",  # not this command's setting: left alone
    }
    assert {m: flag_names(m, flags) for m in cases} == cases


def _command_configs() -> list[tuple[tuple[str, ...], type]]:
    from dlotk.eval.evaluate import DemoConfig, EvalConfig
    from dlotk.eval.suites import SuiteConfig
    from dlotk.hw.calibrate import CalibrateConfig
    from dlotk.hw.check import RigCheckConfig
    from dlotk.hw.config import RigRunConfig
    from dlotk.hw.targets import RecordTargetsConfig
    from dlotk.logs.lerobot import ExportConfig
    from dlotk.logs.ops import MergeConfig, SplitConfig
    from dlotk.models.config import FitDatasetConfig
    from dlotk.rl.export import RunExportConfig
    from dlotk.sim.collect import CollectConfig
    from dlotk.viz.config import CurriculumPlotConfig, CurvesPlotConfig, ReplayConfig

    return [
        (("collect",), CollectConfig),
        (("eval",), EvalConfig),
        (("demo",), DemoConfig),
        (("train", "model"), FitDatasetConfig),
        (("train", "export"), RunExportConfig),
        (("dataset", "suite"), SuiteConfig),
        (("dataset", "export"), ExportConfig),
        (("dataset", "merge"), MergeConfig),
        (("dataset", "split"), SplitConfig),
        (("replay",), ReplayConfig),
        (("plot", "curriculum"), CurriculumPlotConfig),
        (("plot", "curves"), CurvesPlotConfig),
        (("run",), RigRunConfig),
        (("rig", "calibrate"), CalibrateConfig),
        (("rig", "check"), RigCheckConfig),
        (("rig", "record-targets"), RecordTargetsConfig),
    ]


def test_every_declared_setting_is_an_option_of_its_command() -> None:
    from dlotk.settings import flags_of

    for path, config in _command_configs():
        opts = command_options(*path)
        flags = flags_of(config)
        assert flags, config
        for name, flag in flags.items():
            if flag.commands and path[-1] not in flag.commands:
                continue
            missing = {
                flag.name,
                *([flag.off] if flag.off else []),
                *([flag.short] if flag.short else []),
            } - opts
            assert not missing, (path, name, missing)
