"""`dlotk dataset info` and `dlotk dataset check` through typer's CliRunner, as a user runs them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dlotk.cli.dataset import app
from dlotk.logs.dataset import Dataset
from dlotk.logs.types import REWARD_TERMS
from dlotk.logs.writer import partial_path

runner = CliRunner()


def _episode(ds: Dataset, eid: str, rng: np.random.Generator, T: int = 15) -> None:
    cfg = {"seed": int(rng.integers(100)), "material": {"E": 5e6}, "init": {"kind": "random"}}
    w = ds.writer(eid, cfg)
    goal = rng.normal(size=(13, 2))
    w.reset(0.0, rng.normal(size=(13, 2)), rng.normal(size=(2, 3)), goal, 0.05)
    for k in range(T):
        w.step(
            0.05 * (k + 1),
            rng.normal(size=(13, 2)),
            rng.normal(size=(2, 3)),
            goal,
            0.05,
            rng.normal(size=(2, 3)),
            -0.05,
            dict.fromkeys(REWARD_TERMS, 0.0),
            False,
            k == T - 1,
            "rl",
        )
    w.close("time_limit")


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    ds = Dataset.create(tmp_path / "demo", {"purpose": "cli test"})
    rng = np.random.default_rng(0)
    for eid in ds.allocate_ids(3):
        _episode(ds, eid, rng)
    return ds.root


def test_info_prints_summary(dataset: Path) -> None:
    res = runner.invoke(app, ["info", str(dataset)])
    assert res.exit_code == 0, res.output
    out = res.output
    for text in (
        "episodes",
        "45",
        "/dlotk/step",
        "/dlo/shape",
        "time_limit (3)",
        "material.E",
        "seed",
        "cli test",
    ):
        assert text in out, text


def test_info_on_one_file(dataset: Path) -> None:
    res = runner.invoke(app, ["info", str(dataset / "episodes" / "ep-000001.mcap")])
    assert res.exit_code == 0, res.output
    assert "ep-000001" in res.output and "15" in res.output and "/dlotk/episode_end" in res.output


def test_check_good_dataset(dataset: Path) -> None:
    res = runner.invoke(app, ["check", str(dataset)])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("OK: 3 episode files checked")


def test_check_reports_every_bad_file(dataset: Path) -> None:
    bad = dataset / "episodes" / "ep-000001.mcap"
    data = bytearray(bad.read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 16):
        data[i] ^= 0x5A
    bad.write_bytes(bytes(data))
    partial_path(dataset / "episodes" / "ep-000009.mcap").write_bytes(b"\x89MCAP0\r\n")
    res = runner.invoke(app, ["check", str(dataset)])
    assert res.exit_code == 1
    lines = res.stdout.splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("ep-000001.mcap: corrupt")
    assert lines[1].startswith("ep-000009.mcap.partial: unfinished episode")
    one = runner.invoke(app, ["check", str(bad)])
    assert one.exit_code == 1 and one.stdout.startswith("ep-000001.mcap: corrupt")


def test_missing_path_is_one_line_error(tmp_path: Path) -> None:
    for cmd in ("info", "check"):
        res = runner.invoke(app, [cmd, str(tmp_path / "nope")])
        assert res.exit_code == 2
        assert res.stderr.strip() == f"error: {tmp_path / 'nope'}: no such file or folder; check the path"


def test_not_a_dataset_is_one_line_error(tmp_path: Path) -> None:
    res = runner.invoke(app, ["check", str(tmp_path)])
    assert res.exit_code == 2
    assert res.stderr.startswith("error: ") and "not a dlotk dataset" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("args", [["--help"], ["info", "--help"], ["check", "--help"]])
def test_help_has_an_example(args: list[str]) -> None:
    res = runner.invoke(app, args)
    assert res.exit_code == 0
    assert "Example" in res.output and "dlotk dataset" in res.output
