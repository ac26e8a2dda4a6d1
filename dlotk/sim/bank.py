"""The bank of diverse reachable shapes that the "diverse" initial condition samples."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dlotk.errors import DlotkError
from dlotk.sim.config import EnvConfig
from dlotk.sim.rules import EpisodeRules

SHIPPED_BANK = "diverse_shapes"


class ShapeBank:
    """Diverse reachable DLO states ``(X, r)`` used as initial conditions."""

    def __init__(self, X: np.ndarray, r: np.ndarray, source: str) -> None:
        if len(X) == 0:
            raise DlotkError(f"shape bank {source} holds no states; collect some with `dlotk collect`")
        self.X = X
        self.r = r
        self.source = source

    def __len__(self) -> int:
        return len(self.X)

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int]:
        """A random state ``(X, r, index)``."""
        i = int(rng.integers(len(self.X)))
        return self.X[i], self.r[i], i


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
    from dlotk.logs.dataset import Dataset  # pyarrow, MCAP: loaded only when a bank is read

    root = Path(path) if path is not None else datasets_dir() / SHIPPED_BANK
    if not root.exists():
        raise DlotkError(
            f"shape bank {root} does not exist; regenerate it with the command in datasets/README.md "
            "or set init=straight"
        )
    tr = Dataset.open(root).transitions()
    rules = EpisodeRules(config or EnvConfig())
    safe = rules.safety_codes(tr.r_next, tr.X_next) == 0
    return ShapeBank(tr.X_next[safe], tr.r_next[safe], source=str(root))
