"""Pictures a person can check: colourised depth, mask and keypoint overlays, contact sheets.

Pure functions from arrays to uint8 RGB images; the CLI and the console write or serve them.
"""
from __future__ import annotations

import cv2
import numpy as np

from .errors import InputError
from .hand_keypoints import BONES

# Distinct colours (RGB) for masks of successive objects.
PALETTE = np.array([(255, 80, 80), (80, 160, 255), (90, 220, 110), (250, 200, 50), (200, 90, 240)], np.uint8)
# MediaPipe hand: bones as (parent, child) keypoint pairs, coloured by finger.
HAND_BONES = BONES
_FINGER_COLOURS = [(255, 255, 255), (255, 120, 0), (255, 230, 0), (0, 220, 0), (0, 160, 255), (220, 0, 255)]


def colourise_depth(depth_m: np.ndarray, near: float | None = None, far: float | None = None) -> np.ndarray:
    """Turbo-coloured depth (RGB uint8); holes (0) are black. Range from the valid pixels."""
    d = np.asarray(depth_m, dtype=np.float32)
    valid = d > 0
    if not valid.any():
        return np.zeros(d.shape + (3,), np.uint8)
    lo = float(np.percentile(d[valid], 1)) if near is None else near
    hi = float(np.percentile(d[valid], 99)) if far is None else far
    u = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((255 * (1 - u)).astype(np.uint8), cv2.COLORMAP_TURBO)
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    img[~valid] = 0
    return img


def overlay_masks(rgb: np.ndarray, masks: list[np.ndarray | None], alpha: float = 0.45) -> np.ndarray:
    """Tint each mask's pixels with its palette colour and draw its outline."""
    out = rgb.copy()
    for k, m in enumerate(masks):
        if m is None or not m.any():
            continue
        colour = PALETTE[k % len(PALETTE)]
        out[m] = ((1 - alpha) * out[m] + alpha * colour).astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, tuple(int(c) for c in colour), 1)
    return out


def draw_hand(rgb: np.ndarray, uv: np.ndarray, radius: int = 3) -> np.ndarray:
    """Draw 21 MediaPipe-order 2D keypoints (pixels) and their bones."""
    uv = np.asarray(uv, dtype=np.float64)
    if uv.shape != (21, 2):
        raise InputError(f"hand keypoints: expected (21, 2) pixels, got {uv.shape}")
    out = np.ascontiguousarray(rgb.copy())
    if not np.all(np.isfinite(uv)):
        return out
    p = np.round(uv).astype(int)
    for a, b in HAND_BONES:
        finger = 0 if a == 0 and b in (5, 17) else (b - 1) // 4 + 1
        cv2.line(out, tuple(p[a]), tuple(p[b]), _FINGER_COLOURS[finger], 2, cv2.LINE_AA)
    for i, q in enumerate(p):
        cv2.circle(out, tuple(q), radius, _FINGER_COLOURS[0 if i == 0 else (i - 1) // 4 + 1], -1, cv2.LINE_AA)
    return out


def project(K: np.ndarray, p_c: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points (..., 3) to pixels (..., 2)."""
    p_c = np.asarray(p_c, dtype=np.float64)
    z = p_c[..., 2:3]
    return (p_c[..., :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def draw_axes(rgb: np.ndarray, K: np.ndarray, T_cx: np.ndarray, length: float = 0.05,
              thickness: int = 2) -> np.ndarray:
    """Draw the x (red), y (green), z (blue) axes of frame {x} given its pose in the camera."""
    out = np.ascontiguousarray(rgb.copy())
    o = T_cx[:3, 3]
    if o[2] <= 0.05:
        return out
    pts = np.vstack([o, o + length * T_cx[:3, :3].T])
    uv = np.round(project(K, pts)).astype(int)
    for k, colour in enumerate([(255, 40, 40), (40, 220, 40), (60, 120, 255)]):
        cv2.line(out, tuple(uv[0]), tuple(uv[k + 1]), colour, thickness, cv2.LINE_AA)
    return out


def label(img: np.ndarray, text: str) -> np.ndarray:
    out = np.ascontiguousarray(img.copy())
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def contact_sheet(tiles: list[np.ndarray], columns: int, tile_width: int = 320) -> np.ndarray:
    """Tiles (RGB uint8, any size) scaled to one width and laid out row by row."""
    if not tiles:
        raise InputError("contact sheet: no tiles")
    scaled = []
    for t in tiles:
        h = int(round(t.shape[0] * tile_width / t.shape[1]))
        scaled.append(cv2.resize(t, (tile_width, h), interpolation=cv2.INTER_AREA))
    th = max(s.shape[0] for s in scaled)
    rows = (len(scaled) + columns - 1) // columns
    sheet = np.full((rows * th, columns * tile_width, 3), 30, np.uint8)
    for k, s in enumerate(scaled):
        r, c = divmod(k, columns)
        sheet[r * th:r * th + s.shape[0], c * tile_width:(c + 1) * tile_width] = s
    return sheet
