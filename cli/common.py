"""Helpers shared by the typer commands."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, ParamSpec, TypeVar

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


def reflow(text: str) -> str:
    """Join the hard-wrapped lines of each prose paragraph of a help text.

    Typer's rich help keeps every newline and also wraps at the terminal width, so a text
    wrapped at 95 columns came out ragged at 80. Paragraphs with an indented line (examples)
    or a list item keep their lines.
    """
    out = []
    for para in text.split("\n\n"):
        lines = [ln for ln in para.split("\n") if ln.strip()]
        if any(ln.startswith((" ", "- ", "* ")) for ln in lines):
            out.append(para)
        else:
            out.append(" ".join(ln.strip() for ln in lines))
    return "\n\n".join(out)


def backend_option(local: str, ray: str, what: str = "") -> Any:
    """The ``--backend local|ray`` option of the commands that can run on Ray.

    Args:
        local: What the local backend does (``"threads here"``).
        ray: What runs as Ray tasks.
        what: A lead-in naming the work that moves (``"Where X runs: "``).
    """
    # "\[" keeps rich markup from reading "[ray]" as a style tag and dropping it.
    return typer.Option(
        "local", "--backend", help=f"{what}local ({local}) | ray ({ray}; pip install 'dlotk\\[ray]')."
    )


def address_option(cpus: str) -> Any:
    """The ``--address`` option: a Ray cluster, else a local one of ``cpus`` (a flag) CPUs."""
    return typer.Option(
        None, "--address", help=f"Ray cluster address (default: a local cluster of {cpus} CPUs)."
    )
