"""The planner's input: a validated reference trajectory with its scene and robot state."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import check_rigid

TORSO_RANGE = (0.0, 0.38615)  # [m] Fetch torso_lift_joint limits
_LIMIT_TOL = 1e-6  # [rad] slack on the start configuration's limits


@dataclass(frozen=True)
class PlanRequest:
    """REF.npz content (issue 3): poses T_be (T, 4, 4) in the current base frame, optional scene
    points_b (P, 3), the arm's current joints q_start (7,), torso_lift [m], grasp/release rows."""

    T_be: np.ndarray
    points_b: np.ndarray | None = None
    q_start: np.ndarray | None = None
    torso_lift: float = 0.0
    grasp_index: int | None = None
    release_index: int | None = None

    @classmethod
    def build(cls, T_be, points_b=None, q_start=None, torso_lift=0.0, grasp_index=None,
              release_index=None, lower=None, upper=None) -> PlanRequest:
        """Validate everything, with errors that name the problem."""
        T = np.asarray(T_be, dtype=np.float64) if T_be is not None else None
        if T is None or T.ndim != 3 or T.shape[1:] != (4, 4):
            raise InputError(f"T_be: expected shape (T, 4, 4), got {None if T is None else T.shape}")
        if len(T) == 0:
            raise InputError("T_be: the trajectory is empty")
        if len(T) == 1:
            raise InputError("T_be: a one-pose trajectory is not a trajectory (need >= 2 poses)")
        T = check_rigid(T, "T_be")
        P = None
        if points_b is not None:
            P = np.asarray(points_b, dtype=np.float64)
            if P.ndim != 2 or P.shape[1] != 3:
                raise InputError(f"points_b: expected shape (P, 3), got {P.shape}")
            if len(P) == 0:
                raise InputError("points_b: the point cloud is empty (omit points_b for no scene)")
            if not np.all(np.isfinite(P)):
                raise InputError("points_b: contains NaN or inf")
        q = None
        if q_start is not None:
            q = np.asarray(q_start, dtype=np.float64).reshape(-1)
            if q.shape != (7,):
                raise InputError(f"q_start: expected 7 arm joints (DESIGN.md §3 order), got shape {q.shape}")
            if not np.all(np.isfinite(q)):
                raise InputError("q_start: contains NaN or inf")
            if lower is not None and upper is not None:
                bad = np.flatnonzero((q < np.asarray(lower) - _LIMIT_TOL) | (q > np.asarray(upper) + _LIMIT_TOL))
                if len(bad):
                    j = int(bad[0])
                    raise InputError(f"q_start: joint {j} = {q[j]:.4f} rad is outside its limits "
                                     f"[{lower[j]:.4f}, {upper[j]:.4f}]")
        torso = float(np.asarray(torso_lift, dtype=np.float64).reshape(()))
        if not np.isfinite(torso) or not (TORSO_RANGE[0] - 1e-9 <= torso <= TORSO_RANGE[1] + 1e-9):
            raise InputError(f"torso_lift: {torso} m is outside [{TORSO_RANGE[0]}, {TORSO_RANGE[1]}]")
        gi = _index(grasp_index, "grasp_index", len(T))
        ri = _index(release_index, "release_index", len(T))
        if gi is not None and ri is not None and ri < gi:
            raise InputError(f"release_index {ri} comes before grasp_index {gi}")
        return cls(T_be=T, points_b=P, q_start=q, torso_lift=torso, grasp_index=gi, release_index=ri)

    @classmethod
    def from_npz(cls, path, lower=None, upper=None) -> PlanRequest:
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such file")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as exc:  # zipfile / numpy format errors
            raise InputError(f"{path}: not a readable .npz file ({exc})") from exc
        if "T_be" not in data:
            raise InputError(f"{path}: has no array 'T_be' (found {sorted(data)})")
        try:
            return cls.build(
                data["T_be"], data.get("points_b"), data.get("q_start"),
                data.get("torso_lift", 0.0),
                _opt_int(data.get("grasp_index")), _opt_int(data.get("release_index")),
                lower=lower, upper=upper)
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from exc


def _opt_int(a):
    if a is None:
        return None
    a = np.asarray(a)
    if a.size != 1:
        raise InputError(f"expected a single index, got shape {a.shape}")
    v = a.reshape(()).item()
    if isinstance(v, float) and not v.is_integer():
        raise InputError(f"expected an integer index, got {v}")
    return int(v)


def _index(k, name: str, n: int):
    if k is None:
        return None
    k = int(k)
    if k < 0 or k >= n:
        raise InputError(f"{name}: {k} is outside the trajectory (0..{n - 1})")
    return k
