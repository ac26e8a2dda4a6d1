"""``dlotk train model``: fit the dynamics ensemble on a dataset's transitions and report on it."""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

from dlotk.errors import DlotkError
from dlotk.models.config import FitDatasetConfig
from dlotk.models.ensemble import Ensemble
from dlotk.models.fitting import FitReport, fit
from dlotk.outputs import claim_folder

__all__ = ["CREATED_BY", "FitDatasetConfig", "fit_dataset", "load_fit_data", "member_rows"]

CREATED_BY = "dlotk train model"
"""What ``report.json`` records as its maker."""


def member_rows(report: FitReport) -> list[dict[str, Any]]:
    """One row per member: holdout NLL, MSE, best epoch, elite rank."""
    rank = {m: i for i, m in enumerate(report.elites)}
    return [
        {
            "member": m,
            "holdout_nll": report.holdout_nll[m],
            "holdout_mse": report.holdout_mse[m],
            "best_epoch": report.best_epoch[m],
            "elite": m in rank,
            "elite_rank": rank.get(m, -1),
        }
        for m in range(len(report.holdout_nll))
    ]


def load_fit_data(config: FitDatasetConfig) -> tuple[Any, Any, Any]:
    """The pooled ``(X, dr, X_next)`` of ``config.datasets``, and the output folder checked.

    Everything ``dlotk train model`` can refuse is refused here, before training: a dataset
    that is missing or unreadable, too few transitions, an output that is a file or a folder
    of anything but an earlier model (see :func:`dlotk.outputs.claim_folder`).
    """
    import numpy as np

    from dlotk.logs.dataset import Dataset  # pyarrow: loaded only to read the datasets

    claim_folder(config.out, CREATED_BY, own="reuse")  # an earlier model is replaced
    parts = [Dataset.find(d).transitions(config.skip_bad, offer_skip=True) for d in config.datasets]
    X = np.concatenate([np.asarray(t.X) for t in parts])
    dr = np.concatenate([np.asarray(t.dr) for t in parts])
    X_next = np.concatenate([np.asarray(t.X_next) for t in parts])
    if len(X) < 10:
        raise DlotkError(f"the datasets hold {len(X)} transitions; the ensemble needs at least 10")
    return X, dr, X_next


def fit_dataset(
    config: FitDatasetConfig, epoch_callback: Any = None, data: tuple[Any, Any, Any] | None = None
) -> tuple[Ensemble, FitReport]:
    """Train an ensemble on the pooled transitions and write the model and its report.

    Args:
        config: Datasets, output folder and settings.
        epoch_callback: Passed to :func:`dlotk.models.fitting.fit` (progress display).
        data: What :func:`load_fit_data` returned (default: loaded and checked here).

    Returns:
        The trained model and the round's report.
    """
    X, dr, X_next = data if data is not None else load_fit_data(config)
    model = Ensemble(config.ensemble)
    report = fit(model, (X, dr, X_next), config.train, epoch_callback=epoch_callback)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / "model.pt.tmp")
    os.replace(out / "model.pt.tmp", out / "model.pt")
    blob = {
        "created_by": CREATED_BY,  # the mark dlotk.outputs knows the folder by
        "datasets": [str(d) for d in config.datasets],
        "n_transitions": len(X),
        "ensemble": config.ensemble.to_dict(),
        "train": asdict(config.train),
        "report": asdict(report),
        "members": member_rows(report),
    }
    (out / "report.json").write_text(json.dumps(blob, indent=2) + "\n")
    rows = member_rows(report)
    cols = ["member", "holdout_nll", "holdout_mse", "best_epoch", "elite_rank"]
    md = ["| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    md += [
        f"| {r['member']} | {r['holdout_nll']:.4f} | {r['holdout_mse']:.4f} | {r['best_epoch']} | "
        f"{r['elite_rank'] if r['elite'] else '-'} |"
        for r in rows
    ]
    (out / "members.md").write_text("\n".join(md) + "\n")
    csv_lines = [",".join(cols)] + [",".join(str(r[c]) for c in cols) for r in rows]
    (out / "members.csv").write_text("\n".join(csv_lines) + "\n")
    return model, report
