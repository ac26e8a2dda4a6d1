"""Every example in every command's ``--help`` is true: it parses, and the cheap ones run after `dlotk demo`.

Help examples that failed (issue 18): ``dlotk dataset info runs/demo`` and
``dlotk dataset check runs/demo/episodes/ep-000003.mcap`` named paths that a demo does not
write. This walks the whole command tree: each leaf command has examples; each ``dlotk``
example parses with its command's own options (unknown flags, bad choices and missing
required options fail here); each input path under ``runs/`` exists after the demo or is
written by another example; and the examples of the inspection and dataset commands run for
real, in order, in a temporary folder holding a fresh ``dlotk demo`` (training, collection
and evaluation examples take minutes to hours, so they are parsed, not run).
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import typer.main
from helpers import invoke

from dlotk.cli.main import app

REPO = Path(__file__).resolve().parents[1]

# Commands whose examples run for real after the demo (seconds each on two cores).
RUN = {
    ("dataset", c) for c in ("info", "check", "card", "filter", "split", "export", "import", "recover")
} | {("replay",)}
# Flags whose value is a path the command writes.
OUTPUT_FLAGS = {"--out", "-o", "--run-dir", "--calibration", "--tuned-out"}
# Placeholders for the user's own files and cluster (an example cannot ship them).
USER_INPUTS = ("my_targets.csv", "lab.toml", "HEAD:6379")


def _leaves(cmd: Any, path: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    subs = getattr(cmd, "commands", None)
    if subs:
        for name, sub in sorted(subs.items()):
            yield from _leaves(sub, (*path, name))
    else:
        yield path, cmd


LEAVES = dict(_leaves(typer.main.get_command(app)))


def _examples(cmd: Any) -> list[str]:
    """The example command lines of a help text or epilog (after "Examples:")."""
    text = (cmd.help or "") + "\n" + (cmd.epilog or "")
    at = text.find("Examples:")
    if at < 0:
        return []
    # An epilog is one line: its examples are separated by runs of spaces.
    tail = re.sub(r"\s{2,}(?=(dlotk|rerun) )", "\n", text[at + len("Examples:") :])
    lines = [ln.split("  #")[0].strip() for ln in tail.splitlines()]
    return [ln for ln in lines if ln.startswith(("dlotk ", "rerun "))]


EXAMPLES = [(path, ex) for path, cmd in LEAVES.items() for ex in _examples(cmd)]


def _resolve(words: list[str]) -> tuple[tuple[str, ...], list[str]]:
    """The leaf command an example's words name, and the words after it."""
    path: tuple[str, ...] = ()
    rest = list(words)
    while rest and (*path, rest[0]) in {p[: len(path) + 1] for p in LEAVES}:
        path = (*path, rest.pop(0))
        if path in LEAVES:
            break
    return path, rest


def _outputs(words: list[str]) -> list[str]:
    return [words[i + 1] for i, w in enumerate(words[:-1]) if w in OUTPUT_FLAGS]


PRODUCED = {o for _, ex in EXAMPLES for o in _outputs(shlex.split(ex))} | {"runs/demo"}


def _inputs(path: tuple[str, ...], rest: list[str]) -> list[str]:
    """The paths under ``runs/`` an example reads (positional arguments, --suite/--target/--policy)."""
    skip_next = False
    found = []
    for i, w in enumerate(rest):
        if skip_next:
            skip_next = False
            continue
        if w.startswith("-"):
            skip_next = w in OUTPUT_FLAGS or "=" in w
            if w in ("--suite", "-s", "--target", "--policy", "--model", "--goals"):
                nxt = rest[i + 1] if i + 1 < len(rest) else ""
                if nxt.startswith("runs/"):
                    found.append(nxt)
                skip_next = True
            continue
        if w.startswith("runs/"):
            found.append(w)
    return found


def test_every_command_has_examples() -> None:
    missing = [" ".join(p) for p, cmd in LEAVES.items() if not _examples(cmd)]
    assert len(LEAVES) > 20 and not missing, missing


@pytest.mark.parametrize(("path", "example"), EXAMPLES, ids=[e for _, e in EXAMPLES])
def test_example_parses_and_its_inputs_exist_somewhere(path: tuple[str, ...], example: str) -> None:
    words = shlex.split(example)
    if words[0] == "rerun":
        assert words[1] in PRODUCED or any(words[1].startswith(p) for p in PRODUCED), example
        return
    leaf, rest = _resolve(words[1:])
    assert leaf in LEAVES, f"{example}: no command {leaf}"
    cmd = LEAVES[leaf]
    # Click parses and converts every option (typer's vendored click: make_context runs no callback).
    cmd.make_context(" ".join(("dlotk", *leaf)), list(rest))
    for p in _inputs(leaf, rest):
        if "*" in p or any(u in p for u in USER_INPUTS):
            continue
        assert any(p == q or p.startswith(q.rstrip("/") + "/") for q in PRODUCED), (
            f"{example}: {p} is written by no example (nor by dlotk demo)"
        )


@pytest.fixture(scope="module")
def after_demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    root = tmp_path_factory.mktemp("examples")
    # Copies, since card, export and suite examples write into datasets/.
    shutil.copytree(REPO / "datasets", root / "datasets")
    cwd = Path.cwd()
    os.chdir(root)
    try:
        result = invoke("demo", "--cases", "1", "--workers", "1", "-q")
        assert result.exit_code == 0, result.output
        yield root
    finally:
        os.chdir(cwd)


def test_inspection_and_dataset_examples_run_after_the_demo(after_demo: Path) -> None:
    ran = []
    for path, example in EXAMPLES:
        words = shlex.split(example)
        if words[0] != "dlotk":
            continue
        leaf, rest = _resolve(words[1:])
        if leaf not in RUN or "--spawn" in rest:  # --spawn opens a viewer window
            continue
        if not all(Path(p).exists() for p in _inputs(leaf, rest)):
            continue  # its input is made by a training or collection example
        result = invoke(*words[1:])
        assert result.exit_code == 0, f"{example} (from dlotk {' '.join(path)} --help):\n{result.output}"
        ran.append(example)
    # The demo's own examples are among them: info, check, card, filter and split of runs/demo.
    assert sum("runs/demo" in e for e in ran) >= 8, ran
    for words in (shlex.split(ex) for _, ex in EXAMPLES if ex.startswith("rerun runs/demo")):
        assert Path(words[1]).exists(), words
