"""Dataset cards and merge / split / filter (dlotk.logs.card, dlotk.logs.ops, `dlotk dataset ...`)."""

from __future__ import annotations

import hashlib
import math
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from dlotk.cli.dataset import app
from dlotk.errors import DataError
from dlotk.logs import dataset as dataset_mod
from dlotk.logs.card import CARD, dump_front_matter, parse_front_matter, read_card
from dlotk.logs.dataset import Dataset
from dlotk.logs.ops import filter_dataset, merge, select, split
from dlotk.logs.types import REWARD_TERMS

runner = CliRunner()


def _env(young: float = 5e6, imperfection: float | None = None) -> dict[str, Any]:
    material: dict[str, Any] = {"young": young, "length": 0.5, "diameter": 0.01}
    if imperfection is not None:  # None: a file written before the field existed
        material["imperfection"] = imperfection
    return {
        "material": material,
        "boxes": [{"x": [-0.4, -0.05], "y": [-0.2, 0.2]}, {"x": [0.05, 0.4], "y": [-0.2, 0.2]}],
        "max_step_pos": 0.01,
        "max_step_yaw": 0.05,
        "timestep": 0.002,
        "substeps": 100,
        "init": "straight",
        "reward": {"success_threshold": 0.02},
    }


def _episode(
    ds: Dataset, eid: str, rng: np.random.Generator, cfg: dict[str, Any], end: str, err: float
) -> None:
    w = ds.writer(eid, cfg)
    goal = rng.normal(size=(13, 2))
    w.reset(0.0, rng.normal(size=(13, 2)), rng.normal(size=(2, 3)), goal, 0.05)
    for k in range(4):
        w.step(
            0.05 * (k + 1),
            rng.normal(size=(13, 2)),
            rng.normal(size=(2, 3)),
            goal,
            err,
            rng.normal(size=(2, 3)),
            -0.05,
            dict.fromkeys(REWARD_TERMS, 0.0),
            False,
            k == 3,
            "rl",
        )
    w.close(end)


def _make(
    root: Path, n: int = 6, young: float = 5e6, seed: int = 0, imperfection: float | None = None
) -> Path:
    ds = Dataset.create(root, {"created_by": "test"})
    rng = np.random.default_rng(seed)
    for j, eid in enumerate(ds.allocate_ids(n)):
        cfg = {
            "command": "dlotk eval",
            "seed": 100 + j,
            "init": "diverse" if j % 2 else "straight",
            "controller": "two-stage" if j % 3 == 0 else "mpc",
            "env": _env(young, imperfection),
        }
        _episode(ds, eid, rng, cfg, "success" if j == 1 else "time_limit", 0.01 if j in (1, 4) else 0.1)
    return root


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and ".cache" not in p.parts
    }


def _valid(root: Path) -> Dataset:
    ds = Dataset.open(root)
    assert ds.check().ok, ds.check().problems
    assert read_card(root)["episodes"] == len(ds)
    return ds


@pytest.fixture
def src(tmp_path: Path) -> Path:
    return _make(tmp_path / "a")


def test_front_matter_round_trip() -> None:
    data = {
        "name": "x: y",
        "n": 3,
        "f": 5e-06,
        "big": 1e20,
        "neg": -0.5,
        "t": True,
        "none": None,
        "inf": math.inf,
        "list": [1, "a, b", 2.5, [0.1, 0.2]],
        "empty": {},
        "quote": 'say "hi"\nnext',
        "nested": {"a": {"b": 1.0, "weird key": "v"}, "c": []},
    }
    text = f"---\n{dump_front_matter(data)}\n---\n\nbody\n"
    assert parse_front_matter(text) == data
    assert "5.0e-06" in text  # a float YAML 1.1 readers read as a float
    with pytest.raises(DataError, match="front matter"):
        parse_front_matter("# no card\n")


def test_card_on_create_and_current_after_episodes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ds = Dataset.create(tmp_path / "d", {"description": "A tiny test set."})
    card = read_card(ds.root)
    assert card["episodes"] == 0 and card["name"] == "d" and card["schema_version"] == 1
    monkeypatch.setattr(dataset_mod, "CARD_INTERVAL_S", 0.0)  # every append rewrites it
    rng = np.random.default_rng(0)
    cfg = {"init": "straight", "explorer": "scripted", "seed": 3, "env": _env()}
    for eid in ds.allocate_ids(2):
        _episode(ds, eid, rng, cfg, "time_limit", 0.1)
    card = read_card(ds.root)
    assert card["episodes"] == 2 and card["steps"] == 8
    assert card["material"]["young"] == 5e6 and card["setup"]["box_1"]["x"] == [0.05, 0.4]
    assert card["initial_conditions"]["init"] == "straight"
    assert card["produced_by"]["explorers"] == "scripted"
    text = (ds.root / CARD).read_text()
    assert "A tiny test set." in text and "Dataset.open" in text and "dlotk replay" in text


def test_card_rate_limited_then_flushed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ds = Dataset.create(tmp_path / "d")
    monkeypatch.setattr(dataset_mod, "CARD_INTERVAL_S", 3600.0)
    rng = np.random.default_rng(0)
    (eid,) = ds.allocate_ids(1)
    _episode(ds, eid, rng, {"env": _env()}, "time_limit", 0.1)
    assert read_card(ds.root)["episodes"] == 0  # skipped: written less than an interval ago
    dataset_mod.flush_cards()  # what runs at exit
    assert read_card(ds.root)["episodes"] == 1


def test_card_failure_never_loses_an_episode(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ds = Dataset.create(tmp_path / "d")
    monkeypatch.setattr(dataset_mod, "CARD_INTERVAL_S", 0.0)

    def boom(*a: Any, **k: Any) -> Any:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr("dlotk.logs.card.build_card", boom)
    (eid,) = ds.allocate_ids(1)
    with pytest.warns(UserWarning, match="could not write the dataset card"):
        _episode(ds, eid, np.random.default_rng(0), {"env": _env()}, "time_limit", 0.1)
    assert Dataset.open(ds.root).episode_ids() == [eid]


def test_collect_leaves_a_current_card(tmp_path: Path) -> None:
    from dlotk.sim.collect import CollectConfig, collect

    collect(CollectConfig(out=tmp_path / "c", episodes=3, steps=5, workers=1))
    dataset_mod.flush_cards()
    card = _valid(tmp_path / "c") and read_card(tmp_path / "c")
    assert card["episodes"] == 3 and card["steps"] == 15
    assert card["produced_by"]["commands"] == "dlotk collect"
    assert card["material"]["young"] == 5e6 and "mujoco_versions" in card["produced_by"]
    assert card["setup"]["shape_bank"] is None  # unset, not the string "None"


def test_collect_card_has_the_command_that_makes_it_again(tmp_path: Path) -> None:
    from dlotk.sim.collect import CollectConfig, collect

    out = tmp_path / "c"
    collect(CollectConfig(out=out, episodes=2, steps=4, seed=7, workers=1, visuals=False))
    dataset_mod.flush_cards()
    line = read_card(out)["produced_by"]["command_lines"]
    assert (
        line
        == f"dlotk collect --episodes 2 --steps 4 --init straight --explorer scripted --seed 7 --no-visuals --out {out}"
    )
    assert f"Command: {line}" in (out / CARD).read_text()


def test_shipped_suite_card_names_its_command_seed_and_tags(tmp_path: Path) -> None:
    root = tmp_path / "eval_diverse"
    shutil.copytree(Path(__file__).parents[1] / "datasets" / "eval_diverse", root)
    assert runner.invoke(app, ["card", str(root)]).exit_code == 0
    card = read_card(root)
    assert card["produced_by"]["seeds"] == 20261214
    assert "--seed 20261214" in card["produced_by"]["command_lines"]
    assert card["suite"] == {
        "kind": "diverse",
        "cases": 50,
        "opposite_curvature_tagged": 14,
        "seed": 20261214,
    }
    assert card["initial_conditions"]["opposite_curvature_forced"] == {"False": 38, "True": 12}


def test_merge_renumbers_and_keeps_sources(tmp_path: Path, src: Path) -> None:
    b = _make(tmp_path / "b", n=3, seed=1)
    before = _hashes(src), _hashes(b)
    res = merge([src, b], tmp_path / "m")
    assert (_hashes(src), _hashes(b)) == before
    m = _valid(tmp_path / "m")
    assert len(m) == 9 and res.episodes == 9 and len(res.renamed) == 3
    for new, (s, old) in res.renamed.items():
        assert Path(s) == b
        assert m.read(new).episode_id == new
        np.testing.assert_array_equal(m.read(new).X, Dataset.open(b).read(old).X)
    # episodes kept under their id are the same bytes
    assert (src / "episodes/ep-000002.mcap").read_bytes() == (m.root / "episodes/ep-000002.mcap").read_bytes()
    assert read_card(m.root)["origin"].startswith("origin.json")
    rewritten = m.root / f"episodes/{next(iter(res.renamed))}.mcap"
    rc = subprocess.run(
        ["rerun", "mcap", "check", str(rewritten)], capture_output=True, text=True, timeout=60
    )
    assert rc.returncode == 0, rc.stdout + rc.stderr


def test_dataset_ops_write_into_an_existing_empty_folder(tmp_path: Path, src: Path) -> None:
    # The output contract: a new *or empty* folder (merge, split and filter refused an empty one).
    b = _make(tmp_path / "b", n=3, seed=1)
    outs = [tmp_path / n for n in ("m", "p", "q", "f")]
    for o in outs:
        o.mkdir()
    assert len(_valid(merge([src, b], outs[0]).out)) == len(Dataset.open(src)) + 3
    parts = split(src, [0.5, 0.5], outs[1:3], seed=0)
    assert sum(len(_valid(p.out)) for p in parts) == len(Dataset.open(src))
    assert len(_valid(filter_dataset(src, ["init=diverse"], outs[3]).out)) == 3


def test_merge_refuses_different_material(tmp_path: Path, src: Path) -> None:
    b = _make(tmp_path / "b", n=2, young=1e7)
    with pytest.raises(
        DataError, match=r"cannot merge .*a and .*b: env.material.young is 5000000.0 vs 10000000.0"
    ):
        merge([src, b], tmp_path / "m")
    assert not (tmp_path / "m").exists()
    assert len(_valid(merge([src, b], tmp_path / "m2", allow_mixed=True).out)) == 8


def test_merge_reads_a_material_field_a_file_lacks_as_what_it_meant(tmp_path: Path, src: Path) -> None:
    # Files written before MaterialParams.imperfection existed simulated the straight chain
    # (imperfection 0): they merge with files that say 0, not with the buckling DLO's.
    bowed = _make(tmp_path / "bowed", n=2, imperfection=1e-5)
    with pytest.raises(DataError, match=r"env.material.imperfection is 0.0 vs 1e-05"):
        merge([src, bowed], tmp_path / "m")
    straight = _make(tmp_path / "straight", n=2, imperfection=0.0)
    assert len(_valid(merge([src, straight], tmp_path / "m2").out)) == 8


def test_split_deterministic_disjoint_complete(tmp_path: Path, src: Path) -> None:
    before = _hashes(src)
    parts = split(src, [0.5, 0.34, 0.16], [tmp_path / "p0", tmp_path / "p1", tmp_path / "p2"], seed=3)
    ids = [set(_valid(p.out).episode_ids()) for p in parts]
    assert [len(s) for s in ids] == [3, 2, 1]
    assert set().union(*ids) == set(Dataset.open(src).episode_ids()) and sum(map(len, ids)) == 6
    again = split(src, [5, 3.4, 1.6], [tmp_path / "q0", tmp_path / "q1", tmp_path / "q2"], seed=3)
    assert [set(Dataset.open(p.out).episode_ids()) for p in again] == ids
    assert _hashes(src) == before
    with pytest.raises(DataError, match="would be empty"):
        split(src, [0.99, 0.01], [tmp_path / "r0", tmp_path / "r1"])
    with pytest.raises(ValueError, match="positive"):
        split(src, [1, -1], [tmp_path / "r0", tmp_path / "r1"])


def test_filter_by_init_end_reason_controller(tmp_path: Path, src: Path) -> None:
    entries = Dataset.open(src).entries()
    assert select(entries, ["init=diverse"]) == ["ep-000001", "ep-000003", "ep-000005"]
    assert select(entries, ["end_reason=success"]) == ["ep-000001"]
    assert select(entries, ["controller=two-stage", "init!=diverse"]) == ["ep-000000"]
    assert select(entries, ["success=true"]) == ["ep-000001", "ep-000004"]
    assert select(entries, ["config.seed=102"]) == ["ep-000002"]
    res = filter_dataset(src, ["controller=mpc"], tmp_path / "f")
    assert _valid(res.out).episode_ids() == ["ep-000001", "ep-000002", "ep-000004", "ep-000005"]
    with pytest.raises(ValueError, match="valid keys: init, controller"):
        select(entries, ["colour=red"])


def _cli(*args: str) -> Any:
    return runner.invoke(app, [str(a) for a in args])


def test_cli_card_merge_split_filter(tmp_path: Path, src: Path) -> None:
    (src / CARD).unlink()
    res = _cli("card", src)
    assert res.exit_code == 0 and "6 episodes" in res.output and read_card(src)["episodes"] == 6
    b = _make(tmp_path / "b", n=2, seed=1)
    res = _cli("merge", src, b, "--out", tmp_path / "m")
    assert res.exit_code == 0, res.output
    assert "merged" in res.output and "ep-000006 <-" in res.output
    res = _cli(
        "split", tmp_path / "m", "--ratios", "0.75,0.25", "--out", tmp_path / "t", "--out", tmp_path / "v"
    )
    assert res.exit_code == 0, res.output
    assert len(Dataset.open(tmp_path / "t")) == 6 and len(Dataset.open(tmp_path / "v")) == 2
    res = _cli(
        "filter", src, "--where", "init=diverse", "--where", "end_reason=time_limit", "--out", tmp_path / "f"
    )
    assert res.exit_code == 0, res.output
    assert Dataset.open(tmp_path / "f").episode_ids() == ["ep-000003", "ep-000005"]
    for cmd in ("card", "merge", "split", "filter"):
        help_text = _cli(cmd, "--help").output
        assert "Examples" in help_text, cmd


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["card", "{tmp}/nope"], "no such folder"),
        (["merge", "{a}", "{tmp}/nope", "--out", "{tmp}/m"], "no such folder"),
        (["merge", "{a}", "{b7}", "--out", "{tmp}/m"], "env.material.young"),
        (["merge", "{a}", "{a}", "--out", "{tmp}/m"], "given twice"),
        (["merge", "{a}", "{b7}", "--out", "{a}"], "not the output of dlotk dataset merge"),
        (["split", "{a}", "--ratios", "0.8,x", "--out", "{tmp}/p", "--out", "{tmp}/q"], "expected numbers"),
        (["split", "{a}", "--ratios", "0.8,0.2", "--out", "{tmp}/p"], "one output folder per ratio"),
        (["split", "{a}", "--ratios", "1", "--out", "{tmp}/p"], "at least two ratios"),
        (["filter", "{a}", "--where", "colour=red", "--out", "{tmp}/f"], "valid keys"),
        (["filter", "{a}", "--where", "init", "--out", "{tmp}/f"], "KEY=VALUE"),
        (["filter", "{a}", "--where", "init=upside-down", "--out", "{tmp}/f"], "no episode matches"),
        (
            ["filter", "{a}", "--where", "init=diverse", "--out", "{a}"],
            "not the output of dlotk dataset filter",
        ),
    ],
)
def test_cli_bad_input(tmp_path: Path, src: Path, args: list[str], message: str) -> None:
    b7 = tmp_path / "b7"
    if "{b7}" in args:
        _make(b7, n=1, young=1e7)
    res = _cli(*(a.format(tmp=tmp_path, a=src, b7=b7) for a in args))
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], res.output


def test_shipped_cards_match(tmp_path: Path) -> None:
    """The committed cards of the shipped datasets are what `dlotk dataset card` writes."""
    root = Path(__file__).resolve().parents[1] / "datasets"
    for name in ("diverse_shapes", "eval_straight", "eval_diverse"):
        copy = tmp_path / name
        shutil.copytree(root / name, copy, ignore=shutil.ignore_patterns(".cache"))
        Dataset.open(copy).write_card()
        assert (copy / CARD).read_text() == (root / name / CARD).read_text(), name
