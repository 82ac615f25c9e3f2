"""The Fetch gripper's UGCS map: the inner faces of both finger pads.

Facts (``pipeline.robot.description``, read from the upstream URDF and checked against HRT1's
``gripper_objs/0/open.obj`` mesh, which puts the pads at x ∈ [-0.030, 0.0296] and the housing's
front face at x ≈ -0.033 in ``gripper_link``): each pad's flat contact face spans
``x ∈ FINGER_PAD_X = [-0.029, 0.029]`` and ``z ∈ ±FINGER_HALF_HEIGHT = ±0.01315`` and lies at
``y = ±w/2`` for the opening ``w ∈ [0, 0.1]`` (distance between the faces). The r finger is on
+y, the l finger on -y.

Canonical configuration: fully open, ``w = 0.1``: the largest sphere held between the pads has
radius 0.05 and its centre at the pad centre ``GRIPPER_PAD_CENTER_E = (0, 0, 0)``; the sphere
frame {s} is ``gripper_link`` itself (x approach, y closing). (That sphere would reach 17 mm
into the housing; only the pads carry map points, so the housing does not enter the map.)

Correspondence of sides (DESIGN.md §3 and the synthetic truth): ``gripper_link`` +y points from
the thumb to the index finger, so the thumb side is the l finger (-y, part
``GRIPPER_THUMB_SIDE``) and the index/middle side the r finger (+y, ``GRIPPER_FINGER_SIDE``).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..robot.description import FINGER_HALF_HEIGHT, FINGER_PAD_X
from ..robot.model import GRIPPER_MAX_OPENING, GRIPPER_PAD_CENTER_E
from .ugcs import GRIPPER_FINGER_SIDE, GRIPPER_THUMB_SIDE, UGCSMap, sphere_coords


@dataclasses.dataclass(frozen=True)
class GripperSurface:
    """Pad face points as a template: ``x``, ``z`` (G,) [m] in gripper_link, ``side`` (G,) = ±1
    (the point sits at ``y = side · w / 2``), ``part`` (G,), ``coords`` (G, 2) (λ, φ) taken at
    the canonical opening."""

    x: np.ndarray
    z: np.ndarray
    side: np.ndarray
    part: np.ndarray
    coords: np.ndarray
    canonical_width: float
    centres: int = 0  # the last ``centres`` points are the pad centres (l then r)

    @property
    def num_points(self) -> int:
        return int(self.x.shape[0])

    def points(self, width: float) -> np.ndarray:
        """(G, 3) pad points in gripper_link for the opening ``width`` [m]."""
        return np.stack([self.x, self.side * 0.5 * width, self.z], axis=-1)

    def normals(self) -> np.ndarray:
        """(G, 3) inward normals of the pad faces (pointing at the other pad)."""
        n = np.zeros((self.num_points, 3))
        n[:, 1] = -self.side
        return n

    def as_map(self, width: float | None = None) -> UGCSMap:
        w = self.canonical_width if width is None else float(width)
        return UGCSMap(self.points(w), self.coords.copy(), self.part.copy(),
                       np.ones(self.num_points, dtype=bool))


def fetch_gripper_surface(n_along: int = 9, n_height: int = 4, centres: bool = True) -> GripperSurface:
    """The Fetch pads sampled on an ``n_along`` x ``n_height`` grid per finger (both fingers);
    ``centres``: plus each pad's centre (x = mid-pad, z = 0; the last two points, l then r), the
    partner of the hand's pad contact points (``HandSurfaceConfig.contact_points``)."""
    xs = np.linspace(FINGER_PAD_X[0], FINGER_PAD_X[1], n_along)
    zs = np.linspace(-FINGER_HALF_HEIGHT, FINGER_HALF_HEIGHT, n_height)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    x = np.concatenate([X.ravel(), X.ravel()])
    z = np.concatenate([Z.ravel(), Z.ravel()])
    side = np.concatenate([-np.ones(X.size), np.ones(X.size)])
    if centres:
        xm = 0.5 * (FINGER_PAD_X[0] + FINGER_PAD_X[1])
        x = np.concatenate([x, [xm, xm]])
        z = np.concatenate([z, [0.0, 0.0]])
        side = np.concatenate([side, [-1.0, 1.0]])
    part = np.where(side < 0, GRIPPER_THUMB_SIDE, GRIPPER_FINGER_SIDE).astype(np.int64)
    w0 = float(GRIPPER_MAX_OPENING)
    p = np.stack([x, side * 0.5 * w0, z], axis=-1) - np.asarray(GRIPPER_PAD_CENTER_E)
    return GripperSurface(x, z, side, part, sphere_coords(p), w0, 2 if centres else 0)
