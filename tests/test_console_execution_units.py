"""Units of the console's execution (no robot process): the Stage II plan cut into rest-to-rest
pieces at the gripper switches, timed by TOPP-RA on the planner's path parameter, with
consecutive plan ids; the gripper waited for at rest (an e-stop or a silent robot stops it);
one tracking error over the pieces."""
from __future__ import annotations

import types

import numpy as np
import pytest

from pipeline.planning.metrics import tracking_metrics
from pipeline.robot.model import FetchModel
from robot_bridge.plan import TrajectoryPlan
from server.executions import GRIPPER_DWELL, ExecutionError, Executions, _combine_tracking

MODEL = FetchModel.default()
ARM = tuple(MODEL.arm_joints)


class FakeRobot:
    """What Executions needs of a ZenohRobot, scripted: status per call, fingers that close."""

    def __init__(self, q_now, estop_after: int | None = None, silent: bool = False):
        self.model = MODEL
        self.q_now = np.asarray(q_now, float)
        self.seq = 0
        self.calls = 0
        self.estop_after = estop_after
        self.silent = silent
        self.gap = 0.1
        self.sent = []

    def get_observation(self):
        return types.SimpleNamespace(joints=dict(zip(ARM, self.q_now)))

    def plan_from_timed(self, timed, names):
        self.seq += 1
        return TrajectoryPlan.from_timed(f"s-{self.seq}", timed, names, 2000)

    def gripper(self, gap):
        self.sent.append(gap)
        self.gap = gap

    def status(self):
        self.calls += 1
        estop = self.estop_after is not None and self.calls > self.estop_after
        return types.SimpleNamespace(answering=not self.silent, estop=estop,
                                     values={"attached": "box" if self.gap < 0.05 else ""})

    def joint_state(self):
        return types.SimpleNamespace(as_dict=lambda: {"l_gripper_finger_joint": self.gap / 2,
                                                      "r_gripper_finger_joint": self.gap / 2})


def _plan(n=8):
    q0 = np.array([MODEL.neutral_config().get(j, 0.0) for j in ARM])
    Q = q0 + np.linspace(0, 0.3, n)[:, None] * np.array([-1, -0.5, 0.3, 0.2, 0.1, 0.4, -0.2])  # within the limits
    Q[3] = Q[2]  # a held demo pose: its path parameter still moves on
    dt = np.full(n - 1, 0.1)
    closed = [False, True, True, True, True, False, False, False]
    return {"joint_names": list(ARM), "q_waypoints": Q.tolist(), "gripper_closed": closed[:n],
            "s_waypoints": np.concatenate([[0.0], np.cumsum(dt)]).tolist(),
            "timed": {"t": [0.0], "q": [Q[0].tolist()], "qd": [[0.0] * 7], "waypoint_times": []}}, q0


def test_steps_cut_at_the_gripper_switches_with_consecutive_ids():
    data, q0 = _plan()
    robot = FakeRobot(q0 - 0.05)
    steps = Executions._steps_from_now(robot, data)
    kinds = [(s["kind"], s.get("closed"), s.get("rows") or s.get("waypoint")) for s in steps]
    assert kinds == [("gripper", False, 0), ("move", None, (-1, 0)), ("move", None, (0, 1)), ("gripper", True, 1),
                     ("move", None, (1, 5)), ("gripper", False, 5), ("move", None, (5, 7))]
    plans = [s["plan"] for s in steps if s["kind"] == "move"]
    assert [p.plan_id for p in plans] == ["s-1", "s-2", "s-3", "s-4"]
    Q = np.asarray(data["q_waypoints"])
    for p, s in zip(plans, [s for s in steps if s["kind"] == "move"]):
        a, b = s["rows"]
        assert np.allclose(p.q[0], robot.q_now if a < 0 else Q[a], atol=1e-6)  # starts where the last one ended
        assert np.allclose(p.q[-1], Q[b], atol=1e-6)
        assert np.allclose(p.qd[0], 0, atol=1e-6) and np.allclose(p.qd[-1], 0, atol=1e-6)  # rest to rest
        vmax = np.array([MODEL.velocity_limit[n] for n in ARM])
        assert np.all(np.abs(p.qd) <= vmax * 1.011)
    assert [s["dwell"] for s in steps if s["kind"] == "gripper"] == [0.0, GRIPPER_DWELL, GRIPPER_DWELL]


def test_a_plan_without_its_path_parameter_uses_the_waypoint_times():
    data, q0 = _plan()
    data.pop("s_waypoints")
    data["timed"]["waypoint_times"] = (np.arange(8) * 0.5).tolist()
    steps = Executions._steps_from_now(FakeRobot(q0), data)
    assert sum(s["kind"] == "move" for s in steps) == 3  # already at q_0: no lead-in move


def test_gripper_waits_at_rest_and_reports_what_is_held():
    robot = FakeRobot(np.zeros(7))
    ev, lost = Executions._gripper_at_rest(robot, {"closed": True, "waypoint": 1, "dwell": 0.2}, 0.0)
    assert lost is None and robot.sent == [0.0]
    assert ev["command"] == "close" and ev["attached"] == "box" and ev["seconds"] >= 0.2 and ev["gap_m"] == 0.0


def test_gripper_wait_stops_on_estop_and_on_silence(monkeypatch):
    _, lost = Executions._gripper_at_rest(FakeRobot(np.zeros(7), estop_after=2),
                                           {"closed": True, "waypoint": 1, "dwell": 5.0}, 0.0)
    assert lost == "estop"
    monkeypatch.setattr("server.executions._SILENCE_S", 0.1)
    _, lost = Executions._gripper_at_rest(FakeRobot(np.zeros(7), silent=True),
                                           {"closed": False, "waypoint": 5, "dwell": 5.0}, 0.0)
    assert lost == "disconnected"


def test_untimable_piece_sends_nothing(monkeypatch):
    from pipeline.errors import NoSolutionFound

    def fail(*a, **k):
        raise NoSolutionFound("TOPP-RA found no feasible time parameterization")

    monkeypatch.setattr("pipeline.planning.time_parameterize", fail)
    data, q0 = _plan()
    with pytest.raises(ExecutionError, match="nothing was sent"):
        Executions._steps_from_now(FakeRobot(q0), data)


def test_tracking_over_pieces_is_the_tracking_over_all_samples():
    rng = np.random.default_rng(0)

    def poses(n):
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, 3] = rng.normal(0, 0.01, (n, 3))
        return T

    A, B = [poses(n) for n in (30, 50)], [poses(n) for n in (30, 50)]
    whole = tracking_metrics(np.concatenate(A), np.concatenate(B)).to_dict()
    parts = _combine_tracking([tracking_metrics(a, b) for a, b in zip(A, B)])
    assert parts == pytest.approx(whole)
