"""Robot bridge pieces without the network: plan checks, the simulated Fetch's state machine
stepped with explicit times (watchdog, e-stop, grasping, odometry), the base controller."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.geometry import invert, planar_T
from robot_bridge.base_control import BaseController, BaseControllerConfig
from robot_bridge.plan import JointLimits, PlanCheckConfig, TrajectoryPlan, check_plan
from robot_bridge.sim.config import SimConfig
from robot_bridge.sim.fetch import SimFetch, _unicycle
from robot_bridge.sim.scene import SimWorld

DT = 0.01


@pytest.fixture(scope="module")
def model():
    from pipeline.robot.model import FetchModel

    return FetchModel.default()


def _sim(model, **kw):
    cfg = SimConfig(odom_noise=kw.pop("odom_noise", 0.0), **kw)
    return SimFetch(cfg, model, SimWorld.from_task("box_on_plate", 0))


def _run(sim, t0, t1, hb_session="s", hb=True):
    t = t0
    while t < t1 - 1e-12:
        t += DT
        if hb:
            sim.on_heartbeat(hb_session, 0.0, t)
        sim.step(t)
    return t


def _arm(sim):
    return np.array([sim.q[sim._col[n]] for n in sim.model.arm_joints])


def _plan(sim, pid="s-1", seconds=1.0, delta=0.2):
    q0 = _arm(sim)
    t = np.linspace(0, seconds, 21)
    s = 0.5 * (1 - np.cos(np.pi * t / seconds))
    sd = 0.5 * np.pi / seconds * np.sin(np.pi * t / seconds)
    d = np.full(7, delta) * np.sign(0.5 * (sim.model.arm_lower + sim.model.arm_upper) - q0)
    return TrajectoryPlan.from_arrays(pid, sim.model.arm_joints, t, q0 + s[:, None] * d, sd[:, None] * d)


# ----------------------------------------------------------------------------- plan checks

def test_check_plan_reasons(model):
    limits = JointLimits.from_model(model)
    arm = tuple(model.arm_joints)
    cfg = PlanCheckConfig(allowed_joints=arm + ("torso_lift_joint",), required_joints=arm)
    q0 = np.array([1.32, 0.6, -1.0, 1.7, 0.0, 1.6, 0.0])
    now = dict(zip(arm, q0))
    now["torso_lift_joint"] = 0.0

    def reason(names, t, q, qd=None):
        return check_plan(TrajectoryPlan.from_arrays("s-1", names, t, q, qd), limits, now, cfg)

    assert reason(arm, [0.0, 2.0], [q0, q0 + 0.05]) == ""
    assert "missing joints" in reason(arm[:6], [0.0], [q0[:6]])
    assert "unknown or not commandable" in reason(arm + ("head_pan_joint",), [0.0], [np.append(q0, 0)])
    assert "duplicate joint names" in reason(arm[:6] + (arm[0],), [0.0], [q0])
    assert "increase strictly" in reason(arm, [0.0, 1.0, 1.0], [q0, q0, q0])
    assert "non-finite" in reason(arm, [0.0, 1.0], [q0, q0 * np.nan])
    # the move from the current state to a first knot later than 0 counts too
    far = q0.copy()
    far[0] -= 1.0
    r = reason(arm, [0.2], [far])
    assert "velocity limit: shoulder_pan_joint" in r and "at t =" in r
    assert reason(arm, [3.0], [far]) == ""
    # the torso may be planned with the arm, within its own bounds
    assert reason(arm + ("torso_lift_joint",), [0.0, 4.0], [np.append(q0, 0.0), np.append(q0, 0.3)]) == ""
    assert "torso_lift_joint" in reason(arm + ("torso_lift_joint",), [0.0, 9.0],
                                        [np.append(q0, 0.0), np.append(q0, 0.5)])
    # a tampered checksum
    p = TrajectoryPlan.from_arrays("s-1", arm, [0.0, 1.0], [q0, q0])
    bad = TrajectoryPlan(p.plan_id, p.joint_names, p.t, p.q, p.qd, "0" * 16)
    assert "checksum mismatch" in check_plan(bad, limits, now, cfg)


# ----------------------------------------------------------------------------- SimFetch

def test_plan_executes_and_heartbeat_loss_halts_within_timeout(model):
    sim = _sim(model)
    t = _run(sim, 0.0, 0.1)
    plan = _plan(sim, seconds=2.0)
    sim.on_trajectory(plan, t)
    assert [e.state for e in sim.drain_events()] == ["accepted"]
    t = _run(sim, t, t + 0.8)
    assert sim.mode(t) == "executing"
    t_last_hb = t
    q_prev = _arm(sim).copy()
    stopped_at = None
    while t < t_last_hb + 1.0:  # heartbeat gone
        t += DT
        sim.step(t)
        q = _arm(sim)
        if stopped_at is None and np.allclose(q, q_prev, atol=0, rtol=0):
            stopped_at = t
        q_prev = q.copy()
    assert stopped_at is not None and stopped_at - t_last_hb <= sim.cfg.heartbeat_timeout + 2 * DT
    ev = sim.drain_events()
    assert ev[-1].state == "aborted" and "heartbeat" in ev[-1].reason
    assert sim.mode(t) == "no_console"
    # heartbeat back: idle, nothing resumes, the same plan id is a duplicate
    t = _run(sim, t, t + 0.3)
    assert sim.mode(t) == "idle" and sim.active is None
    sim.on_trajectory(plan, t)
    assert sim.drain_events()[-1].state == "duplicate" and sim.active is None


def test_estop_latches_until_cleared(model):
    sim = _sim(model)
    t = _run(sim, 0.0, 0.1)
    sim.on_trajectory(_plan(sim, "s-1"), t)
    t = _run(sim, t, t + 0.3)
    sim.on_cmd_vel(0.3, 0.0, t)
    sim.on_estop(True, t)
    q = _arm(sim).copy()
    base = sim.base.copy()
    t = _run(sim, t, t + 1.0)
    sim.on_cmd_vel(0.3, 0.0, t)
    sim.on_trajectory(_plan(sim, "s-2"), t)
    t = _run(sim, t, t + 0.5)
    assert np.array_equal(_arm(sim), q) and np.array_equal(sim.base, base)
    states = [(e.plan_id, e.state) for e in sim.drain_events()]
    assert ("s-1", "aborted") in states and ("s-2", "refused") in states
    sim.on_estop(False, t)
    sim.on_trajectory(_plan(sim, "s-3"), t)
    _run(sim, t, t + 1.5)
    assert [e.state for e in sim.drain_events()] == ["accepted", "succeeded"]


def test_plan_needs_the_heartbeat_of_its_own_session(model):
    sim = _sim(model)
    t = _run(sim, 0.0, 0.1, hb_session="console_a")
    sim.on_trajectory(_plan(sim, "console_b-1"), t)
    ev = sim.drain_events()[-1]
    assert ev.state == "refused" and "console_b" in ev.reason
    # a plan from A stops when A's heartbeat goes, even while B's continues
    sim.on_trajectory(_plan(sim, "console_a-1", seconds=2.0), t)
    t = _run(sim, t, t + 0.3, hb_session="console_a")
    t = _run(sim, t, t + 0.6, hb_session="console_b")
    ev = sim.drain_events()[-1]
    assert ev.state == "aborted" and "console_a" in ev.reason


def _holding_the_box(model):
    """A sim whose gripper has closed on the box (put where the gripper is, its grasp frame on the
    pad centre): (sim, box, time)."""
    sim = _sim(model)
    box = sim.world.objects["box"]
    box.T_wo = sim.T_wb() @ sim.T_be() @ invert(box.obj.T_o_pinch)
    t = _run(sim, 0.0, 0.1)
    sim.on_gripper(0.0, t)
    t = _run(sim, t, t + 1.2)
    assert sim.attached == "box"
    return sim, box, t


def test_grasp_carry_and_release(model):
    sim, box, t = _holding_the_box(model)
    assert sim.gap == pytest.approx(box.grasp_width)
    T_eo = invert(sim.T_wb() @ sim.T_be()) @ box.T_wo
    sim.on_trajectory(_plan(sim, "s-1", seconds=1.0), t)
    t = _run(sim, t, t + 1.3)
    assert sim.drain_events()[-1].state == "succeeded"
    T_we = sim.T_wb() @ sim.T_be()
    np.testing.assert_allclose(invert(T_we) @ box.T_wo, T_eo, atol=1e-9)  # carried rigidly
    # the base moves: the box goes with it
    sim.on_cmd_vel(0.2, 0.3, t)
    t = _run(sim, t, t + 0.5)
    np.testing.assert_allclose(invert(sim.T_wb() @ sim.T_be()) @ box.T_wo, T_eo, atol=1e-9)
    z_before = box.T_wo[2, 3]
    sim.on_gripper(0.1, t)
    t = _run(sim, t, t + 1.0)
    assert sim.attached is None and sim.gap > box.grasp_width
    z_floor = sim.world.support_height("box", box.T_wo[:3, 3])
    assert box.T_wo[2, 3] == pytest.approx(z_floor) and z_floor <= z_before


def test_held_object_slips_up_instead_of_passing_through_its_support(model):
    import dataclasses

    sim, box, t = _holding_the_box(model)
    z_held = float(box.T_wo[2, 3])
    # a surface appears 3 cm above the held box's bottom, right under it: the box is pressed onto
    # it and slips up in the fingers (not pushed through), and keeps that offset afterwards
    sim.world.table = dataclasses.replace(sim.world.table, centre_xy=tuple(box.T_wo[:2, 3]), height=z_held + 0.03)
    t = _run(sim, t, t + 0.05)
    assert box.T_wo[2, 3] == pytest.approx(z_held + 0.03)
    sim.world.table = dataclasses.replace(sim.world.table, height=z_held - 0.2)
    t = _run(sim, t, t + 0.05)
    assert box.T_wo[2, 3] == pytest.approx(z_held + 0.03) and sim.attached == "box"


def test_gripper_far_from_objects_closes_fully(model):
    sim = _sim(model)
    t = _run(sim, 0.0, 0.1)
    sim.on_gripper(0.0, t)
    _run(sim, t, t + 1.5)
    assert sim.attached is None and sim.gap == pytest.approx(0.0, abs=1e-12)


def test_odometry_noise_is_configurable(model):
    for noise, expect_equal in ((0.0, True), (0.05, False)):
        sim = _sim(model, odom_noise=noise)
        t = 0.0
        for _ in range(300):
            t += DT
            sim.on_heartbeat("s", 0.0, t)
            sim.on_cmd_vel(0.4, 0.5, t)
            sim.step(t)
        assert np.linalg.norm(sim.base[:2]) > 0.5
        assert np.allclose(sim.odom, sim.base, atol=1e-12) == expect_equal


def test_cmd_vel_times_out_and_needs_a_heartbeat(model):
    sim = _sim(model)
    sim.on_cmd_vel(0.3, 0.0, 0.0)  # no heartbeat yet: ignored
    t = _run(sim, 0.0, 0.5, hb=False)
    assert sim.base[0] == 0.0
    t = _run(sim, t, t + 0.1)
    sim.on_cmd_vel(0.3, 0.0, t)
    t = _run(sim, t, t + 1.5)  # only the first 0.3 s count, then it decelerates to rest
    assert sim.v == 0.0 and 0.0 < sim.base[0] < 0.3


# ----------------------------------------------------------------------------- base controller

@pytest.mark.parametrize("goal", [(0.5, 0.0, 0.0), (0.0, 0.3, 0.0), (-0.3, 0.0, math.pi), (0.4, 0.2, 0.3),
                                  (0.2, -0.4, -1.2), (0.0, 0.0, 1.0), (1.0, 1.0, -2.5)])
def test_base_controller_converges_smoothly(goal):
    cfg = BaseControllerConfig()
    c = BaseController(goal, cfg)
    p = np.zeros(3)
    dt = 1.0 / cfg.rate
    v_prev = w_prev = 0.0
    t = 0.0
    while not c.done and t < 40:
        v, w = c.update(p, dt)
        assert abs(v) <= cfg.max_linear + 1e-12 and abs(w) <= cfg.max_angular + 1e-12
        if not c.done:  # smooth: acceleration limited (the final stop is from the creep speed)
            assert abs(v - v_prev) <= cfg.max_linear_acc * dt + 1e-12
            assert abs(w - w_prev) <= cfg.max_angular_acc * dt + 1e-12
        v_prev, w_prev = v, w
        for _ in range(5):
            p = _unicycle(p, v, w, dt / 5)
        t += dt
    assert c.done, f"not at {goal} after {t:.1f} s: {p}"
    rho, eth = c.errors(p)
    assert rho <= 3 * cfg.position_tol and abs(eth) <= cfg.heading_tol


def test_base_controller_goal_in_base_frame_composes():
    """The goal the console sends is T_odom_base @ T_bx; check that composition (planar)."""
    T = planar_T(1.0, 2.0, 0.5) @ planar_T(0.3, 0.1, 0.2)
    assert math.atan2(T[1, 0], T[0, 0]) == pytest.approx(0.7)


def _camera_parts(stamp, with_pose=True):
    from robot_bridge import messages as M

    rgb = M.ImageMsg(stamp, "cam", "rgb8", np.zeros((4, 6, 3), np.uint8))
    depth = M.ImageMsg(stamp, "cam", "16UC1", np.full((4, 6), 1000, np.uint16))
    info = M.CameraInfoMsg(stamp, "cam", 6, 4, np.eye(3))
    T = np.eye(4)
    T[0, 3] = stamp
    return [("info", info), ("depth", depth), ("rgb", rgb)] + ([("pose", M.PoseStampedMsg(stamp, "base_link", T))]
                                                               if with_pose else [])


def test_camera_frames_wait_for_their_pose_however_the_keys_arrive():
    """Zenoh delivers each key on its own thread: a frame's pose may land after its images (and a first
    frame's pose may precede the subscription). The frame then waits for its pose; a robot that sends
    no pose at all still gets its frames through, without one."""
    from robot_bridge.client import ZenohRobot

    r = ZenohRobot("fetch")
    parts = _camera_parts(1.0)
    for kind, m in parts[:3]:  # images first: held back
        r._on_cam(kind, m)
    assert r.latest_frame() is None
    r._on_cam(*parts[3])
    f = r.latest_frame()
    assert f is not None and f.stamp == 1.0 and f.T_bc[0, 3] == 1.0

    for kind, m in _camera_parts(2.0, with_pose=False):  # its pose was lost: held back, then passed by 3.0
        r._on_cam(kind, m)
    assert r.latest_frame().stamp == 1.0
    for kind, m in _camera_parts(3.0)[::-1]:
        r._on_cam(kind, m)
    assert r.latest_frame().stamp == 3.0 and r.latest_frame().T_bc[0, 3] == 3.0
    r._on_cam("pose", _camera_parts(2.0)[3][1])  # a late pose for a frame already passed: no step back
    assert r.latest_frame().stamp == 3.0

    blind = ZenohRobot("fetch")  # a robot without camera poses
    for s in (1.0, 2.0, 3.0, 4.0):
        for kind, m in _camera_parts(s, with_pose=False):
            blind._on_cam(kind, m)
    assert blind.latest_frame().stamp == 4.0 and blind.latest_frame().T_bc is None
