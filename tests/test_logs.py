"""MCAP episode files and datasets: round trip, damage reports, crash safety, the Arrow cache."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from dlotk.errors import DataError
from dlotk.logs import cache, schema, types
from dlotk.logs.dataset import UNFINISHED, Dataset
from dlotk.logs.reader import check_episode, episode_info, read_episode
from dlotk.logs.types import REWARD_TERMS, EpisodeData
from dlotk.logs.writer import EpisodeWriter, partial_path, write_episode

CONFIG = {
    "seed": 7,
    "env": {"dt": 0.05, "max_steps": 40},
    "material": {"E": 5.0e6, "damping": 0.2},
    "init": {"kind": "random", "X0": [[0.0, 0.0], [0.1, 0.0]]},
    "git_revision": "abc123",
}


def make_episode(rng: np.random.Generator, T: int = 12, episode_id: str = "ep-000000") -> EpisodeData:
    n = T + 1
    X = rng.normal(size=(n, 13, 2))
    # Values that a lossy path (float32, text, rounding) would not keep.
    X[0, 0] = [1.0 / 3.0, -0.0]
    X[0, 1] = [5e-324, 1.7976931348623157e308]
    return EpisodeData(
        episode_id=episode_id,
        t=np.arange(n) * 0.05 + rng.uniform(0, 1e-9),
        X=X,
        r=rng.normal(size=(n, 2, 3)),
        goal=np.repeat(rng.normal(size=(1, 13, 2)), n, axis=0),
        error=rng.uniform(0, 0.1, size=n),
        dr=rng.normal(size=(T, 2, 3)),
        reward=rng.normal(size=T),
        terms={name: rng.normal(size=T) for name in REWARD_TERMS},
        terminated=np.eye(1, T, T - 1, dtype=bool)[0],
        truncated=np.zeros(T, dtype=bool),
        stage=[("servo" if k < T // 2 else "rl") for k in range(T)],
        config=dict(CONFIG, seed=int(rng.integers(1000))),
        end_reason="success",
    )


def write(path: Path, ep: EpisodeData, **kw: object) -> Path:
    return write_episode(EpisodeWriter(path, ep.episode_id, ep.config, **kw), ep)  # type: ignore[arg-type]


def assert_same(a: EpisodeData, b: EpisodeData) -> None:
    for name in ("t", "X", "r", "goal", "error", "dr", "reward"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype == np.float64 and x.shape == y.shape, name
        assert np.array_equal(x.view(np.uint64), y.view(np.uint64)), f"{name} not bit-exact"
    assert a.terms.keys() == b.terms.keys()
    for k in a.terms:
        assert np.array_equal(a.terms[k].view(np.uint64), b.terms[k].view(np.uint64))
    assert np.array_equal(a.terminated, b.terminated) and np.array_equal(a.truncated, b.truncated)
    assert a.stage == b.stage and a.end_reason == b.end_reason and a.episode_id == b.episode_id
    assert a.config == b.config


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


# ---------------------------------------------------------------------------------- files


def test_round_trip_is_bit_exact(tmp_path: Path, rng: np.random.Generator) -> None:
    ep = make_episode(rng, T=30)
    path = write(tmp_path / "ep-000000.mcap", ep)
    assert path.name == "ep-000000.mcap" and not partial_path(path).exists()
    assert_same(ep, read_episode(path))


def test_round_trip_without_visual_topics(tmp_path: Path, rng: np.random.Generator) -> None:
    ep = make_episode(rng)
    path = write(tmp_path / "e.mcap", ep, visuals=False)
    assert_same(ep, read_episode(path))
    assert set(episode_info(path).messages) == {schema.TOPIC_STEP, schema.TOPIC_END}


def test_file_layout(tmp_path: Path, rng: np.random.Generator) -> None:
    ep = make_episode(rng, T=5)
    path = write(tmp_path / "ep-000000", ep)  # .mcap is appended
    assert path.suffix == ".mcap"
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        # Numeric streams are protobuf, never JSON.
        assert {c.message_encoding for c in summary.channels.values()} == {"protobuf"}
        assert {s.encoding for s in summary.schemas.values()} == {"protobuf"}
        names = {
            summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name
            for c in summary.channels
        }
        assert names[schema.TOPIC_STEP] == "dlotk.Step" and names[schema.TOPIC_END] == "dlotk.EpisodeEnd"
        assert names[schema.TOPIC_SHAPE] == names[schema.TOPIC_TARGET] == "foxglove.PointCloud"
        assert (
            names[schema.TOPIC_TF] == "foxglove.FrameTransforms"
            and names[schema.TOPIC_SCENE] == "foxglove.SceneUpdate"
        )
        steps = [(m.log_time, m.data) for _, ch, m in reader.iter_messages(topics=[schema.TOPIC_STEP])]
        assert len(steps) == ep.n_steps + 1  # observation 0 at reset, then one per step
        assert [t for t, _ in steps] == [round(t * 1e9) for t in ep.t]
        first = schema.step_class().FromString(steps[0][1])
        assert first.step == 0 and len(first.dr) == 0 and first.schema_version == types.SCHEMA_VERSION
        meta = {m.name: m.metadata for m in reader.iter_metadata()}[schema.METADATA_NAME]
        assert meta["episode_id"] == "ep-000000" and meta["schema_version"] == str(types.SCHEMA_VERSION)
        assert meta["seed"] == str(ep.config["seed"]) and meta["git_revision"] == "abc123"
        assert json.loads(meta["config_json"]) == ep.config
        scenes = [
            SceneUpdate.FromString(m.data) for _, _, m in reader.iter_messages(topics=[schema.TOPIC_SCENE])
        ]
        assert len(scenes) == ep.n_steps + 1
        assert [e.id for e in scenes[0].entities] == ["cable", "target", "grippers"]
        assert [e.id for e in scenes[1].entities] == ["cable", "grippers"]  # the target did not change
        assert len(scenes[0].entities[0].lines[0].points) == 13 and len(scenes[0].entities[2].cubes) == 2
        clouds = [
            PointCloud.FromString(m.data) for _, _, m in reader.iter_messages(topics=[schema.TOPIC_SHAPE])
        ]
        xyz = np.frombuffer(clouds[3].data, dtype=np.float32).reshape(13, 4)[:, :3]  # 16-byte points
        assert np.allclose(xyz[:, :2], ep.X[3], rtol=1e-6) and not xyz[:, 2].any()
        (att,) = list(reader.iter_attachments())
        assert att.name == "config.json" and json.loads(att.data) == ep.config


def test_image_topic(tmp_path: Path, rng: np.random.Generator) -> None:
    w = EpisodeWriter(tmp_path / "img.mcap", "img", {})
    w.reset(0.0, np.zeros((13, 2)), np.zeros((2, 3)), np.zeros((13, 2)), 0.0)
    jpeg = b"\xff\xd8\xff\xe0" + bytes(range(256)) + b"\xff\xd9"
    w.image(0.0, jpeg, frame_id="cam0")
    path = w.close("stopped")
    with open(path, "rb") as f:
        msgs = list(make_reader(f).iter_messages(topics=[schema.TOPIC_IMAGE]))
    ((sch, _, msg),) = msgs
    assert sch is not None and sch.name == "foxglove.CompressedImage"
    img = CompressedImage.FromString(msg.data)
    assert img.data == jpeg and img.format == "jpeg" and img.frame_id == "cam0"
    assert read_episode(path).n_steps == 0


def test_writer_validates_inputs(tmp_path: Path) -> None:
    w = EpisodeWriter(tmp_path / "v.mcap", "v", {})
    z13, z2 = np.zeros((13, 2)), np.zeros((2, 3))
    terms = dict.fromkeys(REWARD_TERMS, 0.0)
    with pytest.raises(ValueError, match="step\\(\\) before reset"):
        w.step(0.1, z13, z2, z13, 0.0, z2, 0.0, terms, False, False, "rl")
    with pytest.raises(ValueError, match=r"X must have shape \(13, 2\)"):
        w.reset(0.0, np.zeros(26), z2, z13, 0.0)
    w.reset(0.0, z13, z2, z13, 0.0)
    with pytest.raises(ValueError, match=r"dr must have shape \(2, 3\)"):
        w.step(0.1, z13, z2, z13, 0.0, np.zeros(6), 0.0, terms, False, False, "rl")
    with pytest.raises(ValueError, match="reward terms must be exactly"):
        w.step(0.1, z13, z2, z13, 0.0, z2, 0.0, {"error": 0.0}, False, False, "rl")
    w.step(0.1, z13, z2, z13, 0.0, z2, 0.0, terms, False, False, "rl")
    with pytest.raises(ValueError, match="time went backwards"):
        w.step(0.05, z13, z2, z13, 0.0, z2, 0.0, terms, False, False, "rl")
    with pytest.raises(ValueError, match="not JSON"):
        EpisodeWriter(tmp_path / "c.mcap", "c", {"bad": object()})
    w.close("stopped")
    with pytest.raises(DataError, match="already exists"):
        EpisodeWriter(tmp_path / "v.mcap", "v", {})


def test_exception_in_with_block_publishes_nothing(tmp_path: Path, rng: np.random.Generator) -> None:
    ep = make_episode(rng)
    with pytest.raises(RuntimeError), EpisodeWriter(tmp_path / "x.mcap", "x", {}) as w:
        w.reset(0.0, ep.X[0], ep.r[0], ep.goal[0], 0.0)
        raise RuntimeError("sim blew up")
    # No complete file; the partial stays as evidence, a valid MCAP a viewer can open...
    assert [p.name for p in tmp_path.iterdir()] == ["x.mcap.partial"]
    with open(tmp_path / "x.mcap.partial", "rb") as f:
        assert len(list(make_reader(f, validate_crcs=True).iter_messages(topics=[schema.TOPIC_STEP]))) == 1
    # ...which readers refuse as unfinished.
    with pytest.raises(DataError, match="unfinished episode"):
        read_episode(tmp_path / "x.mcap.partial")
    w2 = EpisodeWriter(tmp_path / "y.mcap", "y", {})
    w2.reset(0.0, ep.X[0], ep.r[0], ep.goal[0], 0.0)
    w2.abort(keep=False)
    w2.abort()
    assert [p.name for p in tmp_path.iterdir()] == ["x.mcap.partial"]


def test_missing_and_unfinished_files(tmp_path: Path, rng: np.random.Generator) -> None:
    with pytest.raises(DataError, match=r"nope\.mcap: no such file"):
        read_episode(tmp_path / "nope.mcap")
    w = EpisodeWriter(tmp_path / "u.mcap", "u", {})
    w.reset(0.0, np.zeros((13, 2)), np.zeros((2, 3)), np.zeros((13, 2)), 0.0)
    with pytest.raises(DataError, match="unfinished episode"):
        read_episode(partial_path(tmp_path / "u.mcap"))
    w.abort(keep=False)


@pytest.mark.parametrize("cut", [1, 40, 500, 0.5])
def test_truncated_file_is_reported(tmp_path: Path, rng: np.random.Generator, cut: float) -> None:
    path = write(tmp_path / "ep-000000.mcap", make_episode(rng, T=30))
    data = path.read_bytes()
    n = int(len(data) * cut) if cut < 1 else int(cut)
    path.write_bytes(data[:-n])
    with pytest.raises(DataError, match=r"ep-000000\.mcap: (truncated|corrupt|not an MCAP)") as info:
        read_episode(path)
    assert "\n" not in str(info.value)
    with pytest.raises(DataError, match=r"ep-000000\.mcap: "):
        episode_info(path)


def test_corrupted_bytes_are_reported(tmp_path: Path, rng: np.random.Generator) -> None:
    path = write(tmp_path / "ep-000000.mcap", make_episode(rng, T=60), visuals=False)
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    for i in range(mid, mid + 8):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match=r"ep-000000\.mcap: corrupt"):
        read_episode(path)


def test_uncompressed_payload_flip_fails_crc(tmp_path: Path, rng: np.random.Generator) -> None:
    # With compression off, flipped payload bytes decode fine: only the CRC can tell.
    ep = make_episode(rng, T=10)
    path = write(tmp_path / "raw.mcap", ep, visuals=False, compression="none")
    data = bytearray(path.read_bytes())
    x = np.float64(ep.X[5, 3, 0]).tobytes()
    at = data.find(x)
    assert at > 0
    data[at] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match="CRC mismatch"):
        read_episode(path)


def test_newer_schema_version_is_refused(
    tmp_path: Path, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    ep = make_episode(rng)
    with monkeypatch.context() as m:
        m.setattr(types, "SCHEMA_VERSION", types.SCHEMA_VERSION + 1)
        path = write(tmp_path / "new.mcap", ep)
    with pytest.raises(DataError, match=r"new\.mcap: .*schema version 2, newer .*upgrade dlotk"):
        read_episode(path)
    with pytest.raises(DataError, match="newer"):
        episode_info(path)


def test_not_a_dlotk_file(tmp_path: Path) -> None:
    p = tmp_path / "junk.mcap"
    p.write_bytes(b"hello world, not mcap at all" * 10)
    with pytest.raises(DataError, match=r"junk\.mcap: not an MCAP file"):
        read_episode(p)


def _rerun() -> str:
    exe = Path(sys.executable).parent / "rerun"
    found = str(exe) if exe.exists() else shutil.which("rerun")
    if found is None:
        pytest.skip("rerun executable not installed")
    return found


def test_rerun_reads_the_file(tmp_path: Path, rng: np.random.Generator) -> None:
    path = write(tmp_path / "ep-000000.mcap", make_episode(rng, T=20))
    rerun = _rerun()
    env = dict(os.environ, RERUN_ANALYTICS="off")
    chk = subprocess.run(
        [rerun, "mcap", "check", str(path)], capture_output=True, text=True, env=env, check=False
    )
    assert chk.returncode == 0, chk.stderr
    rows = {
        line.split()[-2]: line.split()[0]
        for line in chk.stdout.splitlines()
        if line.startswith(("ok", "warn", "err"))
    }
    assert rows and all(status == "ok" for status in rows.values()), chk.stdout
    assert schema.TOPIC_STEP in rows and schema.TOPIC_SHAPE in rows
    rrd = tmp_path / "ep.rrd"
    conv = subprocess.run(
        [rerun, "mcap", "convert", str(path), "-o", str(rrd)],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    assert conv.returncode == 0, conv.stderr
    out = subprocess.run(
        [rerun, "rrd", "print", str(rrd)], capture_output=True, text=True, env=env, check=False
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()

    def columns(entity: str) -> str:
        return " ".join(line for line in lines if f" - {entity} - " in line)

    # What rerun draws with no help: cable, target and grippers as 3D points, grippers as frames.
    for topic in (schema.TOPIC_SHAPE, schema.TOPIC_TARGET, schema.TOPIC_GRIPPERS):
        assert "Points3D:positions" in columns(topic), topic
    assert "Transform3D:child_frame" in columns(schema.TOPIC_TF)
    assert "dlotk.Step:message" in columns(schema.TOPIC_STEP)  # decoded by reflection from our schema


# ---------------------------------------------------------------------------------- datasets


def fill(ds: Dataset, rng: np.random.Generator, n: int, T: int = 10) -> list[str]:
    ids = ds.allocate_ids(n)
    for eid in ids:
        ep = make_episode(rng, T=T, episode_id=eid)
        write_episode(ds.writer(eid, ep.config), ep)
    return ids


def test_dataset_open_errors(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no such folder"):
        Dataset.open(tmp_path / "missing")
    with pytest.raises(DataError, match="not a dlotk dataset"):
        Dataset.open(tmp_path)
    Dataset.create(tmp_path / "d")
    with pytest.raises(DataError, match="already a dataset"):
        Dataset.create(tmp_path / "d")
    assert Dataset.create(tmp_path / "d", exist_ok=True).episode_ids() == []


def test_dataset_write_read_info(tmp_path: Path, rng: np.random.Generator) -> None:
    ds = Dataset.create(tmp_path / "d", {"purpose": "test"})
    ids = fill(ds, rng, 3, T=8)
    assert ids == ["ep-000000", "ep-000001", "ep-000002"]
    assert Dataset.open(tmp_path / "d").episode_ids() == ids
    assert ds.read("ep-000001").n_steps == 8
    with pytest.raises(DataError, match="no episode 'ep-000009'"):
        ds.read("ep-000009")
    info = ds.info()
    assert (info.episodes, info.steps, info.unfinished) == (3, 24, 0)
    assert info.topics[schema.TOPIC_STEP] == 27 and info.topics[schema.TOPIC_END] == 3
    assert info.meta == {"purpose": "test"} and info.end_reasons == {"success": 3}
    assert info.config["material.E"] == "5e+06" and info.config["git_revision"] == "abc123 (3)"
    assert "seed" in info.config and info.total_bytes > 0
    assert ds.check().ok


def _write_in_worker(root: str, eid: str, seed: int) -> str:
    ds = Dataset.open(root)
    ep = make_episode(np.random.default_rng(seed), T=6, episode_id=eid)
    return write_episode(ds.writer(eid, ep.config), ep).name


def _allocate_in_worker(root: str) -> list[str]:
    ds = Dataset.open(root)
    return [i for _ in range(10) for i in ds.allocate_ids(3)]


def test_concurrent_workers(tmp_path: Path) -> None:
    import multiprocessing as mp

    root = str(tmp_path / "d")
    ds = Dataset.create(root)
    ctx = mp.get_context("fork")
    with ctx.Pool(4) as pool:
        allocated = pool.map(_allocate_in_worker, [root] * 4)
        flat = [i for ids in allocated for i in ids]
        assert len(flat) == len(set(flat)) == 120
        ids = ds.allocate_ids(6)
        assert ids[0] == "ep-000120"
        pool.starmap(_write_in_worker, [(root, eid, k) for k, eid in enumerate(ids)])
    assert ds.episode_ids() == ids
    lines = (tmp_path / "d" / "index.jsonl").read_text().splitlines()
    assert sorted(json.loads(x)["episode_id"] for x in lines) == ids
    assert len(ds.transitions()) == 36


CRASH_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_logs import make_episode
    from dlotk.logs.dataset import Dataset
    from dlotk.logs.writer import write_episode

    ds = Dataset.open({root!r})
    rng = np.random.default_rng(0)
    for eid in ds.allocate_ids(3):
        ep = make_episode(rng, T=20, episode_id=eid)
        write_episode(ds.writer(eid, ep.config), ep)
    (eid,) = ds.allocate_ids(1)
    ep = make_episode(rng, T=5000, episode_id=eid)
    w = ds.writer(eid, ep.config, chunk_size=4096)
    w.reset(0.0, ep.X[0], ep.r[0], ep.goal[0], 0.0)
    for k in range(4000):
        w.step(ep.t[k + 1], ep.X[k + 1], ep.r[k + 1], ep.goal[k + 1], 0.0, ep.dr[k], 0.0,
               {{n: 0.0 for n in ep.terms}}, False, False, "rl")
        if k == 200:
            print("MID-EPISODE", flush=True)
    time.sleep(60)
    """
)


def test_sigkill_mid_episode_loses_nothing_finished(tmp_path: Path) -> None:
    root = tmp_path / "d"
    ds = Dataset.create(root)
    script = CRASH_SCRIPT.format(tests=str(Path(__file__).parent), root=str(root))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "MID-EPISODE"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL

    ds = Dataset.open(root)
    assert ds.episode_ids() == ["ep-000000", "ep-000001", "ep-000002"]
    for eid in ds.episode_ids():
        assert ds.read(eid).n_steps == 20
    report = ds.check()
    assert not report.ok
    assert report.problems == [("ep-000003.mcap.partial", UNFINISHED)]
    with pytest.raises(DataError, match="unfinished"):
        ds.read("ep-000003")
    assert len(ds.transitions()) == 60
    assert ds.allocate_ids(1) == ["ep-000004"]  # the unfinished id is never reused


def test_index_is_rebuilt_from_files(tmp_path: Path, rng: np.random.Generator) -> None:
    ds = Dataset.create(tmp_path / "d")
    ids = fill(ds, rng, 3)
    index = tmp_path / "d" / "index.jsonl"
    index.unlink()
    assert Dataset.open(tmp_path / "d").episode_ids() == ids
    assert len(index.read_text().splitlines()) == 3
    with open(index, "a") as f:
        f.write('{"episode_id": "ep-0000')  # torn append
    assert Dataset.open(tmp_path / "d").episode_ids() == ids
    (tmp_path / "d" / "episodes" / "ep-000001.mcap").unlink()
    assert ds.episode_ids() == ["ep-000000", "ep-000002"]
    assert ds.info().episodes == 2


def test_cache_is_incremental(tmp_path: Path, rng: np.random.Generator) -> None:
    ds = Dataset.create(tmp_path / "d")
    fill(ds, rng, 3, T=10)
    tr = ds.transitions()
    assert len(tr) == 30 and tr.X.shape == (30, 13, 2) and tr.r_next.shape == (30, 2, 3)
    folder = tmp_path / "d" / cache.CACHE_DIR
    (first,) = folder.glob("shard-*.arrow")
    first_mtime = first.stat().st_mtime_ns
    assert ds.transitions().episode_ids == tr.episode_ids  # warm: nothing rebuilt
    assert len(list(folder.glob("shard-*.arrow"))) == 1

    fill(ds, rng, 2, T=7)  # an episode added -> one new shard, the old one kept as is
    tr = ds.transitions()
    assert len(tr) == 44 and len(list(folder.glob("shard-*.arrow"))) == 2
    assert first.stat().st_mtime_ns == first_mtime
    for i, eid in enumerate(tr.episode_ids):
        ep = ds.read(eid)
        rows = tr.episode == i
        assert np.array_equal(tr.X[rows], ep.X[:-1]) and np.array_equal(tr.X_next[rows], ep.X[1:])
        assert np.array_equal(tr.dr[rows], ep.dr) and np.array_equal(tr.reward[rows], ep.reward)
        assert np.array_equal(tr.goal[rows], ep.goal[:-1]) and np.array_equal(
            tr.step[rows], np.arange(ep.n_steps)
        )
        assert np.array_equal(tr.terminated[rows], ep.terminated) and tr.terminated.dtype == np.bool_

    (tmp_path / "d" / "episodes" / "ep-000001.mcap").unlink()  # removed -> its shard is rebuilt
    tr = ds.transitions()
    assert "ep-000001" not in tr.episode_ids and len(tr) == 34

    tt = tr.to_torch()
    assert tuple(tt.X.shape) == (34, 13, 2) and str(tt.X.dtype) == "torch.float64"
    assert bool((tt.reward.numpy() == tr.reward).all()) and len(tt) == 34


def test_cache_merges_many_shards(
    tmp_path: Path, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(cache, "MAX_SHARDS", 2)
    ds = Dataset.create(tmp_path / "d")
    for _ in range(4):
        fill(ds, rng, 1, T=5)
        tr = ds.transitions()
    assert len(list((tmp_path / "d" / cache.CACHE_DIR).glob("shard-*.arrow"))) <= 2
    assert len(tr) == 20 and sorted(tr.episode_ids) == ds.episode_ids()
    assert np.array_equal(tr.X[tr.episode == 3], ds.read(tr.episode_ids[3]).X[:-1])


def test_cache_refuses_bad_files(tmp_path: Path, rng: np.random.Generator) -> None:
    ds = Dataset.create(tmp_path / "d")
    fill(ds, rng, 2, T=30)
    path = tmp_path / "d" / "episodes" / "ep-000001.mcap"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"ep-000001\.mcap"):
        ds.transitions()
    report = ds.check()
    assert [name for name, _ in report.problems] == ["ep-000001.mcap"]
    assert ds.info().unreadable == 1


def test_empty_dataset_transitions(tmp_path: Path) -> None:
    tr = Dataset.create(tmp_path / "d").transitions()
    assert len(tr) == 0 and tr.X.shape == (0, 13, 2) and tr.episode_ids == ()


def test_new_mtimes_alone_leave_the_index_untouched(tmp_path: Path) -> None:
    # A fresh clone or a copy gives every file a new mtime; the tracked index and the recorded
    # times must stay as they were, and the check is done once.
    src = Path(__file__).resolve().parents[1] / "datasets" / "diverse_shapes"
    ds_dir = tmp_path / "copy"
    shutil.copytree(src, ds_dir, ignore=shutil.ignore_patterns(".cache", ".lock", ".next_id"))
    for p in (ds_dir / "episodes").glob("*.mcap"):
        st = p.stat()
        os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    before = (ds_dir / "index.jsonl").read_bytes()
    recorded = Dataset.open(src).info().recorded
    ds = Dataset.open(ds_dir)
    assert (ds_dir / "index.jsonl").read_bytes() == before
    assert ds.info().recorded == recorded and len(ds) == 40 and ds.check().ok
    verified = json.loads((ds_dir / ".cache" / "verified.json").read_text())
    assert len(verified) == 40
    # A real change is still seen: a different (valid) episode under an existing name.
    first, second = sorted((ds_dir / "episodes").glob("*.mcap"))[:2]
    shutil.copyfile(second, first)
    ds = Dataset.open(ds_dir)
    assert (ds_dir / "index.jsonl").read_bytes() != before
    assert ds.entries()[first.stem]["size"] == second.stat().st_size


FIXTURES = Path(__file__).parent / "fixtures"


@pytest.mark.parametrize("folder", sorted(p.name for p in FIXTURES.glob("schema_v*")))
def test_reads_every_schema_version_dlotk_has_written(folder: str) -> None:
    # One small file per kind of episode, kept as written by the dlotk of that schema version:
    # a newer reader must open them all, unchanged.
    version = int(folder.removeprefix("schema_v"))
    assert version <= types.SCHEMA_VERSION
    expected = json.loads((FIXTURES / folder / "expected.json").read_text())
    for name, want in expected.items():
        path = FIXTURES / folder / f"{name}.mcap"
        ep = read_episode(path)
        assert ep.n_steps == want["n_steps"] and ep.end_reason == want["end_reason"]
        assert list(ep.stage) == want["stages"]
        np.testing.assert_allclose(np.asarray(ep.X[0])[:2], want["X0"], atol=1e-9)
        assert float(ep.error[-1]) == pytest.approx(want["error_last"], abs=1e-12)
        assert check_episode(path) is None


def test_provenance_names_the_cpu_every_timing_depends_on() -> None:
    from dlotk.provenance import MATRIX_FEATURES, cpu, provenance

    info = provenance()["cpu"]
    assert info == cpu() and info["model"] and info["cores"] == os.cpu_count()
    if Path("/proc/cpuinfo").exists():
        text = Path("/proc/cpuinfo").read_text()
        flags = set(next(ln for ln in text.splitlines() if ln.startswith("flags")).split(":", 1)[1].split())
        assert info["features"] == [f for f in MATRIX_FEATURES if f in flags]
        assert info["model"] in text
