r"""Depth alignment of a hand (the HRT1 paper's Eq. 1).

An RGB hand estimator places the hand in depth only by a size prior (MediaPipe) or by a weak
perspective camera (HaMeR, often 0.1 to 0.4 m off). With the depth image the translation is
fixed as

.. math::

    t^* = \arg\min_t \; \lambda \sum_{p \in D_h} d\big(p, \mathcal{H} + t\big)^2
          + \sum_j \big\| \pi(X_j + t) - x_j \big\|^2

where :math:`D_h` are the depth points under the hand's mask (the projected hand),
:math:`d(p, \mathcal{H} + t)` the distance of depth point p to the nearest point of the
translated hand surface, :math:`X_j` the 21 keypoints, :math:`x_j` their 2D positions (the
detector's, or the estimator's own projection) and :math:`\pi` the pinhole projection.

The hand surface :math:`\mathcal{H}` is the mesh's vertices for mesh hands (HaMeR) and, for
keypoint hands (MediaPipe, the oracle), points sampled along the bones and over the palm with a
radius (a capsule skeleton: d = | |p - s| - r |).

Robustness:

- depth holes: zero readings are not points;
- background behind the fingers, the object in the hand, an arm: the masked depths are grouped
  into depth layers (gaps > ``layer_gap``); the layer used for the start is the largest, or a
  nearer one holding at least ``front_layer_ratio`` of it (a hand is in front of what is
  behind it); then a robust loss (soft-L1, scale ``f_scale_m``) keeps far points from pulling;
- a start along the viewing ray of the hand's centre (keeps the 2D position), then two rounds
  of mask -> solve, so the mask follows the hand.

Residuals are scaled as ``d / sigma_depth`` and ``r / sigma_px``, so ``λ`` is
``(sigma_px / sigma_depth)^2`` in the equation above (``lambda_depth`` multiplies it).
"""
from __future__ import annotations

import dataclasses
import logging

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from ..errors import InputError
from .types import BONES, HandObservation

log = logging.getLogger(__name__)

_PALM = (0, 1, 5, 9, 13, 17)


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    lambda_depth: float = 1.0  # λ multiplier of the depth term
    points_ref: int = 200  # the depth term weighs as much as this many points, however many there are
    sigma_depth: float = 0.005  # [m] depth residual scale
    sigma_px: float = 2.0  # [px] reprojection residual scale
    f_scale_m: float = 0.02  # [m] soft-L1 scale of the depth term (beyond it a point pulls little)
    finger_radius: float = 0.0095  # [m] capsule radius of the keypoint skeleton's finger bones
    palm_radius: float = 0.015  # [m] half thickness of the palm (adult hand, ~3 cm)
    wrist_radius: float = 0.020  # [m] the wrist's radius
    samples_per_bone: int = 6
    mask_dilate_px: int = 1  # hand mask growth [px]
    min_points: int = 15  # fewer masked depth points: not aligned
    max_points: int = 3000  # subsample above this
    layer_gap: float = 0.04  # [m] depth gap that separates layers
    front_layer_ratio: float = 0.35
    rounds: int = 3
    trim_m: float = 0.015  # [m] after the first round, points farther than this from the hand are dropped
    projective_steps: int = 2  # after the first solve: median rendered-vs-measured depth steps
    wrist_skip: float = 0.5  # the mask leaves out this fraction of the palm next to the wrist
    max_shift: float = 1.0  # [m] a solved shift larger than this is refused


def hand_surface(obs: HandObservation, config: AlignConfig) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples (S, 3) [m] of the hand and their radii (S,) [m]."""
    if obs.vertices is not None:
        return obs.vertices, np.zeros(len(obs.vertices))
    kp = obs.keypoints_3d
    s = np.linspace(0.0, 1.0, config.samples_per_bone)[:, None]
    pts, rad = [], []
    for a, b in BONES:
        pts.append(kp[a] + s * (kp[b] - kp[a]))
        rad.append(np.full(len(s), config.finger_radius))
    # palm: a fan of triangles from the wrist over the MCPs, sampled inside
    w = kp[0]
    g = np.linspace(0.0, 1.0, 7)
    for a, b in zip(_PALM[1:-1], _PALM[2:]):
        for u in g:
            for v in g:
                if 0 < u + v <= 1.0:
                    pts.append((w + u * (kp[a] - w) + v * (kp[b] - w))[None])
                    rad.append(np.array([config.palm_radius]))
    pts.append(w[None])
    rad.append(np.array([config.wrist_radius]))
    return np.vstack(pts), np.concatenate(rad)


def _project(K: np.ndarray, P: np.ndarray) -> np.ndarray:
    z = np.maximum(P[:, 2:3], 1e-6)
    return P[:, :2] / z * [K[0, 0], K[1, 1]] + K[:2, 2]


def hand_mask(obs: HandObservation, K: np.ndarray, shape: tuple[int, int], t: np.ndarray,
              config: AlignConfig) -> np.ndarray:
    """(H, W) bool mask of the hand translated by ``t``, drawn from its surface / skeleton."""
    H, W = shape
    m = np.zeros((H, W), np.uint8)
    f = 0.5 * (K[0, 0] + K[1, 1])
    if obs.vertices is not None:
        V = obs.vertices + t
        uv = _project(K, V)
        z = float(np.median(V[:, 2]))
        r = max(1, int(round(0.004 * f / max(z, 0.1))))
        for p in np.round(uv).astype(int):
            if -r <= p[0] < W + r and -r <= p[1] < H + r:
                cv2.circle(m, (int(p[0]), int(p[1])), r, 1, -1)
        k = 2 * r + 1
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((k, k), np.uint8))
    else:
        kp = obs.keypoints_3d + t
        uv = _project(K, kp)
        z = float(np.median(kp[:, 2]))
        th = max(1, int(round(2 * config.finger_radius * f / max(z, 0.1))))
        # the palm without the part next to the wrist: the forearm lies there, often in front
        mcps = uv[[2, 5, 9, 13, 17]]
        near = uv[0] + config.wrist_skip * (mcps - uv[0])
        palm = np.round(np.vstack([mcps, near])).astype(np.int32)
        cv2.fillConvexPoly(m, cv2.convexHull(palm), 1)
        for a, b in BONES:
            if a in (0, 1):  # wrist -> CMC / MCP and the thumb's base: next to the forearm
                continue
            pa, pb = np.round(uv[a]).astype(int), np.round(uv[b]).astype(int)
            cv2.line(m, (int(pa[0]), int(pa[1])), (int(pb[0]), int(pb[1])), 1, th)
    if config.mask_dilate_px > 0:
        k = 2 * config.mask_dilate_px + 1
        m = cv2.dilate(m, np.ones((k, k), np.uint8))
    return m.astype(bool)


def backproject(depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) [m] of the valid depth pixels under ``mask``."""
    v, u = np.nonzero(mask & (depth_m > 0))
    z = depth_m[v, u].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)


def _front_layer(z: np.ndarray, config: AlignConfig) -> np.ndarray:
    """Bool selection of the depth layer the hand most likely is (see the module docstring)."""
    order = np.argsort(z)
    zs = z[order]
    cuts = np.nonzero(np.diff(zs) > config.layer_gap)[0] + 1
    bounds = np.concatenate([[0], cuts, [len(zs)]])
    sizes = np.diff(bounds)
    big = int(np.argmax(sizes))
    pick = big
    for k in range(big):
        if sizes[k] >= config.front_layer_ratio * sizes[big] and sizes[k] >= config.min_points:
            pick = k
            break
    sel = np.zeros(len(z), bool)
    sel[order[bounds[pick]:bounds[pick + 1]]] = True
    return sel


def render_front_depth(S: np.ndarray, radii: np.ndarray, K: np.ndarray, shape: tuple[int, int],
                       splat_m: float = 0.004) -> np.ndarray:
    """Depth [m] of the hand's nearest surface per pixel (inf where it is not), from surface
    samples ``S`` of radius ``radii`` (spheres; radius 0 = mesh vertices splatted ``splat_m``)."""
    H, W = shape
    zbuf = np.full((H, W), np.inf)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for (x, y, z), r in zip(S, radii):
        if z <= 0.05:
            continue
        rr = max(r, splat_m)
        u, v = fx * x / z + cx, fy * y / z + cy
        ru = rr * fx / z
        u0, u1 = int(np.floor(u - ru)), int(np.ceil(u + ru))
        v0, v1 = int(np.floor(v - ru)), int(np.ceil(v + ru))
        if u1 < 0 or v1 < 0 or u0 >= W or v0 >= H:
            continue
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W - 1), min(v1, H - 1)
        uu, vv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
        rho2 = ((uu - u) * z / fx) ** 2 + ((vv - v) * z / fy) ** 2
        inside = rho2 <= rr * rr
        zz = z - (np.sqrt(np.maximum(r * r - rho2, 0.0)) if r > 0 else 0.0)
        zz = np.where(inside, zz, np.inf)
        np.minimum(zbuf[v0:v1 + 1, u0:u1 + 1], zz, out=zbuf[v0:v1 + 1, u0:u1 + 1])
    return zbuf


def _projective_depth_step(t: np.ndarray, kp: np.ndarray, S: np.ndarray, radii: np.ndarray,
                           depth_m: np.ndarray, K: np.ndarray, obs: HandObservation,
                           config: AlignConfig) -> np.ndarray:
    """Slide the hand along the viewing ray by the median per-pixel difference between the
    measured depth and the hand's rendered front surface (in its mask, within ``layer_gap``).

    Nearest-point distances hardly change when a surface seen at a slant slides along the view
    direction (the hand is often seen edge-on from a robot's head): this projective term
    measures exactly that direction, and its median ignores the arm or an object in front."""
    R = render_front_depth(S + t, radii, K, depth_m.shape)
    m = hand_mask(obs, K, depth_m.shape, t, config) & np.isfinite(R) & (depth_m > 0)
    diff = depth_m[m].astype(np.float64) - R[m]
    if diff.size < config.min_points:
        return t
    med = float(np.median(diff))
    diff = diff[np.abs(diff - med) < config.layer_gap]
    if diff.size < config.min_points:
        return t
    s = float(np.median(diff))
    c = kp.mean(axis=0) + t
    return t + c * (s / c[2])


def align_hand(obs: HandObservation, depth_m: np.ndarray | None, K: np.ndarray,
               config: AlignConfig | None = None, keypoints_2d_ref: np.ndarray | None = None) -> HandObservation:
    """Solve Eq. 1 for ``obs`` and return a copy with keypoints / vertices translated by t*.

    ``keypoints_2d_ref``: the 2D targets of the reprojection term (default ``obs.keypoints_2d``).
    Without depth, or with too few depth points under the hand, the hand is returned unchanged
    with ``aligned=False`` and a note saying why.
    """
    config = config or AlignConfig()
    K = np.asarray(K, dtype=np.float64)
    out = dataclasses.replace(obs, notes=list(obs.notes), alignment={})
    if obs.keypoints_3d is None:
        out.notes.append("no 3D keypoints: nothing to align")
        return out
    t_before = obs.keypoints_3d.mean(axis=0)
    out.translation_before = t_before if obs.translation_before is None else obs.translation_before
    out.translation_after = out.translation_before
    if depth_m is None:
        out.notes.append("missing depth: hand not aligned (placement from the RGB estimate only)")
        return out
    depth_m = np.asarray(depth_m, dtype=np.float32)
    if depth_m.ndim != 2:
        raise InputError(f"align_hand: depth must be (H, W) metres, got {depth_m.shape}")
    x_ref = obs.keypoints_2d if keypoints_2d_ref is None else np.asarray(keypoints_2d_ref, np.float64)
    S, radii = hand_surface(obs, config)
    tree = cKDTree(S)
    kp = obs.keypoints_3d
    w_d = np.sqrt(config.lambda_depth) / config.sigma_depth
    rng = np.random.default_rng(0)

    t = np.zeros(3)  # shift applied to the estimate
    n_used = 0
    for rnd in range(config.rounds):
        mask = hand_mask(obs, K, depth_m.shape, t, config)
        P = backproject(depth_m, K, mask)
        if len(P) < config.min_points:
            if rnd == 0:
                out.notes.append(f"only {len(P)} depth points under the hand (holes?): hand not aligned")
                return out
            break
        if len(P) > config.max_points:
            P = P[rng.choice(len(P), config.max_points, replace=False)]
        if rnd == 0:
            layer = _front_layer(P[:, 2], config)
            # start: move along the viewing ray of the hand's centre so the nearest surface samples
            # meet the chosen layer's median depth
            Sz = S[:, 2] - radii
            front = Sz <= np.percentile(Sz, 40)
            dz = float(np.median(P[layer, 2]) - np.median(Sz[front]))
            c = kp.mean(axis=0)
            t = c * (1.0 + dz / c[2]) - c
            P_fit = P[layer] if layer.sum() >= config.min_points else P
        else:
            # later rounds: all points under the new mask, the robust loss sorts them
            dist, idx = tree.query(P - t)
            keep = np.abs(dist - radii[idx]) < config.trim_m
            P_fit = P[keep] if keep.sum() >= config.min_points else P

        w_n = w_d * np.sqrt(min(1.0, config.points_ref / max(len(P_fit), 1)))

        def residuals(tt, P_fit=P_fit, w_n=w_n):
            dist, idx = tree.query(P_fit - tt)
            r_d = w_n * (dist - radii[idx])
            r_2 = ((_project(K, kp + tt) - x_ref) / config.sigma_px).ravel()
            return np.concatenate([r_d, r_2])

        sol = least_squares(residuals, t, loss="soft_l1", f_scale=config.f_scale_m * w_n, method="trf",
                            x_scale=0.01, max_nfev=60)
        t = sol.x
        n_used = len(P_fit)
        if rnd == 0 and config.projective_steps > 0:
            for _ in range(config.projective_steps):
                t = _projective_depth_step(t, kp, S, radii, depth_m, K, obs, config)
    if not np.all(np.isfinite(t)) or np.linalg.norm(t) > config.max_shift:
        out.notes.append(f"depth alignment refused a shift of {np.linalg.norm(t):.2f} m: hand not aligned")
        return out
    dist, idx = tree.query(P_fit - t)
    res = np.abs(dist - radii[idx])
    out.keypoints_3d = kp + t
    if obs.vertices is not None:
        out.vertices = obs.vertices + t
    out.translation_after = out.translation_before + t
    out.aligned = True
    out.alignment = {"shift_m": float(np.linalg.norm(t)), "points": int(n_used),
                     "median_residual_m": float(np.median(res)),
                     "reproj_px": float(np.median(np.linalg.norm(_project(K, kp + t) - x_ref, axis=1)))}
    return out


def visible_vertex_distance(vertices: np.ndarray, depth_m: np.ndarray, K: np.ndarray,
                            visible_tol: float = 0.01) -> np.ndarray:
    """For each vertex visible from the camera (nearest in its pixel, within ``visible_tol``), the
    distance [m] to the nearest depth point of the hand's pixels (for checking an alignment)."""
    uv = np.round(_project(K, vertices)).astype(int)
    H, W = depth_m.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    zbuf = np.full((H, W), np.inf)
    np.minimum.at(zbuf, (uv[inside, 1], uv[inside, 0]), vertices[inside, 2])
    vis = inside.copy()
    vis[inside] = vertices[inside, 2] <= zbuf[uv[inside, 1], uv[inside, 0]] + visible_tol
    m = np.zeros((H, W), bool)
    m[uv[vis, 1], uv[vis, 0]] = True
    m = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    P = backproject(depth_m, K, m)
    if len(P) == 0:
        return np.full(int(vis.sum()), np.inf)
    return cKDTree(P).query(vertices[vis])[0]


def occluder_mask(obs: HandObservation, depth_m: np.ndarray | None, K: np.ndarray,
                  config: AlignConfig | None = None, tol_m: float = 0.02) -> np.ndarray:
    """(H, W) bool: the pixels the hand covers, for the object stage to leave out.

    The hand's full skeleton mask (palm, all bones, thickened by ``finger_radius``); with depth
    and a 3D hand, only the pixels whose depth is at most ``tol_m`` behind the hand's rendered
    front surface, so a finger *behind* an object does not cut the object."""
    config = config or AlignConfig()
    shape = depth_m.shape if depth_m is not None else None
    if shape is None:
        raise InputError("occluder_mask: needs the image shape (give depth_m)")
    cfg = dataclasses.replace(config, wrist_skip=0.0, mask_dilate_px=2)
    if obs.keypoints_3d is None:
        # 2D only: bones drawn at a nominal thickness
        obs3 = dataclasses.replace(obs, keypoints_3d=np.column_stack([obs.keypoints_2d, np.ones(21)]))
        return hand_mask(obs3, np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]]), shape, np.zeros(3),
                         dataclasses.replace(cfg, finger_radius=max(2.0, 0.08 * obs.size_px)))
    m = _full_hand_mask(obs, K, shape, cfg)
    if depth_m is None or obs.vertices is None and obs.keypoints_3d is None:
        return m
    S, radii = hand_surface(obs, config)
    R = render_front_depth(S, radii, K, shape)
    R = cv2.erode(np.where(np.isfinite(R), R, 1e3).astype(np.float32), np.ones((3, 3), np.uint8), iterations=0)
    R = cv2.dilate(-R, np.ones((5, 5), np.uint8))  # nearest hand depth nearby (max of -R)
    near = -R
    d = depth_m
    ok = (d <= 0) | (d <= near + tol_m)
    return m & ok


def _full_hand_mask(obs: HandObservation, K: np.ndarray, shape, config: AlignConfig) -> np.ndarray:
    H, W = shape
    m = np.zeros((H, W), np.uint8)
    uv = _project(K, obs.keypoints_3d) if obs.keypoints_3d is not None else obs.keypoints_2d
    f = 0.5 * (K[0, 0] + K[1, 1])
    z = float(np.median(obs.keypoints_3d[:, 2]))
    th = max(1, int(round(2 * config.finger_radius * f / max(z, 0.1))))
    palm = np.round(uv[list(_PALM)]).astype(np.int32)
    cv2.fillConvexPoly(m, cv2.convexHull(palm), 1)
    for a, b in BONES:
        pa, pb = np.round(uv[a]).astype(int), np.round(uv[b]).astype(int)
        cv2.line(m, (int(pa[0]), int(pa[1])), (int(pb[0]), int(pb[1])), 1, th)
    tw = max(1, int(round(2 * config.wrist_radius * f / max(z, 0.1))))
    cv2.circle(m, (int(round(uv[0, 0])), int(round(uv[0, 1]))), tw // 2, 1, -1)
    if config.mask_dilate_px > 0:
        k = 2 * config.mask_dilate_px + 1
        m = cv2.dilate(m, np.ones((k, k), np.uint8))
    return m.astype(bool)
