"""Frames and masks of one object from demo-layout folders (DESIGN.md §4), and frame selection.

Frame selection (the paper's M = 10 demo and N = 5 live frames):

- demo: ``M`` frames spread evenly over the frames *before* the grasp frame of meta.json (the
  object rests there; spreading them keeps the demonstrator's approaching hand from covering
  the object in all of them), or the first ``M`` frames when there is no grasp frame;
- live: the first ``N`` frames.

Masks come from ``<folder>/out/masks/<object>/NNNNNN.png``. The object may be named by its
name or by its role in meta.json (``manipulated`` / ``secondary``). Each frame's camera pose
in the set's reference camera is T_ref_c = (T_bc^ref)⁻¹ · T_bc^k from ``pose/``, so a camera
that moved between frames is accounted for (identity for the static head camera).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import DemoFormatError
from ..geometry import invert
from .types import AlignmentError, FailureReason, RGBDFrame


@dataclasses.dataclass(frozen=True)
class ObjectFrames:
    """One object's frames of one folder: ``frames`` and ``masks`` (bool (H, W)), the frame
    ``indices`` used, the reference camera's ``T_bc`` and the folder's intrinsics ``K``."""

    frames: tuple[RGBDFrame, ...]
    masks: tuple[np.ndarray, ...]
    indices: tuple[int, ...]
    T_bc_ref: np.ndarray
    K: np.ndarray


def resolve_object(demo, name: str) -> str:
    """An object name, given its name or its role (``manipulated`` / ``secondary``)."""
    objs = demo.meta.objects
    if objs.get(name):
        return str(objs[name])
    return name


def select_demo_frames(demo, M: int, explicit: Sequence[int] | None = None) -> list[int]:
    """The demo frames to align on (module docstring)."""
    if explicit:
        return _check_indices(demo, explicit, "demo")
    g = demo.meta.grasp_frame
    if g is None:
        return list(range(min(M, demo.num_frames)))
    last = max(g - 1, 0)
    return sorted({round(float(x)) for x in np.linspace(0, last, min(M, last + 1))})


def select_live_frames(live, N: int, explicit: Sequence[int] | None = None) -> list[int]:
    if explicit:
        return _check_indices(live, explicit, "live")
    return list(range(min(N, live.num_frames)))


def _check_indices(folder, idx: Sequence[int], part: str) -> list[int]:
    out = []
    for i in idx:
        if not 0 <= int(i) < folder.num_frames:
            raise AlignmentError(FailureReason.BAD_INPUT,
                                 f"{part} frame {i} does not exist ({folder.root} has frames 0..{folder.num_frames - 1})")
        out.append(int(i))
    return out


def parse_frames(spec: str | None) -> list[int] | None:
    """'0,3,5' or '0-9' or '0-9:2' -> frame indices; None or '' -> None."""
    if not spec:
        return None
    out: list[int] = []
    try:
        for part in spec.split(","):
            part = part.strip()
            if not part:
                continue
            step = 1
            if ":" in part:
                part, s = part.split(":")
                step = int(s)
            if "-" in part:
                a, b = part.split("-")
                out.extend(range(int(a), int(b) + 1, step))
            else:
                out.append(int(part))
    except ValueError:
        raise AlignmentError(FailureReason.BAD_INPUT,
                             f"frame list {spec!r}: expected e.g. '0,3,5', '0-9' or '0-40:4'") from None
    return out


def load_object_frames(folder, obj: str, indices: Sequence[int], part: str) -> ObjectFrames:
    """Frames, masks and camera poses of ``obj`` in an opened demo-layout folder."""
    mask_dir = folder.mask_dir(obj)
    if not mask_dir.is_dir():
        prompt = ""
        for role, name in folder.meta.objects.items():
            if name == obj:
                prompt = f" (meta.json names it as the {role} object)"
        known = folder.mask_objects()
        raise AlignmentError(
            FailureReason.BAD_INPUT,
            f"no masks for it in the {part} folder: {mask_dir} is missing{prompt}; run 'hrt1 understand "
            f"{folder.root}' to segment it from its prompt, or put masks there"
            + (f" (masks exist for: {', '.join(known)})" if known else ""), obj)
    frames, masks = [], []
    T_bc_ref = None
    for i in indices:
        try:
            rgb = folder.rgb(i)
            depth = folder.depth_m(i)
            T_bc = folder.T_bc(i)
            m = folder.mask(obj, i)
        except DemoFormatError as exc:
            raise AlignmentError(FailureReason.BAD_INPUT, f"{part} frame {i}: {exc}", obj) from None
        if m is None:
            m = np.zeros(rgb.shape[:2], bool)  # no mask file at this frame: not visible there
        if T_bc_ref is None:
            T_bc_ref = T_bc
        frames.append(RGBDFrame(rgb, depth, invert(T_bc_ref) @ T_bc))
        masks.append(m)
    if T_bc_ref is None:
        raise AlignmentError(FailureReason.BAD_INPUT, f"no {part} frames selected", obj)
    return ObjectFrames(tuple(frames), tuple(masks), tuple(int(i) for i in indices), T_bc_ref, folder.K)


def open_folder(path: str | Path, part: str):
    from ..demo_store import open_demo

    try:
        return open_demo(path)
    except DemoFormatError as exc:
        raise AlignmentError(FailureReason.BAD_INPUT, f"{part} folder: {exc}") from None
