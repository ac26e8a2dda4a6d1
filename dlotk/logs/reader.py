"""Read dlotk episode files back: the full record as numpy arrays, or a cheap summary.

Every failure (missing, unfinished, truncated, corrupt, wrong content, newer schema) comes out as
one :class:`~dlotk.errors.DataError` naming the file and saying what to do, never as a half-way
traceback from the MCAP library.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.reader import SeekingReader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from dlotk.constants import N_GRIPPERS, N_KEYPOINTS, POSE_DIM
from dlotk.errors import DataError
from dlotk.logs import schema, types
from dlotk.logs.types import EpisodeData
from dlotk.logs.writer import PARTIAL_SUFFIX, EpisodeInfo


def _name(path: Path) -> str:
    return str(path)


RECOVER_HINT = "recover the steps that reached the disk with `dlotk dataset recover {path}`, or delete it"
"""What to do with a ``.partial`` file (a writer that crashed, was killed or aborted)."""

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = 9  # opcode (1 byte) and content length (uint64, little endian)


def _check_path(path: Path) -> None:
    if path.name.endswith(PARTIAL_SUFFIX):
        raise DataError(
            f"{_name(path)}: unfinished episode (its writer stopped before close); "
            + RECOVER_HINT.format(path=_name(path))
        )
    if not path.exists():
        raise DataError(f"{_name(path)}: no such file; check the path")
    if not path.is_file():
        raise DataError(f"{_name(path)}: not a file; give the path of one .mcap episode file")


def readable_prefix(f: BinaryIO, size: int) -> int:
    """Bytes at the start of an MCAP file made of whole records (0 without the leading magic).

    Walks the record framing only (opcode and length), so it is cheap and never decodes
    anything; a file cut short ends inside its last record, which is not counted.
    """
    f.seek(0)
    if f.read(len(_MAGIC)) != _MAGIC:
        return 0
    at = len(_MAGIC)
    while at + _RECORD_HEAD <= size:
        f.seek(at)
        head = f.read(_RECORD_HEAD)
        end = at + _RECORD_HEAD + int.from_bytes(head[1:], "little")
        if end > size:
            break
        at = end
    return at


def _diagnose(path: Path) -> str | None:
    """The reason a file cannot be an MCAP episode judged from its bytes alone, else ``None``.

    Every reader of a damaged file says the same thing this way, whichever record the MCAP
    library happened to stumble on first (a streaming read and a summary read of one truncated
    file fail on different records, with different and misleading lengths).
    """
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                return "empty file (0 bytes); re-record the episode or restore it"
            if f.read(len(_MAGIC)) != _MAGIC:
                return "not an MCAP file (bad magic bytes at the start)"
            f.seek(max(size - len(_MAGIC), 0))
            if size < 2 * len(_MAGIC) or f.read(len(_MAGIC)) != _MAGIC:
                return (
                    f"truncated ({readable_prefix(f, size)} of {size} bytes readable; the file ends "
                    "before the MCAP footer); restore it or re-record the episode"
                )
    except OSError as exc:
        return f"unreadable ({exc.strerror or exc}); check its permissions"
    return None


def _check_bytes(path: Path) -> None:
    reason = _diagnose(path)
    if reason is not None:
        raise DataError(f"{_name(path)}: {reason}")


def _wrap(path: Path, exc: BaseException) -> DataError:
    """Turn whatever the MCAP or protobuf library raised into one actionable line."""
    name = _name(path)
    reason = _diagnose(path)
    if reason is not None:
        return DataError(f"{name}: {reason}")
    if isinstance(exc, EndOfFile):
        return DataError(f"{name}: corrupt (a record runs past the end of the file); re-record or restore it")
    if isinstance(exc, CRCValidationError):
        return DataError(
            f"{name}: corrupt (CRC mismatch: {exc}); the bytes on disk changed, re-record or restore it"
        )
    if isinstance(exc, InvalidMagic):
        return DataError(f"{name}: not an MCAP file (bad magic bytes)")
    return DataError(
        f"{name}: corrupt or unreadable MCAP ({type(exc).__name__}: {exc}); re-record or restore it"
    )


def _check_metadata(path: Path, meta: dict[str, str]) -> int:
    try:
        version = int(meta.get("schema_version", ""))
    except ValueError:
        raise DataError(
            f"{_name(path)}: metadata {schema.METADATA_NAME} has no valid schema_version"
        ) from None
    if version > types.SCHEMA_VERSION:
        raise DataError(
            f"{_name(path)}: written with dlotk schema version {version}, newer than this dlotk reads "
            f"(up to {types.SCHEMA_VERSION}); upgrade dlotk to read it"
        )
    return version


def _terms_of(cls: Any) -> list[str]:
    return [f.name for f in cls.DESCRIPTOR.fields_by_name["terms"].message_type.fields]


def read_episode(path: Path | str) -> EpisodeData:
    """Read one complete episode file into arrays (bit-exact float64 round trip).

    The whole file is read in one pass with every CRC checked, and its content is validated:
    dlotk metadata present, schema not newer than this dlotk, observations ``0..T`` contiguous,
    exactly one ``EpisodeEnd`` whose step count matches.

    Args:
        path: An ``.mcap`` episode file.

    Returns:
        The episode; ``terms`` holds the reward terms the file was written with.

    Raises:
        DataError: The file is missing, unfinished, truncated, corrupt, not a dlotk episode, or of
            a newer schema version; the message names the file and the reason.
    """
    p = Path(path)
    _check_path(p)
    _check_bytes(p)
    try:
        with open(p, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            return _decode(p, StreamReader(f, validate_crcs=True, record_size_limit=size))
    except DataError:
        raise
    except Exception as exc:  # the mcap library raises many types; report them all as one line
        raise _wrap(p, exc) from None


def _decode(p: Path, reader: StreamReader) -> EpisodeData:
    name = _name(p)
    schemas: dict[int, Schema] = {}
    topics: dict[int, tuple[str, int]] = {}
    meta: dict[str, str] | None = None
    step_cls: Any = None
    end_cls: Any = None
    ends: list[Any] = []
    idx: list[int] = []
    t: list[float] = []
    X: list[float] = []
    r: list[float] = []
    goal: list[float] = []
    err: list[float] = []
    dr: list[float] = []
    reward: list[float] = []
    term_vals: list[list[float]] = []
    term_names: list[str] = []
    term_flags: list[bool] = []
    trunc_flags: list[bool] = []
    stage: list[str] = []
    versions: set[int] = set()
    complete = False

    for rec in reader.records:
        if isinstance(rec, Message):
            topic, schema_id = topics.get(rec.channel_id, ("", 0))
            if topic == schema.TOPIC_STEP:
                if step_cls is None:
                    sch = schemas[schema_id]
                    step_cls = schema.class_from_schema(sch.name, sch.data)
                    term_names = _terms_of(step_cls)
                    term_vals = [[] for _ in term_names]
                m = step_cls.FromString(rec.data)
                versions.add(m.schema_version)
                idx.append(m.step)
                t.append(m.t)
                X.extend(m.X)
                r.extend(m.r)
                goal.extend(m.goal)
                err.append(m.error)
                if m.step > 0:
                    dr.extend(m.dr)
                    reward.append(m.reward)
                    tm = m.terms
                    for vals, tn in zip(term_vals, term_names, strict=True):
                        vals.append(getattr(tm, tn))
                    term_flags.append(m.terminated)
                    trunc_flags.append(m.truncated)
                    stage.append(m.stage)
            elif topic == schema.TOPIC_END:
                if end_cls is None:
                    sch = schemas[schema_id]
                    end_cls = schema.class_from_schema(sch.name, sch.data)
                ends.append(end_cls.FromString(rec.data))
        elif isinstance(rec, Channel):
            if rec.topic in (schema.TOPIC_STEP, schema.TOPIC_END):
                found = schemas.get(rec.schema_id)
                want = schema.STEP_SCHEMA if rec.topic == schema.TOPIC_STEP else schema.END_SCHEMA
                if found is None or found.name != want or found.encoding != schema.PROTOBUF:
                    got = "no schema" if found is None else f"{found.name} ({found.encoding})"
                    raise DataError(f"{name}: topic {rec.topic} has {got}, expected {want} (protobuf)")
            topics[rec.id] = (rec.topic, rec.schema_id)
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Metadata) and rec.name == schema.METADATA_NAME:
            meta = dict(rec.metadata)
            _check_metadata(p, meta)  # fail fast, before decoding records of an unknown schema
        elif isinstance(rec, Footer):
            complete = True

    if not complete:  # pragma: no cover - StreamReader raises EndOfFile first
        raise DataError(f"{name}: truncated (no MCAP footer)")
    if meta is None:
        raise DataError(f"{name}: no {schema.METADATA_NAME} metadata; not a dlotk episode file")
    if not idx:
        raise DataError(f"{name}: no {schema.TOPIC_STEP} messages; not a dlotk episode file")
    newest = max(versions)
    if newest > types.SCHEMA_VERSION:
        raise DataError(
            f"{name}: records of dlotk schema version {newest}, newer than this dlotk reads "
            f"(up to {types.SCHEMA_VERSION}); upgrade dlotk to read it"
        )
    n_obs = len(idx)
    if idx != list(range(n_obs)):
        raise DataError(f"{name}: step records are not the contiguous sequence 0..{n_obs - 1}")
    if len(ends) != 1:
        raise DataError(
            f"{name}: {len(ends)} {schema.TOPIC_END} records, expected 1; the episode is incomplete"
        )
    end = ends[0]
    if end.n_steps != n_obs - 1:
        raise DataError(f"{name}: EpisodeEnd says {end.n_steps} steps but the file holds {n_obs - 1}")
    T = n_obs - 1
    nx = N_KEYPOINTS * 2
    nr = N_GRIPPERS * POSE_DIM
    if len(X) != n_obs * nx or len(r) != n_obs * nr or len(goal) != n_obs * nx or len(dr) != T * nr:
        raise DataError(f"{name}: step records have arrays of the wrong length")
    try:
        config = json.loads(meta.get("config_json", "{}"))
    except json.JSONDecodeError as exc:
        raise DataError(f"{name}: config_json metadata is not valid JSON ({exc})") from None

    return EpisodeData(
        episode_id=meta.get("episode_id", end.episode_id),
        t=np.array(t, dtype=np.float64),
        X=np.array(X, dtype=np.float64).reshape(n_obs, N_KEYPOINTS, 2),
        r=np.array(r, dtype=np.float64).reshape(n_obs, N_GRIPPERS, POSE_DIM),
        goal=np.array(goal, dtype=np.float64).reshape(n_obs, N_KEYPOINTS, 2),
        error=np.array(err, dtype=np.float64),
        dr=np.array(dr, dtype=np.float64).reshape(T, N_GRIPPERS, POSE_DIM),
        reward=np.array(reward, dtype=np.float64),
        terms={tn: np.array(v, dtype=np.float64) for tn, v in zip(term_names, term_vals, strict=True)},
        terminated=np.array(term_flags, dtype=bool),
        truncated=np.array(trunc_flags, dtype=bool),
        stage=stage,
        config=config,
        end_reason=end.end_reason,
    )


def episode_info(path: Path | str) -> EpisodeInfo:
    """Summarise an episode file from its MCAP summary, without reading every record.

    Reads the summary (topics, message counts, time span), the ``dlotk.episode`` metadata and the
    one ``EpisodeEnd`` record. It does not check CRCs of every chunk; use :func:`read_episode`
    (or ``Dataset.check``) for that.

    Args:
        path: An ``.mcap`` episode file.

    Raises:
        DataError: The file is missing, unfinished, truncated, corrupt or not a dlotk episode.
    """
    p = Path(path)
    _check_path(p)
    _check_bytes(p)
    name = _name(p)
    try:
        with open(p, "rb") as f:
            reader = SeekingReader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise DataError(f"{name}: truncated or unfinished (no MCAP summary); re-record the episode")
            meta: dict[str, str] | None = None
            for m in reader.iter_metadata():
                if m.name == schema.METADATA_NAME:
                    meta = dict(m.metadata)
            if meta is None:
                raise DataError(f"{name}: no {schema.METADATA_NAME} metadata; not a dlotk episode file")
            version = _check_metadata(p, meta)
            end: Any = None
            for sch, _ch, msg in reader.iter_messages(topics=[schema.TOPIC_END]):
                if sch is None or sch.name != schema.END_SCHEMA:
                    raise DataError(f"{name}: {schema.TOPIC_END} does not carry {schema.END_SCHEMA}")
                end = schema.class_from_schema(sch.name, sch.data).FromString(msg.data)
            if end is None:
                raise DataError(f"{name}: no {schema.TOPIC_END} record; the episode is incomplete")
            stats = summary.statistics
            messages = {
                summary.channels[cid].topic: int(n)
                for cid, n in stats.channel_message_counts.items()
                if cid in summary.channels
            }
            config = json.loads(meta.get("config_json", "{}"))
            st = os.fstat(f.fileno())
    except DataError:
        raise
    except Exception as exc:  # the mcap library raises many types; report them all as one line
        raise _wrap(p, exc) from None
    return EpisodeInfo(
        path=p,
        episode_id=meta.get("episode_id", end.episode_id),
        n_steps=int(end.n_steps),
        t_start=stats.message_start_time / 1e9,
        t_end=float(end.t),
        end_reason=end.end_reason,
        final_error=float(end.final_error),
        messages=messages,
        size_bytes=st.st_size,
        mtime_ns=st.st_mtime_ns,
        schema_version=version,
        config=config,
    )


def check_episode(path: Path | str) -> str | None:
    """Fully validate one episode file.

    Returns:
        ``None`` when the file is a complete, readable episode, otherwise the one-line reason
        (without the file name).
    """
    p = Path(path)
    try:
        read_episode(p)
    except DataError as exc:
        msg = str(exc)
        prefix = f"{_name(p)}: "
        return msg[len(prefix) :] if msg.startswith(prefix) else msg
    return None
