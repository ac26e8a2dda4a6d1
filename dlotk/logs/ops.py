"""Whole-dataset operations: merge, split and filter, by copying episode files (never re-simulating).

Every operation writes a new dataset (with its card) and leaves its sources untouched. An
episode keeps its id where it can, and its file is then copied byte for byte; only a merge
whose sources share ids renumbers the later ones, rewriting the id in the file's metadata and
its ``dlotk.EpisodeEnd`` record (every other record is copied as it is). The output's
``origin.json`` maps every episode to its source dataset and id, and the card names it.

The ``--where`` language of :func:`filter_dataset`: conditions ``KEY=VALUE`` or
``KEY!=VALUE``, all of which must hold (AND). Keys are listed in :data:`WHERE_KEYS`;
``config.<key>`` matches any flattened config key of the index (``dlotk dataset info`` lists
them). Values compare as numbers when both sides are numbers, else as strings
(``true``/``false`` for booleans).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dlotk.constants import EPS_RL
from dlotk.errors import DataError
from dlotk.logs import SKIP_BAD_HELP, schema
from dlotk.logs.dataset import INDEX, Dataset, _entry
from dlotk.logs.reader import episode_info
from dlotk.logs.writer import PARTIAL_SUFFIX
from dlotk.outputs import claim_folder
from dlotk.settings import check_settings, setting
from dlotk.sim.model import material_as_logged

ORIGIN = "origin.json"
SETUP_FIELDS = ("material", "boxes", "max_step_pos", "max_step_yaw", "timestep", "substeps")
"""Env fields that must agree between merged datasets: material, workspace boxes, step bounds, sim step."""


@dataclass(frozen=True)
class OpResult:
    """What an operation wrote.

    Attributes:
        out: The new dataset folder.
        episodes: Episodes copied.
        steps: Control steps in them.
        renamed: New id -> (source folder, old id), for episodes whose id changed.
    """

    out: Path
    episodes: int
    steps: int
    renamed: dict[str, tuple[str, str]]


def _open_sources(
    paths: Sequence[Path | str], skip_bad: bool = False, offer_skip: bool = False
) -> list[Dataset]:
    out = []
    for p in paths:
        ds = Dataset.find(p)
        ds.readable_ids(skip_bad, offer_skip=offer_skip)  # the one rule for unreadable files
        out.append(ds)
    return out


def _claim(out: Path | str, op: str) -> None:
    """The output contract (:func:`dlotk.outputs.claim_folder`): a new or empty folder only."""
    claim_folder(out, f"dlotk dataset {op}")


def _new_dataset(out: Path | str, meta: Mapping[str, Any]) -> Dataset:
    return Dataset.create(out, meta)  # claimed (``_claim``) before any episode was read


def _rewrite_id(src: Path, dst: Path, new_id: str) -> None:
    """Copy an episode file, changing only its episode id (metadata and EpisodeEnd record)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    end_cls = schema.end_class()
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        if summary is None:
            raise DataError(f"{src}: no MCAP summary; run `dlotk dataset check`")
        w = McapWriter(g, compression=CompressionType.ZSTD)
        w.start(profile=header.profile, library=header.library)
        schema_ids = {
            sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()
        }
        chan_ids = {
            cid: w.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata)
            )
            for cid, c in summary.channels.items()
        }
        for _, channel, message in reader.iter_messages(log_time_order=False):
            data = message.data
            if channel.topic == schema.TOPIC_END:
                end = end_cls()
                end.ParseFromString(data)
                end.episode_id = new_id
                data = end.SerializeToString()
            w.add_message(
                chan_ids[channel.id], message.log_time, data, message.publish_time, message.sequence
            )
        for m in reader.iter_metadata():
            meta = dict(m.metadata)
            if m.name == schema.METADATA_NAME:
                meta["episode_id"] = new_id
            w.add_metadata(m.name, meta)
        for a in reader.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.finish()
        g.flush()
        os.fsync(g.fileno())


def _copy_episodes(out: Dataset, plan: list[tuple[Dataset, str, str]], op: str) -> OpResult:
    """Copy ``(source, old id, new id)`` into ``out``, then write its index, origin map and card."""
    renamed: dict[str, tuple[str, str]] = {}
    origin: dict[str, dict[str, str]] = {}
    entries = []
    for src, old, new in plan:
        s_path, d_path = src.episode_path(old), out.episode_path(new)
        partial = d_path.with_name(d_path.name + PARTIAL_SUFFIX)
        if old == new:
            shutil.copy2(s_path, partial)  # bytes and mtime (the recording time)
        else:
            _rewrite_id(s_path, partial, new)
            st = s_path.stat()
            os.utime(partial, ns=(st.st_atime_ns, st.st_mtime_ns))
            renamed[new] = (str(src.root), old)
        os.replace(partial, d_path)
        entries.append(_entry(episode_info(d_path), out.root))
        origin[new] = {"source": str(src.root), "episode_id": old}
    with out._locked():
        tmp = out.root / (INDEX + ".tmp")
        with open(tmp, "w") as f:
            for e in entries:
                f.write(json.dumps(e, sort_keys=True) + "\n")
        os.replace(tmp, out.root / INDEX)
    (out.root / ORIGIN).write_text(
        json.dumps({"op": op, "episodes": origin}, indent=1, sort_keys=True) + "\n"
    )
    out.write_card()
    return OpResult(out.root, len(entries), sum(int(e["n_steps"]) for e in entries), renamed)


def setup_of(env: Mapping[str, Any]) -> dict[str, Any]:
    """The setup (:data:`SETUP_FIELDS`) of a logged env config, a material field it lacks at what it meant then.

    The one rule for "the same simulated setup": datasets merged, episodes appended by
    ``dlotk collect``, a training run resumed.
    """
    setup = {k: env.get(k) for k in SETUP_FIELDS}
    if isinstance(setup["material"], dict):
        setup["material"] = material_as_logged(setup["material"])
    return setup


def dataset_setups(ds: Dataset) -> list[dict[str, Any]]:
    """The distinct env setups (:func:`setup_of`) of a dataset's episodes, from their files."""
    seen: list[dict[str, Any]] = []
    for eid in ds.episode_ids():
        setup = setup_of(episode_info(ds.episode_path(eid)).config.get("env", {}))
        if setup not in seen:
            seen.append(setup)
    return seen


def first_difference(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "env.") -> str:
    """The first field (sorted, nested with dots) where two configs differ, with both values; ``""`` if none."""
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            d = first_difference(va, vb, f"{prefix}{k}.")
            if d:
                return d
        elif va != vb:
            return f"{prefix}{k} is {json.dumps(va)} vs {json.dumps(vb)}"
    return ""


@dataclass(frozen=True)
class MergeConfig:
    """Configuration of ``dlotk dataset merge`` (:func:`merge`); validated on creation.

    Attributes:
        sources: Two or more different dataset folders, copied in this order.
        out: New dataset folder.
        allow_mixed: Merge even when the env setups differ.
        skip_bad: Leave unreadable episode files out, with a warning each, instead of refusing.
    """

    sources: tuple[Path, ...]
    out: Path
    allow_mixed: bool = setting(False, "--allow-mixed", "Merge even if the env setups differ.")
    skip_bad: bool = setting(False, "--skip-bad", SKIP_BAD_HELP)

    def __post_init__(self) -> None:
        if len(self.sources) < 2:
            raise DataError("merge needs at least two datasets")
        if len({s.resolve() for s in self.sources}) < len(self.sources):
            raise DataError("merge: a dataset is given twice")


def merge(
    sources: Sequence[Path | str], out: Path | str, *, allow_mixed: bool = False, skip_bad: bool = False
) -> OpResult:
    """Merge datasets into a new one at ``out``.

    Args:
        sources: Two or more dataset folders; their episodes are copied in this order.
        out: New folder.
        allow_mixed: Merge even when the env setups differ (the schema version must still agree).
        skip_bad: Leave unreadable episode files out, with a warning each, instead of refusing.

    Raises:
        DataError: A source is missing or has unreadable files (and not ``skip_bad``), ``out`` exists, the schema versions
            differ, or the setups (:data:`SETUP_FIELDS`) differ and not ``allow_mixed``: one line
            naming both datasets and the first differing field.
    """
    MergeConfig(tuple(Path(s) for s in sources), Path(out), allow_mixed=allow_mixed, skip_bad=skip_bad)
    srcs = _open_sources(sources, skip_bad, offer_skip=True)
    _claim(out, "merge")
    versions = [(ds, set(e["schema_version"] for e in ds.entries().values())) for ds in srcs]
    for ds, v in versions:
        if v != versions[0][1] and v and versions[0][1]:
            raise DataError(
                f"cannot merge {versions[0][0].root} and {ds.root}: schema versions "
                f"{sorted(versions[0][1])} vs {sorted(v)}"
            )
    if not allow_mixed:
        setups = [(ds, dataset_setups(ds)) for ds in srcs]
        ref_ds, ref = setups[0]
        for ds, s in setups[1:]:
            if s and ref and s != ref:
                diff = first_difference(ref[0], next((x for x in s if x != ref[0]), s[0]))
                if not diff:
                    diff = f"they hold {len(ref)} and {len(s)} distinct setups"
                raise DataError(
                    f"cannot merge {ref_ds.root} and {ds.root}: {diff}; set allow_mixed=True to merge anyway"
                )
    dst = _new_dataset(
        out, {"created_by": "dlotk dataset merge", "sources": ", ".join(str(ds.root) for ds in srcs)}
    )
    plan: list[tuple[Dataset, str, str]] = []
    used: set[str] = set()
    for ds in srcs:
        for eid in ds.episode_ids():
            new = eid
            if new in used:
                new = dst.allocate_ids(1)[0]
                while new in used:
                    new = dst.allocate_ids(1)[0]
            else:
                _reserve(dst, new)
            used.add(new)
            plan.append((ds, eid, new))
    return _copy_episodes(dst, plan, "merge")


def _reserve(ds: Dataset, eid: str) -> None:
    # Make allocate_ids continue after an id kept from a source (it scans the episodes folder).
    path = ds.episode_path(eid)
    path.with_name(path.name + PARTIAL_SUFFIX).touch()


def parse_ratios(text: str) -> tuple[float, ...]:
    """``"0.8,0.2"`` (or ``"8:2"``) -> ``(0.8, 0.2)``; ValueError in one line for anything else."""
    try:
        return tuple(float(x) for x in text.replace(":", ",").split(",") if x.strip())
    except ValueError:
        raise ValueError(f"ratios={text!r}: expected numbers separated by commas, e.g. 0.8,0.2") from None


@dataclass(frozen=True)
class SplitConfig:
    """Configuration of ``dlotk dataset split`` (:func:`split`); validated on creation.

    Attributes:
        path: The dataset folder to split.
        outs: One new folder per ratio, in order.
        ratios: Two or more positive weights (``0.8, 0.2`` and ``8, 2`` are the same).
        seed: Shuffle seed: the same seed gives the same split.
    """

    path: Path
    outs: tuple[Path, ...]
    ratios: tuple[float, ...]
    seed: int = setting(0, "--seed", "Shuffle seed.", lo=0, hi=2**63 - 1)

    def __post_init__(self) -> None:
        check_settings(self)
        if len(self.ratios) < 2:
            raise ValueError(f"split needs at least two ratios, got {list(self.ratios)}")
        if any(not np.isfinite(r) or r <= 0 for r in self.ratios):
            raise ValueError(f"ratios must be positive numbers, got {list(self.ratios)}")
        if len(self.outs) != len(self.ratios):
            raise ValueError(
                f"{len(self.ratios)} ratios but {len(self.outs)} outputs; give one output folder per ratio"
            )
        if len({o.resolve() for o in self.outs}) < len(self.outs):
            raise ValueError("split outputs must be different folders")


def split(
    path: Path | str, ratios: Sequence[float], outs: Sequence[Path | str], *, seed: int = 0
) -> list[OpResult]:
    """Split a dataset by episode into ``len(ratios)`` new datasets.

    The episodes are shuffled with ``seed`` (the same seed gives the same split), then cut in
    parts of sizes proportional to ``ratios`` (weights; ``0.8 0.2`` and ``8 2`` are the same).
    The parts are disjoint, together hold every episode, and keep their ids.

    Raises:
        DataError / ValueError: Bad ratios (fewer than two, not positive, count unlike ``outs``),
            a part that would be empty, an output that exists.
    """
    SplitConfig(Path(path), tuple(Path(o) for o in outs), tuple(ratios), seed=seed)
    (src,) = _open_sources([path])
    for o in outs:
        _claim(o, "split")
    ids = src.episode_ids()
    order = [ids[i] for i in np.random.default_rng(seed).permutation(len(ids))]
    w = np.asarray(ratios, dtype=float)
    bounds = np.rint(np.cumsum(w) / w.sum() * len(ids)).astype(int)
    bounds[-1] = len(ids)
    starts = np.concatenate([[0], bounds[:-1]])
    for k, (a, b) in enumerate(zip(starts, bounds, strict=True)):
        if b <= a:
            raise DataError(f"{src.root}: part {k + 1} of the split would be empty ({len(ids)} episodes)")
    results = []
    for k, (a, b) in enumerate(zip(starts, bounds, strict=True)):
        part = sorted(order[a:b])
        dst = _new_dataset(
            outs[k],
            {
                "created_by": "dlotk dataset split",
                "source": str(src.root),
                "split": f"part {k + 1} of {len(ratios)}, ratios {', '.join(f'{r:g}' for r in ratios)}, seed {seed}",
            },
        )
        results.append(_copy_episodes(dst, [(src, e, e) for e in part], "split"))
    return results


# ---------------------------------------------------------------------- filter


def _first(cfg: Mapping[str, Any], *keys: str) -> Any:
    for k in keys:
        if k in cfg:
            return cfg[k]
    return None


def _success(e: Mapping[str, Any]) -> bool:
    threshold = float(e.get("config", {}).get("env.reward.success_threshold", EPS_RL))
    return e.get("end_reason") == "success" or float(e.get("final_error", np.inf)) <= threshold


WHERE_KEYS: dict[str, tuple[str, Callable[[Mapping[str, Any]], Any]]] = {
    "init": (
        "initial condition: config init, else suite_kind, suite or env.init",
        lambda e: _first(e["config"], "init", "suite_kind", "suite", "env.init"),
    ),
    "controller": (
        "controller (eval/run) or explorer (collect)",
        lambda e: _first(e["config"], "controller", "explorer"),
    ),
    "end_reason": ("why the episode ended", lambda e: e.get("end_reason")),
    "success": (
        "end reason success, or final error within env.reward.success_threshold",
        _success,
    ),
    "suite": ("evaluation suite", lambda e: _first(e["config"], "suite", "suite_kind")),
    "stiffness_scale": (
        "stiffness scale of the material",
        lambda e: _first(e["config"], "stiffness_scale", "env.material.stiffness_scale"),
    ),
    "command": ("the dlotk command that wrote it", lambda e: e["config"].get("command")),
    "episode_id": ("episode id", lambda e: e.get("episode_id")),
}
"""``--where`` keys: name -> (help, getter from an index entry). ``config.<key>`` is also accepted."""


def _as_text(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def _matches(actual: Any, wanted: str) -> bool:
    if actual is None:
        return wanted.lower() in ("none", "null", "")
    if not isinstance(actual, bool):
        try:
            return float(actual) == float(wanted)
        except (TypeError, ValueError):
            pass
    return _as_text(actual).lower() == wanted.lower()


def parse_where(conditions: Sequence[str]) -> list[tuple[str, bool, str]]:
    """``["init=diverse", "success!=true"]`` -> ``[(key, negated, value), ...]``.

    Raises:
        ValueError: A condition without ``=``, or an unknown key (the message lists the valid ones).
    """
    out = []
    for c in conditions:
        if "=" not in c:
            raise ValueError(f"where={c!r}: expected KEY=VALUE or KEY!=VALUE, e.g. init=diverse")
        key, value = c.split("=", 1)
        neg = key.endswith("!")
        key = key.removesuffix("!").strip()
        if key not in WHERE_KEYS and not (key.startswith("config.") and len(key) > 7):
            raise ValueError(
                f"where={c!r}: unknown key {key!r}; valid keys: {', '.join(WHERE_KEYS)}, config.<key>"
            )
        out.append((key, neg, value.strip()))
    return out


def select(entries: Mapping[str, Mapping[str, Any]], conditions: Sequence[str]) -> list[str]:
    """Ids of the index entries for which every condition holds, sorted."""
    parsed = parse_where(conditions)
    keep = []
    for eid, e in sorted(entries.items()):
        ok = True
        for key, neg, value in parsed:
            actual = e.get("config", {}).get(key[7:]) if key.startswith("config.") else WHERE_KEYS[key][1](e)
            if _matches(actual, value) == neg:
                ok = False
                break
        if ok:
            keep.append(eid)
    return keep


@dataclass(frozen=True)
class FilterConfig:
    """Configuration of ``dlotk dataset filter`` (:func:`filter_dataset`); validated on creation.

    Attributes:
        path: The dataset folder to filter.
        where: Conditions ``KEY=VALUE`` or ``KEY!=VALUE``, all of which must hold.
        out: New dataset folder.
    """

    path: Path
    where: tuple[str, ...]
    out: Path

    def __post_init__(self) -> None:
        if not self.where:
            raise ValueError("filter needs at least one condition (where=KEY=VALUE)")
        parse_where(self.where)


def filter_dataset(path: Path | str, where: Sequence[str], out: Path | str) -> OpResult:
    """Copy the episodes of ``path`` matching every ``where`` condition into a new dataset ``out``.

    Raises:
        DataError / ValueError: Bad condition, no episode matches, ``out`` exists.
    """
    FilterConfig(Path(path), tuple(where), Path(out))
    (src,) = _open_sources([path])
    _claim(out, "filter")
    ids = select(src.entries(), where)
    if not ids:
        raise DataError(
            f"{src.root}: no episode matches {' and '.join(where)}; `dlotk dataset info` lists the values"
        )
    dst = _new_dataset(
        out, {"created_by": "dlotk dataset filter", "source": str(src.root), "where": " and ".join(where)}
    )
    return _copy_episodes(dst, [(src, e, e) for e in ids], "filter")
