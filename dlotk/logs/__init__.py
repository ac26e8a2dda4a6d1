"""MCAP episode logs, datasets, and the Arrow cache that training loads from."""

SKIP_BAD_HELP = "Leave unreadable episode files out (each named in a warning) instead of stopping."
"""Help of the ``--skip-bad`` option of the commands that read whole datasets (light to import)."""
