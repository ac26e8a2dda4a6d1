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
