"""Oracle hands: a synthetic scene's true hand with configurable, HaMeR-like noise.

For testing what comes after the hand estimator (depth alignment, grasp transfer) against the
truth. The noise imitates an RGB mesh estimator: 2D keypoint noise (``noise_px``, Gaussian per
coordinate) that the 3D shape follows (each keypoint moved laterally by its 2D noise at its true
depth), then a depth error: the whole hand slid along the viewing ray of its centre by a bias
drawn uniformly from ``depth_bias`` [m] (its 2D position stays, as with HaMeR's weak
perspective camera). Frames where fewer than ``min_visible`` keypoints are visible have no hand.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from .types import HandObservation


@dataclasses.dataclass(frozen=True)
class OracleConfig:
    noise_px: float = 3.0  # [px] std of the 2D keypoint noise
    depth_bias: tuple[float, float] = (0.10, 0.25)  # [m] range of the depth error (sign random)
    signed_bias: bool = True  # bias towards or away from the camera at random
    min_visible: int = 6  # keypoints visible for the hand to be reported
    seed: int = 0

    def __post_init__(self):
        if self.noise_px < 0 or self.depth_bias[0] > self.depth_bias[1] or self.depth_bias[0] < 0:
            raise InputError(f"OracleConfig: noise_px >= 0 and 0 <= depth_bias[0] <= depth_bias[1], got {self}")


class OracleHands:
    """``estimate_frame(i, K)``: the true hand of demo frame i, with noise (see the module doc)."""

    name = "oracle"

    def __init__(self, truth, config: OracleConfig | None = None, side: str | None = None):
        self.truth = truth
        self.config = config or OracleConfig()
        self.side = side or str(truth.info.get("hand_side", "right"))

    def reset(self) -> None:
        pass

    def estimate_frame(self, i: int, K: np.ndarray) -> list[HandObservation]:
        c = self.config
        K = np.asarray(K, dtype=np.float64)
        demo = self.truth.demo
        visible = np.asarray(demo["hand_kp_visible"][i], bool)
        if visible.sum() < c.min_visible:
            return []
        X = np.asarray(demo["hand_kp_c"][i], np.float64)
        rng = np.random.default_rng([c.seed, i])
        uv = X[:, :2] / X[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        duv = rng.normal(0.0, c.noise_px, size=(21, 2))
        uv_n = uv + duv
        Xn = X.copy()
        Xn[:, 0] += duv[:, 0] * X[:, 2] / K[0, 0]
        Xn[:, 1] += duv[:, 1] * X[:, 2] / K[1, 1]
        b = rng.uniform(*c.depth_bias) * (rng.choice([-1.0, 1.0]) if c.signed_bias else 1.0)
        centre = Xn.mean(axis=0)
        Xn = Xn + centre * (b / centre[2])
        return [HandObservation(keypoints_2d=uv_n, keypoints_3d=Xn, side=self.side, score=1.0,  # type: ignore[arg-type]
                                translation_before=Xn.mean(axis=0), source="oracle",
                                notes=[f"oracle: {c.noise_px:g} px noise, depth bias {b:+.3f} m"])]
