"""The object contract (DESIGN.md §5): ``detect(rgb, prompt) -> box`` and ``track(frames, box) -> masks``.

A prompt is what the operator gives for one object: a box (x0, y0, x1, y1) [px, inclusive-
exclusive], a click (u, v) [px], or a text (for GroundingDINO). Masks are (H, W) bool.
"""
from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from ..errors import InputError


@dataclasses.dataclass(frozen=True)
class Prompt:
    """One object's prompt: ``box`` (x0, y0, x1, y1) px, ``point`` (u, v) px, and/or ``text``."""

    box: tuple[float, float, float, float] | None = None
    point: tuple[float, float] | None = None
    text: str | None = None

    def __post_init__(self):
        if self.box is None and self.point is None and not self.text:
            raise InputError("Prompt: give a box (x0, y0, x1, y1), a point (u, v) or a text")
        if self.box is not None:
            b = tuple(float(v) for v in self.box)
            if len(b) != 4 or not all(np.isfinite(b)) or b[2] <= b[0] or b[3] <= b[1]:
                raise InputError(f"Prompt.box: expected (x0, y0, x1, y1) with x1 > x0, y1 > y0, got {self.box}")
            object.__setattr__(self, "box", b)
        if self.point is not None:
            p = tuple(float(v) for v in self.point)
            if len(p) != 2 or not all(np.isfinite(p)):
                raise InputError(f"Prompt.point: expected (u, v), got {self.point}")
            object.__setattr__(self, "point", p)

    @classmethod
    def parse(cls, value) -> Prompt:
        """From meta.json / the CLI: ``[x0, y0, x1, y1]``, ``[u, v]``, ``"x0,y0,x1,y1"``,
        ``{"box": [...]}`` / ``{"point": [...]}`` / ``{"text": ...}``, or a plain text."""
        if isinstance(value, Prompt):
            return value
        if isinstance(value, dict):
            return cls(box=value.get("box"), point=value.get("point"), text=value.get("text"))
        if isinstance(value, str):
            parts = [p for p in value.replace(" ", ",").split(",") if p]
            try:
                nums = [float(p) for p in parts]
            except ValueError:
                return cls(text=value)
            value = nums
        vals = list(value)
        if len(vals) == 4:
            return cls(box=tuple(vals))
        if len(vals) == 2:
            return cls(point=tuple(vals))
        raise InputError(f"prompt: expected a box (4 numbers), a point (2 numbers) or a text, got {value!r}")

    def outside(self, shape: tuple[int, int]) -> str | None:
        """Why the prompt is outside an (H, W) image, or None when it is inside."""
        H, W = shape
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            if x1 <= 0 or y1 <= 0 or x0 >= W or y0 >= H:
                return f"box {list(self.box)} lies outside the {W}x{H} image"
        if self.point is not None:
            u, v = self.point
            if not (0 <= u < W and 0 <= v < H):
                return f"point {list(self.point)} lies outside the {W}x{H} image"
        return None

    def box_in_image(self, shape: tuple[int, int]) -> tuple[float, float, float, float] | None:
        """The box prompt clipped to an (H, W) image (None for other prompts).

        Raises InputError when the prompt lies outside the image: every backend's ``detect``
        starts with this check.
        """
        why = self.outside(shape)
        if why:
            raise InputError(f"prompt outside the image: {why}")
        if self.box is None:
            return None
        H, W = shape
        x0, y0, x1, y1 = self.box
        return max(x0, 0.0), max(y0, 0.0), min(x1, float(W)), min(y1, float(H))

    def to_json(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


@dataclasses.dataclass
class ObjectTrack:
    """One object's masks over a video: ``masks[i]`` (H, W) bool or None where there is none,
    ``scores[i]`` in [0, 1] (0 = no mask), ``messages[i]`` what went wrong at frame i ('' if nothing)."""

    name: str
    masks: list[np.ndarray | None]
    scores: np.ndarray
    messages: list[str]
    box: tuple[float, float, float, float] | None = None  # the first frame's box
    backend: str = ""

    @property
    def num_frames(self) -> int:
        return len(self.masks)


class ObjectBackend(Protocol):
    name: str

    def detect(self, rgb: np.ndarray, prompt: Prompt, depth_m: np.ndarray | None = None) -> tuple[float, float, float, float]: ...

    def segment(self, rgb: np.ndarray, box, depth_m: np.ndarray | None = None) -> np.ndarray: ...


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.logical_and(a, b).sum()
    union = np.logical_or(a, b).sum()
    return float(inter / union) if union else 1.0
