"""Tracking error metrics, exactly as HRT1 defines them, plus what an operator needs to see.

.. math::

    E_{trans} = \\sqrt{\\tfrac{1}{N} \\sum_i \\lVert t_i - t_i^{ref} \\rVert^2}, \\qquad
    E_{rot} = \\sqrt{\\tfrac{1}{N} \\sum_i \\angle(R_i^T R_i^{ref})^2},

the RMSE of the translation error and of the geodesic rotation angle over corresponding poses.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InputError
from ..geometry import pose_error

WITHIN_M = 0.01  # [m] "reached" translation tolerance of the within fraction
WITHIN_RAD = 0.05  # [rad] "reached" rotation tolerance of the within fraction


@dataclass(frozen=True)
class TrackingMetrics:
    e_trans: float  # [m] RMSE of translation error
    e_rot: float  # [rad] RMSE of geodesic rotation error
    max_trans: float  # [m]
    max_rot: float  # [rad]
    frac_within: float  # [-] fraction of poses within 1 cm AND 0.05 rad
    n: int  # number of corresponding poses

    def to_dict(self) -> dict:
        return {k: (float(v) if k != "n" else int(v)) for k, v in asdict(self).items()}


def per_pose_errors(T_actual, T_ref) -> tuple[np.ndarray, np.ndarray]:
    T_actual = np.asarray(T_actual, dtype=np.float64)
    T_ref = np.asarray(T_ref, dtype=np.float64)
    if T_actual.shape != T_ref.shape or T_actual.ndim != 3 or T_actual.shape[1:] != (4, 4):
        raise InputError(f"metrics: need two (N, 4, 4) arrays of equal shape, got {T_actual.shape} and {T_ref.shape}")
    return pose_error(T_actual, T_ref)


def tracking_metrics(T_actual, T_ref) -> TrackingMetrics:
    """E_trans, E_rot (RMSE), max errors and the within-1 cm/0.05 rad fraction."""
    et, er = per_pose_errors(T_actual, T_ref)
    if len(et) == 0:
        raise InputError("metrics: no poses to compare")
    return TrackingMetrics(
        e_trans=float(np.sqrt(np.mean(et**2))), e_rot=float(np.sqrt(np.mean(er**2))),
        max_trans=float(et.max()), max_rot=float(er.max()),
        frac_within=float(np.mean((et <= WITHIN_M) & (er <= WITHIN_RAD))), n=len(et))
