"""Parameter table of the Unitree Go2 used to write ``usd/go2.usda``.

Sources
-------
* Kinematics, inertias, joint ranges, collision primitives: MuJoCo Menagerie
  ``unitree_go2/go2.xml`` (BSD-3-Clause, Copyright Unitree Robotics; see
  ``usd/LICENSE.unitree-go2``). The numbers were checked against the reference copy
  ``shared/reference/unitree_go2/go2_primitives.xml`` (a trimmed ``go2_mjx.xml``):
  inertias, body offsets and joint ranges are identical there. That file has the geom
  ``type=`` attributes stripped and carries the MJX collision set (a short trunk box,
  knee boxes, ...), so the collision primitives below follow ``go2.xml`` instead,
  with each primitive's type written down explicitly.
* Drives and default pose: Isaac Lab ``UNITREE_GO2_CFG`` (``isaaclab_assets.robots.unitree``):
  ``DCMotorCfg(stiffness=25.0, damping=0.5, effort_limit=23.5, saturation_effort=23.5)``,
  ``init_state.joint_pos`` = hip L +0.1 / R -0.1, thigh front 0.8 / rear 1.0, calf -1.5,
  self-collisions disabled. Armature 0.01 kg*m^2 is Menagerie's ``<joint armature="0.01">``.

Conventions
-----------
* SI units throughout: metres, kilograms, radians, seconds.
* Quaternions are MuJoCo order ``(w, x, y, z)``.
* Every link frame is parallel to its parent's frame at zero joint angle (the Go2 has no
  rotated joint frames); ``origin`` is the position of the link frame (= joint anchor)
  in the parent link frame.
* Collision primitives are given MuJoCo-style, in the link frame: ``box`` size = half
  extents (x, y, z); ``sphere`` size = (radius,); ``cylinder``/``capsule`` size =
  (radius, half_length) with the axis along the primitive's local z after ``quat``.
* Deviations from the Menagerie collision set: none in geometry. The base "head" cylinder
  (r 0.05, half-length 0.045 at (0.285, 0, 0.01)) has no ``quat`` in ``go2.xml``, so its
  axis is the body z axis (vertical), exactly as in Unitree's URDF (``Head_upper`` link,
  ``<cylinder length="0.09" radius="0.05"/>`` with zero rpy). We keep it vertical: a
  vertical puck forms the snout; with the axis along x it would only change the front face
  from rounded to flat by a few millimetres.
* The front-left calf shaft cylinder is slightly thinner and tilted differently from the
  other three (r 0.012 at x 0.008 vs r 0.013 at x 0.01); this asymmetry is in ``go2.xml``
  and is kept as is.

Joint order
-----------
``JOINT_NAMES`` is Isaac Lab's order for the Go2 (PhysX breadth-first articulation order
over the ``go2.usd`` link tree): all hips (FL, FR, RL, RR), then all thighs, then all
calves. This is the order printed by ``Articulation.joint_names`` for ``UNITREE_GO2_CFG``
and used by Isaac Lab locomotion policies (actions/observations index joints this way).
Note that the MuJoCo actuator order in Menagerie is different (FR, FL, RR, RL leg-major).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # (w, x, y, z)

IDENTITY_QUAT: Quat = (1.0, 0.0, 0.0, 0.0)
# MuJoCo writes "1 1 0 0" / "0.707107 0.707107 0 0": +90 deg about x, maps local z to -y.
_QUAT_Z_TO_Y: Quat = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)
# "0.707107 0 0.707107 0": +90 deg about y, maps local x to -z (long box side runs down).
_QUAT_X_TO_Z: Quat = (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0)

LEGS: tuple[str, ...] = ("FL", "FR", "RL", "RR")
LINK_KINDS: tuple[str, ...] = ("hip", "thigh", "calf")

ShapeKind = Literal["box", "sphere", "cylinder", "capsule"]


@dataclass(frozen=True)
class Inertial:
    """Rigid-body inertia of one link, in the link frame."""

    mass: float  # kg
    com: Vec3  # m, centre of mass in the link frame
    diag_inertia: Vec3  # kg*m^2, principal moments about the COM
    principal_axes: Quat  # (w, x, y, z): rotation link frame -> principal frame (MuJoCo `quat`)


@dataclass(frozen=True)
class CollisionPrimitive:
    """One collision primitive attached to a link (MuJoCo conventions, see module doc)."""

    name: str  # prim / shape name, unique in the asset
    kind: ShapeKind
    size: tuple[float, ...]  # m; box: half extents (3); sphere: (r,); cylinder/capsule: (r, half_length)
    pos: Vec3 = (0.0, 0.0, 0.0)  # m, in the link frame
    quat: Quat = IDENTITY_QUAT  # (w, x, y, z), orientation in the link frame


@dataclass(frozen=True)
class JointSpec:
    """Revolute joint connecting a link to its parent; anchored at the child link origin."""

    name: str  # Isaac Lab / Menagerie joint name, e.g. "FL_hip_joint"
    axis: Vec3  # unit axis in the child (= parent, at q=0) frame
    lower: float  # rad
    upper: float  # rad


@dataclass(frozen=True)
class DriveSpec:
    """Joint position drive (implicit PD) shared by all 12 joints."""

    stiffness: float = 25.0  # N*m/rad
    damping: float = 0.5  # N*m*s/rad
    max_force: float = 23.5  # N*m (effort limit)
    armature: float = 0.01  # kg*m^2 (reflected rotor inertia)


@dataclass(frozen=True)
class LinkSpec:
    """One rigid link of the Go2 tree."""

    name: str  # body name, e.g. "base", "FL_hip"
    parent: str | None  # parent link name, None for the floating base
    joint: JointSpec | None  # joint to the parent, None for the base
    origin: Vec3  # m, link frame origin in the parent link frame (joint anchor)
    inertial: Inertial
    collisions: tuple[CollisionPrimitive, ...]


# --- joint ranges (rad), Menagerie default classes -----------------------------------------
HIP_RANGE = (-1.0472, 1.0472)  # class "abduction"
FRONT_THIGH_RANGE = (-1.5708, 3.4907)  # class "front_hip"
REAR_THIGH_RANGE = (-0.5236, 4.5379)  # class "back_hip"
CALF_RANGE = (-2.7227, -0.83776)  # class "knee"

FOOT_RADIUS = 0.022  # m
FOOT_POS: Vec3 = (-0.002, 0.0, -0.213)  # m, in the calf frame

DRIVE = DriveSpec()

# --- per-leg numbers (verbatim from go2.xml) -------------------------------------------------
# Hip inertials differ per leg only by mirroring, but Menagerie writes each one explicitly;
# they are transcribed rather than re-derived so the table can be diffed against the XML.
_HIP_MASS = 0.678  # kg
_HIP_DIAG: Vec3 = (0.00088403, 0.000596003, 0.000479967)
_THIGH_MASS = 1.152  # kg
_THIGH_DIAG: Vec3 = (0.00594973, 0.00584149, 0.000878787)
_CALF_MASS = 0.241352  # kg
_CALF_DIAG: Vec3 = (0.0014901, 0.00146356, 5.31397e-05)

_LEG_DATA: dict[str, dict] = {
    "FL": dict(
        hip_origin=(0.1934, 0.0465, 0.0),
        hip_com=(-0.0054, 0.00194, -0.000105),
        hip_quat=(0.497014, 0.499245, 0.505462, 0.498237),
        hip_cyl_pos=(0.0, 0.08, 0.0),
        thigh_origin=(0.0, 0.0955, 0.0),
        thigh_com=(-0.00374, -0.0223, -0.0327),
        thigh_quat=(0.829533, 0.0847635, -0.0200632, 0.551623),
        thigh_range=FRONT_THIGH_RANGE,
        calf_com=(0.00629595, -0.000622121, -0.141417),
        calf_quat=(0.710672, 0.00154099, -0.00450087, 0.703508),
        shank_radius=0.012,
        shank_pos=(0.008, 0.0, -0.06),
        shank_quat=(0.994493, 0.0, -0.104807, 0.0),
    ),
    "FR": dict(
        hip_origin=(0.1934, -0.0465, 0.0),
        hip_com=(-0.0054, -0.00194, -0.000105),
        hip_quat=(0.498237, 0.505462, 0.499245, 0.497014),
        hip_cyl_pos=(0.0, -0.08, 0.0),
        thigh_origin=(0.0, -0.0955, 0.0),
        thigh_com=(-0.00374, 0.0223, -0.0327),
        thigh_quat=(0.551623, -0.0200632, 0.0847635, 0.829533),
        thigh_range=FRONT_THIGH_RANGE,
        calf_com=(0.00629595, 0.000622121, -0.141417),
        calf_quat=(0.703508, -0.00450087, 0.00154099, 0.710672),
        shank_radius=0.013,
        shank_pos=(0.01, 0.0, -0.06),
        shank_quat=(0.995004, 0.0, -0.0998334, 0.0),
    ),
    "RL": dict(
        hip_origin=(-0.1934, 0.0465, 0.0),
        hip_com=(0.0054, 0.00194, -0.000105),
        hip_quat=(0.505462, 0.498237, 0.497014, 0.499245),
        hip_cyl_pos=(0.0, 0.08, 0.0),
        thigh_origin=(0.0, 0.0955, 0.0),
        thigh_com=(-0.00374, -0.0223, -0.0327),
        thigh_quat=(0.829533, 0.0847635, -0.0200632, 0.551623),
        thigh_range=REAR_THIGH_RANGE,
        calf_com=(0.00629595, -0.000622121, -0.141417),
        calf_quat=(0.710672, 0.00154099, -0.00450087, 0.703508),
        shank_radius=0.013,
        shank_pos=(0.01, 0.0, -0.06),
        shank_quat=(0.995004, 0.0, -0.0998334, 0.0),
    ),
    "RR": dict(
        hip_origin=(-0.1934, -0.0465, 0.0),
        hip_com=(0.0054, -0.00194, -0.000105),
        hip_quat=(0.499245, 0.497014, 0.498237, 0.505462),
        hip_cyl_pos=(0.0, -0.08, 0.0),
        thigh_origin=(0.0, -0.0955, 0.0),
        thigh_com=(-0.00374, 0.0223, -0.0327),
        thigh_quat=(0.551623, -0.0200632, 0.0847635, 0.829533),
        thigh_range=REAR_THIGH_RANGE,
        calf_com=(0.00629595, 0.000622121, -0.141417),
        calf_quat=(0.703508, -0.00450087, 0.00154099, 0.710672),
        shank_radius=0.013,
        shank_pos=(0.01, 0.0, -0.06),
        shank_quat=(0.995004, 0.0, -0.0998334, 0.0),
    ),
}


def _base() -> LinkSpec:
    return LinkSpec(
        name="base",
        parent=None,
        joint=None,
        origin=(0.0, 0.0, 0.0),  # the asset puts the base at the stage origin
        inertial=Inertial(
            mass=6.921,
            com=(0.021112, 0.0, -0.005366),
            diag_inertia=(0.107027, 0.0980771, 0.0244531),
            principal_axes=(-0.000543471, 0.713435, -0.00173769, 0.700719),
        ),
        collisions=(
            CollisionPrimitive("trunk", "box", (0.1881, 0.04675, 0.057)),
            # vertical cylinder, see module doc ("Head_upper" in Unitree's URDF)
            CollisionPrimitive("head_upper", "cylinder", (0.05, 0.045), pos=(0.285, 0.0, 0.01)),
            CollisionPrimitive("head_lower", "sphere", (0.047,), pos=(0.293, 0.0, -0.06)),
        ),
    )


def _leg_links(leg: str) -> tuple[LinkSpec, LinkSpec, LinkSpec]:
    d = _LEG_DATA[leg]
    hip = LinkSpec(
        name=f"{leg}_hip",
        parent="base",
        joint=JointSpec(f"{leg}_hip_joint", (1.0, 0.0, 0.0), *HIP_RANGE),
        origin=d["hip_origin"],
        inertial=Inertial(_HIP_MASS, d["hip_com"], _HIP_DIAG, d["hip_quat"]),
        collisions=(
            # motor housing: cylinder with its axis along y
            CollisionPrimitive(f"{leg}_hip_cyl", "cylinder", (0.046, 0.02), pos=d["hip_cyl_pos"], quat=_QUAT_Z_TO_Y),
        ),
    )
    thigh = LinkSpec(
        name=f"{leg}_thigh",
        parent=f"{leg}_hip",
        joint=JointSpec(f"{leg}_thigh_joint", (0.0, 1.0, 0.0), *d["thigh_range"]),
        origin=d["thigh_origin"],
        inertial=Inertial(_THIGH_MASS, d["thigh_com"], _THIGH_DIAG, d["thigh_quat"]),
        collisions=(
            # half extents (0.1065, 0.01225, 0.017) turned 90 deg about y: 0.213 m long along -z
            CollisionPrimitive(
                f"{leg}_thigh_box", "box", (0.1065, 0.01225, 0.017), pos=(0.0, 0.0, -0.1065), quat=_QUAT_X_TO_Z
            ),
        ),
    )
    calf = LinkSpec(
        name=f"{leg}_calf",
        parent=f"{leg}_thigh",
        joint=JointSpec(f"{leg}_calf_joint", (0.0, 1.0, 0.0), *CALF_RANGE),
        origin=(0.0, 0.0, -0.213),
        inertial=Inertial(_CALF_MASS, d["calf_com"], _CALF_DIAG, d["calf_quat"]),
        collisions=(
            CollisionPrimitive(
                f"{leg}_calf_upper", "cylinder", (d["shank_radius"], 0.06), pos=d["shank_pos"], quat=d["shank_quat"]
            ),
            CollisionPrimitive(
                f"{leg}_calf_lower",
                "cylinder",
                (0.011, 0.0325),
                pos=(0.02, 0.0, -0.148),
                quat=(0.999688, 0.0, 0.0249974, 0.0),
            ),
            CollisionPrimitive(f"{leg}_foot", "sphere", (FOOT_RADIUS,), pos=FOOT_POS),
        ),
    )
    return hip, thigh, calf


def _build_links() -> tuple[LinkSpec, ...]:
    legs = {leg: _leg_links(leg) for leg in LEGS}
    # breadth-first: base, 4 hips, 4 thighs, 4 calves (same order as JOINT_NAMES)
    return (_base(),) + tuple(legs[leg][level] for level in range(3) for leg in LEGS)


LINKS: tuple[LinkSpec, ...] = _build_links()
"""The 13 links, breadth-first: base, FL/FR/RL/RR_hip, ..._thigh, ..._calf."""

LINK_NAMES: tuple[str, ...] = tuple(link.name for link in LINKS)

JOINT_NAMES: tuple[str, ...] = tuple(f"{leg}_{kind}_joint" for kind in LINK_KINDS for leg in LEGS)
"""Isaac Lab joint order: FL/FR/RL/RR_hip_joint, FL/FR/RL/RR_thigh_joint, FL/FR/RL/RR_calf_joint."""

FOOT_NAMES: tuple[str, ...] = tuple(f"{leg}_foot" for leg in LEGS)

DEFAULT_JOINT_POS: dict[str, float] = {
    **{f"{leg}_hip_joint": (0.1 if leg[1] == "L" else -0.1) for leg in LEGS},  # rad
    **{f"{leg}_thigh_joint": (0.8 if leg[0] == "F" else 1.0) for leg in LEGS},  # rad
    **{f"{leg}_calf_joint": -1.5 for leg in LEGS},  # rad
}
"""Isaac Lab ``UNITREE_GO2_CFG.init_state.joint_pos`` (rad), keyed by joint name."""

DEFAULT_BASE_HEIGHT = 0.40  # m, Isaac Lab init_state.pos z (spawn height, feet above ground)

TOTAL_MASS = sum(link.inertial.mass for link in LINKS)  # kg, 15.206408

SELF_COLLISIONS = False  # Isaac Lab: ArticulationRootPropertiesCfg(enabled_self_collisions=False)


def link(name: str) -> LinkSpec:
    """Return the link called ``name`` (e.g. ``"FL_calf"``)."""
    for spec in LINKS:
        if spec.name == name:
            return spec
    raise KeyError(name)


def joints() -> tuple[JointSpec, ...]:
    """Joint specs in ``JOINT_NAMES`` order."""
    by_name = {spec.joint.name: spec.joint for spec in LINKS if spec.joint is not None}
    return tuple(by_name[name] for name in JOINT_NAMES)
