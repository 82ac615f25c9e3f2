"""The project's own Fetch robot model.

- :mod:`.description`: the kinematic facts as frozen dataclasses (links, joints, limits).
- :mod:`.urdf`: ``fetch_urdf()`` writes URDF XML from them (primitive visuals, sphere collisions).
- :mod:`.model`: ``FetchModel``: FK, Jacobians, camera pose, limits (Pinocchio).
- :mod:`.fk_casadi`: symbolic FK / Jacobian / sphere centres for CasADi optimisers.
- :mod:`.collision`: collision spheres per link and a self-collision distance.
- :mod:`.ik`: damped least-squares IK, single pose and waypoint sequences.

Submodules import Pinocchio / CasADi; this package file imports nothing heavy.
"""
from __future__ import annotations

__all__ = [
    "GRIPPER_MAX_OPENING",
    "GRIPPER_PAD_CENTER_E",
    "FetchModel",
    "IKResult",
    "IKTrajectoryResult",
    "fetch_urdf",
    "solve_ik",
    "solve_ik_trajectory",
]


def __getattr__(name: str):
    if name in ("FetchModel", "GRIPPER_PAD_CENTER_E", "GRIPPER_MAX_OPENING"):
        from . import model

        return getattr(model, name)
    if name == "fetch_urdf":
        from .urdf import fetch_urdf

        return fetch_urdf
    if name in ("solve_ik", "solve_ik_trajectory", "IKResult", "IKTrajectoryResult"):
        from . import ik

        return getattr(ik, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
