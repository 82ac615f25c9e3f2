"""Result types of the planning stages: frozen dataclasses with a status enum, never tuples."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from .metrics import TrackingMetrics
from .timing import TimedTrajectory


class PlanStatus(str, Enum):
    SUCCESS = "success"
    UNREACHABLE = "unreachable"  # some waypoints farther than the reach tolerance
    COLLISION = "collision"  # the robot's spheres penetrate the scene or itself
    MAX_ITERATIONS = "max_iterations"  # iteration limit hit before convergence (still usable)
    SOLVER_FAILED = "solver_failed"
    LIMITS_VIOLATED = "limits_violated"


@dataclass(frozen=True)
class SolverStats:
    iterations: int
    seconds: float
    cost: float
    converged: bool
    message: str = ""
    cost_terms: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Stage1Result:
    """Chosen base pose (x, y, θ) of the new base {x} in the current base {b}, T_bx."""

    status: PlanStatus
    base: np.ndarray  # (3,) x [m], y [m], θ [rad]
    T_bx: np.ndarray  # (4, 4)
    sample_indices: np.ndarray  # (N,) rows of the refined reference used
    q_samples: np.ndarray  # (N, 7) arm configurations of the samples
    trans_err: np.ndarray  # (N,) [m] at the samples
    rot_err: np.ndarray  # (N,) [rad]
    stats: SolverStats
    starts: int  # how many starts were run


@dataclass(frozen=True)
class Stage2Result:
    """Joint trajectory: node 0 is the standoff, nodes 1..T the kept reference poses."""

    status: PlanStatus
    q: np.ndarray  # (T+1, 7) [rad]
    qd: np.ndarray  # (T, 7) segment velocities (q_{i+1} - q_i) / dt_i [rad/s]
    dt: np.ndarray  # (T,) [s]
    T_target: np.ndarray  # (T+1, 4, 4) targets in the planning frame
    trans_err: np.ndarray  # (T+1,) [m]
    rot_err: np.ndarray  # (T+1,) [rad]
    max_vel_ratio: float  # max |q̇| / limit over segments and joints
    min_clearance: float  # [m] min sphere-surface distance to the scene (inf without scene)
    min_self_distance: float  # [m] min checked self-collision sphere distance
    stats: SolverStats
    # the lead-in: the move from q_start to the standoff q_0 that execution runs first, planned
    # around the scene by :func:`.stage2.solve_lead_in` and checked along its path
    lead_in_clearance: float = float("inf")  # [m] min scene clearance along it
    lead_in_self_distance: float = float("inf")  # [m] min self distance along it
    lead_in_start_clearance: float = float("inf")  # [m] min(scene, self) at q_start itself
    q_lead_in: np.ndarray | None = None  # (L, 7) the planned lead-in, q_start .. q_0 (None: the straight move)


@dataclass(frozen=True)
class Plan:
    """A complete, checked plan ready for the operator (what PLAN.json holds)."""

    method: str
    joint_names: tuple[str, ...]
    base: np.ndarray  # (3,) x, y, θ in the current base frame; zeros with a fixed base
    q_waypoints: np.ndarray  # (T+1, 7), standoff first
    kept_indices: np.ndarray  # (T,) REF rows of waypoints 1..T
    dropped: tuple[tuple[int, str], ...]
    gripper_closed: np.ndarray  # (T+1,) bool per waypoint
    torso_lift: float  # [m]
    timed: TimedTrajectory
    stage1: Stage1Result | None
    stage2: Stage2Result
    metrics: TrackingMetrics  # against the refined reference (waypoints 1..T)
    seconds: dict  # per stage

    def to_json(self) -> dict:
        s2 = self.stage2
        return {
            "method": self.method,
            "joint_names": list(self.joint_names),
            "base": {"x": float(self.base[0]), "y": float(self.base[1]), "theta": float(self.base[2])},
            "torso_lift": float(self.torso_lift),
            "q_waypoints": np.asarray(self.q_waypoints).tolist(),
            # the planned move from the start joints to the standoff (waypoint 0), run first
            "lead_in_q": None if s2.q_lead_in is None else np.asarray(s2.q_lead_in).tolist(),
            "kept_indices": [int(i) for i in self.kept_indices],
            "dropped": [{"index": int(i), "reason": r} for i, r in self.dropped],
            "gripper_closed": [bool(g) for g in self.gripper_closed],
            "timed": {"t": self.timed.t.tolist(), "q": self.timed.q.tolist(),
                      "qd": self.timed.qd.tolist(), "waypoint_times": self.timed.waypoint_times.tolist()},
            "solver": {
                "status": s2.status.value,
                "iterations": {"stage1": self.stage1.stats.iterations if self.stage1 else 0,
                               "stage2": s2.stats.iterations},
                "seconds": {k: float(v) for k, v in self.seconds.items()},
                "stage1_status": self.stage1.status.value if self.stage1 else None,
                "max_vel_ratio": float(s2.max_vel_ratio),
                "timed_max_ratios": list(self.timed.max_ratios()),
                "min_clearance_m": _finite(s2.min_clearance),
                "min_self_distance_m": _finite(s2.min_self_distance),
                "lead_in_clearance_m": _finite(s2.lead_in_clearance),
                "lead_in_self_distance_m": _finite(s2.lead_in_self_distance),
                "lead_in_start_clearance_m": _finite(s2.lead_in_start_clearance),
            },
            "metrics": self.metrics.to_dict(),
        }


def _finite(x: float):
    return float(x) if np.isfinite(x) else None


def lead_in_ok(solver: dict, tol: float = 1e-3) -> bool:
    """The plan's lead-in check on its JSON ``solver`` fields: no deeper into the scene or the
    robot than the start configuration already is (and clear where the start is clear)."""
    path = [v for v in (solver.get("lead_in_clearance_m"), solver.get("lead_in_self_distance_m")) if v is not None]
    if not path:
        return True
    start = solver.get("lead_in_start_clearance_m")
    floor = min(0.0, start) if start is not None else 0.0
    return min(path) >= floor - tol
