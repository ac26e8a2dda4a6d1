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

from dlotk.constants import EPS_RL
from dlotk.errors import DlotkError
from dlotk.provenance import describe_machine

CREATED_BY = "dlotk train export"
"""What an export's ``FILE.json`` records as its maker (an existing export is replaced)."""


def _is_export(side: Path) -> bool:
    try:
        return json.loads(side.read_text()).get("created_by") == CREATED_BY
    except (OSError, ValueError, AttributeError):
        return False


FLAGS: dict[str, str] = {
    "epoch_steps": "--epoch-steps",
    "random_steps": "--random-steps",
    "init_dataset": "--init-dataset",
    "updates_per_step": "--updates-per-step",
    "rollout_batch": "--rollout-batch",
    "rollout_length": "--rollout-length",
    "rollout_every": "--rollout-every",
    "model_time_limit_s": "--model-time-limit",
    "model_max_epochs": "--model-max-epochs",
    "curriculum_candidates": "--curriculum-candidates",
    "curriculum_budget_s": "--curriculum-budget",
    "curriculum_rollouts": "--curriculum-rollouts",
    "curriculum_horizon": "--curriculum-horizon",
    "curriculum_upper": "--curriculum-upper",
    "eval_every": "--eval-every",
    "max_episode_steps": "--max-episode-steps",
    "eps_rl": "--eps-rl",
    "unsafe_cost": "--unsafe-cost",
    "unsafe_scale": "--unsafe-scale",
    "checkpoint_every_s": "--checkpoint-every",
}
"""The ``dlotk train`` flag of each run setting that one sets (the always-written ones and the
switches aside); :func:`reproduce_command` writes those that differ from the profile's."""

ALWAYS = ("init", "epochs", "seed", "threads", "device")
"""Settings written in every command, whatever the profile says."""

NOT_LEARNED = ("run_dir", "profile", "algo", "goal_generator", "backend", "address", "task_candidates")
"""Settings that are not flags of their own here, or that change where the work runs, not what is learned."""


def _profile_defaults(run: dict[str, Any]) -> dict[str, Any]:
    from dlotk.rl.trainer import TrainRunConfig

    return TrainRunConfig.from_profile(run["algo"], run.get("profile", "cpu"), Path("run")).to_dict()


def unreproducible_settings(run: dict[str, Any]) -> list[str]:
    """Settings of ``run`` that differ from its profile and that no ``dlotk train`` flag sets (Python API only)."""
    base = _profile_defaults(run)
    settable = {*FLAGS, *ALWAYS, *NOT_LEARNED, "train_shield", "visuals"}
    differs = [k for k in run if k in base and run[k] != base[k]]
    # A flag cannot say "none" (e.g. no model time limit in a cpu-profile run).
    return sorted(k for k in differs if k not in settable or (k in FLAGS and run[k] is None))


def reproduce_command(run: dict[str, Any]) -> str:
    """The ``dlotk train`` command line that trains a run with this ``run`` config.

    Every setting that differs from the run's profile gets its flag (:data:`FLAGS`), so the
    command trains the same run; :func:`unreproducible_settings` lists any that no flag sets.
    """
    base = _profile_defaults(run)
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
    for key, flag in FLAGS.items():
        if key in run and run[key] is not None and run[key] != base.get(key):
            parts.append(f"{flag} {run[key]}")
    if run.get("train_shield", False) != base.get("train_shield"):
        parts.append("--train-shield" if run["train_shield"] else "--no-train-shield")
    if run.get("visuals", True) != base.get("visuals"):
        parts.append("--visuals" if run["visuals"] else "--no-visuals")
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
