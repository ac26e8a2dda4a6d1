"""One output contract for every dlotk command that writes.

Every command that writes a folder marks it with what made it, in the record it writes anyway:

=====================  =============================================  ==================================
file in the folder     what it holds                                  made by
=====================  =============================================  ==================================
``eval.json``          an evaluation (``command``)                    ``dlotk eval``, ``dlotk demo``
``run.json``           a rig or twin run (``command``)                ``dlotk run``
``config.json``        a training run (``command``)                   ``dlotk train mbpo|sac``
``report.json``        a dynamics model (``created_by``)              ``dlotk train model``
``dataset.json``       a dataset (``meta.created_by``)                ``dlotk collect``, ``dataset ...``
``meta/info.json``     a LeRobot export (its ``dlotk`` record)        ``dlotk dataset export``
=====================  =============================================  ==================================

:func:`claim_folder` decides, before anything is written or simulated: a missing or empty
folder is created by the command; a folder holding the command's own earlier output is reused
(resumed, appended to or replaced: the caller's rule) or refused; a regular file, a folder
inside a file, or a non-empty folder of anything else is refused with one line naming what it
holds and what to do. :func:`claim_file` is the same rule for commands that write one file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

from dlotk.errors import DlotkError

Own = Literal["refuse", "reuse"]
"""What a command does with a folder that holds its own earlier output."""


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        blob = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return blob if isinstance(blob, dict) else None


def _command(blob: dict[str, Any] | None, key: str = "command") -> str:
    """The ``dlotk <cmd> [<sub>]`` part of a recorded command line ("" if none)."""
    words = str((blob or {}).get(key) or "").split()
    if len(words) < 2 or words[0] != "dlotk":
        return ""
    sub = words[2:3] if words[1] in ("train", "dataset", "rig") else []
    return " ".join([*words[:2], *[w for w in sub if not w.startswith("-")]])


def made_by(folder: Path) -> tuple[str, str] | None:
    """What dlotk output ``folder`` holds, as ``(what, command)``, or ``None`` if none.

    Example: ``("an evaluation", "dlotk demo")``, ``("a dataset", "dlotk collect")``.
    """
    for name, what in (
        ("eval.json", "an evaluation"),
        ("run.json", "a rig run"),
        ("config.json", "a training run"),
    ):
        if (folder / name).is_file():
            cmd = _command(_read_json(folder / name))
            if cmd:
                return what, cmd
    report = _read_json(folder / "report.json")
    if report is not None and (report.get("created_by") or ("ensemble" in report and "members" in report)):
        return "a dynamics model", str(report.get("created_by") or "dlotk train model")
    marker = _read_json(folder / "dataset.json")
    if marker is not None and marker.get("format") == "dlotk-dataset":
        by = _command(marker.get("meta") or {}, "created_by")
        return "a dataset", by or "the Python API (Dataset.create)"
    info = _read_json(folder / "meta" / "info.json")
    if info is not None and isinstance(info.get("dlotk"), dict):
        return "a LeRobot dataset", "dlotk dataset export"
    return None


def describe(folder: Path) -> str:
    """What a non-empty ``folder`` holds, for a message: ``an evaluation (dlotk eval)``."""
    found = made_by(folder)
    if found is not None:
        return f"{found[0]} of {found[1]}"
    names = sorted(p.name for p in folder.iterdir())
    shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
    return f"{len(names)} {'entry' if len(names) == 1 else 'entries'} not made by dlotk ({shown})"


def check_parents(path: Path, field: str = "out") -> None:
    """Refuse an output inside a file (``--out notes.txt/x``), which ``mkdir`` would trip on."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise DlotkError(f"{field}={path}: {parent} is a file, not a folder; give another path")
            return


def claim_folder(
    path: Path | str, command: str | Sequence[str], *, field: str = "out", own: Own = "refuse"
) -> bool:
    """Check that ``command`` may write its output folder ``path``; nothing is written.

    Args:
        path: The output folder.
        command: The command (``"dlotk eval"``), or the commands whose output counts as its own.
        field: The setting that named ``path``, for the message (the CLI writes its flag).
        own: ``"reuse"``: a folder holding the command's own output is returned as such (to
            resume, append to or replace, the caller's rule); ``"refuse"``: it is refused too.

    Returns:
        ``True`` when ``path`` holds the command's own earlier output, ``False`` when it is
        missing or empty (to be created).

    Raises:
        DlotkError: ``path`` is a file or inside one, holds another kind of output or anything
            not made by dlotk, or holds the command's own output and ``own="refuse"``.
    """
    path = Path(path)
    cmds = (command,) if isinstance(command, str) else tuple(command)
    check_parents(path, field)
    if path.exists() and not path.is_dir():
        raise DlotkError(
            f"{field}={path} is a file; give a folder (new or empty) for the output of {cmds[0]}"
        )
    if not path.exists() or not any(path.iterdir()):
        return False
    found = made_by(path)
    held = describe(path)
    if found is not None and found[1] in cmds:
        if own == "reuse":
            return True
        raise DlotkError(f"{field}={path} already holds {held}; choose another folder or delete it")
    raise DlotkError(
        f"{field}={path} holds {held}, not the output of {cmds[0]}; choose a new or empty folder"
    )


def claim_file(
    path: Path | str, command: str, *, field: str = "out", own: Callable[[Path], bool] | None = None
) -> bool:
    """Check that ``command`` may write the file ``path``; nothing is written.

    Args:
        path: The output file.
        command: The command, for the message.
        field: The setting that named ``path``.
        own: Whether an existing file at ``path`` is the command's own earlier output, to be
            replaced (``None``: every existing file is refused).

    Returns:
        ``True`` when ``path`` exists and is to be replaced.

    Raises:
        DlotkError: ``path`` is a folder or inside a file, or an existing file that is not
            the command's own.
    """
    path = Path(path)
    check_parents(path, field)
    if path.is_dir():
        raise DlotkError(f"{field}={path} is a folder; give a file name for the output of {command}")
    if not path.exists():
        return False
    if own is not None and own(path):
        return True
    raise DlotkError(
        f"{field}={path} exists and was not written by {command}; choose another file or delete it"
    )


def is_recording(path: Path) -> bool:
    """Whether ``path`` is a rerun recording (``.rrd``), judged by its magic bytes."""
    try:
        with open(path, "rb") as f:
            return f.read(3) == b"RRF"
    except OSError:
        return False


def claim_stem(stem: Path | str, command: str, outputs: Sequence[Path], *, field: str = "out") -> None:
    """Check the files a plot command writes from an output stem (``OUT.png``, ``OUT.md``, ...).

    A plot's files are derived from its inputs and a plot made again replaces them. Refused:
    a stem that is itself an existing file and not one of the outputs (``--out notes.txt``
    would write ``notes.png`` beside it), an output path that is a folder, a parent that is a
    file.

    Args:
        stem: The ``--out`` stem.
        command: The command, for the message.
        outputs: The paths the command writes.
        field: The setting that named ``stem``.

    Raises:
        DlotkError: As above.
    """
    stem = Path(stem)
    check_parents(stem, field)
    names = ", ".join(p.name for p in outputs)
    if stem.is_file() and stem not in outputs:
        raise DlotkError(
            f"{field}={stem} is a file; {command} takes a stem (it writes {names}); give another stem"
        )
    for p in outputs:
        if p.is_dir():
            raise DlotkError(f"{field}={stem}: {p} is a folder; {command} writes {names}; give another stem")


def write_atomic(path: Path | str, data: bytes | str) -> Path:
    """Write ``data`` to ``path`` through a synced temporary file beside it and a rename.

    A reader never sees half a file under the name, and a crash leaves either the old file or
    the new one (the data is on disk before the rename).
    """
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, p)
    return p
