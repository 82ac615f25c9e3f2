"""Symbolic forward kinematics of the Fetch arm for CasADi optimisers.

The pip ``pin`` wheel has no ``pinocchio.casadi``, so the kinematic chain is rebuilt here from
the Pinocchio model itself: for every joint ``k`` on the way from the root to a frame,

.. math::  T_{0k} = T_{0,\\lambda(k)} \\; M_k \\; X_k(q_k) ,\\qquad
           T_{0f} = T_{0,j(f)} \\; F_f ,

with ``M_k = model.jointPlacements[k]``, ``F_f = model.frames[f].placement`` and ``X_k`` the
joint's motion: a rotation by ``q_k`` about the unit axis ``a`` (Rodrigues,
``R = I + sin q [a]× + (1 − cos q) [a]×²``) or a translation ``q_k a``. The axis ``a`` and the
joint kind are read from the joint's motion subspace ``S`` (Pinocchio's ``data.joints[k].S``),
so aligned, unaligned and unbounded (continuous) joints are handled alike; continuous joints
take one angle here, like in the rest of the public API.

Jacobians are world-aligned like :meth:`FetchModel.arm_jacobian`: rows ``∂p/∂q`` then ``ω``
with ``[ω_k]× = (∂R/∂q_k) Rᵀ``.

Inputs ``q``: the 7 arm joints in DESIGN.md §3 order, then the torso when ``with_torso`` (8).
Without ``with_torso``, the torso is the constant ``torso`` (default 0). Joints on the chain
that are neither arm nor torso (the finger slides) take constant values from ``fixed``
(default: the model's neutral configuration).
"""
from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import casadi as ca
import numpy as np

from ..errors import RobotModelError
from .collision import ARM_LINKS, sphere_set
from .description import ARM_JOINTS, EE_FRAME, TORSO_JOINT
from .model import FetchModel

log = logging.getLogger(__name__)


class _Chain:
    """Symbolic joint placements ``oMi`` of a Pinocchio model, built lazily and shared."""

    def __init__(self, robot: FetchModel, q: ca.SX, variables: Sequence[str],
                 fixed: Mapping[str, float]):
        import pinocchio as pin

        self.robot = robot
        self.m = robot.model
        data = self.m.createData()
        pin.forwardKinematics(self.m, data, pin.neutral(self.m))
        self.S = [np.array(data.joints[k].S).reshape(6, -1) for k in range(self.m.njoints)]
        self.var_of = {self.m.getJointId(n): i for i, n in enumerate(variables)}
        self.fixed = dict(fixed)
        self.q = q
        self.oMi: dict[int, ca.SX] = {0: ca.SX.eye(4)}

    def joint_value(self, jid: int):
        if jid in self.var_of:
            return self.q[self.var_of[jid]]
        name = self.m.names[jid]
        if name not in self.fixed:
            raise RobotModelError(f"joint {name!r} is on the chain but has no value (pass it in 'fixed')")
        return float(self.fixed[name])

    def motion(self, jid: int, value) -> ca.SX:
        S = self.S[jid]
        if S.shape[1] != 1:
            raise RobotModelError(f"joint {self.m.names[jid]!r}: only 1-dof joints are supported")
        lin, ang = S[:3, 0], S[3:, 0]
        X = ca.SX.eye(4)
        if np.linalg.norm(ang) > 0.5 and np.linalg.norm(lin) < 1e-12:  # revolute
            a = ang / np.linalg.norm(ang)
            K = ca.SX(np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]]))
            R = ca.SX.eye(3) + ca.sin(value) * K + (1.0 - ca.cos(value)) * (K @ K)
            X[:3, :3] = R
        elif np.linalg.norm(lin) > 0.5 and np.linalg.norm(ang) < 1e-12:  # prismatic
            a = lin / np.linalg.norm(lin)
            X[:3, 3] = value * ca.SX(a)
        else:
            raise RobotModelError(f"joint {self.m.names[jid]!r}: neither revolute nor prismatic")
        return X

    def joint_pose(self, jid: int) -> ca.SX:
        if jid not in self.oMi:
            parent = self.m.parents[jid]
            M = ca.SX(self.m.jointPlacements[jid].homogeneous)
            self.oMi[jid] = self.joint_pose(parent) @ M @ self.motion(jid, self.joint_value(jid))
        return self.oMi[jid]

    def frame_pose(self, frame: str) -> ca.SX:
        fid = self.robot.frame_id(frame)
        f = self.m.frames[fid]
        return self.joint_pose(f.parentJoint) @ ca.SX(f.placement.homogeneous)


def _setup(model, with_torso: bool, torso: float, fixed: Mapping[str, float] | None):
    robot = model if isinstance(model, FetchModel) else None
    if robot is None:
        raise RobotModelError(f"expected a FetchModel, got {type(model).__name__}")
    variables = list(ARM_JOINTS) + ([TORSO_JOINT] if with_torso else [])
    consts = robot.neutral_config()
    consts[TORSO_JOINT] = float(torso)
    if fixed:
        robot.check_config(fixed)
        consts.update({k: float(v) for k, v in fixed.items()})
    q = ca.SX.sym("q", len(variables))
    return _Chain(robot, q, variables, consts), q


def casadi_arm_fk(model: FetchModel, frame: str = EE_FRAME, with_torso: bool = False,
                  torso: float = 0.0, fixed: Mapping[str, float] | None = None) -> ca.Function:
    """CasADi ``Function`` q -> (T (4x4), p (3), R (3x3)) of ``frame`` in base_link.

    ``T, p, R = f(q)`` (numeric DM or symbolic MX/SX, whatever ``q`` is), or by name:
    ``f(q=q)["p"]``; ``q`` is (7,) or (8,) with ``with_torso``.
    """
    chain, q = _setup(model, with_torso, torso, fixed)
    T = chain.frame_pose(frame)
    return ca.Function(f"fk_{frame}", [q], [T, T[:3, 3], T[:3, :3]], ["q"], ["T", "p", "R"])


def _geometric_jacobian(T: ca.SX, q: ca.SX) -> ca.SX:
    p, R = T[:3, 3], T[:3, :3]
    Jp = ca.jacobian(p, q)
    dR = ca.jacobian(ca.vec(R), q)  # column-major vec: dR[:, k] = vec(∂R/∂q_k)
    cols = []
    for k in range(q.numel()):
        W = ca.reshape(dR[:, k], 3, 3) @ R.T
        cols.append(ca.vertcat(W[2, 1], W[0, 2], W[1, 0]))
    return ca.vertcat(Jp, ca.horzcat(*cols))


def casadi_arm_jacobian(model: FetchModel, frame: str = EE_FRAME, with_torso: bool = False,
                        torso: float = 0.0, fixed: Mapping[str, float] | None = None) -> ca.Function:
    """CasADi ``Function`` q -> J (6 x n), world-aligned, rows v then ω (see module doc)."""
    chain, q = _setup(model, with_torso, torso, fixed)
    T = chain.frame_pose(frame)
    return ca.Function(f"jac_{frame}", [q], [_geometric_jacobian(T, q)], ["q"], ["J"])


def casadi_sphere_centers(model: FetchModel, links: Sequence[str] = ARM_LINKS,
                          with_torso: bool = False, torso: float = 0.0,
                          fixed: Mapping[str, float] | None = None) -> tuple[ca.Function, np.ndarray]:
    """``(f, radii)``: ``f`` maps q to the (S x 3) base_link centres of the spheres of ``links``.

    Same rows as :func:`pipeline.robot.collision.sphere_set` ``(links)``; ``radii`` is (S,).
    Useful for a planner's collision cost against obstacle spheres or points.
    """
    chain, q = _setup(model, with_torso, torso, fixed)
    spheres = sphere_set(links)
    poses = [chain.frame_pose(link) for link in spheres.links]
    rows = []
    for k, c in zip(spheres.link_index, spheres.centers_local):
        T = poses[int(k)]
        rows.append((T[:3, :3] @ ca.DM(c) + T[:3, 3]).T)
    centers = ca.vertcat(*rows)
    return ca.Function("sphere_centers", [q], [centers], ["q"], ["centers"]), spheres.radii.copy()
