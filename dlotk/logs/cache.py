"""Columnar Arrow cache of a dataset's transitions, derived from (and rebuilt from) the MCAP files.

``<root>/.cache/transitions/`` holds uncompressed Arrow IPC shards, one per batch of episodes
that was new when the cache was last brought up to date, and a ``manifest.json`` naming, per
shard, the episode files (name, size, mtime) it was built from. A shard whose files all still
match is kept; the others are dropped and their episodes rebuilt, so adding episodes costs one new
shard, not a full rebuild. Many small shards are merged into one, since loading concatenates them.

Arrays are ``FixedSizeList<float64>`` columns in one record batch per shard, so loading is a
memory map plus a zero-copy ``to_numpy`` and a reshape.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from dlotk.constants import N_GRIPPERS, N_KEYPOINTS, POSE_DIM
from dlotk.errors import DataError
from dlotk.logs import types
from dlotk.logs.reader import read_episode

if TYPE_CHECKING:
    import torch

CACHE_VERSION = 1
CACHE_DIR = Path(".cache") / "transitions"
MANIFEST = "manifest.json"
MAX_SHARDS = 8
"""Above this many shards they are merged into one (no MCAP file is re-read for that)."""


class CachedDataset(Protocol):
    """What the cache reads of a dataset (:class:`dlotk.logs.dataset.Dataset` has it).

    A protocol rather than the class, so that the dataset can build its cache through this
    module without the two importing each other.
    """

    @property
    def root(self) -> Path:
        """The dataset folder."""
        ...

    def entries(self) -> dict[str, dict[str, Any]]:
        """Index entries of the complete, readable episodes by id."""
        ...

    def readable_ids(self, skip_bad: bool = False, *, offer_skip: bool = True) -> list[str]:
        """Ids of the complete episodes, or an error naming an unreadable one."""
        ...


_X = (N_KEYPOINTS, 2)
_R = (N_GRIPPERS, POSE_DIM)
# name -> per-row shape of the float64 array columns, in storage order.
_ARRAYS: dict[str, tuple[int, ...]] = {
    "X": _X,
    "r": _R,
    "dr": _R,
    "X_next": _X,
    "r_next": _R,
    "goal": _X,
    "goal_next": _X,
}


@dataclass(frozen=True)
class Transitions:
    """Every transition of a dataset as numpy arrays, row ``i`` = step ``step[i]`` of episode ``episode[i]``.

    Arrays may be read-only views of the memory-mapped cache; copy one (``np.array(t.X)``) before
    writing to it.

    Attributes:
        X: Keypoints before the action, ``(N, 13, 2)``.
        r: Gripper poses before the action, ``(N, 2, 3)``.
        dr: Action applied, ``(N, 2, 3)``.
        X_next: Keypoints after the action, ``(N, 13, 2)``.
        r_next: Gripper poses after the action, ``(N, 2, 3)``.
        goal: Target shape in force before the action, ``(N, 13, 2)``.
        goal_next: Target shape in force after the action, ``(N, 13, 2)``.
        reward: ``(N,)`` float64.
        terminated: ``(N,)`` bool; a true terminal state (bootstrap with 0).
        truncated: ``(N,)`` bool; cut by a time limit (bootstrap from ``*_next``).
        episode: ``(N,)`` int32 index into :attr:`episode_ids`.
        step: ``(N,)`` int32 step index inside the episode (0 = first action).
        episode_ids: Episode id of each episode index.
    """

    X: np.ndarray
    r: np.ndarray
    dr: np.ndarray
    X_next: np.ndarray
    r_next: np.ndarray
    goal: np.ndarray
    goal_next: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    episode_ids: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        """The array fields by name."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "episode_ids"}

    def to_torch(self, device: str | torch.device | None = None) -> TorchTransitions:
        """The same transitions as torch tensors (float64 arrays stay float64; cast as needed).

        Args:
            device: Target device, e.g. ``"cuda"``; ``None`` keeps them on the CPU.
        """
        import torch

        def conv(a: np.ndarray) -> torch.Tensor:
            # Read-only (memory-mapped) arrays are copied: torch assumes it may write.
            t = torch.from_numpy(a if a.flags.writeable else np.array(a))
            return t.to(device) if device is not None else t

        return TorchTransitions(
            **{k: conv(v) for k, v in self.arrays().items()}, episode_ids=self.episode_ids
        )


@dataclass(frozen=True)
class TorchTransitions:
    """:class:`Transitions` as torch tensors (same fields and shapes)."""

    X: torch.Tensor
    r: torch.Tensor
    dr: torch.Tensor
    X_next: torch.Tensor
    r_next: torch.Tensor
    goal: torch.Tensor
    goal_next: torch.Tensor
    reward: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    episode: torch.Tensor
    step: torch.Tensor
    episode_ids: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.reward.shape[0])


def _schema() -> pa.Schema:
    cols = [pa.field(k, pa.list_(pa.float64(), int(np.prod(s)))) for k, s in _ARRAYS.items()]
    cols += [
        pa.field("reward", pa.float64()),
        # uint8, not Arrow bool: bools are bit-packed and could not be viewed zero-copy.
        pa.field("terminated", pa.uint8()),
        pa.field("truncated", pa.uint8()),
        pa.field("episode", pa.int32()),  # local to the shard
        pa.field("step", pa.int32()),
    ]
    return pa.schema(cols)


def _build_shard(paths: list[Path], out: Path) -> int:
    """Read episode files and write their transitions as one Arrow record batch."""
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in [*_ARRAYS, "reward", "terminated", "truncated", "episode", "step"]
    }
    for i, path in enumerate(paths):
        ep = read_episode(path)
        T = ep.n_steps
        parts["X"].append(ep.X[:-1])
        parts["X_next"].append(ep.X[1:])
        parts["r"].append(ep.r[:-1])
        parts["r_next"].append(ep.r[1:])
        parts["goal"].append(ep.goal[:-1])
        parts["goal_next"].append(ep.goal[1:])
        parts["dr"].append(ep.dr)
        parts["reward"].append(ep.reward)
        parts["terminated"].append(ep.terminated.astype(np.uint8))
        parts["truncated"].append(ep.truncated.astype(np.uint8))
        parts["episode"].append(np.full(T, i, dtype=np.int32))
        parts["step"].append(np.arange(T, dtype=np.int32))
    cols: list[pa.Array] = []
    schema = _schema()
    for f in schema:
        a = np.concatenate(parts[f.name]) if paths else np.zeros((0, *_ARRAYS.get(f.name, ())))
        if f.name in _ARRAYS:
            size = int(np.prod(_ARRAYS[f.name]))
            flat = np.ascontiguousarray(a, dtype=np.float64).reshape(-1)
            cols.append(pa.FixedSizeListArray.from_arrays(pa.array(flat), size))
        else:
            cols.append(pa.array(np.asarray(a, dtype=f.type.to_pandas_dtype())))
    batch = pa.record_batch(cols, schema=schema)
    tmp = out.with_name(out.name + ".tmp")
    with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, schema) as w:
        w.write_batch(batch)
    os.replace(tmp, out)
    return batch.num_rows


def _read_shard(path: Path) -> dict[str, np.ndarray]:
    # No context manager: the returned arrays are views of the map and keep it alive.
    table = pa.ipc.open_file(pa.memory_map(str(path), "r")).read_all()
    out: dict[str, np.ndarray] = {}
    for name in table.column_names:
        col = table.column(name)
        arr = col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
        if name in _ARRAYS:
            out[name] = arr.flatten().to_numpy(zero_copy_only=True).reshape(-1, *_ARRAYS[name])
        else:
            out[name] = arr.to_numpy(zero_copy_only=True)
    for name in ("terminated", "truncated"):
        out[name] = out[name].view(np.bool_)
    return out


@contextlib.contextmanager
def _cache_lock(folder: Path) -> Iterator[None]:
    with open(folder / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _load_manifest(folder: Path) -> dict[str, Any]:
    empty: dict[str, Any] = {
        "cache_version": CACHE_VERSION,
        "schema_version": types.SCHEMA_VERSION,
        "shards": [],
        "next": 0,
    }
    try:
        m = json.loads((folder / MANIFEST).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return empty
    if m.get("cache_version") != CACHE_VERSION or m.get("schema_version") != types.SCHEMA_VERSION:
        return empty  # built by another dlotk: derived data, so just rebuild it
    return dict(m)


def _write_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    tmp = folder / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, folder / MANIFEST)


def update_cache(
    ds: CachedDataset, skip_bad: bool = False, *, offer_skip: bool = True
) -> list[dict[str, Any]]:
    """Bring the cache of ``ds`` up to date and return its shard list (see module docstring).

    Args:
        ds: The dataset.
        skip_bad: Leave unreadable episode files out, with a warning each (see
            :meth:`~dlotk.logs.dataset.Dataset.readable_ids`).
        offer_skip: The error suggests ``--skip-bad``.

    Raises:
        DataError: Some episode file is unreadable (``dlotk dataset check`` lists them).
    """
    ds.readable_ids(skip_bad, offer_skip=offer_skip)
    entries = ds.entries()
    current = {eid: [e["file"], e["size"], e["mtime_ns"]] for eid, e in entries.items()}
    folder = ds.root / CACHE_DIR
    folder.mkdir(parents=True, exist_ok=True)
    with _cache_lock(folder):
        manifest = _load_manifest(folder)
        kept: list[dict[str, Any]] = []
        covered: set[str] = set()
        for shard in manifest["shards"]:
            eps = shard["episodes"]
            if (folder / shard["file"]).exists() and all(
                current.get(eid) == [f, s, m] for eid, f, s, m in eps
            ):
                kept.append(shard)
                covered.update(eid for eid, *_ in eps)
        new = sorted(set(current) - covered)
        changed = len(kept) != len(manifest["shards"]) or bool(new)
        if new:
            name = f"shard-{manifest['next']:06d}.arrow"
            manifest["next"] += 1
            rows = _build_shard([ds.root / current[eid][0] for eid in new], folder / name)
            kept.append({"file": name, "rows": rows, "episodes": [[eid, *current[eid]] for eid in new]})
        if len(kept) > MAX_SHARDS:
            kept = [_merge(folder, kept, f"shard-{manifest['next']:06d}.arrow")]
            manifest["next"] += 1
        if changed:
            manifest["shards"] = kept
            _write_manifest(folder, manifest)
            live = {s["file"] for s in kept}
            for p in folder.glob("shard-*.arrow"):
                if p.name not in live:
                    p.unlink(missing_ok=True)
        return list(manifest["shards"])


def _merge(folder: Path, shards: list[dict[str, Any]], name: str) -> dict[str, Any]:
    tables = []
    offset = 0
    for s in shards:
        t = pa.ipc.open_file(pa.memory_map(str(folder / s["file"]), "r")).read_all()
        ep = pc.add(t.column("episode"), pa.scalar(offset, pa.int32()))
        tables.append(t.set_column(t.schema.get_field_index("episode"), "episode", ep))
        offset += len(s["episodes"])
    merged = pa.concat_tables(tables).combine_chunks()
    batches = merged.to_batches()
    tmp = folder / (name + ".tmp")
    with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, merged.schema) as w:
        for b in batches:  # combine_chunks leaves exactly one batch
            w.write_batch(b)
    os.replace(tmp, folder / name)
    return {
        "file": name,
        "rows": merged.num_rows,
        "episodes": [e for s in shards for e in s["episodes"]],
    }


def load_transitions(ds: CachedDataset, skip_bad: bool = False, *, offer_skip: bool = True) -> Transitions:
    """Update the cache of ``ds`` if stale, then load all its transitions (see :class:`Transitions`).

    Args:
        ds: The dataset.
        skip_bad: Leave unreadable episode files out, with a warning each.
        offer_skip: The error suggests ``--skip-bad``.

    Raises:
        DataError: Some episode file is unreadable, or a cache shard is damaged beyond a rebuild.
    """
    shards = update_cache(ds, skip_bad, offer_skip=offer_skip)
    folder = ds.root / CACHE_DIR
    loaded: list[dict[str, np.ndarray]] = []
    ids: list[str] = []
    for s in shards:
        try:
            arrays = _read_shard(folder / s["file"])
        except (OSError, pa.ArrowException) as exc:
            (folder / MANIFEST).unlink(missing_ok=True)  # next call rebuilds it from the MCAP files
            raise DataError(
                f"{folder / s['file']}: damaged cache shard ({exc}); it is rebuilt on the next load"
            ) from None
        arrays["episode"] = arrays["episode"] + np.int32(len(ids)) if ids else arrays["episode"]
        loaded.append(arrays)
        ids.extend(eid for eid, *_ in s["episodes"])
    names = [f.name for f in fields(Transitions) if f.name != "episode_ids"]
    if not loaded:
        empty = {k: np.zeros((0, *_ARRAYS.get(k, ())), dtype=np.float64) for k in names}
        for k, dt in (
            ("terminated", np.bool_),
            ("truncated", np.bool_),
            ("episode", np.int32),
            ("step", np.int32),
        ):
            empty[k] = np.zeros(0, dtype=dt)
        return Transitions(**empty, episode_ids=())
    if len(loaded) == 1:
        return Transitions(**loaded[0], episode_ids=tuple(ids))
    return Transitions(**{k: np.concatenate([a[k] for a in loaded]) for k in names}, episode_ids=tuple(ids))
