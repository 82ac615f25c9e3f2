"""Temporal handling of per-frame hands: one hand track out of per-frame detections.

- **Selection**: each frame keeps one hand, the demonstrator's (``side``); when labels and
  positions disagree (MediaPipe's left/right on a small hand is unreliable) the hand nearest to
  the track's last position wins, and a frame whose label differs from the track's side is
  flagged ``side_label_disagrees`` (its side is reported as the track's).
- **Outliers**: a frame whose translation is farther than ``max_jump_m`` from every one of its
  valid neighbours (``window`` each side) is made invalid and flagged ``outlier_jump``.
- **Jitter**: keypoints are smoothed by a local quadratic fit over time, Gaussian-weighted
  (``sigma_frames``; it keeps the motion, where an average lags), with the bandwidth chosen per
  frame so that fast strokes are not flattened (``adapt_gamma``, see :func:`_smooth_runs`), *within*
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
    adapt_gamma: float = 1.5  # [-] γ of the per-frame bandwidth choice (ICI); 0 = the fixed sigma_frames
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
        kp3 = _smooth_runs(kp3, valid, config.sigma_frames, aligned, config.adapt_gamma)
        if verts is not None:
            verts = verts + (kp3 - np.where(valid[:, None, None], raw, np.nan)).mean(axis=1, keepdims=True)
            verts[~valid] = np.nan
        ta = np.where(valid[:, None], ta + (np.where(valid[:, None, None], kp3, 0.0)
                                            - np.where(valid[:, None, None], raw, 0.0)).mean(axis=1), ta)
    sides = np.array([side if o is not None else "" for o in chosen], dtype="U5")
    return HandTrackResult(kp3, kp2, sides, conf, valid, aligned, tb, ta, verts, faces, flags)


def _runs(valid: np.ndarray, group: np.ndarray | None):
    """(start, stop) of each run of valid frames of the same ``group``."""
    F, i = len(valid), 0
    while i < F:
        if not valid[i]:
            i += 1
            continue
        j = i
        while j < F and valid[j] and (group is None or group[j] == group[i]):
            j += 1
        yield i, j
        i = j


def _local_quadratic(seg: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-weighted local quadratic fit about every frame of ``seg`` (n, ...): the estimates
    and the variance of each relative to one raw sample's (1 where left as measured)."""
    n = len(seg)
    est, var = seg.copy(), np.ones(n)
    r = max(1, int(np.ceil(3 * sigma)))
    w = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    for k in range(n):
        lo, hi = max(0, k - r), min(n, k + r + 1)
        if hi - lo < 4:  # too short for a local fit: left as measured
            continue
        tt = (np.arange(lo, hi) - k).astype(np.float64)
        ww = w[lo - k + r:hi - k + r]
        # local quadratic fit weighted by the Gaussian (Savitzky-Golay-like): removes
        # jitter but keeps the motion (a plain average would lag behind a moving hand)
        A = np.stack([np.ones_like(tt), tt, tt ** 2], axis=1)
        AtW = A.T * ww
        g = np.linalg.solve(AtW @ A, AtW)[0]  # the estimate at k is g · samples
        est[k] = np.tensordot(g, seg[lo:hi], axes=1)
        var[k] = float(g @ g)
    return est, var


def _smooth_runs(x: np.ndarray, valid: np.ndarray, sigma: float, group: np.ndarray | None = None,
                 gamma: float = 0.0) -> np.ndarray:
    """Local quadratic smoothing within runs of valid frames of the same ``group`` (depth-aligned
    or not: a hand placed by its size prior must not be averaged with depth-aligned ones).

    ``gamma`` > 0: the bandwidth of each frame is chosen by the intersection of confidence
    intervals (ICI, Katkovnik 1999) over the scales 0 (raw), σ/2, σ: the largest scale whose
    interval ĉ_h ± γ·sd_h of the hand's centroid still overlaps those of all smaller scales.
    sd_h = sqrt(v_h)·σ_n, with σ_n the centroid's noise from the median absolute second
    difference of the run (a white noise's second difference has variance 6σ_n²). A fixed
    bandwidth of 1.5 frames halves a fast back-and-forth stroke (a wipe of 5-7 frames a
    stroke); the adaptive one keeps the stroke and smooths where the hand moves slowly."""
    out = x.copy()
    for i, j in _runs(valid, group):
        seg = x[i:j]
        est, var = _local_quadratic(seg, sigma)
        if gamma <= 0 or j - i < 5:
            out[i:j] = est
            continue
        scales = [(seg, np.ones(j - i)), _local_quadratic(seg, 0.5 * sigma), (est, var)]
        c = seg.reshape(j - i, -1, 3).mean(axis=1)
        d2 = c[2:] - 2.0 * c[1:-1] + c[:-2]
        noise = 1.4826 * np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0) / np.sqrt(6.0)
        noise = np.maximum(noise, 1e-5)  # [m] per axis; a noiseless track keeps the finest scale
        for k in range(j - i):
            lo, hi, pick = np.full(3, -np.inf), np.full(3, np.inf), 0
            for h, (e, v) in enumerate(scales):
                ck = e[k].reshape(-1, 3).mean(axis=0)
                half = gamma * np.sqrt(v[k]) * noise
                lo, hi = np.maximum(lo, ck - half), np.minimum(hi, ck + half)
                if np.any(lo > hi):
                    break
                pick = h
            out[i + k] = scales[pick][0][k]
    return out
