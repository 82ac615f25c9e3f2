"""Alignment: each object's pose change from the demo to the live scene, and the transfer of the
demo gripper trajectory to the live robot (HRT1 §IV-C).

- :mod:`.types`: :class:`RGBDFrame`, :class:`RelativePose`, :class:`AlignmentError`
- :mod:`.features`: masked SIFT features lifted to 3D, masked clouds
- :mod:`.ransac`: Kabsch and RANSAC on 3D-3D matches
- :mod:`.icp`: anchored point-to-plane ICP
- :mod:`.evidence`: free-space violations of a pose, rotational symmetry (slippage) of a cloud
- :mod:`.score`: the calibrated score and the flag
- :mod:`.relative_pose`: :func:`relative_pose` (the default estimator), the
  :class:`PoseEstimator` protocol and the :data:`ESTIMATORS` registry
- :mod:`.worker`: an estimator over zenoh (worker + client, wire format)
- :mod:`.transfer`: single-object transfer, the dual-object Gaussian SLERP blend, base frame
- :mod:`.io`: frames and masks from demo folders, frame selection

Importing this package imports numpy, scipy and OpenCV; zenoh only through a session handed in.
"""
from __future__ import annotations

from .relative_pose import (
    ESTIMATORS,
    PAPER_M,
    PAPER_N,
    AlignConfig,
    FeatureEstimator,
    PoseEstimator,
    get_estimator,
    relative_pose,
)
from .score import ScoreConfig
from .transfer import (
    LiveTrajectory,
    TransferLiveConfig,
    blend_weights,
    to_base,
    transfer_dual,
    transfer_live,
    transfer_single,
)
from .types import AlignmentError, FailureReason, RelativePose, RGBDFrame

__all__ = [
    "ESTIMATORS",
    "PAPER_M",
    "PAPER_N",
    "AlignConfig",
    "AlignmentError",
    "FailureReason",
    "FeatureEstimator",
    "LiveTrajectory",
    "PoseEstimator",
    "RGBDFrame",
    "RelativePose",
    "ScoreConfig",
    "TransferLiveConfig",
    "blend_weights",
    "get_estimator",
    "relative_pose",
    "to_base",
    "transfer_dual",
    "transfer_live",
    "transfer_single",
]
