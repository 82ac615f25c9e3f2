"""The pose score: a calibrated probability that ΔT is within 5° / 2 cm of the truth.

Five features of the estimator's statistics (:func:`score_features`), each with a physical
meaning and a known direction, so that the fit can only weigh them, never turn them round::

    x = [ ln(σ̂_θ / 1°),    σ̂_θ = r_f / (s √n_u): the rotation error a Kabsch fit of n_u points of
                            spread s [m] (RMS distance to their centroid) with residual r_f [m]
                            predicts [rad]: noisier or more compact evidence, a larger error   (−)
          ln n_u,           n_u: distinct demo points among the pooled inliers: how much of the
                            surface supports the pose (a coincidental consensus has few)       (+)
          √φ,               φ: share of the demo cloud that the pose puts in the live cameras'
                            free space (:func:`.evidence.visibility_violations`): a wrong pose
                            puts the object where the live camera sees through                 (−)
          f_icp,            f_icp: share of demo cloud points ICP matched (0 without ICP)       (+)
          C ]               C: the masked depth / colour consistency of the pose in both views
                            (:func:`.search.score_both`, clipped to [-1, 1]; 0 without it)     (+)

    score = 1 / (1 + exp(−(w · x + b))),     sign(w_k) fixed as marked

The residual r_f enters only through σ̂_θ, i.e. relative to the lever arm and the number of
points: depth noise grows as z², so a far view has larger residuals without being wrong (the
previous model also weighed r_f on its own, and ln n_u against ln σ̂_θ, and flagged a quarter
of the accurate poses seen from 1.2 m). With w_1 < 0 and w_2 > 0, more distinct inliers always
raise the score (by w_2 − w_1 / 2 per unit of ln n_u).

Also tried, and left out because they added nothing on the calibration cases once these four
were in (their fitted weight was 0 or the cross-validated log-loss rose): the share of frame
pairs whose own pose agrees with the final one (``agree_frac``, ``consistent_frac``) or whose
matches support it (``pair_support``), the ICP covariance's rotation σ, the share of the demo
surface buried behind the live one (``hidden``: other objects hide parts of an object as
well). They stay in the statistics.

Labels: "good" is rotation ≤ 5° and translation ≤ 2 cm at the object; for an object the
estimator finds rotationally symmetric (``stats["symmetric"]``: a bottle, a plate) the spin
about its axis, which no view can fix where the texture does not, is not counted.

``w`` and ``b`` were fitted by sign-constrained logistic regression (:func:`fit_logistic`: L2,
standardised features) on ``hrt1 bench align --calibrate`` (seeds 1000+, disjoint from the
benchmark's; the eight synthetic tasks; the wide placement seen from the live robot, the same
from 0.25-0.6 m further back and turned up to 20°, and the default placement from there, i.e.
the end-to-end benchmark's first look), and ``flag_below`` chosen there (:func:`choose_threshold`)
so that at least 90% of the bad poses and at most 10% of the good ones are flagged. Rerun
``hrt1 bench align --calibrate`` to refit after changing the estimator.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

FEATURE_NAMES = ("log_pred_rot_deg", "log_unique_inliers", "sqrt_free_space", "icp_fitness", "consistency")
SIGNS = (-1, +1, -1, +1, +1)  # the direction each feature may move the score (fit_logistic's bounds)

# refitted with the search's consistency C (pipeline.align.search) as a fifth feature, on the
# calibration seeds 1000-1003 (the eight synthetic tasks, views wide / far / e2e: 180 cases, 171
# with a pose, 164 of them good, 7 bad, 9 failed; `hrt1 bench align --calibrate --seeds 4`):
# there the threshold flags 7 of the 7 bad poses and 10 of the 164 good ones (6.1%). Few bad
# cases are left to fit on (the search fixed most of them), so the weights rest on little
# evidence. The fit put the ICP fitness at 0 (C carries what it said); it is set to 0.5, the bias
# moved by 0.5 x its mean (the same flags there), so that more of the cloud matched never lowers
# the score. The previous fit
# (1080 cases, before the search; weights -1.2257, 1.0227, -17.8587, 3.1456, bias -0.4162, flag
# below 0.6776) flagged 6.7% of the good ones on the same rows.
_WEIGHTS = (-0.2424, 0.421, -21.0414, 0.5, 4.1057)
_BIAS = 1.8478
_FLAG_BELOW = 0.9428
CALIBRATION = {"seeds": (1000, 1003), "views": ("wide", "far", "e2e"), "cases": 180, "with_pose": 171,
               "bad_poses": 7, "failed": 9, "bad_flagged": 1.0, "good_flagged": 0.061}


@dataclasses.dataclass(frozen=True)
class ScoreConfig:
    weights: tuple[float, ...] = _WEIGHTS
    bias: float = _BIAS
    flag_below: float = _FLAG_BELOW  # poses scoring below this are flagged for the operator

    def __post_init__(self):
        if len(self.weights) != len(FEATURE_NAMES):
            raise ValueError(f"ScoreConfig.weights: expected {len(FEATURE_NAMES)} ({', '.join(FEATURE_NAMES)}), "
                             f"got {len(self.weights)}")


def _finite(v, default: float) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return default
    return v if np.isfinite(v) else default


def predicted_rotation_error(stats: Mapping[str, Any]) -> float:
    """σ̂_θ [rad] of the module docstring."""
    n_u = max(_finite(stats.get("unique_demo_inliers"), 1.0), 1.0)
    r_f = _finite(stats.get("feat_rms"), 0.02)
    spread = max(_finite(stats.get("spread"), 1e-3), 1e-3)
    return max(r_f, 1e-4) / (spread * np.sqrt(n_u))


def score_features(stats: Mapping[str, Any]) -> np.ndarray:
    """The feature vector x of the module docstring. A statistic an older or remote estimator
    does not give counts as no evidence (free space: none seen; ICP: not applied)."""
    n_u = max(_finite(stats.get("unique_demo_inliers"), 1.0), 1.0)
    free = min(max(_finite(stats.get("free_space"), 0.0), 0.0), 1.0)
    fit = _finite(stats.get("icp_fitness"), 0.0) if stats.get("icp_applied", False) else 0.0
    cons = min(max(_finite(stats.get("consistency"), 0.0), -1.0), 1.0)
    return np.array([np.log(np.degrees(predicted_rotation_error(stats))), np.log(n_u), np.sqrt(free), fit, cons])


def score_pose(stats: Mapping[str, Any], cfg: ScoreConfig = ScoreConfig()) -> float:
    z = float(np.dot(cfg.weights, score_features(stats)) + cfg.bias)
    return float(1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0))))


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1.0, iters: int = 500,
                 signs: tuple[int, ...] | None = None) -> tuple[np.ndarray, float]:
    """Weights and bias of an L2-regularised logistic regression, optionally sign-constrained.

    Minimises Σ_k ln(1 + exp(−t_k (w · z_k + b))) + ½ l2 ‖w‖² over standardised features
    z = (x − μ) / σ (t = ±1 the label) by L-BFGS-B, with w_j ≥ 0 where ``signs[j]`` > 0 and
    w_j ≤ 0 where it is < 0 (σ > 0 keeps the signs when mapped back to x)."""
    from scipy.optimize import minimize

    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Z = (X - mu) / sd
    t = 2.0 * y - 1.0

    def loss(w):
        m = -t * (Z @ w[:-1] + w[-1])
        p = 0.5 * (1.0 + np.tanh(0.5 * m))  # 1 / (1 + exp(-m)), without overflow
        g = -t * p
        return (float(np.sum(np.logaddexp(0.0, m)) + 0.5 * l2 * np.dot(w[:-1], w[:-1])),
                np.concatenate([Z.T @ g + l2 * w[:-1], [g.sum()]]))

    signs = (0,) * X.shape[1] if signs is None else tuple(signs)
    if len(signs) != X.shape[1]:
        raise ValueError(f"fit_logistic: {len(signs)} signs for {X.shape[1]} features")
    bounds = [(0.0, None) if s > 0 else (None, 0.0) if s < 0 else (None, None) for s in signs] + [(None, None)]
    res = minimize(loss, np.zeros(X.shape[1] + 1), jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": iters})
    weights = res.x[:-1] / sd
    bias = float(res.x[-1] - np.dot(weights, mu))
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
