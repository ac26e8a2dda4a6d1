"""Helpers shared by the CLI tests: run a command in-process, check a one-line error."""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from collections import Counter
from pathlib import Path
from typing import Any

from rerun.chunk import RrdReader
from typer.testing import CliRunner

from dlotk.cli.main import app
from dlotk.viz import live as lv

runner = CliRunner()


def invoke(*args: str, catch_exceptions: bool = True) -> Any:
    """``dlotk ARGS...`` through typer's runner (stdout and stderr in ``.output``)."""
    return runner.invoke(app, list(args), catch_exceptions=catch_exceptions)


def command_options(*path: str) -> set[str]:
    """Every option string (``--flag``, ``--no-flag``, ``-f``) of the command ``dlotk PATH...``."""
    import typer

    cmd: Any = typer.main.get_command(app)
    for name in path:
        cmd = cmd.commands[name]
    return {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}


def one_line_error(result: Any, needle: str, alone: bool = False) -> None:
    """Exit code 2, exactly one ``error: `` line, containing ``needle``, and no traceback.

    Args:
        result: What :func:`invoke` returned.
        needle: Text the error line must contain.
        alone: The error is the whole output (no progress or other lines either).
    """
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert len(errors) == 1 and needle in errors[0], result.output
    assert "Traceback" not in result.output, result.output
    if alone:
        assert len(lines) == 1, result.output


TINY_TRAIN: dict[str, Any] = {
    "epochs": 2,
    "epoch_steps": 30,
    "random_steps": 40,
    "max_episode_steps": 20,
    "eval_every": 0,
    "device": "cpu",
}
"""A training run small enough for two cores: 40 random steps, epochs of 30, episodes of at most 20."""

TINY_MBPO: dict[str, Any] = {
    "rollout_batch": 64,
    "rollout_every": 15,
    "model_max_epochs": 2,
    "updates_per_step": 1,
}
"""What MBPO adds to :data:`TINY_TRAIN`: small model rollouts and a model fitted for two epochs."""


def train_flags(**settings: Any) -> list[str]:
    """The ``dlotk train`` flags that set ``settings`` (``TrainRunConfig`` fields).

    The flags come from the fields' own declarations, so a test names settings as the library
    does and the command line it runs is the one a user would type.
    """
    from dlotk.rl.run_config import FLAGS

    return [a for name, value in settings.items() for a in FLAGS[name].argument(value).split(" ", 1)]


def train_args(algo: str, run_dir: Any, **settings: Any) -> list[str]:
    """``train ALGO --run-dir RUN_DIR`` with ``settings`` (:func:`train_flags`), quiet."""
    return ["train", algo, "--run-dir", str(run_dir), *train_flags(**settings), "--quiet"]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LoopbackServer:
    """A rerun gRPC server on 127.0.0.1 that saves what it receives; :meth:`stop` finishes the file."""

    def __init__(self, rrd: Path) -> None:
        exe = lv.viewer_executable()
        assert exe is not None, "the rerun binary belongs in the venv (rerun-sdk)"
        self.rrd = rrd
        self.port = free_port()
        self.url = lv.viewer_url("127.0.0.1", self.port)
        argv = [str(exe), "--bind", "127.0.0.1", "--port", str(self.port), "--save", str(rrd)]
        self.proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.monotonic() + 30
        while lv._listening("127.0.0.1", self.port, 0.2) is not None:
            assert self.proc.poll() is None, "the rerun server exited"
            assert time.monotonic() < deadline, "the rerun server did not listen"
            time.sleep(0.1)

    def stop(self) -> dict[str, Counter[str]]:
        """Stop the server (its own pid) and count rows per entity: ``{"temporal": ..., "static": ...}``."""
        # The client's flush returns once the data is sent, not once the server has written it:
        # wait for the file to stop growing before asking the server to finish it.
        deadline, last, stable_since = time.monotonic() + 10, -1, time.monotonic()
        while self.proc.poll() is None and time.monotonic() < deadline:
            size = self.rrd.stat().st_size if self.rrd.exists() else 0
            if size != last:
                last, stable_since = size, time.monotonic()
            elif time.monotonic() - stable_since > 0.5:
                break
            time.sleep(0.05)
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        counts: dict[str, Counter[str]] = {"temporal": Counter(), "static": Counter()}
        for chunk in RrdReader(self.rrd).stream():
            kind = "static" if chunk.is_static else "temporal"
            counts[kind][chunk.entity_path.lstrip("/")] += chunk.num_rows
        return counts
