"""The safety layer between a controller and the grippers: workspace boxes and the stretch limit.

:func:`safe_increment` changes a requested increment so that the next pose keeps a one-step
margin inside each gripper's workspace box and the DLO is not pulled further once the grippers
are near the stretch limit (or the DLO is already taut). The same rules the env uses to end an
episode (:class:`~dlotk.sim.rules.EpisodeRules`) are enforced before the step instead of judged
after it. Exploration uses it with ``mode="reflect"`` (a component that would leave a box is
turned around, so the random walk bounces off the walls); controllers with ``mode="clip"``
(the component is cut at the margin). Either way the result is within the per-step bounds.

Near the limit a controller's command also loses any yaw increment that turns a gripper
further away from the line between the grippers (``mode="clip"`` only). A bent end needs
more length than a straight one, so rotating the ends of a nearly taut DLO pulls it taut
even while the grippers close in: on the development suites every overstretch the layer let
through was two grippers turning together at 0.04-0.05 rad a step with the DLO at 0.94-0.99
of its length. Exploration (``"reflect"``) keeps the rule it was collected with, so the
shipped datasets and suites regenerate unchanged.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from dlotk.sim.config import EnvConfig

ShieldMode = Literal["clip", "reflect"]


def safe_increment(
    config: EnvConfig,
    r: np.ndarray,
    dr: np.ndarray,
    X: np.ndarray | None = None,
    mode: ShieldMode = "clip",
    max_span: float = 0.95,
) -> np.ndarray:
    """The increment ``(2, 3)`` actually safe to send from poses ``r`` (see the module docstring).

    Args:
        config: The env (boxes, bounds, stretch limit, clamp gap).
        r: Current gripper poses ``(2, 3)``.
        dr: Requested increment ``(2, 3)`` or ``(6,)``.
        X: Current keypoints ``(13, 2)``; when given, a DLO whose right end already lags its
            clamp (taut) counts as at the stretch limit.
        mode: ``"clip"`` or ``"reflect"``.
        max_span: Largest gripper distance moved to, as a fraction of the DLO length. Ends bent
            by the gripper yaws cannot bridge the full length, and one 10 mm step from 0.97 L
            can already pull a bent DLO taut, hence the margin.
    """
    bound = config.step_bounds()
    r = np.asarray(r, dtype=np.float64).reshape(2, 3)
    dr = np.clip(np.asarray(dr, dtype=np.float64).reshape(2, 3), -bound, bound)
    for m, box in enumerate(config.boxes):
        for k, (lo, hi) in enumerate((box.x, box.y, box.yaw)):
            margin = bound[m, k]
            nxt = r[m, k] + dr[m, k]
            if nxt < lo + margin or nxt > hi - margin:
                if mode == "reflect":
                    dr[m, k] = abs(dr[m, k]) if nxt < lo + margin else -abs(dr[m, k])
                else:
                    dr[m, k] = np.clip(nxt, lo + margin, hi - margin) - r[m, k]
    length = config.material.length
    limit = config.stretch_limit * length
    sep = r[1, :2] - r[0, :2]
    taut = X is not None and bool(np.linalg.norm(np.asarray(X)[-1] - r[1, :2]) > 0.25 * config.max_clamp_gap)
    if taut or np.linalg.norm(sep + dr[1, :2] - dr[0, :2]) > min(0.99 * limit, max_span * length):
        # Remove the separating part of the relative motion and push slightly inward.
        u = sep / max(float(np.linalg.norm(sep)), 1e-9)
        rel = dr[1, :2] - dr[0, :2]
        excess = max(float(rel @ u), 0.0) + 0.25 * config.max_step_pos
        dr[0, :2] += 0.5 * excess * u
        dr[1, :2] -= 0.5 * excess * u
        if mode == "clip":
            # Yaw 0 at both grippers holds the DLO along +x, so each gripper's misalignment is its
            # yaw minus the heading of the separation; only turns that reduce it pass.
            heading = float(np.arctan2(sep[1], sep[0]))
            for m in range(2):
                off = float(np.angle(np.exp(1j * (r[m, 2] - heading))))
                if dr[m, 2] * off > 0:
                    dr[m, 2] = 0.0
    return np.clip(dr, -bound, bound)
