"""Refinement of a reference end-effector trajectory before optimization.

Hand pose estimation produces occasional implausible poses (a jump of centimetres or tens of
degrees for one or two frames) and many near-identical poses while the hand rests. Both are
removed here, by rules stated in :class:`~pipeline.planning.config.RefineConfig`:

* **Outliers.** For each pose i, a quadratic in the frame index is fitted by least squares to
  the positions of its kept neighbours within ±window (i itself excluded) and evaluated at i;
  the same is done for rotation vectors relative to the nearest kept neighbour. The deviation
  of pose i from that prediction is compared with
  ``max(outlier_min, outlier_k · 1.4826 · median(deviations))``. Poses above it are removed
  and the test repeats (at most 12 passes, half of the worst each time) with them excluded from every neighbourhood.
  A quadratic fit, not a median, so that fast but smooth motion is not mistaken for a jump.
* **Near-duplicates.** Walking forward, a pose within ``dup_m`` and ``dup_rad`` of the last kept
  pose is removed.
* The first pose (the approach to the grasp), the last, the grasp and the release are never
  removed.
* Optional smoothing (``smooth_window`` > 0): local polynomial (Savitzky–Golay) smoothing of
  positions and of rotation vectors about each pose, over the kept poses.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import check_rigid, make_T, so3_exp, so3_log
from .config import RefineConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefineResult:
    """Kept poses ``T_be`` (K, 4, 4), their REF row indices, and what was dropped and why."""

    T_be: np.ndarray
    kept_indices: np.ndarray
    dropped: tuple[tuple[int, str], ...]

    @property
    def n_kept(self) -> int:
        return len(self.kept_indices)


def _quad_predict(x: np.ndarray, Y: np.ndarray, x0: float) -> np.ndarray:
    """Least-squares polynomial (degree ≤ 2, fewer when few points) of Y(x) evaluated at x0."""
    deg = min(2, len(x) - 1)
    xs = (x - x0).astype(np.float64)
    V = np.vander(xs, deg + 1, increasing=True)
    coef, *_ = np.linalg.lstsq(V, Y, rcond=None)
    return coef[0]


def _deviations(T: np.ndarray, kept: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Position [m] and rotation [rad] deviation of every kept pose from its neighbours' fit."""
    idx = np.flatnonzero(kept)
    dp = np.zeros(len(T))
    dr = np.zeros(len(T))
    for a, i in enumerate(idx):
        lo, hi = max(0, a - window), min(len(idx), a + window + 1)
        nb = np.concatenate([idx[lo:a], idx[a + 1:hi]])
        if len(nb) < 2:
            continue
        p_hat = _quad_predict(nb, T[nb, :3, 3], i)
        dp[i] = np.linalg.norm(T[i, :3, 3] - p_hat)
        anchor = nb[np.argmin(np.abs(nb - i))]
        Ra = T[anchor, :3, :3]
        rv = so3_log(np.swapaxes(Ra, -1, -2)[None] @ T[nb, :3, :3])
        r_hat = _quad_predict(nb, rv, i)
        R_hat = Ra @ so3_exp(r_hat)
        dr[i] = np.linalg.norm(so3_log(R_hat.T @ T[i, :3, :3]))
    return dp, dr


def refine_reference(T_be, grasp_index: int | None = None, release_index: int | None = None,
                     cfg: RefineConfig | None = None) -> RefineResult:
    """Drop outliers and near-duplicates (rules in the module docstring); optionally smooth."""
    cfg = cfg or RefineConfig()
    T = check_rigid(T_be, "T_be")
    if T.ndim != 3 or len(T) < 2:
        raise InputError(f"T_be: need a trajectory of at least 2 poses (T, 4, 4), got shape {T.shape}")
    n = len(T)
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
            dp, dr = _deviations(T, kept, cfg.window)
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
    if cfg.smooth_window > 0 and len(idx) > cfg.smooth_order + 1:
        T_out = _smooth(T_out, idx, cfg.smooth_window, cfg.smooth_order)
    if dropped:
        log.info("refine: kept %d of %d poses (%d dropped)", len(idx), n, len(dropped))
    return RefineResult(T_be=T_out, kept_indices=idx,
                        dropped=tuple(sorted((int(i), r) for i, r in dropped.items())))


def _smooth(T: np.ndarray, x: np.ndarray, w: int, order: int) -> np.ndarray:
    out = T.copy()
    for a in range(len(T)):
        lo, hi = max(0, a - w), min(len(T), a + w + 1)
        xs = x[lo:hi].astype(np.float64) - x[a]
        deg = min(order, hi - lo - 1)
        V = np.vander(xs, deg + 1, increasing=True)
        p = np.linalg.lstsq(V, T[lo:hi, :3, 3], rcond=None)[0][0]
        Ra = T[a, :3, :3]
        rv = so3_log(Ra.T[None] @ T[lo:hi, :3, :3])
        r = np.linalg.lstsq(V, rv, rcond=None)[0][0]
        out[a] = make_T(Ra @ so3_exp(r), p)
    return out
