"""The alignment stage's data types: input frames, the result, and the error it raises.

Frames (DESIGN.md §3): every frame of a set (the demo frames, or the live frames) is taken by a
camera {c_k}; ``T_ref_c`` is that camera's pose in the set's *reference* camera {c_ref} (the
first frame's camera, identity for a static head camera). The relative pose ΔT is expressed
between the two reference cameras, as the paper's ΔT::

    T_{c_ref^live, o}  =  ΔT · T_{c_ref^demo, o}

so that a gripper pose T_ce^demo (demo camera) becomes T_ce^exe = ΔT · T_ce^demo (live camera).
"""
from __future__ import annotations

import dataclasses
import enum
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from ..errors import HRT1Error


class FailureReason(str, enum.Enum):
    """Why no pose came out (:class:`AlignmentError`)."""

    BAD_INPUT = "bad_input"  # shapes, sizes, dtypes, frame counts
    NOT_VISIBLE = "not_visible"  # the mask is empty (or tiny) in every frame of a set
    TOO_FEW_DEPTH = "too_few_depth"  # the mask has too few valid depth readings
    TOO_FEW_MATCHES = "too_few_matches"  # features found, but no frame pair matches
    NO_CONSENSUS = "no_consensus"  # matches, but no rigid motion explains enough of them
    ESTIMATOR = "estimator"  # an external estimator failed or did not answer


class AlignmentError(HRT1Error):
    """No relative pose for ``obj``: ``reason`` (:class:`FailureReason`) and a message an
    operator can act on. No trajectory is ever built from a failed pose."""

    def __init__(self, reason: FailureReason | str, message: str, obj: str | None = None,
                 details: Mapping[str, Any] | None = None):
        self.reason = FailureReason(reason)
        self.obj = obj
        self.message = message
        self.details = dict(details or {})
        prefix = f"object {obj!r}: " if obj else ""
        super().__init__(f"{prefix}{message} [{self.reason.value}]")

    def for_object(self, obj: str) -> AlignmentError:
        """The same error, naming the object (estimators do not know the name)."""
        return AlignmentError(self.reason, self.message, obj, self.details)


@dataclasses.dataclass(frozen=True)
class RGBDFrame:
    """One camera frame: ``rgb`` (H, W, 3) uint8, ``depth_m`` (H, W) float [m] with 0 = no
    reading, and ``T_ref_c`` (4, 4) the camera's pose in the set's reference camera (None =
    identity: a static camera)."""

    rgb: np.ndarray
    depth_m: np.ndarray
    T_ref_c: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class RelativePose:
    """The result of one object's alignment.

    ``T_delta`` (4, 4): ΔT between the demo and live reference cameras (module docstring).
    ``score`` in [0, 1]: calibrated probability that the pose is within 5° / 2 cm of the truth
    (:mod:`.score`). ``flagged``: ``score`` below the calibrated threshold, the operator must
    check it. ``stats``: the numbers the score was computed from, and per-step counts.
    ``time_s``: wall time of the estimate [s]. ``estimator``: which backend made it.

    Unpacks as the design's ``(ΔT, score)`` pair: ``T, s = relative_pose(...)``.
    """

    T_delta: np.ndarray
    score: float
    flagged: bool
    stats: Mapping[str, Any]
    time_s: float
    estimator: str = "features"

    def __iter__(self) -> Iterator[Any]:
        return iter((self.T_delta, self.score))

    def to_dict(self) -> dict[str, Any]:
        return {"T_delta": np.asarray(self.T_delta).tolist(), "score": float(self.score),
                "flagged": bool(self.flagged), "time_s": float(self.time_s), "estimator": self.estimator,
                "stats": _jsonable(self.stats)}


def _jsonable(v):
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    return v
