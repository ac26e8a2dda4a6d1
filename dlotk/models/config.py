"""The dynamics model's configs, light to import (no torch): the command line is built from them.

:class:`EnsembleConfig` (the ensemble's shape and numerics), :class:`FitConfig` (one training
round) and :class:`FitDatasetConfig` (what ``dlotk train model`` does) live here rather than
beside the code that uses them so that ``dlotk --help`` and the CLI's option tables do not load
torch; :mod:`dlotk.models.ensemble`, :mod:`dlotk.models.fitting` and
:mod:`dlotk.models.fit_dataset` re-export them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from dlotk.errors import DlotkError
from dlotk.logs import SKIP_BAD_HELP
from dlotk.settings import check_settings, setting

Precision = Literal["auto", "fp32", "bf16"]


@dataclass(frozen=True)
class EnsembleConfig:
    """Shape and numerics of the ensemble; saved with every checkpoint.

    Attributes:
        n_members: Ensemble size B (paper: 7).
        n_elites: Elite count B' (paper: 5), chosen after each training round.
        hidden: LSTM hidden units per direction (paper: 256).
        precision: ``"auto"`` (bf16 where the hardware has bf16 matmul units: CPUs with AMX
            or AVX512-BF16, CUDA; :func:`resolve_precision`), ``"fp32"`` or ``"bf16"``. Only the per-step matmul uses it (recurrence,
            input projection and bias stacked into one; in bf16 the input part is split into
            high and low halves, see :mod:`dlotk.models.lstm`); gate math, cell state and head
            are always fp32. At hidden 256, bf16 predictions are within about 2e-4 of fp32
            (normalised units, 7 members, 1024 random states).
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ...
        compile: Fuse the elementwise LSTM cell with ``torch.compile`` (``"auto"``: when a
            compiler for the device is present). Costs a few seconds once per process
            (cached on disk afterwards), and about 3x less time per step on a CPU.
        min_logvar_init: Initial lower log-variance bound (normalised units).
        max_logvar_init: Initial upper log-variance bound (normalised units).
        logvar_bound_weight: Weight of the penalty ``sum(max) - sum(min)`` on the bounds.
        predict_chunk: Samples per chunk in :meth:`Ensemble.predict`, which bounds the memory
            of the input projections of all 13 steps. 1024: for the curriculum's 25,000-sample
            batches, chunk sizes 512-4096 ran within this machine's noise of each other.
        seed: Seed of the weight initialisation.
    """

    n_members: int = 7
    n_elites: int = 5
    hidden: int = 256
    precision: Precision = "auto"
    device: str = "auto"
    compile: bool | Literal["auto"] = "auto"
    min_logvar_init: float = -10.0
    max_logvar_init: float = 0.5
    logvar_bound_weight: float = 0.01
    predict_chunk: int = 1024
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.n_members <= 1024:
            raise ValueError(f"n_members={self.n_members} must be in [1, 1024]")
        if not 1 <= self.n_elites <= self.n_members:
            raise ValueError(f"n_elites={self.n_elites} must be in [1, n_members={self.n_members}]")
        if not 1 <= self.hidden <= 8192:
            raise ValueError(f"hidden={self.hidden} must be in [1, 8192]")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision={self.precision!r} is not one of 'auto', 'fp32', 'bf16'")
        if self.compile not in ("auto", True, False):
            raise ValueError(f"compile={self.compile!r} is not one of 'auto', True, False")
        if not (math.isfinite(self.min_logvar_init) and math.isfinite(self.max_logvar_init)):
            raise ValueError("log-variance bounds must be finite")
        if self.min_logvar_init >= self.max_logvar_init:
            raise ValueError(
                f"min_logvar_init={self.min_logvar_init} must be below max_logvar_init={self.max_logvar_init}"
            )
        if not (math.isfinite(self.logvar_bound_weight) and self.logvar_bound_weight >= 0):
            raise ValueError(f"logvar_bound_weight={self.logvar_bound_weight} must be finite and >= 0")
        if self.predict_chunk < 1:
            raise ValueError(f"predict_chunk={self.predict_chunk} must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for checkpoints and logs)."""
        return asdict(self)


@dataclass(frozen=True)
class FitConfig:
    """One training round of the ensemble.

    Attributes:
        lr: Adam learning rate.
        batch_size: Samples per member per step.
        max_epochs: Upper bound on epochs (passes over each member's bootstrap sample).
        patience: Epochs without holdout improvement after which a member is done.
        holdout_fraction: Fraction of transitions held out for early stopping and elites.
        holdout_metric: ``"nll"`` (default) or ``"mse"``: the score for early stopping and elites.
        time_limit_s: Cap on the round's training time in seconds (``None``: no cap). The
            clock starts after the first training batch: the first calls of a process compile
            the cell kernels (on one busy CPU core: 23 s with Inductor's disk cache warm,
            99 s cold), which a 30 s cap would otherwise spend whole, leaving the first model
            of a run one epoch (seen in training). That setup is reported on its own
            (:attr:`FitReport.setup_time_s`); the rest of the round, the final holdout
            scoring included, stays within the cap: a batch that would not fit is not begun.
        seed: Seed of the split, bootstraps and shuffles.
        weight_decay: Decoupled weight decay (AdamW) on the network weights; the log-variance
            bounds are not decayed (their own penalty keeps them tight).
        eval_batch_size: Samples per forward pass when scoring the holdout.
        min_improvement: Relative improvement of the holdout score that counts as better
            (0: any decrease).
    """

    lr: float = 1e-3
    batch_size: int = 256
    max_epochs: int = 200
    patience: int = 5
    holdout_fraction: float = 0.2
    holdout_metric: Literal["nll", "mse"] = "nll"
    time_limit_s: float | None = None
    seed: int = 0
    weight_decay: float = 1e-5
    eval_batch_size: int = 4096
    min_improvement: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lr) and 0 < self.lr < 1):
            raise ValueError(f"lr={self.lr} must be in (0, 1)")
        if self.batch_size < 1:
            raise ValueError(f"batch_size={self.batch_size} must be >= 1")
        if self.max_epochs < 1:
            raise ValueError(f"max_epochs={self.max_epochs} must be >= 1")
        if self.patience < 1:
            raise ValueError(f"patience={self.patience} must be >= 1")
        if not 0 < self.holdout_fraction < 1:
            raise ValueError(f"holdout_fraction={self.holdout_fraction} must be in (0, 1)")
        if self.holdout_metric not in ("nll", "mse"):
            raise ValueError(f"holdout_metric={self.holdout_metric!r} is not one of 'nll', 'mse'")
        if self.time_limit_s is not None and not (math.isfinite(self.time_limit_s) and self.time_limit_s > 0):
            raise ValueError(f"time_limit_s={self.time_limit_s} must be positive (or None for no cap)")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay={self.weight_decay} must be >= 0")
        if self.eval_batch_size < 1:
            raise ValueError(f"eval_batch_size={self.eval_batch_size} must be >= 1")
        if not 0 <= self.min_improvement < 1:
            raise ValueError(f"min_improvement={self.min_improvement} must be in [0, 1)")


@dataclass(frozen=True)
class FitDatasetConfig:
    """What ``dlotk train model`` does; validated on creation.

    The settings are flat, one per option of the command (declared with
    :func:`~dlotk.settings.setting`, so the command line is built from them); their defaults
    are the defaults of the configs they fill, :attr:`ensemble` and :attr:`train`, which
    also check them.

    Attributes:
        datasets: One or more dataset folders whose transitions are pooled.
        out: Folder for ``model.pt`` (``Ensemble.load``), ``report.json`` and ``members.md/.csv``.
        members: Ensemble size B (:attr:`EnsembleConfig.n_members`).
        elites: Elites B' (:attr:`EnsembleConfig.n_elites`).
        hidden: LSTM hidden units per direction.
        max_epochs: Cap on passes over the data (:attr:`FitConfig.max_epochs`).
        patience: Epochs without holdout improvement before a member stops.
        time_limit_s: Cap on training time (s), after the first batch; ``None``: no cap.
        holdout_fraction: Fraction of transitions held out.
        seed: Seed of the weights, the split and the bootstraps.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.
        precision: ``auto`` (bf16 where the hardware has it), ``fp32`` or ``bf16``.
        skip_bad: Leave unreadable episode files out (a warning each) instead of failing.
    """

    datasets: tuple[Path, ...]
    out: Path
    members: int = setting(EnsembleConfig.n_members, "--members", "Ensemble size B.")
    elites: int = setting(EnsembleConfig.n_elites, "--elites", "Elites B' (best holdout NLL).")
    hidden: int = setting(EnsembleConfig.hidden, "--hidden", "LSTM hidden units per direction.")
    max_epochs: int = setting(FitConfig.max_epochs, "--max-epochs", "Cap on passes over the data.")
    patience: int = setting(
        FitConfig.patience, "--patience", "Epochs without holdout improvement before a member stops."
    )
    time_limit_s: float | None = setting(
        FitConfig.time_limit_s,
        "--time-limit",
        "Cap on training time (s), after the first batch (kernel compilation).",
    )
    holdout_fraction: float = setting(FitConfig.holdout_fraction, "--holdout", "Holdout fraction.")
    seed: int = setting(0, "--seed", "Seed of weights, split and bootstraps.")
    device: str = setting(EnsembleConfig.device, "--device", "auto | cpu | cuda.")
    precision: Precision = setting(
        EnsembleConfig.precision,
        "--precision",
        "auto (bf16 on AMX/CUDA) | fp32 | bf16.",
        choices=("auto", "fp32", "bf16"),
    )
    skip_bad: bool = setting(False, "--skip-bad", SKIP_BAD_HELP)

    def __post_init__(self) -> None:
        # The settings first (the ensemble and the round build from them and check them): a
        # bad option is named before anything on disk is looked at.
        check_settings(self)
        self.ensemble, self.train  # noqa: B018
        if not self.datasets:
            raise ValueError("give at least one dataset folder")
        for d in self.datasets:
            p = Path(d)
            if p.is_file():
                raise DlotkError(
                    f"{d} is a file, not a dataset folder; give the folder holding dataset.json "
                    f"(for an episode file, the folder above its episodes/ folder: {p.parent.parent})"
                    if p.parent.name == "episodes"
                    else f"{d} is a file, not a dataset folder; give the folder holding dataset.json"
                )
            if not p.exists():
                raise DlotkError(f"dataset {d} does not exist; collect one with `dlotk collect --out {d}`")

    @property
    def ensemble(self) -> EnsembleConfig:
        """The ensemble these settings describe."""
        return EnsembleConfig(
            n_members=self.members,
            n_elites=self.elites,
            hidden=self.hidden,
            device=self.device,
            seed=self.seed,
            precision=self.precision,
        )

    @property
    def train(self) -> FitConfig:
        """The training round these settings describe."""
        return FitConfig(
            max_epochs=self.max_epochs,
            patience=self.patience,
            time_limit_s=self.time_limit_s,
            holdout_fraction=self.holdout_fraction,
            seed=self.seed,
        )
