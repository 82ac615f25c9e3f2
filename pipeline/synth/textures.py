"""Procedural, seeded textures rich enough for SIFT / ORB matching.

Every texture is drawn from a ``numpy.random.Generator`` with OpenCV drawing calls and resizes
(deterministic), as float32 RGB in [0, 1]. Object textures combine multi-scale value noise, random
coloured shapes (rectangles, circles, polygons, lines) and text-like strokes (Hershey fonts), so
that every face of an object has distinct corners and blobs at several scales.

A :class:`Material` says how a primitive maps its surface to the texture (see
``raycast.local_uv``): ``atlas`` gives each face of a box its own tile (3 x 2 tiles; cylinders:
side in the upper 3/4, caps in the lowest quarter), ``metric`` wraps the texture every
``metres_per_texture`` metres (floors, walls, table tops, boards).
"""
from __future__ import annotations

import dataclasses
import string
from typing import Literal

import cv2
import numpy as np


@dataclasses.dataclass
class Material:
    texture: np.ndarray  # (H, W, 3) float32 RGB in [0, 1]; (1, 1, 3) = a plain colour
    uv_mode: Literal["atlas", "metric"] = "atlas"
    metres_per_texture: float = 1.0  # [m] period of a metric texture
    ir_dark: bool = False  # absorbs the depth camera's IR pattern (more holes)

    @staticmethod
    def plain(rgb) -> Material:
        return Material(np.asarray(rgb, np.float32).reshape(1, 1, 3))

    def level(self, k: int) -> np.ndarray:
        """Mip-map level k (each level Gaussian-filtered and halved; level 0 is ``texture``)."""
        levels = self.__dict__.setdefault("_levels", [self.texture])
        while len(levels) <= k and min(levels[-1].shape[:2]) >= 16:
            levels.append(cv2.pyrDown(levels[-1]))
        return levels[min(k, len(levels) - 1)]


# ----------------------------------------------------------------------------- building blocks

def value_noise(rng: np.random.Generator, h: int, w: int, octaves: int = 5, base: int = 4,
                persistence: float = 0.55) -> np.ndarray:
    """Multi-scale value noise in [0, 1], (h, w) float32; tileable (periodic in x and y).

    Each octave is a random (g, g) grid, wrapped and upsampled bicubically.
    """
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for k in range(octaves):
        g = base * 2**k
        grid = rng.random((g, g)).astype(np.float32)
        cy, cx = -(-h // g), -(-w // g)
        big = cv2.resize(np.pad(grid, 2, mode="wrap"), ((g + 4) * cx, (g + 4) * cy),
                         interpolation=cv2.INTER_CUBIC)
        tile = big[2 * cy:(g + 2) * cy, 2 * cx:(g + 2) * cx]
        if tile.shape != (h, w):
            tile = cv2.resize(tile, (w, h), interpolation=cv2.INTER_LINEAR)
        out += amp * tile
        total += amp
        amp *= persistence
    out /= total
    lo, hi = np.percentile(out, [1, 99])
    return np.clip((out - lo) / max(hi - lo, 1e-6), 0, 1)


def _offsets(img: np.ndarray, wrap: bool):
    h, w = img.shape[:2]
    if not wrap:
        return [(0, 0)]
    return [(dx, dy) for dx in (-w, 0, w) for dy in (-h, 0, h)]


def _rand_colour(rng: np.random.Generator, lo: float = 0.0, hi: float = 1.0) -> tuple[float, float, float]:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(90, 255), rng.uniform(255 * lo, 255 * hi)]]], np.uint8)
    bgr = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return tuple(int(c) for c in bgr)


def _draw_shapes(img: np.ndarray, rng: np.random.Generator, count: int, scale: float,
                 value_range=(0.15, 1.0), wrap: bool = False) -> None:
    h, w = img.shape[:2]
    offs = _offsets(img, wrap)
    for _ in range(count):
        colour = _rand_colour(rng, *value_range)
        kind = rng.integers(0, 5)
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        size = int(max(2, rng.uniform(0.02, 0.12) * scale))
        if kind == 2:
            n = int(rng.integers(3, 7))
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            rad = rng.uniform(0.4, 1.0, n) * size
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
        elif kind == 3:
            x2, y2 = cx + int(rng.normal(0, size * 2)), cy + int(rng.normal(0, size * 2))
            th = int(rng.integers(1, 4))
        elif kind == 4:
            th = int(rng.integers(1, 4))
        for dx, dy in offs:
            if kind == 0:
                cv2.rectangle(img, (cx + dx - size, cy + dy - size // 2), (cx + dx + size, cy + dy + size // 2),
                              colour, -1)
            elif kind == 1:
                cv2.circle(img, (cx + dx, cy + dy), size, colour, -1, lineType=cv2.LINE_AA)
            elif kind == 2:
                cv2.fillPoly(img, [pts + np.array([dx, dy], np.int32)], colour, lineType=cv2.LINE_AA)
            elif kind == 3:
                cv2.line(img, (cx + dx, cy + dy), (x2 + dx, y2 + dy), colour, th, lineType=cv2.LINE_AA)
            else:
                cv2.circle(img, (cx + dx, cy + dy), size, colour, th, lineType=cv2.LINE_AA)


def _draw_text(img: np.ndarray, rng: np.random.Generator, lines: int, scale: float,
               colour_range=(0.15, 0.45), wrap: bool = False) -> None:
    h, w = img.shape[:2]
    fonts = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
             cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_SCRIPT_SIMPLEX]
    letters = string.ascii_uppercase + string.ascii_lowercase + string.digits
    offs = _offsets(img, wrap)
    for _ in range(lines):
        n = int(rng.integers(3, 10))
        text = "".join(letters[int(i)] for i in rng.integers(0, len(letters), n))
        font = fonts[int(rng.integers(0, len(fonts)))]
        fs = float(rng.uniform(0.25, 0.9)) * scale / 256.0 * 2.0
        th = max(1, round(fs * 2))
        org = (int(rng.integers(0, max(1, w - 20))), int(rng.integers(12, h)))
        colour = _rand_colour(rng, *colour_range)
        for dx, dy in offs:
            cv2.putText(img, text, (org[0] + dx, org[1] + dy), font, fs, colour, th, cv2.LINE_AA)


def _to_float_rgb(bgr_u8: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(cv2.cvtColor(bgr_u8, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0)


# ----------------------------------------------------------------------------- textures

def object_texture(rng: np.random.Generator, h: int = 384, w: int = 512, base_rgb=None,
                   density: float = 1.0) -> np.ndarray:
    """A packaging-like texture: tinted noise, coloured shapes, label bands and text strokes.

    ``density`` > 1 packs proportionally more, smaller marks (for large surfaces).
    """
    base = np.asarray(base_rgb if base_rgb is not None else rng.uniform(0.35, 0.95, 3), np.float32)
    noise = value_noise(rng, h, w, octaves=6, base=3)
    tint = (0.75 + 0.35 * noise)[..., None] * base[None, None, ::-1]  # BGR
    img = np.clip(tint * 255, 0, 255).astype(np.uint8)
    scale = min(h, w) / density
    n = density**2
    _draw_shapes(img, rng, count=int(rng.integers(28, 45) * n), scale=scale * 1.6)
    for _ in range(int(rng.integers(2, 4) * density)):  # label bands with text on them
        bh = int(rng.integers(18, 50) / density) + 8
        y0 = int(rng.integers(0, h - bh))
        cv2.rectangle(img, (0, y0), (w, y0 + bh), _rand_colour(rng, 0.7, 1.0), -1)
        band = img[y0:y0 + bh]
        _draw_text(band, rng, lines=int(3 * density), scale=scale * 0.6)
    _draw_text(img, rng, lines=int(rng.integers(10, 18) * n), scale=scale)
    _draw_shapes(img, rng, count=int(rng.integers(20, 30) * n), scale=scale * 0.5)
    return _to_float_rgb(cv2.GaussianBlur(img, (3, 3), 0.6))


def wood_texture(rng: np.random.Generator, h: int = 512, w: int = 512, base_rgb=(0.62, 0.45, 0.30),
                 marks: float = 1.0, grain_contrast: float = 0.28) -> np.ndarray:
    """Wood grain: warped stripes, knots, marks and a few stamped letters (tileable).

    ``marks`` scales the number of stains, stickers and letters; a low ``grain_contrast`` (painted
    or lacquered wood) leaves the marks as the distinctive features.
    """
    yy = np.mgrid[0:h, 0:w][0].astype(np.float32)
    warp = value_noise(rng, h, w, octaves=4, base=2) * 0.12 * h
    stripes = int(rng.integers(6, 10))  # whole number of periods: tileable
    grain = 0.5 + 0.5 * np.sin((yy + warp) * (2 * np.pi * stripes / h))
    grain = grain ** 3  # thin dark late-wood rings, wide early wood
    streak = value_noise(rng, h, w, octaves=3, base=8)
    v = 0.95 - grain_contrast * grain + 0.12 * (streak - 0.5)
    img = np.clip(v[..., None] * np.asarray(base_rgb, np.float32)[None, None, ::-1] * 255, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(4, 8))):  # knots
        c = (int(rng.integers(20, w - 20)), int(rng.integers(20, h - 20)))
        ax = (int(rng.integers(6, 18)), int(rng.integers(3, 8)))
        cv2.ellipse(img, c, ax, 0, 0, 360, _scale_bgr(base_rgb, 0.55), -1, cv2.LINE_AA)
        cv2.ellipse(img, c, (ax[0] + 4, ax[1] + 3), 0, 0, 360, _scale_bgr(base_rgb, 0.7), 1, cv2.LINE_AA)
    _draw_shapes(img, rng, count=int(18 * marks), scale=min(h, w) * 0.3, value_range=(0.3, 0.8), wrap=True)
    _draw_text(img, rng, lines=int(5 * marks), scale=min(h, w) * 0.5, colour_range=(0.2, 0.45), wrap=True)
    return _to_float_rgb(img)


def floor_texture(rng: np.random.Generator, h: int = 512, w: int = 512) -> np.ndarray:
    """Tiles with grout lines and speckle."""
    base = rng.uniform(0.5, 0.65) * (1.0 + rng.uniform(-0.08, 0.08, 3))  # greyish
    noise = value_noise(rng, h, w, octaves=6, base=4)
    img = np.clip((0.7 + 0.45 * noise)[..., None] * base[None, None, ::-1] * 255, 0, 255).astype(np.uint8)
    n = int(rng.integers(4, 7))
    for k in range(n):
        for j in range(n):
            if rng.random() < 0.35:
                x0, y0 = k * w // n, j * h // n
                tone = img[y0:y0 + h // n, x0:x0 + w // n].astype(np.float32) * rng.uniform(0.75, 1.2, 3)
                img[y0:y0 + h // n, x0:x0 + w // n] = np.clip(tone, 0, 255).astype(np.uint8)
    for k in range(n + 1):
        cv2.line(img, (k * w // n, 0), (k * w // n, h), (60, 60, 60), 3)
        cv2.line(img, (0, k * h // n), (w, k * h // n), (60, 60, 60), 3)
    _draw_shapes(img, rng, count=40, scale=min(h, w) * 0.2, value_range=(0.3, 0.8), wrap=True)
    return _to_float_rgb(img)


def wall_texture(rng: np.random.Generator, h: int = 512, w: int = 512) -> np.ndarray:
    """Plaster with posters and frames (features on the background as in a lab)."""
    base = rng.uniform(0.7, 0.9, 3)
    noise = value_noise(rng, h, w, octaves=6, base=4)
    img = np.clip((0.85 + 0.2 * noise)[..., None] * base[None, None, ::-1] * 255, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(3, 6))):
        pw, ph = int(rng.integers(50, 140)), int(rng.integers(60, 160))
        x0, y0 = int(rng.integers(0, w - pw)), int(rng.integers(0, h - ph))
        poster = img[y0:y0 + ph, x0:x0 + pw]
        poster[:] = np.array(_rand_colour(rng, 0.5, 1.0), np.uint8)
        _draw_shapes(poster, rng, count=12, scale=min(pw, ph) * 2)
        _draw_text(poster, rng, lines=4, scale=min(pw, ph) * 1.5)
        cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), (40, 40, 40), 2)
    return _to_float_rgb(img)


def skin_texture(rng: np.random.Generator, h: int = 64, w: int = 64, base_rgb=(0.86, 0.64, 0.52)) -> np.ndarray:
    """Skin: a plain tone with a mild low-frequency variation."""
    noise = value_noise(rng, h, w, octaves=3, base=2)
    return (np.asarray(base_rgb, np.float32)[None, None] * (0.93 + 0.1 * noise)[..., None]).astype(np.float32)


def cloth_texture(rng: np.random.Generator, h: int = 128, w: int = 128, base_rgb=(0.2, 0.3, 0.55)) -> np.ndarray:
    """A sleeve: woven stripes."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    weave = 0.9 + 0.1 * np.sin(xx * 0.9) * np.sin(yy * 0.9)
    noise = value_noise(rng, h, w, octaves=4, base=4)
    v = weave * (0.85 + 0.25 * noise)
    return (np.asarray(base_rgb, np.float32)[None, None] * v[..., None]).astype(np.float32)


def _scale_bgr(rgb, s: float) -> tuple[int, int, int]:
    r, g, b = (np.asarray(rgb) * s * 255).astype(int)
    return int(b), int(g), int(r)
