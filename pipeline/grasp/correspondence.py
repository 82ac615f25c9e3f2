"""Correspondences between a hand map and the gripper map: mutual nearest neighbours in UGCS.

For every frame, with ``δ(i, j)`` the haversine distance (:func:`~pipeline.grasp.ugcs.haversine_matrix`)
between hand point ``i`` (interior points only) and gripper point ``j``:

.. math::

    i^*(j) = \\arg\\min_i δ(i, j), \\qquad j^*(i) = \\arg\\min_j δ(i, j), \\qquad
    (i, j) \\text{ corresponds} \\iff i = i^*(j) \\wedge j = j^*(i) \\wedge δ(i, j) \\le δ_{max}.

With ``hand_side`` / ``gripper_side`` given (-1 thumb side, +1 finger side, 0 neither), only
points of the same side may pair (``δ`` is taken as infinite otherwise): the l pad's points pair
with thumb points only, the r pad's with index / middle points only. Without it a middle-finger
point curled into the palm can be the nearest neighbour of an r-pad point in UGCS although it is
2 to 3 cm from any contact.

Each gripper point has at most one partner, so a frame's correspondences are one index per
gripper point (``-1``: none): a fixed-size (F, G) array that batches over frames.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from .ugcs import coords_to_directions, haversine


@dataclasses.dataclass(frozen=True)
class CorrespondenceConfig:
    max_angle_deg: float = 20.0  # [deg] δ_max: pairs further apart on the unit sphere are dropped
    min_pairs_per_side: int = 3  # fewer pairs on either pad: the frame is marked
    by_side: bool = True  # l pad <-> thumb points only, r pad <-> index / middle points only
    # pad model: a hand point enters the fit as its bone point and its pad point moves out by the
    # finger's radius (a round finger touches a flat pad along a line one radius from its axis;
    # skin points around the contact lie behind the pad and pushed the fit ~4 mm too wide)
    bone_offset: bool = False
    # [m] weight of a pair: exp(-d^2 / 2 sigma^2), d = the hand point's distance to its side's
    # contact (the pads hold the object at the fingertip pulp, not along the whole finger); 0: off
    contact_sigma: float = 0.012
    anchor_weight: float = 8.0  # weight of a pair whose hand point is a pad contact (others <= 1)

    def __post_init__(self):
        if not 0.0 < self.max_angle_deg <= 180.0:
            raise InputError(f"CorrespondenceConfig.max_angle_deg must be in (0, 180], got {self.max_angle_deg}")


@dataclasses.dataclass(frozen=True)
class Correspondences:
    """``hand_index`` (F, G) int: the hand point paired with gripper point j (-1: none);
    ``angle`` (F, G) [rad] their haversine distance (NaN where unpaired)."""

    hand_index: np.ndarray
    angle: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.hand_index >= 0

    def count(self) -> np.ndarray:
        return self.valid.sum(axis=-1)


def mutual_nearest(hand_coords: np.ndarray, hand_mask: np.ndarray, gripper_coords: np.ndarray,
                   config: CorrespondenceConfig = CorrespondenceConfig(),
                   hand_side: np.ndarray | None = None, gripper_side: np.ndarray | None = None) -> Correspondences:
    """Mutual nearest neighbours between hand (F, N, 2) [mask (F, N)] and gripper (G, 2) coordinates.

    ``hand_side`` (N,) or (F, N) and ``gripper_side`` (G,): optional side labels (module doc).
    """
    hc = np.asarray(hand_coords, dtype=np.float64)
    gc = np.asarray(gripper_coords, dtype=np.float64)
    if hc.ndim == 2:
        hc, hand_mask = hc[None], np.asarray(hand_mask)[None]
    if hc.ndim != 3 or hc.shape[-1] != 2 or gc.ndim != 2 or gc.shape[-1] != 2:
        raise InputError(f"coordinates: expected (F, N, 2) and (G, 2), got {hc.shape} and {gc.shape}")
    mask = np.asarray(hand_mask, dtype=bool) & np.all(np.isfinite(hc), axis=-1)
    hc = np.where(mask[..., None], hc, 0.5)
    # argmin of δ = argmax of u_h · u_g (δ is monotone in it): one float32 matrix product
    uh = coords_to_directions(hc).astype(np.float32)
    ug = coords_to_directions(gc).astype(np.float32)
    S = uh @ ug.T  # (F, N, G)
    S[~mask] = -2.0
    if hand_side is not None and gripper_side is not None:
        hs = np.broadcast_to(np.asarray(hand_side), mask.shape)
        gs = np.asarray(gripper_side)
        S[(hs[..., None] != np.sign(gs)[None, None]) | (hs[..., None] == 0)] = -2.0
    F, _, G = S.shape
    i_star = np.argmax(S, axis=1)  # (F, G)
    j_star = np.argmax(S, axis=2)  # (F, N)
    f = np.arange(F)[:, None]
    back = j_star[f, i_star]  # (F, G)
    ang = haversine(hc[f, i_star], gc[None])  # the haversine distance of the chosen pairs
    ok = (back == np.arange(G)[None]) & (ang <= np.radians(config.max_angle_deg)) & mask[f, i_star]
    ok &= S[f, i_star, np.arange(G)[None]] > -1.5
    return Correspondences(np.where(ok, i_star, -1), np.where(ok, ang, np.nan))
