r"""Depth alignment of a hand (the HRT1 paper's Eq. 1).

An RGB hand estimator places the hand in depth only by a size prior (MediaPipe) or by a weak
perspective camera (HaMeR, often 0.1 to 0.6 m off). With the depth image the translation is
fixed as

.. math::

    t^* = \arg\min_t \; \lambda \sum_{p \in D_h} d\big(p, \mathcal{H} + t\big)^2
          + \sum_j \big\| \pi(X_j + t) - x_j \big\|^2

where :math:`D_h` are the depth points seen on the hand (below), :math:`d(p, \mathcal{H} + t)`
the distance of depth point p to the nearest point of the translated hand surface, :math:`X_j`
the 21 keypoints, :math:`x_j` their 2D positions (the detector's, or the estimator's own
projection) and :math:`\pi` the pinhole projection.

The hand surface :math:`\mathcal{H}` is the mesh's vertices for mesh hands (HaMeR) and, for
keypoint hands (MediaPipe, the oracle), points sampled along the bones and over the palm with a
radius (a capsule skeleton: d = | |p - s| - r |).

Which depth points are the hand's (:math:`D_h`). Under the hand's mask (the projected hand)
the sensor sees the hand only where nothing is in front of it: a hand behind or under the
object it carries shows a few fingers, and the rest of its mask is the object. A depth point
*nearer* than the hand's rendered front surface :math:`R_t` at its pixel is an occluder
(consistent with the hand being there, but no evidence of where): with :math:`M_t` the mask and
:math:`\tau` = ``occluder_tol_m``,

.. math::

    D_h(t) = \{\, p \in M_t :\; p_z \ge R_t(\pi(p)) - \tau,\;
             \big| d(p, \mathcal{H} + t) \big| < w \,\}

(:math:`w` = ``layer_gap`` in the first round, ``trim_m`` after it: the background seen past
the fingers is left out too). :math:`D_h` is fixed from the current t before each solve (as in
ICP) and formed again for the next round. Without that rule the points of the object in front
pull a mostly hidden hand onto the object's surface (2 to 8 cm off).

The start. Eq. 1 is solved locally, so the start must be in the right depth layer: the hand is
placed along the viewing ray of its centre (its 2D position kept) where the depth supports it
best (:func:`hand_support`): surface samples *matched* (seen at their depth) minus
``through_weight`` x samples *seen through* (the sensor sees something behind them: the hand
cannot be there); samples behind something nearer (*occluded*) count for nothing, so a hand
behind the object it holds is not pulled onto the object (its visible fingers would be seen
through) and a hand in front of a wall is not pushed into it (the wall matches only the rim).
The hypotheses keep the estimate's size, its image (the hand scaled about the camera centre:
HaMeR's weak perspective fixes the hand's image better than its size) or half way between
(``search_size_mix``); the search spans ``max_shift`` either side.

Then: solve, two median projective depth steps along the ray (:func:`_projective_depth_step`,
the direction nearest-point distances measure worst), and two more rounds of mask -> D_h ->
solve so the mask follows the hand; a later round that the depth supports less than the one
before (matched - ``through_weight`` x seen through) is not taken.

Rejected: when the depth has readings under the hand but matches fewer than ``min_matched`` of
its surface samples at every depth along its ray, nothing hand-shaped is there: the 2D detection
is not a hand the depth can see (a hand-like texture, a picture of a hand). The hand comes back
with ``alignment["rejected"]`` (see :func:`rejected`), and :func:`pipeline.understand.understand`
drops it with a message: a false hand would become a wrong gripper pose. Also rejected: an
aligned hand whose depth is one flat surface that goes on around it (``flat_check``, see
:mod:`pipeline.hands.flat_surface`): a texture on a box's face, which a hand lying flat on the
face would match as well.

Too weak: when fewer than ``min_matched`` surface samples are seen at the aligned hand's depth
(the hand hidden, or only holes), the hand is returned unchanged with ``aligned=False`` and a
note (how many samples matched, were hidden, were seen through), as when depth is missing or
fewer than ``min_points`` points are under the mask: the translation is not invented.

Other robustness: zero depth readings are not points; a robust loss (soft-L1, scale
``f_scale_m``) keeps far points from pulling.

Residuals are scaled as ``d / sigma_depth`` and ``r / sigma_px``, so ``λ`` is
``(sigma_px / sigma_depth)^2`` in the equation above (``lambda_depth`` multiplies it; the depth
term weighs as ``points_ref`` points however many :math:`D_h` holds).
"""
from __future__ import annotations

import dataclasses
import logging

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from ..errors import InputError
from .depth_points import masked_points
from .flat_surface import flat_surface
from .types import BONES, PALM, HandObservation

log = logging.getLogger(__name__)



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
    layer_gap: float = 0.04  # [m] first round: points this far from the hand's surface are left out
    rounds: int = 3
    trim_m: float = 0.015  # [m] after the first round, points farther than this from the hand are dropped
    projective_steps: int = 2  # after the first solve: median rendered-vs-measured depth steps
    wrist_skip: float = 0.5  # the mask leaves out this fraction of the palm next to the wrist
    max_shift: float = 1.0  # [m] a solved shift larger than this is refused
    # visibility (see the module docstring): matched / occluded / seen-through surface samples
    support_tol_m: float = 0.015  # [m] a surface sample within this of the measured depth is matched
    through_weight: float = 3.0  # start search: score = matched - this x seen-through
    search_step_m: float = 0.01  # [m] start search step along the ray (+- max_shift), then step / 4
    search_size_mix: tuple[float, ...] = (0.0, 0.5, 1.0)  # start: 0 keeps the estimate's size, 1 its image
    occluder_tol_m: float = 0.01  # [m] a point this much nearer than the hand's surface: an occluder
    min_matched: int = 8  # fewer surface samples matched by the depth at t*: too weak, not aligned
    # a hand that is only a picture on a flat surface (see pipeline.hands.flat_surface)
    flat_check: bool = True
    flat_tol_m: float = 0.008  # [m] plane inlier distance
    flat_ring: float = 0.3  # ring width around the hand, x its size in pixels
    flat_min_on: float = 0.9  # of what is seen of the hand on one plane ...
    flat_min_ring_on: float = 0.5  # ... and of the ring around it on that plane: not a hand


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
    for a, b in zip(PALM[1:-1], PALM[2:]):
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
    return masked_points(depth_m, K, mask)[0]


@dataclasses.dataclass(frozen=True)
class HandSupport:
    """How the depth image agrees with the hand surface at a shift, over the surface samples that
    project inside the image onto a depth reading: ``matched`` within ``support_tol_m`` of the
    measured depth (the sensor sees the hand there), ``occluded`` behind something nearer (the
    object in the hand, an occluder, the hand's own front: consistent with the placement, no
    evidence for it), ``through`` in front of what the sensor sees (the camera sees through the
    hand there: evidence against the placement). ``soft``: matched samples weighted
    ``1 - (residual / tol)^2``, a peaked version of ``matched`` for the start search."""

    matched: np.ndarray
    occluded: np.ndarray
    through: np.ndarray
    soft: np.ndarray


def hand_support(S: np.ndarray, radii: np.ndarray, shifts: np.ndarray, depth_m: np.ndarray, K: np.ndarray,
                 tol_m: float, scales: np.ndarray | None = None) -> HandSupport:
    """:class:`HandSupport` of the surface samples ``S`` (radius ``radii``: a sample's front is
    its centre's depth minus its radius) moved to ``scales[c] * S + shifts[c]`` for each of the C
    candidates (shifts (C, 3) [m], scales (C,), default 1): arrays of shape (C,)."""
    shifts = np.atleast_2d(shifts)
    k = np.ones(len(shifts)) if scales is None else np.asarray(scales, np.float64)
    if len(shifts) == 1 and len(k) > 1:
        shifts = np.repeat(shifts, len(k), axis=0)
    H, W = depth_m.shape
    P = k[:, None, None] * S[None] + shifts[:, None]
    radii = k[:, None] * radii[None]
    z = P[..., 2]
    zc = np.maximum(z, 1e-6)
    u = np.rint(P[..., 0] / zc * K[0, 0] + K[0, 2]).astype(np.int64)
    v = np.rint(P[..., 1] / zc * K[1, 1] + K[1, 2]).astype(np.int64)
    ins = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > 0.05)
    zs = np.where(ins, depth_m[np.clip(v, 0, H - 1), np.clip(u, 0, W - 1)], 0.0)
    ok = ins & (zs > 0)
    d = zs - (z - radii)
    matched = ok & (np.abs(d) <= tol_m)
    soft = np.where(matched, 1.0 - (d / tol_m) ** 2, 0.0).sum(axis=1)
    return HandSupport(matched.sum(axis=1), (ok & (d < -tol_m)).sum(axis=1),
                       (ok & (d > tol_m)).sum(axis=1), soft)


def _support_score(S, radii, t, depth_m, K, config) -> float:
    sup = hand_support(S, radii, t, depth_m, K, config.support_tol_m)
    return float(sup.soft[0] - config.through_weight * sup.through[0])


def _ray_search(S: np.ndarray, radii: np.ndarray, c: np.ndarray, depth_m: np.ndarray, K: np.ndarray,
                config: AlignConfig) -> tuple[np.ndarray, float]:
    """The start: the depth along the viewing ray of the hand's centre ``c`` at which the depth
    image supports the hand best, soft-matched - ``through_weight`` x seen-through (see
    :class:`HandSupport`), over +- ``max_shift`` in steps of ``search_step_m``, then a quarter
    step about the best. At each depth the hand is tried with its own size (moved along the
    ray: the oracle's error, a rigid slide), with the image the RGB estimator saw (scaled about
    the camera centre, every sample's pixel kept: HaMeR's weak perspective fixes the image
    better than the size) and half way (``search_size_mix``: 0, 1, 0.5). A hand behind the
    object it holds is not pulled onto the object (its fingers seen behind it would be seen
    through), a hand in front of a wall not pushed into it (the wall only matches the rim).
    Returns the shift that brings the (unscaled) hand's centre to that depth, and the number
    of samples matched there."""
    def best_of(s: np.ndarray):
        s = s[c[2] + s > 0.1]
        best = (-np.inf, 0.0, 0.0)
        for a in config.search_size_mix:
            k = 1.0 + a * s / c[2]
            # k * c + T: the centre at depth c_z + s
            T = c[None] * ((s / c[2])[:, None] - (k - 1.0)[:, None])
            sup = hand_support(S, radii, T, depth_m, K, config.support_tol_m, scales=k)
            score = sup.soft - config.through_weight * sup.through
            j = int(np.argmax(score))
            if score[j] > best[0]:
                best = (float(score[j]), float(s[j]), float(sup.matched[j]))
        return best

    step = config.search_step_m
    _, s0, _ = best_of(np.arange(-config.max_shift, config.max_shift + 0.5 * step, step))
    _, s1, matched = best_of(s0 + np.arange(-step, step + 1e-9, step / 4))  # finer about the best
    return c * (s1 / c[2]), matched


def render_front_depth(S: np.ndarray, radii: np.ndarray, K: np.ndarray, shape: tuple[int, int],
                       splat_m: float = 0.004) -> np.ndarray:
    """Depth [m] of the hand's nearest surface per pixel (inf where it is not), from surface
    samples ``S`` of radius ``radii`` (spheres; radius 0 = mesh vertices splatted ``splat_m``)."""
    H, W = shape
    zbuf = np.full(H * W, np.inf)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    S = np.asarray(S, np.float64)
    radii = np.asarray(radii, np.float64)
    front = S[:, 2] > 0.05
    S, radii = S[front], radii[front]
    rr = np.maximum(radii, splat_m)
    u, v = fx * S[:, 0] / S[:, 2] + cx, fy * S[:, 1] / S[:, 2] + cy
    ru = rr * max(fx, fy) / S[:, 2]
    order = np.argsort(ru)  # chunks of similar footprint: a small pixel box each
    for c in range(0, len(order), 256):
        k = order[c:c + 256]
        m = int(np.ceil(ru[k].max())) + 1
        d = np.arange(-m, m + 1, dtype=np.float64)
        uu = np.floor(u[k])[:, None, None] + d[None, None, :]
        vv = np.floor(v[k])[:, None, None] + d[None, :, None]
        z = S[k, 2][:, None, None]
        rho2 = ((uu - u[k][:, None, None]) * z / fx) ** 2 + ((vv - v[k][:, None, None]) * z / fy) ** 2
        inside = (rho2 <= (rr[k] ** 2)[:, None, None]) & (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
        zz = z - np.sqrt(np.maximum((radii[k] ** 2)[:, None, None] - rho2, 0.0))
        uu, vv = np.broadcast_to(uu, inside.shape)[inside], np.broadcast_to(vv, inside.shape)[inside]
        np.minimum.at(zbuf, (vv * W + uu).astype(np.int64), zz[inside])
    return zbuf.reshape(H, W)


def _projective_depth_step(t: np.ndarray, kp: np.ndarray, S: np.ndarray, radii: np.ndarray,
                           depth_m: np.ndarray, K: np.ndarray, obs: HandObservation,
                           config: AlignConfig) -> np.ndarray:
    """Slide the hand along the viewing ray by the median per-pixel difference between the
    measured depth and the hand's rendered front surface, over the pixels of its mask that are
    neither occluders (nearer by more than ``occluder_tol_m``) nor background (farther by more
    than ``layer_gap``), within ``layer_gap`` of their median.

    Nearest-point distances hardly change when a surface seen at a slant slides along the view
    direction (the hand is often seen edge-on from a robot's head): this projective term
    measures exactly that direction."""
    R = render_front_depth(S + t, radii, K, depth_m.shape)
    m = hand_mask(obs, K, depth_m.shape, t, config) & np.isfinite(R) & (depth_m > 0)
    diff = depth_m[m].astype(np.float64) - R[m]
    # what is nearer than the hand's surface is an occluder (no evidence of the hand's depth),
    # what is far behind it the background seen past the fingers
    diff = diff[(diff >= -config.occluder_tol_m) & (diff <= config.layer_gap)]
    if diff.size < config.min_points:
        return t
    med = float(np.median(diff))
    diff = diff[np.abs(diff - med) < config.layer_gap]
    if diff.size < config.min_points:
        return t
    s = float(np.median(diff))
    c = kp.mean(axis=0) + t
    return t + c * (s / c[2])


def _weak_note(sup: HandSupport, n: int, where: str) -> str:
    return (f"depth evidence too weak ({where}: {int(sup.matched[0])} of {n} hand surface samples "
            f"seen at their depth, {int(sup.occluded[0])} hidden behind something nearer, "
            f"{int(sup.through[0])} seen through): hand not aligned")


def rejected(obs: HandObservation) -> bool:
    """Did depth alignment find that no hand is where ``obs`` says (module docstring)?"""
    return bool((obs.alignment or {}).get("rejected", False))


def align_hand(obs: HandObservation, depth_m: np.ndarray | None, K: np.ndarray,
               config: AlignConfig | None = None, keypoints_2d_ref: np.ndarray | None = None) -> HandObservation:
    """Solve Eq. 1 for ``obs`` and return a copy with keypoints / vertices translated by t*.

    ``keypoints_2d_ref``: the 2D targets of the reprojection term (default ``obs.keypoints_2d``).
    Without depth, with too few depth points under the hand, or with too little of the hand seen
    in the depth (fewer than ``min_matched`` surface samples at their depth: hidden), the hand is
    returned unchanged with ``aligned=False`` and a note saying why. ``alignment`` holds the
    solve's statistics, with the support at t* (``matched`` / ``occluded`` / ``through`` surface
    samples, see :class:`HandSupport`).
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

    n0 = int((hand_mask(obs, K, depth_m.shape, np.zeros(3), config) & (depth_m > 0)).sum())
    if n0 < config.min_points:
        out.notes.append(f"only {n0} depth points under the hand (holes?): hand not aligned")
        return out
    # start: along the viewing ray of the hand's centre, where the depth supports the hand best
    # t: the shift applied to the estimate
    t, matched = _ray_search(S, radii, kp.mean(axis=0), depth_m, K, config)
    if matched < config.min_matched:
        sup = hand_support(S, radii, t, depth_m, K, config.support_tol_m)
        out.notes.append(_weak_note(sup, len(S), "at any depth along its ray") + "; the depth sees no hand "
                         "there: not a hand (a detection on a texture or a picture?)")
        out.alignment = {"rejected": True, "matched": int(sup.matched[0]), "occluded": int(sup.occluded[0]),
                         "through": int(sup.through[0]), "samples": len(S)}
        return out
    P_used = np.zeros((0, 3))
    for rnd in range(config.rounds):
        mask = hand_mask(obs, K, depth_m.shape, t, config)
        P, pv, pu = masked_points(depth_m, K, mask)
        if len(P) < config.min_points:
            if rnd == 0:
                out.notes.append(f"only {len(P)} depth points under the hand (holes?): hand not aligned")
                return out
            break
        if len(P) > config.max_points:
            k = rng.choice(len(P), config.max_points, replace=False)
            P, pv, pu = P[k], pv[k], pu[k]
        # D_h: the masked depth points that are not occluders (nearer than the hand's rendered
        # front surface by more than occluder_tol_m: the object in the hand, an arm in front)
        R = render_front_depth(S + t, radii, K, depth_m.shape)[pv, pu]
        keep = ~(np.isfinite(R) & (P[:, 2] < R - config.occluder_tol_m))
        # ... and near the hand's surface: a wide window in the first round, trim_m after
        dist, idx = tree.query(P - t)
        keep &= np.abs(dist - radii[idx]) < (config.layer_gap if rnd == 0 else config.trim_m)
        if keep.sum() < config.min_points:
            if rnd == 0:
                out.notes.append(f"only {int(keep.sum())} depth points on the hand's surface "
                                 "(the rest nearer: hidden?): hand not aligned")
                return out
            break
        P_fit = P[keep]

        w_n = w_d * np.sqrt(min(1.0, config.points_ref / max(len(P_fit), 1)))

        def residuals(tt, P_fit=P_fit, w_n=w_n):
            dist, idx = tree.query(P_fit - tt)
            r_d = w_n * (dist - radii[idx])
            r_2 = ((_project(K, kp + tt) - x_ref) / config.sigma_px).ravel()
            return np.concatenate([r_d, r_2])

        sol = least_squares(residuals, t, loss="soft_l1", f_scale=config.f_scale_m * w_n, method="trf",
                            x_scale=0.01, max_nfev=60)
        if rnd > 0 and (_support_score(S, radii, sol.x, depth_m, K, config)
                        < _support_score(S, radii, t, depth_m, K, config)):
            break  # a later round the depth supports less (pulled onto an occluder): keep the last
        t = sol.x
        P_used = P_fit
        if rnd == 0 and config.projective_steps > 0:
            for _ in range(config.projective_steps):
                t = _projective_depth_step(t, kp, S, radii, depth_m, K, obs, config)
    if not np.all(np.isfinite(t)) or np.linalg.norm(t) > config.max_shift:
        out.notes.append(f"depth alignment refused a shift of {np.linalg.norm(t):.2f} m: hand not aligned")
        return out
    sup = hand_support(S, radii, t, depth_m, K, config.support_tol_m)
    matched, through = int(sup.matched[0]), int(sup.through[0])
    if matched < config.min_matched:
        out.notes.append(_weak_note(sup, len(S), "aligned"))
        return out
    flat_stats = {}
    if config.flat_check:
        R = render_front_depth(S + t, radii, K, depth_m.shape)
        flat = flat_surface(np.asarray(obs.keypoints_2d, np.float64), R, depth_m, K, config.support_tol_m,
                            config.flat_tol_m, config.flat_ring, config.flat_min_on, config.flat_min_ring_on)
        if flat.flat:
            out.notes.append(f"the depth shows one flat surface where the hand would be ({flat.on:.0%} of what is "
                             f"seen of it on one plane, which goes on over {flat.ring_on:.0%} of the ring around "
                             "it): not a hand (a detection on a texture or a picture?)")
            out.alignment = {"rejected": True, "flat": True, "flat_on": flat.on, "flat_ring_on": flat.ring_on,
                             "matched": matched, "occluded": int(sup.occluded[0]), "through": through,
                             "samples": len(S)}
            return out
        flat_stats = {"flat_on": flat.on, "flat_ring_on": flat.ring_on}
    dist, idx = tree.query(P_used - t)
    res = np.abs(dist - radii[idx])
    out.keypoints_3d = kp + t
    if obs.vertices is not None:
        out.vertices = obs.vertices + t
    out.translation_after = out.translation_before + t
    out.aligned = True
    out.alignment = {"shift_m": float(np.linalg.norm(t)), "points": len(P_used),
                     "median_residual_m": float(np.median(res)),
                     "reproj_px": float(np.median(np.linalg.norm(_project(K, kp + t) - x_ref, axis=1))),
                     "matched": matched, "occluded": int(sup.occluded[0]), "through": through, **flat_stats}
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
    palm = np.round(uv[list(PALM)]).astype(np.int32)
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
