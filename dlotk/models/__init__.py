"""The probabilistic Bi-LSTM ensemble dynamics model (paper, Section IV-B) and the model env.

* :class:`Ensemble` / :class:`EnsembleConfig`: B members, all computed in one batched pass.
* :func:`fit` / :class:`FitConfig` / :class:`FitReport`: one training round with bootstrap,
  holdout, per-member early stopping and elite selection.
* :class:`ModelEnv`: imagined, batched episodes with the simulator's rules.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from dlotk.models.config import EnsembleConfig, FitConfig

if TYPE_CHECKING:
    from dlotk.models.ensemble import Ensemble, cpu_has_amx, gaussian_nll
    from dlotk.models.fitting import FitReport, fit
    from dlotk.models.model_env import ModelEnv

_LAZY = {
    "Ensemble": "dlotk.models.ensemble",
    "cpu_has_amx": "dlotk.models.ensemble",
    "gaussian_nll": "dlotk.models.ensemble",
    "FitReport": "dlotk.models.fitting",
    "fit": "dlotk.models.fitting",
    "ModelEnv": "dlotk.models.model_env",
}
"""Names loaded on first use (PEP 562): they pull torch, which the configs and the CLI do not need."""


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'dlotk.models' has no attribute {name!r}")


__all__ = [
    "Ensemble",
    "EnsembleConfig",
    "FitConfig",
    "FitReport",
    "ModelEnv",
    "cpu_has_amx",
    "fit",
    "gaussian_nll",
]
