"""Helpers shared by the typer commands."""

from __future__ import annotations

import dataclasses
import functools
import inspect
import re
import types
import typing
from collections.abc import Callable, Collection, Mapping, Sequence
from typing import Any, ParamSpec, TypeVar

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from dlotk.errors import DlotkError
from dlotk.settings import flags_of

P = ParamSpec("P")
R = TypeVar("R")


FIELD_FLAGS: dict[str, str] = {
    "n_members": "--members",
    "n_elites": "--elites",
    "time_limit_s": "--time-limit",
    "holdout_fraction": "--holdout",
    "model_time_limit_s": "--model-time-limit",
    "checkpoint_every_s": "--checkpoint-every",
    "drop_prob": "--drop",
    "noise_std": "--noise",
    "refuse_at": "--refuse",
    "out": "--out",  # split calls its repeatable --out "outs"; the claim names the setting "out"
}
"""Config fields whose command-line flag is not the field's own name with dashes."""

_FIELD_RE = re.compile(r"\b([a-z][a-z0-9_]*)=(True\b|False\b)?")


def flag_names(message: str, flags: Mapping[str, str]) -> str:
    """``message`` with every ``field=value`` of a known field written ``--flag value``.

    Config classes name their fields (they are library API too); a command-line user knows
    only the flags, so ``n_members=0 must be in [1, 1024]`` reads ``--members 0 must be ...``.
    A switch reads as the switch: ``skip_bad=True`` is ``--skip-bad`` and ``video=False`` is
    ``--no-video`` when the flag is declared ``--video/--no-video``.

    Args:
        message: An error message.
        flags: Config field name -> the command's flag (``"--on/--off"`` for a switch).
    """

    def one(m: re.Match[str]) -> str:
        field, switch = m.group(1), m.group(2)
        if field not in flags:
            return m.group(0)
        on, _, off = flags[field].partition("/")
        if switch == "True":
            return on
        if switch == "False":
            return off or f"{on} False"
        return f"{on} "

    return _FIELD_RE.sub(one, message)


def command_flags(func: Callable[..., Any]) -> dict[str, str]:
    """Field -> flag for a typer command: its own parameters, then :data:`FIELD_FLAGS`.

    Read from the signature (each option's declarations, ``"--on/--off"`` for a switch), so it
    needs no running command.
    """
    own = {}
    try:
        sig = inspect.signature(func, eval_str=True)
    except NameError:  # an annotation names what only the function's body imports
        sig = inspect.signature(func)
    for name, param in sig.parameters.items():
        # An option is the default (``x: int = typer.Option(...)``) or the annotation's metadata
        # (``x: Annotated[int, typer.Option(...)] = 0``).
        # In the second form typer takes the option's first declaration as its ``default``.
        decls = tuple(getattr(param.default, "param_decls", None) or ())
        for info in getattr(param.annotation, "__metadata__", ()):
            first = getattr(info, "default", None)
            decls += (first,) if isinstance(first, str) else ()
            decls += tuple(getattr(info, "param_decls", None) or ())
        longs = [d for d in decls if d.startswith("--")]
        if longs:
            own[name] = longs[0]
    known = {f.split("/")[0] for f in own.values()}
    return {**{f: flag for f, flag in FIELD_FLAGS.items() if flag in known}, **own}


def one_line_errors(func: Callable[P, R]) -> Callable[P, R]:
    """Turn a DlotkError or ValueError into one line on stderr and exit code 2.

    ValueErrors come from config validation; neither prints a traceback. Config field names in
    the message are written as the command's flags (:func:`flag_names`), and a message of
    several lines is cut to its first.

    Every command is wrapped in it, so ``CliRunner`` tests see exactly what a user sees.
    """
    flags = command_flags(func)

    @functools.wraps(func)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return func(*args, **kwargs)
        except (DlotkError, ValueError) as exc:
            lines = [ln for ln in str(exc).splitlines() if ln.strip()] or [type(exc).__name__]
            typer.echo(f"error: {flag_names(lines[0], flags)}", err=True)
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


def config_parameters(
    config_cls: type, command: str, profile_set: Collection[str] = ()
) -> list[inspect.Parameter]:
    """The typer options of ``command``, one per field of ``config_cls`` declared with a flag.

    Everything an option says (its flag, help, switch form) comes from the field's
    :class:`~dlotk.settings.Flag`; nothing is written here again. A field that a profile sets
    defaults to ``None`` (the profile's value), any other to the field's own default.

    Args:
        config_cls: A config dataclass whose fields use :func:`dlotk.settings.setting`.
        command: The command's name, for flags that only some commands have.
        profile_set: Fields that a profile sets.
    """
    hints = typing.get_type_hints(config_cls)
    defaults = {f.name: f.default for f in dataclasses.fields(config_cls)}
    params = []
    for name, flag in flags_of(config_cls).items():
        if flag.commands and command not in flag.commands:
            continue
        default = None if name in profile_set else defaults[name]
        hint = hints[name]
        if flag.off:
            kind: Any = bool
        elif flag.parse is not None:
            kind = str
        elif typing.get_origin(hint) is tuple:  # a repeatable option: a list on the command line
            kind = list[typing.get_args(hint)[0]]  # type: ignore[misc]
            default = list(default) if isinstance(default, tuple) else None
        else:
            args = [a for a in typing.get_args(hint) if a is not type(None)]
            base = args[0] if typing.get_origin(hint) in (typing.Union, types.UnionType) else hint
            kind = str if typing.get_origin(base) is typing.Literal else base
        annotation = kind | None if default is None else kind
        option = typer.Option(default, *flag.decls(), help=flag.help)
        params.append(
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation)
        )
    return params


def parse_settings(config_cls: type, values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` as the config takes them: each text option through its flag's ``parse``."""
    flags = flags_of(config_cls)
    out = dict(values)
    for k, v in values.items():
        parse = flags[k].parse if k in flags else None
        if parse is not None and v is not None:
            out[k] = parse(v)
        elif isinstance(v, list):  # a repeatable option's values, as the config's tuple
            out[k] = tuple(v)
    return out


def config_command(
    config_cls: type,
    command: str,
    run: Callable[..., None],
    targets: Sequence[tuple[str, Any, Any]],
    doc: str,
    profile_set: Collection[str] = (),
    quiet: bool = True,
) -> Callable[..., None]:
    """A typer command whose options are ``config_cls``'s declared settings (:func:`config_parameters`).

    The command takes its targets first (the inputs and the output folder or run directory),
    then one option per setting, then ``--quiet``, and calls ``run(*targets, quiet, **settings)``
    with the settings as the config takes them (:func:`parse_settings`); errors are one line
    (:func:`one_line_errors`), with field names written as the flags.

    Args:
        config_cls: The command's config dataclass.
        command: The command's name (for flags only some commands have).
        run: What the command does.
        targets: ``(parameter name, its typer argument or option, its annotation)`` each.
        doc: The command's one-line docstring.
        profile_set: Fields a profile sets (their options default to the profile's value).
        quiet: Whether the command has ``--quiet`` (one with no progress bar has not; ``run``
            then takes no ``quiet``).
    """
    heads = [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation)
        for name, option, annotation in targets
    ]
    quiet_param = inspect.Parameter(
        "quiet",
        inspect.Parameter.KEYWORD_ONLY,
        annotation=bool,
        default=typer.Option(False, "--quiet", "-q", help="No progress bar."),
    )

    def body(**values: Any) -> None:
        head = [values.pop(p.name) for p in heads]
        if quiet:
            head.append(values.pop("quiet"))
        run(*head, **parse_settings(config_cls, values))

    params = [*heads, *config_parameters(config_cls, command, profile_set), *([quiet_param] if quiet else [])]
    body.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    body.__name__ = body.__qualname__ = command.replace("-", "_")
    body.__doc__ = doc
    return one_line_errors(body)


def progress_bar(console: Console, quiet: bool) -> Progress:
    """The commands' progress bar: description, bar, done/total, a live-metrics field, elapsed time.

    Tasks are added with a ``live`` field (``bar.add_task(..., live="")``) that the caller
    updates with its metrics.
    """
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[live]}"),
        TimeElapsedColumn(),
        console=console,
        disable=quiet,
    )
