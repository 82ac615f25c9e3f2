"""The planner's obstacles from one live RGB-D frame: its depth as a point cloud in base_link.

``scene_points_b(depth_m, K, T_bc, exclude)``: every ``stride``-th pixel with depth in
(``z_min``, ``z_max``) metres, lifted with the intrinsics K and moved to the base frame with the
camera pose T_bc, minus the pixels of ``exclude`` (the manipulated object's mask: the gripper
must reach into it) and the floor (z_b <= ``floor_z``: the floor is no obstacle), voxel
subsampled (one point per ``voxel`` cube, the first in image order).
"""
from __future__ import annotations

import numpy as np


def scene_points_b(depth_m: np.ndarray, K: np.ndarray, T_bc: np.ndarray, exclude: np.ndarray | None = None,
                   stride: int = 6, voxel: float = 0.02, z_min: float = 0.2, z_max: float = 3.0,
                   floor_z: float = 0.05) -> np.ndarray:
    """(P, 3) [m] points in base_link (module docstring)."""
    d = np.asarray(depth_m, dtype=np.float64)
    keep = d > 0
    if exclude is not None:
        keep &= ~np.asarray(exclude, dtype=bool)
    v, u = np.mgrid[0:d.shape[0]:stride, 0:d.shape[1]:stride]
    z = d[v, u]
    sel = keep[v, u] & (z > z_min) & (z < z_max)
    u, v, z = u[sel], v[sel], z[sel]
    p_c = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    p_b = p_c @ np.asarray(T_bc)[:3, :3].T + np.asarray(T_bc)[:3, 3]
    p_b = p_b[p_b[:, 2] > floor_z]
    if len(p_b) == 0:
        return p_b.reshape(0, 3)
    _, first = np.unique(np.floor(p_b / voxel).astype(np.int64), axis=0, return_index=True)
    return p_b[np.sort(first)]
