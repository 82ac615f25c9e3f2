"""The Fetch head camera of the synthetic scenes: intrinsics, projection, head pointing.

Intrinsics are the ones HRT1 uses for the Fetch head camera (640 x 480, fx = fy = 574.05...,
principal point at the image centre (319.5, 239.5), no distortion). Pixel centres are at integer
coordinates (OpenCV convention). Frames as in DESIGN.md §3: {c} is
``head_camera_rgb_optical_frame`` (x right, y down, z forward).
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from ..geometry import invert

WIDTH = 640
HEIGHT = 480
FX = FY = 574.0527954101562
CX = 319.5
CY = 239.5
FPS = 10.0  # [Hz]


def fetch_K() -> np.ndarray:
    return np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])


def project(K: np.ndarray, p_c: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) of camera-frame points (..., 3)."""
    p_c = np.asarray(p_c, dtype=np.float64)
    z = p_c[..., 2:3]
    return (p_c[..., :2] / z) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])


def backproject(K: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """Camera-frame points (H, W, 3) of a depth image [m] (z along the optical axis)."""
    H, W = depth_m.shape
    u = (np.arange(W) - K[0, 2]) / K[0, 0]
    v = (np.arange(H) - K[1, 2]) / K[1, 1]
    pts = np.empty((H, W, 3))
    pts[..., 0] = u[None, :] * depth_m
    pts[..., 1] = v[:, None] * depth_m
    pts[..., 2] = depth_m
    return pts


def point_head_at(robot, torso: float, p_b: np.ndarray, pixel: tuple[float, float] = (CX, CY),
                  pan0: float = 0.0, tilt0: float = 0.8) -> tuple[float, float, np.ndarray]:
    """Head (pan, tilt) that puts the base-frame point ``p_b`` at ``pixel``; returns (pan, tilt, T_bc).

    Solved on ``robot.camera_pose`` (the robot model's FK), so it holds for any head geometry.
    """
    K = fetch_K()
    p_b = np.asarray(p_b, dtype=np.float64)

    def resid(x):
        T_bc = robot.camera_pose(torso, x[0], x[1])
        p_c = invert(T_bc)[:3, :3] @ p_b + invert(T_bc)[:3, 3]
        if p_c[2] <= 1e-3:
            return np.array([1e3, 1e3])
        return (project(K, p_c) - np.asarray(pixel)) / K[0, 0]

    sol = least_squares(resid, x0=[pan0, tilt0], bounds=([-1.57, -0.76], [1.57, 1.45]), xtol=1e-12,
                        ftol=1e-12, gtol=1e-12)
    pan, tilt = float(sol.x[0]), float(sol.x[1])
    return pan, tilt, robot.camera_pose(torso, pan, tilt)
