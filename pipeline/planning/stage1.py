"""Stage I: the base pose (x, y, θ) jointly with N arm configurations (HRT1, Stage I objective).

With N reference poses T_k sampled uniformly along the (refined) trajectory, in the current
base frame {b}, and the new base {x} at T_bx = planar(x, y, θ):

.. math::

    \\min_{x, y, \\theta, q_1..q_N}\\ \\lambda_{effort} \\lVert (x, y, \\theta) \\rVert^2
      + \\lambda_{goal} \\sum_{k=1}^{N} c_{goal}(T_{bx} FK(q_k), T_k)
      \\quad \\text{s.t.}\\ x_{min} \\le (x, y) \\le x_{max},\\ -\\pi \\le \\theta \\le \\pi,
      \\ q_{min} \\le q_k \\le q_{max},

λ_effort = 0.01, λ_goal = 1. Bounds x_min, x_max: the scene cloud's xy extent in {b}, widened by
``bounds_margin`` (the base stays where the camera has seen the scene). Ours, added: a hinge on
the base footprint's clearance to the scene's non-floor points (a circle of ``base_radius``),
so the chosen base is not inside the table.

Solver (ours): Levenberg–Marquardt on the residuals (dense normal equations, 3 + 7N unknowns),
bounds by projection, from several starts (the current pose, and poses facing the samples'
centroid at a comfortable reach), keeping the lowest cost. The arm configurations of each start
come from damped least-squares IK of the samples, seeded in turn.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import planar_T
from .config import Stage1Config
from .costs import GoalModel
from .kinematics import ArmKinematics
from .metrics import per_pose_errors
from .result import PlanStatus, SolverStats, Stage1Result
from .stage2 import ik_point

_EZ = np.array([0.0, 0.0, 1.0])
REACH = 0.75  # [m] horizontal distance base -> gripper of a comfortable Fetch arm pose
SCREEN_ITERATIONS = 12  # [-] iterations each start gets before the best one is continued


class _BaseProblem:
    def __init__(self, kin, goal, T_ref, lower, upper, cfg: Stage1Config, points_b):
        self.kin, self.goal, self.cfg = kin, goal, cfg
        self.f_ref = goal.features(T_ref)
        self.T_ref = T_ref
        self.N, self.n = len(T_ref), kin.n
        self.lower, self.upper = lower, upper
        self.tree = None
        if points_b is not None and len(points_b):
            P = points_b[(points_b[:, 2] > cfg.floor_z) & (points_b[:, 2] < 2.0)]
            lo, hi = points_b[:, :2].min(0), points_b[:, :2].max(0)
            self.box = (lo - cfg.bounds_margin, hi + cfg.bounds_margin)
            if len(P):
                self.tree = cKDTree(P[:, :2])
                self.P2 = P[:, :2]
        else:
            c = T_ref[:, :2, 3].mean(0)
            self.box = (c - 2.0, c + 2.0)  # no scene: only keep the base near the task
        self.box = (np.minimum(self.box[0], 0.0), np.maximum(self.box[1], 0.0))

    def project(self, z):
        z = z.copy()
        z[:2] = np.clip(z[:2], self.box[0], self.box[1])
        z[2] = np.clip(z[2], -np.pi, np.pi)
        Q = np.clip(z[3:].reshape(self.N, self.n), self.lower, self.upper)
        z[3:] = Q.ravel()
        return z

    def evaluate(self, z):
        cfg, N, n = self.cfg, self.N, self.n
        base, Q = z[:3], z[3:].reshape(N, n)
        A = planar_T(*base)
        Tx, Jx = self.kin.fk_jac(Q)
        Tb = A[None] @ Tx
        RA = A[:3, :3]
        Jb = np.concatenate([RA @ Jx[:, :3], RA @ Jx[:, 3:]], axis=1)
        r, Jq = self.goal.residual_jac(Tb, Jb, self.f_ref)  # (N, 12), (N, 12, n)
        w = self.goal.weights
        pc = Tb[:, :3, :3] @ self.goal.centroid + Tb[:, :3, 3]
        Ru = Tb[:, :3, :3] @ self.goal.axes
        Jbase = np.zeros((N, 12, 3))
        Jbase[:, 0, 0] = w[0]
        Jbase[:, 1, 1] = w[0]
        Jbase[:, 0:3, 2] = w[0] * np.cross(_EZ, pc - A[:3, 3])
        for k in range(3):
            Jbase[:, 3 + 3 * k:6 + 3 * k, 2] = w[1 + k] * np.cross(_EZ, Ru[:, :, k])
        lg, le = cfg.lambda_goal, cfg.lambda_effort
        cost = lg * float(np.sum(r * r)) + le * float(base @ base)
        # arrow-structured normal equations: base block, base-arm coupling, per-sample blocks
        Hbb = lg * np.einsum("kri,krj->ij", Jbase, Jbase) + le * np.eye(3)
        gb = lg * np.einsum("kri,kr->i", Jbase, r) + le * base
        Hqq = lg * np.einsum("kri,krj->kij", Jq, Jq)
        Hbq = lg * np.einsum("kri,krj->kij", Jbase, Jq)  # (N, 3, n)
        gq = lg * np.einsum("kri,kr->ki", Jq, r)
        if self.tree is not None:
            rad = cfg.base_radius + cfg.base_clearance
            d, i = self.tree.query(base[:2], k=1, distance_upper_bound=rad)
            if np.isfinite(d):
                h = rad - d
                u = (base[:2] - self.P2[i]) / max(d, 1e-9)
                jrow = np.zeros(3)
                jrow[:2] = -u
                cost += cfg.lambda_footprint * h * h
                Hbb = Hbb + cfg.lambda_footprint * np.outer(jrow, jrow)
                gb = gb + cfg.lambda_footprint * jrow * h
        return cost, (Hbb, Hbq, Hqq), (gb, gq)

    @staticmethod
    def step(H, g, mu):
        """Damped Gauss–Newton step by the Schur complement on the base block (no dense solve:
        small dense LAPACK calls thrash under a busy thread pool)."""
        Hbb, Hbq, Hqq = H
        gb, gq = g
        n = Hqq.shape[1]
        idx = np.arange(n)
        Hqq_d = Hqq.copy()
        Hqq_d[:, idx, idx] += mu * (Hqq[:, idx, idx] + 1e-9) + 1e-12
        Hbb_d = Hbb + np.diag(mu * (np.diag(Hbb) + 1e-9) + 1e-12)
        rhs = np.concatenate([np.swapaxes(Hbq, 1, 2), gq[:, :, None]], axis=2)  # (N, n, 4)
        X = np.linalg.solve(Hqq_d, rhs)
        S = Hbb_d - np.einsum("kij,kjl->il", Hbq, X[:, :, :3])
        rb = gb - np.einsum("kij,kj->i", Hbq, X[:, :, 3])
        db = np.linalg.solve(S, rb)
        dq = X[:, :, 3] - X[:, :, :3] @ db
        return -np.concatenate([db, dq.ravel()])

    def solve(self, z0, max_it):
        z = self.project(z0)
        cost, H, g = self.evaluate(z)
        mu, it, converged = 1e-3, 0, False
        while it < max_it:
            it += 1
            try:
                step = self.step(H, g, mu)
            except np.linalg.LinAlgError:
                mu *= 10
                continue
            zn = self.project(z + step)
            cn, Hn, gn = self.evaluate(zn)
            if cn < cost:
                rel = (cost - cn) / max(cost, 1e-300)
                z, cost, H, g = zn, cn, Hn, gn
                mu = max(mu * 0.2, 1e-10)
                if rel < self.cfg.tol or np.max(np.abs(step)) < 1e-9:
                    converged = True
                    break
            else:
                mu *= 8.0
                if mu > 1e8:
                    converged = True
                    break
        return z, cost, it, converged


def solve_stage1(kin: ArmKinematics, goal: GoalModel, T_be_ref: np.ndarray, q_start: np.ndarray,
                 lower, upper, cfg: Stage1Config = Stage1Config(), points_b=None) -> Stage1Result:
    """Choose the base pose for the reference T_be_ref (K, 4, 4) given in the current base {b}."""
    t0 = time.perf_counter()
    K = len(T_be_ref)
    idx = np.unique(np.round(np.linspace(0, K - 1, min(cfg.n_samples, K))).astype(int))
    T_s = np.asarray(T_be_ref)[idx]
    prob = _BaseProblem(kin, goal, T_s, np.asarray(lower), np.asarray(upper), cfg, points_b)
    c = T_s[:, :2, 3].mean(0)
    heading = float(np.arctan2(c[1], c[0]))
    starts = [np.zeros(3)]
    for dth in (0.0, 0.6, -0.6):
        th = heading + dth
        starts.append(np.array([c[0] - REACH * np.cos(th), c[1] - REACH * np.sin(th), heading]))
    starts = starts[: cfg.n_starts]
    # every start gets a short budget; the best one then runs to convergence
    cands = []
    total_it = 0
    for b0 in starts:
        A_inv = np.linalg.inv(planar_T(*b0))
        Q0 = np.zeros((len(idx), kin.n))
        q = np.clip(q_start, lower, upper)
        for k in range(len(idx)):
            q = ik_point(kin, goal, A_inv @ T_s[k], q, lower, upper, iters=10, tol=1e-2,
                         good=goal.m * 1e-6)
            Q0[k] = q
        z, cost, it, conv = prob.solve(np.concatenate([b0, Q0.ravel()]), SCREEN_ITERATIONS)
        total_it += it
        cands.append((cost, z, conv))
    cost, z, conv = min(cands, key=lambda c: c[0])
    if not conv:
        z, cost, it, conv = prob.solve(z, max(1, cfg.max_iterations - SCREEN_ITERATIONS))
        total_it += it
    base = z[:3]
    Q = z[3:].reshape(len(idx), kin.n)
    T_bx = planar_T(*base)
    et, er = per_pose_errors(T_bx[None] @ kin.fk(Q), T_s)
    stats = SolverStats(iterations=total_it, seconds=time.perf_counter() - t0, cost=float(cost),
                        converged=bool(conv), message=f"{len(starts)} starts")
    return Stage1Result(status=PlanStatus.SUCCESS if conv else PlanStatus.MAX_ITERATIONS,
                        base=base.copy(), T_bx=T_bx, sample_indices=idx, q_samples=Q,
                        trans_err=et, rot_err=er, stats=stats, starts=len(starts))
