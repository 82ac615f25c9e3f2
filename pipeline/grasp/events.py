"""Grasp (gripper close) and release (gripper open) frames of a demo.

From the hand's aperture ``a_f`` (thumb-index pad distance, ``hand_surface``), frames without a
hand filled in from their neighbours and a 3-frame median taken:

.. math::

    a_{open} = \\text{P}_{90}(a), \\quad a_{closed} = \\text{P}_{10}(a), \\quad
    τ = a_{closed} + ρ (a_{open} - a_{closed}), \\quad \\text{closed}_f = a_f \\le τ

The longest run of closed frames ``[s, e]`` gives ``grasp = s`` and ``release = e``. Too small a
change (``a_open - a_closed`` below ``min_change``) means the hand never closed: no events.
A demo's ``meta.json`` annotation (``grasp_frame`` / ``release_frame``), where given, wins.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError


@dataclasses.dataclass(frozen=True)
class EventConfig:
    rho: float = 0.12  # ρ: where between closed and open the threshold sits
    min_change: float = 0.01  # [m]

    def __post_init__(self):
        if not 0.0 < self.rho < 1.0:
            raise InputError(f"EventConfig.rho must be in (0, 1), got {self.rho}")


@dataclasses.dataclass(frozen=True)
class GraspEvents:
    """``grasp_frame`` / ``release_frame`` (None: not found); ``source`` per event: 'meta',
    'aperture' or 'none'; ``closed`` (F,) the frames the hand counts as closed; ``threshold`` [m]."""

    grasp_frame: int | None
    release_frame: int | None
    grasp_source: str
    release_source: str
    closed: np.ndarray
    threshold: float

    def to_dict(self) -> dict:
        return {"grasp_frame": self.grasp_frame, "release_frame": self.release_frame,
                "grasp_source": self.grasp_source, "release_source": self.release_source,
                "threshold_m": self.threshold}


def _fill(a: np.ndarray) -> np.ndarray:
    ok = np.isfinite(a)
    if not ok.any():
        return a
    idx = np.arange(len(a))
    return np.interp(idx, idx[ok], a[ok])


def detect_events(aperture, meta_grasp: int | None = None, meta_release: int | None = None,
                  config: EventConfig = EventConfig()) -> GraspEvents:
    a = np.asarray(aperture, dtype=np.float64).reshape(-1)
    F = len(a)
    grasp = release = None
    closed = np.zeros(F, dtype=bool)
    thr = float("nan")
    if np.isfinite(a).sum() >= 3:
        f = _fill(a)
        m = f.copy()
        if F >= 3:
            m[1:-1] = np.median(np.stack([f[:-2], f[1:-1], f[2:]]), axis=0)
        hi, lo = np.percentile(m, 90), np.percentile(m, 10)
        if hi - lo >= config.min_change:
            thr = float(lo + config.rho * (hi - lo))
            closed = m <= thr
            best, start = (0, -1, -1), None
            for i in range(F + 1):
                c = i < F and closed[i]
                if c and start is None:
                    start = i
                elif not c and start is not None:
                    if i - start > best[0]:
                        best = (i - start, start, i - 1)
                    start = None
            if best[0] > 0:
                grasp, release = best[1], best[2]
    gs = rs = "aperture"
    if grasp is None:
        gs = rs = "none"
    if meta_grasp is not None:
        grasp, gs = int(meta_grasp), "meta"
    if meta_release is not None:
        release, rs = int(meta_release), "meta"
    return GraspEvents(grasp, release, gs, rs, closed, thr)
