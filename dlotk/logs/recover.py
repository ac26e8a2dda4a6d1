"""Recover a killed writer's ``.partial`` file as a complete episode ending ``crashed``.

MCAP's own ``mcap recover`` is the model: read the records in order until the first one that
is cut short or fails its CRC, then write a new, valid file holding everything read (header,
schemas, channels, metadata, attachments and every message, re-chunked with zstd) and its
summary. dlotk adds the ``/dlotk/episode_end`` record the writer never wrote, with end reason
:data:`CRASHED`, the steps that reached the disk and the last one's time and error, so the
result is an ordinary episode for every reader, ``dataset check``, training and the viewers.

The partial file is read, never changed, until the recovered file has been written, fsynced
and validated (:func:`~dlotk.logs.reader.read_episode`); only then is it published under the
final name (and indexed, in a dataset) and the partial file removed. A failure at any point
leaves the partial file as it was.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dlotk.errors import DataError
from dlotk.logs import schema, types
from dlotk.logs.reader import episode_info, read_episode
from dlotk.logs.writer import PARTIAL_SUFFIX

CRASHED = "crashed"
"""End reason of a recovered episode: its writer died before it could close it."""

_TMP_SUFFIX = ".recovering"


@dataclass(frozen=True)
class Recovered:
    """One recovered episode.

    Attributes:
        path: The published ``.mcap`` file.
        episode_id: Its id.
        n_steps: Control steps recovered (observations 0..n_steps).
        t_end: Episode clock of the last recovered observation (s).
        readable_bytes: Bytes of the partial file made of whole, valid records.
        partial_bytes: Size of the partial file.
        indexed: Whether it was added to a dataset's index.
    """

    path: Path
    episode_id: str
    n_steps: int
    t_end: float
    readable_bytes: int
    partial_bytes: int
    indexed: bool


@contextlib.contextmanager
def _writer_dead(path: Path) -> Iterator[None]:
    """Hold the partial file's flock, failing when its writer is still alive (it holds it)."""
    with open(path, "rb") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DataError(
                f"{path}: still being written by a running process; recover it only after that one has stopped"
            ) from None
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _read_prefix(path: Path) -> tuple[list[Any], int]:
    """Every record of ``path`` up to the first broken one, and how many bytes they span."""
    from mcap.records import Chunk, Footer
    from mcap.stream_reader import StreamReader, breakup_chunk

    records: list[Any] = []
    good = 0
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        # Chunks come whole and are broken up here, so that a chunk cut short or failing its
        # CRC is dropped as a unit, and the bytes read are known at every record boundary.
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=size)
        try:
            for rec in reader.records:
                if isinstance(rec, Footer):
                    break
                records.extend(breakup_chunk(rec, validate_crc=True) if isinstance(rec, Chunk) else [rec])
                good = f.tell()
        except Exception:  # the first record cut short or corrupt ends the readable part
            pass
    return records, good


def _rewrite(records: list[Any], dst: Path) -> tuple[str, int, float, float]:
    """Write the records of a partial file, plus its EpisodeEnd, as a complete MCAP file.

    Returns:
        ``(episode_id, n_steps, t_end, final_error)`` of what was written.

    Raises:
        DataError: Not a dlotk episode, or not one observation reached the disk.
    """
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    header = next((r for r in records if isinstance(r, Header)), None)
    schemas = {r.id: r for r in records if isinstance(r, Schema)}
    channels = {r.id: r for r in records if isinstance(r, Channel)}
    meta = next((r for r in records if isinstance(r, Metadata) and r.name == schema.METADATA_NAME), None)
    if header is None or meta is None:
        raise DataError("no dlotk episode header reached the disk; nothing to recover, delete it")
    by_topic = {c.topic: c for c in channels.values()}
    step_ch, end_ch = by_topic.get(schema.TOPIC_STEP), by_topic.get(schema.TOPIC_END)
    if (
        step_ch is None
        or end_ch is None
        or step_ch.schema_id not in schemas
        or end_ch.schema_id not in schemas
    ):
        raise DataError(f"no {schema.TOPIC_STEP} channel reached the disk; nothing to recover")
    step_cls = schema.class_from_schema(schemas[step_ch.schema_id].name, schemas[step_ch.schema_id].data)
    end_cls = schema.class_from_schema(schemas[end_ch.schema_id].name, schemas[end_ch.schema_id].data)

    # Keep messages up to the first step that breaks the sequence 0, 1, 2, ... (none should).
    kept: list[Any] = []
    n_obs, t_end, error, version, last_ns = 0, 0.0, float("nan"), types.SCHEMA_VERSION, 0
    for r in records:
        if not isinstance(r, Message) or r.channel_id not in channels:
            continue
        if r.channel_id == step_ch.id:
            m = step_cls.FromString(r.data)
            if m.step != n_obs:
                break
            n_obs, t_end, error, version, last_ns = n_obs + 1, m.t, m.error, m.schema_version, r.log_time
        elif r.channel_id == end_ch.id:
            raise DataError("it already holds an episode end; rename it to .mcap instead of recovering it")
        kept.append(r)
    if n_obs == 0:
        raise DataError("not one observation reached the disk; nothing to recover, delete it")
    episode_id = dict(meta.metadata).get("episode_id", "")

    with open(dst, "xb") as g:
        w = McapWriter(g, compression=CompressionType.ZSTD)
        w.start(profile=header.profile, library=header.library)
        sid = {i: w.register_schema(s.name, s.encoding, s.data) for i, s in schemas.items()}
        cid = {
            i: w.register_channel(c.topic, c.message_encoding, sid.get(c.schema_id, 0), dict(c.metadata))
            for i, c in channels.items()
        }
        for r in records:
            if isinstance(r, Metadata):
                w.add_metadata(r.name, dict(r.metadata))
            elif isinstance(r, Attachment):
                w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
        for r in kept:
            w.add_message(cid[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
        end = end_cls(
            schema_version=version,
            episode_id=episode_id,
            n_steps=n_obs - 1,
            end_reason=CRASHED,
            final_error=error,
            t=t_end,
        )
        w.add_message(cid[end_ch.id], last_ns, end.SerializeToString(), last_ns)
        w.finish()
        g.flush()
        os.fsync(g.fileno())
    return episode_id, n_obs - 1, t_end, error


def _dataset_of(final: Path) -> Any:
    """The dataset an episode file belongs to (``ROOT/episodes/<id>.mcap``), else ``None``."""
    from dlotk.logs.dataset import EPISODES, MARKER, Dataset  # pyarrow: loaded only to recover a file

    root = final.parent.parent
    if final.parent.name == EPISODES and (root / MARKER).is_file():
        return Dataset.open(root)
    return None


def recover_partial(path: Path | str) -> Recovered:
    """Turn one ``.partial`` file into a complete episode ending ``crashed`` (see module docstring).

    Args:
        path: An ``<id>.mcap.partial`` file whose writer is dead.

    Returns:
        What was recovered and where it was published.

    Raises:
        DataError: Not a partial file, its writer still alive, the final name taken, nothing
            readable in it; the partial file is then left untouched.
    """
    p = Path(path)
    if not p.name.endswith(".mcap" + PARTIAL_SUFFIX):
        raise DataError(
            f"{p}: not a .mcap.partial file; `dlotk dataset recover` takes those, or a dataset folder"
        )
    if not p.is_file():
        raise DataError(f"{p}: no such file; check the path")
    final = p.with_name(p.name.removesuffix(PARTIAL_SUFFIX))
    tmp = p.with_name(final.name + _TMP_SUFFIX)
    ds = _dataset_of(final)
    with _writer_dead(p):
        if final.exists():
            raise DataError(f"{p}: {final.name} already exists; the partial file is left as it is")
        size = p.stat().st_size
        records, good = _read_prefix(p)
        tmp.unlink(missing_ok=True)  # left by an earlier recovery that died half way
        try:
            try:
                episode_id, n_steps, t_end, _ = _rewrite(records, tmp)
            except DataError as exc:
                raise DataError(f"{p}: {exc} ({good} of {size} bytes readable)") from None
            read_episode(tmp)  # the recovered file must be a valid episode before anything moves
            lock = ds._locked() if ds is not None else contextlib.nullcontext()
            with lock:
                if final.exists():
                    raise DataError(
                        f"{p}: {final.name} appeared meanwhile; the partial file is left as it is"
                    )
                os.rename(tmp, final)
                dfd = os.open(final.parent, os.O_RDONLY)
                try:
                    os.fsync(dfd)
                finally:
                    os.close(dfd)
                if ds is not None:
                    ds._append(episode_info(final))
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    p.unlink()  # superseded: every readable record of it is in the published file
    return Recovered(final, episode_id, n_steps, t_end, good, size, ds is not None)


def partial_files(folder: Path | str) -> list[Path]:
    """The ``.partial`` episode files of a dataset folder (or an output folder holding one)."""
    from dlotk.logs.dataset import EPISODES, Dataset

    ds = Dataset.find(folder)
    return sorted((ds.root / EPISODES).glob("*.mcap" + PARTIAL_SUFFIX))
