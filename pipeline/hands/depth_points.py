"""Camera-frame points of a depth image's pixels (for the hand stages)."""
from __future__ import annotations

import numpy as np


def masked_points(depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (N, 3) [m] of the valid (> 0) depth pixels under ``mask``, and their rows and columns."""
    v, u = np.nonzero(mask & (depth_m > 0))
    z = depth_m[v, u].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1), v, u
