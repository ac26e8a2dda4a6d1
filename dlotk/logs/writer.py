"""Write one episode to one MCAP file, as it happens, and publish it atomically when it ends.

The file is written under a temporary name (``ep-000001.mcap.partial``); :meth:`EpisodeWriter.close`
finishes the MCAP summary, flushes and fsyncs it, renames it to its final name and fsyncs the
folder. So a finished-looking ``.mcap`` file is always a complete episode, and a crash at any
moment leaves at most one ``.partial`` file behind, which ``Dataset.check`` reports.

While it is written, the partial file is flushed to the disk (the chunk in progress finished,
zstd-compressed, then fsync) at least once a second of wall-clock while
steps come in (:data:`FLUSH_INTERVAL_S`, checked at each write), after observation 0 (to the OS
only, which a killed process does not lose) and whenever the caller asks
(:meth:`EpisodeWriter.flush`, e.g. on a safety stop). So a killed writer leaves a ``.partial``
file holding every step logged up to a second before its last write, which
:func:`dlotk.logs.recover.recover_partial` (``dlotk dataset recover``) turns into a complete
episode ending ``crashed``. The writer holds an ``flock`` on the partial file, so that recovery
can tell a dead writer's file from a live one's.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Literal

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

import dlotk
from dlotk.constants import N_GRIPPERS, N_KEYPOINTS, POSE_DIM
from dlotk.errors import DataError
from dlotk.logs import schema, types

PARTIAL_SUFFIX = ".partial"
"""Appended to the final name while an episode is being written."""

FLUSH_INTERVAL_S = 1.0
"""Most wall-clock time between two flushes of a partial file while steps are written."""

_SHAPE_X = (N_KEYPOINTS, 2)
_SHAPE_R = (N_GRIPPERS, POSE_DIM)

# Colours (r, g, b, a) of what a person sees; the cable orange, the target translucent green.
_CABLE_RGBA = (255, 140, 0, 255)
_TARGET_RGBA = (40, 200, 80, 160)
_GRIPPER_RGBA = (40, 120, 255, 255)
_GRIPPER_SIZE = (0.04, 0.02, 0.02)  # metres: a rough jaw box, long axis along the gripper yaw

_POINT_DTYPE = np.dtype([("xyz", "<f4", (3,)), ("rgba", "u1", (4,))])


@dataclass(frozen=True)
class EpisodeInfo:
    """Summary of one complete episode file: what the index and ``dataset info`` show.

    The writer fills it from what it wrote (no read-back); :func:`dlotk.logs.reader.episode_info`
    fills it from the MCAP summary of an existing file.

    Attributes:
        path: Final path of the MCAP file.
        episode_id: The episode id.
        n_steps: Number of control steps T.
        t_start: Episode clock at reset (s).
        t_end: Episode clock of the last observation (s).
        end_reason: Why the episode ended.
        final_error: Shape error at the last observation (m).
        messages: Message count per topic.
        size_bytes: File size.
        mtime_ns: File modification time, as ``os.stat`` reports it.
        schema_version: dlotk schema version of the records.
        config: The episode's configuration.
    """

    path: Path
    episode_id: str
    n_steps: int
    t_start: float
    t_end: float
    end_reason: str
    final_error: float
    messages: dict[str, int]
    size_bytes: int
    mtime_ns: int
    schema_version: int = types.SCHEMA_VERSION
    config: dict[str, Any] = field(default_factory=dict)


def final_path(path: Path | str) -> Path:
    """The final ``.mcap`` name for ``path`` (``.mcap`` is appended when missing)."""
    p = Path(path)
    return p if p.name.endswith(".mcap") else p.with_name(p.name + ".mcap")


def partial_path(path: Path | str) -> Path:
    """The temporary name an episode is written under until it is closed."""
    p = final_path(path)
    return p.with_name(p.name + PARTIAL_SUFFIX)


def config_to_json(config: Mapping[str, Any]) -> str:
    """Serialise a configuration dict to JSON, accepting numpy values and paths.

    Raises:
        ValueError: Some value cannot be represented in JSON.
    """

    def default(o: Any) -> Any:
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, Path):
            return str(o)
        if isinstance(o, (set, frozenset)):
            return sorted(o)
        raise TypeError(f"{type(o).__name__} is not JSON serialisable")

    try:
        return json.dumps(dict(config), default=default, sort_keys=True, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"episode config cannot be stored as JSON: {exc}") from None


def _as_array(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return a


def _ns(t: float) -> int:
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"episode time must be a finite number >= 0 s, got {t!r}")
    return round(t * 1e9)


def _fsync_dir(folder: Path) -> None:
    # The rename is only durable once the directory entry is on disk.
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@cache
def _point_cloud_template() -> PointCloud:
    """The fields of every dlotk point cloud (copied per message, never modified)."""
    pc = PointCloud(frame_id=schema.WORLD_FRAME, point_stride=_POINT_DTYPE.itemsize)
    pc.pose.orientation.w = 1.0
    # Present though zero: rerun's MCAP importer reads a missing position as null and its
    # converted recording then fails `rerun rrd verify`.
    pc.pose.position.SetInParent()
    for i, name in enumerate("xyz"):
        pc.fields.add(name=name, offset=4 * i, type=PackedElementField.FLOAT32)
    for i, name in enumerate(("red", "green", "blue", "alpha")):
        pc.fields.add(name=name, offset=12 + i, type=PackedElementField.UINT8)
    return pc


def point_cloud(ns: int, xy: np.ndarray, rgba: tuple[int, int, int, int] | np.ndarray) -> bytes:
    """A serialized ``foxglove.PointCloud`` of table-plane points (z = 0) in the world frame.

    Args:
        ns: Timestamp (ns).
        xy: ``(n, 2)`` points.
        rgba: One colour for all points, or ``(n, 4)`` uint8 colours.
    """
    pts = np.zeros(len(xy), dtype=_POINT_DTYPE)
    with np.errstate(over="ignore"):  # a diverged sim shows as points at infinity, not a warning
        pts["xyz"][:, :2] = xy
    pts["rgba"] = rgba
    pc = PointCloud()
    pc.CopyFrom(_point_cloud_template())
    pc.timestamp.FromNanoseconds(ns)
    pc.data = pts.tobytes()
    return pc.SerializeToString()


class EpisodeWriter:
    """Writes one episode as it happens: observation 0 at :meth:`reset`, one record per :meth:`step`.

    Example:
        >>> with EpisodeWriter(Path("runs/ep-000000.mcap"), "ep-000000", cfg) as w:  # doctest: +SKIP
        ...     w.reset(0.0, X, r, goal, error)
        ...     w.step(0.05, X, r, goal, error, dr, reward, terms, False, False, "rl")
        ...     w.close("time_limit")

    A ``with`` block that ends in an exception aborts the episode (no complete file appears, the
    ``.partial`` file stays as evidence, see :meth:`abort`); one that ends normally without
    :meth:`close` closes it with end reason ``"stopped"``.

    Args:
        path: Final file name; ``.mcap`` is appended when missing. It is written as
            ``<path>.partial`` until :meth:`close`.
        episode_id: Unique id of the episode inside its dataset.
        config: The episode's full configuration (env, material, seed, initial condition,
            versions); stored as metadata ``dlotk.episode`` and as attachment ``config.json``.
        visuals: Also write the Foxglove topics (cable, target, grippers) for viewers. Turning
            them off makes files smaller and writing faster; training needs only ``/dlotk/step``.
        chunk_size: MCAP chunk size in bytes.
        compression: Chunk compression; ``"none"`` only to debug the raw bytes of a file.
        on_close: Called with the :class:`EpisodeInfo` right after the file has been renamed.
        publish_lock: Held around rename and ``on_close``, so that a dataset index can never see
            the published file without its entry (except after a crash in between).
        flush_interval_s: Most wall-clock seconds between two flushes to the disk while steps
            are written (each finishes a chunk and fsyncs); ``None`` flushes only at
            :meth:`flush`, after observation 0 and at :meth:`close`.
        reward_terms: The reward terms every step gives (default: all of
            :data:`~dlotk.logs.types.REWARD_TERMS`); some of them, in that order, to re-write an
            episode recorded before a term existed exactly as it was.

    Raises:
        DataError: The final file already exists, or another writer holds the partial name.
        ValueError: ``config`` cannot be stored as JSON.
    """

    def __init__(
        self,
        path: Path | str,
        episode_id: str,
        config: Mapping[str, Any],
        *,
        visuals: bool = True,
        chunk_size: int = 1 << 20,
        compression: Literal["zstd", "none"] = "zstd",
        on_close: Callable[[EpisodeInfo], None] | None = None,
        publish_lock: Callable[[], AbstractContextManager[Any]] | None = None,
        flush_interval_s: float | None = FLUSH_INTERVAL_S,
        reward_terms: Sequence[str] | None = None,
    ) -> None:
        self._reward_terms = tuple(types.REWARD_TERMS if reward_terms is None else reward_terms)
        schema.check_terms(self._reward_terms)
        self._term_set = frozenset(self._reward_terms)
        if flush_interval_s is not None and not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0 s or None, got {flush_interval_s!r}")
        if not episode_id or "/" in episode_id or episode_id.startswith("."):
            raise ValueError(f"episode_id must be a plain, non-empty name, got {episode_id!r}")
        self.path = final_path(path)
        self.partial = partial_path(path)
        self.episode_id = episode_id
        self.visuals = visuals
        self._on_close = on_close
        self._publish_lock = publish_lock
        self._config = dict(config)
        config_json = config_to_json(self._config)
        if self.path.exists():
            raise DataError(
                f"{self.path}: episode already exists; use a new episode id (Dataset.allocate_ids)"
            )
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            # "x": two writers must never share one partial file.
            self._file: BinaryIO | None = open(self.partial, "xb")  # noqa: SIM115
        except FileExistsError:
            raise DataError(
                f"{self.partial}: another writer is using this episode id, or a crashed one left "
                "this file; recover it with `dlotk dataset recover`, delete it or use a new episode id"
            ) from None
        # Held until the file is closed (or the process dies): `dataset recover` refuses a
        # partial file whose writer is alive.
        fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._flush_interval = flush_interval_s
        codec = {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[compression]
        self._mcap = McapWriter(self._file, chunk_size=chunk_size, compression=codec)
        self._mcap.start(profile=schema.PROFILE, library=f"{schema.LIBRARY} {dlotk.__version__}")
        self._Step: Any = schema.step_class(self._reward_terms)
        self._End: Any = schema.end_class()
        self._schema_version = types.SCHEMA_VERSION
        self._channels: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        data = schema.dlotk_schema_data(self._reward_terms)
        dlotk_id = self._mcap.register_schema(schema.STEP_SCHEMA, schema.PROTOBUF, data)
        end_id = self._mcap.register_schema(schema.END_SCHEMA, schema.PROTOBUF, data)
        self._add_channel(schema.TOPIC_STEP, dlotk_id)
        self._add_channel(schema.TOPIC_END, end_id)
        if visuals:
            pc_id = self._register_foxglove(PointCloud)
            for topic in (schema.TOPIC_SHAPE, schema.TOPIC_TARGET, schema.TOPIC_GRIPPERS):
                self._add_channel(topic, pc_id)
            self._add_channel(schema.TOPIC_TF, self._register_foxglove(FrameTransforms))
            self._add_channel(schema.TOPIC_SCENE, self._register_foxglove(SceneUpdate))
        self._mcap.add_metadata(schema.METADATA_NAME, self._metadata(config_json))
        now = time.time_ns()
        self._mcap.add_attachment(now, 0, schema.CONFIG_ATTACHMENT, "application/json", config_json.encode())

        self._n_obs = 0
        self._t_start = 0.0
        self._t_last = -math.inf
        self._last_error = math.nan
        self._last_goal: np.ndarray | None = None
        self._closed = False
        self._last_flush = time.monotonic()
        self._durable = 0

    # ------------------------------------------------------------------ public API

    @property
    def closed(self) -> bool:
        """Whether the episode was closed or aborted (no more writes)."""
        return self._closed

    @property
    def n_steps(self) -> int:
        """Control steps written so far."""
        return max(self._n_obs - 1, 0)

    @property
    def durable_steps(self) -> int:
        """Control steps handed to the OS at the last flush.

        What ``dlotk dataset recover`` finds if the process is killed now (the last fsync'ed
        flush also survives a power cut).
        """
        return self._durable

    def reset(self, t: float, X: np.ndarray, r: np.ndarray, goal: np.ndarray, error: float) -> None:
        """Log observation 0, the state right after the environment reset.

        Args:
            t: Episode clock (s), normally 0.
            X: Keypoints ``(13, 2)``.
            r: Gripper poses ``(2, 3)``.
            goal: Target shape ``(13, 2)``.
            error: Shape error (m).

        Raises:
            ValueError: Wrong shapes, or ``reset`` was already called.
        """
        self._check_open()
        if self._n_obs:
            raise ValueError("reset() was already called; one writer records one episode")
        self._t_start = float(t)
        self._write_obs(t, X, r, goal, error, None, 0.0, None, False, False, "")
        # The header, configuration and observation 0 go to the OS at once (a killed process
        # leaves them); no fsync, which would double the cost of writing a short episode.
        self._write_out(sync=False)

    def step(
        self,
        t: float,
        X: np.ndarray,
        r: np.ndarray,
        goal: np.ndarray,
        error: float,
        dr: np.ndarray,
        reward: float,
        terms: Mapping[str, float],
        terminated: bool,
        truncated: bool,
        stage: str,
    ) -> None:
        """Log one control step: the action applied and the observation it led to.

        Args:
            t: Episode clock (s) of the new observation; never decreases.
            X: Keypoints ``(13, 2)``.
            r: Gripper poses ``(2, 3)``.
            goal: Target shape in force ``(13, 2)``.
            error: Shape error (m).
            dr: Action actually applied, after clipping ``(2, 3)``.
            reward: Total reward.
            terms: Reward terms, exactly the writer's ``reward_terms``.
            terminated: The episode reached a terminal state.
            truncated: The episode was cut (time limit), not terminal.
            stage: Controller or stage that acted, e.g. ``"rl"``.

        Raises:
            ValueError: Wrong shapes or term names, time going backwards, or no :meth:`reset` yet.
        """
        self._check_open()
        if not self._n_obs:
            raise ValueError("step() before reset(): log observation 0 with reset() first")
        if terms.keys() != self._term_set:
            raise ValueError(f"reward terms must be exactly {list(self._reward_terms)}, got {sorted(terms)}")
        dr_a = _as_array(dr, _SHAPE_R, "dr")
        self._write_obs(t, X, r, goal, error, dr_a, reward, terms, terminated, truncated, stage)

    def image(self, t: float, jpeg_bytes: bytes, frame_id: str = "camera") -> None:
        """Log one JPEG camera frame on ``/camera/image`` (``foxglove.CompressedImage``).

        Args:
            t: Episode clock (s) at which the frame was taken.
            jpeg_bytes: The encoded JPEG image.
            frame_id: Coordinate frame of the camera.
        """
        self._check_open()
        if not isinstance(jpeg_bytes, (bytes, bytearray, memoryview)) or not jpeg_bytes:
            raise ValueError("jpeg_bytes must be a non-empty bytes object holding a JPEG image")
        if schema.TOPIC_IMAGE not in self._channels:
            self._add_channel(schema.TOPIC_IMAGE, self._register_foxglove(CompressedImage))
        ns = _ns(t)
        msg = CompressedImage(frame_id=frame_id, format="jpeg", data=bytes(jpeg_bytes))
        msg.timestamp.FromNanoseconds(ns)
        self._add(schema.TOPIC_IMAGE, ns, msg.SerializeToString())
        self._maybe_flush()

    def rig_frame(self, t: float, fields: Mapping[str, Any]) -> None:
        """Log one camera frame of a hardware or twin run on ``/rig/frame`` (``dlotk.RigFrame``).

        Args:
            t: Episode clock (s) of the frame; never before the episode's start.
            fields: Values by ``dlotk.RigFrame`` field name (see :mod:`dlotk.logs.schema`);
                arrays go into the repeated fields flattened, row major.

        Raises:
            ValueError: An unknown field name.
        """
        self._check_open()
        if schema.TOPIC_RIG_FRAME not in self._channels:
            sid = self._mcap.register_schema(
                schema.RIG_FRAME_SCHEMA, schema.PROTOBUF, schema.dlotk_schema_data(self._reward_terms)
            )
            self._add_channel(schema.TOPIC_RIG_FRAME, sid)
            self._RigFrame: Any = schema.rig_frame_class()
        msg = self._RigFrame(schema_version=self._schema_version, t=float(t))
        for name, value in fields.items():
            fd = msg.DESCRIPTOR.fields_by_name.get(name)
            if fd is None:
                raise ValueError(f"dlotk.RigFrame has no field {name!r}")
            target = getattr(msg, name)
            if hasattr(target, "extend"):  # a repeated field
                target.extend(np.asarray(value).reshape(-1).tolist())
            else:
                setattr(msg, name, value)
        self._add(schema.TOPIC_RIG_FRAME, _ns(t), msg.SerializeToString())
        self._maybe_flush()

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        """Store a file in the episode (the rig's calibration, its configuration).

        Args:
            name: Attachment name, e.g. ``"calibration.json"``.
            media_type: Its MIME type.
            data: Its bytes.
        """
        self._check_open()
        self._mcap.add_attachment(time.time_ns(), 0, name, media_type, bytes(data))

    def flush(self) -> None:
        """Put everything logged so far on the disk now: finish the chunk in progress, fsync.

        Called by the writer itself at least once a second while steps come in; call it on a
        safety stop or before anything that may kill the process, so that
        ``dlotk dataset recover`` finds every step up to this point. The chunk stays
        zstd-compressed and the file a valid MCAP data section (without a summary until
        :meth:`close`).
        """
        self._check_open()
        self._write_out(sync=True)

    def _write_out(self, sync: bool) -> None:
        assert self._file is not None
        public = getattr(self._mcap, "flush", None)
        if public is not None:
            public()  # finishes the chunk in progress and flushes the Python buffer
        else:  # mcap before 1.6 has no public flush; the same two steps by their private names
            getattr(self._mcap, "_Writer__finalize_chunk")()  # noqa: B009
            getattr(self._mcap, "_Writer__flush")()  # noqa: B009
            self._file.flush()
        if sync:
            os.fsync(self._file.fileno())
        self._last_flush = time.monotonic()
        self._durable = self.n_steps

    def close(self, end_reason: str) -> Path:
        """Finish the episode and publish the file under its final name.

        Writes ``dlotk.EpisodeEnd``, the MCAP summary, flushes and fsyncs the file, renames it
        from ``.partial`` to ``.mcap`` (atomic) and fsyncs the folder.

        Args:
            end_reason: Why the episode ended, e.g. ``"success"`` or ``"time_limit"``.

        Returns:
            The final path of the episode file.

        Raises:
            ValueError: No :meth:`reset` was logged, or ``end_reason`` is empty.
        """
        self._check_open()
        if not self._n_obs:
            raise ValueError("close() before reset(): an episode needs at least observation 0")
        if not end_reason:
            raise ValueError("end_reason must be a non-empty string, e.g. 'time_limit'")
        end = self._End(
            schema_version=self._schema_version,
            episode_id=self.episode_id,
            n_steps=self.n_steps,
            end_reason=end_reason,
            final_error=self._last_error,
            t=self._t_last,
        )
        self._add(schema.TOPIC_END, _ns(self._t_last), end.SerializeToString())
        assert self._file is not None
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._file = None
        self._closed = True
        with self._publish_lock() if self._publish_lock is not None else contextlib.nullcontext():
            if self.path.exists():  # someone published this id meanwhile: never overwrite an episode
                raise DataError(f"{self.path}: appeared while writing; the episode stays in {self.partial}")
            os.rename(self.partial, self.path)
            _fsync_dir(self.path.parent)
            st = self.path.stat()
            if self._on_close is not None:
                self._on_close(
                    EpisodeInfo(
                        path=self.path,
                        episode_id=self.episode_id,
                        n_steps=self.n_steps,
                        t_start=self._t_start,
                        t_end=self._t_last,
                        end_reason=end_reason,
                        final_error=self._last_error,
                        messages=dict(self._counts),
                        size_bytes=st.st_size,
                        mtime_ns=st.st_mtime_ns,
                        schema_version=self._schema_version,
                        config=self._config,
                    )
                )
        return self.path

    def abort(self, keep: bool = True) -> None:
        """Drop the episode: nothing is published under the final name.

        With ``keep`` (the default) the ``.partial`` file stays as evidence, finished as a valid
        MCAP file where possible so that viewers can show what happened up to the failure; it
        has no ``EpisodeEnd``, so readers refuse it and ``Dataset.check`` reports it as an
        unfinished episode (``dlotk dataset recover`` makes an episode ending ``crashed`` of
        it, or delete it). Without ``keep`` it is deleted. Safe to call more than once and
        after a failed :meth:`close`. (A killed process cannot call this; its ``.partial``
        file stays too, cut short after its last flush, and recovers the same way.)

        Args:
            keep: Keep the ``.partial`` file rather than deleting it.
        """
        if self._file is not None:
            if keep and not self._closed:
                with contextlib.suppress(Exception):  # evidence is best effort; never mask the cause
                    self._mcap.finish()
                    self._file.flush()
            self._file.close()
            self._file = None
        self._closed = True
        if not keep:
            self.partial.unlink(missing_ok=True)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._closed:
            return
        if exc_type is not None or not self._n_obs:
            self.abort(keep=self._n_obs > 0)  # an empty file is no evidence of anything
        else:
            self.close("stopped")

    # ------------------------------------------------------------------ internals

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"episode {self.episode_id} is already closed or aborted")

    def _metadata(self, config_json: str) -> dict[str, str]:
        meta = {
            "episode_id": self.episode_id,
            "schema_version": str(self._schema_version),
            "dlotk_version": dlotk.__version__,
            "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "reward_terms": ",".join(self._reward_terms),
            "config_json": config_json,
        }
        # Top-level scalars (seed, git revision, ...) as flat keys, so tools that list metadata
        # show them without parsing JSON.
        for key, value in self._config.items():
            if key not in meta and isinstance(value, (str, int, float, bool, np.generic)):
                meta[key] = str(value.item() if isinstance(value, np.generic) else value)
        return meta

    def _register_foxglove(self, cls: Any) -> int:
        return self._mcap.register_schema(
            cls.DESCRIPTOR.full_name, schema.PROTOBUF, schema.foxglove_schema_data(cls)
        )

    def _add_channel(self, topic: str, schema_id: int) -> None:
        self._channels[topic] = self._mcap.register_channel(topic, schema.PROTOBUF, schema_id)
        self._counts[topic] = 0

    def _add(self, topic: str, ns: int, data: bytes) -> None:
        self._mcap.add_message(self._channels[topic], log_time=ns, data=data, publish_time=ns)
        self._counts[topic] += 1

    def _write_obs(
        self,
        t: float,
        X: Any,
        r: Any,
        goal: Any,
        error: float,
        dr: np.ndarray | None,
        reward: float,
        terms: Mapping[str, float] | None,
        terminated: bool,
        truncated: bool,
        stage: str,
    ) -> None:
        X_a = _as_array(X, _SHAPE_X, "X")
        r_a = _as_array(r, _SHAPE_R, "r")
        g_a = _as_array(goal, _SHAPE_X, "goal")
        t = float(t)
        ns = _ns(t)
        if t < self._t_last:
            raise ValueError(f"episode time went backwards: {t} s after {self._t_last} s")
        msg = self._Step(
            schema_version=self._schema_version,
            step=self._n_obs,
            t=t,
            X=X_a.ravel().tolist(),
            r=r_a.ravel().tolist(),
            goal=g_a.ravel().tolist(),
            error=float(error),
            reward=float(reward),
            terminated=bool(terminated),
            truncated=bool(truncated),
            stage=str(stage),
        )
        if dr is not None:
            msg.dr.extend(dr.ravel().tolist())
        if terms is not None:
            tm = msg.terms
            for name in self._reward_terms:
                setattr(tm, name, float(terms[name]))
        self._add(schema.TOPIC_STEP, ns, msg.SerializeToString())
        if self.visuals:
            self._write_visuals(ns, X_a, r_a, g_a)
        self._n_obs += 1
        self._t_last = t
        self._last_error = float(error)
        self._maybe_flush()

    def _maybe_flush(self) -> None:
        # Judged at each write, after a whole observation (step and its viewer topics), so a
        # flushed chunk never ends half way through one; a writer that stops writing has
        # nothing new to flush.
        if self._flush_interval is not None and time.monotonic() - self._last_flush >= self._flush_interval:
            self.flush()

    # --- Foxglove topics: float32 points are plenty for viewing; the record is /dlotk/step.

    def _write_visuals(self, ns: int, X: np.ndarray, r: np.ndarray, goal: np.ndarray) -> None:
        self._add(schema.TOPIC_SHAPE, ns, point_cloud(ns, X, _CABLE_RGBA))
        self._add(schema.TOPIC_GRIPPERS, ns, point_cloud(ns, r[:, :2], _GRIPPER_RGBA))
        goal_changed = self._last_goal is None or not np.array_equal(goal, self._last_goal)
        if goal_changed:
            self._add(schema.TOPIC_TARGET, ns, point_cloud(ns, goal, _TARGET_RGBA))
            self._last_goal = goal.copy()

        tfs = FrameTransforms()
        for name, (x, y, yaw) in zip(schema.GRIPPER_FRAMES, r.tolist(), strict=True):
            tf = tfs.transforms.add(parent_frame_id=schema.WORLD_FRAME, child_frame_id=name)
            tf.timestamp.FromNanoseconds(ns)
            tf.translation.x, tf.translation.y = x, y
            tf.rotation.z, tf.rotation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        self._add(schema.TOPIC_TF, ns, tfs.SerializeToString())

        scene = SceneUpdate()
        self._line_entity(scene, ns, "cable", X, _CABLE_RGBA, 0.008)
        if goal_changed:
            self._line_entity(scene, ns, "target", goal, _TARGET_RGBA, 0.004)
        ent = scene.entities.add(frame_id=schema.WORLD_FRAME, id="grippers")
        ent.timestamp.FromNanoseconds(ns)
        for x, y, yaw in r.tolist():
            qz, qw = math.sin(yaw / 2), math.cos(yaw / 2)
            cube = ent.cubes.add()
            cube.pose.position.x, cube.pose.position.y = x, y
            cube.pose.orientation.z, cube.pose.orientation.w = qz, qw
            cube.size.x, cube.size.y, cube.size.z = _GRIPPER_SIZE
            _set_color(cube.color, _GRIPPER_RGBA)
            arrow = ent.arrows.add(shaft_length=0.04, shaft_diameter=0.004, head_length=0.015)
            arrow.head_diameter = 0.01
            arrow.pose.position.x, arrow.pose.position.y = x, y
            arrow.pose.orientation.z, arrow.pose.orientation.w = qz, qw
            _set_color(arrow.color, _GRIPPER_RGBA)
        self._add(schema.TOPIC_SCENE, ns, scene.SerializeToString())

    @staticmethod
    def _line_entity(
        scene: SceneUpdate, ns: int, ident: str, xy: np.ndarray, rgba: tuple[int, int, int, int], width: float
    ) -> None:
        # Keypoints themselves are drawn from the point clouds; spheres here would triple the
        # cost of writing a step for no extra information.
        ent = scene.entities.add(frame_id=schema.WORLD_FRAME, id=ident)
        ent.timestamp.FromNanoseconds(ns)
        line = ent.lines.add(type=0, thickness=width, scale_invariant=False)  # 0 = LINE_STRIP
        line.pose.orientation.w = 1.0
        add = line.points.add
        for x, y in xy.tolist():
            add(x=x, y=y)
        _set_color(line.color, rgba)


def _set_color(color: Any, rgba: tuple[int, int, int, int]) -> None:
    color.r, color.g, color.b, color.a = (c / 255.0 for c in rgba)


def write_episode(
    writer: EpisodeWriter, ep: types.EpisodeData, after_observation: Callable[[int], None] | None = None
) -> Path:
    """Log a whole in-memory episode through ``writer`` and close it with ``ep.end_reason``.

    Useful to re-record, convert or repair episodes, and in tests.

    Args:
        writer: A fresh writer (no :meth:`EpisodeWriter.reset` yet).
        ep: The episode; its ``end_reason`` must be set.
        after_observation: Called with ``k`` right after observation ``k`` is logged, to add
            what belongs to it at that time (camera frames when importing).

    Returns:
        The final path of the file.
    """
    writer.reset(float(ep.t[0]), ep.X[0], ep.r[0], ep.goal[0], float(ep.error[0]))
    if after_observation is not None:
        after_observation(0)
    for k in range(ep.n_steps):
        writer.step(
            float(ep.t[k + 1]),
            ep.X[k + 1],
            ep.r[k + 1],
            ep.goal[k + 1],
            float(ep.error[k + 1]),
            ep.dr[k],
            float(ep.reward[k]),
            {name: float(v[k]) for name, v in ep.terms.items()},
            bool(ep.terminated[k]),
            bool(ep.truncated[k]),
            ep.stage[k],
        )
        if after_observation is not None:
            after_observation(k + 1)
    return writer.close(ep.end_reason)
