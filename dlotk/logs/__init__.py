"""MCAP episode logs, datasets, and the Arrow cache that training loads from."""

SKIP_BAD_HELP = "Leave unreadable episode files out (each named in a warning) instead of stopping."
"""Help of the ``--skip-bad`` option of the commands that read whole datasets (light to import)."""

VISUALS_HELP = (
    "Also log the Foxglove topics (cable, target, grippers), so rerun and Foxglove draw an "
    "episode file by itself; --no-visuals keeps the training record only (2.3x smaller)."
)
"""Help of the ``--visuals/--no-visuals`` option of every command that logs episodes."""
