"""Hands: per-frame 3D hands from RGB(-D), aligned to depth (DESIGN.md §5).

Backends (one explicit registry, :data:`BACKENDS`):

- ``mediapipe`` (default): MediaPipe hand landmarks, offline, tiled search for small hands
  (:mod:`.mediapipe_backend`);
- ``hamer``: HaMeR's own output files or the HRT1 authors' processed ones (:mod:`.hamer`);
- ``remote``: any of these served from another (GPU) machine over zenoh: a worker queryable
  and a client backend with the same ``estimate(rgb, K)`` protocol (:mod:`.remote`);
- ``oracle``: a synthetic scene's truth with HaMeR-like noise (:mod:`.oracle`).

Then :func:`align_hand` (the paper's Eq. 1) and :func:`build_track` (temporal handling).
"""
from __future__ import annotations

from .align import AlignConfig, align_hand, occluder_mask, visible_vertex_distance
from .temporal import HandTrackResult, TemporalConfig, build_track
from .types import BONES, KEYPOINT_NAMES, HandEstimator, HandObservation

BACKENDS: dict[str, str] = {
    "mediapipe": "MediaPipe hand landmarks (offline, CPU), tiled search for small hands",
    "hamer": "HaMeR results (files per frame: out/hamer/model/ or hamer_out/)",
    "oracle": "a synthetic scene's true hand with HaMeR-like noise",
    "remote": "any estimator served by a HandsWorker over zenoh (pipeline.hands.remote)",
}
DEFAULT_BACKEND = "mediapipe"

__all__ = [
    "BACKENDS",
    "BONES",
    "DEFAULT_BACKEND",
    "KEYPOINT_NAMES",
    "AlignConfig",
    "HandEstimator",
    "HandObservation",
    "HandTrackResult",
    "TemporalConfig",
    "align_hand",
    "build_track",
    "occluder_mask",
    "visible_vertex_distance",
]
