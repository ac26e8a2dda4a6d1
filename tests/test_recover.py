"""Kill -9 mid-episode, then `dlotk dataset recover`: the steps that reached the disk come back.

The issue's done-criterion: a killed episode loses at most about one second after recovery.
The child reports, after every step, how many steps it has written and how many had reached
the disk at its writer's last flush, with its own clock, so the checks compare step counts
and the child's timestamps, never the test's wall clock.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import invoke, one_line_error

from dlotk.errors import DataError
from dlotk.logs import schema
from dlotk.logs.dataset import Dataset
from dlotk.logs.reader import episode_info, read_episode
from dlotk.logs.recover import CRASHED, recover_partial
from dlotk.logs.writer import EpisodeWriter, partial_path

TESTS = str(Path(__file__).parent)

CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_logs import make_episode
    from dlotk.logs.dataset import Dataset

    ds = Dataset.open({root!r})
    (eid,) = ds.allocate_ids(1)
    ep = make_episode(np.random.default_rng(3), T=20000, episode_id=eid)
    w = ds.writer(eid, ep.config)
    w.reset(0.0, ep.X[0], ep.r[0], ep.goal[0], float(ep.error[0]))
    for k in range(20000):
        w.step(ep.t[k + 1], ep.X[k + 1], ep.r[k + 1], ep.goal[k + 1], float(ep.error[k + 1]), ep.dr[k],
               float(ep.reward[k]), {{n: float(v[k]) for n, v in ep.terms.items()}}, False, False, ep.stage[k])
        print(w.n_steps, w.durable_steps, time.monotonic(), flush=True)
        time.sleep(0.01)  # about 100 steps a second, as a fast rig would log them
    """
)


def _kill_mid_episode(root: Path, after_s: float) -> list[tuple[int, int, float]]:
    """Run the child until it has logged ``after_s`` s of steps, kill -9 it, return its reports."""
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD.format(tests=TESTS, root=str(root))], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    reports: list[tuple[int, int, float]] = []
    try:
        for line in proc.stdout:
            n, durable, t = line.split()
            reports.append((int(n), int(durable), float(t)))
            if reports[-1][2] - reports[0][2] >= after_s and reports[-1][1] > 0:
                break
        proc.send_signal(signal.SIGKILL)
        reports += [(int(n), int(d), float(t)) for n, d, t in (ln.split() for ln in proc.stdout)]
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return reports


def test_kill_9_mid_episode_loses_at_most_a_second(tmp_path: Path) -> None:
    from test_logs import make_episode

    root = tmp_path / "d"
    Dataset.create(root)
    reports = _kill_mid_episode(root, after_s=2.5)
    written, durable, t_last = reports[-1]
    partial = root / "episodes" / "ep-000000.mcap.partial"
    assert partial.stat().st_size > 0

    res = invoke("dataset", "recover", str(root))
    assert res.exit_code == 0, res.output
    assert "recovered" in res.output and "crashed" in res.output
    assert not partial.exists()

    ds = Dataset.open(root)
    ep = ds.read("ep-000000")
    assert ep.end_reason == CRASHED
    # Every step the writer had flushed is back, and nothing it never wrote.
    assert durable <= ep.n_steps <= written + 1
    # The recovered steps are exactly the first ones written.
    want = make_episode(np.random.default_rng(3), T=20000, episode_id="ep-000000")
    n = ep.n_steps
    np.testing.assert_array_equal(ep.X, want.X[: n + 1])
    np.testing.assert_array_equal(ep.dr, want.dr[:n])
    np.testing.assert_array_equal(ep.reward, want.reward[:n])
    assert ep.stage == want.stage[:n]
    # What was lost was logged in the child's last second (by its own clock).
    t_of = {k: t for k, _, t in reports}
    if n < written:
        assert t_last - t_of[n] < 1.0 + 0.1, (n, written, t_last - t_of[n])
    # An ordinary episode for every reader: check, info, the index, the card, --where.
    assert invoke("dataset", "check", str(root)).exit_code == 0
    assert ds.info().end_reasons == {CRASHED: 1}
    assert episode_info(ep_path := ds.episode_path("ep-000000")).n_steps == n
    assert ds.entries()["ep-000000"]["end_reason"] == CRASHED
    assert "crashed (1)" in (root / "README.md").read_text() or CRASHED in ds.write_card().read_text()
    out = tmp_path / "crashed"
    res = invoke("dataset", "filter", str(root), "--where", "end_reason=crashed", "--out", str(out))
    assert res.exit_code == 0, res.output
    assert Dataset.open(out).episode_ids() == ["ep-000000"]
    assert len(ds.transitions()) == n
    assert ep_path.name == "ep-000000.mcap"


def test_a_real_collect_killed_with_sigkill_is_recovered(tmp_path: Path) -> None:
    out = tmp_path / "c"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dlotk.cli.main",
            "collect",
            "--episodes",
            "1",
            "--steps",
            "100000",
            "--workers",
            "1",
            "--seed",
            "1",
            "-q",
            "--out",
            str(out),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env,
    )
    partial = out / "episodes" / "ep-000000.mcap.partial"
    try:
        deadline = time.monotonic() + 120
        first = 0
        # Wait for the episode's first periodic flush (the file grows past observation 0).
        while time.monotonic() < deadline and proc.poll() is None:
            size = partial.stat().st_size if partial.exists() else 0
            if size and not first:
                first = size
            elif first and size > first:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert first, "collect never started its episode"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert (out / "episodes" / "ep-000000.mcap.partial").exists()
    res = invoke("dataset", "recover", str(partial))
    assert res.exit_code == 0, res.output
    ep = Dataset.open(out).read("ep-000000")
    assert ep.end_reason == CRASHED and ep.n_steps > 0
    assert invoke("dataset", "check", str(out)).exit_code == 0


def _write_steps(path: Path, n: int, **kw: object) -> EpisodeWriter:
    from test_logs import make_episode

    ep = make_episode(np.random.default_rng(0), T=n)
    w = EpisodeWriter(path, "ep-000000", ep.config, **kw)  # type: ignore[arg-type]
    w.reset(0.0, ep.X[0], ep.r[0], ep.goal[0], 0.0)
    for k in range(n):
        w.step(
            ep.t[k + 1],
            ep.X[k + 1],
            ep.r[k + 1],
            ep.goal[k + 1],
            0.0,
            ep.dr[k],
            0.0,
            {t: 0.0 for t in ep.terms},
            False,
            False,
            "rl",
        )
    return w


def test_flush_puts_every_step_on_the_disk(tmp_path: Path) -> None:
    w = _write_steps(tmp_path / "ep-000000.mcap", 30, flush_interval_s=None)
    assert w.durable_steps == 0
    w.flush()
    assert w.durable_steps == 30
    snapshot = w.partial.read_bytes()
    w.abort(keep=False)
    p = partial_path(tmp_path / "ep-000000.mcap")
    p.write_bytes(snapshot)  # what a killed writer leaves: the data section, no summary
    r = recover_partial(p)
    assert r.n_steps == 30 and not p.exists()
    ep = read_episode(r.path)
    assert ep.n_steps == 30 and ep.end_reason == CRASHED
    assert episode_info(r.path).messages[schema.TOPIC_SHAPE] == 31  # the viewer topics are kept


def test_recover_refuses_a_live_writer_and_keeps_the_partial_on_failure(tmp_path: Path) -> None:
    w = _write_steps(tmp_path / "ep-000000.mcap", 5)
    with pytest.raises(DataError, match="still being written"):
        recover_partial(w.partial)
    w.abort()  # closes the file (the lock goes), keeps it
    data = w.partial.read_bytes()
    (tmp_path / "ep-000000.mcap").write_bytes(b"x")
    with pytest.raises(DataError, match="already exists"):
        recover_partial(w.partial)
    assert w.partial.read_bytes() == data
    empty = tmp_path / "ep-000001.mcap.partial"
    empty.write_bytes(b"")
    one_line_error(invoke("dataset", "recover", str(tmp_path / "nope.mcap.partial")), "no such file")
    one_line_error(invoke("dataset", "recover", str(empty)), "nothing to recover")
    assert empty.exists() and not (tmp_path / "ep-000001.mcap").exists()
    # In a dataset folder each file gets its line, and the command exit code 1.
    ds = Dataset.create(tmp_path / "d")
    (ds.root / "episodes" / "ep-000000.mcap.partial").write_bytes(b"")
    res = invoke("dataset", "recover", str(ds.root))
    assert res.exit_code == 1 and "ep-000000.mcap.partial: not recovered" in res.output
    assert (ds.root / "episodes" / "ep-000000.mcap.partial").exists()
    assert not list(tmp_path.glob("*.recovering"))


def test_flushed_and_recovered_files_pass_rerun_mcap_check(tmp_path: Path) -> None:
    from test_logs import _rerun

    rerun = _rerun()
    # Many small chunks: a flush every write.
    w = _write_steps(tmp_path / "ep-000000.mcap", 40, flush_interval_s=1e-9)
    snapshot = w.partial.read_bytes()
    done = w.close("time_limit")
    p = partial_path(tmp_path / "ep-000001.mcap")
    p.write_bytes(snapshot[: len(snapshot) * 7 // 10])  # killed half way through a chunk
    recovered = recover_partial(p).path
    env = dict(os.environ, RERUN_ANALYTICS="off")
    for path in (done, recovered):
        chk = subprocess.run([rerun, "mcap", "check", str(path)], capture_output=True, text=True, env=env)
        assert chk.returncode == 0, chk.stderr
        status = [ln.split()[0] for ln in chk.stdout.splitlines() if ln.startswith(("ok", "warn", "err"))]
        assert status and set(status) == {"ok"}, chk.stdout
    assert 0 < read_episode(recovered).n_steps < 40
