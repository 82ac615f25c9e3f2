"""Human-to-robot grasp transfer through the unified gripper coordinate space (UGCS).

Khargonkar et al., "RobotFingerPrint": hands become interior surface points with coordinates
(λ, φ) on the largest sphere they can hold; mutual nearest neighbours under the haversine
distance pair human and gripper points; Adam fits the gripper pose and opening to the pairs.

- :mod:`.ugcs`: coordinates, haversine, the :class:`UGCSMap` type
- :mod:`.hand_surface`: the human hand's map (21 keypoints or a mesh)
- :mod:`.gripper_surface`: the Fetch pads' map
- :mod:`.correspondence`: mutual nearest neighbours
- :mod:`.optimize`: the batched torch Adam fit (energy terms in its docstring)
- :mod:`.baseline`: gripper between thumb and index tips, approach along the palm
- :mod:`.events`: grasp / release frames
- :mod:`.trajectory`: :func:`transfer` a whole hand track -> :class:`TransferResult`
- :mod:`.io`: hands in (hands.npz, synthetic truth, HaMeR), results out (``<demo>/out/transfer``)
- :mod:`.plot`: a PNG of the maps for a person to check

Importing this package imports numpy only; torch is imported when an optimisation runs.
"""
from __future__ import annotations

from .correspondence import CorrespondenceConfig, Correspondences, mutual_nearest
from .events import EventConfig, GraspEvents, detect_events
from .gripper_surface import GripperSurface, fetch_gripper_surface
from .hand_surface import HandMap, HandSurfaceConfig, hand_map
from .io import (
    HandTrack,
    hands_from_truth,
    load_hamer_npz,
    load_hands_npz,
    read_transfer,
    write_transfer,
)
from .optimize import PAPER_OPTIMIZE, OptimizeConfig, OptimizeResult, optimize_gripper
from .trajectory import FrameStatus, TransferConfig, TransferResult, transfer, transfer_baseline
from .ugcs import CANONICAL_RADIUS, UGCSMap, haversine, haversine_matrix, sphere_coords

__all__ = [
    "CANONICAL_RADIUS",
    "PAPER_OPTIMIZE",
    "CorrespondenceConfig",
    "Correspondences",
    "EventConfig",
    "FrameStatus",
    "GraspEvents",
    "GripperSurface",
    "HandMap",
    "HandSurfaceConfig",
    "HandTrack",
    "OptimizeConfig",
    "OptimizeResult",
    "TransferConfig",
    "TransferResult",
    "UGCSMap",
    "detect_events",
    "fetch_gripper_surface",
    "hand_map",
    "hands_from_truth",
    "haversine",
    "haversine_matrix",
    "load_hamer_npz",
    "load_hands_npz",
    "mutual_nearest",
    "optimize_gripper",
    "read_transfer",
    "sphere_coords",
    "transfer",
    "transfer_baseline",
    "write_transfer",
]
