"""Small shareable files from a training run: the policy, or one member of the dynamics model.

``dlotk train export RUN --out FILE`` writes the acting part of the run's final agent
(:func:`~dlotk.rl.sac.save_policy`, about 0.3 MB against 4 MB for the checkpoint) or, with
``--model``, the best elite of its ensemble alone (what the MPC baseline uses, 2 MB against
15 MB), and beside it ``FILE.json``: the command that reproduces the run, its configuration,
seed, environment steps, wall-clock, final periodic-evaluation success and the code revision.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dlotk.constants import EPS_RL
from dlotk.errors import DlotkError
from dlotk.outputs import claim_file
from dlotk.provenance import describe_machine
from dlotk.rl.run_config import FLAGS, TrainRunConfig
from dlotk.settings import Flag, setting

CREATED_BY = "dlotk train export"
"""What an export's ``FILE.json`` records as its maker (an existing export is replaced)."""


def _is_export(side: Path) -> bool:
    try:
        return json.loads(side.read_text()).get("created_by") == CREATED_BY
    except (OSError, ValueError, AttributeError):
        return False


def _profile_defaults(run: dict[str, Any]) -> dict[str, Any]:
    """What a command that names no setting trains: the run's profile, and the default profile's name."""
    base = TrainRunConfig.from_profile(run["algo"], run.get("profile", "cpu"), Path("run")).to_dict()
    return {**base, "profile": TrainRunConfig.__dataclass_fields__["profile"].default}


def _command_flags(algo: str) -> dict[str, Flag]:
    """The settings a ``dlotk train ALGO`` flag sets and that change what the run learns."""
    return {k: f for k, f in FLAGS.items() if f.learned and (not f.commands or algo in f.commands)}


def unreproducible_settings(run: dict[str, Any]) -> list[str]:
    """Settings of ``run`` that differ from its profile and that no ``dlotk train`` flag sets (Python API only)."""
    base = _profile_defaults(run)
    flags = _command_flags(run["algo"])
    where = {k for k, f in FLAGS.items() if not f.learned}  # where the work ran, not what it learned
    differs = [k for k in run if k in base and k not in ("run_dir", "algo") and run[k] != base[k]]
    # A flag cannot say "none" (e.g. no model time limit in a cpu-profile run).
    return sorted(k for k in differs if k not in where and (k not in flags or run[k] is None))


def reproduce_command(run: dict[str, Any]) -> str:
    """The ``dlotk train`` command line that trains a run with this ``run`` config.

    Every setting that differs from the run's profile gets its flag (the config's field
    declarations, :data:`~dlotk.rl.run_config.FLAGS`), and the ones marked ``always`` are
    written anyway, so the command trains the same run; :func:`unreproducible_settings` lists
    any that no flag sets.
    """
    base = _profile_defaults(run)
    parts = [f"dlotk train {run['algo']}"]
    for key, flag in _command_flags(run["algo"]).items():
        if key in run and run[key] is not None and (flag.always or run[key] != base.get(key)):
            parts.append(flag.argument(run[key]))
    parts.append(f"--run-dir runs/{Path(run['run_dir']).name}")
    return " ".join(parts)


def run_record(run_dir: Path) -> dict[str, Any]:
    """What produced a run: command, configuration, steps, wall-clock, last evaluation, revision."""
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise DlotkError(
            f"{run_dir} is not a training run (no config.json); give a --run-dir of `dlotk train`"
        )
    cfg = json.loads(cfg_path.read_text())
    last: dict[str, str] = {}
    curves = run_dir / "curves.csv"
    if curves.is_file():
        rows = list(csv.DictReader(curves.open()))
        last = rows[-1] if rows else {}
    return {
        "command": reproduce_command(cfg["run"]),
        "settings_without_flags": unreproducible_settings(cfg["run"]),
        "run": cfg["run"],
        "env_steps": int(float(last["env_steps"])) if last else None,
        "wall_clock_s": float(last["wall_s"]) if last else None,
        "final_eval": {
            "success_rate": float(last["success_rate"]),
            "mean_min_error_mm": float(last["mean_min_error_mm"]),
            "eps_rl_m": cfg["run"].get("eps_rl", EPS_RL),
        }
        if last
        else None,
        "provenance": cfg.get("provenance", {}),
        # --curriculum-candidates auto: the M chosen and the rate it came from.
        "curriculum_auto": cfg.get("curriculum_auto"),
        "resumed_with": cfg.get("resumed_with", []),
        # The machine the run started on, and each one it was resumed on.
        "machine": describe_machine(cfg.get("provenance", {})),
        "machines_resumed_on": [
            describe_machine(p) for p in cfg.get("resumed_with", []) if isinstance(p, dict)
        ],
    }


@dataclass(frozen=True)
class RunExportConfig:
    """Configuration of ``dlotk train export`` (:func:`export_run`).

    Attributes:
        run: The run directory of ``dlotk train``.
        out: The file to write (``.pt``); ``out.json`` is written beside it.
        model: Export the best ensemble member (for MPC) instead of the policy.
    """

    run: Path
    out: Path
    model: bool = setting(
        False, "--model", "Export the best ensemble member (for mpc) instead of the policy."
    )


def export_run(run_dir: Path, out: Path, model: bool = False) -> tuple[Path, Path]:
    """Write the run's policy (or its best ensemble member) to ``out`` and the record to ``out.json``.

    An existing ``out`` is replaced only if it is an earlier export (its ``out.json`` says so).

    Raises:
        DlotkError: Not a finished run; ``out`` (or ``out.json``) is a folder, inside a file,
            or a file that is not an export of ``dlotk train export``.
    """
    record = run_record(run_dir)
    ckpt = run_dir / "checkpoints" / ("model.pt" if model else "agent.pt")
    if not ckpt.is_file():
        raise DlotkError(f"{ckpt} does not exist; has the run finished an epoch?")
    side = out.with_name(out.name + ".json")
    claim_file(out, CREATED_BY, own=lambda p: _is_export(side))
    claim_file(side, CREATED_BY, own=_is_export)
    record["created_by"] = CREATED_BY
    # torch: loaded only here, so that the command line imports this module without it.
    if model:
        from dlotk.models import Ensemble

        ens = Ensemble.load(ckpt, device="cpu")
        best = int(ens.elites[0])
        record["member"] = best
        ens.members([best]).save(out)
    else:
        from dlotk.rl.sac import SAC, save_policy

        save_policy(SAC.load(ckpt, device="cpu"), out, record)
    side.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    return out, side
