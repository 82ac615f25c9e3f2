"""Planning: costs, refinement, Stage I/II, TOPP-RA, metrics, bad input, CLI round trip."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.errors import InputError, NoSolutionFound
from pipeline.geometry import make_T, planar_T, random_rotation
from pipeline.planning import PlanConfig, PlanRequest, Stage2Config, plan, planning_robot
from pipeline.planning.costs import GoalModel, c_goal_points, sample_gripper_points
from pipeline.planning.metrics import tracking_metrics
from pipeline.planning.refine import refine_reference
from pipeline.planning.synthetic import add_noise, fk_reference, hand_like_reference, obstacle_cloud
from pipeline.planning.timing import time_parameterize

RNG = np.random.default_rng(42)


@pytest.fixture(scope="module")
def robot():
    return planning_robot(0.0)


def _random_T(rng, n):
    return make_T(random_rotation(rng, n), rng.normal(0, 0.5, (n, 3)))


def test_compact_goal_cost_equals_point_definition():
    P = sample_gripper_points()
    g = GoalModel.from_points(P)
    A, B = _random_T(RNG, 20), _random_T(RNG, 20)
    compact = np.sum((g.features(A) - g.features(B)) ** 2, axis=1)
    np.testing.assert_allclose(compact, c_goal_points(A, B, P), rtol=1e-10, atol=1e-12)


def test_goal_jacobian_matches_finite_differences(robot):
    q = RNG.uniform(-1, 1, (3, 7))
    f_ref = robot.goal.features(_random_T(RNG, 3))
    T, J = robot.kin.fk_jac(q)
    _, Jr = robot.goal.residual_jac(T, J, f_ref)
    eps = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        fp = robot.goal.features(robot.kin.fk(q + dq))
        fm = robot.goal.features(robot.kin.fk(q - dq))
        np.testing.assert_allclose(Jr[:, :, j], (fp - fm) / (2 * eps), atol=1e-6)


def test_poe_kinematics_match_the_robot_model(robot):
    for q in RNG.uniform(robot.lower / 2, robot.upper / 2, (5, 7)):
        np.testing.assert_allclose(robot.kin.fk(q[None])[0], robot.model.arm_fk(q, 0.0), atol=1e-12)
        np.testing.assert_allclose(robot.kin.fk_jac(q[None])[1][0], robot.model.arm_jacobian(q, 0.0), atol=1e-10)


def test_refine_drops_outliers_and_duplicates_keeps_first():
    T = hand_like_reference(120)
    Tn, out = add_noise(T, np.random.default_rng(3), sigma_pos=0.002, sigma_rot=0.01, outlier_frac=0.05)
    Tn = np.concatenate([Tn[:50], Tn[49:50], Tn[50:]])  # an exact duplicate at row 50
    r = refine_reference(Tn, grasp_index=0, release_index=len(Tn) - 1)
    dropped = {i: why for i, why in r.dropped}
    out_rows = [i if i < 50 else i + 1 for i in out]
    assert all(i in dropped and dropped[i].startswith("outlier") for i in out_rows)
    assert dropped[50].startswith("near-duplicate")
    assert r.kept_indices[0] == 0 and r.kept_indices[-1] == len(Tn) - 1
    assert len(r.kept_indices) + len(r.dropped) == len(Tn)


def _wipe_reference(rng, noise_m=0.0):
    """A carry (30 frames), then 3 back-and-forth strokes of 6 cm at 3 frames per stroke (a
    wipe at 10 fps), then a rest (15 frames); positions only, the rotation fixed."""
    carry = np.linspace([0.9, -0.2, 0.9], [0.8, 0.1, 0.8], 30)
    u = np.array([0, 1, 2, 3, 2, 1] * 3 + [0], float) / 3.0  # 0 -> 6 cm -> 0, three times
    strokes = carry[-1] + np.outer(0.06 * u, [1.0, 0.0, 0.0])
    rest = np.repeat(strokes[-1:], 15, axis=0) + np.outer(np.linspace(0, 0.02, 15), [0, 0, 1.0])
    P = np.concatenate([carry, strokes[1:], rest[1:]])
    T = np.tile(np.eye(4), (len(P), 1, 1))
    T[:, :3, :3] = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)
    T[:, :3, 3] = P + rng.normal(0, noise_m, P.shape)
    return T, P, slice(29, 48)


def test_refine_smoothing_keeps_fast_strokes_and_still_smooths_noise():
    """The adaptive (ICI) window keeps a wipe's strokes of 3 frames that the fixed ±4-pose
    cubic erases, and still takes out most of the noise where the hand moves slowly."""
    from pipeline.planning.config import RefineConfig

    rng = np.random.default_rng(5)
    T, P, wipe = _wipe_reference(rng, noise_m=0.003)
    travel = lambda X: np.linalg.norm(np.diff(X[wipe], axis=0), axis=1).sum()  # noqa: E731
    fixed = refine_reference(T, 0, len(T) - 1, cfg=RefineConfig(smooth_adapt_gamma=0.0, dup_m=0.0))
    adapt = refine_reference(T, 0, len(T) - 1, cfg=RefineConfig(dup_m=0.0))
    assert fixed.smoothed and adapt.smoothed and len(adapt.kept_indices) == len(T)
    assert travel(fixed.T_be[:, :3, 3]) < 0.6 * travel(P)  # the strokes flattened
    assert travel(adapt.T_be[:, :3, 3]) > 0.7 * travel(P)  # 0.77-0.91 over seeds 0-4; fixed: 0.31-0.34
    slow = slice(3, 27)  # the carry: smoothed (noise well below the raw 3 mm per axis)
    err = lambda X: np.sqrt(np.mean((X[slow] - P[slow]) ** 2))  # noqa: E731
    assert err(adapt.T_be[:, :3, 3]) < 0.7 * err(T[:, :3, 3])


def _fk_request(robot, n, rng):
    """FK of a smooth joint path that stays in limits and clear of self-collision."""
    from pipeline.planning.stage2 import TrajectoryProblem

    for _ in range(100):
        T, Q = fk_reference(robot.kin, n, rng, amplitude=0.3)
        if not ((Q >= robot.lower).all() and (Q <= robot.upper).all()):
            continue
        prob = TrajectoryProblem(kin=robot.kin, goal=robot.goal, T_target=T, dt=np.full(n - 1, 0.1),
                                 lower=robot.lower, upper=robot.upper, vlim=robot.vlim,
                                 cfg=Stage2Config(), spheres=robot.spheres)
        if prob.clearances(Q)[1] > 0.02:
            return T, Q
    raise RuntimeError("no collision-free reference found")


def test_stage2_tracks_reachable_reference_within_bounds(robot):
    T, Q = _fk_request(robot, 80, np.random.default_rng(7))
    req = PlanRequest.build(T, q_start=Q[0])
    p = plan(req, "hrt1", fixed_base=True, robot=robot)
    assert p.metrics.e_trans <= 2e-3 and p.metrics.e_rot <= 0.02
    assert p.stage2.max_vel_ratio <= 1.0 + 1e-9
    q = p.q_waypoints
    assert (q >= robot.lower - 1e-12).all() and (q <= robot.upper + 1e-12).all()
    steps = np.abs(np.diff(q, axis=0))
    assert (steps <= robot.vlim * p.stage2.dt[:, None] + 1e-9).all()
    rv, ra = p.timed.max_ratios()
    assert rv <= 1.01 and ra <= 1.01
    d = p.to_json()
    assert len(d["q_waypoints"]) == len(d["kept_indices"]) + 1


def test_velocity_bounds_hold_when_the_reference_is_too_fast(robot):
    T, Q = _fk_request(robot, 40, np.random.default_rng(11))
    cfg = PlanConfig(stage2=Stage2Config(dt=0.01, reach_tol_m=1.0, reach_tol_rad=3.0))
    p = plan(PlanRequest.build(T, q_start=Q[0]), "hrt1", fixed_base=True, config=cfg, robot=robot)
    assert 0.9 < p.stage2.max_vel_ratio <= 1.0 + 1e-9  # bound active and held


def test_collision_clearance_with_obstacles(robot):
    T = hand_like_reference(60)
    pts = obstacle_cloud(T, np.random.default_rng(0))
    p = plan(PlanRequest.build(T, points_b=pts, grasp_index=0, release_index=59), "hrt1",
             fixed_base=True, robot=robot)
    assert p.stage2.min_clearance >= 0.0 and p.stage2.min_self_distance >= 0.0


def test_stage1_recovers_a_base_move(robot):
    T, Q = _fk_request(robot, 40, np.random.default_rng(5))
    A = planar_T(0.4, -0.2, 0.3)
    req = PlanRequest.build(A[None] @ T, q_start=Q[0])
    p = plan(req, "hrt1", fixed_base=False, robot=robot)
    assert p.stage1 is not None and np.max(p.stage1.trans_err) < 2e-3
    assert p.metrics.e_trans <= 2e-3 and p.metrics.e_rot <= 0.02


def test_noisy_reference_beats_ik_against_clean(robot):
    T = hand_like_reference(100)
    Tn, _ = add_noise(T, np.random.default_rng(1))
    req = PlanRequest.build(Tn, grasp_index=0, release_index=99)
    errs = {}
    for method in ("hrt1", "ik"):
        p = plan(req, method, fixed_base=True, robot=robot)
        rows = p.kept_indices
        T_fk = robot.kin.fk(p.q_waypoints[1:])
        errs[method] = tracking_metrics(T_fk, T[rows])
    assert errs["hrt1"].e_trans < errs["ik"].e_trans and errs["hrt1"].e_rot < errs["ik"].e_rot


def test_unreachable_waypoints_raise_with_indices(robot):
    T = hand_like_reference(40, carry=(0.0, 1.4, 0.0))
    with pytest.raises(NoSolutionFound) as ei:
        plan(PlanRequest.build(T), "hrt1", fixed_base=True, robot=robot)
    assert ei.value.status == "unreachable" and len(ei.value.details["unreachable"]) > 0


def test_toppra_output_within_limits():
    rng = np.random.default_rng(0)
    Q = np.cumsum(rng.normal(0, 0.01, (120, 7)), axis=0)
    v = np.full(7, 1.0)
    tr = time_parameterize(Q, v)
    rv, ra = tr.max_ratios()
    assert rv <= 1.01 and ra <= 1.01
    np.testing.assert_allclose(tr.q[0], Q[0], atol=1e-9)
    np.testing.assert_allclose(tr.q[-1], Q[-1], atol=1e-9)
    assert abs(tr.qd[0]).max() < 1e-6 and abs(tr.qd[-1]).max() < 1e-6



def test_toppra_clips_spline_overshoot_at_position_limits():
    # waypoints that rest on joint 0's upper limit: the cubic spline passes it between them
    t = np.linspace(0.0, 1.0, 40)
    Q = np.zeros((40, 2))
    Q[:, 0] = np.minimum(2.16, 1.6 + 1.2 * np.sin(np.pi * t))
    Q[:, 1] = 0.3 * t
    lo, hi = np.array([-2.16, -1.0]), np.array([2.16, 1.0])
    raw = time_parameterize(Q, np.ones(2))
    assert raw.q[:, 0].max() > 2.16 + 1e-5  # the overshoot this guards against
    tr = time_parameterize(Q, np.ones(2), position_limits=(lo, hi))
    assert tr.q[:, 0].max() <= 2.16 and tr.q[:, 0].min() >= -2.16
    np.testing.assert_allclose(tr.q[-1], Q[-1], atol=1e-9)
    with pytest.raises(NoSolutionFound, match="joint 0's limit by"):
        time_parameterize(Q, np.ones(2), position_limits=(lo, hi - np.array([0.05, 0.0])))
    with pytest.raises(InputError, match="position_limits"):
        time_parameterize(Q, np.ones(2), position_limits=(lo[:1], hi))
    # a cubic that swings far past the limit (a sharp turn, close path parameters) is retimed
    # on a monotone path, which stays within the waypoints' range
    Q2 = np.stack([[0.0, 1.5, 1.6, 1.5, 0.0], np.linspace(0, 0.5, 5)], 1)
    s2 = np.array([0.0, 0.1, 1.0, 1.9, 2.0])
    assert time_parameterize(Q2, np.ones(2), s_waypoints=s2).q[:, 0].max() > 2.0
    tr2 = time_parameterize(Q2, np.ones(2), s_waypoints=s2, position_limits=(-np.full(2, 2.0), np.array([1.6, 2.0])))
    assert tr2.q[:, 0].max() <= 1.6 and max(tr2.max_ratios()) <= 1.01
    np.testing.assert_allclose(tr2.q[-1], Q2[-1], atol=1e-9)


@pytest.mark.parametrize("bad, match", [
    (np.zeros((0, 4, 4)), "empty"),
    (np.eye(4)[None], "one-pose"),
    (np.full((3, 4, 4), np.nan), "NaN"),
    (np.tile(np.diag([2.0, 1, 1, 1]), (3, 1, 1)), "rigid"),
    (np.zeros((3, 3, 3)), "shape"),
])
def test_bad_trajectories(bad, match):
    with pytest.raises(InputError, match=match):
        PlanRequest.build(bad)


def test_bad_scene_and_start(robot):
    T = hand_like_reference(10)
    with pytest.raises(InputError, match="empty"):
        PlanRequest.build(T, points_b=np.zeros((0, 3)))
    with pytest.raises(InputError, match="points_b"):
        PlanRequest.build(T, points_b=np.zeros((5, 2)))
    with pytest.raises(InputError, match="q_start"):
        PlanRequest.build(T, q_start=np.full(7, 3.0), lower=robot.lower, upper=robot.upper)
    with pytest.raises(InputError, match="q_start"):
        PlanRequest.build(T, q_start=np.zeros(6))


def test_cli_round_trip_and_failure(tmp_path, capsys):
    from server.cli import main

    T = hand_like_reference(30)
    ref = tmp_path / "ref.npz"
    np.savez(ref, T_be=T, grasp_index=0, release_index=29)
    out = tmp_path / "plan.json"
    assert main(["plan", str(ref), "--out", str(out), "--fixed-base"]) == 0
    d = json.loads(out.read_text())
    for key in ("joint_names", "base", "q_waypoints", "kept_indices", "timed", "solver", "metrics"):
        assert key in d
    assert d["base"] == {"x": 0.0, "y": 0.0, "theta": 0.0}
    assert len(d["q_waypoints"]) == len(d["kept_indices"]) + 1 and len(d["joint_names"]) == 7
    assert d["metrics"]["e_trans"] <= 2e-3
    far = tmp_path / "far.npz"
    np.savez(far, T_be=hand_like_reference(30, carry=(0.0, 1.4, 0.0)))
    out2 = tmp_path / "far.json"
    assert main(["plan", str(far), "--out", str(out2), "--fixed-base"]) == 1
    assert "out of reach" in capsys.readouterr().err and not out2.exists()
    bad = tmp_path / "bad.npz"
    np.savez(bad, T_be=np.eye(4)[None])
    assert main(["plan", str(bad), "--out", str(tmp_path / "x.json")]) == 1


def _stage1_inputs(robot):
    from pipeline.planning.costs import standoff_pose

    T = planar_T(0.6, 0.3, 0.4)[None] @ hand_like_reference(100)
    ref = refine_reference(T, 0, 99)
    return np.concatenate([standoff_pose(ref.T_be[0], 0.2)[None], ref.T_be])


def test_stage1_does_not_depend_on_the_start(robot):
    """A single start from very different base guesses reaches a solution of the same cost
    (and the default multi-start run the same), with every sample reached."""
    from pipeline.planning import Stage1Config
    from pipeline.planning.stage1 import solve_stage1

    T_s1 = _stage1_inputs(robot)
    q0 = robot.neutral_arm()
    default = solve_stage1(robot.kin, robot.goal, T_s1, q0, robot.lower, robot.upper)
    one = Stage1Config(n_starts=1)
    costs = [default.stats.cost]
    for guess in ([0.0, 0.0, 0.0], [1.2, -0.6, -1.0], [0.2, 0.9, 1.5], [0.8, 0.4, 0.45]):
        r = solve_stage1(robot.kin, robot.goal, T_s1, q0, robot.lower, robot.upper, one,
                         initial_bases=[guess])
        assert r.starts == 1
        assert np.max(r.trans_err) < 2e-3 and np.max(r.rot_err) < 0.02
        costs.append(r.stats.cost)
    costs = np.array(costs)
    assert costs.max() <= costs.min() * 1.05, costs


def test_self_collision_broad_phase_is_exact(robot):
    """The link-bounding-sphere broad phase returns exactly the narrow-phase pair set."""
    s = robot.spheres
    Q = np.random.default_rng(3).uniform(robot.lower * 0.8, robot.upper * 0.8, (60, 7))
    G, _, _ = robot.kin.joint_frames(Q)
    C = s.centers(G)
    Gk = G[:, s.depth]
    np.testing.assert_allclose(C, np.einsum("bsij,sj->bsi", Gk[..., :3, :3], s.c0) + Gk[..., :3, 3], atol=1e-12)
    Ca = s._all_centers(C)
    dist = np.linalg.norm(Ca[:, s.lp_I] - Ca[:, s.lp_J], axis=-1) - s._rb[s.lp_I] - s._rb[s.lp_J]
    for margin in (0.02, 0.1):
        b, i, j, _, _, _ = s.self_pairs(C, margin)
        bb, pp = np.nonzero(dist < margin)
        assert set(zip(b.tolist(), i.tolist(), j.tolist())) == set(zip(bb.tolist(), s.lp_I[pp].tolist(), s.lp_J[pp].tolist()))


def test_batched_ik_reaches_fk_targets(robot):
    from pipeline.planning.stage1 import ik_batch

    rng = np.random.default_rng(4)
    Q = rng.uniform(robot.lower * 0.6, robot.upper * 0.6, (30, 7))
    _, c = ik_batch(robot.kin, robot.goal, robot.kin.fk(Q), Q + rng.normal(0, 0.05, Q.shape),
                     robot.lower, robot.upper, iters=30)
    assert np.all(c < robot.goal.m * 1e-8)


@pytest.mark.parametrize("n", [100, 400])
def test_base_move_bench_case_plans_accurately(robot, n):
    """The bench's base-move case (the task 0.6 m ahead, turned 0.4 rad), which the paper's
    Stage I cost alone places at the edge of reach (a straight arm, then a wrist flip in
    Stage II): it plans, with every waypoint tracked, from a base with reach margin."""
    from pipeline.planning.stage1 import ReachModel

    T = planar_T(0.6, 0.3, 0.4)[None] @ hand_like_reference(n)
    p = plan(PlanRequest.build(T, grasp_index=0, release_index=n - 1), "hrt1", fixed_base=False, robot=robot)
    assert p.stage2.status.value in ("success", "max_iterations")
    assert p.metrics.e_trans <= 2e-3 and p.metrics.e_rot <= 0.02
    assert np.max(p.stage2.trans_err) <= 5e-3
    reach = ReachModel.from_kinematics(robot.kin, p.stage1.T_bx[None] @ p.stage2.T_target, 1.0)
    d, _ = reach.distance(np.asarray(p.base))
    assert d.max() <= 0.97 * reach.max_reach  # the hinge at 0.95, stretched ~1 mm at most


def test_warm_start_unwraps_continuous_joints(robot):
    from pipeline.planning.stage2 import unwrap_toward

    q = np.array([0.1, 0.2, 3.0, 0.3, -3.0, 0.4, 6.0])
    ref = np.array([0.1, 0.2, -3.2, 0.3, 3.2, 0.4, -0.2])
    u = unwrap_toward(q, ref, robot.lower, robot.upper)
    np.testing.assert_allclose(u, [0.1, 0.2, 3.0 - 2 * np.pi, 0.3, -3.0 + 2 * np.pi, 0.4, 6.0 - 2 * np.pi])
    np.testing.assert_allclose(robot.kin.fk(u[None]), robot.kin.fk(q[None]), atol=1e-12)


def _path_clearance(robot, Q, points, per_segment=8):
    from scipy.spatial import cKDTree

    Q = np.asarray(Q)
    w = np.linspace(0.0, 1.0, per_segment, endpoint=False)
    dense = np.vstack([(Q[:-1, None] * (1 - w)[None, :, None] + Q[1:, None] * w[None, :, None]).reshape(-1, Q.shape[1]),
                       Q[-1:]])
    G, _, _ = robot.kin.joint_frames(dense)
    C = robot.spheres.centers(G)
    d, _ = cKDTree(points).query(C.reshape(-1, 3))
    return float((d.reshape(C.shape[:2]) - robot.spheres.radius[None]).min())


def test_lead_in_to_the_standoff_is_planned_around_the_scene(robot):
    T = hand_like_reference(30)
    free = plan(PlanRequest.build(T), "hrt1", fixed_base=True, robot=robot)
    d = free.to_json()
    assert d["solver"]["lead_in_clearance_m"] is None and d["solver"]["lead_in_self_distance_m"] > 0
    q0 = robot.neutral_arm()
    np.testing.assert_allclose(d["lead_in_q"][0], q0)
    np.testing.assert_allclose(d["lead_in_q"][-1], free.q_waypoints[0])
    # a blob where the straight move from the start joints to the standoff puts the wrist midway
    q_mid = 0.5 * (q0 + free.q_waypoints[0])
    p_mid = robot.kin.fk(q_mid[None])[0][:3, 3]
    blob = p_mid + np.random.default_rng(0).normal(0.0, 0.01, (300, 3))
    res = plan(PlanRequest.build(T, points_b=blob), "hrt1", fixed_base=True, robot=robot)
    straight = np.stack([q0, res.q_waypoints[0]])
    assert _path_clearance(robot, straight, blob, 16) < -0.01  # the straight move goes through it
    lead = np.asarray(res.to_json()["lead_in_q"])
    np.testing.assert_allclose(lead[0], q0, atol=1e-9)
    np.testing.assert_allclose(lead[-1], res.q_waypoints[0], atol=1e-9)
    assert _path_clearance(robot, lead, blob) >= -1e-3  # the planned lead-in goes around it
    assert res.to_json()["solver"]["lead_in_clearance_m"] >= -1e-3


def test_pieces_follow_the_lead_in_and_refuse_a_moved_arm():
    from pipeline.planning.segments import gripper_pieces

    Q = np.zeros((4, 2)) + [[1.0, 1.0]]
    lead = np.array([[0.0, 0.0], [0.5, 0.8], [1.0, 1.0]])
    pieces = gripper_pieces(Q, np.zeros(4, bool), q_start=np.array([0.001, 0.0]), lead_in=lead)
    np.testing.assert_allclose(pieces[0].q, [[0.001, 0.0], [0.5, 0.8], [1.0, 1.0]])
    assert list(pieces[0].rows) == [-1, -1, 0]
    with pytest.raises(InputError, match="moved since the plan"):
        gripper_pieces(Q, np.zeros(4, bool), q_start=np.array([0.3, 0.0]), lead_in=lead)


@pytest.mark.parametrize("start, path, ok", [(-0.04, -0.036, True), (-0.04, -0.06, False), (0.1, -0.002, False),
                                             (0.1, 0.02, True), (None, -0.0005, True)])
def test_lead_in_may_not_go_deeper_than_it_starts(start, path, ok):
    from pipeline.planning.result import lead_in_ok

    assert lead_in_ok({"lead_in_clearance_m": path, "lead_in_self_distance_m": None,
                       "lead_in_start_clearance_m": start}) is ok


def test_plan_base_falls_back_on_another_torso_height():
    from pipeline.planning import plan_base

    T = hand_like_reference(20)
    T[:, 2, 3] += 0.55  # 1.3-1.45 m up: out of reach with the torso down
    req = PlanRequest.build(T, torso_lift=0.0)
    with pytest.raises(NoSolutionFound) as ei:
        plan(req, "hrt1", fixed_base=False)
    assert ei.value.status == "unreachable"
    res = plan_base(req)
    assert res.torso_lift > 0.05 and res.stage2.status.value == "success"
    # the nearest height that plans without giving way (0.1 m since Stage II retries other IK
    # branches: 3.8 mm / 0.08 rad; 0.2 m before, 2.6 mm / 0.05 rad)
    from pipeline.planning.planner import gives_way

    assert not gives_way(res) and res.metrics.max_trans < 0.005, res.metrics


def test_plan_base_tries_other_torso_heights_when_the_plan_gives_way():
    """At 1.25-1.4 m with the torso down a base pose reaches every waypoint, but Stage II only
    by giving way (0.1 rad); a higher torso tracks the reference."""
    from pipeline.planning import plan_base
    from pipeline.planning.planner import gives_way

    T = hand_like_reference(20)
    T[:, 2, 3] += 0.5
    req = PlanRequest.build(T, torso_lift=0.0)
    low = plan(req, "hrt1", fixed_base=False)
    assert gives_way(low)
    res = plan_base(req)
    assert res.torso_lift > 0.05 and not gives_way(res), res.metrics
    with pytest.raises(NoSolutionFound, match="torso heights tried"):
        T_far = T.copy()
        T_far[:, 2, 3] += 1.5  # 3 m up: nothing reaches it
        plan_base(PlanRequest.build(T_far, torso_lift=0.0))


def test_plan_base_keeps_its_own_plan_when_another_torso_height_collides(monkeypatch):
    """A plan that gives way at the request's height is kept when a higher torso's Stage II fails
    on a collision (e2e ring_on_hook: that failure used to end plan_base)."""
    from pipeline.planning import planner
    from pipeline.planning.planner import gives_way

    real = planner.plan
    tried = []

    def plan_or_collide(request, method="hrt1", fixed_base=False, config=None):
        tried.append(round(float(request.torso_lift), 2))
        if request.torso_lift > 0.05:  # fault injection: every other height collides
            raise NoSolutionFound("Stage II: no plan: the arm collides", status="collision")
        return real(request, method=method, fixed_base=fixed_base, config=config)

    monkeypatch.setattr(planner, "plan", plan_or_collide)
    T = hand_like_reference(20)
    T[:, 2, 3] += 0.5  # gives way with the torso down (previous test)
    res = planner.plan_base(PlanRequest.build(T, torso_lift=0.0))
    assert res.torso_lift == 0.0 and gives_way(res)
    assert len(tried) == len(planner.TORSO_CANDIDATES)  # every other height was tried


def test_stage2_warm_start_keeps_to_stage1s_branch_where_the_start_branch_meets_a_limit():
    """A real e2e reference (box_from_shelf, placement 102, the base re-placed after the second look):
    the IK chain started from the arm's current joints runs into the wrist-flex limit 10 waypoints in and
    has to flip the wrist there (18x the velocity limit in one step), which Stage II cannot smooth: the
    grasp and lift were 2-4 cm off ("out of reach"). Started on Stage I's branch, which reaches every
    sample from the chosen base, the chain has no such step and the plan tracks within 2 mm."""
    from pathlib import Path

    import pipeline.planning.stage2 as S2
    from pipeline.planning.planner import plan_base

    req = PlanRequest.from_npz(Path(__file__).parent / "data" / "box_from_shelf_p102_ref.npz")
    steps = []
    orig = S2.warm_start

    def spy(prob, *a, **k):
        Q = orig(prob, *a, **k)
        steps.append(float(np.max(np.abs(np.diff(Q, axis=0)) / (prob.vlim * prob.dt[:, None]))))
        return Q

    S2.warm_start = spy
    try:
        p = plan_base(req)
    finally:
        S2.warm_start = orig
    assert p.torso_lift == pytest.approx(req.torso_lift)  # the request's own height plans
    assert steps[0] < S2._BRANCH_JUMP
    assert p.metrics.max_trans < 0.002 and p.metrics.frac_within == 1.0


def test_a_fixed_base_plan_gets_stage1s_sample_configurations_too():
    """The same trial's reference after the base was re-placed and driven to (4 mm off): planned with
    the base where it is, there is no Stage I, and the chain from the current joints flips the wrist
    twice (27x and 29x the velocity limit); Stage II was 'out of reach' on 29 rows. The fixed-base plan
    now solves Stage I's sample configurations at the current base for the warm start to fall back on."""
    from pathlib import Path

    req = PlanRequest.from_npz(Path(__file__).parent / "data" / "box_from_shelf_p102_fixed_base_ref.npz")
    p = plan(req, fixed_base=True)
    assert p.metrics.max_trans < 0.002 and p.metrics.frac_within == 1.0
    assert p.stage2.min_clearance > 0.0


def test_a_path_that_gives_way_is_solved_again_from_another_ik_branch():
    """e2e ring_on_hook, placement 101, after its second base re-placement: the shoulder pan is at
    1.56 of its 1.61 rad limit around the release and two IK branches alternate along the path. From
    the chosen warm start Stage II gave way by 13 mm (the ring then missed the hook's centre by 2.4 cm);
    a solution that gives way is now solved again from the other warm starts, and one tracks it."""
    from pathlib import Path

    req = PlanRequest.from_npz(Path(__file__).parent / "data" / "ring_on_hook_p101_fixed_base_ref.npz")
    p = plan(req, fixed_base=True)
    assert p.metrics.max_trans < 0.002 and p.metrics.max_rot < 0.05
    assert p.stage2.min_clearance > 0.0
