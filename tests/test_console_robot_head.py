"""What the console's second look needs from the robot bridge: a commandable head
(``head_controller/joint_trajectory``: moves when commanded, refused under e-stop) and a
simulated robot standing in a synthetic scene's live placement (``HRT1_SIM_SCENE``), whose
camera sees what the scene's live frames show."""
from __future__ import annotations

import time

import numpy as np
import pytest

from pipeline.demo_store import open_demo
from robot_bridge import messages as M
from robot_bridge.client import ZenohRobot
from robot_bridge.errors import EStopActiveError
from robot_bridge.session import ZenohConfig
from robot_bridge.sim.process import SimRobotProcess
from server.testing import make_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("scene") / "s", frames=20, live_frames=2)


def test_head_command_moves_the_head_and_estop_refuses_it():
    with SimRobotProcess("--camera-fps", "0") as sim:
        r = ZenohRobot("fetch", ZenohConfig(connect=(sim.endpoint,)))
        r.connect(wait_for_robot=10.0)
        try:
            pan, tilt = r.move_head(0.4, 0.9, wait=5.0)
            assert abs(pan - 0.4) < 0.005 and abs(tilt - 0.9) < 0.005
            r.estop()
            time.sleep(0.3)
            with pytest.raises(EStopActiveError):
                r.move_head(0.0, 0.5)
            head = M.JointTrajectoryMsg(0.0, "", ("head_pan_joint",), np.zeros(1), np.zeros((1, 1)))
            r._put("head_command", head)  # sent past the client's check: the robot refuses it too
            time.sleep(0.5)
            assert abs(r.joint_state().as_dict()["head_pan_joint"] - 0.4) < 0.005
            assert r.stats()["counters"].get("head_refused", 0) >= 1
        finally:
            r.clear_estop()
            r.disconnect()


def test_sim_in_a_scene_sees_its_live_frames(scene, monkeypatch):
    monkeypatch.setenv("HRT1_SIM_SCENE", str(scene))
    live = open_demo(scene / "live")
    with SimRobotProcess("--camera-fps", "4", ready_timeout=60) as sim:
        r = ZenohRobot("fetch", ZenohConfig(connect=(sim.endpoint,)))
        r.connect(wait_for_robot=10.0)
        try:
            f = r.wait_frame(20.0)
            assert f is not None and f.T_bc is not None
            assert np.allclose(f.T_bc, live.T_bc(0), atol=1e-6)  # torso and head as in the live frames
            assert np.allclose(f.K, live.K)
            d_live = np.round(live.depth_m(0) * 1000.0)
            valid = (f.depth_mm > 0) & (d_live > 0)
            assert valid.mean() > 0.5 and np.median(np.abs(f.depth_mm[valid] - d_live[valid])) <= 2.0
            assert np.abs(f.rgb.astype(float) - live.rgb(0)).mean() < 8.0  # JPEG of the same render
            objects = r.sim_objects()
            assert set(objects) == {"box", "plate"}
        finally:
            r.disconnect()
