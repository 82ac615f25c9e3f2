"""Damped least-squares inverse kinematics of the Fetch arm (gripper_link in base_link).

One iteration, with the pose error of the target ``T_be*`` expressed in base_link axes,

.. math::  e = \\begin{bmatrix} p^* - p(q) \\\\ \\log(R^* R(q)^\\top)^\\vee \\end{bmatrix},
           \\qquad
           \\Delta q = (J^\\top W J + \\lambda I)^{-1} J^\\top W e ,

``J`` the world-aligned Jacobian (:meth:`FetchModel.arm_jacobian`, rows v then ω, which is the
derivative of this ``e`` to first order), ``W = diag(1, 1, 1, w_rot², w_rot², w_rot²)`` and a
Levenberg–Marquardt damping ``λ`` that shrinks after a step that lowers ``‖W^{1/2} e‖`` and
grows after one that does not (the step is then rejected). Steps are capped at ``max_step``
[rad] and every iterate is clamped to the planning bounds (``FetchModel.arm_lower/upper``,
±2π for the continuous joints; torso ``[0, 0.386]`` m), so the answer always respects them.

Restarts: when the seed does not converge, ``restarts`` more tries start from uniformly
random configurations (continuous joints in [-π, π]); the best try is returned.

Used to check reachability of synthetic scenes and as the DITTO-style baseline, per-waypoint
IK seeded from the previous waypoint (:func:`solve_ik_trajectory`).
"""
from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..errors import InputError
from ..geometry import check_rigid, pose_error
from .model import FetchModel

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IKResult:
    """Outcome of one IK solve. ``q`` (7,) arm angles [rad], ``torso`` [m].

    ``success``: ``pos_err <= tol_pos`` and ``rot_err <= tol_rot``; ``pos_err`` [m] and
    ``rot_err`` [rad] are the final errors (translation distance, geodesic angle);
    ``iterations`` counts every iteration of every try; ``tries`` the starts used (1 = seed only).
    """

    q: np.ndarray
    torso: float
    success: bool
    pos_err: float
    rot_err: float
    iterations: int
    tries: int = 1


@dataclass(frozen=True)
class IKTrajectoryResult:
    """Per-waypoint IK of a pose sequence: arrays of N rows, plus the single results."""

    q: np.ndarray  # (N, 7) [rad]
    torso: np.ndarray  # (N,) [m]
    success: np.ndarray  # (N,) bool
    pos_err: np.ndarray  # (N,) [m]
    rot_err: np.ndarray  # (N,) [rad]
    iterations: np.ndarray  # (N,) int
    results: tuple[IKResult, ...]

    @property
    def all_success(self) -> bool:
        return bool(np.all(self.success))

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.success)) if len(self.success) else 1.0


def _pose_residual(T_target: np.ndarray, T: np.ndarray) -> np.ndarray:
    e = np.empty(6)
    e[:3] = T_target[:3, 3] - T[:3, 3]
    e[3:] = pin.log3(T_target[:3, :3] @ T[:3, :3].T)
    return e


def _solve_from(robot: FetchModel, T_target, q, torso, with_torso, max_iters, tol_pos, tol_rot,
                w_rot, max_step, lo, hi):
    """One Levenberg–Marquardt run from ``x = [q, (torso)]``; returns (x, pos_err, rot_err, iters)."""
    n = len(lo)
    x = np.clip(np.append(q, torso) if with_torso else np.array(q, dtype=np.float64), lo, hi)
    w = np.array([1.0, 1.0, 1.0, w_rot, w_rot, w_rot])

    def evaluate(x):
        t = x[7] if with_torso else torso
        T, J = robot.arm_fk_jacobian(x[:7], t, with_torso)
        return T, J, _pose_residual(T_target, T)

    T, J, e = evaluate(x)
    cost = float(np.sum((w * e) ** 2))
    lam = 1e-3
    it = 0
    for it in range(1, max_iters + 1):
        if np.linalg.norm(e[:3]) <= tol_pos and np.linalg.norm(e[3:]) <= tol_rot:
            it -= 1
            break
        Jw = J * w[:, None]
        H = Jw.T @ Jw
        g = Jw.T @ (w * e)
        dx = np.linalg.solve(H + lam * (np.diag(np.diag(H)) + 1e-6 * np.eye(n)), g)
        big = np.abs(dx).max()
        if big > max_step:
            dx *= max_step / big
        x_new = np.clip(x + dx, lo, hi)
        T_new, J_new, e_new = evaluate(x_new)
        cost_new = float(np.sum((w * e_new) ** 2))
        if cost_new < cost:
            x, T, J, e, cost = x_new, T_new, J_new, e_new, cost_new
            lam = max(lam / 3.0, 1e-9)
        else:
            lam = min(lam * 5.0, 1e6)
            if lam >= 1e6:
                break
    pos_err, rot_err = pose_error(T_target, T)
    return x, float(pos_err), float(rot_err), it


def solve_ik(robot: FetchModel, T_be_target, q0_arm, torso: float = 0.0, *,
             with_torso: bool = False, max_iters: int = 200, tol_pos: float = 1e-4,
             tol_rot: float = 1e-3, restarts: int = 0, rng: np.random.Generator | int | None = None,
             w_rot: float = 0.5, max_step: float = 0.5) -> IKResult:
    """IK of gripper_link: arm angles (and torso, when ``with_torso``) that reach ``T_be_target``.

    Parameters
    ----------
    T_be_target : (4, 4) target pose of gripper_link in base_link.
    q0_arm : (7,) seed [rad], DESIGN.md §3 order.
    torso : torso height [m]; fixed, or the seed when ``with_torso``.
    tol_pos, tol_rot : success thresholds [m], [rad].
    restarts : extra tries from random configurations when the seed fails.
    w_rot : weight of rotation error against position error [m / rad].
    max_step : largest joint change per iteration [rad] (or [m] for the torso).

    Returns an :class:`IKResult`; ``success`` is False (no exception) when the target was not
    reached within the tolerances, with the best configuration found.
    """
    T_target = check_rigid(T_be_target, "T_be_target")
    if T_target.shape != (4, 4):
        raise InputError(f"T_be_target: expected one pose (4, 4), got {T_target.shape}")
    q0 = robot._arm_vector(q0_arm)
    if max_iters < 1 or restarts < 0:
        raise InputError(f"max_iters must be >= 1 and restarts >= 0 (got {max_iters}, {restarts})")
    torso = float(torso)
    if not robot.torso_lower <= torso <= robot.torso_upper:
        raise InputError(f"torso: {torso} m outside [{robot.torso_lower}, {robot.torso_upper}]")
    lo, hi = robot.arm_lower, robot.arm_upper
    if with_torso:
        lo, hi = np.append(lo, robot.torso_lower), np.append(hi, robot.torso_upper)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    sample_lo = np.maximum(robot.arm_lower, -np.pi)
    sample_hi = np.minimum(robot.arm_upper, np.pi)

    best = None
    total = 0
    tries = 0
    for attempt in range(restarts + 1):
        tries += 1
        seed = q0 if attempt == 0 else gen.uniform(sample_lo, sample_hi)
        seed_torso = torso if attempt == 0 or not with_torso else gen.uniform(robot.torso_lower,
                                                                               robot.torso_upper)
        x, pe, re, it = _solve_from(robot, T_target, seed, seed_torso, with_torso, max_iters,
                                    tol_pos, tol_rot, w_rot, max_step, lo, hi)
        total += it
        ok = pe <= tol_pos and re <= tol_rot
        score = pe + w_rot * re
        if best is None or ok or score < best[0]:
            best = (score, x, pe, re, ok)
        if ok:
            break
    _, x, pe, re, ok = best
    q = x[:7].copy()
    q.flags.writeable = False
    t = float(x[7]) if with_torso else torso
    if not ok:
        log.debug("IK failed after %d tries: pos_err %.2e m, rot_err %.2e rad", tries, pe, re)
    return IKResult(q=q, torso=t, success=bool(ok), pos_err=pe, rot_err=re, iterations=total,
                    tries=tries)


def solve_ik_trajectory(robot: FetchModel, T_be_seq: Sequence[np.ndarray] | np.ndarray, q0_arm,
                        torso: float = 0.0, *, with_torso: bool = False, restarts: int = 0,
                        **kwargs) -> IKTrajectoryResult:
    """Per-waypoint IK of ``T_be_seq`` (N, 4, 4), each solve seeded from the previous answer.

    The first waypoint is seeded from ``q0_arm`` (and ``torso``); waypoint i from the solution
    of waypoint i-1, successful or not (the DITTO-style baseline). ``restarts`` applies to every
    waypoint but random restarts break continuity, so the default is 0. Other keyword arguments
    go to :func:`solve_ik`.
    """
    T_seq = check_rigid(T_be_seq, "T_be_seq")
    if T_seq.ndim != 3:
        raise InputError(f"T_be_seq: expected shape (N, 4, 4), got {T_seq.shape}")
    q = robot._arm_vector(q0_arm)
    t = float(torso)
    results = []
    for T in T_seq:
        res = solve_ik(robot, T, q, t, with_torso=with_torso, restarts=restarts, **kwargs)
        results.append(res)
        q, t = res.q, res.torso
    n = len(results)
    return IKTrajectoryResult(
        q=np.array([r.q for r in results]).reshape(n, 7),
        torso=np.array([r.torso for r in results]),
        success=np.array([r.success for r in results], dtype=bool),
        pos_err=np.array([r.pos_err for r in results]),
        rot_err=np.array([r.rot_err for r in results]),
        iterations=np.array([r.iterations for r in results], dtype=np.int64),
        results=tuple(results),
    )
