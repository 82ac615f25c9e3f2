"""The planning pipeline: refine -> Stage I -> Stage II -> TOPP-RA -> metrics, for each method.

Methods (one explicit registry, :data:`METHODS`):

* ``hrt1``  — ours: the paper's costs and bounds, solved by the structured Levenberg–Marquardt
  solver of :mod:`.stage2` (and :mod:`.stage1`).
* ``ik``    — the paper's baseline's execution (DITTO): per-waypoint damped least-squares IK
  on the raw reference (no refinement), seeded from the previous waypoint (:func:`pipeline.robot.ik.solve_ik_trajectory`), skipping
  waypoints without a solution. No Stage I of its own: it uses the base of ``hrt1``'s Stage I.
* ``paper`` — the paper's formulation solved directly by CasADi + Ipopt (exact m-point costs,
  cold start, 100 iterations), :mod:`.baselines`.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from ..errors import InputError, NoSolutionFound
from ..geometry import invert
from .collision_field import PointCloudField, support_region
from .config import PlanConfig
from .costs import GoalModel, sample_gripper_points, standoff_pose
from .kinematics import ArmKinematics
from .metrics import tracking_metrics
from .reference import PlanRequest
from .refine import RefineResult, refine_reference
from .result import Plan, PlanStatus, Stage1Result
from .spheres import RobotSpheres
from .stage1 import solve_stage1
from .stage2 import solve_stage2
from .timing import time_parameterize

log = logging.getLogger(__name__)

METHODS: dict[str, str] = {
    "hrt1": "paper costs and bounds, structured Levenberg-Marquardt solver (ours)",
    "ik": "per-waypoint DLS IK seeded from the previous waypoint, skipping failures (DITTO)",
    "paper": "paper formulation, CasADi + Ipopt, cold start, 100 iterations",
}


@dataclass(frozen=True)
class PlanningRobot:
    """Model-derived data shared by every plan at one torso height."""

    model: object
    kin: ArmKinematics
    spheres: RobotSpheres
    goal: GoalModel
    gripper_points: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    vlim: np.ndarray
    torso: float

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.model.arm_joints)

    def neutral_arm(self) -> np.ndarray:
        cfg = self.model.neutral_config()
        return np.array([cfg[n] for n in self.model.arm_joints], dtype=np.float64)


@lru_cache(maxsize=8)
def planning_robot(torso: float = 0.0, m: int = 200, seed: int = 0, opening: float = 0.10) -> PlanningRobot:
    from ..robot.model import FetchModel
    from .config import GripperPointsConfig

    model = FetchModel.default()
    pts = sample_gripper_points(GripperPointsConfig(m=m, seed=seed, opening=opening))
    return PlanningRobot(model=model, kin=ArmKinematics.from_model(model, torso),
                         spheres=RobotSpheres.from_model(model, torso), goal=GoalModel.from_points(pts),
                         gripper_points=pts, lower=np.array(model.arm_lower), upper=np.array(model.arm_upper),
                         vlim=np.array(model.arm_velocity_limit), torso=float(torso))


def _ik_fallback(robot: PlanningRobot):
    from ..robot.ik import solve_ik

    def f(T, q_seed):
        return solve_ik(robot.model, T, q_seed, robot.torso, restarts=6, rng=0).q
    return f


def segment_dt(kept_indices: np.ndarray, dt: float, approach_dt: float, frames=None) -> np.ndarray:
    """Δt of the standoff segment, then dt × (REF frames between consecutive kept poses): the
    rows' ``frames`` when the reference has them (a sparse live reference), else the rows."""
    k = np.asarray(kept_indices)
    x = k if frames is None else np.asarray(frames, dtype=np.float64)[k]
    gaps = np.diff(x).astype(np.float64)
    return np.concatenate([[approach_dt], dt * gaps])


def gripper_states(kept_indices, grasp_index, release_index) -> np.ndarray:
    """Closed (True) per waypoint: from the grasp row until before the release row."""
    k = np.asarray(kept_indices)
    closed = np.zeros(len(k) + 1, dtype=bool)
    if grasp_index is not None:
        end = release_index if release_index is not None else np.inf
        closed[1:] = (k >= grasp_index) & (k < end)
    return closed


def build_field(points_x, T_grasp_x, cfg: PlanConfig) -> PointCloudField | None:
    """The scene's distance field, the grasped object's points near the grasp left out."""
    if points_x is None:
        return None
    near = None if T_grasp_x is None else T_grasp_x[:3, 3][None]
    return PointCloudField.build(points_x, max_distance=0.5, ignore_near=near,
                                 ignore_radius=cfg.stage2.grasp_ignore_radius, voxel=0.01)


def build_fields(points_x, T_grasp_x, T_release_x, cfg: PlanConfig, target_x=None):
    """(field, field_gripper): the scene for the robot (:func:`build_field`) and for the
    gripper's own spheres, which also leaves out the support at the release
    (:func:`.collision_field.support_region`) and, when the secondary object's points
    ``target_x`` are known, every one of them within the same radius of the release, above it
    too (ours: a ring's post or a toaster's slot walls, which the fingers holding the object
    pass close to at the release, as the demonstrator's did); field_gripper is None when that
    removes nothing."""
    field = build_field(points_x, T_grasp_x, cfg)
    r = cfg.stage2.release_ignore_radius
    if field is None or field.empty or T_release_x is None or r <= 0:
        return field, None
    c = T_release_x[:3, 3]
    drop = support_region(field.points, c, r)
    if target_x is not None and len(target_x):
        from scipy.spatial import cKDTree

        near_c = np.linalg.norm(field.points - c, axis=1) <= r
        d, _ = cKDTree(np.asarray(target_x, dtype=np.float64)).query(field.points, distance_upper_bound=0.015)
        drop |= near_c & np.isfinite(d)
    return field, (field.without(drop) if drop.any() else None)


def plan(request: PlanRequest, method: str = "hrt1", fixed_base: bool = False,
         config: PlanConfig | None = None, robot: PlanningRobot | None = None,
         raise_on_failure: bool = True) -> Plan:
    """Plan a trajectory for ``request``; raises NoSolutionFound when there is no plan."""
    config = config or PlanConfig()
    if method not in METHODS:
        raise InputError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    robot = robot or planning_robot(round(request.torso_lift, 6), config.gripper.m, config.gripper.seed,
                                    config.gripper.opening)
    seconds: dict[str, float] = {}
    q_start = robot.neutral_arm() if request.q_start is None else request.q_start
    bad = np.flatnonzero((q_start < robot.lower - 1e-6) | (q_start > robot.upper + 1e-6))
    if len(bad):
        j = int(bad[0])
        raise InputError(f"q_start: joint {robot.joint_names[j]} = {q_start[j]:.4f} rad is outside "
                         f"[{robot.lower[j]:.4f}, {robot.upper[j]:.4f}]")
    t = time.perf_counter()
    refined = refine_reference(request.T_be, request.grasp_index, request.release_index, config.refine,
                               frames=request.frames)
    if method == "ik":  # DITTO executes the raw reference: no outlier removal, no smoothing
        ref = RefineResult(T_be=request.T_be.copy(), kept_indices=np.arange(len(request.T_be)), dropped=())
    else:
        ref = refined
    seconds["refine"] = time.perf_counter() - t

    # Stage I
    stage1: Stage1Result | None = None
    T_bx = np.eye(4)
    if not fixed_base:
        if method == "paper":
            from .baselines import paper_stage1

            T_s1 = np.concatenate([standoff_pose(ref.T_be[0], config.stage2.standoff)[None], ref.T_be])
            stage1 = paper_stage1(robot, T_s1, q_start, config.stage1, request.points_b)
        else:
            # the standoff is a Stage II target too: it is one of Stage I's samples (ours); ik
            # takes hrt1's base, so its Stage I runs on the refined reference as hrt1's does
            T_s1 = np.concatenate([standoff_pose(refined.T_be[0], config.stage2.standoff)[None], refined.T_be])
            stage1 = solve_stage1(robot.kin, robot.goal, T_s1, q_start, robot.lower, robot.upper,
                                  config.stage1, request.points_b,
                                  body_spheres=(robot.spheres.body_c, robot.spheres.body_r))
        seconds["stage1"] = stage1.stats.seconds
        T_bx = stage1.T_bx
    T_xb = invert(T_bx)
    T_xe = T_xb[None] @ ref.T_be
    points_x = None if request.points_b is None else request.points_b @ T_xb[:3, :3].T + T_xb[:3, 3]
    T_target = np.concatenate([standoff_pose(T_xe[0], config.stage2.standoff)[None], T_xe])
    dt = segment_dt(ref.kept_indices, config.stage2.dt, config.stage2.approach_dt, request.frames)
    grasp_row = release_row = None  # both are never dropped by the refinement
    if request.grasp_index is not None:
        grasp_row = T_xe[int(np.flatnonzero(ref.kept_indices == request.grasp_index)[0])]
    if request.release_index is not None:
        release_row = T_xe[int(np.flatnonzero(ref.kept_indices == request.release_index)[0])]
    target_x = None if request.target_b is None else request.target_b @ T_xb[:3, :3].T + T_xb[:3, 3]
    field, field_gripper = build_fields(points_x, grasp_row, release_row, config, target_x)

    # Stage II
    kept = ref.kept_indices
    if method == "hrt1":
        # Stage I's samples are rows of [standoff, refined poses]: the same rows as Stage II's nodes
        # (ref is the refined reference for hrt1)
        if stage1 is None:
            # a fixed base has no Stage I: its sample configurations are solved here all the same
            # (the warm start falls back on them where the chain from q_start changes branch)
            from .stage1 import sample_configurations

            idx, Q_s = sample_configurations(robot.kin, robot.goal, T_target, q_start, robot.lower,
                                             robot.upper, config.stage1)
            seeds = dict(zip(idx.tolist(), Q_s))
        else:
            seeds = dict(zip(stage1.sample_indices.tolist(), stage1.q_samples))
        s2 = solve_stage2(robot.kin, robot.goal, T_target, dt, q_start, robot.lower, robot.upper,
                          robot.vlim, config.stage2, spheres=robot.spheres, field=field,
                          ref_indices=kept, raise_on_failure=raise_on_failure,
                          ik_fallback=_ik_fallback(robot), seeds=seeds, field_gripper=field_gripper)
    elif method == "paper":
        from .baselines import paper_stage2

        s2 = paper_stage2(robot, T_target, dt, q_start, config.stage2, field, kept, raise_on_failure,
                          field_gripper=field_gripper)
    else:
        from .baselines import ik_stage2

        s2, keep_mask = ik_stage2(robot, T_target, dt, q_start, config.stage2, field, field_gripper)
        kept = kept[keep_mask[1:]]
    seconds["stage2"] = s2.stats.seconds

    # TOPP-RA on the cumulative optimization time as path parameter
    s_w = np.concatenate([[0.0], np.cumsum(s2.dt)])
    timed = time_parameterize(s2.q, robot.vlim, config.timing, s_waypoints=s_w,
                              position_limits=(robot.lower, robot.upper))
    seconds["toppra"] = timed.seconds
    rv, ra = timed.max_ratios()
    if rv > 1 + config.timing.tolerance or ra > 1 + config.timing.tolerance:
        raise NoSolutionFound("timed trajectory exceeds the joint limits", status=PlanStatus.LIMITS_VIOLATED.value)
    T_fk_b = T_bx[None] @ robot.kin.fk(s2.q[1:])
    ref_rows = np.searchsorted(ref.kept_indices, kept)
    metrics = tracking_metrics(T_fk_b, ref.T_be[ref_rows])
    return Plan(method=method, joint_names=robot.joint_names,
                base=np.zeros(3) if stage1 is None else stage1.base.copy(), q_waypoints=s2.q,
                kept_indices=kept, dropped=ref.dropped,
                gripper_closed=gripper_states(kept, request.grasp_index, request.release_index),
                torso_lift=request.torso_lift, timed=timed, stage1=stage1, stage2=s2,
                metrics=metrics, seconds=seconds)


#: torso heights [m] Stage I may fall back on (Fetch's torso_lift_joint: 0 .. 0.386 m)
TORSO_CANDIDATES: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.38)


#: a plan "gives way" when a waypoint is further than this from its reference (ours; the
#: e2e benchmark's base re-placement uses the same figures)
GIVE_WAY_M = 0.01
GIVE_WAY_RAD = 0.1


def gives_way(p: Plan) -> bool:
    """Whether Stage II reaches its reference only by deviating (GIVE_WAY_M / GIVE_WAY_RAD)."""
    return bool(p.metrics.max_trans > GIVE_WAY_M or p.metrics.max_rot > GIVE_WAY_RAD)


def plan_base(request: PlanRequest, method: str = "hrt1", config: PlanConfig | None = None,
              torso_candidates: tuple[float, ...] = TORSO_CANDIDATES) -> Plan:
    """Stage I + II with the base free (:func:`plan`), and the torso too when needed (ours; the
    paper keeps the torso where it is): when no base pose reaches every waypoint at the
    request's torso height, or Stage II reaches them only by giving way (:func:`gives_way`),
    the other heights are tried, nearest first, until one plans without giving way; else the
    plan at the request's own height is kept when it has one (a torso move that does not remove
    the give-way is not worth it: the console's sample then drove with the torso at 0.1 m and its
    grasp ended at the edge of reach), or else the closest (the fraction of waypoints within
    1 cm / 0.05 rad, then the largest deviation). The plan says which height it used (``Plan.torso_lift``: raise or lower the
    torso to it before Stage II). A reference held high with a top-down grasp can need a lower
    torso (the arm bends down from the shoulder), one held high and level a higher one."""
    def closeness(p: Plan) -> tuple:
        return (p.metrics.frac_within, -max(p.metrics.max_trans / GIVE_WAY_M, p.metrics.max_rot / GIVE_WAY_RAD))

    best: Plan | None = None
    own: Plan | None = None
    first: NoSolutionFound | None = None
    tried = []
    others = sorted((t for t in torso_candidates if abs(t - request.torso_lift) >= 0.02),
                    key=lambda t: abs(t - request.torso_lift))
    for torso in [float(request.torso_lift), *others]:
        tried.append(round(torso, 3))
        try:
            p = plan(replace(request, torso_lift=torso) if torso != request.torso_lift else request,
                     method=method, fixed_base=False, config=config)
        except NoSolutionFound as exc:
            # the request's own height is tried for reach only; another height may fail any way
            # (its Stage II colliding must not discard a plan already found at the own height)
            if torso == request.torso_lift and exc.status != PlanStatus.UNREACHABLE.value:
                raise
            first = first or exc
            continue
        if not gives_way(p):
            return p
        if torso == request.torso_lift:
            own = p
        elif best is None or closeness(p) > closeness(best):
            best = p
    if own is not None:
        return own
    if best is not None:
        log.info("plan_base: every torso height gives way; kept %.2f m (%.0f %% of the waypoints within "
                 "1 cm / 0.05 rad)", best.torso_lift, 100 * best.metrics.frac_within)
        return best
    raise NoSolutionFound(f"{first} (torso heights tried: {', '.join(f'{t:.2f}' for t in tried)} m)",
                          status=first.status, details=first.details)
