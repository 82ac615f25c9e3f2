"""Refinement of a reference end-effector trajectory before optimization.

Hand pose estimation produces occasional implausible poses (a jump of centimetres or tens of
degrees for one or two frames) and many near-identical poses while the hand rests. Both are
removed here, by rules stated in :class:`~pipeline.planning.config.RefineConfig`:

* **Outliers.** Each pose i is predicted from its kept neighbours within ±window rows (i
  itself excluded) by three local models, polynomials in the frame time (the rows' frame
  numbers, consecutive by default) fitted by least squares to the positions and to the
  rotation vectors relative to the nearest neighbour: a quadratic through the neighbours on
  both sides, and a straight line (constant velocity) through those on each side alone. The
  deviation of pose i is that from the model that explains it best (the smallest of
  max(e_pos / 1 cm, e_rot / 0.1 rad)), compared with
  ``max(outlier_min, outlier_k · 1.4826 · median(deviations))``. Poses above it are removed
  and the test repeats (at most 12 passes, half of the worst each time) with them excluded
  from every neighbourhood. Fits, not a median, so that fast but smooth motion is not
  mistaken for a jump; and one-sided models because a pose next to a gap of missing frames
  (a sparse live reference: the hand pose failed there) or at a sudden stop is explained by
  one side only, while a hand-estimation spike is explained by neither. (With the
  quadratic alone, the first pose after an 11-frame gap of a 20 cm carry deviated 3 cm from
  the fit across the gap; on row numbers instead of frames, 13 of 32 rows did.)
* **Near-duplicates.** Walking forward, a pose within ``dup_m`` and ``dup_rad`` of the last kept
  pose is removed.
* The first pose (the approach to the grasp), the last, the grasp and the release are never
  removed.
* Optional smoothing (``smooth_window`` > 0): local polynomial (Savitzky–Golay) smoothing of
  positions and of rotation vectors about each pose, over the kept poses, when the reference
  is noisy: the robust scatter of the kept positions about their local models (1.4826 · the
  median deviation of the outlier rule) is at least ``smooth_min_noise_m``. A reference
  without measurable noise (the synthetic tasks' ideal trajectories: ~0.7 mm, against ~15 mm
  with the benchmark's noise) would only get the smoother's bias: 1.2-1.9 mm RMS and up to
  7 mm at the stops of the grasp and the release.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import check_rigid, so3_exp, so3_log
from .config import RefineConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefineResult:
    """Kept poses ``T_be`` (K, 4, 4), their REF row indices, and what was dropped and why."""

    T_be: np.ndarray
    kept_indices: np.ndarray
    dropped: tuple[tuple[int, str], ...]
    noise_m: float = 0.0  # [m] robust scatter of the kept positions about their local models
    smoothed: bool = False  # whether the smoother ran (RefineConfig.smooth_min_noise_m)

    @property
    def n_kept(self) -> int:
        return len(self.kept_indices)


def _so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of R (..., 3, 3), vectorised (``geometry.so3_log`` loops per
    matrix); angles near π, where the axis from R − Rᵀ is ill-conditioned, go to so3_log."""
    v = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                        R[..., 1, 0] - R[..., 0, 1]], axis=-1)  # sin θ · axis
    c = np.clip(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    s_ = np.linalg.norm(v, axis=-1)
    theta = np.arctan2(s_, c)
    f = np.where(s_ > 1e-9, theta / np.maximum(s_, 1e-300), 1.0 + theta**2 / 6.0)
    w = f[..., None] * v
    far = theta > 3.0
    if np.any(far):
        w[far] = so3_log(R[far])
    return w


def _wpoly_at0(xs: np.ndarray, Y: np.ndarray, m: np.ndarray, deg: int, variance: bool = False):
    """Batched weighted least-squares polynomials Y(x) evaluated at x = 0.

    ``xs`` (K, w) abscissae relative to the evaluation point, ``Y`` (K, w, d), ``m`` (K, w)
    0/1 weights; row k gets the degree min(deg, count_k − 1) (NaN for an empty row). With
    ``variance`` also (K,): the variance of each estimate relative to one sample's,
    e₀ᵀ (VᵀMV)⁻¹ e₀ (1 for a row that is its own single sample).
    """
    K, _, d = Y.shape
    cnt = m.sum(axis=1).astype(int)
    out = np.full((K, d), np.nan)
    var = np.full(K, np.nan)
    # the abscissae scaled per row (the value at 0 does not depend on the scale; conditioning)
    sc = np.maximum(np.max(np.abs(xs) * m, axis=1, keepdims=True), 1.0)
    xs = xs / sc
    eff = np.minimum(deg, cnt - 1)
    for dg in range(deg + 1):
        rows = np.flatnonzero(eff == dg)
        if len(rows) == 0:
            continue
        V = xs[rows][..., None] ** np.arange(dg + 1)  # (k, w, dg+1)
        Vw = V * m[rows][..., None]
        A = np.swapaxes(Vw, 1, 2) @ V
        coef = np.linalg.solve(A, np.swapaxes(Vw, 1, 2) @ Y[rows])
        out[rows] = coef[:, 0]
        if variance:
            var[rows] = np.linalg.inv(A)[:, 0, 0]  # e₀ᵀA⁻¹e₀: the x scaling leaves it
    return (out, var) if variance else out


def _windows(K: int, w: int, self_too: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row positions (K, W) of the ±w neighbours of every position 0..K-1 (itself included when
    ``self_too``), clipped into range, their validity (K, W) and their offsets (W,)."""
    off = np.array([j for j in range(-w, w + 1) if self_too or j != 0])
    J = np.arange(K)[:, None] + off[None, :]
    valid = (J >= 0) & (J < K)
    return np.clip(J, 0, K - 1), valid, off


def _deviations(T: np.ndarray, kept: np.ndarray, window: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position [m] and rotation [rad] deviation of every kept pose from its neighbours' models
    (polynomials in the frame time ``x`` of the rows), the smallest over the three models of
    the module docstring (both sides, quadratic; each side alone, linear); 0 for a pose with
    fewer than 2 neighbours."""
    idx = np.flatnonzero(kept)
    dp = np.zeros(len(T))
    dr = np.zeros(len(T))
    K = len(idx)
    J, valid, off = _windows(K, window, self_too=False)
    rows = idx[J]  # (K, W) REF rows of the neighbours
    xs = x[rows] - x[idx][:, None]
    left, right = valid & (off < 0), valid & (off > 0)
    nl, nr = left.sum(1), right.sum(1)
    ok = (nl + nr) >= 2
    # anchor of the rotation vectors: the nearest neighbour in time
    anchor = rows[np.arange(K), np.argmin(np.where(valid, np.abs(xs), np.inf), axis=1)]
    Ra = T[anchor, :3, :3]
    rv = _so3_log(np.swapaxes(Ra, -1, -2)[:, None] @ T[rows, :3, :3])  # (K, W, 3)
    P = T[rows, :3, 3]
    p_i, R_i = T[idx, :3, 3], T[idx, :3, :3]
    best = np.full(K, np.inf)
    bp, br = np.zeros(K), np.zeros(K)
    # (weights, degree, usable): a one-sided model needs 2 poses and the other side present
    # (without the other side it is the two-sided model)
    for m, deg, use in ((valid, 2, ok), (left, 1, (nl >= 2) & (nr > 0)), (right, 1, (nr >= 2) & (nl > 0))):
        if not use.any():
            continue
        sel = np.flatnonzero(use)
        mw = m[sel].astype(np.float64)
        p_hat = _wpoly_at0(xs[sel], P[sel], mw, deg)
        r_hat = _wpoly_at0(xs[sel], rv[sel], mw, deg)
        R_hat = Ra[sel] @ so3_exp(r_hat)
        e_p = np.linalg.norm(p_i[sel] - p_hat, axis=1)
        e_r = np.linalg.norm(_so3_log(np.swapaxes(R_hat, -1, -2) @ R_i[sel]), axis=1)
        # the model that explains the pose best (position and rotation in one score; 1 cm ~ 0.1 rad)
        score = np.maximum(e_p / 0.01, e_r / 0.1)
        better = score < best[sel]
        k = sel[better]
        best[k], bp[k], br[k] = score[better], e_p[better], e_r[better]
    dp[idx[ok]], dr[idx[ok]] = bp[ok], br[ok]
    return dp, dr


def refine_reference(T_be, grasp_index: int | None = None, release_index: int | None = None,
                     cfg: RefineConfig | None = None, frames=None) -> RefineResult:
    """Drop outliers and near-duplicates (rules in the module docstring); optionally smooth.

    ``frames`` (T,): the frame number of every row (default: consecutive rows); the fits of the
    outlier rule and of the smoother are polynomials in it, so a sparse reference (rows whose
    hand pose failed are missing) is judged on its real timing.
    """
    cfg = cfg or RefineConfig()
    T = check_rigid(T_be, "T_be")
    if T.ndim != 3 or len(T) < 2:
        raise InputError(f"T_be: need a trajectory of at least 2 poses (T, 4, 4), got shape {T.shape}")
    n = len(T)
    x = np.arange(n, dtype=np.float64) if frames is None else np.asarray(frames, dtype=np.float64)
    if x.shape != (n,) or np.any(np.diff(x) <= 0):
        raise InputError(f"frames: expected {n} strictly increasing frame numbers, got shape {x.shape}")
    protected = {0, n - 1}
    for name, k in (("grasp_index", grasp_index), ("release_index", release_index)):
        if k is not None:
            if not (0 <= int(k) < n):
                raise InputError(f"{name}: {k} is outside the trajectory (0..{n - 1})")
            protected.add(int(k))
    kept = np.ones(n, dtype=bool)
    dropped: dict[int, str] = {}
    if n >= 5:
        for _ in range(12):
            dp, dr = _deviations(T, kept, cfg.window, x)
            idx = np.flatnonzero(kept)
            sp = 1.4826 * np.median(dp[idx])
            sr = 1.4826 * np.median(dr[idx])
            tp = max(cfg.outlier_min_m, cfg.outlier_k * sp)
            tr = max(cfg.outlier_min_rad, cfg.outlier_k * sr)
            bad = [i for i in idx if i not in protected and (dp[i] > tp or dr[i] > tr)]
            if not bad:
                break
            # remove the worst offenders first: an outlier also distorts its neighbours' fits
            score = np.array([max(dp[i] / tp, dr[i] / tr) for i in bad])
            worst = [bad[j] for j in np.argsort(-score)[: max(1, len(bad) // 2)]]
            for i in worst:
                kept[i] = False
                dropped[i] = (f"outlier: {dp[i] * 1000:.1f} mm / {np.degrees(dr[i]):.1f} deg from its "
                              f"neighbours' fit (limits {tp * 1000:.1f} mm / {np.degrees(tr):.1f} deg)")
    last = None
    for i in np.flatnonzero(kept):
        if last is not None and i not in protected:
            dt = np.linalg.norm(T[i, :3, 3] - T[last, :3, 3])
            drot = np.linalg.norm(so3_log(T[last, :3, :3].T @ T[i, :3, :3]))
            if dt < cfg.dup_m and drot < cfg.dup_rad:
                kept[i] = False
                dropped[i] = f"near-duplicate of {last}: {dt * 1000:.2f} mm / {drot:.4f} rad"
                continue
        last = i
    idx = np.flatnonzero(kept)
    T_out = T[idx].copy()
    noise = 0.0
    if len(idx) >= 5:  # the kept poses' scatter about their local models (the outlier rule's)
        dp, _ = _deviations(T, kept, cfg.window, x)
        noise = float(1.4826 * np.median(dp[idx]))
    smoothed = bool(cfg.smooth_window > 0 and len(idx) > cfg.smooth_order + 1 and noise >= cfg.smooth_min_noise_m)
    if smoothed:
        T_out = _smooth(T_out, x[idx], cfg.smooth_window, cfg.smooth_order, cfg.smooth_adapt_gamma)
    if dropped:
        log.info("refine: kept %d of %d poses (%d dropped)", len(idx), n, len(dropped))
    return RefineResult(T_be=T_out, kept_indices=idx,
                        dropped=tuple(sorted((int(i), r) for i, r in dropped.items())),
                        noise_m=noise, smoothed=smoothed)


def _smooth_at(T: np.ndarray, x: np.ndarray, w: int, order: int):
    """Positions, rotation vectors about each pose, and the estimates' relative variance of the
    local polynomial fit over ±w poses (degree ≤ ``order`` in the frame time ``x``)."""
    J, valid, _ = _windows(len(T), w, self_too=True)
    xs = x[J] - x[:, None]
    m = valid.astype(np.float64)
    p, var = _wpoly_at0(xs, T[J, :3, 3], m, order, variance=True)
    rv = _so3_log(np.swapaxes(T[:, :3, :3], -1, -2)[:, None] @ T[J, :3, :3])
    return p, _wpoly_at0(xs, rv, m, order), var


def _smooth(T: np.ndarray, x: np.ndarray, w: int, order: int, gamma: float = 0.0) -> np.ndarray:
    """Local polynomial (Savitzky–Golay) smoothing over ±w poses of positions and of rotation
    vectors about each pose, polynomials of degree ≤ ``order`` in the frame time ``x``.

    ``gamma`` > 0: each pose's half window is chosen by the intersection of confidence
    intervals (ICI, Katkovnik 1999) over 0 (as measured), ⌈w/2⌉ and w: the widest whose interval
    p̂_h ± γ·sqrt(v_h)·σ_n still overlaps those of all narrower ones, per axis, with σ_n the
    positions' noise from the median absolute second difference (variance 6σ_n² for white
    noise). A fixed ±4-pose cubic erases a wipe's strokes of 2-3 frames each; the adaptive
    one keeps them and smooths where the hand moves slowly (as the hand track's smoother,
    :func:`pipeline.hands.temporal._smooth_runs`)."""
    K = len(T)
    p, r, var = _smooth_at(T, x, w, order)
    if gamma > 0 and K >= 5:
        half = max(1, (w + 1) // 2)
        p2, r2, v2 = _smooth_at(T, x, half, order) if half < w else (p, r, var)
        P = T[:, :3, 3]
        d2 = P[2:] - 2.0 * P[1:-1] + P[:-2]
        noise = np.maximum(1.4826 * np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0) / np.sqrt(6.0), 1e-5)
        scales = [(P, np.zeros((K, 3)), np.ones(K)), (p2, r2, v2), (p, r, var)]
        lo, hi = np.full((K, 3), -np.inf), np.full((K, 3), np.inf)
        pick = np.zeros(K, dtype=int)
        alive = np.ones(K, dtype=bool)
        for h, (ph, _, vh) in enumerate(scales):
            hw = gamma * np.sqrt(vh)[:, None] * noise
            lo, hi = np.maximum(lo, ph - hw), np.minimum(hi, ph + hw)
            alive &= np.all(lo <= hi, axis=1)
            pick[alive] = h
        p = np.choose(pick[:, None], [s[0] for s in scales])
        r = np.choose(pick[:, None], [s[1] for s in scales])
    out = T.copy()
    out[:, :3, :3] = T[:, :3, :3] @ so3_exp(r)
    out[:, :3, 3] = p
    return out
