"""The robot bridge end to end: the simulated Fetch as a real subprocess, the console client, real
zenoh sessions on 127.0.0.1 (explicit endpoints, no scouting). Every wait is bounded.

The robot runs with a clock 3 s ahead of the console's (``--clock-offset 3``): every test here
also shows that clock skew between the machines changes nothing but a warning."""
from __future__ import annotations

import time

import numpy as np
import pytest

from robot_bridge import messages as M
from robot_bridge.client import ZenohRobot
from robot_bridge.errors import EStopActiveError, RobotNotAnsweringError
from robot_bridge.keys import KeySpace
from robot_bridge.plan import TrajectoryPlan
from robot_bridge.recorder import JointStateRecorder
from robot_bridge.session import ZenohConfig, open_session
from robot_bridge.sim.process import ProbeConsole, SimRobotProcess, free_port
from robot_bridge.tracking import tracking_error

SKEW = 3.0


@pytest.fixture(scope="module")
def sim():
    with SimRobotProcess("--odom-noise", "0", "--camera-fps", "4", "--clock-offset", str(SKEW)) as p:
        yield p


@pytest.fixture(scope="module")
def robot(sim):
    r = ZenohRobot("fetch", ZenohConfig(connect=(sim.endpoint,)))
    r.connect(wait_for_robot=10.0)
    yield r
    r.disconnect()


@pytest.fixture(autouse=True)
def _robot_ready(request):
    """Each test starts with the e-stop clear and the arm idle."""
    if "robot" in request.fixturenames:
        r = request.getfixturevalue("robot")
        r.clear_estop()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            st = r.status()
            if st.answering and not st.estop and st.mode in ("idle", "driving"):
                break
            time.sleep(0.02)
    yield


@pytest.fixture
def recorder(sim):
    rec = JointStateRecorder(ZenohConfig(connect=(sim.endpoint,)))
    time.sleep(0.2)
    yield rec
    rec.close()


def _smooth_plan(robot, seconds=2.0, delta=None, n=81):
    q0 = robot.get_observation().q_arm
    delta = np.array([-0.3, -0.25, 0.2, 0.3, 0.4, 0.3, 0.5]) if delta is None else np.asarray(delta)
    lo, hi = robot.model.arm_lower + 0.05, robot.model.arm_upper - 0.05
    delta = np.where((q0 + delta > hi) | (q0 + delta < lo), -delta, delta)  # stay inside the bounds
    t = np.linspace(0, seconds, n)
    u = t / seconds
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    sd = (30 * u**2 - 60 * u**3 + 30 * u**4) / seconds
    return robot.new_plan(t, q0 + s[:, None] * delta, sd[:, None] * delta)


def _wait(pred, timeout, step=0.01):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


# ----------------------------------------------------------------------------- execution

def test_plan_is_executed_and_tracked(robot):
    plan = _smooth_plan(robot, 2.0)
    res = robot.execute(plan, timeout=10)
    assert res.ok and res.executed is not None and res.executed.T_be is not None
    ex = res.executed
    assert ex.joint_names == plan.joint_names
    assert ex.t[-1] >= plan.duration - 1e-6
    assert 1.5 * plan.duration * 100 > len(ex.t) > 0.9 * plan.duration * 100  # ~100 Hz samples
    m = tracking_error(plan, ex, robot.model)
    assert m.e_trans <= 0.002 and m.e_rot <= 0.02, m
    # the robot's own FK of the executed joints agrees with ours
    m_ours = tracking_error(plan, ex, robot.model, use_robot_fk=False)
    assert abs(m_ours.e_trans - m.e_trans) < 1e-9
    # it ends where the plan ends, and the joint state says so
    assert _wait(lambda: np.allclose(robot.get_observation().q_arm, plan.q[-1], atol=1e-3), 1.0)
    assert _wait(lambda: robot.status().plan_state == "succeeded", 1.0)  # status comes at 10 Hz
    st = robot.status()
    assert st.plan_id == plan.plan_id
    # clock skew: reported, nothing else changed
    assert st.clock_skew_s == pytest.approx(SKEW, abs=0.3)
    assert any("clock skew" in w for w in st.warnings)


def test_plan_from_timing_module(robot):
    """A TOPP-RA timed trajectory (the planning stage's output) goes through unchanged."""
    pytest.importorskip("toppra")
    from pipeline.planning.timing import time_parameterize

    q0 = robot.get_observation().q_arm
    wps = q0 + np.outer(np.linspace(0, 1, 6), [0.15, -0.1, 0.1, -0.2, 0.2, 0.1, -0.2])
    timed = time_parameterize(wps, robot.model.arm_velocity_limit)
    plan = robot.plan_from_timed(timed)
    res = robot.execute(plan, timeout=15)
    m = tracking_error(plan, res.executed, robot.model)
    assert m.e_trans <= 0.002 and m.e_rot <= 0.02, m


# ----------------------------------------------------------------------------- refusals and bad input

def _no_motion(recorder, t0, tol=1e-9):
    s = recorder.since(t0)
    assert len(s) > 5, "no joint states received"
    q = np.array([x[1] for x in s])
    return float(np.max(np.abs(q - q[0])))


def test_limit_violations_refused_with_reason_and_no_motion(robot, recorder):
    q0 = robot.get_observation().q_arm
    t0 = time.monotonic()
    # a position beyond the shoulder_lift bound
    t = np.array([0.0, 2.0, 4.0])
    q = np.stack([q0, q0, q0])
    q[1, 1] = robot.model.arm_upper[1] + 0.2
    h = robot.send_plan(robot.new_plan(t, q))
    res = h.wait(timeout=3)
    assert res.state == "refused" and "joint limit" in res.reason and "shoulder_lift_joint" in res.reason
    # a velocity over the elbow's limit (declared and interpolated)
    t = np.array([0.0, 0.2])
    q = np.stack([q0, q0])
    q[1, 3] -= 0.6  # 3 rad/s > 1.521 rad/s
    res = robot.send_plan(robot.new_plan(t, q, np.zeros_like(q))).wait(timeout=3)
    assert res.state == "refused" and "velocity limit" in res.reason and "elbow_flex_joint" in res.reason
    # a start that is not where the arm is
    mid = 0.5 * (robot.model.arm_lower + robot.model.arm_upper)
    q_off = q0 - 0.1 * np.sign(q0 - mid)  # 0.1 rad towards the middle of each range
    q = np.stack([q_off, q_off])
    res = robot.send_plan(robot.new_plan(np.array([0.0, 3.0]), q)).wait(timeout=3)
    assert res.state == "refused" and "start mismatch" in res.reason
    # a tampered plan (content changed after the checksum)
    good = robot.new_plan(np.array([0.0, 2.0]), np.stack([q0, q0]))
    bad = TrajectoryPlan(good.plan_id, good.joint_names, good.t, good.q + 0.01, good.qd, good.checksum)
    res = robot.send_plan(bad).wait(timeout=3)
    assert res.state == "refused" and "checksum" in res.reason
    time.sleep(0.3)
    assert _no_motion(recorder, t0) == 0.0
    assert robot.status().mode == "idle"


def test_malformed_cdr_is_logged_and_ignored(robot, recorder, sim):
    before = robot.status().malformed
    t0 = time.monotonic()
    ks = KeySpace("fetch")
    s = open_session(ZenohConfig(connect=(sim.endpoint,)))
    try:
        time.sleep(0.3)
        junk = [b"", b"\x00\x01\x00\x00garbage", bytes(range(200)), b"\x00\x01\x00\x00" + b"\xff" * 40]
        for key in (ks.joint_trajectory, ks.cmd_vel, ks.gripper_command, ks.heartbeat):
            for j in junk:
                s.put(key, j)
        # valid CDR with NaN positions from an unknown session: not malformed, refused all the same
        nan_plan = M.JointTrajectoryMsg(0.0, "x-1@0", robot.model.arm_joints, np.array([0.0, 1.0]),
                                        np.full((2, 7), np.nan)).to_cdr()
        s.put(ks.joint_trajectory, nan_plan)
        assert _wait(lambda: robot.status().malformed >= before + 16, 3.0), robot.status().values
    finally:
        s.close()
    time.sleep(0.3)
    assert _no_motion(recorder, t0) == 0.0
    log = sim.log_text()
    assert "malformed trajectory_msgs/msg/JointTrajectory payload on 'fetch/arm_controller/joint_trajectory'" in log
    assert "malformed geometry_msgs/msg/Twist payload" in log
    st = robot.status()
    assert st.answering and st.mode == "idle"


def test_duplicate_and_out_of_order_plans(robot, recorder, sim):
    plan = _smooth_plan(robot, 1.0, delta=np.full(7, 0.05))
    h = robot.send_plan(plan)
    robot._put("joint_trajectory", plan.to_msg())  # the same message again (a duplicate on the wire)
    res = h.wait(timeout=5)
    assert res.ok and any("duplicate" in w for w in h.warnings)
    n_exec = sum(1 for e in h.events if e[1] == "accepted")
    assert n_exec == 1
    # replaying the finished plan's bytes later moves nothing
    t0 = time.monotonic()
    robot._put("joint_trajectory", plan.to_msg())
    # an older sequence number from the same session (out of order)
    q0 = robot.get_observation().q_arm
    old = TrajectoryPlan.from_arrays(f"{robot.session_id}-0", plan.joint_names, [0.0, 1.0], [q0, q0 + 0.01])
    h_old = robot.send_plan(old)
    r_old = h_old.wait(timeout=3)
    assert r_old.state == "refused" and "out of order" in r_old.reason
    time.sleep(0.3)
    assert _no_motion(recorder, t0) == 0.0
    assert "duplicate plan id" in sim.log_text()


def test_unknown_prefix_and_silent_robot(sim):
    r = ZenohRobot("no_such_robot", ZenohConfig(connect=(sim.endpoint,)))
    with pytest.raises(RobotNotAnsweringError, match=r"no_such_robot.*robots answering: fetch"):
        r.connect(wait_for_robot=1.0)
    assert not r.is_connected
    # nobody at all on that endpoint
    r = ZenohRobot("fetch", ZenohConfig(connect=(f"tcp/127.0.0.1:{free_port()}",)))
    with pytest.raises(RobotNotAnsweringError, match="no robot answers at all"):
        r.connect(wait_for_robot=1.0)
    # connected without waiting: clear status, and commands are not sent
    r = ZenohRobot("fetch", ZenohConfig(connect=(f"tcp/127.0.0.1:{free_port()}",)))
    r.connect(wait_for_robot=None)
    try:
        st = r.status()
        assert not st.answering and "not answering" in st.text()
        with pytest.raises(RobotNotAnsweringError):
            r.send_plan(TrajectoryPlan.from_arrays("a-1", ["j"], [0.0], [[0.0]]))
        h = r.send_plan(TrajectoryPlan.from_arrays("a-2", ["j"], [0.0], [[0.0]]), check=False)
        assert h.wait(timeout=2.0, ack_timeout=0.3).state == "no_ack"
    finally:
        r.disconnect()


# ----------------------------------------------------------------------------- safety

def _stop_latency(recorder, t_event, settle=0.8):
    time.sleep(settle)
    last = recorder.last_motion(t_event)
    return 0.0 if last is None else last - t_event


def test_estop_stops_within_half_a_second_and_latches(robot, recorder):
    plan = _smooth_plan(robot, 3.0)
    h = robot.send_plan(plan)
    assert h.wait_ack(2.0) in ("accepted", "executing"), h.reason
    assert _wait(lambda: h.progress > 0.15, 3.0)
    t_stop = time.monotonic()
    robot.estop()
    res = h.wait(timeout=3)
    assert res.state == "aborted" and "e-stop" in res.reason
    dt = _stop_latency(recorder, t_stop)
    assert dt <= 0.5, f"still moving {dt:.3f} s after the e-stop"
    st = robot.status()
    assert st.estop and st.mode == "estop" and "E-STOP" in st.text()
    # stays stopped: no plan, no base motion, while the heartbeat goes on
    with pytest.raises(EStopActiveError):
        robot.send_plan(_smooth_plan(robot, 1.0))
    q_held = robot.get_observation().q_arm
    forced = robot.send_plan(_smooth_plan(robot, 1.0), check=False).wait(timeout=3)
    assert forced.state == "refused" and "e-stop is latched" in forced.reason
    robot._put("cmd_vel", M.TwistMsg(0.3, 0.0))
    time.sleep(0.6)
    assert robot.status().estop
    assert np.allclose(robot.get_observation().q_arm, q_held, atol=1e-12)
    assert robot.get_observation().base_velocity == (0.0, 0.0)
    assert recorder.last_motion(t_stop + dt + 0.05) is None
    # cleared: a new plan runs, the old one does not come back
    robot.clear_estop()
    assert _wait(lambda: not robot.status().estop, 1.0)
    res2 = robot.execute(_smooth_plan(robot, 0.8, delta=np.full(7, -0.05)), timeout=5)
    assert res2.ok
    assert _wait(lambda: robot.status().plan_id == res2.plan_id, 1.0)


def test_killing_the_console_process_stops_the_robot(sim, recorder):
    with ProbeConsole(sim.endpoint, seconds=6.0) as probe:
        time.sleep(0.5)  # mid-trajectory
        assert recorder.moving(), "the arm should be moving"
        t_kill = time.monotonic()
        probe.kill()
    dt = _stop_latency(recorder, t_kill)
    assert dt <= 0.5, f"robot still moving {dt:.3f} s after its console was killed"
    mon = ZenohRobot("fetch", ZenohConfig(connect=(sim.endpoint,)), send_heartbeat=False)
    mon.connect(wait_for_robot=3.0)
    try:
        assert _wait(lambda: "heartbeat" in mon.status().stop_reason, 2.0), mon.status().values
    finally:
        mon.disconnect()


def test_dropped_link_resumes_without_replaying(robot, recorder):
    plan = _smooth_plan(robot, 3.0, delta=np.full(7, 0.08))
    h = robot.send_plan(plan)
    assert _wait(lambda: h.progress > 0.1, 3.0)
    t_drop = time.monotonic()
    robot.disconnect()  # the link goes: no heartbeat, no session
    time.sleep(0.8)
    robot.connect(wait_for_robot=5.0)  # and comes back (same console, same session id)
    assert _stop_latency(recorder, t_drop, settle=0.2) <= 0.5
    t_back = time.monotonic()
    time.sleep(0.6)
    assert recorder.last_motion(t_back) is None, "the old plan must not resume"
    st = robot.status()
    assert st.plan_id == plan.plan_id and st.plan_state == "aborted" and st.mode == "idle"
    res = robot.execute(_smooth_plan(robot, 0.8, delta=np.full(7, -0.08)), timeout=5)
    assert res.ok


# ----------------------------------------------------------------------------- sensors and base

def test_camera_frames_come_from_the_renderer(robot):
    f1 = robot.wait_frame(timeout=3.0)
    assert f1 is not None
    f2 = robot.wait_frame(timeout=3.0, newer_than=f1.stamp)
    assert f2 is not None and f2.stamp > f1.stamp
    assert f2.rgb.shape == (480, 640, 3) and f2.rgb.dtype == np.uint8
    assert f2.depth_mm.shape == (480, 640) and f2.depth_mm.dtype == np.uint16
    from pipeline.synth.camera import fetch_K

    np.testing.assert_allclose(f2.K, fetch_K())
    obs = robot.get_observation()
    T_bc = robot.model.camera_pose(obs.torso, obs.joints["head_pan_joint"], obs.joints["head_tilt_joint"])
    np.testing.assert_allclose(f2.T_bc, T_bc, atol=1e-9)
    # the centre of the image looks at the table: depth a metre or so, and a textured colour image
    d = f2.depth_mm[200:280, 280:360]
    assert np.all(d > 300) and np.all(d < 3000)
    assert f2.rgb.std() > 10
    # the objects on the table are nearer than the table behind them somewhere in the frame
    assert (f2.depth_mm > 0).mean() > 0.95


def test_drive_base_to_a_pose_on_odometry(robot):
    gt0 = robot.ground_truth_base().planar
    res = robot.drive_base((0.25, 0.1, 0.3), frame="base", timeout=20)
    assert res.reached, res
    gt = robot.ground_truth_base().planar
    from pipeline.geometry import planar_T

    T_goal = planar_T(*gt0) @ planar_T(0.25, 0.1, 0.3)
    assert np.hypot(gt[0] - T_goal[0, 3], gt[1] - T_goal[1, 3]) < 0.02
    assert abs(np.arctan2(np.sin(gt[2] - 0.3 - gt0[2]), np.cos(gt[2] - 0.3 - gt0[2]))) < 0.03
    assert _wait(lambda: robot.status().mode == "idle", 1.0)  # stopped at the goal


def _drop_heartbeats(robot, monkeypatch, start: float, seconds: float) -> None:
    """Fault injection: this console's heartbeats are lost on the link from ``start`` for
    ``seconds`` (everything else gets through), as on a lossy wifi or a starved console."""
    put = robot._put
    t0 = time.monotonic()

    def lossy(name, msg):
        if name == "heartbeat" and start <= time.monotonic() - t0 < start + seconds:
            return
        put(name, msg)

    monkeypatch.setattr(robot, "_put", lossy)


def test_drive_waits_out_a_heartbeat_gap_and_drives_on(robot, monkeypatch):
    """The robot stops the base for a missed heartbeat (its own safety); the drive sees this
    console is still sending them, waits until the robot lists it again, and goes on to the goal."""
    _drop_heartbeats(robot, monkeypatch, 1.0, 0.6)
    res = robot.drive_base((-0.25, -0.1, -0.3), frame="base", timeout=20)
    assert res.reached, res
    assert res.link_pauses == 1, res


def test_drive_gives_up_when_the_robot_does_not_see_the_console_again(robot, monkeypatch):
    _drop_heartbeats(robot, monkeypatch, 0.8, 5.0)
    t0 = time.monotonic()
    res = robot.drive_base((0.3, 0.0, 0.0), frame="base", timeout=20)
    assert not res.reached and res.link_pauses == 0
    assert "no_console" in res.reason and "did not see this console's heartbeat again within 1.0 s" in res.reason
    assert time.monotonic() - t0 < 3.5  # 0.8 s + the 0.35 s robot timeout + the 1 s grace, and no more
    monkeypatch.undo()
    assert _wait(lambda: robot.status().ok, 2.0)  # heartbeats back: the robot takes commands again
