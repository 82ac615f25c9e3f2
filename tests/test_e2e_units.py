"""Units of the end-to-end harness on the simulated Fetch: driving on biased odometry, segmented
execution with a real grasp, scoring against the simulator's truth, the report writers."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.e2e.config import E2EConfig
from pipeline.e2e.execute import Log, SimClock, drive_base, execute_plan
from pipeline.e2e.score import interpolate_poses, path_deviation, tracking
from pipeline.e2e.world import Placement, make_sim, sample_placement
from pipeline.errors import InputError
from pipeline.geometry import make_T, planar_T, rot_z


@pytest.fixture(scope="module")
def plan():
    from pipeline.synth import SynthConfig, plan_scene

    return plan_scene("box_on_plate", 0, SynthConfig(frames=40))


def test_config_rejects_unknown_method():
    with pytest.raises(InputError, match="unknown method"):
        E2EConfig(methods=("hrt1", "teleport"))


def test_placement_backs_the_robot_off_and_is_deterministic(plan):
    a = sample_placement(plan, 100, (0.3, 0.3), 0.0)
    b = sample_placement(plan, 100, (0.3, 0.3), 0.0)
    c = sample_placement(plan, 100)
    assert np.allclose(a.T_wb, b.T_wb)
    d = np.linalg.inv(c.T_wb) @ a.T_wb
    assert d[0, 3] == pytest.approx(-0.3, abs=1e-9)  # 0.3 m further back along the heading
    assert set(a.T_wo) == {"box", "plate"}


def test_drive_reaches_the_goal_and_biased_odometry_drifts(plan):
    pl = sample_placement(plan, 100)
    sims = {b: make_sim(plan, pl, 0.0, 0, odom_bias=(b, 0.0)) for b in (0.0, 0.05)}
    res = {}
    for b, sim in sims.items():
        clock = SimClock(sim, 100.0)
        res[b] = drive_base(clock, (0.5, 0.1, 0.2), timeout=60.0)
        assert res[b].reached
    # no bias: odometry = truth; 5 % scale error over ~0.5 m: centimetres of drift
    assert res[0.0].odom_error_m < 1e-6
    assert 0.01 < res[0.05].odom_error_m < 0.05
    T = np.linalg.inv(pl.T_wb) @ res[0.0].T_wb_true  # where it went, in the start base frame
    assert np.allclose(T[:2, 3], [0.5, 0.1], atol=0.02)


def test_execution_grasps_carries_and_releases(plan):
    """A plan through the box's true pinch pose: the arm rests while the gripper closes, the box
    rises with it and is put down elsewhere (robot and objects where the demo had them: reachable)."""
    from pipeline.planning import PlanRequest, planning_robot
    from pipeline.planning import plan as make_plan

    pl = Placement(0, plan.robot["demo"]["T_wb"], {o.name: plan.T_wo_demo[0, k] for k, o in enumerate(plan.objects)})
    sim = make_sim(plan, pl, 0.0, 0)
    torso = float(sim.q[sim._col[sim.model.torso_joint]])
    robot = planning_robot(round(torso, 6))
    T_bw = np.linalg.inv(sim.T_wb())
    T_we_grasp = pl.T_wo["box"] @ plan.inst.manipulated.T_o_pinch
    T_be_grasp = T_bw @ T_we_grasp
    up = make_T(t=[0, 0, 0.08])
    side = make_T(t=[0, 0.08, 0])
    targets = [make_T(t=[-0.1, 0, 0]) @ T_be_grasp, T_be_grasp, up @ T_be_grasp, side @ up @ T_be_grasp,
               side @ T_be_grasp, side @ T_be_grasp @ make_T(t=[-0.1, 0, 0])]
    q0 = sim.q[[sim._col[n] for n in sim.model.arm_joints]].copy()
    req = PlanRequest.build(np.stack(targets[1:]), q_start=q0, torso_lift=torso, grasp_index=0, release_index=3,
                            lower=robot.lower, upper=robot.upper)
    p = make_plan(req, method="hrt1", fixed_base=True)
    clock = SimClock(sim, 100.0)
    clock.log = Log()
    ex = execute_plan(clock, p.q_waypoints, p.gripper_closed, robot.vlim, dwell=1.0,
                      s_waypoints=np.concatenate([[0.0], np.cumsum(p.stage2.dt)]))
    assert ex.ok, ex.reason
    log = clock.log.arrays()
    held = np.array([a == "box" for a in log["attached"]])
    assert held.any() and not held[-1]  # grasped, then released
    z = log["T_wo"]["box"][:, 2, 3]
    assert z[held].max() - z[0] > 0.05
    moved = log["T_wo"]["box"][-1, :3, 3] - pl.T_wo["box"][:3, 3]
    assert np.linalg.norm(moved[:2]) > 0.05
    assert np.all(np.isfinite(ex.waypoint_times))
    assert np.all(np.diff(ex.waypoint_times) >= 0)


def test_path_deviation_and_interpolation():
    path = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    assert path_deviation(np.array([[0.5, 0.2, 0]]), path) == pytest.approx(0.2)
    assert path_deviation(np.array([[1.5, 0, 0]]), path) == pytest.approx(0.5)
    assert path_deviation(np.zeros((0, 3)), path) == float("inf")
    T = np.stack([np.eye(4), make_T(rot_z(0.4), [1.0, 0, 0])])
    mid = interpolate_poses(np.array([0.0, 1.0]), T, np.array([0.5]))[0]
    assert np.allclose(mid[:3, 3], [0.5, 0, 0])
    assert np.arctan2(mid[1, 0], mid[0, 0]) == pytest.approx(0.2)


def test_tracking_counts_drift_in_the_world():
    """Executed exactly on the targets in frame x, but frame x is 2 cm off in the world: E_trans 2 cm."""
    T_target = np.stack([make_T(t=[0.6, 0.0, 0.8 + 0.01 * i]) for i in range(5)])
    t = np.linspace(0, 4, 5)
    log = {"t": t, "T_we": T_target.copy()}
    exact = tracking(log, t, T_target, np.eye(4))
    assert exact["e_trans"] < 1e-9 and exact["n"] == 4  # the standoff row 0 is left out
    off = tracking(log, t, T_target, planar_T(0.02, 0.0, 0.0))
    assert off["e_trans"] == pytest.approx(0.02, abs=1e-9)


def test_placement_dataclass_roundtrip():
    p = Placement(3, np.eye(4), {"box": np.eye(4)})
    assert p.seed == 3 and "box" in p.T_wo


def test_gripper_pieces_cut_at_the_switches():
    """The plan cut where the gripper state changes (shared by execute_plan and the console): a
    lead-in from the start configuration, each piece rest-to-rest with its slice of the path
    parameter, the switch to make at rest after it."""
    from pipeline.planning.segments import gripper_pieces, switch_rows

    Q = np.arange(7 * 6, dtype=float).reshape(6, 7) / 10.0
    closed = np.array([False, True, True, True, False, False])
    s = np.array([0.0, 0.5, 0.6, 0.7, 1.5, 2.0])
    assert switch_rows(closed) == [1, 4]
    p = gripper_pieces(Q, closed, s, q_start=np.zeros(7))
    assert [x.rows.tolist() for x in p] == [[-1, 0], [0, 1], [1, 2, 3, 4], [4, 5]]
    assert [x.gripper_after for x in p] == [None, True, False, None]
    assert p[0].s is None and np.allclose(p[0].q, [np.zeros(7), Q[0]])
    assert np.allclose(p[2].s, s[1:5]) and np.allclose(p[2].q, Q[1:5])
    assert all(x.moves for x in p)
    q, s_piece, rows, after = p[1]  # unpacks as a tuple
    assert after is True and rows.tolist() == [0, 1] and s_piece.tolist() == [0.0, 0.5] and np.allclose(q, Q[:2])
    # no switch: one piece; a held pose does not move
    one = gripper_pieces(Q[:3], np.zeros(3, bool))
    assert len(one) == 1 and one[0].s is None and one[0].gripper_after is None
    assert not gripper_pieces(np.zeros((2, 7)), [False, True])[0].moves
    with pytest.raises(InputError):
        gripper_pieces(Q, closed[:-1])


def test_the_second_look_aims_where_the_first_saw_the_objects_moved_by_odometry():
    """The head is pointed at the segmented objects' centre from the last look, carried into the
    new base frame by the drive's odometry (the robot's belief), not at the simulator's truth."""
    from pipeline.e2e.perception import Look, object_centre_b
    from pipeline.e2e.trial import _aim_after_drive

    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    depth = np.full((480, 640), 1.5)
    mask = np.zeros((480, 640), bool)
    mask[230:251, 310:331] = True  # around the principal point: 1.5 m straight ahead of the camera
    T_bc = make_T(np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]]), [0.1, 0.0, 1.1])  # optical z -> base x
    c = object_centre_b(depth, K, T_bc, mask)
    np.testing.assert_allclose(c, [1.6, 0.0, 1.1], atol=0.005)
    assert object_centre_b(depth, K, T_bc, np.zeros_like(mask)) is None
    lk = Look(None, T_bc, {}, {}, np.zeros((0, 3)), {}, None, {"a": c, "b": c + [0.0, 0.2, 0.0]})
    T_new_old = planar_T(-0.5, 0.1, 0.3)
    aim = _aim_after_drive(lk, T_new_old)
    mid = np.array([1.6, 0.1, 1.13])
    np.testing.assert_allclose(aim, T_new_old[:3, :3] @ mid + T_new_old[:3, 3], atol=0.005)
    assert _aim_after_drive(Look(None, T_bc, {}, {}, np.zeros((0, 3)), {}), T_new_old) is None


def test_an_object_lost_on_the_second_look_is_placed_through_another_one():
    """Nothing moved between two looks: a box good in both gives the camera's motion, and the
    shelf that the features lost is placed through it; the score is the product of the three."""
    from pipeline.align import RelativePose
    from pipeline.e2e.perception import Look, chain_by_landmark
    from pipeline.geometry import pose_error, random_rotation

    rng = np.random.default_rng(3)
    T_cam = make_T(random_rotation(rng), [0.4, -0.3, 0.2])  # camera before -> now
    d_box, d_shelf = (make_T(random_rotation(rng), rng.normal(0, 0.3, 3)) for _ in range(2))

    def pose(T, score=0.95, flagged=False, **stats):
        return RelativePose(T, score, flagged, stats, 0.1, "test")

    before = Look(None, np.eye(4), {"box": pose(d_box, 0.9), "shelf": pose(d_shelf, 0.8)}, {}, np.zeros((0, 3)), {})
    now = {"box": pose(T_cam @ d_box, 0.95), "shelf": pose(np.eye(4), 0.0, True)}
    res = chain_by_landmark(before, "shelf", now, flag_below=0.6)
    dt, dr = pose_error(res.T_delta, T_cam @ d_shelf)
    assert dt < 1e-9 and dr < 1e-9
    assert res.score == pytest.approx(0.8 * 0.9 * 0.95) and not res.flagged
    assert res.stats["chained"] == "landmark:box"
    # no landmark: a flagged or chained other object, or a shelf that was not good before
    assert chain_by_landmark(before, "shelf", {**now, "box": pose(T_cam @ d_box, 0.3, True)}, 0.6) is None
    assert chain_by_landmark(before, "shelf", {**now, "box": pose(T_cam @ d_box, chained="x")}, 0.6) is None
    before_bad = Look(None, np.eye(4), {**before.poses, "shelf": pose(d_shelf, 0.2, True)}, {}, np.zeros((0, 3)), {})
    assert chain_by_landmark(before_bad, "shelf", now, 0.6) is None
    # a weak product is flagged
    weak = chain_by_landmark(before, "shelf", {**now, "box": pose(T_cam @ d_box, 0.7)}, 0.6)
    assert weak.flagged and weak.score == pytest.approx(0.8 * 0.9 * 0.7)
