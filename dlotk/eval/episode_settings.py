"""Settings of a controller's episodes that ``dlotk eval`` and ``dlotk run`` share, declared once.

Each function returns a fresh dataclass field (:func:`dlotk.settings.setting`) for a config
to declare, so both commands take the same flag with the same help, default and range.
"""

from __future__ import annotations

from typing import Any

from dlotk.constants import EPS_HANDOVER
from dlotk.settings import setting


def max_steps_setting() -> Any:
    """``--max-steps``: decisions (0.2 s each) per case before it ends at the step limit."""
    return setting(250, "--max-steps", "Step limit per case (decisions, 0.2 s each).", lo=1, hi=100_000)


def eps_setting() -> Any:
    """``--eps``: the two-stage controller's switching threshold (m)."""
    return setting(EPS_HANDOVER, "--eps", "Two-stage switching threshold (m).", lo=1e-4, hi=0.999)


def stall_steps_setting() -> Any:
    """``--stall-steps``: the two-stage stall handover (0: off, the paper's rule alone)."""
    return setting(
        20,
        "--stall-steps",
        "Two-stage: the servo takes over after N steps without progress (0: the paper's rule alone).",
        lo=0,
        hi=100_000,
    )


def plots_setting() -> Any:
    """``--plots/--no-plots``: the per-case error-curve PNGs."""
    return setting(True, "--plots", "Per-case error-curve PNGs.", off="--no-plots")


def replay_setting() -> Any:
    """``--replay/--no-replay``: the rerun recording ``OUT/replay.rrd``."""
    return setting(True, "--replay", "The rerun recording OUT/replay.rrd.", off="--no-replay")


def workers_setting() -> Any:
    """``--workers``/``-w``: the processes an evaluation's cases run in."""
    return setting(2, "--workers", "Processes the cases run in.", short="-w", lo=1, hi=256)


def live_setting() -> Any:
    """``--live``: stream the run to a rerun viewer as it goes (:mod:`dlotk.viz.live`)."""
    return setting(
        False,
        "--live",
        "Stream every step to a rerun viewer while the run goes (spawned, bound to 127.0.0.1), besides the MCAP files.",
    )


def live_url_setting() -> Any:
    """``--live-url``: the viewer to stream to instead of spawning one (implies ``--live``)."""
    return setting(
        None,
        "--live-url",
        "Stream to the rerun viewer already open at this URL, e.g. rerun+http://127.0.0.1:9876/proxy (implies --live; loopback only).",
    )


def live_any_host_setting() -> Any:
    """``--live-any-host``: take a ``--live-url`` whose host is not this machine."""
    return setting(
        False,
        "--live-any-host",
        "Let --live-url name another machine (the stream, camera images included, is not encrypted).",
    )
