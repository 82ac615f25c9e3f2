"""Procedural reference trajectories for tests and ``hrt1 bench plan`` (ground truth known).

* :func:`fk_reference`: FK of a smooth joint path (reachable by construction).
* :func:`hand_like_reference`: a pick-and-place motion of the gripper in the base frame:
  grasp, lift, carry sideways while turning the wrist, lower, release; minimum-jerk timing.
* :func:`add_noise`: per-axis Gaussian noise (σ_pos [m] per axis, σ_rot [rad] per rotation
  vector axis) and a fraction of outliers (a 5 to 15 cm jump and a 20 to 45° turn).
* :func:`obstacle_cloud`: a table top under the path and a box beside it, as points.
"""
from __future__ import annotations

import numpy as np

from ..geometry import make_T, rot_z, so3_exp


def min_jerk(s: np.ndarray) -> np.ndarray:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def fk_reference(kin, n: int, rng: np.random.Generator, q_center=None, amplitude: float = 0.35):
    """(T_be (n, 4, 4), Q (n, 7)) from a smooth random joint path around q_center."""
    qc = np.array([0.0, -0.3, 0.0, 1.2, 0.0, 0.8, 0.0]) if q_center is None else np.asarray(q_center)
    t = np.linspace(0.0, 1.0, n)
    freq = rng.uniform(0.3, 0.8, kin.n)
    phase = rng.uniform(0, 2 * np.pi, kin.n)
    Q = qc + amplitude * (np.sin(2 * np.pi * np.outer(t, freq) + phase) - np.sin(phase))
    return kin.fk(Q), Q


def hand_like_reference(n: int, start=(0.95, -0.15, 0.75), carry=(0.0, 0.35, 0.0),
                        lift: float = 0.15, wrist_turn: float = 0.8, yaw: float = 0.0) -> np.ndarray:
    """Pick-and-place gripper poses (n, 4, 4) in {b}: x of the gripper points forward (+x_b)."""
    p0 = np.asarray(start, dtype=np.float64)
    d = np.asarray(carry, dtype=np.float64)
    s = np.linspace(0.0, 1.0, n)
    # phases: lift [0, .25], carry [.25, .75], lower [.75, 1]
    up = np.clip(s / 0.25, 0, 1)
    mv = np.clip((s - 0.25) / 0.5, 0, 1)
    dn = np.clip((s - 0.75) / 0.25, 0, 1)
    p = p0 + np.outer(min_jerk(mv), d) + np.outer(lift * (min_jerk(up) - min_jerk(dn)), [0, 0, 1])
    R0 = rot_z(yaw)
    T = np.empty((n, 4, 4))
    for i in range(n):
        R = R0 @ so3_exp(np.array([wrist_turn * np.sin(np.pi * min_jerk(mv[i])), 0.0, 0.0]))
        T[i] = make_T(R, p[i])
    return T


def add_noise(T: np.ndarray, rng: np.random.Generator, sigma_pos: float = 0.005,
              sigma_rot: float = np.radians(3.0), outlier_frac: float = 0.05,
              protect=(0,)) -> tuple[np.ndarray, np.ndarray]:
    """Noisy copy of T and the outlier row indices."""
    out = T.copy()
    n = len(T)
    out[:, :3, 3] += rng.normal(0, sigma_pos, (n, 3))
    for i in range(n):
        out[i, :3, :3] = T[i, :3, :3] @ so3_exp(rng.normal(0, sigma_rot, 3))
    cand = np.setdiff1d(np.arange(n), np.asarray(protect))
    k = round(outlier_frac * n)
    idx = np.sort(rng.choice(cand, size=min(k, len(cand)), replace=False)) if k else np.array([], int)
    for i in idx:
        u = rng.normal(size=3)
        out[i, :3, 3] += rng.uniform(0.05, 0.15) * u / np.linalg.norm(u)
        w = rng.normal(size=3)
        out[i, :3, :3] = out[i, :3, :3] @ so3_exp(rng.uniform(np.radians(20), np.radians(45)) * w / np.linalg.norm(w))
    return out, idx


def obstacle_cloud(T: np.ndarray, rng: np.random.Generator, spacing: float = 0.02,
                   table_drop: float = 0.10, side_gap: float = 0.12) -> np.ndarray:
    """Points of a table top ``table_drop`` below the lowest gripper position (under the path)
    and of a 0.2 m box standing on it ``side_gap`` beyond the path's far side (+y end)."""
    p = T[:, :3, 3]
    lo, hi = p.min(0), p.max(0)
    z = lo[2] - table_drop
    xs = np.arange(lo[0] - 0.15, hi[0] + 0.25, spacing)
    ys = np.arange(lo[1] - 0.3, hi[1] + 0.3, spacing)
    X, Y = np.meshgrid(xs, ys)
    table = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    bx = np.arange(hi[0] - 0.1, hi[0] + 0.1, spacing)
    bz = np.arange(z, z + 0.25, spacing)
    BX, BZ = np.meshgrid(bx, bz)
    wall = np.stack([BX.ravel(), np.full(BX.size, hi[1] + side_gap), BZ.ravel()], 1)
    pts = np.concatenate([table, wall])
    return pts + rng.normal(0, 0.002, pts.shape)
