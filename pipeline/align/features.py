"""Masked image features lifted to 3D, and the masked point cloud of one frame.

For a frame with colour I, depth Z [m], mask M and intrinsics K:

1. Crop I to the mask's bounding box (plus ``crop_margin`` px) so the detector's cost follows
   the object's size, not the image's; detect SIFT (or ORB) keypoints inside M eroded by
   ``mask_erode`` px (pixels at the mask's border mix object and background depth).
2. Lift each keypoint (u, v) with the median z̃ of the valid depths in a (2w+1)² window inside
   the eroded mask, rejecting windows whose depths spread more than ``max_depth_spread`` (a depth
   edge)::

       p_c = z̃ · K⁻¹ [u, v, 1]ᵀ,      p_ref = T_ref_c · p_c

3. The cloud: the eroded mask's valid depth pixels, back-projected the same way, on a pixel grid
   of stride ``cloud_stride`` (and later voxel-filtered by the ICP step).

No learned weights: OpenCV's SIFT (Lowe 2004) is patent-free since 4.4.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import cv2
import numpy as np

from .types import AlignmentError, FailureReason


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    detector: str = "sift"  # "sift" | "orb"
    max_features: int = 400  # per frame and object
    sift_contrast: float = 0.02  # SIFT contrast threshold (OpenCV default 0.04; small objects need more)
    crop_margin: int = 12  # [px] around the mask's bounding box
    upscale_below: int = 6000  # [px] masks smaller than this are upscaled 2x before detection
    downscale_above: int = 20000  # [px] masks larger than this are scaled by large_scale (speed)
    large_scale: float = 0.6
    mask_erode: int = 2  # [px] keypoints / cloud points this close to the mask border are dropped
    depth_window: int = 2  # [px] half-size w of the depth median window
    max_depth_spread: float = 0.015  # [m] max - min depth in the window (else: a depth edge)
    min_depth: float = 0.2  # [m]
    max_depth: float = 5.0  # [m]
    cloud_stride: int = 2  # [px] pixel grid of the cloud
    min_mask_px: int = 30  # [px] a smaller mask counts as "not visible"
    match_scale: bool = True  # detect demo and live features at matched object sizes (matched_scales)
    match_ratio: float = 2.0  # ... when one set's median mask area is at least this many times the other's
    min_scale: float = 0.35  # smallest detector scale matched_scales may choose

    def __post_init__(self):
        if self.detector not in ("sift", "orb"):
            raise ValueError(f"FeatureConfig.detector must be 'sift' or 'orb', got {self.detector!r}")


@dataclasses.dataclass(frozen=True)
class FrameFeatures:
    """Features of one object in one frame: ``uv`` (n, 2) pixels, ``xyz`` (n, 3) [m] in the
    set's reference camera, ``desc`` (n, D) descriptors (float32 SIFT / uint8 ORB), ``cloud``
    (m, 3) [m] reference camera, and the counts the checks use."""

    uv: np.ndarray
    xyz: np.ndarray
    desc: np.ndarray
    cloud: np.ndarray
    mask_px: int
    depth_px: int
    keypoints: int  # detected before depth filtering

    @property
    def n(self) -> int:
        return int(self.xyz.shape[0])


_DETECTORS: dict[tuple, object] = {}


def _detector(cfg: FeatureConfig):
    key = (cfg.detector, cfg.max_features, cfg.sift_contrast)
    if key not in _DETECTORS:
        if cfg.detector == "sift":
            _DETECTORS[key] = cv2.SIFT_create(nfeatures=cfg.max_features, contrastThreshold=cfg.sift_contrast)
        else:
            _DETECTORS[key] = cv2.ORB_create(nfeatures=cfg.max_features, fastThreshold=10, edgeThreshold=15,
                                             patchSize=15)
    return _DETECTORS[key]


def empty_features(dim: int, dtype) -> FrameFeatures:
    return FrameFeatures(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, dim), dtype), np.zeros((0, 3)), 0, 0, 0)


def descriptor_shape(cfg: FeatureConfig) -> tuple[int, type]:
    return (128, np.float32) if cfg.detector == "sift" else (32, np.uint8)


def backproject(K: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Camera-frame points (n, 3) of pixels ``uv`` (n, 2) at depths ``z`` (n,) [m]."""
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], 1)


def _to_ref(p: np.ndarray, T_ref_c: np.ndarray | None) -> np.ndarray:
    if T_ref_c is None:
        return p
    return p @ T_ref_c[:3, :3].T + T_ref_c[:3, 3]


def detector_scale(mask_px: float, cfg: FeatureConfig) -> float:
    """The image scale at which features of an object covering ``mask_px`` pixels are detected:
    2 below ``upscale_below`` px, ``large_scale`` above ``downscale_above``, else 1."""
    return 2.0 if mask_px < cfg.upscale_below else (cfg.large_scale if mask_px > cfg.downscale_above else 1.0)


def matched_scales(demo_px: Sequence[int], live_px: Sequence[int], cfg: FeatureConfig) -> tuple[list[float], list[float]]:
    """Detector scales that show the object at the same size in both sets.

    Both sets are brought to the resolution of the one that sees the object smaller (median
    mask area A = min(A_demo, A_live)), then scaled as :func:`detector_scale` scales an object
    of area A: every frame of a set with median area A_set gets s = detector_scale(A) · √(A / A_set)
    (the set's median, not the frame's own area: a hand covering half the object does not make
    it smaller), when the areas differ by ``match_ratio`` or more. Features from
    the close view then come from the image detail the far view also has: at its own scale
    the close view's strongest keypoints are fine texture that the far view blurs away (an
    object at 1.3 m against 0.8 m in the demo covers ~2.6x fewer pixels)."""
    med = [float(np.median([a for a in px if a >= cfg.min_mask_px] or [0])) for px in (demo_px, live_px)]
    A = min(med)
    # similar sizes (the same distance, another side or a hand in front): each set on its own
    if not cfg.match_scale or A <= 0 or max(med) < cfg.match_ratio * A:
        return [detector_scale(a, cfg) for a in demo_px], [detector_scale(a, cfg) for a in live_px]
    base = detector_scale(A, cfg)
    s_d, s_l = (float(np.clip(base * np.sqrt(A / m), cfg.min_scale, 2.0)) for m in med)
    return [s_d] * len(demo_px), [s_l] * len(live_px)


def extract(rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray,
            T_ref_c: np.ndarray | None = None, cfg: FeatureConfig = FeatureConfig(), *,
            scale: float | None = None) -> FrameFeatures:
    """Features and cloud of the masked object in one frame (module docstring), detected at image
    scale ``scale`` (None: :func:`detector_scale` of the mask's area).

    An empty (or tiny) mask gives empty features; the caller decides what that means.
    """
    dim, dtype = descriptor_shape(cfg)
    mask = np.asarray(mask, dtype=bool)
    mask_px = int(mask.sum())
    if mask_px < cfg.min_mask_px:
        return dataclasses.replace(empty_features(dim, dtype), mask_px=mask_px)
    H, W = mask.shape
    vs, us = np.nonzero(mask)
    m = cfg.crop_margin
    u0, u1 = max(int(us.min()) - m, 0), min(int(us.max()) + m + 1, W)
    v0, v1 = max(int(vs.min()) - m, 0), min(int(vs.max()) + m + 1, H)
    mask_c = mask[v0:v1, u0:u1].astype(np.uint8)
    depth_c = np.asarray(depth_m[v0:v1, u0:u1], dtype=np.float32)
    valid = (depth_c > cfg.min_depth) & (depth_c < cfg.max_depth)
    if cfg.mask_erode > 0:
        k = 2 * cfg.mask_erode + 1
        inner = cv2.erode(mask_c, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
        if inner.sum() < 0.25 * mask_c.sum():  # a thin object: erosion would remove it
            inner = mask_c > 0
    else:
        inner = mask_c > 0
    good = inner & valid
    depth_px = int((mask_c.astype(bool) & valid).sum())
    # the cloud
    s = max(int(cfg.cloud_stride), 1)
    gv, gu = np.nonzero(good[::s, ::s])
    gv, gu = gv * s, gu * s
    cloud = backproject(K, np.stack([gu + u0, gv + v0], 1).astype(np.float64), depth_c[gv, gu].astype(np.float64))
    cloud = _to_ref(cloud, T_ref_c)
    # the features
    gray = cv2.cvtColor(np.ascontiguousarray(rgb[v0:v1, u0:u1]), cv2.COLOR_RGB2GRAY)
    scale = detector_scale(mask_px, cfg) if scale is None else float(scale)
    det_mask = inner.astype(np.uint8) * 255
    if scale != 1.0:
        # area averaging when shrinking: the detail a far view blurs away, not aliased noise
        gray = cv2.resize(gray, None, fx=scale, fy=scale,
                          interpolation=cv2.INTER_LINEAR if scale > 1.0 else cv2.INTER_AREA)
        det_mask = cv2.resize(det_mask, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    kps, desc = _detector(cfg).detectAndCompute(gray, det_mask)
    n_kp = len(kps)
    if n_kp == 0 or desc is None:
        e = empty_features(dim, dtype)
        return dataclasses.replace(e, cloud=cloud, mask_px=mask_px, depth_px=depth_px)
    # keypoint centres in crop pixels (of an image scaled by s: (x + 0.5) / s - 0.5)
    pts = np.array([kp.pt for kp in kps], dtype=np.float64)
    pts = (pts + 0.5) / scale - 0.5
    z, ok = _window_depth(depth_c, good, pts, cfg)
    uv = pts[ok] + [u0, v0]
    xyz = _to_ref(backproject(K, uv, z[ok].astype(np.float64)), T_ref_c)
    return FrameFeatures(uv, xyz, np.asarray(desc)[ok], cloud, mask_px, depth_px, n_kp)


def _window_depth(depth: np.ndarray, good: np.ndarray, pts: np.ndarray, cfg: FeatureConfig):
    """Depth at each point from a plane fitted to the valid depths of its (2w+1)² window, and
    whether it is usable.

    Per point, least squares z ≈ a + b·du + c·dv over the valid window pixels (offsets du, dv
    from the rounded pixel), evaluated at the point's sub-pixel position. Usable when enough of
    the window is valid and no depth deviates from the plane by more than
    ``max_depth_spread`` / 2 + 3 σ_z(z) (a depth edge). A plane, not the window's spread: on a
    surface seen at a grazing angle (a plate 1.4 m away) the depth changes by ~1 cm per pixel
    without any edge, and a spread test rejected nine features in ten there."""
    H, W = depth.shape
    w = cfg.depth_window
    iu = np.clip(np.round(pts[:, 0]).astype(int), 0, W - 1)
    iv = np.clip(np.round(pts[:, 1]).astype(int), 0, H - 1)
    offs = np.arange(-w, w + 1)
    du, dv = np.meshgrid(offs, offs)
    du, dv = du.ravel().astype(np.float64), dv.ravel().astype(np.float64)
    uu = np.clip(iu[:, None] + du[None].astype(int), 0, W - 1)
    vv = np.clip(iv[:, None] + dv[None].astype(int), 0, H - 1)
    d = depth[vv, uu].astype(np.float64)
    g = good[vv, uu]
    n_valid = g.sum(1)
    X = np.stack([np.ones_like(du), du, dv], 1)  # (m, 3)
    gw = g.astype(np.float64)
    A = np.einsum("nm,mi,mj->nij", gw, X, X) + 1e-9 * np.eye(3)
    b = np.einsum("nm,mi,nm->ni", gw, X, d)
    theta = np.linalg.solve(A, b[..., None])[..., 0]  # (n, 3)
    r = np.where(g, d - theta @ X.T, 0.0)
    off = pts - np.stack([iu, iv], 1)
    z = theta[:, 0] + theta[:, 1] * off[:, 0] + theta[:, 2] * off[:, 1]
    tol = 0.5 * cfg.max_depth_spread + 3.0 * (0.0012 + 0.0019 * (z - 0.4) ** 2)
    ok = (n_valid >= max(6, (2 * w + 1) ** 2 // 3)) & good[iv, iu] & (np.abs(r).max(1) <= tol) & (z > cfg.min_depth)
    return z, ok


def static_support(clouds: Sequence[np.ndarray], voxel: float, min_frac: float,
                   min_frames: int = 4) -> Callable[[np.ndarray], np.ndarray]:
    """A test of which points (n, 3) lie where the set's frames agree on a surface.

    The object is static within a set while a demonstrator's hand moves: a voxel (edge
    ``voxel`` [m]) that holds cloud points of at least k = max(2, ⌈``min_frac`` · F⌉) of the F
    frames with points is the object's; one that only a frame or two fill is a hand (or a mask
    that bled onto it) passing by. With fewer than ``min_frames`` such frames every point passes."""
    F = sum(1 for c in clouds if len(c))
    if F < min_frames:
        return lambda p: np.ones(len(p), bool)
    uniq, counts = np.unique(np.concatenate([np.unique(voxel_keys(c, voxel)) for c in clouds if len(c)]),
                             return_counts=True)
    need = max(2, int(np.ceil(min_frac * F)))

    def supported(p: np.ndarray) -> np.ndarray:
        if len(p) == 0:
            return np.zeros(0, bool)
        k = voxel_keys(p, voxel)
        j = np.clip(np.searchsorted(uniq, k), 0, len(uniq) - 1)
        return (uniq[j] == k) & (counts[j] >= need)

    return supported


def voxel_keys(p: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per voxel of the points (n, 3) (coordinates within ±10 km)."""
    q = np.floor(np.asarray(p, float) / voxel).astype(np.int64) + (1 << 20)
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


def keep_points(f: FrameFeatures, keep_cloud: np.ndarray, keep_feat: np.ndarray) -> FrameFeatures:
    """The frame's features and cloud restricted to the points kept."""
    return dataclasses.replace(f, uv=f.uv[keep_feat], xyz=f.xyz[keep_feat], desc=f.desc[keep_feat],
                               cloud=f.cloud[keep_cloud])


def check_visible(feats: list[FrameFeatures], cfg: FeatureConfig, part: str, min_depth_px: int) -> None:
    """Raise :class:`AlignmentError` when the object is in no frame of ``part`` or has too few
    depth readings there."""
    if not any(f.mask_px >= cfg.min_mask_px for f in feats):
        best = max((f.mask_px for f in feats), default=0)
        raise AlignmentError(FailureReason.NOT_VISIBLE,
                             f"not visible in the {part} frames (largest mask {best} px, need "
                             f"{cfg.min_mask_px}): is the object in view, and is the mask of the right object?",
                             details={"part": part, "mask_px": [f.mask_px for f in feats]})
    if max(f.depth_px for f in feats) < min_depth_px:
        raise AlignmentError(FailureReason.TOO_FEW_DEPTH,
                             f"too few valid depth pixels in the {part} masks (best frame "
                             f"{max(f.depth_px for f in feats)}, need {min_depth_px}): too close, dark or "
                             "shiny for the depth camera?",
                             details={"part": part, "depth_px": [f.depth_px for f in feats]})
