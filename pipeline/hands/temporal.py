"""Temporal handling of per-frame hands: one hand track out of per-frame detections.

- **Selection**: each frame keeps one hand, the demonstrator's (``side``); when labels and
  positions disagree (MediaPipe's left/right on a small hand is unreliable) the hand nearest to
  the track's last position wins, and a frame whose label differs from the track's side is
  flagged ``side_label_disagrees`` (its side is reported as the track's).
- **Outliers**: a frame whose translation is farther than ``max_jump_m`` from every one of its
  valid neighbours (``window`` each side) is made invalid and flagged ``outlier_jump``.
- **Jitter**: keypoints are smoothed by a local quadratic fit over time, Gaussian-weighted
  (``sigma_frames``; it keeps the motion, where an average lags), *within*
  runs of valid frames only (and never across aligned / not aligned); frames without a hand stay NaN and invalid: nothing is invented.
- Per-frame confidence is kept (the detector's score; 0 where there is no hand).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .types import HandObservation


@dataclasses.dataclass(frozen=True)
class TemporalConfig:
    sigma_frames: float = 1.5  # [frames] Gaussian weights of the local quadratic smoother; 0 = none
    max_jump_m: float = 0.15  # [m]
    window: int = 2  # neighbours each side for the outlier test
    max_gap_link_m: float = 0.25  # [m] a hand farther than this from the last is a new start


@dataclasses.dataclass
class HandTrackResult:
    keypoints_3d: np.ndarray  # (F, 21, 3) NaN where invalid
    keypoints_2d: np.ndarray  # (F, 21, 2)
    side: np.ndarray  # (F,) str
    confidence: np.ndarray  # (F,)
    valid: np.ndarray  # (F,) bool
    aligned: np.ndarray  # (F,) bool
    translation_before: np.ndarray  # (F, 3)
    translation_after: np.ndarray  # (F, 3)
    vertices: np.ndarray | None  # (F, V, 3) or None
    faces: np.ndarray | None
    flags: list[list[str]]


def _centre(o: HandObservation) -> np.ndarray:
    return o.keypoints_3d.mean(axis=0) if o.keypoints_3d is not None else np.r_[o.keypoints_2d.mean(axis=0), 0.0]


def select_track(per_frame: list[list[HandObservation]], side: str = "", config: TemporalConfig | None = None
                 ) -> tuple[list[HandObservation | None], list[list[str]]]:
    """One observation (or None) per frame, and the flags of each frame."""
    config = config or TemporalConfig()
    chosen: list[HandObservation | None] = []
    flags: list[list[str]] = []
    last = None
    # the track's side: the demo's, else the most common label
    if not side:
        labels = [o.side for obs in per_frame for o in obs if o.side]
        side = max(set(labels), key=labels.count) if labels else ""
    for obs in per_frame:
        f: list[str] = []
        if not obs:
            chosen.append(None)
            flags.append(f)
            continue
        if len(obs) == 1:
            pick = obs[0]
        elif last is not None:
            d = [np.linalg.norm(_centre(o) - _centre(last)) for o in obs]
            pick = obs[int(np.argmin(d))]
            same = [o for o in obs if o.side == side]
            if same and pick.side != side and min(np.linalg.norm(_centre(o) - _centre(last)) for o in same) < config.max_gap_link_m:
                pick = min(same, key=lambda o: np.linalg.norm(_centre(o) - _centre(last)))
        else:
            same = [o for o in obs if o.side == side]
            pick = max(same or obs, key=lambda o: o.score)
        if side and pick.side and pick.side != side:
            f.append("side_label_disagrees")
        if len(obs) > 1:
            f.append(f"{len(obs)}_hands_seen")
        chosen.append(pick)
        flags.append(f)
        last = pick
    return chosen, flags


def build_track(per_frame: list[list[HandObservation]], side: str = "",
                config: TemporalConfig | None = None) -> HandTrackResult:
    config = config or TemporalConfig()
    chosen, flags = select_track(per_frame, side, config)
    F = len(chosen)
    if not side:
        labels = [o.side for o in chosen if o is not None and o.side]
        side = max(set(labels), key=labels.count) if labels else ""
    kp3 = np.full((F, 21, 3), np.nan)
    kp2 = np.full((F, 21, 2), np.nan)
    conf = np.zeros(F)
    valid = np.zeros(F, bool)
    aligned = np.zeros(F, bool)
    tb = np.full((F, 3), np.nan)
    ta = np.full((F, 3), np.nan)
    nv = next((len(o.vertices) for o in chosen if o is not None and o.vertices is not None), 0)
    verts = np.full((F, nv, 3), np.nan) if nv else None
    faces = next((o.faces for o in chosen if o is not None and o.faces is not None), None)
    for i, o in enumerate(chosen):
        if o is None:
            continue
        kp2[i] = o.keypoints_2d
        conf[i] = o.score
        if o.keypoints_3d is not None:
            kp3[i] = o.keypoints_3d
            valid[i] = True
        aligned[i] = o.aligned
        if o.translation_before is not None:
            tb[i] = o.translation_before
        if o.translation_after is not None:
            ta[i] = o.translation_after
        if verts is not None and o.vertices is not None and len(o.vertices) == nv:
            verts[i] = o.vertices
        if not o.aligned and o.keypoints_3d is not None:
            flags[i].append("not_depth_aligned")
    # outliers
    with np.errstate(invalid="ignore"):
        c = np.nanmean(np.where(valid[:, None, None], kp3, 0.0), axis=1)
    for i in np.nonzero(valid)[0]:
        lo, hi = max(0, i - config.window), min(F, i + config.window + 1)
        nb = [j for j in range(lo, hi) if j != i and valid[j]]
        if len(nb) >= 2:
            if min(np.linalg.norm(c[i] - c[j]) for j in nb) > config.max_jump_m:
                flags[i].append("outlier_jump")
                valid[i] = False
    # smoothing within valid runs (the result for invalid frames stays NaN)
    raw = kp3.copy()
    kp3[~valid] = np.nan
    if config.sigma_frames > 0:
        kp3 = _smooth_runs(kp3, valid, config.sigma_frames, aligned)
        if verts is not None:
            verts = verts + (kp3 - np.where(valid[:, None, None], raw, np.nan)).mean(axis=1, keepdims=True)
            verts[~valid] = np.nan
        ta = np.where(valid[:, None], ta + (np.where(valid[:, None, None], kp3, 0.0)
                                            - np.where(valid[:, None, None], raw, 0.0)).mean(axis=1), ta)
    sides = np.array([side if o is not None else "" for o in chosen], dtype="U5")
    return HandTrackResult(kp3, kp2, sides, conf, valid, aligned, tb, ta, verts, faces, flags)


def _smooth_runs(x: np.ndarray, valid: np.ndarray, sigma: float, group: np.ndarray | None = None) -> np.ndarray:
    """Gaussian over time within runs of valid frames of the same ``group`` (depth-aligned or
    not: a hand placed by its size prior must not be averaged with depth-aligned ones)."""
    out = x.copy()
    F = len(valid)
    r = max(1, int(np.ceil(3 * sigma)))
    w = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    i = 0
    while i < F:
        if not valid[i]:
            i += 1
            continue
        j = i
        while j < F and valid[j] and (group is None or group[j] == group[i]):
            j += 1
        seg = x[i:j]
        for k in range(i, j):
            lo, hi = max(i, k - r), min(j, k + r + 1)
            if hi - lo < 4:  # too short for a local fit: left as measured
                continue
            tt = np.arange(lo, hi) - k
            ww = w[lo - k + r:hi - k + r]
            # local quadratic fit weighted by the Gaussian (Savitzky-Golay-like): removes
            # jitter but keeps the motion (a plain average would lag behind a moving hand)
            A = np.stack([np.ones_like(tt), tt, tt ** 2], axis=1).astype(np.float64) * np.sqrt(ww)[:, None]
            Y = seg[lo - i:hi - i].reshape(hi - lo, -1) * np.sqrt(ww)[:, None]
            coef = np.linalg.lstsq(A, Y, rcond=None)[0]
            out[k] = coef[0].reshape(x.shape[1:])
        i = j
    return out
