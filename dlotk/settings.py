"""One declaration per setting: a config field carries its command-line flag, help and range.

A command's config dataclass declares each field that a user sets with :func:`setting`; from
those declarations alone the command line is built (:func:`dlotk.cli.common.config_options`),
the ranges and choices are checked (:func:`check_settings`), and a run's record writes the command that sets
it again (:func:`dlotk.rl.export.reproduce_command`). Nothing about a flag is written twice.

The library speaks in fields: validation errors name ``field=value``, and the command line
writes them as the flags (:func:`dlotk.cli.common.flag_names`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

FLAG = "dlotk.flag"
"""The key of a field's :class:`Flag` in its ``dataclasses.field`` metadata."""


@dataclass(frozen=True)
class Flag:
    """How one config field is set on the command line.

    Attributes:
        name: The long option (``"--epoch-steps"``); for a switch its positive form.
        help: The option's help text.
        short: A one-letter alias (``"-n"``), or ``None``.
        lo: Least allowed value of a number (inclusive), or ``None``.
        hi: Largest allowed value of a number (inclusive), or ``None``.
        commands: The commands that have the option (empty: every command the config serves).
        off: A switch's negative form (``"--no-visuals"``): the field is a bool.
        choices: The values a text option accepts (checked by the config itself).
        parse: Turns the option's text into the field's value (the option is then text).
        show: Writes the field's value as the option's text (the inverse of ``parse``).
        always: A reproduce command writes it even where it equals the profile's.
        learned: Whether it changes what a run learns; where the work runs (a Ray address,
            a task size) does not, and a reproduce command leaves it out.
    """

    name: str
    help: str
    short: str | None = None
    lo: float | None = None
    hi: float | None = None
    commands: tuple[str, ...] = ()
    off: str | None = None
    choices: tuple[str, ...] = ()
    parse: Callable[[str], Any] | None = None
    show: Callable[[Any], str] | None = None
    always: bool = False
    learned: bool = True

    def decls(self) -> tuple[str, ...]:
        """The declarations typer takes (``"--visuals/--no-visuals"`` for a switch, then the alias)."""
        long = f"{self.name}/{self.off}" if self.off else self.name
        return (long, self.short) if self.short else (long,)

    def argument(self, value: Any) -> str:
        """``value`` on a command line: ``--flag VALUE``, or the switch's form."""
        if self.off:
            return self.name if value else self.off
        return f"{self.name} {self.show(value) if self.show else value}"


def setting(default: Any, flag: str, help: str, **kwargs: Any) -> Any:
    """A dataclass field set by ``flag`` (see :class:`Flag` for ``kwargs``)."""
    return field(default=default, metadata={FLAG: Flag(flag, help, **kwargs)})


def flags_of(cls: type) -> dict[str, Flag]:
    """Field name -> :class:`Flag` of every field of dataclass ``cls`` declared with :func:`setting`."""
    return {f.name: f.metadata[FLAG] for f in fields(cls) if FLAG in f.metadata}


def check_settings(config: Any) -> None:
    """Check every declared setting of ``config``: numbers against their range, text against its choices.

    A setting whose flag parses its text (``Flag.parse``) holds the parsed value, so its
    choices, which are the flag's, are left to the config. A repeatable option (a tuple
    field) is checked value by value.

    Raises:
        ValueError: ``field=value is out of range [lo, hi]`` or ``field='value' is not one
            of ...`` for the first one outside.
    """
    for name, flag in flags_of(type(config)).items():
        value = getattr(config, name)
        values = value if isinstance(value, tuple) else (value,)
        if flag.choices and flag.parse is None:
            for v in values:
                if v not in flag.choices:
                    raise ValueError(f"{name}={v!r} is not one of {', '.join(flag.choices)}")
        if flag.lo is None and flag.hi is None:
            continue
        lo = -math.inf if flag.lo is None else flag.lo
        hi = math.inf if flag.hi is None else flag.hi
        for v in values:
            if v is None or isinstance(v, (str, bool)):
                continue
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name}={v} is out of range [{_number(lo)}, {_number(hi)}]")


def _number(x: float) -> str:
    """``x`` as a range bound reads: ``10000000``, not ``1e+07``."""
    return str(int(x)) if math.isfinite(x) and float(x).is_integer() else f"{x:g}"
