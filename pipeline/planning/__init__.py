"""Trajectory tracking optimization (HRT1 §trajectory tracking): refine -> Stage I (base pose)
-> Stage II (joint trajectory) -> TOPP-RA, with tracking metrics and side-by-side baselines.

Public API::

    from pipeline.planning import PlanRequest, PlanConfig, plan
    req = PlanRequest.build(T_be, points_b=cloud, q_start=q, grasp_index=12)
    result = plan(req, method="hrt1")          # raises NoSolutionFound when there is no plan
    result.to_json()                           # the PLAN.json content
"""
from .config import (
                     GripperPointsConfig,
                     PlanConfig,
                     RefineConfig,
                     Stage1Config,
                     Stage2Config,
                     TimingConfig,
)
from .metrics import TrackingMetrics, tracking_metrics
from .planner import METHODS, TORSO_CANDIDATES, plan, plan_base, planning_robot
from .reference import PlanRequest
from .refine import RefineResult, refine_reference
from .result import Plan, PlanStatus, SolverStats, Stage1Result, Stage2Result
from .timing import TimedTrajectory, time_parameterize

__all__ = [
                     "METHODS",
                     "TORSO_CANDIDATES",
                     "GripperPointsConfig",
                     "Plan",
                     "PlanConfig",
                     "PlanRequest",
                     "PlanStatus",
                     "RefineConfig",
                     "RefineResult",
                     "SolverStats",
                     "Stage1Config",
                     "Stage1Result",
                     "Stage2Config",
                     "Stage2Result",
                     "TimedTrajectory",
                     "TimingConfig",
                     "TrackingMetrics",
                     "plan",
                     "plan_base",
                     "planning_robot",
                     "refine_reference",
                     "time_parameterize",
                     "tracking_metrics",
]
