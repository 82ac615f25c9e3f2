"""Typed, frozen configurations of the planning stages, with the HRT1 paper's defaults.

Paper values (DESIGN.md §1): Stage I λ_effort = 0.01, λ_goal = 1; Stage II λ = 150,
λ1 (collision) = 0.02, λ2 (velocity) = 0.01; standoff 0.20 m back along the gripper's approach
axis (gripper_link x); 100 solver iterations; dt = 0.1 s between waypoints (the authors' code,
demos at ~10 fps). Everything else is ours and says so.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import InputError


def _positive(name: str, value: float, allow_zero: bool = False) -> None:
    if not (value >= 0.0 if allow_zero else value > 0.0):
        raise InputError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")


@dataclass(frozen=True)
class GripperPointsConfig:
    """The m points sampled on the gripper surface used by c_goal (in gripper_link)."""

    m: int = 200  # [points] number of surface samples of the embedded gripper shape
    seed: int = 0  # RNG seed of the deterministic sampling
    opening: float = 0.10  # [m] distance between the finger pads of the sampled shape

    def __post_init__(self):
        if self.m < 3:
            raise InputError(f"GripperPointsConfig.m must be >= 3, got {self.m}")
        _positive("GripperPointsConfig.opening", self.opening)


@dataclass(frozen=True)
class RefineConfig:
    """Reference refinement (outliers, near-duplicates, optional smoothing). Ours, not the paper's.

    Outlier rule: pose i is compared with least-squares polynomials in the frame time fitted
    to its kept ±``window`` neighbours (positions; rotation vectors about the nearest
    neighbour): a quadratic through both sides and a line through each side alone, the one
    that explains it best; it is an outlier when it lies more than max(``outlier_min_m``,
    ``outlier_k`` · 1.4826 · median deviation) away in position, or the same with
    ``outlier_min_rad`` in rotation (see :mod:`pipeline.planning.refine`). Near-duplicate rule: a
    pose within ``dup_m`` AND ``dup_rad`` of the last kept pose is dropped. The first pose, the
    last pose, the grasp and the release are never dropped.
    """

    window: int = 4  # [poses] half window of the robust local reference
    outlier_k: float = 3.0  # [-] multiples of the robust (MAD) spread
    outlier_min_m: float = 0.03  # [m] position deviations below this are never outliers
    outlier_min_rad: float = 0.35  # [rad] rotation deviations below this are never outliers
    dup_m: float = 1e-3  # [m] near-duplicate translation threshold
    dup_rad: float = 0.01  # [rad] near-duplicate rotation threshold
    smooth_window: int = 4  # [poses] half window of local-cubic smoothing (ours, on: it halves
    #                         the noise at < 1 mm bias on hand-like paths, see hrt1 bench plan); 0 = off
    smooth_order: int = 3  # [-] polynomial order of the smoother
    smooth_adapt_gamma: float = 1.5  # [-] ours: γ of the per-pose window choice (ICI, refine._smooth);
    #                                    0 = the fixed smooth_window everywhere
    smooth_min_noise_m: float = 0.002  # [m] ours: smooth only a reference whose robust scatter
    #                                    about its local models is at least this (refine: a
    #                                    clean one only gets the smoother's bias)

    def __post_init__(self):
        if self.window < 1:
            raise InputError(f"RefineConfig.window must be >= 1, got {self.window}")
        if self.smooth_window < 0 or (0 < self.smooth_window and 2 * self.smooth_window + 1 <= self.smooth_order):
            raise InputError("RefineConfig.smooth_window must be 0 or give more points than smooth_order")
        for n in ("outlier_k", "outlier_min_m", "outlier_min_rad"):
            _positive(f"RefineConfig.{n}", getattr(self, n))
        for n in ("dup_m", "dup_rad", "smooth_min_noise_m", "smooth_adapt_gamma"):
            _positive(f"RefineConfig.{n}", getattr(self, n), allow_zero=True)


@dataclass(frozen=True)
class Stage1Config:
    """Stage I: base pose (x, y, θ) jointly with N arm configurations (paper Eq. for Stage I)."""

    lambda_effort: float = 0.01  # [cost] / [m² or rad²] paper λ_effort on ‖(x, y, θ)‖²
    lambda_goal: float = 1.0  # [cost] / [m²] paper λ_goal on Σ c_goal
    n_samples: int = 20  # [poses] N reference poses sampled uniformly along the trajectory
    max_iterations: int = 100  # [-] paper: 100 solver iterations
    n_starts: int = 6  # [-] ours: starts screened (batched IK), the cheapest continued; see stage1
    base_radius: float = 0.30  # [m] ours: Fetch footprint radius of the flat-disc clearance term
    #                            (used only without the body's collision spheres, see stage1)
    base_clearance: float = 0.05  # [m] ours: margin kept between the body and the scene
    lambda_footprint: float = 10.0  # [cost] / [m²] ours: body-vs-scene hinge weight
    bounds_margin: float = 1.0  # [m] ours: x_min, x_max = scene cloud xy extent ± this
    floor_z: float = 0.05  # [m] points below this height are floor, ignored by the footprint
    tol: float = 1e-3  # [-] relative decrease (actual and GN-predicted) that stops the solver
    abs_tol: float = 1e-6  # [cost] ours: ... or this absolute decrease: λ_effort · (1 cm)², what
    #                        a base 1 cm off costs (a task reachable from the current base has
    #                        an optimum of cost ~0, where a relative test never stops the solver)
    lambda_reach: float = 1.0  # [cost] / [m²] ours: reach-margin hinge weight (see below)
    reach_fraction: float = 0.95  # [-] ours: a sample's shoulder-to-wrist distance beyond this
    #                               fraction of the straight arm's is penalised (stage1.ReachModel):
    #                               the paper's cost alone puts the base at the edge of reach
    #                               (λ_effort pulls it back until the arm is straight and singular),
    #                               where Stage II cannot follow the path between samples. 0.95
    #                               ≈ elbow bent ≥ 0.63 rad; the weight lets λ_effort's pull
    #                               (≤ 0.02 / m) stretch a hinge by ~1 mm only, and it is 0
    #                               wherever the task is within comfortable reach
    joint_margin: float = 0.0  # [rad] ours, off: Stage I keeps the sampled arm configurations this
    #                            far inside the joint limits (0.1 and 0.2 tried: they move the
    #                            optimum to other, costlier bases and do not fix every case)

    def __post_init__(self):
        for n in ("lambda_effort", "lambda_goal", "base_radius", "bounds_margin", "joint_margin",
                  "lambda_reach", "reach_fraction"):
            _positive(f"Stage1Config.{n}", getattr(self, n),
                      allow_zero=n in ("lambda_effort", "joint_margin", "lambda_reach"))
        if self.n_samples < 1 or self.max_iterations < 1 or self.n_starts < 1:
            raise InputError("Stage1Config: n_samples, max_iterations and n_starts must be >= 1")


@dataclass(frozen=True)
class Stage2Config:
    """Stage II: joint trajectory (paper Eq. for Stage II) and our solver's settings."""

    lambda_goal: float = 150.0  # [cost] / [m²] paper λ on Σ c_goal
    lambda_collision: float = 0.02  # [cost] / [m²] paper λ1 on c_collision
    lambda_velocity: float = 0.01  # [cost] / [(rad/s)²] paper λ2 on Σ ‖q̇‖²
    standoff: float = 0.20  # [m] paper: standoff distance back along gripper_link x
    dt: float = 0.1  # [s] time between consecutive reference poses (authors' code, 10 fps)
    approach_dt: float = 1.0  # [s] ours: time of the standoff -> first pose segment
    max_iterations: int = 100  # [-] paper: 100 solver iterations
    collision_margin: float = 0.03  # [m] hinge starts this far outside a sphere's surface
    self_collision_margin: float = 0.02  # [m] same for arm-vs-body sphere pairs
    grasp_ignore_radius: float = 0.12  # [m] scene points this close to the grasp are the object
    release_ignore_radius: float = 0.12  # [m] ours: scene points this close to the release pose's
    #                                      pad centre and not above it are the support the object
    #                                      is put down on; the gripper's own spheres (palm, fingers)
    #                                      may touch them, the rest of the robot may not
    #                                      (collision_field.support_region); 0 = off
    velocity_margin: float = 0.03  # [-] the solver aims at (1 - this) · limit, then projects
    collision_escalation: tuple[float, ...] = (1e2, 1e4, 1e6, 1e8)  # [-] ours: λ1 factors tried,
    #                          in turn, while the solution still penetrates (stage2.solve_stage2):
    #                          at the paper's λ1 a contact costs less than a 1 mm goal error
    #                          (λ m (1 mm)² = 0.03 vs λ1 (3 cm)² = 2e-5), so only the arm's
    #                          self-motion avoids obstacles; the larger factors let the path give
    #                          way (its errors show in the metrics; reach_tol bounds them)
    escalation_margin: float = 0.005  # [m] ours: the hinge margin while λ1 is escalated (a narrow
    #                          one: the path gives way no further than it must; 5 mm gave 6 mm at
    #                          synth-bottle_on_shelf's grasp where 2 cm gave 8 mm)
    tol: float = 2e-3  # [-] relative cost decrease of an accepted step that stops the solver
    abs_tol_m: float = 1e-4  # [m] ours: ... or an absolute decrease below what tracking ONE
    #                          waypoint this much worse costs, λ · m · abs_tol_m² (3e-4 at the
    #                          paper's λ = 150, m = 200). On a clean reference the goal is met
    #                          after a few steps and the solver then only crawls along the arm's
    #                          curved self-motion valley, lowering λ2 Σ‖q̇‖² by ~0.5 % a step
    #                          (tens of steps for a smoother elbow, no tracking gain)
    reach_tol_m: float = 0.05  # [m] a waypoint farther than this from its target is unreached
    reach_tol_rad: float = 0.30  # [rad] same for rotation (noise within it shows in the metrics)
    warm_stride: int = 8  # [poses] sequential-IK warm start on every k-th pose, interpolated
    retry_deviation_m: float = 0.01  # [m] ours: a solution farther than this from a target (or ...
    retry_deviation_rad: float = 0.1  # [rad] ... this) is solved again from the other warm starts
    #                                   (stage2.warm_start's alternatives); = planner.GIVE_WAY_*

    def __post_init__(self):
        for n in ("lambda_goal", "dt", "approach_dt", "reach_tol_m", "reach_tol_rad", "retry_deviation_m",
                  "retry_deviation_rad"):
            _positive(f"Stage2Config.{n}", getattr(self, n))
        _positive("Stage2Config.abs_tol_m", self.abs_tol_m, allow_zero=True)
        for n in ("lambda_collision", "lambda_velocity", "standoff", "collision_margin",
                  "grasp_ignore_radius", "release_ignore_radius", "escalation_margin"):
            _positive(f"Stage2Config.{n}", getattr(self, n), allow_zero=True)
        if not 0.0 <= self.velocity_margin < 0.5:
            raise InputError("Stage2Config.velocity_margin must be in [0, 0.5)")
        if self.max_iterations < 1 or self.warm_stride < 1:
            raise InputError("Stage2Config: max_iterations and warm_stride must be >= 1")


@dataclass(frozen=True)
class TimingConfig:
    """TOPP-RA time parameterization (velocity and acceleration limits, scalable)."""

    velocity_scale: float = 1.0  # [-] fraction of the joint velocity limits used
    acceleration_limit: float = 1.5  # [rad/s²] per joint (Fetch has none in its URDF; ours)
    acceleration_scale: float = 1.0  # [-] fraction of the acceleration limit used
    sample_dt: float = 0.01  # [s] period of the sampled output (t, q, q̇, q̈)
    gridpoints_per_segment: int = 4  # [-] TOPP-RA grid points per waypoint interval
    max_retries: int = 4  # [-] limit shrink retries when a sampled value exceeds by > tolerance
    tolerance: float = 0.01  # [-] accepted relative excess over the limits (1 %)
    position_overshoot: float = 0.01  # [rad | m] spline overshoot past a position limit clipped (ours)

    def __post_init__(self):
        for n in ("velocity_scale", "acceleration_limit", "acceleration_scale", "sample_dt"):
            _positive(f"TimingConfig.{n}", getattr(self, n))
        if self.velocity_scale > 1.0 or self.acceleration_scale > 1.0:
            raise InputError("TimingConfig: velocity_scale and acceleration_scale must be <= 1")


@dataclass(frozen=True)
class PlanConfig:
    """All stages together."""

    gripper: GripperPointsConfig = field(default_factory=GripperPointsConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)
    timing: TimingConfig = field(default_factory=TimingConfig)
