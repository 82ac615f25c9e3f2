"""Objects: a prompt -> a box -> masks on every frame (DESIGN.md §5).

Backends (:data:`BACKENDS`): ``classical`` (default: GrabCut seeded by depth, optical-flow
tracking; :mod:`.classical`), ``oracle`` (a synthetic scene's truth; :mod:`.oracle`). The
``hf``: GroundingDINO + SAM2 through transformers (:mod:`.hf`, imported on use).
"""
from __future__ import annotations

from .classical import ClassicalConfig, ClassicalSegmenter
from .types import ObjectTrack, Prompt, iou, mask_box

BACKENDS: dict[str, str] = {
    "classical": "box / click prompt -> GrabCut seeded by depth -> optical-flow tracking (CPU)",
    "hf": "GroundingDINO (text -> box) + SAM2 (box -> masks) through transformers, local weights",
    "oracle": "a synthetic scene's true masks",
}
DEFAULT_BACKEND = "classical"

__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "ClassicalConfig",
    "ClassicalSegmenter",
    "ObjectTrack",
    "Prompt",
    "iou",
    "mask_box",
]
