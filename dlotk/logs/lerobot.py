"""Export a dlotk dataset as a LeRobot v3.0 dataset, and import such an export back.

Layout written (LeRobot ``codebase_version`` ``v3.0``, everything with pyarrow)::

    meta/info.json                      fps, features (dtype, shape, names), path templates, totals
    meta/stats.json                     min / max / mean / std / count per feature over all frames
    meta/tasks.parquet                  task_index -> task (the task string is the pandas index)
    meta/episodes/chunk-000/file-000.parquet
                                        one row per episode: length, tasks, data and video
                                        locations, per-episode stats, and the dlotk record
                                        (``dlotk/episode_id``, ``dlotk/end_reason``,
                                        ``dlotk/config_json``)
    data/chunk-000/file-000.parquet     one row per frame, all episodes
    videos/observation.images.overhead/chunk-CCC/file-FFF.mp4
                                        camera frames, one file per episode (VP9 in MP4)

Frames. A dlotk episode of ``T`` steps has ``T + 1`` observations; each becomes one frame, so
no observation is lost. Frame ``k`` pairs observation ``k`` with the action that followed it:

* ``observation.state`` = ``[X (26), r (6)]``, ``observation.goal`` = the target in force (26),
  ``observation.error`` = the shape error (m), ``observation.time`` = the episode clock (s; on the
  rig and in the twin it is not exactly ``frame_index / fps``, which is what ``timestamp`` holds);
* ``action`` = ``dr[k]``, the increment applied after observation ``k`` (2 x (dx, dy, dyaw));
  ``next.reward``, ``next.reward_terms`` (error, milestone, success), ``next.terminated`` and
  ``next.truncated`` are what that action led to, and ``observation.stage`` is the controller that
  chose it;
* the last frame (observation ``T``) is followed by no action: its ``action`` and rewards are
  zeros, its flags false, its stage ``""``, and ``action.valid`` is false there (true elsewhere);
* ``next.done`` is true on the last two frames (the final action ends the episode, and the final
  observation is terminal); ``next.success`` is ``next.done`` of an episode that ended on success.

The task string is ``"shape control: <init> start"`` (``<init>`` from the episode config, e.g.
``straight`` or ``diverse``), ``fps`` is the control rate (``1 / (timestep * substeps)``, 5 Hz).
All numeric features are float64, so :func:`import_lerobot` rebuilds the arrays bit-exactly.

Camera frames (hardware and twin runs, ``/camera/image``): the camera runs faster than the
controller, so each frame gets the last image taken at or before its observation. They are
written as VP9 (``vp09``) in MP4 with OpenCV: H.264, H.265 and AV1 encoders are not in the
opencv-python-headless wheel, and VP9 is a codec both rerun's ``VideoStream`` and LeRobot's
decoders (PyAV / torchcodec) read. Each episode has its own file that starts with a key frame, so
no reader has to cut a stream mid-GOP. Video is written only when every episode has images;
otherwise the export goes without it and ``info.json`` says so under ``dlotk.video``.

rerun (0.41, ``rerun.experimental.LeRobotReader``) loads every float feature as scalar series named
after their elements, the stage and task as text, and the video as a ``VideoStream``; it skips
bool features (``next.done``, ``action.valid``, ...) with a warning ("not yet implemented").
All frames go into one data file (``data/chunk-000/file-000.parquet``) whatever its size; the
shipped suites are well under a MiB.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import dlotk
from dlotk.constants import N_GRIPPERS, N_KEYPOINTS, POSE_DIM
from dlotk.errors import DataError
from dlotk.logs import SKIP_BAD_HELP, schema
from dlotk.logs.dataset import Dataset
from dlotk.logs.types import REWARD_TERMS, EpisodeData
from dlotk.logs.writer import config_to_json, write_episode
from dlotk.outputs import claim_folder
from dlotk.progress import Progress, ProgressFn
from dlotk.settings import check_settings, setting

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_KEY = "observation.images.overhead"
VIDEO_CODEC = "vp9"
ROBOT_TYPE = "dlotk_dual_arm_planar"
EXPORT_FORMAT = "dlotk-lerobot"
EXPORT_VERSION = 1

_NX = N_KEYPOINTS * 2
_NR = N_GRIPPERS * POSE_DIM
_SIDES = ("left", "right")
_POSE = ("x", "y", "yaw")

STATE_NAMES = [f"kp{i}_{c}" for i in range(N_KEYPOINTS) for c in "xy"] + [
    f"{s}_{c}" for s in _SIDES for c in _POSE
]
GOAL_NAMES = [f"goal_kp{i}_{c}" for i in range(N_KEYPOINTS) for c in "xy"]
ACTION_NAMES = [f"{s}_d{c}" for s in _SIDES for c in _POSE]


EXPORT_FORMATS = ("lerobot",)
"""The formats ``dlotk dataset export`` writes."""


@dataclass(frozen=True)
class ExportConfig:
    """Configuration of ``dlotk dataset export``; validated on creation.

    Attributes:
        path: The dlotk dataset folder to export.
        out: The folder to create (it must not exist, or be empty).
        format: The output format (:data:`EXPORT_FORMATS`).
        video: Write camera frames as video when every episode has them.
        skip_bad: Leave unreadable episode files out, with a warning each, instead of refusing.
    """

    path: Path
    out: Path
    format: str = setting(
        "lerobot", "--format", "Output format: lerobot (LeRobot v3.0).", short="-f", choices=EXPORT_FORMATS
    )
    video: bool = setting(True, "--video", "Write camera frames as video.", off="--no-video")
    skip_bad: bool = setting(False, "--skip-bad", SKIP_BAD_HELP)

    def __post_init__(self) -> None:
        check_settings(self)


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_lerobot` wrote.

    Attributes:
        out: The LeRobot dataset folder.
        episodes: Episodes exported.
        frames: Frames (observations) exported.
        videos: Video files written (0 when the episodes have no camera frames).
        bytes: Total size of the folder.
        video_note: Why there is no video, or ``""``.
    """

    out: Path
    episodes: int
    frames: int
    videos: int
    bytes: int
    video_note: str


def task_of(config: dict[str, Any]) -> str:
    """The LeRobot task string of an episode: ``"shape control: <init> start"``."""
    env = config.get("env") if isinstance(config.get("env"), dict) else {}
    init = config.get("init") or (env or {}).get("init")
    return f"shape control: {init} start" if init else "shape control"


def _fps(config: dict[str, Any]) -> int:
    env = config.get("env") if isinstance(config.get("env"), dict) else None
    try:
        period = float(env["timestep"]) * int(env["substeps"])  # type: ignore[index]
        return max(1, round(1.0 / period))
    except (TypeError, KeyError, ValueError, ZeroDivisionError):
        return 5


def _feature(dtype: str, names: list[str] | None) -> dict[str, Any]:
    return {"dtype": dtype, "shape": [len(names) if names else 1], "names": names}


def _features(video: tuple[int, int] | None, fps: int) -> dict[str, dict[str, Any]]:
    f: dict[str, dict[str, Any]] = {
        "observation.state": _feature("float64", STATE_NAMES),
        "observation.goal": _feature("float64", GOAL_NAMES),
        "observation.error": _feature("float64", ["error"]),
        "observation.time": _feature("float64", ["t"]),
        "observation.stage": {"dtype": "string", "shape": [1], "names": None},
        "action": _feature("float64", ACTION_NAMES),
        "action.valid": _feature("bool", ["valid"]),
        "next.reward": _feature("float64", ["reward"]),
        "next.reward_terms": _feature("float64", list(REWARD_TERMS)),
        "next.done": _feature("bool", ["done"]),
        "next.success": _feature("bool", ["success"]),
        "next.terminated": _feature("bool", ["terminated"]),
        "next.truncated": _feature("bool", ["truncated"]),
    }
    if video is not None:
        h, w = video
        f[VIDEO_KEY] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": VIDEO_CODEC,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    for key in ("timestamp",):
        f[key] = {"dtype": "float32", "shape": [1], "names": None}
    for key in ("frame_index", "episode_index", "index", "task_index"):
        f[key] = {"dtype": "int64", "shape": [1], "names": None}
    return f


def _fixed(values: np.ndarray) -> pa.Array:
    """An ``(N, D)`` float64 array as a fixed-size list column (HF ``Sequence(length=D)``)."""
    d = values.shape[1]
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float64()), d)


def _frames(ep: EpisodeData) -> dict[str, np.ndarray]:
    """The per-frame columns of one episode (``T + 1`` frames; see the module docstring)."""
    n = ep.n_steps + 1
    T = ep.n_steps
    action = np.zeros((n, _NR))
    action[:T] = ep.dr.reshape(T, _NR)
    reward = np.zeros(n)
    reward[:T] = ep.reward
    terms = np.zeros((n, len(REWARD_TERMS)))
    for j, name in enumerate(REWARD_TERMS):
        if name in ep.terms:
            terms[:T, j] = ep.terms[name]
    term = np.zeros(n, dtype=bool)
    term[:T] = ep.terminated
    trunc = np.zeros(n, dtype=bool)
    trunc[:T] = ep.truncated
    done = np.zeros(n, dtype=bool)
    done[max(n - 2, 0) :] = True
    valid = np.ones(n, dtype=bool)
    valid[T] = False
    return {
        "observation.state": np.concatenate([ep.X.reshape(n, _NX), ep.r.reshape(n, _NR)], axis=1),
        "observation.goal": ep.goal.reshape(n, _NX),
        "observation.error": ep.error.astype(np.float64),
        "observation.time": ep.t.astype(np.float64),
        "observation.stage": np.array([*ep.stage, ""], dtype=object),
        "action": action,
        "action.valid": valid,
        "next.reward": reward,
        "next.reward_terms": terms,
        "next.done": done,
        "next.success": done & (ep.end_reason == "success"),
        "next.terminated": term,
        "next.truncated": trunc,
    }


def _stats(values: np.ndarray) -> dict[str, list[Any]]:
    v = values.reshape(values.shape[0], -1).astype(np.float64)
    return {
        "min": v.min(axis=0).tolist(),
        "max": v.max(axis=0).tolist(),
        "mean": v.mean(axis=0).tolist(),
        "std": v.std(axis=0).tolist(),
        "count": [int(v.shape[0])],
    }


def _image_stats(frames: list[np.ndarray]) -> dict[str, list[Any]]:
    """Per-channel stats of RGB frames scaled to [0, 1], shaped ``(3, 1, 1)`` as LeRobot keeps them."""
    px = np.concatenate([f.reshape(-1, 3)[:, ::-1] for f in frames]).astype(np.float64) / 255.0
    s = _stats(px)

    def c11(x: list[float]) -> list[Any]:
        return [[[v]] for v in x]

    return {
        "min": c11(s["min"]),
        "max": c11(s["max"]),
        "mean": c11(s["mean"]),
        "std": c11(s["std"]),
        "count": [len(frames)],
    }


def read_images(path: Path) -> list[tuple[float, bytes]]:
    """``(t, JPEG bytes)`` of every ``/camera/image`` message of an episode file, in time order."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.reader import make_reader

    out: list[tuple[float, bytes]] = []
    with open(path, "rb") as f:
        for _sch, _ch, msg in make_reader(f).iter_messages(topics=[schema.TOPIC_IMAGE]):
            out.append((msg.log_time / 1e9, CompressedImage.FromString(msg.data).data))
    out.sort(key=lambda x: x[0])
    return out


def _sample_images(images: list[tuple[float, bytes]], t: np.ndarray) -> list[np.ndarray]:
    """For each observation time, the decoded last image at or before it (the first one before any)."""
    import cv2

    times = np.array([x[0] for x in images])
    idx = np.clip(np.searchsorted(times, t + 1e-6, side="right") - 1, 0, len(images) - 1)
    decoded: dict[int, np.ndarray] = {}
    out = []
    for i in idx.tolist():
        if i not in decoded:
            img = cv2.imdecode(np.frombuffer(images[i][1], np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise DataError(f"camera frame at t={images[i][0]:.3f} s is not a readable JPEG")
            decoded[i] = img
        out.append(decoded[i])
    return out


def _write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import cv2

    h, w = frames[0].shape[:2]
    path.parent.mkdir(parents=True, exist_ok=True)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"vp09"), fps, (w, h))
    if not vw.isOpened():
        raise DataError(f"{path}: OpenCV cannot write VP9 video here; export with video=False")
    try:
        for f in frames:
            if f.shape[:2] != (h, w):
                f = cv2.resize(f, (w, h))
            vw.write(f)
    finally:
        vw.release()


def _tasks_table(tasks: list[str]) -> pa.Table:
    # What pandas' DataFrame.to_parquet writes for a frame indexed by "task", so that LeRobot's
    # pd.read_parquet gets the task strings as the index; written here without pandas.
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    t = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())}
    )
    return t.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _dir_size(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def export_lerobot(
    dataset_path: Path | str,
    out_dir: Path | str,
    *,
    video: bool = True,
    progress: ProgressFn | None = None,
    skip_bad: bool = False,
) -> ExportReport:
    """Write a dlotk dataset as a LeRobot v3.0 dataset (see the module docstring for the mapping).

    Args:
        dataset_path: A dlotk dataset folder.
        out_dir: The LeRobot folder to create; it must not exist (or be empty).
        video: Write camera frames as video when every episode has them.
        progress: Called with the episodes done of all after each episode.
        skip_bad: Leave unreadable episode files out, with a warning each, instead of failing.

    Raises:
        DataError: Not a dataset, no episodes, an unreadable episode (and not ``skip_bad``), or
            ``out_dir`` not empty.
    """
    src = Dataset.find(dataset_path)
    out = Path(out_dir)
    claim_folder(out, "dlotk dataset export")
    ids = src.readable_ids(skip_bad)
    if not ids:
        raise DataError(f"{src.root}: no complete episodes to export")
    entries = src.entries()
    with_images = [int(entries[e].get("messages", {}).get(schema.TOPIC_IMAGE, 0)) > 0 for e in ids]
    if not video:
        note = "not requested (--no-video)"
    elif not any(with_images):
        note = "no camera frames in the source dataset"
    elif not all(with_images):
        note = f"only {sum(with_images)} of {len(ids)} episodes have camera frames; exported without video"
    else:
        note = ""
    use_video = not note

    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (tmp / "data" / "chunk-000").mkdir(parents=True)

    tasks: list[str] = []
    columns: dict[str, list[np.ndarray]] = {}
    ep_rows: list[dict[str, Any]] = []
    img_frames: list[np.ndarray] = []
    video_shape: tuple[int, int] | None = None
    fps = 0
    total = 0
    try:
        for i, eid in enumerate(ids):
            ep = src.read(eid)
            ep_fps = _fps(ep.config)
            if fps and ep_fps != fps:
                raise DataError(f"{eid}: control rate {ep_fps} Hz differs from the other episodes' {fps} Hz")
            fps = ep_fps
            task = task_of(ep.config)
            if task not in tasks:
                tasks.append(task)
            cols = _frames(ep)
            n = ep.n_steps + 1
            cols["timestamp"] = (np.arange(n) / fps).astype(np.float32)
            cols["frame_index"] = np.arange(n, dtype=np.int64)
            cols["episode_index"] = np.full(n, i, dtype=np.int64)
            cols["index"] = np.arange(total, total + n, dtype=np.int64)
            cols["task_index"] = np.full(n, tasks.index(task), dtype=np.int64)
            for k, v in cols.items():
                columns.setdefault(k, []).append(v)
            row: dict[str, Any] = {
                "episode_index": i,
                "tasks": [task],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": total,
                "dataset_to_index": total + n,
            }
            if use_video:
                frames = _sample_images(read_images(src.episode_path(eid)), ep.t)
                if video_shape is None:
                    video_shape = (int(frames[0].shape[0]), int(frames[0].shape[1]))
                frames = [f if f.shape[:2] == video_shape else _resize(f, video_shape) for f in frames]
                chunk, file = divmod(i, CHUNKS_SIZE)
                _write_video(
                    tmp / VIDEO_PATH.format(video_key=VIDEO_KEY, chunk_index=chunk, file_index=file),
                    frames,
                    fps,
                )
                row |= {
                    f"videos/{VIDEO_KEY}/chunk_index": chunk,
                    f"videos/{VIDEO_KEY}/file_index": file,
                    f"videos/{VIDEO_KEY}/from_timestamp": 0.0,
                    f"videos/{VIDEO_KEY}/to_timestamp": n / fps,
                }
                img_frames.extend(frames[:: max(1, n // 8)])  # a sample is enough for the stats
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            for k, v in cols.items():
                if k != "observation.stage":
                    for s, val in _stats(np.asarray(v, dtype=np.float64)).items():
                        row[f"stats/{k}/{s}"] = val
            row["dlotk/episode_id"] = eid
            row["dlotk/end_reason"] = ep.end_reason
            # The terms the episode was recorded with (one recorded before a term existed has
            # fewer; its column holds zeros), so that the import writes it again as it was.
            row["dlotk/reward_terms"] = ",".join(t for t in REWARD_TERMS if t in ep.terms)
            row["dlotk/config_json"] = config_to_json(ep.config)
            ep_rows.append(row)
            total += n
            if progress is not None:
                progress(Progress(i + 1, len(ids), "export"))

        features = _features(video_shape if use_video else None, fps)
        data = _data_table(columns, features)
        pq.write_table(data, tmp / DATA_PATH.format(chunk_index=0, file_index=0))
        pq.write_table(_episodes_table(ep_rows), tmp / EPISODES_PATH.format(chunk_index=0, file_index=0))
        pq.write_table(_tasks_table(tasks), tmp / "meta" / "tasks.parquet")
        stats = {
            k: _stats(np.concatenate(v).astype(np.float64))
            for k, v in columns.items()
            if k != "observation.stage"
        }
        if use_video and img_frames:
            stats[VIDEO_KEY] = _image_stats(img_frames)
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=2) + "\n")
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": ROBOT_TYPE,
            "total_episodes": len(ids),
            "total_frames": total,
            "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": fps,
            "splits": {"train": f"0:{len(ids)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if use_video else None,
            "features": features,
            "dlotk": {
                "format": EXPORT_FORMAT,
                "version": EXPORT_VERSION,
                "dlotk_version": dlotk.__version__,
                "source": str(src.root),
                "source_meta": src.meta,
                "video": f"{VIDEO_CODEC} (vp09 in mp4), one file per episode"
                if use_video
                else f"none: {note}",
            },
        }
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4, default=str) + "\n")
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ExportReport(
        out=out,
        episodes=len(ids),
        frames=total,
        videos=len(ids) if use_video else 0,
        bytes=_dir_size(out),
        video_note=note,
    )


def _resize(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    return cv2.resize(img, (hw[1], hw[0]))


def _data_table(columns: dict[str, list[np.ndarray]], features: dict[str, dict[str, Any]]) -> pa.Table:
    arrays: dict[str, pa.Array] = {}
    for key, feat in features.items():
        if feat["dtype"] == "video":
            continue
        v = np.concatenate(columns[key])
        if feat["dtype"] == "string":
            arrays[key] = pa.array(v.tolist(), pa.string())
        elif v.ndim == 2:
            arrays[key] = _fixed(v)
        else:
            arrays[key] = pa.array(v)
    return pa.table(arrays)


def _episodes_table(rows: list[dict[str, Any]]) -> pa.Table:
    keys = list(rows[0])
    return pa.table({k: [r[k] for r in rows] for k in keys})


# ---------------------------------------------------------------------- import


def _fail(root: Path, why: str) -> DataError:
    return DataError(f"{root}: not a LeRobot v3 dataset exported by dlotk ({why})")


def read_info(root: Path) -> dict[str, Any]:
    """``meta/info.json`` of a LeRobot v3.0 dataset.

    Raises:
        DataError: ``root`` is missing, has no readable ``meta/info.json``, or is not v3.0.
    """
    if not root.exists():
        raise DataError(f"{root}: no such folder; check the path")
    path = root / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{root}: not a LeRobot v3 dataset (meta/info.json: {exc})") from None
    if not isinstance(info, dict) or info.get("codebase_version") != CODEBASE_VERSION:
        got = info.get("codebase_version") if isinstance(info, dict) else None
        raise DataError(f"{root}: not a LeRobot v3 dataset (codebase_version {got!r}, expected 'v3.0')")
    return info


def _column(table: pa.Table, key: str) -> np.ndarray:
    col = table.column(key).combine_chunks()
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
        n = len(col)
        return np.asarray(col.flatten().to_numpy(zero_copy_only=False)).reshape(n, -1)
    return np.asarray(col.to_numpy(zero_copy_only=False))


def _read_video(path: Path) -> list[np.ndarray]:
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            frames.append(img)
    finally:
        cap.release()
    return frames


def import_lerobot(
    lerobot_dir: Path | str,
    out_dataset: Path | str,
    *,
    progress: ProgressFn | None = None,
) -> Dataset:
    """Rebuild a dlotk dataset from a LeRobot v3.0 dataset written by :func:`export_lerobot`.

    Episodes keep their ids, configurations and end reasons; every array (X, r, goal, error, dr,
    reward, terms, flags, stage, clock) is the original's, bit for bit. Video frames, when present,
    come back as JPEG ``/camera/image`` messages, one per observation.

    Args:
        lerobot_dir: The LeRobot folder.
        out_dataset: The dlotk dataset to create (a new or empty folder).
        progress: Called with the episodes done of all after each episode.

    Raises:
        DataError: Not a LeRobot v3 dataset, not one exported by dlotk, or ``out_dataset`` not empty.
    """
    root = Path(lerobot_dir)
    info = read_info(root)
    features = info.get("features", {})
    if info.get("dlotk", {}).get("format") != EXPORT_FORMAT:
        raise _fail(root, "no dlotk record in meta/info.json")
    for key, names in (
        ("observation.state", STATE_NAMES),
        ("observation.goal", GOAL_NAMES),
        ("action", ACTION_NAMES),
    ):
        if features.get(key, {}).get("names") != names:
            raise _fail(root, f"feature {key} is not dlotk's")
    ep_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    data_files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not ep_files or not data_files:
        raise _fail(root, "no meta/episodes or data parquet files")
    episodes = pa.concat_tables([pq.read_table(p) for p in ep_files]).to_pylist()
    data = pa.concat_tables([pq.read_table(p) for p in data_files])
    for col in ("dlotk/episode_id", "dlotk/config_json", "dlotk/end_reason"):
        if episodes and col not in episodes[0]:
            raise _fail(root, f"meta/episodes has no {col} column")
    term_columns = list(features.get("next.reward_terms", {}).get("names") or [])
    if not term_columns or any(t not in REWARD_TERMS for t in term_columns):
        raise _fail(root, f"feature next.reward_terms names {term_columns}, not dlotk's reward terms")
    out = Path(out_dataset)
    claim_folder(out, "dlotk dataset import")
    meta = dict(info.get("dlotk", {}).get("source_meta") or {})
    meta["imported_from"] = str(root)
    ds = Dataset.create(out, meta)
    cols = {k: _column(data, k) for k in data.column_names if k != "observation.stage"}
    stage_col = data.column("observation.stage").to_pylist()
    order = np.argsort(cols["index"], kind="stable")
    ep_of = cols["episode_index"][order]
    has_video = VIDEO_KEY in features and info.get("video_path")
    for j, row in enumerate(sorted(episodes, key=lambda r: r["episode_index"])):
        sel = order[ep_of == row["episode_index"]]
        sel = sel[np.argsort(cols["frame_index"][sel], kind="stable")]
        n = len(sel)
        if n != row["length"] or n == 0:
            raise _fail(root, f"episode {row['episode_index']} has {n} frames, meta says {row['length']}")
        T = n - 1
        state = cols["observation.state"][sel]
        terms = cols["next.reward_terms"][sel]
        # An export made before the per-episode record: every episode has the columns' terms.
        names = str(row.get("dlotk/reward_terms") or ",".join(term_columns)).split(",")
        if any(t not in term_columns for t in names):
            raise _fail(
                root, f"episode {row['episode_index']} names reward terms {names} beyond {term_columns}"
            )
        ep = EpisodeData(
            episode_id=row["dlotk/episode_id"],
            t=cols["observation.time"][sel].reshape(n).astype(np.float64),
            X=state[:, :_NX].reshape(n, N_KEYPOINTS, 2).astype(np.float64),
            r=state[:, _NX:].reshape(n, N_GRIPPERS, POSE_DIM).astype(np.float64),
            goal=cols["observation.goal"][sel].reshape(n, N_KEYPOINTS, 2).astype(np.float64),
            error=cols["observation.error"][sel].reshape(n).astype(np.float64),
            dr=cols["action"][sel][:T].reshape(T, N_GRIPPERS, POSE_DIM).astype(np.float64),
            reward=cols["next.reward"][sel][:T].reshape(T).astype(np.float64),
            terms={name: terms[:T, term_columns.index(name)].astype(np.float64) for name in names},
            terminated=cols["next.terminated"][sel][:T].astype(bool),
            truncated=cols["next.truncated"][sel][:T].astype(bool),
            stage=[str(stage_col[i]) for i in sel[:T]],
            config=json.loads(row["dlotk/config_json"]),
            end_reason=row["dlotk/end_reason"],
        )
        images: list[np.ndarray] = []
        if has_video:
            vpath = root / str(info["video_path"]).format(
                video_key=VIDEO_KEY,
                chunk_index=row[f"videos/{VIDEO_KEY}/chunk_index"],
                file_index=row[f"videos/{VIDEO_KEY}/file_index"],
            )
            images = _read_video(vpath)
        _write(ds, ep, images)
        if progress is not None:
            progress(Progress(j + 1, len(episodes), "import"))
    return ds


def _write(ds: Dataset, ep: EpisodeData, images: list[np.ndarray]) -> None:
    import cv2

    def image(k: int) -> None:
        if k < len(images):
            ok, buf = cv2.imencode(".jpg", images[k], [cv2.IMWRITE_JPEG_QUALITY, 90])
            if ok:
                w.image(float(ep.t[k]), buf.tobytes())

    with ds.writer(ep.episode_id, ep.config, reward_terms=tuple(ep.terms)) as w:
        write_episode(w, ep, image)
