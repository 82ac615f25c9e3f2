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
the clearance of the robot's body to the scene's non-floor points, so the chosen base is not
inside the table: λ_footprint · Σ_s max(0, ρ_s + ``base_clearance`` − d(T_bx c_s))² over the
body's collision spheres (base, torso, head at the plan's torso height; c_s, ρ_s in {x}), so
the base may stand under a table top's overhang as the robot can, where the body is clear of
it. (A flat disc of ``base_radius`` against every point below 2 m, the fallback without the
spheres, kept the base 0.35 m from a table top's edge: the live synthetic scenes that need the
base 0.2 m closer to the table then got a base on the far side of the table.) Ours, added: a
reach-margin hinge
(:class:`ReachModel`, ``lambda_reach`` · Σ_k max(0, d_k − 0.95 · d_max)², d_k the shortest
shoulder-to-wrist distance of sample k from the base, d_max the straight arm's). The paper's
cost alone puts the base at the edge of reach (λ_effort pulls it back until the arm is
straight): there the arm is singular, the noisy poses between the samples are partly out of
reach and Stage II fails (wrist flips, rows left unreached). The hinge is zero wherever the
task is within comfortable reach, so it changes nothing else.

Solver (ours), built so that the answer does not depend on the start and costs a few tens of
milliseconds:

1. **Starts.** The caller's guesses (default: the current pose, x = 0) and analytic placements
   that need no search: the base set back ``REACH`` (a comfortable Fetch reach) from the
   samples' centroid, facing it, for the heading from the current base to the centroid, the
   mean approach direction of the samples, and the first heading ±0.6 rad.
2. **Screening.** The arm configurations of every start come from one *batched*
   damped-least-squares IK of all samples of all starts at once (S·N independent 7-joint
   problems, one vectorised LM iteration for all of them), seeded at q_start; each start's cost
   is then known exactly and the cheapest start is continued.
3. **Joint solve.** Levenberg–Marquardt on the residuals of all 3 + 7N unknowns (the normal
   equations are arrow-shaped: a Schur complement on the base block, N independent 7×7 solves),
   bounds by projection. The cost has a long, curved, nearly flat valley (the base can slide
   while the arm compensates; only λ_effort = 0.01 tilts it), where plain LM crawls with tiny
   steps. So after each joint step the arms are *re-projected* onto the valley floor for the
   new base by two batched IK iterations (variable projection: the step is judged by the cost
   with the arms re-solved), which lets the base take long steps along the valley. It stops on
   a relative decrease below ``tol`` (actual and Gauss–Newton-predicted) or an absolute one
   below ``abs_tol`` (a task reachable from where the robot stands has an optimum of cost ~0,
   approached linearly, where a relative test alone ran the full 100 iterations).
4. **Re-seeding.** A solve that ends unconverged has usually crawled: a sample's arm resting on
   a joint limit cannot follow the base along the valley and blocks it (seen from a start
   1.3 m off: 100 iterations, three times the optimal cost). Those samples are re-solved at the
   reached base from their neighbours' arms and the two standard seeds, the answer on target
   with the fewest joints at a limit is kept, and the solve continues once from there.
"""
from __future__ import annotations

import logging
import time

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import planar_T
from .config import Stage1Config
from .costs import GoalModel
from .kinematics import ArmKinematics
from .metrics import per_pose_errors
from .result import PlanStatus, SolverStats, Stage1Result

log = logging.getLogger(__name__)
_EZ = np.array([0.0, 0.0, 1.0])
REACH = 0.75  # [m] horizontal distance base -> gripper of a comfortable Fetch arm pose
SCREEN_ITERATIONS = 10  # [-] batched IK iterations of the screening of the starts


class ReachModel:
    """Reach margin of the sampled targets from a base pose (ours, Stage I only).

    The Fetch arm's shoulder-lift, elbow and wrist-flex joints have all their link offsets in
    the arm's plane, which contains the shoulder-pan axis. So the distance from the
    shoulder-lift joint to the wrist-flex joint is a function of the elbow angle alone, largest
    (``max_reach`` = upper arm + forearm) with the arm straight, where the arm is singular. For a
    target pose, the wrist-flex point is w = p − ``wrist`` · x_gripper (the wrist-roll axis is
    the gripper's x axis) and the shoulder-lift joint, ``offset`` from the pan axis and aimed at
    w by the pan joint, is at best

        d = sqrt((ρ − offset)² + (w_z − z_shoulder)²),   ρ = horizontal distance pan axis → w,

    away from it: a target with d > max_reach cannot be reached from that base, and one with d
    near it only with an almost straight, singular arm. The reach hinge is
    max(0, d − ``reach_fraction`` · max_reach) per sample; it depends on the base only.
    """

    def __init__(self, pan_xy, offset, z_shoulder, wrist_len, max_reach, W_b, fraction):
        self.pan_xy, self.offset, self.z_shoulder = pan_xy, offset, z_shoulder
        self.W_b, self.limit = W_b, fraction * max_reach
        self.max_reach, self.wrist_len = max_reach, wrist_len

    @classmethod
    def from_kinematics(cls, kin: ArmKinematics, T_ref: np.ndarray, fraction: float) -> ReachModel:
        P = kin.points
        pan_axis = kin.axes[0]
        r1 = P[1] - P[0]
        offset = float(np.linalg.norm(r1 - (r1 @ pan_axis) * pan_axis))
        max_reach = float(np.linalg.norm(P[5] - P[1]))  # arm straight at q = 0
        wrist_len = float(np.linalg.norm(kin.M[:3, 3] - P[5]))
        W_b = T_ref[:, :3, 3] - wrist_len * T_ref[:, :3, 0]
        return cls(P[0, :2].copy(), offset, float(P[1, 2]), wrist_len, max_reach, W_b, fraction)

    def distance(self, base) -> tuple[np.ndarray, np.ndarray]:
        """Shoulder-to-wrist distances d (N,) of the samples from ``base`` and dd/dbase (N, 3)."""
        c, s = np.cos(base[2]), np.sin(base[2])
        Rp = np.array([c * self.pan_xy[0] - s * self.pan_xy[1], s * self.pan_xy[0] + c * self.pan_xy[1]])
        v = self.W_b[:, :2] - (base[:2] + Rp)  # pan axis -> wrist, horizontal, in {b}
        rho = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
        u = v / rho[:, None]
        dz = self.W_b[:, 2] - self.z_shoulder
        d = np.maximum(np.hypot(rho - self.offset, dz), 1e-9)
        drho = np.empty((len(v), 3))
        drho[:, :2] = -u
        drho[:, 2] = -(u[:, 0] * -Rp[1] + u[:, 1] * Rp[0])  # d(R p)/dθ = e_z × R p
        return d, ((rho - self.offset) / d)[:, None] * drho

    def residual(self, base) -> tuple[np.ndarray, np.ndarray]:
        d, J = self.distance(base)
        return d - self.limit, J


class _BaseProblem:
    def __init__(self, kin, goal, T_ref, lower, upper, cfg: Stage1Config, points_b, body=None):
        self.kin, self.goal, self.cfg = kin, goal, cfg
        self.f_ref = goal.features(T_ref)
        self.T_ref = T_ref
        self.N, self.n = len(T_ref), kin.n
        self.lower, self.upper = lower, upper
        self.tree = self.tree3 = None
        if points_b is not None and len(points_b):
            P = points_b[(points_b[:, 2] > cfg.floor_z) & (points_b[:, 2] < 2.0)]
            lo, hi = points_b[:, :2].min(0), points_b[:, :2].max(0)
            self.box = (lo - cfg.bounds_margin, hi + cfg.bounds_margin)
            if len(P) and body is not None:  # the body's spheres against the scene (3D)
                self.body_c, self.body_r = (np.asarray(a, dtype=np.float64) for a in body)
                self.tree3, self.P3 = cKDTree(P), P
            elif len(P):  # fallback: a disc of base_radius against every point (2D)
                self.tree = cKDTree(P[:, :2])
                self.P2 = P[:, :2]
        else:
            c = T_ref[:, :2, 3].mean(0)
            self.box = (c - 2.0, c + 2.0)  # no scene: only keep the base near the task
        self.box = (np.minimum(self.box[0], 0.0), np.maximum(self.box[1], 0.0))
        self.reach = ReachModel.from_kinematics(kin, T_ref, cfg.reach_fraction)

    def project(self, z):
        z = z.copy()
        z[:2] = np.clip(z[:2], self.box[0], self.box[1])
        z[2] = np.clip(z[2], -np.pi, np.pi)
        Q = np.clip(z[3:].reshape(self.N, self.n), self.lower, self.upper)
        z[3:] = Q.ravel()
        return z

    def project_base(self, b):
        b = np.asarray(b, dtype=np.float64).copy()
        b[:2] = np.clip(b[:2], self.box[0], self.box[1])
        b[2] = np.clip(b[2], -np.pi, np.pi)
        return b

    def base_terms(self, base):
        """The base-only part of the cost (λ_effort ‖x‖², the footprint hinge, the reach hinge)
        and its gradient gb (3,) and Gauss–Newton block Hbb (3, 3) (cost = Σ r², g = Jᵀr, H = JᵀJ)."""
        cfg = self.cfg
        le = cfg.lambda_effort
        cost = le * float(base @ base)
        gb = le * base
        Hbb = le * np.eye(3)
        if self.tree3 is not None:
            c, s = np.cos(base[2]), np.sin(base[2])
            Rc = self.body_c @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # R(θ) c_s
            X = Rc + np.array([base[0], base[1], 0.0])
            rad = self.body_r + cfg.base_clearance
            d, i = self.tree3.query(X, k=1, distance_upper_bound=float(rad.max()))
            act = np.isfinite(d) & (d < rad)
            if act.any():
                h = rad[act] - d[act]
                u = (X[act] - self.P3[i[act]]) / np.maximum(d[act], 1e-9)[:, None]
                # dh/d(x, y, θ) = −u · (e_x, e_y, e_z × R c)
                J = -np.stack([u[:, 0], u[:, 1], u[:, 1] * Rc[act, 0] - u[:, 0] * Rc[act, 1]], axis=1)
                cost += cfg.lambda_footprint * float(h @ h)
                Hbb = Hbb + cfg.lambda_footprint * (J.T @ J)
                gb = gb + cfg.lambda_footprint * (J.T @ h)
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
        if cfg.lambda_reach > 0.0:
            h, J = self.reach.residual(base)
            act = h > 0.0
            if act.any():
                h, J = h[act], J[act]
                cost += cfg.lambda_reach * float(h @ h)
                gb = gb + cfg.lambda_reach * (J.T @ h)
                Hbb = Hbb + cfg.lambda_reach * (J.T @ J)
        return cost, gb, Hbb

    def base_cost(self, base):
        return self.base_terms(base)[0]

    def reproject_arms(self, z, iters: int = 2):
        """The arms re-solved (a few batched IK iterations) for the base of z, kept fixed."""
        base = z[:3]
        A_inv = np.linalg.inv(planar_T(*base))
        Q, _ = solve_samples(self.kin, self.goal, A_inv[None] @ self.T_ref, z[3:].reshape(self.N, self.n),
                             self.lower, self.upper, iters=iters)
        return np.concatenate([base, Q.ravel()])

    def reseed_limited(self, z, seeds, iters: int = 30):
        """z with the arms of the samples that rest on a joint limit re-solved at z's base from
        their neighbours' arms and ``seeds``: per sample the answer on target (or no worse than
        before) with the fewest joints at a limit; None when no sample changes (docstring, 4)."""
        N, n = self.N, self.n
        Q = z[3:].reshape(N, n).copy()

        def at(X):  # joints at a limit
            return np.sum((X <= self.lower + 1e-9) | (X >= self.upper - 1e-9), axis=-1)

        stuck = np.flatnonzero(at(Q) > 0)
        if len(stuck) == 0:
            return None
        T_loc = np.linalg.inv(planar_T(*z[:3]))[None] @ self.T_ref[stuck]
        cands = [Q[np.maximum(stuck - 1, 0)], Q[np.minimum(stuck + 1, N - 1)]]
        cands += [np.broadcast_to(np.clip(q, self.lower, self.upper), (len(stuck), n)) for q in seeds]
        K = len(cands)
        Qc, cc = ik_batch(self.kin, self.goal, np.concatenate([T_loc] * K), np.concatenate(cands),
                          self.lower, self.upper, iters=iters, good=self.goal.m * 1e-8)
        Qc, cc = Qc.reshape(K, len(stuck), n), cc.reshape(K, len(stuck))
        c0 = self.goal_cost(Q[stuck], T_loc)
        changed = False
        for a, k in enumerate(stuck):
            ok = cc[:, a] <= np.maximum(c0[a], self.goal.m * 1e-8)
            if not ok.any():
                continue
            lim = np.where(ok, at(Qc[:, a]), n + 1)
            b = int(np.lexsort((cc[:, a], lim))[0])  # fewest joints at a limit, then the cheapest
            if lim[b] < at(Q[k]):
                Q[k], changed = Qc[b, a], True
        return np.concatenate([z[:3], Q.ravel()]) if changed else None

    def goal_cost(self, Q, T_loc):
        """Σ r² of c_goal per sample for arms Q (K, n) and local targets T_loc (K, 4, 4)."""
        r = self.goal.features(self.kin.fk(Q)) - self.goal.features(T_loc)
        return np.einsum("kr,kr->k", r, r)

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
        lg = cfg.lambda_goal
        cb, gb0, Hbb0 = self.base_terms(base)
        cost = lg * float(np.sum(r * r)) + cb
        # arrow-structured normal equations: base block, base-arm coupling, per-sample blocks
        Hbb = lg * np.einsum("kri,krj->ij", Jbase, Jbase) + Hbb0
        gb = lg * np.einsum("kri,kr->i", Jbase, r) + gb0
        Hqq = lg * np.einsum("kri,krj->kij", Jq, Jq)
        Hbq = lg * np.einsum("kri,krj->kij", Jbase, Jq)  # (N, 3, n)
        gq = lg * np.einsum("kri,kr->ki", Jq, r)
        return cost, (Hbb, Hbq, Hqq), (gb, gq)

    @staticmethod
    def step(H, g, mu, frozen=None):
        """Damped Gauss–Newton step by the Schur complement on the base block (no dense solve:
        small dense LAPACK calls thrash under a busy thread pool)."""
        Hbb, Hbq, Hqq = H
        gb, gq = g
        n = Hqq.shape[1]
        idx = np.arange(n)
        Hqq_d = Hqq.copy()
        Hqq_d[:, idx, idx] += mu * (Hqq[:, idx, idx] + 1e-9) + 1e-12
        if frozen is not None and frozen.any():
            # joints held at a bound by the gradient: out of this step (projected GN on the face)
            keep = (~frozen).astype(np.float64)
            Hqq_d = Hqq_d * keep[:, :, None] * keep[:, None, :]
            Hqq_d[:, idx, idx] += frozen
            Hbq = Hbq * keep[:, None, :]
            gq = gq * keep
        Hbb_d = Hbb + np.diag(mu * (np.diag(Hbb) + 1e-9) + 1e-12)
        rhs = np.concatenate([np.swapaxes(Hbq, 1, 2), gq[:, :, None]], axis=2)  # (N, n, 4)
        X = np.linalg.solve(Hqq_d, rhs)
        S = Hbb_d - np.einsum("kij,kjl->il", Hbq, X[:, :, :3])
        rb = gb - np.einsum("kij,kj->i", Hbq, X[:, :, 3])
        db = np.linalg.solve(S, rb)
        dq = X[:, :, 3] - X[:, :, :3] @ db
        return -np.concatenate([db, dq.ravel()])

    @staticmethod
    def predicted_decrease(H, g, step):
        """Decrease of the Gauss–Newton model c + 2 gᵀs + sᵀ H s for the step s."""
        Hbb, Hbq, Hqq = H
        gb, gq = g
        N, n = gq.shape
        db, dq = step[:3], step[3:].reshape(N, n)
        quad = db @ Hbb @ db + 2.0 * np.einsum("i,kij,kj->", db, Hbq, dq) + np.einsum("ki,kij,kj->", dq, Hqq, dq)
        return -(2.0 * (gb @ db + np.sum(gq * dq)) + quad)

    def solve(self, z0, max_it):
        z = self.project(z0)
        cost, H, g = self.evaluate(z)
        mu, nu, it, converged = 1e-3, 2.0, 0, False
        while it < max_it:
            it += 1
            Q = z[3:].reshape(self.N, self.n)
            gq = g[1]
            frozen = ((Q <= self.lower + 1e-9) & (gq > 0)) | ((Q >= self.upper - 1e-9) & (gq < 0))
            try:
                step = self.step(H, g, mu, frozen)
            except np.linalg.LinAlgError:
                mu *= 10
                continue
            zn = self.project(z + step)
            if np.max(np.abs(step[:3])) > 1e-4:  # the base moved: arms back onto the valley floor
                zn = self.reproject_arms(zn)
            cn, Hn, gn = self.evaluate(zn)
            if cn < cost:
                # gain-ratio damping update (Nielsen): fewer rejected steps along the curved valley
                pred = self.predicted_decrease(H, g, step)
                rho = (cost - cn) / pred if pred > 0 else 1.0
                rel = (cost - cn) / max(cost, 1e-300)
                dec = cost - cn
                z, cost, H, g = zn, cn, Hn, gn
                mu = max(mu * max(1.0 / 3.0, 1.0 - (2.0 * min(rho, 1.0) - 1.0) ** 3), 1e-10)
                nu = 2.0
                if rel < self.cfg.tol or dec < self.cfg.abs_tol or np.max(np.abs(step)) < 1e-9:
                    # a small decrease is not enough (it is also what crawling along the valley
                    # looks like): stop only when the undamped Gauss–Newton model agrees
                    Q = z[3:].reshape(self.N, self.n)
                    frozen = ((Q <= self.lower + 1e-9) & (g[1] > 0)) | ((Q >= self.upper - 1e-9) & (g[1] < 0))
                    try:
                        pred0 = self.predicted_decrease(H, g, self.step(H, g, 1e-9, frozen))
                    except np.linalg.LinAlgError:
                        pred0 = 0.0
                    if pred0 < max(self.cfg.tol * cost, self.cfg.abs_tol):
                        converged = True
                        break
            else:
                mu *= nu
                nu *= 2.0
                if mu > 1e8:
                    converged = True
                    break
        return z, cost, it, converged


def ik_batch(kin: ArmKinematics, goal: GoalModel, T_target: np.ndarray, Q0: np.ndarray, lower, upper,
             iters: int = 10, good: float = 0.0, f_ref: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Damped least-squares IK of B independent targets (B, 4, 4) at once, seeded at Q0 (B, n).

    Each problem keeps its own damping and accepts only steps that lower its own c_goal.
    Returns Q (B, n) and the per-problem residual cost Σ r² (B,).
    """
    f_ref = goal.features(T_target) if f_ref is None else f_ref
    Q = np.clip(np.asarray(Q0, dtype=np.float64), lower, upper)
    B, n = Q.shape
    T, J = kin.fk_jac(Q)
    r, Jr = goal.residual_jac(T, J, f_ref)
    cost = np.einsum("br,br->b", r, r)
    mu = np.full(B, 1e-3)
    eye = np.eye(n)
    active = cost > good
    for _ in range(iters):
        if not active.any():
            break
        JrT = np.swapaxes(Jr, 1, 2)
        A = JrT @ Jr
        gv = (JrT @ r[:, :, None])[:, :, 0]
        d = np.einsum("bii->bi", A)
        Ad = A + (mu[:, None] * (d + 1e-6))[:, :, None] * eye
        step = -np.linalg.solve(Ad, gv[:, :, None])[:, :, 0]
        Qn = np.clip(Q + step * active[:, None], lower, upper)
        Tn, Jn = kin.fk_jac(Qn)
        rn, Jrn = goal.residual_jac(Tn, Jn, f_ref)
        cn = np.einsum("br,br->b", rn, rn)
        ok = (cn < cost) & active
        Q[ok], r[ok], Jr[ok], cost[ok] = Qn[ok], rn[ok], Jrn[ok], cn[ok]
        mu = np.where(ok, np.maximum(mu * 0.3, 1e-9), mu * 10.0)
        active &= (cost > good) & (mu < 1e8)
    return Q, cost


#: an arm configuration reaching forward at table height (a second IK seed besides q_start)
Q_FORWARD = np.array([0.0, -0.3, 0.0, 1.2, 0.0, 0.8, 0.0])


def solve_samples(kin, goal, T_loc, Q0, lower, upper, iters: int, good_m: float = 1e-8,
                  passes: int = 1):
    """IK of consecutive samples T_loc (N, 4, 4) (one base): batched IK from Q0, then samples
    still off target are re-seeded from their neighbours' answers (the arm moves little between
    neighbouring samples, which gets an IK that fell into a local minimum at a joint limit out).
    Returns Q (N, n) and the per-sample cost."""
    good = goal.m * good_m
    f_ref = goal.features(T_loc)
    Q, c = ik_batch(kin, goal, T_loc, Q0, lower, upper, iters=iters, good=good, f_ref=f_ref)
    N = len(T_loc)
    for _ in range(passes):
        bad = np.flatnonzero(c > goal.m * 1e-6)
        if len(bad) == 0 or N < 2:
            break
        seeds = np.concatenate([Q[np.maximum(bad - 1, 0)], Q[np.minimum(bad + 1, N - 1)]])
        tb = np.concatenate([bad, bad])
        Qn, cn = ik_batch(kin, goal, T_loc[tb], seeds, lower, upper, iters=iters, good=good, f_ref=f_ref[tb])
        for k in range(2):
            sl = slice(k * len(bad), (k + 1) * len(bad))
            better = cn[sl] < c[bad]
            Q[bad[better]], c[bad[better]] = Qn[sl][better], cn[sl][better]
    return Q, c


def sample_configurations(kin, goal, T_be_ref, q_start, lower, upper, cfg: Stage1Config | None = None):
    """Stage I's arm configurations with the base where it is (a fixed-base plan): the same N
    samples, each solved by IK from q_start and from :data:`Q_FORWARD` (the better kept), then
    re-seeded from its neighbours where still off target. Returns (sample indices (N,), Q (N, n)),
    the seeds Stage II's warm start uses as it does Stage I's."""
    cfg = cfg or Stage1Config()
    K = len(T_be_ref)
    idx = np.unique(np.round(np.linspace(0, K - 1, min(cfg.n_samples, K))).astype(int))
    T_s = np.asarray(T_be_ref)[idx]
    lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    N, n = len(idx), kin.n
    seeds = [np.clip(q_start, lower, upper), np.clip(Q_FORWARD, lower, upper)]
    Qa, ca = ik_batch(kin, goal, np.concatenate([T_s] * len(seeds)),
                      np.concatenate([np.broadcast_to(q, (N, n)) for q in seeds]), lower, upper,
                      iters=SCREEN_ITERATIONS, good=goal.m * 1e-8)
    pick = np.argmin(ca.reshape(len(seeds), N), axis=0)
    Q0 = Qa.reshape(len(seeds), N, n)[pick, np.arange(N)]
    Q, _ = solve_samples(kin, goal, T_s, Q0, lower, upper, iters=SCREEN_ITERATIONS)
    return idx, Q


def _starts(T_s: np.ndarray, guesses) -> list[np.ndarray]:
    """The caller's guesses, then analytic placements facing the samples (module docstring)."""
    out = [np.asarray(g, dtype=np.float64).reshape(3) for g in guesses]
    c = T_s[:, :2, 3].mean(0)
    heading = float(np.arctan2(c[1], c[0]))
    ax = T_s[:, :2, 0].sum(0)  # mean approach direction (gripper x) in the floor plane
    approach = float(np.arctan2(ax[1], ax[0])) if np.linalg.norm(ax) > 1e-6 else heading
    for th in (heading, approach, heading + 0.6, heading - 0.6):
        b = np.array([c[0] - REACH * np.cos(th), c[1] - REACH * np.sin(th), np.arctan2(np.sin(th), np.cos(th))])
        if all(np.linalg.norm(b[:2] - o[:2]) > 0.1 or abs(np.angle(np.exp(1j * (b[2] - o[2])))) > 0.15 for o in out):
            out.append(b)
    return out


def solve_stage1(kin: ArmKinematics, goal: GoalModel, T_be_ref: np.ndarray, q_start: np.ndarray,
                 lower, upper, cfg: Stage1Config | None = None, points_b=None,
                 initial_bases=None, body_spheres=None) -> Stage1Result:
    """Choose the base pose for the reference T_be_ref (K, 4, 4) given in the current base {b}.

    ``initial_bases``: the caller's guesses of (x, y, θ) (default: the current pose, zeros);
    the analytic starts are added to them up to ``cfg.n_starts`` in all. ``body_spheres``:
    (centres (Sb, 3), radii (Sb,)) of the robot body in its base frame, for the clearance to
    the scene (default: the flat ``base_radius`` disc).
    """
    cfg = cfg or Stage1Config()
    t0 = time.perf_counter()
    K = len(T_be_ref)
    idx = np.unique(np.round(np.linspace(0, K - 1, min(cfg.n_samples, K))).astype(int))
    T_s = np.asarray(T_be_ref)[idx]
    lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    margin = np.minimum(cfg.joint_margin, 0.25 * (upper - lower))
    lower, upper = lower + margin, upper - margin
    prob = _BaseProblem(kin, goal, T_s, lower, upper, cfg, points_b, body_spheres)
    guesses = [np.zeros(3)] if initial_bases is None else list(initial_bases)
    starts = _starts(T_s, guesses)
    starts = starts[: max(cfg.n_starts, len(guesses))]
    starts = [prob.project_base(b) for b in starts]
    S, N, n = len(starts), len(idx), kin.n
    # screening: one batched IK of every sample of every start
    A_inv = np.stack([np.linalg.inv(planar_T(*b)) for b in starts])  # (S, 4, 4)
    T_loc = (A_inv[:, None] @ T_s[None]).reshape(S * N, 4, 4)
    seeds = [np.clip(q_start, lower, upper), np.clip(Q_FORWARD, lower, upper)]
    Qa, ca = ik_batch(kin, goal, np.concatenate([T_loc] * len(seeds)),
                      np.concatenate([np.broadcast_to(q, (S * N, n)) for q in seeds]), lower, upper,
                      iters=SCREEN_ITERATIONS, good=goal.m * 1e-8)
    pick = np.argmin(ca.reshape(len(seeds), S * N), axis=0)  # the better seed per sample
    Qs = Qa.reshape(len(seeds), S * N, n)[pick, np.arange(S * N)]
    rc = ca.reshape(len(seeds), S * N)[pick, np.arange(S * N)]
    screen = np.array([cfg.lambda_goal * rc[k * N:(k + 1) * N].sum() + prob.base_cost(starts[k])
                       for k in range(S)])
    best = int(np.argmin(screen))
    log.debug("stage1 screening: %s", [(np.round(b, 3).tolist(), round(float(c), 4)) for b, c in zip(starts, screen)])
    z0 = np.concatenate([starts[best], Qs[best * N:(best + 1) * N].ravel()])
    z, cost, it, conv = prob.solve(z0, cfg.max_iterations)
    if not conv:
        z1 = prob.reseed_limited(z, seeds)
        if z1 is not None:
            z1, cost1, it1, conv1 = prob.solve(z1, cfg.max_iterations)
            it += it1
            if cost1 < cost:
                z, cost, conv = z1, cost1, conv1
    total_it = SCREEN_ITERATIONS + it
    base = z[:3]
    Q = z[3:].reshape(N, n)
    T_bx = planar_T(*base)
    et, er = per_pose_errors(T_bx[None] @ kin.fk(Q), T_s)
    stats = SolverStats(iterations=total_it, seconds=time.perf_counter() - t0, cost=float(cost),
                        converged=bool(conv), message=f"{S} starts screened, start {best} continued")
    return Stage1Result(status=PlanStatus.SUCCESS if conv else PlanStatus.MAX_ITERATIONS,
                        base=base.copy(), T_bx=T_bx, sample_indices=idx, q_samples=Q,
                        trans_err=et, rot_err=er, stats=stats, starts=S)
