"""The embedded default hand backend: MediaPipe hand landmarks, offline, with a tiled search.

The model files are the two that ship inside the ``mediapipe==0.10.21`` wheel
(``modules/palm_detection/palm_detection_full.tflite`` and
``modules/hand_landmark/hand_landmark_full.tflite``; later releases ship none). They are zipped
in memory into the ``.task`` bundle that the Tasks ``HandLandmarker`` reads
(``hand_detector.tflite`` + ``hand_landmarks_detector.tflite``); nothing is downloaded.
Install: ``pip install --no-deps mediapipe==0.10.21 'protobuf<5' attrs`` (DESIGN.md §6).

Hands in robot-view demos are small (25 to 40 px across from 1.5 to 2 m), below what the
palm detector sees in a full 640x480 frame (it looks at 192x192). So a frame is searched

1. whole (large hands, close-ups);
2. in overlapping tiles (``tile`` px, stride ``tile_stride``), each upscaled ``tile_upscale``
   times, plus a middle scale of twice the tile size at 1x;
3. every candidate is confirmed by a second pass on a crop centred on it
   (``confirm_scale`` x its size, upscaled to ``crop_px``), which also gives the final
   landmarks; candidates that do not come back, or come back elsewhere, are dropped (this is
   what keeps false positives out).

Once a hand is found, the next frame first looks in a crop that follows it (same confirmation
crop around the last position); the full tiled search runs again only when that fails.

Handedness: the Tasks landmarker's label is the person's own hand for an unmirrored camera image
(checked on the hand photos and the real robot frames against HaMeR); ``mirrored_input=True``
swaps it for selfie images.

Images larger than ``search_px`` on their long side are tiled on a downscaled copy (the same
tile sizes relative to the frame), then confirmed at full resolution.
"""
from __future__ import annotations

import dataclasses
import io
import logging
import os
import zipfile
from functools import lru_cache

import numpy as np

from ..errors import HRT1Error
from .types import HandObservation, check_rgb

log = logging.getLogger(__name__)

MEDIAPIPE_VERSION = "0.10.21"
_INSTALL_HINT = ("install it with: pip install --no-deps mediapipe==0.10.21 'protobuf<5' attrs "
                 "(later mediapipe releases ship no model files)")


class BackendUnavailable(HRT1Error):
    """A backend's package or model weights are not installed; the message says how to get them."""


@dataclasses.dataclass(frozen=True)
class MediaPipeConfig:
    min_detection: float = 0.5  # palm detector score threshold
    min_presence: float = 0.5  # landmark model's hand-presence threshold
    min_score: float = 0.5  # handedness score floor of a reported hand
    max_hands: int = 2
    full_frame: bool = True  # pass 1: the whole image
    tiled: bool = True  # pass 2: tiles (small hands)
    tile: int = 160  # [px] tile size in the frame
    tile_stride: int = 80  # [px]
    tile_upscale: float = 2.0  # tiles are upscaled by this before detection
    middle_scale: bool = True  # also tiles of 2 x tile at 1x
    confirm_scale: float = 3.0  # confirmation / follow crop = this x the hand's size
    min_crop: int = 96  # [px] smallest confirmation crop in the frame
    crop_px: int = 256  # confirmation crops are resized to this
    confirm_center_px: float = 0.5  # confirmed hand centre within this x its size of the candidate
    follow: bool = True  # follow the last hands with a crop before searching again
    mirrored_input: bool = False  # True for selfie (mirrored) images: swaps the side
    search_px: int = 800  # [px] tile search on a copy downscaled to this long side


@lru_cache(maxsize=1)
def model_bundle() -> bytes:
    """The HandLandmarker ``.task`` bundle, zipped in memory from the models in the wheel."""
    try:
        import mediapipe as mp
    except ImportError as exc:
        raise BackendUnavailable(f"the MediaPipe hand backend needs mediapipe ({exc}); {_INSTALL_HINT}") from None
    root = os.path.join(os.path.dirname(mp.__file__), "modules")
    detector = os.path.join(root, "palm_detection", "palm_detection_full.tflite")
    landmarks = os.path.join(root, "hand_landmark", "hand_landmark_full.tflite")
    for p in (detector, landmarks):
        if not os.path.isfile(p):
            raise BackendUnavailable(f"mediapipe {getattr(mp, '__version__', '?')} has no {p}; {_INSTALL_HINT}")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        z.write(detector, "hand_detector.tflite")
        z.write(landmarks, "hand_landmarks_detector.tflite")
    return buf.getvalue()


@dataclasses.dataclass
class _Raw:
    uv: np.ndarray  # (21, 2) px in the frame
    world: np.ndarray  # (21, 3) m, hand-centred, camera-aligned axes
    label: str  # MediaPipe's handedness label ('Left' / 'Right')
    score: float

    @property
    def centre(self) -> np.ndarray:
        return 0.5 * (self.uv.min(axis=0) + self.uv.max(axis=0))

    @property
    def size(self) -> float:
        return float(max(np.ptp(self.uv[:, 0]), np.ptp(self.uv[:, 1]), 1.0))


def _iou(a: _Raw, b: _Raw) -> float:
    a0, a1 = a.uv.min(0), a.uv.max(0)
    b0, b1 = b.uv.min(0), b.uv.max(0)
    lo, hi = np.maximum(a0, b0), np.minimum(a1, b1)
    inter = float(np.prod(np.clip(hi - lo, 0, None)))
    ua = float(np.prod(np.maximum(a1 - a0, 1))) + float(np.prod(np.maximum(b1 - b0, 1))) - inter
    return inter / max(ua, 1e-9)


class MediaPipeHands:
    """``estimate(rgb, K)``: hands with 2D landmarks and metric 3D shape placed by a size prior
    (depth alignment then fixes the placement: :func:`pipeline.hands.align.align_hand`)."""

    name = "mediapipe"

    def __init__(self, config: MediaPipeConfig | None = None):
        self.config = config or MediaPipeConfig()
        try:
            import mediapipe as mp
            from mediapipe.tasks.python import vision
            from mediapipe.tasks.python.core.base_options import BaseOptions
        except ImportError as exc:
            raise BackendUnavailable(f"the MediaPipe hand backend needs mediapipe ({exc}); {_INSTALL_HINT}") from None
        self._mp = mp
        c = self.config
        opts = vision.HandLandmarkerOptions(
            base_options=BaseOptions(model_asset_buffer=model_bundle()),
            running_mode=vision.RunningMode.IMAGE, num_hands=c.max_hands,
            min_hand_detection_confidence=c.min_detection, min_hand_presence_confidence=c.min_presence,
            min_tracking_confidence=0.5)
        self._landmarker = vision.HandLandmarker.create_from_options(opts)
        self._last: list[_Raw] = []
        self.calls = 0  # detector invocations (for the benchmark)

    # -- low level
    def _run(self, img: np.ndarray, x0: float, y0: float, scale: float) -> list[_Raw]:
        """Detect in ``img`` (a crop of the frame at offset (x0, y0) resized by ``scale``)."""
        self.calls += 1
        h, w = img.shape[:2]
        res = self._landmarker.detect(self._mp.Image(image_format=self._mp.ImageFormat.SRGB,
                                                     data=np.ascontiguousarray(img)))
        out = []
        for lms, wlms, hd in zip(res.hand_landmarks, res.hand_world_landmarks, res.handedness):
            uv = np.array([[p.x * w, p.y * h] for p in lms]) / scale + [x0, y0]
            world = np.array([[p.x, p.y, p.z] for p in wlms])
            out.append(_Raw(uv, world, hd[0].category_name, float(hd[0].score)))
        return out

    def _crop_run(self, rgb: np.ndarray, cx: float, cy: float, side: float, out_px: int) -> list[_Raw]:
        import cv2

        H, W = rgb.shape[:2]
        side = float(min(max(side, 8.0), max(H, W)))
        x0 = int(round(min(max(cx - side / 2, 0), max(W - side, 0))))
        y0 = int(round(min(max(cy - side / 2, 0), max(H - side, 0))))
        x1, y1 = min(x0 + int(round(side)), W), min(y0 + int(round(side)), H)
        crop = rgb[y0:y1, x0:x1]
        if crop.shape[0] < 8 or crop.shape[1] < 8:
            return []
        scale = out_px / max(crop.shape[:2])
        interp = cv2.INTER_CUBIC if scale > 1 else cv2.INTER_AREA
        crop = cv2.resize(crop, (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale))),
                          interpolation=interp)
        return self._run(crop, x0, y0, scale)

    def _search(self, rgb: np.ndarray) -> list[_Raw]:
        import cv2

        c = self.config
        H, W = rgb.shape[:2]
        cands: list[_Raw] = []
        if c.full_frame:
            cands += self._run(rgb, 0, 0, 1.0)
        if c.tiled:
            s = min(1.0, c.search_px / max(H, W))
            if s < 1.0:
                small = cv2.resize(rgb, (round(W * s), round(H * s)), interpolation=cv2.INTER_AREA)
                for r in self._tiles(small):
                    r.uv = r.uv / s
                    cands.append(r)
            else:
                cands += self._tiles(rgb)
        return cands

    def _tiles(self, rgb: np.ndarray) -> list[_Raw]:
        import cv2

        c = self.config
        H, W = rgb.shape[:2]
        cands: list[_Raw] = []
        if True:
            scales = [(c.tile, c.tile_stride, c.tile_upscale)]
            if c.middle_scale:
                scales.append((2 * c.tile, 2 * c.tile_stride, 1.0))
            for size, stride, up in scales:
                if size >= max(H, W):
                    continue
                for y in _starts(H, size, stride):
                    for x in _starts(W, size, stride):
                        tile = rgb[y:y + size, x:x + size]
                        if up != 1.0:
                            tile = cv2.resize(tile, (round(tile.shape[1] * up), round(tile.shape[0] * up)),
                                              interpolation=cv2.INTER_CUBIC)
                        cands += self._run(tile, x, y, up)
        return cands

    def _confirm(self, rgb: np.ndarray, cands: list[_Raw]) -> list[_Raw]:
        c = self.config
        cands = sorted(cands, key=lambda r: -r.score)
        groups: list[_Raw] = []
        for r in cands:
            if all(_iou(r, g) < 0.3 and np.linalg.norm(r.centre - g.centre) > 0.5 * max(r.size, g.size)
                   for g in groups):
                groups.append(r)
        confirmed: list[_Raw] = []
        for g in groups:
            side = max(c.confirm_scale * g.size, c.min_crop)
            again = self._crop_run(rgb, *g.centre, side, c.crop_px)
            near = [a for a in again
                    if np.linalg.norm(a.centre - g.centre) <= c.confirm_center_px * max(g.size, a.size)
                    and a.score >= c.min_score]
            if not near:
                continue
            best = max(near, key=lambda a: a.score)
            if all(_iou(best, k) < 0.3 for k in confirmed):
                confirmed.append(best)
        confirmed.sort(key=lambda r: -r.score)
        return confirmed[: c.max_hands]

    # -- public
    def reset(self) -> None:
        self._last = []

    def detect_raw(self, rgb: np.ndarray, search: bool = True) -> list[_Raw]:
        """Hands in ``rgb``: the followed ones first, then (``search``) the full tiled search;
        with ``search=False`` only a whole-frame pass looks for new hands (cheap)."""
        rgb = check_rgb(rgb)
        c = self.config
        found: list[_Raw] = []
        if c.follow and self._last:
            found = self._confirm(rgb, self._last)
        if len(found) < len(self._last) or not found:
            if search:
                found = self._confirm(rgb, found + self._search(rgb))
            elif c.full_frame:
                found = self._confirm(rgb, found + self._run(rgb, 0, 0, 1.0))
        self._last = found if c.follow else []
        return found

    def estimate(self, rgb: np.ndarray, K: np.ndarray | None = None, search: bool = True) -> list[HandObservation]:
        raws = self.detect_raw(rgb, search)
        out = []
        for r in raws:
            side = {"Left": "left", "Right": "right"}.get(r.label, "")
            if self.config.mirrored_input and side:
                side = "left" if side == "right" else "right"
            obs = HandObservation(keypoints_2d=r.uv, keypoints_3d=None, side=side, score=r.score,
                                  depth_relative=True, source=self.name)
            if K is not None:
                kp3 = place_by_reprojection(r.world, r.uv, np.asarray(K, dtype=np.float64))
                obs.keypoints_3d = kp3
                obs.translation_before = kp3.mean(axis=0)
            else:
                obs.notes.append("no intrinsics: 2D keypoints only")
            out.append(obs)
        return out


def _starts(n: int, size: int, stride: int) -> list[int]:
    if size >= n:
        return [0]
    s = list(range(0, n - size + 1, stride))
    if s[-1] != n - size:
        s.append(n - size)
    return s


def ray_rotation(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The rotation taking the optical axis onto the viewing ray through pixel ``uv``."""
    d = np.array([(uv[0] - K[0, 2]) / K[0, 0], (uv[1] - K[1, 2]) / K[1, 1], 1.0])
    d /= np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, d)
    s, c = np.linalg.norm(v), float(d @ z)
    if s < 1e-12:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)


def place_by_reprojection(shape: np.ndarray, uv: np.ndarray, K: np.ndarray, iters: int = 15) -> np.ndarray:
    """Translate a metric, hand-centred keypoint shape (21, 3) so that it projects onto ``uv``.

    The shape is first turned from the crop's view to the ray through the hand's centre, then a
    translation-only Gauss-Newton fit of the reprojection, started at the depth that the hand's
    3D extent and its 2D extent imply. The depth is only as good as the shape's scale (MediaPipe
    assumes an average hand): depth alignment corrects it.
    """
    uv = np.asarray(uv, dtype=np.float64)
    centre = 0.5 * (uv.min(0) + uv.max(0))
    X = shape @ ray_rotation(K, centre).T
    f = 0.5 * (K[0, 0] + K[1, 1])
    ext3 = max(np.ptp(X[:, 0]), np.ptp(X[:, 1]), 1e-3)
    ext2 = max(np.ptp(uv[:, 0]), np.ptp(uv[:, 1]), 1.0)
    z = f * ext3 / ext2
    t = np.array([(centre[0] - K[0, 2]) / K[0, 0] * z, (centre[1] - K[1, 2]) / K[1, 1] * z, z])
    for _ in range(iters):
        P = X + t
        P[:, 2] = np.maximum(P[:, 2], 0.05)
        r = (P[:, :2] / P[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2] - uv).ravel()
        J = np.zeros((21, 2, 3))
        J[:, 0, 0] = K[0, 0] / P[:, 2]
        J[:, 1, 1] = K[1, 1] / P[:, 2]
        J[:, 0, 2] = -K[0, 0] * P[:, 0] / P[:, 2] ** 2
        J[:, 1, 2] = -K[1, 1] * P[:, 1] / P[:, 2] ** 2
        J = J.reshape(-1, 3)
        dt = np.linalg.lstsq(J, -r, rcond=None)[0]
        t = t + dt
        t[2] = max(t[2], 0.1)
        if np.linalg.norm(dt) < 1e-6:
            break
    return X + t
