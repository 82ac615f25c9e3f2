"""A PNG of the UGCS maps, for a person to check that thumb and fingers land where they should.

Three panels, each the (φ, λ) square (φ across, λ up): the hand's interior points coloured by
part, the Fetch pads' points coloured by side, and both with the correspondences the transfer
uses drawn as lines, coloured by the pad they end on. The thumb (red) should sit over the
gripper's thumb-side pad (φ ≈ 0.25, orange) and the index (green) / middle (blue) over the
finger-side pad (φ ≈ 0.75, cyan). The pairing is side-gated (thumb points pair with the
thumb-side pad only, index/middle with the finger side): hand points that may pair with no pad
(palm, ring, pinky) are drawn hollow, and the two fingertip contacts paired with the pad centres
by construction are ringed.
"""
from __future__ import annotations

import cv2
import numpy as np

from .ugcs import PART_NAMES

# RGB per part (palm, thumb, index, middle, ring, pinky, gripper thumb side, gripper finger side)
COLOURS = ((150, 150, 150), (230, 40, 40), (40, 190, 40), (50, 90, 240), (200, 160, 40),
           (170, 60, 200), (255, 150, 0), (0, 210, 230))


def plot_maps(hand_coords, hand_part, gripper_coords, gripper_part, pairs=None, size: int = 360,
              title: str = "", hand_side=None, anchors=()) -> np.ndarray:
    """RGB image (H, 3 size + margins, 3) uint8 of the two maps; ``pairs`` (G,) hand index per
    gripper point (-1: none) draws the correspondences. ``hand_side`` (N,): -1 / +1 / 0 side
    labels of the hand points (0: pairs with no pad, drawn hollow); ``anchors``: hand indices of
    the fixed fingertip contacts (ringed)."""
    hc = np.asarray(hand_coords, dtype=np.float64)
    gc = np.asarray(gripper_coords, dtype=np.float64)
    m, top = 30, 50
    W = 3 * size + 4 * m
    H = size + top + m + 40
    img = np.full((H, W, 3), 255, np.uint8)

    def xy(c, panel):
        x0 = m + panel * (size + m)
        return (round(x0 + c[1] * size), round(top + (1.0 - c[0]) * size))

    for panel, name in enumerate(("hand", "gripper (Fetch pads)", "correspondences")):
        x0 = m + panel * (size + m)
        cv2.rectangle(img, (x0, top), (x0 + size, top + size), (0, 0, 0), 1)
        for q in (0.25, 0.5, 0.75):
            cv2.line(img, (x0 + int(q * size), top), (x0 + int(q * size), top + size), (225, 225, 225), 1)
            cv2.line(img, (x0, top + int(q * size)), (x0 + size, top + int(q * size)), (225, 225, 225), 1)
        cv2.putText(img, name, (x0, top - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, "phi", (x0 + size - 25, top + size + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(img, "lambda", (x0 - 25, top + size + 28), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    ok = np.all(np.isfinite(hc), axis=-1)
    if pairs is not None:
        for j, i in enumerate(np.asarray(pairs)):
            if i >= 0 and ok[i]:
                col = tuple(int(0.6 * c + 0.4 * 255) for c in COLOURS[int(gripper_part[j])])
                cv2.line(img, xy(hc[i], 2), xy(gc[j], 2), col, 1, cv2.LINE_AA)
    gated = np.zeros(len(hc), bool) if hand_side is None else np.asarray(hand_side) == 0
    for i in np.flatnonzero(ok):
        col = COLOURS[int(hand_part[i])]
        for panel in (0, 2):
            cv2.circle(img, xy(hc[i], panel), 2, col, 1 if gated[i] else -1, cv2.LINE_AA)
    for i in anchors:
        if ok[i]:
            for panel in (0, 2):
                cv2.circle(img, xy(hc[i], panel), 6, (0, 0, 0), 1, cv2.LINE_AA)
    for j in range(len(gc)):
        col = COLOURS[int(gripper_part[j])]
        for panel in (1, 2):
            cv2.rectangle(img, tuple(np.subtract(xy(gc[j], panel), 2)), tuple(np.add(xy(gc[j], panel), 2)), col, -1)
    x = m
    for k, name in enumerate(PART_NAMES):
        cv2.circle(img, (x + 5, H - 15), 5, COLOURS[k], -1)
        cv2.putText(img, name, (x + 14, H - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        x += 14 + 8 * len(name) + 14
    if title:
        cv2.putText(img, title, (m, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def plot_frame_maps(hands, frame: int, config=None, gripper=None) -> np.ndarray:
    """The maps of one frame of a :class:`~pipeline.grasp.io.HandTrack`, with correspondences."""
    from .gripper_surface import fetch_gripper_surface
    from .hand_surface import hand_map
    from .trajectory import TransferConfig, hand_sides, pair_points

    config = config or TransferConfig()
    gripper = gripper or fetch_gripper_surface()
    sl = slice(frame, frame + 1)
    verts = hands.vertices[sl] if (config.use_mesh and hands.vertices is not None) else None
    hm = hand_map(hands.keypoints[sl], hands.side[sl], verts, config.hand)
    pairs = pair_points(hm, gripper, config.correspondence)[0]  # the pairs the transfer uses
    part = hm.map.part if hm.map.part.ndim == 1 else hm.map.part[0]
    hc = np.where(hm.map.mask[0][:, None], hm.map.coords[0], np.nan)
    side = hand_sides(part) if config.correspondence.by_side else None
    anchors = np.flatnonzero(hm.anchor) if hm.anchor is not None else ()
    gating = "side-gated" if config.correspondence.by_side else "not side-gated"
    title = (f"frame {frame}: {int(hm.map.mask[0].sum())} interior hand points, "
             f"{int((pairs >= 0).sum())} correspondences ({gating}), aperture {hm.aperture[0] * 100:.1f} cm")
    return plot_maps(hc, part, gripper.coords, gripper.part, pairs, title=title, hand_side=side, anchors=anchors)
