"""Oracle object masks: a synthetic scene's true visible masks (for testing what comes after)."""
from __future__ import annotations

import numpy as np

from .types import ObjectTrack


def oracle_tracks(truth, names: list[str], part: str = "demo") -> list[ObjectTrack]:
    F = int(truth.info["num_frames"][part])
    out = []
    for n in names:
        if n not in truth.object_names:
            out.append(ObjectTrack(n, [None] * F, np.zeros(F), [f"no object {n!r} in the scene's truth"] * F,
                                   backend="oracle"))
            continue
        masks = [truth.mask(part, i, n) for i in range(F)]
        out.append(ObjectTrack(n, masks, np.ones(F), [""] * F, backend="oracle"))
    return out
