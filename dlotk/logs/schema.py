"""The MCAP layout of a dlotk episode: topics, protobuf schemas and metadata names.

One episode is one MCAP file. The training record is the small, versioned ``dlotk`` protobuf
schema defined here (``dlotk.Step``, ``dlotk.EpisodeEnd``); what a person looks at uses the
standard Foxglove schemas so that Foxglove and ``rerun FILE.mcap`` draw it with no help.

The dlotk descriptors are built in Python with ``descriptor_pb2`` (no ``protoc`` step), and the
serialized ``FileDescriptorSet`` is stored in the file, so any protobuf-aware tool can decode
the records without dlotk installed.
"""

from __future__ import annotations

import hashlib
from functools import cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.message import Message

from dlotk.logs.types import REWARD_TERMS, SCHEMA_VERSION

PROTOBUF = "protobuf"
"""Schema and message encoding of every channel."""

STEP_SCHEMA = "dlotk.Step"
END_SCHEMA = "dlotk.EpisodeEnd"
RIG_FRAME_SCHEMA = "dlotk.RigFrame"

TOPIC_STEP = "/dlotk/step"
"""``dlotk.Step``: observation 0 at reset, then one message per control step."""
TOPIC_END = "/dlotk/episode_end"
"""``dlotk.EpisodeEnd``: exactly one, the last message of a complete episode.

Its ``end_reason`` is free text (see :attr:`dlotk.logs.types.EpisodeData.end_reason`);
``"crashed"`` marks an episode recovered from a dead writer's ``.partial`` file."""
TOPIC_SHAPE = "/dlo/shape"
"""``foxglove.PointCloud``: the 13 keypoints of the cable, every observation."""
TOPIC_TARGET = "/dlo/target"
"""``foxglove.PointCloud``: the target shape, at reset and whenever it changes."""
TOPIC_GRIPPERS = "/grippers"
"""``foxglove.PointCloud``: the two grasp points, every observation."""
TOPIC_TF = "/tf"
"""``foxglove.FrameTransforms``: ``world -> gripper_left / gripper_right`` (position and yaw)."""
TOPIC_SCENE = "/dlo/scene"
"""``foxglove.SceneUpdate``: cable and target as line strips, grippers as cubes with arrows."""
TOPIC_IMAGE = "/camera/image"
"""``foxglove.CompressedImage``: optional camera frames."""
TOPIC_RIG_FRAME = "/rig/frame"
"""``dlotk.RigFrame``: hardware and twin runs only, one per camera frame (tracking, commands, timing)."""

WORLD_FRAME = "world"
GRIPPER_FRAMES = ("gripper_left", "gripper_right")

METADATA_NAME = "dlotk.episode"
"""MCAP metadata record holding the episode's identity and full configuration."""
CONFIG_ATTACHMENT = "config.json"
"""The same configuration as an attachment, for tools that show attachments but not metadata."""
CALIBRATION_ATTACHMENT = "calibration.json"
"""Hardware and twin runs: the camera-to-table and table-to-robot calibration in force."""

PROFILE = ""
LIBRARY = "dlotk"

_FILE_NAME = "dlotk/episode.proto"

_D = descriptor_pb2.FieldDescriptorProto


def _field(
    msg: descriptor_pb2.DescriptorProto,
    name: str,
    number: int,
    ftype: int,
    *,
    repeated: bool = False,
    type_name: str = "",
) -> None:
    f = msg.field.add(name=name, number=number, type=ftype)  # type: ignore[arg-type]
    f.label = _D.LABEL_REPEATED if repeated else _D.LABEL_OPTIONAL
    if type_name:
        f.type_name = type_name


def build_file_descriptor(terms: tuple[str, ...] = REWARD_TERMS) -> descriptor_pb2.FileDescriptorProto:
    """Build the ``dlotk/episode.proto`` file descriptor (proto3, package ``dlotk``).

    Field numbers are the wire contract: never reuse or renumber one; add fields with new numbers
    and bump :data:`~dlotk.logs.types.SCHEMA_VERSION` only for an incompatible change.

    Args:
        terms: The reward terms the file's ``dlotk.RewardTerms`` has, a subsequence of
            :data:`~dlotk.logs.types.REWARD_TERMS` (a term keeps its field number in any subset).

    Returns:
        The descriptor of ``dlotk.RewardTerms``, ``dlotk.Step`` and ``dlotk.EpisodeEnd``.
    """
    fdp = descriptor_pb2.FileDescriptorProto(name=_FILE_NAME, package="dlotk", syntax="proto3")

    reward_terms = fdp.message_type.add(name="RewardTerms")
    for name in terms:
        _field(reward_terms, name, REWARD_TERMS.index(name) + 1, _D.TYPE_DOUBLE)

    step = fdp.message_type.add(name="Step")
    # float64 everywhere: the round trip MCAP -> numpy must be bit-exact.
    _field(step, "schema_version", 1, _D.TYPE_UINT32)
    _field(step, "step", 2, _D.TYPE_UINT32)  # 0 = observation after reset, k = after action k-1
    _field(step, "t", 3, _D.TYPE_DOUBLE)  # exact sim time; log_time is this rounded to ns
    _field(step, "X", 4, _D.TYPE_DOUBLE, repeated=True)  # 13 x 2 keypoints, row major
    _field(step, "r", 5, _D.TYPE_DOUBLE, repeated=True)  # 2 x 3 gripper poses (x, y, yaw)
    _field(step, "goal", 6, _D.TYPE_DOUBLE, repeated=True)  # 13 x 2 target shape
    _field(step, "error", 7, _D.TYPE_DOUBLE)
    _field(step, "dr", 8, _D.TYPE_DOUBLE, repeated=True)  # 2 x 3 applied action; empty at reset
    _field(step, "reward", 9, _D.TYPE_DOUBLE)
    _field(step, "terms", 10, _D.TYPE_MESSAGE, type_name=".dlotk.RewardTerms")
    _field(step, "terminated", 11, _D.TYPE_BOOL)
    _field(step, "truncated", 12, _D.TYPE_BOOL)
    _field(step, "stage", 13, _D.TYPE_STRING)

    # Added with the hardware runs; a new message, so files without it are unchanged and
    # SCHEMA_VERSION stays 1.
    rig = fdp.message_type.add(name="RigFrame")
    _field(rig, "schema_version", 1, _D.TYPE_UINT32)
    _field(rig, "step", 2, _D.TYPE_UINT32)  # the decision this frame belongs to (0-based)
    _field(rig, "t", 3, _D.TYPE_DOUBLE)  # episode clock (s): wall-clock on the rig, sim time in the twin
    _field(rig, "wall_time", 4, _D.TYPE_DOUBLE)  # time.time() at capture (s)
    _field(rig, "frame_index", 5, _D.TYPE_UINT64)  # the camera's counter; a gap is dropped frames
    _field(rig, "X", 6, _D.TYPE_DOUBLE, repeated=True)  # 13 x 2 tracked keypoints, table frame
    _field(rig, "visible", 7, _D.TYPE_BOOL, repeated=True)  # 13: marker seen in this frame
    _field(rig, "pixels", 8, _D.TYPE_DOUBLE, repeated=True)  # 13 x 2 marker centroids (u, v)
    _field(rig, "lost", 9, _D.TYPE_BOOL)
    _field(rig, "lost_reason", 10, _D.TYPE_STRING)
    _field(rig, "r", 11, _D.TYPE_DOUBLE, repeated=True)  # 2 x 3 measured gripper poses
    _field(rig, "requested", 12, _D.TYPE_DOUBLE, repeated=True)  # 2 x 3 this frame's share of the decision
    _field(rig, "sent", 13, _D.TYPE_DOUBLE, repeated=True)  # 2 x 3 what the arms commanded (after limits)
    _field(rig, "capture_s", 14, _D.TYPE_DOUBLE)  # waiting for the frame
    _field(rig, "track_s", 15, _D.TYPE_DOUBLE)
    _field(rig, "control_s", 16, _D.TYPE_DOUBLE)  # the controller's decision (0 between decisions)
    _field(rig, "send_s", 17, _D.TYPE_DOUBLE)
    _field(rig, "stage", 18, _D.TYPE_STRING)
    _field(rig, "true_X", 19, _D.TYPE_DOUBLE, repeated=True)  # twin only: the simulator's keypoints
    _field(rig, "dry_run", 20, _D.TYPE_BOOL)

    end = fdp.message_type.add(name="EpisodeEnd")
    _field(end, "schema_version", 1, _D.TYPE_UINT32)
    _field(end, "episode_id", 2, _D.TYPE_STRING)
    _field(end, "n_steps", 3, _D.TYPE_UINT32)
    _field(end, "end_reason", 4, _D.TYPE_STRING)
    _field(end, "final_error", 5, _D.TYPE_DOUBLE)
    _field(end, "t", 6, _D.TYPE_DOUBLE)
    return fdp


def check_terms(terms: tuple[str, ...]) -> None:
    """Refuse reward term names that are not a subsequence of :data:`~dlotk.logs.types.REWARD_TERMS`."""
    known = [t for t in REWARD_TERMS if t in terms]
    if list(terms) != known or len(set(terms)) != len(terms):
        raise ValueError(f"reward terms {list(terms)} are not some of {list(REWARD_TERMS)}, in that order")


@cache
def dlotk_schema_data(terms: tuple[str, ...] = REWARD_TERMS) -> bytes:
    """Serialized ``FileDescriptorSet`` of the dlotk schema, as stored in each MCAP file."""
    check_terms(terms)
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.append(build_file_descriptor(terms))
    return fds.SerializeToString()


@cache
def _own_pool(terms: tuple[str, ...] = REWARD_TERMS) -> descriptor_pool.DescriptorPool:
    # A private pool: the default pool is shared with every other protobuf user in the process.
    check_terms(terms)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(build_file_descriptor(terms))
    return pool


def step_class(terms: tuple[str, ...] = REWARD_TERMS) -> type[Message]:
    """The ``dlotk.Step`` message class of this dlotk version (with these reward terms)."""
    return message_factory.GetMessageClass(_own_pool(terms).FindMessageTypeByName(STEP_SCHEMA))


def rig_frame_class() -> type[Message]:
    """The ``dlotk.RigFrame`` message class of this dlotk version."""
    return message_factory.GetMessageClass(_own_pool().FindMessageTypeByName(RIG_FRAME_SCHEMA))


def end_class() -> type[Message]:
    """The ``dlotk.EpisodeEnd`` message class of this dlotk version."""
    return message_factory.GetMessageClass(_own_pool().FindMessageTypeByName(END_SCHEMA))


_FILE_CLASSES: dict[tuple[str, bytes], type[Message]] = {}


def class_from_schema(name: str, data: bytes) -> type[Message]:
    """Message class for a schema stored in a file (a serialized ``FileDescriptorSet``).

    Decoding with the file's own schema, not ours, means a file from an older dlotk with other
    reward terms still decodes by field name. Classes are cached by schema content.

    Args:
        name: Fully qualified message name, e.g. ``"dlotk.Step"``.
        data: The schema record's data.

    Raises:
        KeyError: The descriptor set does not define ``name``.
        google.protobuf.message.DecodeError: ``data`` is not a descriptor set.
    """
    key = (name, hashlib.sha1(data).digest())
    cls = _FILE_CLASSES.get(key)
    if cls is None:
        fds = descriptor_pb2.FileDescriptorSet.FromString(data)
        pool = descriptor_pool.DescriptorPool()
        for fdp in fds.file:
            pool.Add(fdp)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
        _FILE_CLASSES[key] = cls
    return cls


def foxglove_schema_data(message_class: Any) -> bytes:
    """Serialized ``FileDescriptorSet`` of a generated Foxglove message class and its imports."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()


__all__ = [
    "CALIBRATION_ATTACHMENT",
    "CONFIG_ATTACHMENT",
    "END_SCHEMA",
    "GRIPPER_FRAMES",
    "METADATA_NAME",
    "PROTOBUF",
    "RIG_FRAME_SCHEMA",
    "SCHEMA_VERSION",
    "STEP_SCHEMA",
    "TOPIC_END",
    "TOPIC_GRIPPERS",
    "TOPIC_IMAGE",
    "TOPIC_RIG_FRAME",
    "TOPIC_SCENE",
    "TOPIC_SHAPE",
    "TOPIC_STEP",
    "TOPIC_TARGET",
    "TOPIC_TF",
    "WORLD_FRAME",
    "build_file_descriptor",
    "class_from_schema",
    "dlotk_schema_data",
    "end_class",
    "foxglove_schema_data",
    "step_class",
]
