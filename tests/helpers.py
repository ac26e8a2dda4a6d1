"""Helpers shared by the CLI tests: run a command in-process, check a one-line error."""

from __future__ import annotations

from typing import Any

from typer.testing import CliRunner

from dlotk.cli.main import app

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
