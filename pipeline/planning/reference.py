"""The planner's input: a validated reference trajectory with its scene and robot state.

Two optional facts of a live reference (``hrt1 transfer-live`` writes both) matter to the plan:

* ``frames``: the demo frame of every row. A live reference keeps only the frames whose hand
  pose transferred, so it can be sparse (rows 11 or 18 frames apart); the refinement's
  outlier fit and Stage II's Δt must run on the frame time, not on the row number, or a
  legitimate 20 cm carry over 1.1 s reads as a 20 cm jump in 0.1 s (an "outlier" to drop, or a
  velocity bound the arm cannot meet).
* the torso height: the arm's reach depends on it. When REF.npz has no ``torso_lift`` but holds
  ``T_ce`` (the camera-frame poses, T_be = T_bc · T_ce), the camera pose T_bc = T_be · T_ce⁻¹
  the reference was built with fixes it: T_bc is the head camera's forward kinematics of
  (torso, head pan, head tilt), and the torso moves the camera straight up while pan and tilt
  turn it, so a least-squares fit of the three recovers the torso
  (:func:`torso_from_camera`). Without T_ce (or with a fit off by more than 2 mm / 0.01 rad)
  the default 0 stays.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import check_rigid

log = logging.getLogger(__name__)

TORSO_RANGE = (0.0, 0.38615)  # [m] Fetch torso_lift_joint limits
_LIMIT_TOL = 1e-6  # [rad] slack on the start configuration's limits
_CAMERA_FIT_TOL = (2e-3, 1e-2)  # [m], [rad] a camera pose fitted worse than this says nothing


@dataclass(frozen=True)
class PlanRequest:
    """REF.npz content (issue 3): poses T_be (T, 4, 4) in the current base frame, optional scene
    points_b (P, 3), the arm's current joints q_start (7,), torso_lift [m], grasp/release rows,
    frames (T,) the frame number of each row (sparse live references; default consecutive)."""

    T_be: np.ndarray
    points_b: np.ndarray | None = None
    q_start: np.ndarray | None = None
    torso_lift: float = 0.0
    grasp_index: int | None = None
    release_index: int | None = None
    frames: np.ndarray | None = None  # (T,) frame number of each row (strictly increasing)
    target_b: np.ndarray | None = None  # (Q, 3) which of the scene's points are the secondary object's
    #                                     (the one the held object is put on, into or around)

    @classmethod
    def build(cls, T_be, points_b=None, q_start=None, torso_lift=0.0, grasp_index=None,
              release_index=None, lower=None, upper=None, frames=None, target_b=None) -> PlanRequest:
        """Validate everything, with errors that name the problem.

        ``frames`` (T,): the frame number of every row (default: 0..T-1, consecutive frames);
        rows of a sparse reference are ``frames[i+1] - frames[i]`` frame periods apart.
        ``target_b`` (Q, 3): the secondary object's points (part of the scene; see
        :func:`pipeline.planning.planner.build_fields`).
        """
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
        F = None
        if frames is not None:
            F = np.asarray(frames)
            if F.shape != (len(T),):
                raise InputError(f"frames: expected one frame number per pose ({len(T)},), got shape {F.shape}")
            if not np.issubdtype(F.dtype, np.number) or not np.all(np.isfinite(F)):
                raise InputError("frames: must be finite numbers")
            F = F.astype(np.float64)
            if np.any(np.diff(F) <= 0):
                k = int(np.flatnonzero(np.diff(F) <= 0)[0])
                raise InputError(f"frames: must increase strictly (row {k + 1}: {F[k + 1]:g} after {F[k]:g})")
        Tg = None
        if target_b is not None and len(target_b):
            Tg = np.asarray(target_b, dtype=np.float64)
            if Tg.ndim != 2 or Tg.shape[1] != 3 or not np.all(np.isfinite(Tg)):
                raise InputError(f"target_b: expected finite points (Q, 3), got shape {Tg.shape}")
        return cls(T_be=T, points_b=P, q_start=q, torso_lift=torso, grasp_index=gi, release_index=ri,
                   frames=F, target_b=Tg)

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
            torso = data.get("torso_lift")
            if torso is None and "T_ce" in data:
                torso = torso_from_reference(data["T_be"], data["T_ce"])
                if torso is not None:
                    log.warning("%s: no torso_lift; %.4f m inferred from the camera pose T_be · T_ce⁻¹",
                                path, torso)
            frames = data.get("frames", data.get("demo_index"))  # transfer-live / the console
            return cls.build(
                data["T_be"], data.get("points_b"), data.get("q_start"),
                0.0 if torso is None else torso,
                _opt_int(data.get("grasp_index")), _opt_int(data.get("release_index")),
                lower=lower, upper=upper, frames=frames, target_b=data.get("target_b"))
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from exc


def torso_from_camera(T_bc, model=None) -> tuple[float, float, float, float, float]:
    """(torso, head_pan, head_tilt, position error [m], rotation error [rad]) of the Fetch head
    camera pose that best fits T_bc (least squares over the three joints, within their limits)."""
    from scipy.optimize import least_squares

    from ..geometry import pose_error, so3_log

    if model is None:
        from ..robot.model import FetchModel

        model = FetchModel.default()
    T_bc = np.asarray(T_bc, dtype=np.float64)

    def res(x):
        T = model.camera_pose(*x)
        return np.concatenate([T[:3, 3] - T_bc[:3, 3], 0.1 * so3_log(T_bc[:3, :3].T @ T[:3, :3])])

    names = ("torso_lift_joint", "head_pan_joint", "head_tilt_joint")
    lo = [model.lower[n] for n in names]
    hi = [model.upper[n] for n in names]
    best = None
    for tilt in (0.2, 0.8):  # two seeds: tilt and torso both move the camera up
        x0 = np.clip([0.5 * (lo[0] + hi[0]), np.arctan2(T_bc[1, 2], T_bc[0, 2]), tilt], lo, hi)
        r = least_squares(res, x0, bounds=(lo, hi), xtol=1e-12, ftol=1e-12)
        if best is None or r.cost < best.cost:
            best = r
    et, er = pose_error(model.camera_pose(*best.x), T_bc)
    return float(best.x[0]), float(best.x[1]), float(best.x[2]), float(et), float(er)


def torso_from_reference(T_be, T_ce) -> float | None:
    """The torso height of the camera pose T_bc = T_be,i · T_ce,i⁻¹ a reference was built with
    (every row gives the same T_bc), or None when the rows disagree or the fit is poor."""
    try:
        T_be = np.asarray(T_be, dtype=np.float64)
        T_ce = np.asarray(T_ce, dtype=np.float64)
        if T_be.shape != T_ce.shape or T_be.ndim != 3 or not np.all(np.isfinite(T_ce)):
            return None
        X = T_be @ np.linalg.inv(T_ce)
    except (ValueError, np.linalg.LinAlgError):
        return None
    if np.max(np.abs(X - X[0])) > 1e-6:
        return None  # not one camera pose: T_ce is not the live camera-frame trajectory
    torso, _, _, et, er = torso_from_camera(X[0])
    if et > _CAMERA_FIT_TOL[0] or er > _CAMERA_FIT_TOL[1]:
        log.warning("camera pose fit off by %.1f mm / %.3f rad: torso not inferred", et * 1e3, er)
        return None
    return float(np.clip(torso, *TORSO_RANGE))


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
