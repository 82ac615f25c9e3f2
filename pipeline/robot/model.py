"""The Fetch kinematic model: forward kinematics, Jacobians, camera pose, joint limits.

``FetchModel`` wraps a Pinocchio model built from :func:`pipeline.robot.urdf.fetch_urdf`. Its
public API speaks one number per joint everywhere (an angle [rad] for revolute and continuous
joints, a length [m] for prismatic ones); Pinocchio represents a continuous joint by
``(cos θ, sin θ)`` and the conversion happens here, in :meth:`FetchModel.to_pin_q`.

Frames (DESIGN.md §3): every pose is ``T_bf``, frame {f} in ``base_link`` {b}; ``T_be`` for
``gripper_link`` {e}, ``T_bc`` for ``head_camera_rgb_optical_frame`` {c}.

Jacobians are *world-aligned* (Pinocchio's ``LOCAL_WORLD_ALIGNED``): with ``p`` the origin of
the frame and ``R`` its rotation, both in base_link,

.. math::  \\begin{bmatrix} \\dot p \\\\ \\omega \\end{bmatrix} = J(q)\\,\\dot q ,\\qquad
           [\\omega]_\\times = \\dot R R^\\top ,

rows 0..2 the linear velocity of the frame's origin, rows 3..5 the angular velocity, both
expressed in base_link axes; columns follow the arm joint order (then torso).
"""
from __future__ import annotations

import logging
import threading
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from ..errors import InputError, RobotModelError
from .description import (
    ACTUATED_JOINTS,
    ARM_JOINTS,
    BASE_FRAME,
    CAMERA_FRAME,
    EE_FRAME,
    FETCH,
    FINGER_MAX_TRAVEL,
    FINGER_PAD_X,
    HEAD_JOINTS,
    TORSO_JOINT,
    RobotDescription,
)

log = logging.getLogger(__name__)

#: The point midway between the two finger pads, in gripper_link {e} coordinates [m].
#: Derived from the finger geometry (description.py): each pad's flat contact face spans
#: x ∈ FINGER_PAD_X = [-0.029, 0.029] and z ∈ [-0.01315, 0.01315] in gripper_link and sits at
#: y = ±(q - 0.0003) for finger travel q; the faces are mirror images in y, so their midpoint is
#: (mean(FINGER_PAD_X), 0, 0) whatever the opening. On the Fetch this is (0, 0, 0): the
#: gripper_link origin is the centre of the grasp.
GRIPPER_PAD_CENTER_E = np.array([0.5 * (FINGER_PAD_X[0] + FINGER_PAD_X[1]), 0.0, 0.0])
GRIPPER_PAD_CENTER_E.flags.writeable = False
#: Largest distance between the finger pads: two fingers of 0.05 m travel each [m].
GRIPPER_MAX_OPENING = 2.0 * FINGER_MAX_TRAVEL

#: A configuration that is valid, collision-free for the sphere model and sensible to start
#: from: torso down, head looking ahead and down at a table, arm folded in front of the body.
_NEUTRAL: dict[str, float] = {
    "torso_lift_joint": 0.0,
    "head_pan_joint": 0.0,
    "head_tilt_joint": 0.6,
    "shoulder_pan_joint": 1.32,
    "shoulder_lift_joint": 0.6,
    "upperarm_roll_joint": -1.0,
    "elbow_flex_joint": 1.7,
    "forearm_roll_joint": 0.0,
    "wrist_flex_joint": 1.6,
    "wrist_roll_joint": 0.0,
    "r_gripper_finger_joint": FINGER_MAX_TRAVEL,
    "l_gripper_finger_joint": FINGER_MAX_TRAVEL,
}


def _import_pin():
    try:
        import pinocchio as pin
    except ImportError as exc:  # pragma: no cover - pin is a hard dependency
        raise RobotModelError("Pinocchio is not installed: pip install pin") from exc
    return pin


class FetchModel:
    """Kinematics of the Fetch (Pinocchio), one value per joint in the public API.

    Build it with ``FetchModel()`` (~2 ms once the URDF string is cached) or share
    ``FetchModel.default()``.
    Pinocchio ``Data`` is kept per thread, so one model may serve several threads.
    """

    _default: FetchModel | None = None
    _default_lock = threading.Lock()

    def __init__(self, urdf: str | None = None, description: RobotDescription = FETCH):
        pin = _import_pin()
        self._pin = pin
        self.description = description
        if urdf is None:
            from .urdf import fetch_urdf

            urdf = fetch_urdf()
        try:
            self.model = pin.buildModelFromXML(urdf)
        except Exception as exc:  # Pinocchio raises plain RuntimeError / ValueError
            raise RobotModelError(f"cannot build the Pinocchio model from the URDF: {exc}") from exc
        self._local = threading.local()

        self.arm_joints: tuple[str, ...] = ARM_JOINTS
        self.joint_names: tuple[str, ...] = ACTUATED_JOINTS
        self.torso_joint: str = TORSO_JOINT
        self.head_joints: tuple[str, ...] = HEAD_JOINTS

        # joint name -> (idx_q, nq, idx_v); nq == 2 means (cos, sin)
        self._jq: dict[str, tuple[int, int, int]] = {}
        for name in self.joint_names:
            if not self.model.existJointName(name):
                raise RobotModelError(f"URDF has no joint {name!r}")
            jid = self.model.getJointId(name)
            jm = self.model.joints[jid]
            if jm.nv != 1 or jm.nq not in (1, 2):
                raise RobotModelError(f"joint {name!r}: unsupported Pinocchio joint {jm.shortname()}")
            self._jq[name] = (jm.idx_q, jm.nq, jm.idx_v)

        joints = {n: description.joint(n) for n in self.joint_names}
        self.lower: dict[str, float] = {n: j.planning_lower for n, j in joints.items()}
        self.upper: dict[str, float] = {n: j.planning_upper for n, j in joints.items()}
        self.velocity_limit: dict[str, float] = {n: float(j.velocity) for n, j in joints.items()}
        self.effort_limit: dict[str, float] = {n: float(j.effort) for n, j in joints.items()}
        self.continuous_joints: tuple[str, ...] = tuple(
            n for n, j in joints.items() if j.type == "continuous")
        self.arm_lower = np.array([self.lower[n] for n in ARM_JOINTS])
        self.arm_upper = np.array([self.upper[n] for n in ARM_JOINTS])
        self.arm_velocity_limit = np.array([self.velocity_limit[n] for n in ARM_JOINTS])
        self.torso_lower = self.lower[TORSO_JOINT]
        self.torso_upper = self.upper[TORSO_JOINT]
        for a in (self.arm_lower, self.arm_upper, self.arm_velocity_limit):
            a.flags.writeable = False

        # frames: every link of the description (and every joint frame Pinocchio adds)
        self.link_names: tuple[str, ...] = tuple(link.name for link in description.links)
        self._frame_ids: dict[str, int] = {f.name: i for i, f in enumerate(self.model.frames)
                                           if f.name != "universe"}

        # index arrays of the arm's angles in Pinocchio's q, for the fast arm_* paths
        arm_q = [self._jq[n] for n in ARM_JOINTS]
        self._arm_lin = np.array([k for k, (_, nq, _) in enumerate(arm_q) if nq == 1])
        self._arm_lin_q = np.array([iq for iq, nq, _ in arm_q if nq == 1])
        self._arm_cs = np.array([k for k, (_, nq, _) in enumerate(arm_q) if nq == 2])
        self._arm_cs_q = np.array([iq for iq, nq, _ in arm_q if nq == 2])
        self._arm_v = np.array([iv for _, _, iv in arm_q])
        self._arm_torso_v = np.append(self._arm_v, self._jq[TORSO_JOINT][2])
        self._torso_q = self._jq[TORSO_JOINT][0]
        self._q_neutral = self.to_pin_q(_NEUTRAL, _base=pin.neutral(self.model))
        self._q_neutral.flags.writeable = False

    # ------------------------------------------------------------------ construction

    @classmethod
    def default(cls) -> FetchModel:
        """A shared model of the project's URDF, built on first use."""
        with cls._default_lock:
            if cls._default is None:
                cls._default = cls()
            return cls._default

    @property
    def data(self):
        """This thread's Pinocchio ``Data``."""
        d = getattr(self._local, "data", None)
        if d is None:
            d = self._local.data = self.model.createData()
        return d

    # ------------------------------------------------------------------ names and configs

    @property
    def frames(self) -> tuple[str, ...]:
        """Every frame name ``fk`` accepts (links first, then Pinocchio's joint frames)."""
        extra = tuple(n for n in self._frame_ids if n not in self.link_names)
        return self.link_names + extra

    def neutral_config(self) -> dict[str, float]:
        """A valid, sphere-collision-free configuration (see ``_NEUTRAL``), a fresh dict."""
        return dict(_NEUTRAL)

    def frame_id(self, frame: str) -> int:
        """Pinocchio frame index of ``frame``; RobotModelError naming it when unknown."""
        try:
            return self._frame_ids[frame]
        except (KeyError, TypeError):
            raise RobotModelError(
                f"unknown frame {frame!r} in the Fetch model; known links: {', '.join(self.link_names)}"
            ) from None

    def check_config(self, config: Mapping[str, float]) -> None:
        """Raise RobotModelError naming any joint of ``config`` the model does not have."""
        unknown = [n for n in config if n not in self._jq]
        if unknown:
            raise RobotModelError(
                f"unknown joint name(s) {unknown}; actuated joints: {', '.join(self.joint_names)}")

    def to_pin_q(self, config: Mapping[str, float], _base: np.ndarray | None = None) -> np.ndarray:
        """Pinocchio configuration vector of ``config`` (missing joints take the neutral value)."""
        self.check_config(config)
        q = np.array(self._q_neutral if _base is None else _base, dtype=np.float64)
        for name, value in config.items():
            value = float(value)
            if not np.isfinite(value):
                raise InputError(f"joint {name!r}: value must be finite, got {value}")
            iq, nq, _ = self._jq[name]
            if nq == 1:
                q[iq] = value
            else:
                q[iq], q[iq + 1] = np.cos(value), np.sin(value)
        return q

    def from_pin_q(self, q: np.ndarray) -> dict[str, float]:
        """Joint values of a Pinocchio vector (continuous joints come back in (-π, π])."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.model.nq,):
            raise InputError(f"q: expected shape ({self.model.nq},), got {q.shape}")
        out = {}
        for name, (iq, nq, _) in self._jq.items():
            out[name] = float(q[iq]) if nq == 1 else float(np.arctan2(q[iq + 1], q[iq]))
        return out

    def arm_config(self, q_arm, torso: float = 0.0) -> dict[str, float]:
        """Neutral configuration with the arm at ``q_arm`` (7,) and the torso at ``torso`` [m]."""
        q_arm = self._arm_vector(q_arm)
        config = self.neutral_config()
        config.update(zip(ARM_JOINTS, q_arm.tolist()))
        config[TORSO_JOINT] = float(torso)
        return config

    def within_limits(self, config: Mapping[str, float], tol: float = 1e-9) -> bool:
        """True when every joint of ``config`` is inside its planning bounds (± tol)."""
        self.check_config(config)
        return all(self.lower[n] - tol <= float(v) <= self.upper[n] + tol for n, v in config.items())

    # ------------------------------------------------------------------ forward kinematics

    def fk(self, config: Mapping[str, float], frame: str) -> np.ndarray:
        """T_bf (4, 4): pose of ``frame`` in base_link for ``config`` (missing joints: neutral)."""
        fid = self.frame_id(frame)
        pin, m, d = self._pin, self.model, self.data
        pin.forwardKinematics(m, d, self.to_pin_q(config))
        return pin.updateFramePlacement(m, d, fid).homogeneous.copy()

    def frame_poses(self, config: Mapping[str, float], frames: Iterable[str]) -> np.ndarray:
        """Poses (n, 4, 4) of several frames in base_link from one forward-kinematics pass."""
        fids = [self.frame_id(f) for f in frames]
        return self._frame_poses_q(self.to_pin_q(config), fids)

    def _frame_poses_q(self, q: np.ndarray, fids: Sequence[int]) -> np.ndarray:
        pin, m, d = self._pin, self.model, self.data
        pin.forwardKinematics(m, d, q)
        out = np.empty((len(fids), 4, 4))
        for k, fid in enumerate(fids):
            out[k] = pin.updateFramePlacement(m, d, fid).homogeneous
        return out

    def _arm_vector(self, q_arm) -> np.ndarray:
        q_arm = np.asarray(q_arm, dtype=np.float64)
        if q_arm.shape != (7,):
            raise InputError(f"q_arm: expected 7 arm joint values {ARM_JOINTS}, got shape {q_arm.shape}")
        if not np.all(np.isfinite(q_arm)):
            raise InputError(f"q_arm: values must be finite, got {q_arm}")
        return q_arm

    def arm_pin_q(self, q_arm, torso: float = 0.0) -> np.ndarray:
        """Pinocchio q with the arm at ``q_arm``, the torso at ``torso``, the rest neutral."""
        q_arm = self._arm_vector(q_arm)
        q = self._q_neutral.copy()
        q[self._arm_lin_q] = q_arm[self._arm_lin]
        a = q_arm[self._arm_cs]
        q[self._arm_cs_q] = np.cos(a)
        q[self._arm_cs_q + 1] = np.sin(a)
        q[self._torso_q] = float(torso)
        return q

    def arm_fk(self, q_arm, torso: float = 0.0, frame: str = EE_FRAME) -> np.ndarray:
        """T_bf (4, 4) of ``frame`` (default gripper_link: T_be) for arm angles ``q_arm`` (7,)."""
        fid = self.frame_id(frame)
        pin, m, d = self._pin, self.model, self.data
        pin.forwardKinematics(m, d, self.arm_pin_q(q_arm, torso))
        return pin.updateFramePlacement(m, d, fid).homogeneous.copy()

    def arm_jacobian(self, q_arm, torso: float = 0.0, with_torso: bool = False,
                     frame: str = EE_FRAME) -> np.ndarray:
        """World-aligned Jacobian of ``frame`` in base_link: (6, 7), or (6, 8) with the torso.

        Rows: linear velocity of the frame origin (3), then angular velocity (3), both in
        base_link axes. Columns: the 7 arm joints in DESIGN.md §3 order, then torso_lift_joint.
        """
        return self.arm_fk_jacobian(q_arm, torso, with_torso, frame)[1]

    def arm_fk_jacobian(self, q_arm, torso: float = 0.0, with_torso: bool = False,
                        frame: str = EE_FRAME) -> tuple[np.ndarray, np.ndarray]:
        """``(T_bf, J)`` from one kinematics pass (see :meth:`arm_fk`, :meth:`arm_jacobian`)."""
        fid = self.frame_id(frame)
        pin, m, d = self._pin, self.model, self.data
        J = pin.computeFrameJacobian(m, d, self.arm_pin_q(q_arm, torso), fid,
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        T = pin.updateFramePlacement(m, d, fid).homogeneous.copy()
        cols = self._arm_torso_v if with_torso else self._arm_v
        return T, J[:, cols]

    def camera_pose(self, torso: float = 0.0, head_pan: float = 0.0, head_tilt: float = 0.0) -> np.ndarray:
        """T_bc (4, 4): head_camera_rgb_optical_frame in base_link (x right, y down, z forward)."""
        return self.fk({TORSO_JOINT: torso, "head_pan_joint": head_pan, "head_tilt_joint": head_tilt},
                       CAMERA_FRAME)

    def __repr__(self) -> str:
        return (f"FetchModel(base={BASE_FRAME!r}, {len(self.joint_names)} actuated joints, "
                f"{len(self.link_names)} links, pinocchio nq={self.model.nq} nv={self.model.nv})")
