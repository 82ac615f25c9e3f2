"""ICP refinement on the masked clouds, anchored by the RANSAC feature inliers.

Clouds: the demo cloud D and the live cloud L (both voxel-filtered, :func:`voxel_filter`), with
normals from the covariance of each point's k nearest neighbours (smallest eigenvector, turned
towards the camera).

Each iteration matches every transformed demo point d' = R d + t to its nearest live point l
(kd-tree), keeps the pair when ‖d' − l‖ < γ and the normals agree (n_l · R n_d > ``normal_cos``:
faces seen in only one of the two views do not pull), and takes one Gauss-Newton step on::

    E(T) = Σ_k ρ( n_lk · (R d_k + t − l_k) / σ_p ) + Σ_f ρ( ‖R p_f + t − q_f‖ / σ_f )

(point-to-plane ICP, Chen & Medioni 1991, plus the feature inlier matches p_f -> q_f as
anchors; ρ the Huber loss applied by iteratively reweighted least squares). The anchors fix what
the surface alone leaves free (a cylinder's spin about its axis, a plane's slide along itself).
With the left perturbation T ← Exp(ω, v) · T and d' = R d + t::

    ∂/∂ω (n · (d' − l)) = (d' × n)ᵀ,   ∂/∂v = nᵀ;     ∂/∂ω (d' − q) = −[d']×,   ∂/∂v = I

The gate shrinks from ``max_dist`` to max(``min_dist``, 3 · RMS of the plane residuals).
The Gauss-Newton matrix H = Jᵀ W J at the solution gives the pose covariance ≈ s² H⁻¹ (s² the
weighted residual variance): its largest rotation and translation standard deviations go into
the score.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import make_T, so3_exp


@dataclasses.dataclass(frozen=True)
class IcpConfig:
    enabled: bool = True
    voxel: float = 0.004  # [m] voxel filter of both clouds
    max_points: int = 2500  # per cloud after the voxel filter (random subset beyond)
    normal_k: int = 12  # neighbours for the normals
    iterations: int = 15
    max_dist: float = 0.015  # [m] initial correspondence gate γ
    min_dist: float = 0.005  # [m] smallest gate
    normal_cos: float = 0.6  # normals must agree within ~53°
    sigma_plane: float = 0.003  # [m] σ_p of a point-to-plane residual
    sigma_feature: float = 0.006  # [m] σ_f of a feature match residual
    huber: float = 1.5  # [σ] Huber threshold
    min_correspondences: int = 30  # fewer: ICP is skipped, the feature pose stands
    max_step_rot: float = 0.0  # [rad] cap on one iteration's rotation (0: none; the search's coarse ICP caps it)
    max_step_trans: float = 0.0  # [m] cap on one iteration's translation (0: none)
    damping: float = 0.0  # Levenberg damping λ: H + λ (tr H / 6) I (0: plain Gauss-Newton)


@dataclasses.dataclass(frozen=True)
class IcpResult:
    """``T`` the refined pose; ``fitness`` the share of demo points matched in the last
    iteration; ``rms_plane`` [m]; ``n_corr``; ``iterations``; ``sigma_rot`` [rad] and
    ``sigma_trans`` [m] the largest standard deviations from the Gauss-Newton covariance;
    ``applied`` False when ICP was skipped (too few correspondences); ``cov`` (6, 6) the pose
    covariance s² H⁻¹ (rotation first, left perturbation), None when not available."""

    T: np.ndarray
    fitness: float
    rms_plane: float
    n_corr: int
    iterations: int
    sigma_rot: float
    sigma_trans: float
    applied: bool
    cov: np.ndarray | None = None


def voxel_filter(points: np.ndarray, voxel: float, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """The centroid of the points in each occupied voxel; a random subset of ``max_points``."""
    if len(points) == 0:
        return points
    key = np.floor(points / voxel).astype(np.int64)
    # one integer per voxel, in the lexicographic order of (ix, iy, iz) (np.unique(axis=0)'s, 6x slower)
    key -= key.min(0)
    ext = key.max(0) + 1
    _, inv, counts = np.unique((key[:, 0] * ext[1] + key[:, 1]) * ext[2] + key[:, 2], return_inverse=True,
                               return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((len(counts), 3))
    for c in range(3):
        out[:, c] = np.bincount(inv, weights=points[:, c], minlength=len(counts))
    out /= counts[:, None]
    if len(out) > max_points:
        out = out[rng.choice(len(out), max_points, replace=False)]
    return out


def estimate_normals(points: np.ndarray, k: int, tree: cKDTree | None = None) -> np.ndarray:
    """Unit normals (n, 3), facing the origin (the camera)."""
    n = len(points)
    if n < 3:
        return np.zeros((n, 3))
    tree = cKDTree(points) if tree is None else tree
    _, idx = tree.query(points, k=min(k, n))
    nb = points[idx]
    nb = nb - nb.mean(1, keepdims=True)
    C = np.einsum("nki,nkj->nij", nb, nb)
    _, vec = np.linalg.eigh(C)
    nrm = vec[:, :, 0]
    flip = np.einsum("ni,ni->n", nrm, points) > 0
    nrm[flip] *= -1.0
    return nrm


@dataclasses.dataclass(frozen=True)
class Cloud:
    """A voxel-filtered cloud (n, 3) with its normals (n, 3) and kd-tree (:func:`prepare_cloud`)."""

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree | None

    def __len__(self) -> int:
        return len(self.points)


def prepare_cloud(points: np.ndarray, cfg: IcpConfig, rng: np.random.Generator) -> Cloud:
    """Voxel filter (``cfg.voxel``, at most ``cfg.max_points``), normals and kd-tree of a cloud."""
    P = voxel_filter(np.asarray(points, dtype=np.float64).reshape(-1, 3), cfg.voxel, cfg.max_points, rng)
    if len(P) < 3:
        return Cloud(P, np.zeros((len(P), 3)), None)
    tree = cKDTree(P)
    return Cloud(P, estimate_normals(P, cfg.normal_k, tree), tree)


def _huber_w(r: np.ndarray, c: float) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= c, 1.0, c / np.maximum(a, 1e-12))


def _skew_batch(p: np.ndarray) -> np.ndarray:
    z = np.zeros(len(p))
    return np.stack([np.stack([z, -p[:, 2], p[:, 1]], -1),
                     np.stack([p[:, 2], z, -p[:, 0]], -1),
                     np.stack([-p[:, 1], p[:, 0], z], -1)], -2)


def _capped(dx: np.ndarray, cfg: IcpConfig) -> np.ndarray:
    """The step scaled down so that its rotation and translation stay within the caps (a surface
    that leaves a direction free, a sphere's spin, must not send the pose flying)."""
    f = 1.0
    if cfg.max_step_rot > 0:
        f = min(f, cfg.max_step_rot / max(float(np.linalg.norm(dx[:3])), 1e-12))
    if cfg.max_step_trans > 0:
        f = min(f, cfg.max_step_trans / max(float(np.linalg.norm(dx[3:])), 1e-12))
    return dx * f


def icp_refine(T0: np.ndarray, demo_cloud: np.ndarray | Cloud, live_cloud: np.ndarray | Cloud,
               anchors_p: np.ndarray, anchors_q: np.ndarray, cfg: IcpConfig = IcpConfig(),
               rng: np.random.Generator | None = None) -> IcpResult:
    """Refine T0 (demo -> live) by anchored point-to-plane ICP (module docstring). The clouds
    are raw points or :class:`Cloud` s already prepared with the same ``cfg``."""
    rng = np.random.default_rng(0) if rng is None else rng
    dc = demo_cloud if isinstance(demo_cloud, Cloud) else prepare_cloud(demo_cloud, cfg, rng)
    lc = live_cloud if isinstance(live_cloud, Cloud) else prepare_cloud(live_cloud, cfg, rng)
    if len(dc) < cfg.min_correspondences or len(lc) < cfg.min_correspondences:
        return IcpResult(T0, 0.0, float("nan"), 0, 0, float("nan"), float("nan"), False)
    D, nD, L, nL, tree = dc.points, dc.normals, lc.points, lc.normals, lc.tree
    T = np.array(T0, dtype=np.float64)
    gate = cfg.max_dist
    sp2, sf2 = cfg.sigma_plane ** 2, cfg.sigma_feature ** 2
    n_corr, rms, H, it = 0, float("nan"), None, 0
    s2 = 1.0
    for it in range(1, cfg.iterations + 1):
        R, t = T[:3, :3], T[:3, 3]
        Dp = D @ R.T + t
        dist, j = tree.query(Dp, distance_upper_bound=gate)
        ok = np.isfinite(dist)
        jj = np.where(ok, j, 0)
        ok &= np.einsum("ni,ni->n", nL[jj], nD @ R.T) > cfg.normal_cos
        n_corr = int(ok.sum())
        if n_corr < cfg.min_correspondences:
            if it == 1:
                return IcpResult(T0, n_corr / len(D), float("nan"), n_corr, 0, float("nan"), float("nan"), False)
            break
        p, nl, l = Dp[ok], nL[jj[ok]], L[jj[ok]]
        r = np.einsum("ni,ni->n", nl, p - l)
        w = _huber_w(r / cfg.sigma_plane, cfg.huber) / sp2
        J = np.concatenate([np.cross(p, nl), nl], 1)  # (n, 6)
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ r
        chi2 = float((w * r * r).sum())
        dof = len(r)
        if len(anchors_p):
            pa = anchors_p @ R.T + t
            e = pa - anchors_q
            wf = _huber_w(np.linalg.norm(e, axis=1) / cfg.sigma_feature, cfg.huber) / sf2
            Ja = np.concatenate([-_skew_batch(pa), np.broadcast_to(np.eye(3), (len(pa), 3, 3))], 2)  # (m, 3, 6)
            H = H + np.einsum("m,mki,mkj->ij", wf, Ja, Ja)
            g = g + np.einsum("m,mki,mk->i", wf, Ja, e)
            chi2 += float((wf * (e * e).sum(1)).sum())
            dof += 3 * len(e)
        s2 = chi2 / max(dof - 6, 1)
        try:
            dx = -np.linalg.solve(H + (1e-9 + cfg.damping * np.trace(H) / 6.0) * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        dx = _capped(dx, cfg)
        T = make_T(so3_exp(dx[:3]), dx[3:]) @ T
        rms = float(np.sqrt(np.mean(r * r)))
        gate = float(np.clip(3.0 * rms, cfg.min_dist, cfg.max_dist))
        if np.linalg.norm(dx[:3]) < 1e-5 and np.linalg.norm(dx[3:]) < 1e-5:
            break
    sig_r = sig_t = float("nan")
    C = None
    if H is not None:
        try:
            C = s2 * np.linalg.inv(H)
            sig_r = float(np.sqrt(max(np.linalg.eigvalsh(C[:3, :3]).max(), 0.0)))
            sig_t = float(np.sqrt(max(np.linalg.eigvalsh(C[3:, 3:]).max(), 0.0)))
        except np.linalg.LinAlgError:
            C = None
    return IcpResult(T, n_corr / len(D), rms, n_corr, it, sig_r, sig_t, True, C)
