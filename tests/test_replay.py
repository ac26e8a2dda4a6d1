"""Tests of the rerun replay: recording content, .rrd validity, blueprint, and the CLI."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import typer
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from dlotk.cli import replay as cli_replay
from dlotk.errors import DataError
from dlotk.logs.types import REWARD_TERMS, EpisodeData
from dlotk.viz import replay as rp
from dlotk.viz.blueprint import EpisodePaths

N_KP = 13
LENGTH = 0.5
DT = 0.1


def _arc(kappa: float, theta0: float, start: np.ndarray, n: int = N_KP) -> tuple[np.ndarray, float]:
    """Keypoints of a constant-curvature cable of LENGTH starting at ``start`` with heading ``theta0``."""
    s = np.linspace(0.0, LENGTH, n)
    if abs(kappa) < 1e-9:
        xy = start + np.stack([s * math.cos(theta0), s * math.sin(theta0)], axis=1)
    else:
        x = start[0] + (np.sin(theta0 + kappa * s) - math.sin(theta0)) / kappa
        y = start[1] - (np.cos(theta0 + kappa * s) - math.cos(theta0)) / kappa
        xy = np.stack([x, y], axis=1)
    return xy, theta0 + kappa * LENGTH


def make_episode(
    episode_id: str = "ep-000003", n_steps: int = 30, kappa_goal: float = 4.0, seed: int = 3
) -> EpisodeData:
    """A cable bending from straight into an arc of curvature ``kappa_goal`` over ``n_steps``.

    The left gripper holds the start of the cable and turns (yaw = -kappa L / 2 so the arc
    stays roughly centred); the right gripper sits at the far end with the end tangent as yaw.
    """
    rng = np.random.default_rng(seed)
    start = np.array([-LENGTH / 2, 0.0])
    goal_xy, _ = _arc(kappa_goal, -kappa_goal * LENGTH / 2, start)
    n_obs = n_steps + 1
    progress = 1.0 - np.exp(-np.arange(n_obs) / max(n_steps / 4, 1.0))  # fast then settling
    x = np.empty((n_obs, N_KP, 2))
    r = np.empty((n_obs, 2, 3))
    for k, p in enumerate(progress):
        kappa = kappa_goal * p
        theta0 = -kappa * LENGTH / 2
        xy, theta_end = _arc(kappa, theta0, start)
        x[k] = xy + rng.normal(0.0, 2e-4, xy.shape) * (k > 0)
        r[k, 0] = [*xy[0], theta0]
        r[k, 1] = [*xy[-1], theta_end]
    goal = np.broadcast_to(goal_xy, x.shape).copy()
    error = np.sqrt(np.mean(np.sum((x - goal) ** 2, axis=-1), axis=-1))
    terms = {
        "error": -10.0 * error[1:],
        "milestone": np.where(np.diff(error < 0.02, prepend=False)[1:], 1.0, 0.0),
        "success": np.zeros(n_steps),
        "unsafe": np.zeros(n_steps),
    }
    terms["success"][-1:] = 10.0
    stage = ["pd"] * (n_steps // 3) + ["rl"] * (n_steps - n_steps // 3)
    terminated = np.zeros(n_steps, bool)
    terminated[-1:] = True
    return EpisodeData(
        episode_id=episode_id,
        t=np.arange(n_obs) * DT,
        X=x,
        r=r,
        goal=goal,
        error=error,
        dr=np.diff(r, axis=0),
        reward=sum(terms.values()),
        terms=terms,
        terminated=terminated,
        truncated=np.zeros(n_steps, bool),
        stage=stage,
        config={
            "env": {"seed": seed, "dt": DT, "init": {"kind": "straight", "x0": -0.25}},
            "material": {"length": LENGTH, "diameter": 0.01, "young": 5e6},
            "versions": {"dlotk": "0.1.0", "mujoco": np.str_("4.0.0")},
            "weights": np.array([1.0, 2.0]),
        },
        end_reason="success",
    )


def _rerun(*args: str) -> subprocess.CompletedProcess[str]:
    # The SDK's own binary via `python -m rerun`, so the test uses the CLI that matches the SDK.
    return subprocess.run(
        [sys.executable, "-m", "rerun", *args], capture_output=True, text=True, timeout=120, check=False
    )


def _temporal_chunks(rrd: Path) -> dict[str, list[dict[str, Any]]]:
    """Recording chunks of ``rrd`` by entity path (leading "/" removed), as column dicts."""
    by_entity: dict[str, list[dict[str, Any]]] = {}
    for chunk in RrdReader(rrd).stream():
        by_entity.setdefault(chunk.entity_path.lstrip("/"), []).append(
            {"static": chunk.is_static, "timelines": chunk.timeline_names, **_columns(chunk)}
        )
    return by_entity


def _columns(chunk: Any) -> dict[str, list[Any]]:
    batch = chunk.to_record_batch()
    # Times come as nanosecond durations/timestamps, which pyarrow refuses to turn into
    # (microsecond) Python datetimes: read them as integer nanoseconds instead.
    return {
        name: (col.cast(pa.int64()) if pa.types.is_temporal(col.type) else col).to_pylist()
        for name, col in zip(batch.schema.names, batch.columns, strict=True)
    }


def _column(chunks: list[dict[str, Any]], name: str) -> list[Any]:
    """The column ``name`` of the one temporal chunk of an entity, sorted by step."""
    temporal = [c for c in chunks if not c["static"] and name in c]
    assert len(temporal) == 1, f"expected one temporal chunk with {name}, got {len(temporal)}"
    order = np.argsort(temporal[0]["step"])
    return [temporal[0][name][i] for i in order]


@pytest.fixture(scope="module")
def episodes() -> list[EpisodeData]:
    return [make_episode("ep-000003"), make_episode("ep-000007", n_steps=22, kappa_goal=-3.0, seed=7)]


@pytest.fixture(scope="module")
def rrd(episodes: list[EpisodeData], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "two.rrd"
    written = rp.episodes_to_recording(episodes, out=out, recording_name="two", recording_id="test-two")
    assert written == out
    return out


def test_rrd_verifies(rrd: Path) -> None:
    result = _rerun("rrd", "verify", str(rrd))
    assert result.returncode == 0, result.stderr
    assert "verified without error" in result.stdout + result.stderr


def test_rrd_print_lists_every_entity(rrd: Path, episodes: list[EpisodeData]) -> None:
    result = _rerun("rrd", "print", str(rrd))
    assert result.returncode == 0, result.stderr
    for ep in episodes:
        p = EpisodePaths.of(ep.episode_id)
        expected = [
            p.cable,
            p.keypoints,
            p.goal,
            p.goal_keypoints,
            p.grippers,
            p.headings,
            p.axes,
            p.error_mm,
            p.stage,
            p.outcome,
            p.config,
            p.reward_series("total"),
        ]
        expected += [p.reward_series(name) for name in REWARD_TERMS]
        for path in expected:
            assert f" - /{path} - " in result.stdout, f"{path} missing from rrd print"


def test_scene_is_in_table_frame_with_y_flipped(rrd: Path, episodes: list[EpisodeData]) -> None:
    chunks = _temporal_chunks(rrd)
    for ep in episodes:
        p = EpisodePaths.of(ep.episode_id)
        kp = np.array(_column(chunks[p.keypoints], "Points2D:positions"))
        assert kp.shape == (ep.n_steps + 1, N_KP, 2)
        np.testing.assert_allclose(kp[..., 0], ep.X[..., 0], atol=1e-6)
        np.testing.assert_allclose(kp[..., 1], -ep.X[..., 1], atol=1e-6)
        strips = _column(chunks[p.cable], "LineStrips2D:strips")
        assert len(strips) == ep.n_steps + 1 and all(len(row) == 1 for row in strips)
        np.testing.assert_allclose(np.array(strips[-1][0]), ep.X[-1] * [1, -1], atol=1e-6)
        # 12 goal segments, 2 dashes each, every observation.
        goal = _column(chunks[p.goal], "LineStrips2D:strips")
        assert all(len(row) == (N_KP - 1) * len(rp.GOAL_DASHES) for row in goal)
        grip = _column(chunks[p.grippers], "LineStrips2D:strips")
        assert all(len(row) == 2 for row in grip)
        labels = _column(chunks[p.headings], "Arrows2D:labels")
        assert labels[0][0].startswith("L: x=-0.250 m, y=+0.000 m")


def test_time_series_values_and_timelines(rrd: Path, episodes: list[EpisodeData]) -> None:
    chunks = _temporal_chunks(rrd)
    for ep in episodes:
        p = EpisodePaths.of(ep.episode_id)
        err = _column(chunks[p.error_mm], "Scalars:scalars")
        np.testing.assert_allclose(np.concatenate(err), ep.error * 1e3, rtol=1e-9)
        (temporal,) = [c for c in chunks[p.error_mm] if not c["static"]]
        assert set(temporal["timelines"]) == {"sim_time", "step"}
        assert sorted(temporal["step"]) == list(range(ep.n_steps + 1))
        sim_time_ns = np.sort(temporal["sim_time"])
        np.testing.assert_allclose(sim_time_ns * 1e-9, ep.t, atol=1e-9)
        # Per-step series sit at steps 1..T (the transition into observation k).
        total = _column(chunks[p.reward_series("total")], "Scalars:scalars")
        np.testing.assert_allclose(np.concatenate(total), ep.reward)
        for name in REWARD_TERMS:
            np.testing.assert_allclose(
                np.concatenate(_column(chunks[p.reward_series(name)], "Scalars:scalars")), ep.terms[name]
            )
        (stage_chunk,) = [c for c in chunks[p.stage] if not c["static"]]
        assert sorted(stage_chunk["step"]) == list(range(1, ep.n_steps + 1))
        texts = _column(chunks[p.stage], "TextLog:text")
        assert texts[0] == ["pd"] and texts[-1] == ["rl"]
        assert any("switched from pd" in t[0] for t in texts)
        (outcome,) = [c for c in chunks[p.outcome] if not c["static"]]
        assert outcome["step"] == [ep.n_steps]
        assert "episode ended: success" in outcome["TextLog:text"][0][0]


def test_config_document_is_static_markdown(rrd: Path, episodes: list[EpisodeData]) -> None:
    chunks = _temporal_chunks(rrd)
    for ep in episodes:
        (doc,) = chunks[EpisodePaths.of(ep.episode_id).config]
        assert doc["static"]
        text = doc["TextDocument:text"][0][0]
        assert text.startswith(f"# {ep.episode_id}")
        assert f"| seed | {ep.config['env']['seed']} |" in text
        assert "| material | length=0.5, diameter=0.01, young=5e+06 |" in text
        assert "kind=straight" in text and '"mujoco": "4.0.0"' in text
        assert doc["TextDocument:media_type"][0] == ["text/markdown"]


def test_blueprint_is_stored_with_the_recording(rrd: Path) -> None:
    reader = RrdReader(rrd)
    assert [r.application_id for r in reader.recordings()] == ["dlotk"]
    assert [r.recording_id for r in reader.recordings()] == ["test-two"]
    (bp_store,) = reader.blueprints()
    views: list[str] = []
    origins: list[str] = []
    timeline: list[str] = []
    for chunk in reader.stream(store=bp_store):
        cols = _columns(chunk)
        views += cols.get("ViewBlueprint:class_identifier", [])
        origins += cols.get("ViewBlueprint:space_origin", [])
        timeline += cols.get("TimePanelBlueprint:timeline", [])
    flat = [v[0] if isinstance(v, list) else v for v in views]
    assert sorted(flat) == sorted(
        ["2D", "2D", "TimeSeries", "TimeSeries", "TimeSeries", "TextDocument", "TextDocument", "TextLog"]
    )
    flat_origins = {(o[0] if isinstance(o, list) else o).lstrip("/") for o in origins}
    assert {
        "episodes/ep-000003/scene",
        "episodes/ep-000007/reward",
        "episodes/ep-000003/config",
    } <= flat_origins
    assert [t[0] if isinstance(t, list) else t for t in timeline] == ["sim_time"]


def test_scene_bounds_hold_all_data(episodes: list[EpisodeData]) -> None:
    b = rp.scene_bounds(episodes)
    for ep in episodes:
        v = rp.to_view(ep.X)
        assert b.x_range[0] < v[..., 0].min() and v[..., 0].max() < b.x_range[1]
        assert b.y_range[0] < v[..., 1].min() and v[..., 1].max() < b.y_range[1]


def test_gripper_outline_follows_yaw() -> None:
    r = np.array([[[0.1, 0.2, math.pi / 4], [0.0, 0.0, 0.0]]])
    sq = rp._gripper_outlines(r)
    assert sq.shape == (1, 2, 5, 2)
    np.testing.assert_allclose(sq[0, 0, 0], sq[0, 0, -1])  # closed
    # A square turned by 45°: its corners lie on the axes through the centre.
    h = rp.GRIPPER_HALF_SIZE * math.sqrt(2)
    np.testing.assert_allclose(sq[0, 0, 0], [0.1, 0.2 - h], atol=1e-12)
    np.testing.assert_allclose(sq[0, 1, 2], [rp.GRIPPER_HALF_SIZE] * 2)


def test_goal_dashes_cover_half_of_each_segment() -> None:
    goal = np.array([[[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]]])
    d = rp._goal_dashes(goal)
    assert d.shape == (1, 4, 2, 2)
    np.testing.assert_allclose(d[0, 0], [[0.0, 0.0], [0.25, 0.0]])
    np.testing.assert_allclose(d[0, 1], [[0.5, 0.0], [0.75, 0.0]])
    np.testing.assert_allclose(d[0, 3], [[1.0, 1.0], [1.0, 1.5]])


def test_zero_step_episode(tmp_path: Path) -> None:
    ep = make_episode("ep-000000", n_steps=0)
    out = rp.episodes_to_recording([ep], out=tmp_path / "zero.rrd")
    assert out is not None and _rerun("rrd", "verify", str(out)).returncode == 0


def test_malformed_episode_writes_nothing(tmp_path: Path) -> None:
    ep = make_episode()
    ep.goal = ep.goal[:, :5]
    out = tmp_path / "bad.rrd"
    with pytest.raises(DataError, match=r"goal has shape \(31, 5, 2\), expected \(31, 13, 2\)"):
        rp.episodes_to_recording([ep], out=out)
    assert not out.exists()


def test_duplicate_ids_rejected(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="appears twice"):
        rp.episodes_to_recording([make_episode(), make_episode()], out=tmp_path / "dup.rrd")


def test_needs_a_destination() -> None:
    with pytest.raises(ValueError, match="output"):
        rp.episodes_to_recording([make_episode()])
    with pytest.raises(ValueError, match=r"\.rrd"):
        rp.episodes_to_recording([make_episode()], out=Path("x.txt"))


def test_viewer_command_opens_the_file() -> None:
    assert rp.viewer_command(Path("a.rrd"))[-3:] == ["-m", "rerun", "a.rrd"]


# --- CLI ---------------------------------------------------------------------------------


def _app() -> typer.Typer:
    # Registered exactly as cli/main.py does, without importing the other commands.
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command("replay", help=cli_replay.HELP)(cli_replay.replay)
    app.command("noop", hidden=True)(lambda: None)  # a second command keeps "replay" a subcommand
    return app


def _invoke(*args: str) -> Any:
    return CliRunner().invoke(_app(), ["replay", *args])


@pytest.fixture
def sweep(tmp_path: Path) -> tuple[Path, list[EpisodeData]]:
    """A real dataset ``<tmp>/sweep`` of seven short episodes written by the logs module."""
    from dlotk.logs.dataset import Dataset

    ds = Dataset.create(tmp_path / "sweep")
    eps = [make_episode(f"ep-{i:06d}", n_steps=8, seed=i) for i in range(7)]
    for ep in eps:
        _write_real(ds, ep)
    return ds.root, eps


def test_cli_help_shows_examples() -> None:
    result = _invoke("--help")
    assert result.exit_code == 0
    assert "dlotk replay runs/demo -e ep-000000 -e ep-000003 --out cmp.rrd" in result.output
    assert "--episode" in result.output and "--out" in result.output and "--spawn" in result.output


def test_cli_missing_path_is_one_line_error(tmp_path: Path) -> None:
    result = _invoke(str(tmp_path / "nope"))
    assert result.exit_code == 2
    assert result.output.strip().startswith("error:") and "does not exist" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_cli_wrong_file_kind(tmp_path: Path) -> None:
    f = tmp_path / "notes.txt"
    f.write_text("x")
    result = _invoke(str(f))
    assert result.exit_code == 2 and "neither a dataset folder nor an .mcap" in result.output


def test_cli_dataset_default_out(sweep: tuple[Path, list[EpisodeData]], tmp_path: Path) -> None:
    root, _ = sweep
    result = _invoke(str(root))
    assert result.exit_code == 0, result.output
    out = tmp_path / "sweep.rrd"
    assert f"wrote {out} (7 episodes)" in result.output
    assert _rerun("rrd", "verify", str(out)).returncode == 0


def test_cli_selected_episodes(sweep: tuple[Path, list[EpisodeData]], tmp_path: Path) -> None:
    root, _ = sweep
    out = tmp_path / "sub" / "cmp.rrd"
    result = _invoke(str(root), "--episode", "ep-000004", "-e", "ep-000001", "--out", str(out))
    assert result.exit_code == 0, result.output
    (rec,) = RrdReader(out).recordings()
    entities = {c.entity_path for c in RrdReader(out).stream(store=rec)}
    assert "/episodes/ep-000004/error_mm" in entities and "/episodes/ep-000001/error_mm" in entities
    assert not any(e.startswith("/episodes/ep-000000") for e in entities)


def test_cli_unknown_episode_lists_valid_ids(sweep: tuple[Path, list[EpisodeData]]) -> None:
    root, _ = sweep
    result = _invoke(str(root), "--episode", "ep-999999")
    assert result.exit_code == 2
    line = result.output.strip()
    assert line == (
        "error: unknown episode id 'ep-999999'; valid ids: "
        "ep-000000, ep-000001, ep-000002, ep-000003, ep-000004, … (7 in all)"
    )


def test_cli_single_mcap(sweep: tuple[Path, list[EpisodeData]]) -> None:
    root, _ = sweep
    f = root / "episodes" / "ep-000002.mcap"
    result = _invoke(str(f))
    assert result.exit_code == 0, result.output
    assert (root / "episodes" / "ep-000002.rrd").is_file()
    wrong = _invoke(str(f), "--episode", "ep-000005")
    assert wrong.exit_code == 2 and "the only one in" in wrong.output


def test_cli_bad_mcap_is_one_line_error(tmp_path: Path) -> None:
    f = tmp_path / "broken.mcap"
    f.write_bytes(b"garbage")
    result = _invoke(str(f))
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1
    assert lines[0].startswith("error: ") and "broken.mcap" in lines[0]


# --- CLI over real datasets ----------------------------------------------------------------


def _write_real(ds: Any, ep: EpisodeData) -> str:
    """Write ``ep`` through the real EpisodeWriter, as the collector would; returns its new id."""
    from dlotk.logs.writer import write_episode

    (eid,) = ds.allocate_ids(1)
    write_episode(ds.writer(eid, ep.config), ep)
    return str(eid)


@pytest.fixture
def real_dataset(tmp_path: Path) -> tuple[Path, list[str]]:
    """A dataset of two episodes written by the real logs module."""
    from dlotk.logs.dataset import Dataset

    root = tmp_path / "real"
    ds = Dataset.create(root, {"purpose": "replay test"})
    ids = [_write_real(ds, ep) for ep in (make_episode(n_steps=12), make_episode(n_steps=9, seed=2))]
    return root, ids


def test_cli_real_dataset_roundtrip(real_dataset: tuple[Path, list[str]], tmp_path: Path) -> None:
    root, ids = real_dataset
    out = tmp_path / "real.rrd"
    result = _invoke(str(root), "--out", str(out))
    assert result.exit_code == 0, result.output
    assert _rerun("rrd", "verify", str(out)).returncode == 0
    chunks = _temporal_chunks(out)
    for eid in ids:
        p = EpisodePaths.of(eid)
        assert {p.cable, p.error_mm, p.config, p.stage} <= set(chunks)
    # The values survive MCAP and rerun: e in mm of the first episode, y flipped keypoints.
    ep = make_episode(n_steps=12)
    p = EpisodePaths.of(ids[0])
    np.testing.assert_allclose(
        np.concatenate(_column(chunks[p.error_mm], "Scalars:scalars")), ep.error * 1e3, rtol=1e-6
    )
    kp = np.array(_column(chunks[p.keypoints], "Points2D:positions"))
    np.testing.assert_allclose(kp, ep.X * [1, -1], atol=1e-6)


def test_cli_real_single_mcap(real_dataset: tuple[Path, list[str]], tmp_path: Path) -> None:
    root, ids = real_dataset
    files = sorted(root.rglob(f"{ids[1]}.mcap"))
    assert len(files) == 1
    out = tmp_path / "one.rrd"
    result = _invoke(str(files[0]), "--out", str(out))
    assert result.exit_code == 0, result.output
    assert EpisodePaths.of(ids[1]).cable in _temporal_chunks(out)


def test_cli_real_dataset_unknown_id(real_dataset: tuple[Path, list[str]]) -> None:
    root, ids = real_dataset
    result = _invoke(str(root), "--episode", "ep-424242")
    assert result.exit_code == 2
    assert "unknown episode id 'ep-424242'" in result.output and ids[0] in result.output
