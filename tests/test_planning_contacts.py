"""Planning: the allowed contacts (grasped object, support at the release) and nothing else."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import NoSolutionFound
from pipeline.planning import PlanConfig, PlanRequest, Stage2Config, plan, planning_robot
from pipeline.planning.collision_field import PointCloudField, support_region
from pipeline.planning.synthetic import hand_like_reference

N = 60


@pytest.fixture(scope="module")
def robot():
    return planning_robot(0.0)


def _support_patch(T_release: np.ndarray, depth: float = 0.035, radius: float = 0.10) -> np.ndarray:
    """A disc of points ``depth`` below the release pose's pad centre: the surface the held
    object is put down on. The palm's collision spheres (5.8 cm radius about the gripper axis)
    reach 2.3 cm into it when the gripper stands at the release pose."""
    g = np.arange(-radius, radius + 1e-9, 0.01)
    X, Y = np.meshgrid(g, g)
    keep = X**2 + Y**2 <= radius**2
    c = T_release[:3, 3]
    return np.stack([c[0] + X[keep], c[1] + Y[keep], np.full(keep.sum(), c[2] - depth)], 1)


def _wall_across_path(T: np.ndarray) -> np.ndarray:
    """A 50 x 60 cm wall of points across the middle of the carry (the gripper must cross it)."""
    y = 0.5 * (T[0, 1, 3] + T[-1, 1, 3])
    xs, zs = np.arange(0.70, 1.20, 0.02), np.arange(0.55, 1.15, 0.02)
    X, Z = np.meshgrid(xs, zs)
    return np.stack([X.ravel(), np.full(X.size, y), Z.ravel()], 1)


def test_support_region_selects_points_below_the_release_only():
    c = np.array([1.0, 0.0, 0.8])
    P = np.array([[1.0, 0.0, 0.77], [1.05, 0.05, 0.75], [1.0, 0.0, 0.85], [1.0, 0.3, 0.77], [1.0, 0.0, 0.8]])
    np.testing.assert_array_equal(support_region(P, c, 0.12), [True, True, False, False, True])


def test_release_allowance_applies_to_the_gripper_spheres_only(robot):
    """A point at a gripper sphere's centre and one at a forearm sphere's centre, both in the
    release allowance: the gripper's sphere is not in contact, the forearm's still is."""
    from pipeline.planning.stage2 import TrajectoryProblem

    s = robot.spheres
    q = robot.neutral_arm()[None]
    G, _, _ = robot.kin.joint_frames(q)
    C = s.centers(G)[0]
    ig = int(np.flatnonzero(s.gripper)[0])
    links = np.array([s.links[k] for k in s.link_of[:s.n_arm]])
    ia = int(np.flatnonzero(links == "forearm_roll_link")[0])
    field = PointCloudField.build(np.stack([C[ig], C[ia]]))
    allowed = field.without(np.array([True, True]))  # both points in the release allowance
    T = robot.kin.fk(q)
    prob = TrajectoryProblem(kin=robot.kin, goal=robot.goal, T_target=np.concatenate([T, T]), dt=np.ones(1),
                             lower=robot.lower, upper=robot.upper, vlim=robot.vlim, cfg=Stage2Config(),
                             spheres=s, field=field, field_gripper=allowed)
    d = prob._scene_distance_all(C[None], upper=1.0)[0]
    assert d[ia] == pytest.approx(0.0, abs=1e-12)  # the forearm sphere still sees its point
    assert d[ig] == 1.0  # the gripper's sphere sees no point at all
    scene, _ = prob.clearances(np.concatenate([q, q]))
    assert scene < 0.0  # the forearm's contact is a collision


def test_placing_on_a_support_is_allowed_at_the_release(robot):
    T = hand_like_reference(N)
    pts = _support_patch(T[-1])
    req = PlanRequest.build(T, points_b=pts, grasp_index=0, release_index=N - 1)
    p = plan(req, "hrt1", fixed_base=True, robot=robot)
    assert p.stage2.min_clearance >= 0.0 and p.stage2.min_self_distance >= 0.0
    assert p.stage2.trans_err[-1] < 2e-3  # the object is put down where the reference puts it
    assert p.metrics.e_trans <= 2e-3 and p.metrics.e_rot <= 0.02
    # without the allowance the same support is an obstacle: the gripper is pushed off the
    # release pose (or there is no plan at all)
    off = PlanConfig(stage2=Stage2Config(release_ignore_radius=0.0))
    try:
        p0 = plan(req, "hrt1", fixed_base=True, robot=robot, config=off)
    except NoSolutionFound:
        return
    assert p0.stage2.trans_err[-1] > 1e-2


def test_a_real_collision_on_the_path_still_fails(robot):
    """The allowances (grasp and release) do not hide an obstacle the path runs through."""
    T = hand_like_reference(N)
    pts = np.concatenate([_support_patch(T[-1]), _wall_across_path(T)])
    req = PlanRequest.build(T, points_b=pts, grasp_index=0, release_index=N - 1)
    with pytest.raises(NoSolutionFound) as ei:
        plan(req, "hrt1", fixed_base=True, robot=robot)
    assert ei.value.status in ("collision", "unreachable")
    r = ei.value.details["result"]
    # the path is pushed off the wall (beyond the reach tolerance) or stays in it
    assert r.min_clearance < 0.0 or np.max(r.trans_err) > Stage2Config().reach_tol_m


def test_escalation_clears_a_contact_the_self_motion_cannot(robot):
    """A plate 1 cm into the forearm's path while the gripper tracks the reference: the paper's
    λ1 alone leaves it in contact; the escalated λ1 clears it, the path still tracked."""
    T = hand_like_reference(N)
    s = robot.spheres
    q0 = plan(PlanRequest.build(T, grasp_index=0, release_index=N - 1), "hrt1", fixed_base=True,
              robot=robot).q_waypoints
    G, _, _ = robot.kin.joint_frames(q0)
    C = s.centers(G)
    links = np.array([s.links[k] for k in s.link_of[:s.n_arm]])
    c = C[N // 2, int(np.flatnonzero(links == "forearm_roll_link")[0])]
    g = np.arange(-0.04, 0.041, 0.01)
    X, Y = np.meshgrid(g, g)

    def plate(z):  # 8 x 8 cm of points at height z under the forearm
        return np.stack([c[0] + X.ravel(), c[1] + Y.ravel(), np.full(X.size, z)], 1)

    def clearance(z):  # of the unobstructed plan
        d, _ = PointCloudField.build(plate(z)).distance(C, upper=1.0)
        return float(np.min(d - s.radius[None]))

    lo, hi = c[2] - 0.4, c[2]  # the height where the plate reaches 1 cm into the arm
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if clearance(mid) < -0.01 else (mid, hi)
    req = PlanRequest.build(T, points_b=plate(lo), grasp_index=0, release_index=N - 1)
    paper_only = PlanConfig(stage2=Stage2Config(collision_escalation=()))
    p0 = plan(req, "hrt1", fixed_base=True, robot=robot, config=paper_only, raise_on_failure=False)
    assert p0.stage2.min_clearance < -5e-3
    p = plan(req, "hrt1", fixed_base=True, robot=robot)
    assert p.stage2.min_clearance >= 0.0
    assert p.metrics.e_trans <= 2e-3 and p.metrics.e_rot <= 0.02


def _table(x0: float, z: float, legs: bool = True) -> np.ndarray:
    """A table top (x from x0 to x0 + 0.8, |y| <= 0.6, height z) and its four legs, as points."""
    xs, ys = np.arange(x0, x0 + 0.8, 0.02), np.arange(-0.6, 0.61, 0.02)
    X, Y = np.meshgrid(xs, ys)
    top = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    if not legs:
        return top
    zs = np.arange(0.06, z, 0.02)
    leg = [np.stack([np.full(zs.size, x), np.full(zs.size, y), zs], 1)
           for x in (x0 + 0.03, x0 + 0.77) for y in (-0.57, 0.57)]
    return np.concatenate([top] + leg)


def test_stage1_base_may_stand_under_a_table_top():
    """The task 0.25 m beyond reach over a table whose edge is 0.45 m ahead (torso 0.3 m, as in
    the synthetic scenes): Stage I moves the base up to the table, its body clear of the top
    and the legs, and the plan succeeds."""
    robot = planning_robot(0.3)
    T = hand_like_reference(N, start=(1.25, -0.15, 0.95))
    pts = _table(0.45, 0.72)
    p = plan(PlanRequest.build(T, points_b=pts, torso_lift=0.3, grasp_index=0, release_index=N - 1), "hrt1",
             fixed_base=False, robot=robot)
    assert p.base[0] > 0.15
    c, s = np.cos(p.base[2]), np.sin(p.base[2])
    body = robot.spheres.body_c @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + [p.base[0], p.base[1], 0]
    d, _ = PointCloudField.build(pts).distance(body, upper=1.0)
    assert np.all(d - robot.spheres.body_r >= 0.0)
    assert p.stage2.min_clearance >= 0.0
    assert p.metrics.e_trans <= 2e-3 and p.metrics.e_rot <= 0.02


def test_secondary_object_points_near_the_release_are_allowed_for_the_gripper_at_any_height():
    from pipeline.planning import PlanConfig
    from pipeline.planning.planner import build_fields

    T_rel = np.eye(4)
    T_rel[:3, 3] = [0.6, 0.0, 0.8]
    post = np.array([[0.6, 0.0, 0.84], [0.6, 0.0, 0.86]])  # 4-6 cm above the release: a ring's post
    shelf = np.array([[0.6, 0.0, 0.88]])  # above it too, but not the secondary object
    far = np.array([[0.9, 0.0, 0.84]])  # the secondary object, 30 cm away
    P = np.vstack([post, shelf, far])
    cfg = PlanConfig()
    field, fg = build_fields(P, None, T_rel, cfg, target_x=np.vstack([post, far]))
    assert fg is not None and len(fg.points) == len(field.points) - 2
    kept = {tuple(np.round(p, 3)) for p in fg.points}
    assert tuple(shelf[0]) in kept and tuple(far[0]) in kept
    field, fg = build_fields(P, None, T_rel, cfg)  # without the secondary object's points: only below
    assert fg is None
