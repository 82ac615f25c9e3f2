"""Stage II: the joint trajectory that tracks the reference (HRT1, Stage II objective).

Variables: configurations q_0..q_T (q_0 tracks the standoff pose, 0.20 m back along the first
reference pose's approach axis; q_i, i ≥ 1, the kept reference poses) and segment velocities
q̇_i = (q_{i+1} − q_i)/Δt_i (the paper's q_{i+1} = q_i + q̇_i Δt, eliminated). Objective:

.. math::

    \\min_{q}\\ \\sum_{i=0}^{T} \\lambda\\, c_{goal}(FK(q_i), T_i)
      + \\lambda_1 \\sum_{i} c_{collision}(q_i) + \\lambda_2 \\sum_{i=0}^{T-1} \\lVert \\dot q_i \\rVert^2

subject to q_min ≤ q_i ≤ q_max and |q̇_i| ≤ q̇_max (per joint), with λ = 150, λ1 = 0.02,
λ2 = 0.01. The robot is at rest at both ends (q̇_0 = q̇_T = 0 in the paper): with a fixed Δt a
literal q̇_0 = 0 would force q_1 = q_0 and collapse the standoff onto the first pose, so rest
at the ends is imposed where it has meaning, by the time parameterization (TOPP-RA starts and
ends at zero speed). Δt_i is 0.1 s times the number of REF frames between kept poses (the
rows' ``frames`` when the reference has them, so a sparse live reference and dropped
near-duplicates keep real time), and ``approach_dt`` for the standoff segment.

Allowed contacts (c_collision ignores them): the grasped object's own points near the grasp
(removed from the scene, the paper's rule) and, ours, the support the object is put down on:
scene points within ``release_ignore_radius`` of the release pose's pad centre and not above
it are left out for the gripper's own spheres (palm, fingers) only (``field_gripper``); the
rest of the robot still sees them, and every sphere sees every other point at every node.

Solver (ours): Levenberg–Marquardt on the least-squares residuals of all terms. The goal term
uses the exact 12-residual form of c_goal (:class:`.costs.GoalModel`); velocity residuals
couple only neighbouring nodes, so the Gauss–Newton normal matrix is block tridiagonal with
diagonal off-diagonal blocks, i.e. banded with half-bandwidth n = 7, and each step is one
banded Cholesky solve (LAPACK pbsv via ``scipy.linalg.solveh_banded``), O(T n³), damped by
Nielsen's gain-ratio rule (:func:`solve_lm`). Collision escalation: while the solution still
penetrates, λ1 is raised (``collision_escalation``) and the hinge margin narrowed, warm from
the last solution (the paper's λ1 can only use the arm's self-motion). Bounds:
joint positions by projection of every step onto the box; velocity bounds by a quadratic
penalty on the excess over (1 − margin)·limit, raised ×10 until met, followed by an exact
feasibility projection (a forward rate limiter, which always yields a sequence inside both the
box and the velocity bounds). Warm start (:func:`warm_start`): damped least-squares IK on every
``warm_stride``-th node and on Stage I's sample nodes, each seeded from the previous one (and
from Stage I's arm configuration there), continuous joints unwrapped, segments split where the
answers cannot be joined by the real motion (a branch change), interpolated in time.
"""
from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, solveh_banded

from ..errors import InputError
from .collision_field import PointCloudField
from .config import Stage2Config
from .costs import GoalModel
from .kinematics import ArmKinematics, cross3
from .metrics import per_pose_errors
from .result import PlanStatus, SolverStats, Stage2Result
from .spheres import RobotSpheres

log = logging.getLogger(__name__)
LEAD_IN_SAMPLES = 16  # configurations checked along the move from q_start to the standoff
LEAD_IN_NODES = 20  # configurations of the planned lead-in (ends included), at least
LEAD_IN_STEP = 0.08  # [rad] ... and enough that no joint moves more than this between two: the
#                      collision cost sees only the nodes, and an elbow swinging 3 rad in 19
#                      steps cut 6 cm into the table between clear nodes


@dataclass
class TrajectoryProblem:
    """Everything Stage II needs, in the planning base frame."""

    kin: ArmKinematics
    goal: GoalModel
    T_target: np.ndarray  # (N, 4, 4)
    dt: np.ndarray  # (N-1,) [s]
    lower: np.ndarray  # (n,)
    upper: np.ndarray  # (n,)
    vlim: np.ndarray  # (n,) [rad/s]
    cfg: Stage2Config
    spheres: RobotSpheres | None = None
    field: PointCloudField | None = None
    field_gripper: PointCloudField | None = None  # the gripper's spheres' scene (default: field)
    lambda_collision: float | None = None  # overrides cfg (escalation)
    collision_margin: float | None = None  # overrides cfg (escalation)
    goal_weight: np.ndarray | None = None  # (N,) per-node factor on λ (0: no pose target; default 1)
    anchors: tuple[np.ndarray, np.ndarray] | None = None  # (node indices (A,), joints (A, n)) held there
    anchor_weight: float = 1e6  # [cost] / [rad²] of the anchors' joint-space residual

    def __post_init__(self):
        self.f_ref = self.goal.features(self.T_target)
        self.N = len(self.T_target)
        self.n = self.kin.n
        self.cap = self.vlim[None, :] * self.dt[:, None]  # (N-1, n) max |Δq| per segment
        self.mu_v = 1e3  # velocity-bound penalty weight (raised by the solver)
        self._cache = None  # candidate pairs / spheres near contact, see _candidates
        if self.lambda_collision is None:
            self.lambda_collision = self.cfg.lambda_collision
        if self.collision_margin is None:
            self.collision_margin = self.cfg.collision_margin

    # ------------------------------------------------------------------ residual pieces

    def evaluate(self, Q: np.ndarray, jac: bool = True):
        """Cost and (optionally) the banded Gauss–Newton system.

        Returns ``cost, terms, H (N, n, n), g (N, n), off (N-1, n)`` where ``off`` is the
        diagonal of the (i, i+1) blocks.
        """
        cfg = self.cfg
        G, W, O = self.kin.joint_frames(Q)
        T = G[:, -1] @ self.kin.M
        lam = cfg.lambda_goal
        terms = {}
        lam = lam if self.goal_weight is None else lam * self.goal_weight[:, None]
        if jac:
            p = T[:, None, :3, 3]
            Jv = np.swapaxes(cross3(W, p - O), 1, 2)
            J = np.concatenate([Jv, np.swapaxes(W, 1, 2)], axis=1)
            r, Jr = self.goal.residual_jac(T, J, self.f_ref)
            JrT = np.swapaxes(Jr, 1, 2)
            lam3 = lam if np.ndim(lam) == 0 else lam[:, :, None]
            H = lam3 * (JrT @ Jr)
            g = lam * (JrT @ r[:, :, None])[:, :, 0]
        else:
            r = self.goal.features(T) - self.f_ref
        terms["goal"] = float(np.sum(lam * r * r))
        if self.anchors is not None:  # joint-space residuals sqrt(w)·(q_b − a_b)
            ab, aq = self.anchors
            e = Q[ab] - aq
            terms["anchor"] = self.anchor_weight * float(np.sum(e * e))
            if jac:
                g[ab] += self.anchor_weight * e
                H[ab] += self.anchor_weight * np.eye(self.n)[None]
        # velocity cost and velocity-bound penalty (both per segment and joint)
        D = np.diff(Q, axis=0)
        a = cfg.lambda_velocity / self.dt[:, None] ** 2 * np.ones_like(D)
        terms["velocity"] = float(np.sum(a * D * D))
        c = (1.0 - cfg.velocity_margin) * self.cap
        exc = np.maximum(np.abs(D) - c, 0.0)
        wv = self.mu_v / self.cap**2
        terms["velocity_bound"] = float(np.sum(wv * exc * exc))
        if jac:
            act = exc > 0
            # d/dD of ½-less form: cost = a D² + wv exc²  ->  grad 2(aD + wv exc sign), GN 2(a + wv[act])
            gD = a * D + wv * exc * np.sign(D)
            hD = a + wv * act
            g[:-1] -= gD
            g[1:] += gD
            H[:-1] += _diag_embed(hD)
            H[1:] += _diag_embed(hD)
            off = -hD
        # collisions
        coll = 0.0
        if self.spheres is not None:
            C = self._sphere_centers(G)
            lam1 = self.lambda_collision
            cache = self._candidates(C)
            if len(cache["scene_b"]):
                rho = self.spheres.radius + self.collision_margin
                b, s = cache["scene_b"], cache["scene_s"]
                d, grad = self._scene_distance(C[b, s], s, upper=float(rho.max()) + 1e-3)
                h = np.maximum(rho[s] - d, 0.0)
                coll += lam1 * float(np.sum(h * h))
                act = h > 0
                if jac and np.any(act):
                    b, s, h, grad = b[act], s[act], h[act], grad[act]
                    Jc = self._point_jac(W, O, C[b, s], self.spheres.depth[s], b)  # (K, 3, n)
                    Jh = -np.einsum("ki,kij->kj", grad, Jc)
                    _scatter(H, g, b, Jh, h, lam1)
            sc, sc_terms = self._self_collision(C, W, O, jac)
            coll += lam1 * sc
            if jac and sc_terms is not None:
                b, Jh, hv = sc_terms
                _scatter(H, g, b, Jh, hv, lam1)
        terms["collision"] = coll
        cost = sum(terms.values())
        if not jac:
            return cost, terms
        return cost, terms, H, g, off

    _SLACK = 0.04  # [m] candidate lists hold everything within margin + this

    def _candidates(self, C: np.ndarray) -> dict:
        """Sphere (scene) and sphere-pair (self) candidates that can have a non-zero hinge.

        Built with an extra ``_SLACK`` and, node by node, reused while none of the node's
        spheres has moved more than half of it since the node's lists were built (a distance
        changes at most by the displacement, twice for a pair), so the reuse is exact, not an
        approximation; only the nodes that moved more are rebuilt (late iterations move few).
        """
        c = self._cache
        B = len(C)
        if c is None or c["C"].shape != C.shape:
            e = np.zeros(0, np.int64)
            c = {"C": C.copy(), "scene_b": e, "scene_s": e, "pair": (e, e, e)}
            moved = np.arange(B)
        else:
            moved = np.flatnonzero(np.max(np.einsum("bsk,bsk->bs", C - c["C"], C - c["C"]), axis=1)
                                   >= (self._SLACK / 2) ** 2)
            if len(moved) == 0:
                return c
        cfg, sp = self.cfg, self.spheres
        redo = np.zeros(B, dtype=bool)
        redo[moved] = True
        Cm = C[moved]
        if self.field is not None and not self.field.empty:
            rho = sp.radius + self.collision_margin
            d = self._scene_distance_all(Cm, upper=float(rho.max()) + self._SLACK)
            bm, s = np.nonzero(d < rho[None, :] + self._SLACK)
            old = ~redo[c["scene_b"]]
            c["scene_b"] = np.concatenate([c["scene_b"][old], moved[bm]])
            c["scene_s"] = np.concatenate([c["scene_s"][old], s])
        bm, i, j, _, _, sd = sp.self_pairs(Cm, cfg.self_collision_margin + self._SLACK)
        keep = sd < cfg.self_collision_margin + self._SLACK
        pb, pi, pj = c["pair"]
        old = ~redo[pb]
        c["pair"] = (np.concatenate([pb[old], moved[bm[keep]]]), np.concatenate([pi[old], i[keep]]),
                     np.concatenate([pj[old], j[keep]]))
        c["C"][moved] = Cm
        self._cache = c
        return c

    def _sphere_centers(self, G: np.ndarray) -> np.ndarray:
        return self.spheres.centers(G)

    def _scene_distance(self, X: np.ndarray, s: np.ndarray, upper: float) -> tuple[np.ndarray, np.ndarray]:
        """Distances (K,) and gradients (K, 3) of the centres X (K, 3) of spheres s (K,) to the
        scene: ``field_gripper`` (the release support left out) for the gripper's spheres,
        ``field`` for every other sphere."""
        if self.field_gripper is None:
            return self.field.distance(X, upper=upper)
        g = self.spheres.gripper[s]
        d, grad = np.empty(len(s)), np.empty((len(s), 3))
        d[~g], grad[~g] = self.field.distance(X[~g], upper=upper)
        d[g], grad[g] = self.field_gripper.distance(X[g], upper=upper)
        return d, grad

    def _scene_distance_all(self, C: np.ndarray, upper: float) -> np.ndarray:
        """Distances (B, S) of every sphere centre C (B, S, 3) to its scene (see _scene_distance)."""
        if self.field_gripper is None:
            return self.field.distance(C, upper=upper)[0]
        g = self.spheres.gripper
        d = np.empty(C.shape[:2])
        d[:, ~g] = self.field.distance(C[:, ~g], upper=upper)[0]
        d[:, g] = self.field_gripper.distance(C[:, g], upper=upper)[0]
        return d

    def _point_jac(self, W, O, c, depth, b) -> np.ndarray:
        """Jacobians (K, 3, n) of points c (K, 3) on links of ``depth`` at nodes ``b``."""
        r = c[:, None, :] - O[b]  # (K, n, 3)
        Jc = cross3(W[b], r)
        Jc *= (np.arange(self.n)[None, :] < depth[:, None])[..., None]
        return np.swapaxes(Jc, 1, 2)

    def _self_collision(self, C: np.ndarray, W, O, jac: bool):
        """Σ over checked sphere pairs of the self-collision hinge², and its GN rows."""
        s, S = self.spheres, self.spheres.n_arm
        b, i, j = self._cache["pair"]
        b, i, j, h, u, _ = s.pair_terms(C, b, i, j, self.cfg.self_collision_margin)
        act = h > 0
        if not np.any(act):
            return 0.0, None
        b, i, j, h, u = b[act], i[act], j[act], h[act], u[act]
        total = float(np.sum(h * h))
        if not jac:
            return total, None
        Ja = self._point_jac(W, O, C[b, i], s.depth[i], b)
        arm = j < S
        if np.any(arm):
            jb = j[arm]
            Ja[arm] -= self._point_jac(W, O, C[b[arm], jb], s.depth[jb], b[arm])
        return total, (b, -np.einsum("ki,kij->kj", u, Ja), h)

    # ------------------------------------------------------------------ diagnostics

    def clearances(self, Q: np.ndarray) -> tuple[float, float]:
        """Min scene clearance (sphere surface to nearest point) and min self distance [m]."""
        if self.spheres is None:
            return float("inf"), float("inf")
        G, _, _ = self.kin.joint_frames(Q)
        C = self._sphere_centers(G)
        scene = float("inf")
        if self.field is not None and not self.field.empty:
            d = self._scene_distance_all(C, upper=2.0)
            scene = float(np.min(d - self.spheres.radius[None, :]))
        _, _, _, _, _, sd = self.spheres.self_pairs(C, 0.05)
        selfd = float(sd.min()) if len(sd) else float("inf")
        return scene, selfd


def _diag_embed(v: np.ndarray) -> np.ndarray:
    out = np.zeros(v.shape + (v.shape[-1],))
    idx = np.arange(v.shape[-1])
    out[..., idx, idx] = v
    return out


def _scatter(H, g, b, Jh, h, w):
    """Add w·Σ r² with rows r = h (K) and Jacobians Jh (K, n) at nodes b into H, g."""
    np.add.at(H, b, w * np.einsum("ki,kj->kij", Jh, Jh))
    np.add.at(g, b, w * Jh * h[:, None])


def _banded(H: np.ndarray, off: np.ndarray, damp: np.ndarray) -> np.ndarray:
    """Upper banded storage (n+1, N n) of the block-tridiagonal matrix (diag blocks H + damp)."""
    N, n, _ = H.shape
    ab = np.zeros((n + 1, N * n))
    Hd = H.copy()
    idx = np.arange(n)
    Hd[:, idx, idx] += damp
    for d in range(n):
        # entries H[k-d, k] for k = d..n-1 of each block
        k = np.arange(d, n)
        vals = Hd[:, k - d, k]  # (N, n-d)
        cols = (np.arange(N)[:, None] * n + k[None, :]).ravel()
        ab[n - d, cols] = vals.ravel()
    ab[0, n:] = off.ravel()
    return ab


def rate_limit(Q: np.ndarray, lower, upper, cap: np.ndarray) -> np.ndarray:
    """A sequence inside the box and |q_{i+1} − q_i| ≤ cap_i, close to Q (forward limiter)."""
    X = np.clip(Q, lower, upper)
    for i in range(len(X) - 1):
        X[i + 1] = np.clip(X[i + 1], X[i] - cap[i], X[i] + cap[i])
    return X


# ---------------------------------------------------------------------- warm start

def ik_point(kin: ArmKinematics, goal: GoalModel, T_target: np.ndarray, q_seed: np.ndarray,
             lower, upper, iters: int = 30, tol: float = 1e-12, good: float = 0.0) -> np.ndarray:
    """Damped least-squares IK on the c_goal residuals, seeded (and mildly regularised) at q_seed."""
    f_ref = goal.features(T_target[None])
    q = np.clip(q_seed.astype(np.float64), lower, upper)
    mu = 1e-3
    T, J = kin.fk_jac(q[None])
    r, Jr = goal.residual_jac(T, J, f_ref)
    cost = float(r @ r.T) if r.ndim == 1 else float(np.sum(r * r))
    for _ in range(iters):
        A = Jr[0].T @ Jr[0]
        gvec = Jr[0].T @ r[0]
        step = -np.linalg.solve(A + mu * (np.diag(np.diag(A)) + 1e-6 * np.eye(len(q))), gvec)
        qn = np.clip(q + step, lower, upper)
        Tn, Jn = kin.fk_jac(qn[None])
        rn, Jrn = goal.residual_jac(Tn, Jn, f_ref)
        cn = float(np.sum(rn * rn))
        if cn < cost:
            q, r, Jr = qn, rn, Jrn
            done = cost - cn < tol * max(cost, 1e-30) or cn < max(good, 1e-14)
            cost = cn
            mu = max(mu * 0.3, 1e-9)
            if done:
                break
        else:
            mu *= 10.0
            if mu > 1e8:
                break
    return q


def unwrap_toward(q: np.ndarray, ref: np.ndarray, lower, upper) -> np.ndarray:
    """q with each continuous joint (limit range ≥ 2π) shifted by the multiple of 2π that brings
    it closest to ``ref`` while staying inside the limits (the same arm pose, no detour)."""
    two_pi = 2.0 * np.pi
    cont = (np.asarray(upper) - np.asarray(lower)) >= two_pi - 1e-9
    qn = q + two_pi * np.round((ref - q) / two_pi)
    ok = cont & (qn >= lower) & (qn <= upper)
    return np.where(ok, qn, q)


_ON_TARGET = (1e-3, 1e-2)  # [m], [rad] an IK answer this close is on target
#: a warm-start step this many times the velocity limit is a branch change (ours: Stage II's
#: solver smooths out steps up to ~1.2x; a wrist flip is 10-20x)
_BRANCH_JUMP = 2.0


def warm_start(prob: TrajectoryProblem, q_start: np.ndarray, ik_fallback=None,
               seeds: dict | None = None, alternatives: bool = False):
    """Continuity-aware sequential IK on key nodes (every ``warm_stride``-th), interpolated in time.

    Each key is solved by a local IK from the previous key's answer, continuous joints
    unwrapped towards it. Where that stays off target (1 mm / 0.01 rad), ``seeds`` ({node: q},
    Stage I's arm configurations at its sample nodes, which are made keys) and then
    ``ik_fallback(T, q_seed) -> q`` (the robot's IK with random restarts) are tried, and among
    the answers on target the one with the smallest jump from the previous key (in units of
    the velocity limit) is kept. A key segment is split in two, recursively, where its ends
    cannot be joined by the real motion: the jump needs more than the velocity limit over the
    segment's time, or the interpolation at the middle node misses its target by 5 cm / 0.5 rad
    more than the ends do (an IK that changed branch, e.g. a wrist flip, gives both).

    ``alternatives``: return a list, the chosen warm start first, then the other chains (from
    Stage I's branch, and from q_start without the seeds), for :func:`solve_stage2` to try where
    the first one's solution gives way.
    """
    kin, goal, lo, hi = prob.kin, prob.goal, prob.lower, prob.upper
    stride, N = prob.cfg.warm_stride, prob.N
    seeds = {} if seeds is None else {int(k): np.asarray(v, dtype=np.float64) for k, v in seeds.items()
                                      if 1 <= int(k) < N}
    t_node = np.concatenate([[0.0], np.cumsum(prob.dt)])

    def errors(q, i):
        et, er = per_pose_errors(kin.fk(q[None]), prob.T_target[i][None])
        return float(et[0]), float(er[0])

    def solve(i, q_prev):
        q = ik_point(kin, goal, prob.T_target[i], q_prev, lo, hi, iters=20, tol=1e-3, good=goal.m * 4e-8)
        q = unwrap_toward(q, q_prev, lo, hi)
        e = errors(q, i)
        if e[0] <= _ON_TARGET[0] and e[1] <= _ON_TARGET[1]:
            return q, e
        # off target: Stage I's configuration there (a local IK from it), then the restarts
        alts = []
        if i in seeds:
            alts.append(ik_point(kin, goal, prob.T_target[i], seeds[i], lo, hi, iters=20, tol=1e-3,
                                 good=goal.m * 4e-8))
        if ik_fallback is not None:
            alts.append(np.asarray(ik_fallback(prob.T_target[i], q_prev), dtype=np.float64))
        best = ((1, e[0] + 0.1 * e[1]), q, e)
        for q_alt in alts:
            q_alt = unwrap_toward(q_alt, q_prev, lo, hi)
            e_alt = errors(q_alt, i)
            on = e_alt[0] <= _ON_TARGET[0] and e_alt[1] <= _ON_TARGET[1]
            key = (0, float(np.max(np.abs(q_alt - q_prev) / prob.vlim))) if on else (1, e_alt[0] + 0.1 * e_alt[1])
            if key < best[0]:
                best = (key, q_alt, e_alt)
        return best[1], best[2]

    keys = set(range(1, N, stride)) | {N - 1}
    for k in seeds:  # a seeded node replaces the nearest inner grid key (no extra keys)
        near = min(keys, key=lambda j: abs(j - k))
        if near not in (1, N - 1) and abs(near - k) <= stride // 2:
            keys.discard(near)
        keys.add(k)
    keys = sorted(keys)

    def chain(q_from: np.ndarray) -> tuple[np.ndarray, tuple]:
        """The warm start with node 1 solved from ``q_from``, and its score (jumps of a branch
        change, then the summed target error)."""
        sol, err = {}, {}
        _chain_keys(sol, err, q_from)
        nodes = sorted(sol)
        Qk = np.array([sol[k] for k in nodes])
        Q = np.stack([np.interp(t_node, t_node[nodes], Qk[:, j]) for j in range(prob.n)], axis=1)
        et, er = per_pose_errors(kin.fk(Q), prob.T_target)
        jumps = np.max(np.abs(np.diff(Q, axis=0)) / (prob.vlim * prob.dt[:, None]), axis=1)
        return Q, (int(np.sum(jumps > _BRANCH_JUMP)), float(np.sum(et) + 0.1 * np.sum(er)))

    def _chain_keys(sol, err, q_from):
        def segment(a, b):
            q_b, e_b = solve(b, sol[a])
            if b - a > 1:
                span = t_node[b] - t_node[a]
                split = np.max(np.abs(q_b - sol[a]) / (prob.vlim * span)) > 1.0
                m = (a + b) // 2
                if not split:
                    q_m = sol[a] + (t_node[m] - t_node[a]) / span * (q_b - sol[a])
                    et, er = errors(q_m, m)
                    split = (et > 0.05 + max(err[a][0], e_b[0])) or (er > 0.5 + max(err[a][1], e_b[1]))
                if split:
                    segment(a, m)
                    segment(m, b)
                    return
            sol[b], err[b] = q_b, e_b

        # node 1 (the first reference pose) first; the standoff (node 0) is then seeded from
        # node 1's answer so both lie on the same IK branch, a short move apart
        sol[1], err[1] = solve(1, q_from)
        for a, b in itertools.pairwise(keys):
            segment(a, b)
        sol[0], err[0] = solve(0, sol[1])

    # node 1 from q_start (the shortest lead-in). Its IK branch can run into a joint limit later
    # on, where the chain must change branch (a jump no velocity limit allows, which Stage II
    # cannot smooth out): then the chain is also started on Stage I's branch (its configuration
    # nearest node 1), which reaches every sample from one base, and the better one is kept
    # (found on e2e box_from_shelf: a wrist-flex limit hit 10 nodes in, 18x the velocity limit).
    Q, score = chain(np.asarray(q_start, dtype=np.float64))
    others = []
    if seeds and (score[0] or alternatives):
        Q_s1, score_s1 = chain(seeds[min(seeds, key=lambda k: abs(k - 1))])
        if score[0] and score_s1 < score:
            Q, Q_s1 = Q_s1, Q
        others.append(Q_s1)
    if not alternatives:
        return Q
    if seeds:  # and the chain that never falls back on the seeds (another branch at a joint limit)
        kept, seeds = seeds, {}
        others.append(chain(np.asarray(q_start, dtype=np.float64))[0])
        seeds = kept
    return [Q] + others


# ---------------------------------------------------------------------- solver

def _model_decrease(H: np.ndarray, g: np.ndarray, off: np.ndarray, s: np.ndarray) -> float:
    """Decrease −(2 gᵀs + sᵀHs) of the Gauss–Newton model of the cost for the step s (N, n)
    (H block tridiagonal: diagonal blocks H (N, n, n), diagonal off-diagonal blocks off)."""
    Hs = np.einsum("bij,bj->bi", H, s)
    Hs[:-1] += off * s[1:]
    Hs[1:] += off * s[:-1]
    return -float(2.0 * np.sum(g * s) + np.sum(s * Hs))


def solve_lm(prob: TrajectoryProblem, Q0: np.ndarray, max_iterations: int) -> tuple[np.ndarray, int, bool, float, dict]:
    """Projected Levenberg–Marquardt with banded normal equations; raises the velocity penalty
    until the bounds hold with the margin. Returns Q, iterations, converged, cost, terms.

    Damping (Nielsen's gain-ratio rule, as Stage I): after an accepted step the damping is
    scaled by max(1/3, 1 − (2ρ − 1)³), ρ = actual / Gauss–Newton-predicted decrease of the
    (projected) step, so it falls fast where the model is good and stays where it is not;
    after a rejected one it is multiplied by ν, ν doubling on every further rejection. A fixed
    ×0.2 / ×8 rule rejected every other step on long trajectories (twice the evaluations).
    """
    Q = np.clip(Q0, prob.lower, prob.upper)
    cost, terms, H, g, off = prob.evaluate(Q)
    abs_tol = prob.cfg.lambda_goal * prob.goal.m * prob.cfg.abs_tol_m**2
    mu, nu = 1e-4, 2.0
    it = 0
    converged = False
    while it < max_iterations:
        it += 1
        diagH = np.einsum("bii->bi", H)
        damp = mu * (diagH + 1e-9) + 1e-12
        try:
            step = solveh_banded(_banded(H, off, damp), -g.ravel(), lower=False, check_finite=False)
        except LinAlgError:
            mu *= nu
            nu *= 2.0
            continue
        Qn = np.clip(Q + step.reshape(Q.shape), prob.lower, prob.upper)
        res = prob.evaluate(Qn)
        cn = res[0]
        if cn < cost:
            pred = _model_decrease(H, g, off, Qn - Q)
            rho = (cost - cn) / pred if pred > 0 else 1.0
            dec = cost - cn
            rel = dec / max(cost, 1e-300)
            Q, (cost, terms, H, g, off) = Qn, res
            mu = max(mu * max(1.0 / 3.0, 1.0 - (2.0 * min(rho, 1.0) - 1.0) ** 3), 1e-10)
            nu = 2.0
            small = rel < prob.cfg.tol or dec < abs_tol or np.max(np.abs(step)) < 1e-7
        else:
            mu *= nu
            nu *= 2.0
            small = mu > 1e6
        if small:
            D = np.abs(np.diff(Q, axis=0)) / prob.cap
            if D.max() <= 1.0 - prob.cfg.velocity_margin / 2 or prob.mu_v >= 1e9:
                converged = True
                break
            prob.mu_v *= 10.0
            cost, terms, H, g, off = prob.evaluate(Q)
            mu, nu = 1e-4, 2.0
    return Q, it, converged, cost, terms


def solve_stage2(kin: ArmKinematics, goal: GoalModel, T_target: np.ndarray, dt: np.ndarray,
                 q_start: np.ndarray, lower, upper, vlim, cfg: Stage2Config | None = None,
                 spheres: RobotSpheres | None = None, field: PointCloudField | None = None,
                 Q_init: np.ndarray | None = None, ref_indices: np.ndarray | None = None,
                 raise_on_failure: bool = True, ik_fallback=None, seeds: dict | None = None,
                 field_gripper: PointCloudField | None = None) -> Stage2Result:
    """Solve Stage II for targets T_target (T+1, 4, 4) (standoff first) in the planning frame.

    ``field``: the scene (the grasped object's points near the grasp left out);
    ``field_gripper``: the scene of the gripper's own spheres, ``field`` without the support
    at the release (default: ``field``).

    Raises :class:`NoSolutionFound` (status UNREACHABLE / COLLISION) with the REF indices of
    the failing waypoints in ``details`` unless ``raise_on_failure`` is False.
    """
    from ..errors import NoSolutionFound

    cfg = cfg or Stage2Config()
    t0 = time.perf_counter()
    T_target = np.asarray(T_target, dtype=np.float64)
    if T_target.ndim != 3 or len(T_target) < 2:
        raise InputError(f"Stage II needs at least 2 targets (standoff + 1), got {T_target.shape}")
    dt = np.asarray(dt, dtype=np.float64)
    if dt.shape != (len(T_target) - 1,) or np.any(dt <= 0):
        raise InputError(f"dt: expected {len(T_target) - 1} positive segment durations, got {dt.shape}")
    prob = TrajectoryProblem(kin=kin, goal=goal, T_target=T_target, dt=dt, lower=np.asarray(lower),
                             upper=np.asarray(upper), vlim=np.asarray(vlim), cfg=cfg,
                             spheres=spheres, field=field, field_gripper=field_gripper)
    starts = ([np.asarray(Q_init)] if Q_init is not None else
              [warm_start(prob, np.asarray(q_start, dtype=np.float64), ik_fallback, seeds)])
    t_warm = time.perf_counter() - t0

    def run(Q0):
        prob.lambda_collision, prob.collision_margin, prob.mu_v = cfg.lambda_collision, cfg.collision_margin, 1e3
        Q, iters, converged, cost, terms = solve_lm(prob, Q0, cfg.max_iterations)
        # collision escalation: raise λ1 while the spheres penetrate the scene or the robot (the
        # paper's λ1 only moves the arm within its self-motion: a 1 mm goal error costs more than a
        # 3 cm deep contact), with the hinge margin narrowed so the path gives way no further than
        # it must
        scene, selfd = prob.clearances(Q)
        for factor in cfg.collision_escalation:
            if min(scene, selfd) >= 0.0:
                break
            prob.lambda_collision = cfg.lambda_collision * factor
            prob.collision_margin = min(cfg.collision_margin, cfg.escalation_margin)
            Q, it2, converged, cost, terms = solve_lm(prob, Q, cfg.max_iterations)
            iters += it2
            scene, selfd = prob.clearances(Q)
        Q_lim = rate_limit(Q, prob.lower, prob.upper, prob.cap)
        if not np.array_equal(Q_lim, Q):  # the projection moved something: measure again
            Q = Q_lim
            scene, selfd = prob.clearances(Q)
        et, er = per_pose_errors(kin.fk(Q), T_target)
        return Q, iters, converged, cost, terms, scene, selfd, et, er

    def deviation(r) -> float:  # the largest miss in units of the give-way thresholds
        return float(max(np.max(r[7]) / cfg.retry_deviation_m, np.max(r[8]) / cfg.retry_deviation_rad))

    best = run(starts[0])
    if Q_init is None and deviation(best) > 1.0:
        # the path gives way (or misses): near a joint limit another IK branch may follow it
        # where this one cannot (ours; found on e2e ring_on_hook: the shoulder pan at 1.56 of
        # 1.61 rad, two branches alternating, the chosen one 13 mm off, another 0.7 mm)
        iters_all = best[1]
        for Q0 in warm_start(prob, np.asarray(q_start, dtype=np.float64), ik_fallback, seeds, alternatives=True)[1:]:
            r = run(Q0)
            iters_all += r[1]
            if deviation(r) < deviation(best) and min(r[5], r[6]) >= min(min(best[5], best[6]), 0.0):
                best = r
            if deviation(best) <= 1.0:
                break
        best = (best[0], iters_all) + best[2:]
    Q, iters, converged, cost, terms, scene, selfd, et, er = best
    qd = np.diff(Q, axis=0) / dt[:, None]
    vel_ratio = float(np.max(np.abs(qd) / prob.vlim[None, :])) if len(qd) else 0.0
    seconds = time.perf_counter() - t0
    unreached = np.flatnonzero((et > cfg.reach_tol_m) | (er > cfg.reach_tol_rad))
    if len(unreached):
        status = PlanStatus.UNREACHABLE
    elif min(scene, selfd) < 0.0:
        status = PlanStatus.COLLISION
    elif not converged:
        status = PlanStatus.MAX_ITERATIONS
    else:
        status = PlanStatus.SUCCESS
    stats = SolverStats(iterations=iters, seconds=seconds, cost=float(cost), converged=converged,
                        message=f"warm start {t_warm * 1e3:.1f} ms", cost_terms=terms)
    Q_lead, lead_scene, lead_self, lead_start = solve_lead_in(kin, goal, q_start, Q[0], prob.lower, prob.upper, prob.vlim,
                                                  cfg, spheres, field)
    result = Stage2Result(status=status, q=Q, qd=qd, dt=dt, T_target=T_target, trans_err=et,
                          rot_err=er, max_vel_ratio=vel_ratio, min_clearance=scene,
                          min_self_distance=selfd, stats=stats, lead_in_clearance=lead_scene,
                          lead_in_self_distance=lead_self, q_lead_in=Q_lead,
                          lead_in_start_clearance=lead_start)
    if raise_on_failure and status in (PlanStatus.UNREACHABLE, PlanStatus.COLLISION):
        nodes = unreached if status == PlanStatus.UNREACHABLE else np.array([], dtype=int)
        ref = _node_to_ref(nodes, ref_indices)
        what = ("waypoints out of reach (REF rows; -1 = standoff): " + _fmt(ref)
                if status == PlanStatus.UNREACHABLE else
                f"the arm collides (scene clearance {scene * 1000:.1f} mm, self {selfd * 1000:.1f} mm)")
        raise NoSolutionFound(f"Stage II: no plan: {what}", status=status.value,
                              details={"unreachable": ref, "result": result})
    return result


def _node_to_ref(nodes: np.ndarray, ref_indices) -> list[int]:
    if ref_indices is None:
        return [int(i) - 1 for i in nodes]
    ref = np.asarray(ref_indices)
    return [-1 if i == 0 else int(ref[i - 1]) for i in nodes]


def _fmt(ix: list[int], k: int = 20) -> str:
    s = ", ".join(map(str, ix[:k]))
    return s + (f", ... ({len(ix)} in all)" if len(ix) > k else f" ({len(ix)} in all)")


def solve_lead_in(kin: ArmKinematics, goal: GoalModel, q_from: np.ndarray, q_to: np.ndarray, lower, upper,
                  vlim, cfg: Stage2Config | None = None, spheres: RobotSpheres | None = None,
                  field: PointCloudField | None = None, nodes: int = LEAD_IN_NODES
                  ) -> tuple[np.ndarray, float, float, float]:
    """The lead-in: a joint path from the arm's joints ``q_from`` to the standoff ``q_to`` (ours;
    the paper leaves this move to MoveIt). ``nodes`` configurations, the ends held (anchors), no
    pose targets in between (λ weight 0): the same Levenberg–Marquardt problem as Stage II with
    the velocity term λ2 Σ‖q̇_i‖² (which alone gives the straight joint-space line, the
    start) and the collision hinge against the scene and the robot itself, λ1 escalated as in
    Stage II while anything penetrates. Returns (Q (nodes, n), scene clearance, self distance,
    the start's own clearance), the clearances checked along the path (the straight line:
    LEAD_IN_SAMPLES configurations; when that collides, the optimised path with 8 samples a
    segment). The start may already be within the spheres' margin of the scene (an arm resting
    just above the table after the drive: the spheres are conservative); a lead-in is then
    acceptable when it gets no deeper than where it starts (the plan's checks)."""
    cfg = cfg or Stage2Config()
    q_from, q_to = (np.asarray(q, dtype=np.float64) for q in (q_from, q_to))
    nodes = max(int(nodes), int(np.ceil(np.max(np.abs(q_to - q_from)) / LEAD_IN_STEP)) + 1)
    Q = np.linspace(q_from, q_to, nodes)
    line = np.linspace(q_from, q_to, LEAD_IN_SAMPLES)
    if spheres is None:
        return Q, float("inf"), float("inf"), float("inf")
    # segment time: slow enough that the velocity bound never binds (TOPP-RA times it later)
    span = np.max(np.abs(q_to - q_from) / np.asarray(vlim, dtype=np.float64))
    dt = np.full(nodes - 1, max(4.0 * span / (nodes - 1), cfg.dt))
    T_fk = kin.fk(Q)
    prob = TrajectoryProblem(kin=kin, goal=goal, T_target=T_fk, dt=dt, lower=np.asarray(lower),
                             upper=np.asarray(upper), vlim=np.asarray(vlim), cfg=cfg, spheres=spheres,
                             field=field, goal_weight=np.zeros(nodes),
                             anchors=(np.array([0, nodes - 1]), np.stack([q_from, q_to])))
    start = min(prob.clearances(q_from[None]))
    scene, selfd = prob.clearances(line)
    if min(scene, selfd) >= min(start, 0.0):
        return Q, scene, selfd, start
    best = None
    for Q0 in _lead_in_starts(q_from, q_to, nodes, np.asarray(lower, dtype=np.float64)):
        Q = Q0
        for factor in (1.0, *cfg.collision_escalation):
            prob.lambda_collision = cfg.lambda_collision * factor * 1e2
            prob.mu_v = 1e3
            Q, _, _, _, _ = solve_lm(prob, Q, cfg.max_iterations)
            Q[0], Q[-1] = q_from, q_to
            scene, selfd = prob.clearances(_densify(Q, LEAD_IN_SAMPLES // 2))
            if best is None or min(scene, selfd) > min(best[1], best[2]):
                best = (Q.copy(), scene, selfd)
            if min(scene, selfd) >= min(start, 0.0):
                return Q, scene, selfd, start
    return best[0], best[1], best[2], start


def _lead_in_starts(q_from: np.ndarray, q_to: np.ndarray, nodes: int, lower: np.ndarray):
    """Initial lead-in paths, tried in turn: the straight joint-space line; two through a point
    halfway with the shoulder raised by 0.4 and 0.8 rad (Fetch's shoulder_lift is joint 1,
    negative up: over the table rather than through it); then two that raise the shoulder
    first (0.6, 1.0 rad), move the other joints up there and lower it last: an arm resting low
    beside the table after the torso went down, whose forearm swings round by ~3 rad, found a
    clear path only from these (e2e wipe_plate placement 102; ours)."""
    yield np.linspace(q_from, q_to, nodes)
    half = nodes // 2
    for lift in (0.4, 0.8):
        via = 0.5 * (q_from + q_to)
        via[1] = max(min(q_from[1], q_to[1]) - lift, lower[1])
        yield np.vstack([np.linspace(q_from, via, half + 1)[:-1], np.linspace(via, q_to, nodes - half)])
    third = max(1, nodes // 3)
    for lift in (0.6, 1.0):
        a, b = q_from.copy(), q_to.copy()
        a[1] = b[1] = max(min(q_from[1], q_to[1]) - lift, lower[1])
        yield np.vstack([np.linspace(q_from, a, third + 1)[:-1], np.linspace(a, b, nodes - 2 * third + 1)[:-1],
                         np.linspace(b, q_to, third)])


def _densify(Q: np.ndarray, per_segment: int) -> np.ndarray:
    """Q with ``per_segment`` - 1 linear samples inserted in each segment (the checked path)."""
    w = np.linspace(0.0, 1.0, per_segment, endpoint=False)
    out = (Q[:-1, None, :] * (1.0 - w)[None, :, None] + Q[1:, None, :] * w[None, :, None]).reshape(-1, Q.shape[1])
    return np.vstack([out, Q[-1:]])
