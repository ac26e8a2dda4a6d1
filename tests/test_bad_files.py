"""Bad files, as a user meets them: goal files that do not load, truncated episodes, wrong paths.

Every command gives one `error:` line naming the file (exit 2); a truncated episode gets the
same reason from every command; a dataset with an unreadable file is never read around
silently, except with --skip-bad, which names each file it leaves out.
"""

from __future__ import annotations

import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import invoke, one_line_error
from test_logs import make_episode

from dlotk.errors import DataError, GoalError
from dlotk.logs.dataset import Dataset
from dlotk.logs.reader import episode_info, read_episode
from dlotk.logs.writer import write_episode
from dlotk.sim.bank import datasets_dir
from dlotk.sim.shapes import load_goals, straight_shape

TRUNCATED = re.compile(r"truncated \((\d+) of (\d+) bytes readable")


# ---------------------------------------------------------------------- goal files


def _bad_goal_files(tmp_path: Path) -> dict[str, Path]:
    good = np.stack([straight_shape(0.5)])
    files = {}
    files["empty"] = tmp_path / "empty.npy"
    files["empty"].write_bytes(b"")
    np.save(tmp_path / "whole.npy", good)
    files["truncated"] = tmp_path / "truncated.npy"
    files["truncated"].write_bytes((tmp_path / "whole.npy").read_bytes()[:100])
    files["pickled"] = tmp_path / "pickled.npy"
    np.save(files["pickled"], np.array([{"x": 1}], dtype=object), allow_pickle=True)
    files["strings"] = tmp_path / "strings.npy"
    np.save(files["strings"], np.full((1, 13, 2), "a"))
    files["npz"] = tmp_path / "archive.npy"
    with open(files["npz"], "wb") as f:
        np.savez(f, goals=good)
    files["pickle"] = tmp_path / "plain_pickle.npy"
    files["pickle"].write_bytes(pickle.dumps(good))
    files["binary_csv"] = tmp_path / "binary.csv"
    files["binary_csv"].write_bytes(b"\xff\xfe\x00\x81" * 20)
    return files


def test_every_broken_goal_file_is_one_goal_error_naming_it(tmp_path: Path) -> None:
    for kind, path in _bad_goal_files(tmp_path).items():
        with pytest.raises(GoalError) as info:
            load_goals(path, 0.5)
        msg = str(info.value)
        assert str(path) in msg and "\n" not in msg, (kind, msg)


@pytest.mark.parametrize("kind", ["empty", "npz"])
def test_collect_and_eval_with_a_broken_goal_file_say_so_in_one_line(tmp_path: Path, kind: str) -> None:
    path = _bad_goal_files(tmp_path)[kind]
    # Not Click's bare "Aborted." (exit 1), which is what an EOFError from np.load became.
    res = invoke(
        "collect", "--goals", str(path), "--episodes", "1", "--steps", "2", "-q", "--out", str(tmp_path / "c")
    )
    one_line_error(res, str(path))
    assert "Aborted" not in res.output
    res = invoke("eval", "-c", "servo", "--suite", str(path), "-q", "--out", str(tmp_path / "e"))
    one_line_error(res, str(path))


# ---------------------------------------------------------------------- truncated episodes


def _dataset(root: Path, n: int = 3, T: int = 30) -> Dataset:
    ds = Dataset.create(root)
    rng = np.random.default_rng(5)
    for eid in ds.allocate_ids(n):
        write_episode(
            ds.writer(eid, {"seed": 1306512345 + int(rng.integers(1 << 30))}), make_episode(rng, T, eid)
        )
    return ds


def _truncate(path: Path, keep: float = 0.6) -> tuple[int, int]:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return int(len(data) * keep), len(data)


def test_a_truncated_episode_gets_one_reason_from_every_reader(tmp_path: Path) -> None:
    ds = _dataset(tmp_path / "d")
    bad = ds.episode_path("ep-000001")
    size, _ = _truncate(bad)
    reasons = []
    for read in (read_episode, episode_info):
        with pytest.raises(DataError) as info:
            read(bad)
        reasons.append(str(info.value).removeprefix(f"{bad}: "))
    assert reasons[0] == reasons[1]
    m = TRUNCATED.match(reasons[0])
    assert m and int(m.group(2)) == size and 0 < int(m.group(1)) <= size, reasons[0]
    reason = reasons[0]

    check = invoke("dataset", "check", str(ds.root))
    assert check.exit_code == 1 and f"ep-000001.mcap: {reason}" in check.output
    one = invoke("dataset", "check", str(bad))
    assert one.exit_code == 1 and reason in one.output
    other = _dataset(tmp_path / "o", n=1)
    for args in (
        ("dataset", "merge", str(ds.root), str(other.root), "--out", str(tmp_path / "m")),
        ("train", "model", str(ds.root), "--out", str(tmp_path / "t"), "-q"),
        ("replay", str(ds.root), "--out", str(tmp_path / "r.rrd")),
        ("dataset", "export", str(ds.root), "--out", str(tmp_path / "x"), "-q"),
    ):
        res = invoke(*args)
        one_line_error(res, f"ep-000001.mcap: {reason}")
        assert "--skip-bad" in res.output, args
    # Where the command has no --skip-bad, the error does not offer it.
    res = invoke(
        "dataset",
        "split",
        str(ds.root),
        "--ratios",
        "1,1",
        "--out",
        str(tmp_path / "s1"),
        "--out",
        str(tmp_path / "s2"),
    )
    one_line_error(res, reason)
    assert "--skip-bad" not in res.output
    assert (
        not (tmp_path / "m").exists() and not (tmp_path / "r.rrd").exists() and not (tmp_path / "x").exists()
    )


def test_skip_bad_names_what_it_leaves_out(tmp_path: Path) -> None:
    ds = _dataset(tmp_path / "d", n=4)
    _truncate(ds.episode_path("ep-000002"))
    other = _dataset(tmp_path / "o", n=1)

    res = invoke("replay", str(ds.root), "--out", str(tmp_path / "r.rrd"), "--skip-bad")
    assert res.exit_code == 0, res.output
    assert "warning: skipped" in res.output and "ep-000002.mcap" in res.output
    assert "(3 episodes)" in res.output

    res = invoke("dataset", "export", str(ds.root), "--out", str(tmp_path / "x"), "--skip-bad", "-q")
    assert res.exit_code == 0, res.output
    assert res.output.count("warning: skipped") == 1 and "ep-000002.mcap" in res.output
    assert "3 episodes" in res.output

    res = invoke(
        "dataset", "merge", str(ds.root), str(other.root), "--out", str(tmp_path / "m"), "--skip-bad"
    )
    assert res.exit_code == 0, res.output
    assert "ep-000002.mcap" in res.output
    assert len(Dataset.open(tmp_path / "m")) == 4


def _goal_dataset(root: Path, n: int = 3) -> Dataset:
    """A dataset of n shipped diverse shapes (their final shapes are reachable targets)."""
    src = datasets_dir() / "diverse_shapes"
    ds = Dataset.create(root)
    for eid in Dataset.open(src).episode_ids()[:n]:
        shutil.copy(src / "episodes" / f"{eid}.mcap", ds.episode_path(eid))
    return Dataset.open(root)


def test_eval_on_a_dataset_suite_refuses_or_skips_a_truncated_episode(tmp_path: Path) -> None:
    ds = _goal_dataset(tmp_path / "goals")
    eid = ds.episode_ids()[1]
    _truncate(ds.episode_path(eid))
    base = [
        "eval",
        "-c",
        "servo",
        "--suite",
        str(ds.root),
        "--max-steps",
        "2",
        "--workers",
        "1",
        "--no-plots",
        "--no-replay",
        "-q",
    ]
    res = invoke(*base, "--out", str(tmp_path / "e1"))
    one_line_error(res, f"{eid}.mcap: truncated")
    assert "--skip-bad" in res.output
    res = invoke(*base, "--skip-bad", "--out", str(tmp_path / "e2"))
    assert res.exit_code == 0, res.output
    assert f"warning: skipped {ds.episode_path(eid)}" in res.output
    assert len(Dataset.find(tmp_path / "e2")) == 2
    # collect --goals has no --skip-bad: it refuses, without offering it.
    res = invoke(
        "collect",
        "--goals",
        str(ds.root),
        "--episodes",
        "1",
        "--steps",
        "2",
        "-q",
        "--out",
        str(tmp_path / "c"),
    )
    one_line_error(res, f"{eid}.mcap: truncated")
    assert "--skip-bad" not in res.output


# ---------------------------------------------------------------------- the user's language


def test_not_a_dataset_speaks_of_commands_not_the_python_api(tmp_path: Path) -> None:
    (tmp_path / "stuff").mkdir()
    res = invoke("dataset", "info", str(tmp_path / "stuff"))
    one_line_error(res, "not a dlotk dataset")
    assert "Dataset.create" not in res.output and "dlotk collect --out" in res.output


def test_train_model_on_an_episode_file_says_it_is_a_file(tmp_path: Path) -> None:
    ds = _dataset(tmp_path / "d", n=1)
    fake = tmp_path / "fake.mcap"
    fake.write_bytes(b"not an episode")
    res = invoke("train", "model", str(fake), "--out", str(tmp_path / "m"), "-q")
    one_line_error(res, "is a file, not a dataset folder")
    assert "does not exist" not in res.output
    res = invoke("train", "model", str(ds.episode_path("ep-000000")), "--out", str(tmp_path / "m"), "-q")
    one_line_error(res, f"the folder above its episodes/ folder: {ds.root}")


# ---------------------------------------------------------------------- dataset info and output folders


def test_info_prints_integer_seeds_as_integers(tmp_path: Path) -> None:
    ds = _dataset(tmp_path / "d", n=3)
    seeds = sorted(int(e["config"]["seed"]) for e in ds.entries().values())
    res = invoke("dataset", "info", str(ds.root))
    assert res.exit_code == 0, res.output
    assert f"{seeds[0]} .. {seeds[-1]} (3 distinct)" in res.output
    assert "e+09" not in res.output


def test_info_check_and_replay_accept_an_output_folder(tmp_path: Path) -> None:
    out = tmp_path / "run"
    ds = _dataset(out / "episodes", n=2)
    (out / "results.md").write_text("| a |\n")
    info = invoke("dataset", "info", str(out))
    assert info.exit_code == 0 and str(ds.root) in "".join(info.output.split()), info.output  # rich wraps it
    check = invoke("dataset", "check", str(out))
    assert check.exit_code == 0 and "OK: 2 episode files" in check.output, check.output
    res = invoke("replay", str(out), "--out", str(tmp_path / "r.rrd"))
    assert res.exit_code == 0 and "(2 episodes)" in res.output, res.output
    # Commands that write into a dataset never look inside another folder.
    with pytest.raises(DataError, match="not a dlotk dataset"):
        Dataset.open(out)


def test_an_episode_path_one_episodes_short_names_the_real_one(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    ds = _dataset(out / "episodes", n=1)
    res = invoke("dataset", "info", str(out / "episodes" / "ep-000000.mcap"))
    one_line_error(res, f"in {ds.root / 'episodes'}")


def test_replay_of_named_episodes_ignores_a_bad_other_and_names_a_bad_chosen_one(tmp_path: Path) -> None:
    ds = _dataset(tmp_path / "d", n=3)
    _truncate(ds.episode_path("ep-000001"))
    res = invoke("replay", str(ds.root), "-e", "ep-000002", "--out", str(tmp_path / "a.rrd"))
    assert res.exit_code == 0 and "(1 episode)" in res.output, res.output
    res = invoke("replay", str(ds.root), "-e", "ep-000001", "--out", str(tmp_path / "b.rrd"))
    one_line_error(res, "ep-000001.mcap: truncated")


def test_opening_a_damaged_dataset_changes_nothing_on_disk(tmp_path: Path) -> None:
    # Every open of a dataset with an unreadable file rewrote index.jsonl (and dropped the bad
    # file's entry), so read-only and refused commands touched the dataset they read.
    ds = _dataset(tmp_path / "d")
    victim = ds.episode_path(ds.episode_ids()[1])
    whole = victim.read_bytes()
    _truncate(victim)
    index = ds.root / "index.jsonl"
    before = (index.read_bytes(), index.stat().st_mtime_ns)
    for _ in range(2):
        again = Dataset.open(ds.root)
        assert len(again) == 2 and victim.name in again.unreadable()
        assert invoke("dataset", "info", str(ds.root)).exit_code == 0
    assert (index.read_bytes(), index.stat().st_mtime_ns) == before
    # The file restored, the dataset is whole again, with its recorded entry.
    victim.write_bytes(whole)
    restored = Dataset.open(ds.root)
    assert len(restored) == 3 and not restored.unreadable()
