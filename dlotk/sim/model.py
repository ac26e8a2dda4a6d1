"""MuJoCo model of the paper's deformable linear object held by two planar grippers.

The DLO is a planar articulated chain: ``n_links`` capsules joined by z-axis hinges whose
stiffness and damping come from beam theory. MuJoCo 4 removed ``<composite>`` and the
cable plugin; of the two replacements, the hinge chain was chosen over a 1D ``flexcomp``
because it is about 12x faster (nv = n_links - 1 instead of 3 per vertex), it accepts mocap
grippers (flex elasticity refuses mocap attachments), and its bending stiffness maps
exactly onto the cable plugin's: a joint between two segments of length ``l`` acts like
``l`` of beam with flexural rigidity ``EI``, i.e. a rotational spring ``k = EI / l``.

The left gripper is a mocap body and the chain hangs off it with no joint (a rigid clamp).
The right gripper is a second mocap body welded to the last link. Both move only in the
table plane, so gravity (normal to the plane) is switched off: it would act only on the
weld's out-of-plane rows, which the planar hinges can never violate.

A real cable is never perfectly straight, and that is what makes it buckle sideways when its
ends are pushed together. The perfectly straight chain cannot: pushed along its axis it has no
sideways force to grow from, so the right clamp's weld gave instead (10 mm of clamp gap for a
10 mm push, which the safety rules rightly call an overstretch). The chain's stress-free shape
therefore has a small bow, ``MaterialParams.imperfection`` = 10 um high by default, the shape of
the first buckling mode of a beam clamped at both ends (so both ends keep their pose and the
cantilever statics are those of beam theory). Held straight, the DLO deviates from the line by
4 um, 50x below the twin tracker's 0.2 mm RMS; pushed 10 mm together it buckles by 43 mm in one
control period with no clamp gap. A bow 10x smaller still buckles as fast; 10 um leaves margin.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Literal

import mujoco
import numpy as np

from dlotk.constants import (
    CABLE_END_SITE,
    GRASP_SITES,
    GRIPPER_BODIES,
    KEYPOINT_SENSOR,
    KEYPOINT_SITE,
    LINK_BODY,
    MARKER_GEOM,
    N_KEYPOINTS,
)

JOINT_ARMATURE = 1e-4
"""Rotor-like inertia (kg m^2) added to each hinge. The capsules weigh about 1 g, and MuJoCo's
soft weld is as stiff as the inertia it acts on, so without it the right clamp lagged the
gripper by 2-5 mm; with it the gap stays below 0.05 mm. Its time scale I/c = 0.5 ms is far
below the 0.2 s control period, so the quasi-static shapes do not change (the beam-theory
test checks statics, which inertia cannot affect)."""

WELD_SOLREF = "0.004 1"
WELD_SOLIMP = "0.99 0.999 0.001"

MARKER_RADIUS = 0.006
"""Radius (m) of the coloured disc on top of the DLO at each keypoint, as the rig's tracked
markers. It is wider than the default cable (5 mm radius), so the overhead camera sees a round
blob of about 7 px across; the discs are visual only (no mass, no contacts)."""
MARKER_THICKNESS = 0.001
MARKER_RGBA = "1 0 0 1"
"""Saturated red: nothing else in the scene is red (cable blue, grippers grey, table white; the
orange keypoint sites lie inside the cable), so the tracker's colour threshold finds only the
markers."""
GRIPPER_CLEARANCE = 0.004
"""Gap (m) between a gripper's visual box and the rim of the end marker it holds: the boxes sit
outboard of the grasp points so that the overhead camera sees both end markers."""


MATERIAL_FIELDS_ADDED = {"imperfection": 0.0}
"""Material fields added after the first logs, with the value a log that lacks one was made with."""


def material_as_logged(material: dict[str, Any]) -> dict[str, Any]:
    """A logged material dict with every field present: an absent one at what it meant then."""
    return {**MATERIAL_FIELDS_ADDED, **material}


@dataclass(frozen=True)
class MaterialParams:
    """Physical parameters of the DLO.

    Defaults are the paper's DLO (Section V-A). The stiffness ``young`` is read as the
    Young's modulus (Pa) of MuJoCo's former cable plugin, so ``EI = E * pi * r^4 / 4``.

    Attributes:
        length: Total length (m).
        diameter: Capsule diameter (m).
        n_links: Number of capsules.
        young: Young's modulus (Pa) giving the bending stiffness.
        damping: Joint damping (N m s / rad) of each hinge.
        density: Material density (kg/m^3); only sets the (small) inertia.
        stiffness_scale: Multiplies the bending stiffness, e.g. 10 for the 10x test.
        imperfection: Height (m) of the bow in the DLO's stress-free shape (see the module
            docstring); 0 gives the perfectly straight chain of earlier dlotk versions, which
            cannot buckle under pure end compression. Logs written before this field existed
            lack it in their material, which means 0.
    """

    length: float = 0.5
    diameter: float = 0.01
    n_links: int = 40
    young: float = 5e6
    damping: float = 0.2
    density: float = 1100.0
    stiffness_scale: float = 1.0
    imperfection: float = 1e-5

    def __post_init__(self) -> None:
        checks = {
            "length": (self.length, 0.05, 5.0),
            "diameter": (self.diameter, 1e-4, 0.1),
            "n_links": (self.n_links, 4, 400),
            "young": (self.young, 1e2, 1e12),
            "damping": (self.damping, 0.0, 1e3),
            "density": (self.density, 1.0, 1e5),
            "stiffness_scale": (self.stiffness_scale, 1e-3, 1e3),
            "imperfection": (self.imperfection, 0.0, 0.01),
        }
        for name, (value, lo, hi) in checks.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"material {name}={value!r} is out of range [{lo:g}, {hi:g}]")
        if self.diameter >= self.length / self.n_links * 4:
            raise ValueError("material diameter is too large for the segment length; use more, longer links")

    @property
    def segment(self) -> float:
        """Length of one capsule (m)."""
        return self.length / self.n_links

    @property
    def flexural_rigidity(self) -> float:
        """EI (N m^2) including ``stiffness_scale``."""
        r = self.diameter / 2
        return self.young * math.pi * r**4 / 4 * self.stiffness_scale

    @property
    def joint_stiffness(self) -> float:
        """Rotational spring of one hinge, EI / l (N m / rad)."""
        return self.flexural_rigidity / self.segment

    def rest_angles(self) -> np.ndarray:
        """Stress-free angle of each hinge (rad), ``(n_links - 1,)``.

        The stress-free shape is the first buckling mode of a beam clamped at both ends, as
        the chain discretises it: link ``j`` at heading ``c sin(2 pi j / (n_links - 1))``, so
        the first and last links (the clamped ones) lie along the chord, the headings cancel
        in pairs (the far end lies on the chord, exactly), and ``c`` makes the largest height
        above the chord ``imperfection``.
        """
        n = self.n_links
        mode = np.sin(2 * np.pi * np.arange(n) / (n - 1))
        height = np.abs(np.cumsum(self.segment * mode)).max()
        heading = self.imperfection / height * mode
        return np.diff(heading)

    def to_dict(self) -> dict[str, float | int]:
        """Plain dict for logging."""
        return asdict(self)


def keypoint_arclengths(length: float, n: int = N_KEYPOINTS) -> np.ndarray:
    """Arc length of each keypoint, uniformly spaced with both ends included."""
    return np.linspace(0.0, length, n)


def marker_height(material: MaterialParams) -> float:
    """Height (m) above the table of the markers' top faces, the plane the camera measures."""
    return material.diameter / 2 + MARKER_THICKNESS


def build_mjcf(
    material: MaterialParams,
    timestep: float = 0.002,
    right_end: Literal["weld", "free"] = "weld",
) -> str:
    """MJCF text of the DLO with its two grippers, in the straight reference pose along +x.

    The chain starts at the origin; the env moves the grippers afterwards. With
    ``right_end="free"`` the right weld is omitted (a cantilever, used by the bending test).
    """
    seg = material.segment
    r = material.diameter / 2
    k = material.joint_stiffness
    half = material.length / 2
    # The chain is built from the left grasp point at x = -L/2 so that the straight
    # reference pose is centred at the origin (the workspace centre).
    links: list[str] = []
    kp_s = keypoint_arclengths(material.length)
    kp_by_link: dict[int, list[tuple[int, float]]] = {}
    for i, s in enumerate(kp_s):
        j = min(int(s // seg), material.n_links - 1)
        kp_by_link.setdefault(j, []).append((i, float(s - j * seg)))
    rest = material.rest_angles()
    for j in range(material.n_links):
        pos = "0 0 0" if j == 0 else f"{seg:.9g} 0 0"
        joint = (
            ""
            if j == 0
            else f'<joint name="bend_{j}" type="hinge" axis="0 0 1" stiffness="{k:.9g}" '
            f'damping="{material.damping:.9g}" springref="{rest[j - 1]:.9g}" armature="{JOINT_ARMATURE:g}"/>'
        )
        sites = "".join(
            f'<site name="{KEYPOINT_SITE.format(i)}" pos="{off:.9g} 0 0" size="{r * 0.6:.4g}" rgba="1 .5 0 1"/>'
            # mass="0" keeps the marker out of the link's mass and inertia, so the physics
            # are exactly those of the chain without markers.
            f'<geom name="{MARKER_GEOM.format(i)}" type="cylinder" pos="{off:.9g} 0 {r + MARKER_THICKNESS / 2:.9g}" '
            f'size="{MARKER_RADIUS:.9g} {MARKER_THICKNESS / 2:.9g}" mass="0" contype="0" conaffinity="0" '
            f'rgba="{MARKER_RGBA}"/>'
            for i, off in kp_by_link.get(j, [])
        )
        if j == material.n_links - 1:
            sites += f'<site name="{CABLE_END_SITE}" pos="{seg:.9g} 0 0" size="{r * 0.3:.4g}"/>'
        links.append(
            f'<body name="{LINK_BODY.format(j)}" pos="{pos}">{joint}'
            f'<geom type="capsule" fromto="0 0 0 {seg:.9g} 0 0" size="{r:.9g}" '
            f'density="{material.density:.9g}" rgba=".2 .4 .9 1"/>{sites}'
        )
    chain = "".join(links) + "</body>" * material.n_links
    left, right = GRIPPER_BODIES
    box = f"{max(2 * r, 0.012):.4g} {max(2 * r, 0.012):.4g} 0.02"
    outboard = max(2 * r, 0.012) + MARKER_RADIUS + GRIPPER_CLEARANCE
    # The visible box is the gripper's jaw, drawn outboard of the grasp point (the DLO leaves
    # the left gripper along its +x and enters the right one along its -x) so that it does not
    # hide the end marker from the overhead camera; it has no mass. The mass stays with a hidden
    # box at the grasp point (group 3, which renderers leave out): a mocap body's mass does not
    # act, but its centre of mass enters the arithmetic (MuJoCo expresses a tree's dynamics about
    # the tree's centre of mass), and moving it changed the trajectories by rounding, then by mm.
    gripper_geoms = [
        f'<geom type="box" size="{box}" pos="0 0 0.025" group="3" contype="0" conaffinity="0" rgba=".3 .3 .3 .6"/>'
        f'<geom type="box" size="{box}" pos="{sign * outboard:.4g} 0 0.025" mass="0" '
        'contype="0" conaffinity="0" rgba=".3 .3 .3 .6"/>'
        for sign in (-1, 1)
    ]
    weld = (
        f'<equality><weld name="right_clamp" body1="{right}" body2="{LINK_BODY.format(material.n_links - 1)}" '
        f'relpose="{-seg:.9g} 0 0 1 0 0 0" solref="{WELD_SOLREF}" solimp="{WELD_SOLIMP}"/></equality>'
        if right_end == "weld"
        else ""
    )
    sensors = "".join(
        f'<framepos name="{KEYPOINT_SENSOR.format(i)}" objtype="site" objname="{KEYPOINT_SITE.format(i)}"/>'
        for i in range(N_KEYPOINTS)
    )
    return f"""<mujoco model="dlotk_dlo">
  <compiler angle="radian"/>
  <option timestep="{timestep:.9g}" integrator="implicitfast" gravity="0 0 0">
    <flag contact="disable"/>
  </option>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <geom name="table" type="plane" size="0.6 0.4 0.01" pos="0 0 -0.006" rgba=".9 .9 .9 1" contype="0" conaffinity="0"/>
    <light pos="0 0 1.5" dir="0 0 -1"/>
    <camera name="overhead" pos="0 0 1.0" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <body name="{left}" mocap="true" pos="{-half:.9g} 0 0">
      {gripper_geoms[0]}<site name="{GRASP_SITES[0]}" size="0.002"/>
      {chain}
    </body>
    <body name="{right}" mocap="true" pos="{half:.9g} 0 0">
      {gripper_geoms[1]}<site name="{GRASP_SITES[1]}" size="0.002"/>
    </body>
  </worldbody>
  {weld}
  <sensor>{sensors}</sensor>
</mujoco>
"""


def build_model(
    material: MaterialParams | None = None,
    timestep: float = 0.002,
    right_end: Literal["weld", "free"] = "weld",
) -> mujoco.MjModel:
    """Compile the DLO model (see :func:`build_mjcf`)."""
    return mujoco.MjModel.from_xml_string(build_mjcf(material or MaterialParams(), timestep, right_end))
