"""Loading the bank of diverse reachable shapes that the "diverse" initial condition samples."""

from __future__ import annotations

import os
from pathlib import Path

from dlotk.errors import DlotkError
from dlotk.sim.config import EnvConfig
from dlotk.sim.env import EpisodeRules, ShapeBank

SHIPPED_BANK = "diverse_shapes"


def datasets_dir() -> Path:
    """Folder of the shipped datasets: ``$DLOTK_DATASETS`` or ``datasets/`` of the checkout."""
    env = os.environ.get("DLOTK_DATASETS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "datasets"


def load_shape_bank(path: str | Path | None = None, config: EnvConfig | None = None) -> ShapeBank:
    """Every safe state reached in a dataset, as a :class:`ShapeBank`.

    Args:
        path: Dataset folder; ``None`` means the shipped ``datasets/diverse_shapes``.
        config: Rules used to drop unsafe states (default config when ``None``).

    Raises:
        DlotkError: When the dataset is missing or holds no safe state.
    """
    from dlotk.logs.dataset import Dataset

    root = Path(path) if path is not None else datasets_dir() / SHIPPED_BANK
    if not root.exists():
        raise DlotkError(
            f"shape bank {root} does not exist; regenerate it with the command in datasets/README.md "
            "or pass --init straight"
        )
    tr = Dataset.open(root).transitions()
    rules = EpisodeRules(config or EnvConfig())
    safe = rules.safety_codes(tr.r_next, tr.X_next) == 0
    return ShapeBank(tr.X_next[safe], tr.r_next[safe], source=str(root))
