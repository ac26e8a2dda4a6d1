"""The dataset card: ``<root>/README.md``, YAML front matter plus a short human description.

The card is built from the dataset's marker (``dataset.json``) and its index alone, plus the
configuration attachment of one episode file for the list-valued setup (the workspace boxes),
so that it is cheap enough to rewrite while a dataset grows (see ``Dataset._append``). Values
that vary over episodes are aggregated: a single value when all agree, ``{min, max, distinct}``
for numbers, ``{value: count}`` otherwise.

The front matter is a small subset of YAML that this module both writes and reads (no
dependency): nested mappings by two-space indentation, and JSON scalars or flow lists as values
(JSON is valid YAML flow syntax; floats always carry a ``.`` so that YAML 1.1 readers agree).
"""

from __future__ import annotations

import json
import math
import re
import time
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import dlotk
from dlotk.errors import DataError

CARD = "README.md"
LICENSE = "Apache-2.0"
"""License of a card that names none in its dataset's meta: dlotk's own."""
_FENCE = "---"
_KEY_RE = re.compile(r"^[A-Za-z0-9_.\-/@]+$")
_MAX_CATEGORIES = 8
# Flattened config keys that describe the produced-by part rather than the setup.
_PRODUCED = {
    "command": "commands",
    "command_line": "command_lines",
    "controller": "controllers",
    "explorer": "explorers",
    "policy": "policies",
    "collection_seed": "collection_seeds",
    "seed": "seeds",
    "suite": "suites",
    "suite_kind": "suite_kinds",
    "stiffness_scale": "stiffness_scales",
    "git_revision": "git_revisions",
    "dlotk_version": "dlotk_versions",
    "mujoco_version": "mujoco_versions",
    "python": "python_versions",
}
_INIT_KEYS = ("init", "env.init", "suite_kind", "suite", "bank_index", "goals_file", "opposite_curvature")


# ---------------------------------------------------------------------- front matter


def _scalar(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return json.dumps(v)
    if isinstance(v, float):
        if math.isnan(v):
            return ".nan"
        if math.isinf(v):
            return ".inf" if v > 0 else "-.inf"
        s = repr(v)
        if "e" in s:
            mant, exp = s.split("e")
            s = f"{mant if '.' in mant else mant + '.0'}e{exp if exp[0] in '+-' else '+' + exp}"
        return s
    if isinstance(v, int):
        return str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    return json.dumps(str(v), ensure_ascii=False)


def _key(k: str) -> str:
    return k if _KEY_RE.match(k) and k[0] not in "-@" else json.dumps(k)


def dump_front_matter(data: Mapping[str, Any], indent: int = 0) -> str:
    """``data`` (nested mappings of scalars and lists of scalars) as block YAML."""
    lines = []
    pad = "  " * indent
    for k, v in data.items():
        if isinstance(v, Mapping):
            if v:
                lines.append(f"{pad}{_key(str(k))}:")
                lines.append(dump_front_matter(v, indent + 1))
            else:
                lines.append(f"{pad}{_key(str(k))}: {{}}")
        else:
            lines.append(f"{pad}{_key(str(k))}: {_scalar(v)}")
    return "\n".join(lines)


_SPECIAL = {".nan": math.nan, ".inf": math.inf, "-.inf": -math.inf}


def _parse_value(text: str) -> Any:
    if text in _SPECIAL:
        return _SPECIAL[text]
    if text == "{}":
        return {}
    if text.startswith("[") and text.endswith("]"):
        inner = text[1:-1].strip()
        return [_parse_value(x.strip()) for x in _split_flow(inner)] if inner else []
    return json.loads(text)


def _split_flow(text: str) -> list[str]:
    parts, depth, cur, in_str, esc = [], 0, "", False, False
    for ch in text:
        if in_str:
            cur += ch
            in_str = not (ch == '"' and not esc)
            esc = ch == "\\" and not esc
            continue
        if ch == '"':
            in_str = True
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
            continue
        cur += ch
    parts.append(cur)
    return parts


def parse_front_matter(text: str) -> dict[str, Any]:
    """The front matter of a card (the part between the ``---`` fences), as written by dlotk.

    Raises:
        DataError: No front matter, or a line that is not of the YAML subset dlotk writes.
    """
    lines = text.splitlines()
    if not lines or lines[0].strip() != _FENCE:
        raise DataError("card has no YAML front matter (first line is not ---)")
    try:
        end = next(i for i in range(1, len(lines)) if lines[i].strip() == _FENCE)
    except StopIteration:
        raise DataError("card front matter is not closed by a --- line") from None
    root: dict[str, Any] = {}
    stack: list[tuple[int, dict[str, Any]]] = [(-1, root)]
    for n, line in enumerate(lines[1:end], start=2):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        ind = len(line) - len(line.lstrip(" "))
        body = line.strip()
        if body.startswith('"'):
            key_end = body.index('":') + 1
            key, rest = json.loads(body[:key_end]), body[key_end + 1 :]
        elif ":" in body:
            key, rest = body.split(":", 1)
        else:
            raise DataError(f"card front matter line {n}: expected 'key: value', got {body!r}")
        while stack[-1][0] >= ind:
            stack.pop()
        parent = stack[-1][1]
        rest = rest.strip()
        if rest:
            try:
                parent[key] = _parse_value(rest)
            except (json.JSONDecodeError, ValueError) as exc:
                raise DataError(f"card front matter line {n}: bad value {rest!r} ({exc})") from None
        else:
            child: dict[str, Any] = {}
            parent[key] = child
            stack.append((ind, child))
    return root


def read_card(root: Path | str) -> dict[str, Any]:
    """The front matter of ``<root>/README.md``.

    Raises:
        DataError: No card, or not one dlotk wrote.
    """
    path = Path(root) / CARD
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError(f"{path}: no card; write one with `dlotk dataset card {root}`") from None
    try:
        return parse_front_matter(text)
    except DataError as exc:
        raise DataError(f"{path}: {exc}") from None


# ---------------------------------------------------------------------- building


def aggregate(values: list[Any]) -> Any:
    """One value when all agree; ``{min, max, distinct}`` for numbers; ``{value: count}`` else."""
    if not values:
        return None
    distinct = set(map(str, values))
    if len(distinct) == 1:
        return values[0]
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return {"min": min(values), "max": max(values), "distinct": len(set(values))}
    counts = Counter(str(v) for v in values).most_common()
    out: dict[str, Any] = dict(counts[:_MAX_CATEGORIES])
    if len(counts) > _MAX_CATEGORIES:
        out["(others)"] = sum(n for _, n in counts[_MAX_CATEGORIES:])
    return out


def _column(entries: list[dict[str, Any]], key: str) -> list[Any]:
    # The index writes an unset option (None) as the string "None"; the card says null.
    return [None if (v := e["config"][key]) == "None" else v for e in entries if key in e.get("config", {})]


def _group(entries: list[dict[str, Any]], prefix: str, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    keys = sorted({k for e in entries for k in e.get("config", {}) if k.startswith(prefix)})
    out = {}
    for k in keys:
        name = k[len(prefix) :]
        if any(name == s or name.startswith(s + ".") for s in skip):
            continue
        out[name] = aggregate(_column(entries, k))
    return out


def _suite_summary(root: Path) -> dict[str, Any] | None:
    """An evaluation suite's manifest (``suite.json``) in brief: command, seed, cases, tags."""
    path = root / "suite.json"
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
        meta = manifest.get("meta", {})
        return {
            "kind": str(manifest.get("init", "")),
            "cases": int(manifest.get("n_cases", len(manifest.get("cases", [])))),
            "opposite_curvature_tagged": int(manifest.get("n_opposite_curvature", 0)),
            "command": str(meta.get("command", "dlotk dataset suite")),
            "seed": meta.get("config", {}).get("seed"),
        }
    except (OSError, ValueError, AttributeError, TypeError):
        return None  # a card never fails on a damaged manifest; `dlotk eval` reports it


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def build_card(
    root: Path,
    marker: Mapping[str, Any],
    entries: list[dict[str, Any]],
    first_config: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The card's front matter as a dict.

    Args:
        root: Dataset folder (its name is the card's name).
        marker: Contents of ``dataset.json``.
        entries: Index entries of the complete episodes.
        first_config: Full configuration of the first episode (for the workspace boxes).
    """
    meta = dict(marker.get("meta", {}))
    entries = sorted(entries, key=lambda e: str(e["episode_id"]))
    durations = [float(e["t_end"]) - float(e["t_start"]) for e in entries]
    mtimes = [int(e["mtime_ns"]) / 1e9 for e in entries if "mtime_ns" in e]
    env = (first_config or {}).get("env", {}) if first_config else {}
    setup: dict[str, Any] = {
        "robot": str(meta["rig"])
        if "rig" in meta
        else "simulated: two planar grippers (x, y, yaw) in MuJoCo",
    }
    setup.update(_group(entries, "env.", skip=("material", "reward", "init")))
    if isinstance(env, Mapping) and isinstance(env.get("boxes"), list):
        for i, box in enumerate(env["boxes"]):
            if isinstance(box, Mapping):
                setup[f"box_{i}"] = {str(k): list(v) for k, v in box.items() if isinstance(v, (list, tuple))}
    produced: dict[str, Any] = {"created_by": str(meta.get("created_by", "unknown"))}
    for key, name in _PRODUCED.items():
        col = _column(entries, key)
        if col:
            produced[name] = aggregate(col)
    init = {}
    for key in _INIT_KEYS:
        col = _column(entries, key)
        if col:
            # A suite episode's flag says the case was driven to bend the other way; the
            # manifest's tag (below) also counts the cases whose bend changed sign by itself.
            init["opposite_curvature_forced" if key == "opposite_curvature" else key] = aggregate(col)
    suite = _suite_summary(root)
    if suite is not None:
        produced.setdefault("command_lines", suite.pop("command"))
        if suite.get("seed") is not None:
            produced.setdefault("seeds", suite["seed"])
    card: dict[str, Any] = {
        "name": root.name,
        "license": str(meta.get("license", LICENSE)),
        "dlotk_version": str(marker.get("dlotk_version", "")),
        "card_dlotk_version": dlotk.__version__,
        "schema_version": int(marker.get("schema_version", 0)),
        "schema_versions": aggregate([int(e["schema_version"]) for e in entries]) if entries else None,
        "format_version": int(marker.get("format_version", 0)),
        "created_at": str(marker.get("created_at", "")),
        "episodes": len(entries),
        "steps": sum(int(e["n_steps"]) for e in entries),
        "sim_time_s": round(sum(durations), 3),
        "size_bytes": sum(int(e.get("size", 0)) for e in entries),
        "episode_ids": [entries[0]["episode_id"], entries[-1]["episode_id"]] if entries else [],
        "recorded": [_iso(min(mtimes)), _iso(max(mtimes))] if mtimes else [],
        "end_reasons": dict(Counter(str(e["end_reason"]) for e in entries).most_common()),
        "final_error_m": aggregate([round(float(e["final_error"]), 6) for e in entries]) if entries else None,
        "setup": setup,
        "material": _group(entries, "env.material."),
        "reward": _group(entries, "env.reward."),
        "initial_conditions": init,
        "produced_by": produced,
        "meta": {
            str(k): v if isinstance(v, (str, int, float, bool)) else str(v) for k, v in sorted(meta.items())
        },
    }
    if not card["meta"]:
        del card["meta"]
    if suite is not None:
        card["suite"] = suite
    if (root / "origin.json").exists():
        card["origin"] = "origin.json: the source dataset and id of every episode"
    return card


def _fmt(v: Any) -> str:
    if isinstance(v, Mapping):
        if {"min", "max"} <= set(v):
            return f"{v['min']:g} to {v['max']:g}"
        return ", ".join(f"{k} ({n})" for k, n in v.items())
    return str(v)


def render_card(card: Mapping[str, Any], description: str = "") -> str:
    """The README.md text of a card: front matter, then a short description for people."""
    name = card["name"]
    produced = card.get("produced_by", {})
    commands = produced.get("command_lines", produced.get("commands", produced.get("created_by", "unknown")))
    reasons = _fmt(card.get("end_reasons", {})) or "none yet"
    init = card.get("initial_conditions", {})
    init_text = _fmt(init.get("init", init.get("suite_kind", init.get("env.init", "-"))))
    actor = produced.get("controllers", produced.get("explorers"))
    body = [
        f"# {name}",
        "",
        f"A dlotk dataset: {card['episodes']} episodes, {card['steps']} control steps, "
        f"{card['sim_time_s']:g} s of sim time, one MCAP file per episode under `episodes/`"
        f" (schema version {card['schema_version']}, license {card['license']}).",
    ]
    if description:
        body += ["", description.strip()]
    body += [
        "",
        "## How it was made",
        "",
        f"- Command: {_fmt(commands)}" + (f"; controller: {_fmt(actor)}." if actor is not None else "."),
        f"- Initial conditions: {init_text}; end reasons: {reasons}.",
        f"- Setup: {card['setup'].get('robot', '-')}; material and env parameters in the front matter.",
        "",
        "## How to load it",
        "",
        "```python",
        "from dlotk.logs.dataset import Dataset",
        "",
        f'ds = Dataset.open("{name}")',
        "ep = ds.read(ds.episode_ids()[0])   # one episode as numpy arrays",
        "tr = ds.transitions()               # all (s, a, r, s') for training",
        "```",
        "",
        f"`dlotk dataset info {name}` summarises it, `dlotk dataset check {name}` validates every file, "
        f"`dlotk replay {name}` shows it in rerun.",
        "",
        f"This card is written by dlotk and kept current as episodes are added; "
        f"`dlotk dataset card {name}` regenerates it (hand edits are overwritten: put a description "
        'in dataset.json\'s meta as "description").',
        "",
    ]
    return f"{_FENCE}\n{dump_front_matter(card)}\n{_FENCE}\n\n" + "\n".join(body)
