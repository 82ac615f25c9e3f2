"""The unified gripper coordinate space (UGCS) of Khargonkar et al., "RobotFingerPrint".

Every grasping hand (the human hand, the Fetch gripper) is reduced to points on the *interior*
of its grasping surface, and every point carries two coordinates ``(λ, φ) ∈ [0, 1]²``: where the
point lies on the largest sphere the hand can hold. Functionally matching regions of different
hands then share coordinates, whatever their size or number of fingers.

The authors publish only a pickle of precomputed coordinates; this module is our own
construction, step by step:

1. **Sphere frame {s}** of a hand in its *canonical* configuration (the one that holds the
   largest sphere), with its origin at the sphere's centre ``c``:

   - ``y_s``: the closing direction, from the thumb-side contact to the finger-side contact
     (on the Fetch: ``gripper_link`` +y, from the l finger to the r finger);
   - ``x_s``: the approach direction, from the palm (knuckles) towards the centre, made
     orthogonal to ``y_s`` (on the Fetch: ``gripper_link`` +x);
   - ``z_s = x_s × y_s``.

   Both hands use the same radius :data:`CANONICAL_RADIUS` = half the Fetch's largest opening,
   so that one (λ, φ) means one place relative to the pads on both.

2. **Coordinates** of a point ``p`` with unit direction ``d = R_csᵀ (p - c) / ‖p - c‖``:

   .. math::

       \\text{lat} = \\arcsin d_z \\in [-\\tfrac{\\pi}{2}, \\tfrac{\\pi}{2}], \\qquad
       \\text{lon} = \\operatorname{atan2}(d_y, d_x) \\in (-\\pi, \\pi], \\qquad
       λ = \\frac{\\text{lat} + \\pi/2}{\\pi}, \\quad φ = \\frac{\\text{lon} + \\pi}{2\\pi}.

   The poles lie on ``±z_s`` (across the finger pads' height), so the regions that matter sit
   on the equator, away from the poles: approach side (lon = 0, φ = ½), finger side
   (lon = +90°, φ = ¾), palm (lon = 180°, φ = 0 or 1), thumb side (lon = -90°, φ = ¼).

3. **Distance** between two coordinates: the haversine great-circle distance on the unit sphere

   .. math::

       \\operatorname{hav}(δ) = \\sin^2\\frac{Δ\\text{lat}}{2}
           + \\cos\\text{lat}_1 \\cos\\text{lat}_2 \\sin^2\\frac{Δ\\text{lon}}{2}, \\qquad
       δ = 2 \\arcsin \\sqrt{\\operatorname{hav}(δ)} \\in [0, \\pi].

   With unit vectors ``u1, u2`` of the two coordinates, ``hav(δ) = (1 - u1·u2) / 2`` exactly;
   :func:`haversine_matrix` uses that identity (one matrix product for all pairs),
   :func:`haversine` the formula above; a test checks that they agree.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from ..robot.description import FINGER_MAX_TRAVEL

#: Radius of the canonical sphere for every hand [m]: half the Fetch's largest pad opening.
CANONICAL_RADIUS = FINGER_MAX_TRAVEL  # 0.05

#: Part labels of surface points (the same numbers in hand and gripper maps).
PART_NAMES: tuple[str, ...] = ("palm", "thumb", "index", "middle", "ring", "pinky",
                               "gripper_thumb_side", "gripper_finger_side")
PALM, THUMB, INDEX, MIDDLE, RING, PINKY, GRIPPER_THUMB_SIDE, GRIPPER_FINGER_SIDE = range(8)


def directions_to_coords(d: np.ndarray) -> np.ndarray:
    """(λ, φ) (..., 2) of unit directions d (..., 3) given in the sphere frame {s}."""
    d = np.asarray(d, dtype=np.float64)
    if d.shape[-1] != 3:
        raise InputError(f"directions: expected shape (..., 3), got {d.shape}")
    lat = np.arcsin(np.clip(d[..., 2], -1.0, 1.0))
    lon = np.arctan2(d[..., 1], d[..., 0])
    return np.stack([(lat + 0.5 * np.pi) / np.pi, (lon + np.pi) / (2.0 * np.pi)], axis=-1)


def coords_to_directions(coords: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 3) in {s} of coordinates (λ, φ) (..., 2); inverse of the above."""
    coords = np.asarray(coords, dtype=np.float64)
    lat = coords[..., 0] * np.pi - 0.5 * np.pi
    lon = coords[..., 1] * 2.0 * np.pi - np.pi
    return np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=-1)


def sphere_coords(points_s: np.ndarray) -> np.ndarray:
    """(λ, φ) of points given in {s} (origin = sphere centre). Points at the centre get NaN."""
    p = np.asarray(points_s, dtype=np.float64)
    n = np.linalg.norm(p, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(n > 1e-9, p / n, np.nan)
    return directions_to_coords(d)


def haversine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Great-circle angle [rad] between coordinates a (..., 2) and b (..., 2) (broadcast)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    lat1, lon1 = a[..., 0] * np.pi - 0.5 * np.pi, a[..., 1] * 2.0 * np.pi
    lat2, lon2 = b[..., 0] * np.pi - 0.5 * np.pi, b[..., 1] * 2.0 * np.pi
    h = np.sin(0.5 * (lat2 - lat1)) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin(0.5 * (lon2 - lon1)) ** 2
    return 2.0 * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))


def haversine_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """All pairwise great-circle angles [rad]: a (..., N, 2), b (..., M, 2) -> (..., N, M).

    Uses ``hav(δ) = (1 - u_a·u_b) / 2`` on the unit vectors of the coordinates: the same number
    as :func:`haversine`, from one (batched) matrix product.
    """
    ua = coords_to_directions(a)
    ub = coords_to_directions(b)
    dot = np.einsum("...nk,...mk->...nm", ua, ub)
    h = np.clip(0.5 * (1.0 - dot), 0.0, 1.0)
    return 2.0 * np.arcsin(np.sqrt(h))


@dataclasses.dataclass(frozen=True)
class UGCSMap:
    """Interior surface points of one hand (or a batch of F frames of it) with their coordinates.

    ``points`` (..., N, 3) [m] in the frame the map was built in (the hand's current pose);
    ``coords`` (..., N, 2) the (λ, φ) of each point; ``part`` (N,) int labels (:data:`PART_NAMES`);
    ``mask`` (..., N) bool: the point lies on the interior surface (faces the canonical sphere)
    in that frame; points outside the mask carry no correspondence.
    """

    points: np.ndarray
    coords: np.ndarray
    part: np.ndarray
    mask: np.ndarray

    @property
    def num_points(self) -> int:
        return int(self.points.shape[-2])
