"""``dlotk replay``: turn logged episodes into a rerun recording (.rrd) or open a viewer."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import typer

from dlotk.cli.common import config_command
from dlotk.errors import DataError
from dlotk.logs.types import EpisodeData
from dlotk.outputs import claim_file, is_recording
from dlotk.viz.config import ReplayConfig

# Typer (rich help) keeps the line breaks of this text and wraps long lines itself, so each
# paragraph is one line and the examples keep their layout.
HELP = """Replay episodes in the rerun viewer.

PATH is a dataset folder (every episode, or those named by --episode; the output folder of `dlotk eval`, `demo` or `run` replays its episodes/ dataset), a single .mcap episode file, or a training run's curriculum folder (RUN/curriculum, from `dlotk train mbpo --curriculum ...`), which replays the self-curriculum on an epoch timeline: candidates coloured by difficulty, the chosen goals, the initial shape. All episodes go into one recording, each under episodes/<id>/, with a ready-made layout: the scene in the table frame (x right, y up), the shape error e in mm of all episodes overlaid, the reward terms, the acting stage and the configuration.

Without --out or --spawn the recording is written to <PATH stem>.rrd next to PATH (or in the current folder if that one is not writable).

Examples:

  dlotk replay runs/demo                 # writes runs/demo.rrd
  dlotk replay runs/demo -e ep-000000 -e ep-000003 --out cmp.rrd
  dlotk replay runs/demo/episodes/episodes/ep-000003.mcap --spawn
  dlotk replay runs/mbpo-s0/curriculum   # writes runs/mbpo-s0/curriculum.rrd
  rerun runs/demo.rrd                    # open it again later
"""


_MAX_LISTED_IDS = 5


def _unknown_ids_message(unknown: list[str], valid: list[str]) -> str:
    shown = ", ".join(valid[:_MAX_LISTED_IDS])
    more = f", … ({len(valid)} in all)" if len(valid) > _MAX_LISTED_IDS else ""
    names = ", ".join(repr(u) for u in unknown)
    what = "episode id" if len(unknown) == 1 else "episode ids"
    return (
        f"unknown {what} {names}; valid ids: {shown}{more}"
        if valid
        else f"unknown {what} {names}; the dataset is empty"
    )


def load_episodes(path: Path, episode_ids: list[str] | None, skip_bad: bool = False) -> list[EpisodeData]:
    """Read the episodes to replay from a dataset folder or one ``.mcap`` file.

    Args:
        path: Dataset root folder (or an output folder holding one as ``episodes/``) or
            episode ``.mcap`` file.
        episode_ids: Episodes to keep, in this order; ``None`` or empty for all of them.
        skip_bad: Leave unreadable episode files out, with a warning each, instead of failing.

    Returns:
        The episodes, in dataset order when ``episode_ids`` is not given.

    Raises:
        DataError: If ``path`` is missing or of the wrong kind, an id is unknown, or a file is
            unreadable and not ``skip_bad`` (raised by the logs module).

    """
    # Imported here: the logs module pulls in MCAP and protobuf, which `dlotk --help` and the
    # other commands should not pay for.
    if path.is_dir():
        from dlotk.logs.dataset import Dataset

        dataset = Dataset.find(path)
        if episode_ids:
            # Only the named episodes matter: a bad file among the others is no reason to stop,
            # and a named bad one fails below with its own reason, not as an unknown id.
            valid = dataset.episode_ids()
            known = set(valid) | {name.removesuffix(".mcap") for name in dataset.unreadable()}
            unknown = [i for i in episode_ids if i not in known]
            if unknown:
                raise DataError(_unknown_ids_message(unknown, valid))
            chosen = list(dict.fromkeys(episode_ids))  # keep the user's order, drop repeats
        else:
            chosen = dataset.readable_ids(skip_bad)
        if not chosen:
            raise DataError(f"dataset {path} has no episodes to replay")
        episodes = []
        for i in chosen:
            try:
                episodes.append(dataset.read(i))
            except DataError as exc:  # a summary that reads but a body that does not (CRC)
                if not skip_bad:
                    raise
                print(f"warning: skipped {exc}", file=sys.stderr)
        if not episodes:
            raise DataError(f"dataset {path} has no readable episodes to replay")
        return episodes
    if path.is_file():
        if path.suffix != ".mcap":
            raise DataError(f"{path} is neither a dataset folder nor an .mcap episode file")
        from dlotk.logs.reader import read_episode

        ep = read_episode(path)
        if episode_ids and any(i != ep.episode_id for i in episode_ids):
            unknown = [i for i in episode_ids if i != ep.episode_id]
            raise DataError(_unknown_ids_message(unknown, [ep.episode_id]) + f" (the only one in {path})")
        return [ep]
    raise DataError(f"{path} does not exist; give a dataset folder or an .mcap episode file")


def _stem(path: Path) -> str:
    # A folder's whole name (a dataset "sweep.v2" stays "sweep.v2"), a file's name less ".mcap".
    resolved = path.resolve()
    return (resolved.stem if resolved.is_file() else resolved.name) or "replay"


def default_output(path: Path) -> Path:
    """``<stem>.rrd`` next to ``path``, or in the current folder if that is not writable."""
    parent = path.resolve().parent
    if not os.access(parent, os.W_OK):
        parent = Path.cwd()
    return parent / f"{_stem(path)}.rrd"


def _is_curriculum(path: Path) -> bool:
    """A run's ``curriculum/`` folder (``epoch-NNNN.mcap`` records) or one such file."""
    if path.is_dir():
        return any(path.glob("epoch-*.mcap")) and not (path / "index.jsonl").exists()
    return path.is_file() and path.name.startswith("epoch-") and path.suffix == ".mcap"


def _replay_curriculum(path: Path, out: Path | None, spawn: bool) -> None:
    # rerun, MCAP and protobuf: loaded only when a recording is made.
    from dlotk.logs.curriculum_record import read_curriculum_epoch
    from dlotk.viz.curriculum_view import curriculum_to_recording

    files = sorted(path.glob("epoch-*.mcap")) if path.is_dir() else [path]
    records = [read_curriculum_epoch(f) for f in files]
    written = curriculum_to_recording(records, out, spawn=spawn, recording_name=_stem(path))
    n = len(records)
    summary = f"{n} curriculum epoch{'s' if n != 1 else ''}"
    if written is not None:
        typer.echo(f"wrote {written} ({summary}); open it with: rerun {written}")
    else:
        typer.echo(f"sent {summary} to a new rerun viewer")


def _replay(path: Path, episode: list[str] | None, out: Path | None, **settings: Any) -> None:
    """Replay episodes in the rerun viewer (see HELP)."""
    cfg = ReplayConfig(path, tuple(episode or ()), out, **settings)
    out = cfg.out
    if out is None and not cfg.spawn:
        out = default_output(path)
    if out is not None:
        # Before any episode is read: a refused --out costs nothing on a large dataset.
        claim_file(out, "dlotk replay", own=is_recording)
    if _is_curriculum(path):
        _replay_curriculum(path, out, cfg.spawn)
        return
    from dlotk.viz.replay import episodes_to_recording  # rerun: loaded only when a recording is made

    episodes = load_episodes(path, list(cfg.episodes) or None, cfg.skip_bad)
    written = episodes_to_recording(episodes, out=out, spawn=cfg.spawn, recording_name=_stem(path))
    n = len(episodes)
    summary = f"{n} episode{'s' if n != 1 else ''}"
    if written is not None:
        typer.echo(f"wrote {written} ({summary}); open it with: rerun {written}")
    else:
        typer.echo(f"sent {summary} to a new rerun viewer")


replay = config_command(
    ReplayConfig,
    "replay",
    _replay,
    [
        (
            "path",
            typer.Argument(
                ..., help="Dataset folder, or one .mcap episode file.", metavar="PATH", show_default=False
            ),
            Path,
        ),
        (
            "episode",
            typer.Option(
                None,
                "--episode",
                "-e",
                metavar="ID",
                help="Episode id to replay (repeat for several). Default: every episode in the dataset.",
                show_default=False,
            ),
            list[str] | None,
        ),
        (
            "out",
            typer.Option(
                None,
                "--out",
                "-o",
                metavar="FILE",
                help="Write the recording to this .rrd file.",
                show_default=False,
            ),
            Path | None,
        ),
    ],
    "Replay episodes in the rerun viewer (see HELP).",
    quiet=False,
)
