"""Names and sizes shared by the simulator, the logs and the viewers.

Every MuJoCo body, site and sensor name used outside the model builder lives here, so a
rename is one edit and a typo is an ``AttributeError`` rather than a silent ``-1`` id.
"""

from __future__ import annotations

N_KEYPOINTS = 13
"""Keypoints along the DLO, both grasp points included (paper, Section V-A)."""

N_GRIPPERS = 2
POSE_DIM = 3
"""Each gripper pose is ``(x, y, yaw)`` in the table plane."""

ACTION_DIM = N_GRIPPERS * POSE_DIM
OBS_DIM = 2 * N_KEYPOINTS * 2 + ACTION_DIM
"""Observation = current shape X (26) + gripper poses r (6) + target shape X^d (26)."""

GRIPPER_BODIES = ("gripper_left", "gripper_right")
LINK_BODY = "link_{}"
KEYPOINT_SITE = "kp_{}"
KEYPOINT_SENSOR = "kp_pos_{}"
MARKER_GEOM = "marker_{}"
"""The coloured, visual-only disc on top of keypoint ``i``, which the overhead camera tracks."""
CABLE_END_SITE = "cable_end"
GRASP_SITES = ("grasp_left", "grasp_right")

ENV_ID = "dlotk/DLOShape-v0"

# The paper's thresholds (metres), each written once: every default, help text and record
# that means one of them refers to the name, so the copies cannot drift apart.
EPS_RL = 0.02
"""The RL task's success threshold eps_RL (Section IV-A), also the self-curriculum band's lower end."""
EPS_HANDOVER = 0.03
"""The two-stage controller's switching threshold eps (Section IV-C), also the band's upper end."""
EPS_SUCCESS = 0.01
"""Table I's success: the shape error below 10 mm within the episode."""
GAMMA = 0.99
"""The discount: SAC's, and the unsafe-end cost's (what the critic values staying at)."""
PAPER_CANDIDATES = 5000
"""The self-curriculum's M, candidate goals per epoch (Section IV-C; K = 5 beside it)."""

CONTROLLERS = ("two-stage", "rl", "servo", "mpc")
"""The controllers ``dlotk eval`` and ``dlotk run`` build: the two-stage controller (SAC, then the
servo), SAC alone, the Jacobian servo alone, the ensemble's MPC."""
