"""The probabilistic Bi-LSTM ensemble dynamics model (paper, Section IV-B) and the model env.

* :class:`Ensemble` / :class:`EnsembleConfig`: B members, all computed in one batched pass.
* :func:`fit` / :class:`FitConfig` / :class:`FitReport`: one training round with bootstrap,
  holdout, per-member early stopping and elite selection.
* :class:`ModelEnv`: imagined, batched episodes with the simulator's rules.
"""

from __future__ import annotations

from dlotk.models.ensemble import Ensemble, EnsembleConfig, cpu_has_amx, gaussian_nll
from dlotk.models.fitting import FitConfig, FitReport, fit
from dlotk.models.model_env import ModelEnv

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
