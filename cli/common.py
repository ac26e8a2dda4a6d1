"""Helpers shared by the typer commands."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import ParamSpec, TypeVar

import typer

from dlotk.errors import DlotkError

P = ParamSpec("P")
R = TypeVar("R")


def one_line_errors(func: Callable[P, R]) -> Callable[P, R]:
    """Turn a DlotkError or ValueError into one line on stderr and exit code 2.

    ValueErrors come from config validation; neither prints a traceback.

    Every command is wrapped in it, so ``CliRunner`` tests see exactly what a user sees.
    """

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return func(*args, **kwargs)
        except (DlotkError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None

    return wrapper
