"""``dlotk dataset``: inspect and validate datasets of MCAP episodes (thin wrappers over dlotk.logs)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from dlotk.cli.common import config_command, one_line_errors
from dlotk.errors import DataError
from dlotk.eval.suites import SuiteConfig, generate_suite, import_suite
from dlotk.logs.dataset import EPISODES, MARKER, Dataset
from dlotk.logs.lerobot import ExportConfig, export_lerobot, import_lerobot, read_info
from dlotk.logs.reader import check_episode, episode_info
from dlotk.logs.recover import partial_files, recover_partial
from dlotk.outputs import claim_folder

app = typer.Typer(
    help="Inspect and validate datasets (folders of MCAP episode files).\n\n"
    "Example: dlotk dataset info runs/demo",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

PathArg = Annotated[
    Path,
    typer.Argument(
        help=f"A dataset folder (holding {MARKER}), an eval/demo/run output folder (its episodes/ dataset) "
        "or a single episode .mcap file.",
        show_default=False,
    ),
]


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"  # pragma: no cover


def _when(t: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


def _kv_table(title: str, rows: list[tuple[str, str]]) -> Table:
    table = Table(title=title, show_header=False, title_justify="left")
    table.add_column("key", style="bold")
    table.add_column("value", overflow="fold")
    for k, v in rows:
        table.add_row(k, v)
    return table


def _require(path: Path) -> None:
    if not path.exists() and not path.name.endswith(".partial"):
        # OUT/episodes/ep-*.mcap of an eval, demo or run output folder is really
        # OUT/episodes/episodes/ep-*.mcap (OUT/episodes is the dataset).
        nested = path.parent / EPISODES / path.name
        if path.suffix == ".mcap" and nested.is_file():
            raise DataError(
                f"{path}: no such file; the episode files of {path.parent} are in {nested.parent}: {nested}"
            )
        raise DataError(f"{path}: no such file or folder; check the path")


def _file_info(path: Path, console: Console) -> None:
    info = episode_info(path)
    rows = [
        ("episode", info.episode_id),
        ("steps", str(info.n_steps)),
        ("time span", f"{info.t_start:.3f} .. {info.t_end:.3f} s (sim time)"),
        ("end reason", info.end_reason),
        ("final error", f"{info.final_error * 1000:.2f} mm"),
        ("size", _size(info.size_bytes)),
        ("schema version", str(info.schema_version)),
    ]
    console.print(_kv_table(str(path), rows))
    topics = Table("topic", "messages", title="topics", title_justify="left")
    for topic, n in sorted(info.messages.items()):
        topics.add_row(topic, str(n))
    console.print(topics)
    flat = {k: str(v) for k, v in sorted(info.config.items()) if not isinstance(v, (dict, list))}
    if flat:
        console.print(_kv_table("config", list(flat.items())))


@app.command(
    epilog="Examples: dlotk dataset info runs/demo    "
    "dlotk dataset info runs/demo/episodes/episodes/ep-000000.mcap"
)
@one_line_errors
def info(path: PathArg) -> None:
    """Print episodes, steps, topics, sizes, time span and a configuration summary.

    Reads only the index (repaired from the files when out of date), so it is fast.

    Use `dlotk dataset check` to validate every file.
    """
    _require(path)
    console = Console()
    if path.is_file():
        _file_info(path, console)
        return
    ds = Dataset.find(path)
    i = ds.info()
    lo, mean, hi = i.duration_s
    rows = [
        ("episodes", str(i.episodes)),
        ("steps", str(i.steps)),
        (
            "size",
            f"{_size(i.total_bytes)}"
            + (f" ({_size(i.total_bytes / i.episodes)} per episode)" if i.episodes else ""),
        ),
        ("episode length", f"{lo:.2f} / {mean:.2f} / {hi:.2f} s (min / mean / max, sim time)"),
        ("total sim time", f"{i.total_time_s:.1f} s"),
        ("recorded", f"{_when(i.recorded[0])} .. {_when(i.recorded[1])}" if i.recorded else "-"),
        ("end reasons", ", ".join(f"{k} ({n})" for k, n in i.end_reasons.items()) or "-"),
        ("schema versions", ", ".join(f"v{k} ({n})" for k, n in sorted(i.schema_versions.items())) or "-"),
    ]
    if i.unfinished or i.unreadable:
        rows.append(
            (
                "problems",
                f"{i.unfinished} unfinished, {i.unreadable} unreadable: run `dlotk dataset check`"
                + (f"; `dlotk dataset recover {path}` recovers the unfinished" if i.unfinished else ""),
            )
        )
    rows += [(f"meta.{k}", str(v)) for k, v in sorted(i.meta.items())]
    console.print(_kv_table(str(i.root), rows))
    topics = Table("topic", "messages", title="topics", title_justify="left")
    for topic, n in i.topics.items():
        topics.add_row(topic, str(n))
    console.print(topics)
    if i.config:
        console.print(_kv_table("configuration (over all episodes)", list(i.config.items())))


@app.command(
    epilog="Examples: dlotk dataset check runs/demo    "
    "dlotk dataset check runs/demo/episodes/episodes/ep-000003.mcap"
)
@one_line_errors
def check(path: PathArg) -> None:
    """Validate every episode file: opens, CRCs, schemas and versions, complete episodes.

    Prints OK, or one line `name: reason` per bad file (unfinished .partial files too), exit code 1.

    A missing path or a folder that is not a dataset: one `error:` line, exit code 2.
    """
    _require(path)
    if path.is_file() or path.name.endswith(".partial"):
        reason = check_episode(path)
        if reason is None:
            typer.echo(f"OK: {path} is a complete episode")
            return
        typer.echo(f"{path.name}: {reason}")
        raise typer.Exit(1)
    report = Dataset.find(path).check()
    if report.ok:
        typer.echo(f"OK: {report.checked} episode files checked in {report.root}")
        return
    for name, reason in report.problems:
        typer.echo(f"{name}: {reason}")
    typer.echo(f"{len(report.problems)} of {report.checked} files are bad", err=True)
    raise typer.Exit(1)


RECOVER_HELP = """Recover episodes whose writer was killed: each .partial file becomes a complete episode ending `crashed`, holding every step that reached the disk.

Writers flush at least once a second, so a kill -9, a power cut or a crash loses at most about the last second of the episode. The records are read until the first one cut short, written again as a valid MCAP file with its summary and a /dlotk/episode_end (end reason crashed), renamed to .mcap and added to the dataset's index; the .partial file is removed only then. A file whose writer is still running is refused, and a failure leaves the .partial file as it was. PATH is one .partial file, or a dataset folder (every .partial file in it).

Examples:

  dlotk dataset recover runs/demo

  dlotk dataset recover runs/demo/episodes/episodes/ep-000004.mcap.partial

  dlotk dataset check runs/demo
"""


@app.command("recover", help=RECOVER_HELP)
@one_line_errors
def recover(
    path: Annotated[
        Path,
        typer.Argument(
            help="A .mcap.partial file, or a dataset folder (all its .partial files).", show_default=False
        ),
    ],
) -> None:
    """Recover .partial episode files (see RECOVER_HELP)."""
    if path.is_file() or path.name.endswith(".partial"):
        r = recover_partial(path)  # the one file asked for: a failure is the command's error
        files, results = [path], [r]
    else:
        _require(path)
        files, results = partial_files(path), []
    if not files:
        typer.echo(f"nothing to recover: no .partial files in {path}")
        return
    failed = 0
    for f in files:
        try:
            r = results[0] if results else recover_partial(f)
        except DataError as exc:
            failed += 1
            typer.echo(f"{f.name}: not recovered: {str(exc).removeprefix(f'{f}: ')}", err=True)
            continue
        where = " (indexed)" if r.indexed else ""
        typer.echo(
            f"recovered {r.path}{where}: {r.n_steps} steps, {r.t_end:.2f} s (sim time), end reason crashed; "
            f"{r.readable_bytes} of {r.partial_bytes} bytes were readable"
        )
    if failed:
        typer.echo(
            f"{failed} of {len(files)} files could not be recovered; they are left as they were", err=True
        )
        raise typer.Exit(1)


SUITE_HELP = """Generate an evaluation suite: cases (initial state, target) reachable by construction, each logged as the simulated episode that reached its target.

straight: targets reached from the straight DLO by a scripted exploration of 15-60 steps, at least --min-error from the start. diverse: an initial state reached from straight, then a target reached from it; every fourth case is driven to bend the other way, and every case whose bend changes sign is tagged opposite_curvature. The manifest (OUT/suite.json) lists every case; `dlotk eval --suite OUT` runs it. The shipped suites were made with the seeds in datasets/README.md.

Examples:

  dlotk dataset suite --kind straight --cases 50 --seed 20261213 --out datasets/eval_straight

  dlotk dataset suite --kind diverse --cases 50 --seed 20261214 --out datasets/eval_diverse

  dlotk dataset suite --kind diverse --cases 10 --seed 7 --out runs/my-suite

  dlotk dataset suite --kind straight --tier curled --cases 10 --seed 7 --out runs/curled

  dlotk dataset suite --kind diverse --tier opposite --cases 10 --seed 7 --out runs/opposite

--tier large draws longer walks (60-150 steps) and keeps cases whose initial error is 150-300 mm; --tier curled drives the grippers from the straight start to a curl (ends 0.2-0.45 L apart, turned 1.1-1.9 rad towards each other) and adds a few scripted steps; --tier s-shape turns both ends 0.95-1.3 rad the same way at a long span and closes them to 0.55-0.8 L, keeping S shapes with a lobe of at least 40 mm on each side of the chord; --tier opposite (--kind diverse) drives to a strong arc (ends 0.5-0.75 L apart, turned 0.8-1.4 rad towards each other) for the initial state, then through the snap to its mirror image for the target (both bent by at least 40 mm, opposite ways). All four ship as suites: dlotk eval --suite straight-large | straight-curled | straight-s-shape | diverse-opposite.

With --from-shapes FILE the targets come from another tool instead (a simulator, motion capture, a tracked cable): .npy (P, D) or (N, P, D), or .csv with one shape per line or a long table with a header (shape, x, y[, z]); any number of points, 2D or 3D (the (x, y) part is used, with a note where z varies by more than 3 mm). Each shape is resampled by arc length to the 13 keypoints, optionally scaled to the DLO's length (--scale-to-length) and placed (--align ends-on-x, --center X Y); every target is reached from the straight start. Shapes the grippers cannot hold are listed with the reason and skipped (--strict refuses the file instead). The suite's card (OUT/README.md) records the file's SHA-256, the transform and what was skipped.

  dlotk dataset suite --from-shapes mocap.csv --units mm --scale-to-length --align ends-on-x --out runs/mocap-suite
"""


def _suite(out: Path, quiet: bool, **settings: Any) -> None:
    """Generate an evaluation suite (see SUITE_HELP)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    cfg = SuiteConfig(out=out, **settings)
    if cfg.from_shapes is not None:
        _import_suite(cfg)
        return
    kind, cases = cfg.kind, cfg.cases
    t0 = time.perf_counter()
    with Progress(
        TextColumn("[bold]suite"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[live]}"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=quiet,
    ) as bar:
        task = bar.add_task("suite", total=cases, live="")
        s = generate_suite(
            cfg, lambda p: bar.update(task, completed=p.done, live=f"{p.live['attempts']} draws")
        )
    n_opp = sum("opposite_curvature" in c.tags for c in s.cases)
    errs = sorted(c.initial_error * 1e3 for c in s.cases)
    typer.echo(
        f"wrote {len(s)} {kind} cases ({n_opp} opposite-curvature; initial error median {errs[len(errs) // 2]:.0f} mm, "
        f"{errs[0]:.0f}-{errs[-1]:.0f} mm) to {out} in {time.perf_counter() - t0:.1f} s"
    )


def _import_suite(cfg: SuiteConfig) -> None:
    """``dataset suite --from-shapes``: import, list what was skipped and why, summarise."""
    assert cfg.from_shapes is not None
    suite, got = import_suite(cfg)
    for i, why in got.skipped:
        typer.echo(f"skipped shape {i}: {why}", err=True)
    for i, note in got.notes:
        typer.echo(f"note: shape {i}: {note}", err=True)
    errs = sorted(c.initial_error * 1e3 for c in suite.cases)
    typer.echo(
        f"wrote {len(suite)} of {got.total} shapes of {cfg.from_shapes} as targets from {cfg.init} "
        f"({len(got.skipped)} skipped; initial error median {errs[len(errs) // 2]:.0f} mm, "
        f"{errs[0]:.0f}-{errs[-1]:.0f} mm) to {cfg.out}; its card: {cfg.out / 'README.md'}"
    )


suite = config_command(
    SuiteConfig,
    "suite",
    _suite,
    [("out", typer.Option(..., "--out", "-o", help="Suite folder to create."), Path)],
    "Generate an evaluation suite (see SUITE_HELP).",
)
app.command("suite", help=SUITE_HELP)(suite)


EXPORT_HELP = """Export a dataset in another format; --format lerobot writes a LeRobot v3.0 dataset.

One frame per observation: observation.state (26 keypoint coordinates, then both gripper poses), observation.goal, action (the increment that followed; zeros with action.valid false on the last frame), next.reward, next.done, ...; every element is named in meta/info.json. Camera frames (/camera/image) become VP9 video per episode. `rerun` opens the result (rerun.experimental.LeRobotReader) and `dlotk dataset import` turns it back into the same dataset.

Examples:

  dlotk dataset export datasets/eval_straight --format lerobot --out runs/eval_straight_lerobot

  dlotk dataset export runs/twin/episodes --format lerobot --out runs/twin_lerobot
"""


def _export(path: Path, out: Path, quiet: bool, **settings: Any) -> None:
    """Export a dataset (see EXPORT_HELP)."""
    cfg = ExportConfig(path, out, **settings)
    _require(path)
    claim_folder(out, "dlotk dataset export")  # before the bar opens
    ds = Dataset.find(path)
    if not cfg.skip_bad:
        ds.readable_ids()  # refuse unreadable files before the bar opens; with --skip-bad export names them
    n = len(ds)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]export"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=quiet or n <= 3,  # a bar only for more than a few episodes
    ) as bar:
        task = bar.add_task("export", total=n)
        rep = export_lerobot(
            path,
            out,
            video=cfg.video,
            progress=lambda p: bar.update(task, completed=p.done),
            skip_bad=cfg.skip_bad,
        )
    video = f"{rep.videos} videos" if rep.videos else f"no video ({rep.video_note})"
    typer.echo(
        f"wrote LeRobot v3.0 dataset {rep.out}: {rep.episodes} episodes, {rep.frames} frames, {video}, "
        f"{_size(rep.bytes)}"
    )


export = config_command(
    ExportConfig,
    "export",
    _export,
    [
        (
            "path",
            typer.Argument(help=f"A dataset folder (holding {MARKER}).", show_default=False),
            Path,
        ),
        (
            "out",
            typer.Option(..., "--out", "-o", help="Folder to create (must not exist or be empty)."),
            Path,
        ),
    ],
    "Export a dataset (see EXPORT_HELP).",
)
app.command("export", help=EXPORT_HELP)(export)


IMPORT_HELP = """Import a LeRobot v3.0 dataset written by `dlotk dataset export` into a new dlotk dataset.

Episodes keep their ids, configurations and end reasons, and every array comes back bit for bit (float64); video frames come back as /camera/image JPEG frames, one per observation. A LeRobot dataset made by other tools is refused (it lacks the dlotk record).

Examples:

  dlotk dataset import runs/eval_straight_lerobot --out runs/eval_straight_again

  dlotk dataset check runs/eval_straight_again
"""


@app.command("import", help=IMPORT_HELP)
@one_line_errors
def import_(
    path: Annotated[Path, typer.Argument(help="A LeRobot v3.0 dataset folder (holding meta/info.json).")],
    out: Path = typer.Option(..., "--out", "-o", help="dlotk dataset folder to create (new or empty)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Import a LeRobot dataset (see IMPORT_HELP)."""
    _require(path)
    claim_folder(out, "dlotk dataset import")  # before the bar opens
    n = int(read_info(path).get("total_episodes", 0))
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]import"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=quiet or n <= 3,  # a bar only for more than a few episodes
    ) as bar:
        task = bar.add_task("import", total=n)
        ds = import_lerobot(path, out, progress=lambda p: bar.update(task, completed=p.done))
    i = ds.info()
    typer.echo(
        f"wrote dlotk dataset {ds.root}: {i.episodes} episodes, {i.steps} steps, {_size(i.total_bytes)}"
    )


from dlotk.cli.dataset_ops import register as _register_ops  # noqa: E402 - card, merge, split, filter

_register_ops(app)
