"""The Fetch mobile manipulator's kinematic facts, authored as Python data.

Every number here was read from the upstream ``fetch_description/robots/fetch.urdf``
(ZebraDevs/fetch_ros, melodic-devel, commit 9c38de6) and typed in as data; no file of that
package is copied into this project. The visual shapes are our own primitive approximations
(boxes and cylinders sized to the reference collision meshes' bounding boxes); the collision
spheres live in :mod:`pipeline.robot.collision`.

Conventions (DESIGN.md §3): ``origin_xyz`` / ``origin_rpy`` place the child link's frame in the
parent link's frame, URDF style, ``R = Rz(yaw) Ry(pitch) Rx(roll)``. Units are metres, radians,
m/s or rad/s, N or N·m, kg.

What is left out of the reference on purpose: the drive wheels (the base is planned as a planar
pose (x, y, θ), never through wheel angles), the bellows (a prismatic cover that follows the
torso and carries no collision volume the torso spheres do not already cover) and the e-stop
button. The three continuous joints (``upperarm_roll``, ``forearm_roll``, ``wrist_roll``) stay
``continuous`` in the URDF, as on the robot; planners get the finite range
:data:`CONTINUOUS_PLANNING_RANGE` through :attr:`Joint.planning_lower` / ``planning_upper``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from ..errors import RobotModelError

JointType = Literal["fixed", "revolute", "continuous", "prismatic"]

#: Planning range of a continuous joint: [-2π, 2π] [rad]. Not a URDF limit (the URDF has none):
#: a bound that keeps optimisers and IK in one, unwrapped, angle per joint.
CONTINUOUS_PLANNING_RANGE = (-2.0 * math.pi, 2.0 * math.pi)

GREY = (0.356, 0.361, 0.376, 1.0)
WHITE = (0.95, 0.95, 0.95, 1.0)
BLUE = (0.086, 0.506, 0.767, 1.0)
DARK = (0.15, 0.15, 0.16, 1.0)


@dataclass(frozen=True)
class Box:
    """A box of ``size`` (x, y, z) [m] whose centre sits at ``xyz`` in the link frame."""

    size: tuple[float, float, float]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Cylinder:
    """A URDF cylinder (axis = its local z) of ``radius`` and ``length`` [m], centred at ``xyz``."""

    radius: float
    length: float
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


Shape = Box | Cylinder

# rpy turning a URDF cylinder's z axis onto the link's x or y axis
ALONG_X = (0.0, math.pi / 2.0, 0.0)
ALONG_Y = (math.pi / 2.0, 0.0, 0.0)


@dataclass(frozen=True)
class Inertial:
    """Mass [kg], centre of mass [m] and inertia about it (ixx, ixy, ixz, iyy, iyz, izz) [kg·m²]."""

    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class Link:
    name: str
    visuals: tuple[Shape, ...] = ()
    color: tuple[float, float, float, float] = GREY
    inertial: Inertial | None = None


@dataclass(frozen=True)
class Joint:
    """One URDF joint. ``lower``/``upper`` are the URDF limits (None for fixed and continuous)."""

    name: str
    type: JointType
    parent: str
    child: str
    origin_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    origin_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    lower: float | None = None  # [m] or [rad]
    upper: float | None = None  # [m] or [rad]
    velocity: float | None = None  # [m/s] or [rad/s]
    effort: float | None = None  # [N] or [N·m]
    damping: float | None = None

    @property
    def actuated(self) -> bool:
        return self.type != "fixed"

    @property
    def planning_lower(self) -> float:
        """Lower bound for planning: the URDF limit, or -2π for a continuous joint."""
        if self.type == "continuous":
            return CONTINUOUS_PLANNING_RANGE[0]
        if self.lower is None:
            raise RobotModelError(f"joint {self.name!r} ({self.type}) has no lower bound")
        return self.lower

    @property
    def planning_upper(self) -> float:
        """Upper bound for planning: the URDF limit, or +2π for a continuous joint."""
        if self.type == "continuous":
            return CONTINUOUS_PLANNING_RANGE[1]
        if self.upper is None:
            raise RobotModelError(f"joint {self.name!r} ({self.type}) has no upper bound")
        return self.upper


@dataclass(frozen=True)
class RobotDescription:
    name: str
    links: tuple[Link, ...]
    joints: tuple[Joint, ...]
    _by_link: dict = field(default_factory=dict, compare=False, repr=False)
    _by_joint: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        self._by_link.update({link.name: link for link in self.links})
        self._by_joint.update({j.name: j for j in self.joints})
        names = set(self._by_link)
        for j in self.joints:
            if j.parent not in names or j.child not in names:
                raise RobotModelError(f"joint {j.name!r} refers to an unknown link ({j.parent} -> {j.child})")

    def link(self, name: str) -> Link:
        return self._by_link[name]

    def joint(self, name: str) -> Joint:
        return self._by_joint[name]

    @property
    def root(self) -> str:
        children = {j.child for j in self.joints}
        (root,) = [link.name for link in self.links if link.name not in children]
        return root

    @property
    def actuated_joints(self) -> tuple[Joint, ...]:
        return tuple(j for j in self.joints if j.actuated)


# ----------------------------------------------------------------------------- names

ARM_JOINTS: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "upperarm_roll_joint",
    "elbow_flex_joint",
    "forearm_roll_joint",
    "wrist_flex_joint",
    "wrist_roll_joint",
)
TORSO_JOINT = "torso_lift_joint"
HEAD_JOINTS: tuple[str, ...] = ("head_pan_joint", "head_tilt_joint")
FINGER_JOINTS: tuple[str, ...] = ("r_gripper_finger_joint", "l_gripper_finger_joint")
#: every actuated joint, one angle (or length) each, in this order
ACTUATED_JOINTS: tuple[str, ...] = (TORSO_JOINT, *HEAD_JOINTS, *ARM_JOINTS, *FINGER_JOINTS)

BASE_FRAME = "base_link"
EE_FRAME = "gripper_link"
CAMERA_FRAME = "head_camera_rgb_optical_frame"

# ----------------------------------------------------------------------------- gripper geometry
# The finger collision mesh, read in the finger link frame (r finger; the l finger is its mirror
# image in y): a 60 mm long pad (x from -29 to +31 mm, the flat contact face spans -29..+29 mm),
# 26.3 mm tall (z ±13.15 mm), 14.3 mm thick, whose contact face lies 0.3 mm past the finger
# joint's origin offset, towards the other finger. With the joint origin at y = ±15.425 mm in gripper_link
# and the joint value q ∈ [0, 0.05], the contact face sits at y ≈ ±q: fully closed, the faces
# touch at y = 0; fully open, they are 2 × 0.05 = 0.10 m apart.
FINGER_PAD_X = (-0.029, 0.029)  # flat contact face along the finger [m]
FINGER_TIP_X = 0.031  # rounded fingertip [m]
FINGER_HALF_HEIGHT = 0.01315  # [m]
FINGER_THICKNESS = 0.0143  # [m]
FINGER_JOINT_Y = 0.015425  # |y| of the finger joints' origins in gripper_link [m]
FINGER_FACE_Y = -0.015725  # r finger's contact face, y in r_gripper_finger_link [m]
FINGER_MAX_TRAVEL = 0.05  # per finger [m]

# ----------------------------------------------------------------------------- links

_LINKS = (
    Link("base_link", color=GREY,
         visuals=(Cylinder(0.285, 0.359, (0.0, 0.0, 0.1795)),),
         inertial=Inertial(70.1294, (-0.0036, 0.0, 0.0014), (1.225, 0.0099, 0.0062, 1.2853, -0.0034, 0.987))),
    Link("laser_link", color=DARK,
         visuals=(Cylinder(0.03, 0.027, (-0.01, 0.0, 0.048)),),
         inertial=None),
    Link("torso_fixed_link", color=WHITE,
         visuals=(Box((0.136, 0.31, 0.462), (-0.1, 0.0, 0.212)),),
         inertial=Inertial(13.2775, (-0.0722, 0.0057, 0.2656), (0.3861, 0.0015, -0.0102, 0.3388, 0.0117, 0.1018))),
    Link("torso_lift_link", color=WHITE,
         visuals=(
             Box((0.166, 0.342, 0.575), (-0.102, 0.0, 0.3155)),  # column
             Box((0.162, 0.104, 0.12), (0.091, 0.0, 0.242)),  # shoulder mount
             Box((0.152, 0.164, 0.131), (0.057, 0.0, 0.5375)),  # head mount
         ),
         inertial=Inertial(10.7796, (-0.0013, -0.0009, 0.2935), (0.3354, 0.0, -0.0162, 0.3354, -0.0006, 0.0954))),
    Link("head_pan_link", color=GREY,
         visuals=(Box((0.3224, 0.286, 0.116), (0.0363, 0.0, 0.055)),),
         inertial=Inertial(2.2556, (0.0321, 0.0161, 0.0390), (0.0129, 0.0002, 0.0007, 0.0095, 0.0, 0.0184))),
    Link("head_tilt_link", color=BLUE,
         visuals=(Box((0.11, 0.21, 0.11)),),
         inertial=Inertial(0.9087, (0.0081, 0.0025, 0.0113), (0.0061, 0.0, 0.0002, 0.0014, -0.0001, 0.0061))),
    Link("head_camera_link"),
    Link("head_camera_rgb_frame"),
    Link("head_camera_rgb_optical_frame"),
    Link("head_camera_depth_frame"),
    Link("head_camera_depth_optical_frame"),
    Link("shoulder_pan_link", color=WHITE,
         visuals=(
             Cylinder(0.052, 0.11, (0.0, 0.0, 0.007)),
             Box((0.117, 0.1, 0.1), (0.0585, -0.011, 0.04)),
             Cylinder(0.06, 0.125, (0.117, -0.011, 0.06), ALONG_Y),
         ),
         inertial=Inertial(2.5587, (0.0927, -0.0056, 0.0564), (0.0043, -0.0001, 0.001, 0.0087, -0.0001, 0.0087))),
    Link("shoulder_lift_link", color=BLUE,
         visuals=(
             Cylinder(0.06, 0.12, (0.0, 0.009, 0.0), ALONG_Y),
             Cylinder(0.052, 0.172, (0.086, 0.0, 0.0), ALONG_X),
         ),
         inertial=Inertial(2.6615, (0.1432, 0.0072, -0.0001), (0.0028, -0.0021, 0.0, 0.0111, 0.0, 0.0112))),
    Link("upperarm_roll_link", color=WHITE,
         visuals=(
             Cylinder(0.052, 0.181, (0.0425, 0.0, 0.0), ALONG_X),
             Cylinder(0.052, 0.12, (0.133, -0.009, 0.0), ALONG_Y),
         ),
         inertial=Inertial(2.3311, (0.1165, 0.0014, 0.0), (0.0019, -0.0001, 0.0, 0.0045, 0.0, 0.0047))),
    Link("elbow_flex_link", color=BLUE,
         visuals=(
             Cylinder(0.052, 0.12, (0.0, 0.009, 0.0), ALONG_Y),
             Cylinder(0.05, 0.166, (0.083, 0.0, 0.0), ALONG_X),
         ),
         inertial=Inertial(2.1299, (0.1279, 0.0073, 0.0), (0.0024, -0.0016, 0.0, 0.0082, 0.0, 0.0084))),
    Link("forearm_roll_link", color=WHITE,
         visuals=(
             Cylinder(0.045, 0.1565, (0.0463, 0.0, 0.0), ALONG_X),
             Cylinder(0.052, 0.139, (0.1245, -0.0175, 0.0), ALONG_Y),
         ),
         inertial=Inertial(1.6563, (0.1097, -0.0266, 0.0), (0.0016, -0.0003, 0.0, 0.003, 0.0, 0.0035))),
    Link("wrist_flex_link", color=BLUE,
         visuals=(
             Cylinder(0.052, 0.121, (0.0, 0.0065, 0.0), ALONG_Y),
             Cylinder(0.045, 0.1165, (0.05825, 0.0, 0.0), ALONG_X),
         ),
         inertial=Inertial(1.725, (0.0882, 0.0009, -0.0001), (0.0018, -0.0001, 0.0, 0.0042, 0.0, 0.0042))),
    Link("wrist_roll_link", color=WHITE,
         visuals=(Cylinder(0.052, 0.0425, (-0.00175, 0.0, 0.0), ALONG_X),),
         inertial=Inertial(0.1354, (0.0095, 0.0004, -0.0002), (0.0001, 0.0, 0.0, 0.0001, 0.0, 0.0001))),
    Link("gripper_link", color=GREY,
         visuals=(Box((0.122, 0.126, 0.08), (-0.093, 0.0, 0.0)),),
         inertial=Inertial(1.5175, (-0.09, -0.0001, -0.0017), (0.0013, 0.0, 0.0, 0.0019, 0.0, 0.0024))),
    Link("r_gripper_finger_link", color=DARK,
         visuals=(Box((0.06, FINGER_THICKNESS, 2 * FINGER_HALF_HEIGHT),
                      (0.001, FINGER_FACE_Y + FINGER_THICKNESS / 2, 0.0)),),
         inertial=Inertial(0.0798, (-0.01, 0.0, 0.0), (0.002, 0.0, 0.0, 0.0, 0.0, 0.0))),
    Link("l_gripper_finger_link", color=DARK,
         visuals=(Box((0.06, FINGER_THICKNESS, 2 * FINGER_HALF_HEIGHT),
                      (0.001, -(FINGER_FACE_Y + FINGER_THICKNESS / 2), 0.0)),),
         inertial=Inertial(0.0798, (-0.01, 0.0, 0.0), (0.002, 0.0, 0.0, 0.0, 0.0, 0.0))),
)

_HALF_PI = math.pi / 2.0
_OPTICAL_RPY = (-_HALF_PI, 0.0, -_HALF_PI)  # x right, y down, z forward from an x-forward frame

_JOINTS = (
    Joint("torso_lift_joint", "prismatic", "base_link", "torso_lift_link",
          (-0.086875, 0.0, 0.37743), axis=(0.0, 0.0, 1.0),
          lower=0.0, upper=0.38615, velocity=0.1, effort=450.0, damping=100.0),
    Joint("torso_fixed_joint", "fixed", "base_link", "torso_fixed_link", (-0.086875, 0.0, 0.377425)),
    Joint("laser_joint", "fixed", "base_link", "laser_link", (0.235, 0.0, 0.2878), (math.pi, 0.0, 0.0)),
    Joint("head_pan_joint", "revolute", "torso_lift_link", "head_pan_link",
          (0.053125, 0.0, 0.603001417713939), axis=(0.0, 0.0, 1.0),
          lower=-1.57, upper=1.57, velocity=1.57, effort=0.32),
    Joint("head_tilt_joint", "revolute", "head_pan_link", "head_tilt_link",
          (0.14253, 0.0, 0.057999), axis=(0.0, 1.0, 0.0),
          lower=-0.76, upper=1.45, velocity=1.57, effort=0.68),
    Joint("head_camera_joint", "fixed", "head_tilt_link", "head_camera_link", (0.055, 0.0, 0.0225)),
    Joint("head_camera_rgb_joint", "fixed", "head_camera_link", "head_camera_rgb_frame", (0.0, 0.02, 0.0)),
    Joint("head_camera_rgb_optical_joint", "fixed", "head_camera_rgb_frame",
          "head_camera_rgb_optical_frame", origin_rpy=_OPTICAL_RPY),
    Joint("head_camera_depth_joint", "fixed", "head_camera_link", "head_camera_depth_frame", (0.0, 0.045, 0.0)),
    Joint("head_camera_depth_optical_joint", "fixed", "head_camera_depth_frame",
          "head_camera_depth_optical_frame", origin_rpy=_OPTICAL_RPY),
    Joint("shoulder_pan_joint", "revolute", "torso_lift_link", "shoulder_pan_link",
          (0.119525, 0.0, 0.34858), axis=(0.0, 0.0, 1.0),
          lower=-1.6056, upper=1.6056, velocity=1.256, effort=33.82),
    Joint("shoulder_lift_joint", "revolute", "shoulder_pan_link", "shoulder_lift_link",
          (0.117, 0.0, 0.06), axis=(0.0, 1.0, 0.0),
          lower=-1.221, upper=1.518, velocity=1.454, effort=131.76),
    Joint("upperarm_roll_joint", "continuous", "shoulder_lift_link", "upperarm_roll_link",
          (0.219, 0.0, 0.0), axis=(1.0, 0.0, 0.0), velocity=1.571, effort=76.94),
    Joint("elbow_flex_joint", "revolute", "upperarm_roll_link", "elbow_flex_link",
          (0.133, 0.0, 0.0), axis=(0.0, 1.0, 0.0),
          lower=-2.251, upper=2.251, velocity=1.521, effort=66.18),
    Joint("forearm_roll_joint", "continuous", "elbow_flex_link", "forearm_roll_link",
          (0.197, 0.0, 0.0), axis=(1.0, 0.0, 0.0), velocity=1.571, effort=29.35),
    Joint("wrist_flex_joint", "revolute", "forearm_roll_link", "wrist_flex_link",
          (0.1245, 0.0, 0.0), axis=(0.0, 1.0, 0.0),
          lower=-2.16, upper=2.16, velocity=2.268, effort=25.7),
    Joint("wrist_roll_joint", "continuous", "wrist_flex_link", "wrist_roll_link",
          (0.1385, 0.0, 0.0), axis=(1.0, 0.0, 0.0), velocity=2.268, effort=7.36),
    Joint("gripper_axis", "fixed", "wrist_roll_link", "gripper_link", (0.16645, 0.0, 0.0)),
    Joint("r_gripper_finger_joint", "prismatic", "gripper_link", "r_gripper_finger_link",
          (0.0, FINGER_JOINT_Y, 0.0), axis=(0.0, 1.0, 0.0),
          lower=0.0, upper=FINGER_MAX_TRAVEL, velocity=0.05, effort=60.0, damping=100.0),
    Joint("l_gripper_finger_joint", "prismatic", "gripper_link", "l_gripper_finger_link",
          (0.0, -FINGER_JOINT_Y, 0.0), axis=(0.0, -1.0, 0.0),
          lower=0.0, upper=FINGER_MAX_TRAVEL, velocity=0.05, effort=60.0, damping=100.0),
)

FETCH = RobotDescription("fetch", _LINKS, _JOINTS)


def fetch_description() -> RobotDescription:
    """The authored Fetch description (a module-level constant; frozen)."""
    return FETCH
