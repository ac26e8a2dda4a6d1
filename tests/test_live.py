"""``--live`` of `dlotk run` and `dlotk eval`: what reaches a rerun viewer, and the refusals.

No viewer is ever spawned here and nothing listens beyond loopback: the "viewer" is the
rerun-sdk's own binary run as a headless gRPC server bound to 127.0.0.1 on a free port,
saving what it receives to an ``.rrd`` file (``rerun --bind 127.0.0.1 --port P --save F``),
which the tests then read back entity by entity.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
from helpers import LoopbackServer, free_port, invoke, one_line_error
from mcap.reader import make_reader
from rerun.chunk import RrdReader

from dlotk.errors import DlotkError
from dlotk.logs import schema
from dlotk.logs.dataset import Dataset
from dlotk.viz import live as lv
from dlotk.viz.blueprint import EpisodePaths

# The server saving to --save writes a stream without the footer that `rr.save` adds.
pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")


def _image_count(path: Path) -> int:
    with path.open("rb") as f:
        return sum(
            1 for _, channel, _ in make_reader(f).iter_messages() if channel.topic == schema.TOPIC_IMAGE
        )


# -- what reaches the viewer ---------------------------------------------------------------------


def test_run_on_the_twin_streams_every_frame_and_step(server: LoopbackServer, tmp_path: Path) -> None:
    out = tmp_path / "run"
    steps = 3
    result = invoke(
        "run",
        "--rig",
        "sim-twin",
        "--target",
        "straight",
        "--cases",
        "1",
        "--max-steps",
        str(steps),
        "--image-every",
        "2",
        "--no-plots",
        "--no-replay",
        "--live-url",
        server.url,
        "--out",
        str(out),
        "-q",
    )
    assert result.exit_code == 0, result.output
    assert f"live view: streaming to the rerun viewer at {server.url}" in result.output
    counts = server.stop()
    (mcap,) = sorted((out / "episodes").glob("episodes/*.mcap"))
    ds = Dataset.open(out / "episodes")
    (eid,) = ds.episode_ids()
    ep = ds.read(eid)
    assert ep.n_steps == steps
    p = EpisodePaths.of(eid)
    got = counts["temporal"]
    frames = 6 * steps + 1  # six camera frames a decision, and the first
    # The camera: exactly the JPEGs the episode file holds (every other frame).
    assert got[p.camera] == _image_count(mcap) == (frames + 1) // 2
    # Tracked shape: the reset, every frame and every decision.
    assert got[p.keypoints] == got[p.cable] == got[p.grippers] == 1 + frames + steps
    assert got[p.goal] == got[p.goal_keypoints] == 1
    assert got[p.error_mm] == steps + 1 and got[p.command] == steps
    assert got[p.outcome] == 1 and got[p.stage] >= 1
    assert counts["static"][p.error_mm] == 1 and counts["static"][p.axes] == 1
    # The MCAP file is what it is without --live.
    assert ep.end_reason == "time_limit" and json.loads((out / "run.json").read_text())["config"]["live"]


def test_eval_on_one_worker_streams_every_step(server: LoopbackServer, tmp_path: Path) -> None:
    out = tmp_path / "ev"
    steps = 5
    result = invoke(
        "eval",
        "-c",
        "servo",
        "--suite",
        "straight",
        "--cases",
        "1",
        "--max-steps",
        str(steps),
        "--workers",
        "1",
        "--no-plots",
        "--no-replay",
        "--live-url",
        server.url,
        "--out",
        str(out),
        "--quiet",
    )
    assert result.exit_code == 0, result.output
    counts = server.stop()
    ds = Dataset.open(out / "episodes")
    (eid,) = ds.episode_ids()
    assert ds.read(eid).n_steps == steps
    p = EpisodePaths.of(eid)
    got = counts["temporal"]
    assert got[p.keypoints] == got[p.cable] == got[p.error_mm] == steps + 1
    assert got[p.goal] == 1 and got[p.command] == steps and got[p.outcome] == 1
    assert got[p.camera] == 0  # the simulator has no camera


def test_the_logged_values_are_the_episode_s(server: LoopbackServer) -> None:
    view = lv.LiveView.open(server.url, echo=lambda m: None)
    rng = np.random.default_rng(0)
    X, goal, r = (
        rng.normal(size=(13, 2)),
        rng.normal(size=(13, 2)),
        np.array([[0.1, 0.2, 0.3], [0.4, 0.5, -0.6]]),
    )
    ep = view.episode("ep-x", [goal])
    ep.reset(0.0, X, r, goal, 0.05)
    dr = np.array([[0.001, -0.002, 0.01], [0.0, 0.003, -0.02]])
    ep.step(0.2, X, r, 0.04, dr, "servo")
    ep.end("time_limit", 0.04)
    view.close()
    server.stop()
    p = EpisodePaths.of("ep-x")
    values: dict[str, dict[str, list[Any]]] = {}
    for chunk in RrdReader(server.rrd).stream():
        if not chunk.is_static:
            batch = chunk.to_record_batch()
            columns = values.setdefault(chunk.entity_path.lstrip("/"), {})
            for n, c in zip(batch.schema.names, batch.columns, strict=True):
                if not pa.types.is_temporal(c.type):
                    columns.setdefault(n, []).extend(c.to_pylist())
    err = [v[0] for v in values[p.error_mm]["Scalars:scalars"]]
    np.testing.assert_allclose(sorted(err), [40.0, 50.0])
    (command,) = values[p.command]["Scalars:scalars"]
    np.testing.assert_allclose(command, [1.0, -2.0, np.degrees(0.01), 0.0, 3.0, np.degrees(-0.02)])
    kp = np.array(values[p.keypoints]["Points2D:positions"][0])
    np.testing.assert_allclose(kp, X * [1, -1])  # the replay's view frame: y flipped


# -- a live view never stops a run ---------------------------------------------------------------


class _Failing:
    """A recording stream whose every call fails, like a viewer link gone bad."""

    def __getattr__(self, name: str) -> Any:
        def fail(*args: Any, **kwargs: Any) -> None:
            raise RuntimeError("viewer went away")

        return fail


def test_a_failing_view_warns_once_and_the_run_keeps_its_mcap(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    def failing_open(cls: Any, url: Any = None, **kw: Any) -> lv.LiveView:
        return lv.LiveView(_Failing(), kw.get("camera", False), kw.get("echo", print))

    monkeypatch.setattr(lv.LiveView, "open", classmethod(failing_open))
    out = tmp_path / "run"
    result = invoke(
        "run", "--rig", "sim-twin", "--target", "straight", "--cases", "1", "--max-steps", "2", "--live", "--no-plots", "--no-replay",
        "--out", str(out), "-q",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert result.output.count("live view: logging failed (RuntimeError: viewer went away)") == 1
    ds = Dataset.open(out / "episodes")
    assert ds.check().ok and [ds.read(e).n_steps for e in ds.episode_ids()] == [2]


# -- refusals ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--live-url", "rerun+http://10.1.2.3:9876/proxy"], "--live-any-host"),
        (["--live-url", "rerun+http://viewer.example.org:9876/proxy"], "is not a loopback address"),
        (["--live-url", "http://127.0.0.1:9876/proxy"], "is not a rerun viewer's URL"),
        (["--live-url", "rerun+http://127.0.0.1:9876/"], "is not a rerun viewer's URL"),
        (["--live-any-host"], "only applies to a viewer given by --live-url"),
    ],
)
def test_run_refuses_bad_live_urls(tmp_path: Path, args: list[str], needle: str) -> None:
    out = tmp_path / "o"
    one_line_error(
        invoke("run", "--rig", "sim-twin", "--target", "straight", *args, "--out", str(out)),
        needle,
        alone=True,
    )
    assert not out.exists()


def test_eval_refuses_live_with_two_workers(tmp_path: Path) -> None:
    out = tmp_path / "o"
    result = invoke("eval", "-c", "servo", "--live", "--workers", "2", "--out", str(out))
    one_line_error(result, "--live shows the episodes of one local process; give --workers 1", alone=True)
    # --live-url implies --live, and the default of two workers is refused the same way.
    url = "rerun+http://127.0.0.1:9876/proxy"
    one_line_error(
        invoke("eval", "-c", "servo", "--live-url", url, "--out", str(out)), "--workers 1", alone=True
    )
    one_line_error(
        invoke("eval", "-c", "servo", "--live-url", "rerun+http://192.168.0.9:9876/proxy", "--workers", "1",
               "--out", str(out)),
        "--live-any-host",
        alone=True,
    )  # fmt: skip
    assert not out.exists()


def test_nothing_listening_is_one_line_and_writes_nothing(tmp_path: Path) -> None:
    url = lv.viewer_url("127.0.0.1", free_port())
    out = tmp_path / "o"
    one_line_error(
        invoke(
            "run", "--rig", "sim-twin", "--target", "straight", "--live-url", url, "--out", str(out), "-q"
        ),
        "no rerun viewer answers",
    )
    assert not out.exists()
    one_line_error(
        invoke("eval", "-c", "servo", "--workers", "1", "--live-url", url, "--out", str(out), "-q"),
        "no rerun viewer answers",
    )
    assert not out.exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the display check is Linux's")
def test_spawn_without_a_display_or_binary_is_one_line(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    # A free port: no viewer is there to reuse, so --live would spawn one; it never gets that far.
    monkeypatch.setattr(lv, "DEFAULT_PORT", free_port())
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "o"
    one_line_error(
        invoke("run", "--rig", "sim-twin", "--target", "straight", "--live", "--out", str(out), "-q"),
        "needs a display",
    )
    assert not out.exists()
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(lv, "viewer_executable", lambda: None)
    one_line_error(
        invoke("eval", "-c", "servo", "--workers", "1", "--live", "--out", str(out), "-q"),
        "no rerun viewer binary found",
    )
    assert not out.exists()


def test_a_viewer_that_exits_at_once_is_one_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # /bin/false stands in for a viewer binary that cannot start (it opens no port, listens on nothing).
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(lv, "viewer_executable", lambda: Path("/bin/false"))
    with pytest.raises(DlotkError, match="the rerun viewer exited at once"):
        lv.spawn_viewer(free_port(), timeout=10)


def test_url_checks() -> None:
    assert lv.parse_live_url("rerun+http://127.0.0.1:9876/proxy") == ("127.0.0.1", 9876)
    assert lv.parse_live_url("rerun+http://localhost:1234/proxy") == ("localhost", 1234)
    assert lv.parse_live_url("rerun+http://[::1]:9877/proxy") == ("::1", 9877)
    assert lv.parse_live_url("rerun+http://127.0.0.1/proxy") == ("127.0.0.1", lv.DEFAULT_PORT)
    assert lv.parse_live_url("rerun+https://10.0.0.2:443/proxy", any_host=True) == ("10.0.0.2", 443)
    with pytest.raises(ValueError, match="live_any_host=True"):
        lv.parse_live_url("rerun+http://0.0.0.0:9876/proxy")
    assert lv.check_live_settings(False, "rerun+http://127.0.0.1:9876/proxy", False)
    assert not lv.check_live_settings(False, None, False)


def test_run_and_eval_share_the_live_settings(tmp_path: Path) -> None:
    from dlotk.eval.evaluate import EvalConfig
    from dlotk.hw.config import RigRunConfig
    from dlotk.settings import flags_of

    run_flags, eval_flags = flags_of(RigRunConfig), flags_of(EvalConfig)
    for name in ("live", "live_url", "live_any_host"):
        assert run_flags[name] == eval_flags[name], name
    url = "rerun+http://127.0.0.1:9876/proxy"
    assert RigRunConfig(out=tmp_path, live_url=url).live  # a URL implies --live
    assert EvalConfig(out=tmp_path, workers=1, live_url=url).live
    assert not RigRunConfig(out=tmp_path).live
    with pytest.raises(ValueError, match="backend=local"):
        EvalConfig(out=tmp_path, workers=1, live=True, backend="ray")
