"""Multi-hypothesis pose search, verified by what the cameras see (masked depth and colour).

The feature pose (:mod:`.relative_pose` steps 2-3) needs SIFT matches between the demo and live
views of the same surface. When the object turned 50-90° and is seen from 1.2-1.5 m, the two
views share few pixels of texture: too few matches (no pose at all), or a coincidental
consensus (a wrong pose). The shape and the colour still tell: this module

1. proposes starts: the best distinct RANSAC hypotheses, and yaw-rotated starts about the
   support's normal (:func:`support_normal`: the table plane around the mask in each set; an
   object stands on it up to a tilt), ``yaw_steps`` turns apart, each with the clouds'
   centroids brought together;
2. runs a coarse point-to-plane ICP (:func:`~.icp.icp_refine`, coarse voxels, a wide gate that
   shrinks) from every start;
3. verifies each result in both directions (:func:`consistency`): the demo view's masked points
   moved by T into the live view and the live view's moved by T⁻¹ into the demo view, each
   point **explained** when it lands inside the target mask on the observed surface (weighted by
   the agreement of its colour's chromaticity with the pixel's: Lambert shading changes the
   brightness of a turned face, not its hue), a **violation** when the target camera sees
   through it (in front of the nearest depth in a small window: a silhouette a pixel or two off
   is no violation) or sees another surface where it would be (outside the grown mask, on the
   surface there), neutral when hidden (behind what the camera sees) or out of the image::

       C(T) = (Σ_explained w_col − α · #violations) / #points          (both directions pooled)

The start whose refined pose has the largest C wins. C also goes into the statistics
(``consistency``) as evidence for the score.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np

from ..geometry import make_T, so3_exp
from .evidence import depth_sigma
from .features import backproject
from .icp import Cloud, IcpConfig, icp_refine, prepare_cloud


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    enabled: bool = True
    yaw_steps: int = 12  # starts about the support's normal, 360° / yaw_steps apart (at least) ...
    yaw_arc: float = 0.05  # [m] ... and more for a large object: at most this arc at its RMS radius
    max_yaw_steps: int = 36
    top_hypotheses: int = 4  # distinct RANSAC hypotheses refined and verified as well
    icp: IcpConfig = IcpConfig(voxel=0.008, max_points=500, iterations=12, max_dist=0.04, min_dist=0.008,
                               normal_cos=0.3, min_correspondences=12, max_step_rot=0.15, max_step_trans=0.015,
                               damping=1e-3)
    min_coarse_points: int = 150  # a cloud with fewer coarse voxels is filtered at fine_voxel instead
    fine_voxel: float = 0.004  # [m]
    view_points: int = 900  # each view's masked points for C: the pixel grid's stride gives about this many
    max_view_points: int = 1500  # per view (random subset beyond)
    violation_weight: float = 2.0  # α
    surface_tol: float = 0.008  # [m] + 3 σ_z(z): a point on the observed surface
    mask_grow: int = 3  # [px] the mask grown for "outside the object"
    chroma_sigma: float = 0.04  # chromaticity difference at which the colour weight is e^-1/2
    band_px: int = 30  # [px] ring around the mask where the support plane is fitted
    plane_tol: float = 0.006  # [m] inlier distance of the support plane
    switch_margin: float = 0.05  # C must beat the feature pose's by this much to replace it
    icp_keep_margin: float = 0.02  # the fine ICP's pose is kept unless it lowers C by more than this
    min_consistency: float = 0.05  # without a feature consensus, a searched pose needs this C (else no pose)
    skip_above: float = 0.5  # the feature pose's C at or above which the search is skipped (ours: the
    #                          benchmark's search replaced feature poses of C <= 0.43 only; about half are above)


@dataclasses.dataclass(frozen=True)
class View:
    """One set's observation for verification: its depth [m] and the nearest valid depth around
    each pixel (``near``: (2 ``mask_grow`` + 1)² window, inf where none), mask, chromaticity (H, W, 2),
    intrinsics, T_c_ref (reference camera -> this camera), and its masked points (n, 3) in the
    reference camera with their chromaticity (n, 2)."""

    depth: np.ndarray
    near: np.ndarray
    mask: np.ndarray
    grown: np.ndarray
    chroma: np.ndarray
    K: np.ndarray
    T_c_ref: np.ndarray
    points: np.ndarray
    point_chroma: np.ndarray


def _chroma(rgb: np.ndarray) -> np.ndarray:
    f = np.asarray(rgb, np.float32)
    s = f.sum(-1, keepdims=True) + 12.0
    return (f[..., :2] / s).astype(np.float32)


def make_view(rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray, T_ref_c: np.ndarray | None,
              cfg: SearchConfig, rng: np.random.Generator) -> View:
    depth = np.asarray(depth_m, np.float32)
    mask = np.asarray(mask, bool)
    k = 2 * cfg.mask_grow + 1
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    if inner.sum() < 0.3 * mask.sum():
        inner = mask
    ch = _chroma(rgb)
    near = cv2.erode(np.where(depth > 0.1, depth, np.inf).astype(np.float32), np.ones((k, k), np.uint8),
                     borderType=cv2.BORDER_REPLICATE)
    s = max(int(np.sqrt(max(np.count_nonzero(inner), 1) / cfg.view_points)), 1)
    sel = np.zeros_like(mask)
    sel[::s, ::s] = True
    vv, uu = np.nonzero(sel & inner & (depth > 0.1))
    if len(vv) > cfg.max_view_points:
        keep = rng.choice(len(vv), cfg.max_view_points, replace=False)
        vv, uu = vv[keep], uu[keep]
    P = backproject(K, np.stack([uu, vv], 1).astype(np.float64), depth[vv, uu].astype(np.float64))
    T_ref_c = np.eye(4) if T_ref_c is None else np.asarray(T_ref_c, float)
    P = P @ T_ref_c[:3, :3].T + T_ref_c[:3, 3]
    T_c_ref = np.eye(4)
    T_c_ref[:3, :3] = T_ref_c[:3, :3].T
    T_c_ref[:3, 3] = -T_ref_c[:3, :3].T @ T_ref_c[:3, 3]
    return View(depth, near, mask, grown, ch, np.asarray(K, float), T_c_ref, P, ch[vv, uu])


def consistency(T: np.ndarray, src: View, dst: View, cfg: SearchConfig) -> tuple[float, int, int]:
    """(Σ colour weights of the explained points, violations, points) of ``src``'s points moved
    by T (src reference -> dst reference) into ``dst`` (module docstring)."""
    X = src.points @ T[:3, :3].T + T[:3, 3]
    X = X @ dst.T_c_ref[:3, :3].T + dst.T_c_ref[:3, 3]
    n = len(X)
    if n == 0:
        return 0.0, 0, 0
    z = X[:, 2]
    H, W = dst.depth.shape
    zs = np.maximum(z, 1e-6)
    u = np.round(dst.K[0, 0] * X[:, 0] / zs + dst.K[0, 2]).astype(int)
    v = np.round(dst.K[1, 1] * X[:, 1] / zs + dst.K[1, 2]).astype(int)
    ins = (z > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, zi = u[ins], v[ins], z[ins]
    Z = dst.depth[v, u]
    valid = Z > 0.1
    tol = cfg.surface_tol + 3.0 * depth_sigma(zi)
    front = zi < dst.near[v, u] - tol  # in front of everything seen around: the camera sees through it
    on = valid & (np.abs(zi - Z) <= tol)
    m = dst.mask[v, u]
    off = on & ~dst.grown[v, u]
    expl = on & m
    dc = src.point_chroma[ins][expl] - dst.chroma[v[expl], u[expl]]
    w = np.exp(-0.5 * np.sum(dc * dc, axis=1) / cfg.chroma_sigma ** 2)
    return float(w.sum()), int(front.sum() + off.sum()), n


def score_both(T: np.ndarray, demo: View, live: View, cfg: SearchConfig) -> float:
    """C(T) of the module docstring."""
    e1, v1, n1 = consistency(T, demo, live, cfg)
    Ti = np.linalg.inv(T)
    e2, v2, n2 = consistency(Ti, live, demo, cfg)
    return (e1 + e2 - cfg.violation_weight * (v1 + v2)) / max(n1 + n2, 1)


def support_normal(depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray, T_ref_c: np.ndarray | None,
                   cfg: SearchConfig, rng: np.random.Generator) -> np.ndarray | None:
    """The unit normal (reference camera) of the largest plane in a ring of ``band_px`` around
    the mask that faces up in the image (−y of the camera within ~75°), oriented towards the
    camera; None when there is none."""
    mask = np.asarray(mask, np.uint8)
    depth = np.asarray(depth_m, np.float32)
    outer = cv2.dilate(mask, np.ones((2 * cfg.band_px + 1,) * 2, np.uint8)) > 0
    near = cv2.dilate(mask, np.ones((9, 9), np.uint8)) > 0
    vv, uu = np.nonzero(outer & ~near & (depth > 0.1))
    if len(vv) < 50:
        return None
    if len(vv) > 3000:
        keep = rng.choice(len(vv), 3000, replace=False)
        vv, uu = vv[keep], uu[keep]
    P = backproject(np.asarray(K, float), np.stack([uu, vv], 1).astype(np.float64), depth[vv, uu].astype(np.float64))
    idx = rng.integers(0, len(P), (200, 3))
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-6
    if not ok.any():
        return None
    nrm = nrm[ok] / ln[ok, None]
    a = a[ok]
    nrm *= np.where(nrm[:, 1] > 0, -1.0, 1.0)[:, None]  # towards −y (up in the image)
    up = -nrm[:, 1] > 0.25
    if not up.any():
        return None
    nrm, a = nrm[up], a[up]
    tol = cfg.plane_tol + 3.0 * depth_sigma(P[:, 2])
    d = np.abs((P[None] - a[:, None]) @ nrm[..., None])[..., 0]  # (k, n)
    cnt = (d < tol[None]).sum(1)
    best = int(np.argmax(cnt))
    if cnt[best] < 30:
        return None
    inl = d[best] < tol
    Q = P[inl] - P[inl].mean(0)
    _, _, Vt = np.linalg.svd(Q, full_matrices=False)
    n = Vt[2]
    if n[1] > 0:
        n = -n
    if T_ref_c is not None:
        n = np.asarray(T_ref_c, float)[:3, :3] @ n
    return n / np.linalg.norm(n)


def _rot_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit a to unit b."""
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(np.dot(a, b))
    if s < 1e-9:
        return np.eye(3) if c > 0 else so3_exp(np.pi * _perp(a))
    return so3_exp(v / s * np.arctan2(s, c))


def _perp(a: np.ndarray) -> np.ndarray:
    p = np.cross(a, [1.0, 0.0, 0.0])
    if np.linalg.norm(p) < 0.1:
        p = np.cross(a, [0.0, 1.0, 0.0])
    return p / np.linalg.norm(p)


def yaw_steps(cloud: np.ndarray, cfg: SearchConfig) -> int:
    """How many yaw starts an object of this cloud needs: ``yaw_steps``, or enough that one
    step moves a point at the cloud's RMS radius by at most ``yaw_arc`` (a 40 cm shelf turned 30°
    moves its ends by 10 cm, beyond the coarse ICP's reach)."""
    if len(cloud) == 0:
        return cfg.yaw_steps
    r = float(np.sqrt(np.mean(np.sum((cloud - cloud.mean(0)) ** 2, axis=1))))
    return int(np.clip(np.ceil(2.0 * np.pi * r / cfg.yaw_arc), cfg.yaw_steps, cfg.max_yaw_steps))


def yaw_starts(up_d: np.ndarray, up_l: np.ndarray, c_d: np.ndarray, c_l: np.ndarray, steps: int) -> list[np.ndarray]:
    """``steps`` poses turning the demo support normal onto the live one and then about it, each
    taking the demo centroid ``c_d`` to the live one ``c_l``."""
    R0 = _rot_between(up_d, up_l)
    out = []
    for k in range(steps):
        R = so3_exp(up_l * (2.0 * np.pi * k / steps)) @ R0
        out.append(make_T(R, c_l - R @ c_d))
    return out


@dataclasses.dataclass(frozen=True)
class SearchResult:
    T: np.ndarray
    consistency: float
    start: str  # "feature", "ransac", "yaw"
    starts: int
    scores: list


def search(starts: Sequence[tuple[str, np.ndarray]], D: Cloud, L: Cloud, demo: View, live: View,
           cfg: SearchConfig) -> SearchResult | None:
    """Coarse ICP from each start, verified by C; the best (module docstring)."""
    best = None
    scores = []
    for kind, T0 in starts:
        r = icp_refine(T0, D, L, np.zeros((0, 3)), np.zeros((0, 3)), cfg.icp)
        T = r.T if r.applied else T0
        c = score_both(T, demo, live, cfg)
        scores.append((kind, round(c, 4)))
        if best is None or c > best[0]:
            best = (c, T, kind)
    if best is None:
        return None
    return SearchResult(best[1], best[0], best[2], len(starts), scores)


def coarse_clouds(demo_points: np.ndarray, live_points: np.ndarray, cfg: SearchConfig,
                  rng: np.random.Generator) -> tuple[Cloud, Cloud]:
    """Both clouds for the coarse ICP: at the coarse voxel, or both at ``fine_voxel`` when
    either would keep fewer than ``min_coarse_points`` (a small or far object)."""
    D, L = prepare_cloud(demo_points, cfg.icp, rng), prepare_cloud(live_points, cfg.icp, rng)
    if min(len(D), len(L)) < cfg.min_coarse_points:
        fine = dataclasses.replace(cfg.icp, voxel=cfg.fine_voxel)
        D, L = prepare_cloud(demo_points, fine, rng), prepare_cloud(live_points, fine, rng)
    return D, L


def spin_violations(view: View, axis: np.ndarray, point: np.ndarray, cfg: SearchConfig,
                    angles_deg: Sequence[float] = (-50.0, -25.0, 25.0, 50.0)) -> float:
    """The share of a view's masked points that, turned about the axis (``axis``, ``point``:
    reference camera) by each of ``angles_deg``, land outside the object's grown mask without
    being hidden there (not behind the observed depth by more than the surface tolerance).

    Near 0 for a surface of revolution about that axis: turned, its points stay on it, seen
    inside the silhouette or hidden behind it. Surface slippage alone cannot tell a hook's
    square base plate (a plane, free to turn about its normal) with its post from a ring or
    a plate; the base plate's corners, turned, stick out of the silhouette."""
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    c = np.asarray(point, float)
    H, W = view.depth.shape
    viol = total = 0
    for ang in angles_deg:
        R = so3_exp(a * np.deg2rad(ang))
        T = view.T_c_ref @ make_T(R, c - R @ c)
        X = view.points @ T[:3, :3].T + T[:3, 3]
        z = np.maximum(X[:, 2], 1e-6)
        u = np.round(view.K[0, 0] * X[:, 0] / z + view.K[0, 2]).astype(int)
        v = np.round(view.K[1, 1] * X[:, 1] / z + view.K[1, 2]).astype(int)
        ins = (X[:, 2] > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        u, v, z = u[ins], v[ins], z[ins]
        Z = view.depth[v, u]
        tol = cfg.surface_tol + 3.0 * depth_sigma(z)
        # outside the silhouette and not hidden behind what the camera sees there
        viol += int((~view.grown[v, u] & (Z > 0.1) & (z < Z + tol)).sum())
        total += len(X)
    return viol / total if total else float("nan")
