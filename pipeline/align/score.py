"""The pose score: a calibrated probability that ΔT is within 5° / 2 cm of the truth.

From the estimator's statistics (:func:`score_features`)::

    x = [ log(1 + n_u),            n_u: distinct demo points among the pooled inliers
          a,                       a: share of frame pairs whose own pose agrees (5° / 2 cm)
          ρ,                       ρ: inliers of the best disagreeing hypothesis / the winner's
          r_f / 1 cm,              r_f: RMS residual of the feature inliers
          f_icp,                   f_icp: share of demo cloud points ICP matched (0 without ICP)
          log σ̂_θ ]                σ̂_θ = r_f / (s √n_u): rotation error a Kabsch fit of n_u
                                   points spread s [m] (RMS distance to their centroid) with
                                   residual r_f predicts [rad]

    score = 1 / (1 + exp(−(w · x + b)))

``w`` and ``b`` were fitted by logistic regression (Newton's method, a little L2) to the
"good" label (rotation ≤ 5° and translation ≤ 2 cm) on calibration cases of ``hrt1 bench align
--calibrate`` (seeds disjoint from the benchmark's), and ``flag_below`` was chosen on the same
cases so that at least 90% of the bad poses and at most 10% of the good ones are flagged.
Rerun ``hrt1 bench align --calibrate`` to refit after changing the estimator.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

FEATURE_NAMES = ("log_unique_inliers", "agree_frac", "rival_ratio", "feat_rms_cm", "icp_fitness",
                 "log_pred_rot")

# fitted by `hrt1 bench align --calibrate --seeds 12` (84 cases of seeds 1000-1011: 76 with a
# pose, 66 of them good; see the module docstring). The rival ratio was 0 in every case (the
# pairs' own hypotheses never split into two camps there), so its weight came out 0.
_WEIGHTS = (-1.4054, 2.5382, 0.0, -9.2974, 4.2335, -3.186)
_BIAS = -8.6276
_FLAG_BELOW = 0.6518  # flagged on the calibration cases: 90% of the bad, 4.5% of the good


@dataclasses.dataclass(frozen=True)
class ScoreConfig:
    weights: tuple[float, ...] = _WEIGHTS
    bias: float = _BIAS
    flag_below: float = _FLAG_BELOW  # poses scoring below this are flagged for the operator

    def __post_init__(self):
        if len(self.weights) != len(FEATURE_NAMES):
            raise ValueError(f"ScoreConfig.weights: expected {len(FEATURE_NAMES)} ({', '.join(FEATURE_NAMES)}), "
                             f"got {len(self.weights)}")


def score_features(stats: Mapping[str, Any]) -> np.ndarray:
    """The feature vector x of the module docstring."""
    n_u = max(float(stats["unique_demo_inliers"]), 1.0)
    r_f = float(stats["feat_rms"]) if np.isfinite(stats["feat_rms"]) else 0.02
    spread = max(float(stats["spread"]), 1e-3)
    pred_rot = max(r_f, 1e-4) / (spread * np.sqrt(n_u))
    fit = float(stats.get("icp_fitness", 0.0)) if stats.get("icp_applied", False) else 0.0
    return np.array([np.log1p(n_u), float(stats["agree_frac"]), float(stats["rival_ratio"]), r_f / 0.01,
                     fit, np.log(pred_rot)])


def score_pose(stats: Mapping[str, Any], cfg: ScoreConfig = ScoreConfig()) -> float:
    z = float(np.dot(cfg.weights, score_features(stats)) + cfg.bias)
    return float(1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0))))


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-2, iters: int = 50) -> tuple[np.ndarray, float]:
    """Weights and bias of an L2-regularised logistic regression (Newton / IRLS), features
    standardised inside and mapped back."""
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Z = np.concatenate([(X - mu) / sd, np.ones((len(X), 1))], 1)
    w = np.zeros(Z.shape[1])
    reg = l2 * np.eye(Z.shape[1])
    reg[-1, -1] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(Z @ w, -50, 50)))
        g = Z.T @ (p - y) + reg @ w
        H = (Z * (p * (1 - p))[:, None]).T @ Z + reg + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    weights = w[:-1] / sd
    bias = float(w[-1] - np.dot(weights, mu))
    return weights, bias


def choose_threshold(scores: np.ndarray, good: np.ndarray, min_bad_flagged: float = 0.9,
                     max_good_flagged: float = 0.1) -> float:
    """The flag threshold: the smallest one flagging ``min_bad_flagged`` of the bad cases, if
    that flags at most ``max_good_flagged`` of the good ones; otherwise the largest one that
    keeps the good ones within ``max_good_flagged`` (the false-alarm budget wins)."""
    scores = np.asarray(scores, dtype=np.float64)
    good = np.asarray(good, dtype=bool)
    cands = np.unique(np.concatenate([scores, [0.0, 1.0]]))
    mids = np.concatenate([[0.0], 0.5 * (cands[1:] + cands[:-1]), [1.0 + 1e-9]])
    best = None
    for th in mids:
        bad_rate = float(np.mean(scores[~good] < th)) if (~good).any() else 1.0
        good_rate = float(np.mean(scores[good] < th)) if good.any() else 0.0
        if good_rate <= max_good_flagged:
            best = th
            if bad_rate >= min_bad_flagged:
                return float(th)
    return float(best if best is not None else 0.5)
