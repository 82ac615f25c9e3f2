"""Transfer the demo gripper trajectory to the live scene, then into the live base frame.

Single object (HRT1, the paper's equation for T^exe): the gripper keeps its pose relative to
the manipulated object, so with ΔT from :mod:`.relative_pose`::

    T_ce,i^exe = ΔT · T_ce,i^demo                       i = 0 .. T−1

Dual object (Gaussian SLERP blend, DITTO; σ = T/4): the trajectory transferred with the
manipulated object's ΔT₁ is right near the grasp, the one transferred with the secondary
object's ΔT₂ is right near the placement. With A_i = ΔT₁ · T_ce,i and B_i = ΔT₂ · T_ce,i and
ONE weight per waypoint for both rotation and translation::

    α_i = exp(−i² / (2σ²)),   σ = T / 4        (α_0 = 1: the first pose is the grasp pose)
    R_i = SLERP(R_Bi, R_Ai; α_i)               (α = 1: R_A, α = 0: R_B)
    t_i = α_i · t_Ai + (1 − α_i) · t_Bi

so early waypoints follow object 1 and late ones object 2 in both position and rotation (the
authors' code mixes the two in opposite directions; here they cannot disagree).

Base frame: T_be,i^exe = T_bc^live · T_ce,i^exe, with T_bc^live the live reference camera's
pose in ``base_link``.

The trajectory starts at the grasp frame (the first pose is the grasp pose): frames
``grasp .. end`` of the demo whose transfer is ok; ``grasp_index`` = 0 and ``release_index`` the
row of the release frame. Where the hand was not seen at an event, the nearest usable frame
stands in: for the grasp, one of the ``GRASP_LOOKBACK`` frames before it (the hand closes on the
object there, at the grasp pose: after the grasp frame the object already moves); for the
release, the ok frame nearest to it (a tie goes to the later one: the hand holds the place pose
until it has opened). The last ok frame *before* a long gap would open the gripper mid-carry.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry import check_rigid, slerp_T
from .types import RelativePose

SIGMA_FRACTION = 0.25  # σ = T / 4 (HRT1 / DITTO)
GRASP_LOOKBACK = 3  # [frames] a failed grasp-frame pose may be stood in for by one of these before it


@dataclasses.dataclass(frozen=True)
class TransferLiveConfig:
    sigma_fraction: float = SIGMA_FRACTION  # σ = sigma_fraction · T
    start: str = "grasp"  # "grasp": the trajectory starts at the grasp frame; "first": at frame 0

    def __post_init__(self):
        if not self.sigma_fraction > 0:
            raise InputError(f"sigma_fraction must be positive, got {self.sigma_fraction}")
        if self.start not in ("grasp", "first"):
            raise InputError(f"start must be 'grasp' or 'first', got {self.start!r}")


@dataclasses.dataclass(frozen=True)
class LiveTrajectory:
    """The live reference trajectory: ``T_be`` (T, 4, 4) base frame, ``T_ce`` (T, 4, 4) live
    camera frame, ``width`` (T,) [m] gripper opening, ``frames`` (T,) the demo frame of each
    row, ``grasp_index`` / ``release_index`` rows, ``weights`` (T,) α_i of object 1 (all ones
    for one object), ``poses`` the relative poses used (object -> RelativePose), ``flagged``
    the objects whose pose the operator must check."""

    T_be: np.ndarray
    T_ce: np.ndarray
    width: np.ndarray
    frames: np.ndarray
    grasp_index: int
    release_index: int | None
    weights: np.ndarray
    poses: Mapping[str, RelativePose]
    flagged: tuple[str, ...]

    def npz_arrays(self) -> dict[str, Any]:
        """The arrays of REF.npz (what ``hrt1 plan`` reads: T_be, grasp_index, release_index;
        the rest for people and the console)."""
        out: dict[str, Any] = {"T_be": self.T_be, "grasp_index": np.int64(self.grasp_index),
                               "T_ce": self.T_ce, "width": self.width, "frames": self.frames.astype(np.int64),
                               "blend_weight": self.weights,
                               "objects": np.array(list(self.poses), dtype="U64"),
                               "T_delta": np.stack([p.T_delta for p in self.poses.values()]),
                               "score": np.array([p.score for p in self.poses.values()]),
                               "flagged": np.array([p.flagged for p in self.poses.values()])}
        if self.release_index is not None:
            out["release_index"] = np.int64(self.release_index)
        return out


def _check_traj(T_ce_demo) -> np.ndarray:
    T = np.asarray(T_ce_demo, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise InputError(f"T_ce_demo: expected (T, 4, 4) with T >= 1, got {T.shape}")
    return check_rigid(T, "T_ce_demo", tol=1e-5)


def transfer_single(T_delta: np.ndarray, T_ce_demo: np.ndarray) -> np.ndarray:
    """T_ce,i^exe = ΔT · T_ce,i^demo for every waypoint (module docstring)."""
    T_delta = check_rigid(np.asarray(T_delta, dtype=np.float64), "T_delta", tol=1e-5)
    return np.einsum("ij,tjk->tik", T_delta, _check_traj(T_ce_demo))


def blend_weights(n: int, sigma_fraction: float = SIGMA_FRACTION) -> np.ndarray:
    """α_i = exp(−i² / (2σ²)), σ = sigma_fraction · n, i = 0 .. n−1: object 1's weight."""
    if n < 1:
        raise InputError(f"blend_weights: need at least one waypoint, got {n}")
    sigma = sigma_fraction * n
    i = np.arange(n, dtype=np.float64)
    return np.exp(-(i * i) / (2.0 * sigma * sigma))


def transfer_dual(T_delta_1: np.ndarray, T_delta_2: np.ndarray, T_ce_demo: np.ndarray,
                  sigma_fraction: float = SIGMA_FRACTION) -> tuple[np.ndarray, np.ndarray]:
    """The Gaussian SLERP blend of the two transferred trajectories (module docstring);
    returns (T_ce^exe (T, 4, 4), α (T,))."""
    A = transfer_single(T_delta_1, T_ce_demo)
    B = transfer_single(T_delta_2, T_ce_demo)
    alpha = blend_weights(len(A), sigma_fraction)
    # slerp_T(T0, T1, s): rotation by SLERP and translation linearly, the same s; s = 1 − α
    return slerp_T(A, B, 1.0 - alpha), alpha


def to_base(T_bc_live: np.ndarray, T_ce: np.ndarray) -> np.ndarray:
    """T_be,i = T_bc^live · T_ce,i."""
    T_bc_live = check_rigid(np.asarray(T_bc_live, dtype=np.float64), "T_bc_live", tol=1e-5)
    return np.einsum("ij,tjk->tik", T_bc_live, np.asarray(T_ce, dtype=np.float64))


def select_rows(ok: np.ndarray, grasp_frame: int | None, release_frame: int | None,
                start: str = "grasp") -> tuple[np.ndarray, int, int | None]:
    """Demo frames of the live trajectory and its grasp / release rows (module docstring)."""
    ok = np.asarray(ok, dtype=bool)
    F = len(ok)
    first = 0
    if start == "grasp":
        if grasp_frame is None:
            raise InputError("the demo transfer has no grasp frame: cannot start the trajectory at the grasp "
                             "(run 'hrt1 transfer' again, or set grasp_frame in meta.json)")
        if not 0 <= grasp_frame < F:
            raise InputError(f"grasp frame {grasp_frame} is outside the demo's {F} frames")
        near = [f for f in range(grasp_frame, max(grasp_frame - GRASP_LOOKBACK - 1, -1), -1) if ok[f]]
        if not near:
            raise InputError(f"the gripper pose at the grasp frame {grasp_frame} (and the {GRASP_LOOKBACK} frames "
                             "before it) failed in the transfer: no trajectory can start there")
        first = near[0]
    frames = np.flatnonzero(ok[first:]) + first
    if len(frames) < 2:
        raise InputError(f"fewer than 2 valid gripper poses from frame {first} on ({len(frames)})")
    if start == "grasp":
        grasp_index = 0
    else:
        grasp_index = int(np.searchsorted(frames, grasp_frame)) if grasp_frame is not None and grasp_frame >= first else 0
    release_index = None
    if release_frame is not None and release_frame >= frames[0]:
        d = np.abs(frames - release_frame) - 0.5 * (frames >= release_frame)  # a tie goes to the later frame
        release_index = max(int(np.argmin(d)), grasp_index)
    return frames, grasp_index, release_index


def transfer_live(poses: Mapping[str, RelativePose], T_ce_demo: np.ndarray, width: np.ndarray, ok: np.ndarray,
                  T_bc_live: np.ndarray, grasp_frame: int | None, release_frame: int | None,
                  manipulated: str, secondary: str | None = None,
                  config: TransferLiveConfig = TransferLiveConfig()) -> LiveTrajectory:
    """The live base-frame reference from the demo's gripper trajectory (F frames: ``T_ce_demo``
    (F, 4, 4), ``width`` (F,), ``ok`` (F,)) and the objects' relative poses: single-object
    transfer with ``manipulated`` alone, the dual blend when ``secondary`` is given."""
    if manipulated not in poses:
        raise InputError(f"no relative pose for the manipulated object {manipulated!r}")
    if secondary is not None and secondary not in poses:
        raise InputError(f"no relative pose for the secondary object {secondary!r}")
    T_ce_demo = np.asarray(T_ce_demo, dtype=np.float64)
    frames, gi, ri = select_rows(ok, grasp_frame, release_frame, config.start)
    T_demo = _check_traj(T_ce_demo[frames])
    if secondary is None:
        T_exe = transfer_single(poses[manipulated].T_delta, T_demo)
        alpha = np.ones(len(frames))
    else:
        T_exe, alpha = transfer_dual(poses[manipulated].T_delta, poses[secondary].T_delta, T_demo,
                                     config.sigma_fraction)
    used = {manipulated: poses[manipulated]}
    if secondary is not None:
        used[secondary] = poses[secondary]
    flagged = tuple(k for k, p in used.items() if p.flagged)
    return LiveTrajectory(to_base(T_bc_live, T_exe), T_exe, np.asarray(width, dtype=np.float64)[frames], frames,
                          gi, ri, alpha, used, flagged)
