"""The self-curriculum's record: one MCAP file per epoch, ``RUN/curriculum/epoch-NNNN.mcap``.

Each file holds one ``dlotk.CurriculumEpoch`` message (``/dlotk/curriculum``): the epoch's ``M``
candidate goals, their ``e_min`` and ``sigma^2`` from the imagined evaluation, the pool the
goals were chosen from (the intermediate set, topped up) and the chosen goals, with the
parameters that produced them. Beside it, for viewers, Foxglove messages at the same time:

* ``/curriculum/candidates`` (``foxglove.PointCloud``): every candidate's keypoints, coloured
  by difficulty: blue too easy (``e_min <= eps_RL``), green in the band, red too hard;
* ``/curriculum/chosen`` (``foxglove.SceneUpdate``): the chosen goals as line strips;
* ``/curriculum/initial`` (``foxglove.PointCloud``): the initial shapes the trajectories
  started from.

Messages are stamped at ``epoch`` seconds, so the files of a run, opened together in rerun or
Foxglove, play the curriculum's evolution epoch by epoch. Files are written to a ``.partial``
name, fsynced and renamed, like episodes: a file under its final name is always complete.
The schema is its own protobuf file (``dlotk/curriculum.proto``), stored in every file.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2
from mcap.exceptions import EndOfFile, InvalidMagic, RecordLengthLimitExceeded
from mcap.records import Channel, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

import dlotk
from dlotk.constants import N_KEYPOINTS
from dlotk.errors import DataError
from dlotk.logs import schema
from dlotk.logs.writer import point_cloud
from dlotk.sim.shapes import shape_error

CURRICULUM_SCHEMA = "dlotk.CurriculumEpoch"
CURRICULUM_VERSION = 1
"""Version of the ``dlotk.CurriculumEpoch`` layout; readers refuse newer files."""
TOPIC_CURRICULUM = "/dlotk/curriculum"
TOPIC_CANDIDATES = "/curriculum/candidates"
TOPIC_CHOSEN = "/curriculum/chosen"
TOPIC_INITIAL = "/curriculum/initial"

_EASY_RGBA = (70, 130, 230, 160)
_BAND_RGBA = (40, 180, 60, 220)
_HARD_RGBA = (220, 60, 50, 120)
_CHOSEN_RGBA = (255, 170, 0, 255)
_INITIAL_RGBA = (30, 30, 30, 255)


@dataclass
class CurriculumRecord:
    """One epoch's curriculum, as written and read back (float64 arrays, bit-exact).

    Attributes:
        epoch: The epoch the goals were chosen for.
        variant: ``full``, ``no-difficulty`` or ``no-diversity``.
        n_rollouts: ``K``.
        horizon: Imagined steps per trajectory.
        eps_rl: Lower bound of the difficulty band, m.
        eps_upper: Upper bound, m.
        alpha: Weighted FPS's diversity weight.
        candidates: ``(M, 13, 2)``.
        e_min: ``(M,)`` mean minimum errors, m.
        sigma2: ``(M,)`` mean prediction variances, m^2.
        pool: Indices of the set the goals were chosen from.
        chosen: Indices of the chosen goals.
        init_X: ``(M, 13, 2)`` initial shape of each candidate's first trajectory.
    """

    epoch: int
    variant: str
    n_rollouts: int
    horizon: int
    eps_rl: float
    eps_upper: float
    alpha: float
    candidates: np.ndarray
    e_min: np.ndarray
    sigma2: np.ndarray
    pool: np.ndarray
    chosen: np.ndarray
    init_X: np.ndarray


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    # Field numbers are the wire contract: never reuse or renumber one.
    D = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="dlotk/curriculum.proto", package="dlotk", syntax="proto3")
    msg = fdp.message_type.add(name="CurriculumEpoch")
    fields = (
        ("schema_version", D.TYPE_UINT32, False),
        ("epoch", D.TYPE_UINT32, False),
        ("variant", D.TYPE_STRING, False),
        ("n_rollouts", D.TYPE_UINT32, False),
        ("horizon", D.TYPE_UINT32, False),
        ("eps_rl", D.TYPE_DOUBLE, False),
        ("eps_upper", D.TYPE_DOUBLE, False),
        ("alpha", D.TYPE_DOUBLE, False),
        ("candidates", D.TYPE_DOUBLE, True),  # M x 13 x 2, row major
        ("e_min", D.TYPE_DOUBLE, True),
        ("sigma2", D.TYPE_DOUBLE, True),
        ("pool", D.TYPE_UINT32, True),
        ("chosen", D.TYPE_UINT32, True),
        ("init_X", D.TYPE_DOUBLE, True),  # M x 13 x 2
    )
    for number, (name, ftype, repeated) in enumerate(fields, start=1):
        f = msg.field.add(name=name, number=number, type=ftype)  # type: ignore[arg-type]
        f.label = D.LABEL_REPEATED if repeated else D.LABEL_OPTIONAL
    return fdp


@cache
def _schema_data() -> bytes:
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(_file_descriptor())
    return fds.SerializeToString()


def epoch_path(run_dir: Path | str, epoch: int) -> Path:
    """``RUN/curriculum/epoch-NNNN.mcap``."""
    return Path(run_dir) / "curriculum" / f"epoch-{epoch:04d}.mcap"


def _chosen_scene(ns: int, goals: np.ndarray) -> bytes:
    scene = SceneUpdate()
    for i, g in enumerate(goals):
        ent = scene.entities.add(frame_id=schema.WORLD_FRAME, id=f"goal-{i}")
        ent.timestamp.FromNanoseconds(ns)
        line = ent.lines.add(type=0, thickness=0.003, scale_invariant=False)  # 0 = LINE_STRIP
        line.pose.orientation.w = 1.0
        for x, y in g.tolist():
            line.points.add(x=x, y=y)
        line.color.r, line.color.g, line.color.b, line.color.a = (c / 255.0 for c in _CHOSEN_RGBA)
    return scene.SerializeToString()


def write_curriculum_epoch(path: Path | str, rec: CurriculumRecord) -> Path:
    """Write one epoch's record (atomically: ``.partial``, fsync, rename).

    Args:
        path: The final ``.mcap`` path (see :func:`epoch_path`); an existing file is replaced,
            as a resumed run re-chooses an epoch's goals only when that epoch started over.
        rec: The record.

    Returns:
        The final path.
    """
    p = Path(path)
    M = len(rec.candidates)
    cand = np.asarray(rec.candidates, dtype=np.float64).reshape(M, N_KEYPOINTS, 2)
    msg: Any = schema.class_from_schema(CURRICULUM_SCHEMA, _schema_data())(
        schema_version=CURRICULUM_VERSION,
        epoch=rec.epoch,
        variant=rec.variant,
        n_rollouts=rec.n_rollouts,
        horizon=rec.horizon,
        eps_rl=rec.eps_rl,
        eps_upper=rec.eps_upper,
        alpha=rec.alpha,
        candidates=cand.reshape(-1).tolist(),
        e_min=np.asarray(rec.e_min, dtype=np.float64).tolist(),
        sigma2=np.asarray(rec.sigma2, dtype=np.float64).tolist(),
        pool=np.asarray(rec.pool, dtype=np.int64).tolist(),
        chosen=np.asarray(rec.chosen, dtype=np.int64).tolist(),
        init_X=np.asarray(rec.init_X, dtype=np.float64).reshape(-1).tolist(),
    )
    ns = int(rec.epoch) * 1_000_000_000
    e = np.asarray(rec.e_min, dtype=np.float64)
    colour = np.where(
        (e <= rec.eps_rl)[:, None], _EASY_RGBA, np.where((e < rec.eps_upper)[:, None], _BAND_RGBA, _HARD_RGBA)
    )
    p.parent.mkdir(parents=True, exist_ok=True)
    partial = p.with_name(p.name + ".partial")
    with open(partial, "wb") as f:
        w = McapWriter(f, compression=CompressionType.ZSTD)
        w.start(profile=schema.PROFILE, library=f"{schema.LIBRARY} {dlotk.__version__}")
        cur = w.register_schema(CURRICULUM_SCHEMA, schema.PROTOBUF, _schema_data())
        pc = w.register_schema(
            PointCloud.DESCRIPTOR.full_name, schema.PROTOBUF, schema.foxglove_schema_data(PointCloud)
        )
        sc = w.register_schema(
            SceneUpdate.DESCRIPTOR.full_name, schema.PROTOBUF, schema.foxglove_schema_data(SceneUpdate)
        )
        channels = {
            TOPIC_CURRICULUM: w.register_channel(TOPIC_CURRICULUM, schema.PROTOBUF, cur),
            TOPIC_CANDIDATES: w.register_channel(TOPIC_CANDIDATES, schema.PROTOBUF, pc),
            TOPIC_INITIAL: w.register_channel(TOPIC_INITIAL, schema.PROTOBUF, pc),
            TOPIC_CHOSEN: w.register_channel(TOPIC_CHOSEN, schema.PROTOBUF, sc),
        }
        w.add_metadata(
            "dlotk.curriculum",
            {"epoch": str(rec.epoch), "variant": rec.variant, "schema_version": str(CURRICULUM_VERSION)},
        )
        data = {
            TOPIC_CURRICULUM: msg.SerializeToString(),
            TOPIC_CANDIDATES: point_cloud(ns, cand.reshape(-1, 2), np.repeat(colour, N_KEYPOINTS, axis=0)),
            TOPIC_INITIAL: point_cloud(ns, np.asarray(rec.init_X).reshape(-1, 2), np.array(_INITIAL_RGBA)),
            TOPIC_CHOSEN: _chosen_scene(ns, cand[np.asarray(rec.chosen, dtype=np.int64)]),
        }
        for topic, payload in data.items():
            w.add_message(channels[topic], log_time=ns, data=payload, publish_time=ns)
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(partial, p)
    return p


def read_curriculum_epoch(path: Path | str) -> CurriculumRecord:
    """Read one epoch's record back (every CRC checked).

    Raises:
        DataError: The file is missing, truncated, corrupt, not a curriculum record, or newer
            than this dlotk reads; one line naming the file and what to do.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such curriculum file; expected RUN/curriculum/epoch-NNNN.mcap")
    try:
        with open(p, "rb") as f:
            reader = StreamReader(f, validate_crcs=True, record_size_limit=os.fstat(f.fileno()).st_size)
            schemas: dict[int, Schema] = {}
            channels: dict[int, int] = {}
            found: Any = None
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel) and rec.topic == TOPIC_CURRICULUM:
                    channels[rec.id] = rec.schema_id
                elif isinstance(rec, McapMessage) and rec.channel_id in channels:
                    sch = schemas[channels[rec.channel_id]]
                    found = schema.class_from_schema(sch.name, sch.data).FromString(rec.data)
    except DataError:
        raise
    except (EndOfFile, RecordLengthLimitExceeded):  # a record longer than the file: cut short
        raise DataError(f"{p}: truncated (the file ends before the MCAP footer); re-run that epoch") from None
    except CRCValidationError as exc:
        raise DataError(f"{p}: corrupt (CRC mismatch: {exc}); restore the file") from None
    except InvalidMagic:
        raise DataError(f"{p}: not an MCAP file or truncated (bad magic bytes)") from None
    except Exception as exc:
        raise DataError(f"{p}: corrupt or unreadable MCAP ({type(exc).__name__}: {exc})") from None
    if found is None:
        raise DataError(f"{p}: holds no {CURRICULUM_SCHEMA} message; not a dlotk curriculum record")
    if found.schema_version > CURRICULUM_VERSION:
        raise DataError(
            f"{p}: curriculum record version {found.schema_version} is newer than this dlotk reads "
            f"(up to {CURRICULUM_VERSION}); upgrade dlotk"
        )
    M = len(found.e_min)
    return CurriculumRecord(
        epoch=int(found.epoch),
        variant=str(found.variant),
        n_rollouts=int(found.n_rollouts),
        horizon=int(found.horizon),
        eps_rl=float(found.eps_rl),
        eps_upper=float(found.eps_upper),
        alpha=float(found.alpha),
        candidates=np.array(found.candidates, dtype=np.float64).reshape(M, N_KEYPOINTS, 2),
        e_min=np.array(found.e_min, dtype=np.float64),
        sigma2=np.array(found.sigma2, dtype=np.float64),
        pool=np.array(found.pool, dtype=np.int64),
        chosen=np.array(found.chosen, dtype=np.int64),
        init_X=np.array(found.init_X, dtype=np.float64).reshape(M, N_KEYPOINTS, 2),
    )


def curriculum_rows(records: Sequence[CurriculumRecord]) -> list[dict[str, float]]:
    """One row per epoch: how many candidates fell in the band, and where the chosen goals lie.

    ``goal_distance_mm`` is the mean shape error (RMS over keypoints) of the chosen goals from
    the initial shape their first imagined trajectory started from, the paper's Fig. 6 measure.
    """
    rows = []
    for rec in sorted(records, key=lambda r: r.epoch):
        ch = np.asarray(rec.chosen, dtype=np.int64)
        band = (rec.e_min > rec.eps_rl) & (rec.e_min < rec.eps_upper)
        dist = shape_error(rec.candidates[ch], rec.init_X[ch]) if len(ch) else np.array([np.nan])
        rows.append(
            {
                "epoch": float(rec.epoch),
                "candidates": float(len(rec.e_min)),
                "in_band": float(np.count_nonzero(band)),
                "goals": float(len(ch)),
                "goal_distance_mm": float(np.mean(dist) * 1e3),
                "goal_e_min_mm": float(np.mean(rec.e_min[ch]) * 1e3) if len(ch) else np.nan,
                "goal_sigma2_mm2": float(np.mean(rec.sigma2[ch]) * 1e6) if len(ch) else np.nan,
            }
        )
    return rows
