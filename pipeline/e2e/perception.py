"""One look at the live scene: segment the live frames, align every object, the planner's cloud.

As the console does it: the operator draws a box around each object on the first live frame
(here: the box around the object's true visible mask, as an operator would draw it), the
embedded segmenter (classical: GrabCut seeded by depth + optical flow) makes the masks, the
embedded alignment (features + depth + RANSAC + ICP, M demo x N live frames) gives each
object's ΔT with its score and flag, and live frame 0 minus the manipulated object is the
planner's obstacle cloud.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from ..align import AlignConfig, AlignmentError, FeatureEstimator, RelativePose
from ..align.features import backproject
from ..align.io import load_object_frames, select_demo_frames, select_live_frames
from ..demo_store import open_demo
from ..geometry import invert
from ..objects.types import Prompt, mask_box
from ..scene_cloud import scene_points_b
from ..understand import UnderstandConfig, understand


@dataclasses.dataclass
class Look:
    folder: Path
    T_bc: np.ndarray  # (4, 4) live reference camera in the base frame at the time of the look
    poses: dict[str, RelativePose]
    errors: dict[str, str]  # object -> why its alignment failed
    points_b: np.ndarray  # (P, 3) obstacles in base_link
    seconds: dict[str, float]
    target_b: np.ndarray | None = None  # (Q, 3) the secondary object's points among them
    centres_b: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # (3,) per object: the
    #   median of its segmented depth points in base_link (where the next look points the head)

    @property
    def flagged(self) -> list[str]:
        return [n for n, p in self.poses.items() if p.flagged]


class DemoFrames:
    """The demo side of the alignment, loaded once per demo: M frames and masks per object."""

    def __init__(self, demo_root: Path, names: list[str], M: int):
        self.demo = open_demo(demo_root, check="structure")
        idx = select_demo_frames(self.demo, M)
        self.frames = {n: load_object_frames(self.demo, n, idx, "demo") for n in names}


def segment(folder: Path, boxes: dict[str, np.ndarray]) -> float:
    """Masks of the live frames from one box prompt per object (classical backend); seconds."""
    t0 = time.perf_counter()
    prompts = {}
    for name, m in boxes.items():
        b = mask_box(m)
        if b is not None:
            prompts[name] = Prompt(box=b)
    understand(open_demo(folder, check="structure"), UnderstandConfig(hands="none", objects="classical"), prompts)
    return time.perf_counter() - t0


def look(demo: DemoFrames, folder: Path, names: list[str], true_masks0: dict[str, np.ndarray],
         config: AlignConfig, chain_from: Look | None = None) -> Look:
    """Segment, align each object (demo -> these live frames) and build the obstacle cloud.

    ``chain_from``: an earlier look of the same scene (the closed loop's first look). An object
    whose direct alignment fails or is flagged is then aligned to that look's frames instead,
    which are seen from nearly the same place (the base moved < 1 m), and the two are chained:
    ΔT_demo→now = ΔT_before→now · ΔT_demo→before; its score is the product of the two (the
    chance that both are right, as if independent), flagged below the same threshold. An object
    that still fails is placed through another object that is good in both looks
    (:func:`chain_by_landmark`)."""
    seconds = {"segment": segment(folder, true_masks0)}
    live = open_demo(folder, check="structure")
    lidx = select_live_frames(live, config.live_frames)
    est = FeatureEstimator(config)
    poses, errors = {}, {}
    t0 = time.perf_counter()
    T_bc = live.T_bc(0)
    for n in names:
        try:
            lv = load_object_frames(live, n, lidx, "live")
            d = demo.frames[n]
            poses[n] = est.estimate(d.frames, d.masks, lv.frames, lv.masks, d.K)
        except AlignmentError as exc:
            errors[n] = exc.message if hasattr(exc, "message") else str(exc)
        if chain_from is not None and (n in errors or poses[n].flagged):
            chained = _chain(chain_from, n, live, lidx, config)
            if chained is not None:
                poses[n] = chained
                errors.pop(n, None)
    if chain_from is not None:
        for n in names:
            if n in errors or poses[n].flagged:
                by_landmark = chain_by_landmark(chain_from, n, poses, config.score.flag_below)
                if by_landmark is not None:
                    poses[n] = by_landmark
                    errors.pop(n, None)
    seconds["align"] = time.perf_counter() - t0
    m = live.mask(names[0], 0)
    points = scene_points_b(live.depth_m(0), live.K, T_bc, m)
    target = (scene_points_b(live.depth_m(0), live.K, T_bc, ~live.mask(names[1], 0).astype(bool))
              if len(names) > 1 else None)
    centres = {n: c for n in names if (c := object_centre_b(live.depth_m(0), live.K, T_bc, live.mask(n, 0)))
               is not None}
    return Look(Path(folder), T_bc, poses, errors, points, seconds, target, centres)


def object_centre_b(depth_m: np.ndarray, K: np.ndarray, T_bc: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """The median of an object's masked depth points, in base_link (None without any)."""
    v, u = np.nonzero(np.asarray(mask, dtype=bool) & (np.asarray(depth_m) > 0))
    if len(u) == 0:
        return None
    p_c = backproject(np.asarray(K, dtype=np.float64), np.stack([u, v], 1).astype(np.float64),
                      np.asarray(depth_m, dtype=np.float64)[v, u])
    return np.median(p_c, axis=0) @ np.asarray(T_bc)[:3, :3].T + np.asarray(T_bc)[:3, 3]


CHAIN_RATIO = 0.9  # ours


def chain_by_landmark(before: Look, name: str, poses: dict[str, RelativePose],
                      flag_below: float) -> RelativePose | None:
    """ΔT of ``name`` through another object ``m`` that is good in this look and in ``before``;
    None without one.

    Nothing has moved between the two looks (the robot has only driven), so ``m``'s two poses
    give the camera's motion, ``T_c_now c_before = ΔT_m,now · ΔT_m,before⁻¹``, and
    ``ΔT_name,now = T_c_now c_before · ΔT_name,before``; the score is the product of the three
    scores (the chance that all are right, as if independent), the best landmark's kept. For a
    close-up after a long drive the feature views share too little and odometry drifts by
    centimetres (e2e box_from_shelf p102: the shelf from 4 distinct features, 15 cm of odometry
    error; the box aligned directly)."""
    p0 = before.poses.get(name)
    if p0 is None or p0.flagged:
        return None
    best = None
    for m, pm in poses.items():
        qm = before.poses.get(m)
        if m == name or pm.flagged or qm is None or qm.flagged or pm.stats.get("chained"):
            continue
        score = float(p0.score * pm.score * qm.score)
        if best is None or score > best.score:
            T_cam = pm.T_delta @ invert(qm.T_delta)
            best = RelativePose(T_cam @ p0.T_delta, score, bool(score < flag_below),
                                {"chained": f"landmark:{m}", "score_before": float(p0.score),
                                 "landmark_scores": [float(qm.score), float(pm.score)]},
                                p0.time_s, p0.estimator)
    return best


def _chain(before: Look, name: str, live, lidx, config: AlignConfig) -> RelativePose | None:
    """ΔT of ``name`` through the earlier look (see :func:`look`); None when that does not work."""
    p0 = before.poses.get(name)
    if p0 is None or p0.flagged:
        return None
    try:
        prev = open_demo(before.folder, check="structure")
        b = load_object_frames(prev, name, select_live_frames(prev, config.live_frames), "live")
        lv = load_object_frames(live, name, lidx, "live")
        # the two looks see the object from nearly the same side: Lowe's ratio relaxed to
        # CHAIN_RATIO keeps matches on a repetitive texture (a ring's stripes) that 0.8 rejects
        # (RANSAC, ICP and the score still judge them)
        chain_est = FeatureEstimator(dataclasses.replace(config, ratio=max(config.ratio, CHAIN_RATIO)))
        p01 = chain_est.estimate(b.frames, b.masks, lv.frames, lv.masks, b.K)
    except AlignmentError:
        return None
    score = float(p0.score * p01.score)
    return RelativePose(p01.T_delta @ p0.T_delta, score, bool(score < config.score.flag_below),
                        {**p01.stats, "chained": True, "score_before": float(p0.score),
                         "score_step": float(p01.score)}, p0.time_s + p01.time_s, p01.estimator)
