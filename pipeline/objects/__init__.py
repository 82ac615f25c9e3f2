"""Objects: a prompt -> a box -> masks on every frame (DESIGN.md §5).

Backends (:data:`BACKENDS`): ``classical`` (default: GrabCut seeded by depth, optical-flow
tracking; :mod:`.classical`), ``oracle`` (a synthetic scene's truth; :mod:`.oracle`). The
GroundingDINO + SAM2 (transformers) adapter is not written yet (``hf`` names it and refuses).
"""
from __future__ import annotations

from .classical import ClassicalConfig, ClassicalSegmenter
from .types import ObjectTrack, Prompt, iou, mask_box

BACKENDS: dict[str, str] = {
    "classical": "box / click prompt -> GrabCut seeded by depth -> optical-flow tracking (CPU)",
    "hf": "GroundingDINO + SAM2 through transformers (not written yet: refuses with a message)",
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
