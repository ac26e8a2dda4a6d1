"""A dataset: a folder of per-episode MCAP files plus an index, that only grows by complete episodes.

Layout of ``<root>``::

    dataset.json          format marker, creation time, the caller's meta dict
    episodes/<id>.mcap    one complete episode each (written as <id>.mcap.partial, then renamed)
    index.jsonl           one line per complete episode, appended after the rename
    .next_id              id allocation counter (see :meth:`Dataset.allocate_ids`)
    .lock                 fcntl lock shared by every process writing into the dataset
    .cache/               Arrow cache for training, derived from the MCAP files (see cache.py)

The MCAP files are the record; the index is only a fast summary of them. Whenever the index
disagrees with the folder (a process killed between rename and append, a file deleted or
replaced by hand, a torn last line), it is rebuilt from the files' MCAP summaries.
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import json
import os
import re
import sys
import time
import warnings
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import dlotk
from dlotk.errors import DataError
from dlotk.logs import types
from dlotk.logs.cache import Transitions, load_transitions
from dlotk.logs.card import CARD
from dlotk.logs.reader import episode_info, read_episode
from dlotk.logs.types import EpisodeData
from dlotk.logs.writer import PARTIAL_SUFFIX, EpisodeInfo, EpisodeWriter

FORMAT = "dlotk-dataset"
FORMAT_VERSION = 1
MARKER = "dataset.json"
EPISODES = "episodes"
INDEX = "index.jsonl"
_LOCK = ".lock"
_NEXT_ID = ".next_id"
_VERIFIED = ".cache/verified.json"
ID_PREFIX = "ep-"
_ID_RE = re.compile(r"^ep-(\d+)$")
_MAX_FLAT_KEYS = 64
CARD_INTERVAL_S = 10.0
"""Least time between two card rewrites while episodes are being published (see ``_append``)."""
_DIRTY_CARDS: dict[Path, Dataset] = {}  # strong refs: a command's Dataset may be gone by exit
UNFINISHED = (
    "unfinished episode: its writer crashed, was killed or aborted before close(); "
    "`dlotk dataset recover` makes a complete episode of the steps that reached the disk, or delete it"
)

Scalar = str | int | float | bool


def flatten_config(config: Mapping[str, Any], prefix: str = "") -> dict[str, Scalar]:
    """Scalar leaves of a nested config as dotted keys (lists and arrays are left out).

    This is what the index keeps per episode, so that ``dataset info`` can summarise seeds,
    materials and initial conditions without opening every file.
    """
    out: dict[str, Scalar] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_config(value, name + "."))
        elif isinstance(value, (str, int, float, bool)) or value is None:
            out[name] = "None" if value is None else value
        if len(out) >= _MAX_FLAT_KEYS:
            break
    return out


def _same_content(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Two index entries of the same file that differ at most in its modification time."""
    return {k: v for k, v in a.items() if k != "mtime_ns"} == {k: v for k, v in b.items() if k != "mtime_ns"}


def _entry(info: EpisodeInfo, root: Path) -> dict[str, Any]:
    return {
        "episode_id": info.episode_id,
        "file": info.path.relative_to(root).as_posix(),
        "n_steps": info.n_steps,
        "t_start": info.t_start,
        "t_end": info.t_end,
        "end_reason": info.end_reason,
        "final_error": info.final_error,
        "messages": info.messages,
        "size": info.size_bytes,
        "mtime_ns": info.mtime_ns,
        "schema_version": info.schema_version,
        "config": flatten_config(info.config),
    }


@dataclass(frozen=True)
class DatasetInfo:
    """What ``dlotk dataset info`` prints.

    Attributes:
        root: Dataset folder.
        episodes: Complete, readable episodes.
        steps: Control steps over all of them.
        unfinished: ``.partial`` files (writers that crashed or were killed).
        unreadable: Episode files whose summary cannot be read (``check`` says why).
        total_bytes: Size of the complete episode files.
        topics: Message count per topic, over all episodes.
        duration_s: Episode durations (sim time): ``(min, mean, max)``; zeros when empty.
        total_time_s: Sum of episode durations (sim time).
        recorded: First and last file modification time (UNIX s), ``None`` when empty.
        end_reasons: Episodes per end reason.
        schema_versions: Episodes per schema version.
        config: Per flattened config key, a one-line summary of its values over all episodes.
        meta: The dict given to :meth:`Dataset.create`.
    """

    root: Path
    episodes: int
    steps: int
    unfinished: int
    unreadable: int
    total_bytes: int
    topics: dict[str, int]
    duration_s: tuple[float, float, float]
    total_time_s: float
    recorded: tuple[float, float] | None
    end_reasons: dict[str, int]
    schema_versions: dict[int, int]
    config: dict[str, str]
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CheckReport:
    """Result of :meth:`Dataset.check`.

    Attributes:
        root: Dataset folder.
        checked: Files examined (complete and unfinished).
        problems: ``(file name, one-line reason)`` for every bad file, sorted by name.
    """

    root: Path
    checked: int
    problems: list[tuple[str, str]]

    @property
    def ok(self) -> bool:
        """True when every file is a complete, valid episode."""
        return not self.problems


def _summarise(values: list[Scalar]) -> str:
    nums = [v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
    if len(nums) == len(values) and nums:
        distinct = len(set(nums))
        lo, hi = min(nums), max(nums)
        # Integers (seeds, counts) exactly as they are: "%g" made seed 1306512345 "1.30651e+09".
        fmt = "d" if all(isinstance(v, int) for v in nums) else "g"
        if distinct == 1:
            return f"{lo:{fmt}}"
        return f"{lo:{fmt}} .. {hi:{fmt}} ({distinct} distinct)"
    counts = Counter(str(v) for v in values)
    shown = ", ".join(f"{k} ({n})" for k, n in counts.most_common(4))
    more = len(counts) - 4
    return shown + (f", +{more} more" if more > 0 else "")


class Dataset:
    """A folder of complete episode files with an index and a training cache.

    Use :meth:`create` or :meth:`open`, not the constructor.

    Example:
        >>> ds = Dataset.create(Path("runs/demo"), {"purpose": "smoke test"})  # doctest: +SKIP
        >>> (eid,) = ds.allocate_ids(1)
        >>> with ds.writer(eid, cfg) as w:
        ...     w.reset(0.0, X, r, goal, e)
        ...     w.close("stopped")
        >>> ds.transitions().X.shape
    """

    def __init__(self, root: Path, marker: dict[str, Any]) -> None:
        self.root = root
        self.meta: dict[str, Any] = dict(marker.get("meta", {}))
        self._marker = dict(marker)
        self._index: dict[str, dict[str, Any]] = {}
        self._bad: dict[str, str] = {}

    # ------------------------------------------------------------------ opening

    @classmethod
    def create(
        cls, root: Path | str, meta: Mapping[str, Any] | None = None, *, exist_ok: bool = False
    ) -> Dataset:
        """Create an empty dataset folder.

        Args:
            root: Folder to create (may exist if empty).
            meta: Free-form description stored in ``dataset.json`` (purpose, author, ...).
            exist_ok: Open the dataset instead of failing when ``root`` already is one.

        Raises:
            DataError: ``root`` is already a dataset (and not ``exist_ok``) or a non-empty folder.
        """
        root = Path(root)
        if (root / MARKER).exists():
            if exist_ok:
                return cls.open(root)
            raise DataError(f"{root}: already a dataset; pick a new folder")
        if root.exists() and any(root.iterdir()):
            raise DataError(f"{root}: folder exists and is not empty; pick a new folder for the dataset")
        (root / EPISODES).mkdir(parents=True, exist_ok=True)
        marker = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "dlotk_version": dlotk.__version__,
            "schema_version": types.SCHEMA_VERSION,
            "meta": dict(meta or {}),
        }
        tmp = root / (MARKER + ".tmp")
        tmp.write_text(json.dumps(marker, indent=2, sort_keys=True, default=str) + "\n")
        os.replace(tmp, root / MARKER)
        (root / INDEX).touch()
        ds = cls.open(root)
        ds._card_quietly(locked=False)
        return ds

    @classmethod
    def open(cls, root: Path | str) -> Dataset:
        """Open an existing dataset.

        Raises:
            DataError: ``root`` is missing or not a dlotk dataset, or of a newer format.
        """
        root = Path(root)
        if not root.exists():
            raise DataError(f"{root}: no such folder; check the path")
        if not root.is_dir():
            raise DataError(f"{root}: not a folder; give the dataset folder (the one holding {MARKER})")
        marker_path = root / MARKER
        if not marker_path.exists():
            raise DataError(
                f"{root}: not a dlotk dataset (no {MARKER}); give a dataset folder, or make one "
                "with `dlotk collect --out DIR` or `dlotk dataset import`"
            )
        try:
            marker = json.loads(marker_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(
                f"{marker_path}: unreadable ({exc}); restore it or recreate the dataset"
            ) from None
        if not isinstance(marker, dict) or marker.get("format") != FORMAT:
            raise DataError(f"{marker_path}: not a dlotk dataset marker")
        if int(marker.get("format_version", 0)) > FORMAT_VERSION:
            raise DataError(
                f"{root}: dataset format {marker['format_version']} is newer than this dlotk reads "
                f"({FORMAT_VERSION}); upgrade dlotk"
            )
        (root / EPISODES).mkdir(exist_ok=True)
        ds = cls(root, marker)
        ds._sync_index()
        return ds

    @classmethod
    def find(cls, path: Path | str) -> Dataset:
        """Open the dataset at ``path``, or the one an output folder holds (``OUT/episodes``).

        ``dlotk eval``, ``demo`` and ``run`` write their episodes as the dataset
        ``OUT/episodes``; commands that only read accept ``OUT`` itself. Commands that write
        into a dataset use :meth:`open`, which never looks inside another folder.

        Raises:
            DataError: As :meth:`open`.
        """
        p = Path(path)
        if not (p / MARKER).exists() and (p / EPISODES / MARKER).is_file():
            p = p / EPISODES
        return cls.open(p)

    # ------------------------------------------------------------------ writing

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        # One lock for appends, id allocation and index rebuilds, across processes.
        with open(self.root / _LOCK, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def episode_path(self, episode_id: str) -> Path:
        """Final path of an episode's file (whether or not it exists)."""
        if not episode_id or "/" in episode_id or episode_id.startswith("."):
            raise ValueError(f"episode id must be a plain name, got {episode_id!r}")
        return self.root / EPISODES / f"{episode_id}.mcap"

    def writer(self, episode_id: str, config: Mapping[str, Any], **kwargs: Any) -> EpisodeWriter:
        """An :class:`EpisodeWriter` for a new episode of this dataset.

        After its ``close()`` the episode is in the folder and in the index. Safe to use from
        several processes at once, each with ids from :meth:`allocate_ids`.

        Args:
            episode_id: A new id, normally from :meth:`allocate_ids`.
            config: The episode's full configuration.
            **kwargs: Passed to :class:`EpisodeWriter` (``visuals``, ``chunk_size``).

        Raises:
            DataError: The id is already used in this dataset.
        """
        return EpisodeWriter(
            self.episode_path(episode_id),
            episode_id,
            config,
            on_close=self._append,
            publish_lock=self._locked,
            **kwargs,
        )

    def _append(self, info: EpisodeInfo) -> None:
        # Called by the writer with the dataset lock held, right after its rename.
        line = json.dumps(_entry(info, self.root), sort_keys=True) + "\n"
        fd = os.open(self.root / INDEX, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line.encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        self._index[info.episode_id] = _entry(info, self.root)
        # The card is rewritten from the whole index, so not on every episode: at most once per
        # CARD_INTERVAL_S (judged by the card's mtime, so it holds across the processes writing
        # into the dataset), and once more at exit of a process whose last update was skipped
        # (flush_cards); commands whose episodes are published by worker processes call
        # write_card() when their workers are done. A card is derived data: a failure to write
        # it is a warning and never touches the episode, already published above.
        try:
            age = time.time() - (self.root / CARD).stat().st_mtime
        except OSError:
            age = CARD_INTERVAL_S
        if age >= CARD_INTERVAL_S:
            self._card_quietly(locked=True)
        else:
            _DIRTY_CARDS[self.root.resolve()] = self

    # ------------------------------------------------------------------ card

    def write_card(self, *, quiet: bool = False) -> Path:
        """Rewrite the dataset card ``<root>/README.md`` from the index (see :mod:`dlotk.logs.card`).

        Commands whose episodes are published by worker processes (``dlotk eval``) call it once
        their workers are done, since the workers' own updates are rate limited.

        Args:
            quiet: A failure is a warning instead of an exception (the card is derived data).

        Returns:
            The card's path.
        """
        if quiet:
            self._card_quietly(locked=False)
            return self.root / CARD
        self._sync_index()
        with self._locked():
            return self._write_card_locked()

    def _write_card_locked(self) -> Path:
        from dlotk.logs.card import build_card, render_card  # at call time: tests patch build_card

        entries, _ = self._read_index()  # the file, not self._index: other processes append too
        first = None
        if entries:
            try:
                first = episode_info(self.episode_path(min(entries))).config
            except (DataError, ValueError):
                first = None
        card = build_card(self.root, self._marker, list(entries.values()), first)
        text = render_card(card, str(self.meta.get("description", "")))
        path = self.root / CARD
        tmp = path.with_name(CARD + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
        _DIRTY_CARDS.pop(self.root.resolve(), None)
        return path

    def _card_quietly(self, *, locked: bool) -> None:
        try:
            if locked:
                self._write_card_locked()
            else:
                self.write_card()
        except Exception as exc:  # never let the card cost an episode or a command
            warnings.warn(f"{self.root}: could not write the dataset card ({exc})", stacklevel=2)

    def allocate_ids(self, n: int) -> list[str]:
        """Reserve ``n`` new episode ids (``ep-000000`` ...), continuing after every id ever used.

        The counter lives in the dataset folder under a file lock, so processes that allocate
        concurrently never get the same id, and ids handed to worker processes stay unique
        whether or not those workers ever finish their episodes.

        Raises:
            ValueError: ``n`` is negative.
        """
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        with self._locked():
            counter = self.root / _NEXT_ID
            try:
                nxt = int(counter.read_text().strip() or 0)
            except FileNotFoundError:
                nxt = 0
            except ValueError:
                nxt = 0  # a damaged counter is recovered from the files below
            for entry in os.scandir(self.root / EPISODES):
                stem = entry.name.removesuffix(PARTIAL_SUFFIX).removesuffix(".mcap")
                m = _ID_RE.match(stem)
                if m:
                    nxt = max(nxt, int(m.group(1)) + 1)
            tmp = counter.with_name(_NEXT_ID + ".tmp")
            tmp.write_text(f"{nxt + n}\n")
            os.replace(tmp, counter)
        return [f"{ID_PREFIX}{i:06d}" for i in range(nxt, nxt + n)]

    # ------------------------------------------------------------------ index

    def _files(self) -> tuple[dict[str, os.stat_result], list[str]]:
        complete: dict[str, os.stat_result] = {}
        partial: list[str] = []
        for entry in os.scandir(self.root / EPISODES):
            if entry.name.endswith(".mcap") and entry.is_file():
                complete[entry.name[: -len(".mcap")]] = entry.stat()
            elif entry.name.endswith(PARTIAL_SUFFIX):
                partial.append(entry.name)
        return complete, sorted(partial)

    def _read_index(self) -> tuple[dict[str, dict[str, Any]], bool]:
        entries: dict[str, dict[str, Any]] = {}
        torn = False
        try:
            text = (self.root / INDEX).read_text()
        except FileNotFoundError:
            return entries, True
        for line in text.splitlines():
            if not line.strip():
                continue
            try:
                e = json.loads(line)
                entries[e["episode_id"]] = e
            except (json.JSONDecodeError, KeyError, TypeError):
                torn = True  # e.g. a process killed mid-append: rebuild rather than guess
        return entries, torn

    def _read_verified(self) -> dict[str, list[int]]:
        try:
            v = json.loads((self.root / _VERIFIED).read_text())
            return {str(k): [int(x) for x in val] for k, val in v.items()}
        except (OSError, ValueError, TypeError, AttributeError):
            return {}

    def _sync_index(self) -> None:
        """Load the index and rebuild it from the files if it disagrees with the folder.

        A file whose modification time changed but whose content did not (a fresh clone or a
        copy of the dataset gives every file a new mtime) keeps its index entry, so the index,
        a tracked part of shipped datasets, and its recording times stay as they were; the new
        (size, mtime) is remembered in ``.cache/verified.json`` so that it is checked once.
        """
        entries, torn = self._read_index()
        files, _ = self._files()
        verified = self._read_verified()
        if not torn and self._consistent(entries, files, verified):
            self._index, self._bad = entries, {}
            return
        with self._locked():
            entries, torn = self._read_index()  # another process may have appended meanwhile
            files, _ = self._files()
            verified = self._read_verified()
            fresh: dict[str, dict[str, Any]] = {}
            bad: dict[str, str] = {}
            # The entries of indexed files that no longer read stay in the index file (the
            # dataset as it was recorded; restoring the file makes it whole again), though not in
            # the dataset's view: a command that opens a damaged dataset, read-only or refused,
            # changes nothing on disk.
            kept: dict[str, dict[str, Any]] = {}
            changed = torn or entries.keys() != files.keys()
            new_verified: dict[str, list[int]] = {}
            for eid in sorted(files):
                st = files[eid]
                e = entries.get(eid)
                if e is not None and self._unchanged(e, st, verified.get(eid)):
                    fresh[eid] = e
                    if e.get("mtime_ns") != st.st_mtime_ns:
                        new_verified[eid] = [st.st_size, st.st_mtime_ns]
                    continue
                path = self.episode_path(eid)
                try:
                    entry = _entry(episode_info(path), self.root)
                except DataError as exc:
                    bad[path.name] = str(exc).removeprefix(f"{path}: ")
                    if e is not None:
                        kept[eid] = e  # see below
                    changed = True
                    continue
                if e is not None and _same_content(e, entry):
                    fresh[eid] = e  # only the mtime moved
                    new_verified[eid] = [st.st_size, st.st_mtime_ns]
                else:
                    fresh[eid] = entry
                    changed = True
            # Only when the index would read differently: rewriting it on every open of a
            # dataset with an unreadable file made read-only and refused commands touch it.
            on_disk = dict(sorted({**fresh, **kept}.items()))
            if torn or (changed and on_disk != entries):
                tmp = self.root / (INDEX + ".tmp")
                with open(tmp, "w") as f:
                    for e in on_disk.values():
                        f.write(json.dumps(e, sort_keys=True) + "\n")
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, self.root / INDEX)
            if new_verified != verified:
                vpath = self.root / _VERIFIED
                vpath.parent.mkdir(exist_ok=True)
                vtmp = vpath.with_name(vpath.name + ".tmp")
                vtmp.write_text(json.dumps(new_verified, sort_keys=True))
                os.replace(vtmp, vpath)
        self._index, self._bad = fresh, bad

    @staticmethod
    def _unchanged(e: dict[str, Any], st: os.stat_result, verified: list[int] | None) -> bool:
        """The file is the one the entry describes: same size, and its mtime or a verified one."""
        if e.get("size") != st.st_size:
            return False
        return e.get("mtime_ns") == st.st_mtime_ns or verified == [st.st_size, st.st_mtime_ns]

    @classmethod
    def _consistent(
        cls,
        entries: dict[str, dict[str, Any]],
        files: dict[str, os.stat_result],
        verified: dict[str, list[int]],
    ) -> bool:
        if entries.keys() != files.keys():
            return False
        return all(cls._unchanged(e, files[k], verified.get(k)) for k, e in entries.items())

    def entries(self) -> dict[str, dict[str, Any]]:
        """Index entries of the complete, readable episodes by id (refreshed from the folder)."""
        self._sync_index()
        return dict(self._index)

    def unreadable(self) -> dict[str, str]:
        """Episode files whose summary cannot be read: file name -> reason."""
        self._sync_index()
        return dict(self._bad)

    def readable_ids(self, skip_bad: bool = False, *, offer_skip: bool = True) -> list[str]:
        """Ids of the complete episodes, for a command that reads them all: one rule for bad files.

        An unreadable episode file is never left out silently: it is an error naming it, or,
        with ``skip_bad``, a warning line on stderr per file and the others go on.

        Args:
            skip_bad: Leave unreadable files out (with a warning each) instead of failing.
            offer_skip: The error suggests ``--skip-bad`` (only where the command has it).

        Raises:
            DataError: Some episode file is unreadable and not ``skip_bad``.
        """
        ids = self.episode_ids()
        bad = dict(self._bad)
        if bad and not skip_bad:
            raise DataError(unreadable_message(self.root, bad, offer_skip=offer_skip))
        for name, why in sorted(bad.items()):
            print(f"warning: skipped {self.root / EPISODES / name}: {why}", file=sys.stderr)
        return ids

    # ------------------------------------------------------------------ reading

    def episode_ids(self) -> list[str]:
        """Ids of the complete, readable episodes, sorted."""
        self._sync_index()
        return sorted(self._index)

    def __len__(self) -> int:
        return len(self.episode_ids())

    def read(self, episode_id: str) -> EpisodeData:
        """Read one episode by id (opens only that file).

        Raises:
            DataError: No such episode, or its file is bad (see :func:`read_episode`).
        """
        path = self.episode_path(episode_id)
        if not path.exists():
            partial = path.with_name(path.name + PARTIAL_SUFFIX)
            if partial.exists():
                return read_episode(partial)  # raises: unfinished episode
            raise DataError(f"{self.root}: no episode {episode_id!r}; Dataset.episode_ids() lists them")
        return read_episode(path)

    def transitions(self, skip_bad: bool = False, *, offer_skip: bool = False) -> Transitions:
        """All transitions ``(s, a, r, s')`` of the dataset, through the Arrow cache.

        The cache under ``<root>/.cache/`` is brought up to date first (one new shard for the
        episodes added since the last call; shards of removed or changed episodes rebuilt).

        Args:
            skip_bad: Leave unreadable episode files out, with a warning each.
            offer_skip: The error suggests ``--skip-bad`` (for commands that have it).

        Raises:
            DataError: Some episode file is unreadable; nothing is skipped silently.
        """
        return load_transitions(self, skip_bad, offer_skip=offer_skip)

    # ------------------------------------------------------------------ reports

    def info(self) -> DatasetInfo:
        """Summary of the dataset from the index (no episode file is read)."""
        self._sync_index()
        _, partial = self._files()
        entries = list(self._index.values())
        topics: Counter[str] = Counter()
        for e in entries:
            topics.update(e.get("messages", {}))
        durations = [float(e["t_end"]) - float(e["t_start"]) for e in entries]
        mtimes = [e["mtime_ns"] / 1e9 for e in entries]
        keys = sorted({k for e in entries for k in e.get("config", {})})
        config = {k: _summarise([e["config"][k] for e in entries if k in e.get("config", {})]) for k in keys}
        return DatasetInfo(
            root=self.root,
            episodes=len(entries),
            steps=sum(int(e["n_steps"]) for e in entries),
            unfinished=len(partial),
            unreadable=len(self._bad),
            total_bytes=sum(int(e["size"]) for e in entries),
            topics=dict(sorted(topics.items())),
            duration_s=(min(durations), sum(durations) / len(durations), max(durations))
            if durations
            else (0.0, 0.0, 0.0),
            total_time_s=sum(durations),
            recorded=(min(mtimes), max(mtimes)) if mtimes else None,
            end_reasons=dict(Counter(str(e["end_reason"]) for e in entries).most_common()),
            schema_versions=dict(Counter(int(e["schema_version"]) for e in entries)),
            config=config,
            meta=self.meta,
        )

    def check(self) -> CheckReport:
        """Validate every file: opens, CRCs, schemas and versions, complete episodes.

        Each complete file is read in full (see :func:`read_episode`) and must hold the episode
        its name says; every ``.partial`` file is reported as an unfinished episode. The index is
        repaired from the files if it was out of date.

        Returns:
            A report listing every bad file with a one-line reason.
        """
        files, partial = self._files()
        problems: list[tuple[str, str]] = []
        for eid in sorted(files):
            path = self.episode_path(eid)
            try:
                ep = read_episode(path)
            except DataError as exc:
                problems.append((path.name, str(exc).removeprefix(f"{path}: ")))
                continue
            if ep.episode_id != eid:
                problems.append((path.name, f"holds episode {ep.episode_id!r}, not {eid!r}"))
        for name in partial:
            problems.append((name, UNFINISHED))
        self._sync_index()
        return CheckReport(root=self.root, checked=len(files) + len(partial), problems=sorted(problems))


def unreadable_message(root: Path, bad: Mapping[str, str], *, offer_skip: bool = True) -> str:
    """The one line every command gives for a dataset with unreadable episode files."""
    name, why = min(bad.items())
    more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
    skip = ", or set skip_bad=True to go on without them" if offer_skip else ""
    return (
        f"{root}: {len(bad)} unreadable episode file{'s' if len(bad) != 1 else ''}: {name}: {why}{more}; "
        f"`dlotk dataset check {root}` lists them{skip}"
    )


def flush_cards() -> None:
    """Rewrite the cards whose last update was skipped by the rate limit (runs at exit too)."""
    for ds in list(_DIRTY_CARDS.values()):
        if (ds.root / MARKER).is_file():  # a relative root seen from another cwd, or removed: no card
            ds._card_quietly(locked=False)


atexit.register(flush_cards)
