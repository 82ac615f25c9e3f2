"""Tiles for ``hrt1 show``: colour with masks (+ truth overlays for synthetic scenes) and depth."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.demo_store import Demo
from pipeline.viz import colourise_depth, label, overlay_masks

Overlay = Callable[[np.ndarray, int], np.ndarray]


def loader(scene_root: Path) -> Overlay | None:
    """Overlay of the scene's truth (hand keypoints, gripper axes) if ``truth/`` can be read."""
    try:
        from pipeline.synth.truth import load_truth
    except ImportError:
        return None
    truth_dir = scene_root / "truth"
    if not truth_dir.is_dir():
        return None
    truth = load_truth(truth_dir)
    return truth.draw_overlay


def frame_tiles(demo: Demo, i: int, overlay: Overlay | None, name: str) -> tuple[np.ndarray, np.ndarray]:
    rgb = demo.rgb(i)
    masks = [demo.mask(obj, i) for obj in demo.mask_objects()]
    colour = overlay_masks(rgb, masks)
    if overlay is not None:
        colour = overlay(colour, i)
    depth = colourise_depth(demo.depth_m(i))
    tag = f"{name} {demo.frame_ids[i]}"
    return label(colour, tag), label(depth, f"{tag} depth")
