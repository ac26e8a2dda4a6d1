"""``dlotk dataset card|merge|split|filter``: dataset cards and whole-dataset copies (dlotk.logs.ops).

Registered on the ``dlotk dataset`` app by :func:`register` (called at the end of cli/dataset.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.table import Table

from dlotk.cli.common import config_command, one_line_errors
from dlotk.logs.card import read_card
from dlotk.logs.dataset import Dataset
from dlotk.logs.ops import (
    WHERE_KEYS,
    FilterConfig,
    MergeConfig,
    OpResult,
    SplitConfig,
    filter_dataset,
    parse_ratios,
)
from dlotk.logs.ops import merge as do_merge
from dlotk.logs.ops import split as do_split

CARD_HELP = """Regenerate a dataset's card, <PATH>/README.md: YAML front matter (name, license, dlotk and schema versions, setup, material, counts, initial conditions, how it was produced) and a short description.

dlotk writes the card when a dataset is created and keeps it current as episodes are added; this rewrites it now (e.g. after copying episode files in by hand). A description in dataset.json's meta ("description") is kept.

Examples:

  dlotk dataset card datasets/diverse_shapes

  dlotk dataset card runs/demo
"""

MERGE_HELP = """Merge datasets into a new one: every episode file is copied (never re-simulated), the sources are not touched.

The schema versions must agree, and so must the env setups (material, workspace boxes, step bounds, sim step); otherwise one line names the two datasets and the first differing field. --allow-mixed merges different setups anyway (e.g. eval episodes at several stiffnesses). Episodes keep their ids; ids already taken by an earlier source get the next free ids, and OUT/origin.json maps every episode to its source and old id.

Examples:

  dlotk dataset merge runs/demo-train runs/demo-val --out runs/demo-again

  dlotk dataset merge runs/eval-straight runs/stiff --out runs/eval-all --allow-mixed
"""

SPLIT_HELP = """Split a dataset by episode into new datasets, one per ratio (weights, normalised: 0.8,0.2 = 8,2).

Episodes are shuffled with --seed (same seed, same split), then cut; the parts are disjoint, together hold every episode, keep their ids and are copied byte for byte. Give one --out per ratio, in order.

Examples:

  dlotk dataset split runs/demo --ratios 0.8,0.2 --out runs/demo-train --out runs/demo-val

  dlotk dataset split runs/demo --ratios 2,1,1 --seed 3 --out runs/tr --out runs/va --out runs/te
"""


def _where_help() -> str:
    keys = "\n\n".join(f"  {k}: {h}" for k, (h, _) in WHERE_KEYS.items())
    return f"""Copy the episodes that match every --where condition into a new dataset (byte for byte; the source is not touched).

A condition is KEY=VALUE or KEY!=VALUE; several --where are ANDed. Numbers compare as numbers, anything else as text (case-insensitive; booleans are true/false). Keys:

{keys}

  config.KEY: any flattened config key (`dlotk dataset info` lists them), e.g. config.env.material.young=5e6

Examples:

  dlotk dataset filter runs/demo --where suite=diverse-opposite --out runs/demo-opposite

  dlotk dataset filter runs/eval-straight --where controller=two-stage --where success=true --out runs/ts-ok

  dlotk dataset filter runs/demo --where controller!=servo --out runs/demo-two-stage
"""


def _summary(title: str, results: list[OpResult]) -> None:
    table = Table("dataset", "episodes", "steps", "renumbered", title=title, title_justify="left")
    for r in results:
        table.add_row(str(r.out), str(r.episodes), str(r.steps), str(len(r.renamed)))
    Console().print(table)
    for r in results:
        for new, (src, old) in sorted(r.renamed.items()):
            typer.echo(f"  {new} <- {src}/{old}")


_DATASET = ("path", typer.Argument(..., help="A dataset folder.", show_default=False), Path)
"""The source dataset argument of split and filter (a ``config_command`` target)."""
_NEW_OUT = ("out", typer.Option(..., "--out", "-o", help="New dataset folder (must not exist)."), Path)
"""The new dataset of merge and filter."""


def register(app: typer.Typer) -> None:
    """Add the card, merge, split and filter commands to ``app``."""

    @app.command("card", help=CARD_HELP)
    @one_line_errors
    def card(path: Path = typer.Argument(..., help="A dataset folder.", show_default=False)) -> None:
        ds = Dataset.find(path)  # a dataset, or the one an eval/demo/run output folder holds
        written = ds.write_card()
        fm = read_card(ds.root)
        typer.echo(
            f"wrote {written}: {fm['episodes']} episodes, {fm['steps']} steps, schema v{fm['schema_version']}"
        )

    def _merge(sources: list[Path], out: Path, **settings: Any) -> None:
        _summary("merged", [do_merge(sources, out, **settings)])  # it validates as MergeConfig

    merge = config_command(
        MergeConfig,
        "merge",
        _merge,
        [
            (
                "sources",
                typer.Argument(..., help="Two or more dataset folders.", show_default=False),
                list[Path],
            ),
            _NEW_OUT,
        ],
        "Merge datasets (see MERGE_HELP).",
        quiet=False,
    )
    app.command("merge", help=MERGE_HELP)(merge)

    def _split(path: Path, ratios: str, outs: list[Path], **settings: Any) -> None:
        _summary("split", do_split(path, parse_ratios(ratios), outs, **settings))  # as SplitConfig

    split = config_command(
        SplitConfig,
        "split",
        _split,
        [
            _DATASET,
            (
                "ratios",
                typer.Option(..., "--ratios", "-r", help="Comma-separated weights, e.g. 0.8,0.2."),
                str,
            ),
            ("outs", typer.Option(..., "--out", "-o", help="One new folder per ratio (repeat)."), list[Path]),
        ],
        "Split a dataset (see SPLIT_HELP).",
        quiet=False,
    )
    app.command("split", help=SPLIT_HELP)(split)

    def _filter(path: Path, where: list[str], out: Path) -> None:
        _summary("filtered", [filter_dataset(path, where, out)])  # as FilterConfig

    filter_ = config_command(
        FilterConfig,
        "filter",
        _filter,
        [
            _DATASET,
            (
                "where",
                typer.Option(..., "--where", "-w", help="KEY=VALUE or KEY!=VALUE (repeat: AND)."),
                list[str],
            ),
            _NEW_OUT,
        ],
        "Filter a dataset (see the filter help).",
        quiet=False,
    )
    app.command("filter", help=_where_help())(filter_)
