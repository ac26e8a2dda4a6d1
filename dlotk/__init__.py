"""dlotk: shape control of deformable linear objects by two robot arms."""

from __future__ import annotations

__version__ = "0.1.0"
