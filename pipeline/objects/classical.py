"""The embedded default object backend: a prompt -> segmentation from colour and depth -> tracking.

No learned model, CPU only (OpenCV):

1. **Support plane.** On the first frame a plane is fitted (RANSAC) to the depth points in a
   ring around the prompt box: the table the object stands on. Its height map
   ``h(p) = n·p + d`` (n towards the camera) splits "above the support" from the support.
2. **First mask.** GrabCut seeded by depth: inside the box, pixels above the support are
   probable foreground (the largest connected blob of them, eroded, definite foreground),
   support pixels and everything outside the box background. Without depth, plain GrabCut
   from the box.
3. **Tracking with depth (default).** The first mask's depth points become a rigid 3D model
   (:mod:`.rigid`). Each next frame its pose is found by point-to-plane ICP against the depth,
   started from the last pose, a constant-velocity guess and the motion that the optical flow
   of the last mask's pixels gives in 3D, and, when mostly hidden, the motion of what covers it
   (a carried object moves with the hand). The pose the depth supports best wins: matched
   model points minus 3x those the camera sees through (:class:`.rigid.PoseSupport`; points
   hidden behind something nearer count for nothing). Pixels coloured like what was seen in
   front of the model (the hand's colours, never the model's own) give ICP no correspondences.
   A mostly hidden object (a carried toy under the hand that holds it) keeps its rotation, ICP
   moves only its position, and depth in front of it pulls it less (a finger on it is not its
   surface). A model ICP lost is looked for by colour around its last place (up to 0.1 m away),
   and over the whole image when the camera sees through a fifth of it; a found pose is taken
   only where the camera sees through almost none of it and sees as much of it as usual.
   The moved model is rendered: its pixels are the object
   where the sensor sees the model's depth, an occluder where it sees something nearer (the
   hand), or where a pixel joining such an occluder looks more like the colours seen in front
   than like the model there (a finger touching the object). That prior does not erode under
   the hand and is whole again when the hand leaves. GrabCut, seeded by it (the rendered
   visible part probable foreground, its core definite, a band around the model probable
   background; occluders, support, other objects and points far from the object background)
   refines the edges. A still, unoccluded object seen as before keeps its last mask.
4. **Tracking without depth** (or without a model). The last mask is carried by dense optical
   flow (DIS, backward flow, so the warp has no holes), then re-segmented by GrabCut seeded
   from it: its eroded core definite foreground, the rest probable foreground, a band around it
   probable background; support pixels, the given occluders (the hand's mask, from the hands
   stage) and the other objects' masks of that frame are background. The result keeps only
   above-support pixels (where depth is valid) and the blobs that overlap the carried mask.
   A result whose area jumps (``area_jump``) is refused for the carried mask, with a message.

Objects are segmented in prompt order each frame and later ones exclude earlier ones' pixels:
give the object that ends up on top (the manipulated one) first.
"""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterable, Sequence

import cv2
import numpy as np

from ..errors import InputError
from .rigid import (
    PointMap,
    RigidModel,
    build_model,
    colour_distance,
    flow_motion,
    icp,
    model_box,
    nearest_colour,
    pose_support,
    remember_occluder,
    render,
    search_shift,
    to_lab,
)
from .types import ObjectTrack, Prompt, mask_box

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class ClassicalConfig:
    ring_px: int = 40  # [px] width of the ring around the box where the support plane is fitted
    plane_inlier_m: float = 0.008  # [m] RANSAC inlier distance
    plane_iters: int = 150
    above_m: float = 0.006  # [m] minimum height above the support of an object pixel
    box_margin_px: int = 4  # [px] the box is grown by this before segmenting
    grabcut_iters_first: int = 5
    grabcut_iters_track: int = 3
    roi_margin_px: int = 30  # [px] the tracking ROI around the carried mask
    erode_px: int = 4  # [px] the carried mask's core (definite foreground)
    band_px: int = 12  # [px] band of probable background around the carried mask
    occluder_dilate_px: int = 2  # [px]
    area_jump: float = 2.5  # a new mask more than this x (or less than 1/this) the last is refused
    min_area_px: int = 30
    flow: bool = True
    flow_preset: str = "medium"  # OpenCV DIS preset: 'fast' misses motions over ~15 px (a towel wiped back and forth)
    radius_margin: float = 1.2  # object pixels lie within this x the first mask's 3D radius of its centre
    radius_pad_m: float = 0.01  # [m] ... plus this
    geometric_union: bool = False  # add above-support pixels near the object that GrabCut dropped
    rigid: bool = True  # track a rigid 3D model of the object (needs depth and K), see .rigid
    rigid_depth_tol_m: float = 0.015  # [m] a model pixel is the object where the sensor sees its depth within this
    rigid_min_inliers: float = 0.15  # an ICP that matches less of the visible model keeps its start pose
    rigid_colour_min: float = 6.0  # a model pixel this close (CIE Lab, L / 3) to the model's colour is the object
    rigid_colour_win_px: int = 2  # [px] ... to any model colour within this of the pixel
    rigid_colour_ratio: float = 0.7  # ... else an occluder if this x nearer the colours seen in front of the model
    rigid_search_px: int = 48  # [px] a lost model is looked for by colour this far around (0: never)
    rigid_hidden_hold: float = 0.5  # hidden: what covered it last frame was this x its mask (rotation held)
    rigid_hidden_front_huber_m: float = 0.001  # [m] hidden: ICP's Huber knee where the sensor sees something in front
    rigid_search_max_m: float = 0.1  # [m] ... and taken only within this of where ICP left it
    rigid_search_below: float = 0.8  # ... when ICP matches less than this x its running fraction
    rigid_keep_frac: float = 0.6  # GrabCut's mask is refused when it keeps less than this of the model's
    rigid_through_weight: float = 3.0  # pose choice: matched - this x seen-through model points (rigid.PoseSupport)
    rigid_relocate: bool = True  # a lost model (below) is looked for by colour over the whole image
    rigid_lost_through: float = 0.2  # ... lost: the camera sees through more than this share of the visible model
    rigid_occluder_colour: bool = True  # pose: pixels coloured like what was in front of the model are left out
    rigid_grabcut: bool = True  # refine the rendered model's mask with GrabCut (edges, unseen faces)
    rigid_found_score: float = 0.5  # a found pose is also taken when its score is this x its visible points
    rigid_icp_colour: float = 15.0  # ICP: a correspondence pulls only within this colour of the model's (0: any)
    rigid_icp_colour_hidden_only: bool = True  # ... only while mostly hidden
    rigid_support_colour: float = 15.0  # pose choice: a point seen at its depth counts only within this colour (0: depth alone)


@dataclasses.dataclass
class SupportPlane:
    """``n·p + d = h`` [m] (n unit, towards the camera), in the camera frame."""

    n: np.ndarray
    d: float

    def height(self, P: np.ndarray) -> np.ndarray:
        return P @ self.n + self.d


def _points(depth_m: np.ndarray, K: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    z = depth_m[ys, xs].astype(np.float64)
    return np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], axis=1)


def fit_support_plane(depth_m: np.ndarray, K: np.ndarray, box, config: ClassicalConfig,
                      exclude: np.ndarray | None = None, seed: int = 0) -> SupportPlane | None:
    """RANSAC plane through the valid depth points in a ring around ``box``; None if too few."""
    H, W = depth_m.shape
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    r = config.ring_px
    ring = np.zeros((H, W), bool)
    ring[max(y0 - r, 0):min(y1 + r, H), max(x0 - r, 0):min(x1 + r, W)] = True
    ring[max(y0, 0):min(y1, H), max(x0, 0):min(x1, W)] = False
    ring &= depth_m > 0
    if exclude is not None:
        ring &= ~exclude
    ys, xs = np.nonzero(ring)
    if len(xs) < 50:
        return None
    P = _points(depth_m, K, ys, xs)
    rng = np.random.default_rng(seed)
    if len(P) > 4000:
        P = P[rng.choice(len(P), 4000, replace=False)]
    best_n, best_d, best_count = None, 0.0, 0
    for _ in range(config.plane_iters):
        a, b, c = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(b - a, c - a)
        nn = np.linalg.norm(n)
        if nn < 1e-9:
            continue
        n = n / nn
        d = -float(n @ a)
        count = int((np.abs(P @ n + d) < config.plane_inlier_m).sum())
        if count > best_count:
            best_n, best_d, best_count = n, d, count
    if best_n is None or best_count < 0.3 * len(P):
        return None
    inl = P[np.abs(P @ best_n + best_d) < config.plane_inlier_m]
    c = inl.mean(axis=0)
    n = np.linalg.svd(inl - c, full_matrices=False)[2][-1]
    if n @ c > 0:  # towards the camera: the camera (origin) has positive height
        n = -n
    return SupportPlane(n, -float(n @ c))


def _above(depth_m: np.ndarray, K: np.ndarray, plane: SupportPlane | None, roi, config: ClassicalConfig):
    """(above, support) bool masks of the ROI (valid depth only); None, None without plane/depth."""
    if plane is None:
        return None, None
    x0, y0, x1, y1 = roi
    d = depth_m[y0:y1, x0:x1]
    yy, xx = np.mgrid[y0:y1, x0:x1]
    valid = d > 0
    z = d.astype(np.float64)
    P = np.stack([(xx - K[0, 2]) / K[0, 0] * z, (yy - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    h = P @ plane.n + plane.d
    return valid & (h > config.above_m), valid & (h <= 0.5 * config.above_m)


def _roi(box, shape, margin: int):
    H, W = shape
    x0, y0, x1, y1 = box
    return (int(max(np.floor(x0) - margin, 0)), int(max(np.floor(y0) - margin, 0)),
            int(min(np.ceil(x1) + margin, W)), int(min(np.ceil(y1) + margin, H)))


def _grabcut(bgr_roi: np.ndarray, labels: np.ndarray, iters: int) -> np.ndarray | None:
    fg = np.isin(labels, (cv2.GC_FGD, cv2.GC_PR_FGD))
    bg = np.isin(labels, (cv2.GC_BGD, cv2.GC_PR_BGD))
    if fg.sum() < 10 or bg.sum() < 10:
        return None
    m = labels.copy()
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.setRNGSeed(0)  # GrabCut's GMM init draws from OpenCV's global RNG: same input, same mask
        cv2.grabCut(bgr_roi, m, None, bgd, fgd, iters, cv2.GC_INIT_WITH_MASK)
    except cv2.error as exc:  # degenerate colour models
        log.debug("grabCut failed: %s", exc)
        return None
    return np.isin(m, (cv2.GC_FGD, cv2.GC_PR_FGD))


def _keep_overlapping(mask: np.ndarray, prior: np.ndarray, min_frac: float = 0.1) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask
    keep = np.zeros(n, bool)
    for k in range(1, n):
        comp = lab == k
        ov = np.logical_and(comp, prior).sum()
        if ov >= min_frac * comp.sum() and ov > 0:
            keep[k] = True
    if not keep.any():
        keep[1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))] = True
    return keep[lab]


def _grabcut_labels(outline: np.ndarray, fg: np.ndarray, c) -> np.ndarray:
    """GrabCut seeds: background, probably background within ``band_px`` of ``outline``,
    probably foreground on ``fg``, foreground on ``fg`` eroded by ``erode_px``."""
    labels = np.full(fg.shape, cv2.GC_BGD, np.uint8)
    labels[cv2.dilate(outline.astype(np.uint8), _disk(c.band_px)).astype(bool)] = cv2.GC_PR_BGD
    labels[fg] = cv2.GC_PR_FGD
    labels[cv2.erode(fg.astype(np.uint8), _disk(c.erode_px)).astype(bool)] = cv2.GC_FGD
    return labels


def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


class ClassicalSegmenter:
    """Box / click -> mask on one frame, and tracking of several objects through a video."""

    name = "classical"

    def __init__(self, config: ClassicalConfig | None = None):
        self.config = config or ClassicalConfig()

    # -- detect: the default has no detector, the operator's prompt is the box
    def detect(self, rgb: np.ndarray, prompt: Prompt, depth_m: np.ndarray | None = None,
               K: np.ndarray | None = None) -> tuple[float, float, float, float]:
        H, W = rgb.shape[:2]
        box = prompt.box_in_image((H, W))
        if box is not None:
            return box
        if prompt.point is not None:
            return self._box_from_click(prompt.point, depth_m, K, (H, W))
        raise InputError("the classical object backend needs a box or a click prompt, not a text "
                         f"({prompt.text!r}); text prompts need the GroundingDINO backend")

    def _box_from_click(self, point, depth_m, K, shape, half: int = 100):
        H, W = shape
        u, v = int(point[0]), int(point[1])
        box = (max(u - 40, 0), max(v - 40, 0), min(u + 40, W), min(v + 40, H))
        if depth_m is None or K is None or depth_m[v, u] <= 0:
            return tuple(float(b) for b in box)
        win = (max(u - half, 0), max(v - half, 0), min(u + half, W), min(v + half, H))
        plane = fit_support_plane(depth_m, K, win, self.config)
        above, _ = _above(depth_m, K, plane, win, self.config)
        if above is None or not above[v - win[1], u - win[0]]:
            return tuple(float(b) for b in box)
        _, lab = cv2.connectedComponents(above.astype(np.uint8), connectivity=4)
        comp = lab == lab[v - win[1], u - win[0]]
        b = mask_box(comp)
        return (b[0] + win[0], b[1] + win[1], b[2] + win[0], b[3] + win[1])

    # -- one frame
    def segment(self, rgb: np.ndarray, box, depth_m: np.ndarray | None = None, K: np.ndarray | None = None,
                exclude: np.ndarray | None = None) -> tuple[np.ndarray, SupportPlane | None]:
        """Mask (H, W) bool of the object in ``box`` and the support plane it stands on."""
        c = self.config
        H, W = rgb.shape[:2]
        box = (max(box[0] - c.box_margin_px, 0), max(box[1] - c.box_margin_px, 0),
               min(box[2] + c.box_margin_px, W), min(box[3] + c.box_margin_px, H))
        plane = fit_support_plane(depth_m, K, box, c, exclude) if depth_m is not None and K is not None else None
        roi = _roi(box, (H, W), c.roi_margin_px)
        x0, y0, x1, y1 = roi
        labels = np.full((y1 - y0, x1 - x0), cv2.GC_BGD, np.uint8)
        bx0, by0, bx1, by1 = (int(round(box[0])) - x0, int(round(box[1])) - y0,
                              int(round(box[2])) - x0, int(round(box[3])) - y0)
        inbox = np.zeros_like(labels, bool)
        inbox[by0:by1, bx0:bx1] = True
        labels[inbox] = cv2.GC_PR_FGD
        above, support = _above(depth_m, K, plane, roi, c) if plane is not None else (None, None)
        if above is not None:
            labels[inbox & support] = cv2.GC_BGD
            blob = _largest(above & inbox)
            core = cv2.erode(blob.astype(np.uint8), _disk(c.erode_px)).astype(bool)
            labels[core] = cv2.GC_FGD
        if exclude is not None:
            labels[exclude[y0:y1, x0:x1]] = cv2.GC_BGD
        bgr = cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2BGR)
        m = _grabcut(bgr, labels, c.grabcut_iters_first)
        if m is None:
            m = np.isin(labels, (cv2.GC_FGD, cv2.GC_PR_FGD))
        if above is not None:
            m &= above | ~(depth_m[y0:y1, x0:x1] > 0)
            m = _keep_overlapping(m, _largest(above & inbox) if (above & inbox).any() else inbox)
        m &= inbox
        out = np.zeros((H, W), bool)
        out[y0:y1, x0:x1] = m
        return out, plane

    # -- a video
    def track(self, frames: Iterable[tuple[np.ndarray, np.ndarray | None]], prompts: Sequence[tuple[str, Prompt]],
              K: np.ndarray | None, occluders: Callable[[int], np.ndarray | None] | None = None,
              progress: Callable[[int], None] | None = None) -> list[ObjectTrack]:
        """Masks of every prompted object in every frame.

        ``frames`` yields (rgb, depth_m or None); ``prompts`` (name, Prompt) in segmentation
        order; ``occluders(i)`` an (H, W) bool mask of what covers objects at frame i (the hand),
        or None. Never raises for one bad frame: its problem goes into the track's messages.
        """
        c = self.config
        presets = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                   "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}
        if c.flow and c.flow_preset not in presets:
            raise InputError(f"flow_preset must be one of {sorted(presets)}, got {c.flow_preset!r}")
        dis = cv2.DISOpticalFlow_create(presets[c.flow_preset]) if c.flow else None
        names = [n for n, _ in prompts]
        tracks = {n: ObjectTrack(n, [], np.zeros(0), [], backend=self.name) for n in names}
        scores: dict[str, list[float]] = {n: [] for n in names}
        last: dict[str, np.ndarray | None] = {n: None for n in names}
        planes: dict[str, SupportPlane | None] = {}
        radius: dict[str, float | None] = {}
        models: dict[str, RigidModel | None] = {n: None for n in names}
        prev_gray = None
        pm_prev: PointMap | None = None
        for i, (rgb, depth_m) in enumerate(frames):
            H, W = rgb.shape[:2]
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            pm = PointMap(depth_m, K) if (c.rigid and depth_m is not None and K is not None) else None
            occ = occluders(i) if occluders is not None else None
            if occ is not None and c.occluder_dilate_px:
                occ = cv2.dilate(occ.astype(np.uint8), _disk(c.occluder_dilate_px)).astype(bool)
            flow = flow_fwd = None
            if dis is not None and prev_gray is not None and any(m is not None for m in last.values()):
                flow = dis.calc(gray, prev_gray, None)  # frame i -> i-1
                if pm is not None and any(models.get(n) is not None for n in names):
                    flow_fwd = dis.calc(prev_gray, gray, None)  # frame i-1 -> i, for the rigid models
            taken = np.zeros((H, W), bool)
            for name, prompt in prompts:
                msg = ""
                mask = None
                try:
                    if last[name] is None:
                        if i == 0 or name not in planes:
                            box = self.detect(rgb, prompt, depth_m, K)
                            tracks[name].box = box
                            excl = taken if occ is None else (taken | occ)
                            mask, planes[name] = self.segment(rgb, box, depth_m, K, excl)
                            if mask.sum() < c.min_area_px:
                                msg = f"no object found at the prompt {prompt.to_json()}"
                                mask = None
                            else:
                                radius[name] = _radius(mask, depth_m, K)
                                models[name] = build_model(mask, pm, rgb) if pm is not None else None
                        else:
                            msg = "lost: no mask since an earlier frame"
                    elif models[name] is not None and pm is not None:
                        mask, msg = self._step_rigid(rgb, pm, pm_prev, K, last[name], flow_fwd, planes.get(name),
                                                     taken if occ is None else taken | occ, radius.get(name),
                                                     models[name])
                    else:
                        mask, msg = self._step(rgb, depth_m, K, last[name], flow, planes.get(name),
                                               taken if occ is None else taken | occ, radius.get(name))
                except InputError as exc:
                    msg = str(exc)
                    mask = None
                if mask is not None:
                    taken |= mask
                last[name] = mask if mask is not None else last[name]
                tracks[name].masks.append(mask)
                tracks[name].messages.append(msg)
                scores[name].append(0.0 if mask is None else (0.5 if msg else 1.0))
            prev_gray = gray
            pm_prev = pm
            if progress is not None:
                progress(i)
        for n in names:
            tracks[n].scores = np.asarray(scores[n])
        return [tracks[n] for n in names]

    def _step(self, rgb, depth_m, K, prev: np.ndarray, flow, plane, exclude,
              radius: float | None = None) -> tuple[np.ndarray, str]:
        c = self.config
        H, W = rgb.shape[:2]
        if flow is not None:
            yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
            prior = cv2.remap(prev.astype(np.float32), xx + flow[..., 0], yy + flow[..., 1],
                              cv2.INTER_LINEAR, borderValue=0) > 0.5
            if prior.sum() < 0.3 * prev.sum():
                prior = prev
        else:
            prior = prev
        box = mask_box(prior)
        if box is None:
            return prev, "kept the last mask (carried mask empty)"
        roi = _roi(box, (H, W), c.roi_margin_px)
        x0, y0, x1, y1 = roi
        p = prior[y0:y1, x0:x1]
        labels = _grabcut_labels(p, p, c)
        band = labels != cv2.GC_BGD  # within band_px of the carried mask
        above, support = (_above(depth_m, K, plane, roi, c) if (plane is not None and depth_m is not None)
                          else (None, None))
        if support is not None:
            labels[support] = cv2.GC_BGD
        ex = exclude[y0:y1, x0:x1] if exclude is not None else None
        if ex is not None:
            labels[ex] = cv2.GC_BGD
        far = None
        if radius is not None and depth_m is not None and K is not None:
            far = _outside_sphere(depth_m, K, roi, p, c.radius_margin * radius + c.radius_pad_m)
            if far is not None:
                labels[far] = cv2.GC_BGD
                if above is not None:  # re-grow lost parts: above the support, near the object
                    regrow = band & above & ~far & ~p
                    if ex is not None:
                        regrow &= ~ex
                    labels[regrow] = cv2.GC_PR_FGD
                    regrow_all = above & ~far & cv2.dilate(p.astype(np.uint8), _disk(c.erode_px)).astype(bool)
                    if ex is not None:
                        regrow_all &= ~ex
        bgr = cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2BGR)
        m = _grabcut(bgr, labels, c.grabcut_iters_track)
        msg = ""
        if m is None:
            m = np.isin(labels, (cv2.GC_FGD, cv2.GC_PR_FGD))
            msg = "segmentation failed: carried mask used"
        if above is not None:
            m &= above | ~(depth_m[y0:y1, x0:x1] > 0)
        if ex is not None:
            m &= ~ex
        if far is not None:
            m &= ~far
            if c.geometric_union and above is not None:
                m |= regrow_all
        m = _keep_overlapping(m, p)
        area, last_area = int(m.sum()), max(int(prev.sum()), 1)
        if area < c.min_area_px or not (1 / c.area_jump <= area / last_area <= c.area_jump):
            out = prior.copy()
            if exclude is not None:
                out &= ~exclude
            return out, f"mask area jumped ({last_area} -> {area} px): carried mask used"
        out = np.zeros((H, W), bool)
        out[y0:y1, x0:x1] = m
        return out, msg


    def _step_rigid(self, rgb, pm: PointMap, pm_prev: PointMap | None, K, prev: np.ndarray, flow, plane,
                    exclude, radius: float | None, model: RigidModel) -> tuple[np.ndarray, str]:
        """One frame with the rigid model: flow prior -> ICP -> rendered prior -> GrabCut refinement."""
        c = self.config
        H, W = rgb.shape[:2]
        msg = ""
        ex_pose = exclude
        if c.rigid_occluder_colour and model.front is not None and model.front.any():
            # the hand that covered it is likely still there, touching it: its colour gives no correspondences
            hand = _occluder_coloured(rgb, model, prev | model.front, c)
            if hand is not None:
                ex_pose = hand if exclude is None else (exclude | hand)
        # the object stayed, kept its velocity, or moved as the flow says: ICP from each, the best wins
        starts = [model.T]
        if model.T_prev is not None:
            starts.append(model.T @ np.linalg.inv(model.T_prev) @ model.T)
        if flow is not None and pm_prev is not None:
            D, _ = flow_motion(flow, prev, pm_prev, pm, ex_pose)
            if D is not None:
                starts.append(D @ model.T)
            if model.front is not None and model.front.sum() >= 0.3 * max(int(prev.sum()), 1):
                # mostly hidden: a carried object moves with what holds it (the hand in front of it)
                D, _ = flow_motion(flow, model.front, pm_prev, pm, None)
                if D is not None:
                    starts.append(D @ model.T)
        lab_frame = to_lab(rgb) if (c.rigid_support_colour > 0 or c.rigid_icp_colour > 0) else None

        def judged(T, frac, rms, T0):
            if not np.isfinite(rms):
                return T, frac, rms, T0, -np.inf, 0, 0
            sup = pose_support(model, T, pm, ex_pose, lab=lab_frame, colour_max=c.rigid_support_colour)
            return T, frac, rms, T0, sup.score(c.rigid_through_weight), sup.visible, sup.through

        # mostly hidden (what covered it last frame was at least half its mask): the rotation is held
        # (each start moves the model's centre as it says) and what is in front pulls less
        hidden = model.front is not None and model.front.sum() >= c.rigid_hidden_hold * max(int(prev.sum()), 1)
        lab_icp = lab_frame if c.rigid_icp_colour > 0 and (hidden or not c.rigid_icp_colour_hidden_only) else None
        runs = [(T0, True) for T0 in starts]
        if hidden:  # ... and, as it may be turning (a towel wiped round), ICP free from the flow's start
            runs = [(_with_rotation(T0, model.T, model.X_mid), False) for T0 in starts] + runs[-1:]
        best = None
        for T0, free in runs:
            cand = judged(*icp(model, T0, pm, ex_pose, rotate=free,
                               front_huber_m=c.rigid_hidden_front_huber_m if hidden else None,
                               lab=lab_icp, colour_max=c.rigid_icp_colour), T0)
            margin = 0.02 * max(cand[5], 1)  # of the visible model: within it, the smaller rms
            tie = cand[4] >= best[4] - margin and cand[2] < best[2] if best is not None else True
            if hidden and free and best is not None:
                tie = False  # a turn of a mostly hidden object is taken only where the depth clearly says so
            if best is None or cand[4] > best[4] + margin or tie:
                best = cand
        lost = best[1] < c.rigid_search_below * model.frac_ref or not np.isfinite(best[2])
        if c.rigid_search_px > 0 and lost:
            T_s = search_shift(model, best[0], pm, rgb, c.rigid_search_px)  # look around by colour
            if T_s is not None:
                cand = judged(*icp(model, T_s, pm, ex_pose), T_s)
                seen = cand[1] > max(best[1] + 0.05, c.rigid_search_below * model.frac_ref) or _well_seen(cand, c)
                if (seen and cand[4] > best[4] and cand[6] <= 0.05 * cand[5]
                        and _moved_by(best[0], cand[0], model) <= c.rigid_search_max_m):
                    best = cand  # found again (not sunk into another surface, nor flown off)
        if c.rigid_relocate and best[5] > 0 and (best[6] > c.rigid_lost_through * best[5] or lost):
            # the camera sees through much of the model: lost (it was carried off under a hand);
            # looked for by colour over the whole image, kept where the depth agrees better
            T_s = search_shift(model, best[0], pm, rgb, max(H, W))
            if T_s is not None:
                cand = judged(*icp(model, T_s, pm, ex_pose), T_s)
                if (cand[4] > best[4] + 0.05 * max(cand[5], 1) and cand[6] <= 0.05 * cand[5]
                        and (cand[1] >= c.rigid_search_below * model.frac_ref or _well_seen(cand, c))):
                    # seen as it usually is, or much of it seen in its own colour (coming out from a hand)
                    best = cand
        T, frac, rms, T0 = best[:4]
        if np.isfinite(rms) and not hidden:  # (how much of it is usually seen: not learnt while hidden)
            model.frac_ref = frac if model.frac_ref >= 1.0 else 0.9 * model.frac_ref + 0.1 * frac
        held = hidden and best[5] > 0 and best[6] <= 0.05 * best[5]  # little seen, but nothing contradicts it
        if (frac < c.rigid_min_inliers and not held) or not np.isfinite(rms):
            T = starts[-1]
            msg = f"rigid model: ICP matched {frac:.0%} of the visible model (its start pose kept)"
        model.T_prev, model.T, model.inlier_frac, model.rms = model.T, T, frac, rms
        box = model_box(model, K, (H, W))
        if box is None:
            return prev, "kept the last mask (the model is out of view)"
        roi = _roi(box, (H, W), c.roi_margin_px)
        x0, y0, x1, y1 = roi
        zm, foot, col = render(model, K, roi, (H, W))
        z = pm.z[y0:y1, x0:x1]
        valid = pm.valid[y0:y1, x0:x1]
        tol = c.rigid_depth_tol_m
        occluded = foot & valid & (z < zm - tol)
        model.front = np.zeros((H, W), bool)
        model.front[y0:y1, x0:x1] = occluded
        behind = foot & valid & (z > zm + tol)
        vis = foot & ~occluded & ~behind
        ex = exclude[y0:y1, x0:x1] if exclude is not None else None
        unlike = None
        if col is not None:  # something else in front, at the object's depth (a finger touching it)
            lab = to_lab(np.ascontiguousarray(rgb[y0:y1, x0:x1]))
            front = occluded if ex is None else (occluded | ex)
            occ_lab = lab[front]
            if model.lab is not None and len(occ_lab):  # never the model's own colours (a pose behind the object)
                occ_lab = occ_lab[nearest_colour(occ_lab, _model_colours(model)) > c.rigid_colour_min]
            remember_occluder(model, occ_lab)
            unlike = np.zeros_like(vis)
            if model.occluder_lab is not None and len(model.occluder_lab) >= 30 and vis.any():
                dcol = colour_distance(lab, col, foot, vis, c.rigid_colour_win_px)
                amb = vis & (dcol > c.rigid_colour_min)
                if amb.any():  # looks more like what was in front than like the model there
                    docc = nearest_colour(lab[amb], model.occluder_lab)
                    unlike[amb] = docc < c.rigid_colour_ratio * dcol[amb]
            if unlike.any():  # only what joins something seen in front: a finger, not a stripe of texture
                seeds = cv2.dilate(front.astype(np.uint8), _disk(2)).astype(bool)
                n, lab_cc = cv2.connectedComponents(unlike.astype(np.uint8), connectivity=8)
                hit = np.zeros(n, bool)
                hit[np.unique(lab_cc[seeds & unlike])] = True
                hit[0] = False
                unlike = hit[lab_cc]
            vis &= ~unlike
        if ex is not None:
            vis &= ~ex
        cached = model.last_mask
        unseen = np.count_nonzero(occluded) + (np.count_nonzero(unlike) if unlike is not None else 0)
        if ex is not None:
            unseen += np.count_nonzero(ex & foot)
        if (cached is not None and unseen <= 0.01 * max(int(foot.sum()), 1)
                and _same_pose(cached[0], T, model.X_mid)):
            vis_full = np.zeros((H, W), bool)
            vis_full[y0:y1, x0:x1] = vis
            if np.count_nonzero(cached[1] ^ vis_full) <= 0.03 * max(int(vis.sum()), 1):
                # a still object, in full view, seen as before: the mask it had (GrabCut is the costly part)
                return (cached[2] if exclude is None else cached[2] & ~exclude), msg
        above, support = _above(pm.z, K, plane, roi, c) if plane is not None else (None, None)
        far = None
        if radius is not None:
            p_roi = prev[y0:y1, x0:x1] if vis.sum() < 20 else vis
            far = _outside_sphere(pm.z, K, roi, p_roi, c.radius_margin * radius + c.radius_pad_m)
        m = vis.copy()
        if c.rigid_grabcut:  # edges, faces the model has not seen, and what colour says is not it
            labels = _grabcut_labels(foot, vis, c)
            core = labels == cv2.GC_FGD
            labels[occluded] = cv2.GC_BGD
            if unlike is not None:
                labels[unlike] = cv2.GC_PR_BGD
            if support is not None:
                labels[support & ~core] = cv2.GC_BGD
            if far is not None:
                labels[far] = cv2.GC_BGD
            if ex is not None:
                labels[ex] = cv2.GC_BGD
            bgr = cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2BGR)
            g = _grabcut(bgr, labels, c.grabcut_iters_track)
            if g is not None and (g & vis).sum() >= c.rigid_keep_frac * vis.sum():
                m = g  # (GrabCut that drops much of what the model sees, where little is seen, is refused)
        if above is not None:
            m &= above | ~valid | vis
        m &= ~occluded
        if ex is not None:
            m &= ~ex
        if far is not None:
            m &= ~far
        if vis.any():
            m = _keep_overlapping(m, vis)
        area = int(m.sum())
        if area < c.min_area_px and vis.sum() >= c.min_area_px:
            m = vis
        elif area < c.min_area_px:
            return prev if exclude is None else prev & ~exclude, "rigid model: nothing visible, last mask kept"
        out = np.zeros((H, W), bool)
        out[y0:y1, x0:x1] = m
        vis_full = np.zeros((H, W), bool)
        vis_full[y0:y1, x0:x1] = vis
        model.last_mask = (T.copy(), vis_full, out.copy())
        return out, msg


def _well_seen(cand, c: ClassicalConfig) -> bool:
    """A judged pose (see ``_step_rigid``) whose score (points seen at its depth in its colour,
    less the seen-through ones) is at least ``rigid_found_score`` of its visible model points."""
    return c.rigid_support_colour > 0 and cand[4] >= c.rigid_found_score * max(cand[5], 1)


def _model_colours(model: RigidModel, max_samples: int = 300) -> np.ndarray:
    """Up to ``max_samples`` of the model's Lab colours (drawn once: they do not change)."""
    if model.lab_sample is None:
        ml = model.lab
        if len(ml) > max_samples:
            ml = ml[np.random.default_rng(0).choice(len(ml), max_samples, replace=False)]
        model.lab_sample = ml
    return model.lab_sample


def _occluder_coloured(rgb: np.ndarray, model: RigidModel, near: np.ndarray, c: ClassicalConfig,
                       grow_px: int = 15) -> np.ndarray | None:
    """(H, W) bool: pixels within ``grow_px`` of ``near`` whose colour is ``rigid_colour_ratio`` x
    nearer the colours seen in front of the model than any model colour (and not close to one);
    None without enough samples of either."""
    if model.occluder_lab is None or len(model.occluder_lab) < 30 or model.lab is None:
        return None
    box = mask_box(near)
    if box is None:
        return None
    H, W = rgb.shape[:2]
    x0, y0, x1, y1 = _roi(box, (H, W), grow_px)
    at = cv2.dilate(near[y0:y1, x0:x1].astype(np.uint8), _disk(grow_px)).astype(bool)
    ys, xs = np.nonzero(at)
    lab = to_lab(np.ascontiguousarray(rgb[y0:y1, x0:x1]))[ys, xs]
    d_mod = nearest_colour(lab, _model_colours(model))
    d_occ = nearest_colour(lab, model.occluder_lab)
    out = np.zeros((H, W), bool)
    out[ys + y0, xs + x0] = (d_occ < c.rigid_colour_ratio * d_mod) & (d_mod > c.rigid_colour_min)
    return out


def _with_rotation(T: np.ndarray, T_rot: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The pose with ``T_rot``'s rotation that puts the model point X where ``T`` puts it."""
    out = T_rot.copy()
    out[:3, 3] = T[:3, :3] @ X + T[:3, 3] - T_rot[:3, :3] @ X
    return out


def _moved_by(T_a: np.ndarray, T_b: np.ndarray, model: RigidModel) -> float:
    """[m] how far the model's median point is from pose a to pose b."""
    X = model.X_mid
    return float(np.linalg.norm((T_b[:3, :3] - T_a[:3, :3]) @ X + T_b[:3, 3] - T_a[:3, 3]))


def _same_pose(T_a: np.ndarray, T_b: np.ndarray, X: np.ndarray, trans_m: float = 0.002,
               rot_rad: float = 0.01) -> bool:
    """Do poses a and b put the model point X [m] within ``trans_m`` and turn it less than ``rot_rad``?"""
    D = T_b @ np.linalg.inv(T_a)
    Xa = T_a[:3, :3] @ X + T_a[:3, 3]
    return (float(np.linalg.norm(D[:3, :3] @ Xa + D[:3, 3] - Xa)) < trans_m
            and float(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1.0, 1.0))) < rot_rad)


def _largest(mask: np.ndarray) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask.astype(bool)
    return lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def _radius(mask: np.ndarray, depth_m: np.ndarray | None, K: np.ndarray | None) -> float | None:
    """The object's 3D radius [m]: 95th percentile distance of its points from their median."""
    if depth_m is None or K is None:
        return None
    ys, xs = np.nonzero(mask & (depth_m > 0))
    if len(xs) < 20:
        return None
    P = _points(depth_m, K, ys, xs)
    return float(np.percentile(np.linalg.norm(P - np.median(P, axis=0), axis=1), 95))


def _outside_sphere(depth_m, K, roi, prior_roi: np.ndarray, R: float) -> np.ndarray | None:
    """ROI pixels whose 3D point is farther than R from the carried mask's 3D centre (median)."""
    x0, y0, x1, y1 = roi
    d = depth_m[y0:y1, x0:x1]
    valid = d > 0
    sel = prior_roi & valid
    if sel.sum() < 20:
        return None
    yy, xx = np.mgrid[y0:y1, x0:x1]
    z = d.astype(np.float64)
    P = np.stack([(xx - K[0, 2]) / K[0, 0] * z, (yy - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    centre = np.median(P[sel], axis=0)
    return valid & (np.linalg.norm(P - centre, axis=-1) > R)
