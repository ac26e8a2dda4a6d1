"""`dlotk dataset export --format lerobot` and `dlotk dataset import`: layout, rerun's reader, round trip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from dlotk.cli.dataset import app as dataset_app
from dlotk.cli.main import app as main_app
from dlotk.logs import lerobot
from dlotk.logs.dataset import Dataset
from dlotk.logs.lerobot import VIDEO_KEY, export_lerobot, import_lerobot

runner = CliRunner()
SHIPPED = Path(__file__).resolve().parents[1] / "datasets" / "eval_straight"


def _ok(app: object, *args: str) -> str:
    res = runner.invoke(app, list(args))  # type: ignore[arg-type]
    assert res.exit_code == 0, res.output
    return res.output


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "col"
    _ok(main_app, "collect", "--episodes", "4", "--steps", "5", "--workers", "1", "--out", str(out))
    return out


@pytest.fixture(scope="module")
def twin(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("twin") / "run"
    _ok(
        main_app,
        "run",
        "--rig",
        "sim-twin",
        "--target",
        "straight",
        "--cases",
        "1",
        "--max-steps",
        "3",
        "--out",
        str(out),
    )
    return out / "episodes"


def _assert_same(a: Dataset, b: Dataset) -> None:
    assert a.episode_ids() == b.episode_ids()
    for eid in a.episode_ids():
        x, y = a.read(eid), b.read(eid)
        for f in ("t", "X", "r", "goal", "error", "dr", "reward", "terminated", "truncated"):
            assert np.array_equal(getattr(x, f), getattr(y, f)), (eid, f)  # float64: bit-exact
        assert x.terms.keys() == y.terms.keys()
        assert all(np.array_equal(x.terms[k], y.terms[k]) for k in x.terms)
        assert (x.stage, x.config, x.end_reason) == (y.stage, y.config, y.end_reason)


def test_layout_and_info_follow_lerobot_v3(sim: Path, tmp_path: Path) -> None:
    out = tmp_path / "lr"
    rep = export_lerobot(sim, out)
    src = Dataset.open(sim)
    n_frames = src.info().steps + len(src)
    assert (rep.episodes, rep.frames, rep.videos) == (4, n_frames, 0)
    for rel in (
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ):
        assert (out / rel).is_file(), rel
    info = json.loads((out / "meta/info.json").read_text())
    for key in (
        "codebase_version",
        "robot_type",
        "total_episodes",
        "total_frames",
        "total_tasks",
        "chunks_size",
        "data_files_size_in_mb",
        "video_files_size_in_mb",
        "fps",
        "splits",
        "data_path",
        "video_path",
        "features",
    ):
        assert key in info, key
    assert info["codebase_version"] == "v3.0" and info["fps"] == 5
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (4, n_frames, 1)
    assert info["video_path"] is None and "no camera frames" in info["dlotk"]["video"]
    feats = info["features"]
    assert feats["observation.state"]["shape"] == [32]
    assert feats["observation.state"]["names"][:3] == ["kp0_x", "kp0_y", "kp1_x"]
    assert feats["observation.state"]["names"][26:] == [
        "left_x",
        "left_y",
        "left_yaw",
        "right_x",
        "right_y",
        "right_yaw",
    ]
    assert feats["action"]["names"] == [
        "left_dx",
        "left_dy",
        "left_dyaw",
        "right_dx",
        "right_dy",
        "right_dyaw",
    ]
    for key, f in feats.items():
        assert set(f) >= {"dtype", "shape", "names"}, key
        if f["names"] is not None:
            assert len(f["names"]) == f["shape"][0], key

    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert set(data.column_names) == {k for k, f in feats.items() if f["dtype"] != "video"}
    assert data.num_rows == n_frames
    assert data.column("index").to_pylist() == list(range(n_frames))
    assert data.schema.field("observation.state").type.list_size == 32
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == [0, 1, 2, 3]
    assert eps[0]["tasks"] == ["shape control: straight start"]
    assert eps[-1]["dataset_to_index"] == n_frames
    assert sum(e["length"] for e in eps) == n_frames
    assert json.loads(eps[1]["dlotk/config_json"]) == src.read(src.episode_ids()[1]).config
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "task": "shape control: straight start"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats["observation.state"]) == {"min", "max", "mean", "std", "count"}
    assert stats["action"]["count"] == [n_frames] and len(stats["action"]["mean"]) == 6

    # Frame k = observation k and the action after it; the last frame has none.
    ep = src.read(src.episode_ids()[0])
    first = data.slice(0, ep.n_steps + 1).to_pydict()
    assert np.array_equal(np.array(first["action"][:-1]), ep.dr.reshape(-1, 6))
    assert first["action"][-1] == [0.0] * 6 and first["action.valid"] == [True] * ep.n_steps + [False]
    assert first["next.done"] == [False] * (ep.n_steps - 1) + [True, True]
    assert np.array_equal(first["next.reward"][:-1], ep.reward)


def test_rerun_lerobot_reader_loads_every_frame(sim: Path, tmp_path: Path) -> None:
    import rerun.experimental as rre

    out = tmp_path / "lr"
    export_lerobot(sim, out)
    reader = rre.LeRobotReader(out)
    assert reader.version == "v3" and reader.episodes() == [0, 1, 2, 3]
    lengths = [
        e["length"] for e in pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    ]
    for ep, n in zip(reader.episodes(), lengths, strict=True):
        rows = {c.entity_path: c.num_rows for c in reader.stream(ep) if not c.is_static and c.num_rows}
        for entity in ("/observation.state", "/observation.goal", "/action", "/next.reward", "/task"):
            assert rows[entity] == n, (ep, entity)


def test_round_trip_is_bit_exact(sim: Path, tmp_path: Path) -> None:
    export_lerobot(sim, tmp_path / "lr")
    back = import_lerobot(tmp_path / "lr", tmp_path / "back")
    assert back.check().ok
    _assert_same(Dataset.open(sim), back)


def test_twin_camera_frames_become_video(twin: Path, tmp_path: Path) -> None:
    import rerun.experimental as rre

    out = tmp_path / "lr"
    rep = export_lerobot(twin, out)
    assert rep.videos == 1
    info = json.loads((out / "meta/info.json").read_text())
    vid = info["features"][VIDEO_KEY]
    assert vid["dtype"] == "video" and vid["info"]["video.codec"] == "vp9" and vid["shape"][2] == 3
    mp4 = out / info["video_path"].format(video_key=VIDEO_KEY, chunk_index=0, file_index=0)
    assert mp4.is_file()
    n = info["total_frames"]
    assert len(lerobot._read_video(mp4)) == n
    reader = rre.LeRobotReader(out)
    samples = sum(
        c.num_rows
        for c in reader.stream(0)
        if c.entity_path == f"/{VIDEO_KEY}" and not c.is_static and "VideoStream:sample" in str(c.format())
    )
    assert samples == n
    back = import_lerobot(out, tmp_path / "back")
    assert back.check().ok
    _assert_same(Dataset.open(twin), back)
    assert back.entries()[back.episode_ids()[0]]["messages"]["/camera/image"] == n
    stats = json.loads((out / "meta/stats.json").read_text())
    assert np.array(stats[VIDEO_KEY]["mean"]).shape == (3, 1, 1)


def test_cli_export_and_import(sim: Path, tmp_path: Path) -> None:
    out = _ok(dataset_app, "export", str(sim), "--format", "lerobot", "--out", str(tmp_path / "lr"), "-q")
    assert "4 episodes" in out and "LeRobot v3.0" in out
    out = _ok(dataset_app, "import", str(tmp_path / "lr"), "--out", str(tmp_path / "back"), "-q")
    assert "4 episodes" in out and "20 steps" in out
    assert _ok(dataset_app, "check", str(tmp_path / "back")).startswith("OK: 4 episode files")


def _error(*args: str) -> str:
    res = runner.invoke(dataset_app, list(args))
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    return lines[0]


def test_bad_inputs_are_one_line_errors(sim: Path, tmp_path: Path) -> None:
    nope = tmp_path / "nope"
    assert "no such file or folder" in _error("export", str(nope), "--out", str(tmp_path / "x"))
    assert "--format 'hdf5' is not one of lerobot" in _error(
        "export", str(sim), "--format", "hdf5", "--out", str(tmp_path / "x")
    )
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "f").write_text("x")
    assert "not made by dlotk" in _error("export", str(sim), "--out", str(busy))
    assert "not a dlotk dataset" in _error("export", str(tmp_path / "busy"), "--out", str(tmp_path / "x"))
    assert "no such file or folder" in _error("import", str(nope), "--out", str(tmp_path / "y"))
    assert "not a LeRobot v3 dataset" in _error("import", str(sim), "--out", str(tmp_path / "y"))
    v2 = tmp_path / "v2" / "meta"
    v2.mkdir(parents=True)
    (v2 / "info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    assert "codebase_version 'v2.1'" in _error("import", str(v2.parent), "--out", str(tmp_path / "y"))
    (v2 / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "features": {}}))
    assert "exported by dlotk (no dlotk record" in _error(
        "import", str(v2.parent), "--out", str(tmp_path / "y")
    )
    export_lerobot(sim, tmp_path / "lr")
    assert "not made by dlotk" in _error("import", str(tmp_path / "lr"), "--out", str(busy))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


@pytest.mark.parametrize("cmd", ["export", "import"])
def test_help_has_examples(cmd: str) -> None:
    out = _ok(dataset_app, cmd, "--help")
    assert "Examples" in out and f"dlotk dataset {cmd}" in out


@pytest.mark.skipif(not SHIPPED.exists(), reason="shipped dataset not present")
def test_shipped_eval_straight_exports_and_round_trips(tmp_path: Path) -> None:
    rep = export_lerobot(SHIPPED, tmp_path / "lr")
    src = Dataset.open(SHIPPED)
    assert (rep.episodes, rep.frames) == (len(src), src.info().steps + len(src))  # 50 episodes, 1999 frames
    _assert_same(src, import_lerobot(tmp_path / "lr", tmp_path / "back"))


def test_episodes_recorded_before_the_unsafe_term_round_trip_as_they_were(tmp_path: Path) -> None:
    # REWARD_TERMS gained "unsafe"; an episode written before it keeps its three terms through
    # export and import (the export records each episode's terms), and a new one keeps four.
    from test_logs import make_episode

    from dlotk.logs.writer import write_episode

    src = Dataset.create(tmp_path / "src")
    rng = np.random.default_rng(4)
    old, new = (make_episode(rng, 6, eid) for eid in src.allocate_ids(2))
    old.terms.pop("unsafe")
    write_episode(src.writer(old.episode_id, old.config, reward_terms=tuple(old.terms)), old)
    write_episode(src.writer(new.episode_id, new.config), new)
    assert list(src.read(old.episode_id).terms) == ["error", "milestone", "success"]
    export_lerobot(src.root, tmp_path / "lr")
    back = import_lerobot(tmp_path / "lr", tmp_path / "back")
    _assert_same(src, back)
    assert list(back.read(new.episode_id).terms) == ["error", "milestone", "success", "unsafe"]
