"""The hand contract (DESIGN.md §5): what every hand backend returns for one frame.

Keypoints are in MediaPipe's 21-joint order (= OpenPose's = MANO/HaMeR's), defined once in
:mod:`pipeline.hand_keypoints`.

Coordinates: ``keypoints_3d`` / ``vertices`` in the camera optical frame {c} (x right, y down,
z forward) in metres; ``keypoints_2d`` in pixels (u right, v down, pixel centres integer).
"""
from __future__ import annotations

import dataclasses
from typing import Literal, Protocol

import numpy as np

from ..errors import InputError
from ..hand_keypoints import BONES, KEYPOINT_NAMES, NUM_KEYPOINTS, PALM  # noqa: F401 (re-exported)

Side = Literal["right", "left", ""]


@dataclasses.dataclass
class HandObservation:
    """One hand in one frame.

    ``keypoints_3d`` (21, 3) [m] camera frame (after depth alignment when ``aligned``);
    ``keypoints_2d`` (21, 2) [px]; ``side`` 'right' / 'left' (of the person, not mirrored);
    ``score`` in [0, 1]; ``vertices`` (V, 3) [m] and ``faces`` (T, 3) for mesh hands (HaMeR);
    ``translation_before`` / ``translation_after`` (3,) [m]: the hand's placement (the mean of
    its keypoints) before and after depth alignment; ``depth_relative``: True when the backend's
    z is only relative (MediaPipe) and the placement came from a size prior; ``notes``: what
    went wrong or was assumed (e.g. "no depth: 2D only").
    """

    keypoints_2d: np.ndarray
    keypoints_3d: np.ndarray | None
    side: Side
    score: float
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    translation_before: np.ndarray | None = None
    translation_after: np.ndarray | None = None
    aligned: bool = False
    depth_relative: bool = False
    source: str = ""
    notes: list[str] = dataclasses.field(default_factory=list)
    alignment: dict = dataclasses.field(default_factory=dict)  # statistics of the Eq. 1 solve

    def __post_init__(self):
        kp2 = np.asarray(self.keypoints_2d, dtype=np.float64)
        if kp2.shape != (NUM_KEYPOINTS, 2):
            raise InputError(f"HandObservation.keypoints_2d: expected (21, 2) px, got {kp2.shape}")
        self.keypoints_2d = kp2
        if self.keypoints_3d is not None:
            kp3 = np.asarray(self.keypoints_3d, dtype=np.float64)
            if kp3.shape != (NUM_KEYPOINTS, 3):
                raise InputError(f"HandObservation.keypoints_3d: expected (21, 3) m, got {kp3.shape}")
            self.keypoints_3d = kp3
        if self.vertices is not None:
            v = np.asarray(self.vertices, dtype=np.float64)
            if v.ndim != 2 or v.shape[1] != 3:
                raise InputError(f"HandObservation.vertices: expected (V, 3) m, got {v.shape}")
            self.vertices = v
        if self.side not in ("right", "left", ""):
            raise InputError(f"HandObservation.side: 'right', 'left' or '', got {self.side!r}")
        self.score = float(self.score)

    @property
    def box(self) -> tuple[float, float, float, float]:
        """(u0, v0, u1, v1) of the 2D keypoints [px]."""
        lo, hi = self.keypoints_2d.min(axis=0), self.keypoints_2d.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @property
    def size_px(self) -> float:
        u0, v0, u1, v1 = self.box
        return float(max(u1 - u0, v1 - v0))

    def to_json(self) -> dict:
        def arr(a):
            return None if a is None else np.round(np.asarray(a, dtype=np.float64), 6).tolist()

        return {"side": self.side, "score": round(self.score, 4), "keypoints_2d": arr(self.keypoints_2d),
                "keypoints_3d": arr(self.keypoints_3d), "translation_before": arr(self.translation_before),
                "translation_after": arr(self.translation_after), "aligned": self.aligned,
                "source": self.source, "notes": list(self.notes)}


class HandEstimator(Protocol):
    """A hand backend: ``estimate(rgb, K) -> [HandObservation]`` (DESIGN.md §5).

    ``rgb`` is (H, W, 3) uint8 RGB, ``K`` the 3x3 intrinsics or None (2D only). Backends that
    follow a hand from frame to frame keep that state between calls; ``reset()`` forgets it.
    """

    name: str

    def estimate(self, rgb: np.ndarray, K: np.ndarray | None = None) -> list[HandObservation]: ...

    def reset(self) -> None: ...


def check_rgb(rgb) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise InputError(f"expected an (H, W, 3) uint8 RGB image, got {a.shape} {a.dtype}")
    return np.ascontiguousarray(a)
