"""Rigid 3D-3D registration: weighted Kabsch (batched) and RANSAC over matched points.

Kabsch / Umeyama without scale: for pairs (p_k, q_k) with weights w_k, the rigid motion
minimising Σ w_k ‖R p_k + t − q_k‖² is, with weighted centroids p̄, q̄ and
H = Σ w_k (p_k − p̄)(q_k − q̄)ᵀ = U S Vᵀ::

    R = V diag(1, 1, det(V Uᵀ)) Uᵀ,      t = q̄ − R p̄

RANSAC (Fischler & Bolles 1981) draws minimal sets of 3 matches, rejects a triplet before any
SVD unless its three side lengths agree in both clouds (a rigid motion keeps distances:
| ‖p_a − p_b‖ − ‖q_a − q_b‖ | ≤ 2τ) and its triangle is not degenerate, and scores each
hypothesis by the MSAC cost Σ min(‖R p + t − q‖², τ²) (Torr & Zisserman 2000), and stops
early once k ≥ log(1 − confidence) / log(1 − w³) hypotheses were drawn (w the best inlier ratio
so far). The best hypothesis is re-fitted on its inliers, then again on the inliers of the re-fit.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class RansacConfig:
    iterations: int = 300  # triplets drawn per frame pair
    inlier_threshold: float = 0.010  # [m] τ: residual of an inlier match
    min_inliers: int = 5  # a pair's hypothesis needs this many inliers to count
    min_triangle: float = 0.01  # [m] shortest side of a minimal triplet
    confidence: float = 0.999  # stop drawing once an all-inlier triplet was drawn with this probability
    chunk: int = 50  # hypotheses scored at once (between stopping tests)
    max_score: int = 400  # matches (random subset) that score the hypotheses
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class RigidFit:
    """``T`` (4, 4) mapping the first cloud onto the second; ``inliers`` (n,) bool; ``cost`` the
    MSAC cost; ``rms`` [m] of the inliers' residuals."""

    T: np.ndarray
    inliers: np.ndarray
    cost: float
    rms: float

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """T (..., 4, 4) minimising Σ w ‖R p + t − q‖² for P, Q (..., n, 3) (module docstring)."""
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if w is None:
        w = np.ones(P.shape[:-1])
    w = np.asarray(w, dtype=np.float64)
    ws = w.sum(-1, keepdims=True)[..., None]
    p_bar = (w[..., None] * P).sum(-2, keepdims=True) / ws
    q_bar = (w[..., None] * Q).sum(-2, keepdims=True) / ws
    Hm = np.einsum("...n,...ni,...nj->...ij", w, P - p_bar, Q - q_bar)
    U, _S, Vt = np.linalg.svd(Hm)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(Hm.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R = V @ D @ np.swapaxes(U, -1, -2)
    t = q_bar[..., 0, :] - np.einsum("...ij,...j->...i", R, p_bar[..., 0, :])
    T = np.zeros(Hm.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def residuals(T: np.ndarray, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """‖R p + t − q‖ for one T (4, 4) -> (n,), or a batch (K, 4, 4) -> (K, n)."""
    if T.ndim == 2:
        return np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=-1)
    Pt = np.einsum("kij,nj->kni", T[:, :3, :3], P) + T[:, None, :3, 3]
    return np.linalg.norm(Pt - Q[None], axis=-1)


def msac_cost(r: np.ndarray, tau: float) -> np.ndarray:
    return np.minimum(r * r, tau * tau).sum(-1)


def refit(T: np.ndarray, P: np.ndarray, Q: np.ndarray, tau: float, rounds: int = 2) -> RigidFit:
    """Kabsch on the inliers of T, ``rounds`` times; the fit of the last round."""
    for _ in range(rounds):
        inl = residuals(T, P, Q) < tau
        if inl.sum() < 3:
            break
        T = kabsch(P[inl], Q[inl])
    r = residuals(T, P, Q)
    inl = r < tau
    rms = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("inf")
    return RigidFit(T, inl, float(msac_cost(r, tau)), rms)


def ransac_rigid(P: np.ndarray, Q: np.ndarray, cfg: RansacConfig = RansacConfig(),
                 rng: np.random.Generator | None = None, weights: np.ndarray | None = None) -> RigidFit | None:
    """Robust rigid fit of matched points P -> Q (n, 3); None when there are fewer than 3
    matches or no triplet passes the tests. ``weights`` (n,): draw the triplets' matches with
    these relative probabilities (uniform without)."""
    n = len(P)
    if n < 3:
        return None
    rng = np.random.default_rng(cfg.seed) if rng is None else rng
    tau = cfg.inlier_threshold
    if weights is None:
        idx = rng.integers(0, n, size=(cfg.iterations, 3))
    else:
        w = np.asarray(weights, dtype=np.float64)
        idx = rng.choice(n, size=(cfg.iterations, 3), p=w / w.sum())
    idx = idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 1] != idx[:, 2]) & (idx[:, 0] != idx[:, 2])]
    if len(idx) == 0:
        return None
    Ps, Qs = P[idx], Q[idx]  # (K, 3, 3)
    dP = np.linalg.norm(Ps - np.roll(Ps, 1, axis=1), axis=-1)
    dQ = np.linalg.norm(Qs - np.roll(Qs, 1, axis=1), axis=-1)
    ok = np.all(np.abs(dP - dQ) <= 2.0 * tau, axis=1) & np.all(dP >= cfg.min_triangle, axis=1)
    # non-degenerate: the triangle's area relative to its longest side
    area = 0.5 * np.linalg.norm(np.cross(Ps[:, 1] - Ps[:, 0], Ps[:, 2] - Ps[:, 0]), axis=-1)
    ok &= area >= 0.25 * cfg.min_triangle * dP.max(1)
    if not ok.any():
        return None
    Ts = kabsch(Ps[ok], Qs[ok])
    # score on at most max_score matches; stop once enough hypotheses were drawn for the
    # inlier ratio w seen so far: k >= log(1 - confidence) / log(1 - w^3)
    sc = rng.choice(n, cfg.max_score, replace=False) if n > cfg.max_score else slice(None)
    best, best_cost, done, w = None, np.inf, 0, 0.0
    for start in range(0, len(Ts), cfg.chunk):
        T_chunk = Ts[start:start + cfg.chunk]
        r = residuals(T_chunk, P[sc], Q[sc])
        cost = msac_cost(r, tau)
        k = int(np.argmin(cost))
        if cost[k] < best_cost:
            best, best_cost = T_chunk[k], float(cost[k])
            w = float((r[k] < tau).mean())
        done += len(T_chunk)
        if w <= 0.0:
            need = np.inf
        elif w >= 1.0:
            need = 1.0
        else:
            need = np.log(1.0 - cfg.confidence) / np.log(max(1.0 - w ** 3, 1e-12))
        if done >= need:
            break
    return refit(best, P, Q, tau)
