"""The simple baseline: the gripper between thumb and index tips, approaching along the palm.

.. math::

    t = \\tfrac12 (k_4 + k_8), \\quad y = \\frac{k_8 - k_4}{\\lVert k_8 - k_4 \\rVert}, \\quad
    x = \\operatorname{normalize}\\big(a - (a \\cdot y) y\\big), \\; a = \\frac{k_9 - k_0}{\\lVert k_9 - k_0 \\rVert}, \\quad
    z = x \\times y, \\qquad w = \\operatorname{clip}(\\lVert k_8 - k_4 \\rVert - 2 r_{tip}, 0, 0.1)

(``k_i`` keypoint i; ``a`` the palm's direction, wrist to middle knuckle; the pad centre
``GRIPPER_PAD_CENTER_E`` goes to ``t``). Frames without a hand or with too open a hand are
marked exactly as by the UGCS transfer.
"""
from __future__ import annotations

import numpy as np

from ..robot.model import GRIPPER_MAX_OPENING, GRIPPER_PAD_CENTER_E

TIP_SKIN = 0.0085  # [m] r_tip: skin between a tip keypoint and the held object's face


def baseline_poses(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_ce (F, 4, 4), width (F,)) from keypoints (F, 21, 3); NaN where keypoints are."""
    kp = np.asarray(keypoints, dtype=np.float64)
    d = kp[:, 8] - kp[:, 4]
    dist = np.linalg.norm(d, axis=-1, keepdims=True)
    y = d / np.maximum(dist, 1e-12)
    a = kp[:, 9] - kp[:, 0]
    x = a - np.einsum("fi,fi->f", a, y)[:, None] * y
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
    z = np.cross(x, y)
    R = np.stack([x, y, z], axis=-1)
    T = np.zeros((kp.shape[0], 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = 0.5 * (kp[:, 4] + kp[:, 8]) - R @ np.asarray(GRIPPER_PAD_CENTER_E)
    T[:, 3, 3] = 1.0
    width = np.clip(dist[:, 0] - 2.0 * TIP_SKIN, 0.0, GRIPPER_MAX_OPENING)
    return T, width
