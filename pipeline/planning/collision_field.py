"""Distance to the scene point cloud, for the collision cost.

The scene is the depth camera's point cloud in the planning base frame. The distance field is
the exact Euclidean distance to the nearest scene point, answered by a k-d tree
(``scipy.spatial.cKDTree``) and truncated at ``max_distance``: beyond it the collision hinge is
zero anyway, and a truncated query stops early, which is what makes it fast. The gradient of
the distance is the unit vector from the nearest point to the query point.

The manipulated object's own points near the grasp are removed (``ignore_near``), so the
grasp itself is not penalised (paper: "sdf_cost_obstacle" excludes the target object).

The support the object is put down on is the other allowed contact (ours): at the release the
object stands on it and the fingers, which hold it a few centimetres above its bottom, reach
down to it (their collision spheres, larger than the fingers, even into it).
:func:`support_region` selects those points, the ones within a radius of the release pose's
pad centre and not above it, and :meth:`PointCloudField.without` gives the field without them,
which the planner uses for the gripper's own spheres only (see :mod:`.stage2`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError


@dataclass(frozen=True)
class PointCloudField:
    """Truncated Euclidean distance to a point cloud (P, 3) [m]."""

    points: np.ndarray
    tree: cKDTree | None
    max_distance: float

    @classmethod
    def build(cls, points, max_distance: float = 0.5, ignore_near=None, ignore_radius: float = 0.0,
              voxel: float = 0.0) -> PointCloudField:
        """Build the field; drop points within ``ignore_radius`` of any of ``ignore_near`` (K, 3).

        ``voxel`` > 0 first thins the cloud to one point per voxel of that size [m] (keeps the
        query cost bounded for dense depth clouds; the distance error is at most voxel·√3/2).
        """
        P = np.asarray(points, dtype=np.float64) if points is not None else np.zeros((0, 3))
        if P.ndim != 2 or P.shape[1] != 3:
            raise InputError(f"points_b: expected shape (P, 3), got {P.shape}")
        if not np.all(np.isfinite(P)):
            raise InputError("points_b: contains NaN or inf")
        if voxel > 0 and len(P):
            key = np.floor(P / voxel).astype(np.int64)
            _, first = np.unique(key, axis=0, return_index=True)
            P = P[np.sort(first)]
        if ignore_near is not None and ignore_radius > 0 and len(P):
            C = np.atleast_2d(np.asarray(ignore_near, dtype=np.float64))
            d, _ = cKDTree(C).query(P, k=1)
            P = P[d > ignore_radius]
        tree = cKDTree(P) if len(P) else None
        return cls(points=P, tree=tree, max_distance=float(max_distance))

    @property
    def empty(self) -> bool:
        return self.tree is None

    def without(self, drop: np.ndarray) -> PointCloudField:
        """The same field without the points where ``drop`` (P,) is True."""
        P = self.points[~np.asarray(drop, dtype=bool)]
        return PointCloudField(points=P, tree=cKDTree(P) if len(P) else None, max_distance=self.max_distance)

    def distance(self, X: np.ndarray, upper: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Distances (...,) and unit gradients (..., 3) at query points X (..., 3).

        Points farther than ``upper`` (default ``max_distance``) get distance = upper and a
        zero gradient.
        """
        X = np.asarray(X, dtype=np.float64)
        ub = self.max_distance if upper is None else float(upper)
        flat = X.reshape(-1, 3)
        d = np.full(len(flat), ub)
        g = np.zeros_like(flat)
        if self.tree is not None and len(flat):
            dd, ii = self.tree.query(flat, k=1, distance_upper_bound=ub)
            hit = np.isfinite(dd)
            if np.any(hit):
                diff = flat[hit] - self.points[ii[hit]]
                nd = np.maximum(dd[hit], 1e-12)
                d[hit] = dd[hit]
                g[hit] = diff / nd[:, None]
        return d.reshape(X.shape[:-1]), g.reshape(X.shape)


def support_region(points: np.ndarray, centre, radius: float, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Points (P,) bool within ``radius`` of ``centre`` (3,) and not above it along ``up``: the
    surface an object held at ``centre`` is put down on."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = P - np.asarray(centre, dtype=np.float64)
    return (np.einsum("ij,ij->i", d, d) <= radius * radius) & (d @ np.asarray(up, dtype=np.float64) <= 0.0)
