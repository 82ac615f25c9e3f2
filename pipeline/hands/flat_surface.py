r"""Is an aligned hand only a picture on a surface? (a false-detection test on the depth image)

MediaPipe's tiled search now and then reports a small "hand" in printed texture: letters on a
box, a pattern on the table. :func:`pipeline.hands.align.align_hand` rejects those the depth
sees nowhere along their ray, but a texture on a surface facing the camera gives depth that a
hand lying flat on that surface would give too: the alignment places the "hand" on it and
matches as many surface samples as a real hand (box_on_plate seed 0, 400 frames: 5 such frames).

What separates them: a real hand is a body, 1.5 to 3 cm thick, so what the camera sees of it
stands out of whatever it rests on; a texture is the surface. With :math:`M` the detection's
2D hand (palm and bones drawn from its keypoints), :math:`V \subset M` its pixels whose depth is
within ``support_tol_m`` of the aligned hand's rendered front (what the depth shows of the
hand) and :math:`B` a ring around :math:`M` (``flat_ring`` x the hand's size wide), a plane
:math:`\Pi` is fitted to the points of :math:`V` (RANSAC, inliers within ``flat_tol_m``), and

.. math::

    \mathrm{on} = \frac{|\{p \in V : d(p, \Pi) < \tau\}|}{|V|}, \qquad
    \mathrm{ring\_on} = \frac{|\{p \in B : d(p, \Pi) < \tau\}|}{|B|}

The hand lies *on a flat surface* when on ≥ ``flat_min_on`` (what is seen of it is one plane)
and ring_on ≥ ``flat_min_ring_on`` (the plane goes on around it, at the same depth): a hand
flat on a table would be planar, but its top is 1.5 cm or more above the table, so the ring is
off its plane.

Measured (the figures behind the defaults): the 5 false hands of box_on_plate s0 (400 frames)
that alignment kept: on 1.0, ring_on 0.58 to 1.0 (its 11 other false hands are rejected before,
seen at no depth along their ray); 712 true hands (oracle hands with
HaMeR-like noise, 8 tasks x seeds 0 to 2, every third frame): none flagged, ring_on at most
0.35; the two real frames' MediaPipe hands (1.85 m): ring_on 0.11 and 0.01.

Depth noise only makes a surface look less flat (on falls), so noisy far depth can miss a
false hand but does not reject a real one.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from .depth_points import masked_points
from .types import BONES, PALM


@dataclasses.dataclass(frozen=True)
class FlatSurface:
    """The test's figures: ``on`` and ``ring_on`` (module docstring), the numbers of seen and ring
    points, and ``flat``: the hand lies on a flat surface (not a hand). ``flat`` is False when
    there were too few points to judge."""

    on: float
    ring_on: float
    seen: int
    ring: int
    flat: bool


def detection_mask(uv: np.ndarray, shape: tuple[int, int], bone_frac: float = 0.1) -> np.ndarray:
    """(H, W) bool: the 2D hand of keypoints ``uv`` (21, 2) px: the palm's hull and the bones,
    ``bone_frac`` x the hand's size thick."""
    uv = np.asarray(uv, np.float64)
    m = np.zeros(shape, np.uint8)
    size = max(float(np.ptp(uv[:, 0])), float(np.ptp(uv[:, 1])), 1.0)
    th = max(1, int(round(bone_frac * size)))
    cv2.fillConvexPoly(m, cv2.convexHull(np.round(uv[list(PALM)]).astype(np.int32)), 1)
    for a, b in BONES:
        pa, pb = np.round(uv[a]).astype(int), np.round(uv[b]).astype(int)
        cv2.line(m, (int(pa[0]), int(pa[1])), (int(pb[0]), int(pb[1])), 1, th)
    return m.astype(bool)


def fit_plane(P: np.ndarray, tol: float, hypotheses: int = 64, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC plane through the points ``P`` (N, 3): (centroid, unit normal) of the largest set
    within ``tol``, refitted to it by least squares. Deterministic (seeded)."""
    rng = np.random.default_rng(seed)
    best, best_n = None, -1
    for _ in range(hypotheses):
        s = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        ln = np.linalg.norm(n)
        if ln < 1e-12:
            continue
        n /= ln
        k = int(np.count_nonzero(np.abs((P - s[0]) @ n) < tol))
        if k > best_n:
            best, best_n = (s[0], n), k
    if best is None:  # all samples degenerate (collinear points)
        c = P.mean(axis=0)
        return c, np.linalg.svd(P - c, full_matrices=False)[2][2]
    w = np.abs((P - best[0]) @ best[1]) < tol
    c = P[w].mean(axis=0)
    return c, np.linalg.svd(P[w] - c, full_matrices=False)[2][2]


def flat_surface(uv: np.ndarray, front_depth: np.ndarray, depth_m: np.ndarray, K: np.ndarray,
                 seen_tol_m: float, tol_m: float = 0.008, ring: float = 0.3, min_on: float = 0.9,
                 min_ring_on: float = 0.5, min_points: int = 20) -> FlatSurface:
    """:class:`FlatSurface` of a hand detected at ``uv`` (21, 2) px whose aligned surface renders
    to ``front_depth`` (H, W) [m] (inf where it is not), on ``depth_m`` (module docstring)."""
    H, W = depth_m.shape
    m = detection_mask(uv, (H, W))
    size = max(float(np.ptp(uv[:, 0])), float(np.ptp(uv[:, 1])), 1.0)
    r = max(4, int(round(ring * size)))
    mu8 = m.astype(np.uint8)
    near = cv2.dilate(mu8, np.ones((5, 5), np.uint8)).astype(bool)
    big = cv2.dilate(mu8, np.ones((2 * r + 5, 2 * r + 5), np.uint8)).astype(bool)
    Pr = masked_points(depth_m, K, big & ~near)[0]
    Pm, pv, pu = masked_points(depth_m, K, m)
    R = front_depth[pv, pu]
    V = Pm[np.isfinite(R) & (np.abs(Pm[:, 2] - R) < seen_tol_m)]
    if len(V) < min_points or len(Pr) < min_points:
        return FlatSurface(0.0, 0.0, len(V), len(Pr), False)
    c, n = fit_plane(V, tol_m)
    on = float(np.mean(np.abs((V - c) @ n) < tol_m))
    ring_on = float(np.mean(np.abs((Pr - c) @ n) < tol_m))
    return FlatSurface(on, ring_on, len(V), len(Pr), on >= min_on and ring_on >= min_ring_on)

