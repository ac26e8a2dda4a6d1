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
from pathlib import Path
from typing import Any

from dlotk.errors import DlotkError
from dlotk.provenance import describe_machine

CREATED_BY = "dlotk train export"
"""What an export's ``FILE.json`` records as its maker (an existing export is replaced)."""


def _is_export(side: Path) -> bool:
    try:
        return json.loads(side.read_text()).get("created_by") == CREATED_BY
    except (OSError, ValueError, AttributeError):
        return False


def reproduce_command(run: dict[str, Any]) -> str:
    """The ``dlotk train`` command line that trains a run with this ``run`` config."""
    parts = [f"dlotk train {run['algo']}"]
    if run["algo"] == "mbpo":
        gen = run.get("goal_generator", "full")
        parts.append(f"--curriculum {'none' if gen == 'uniform' else gen}")
    parts += [
        f"--init {run['init']}",
        f"--epochs {run['epochs']}",
        f"--seed {run['seed']}",
        f"--threads {run['threads']}",
        f"--device {run['device']}",
    ]
    if run.get("profile", "cpu") != "cpu":
        parts.append(f"--profile {run['profile']}")
    if run.get("eps_rl", 0.02) != 0.02:
        parts.append(f"--eps-rl {run['eps_rl']}")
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
        "run": cfg["run"],
        "env_steps": int(float(last["env_steps"])) if last else None,
        "wall_clock_s": float(last["wall_s"]) if last else None,
        "final_eval": {
            "success_rate": float(last["success_rate"]),
            "mean_min_error_mm": float(last["mean_min_error_mm"]),
            "eps_rl_m": cfg["run"].get("eps_rl", 0.02),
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


def export_run(run_dir: Path, out: Path, model: bool = False) -> tuple[Path, Path]:
    """Write the run's policy (or its best ensemble member) to ``out`` and the record to ``out.json``.

    An existing ``out`` is replaced only if it is an earlier export (its ``out.json`` says so).

    Raises:
        DlotkError: Not a finished run; ``out`` (or ``out.json``) is a folder, inside a file,
            or a file that is not an export of ``dlotk train export``.
    """
    from dlotk.outputs import claim_file

    record = run_record(run_dir)
    ckpt = run_dir / "checkpoints" / ("model.pt" if model else "agent.pt")
    if not ckpt.is_file():
        raise DlotkError(f"{ckpt} does not exist; has the run finished an epoch?")
    side = out.with_name(out.name + ".json")
    claim_file(out, CREATED_BY, own=lambda p: _is_export(side))
    claim_file(side, CREATED_BY, own=_is_export)
    record["created_by"] = CREATED_BY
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
