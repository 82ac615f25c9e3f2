"""The console's execution flow after the base move (httpx against a real uvicorn on loopback,
job worker processes, the simulated Fetch over zenoh standing in the sample scene's live
placement, ``--scene``):

- closed loop by default: optimize base -> move base -> optimize trajectory looks again (head
  pointed, 5 new frames, segmentation, alignment) and plans from the re-aligned poses; the
  record keeps the second look (folder, scores, drift between odometry and the look); the
  execution runs in rest-to-rest pieces with the gripper switched at rest between them, and the
  simulated robot holds the box after the close and ends with it on the plate (its own poses);
- a flagged second look stops the execution until the operator approves the new poses;
- open loop on request (``closed_loop: false``), and the robot killed mid-execution: a clear
  error in the record, nothing lost from the store.

Each test gets its own simulated robot on the same port (the console's zenoh session reconnects
by itself), so each starts from the scene's live placement.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")

from robot_bridge.sim.process import SimRobotProcess, free_port
from server.testing import make_scene, sample_console, wait_for

PORT = free_port()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("scene") / "s", frames=20, live_frames=2)


@pytest.fixture(scope="module")
def con(tmp_path_factory, scene):
    with sample_console(tmp_path_factory.mktemp("console"), scene, f"tcp/127.0.0.1:{PORT}", viser=False) as c:
        yield c


@pytest.fixture(scope="module")
def cl(con):
    with con.client() as c:
        yield c


@pytest.fixture
def sim(scene, con, monkeypatch):
    """A fresh simulated Fetch in the scene's live placement (the first look's viewpoint), given
    by ``--scene`` (``hrt1 sim-robot --scene``, as ``hrt1 demo`` starts it; the environment's
    HRT1_SIM_SCENE is the other way, tests/test_server_api.py)."""
    monkeypatch.delenv("HRT1_SIM_SCENE", raising=False)
    with SimRobotProcess("--camera-fps", "4", "--odom-noise", "0.03", "--scene", str(scene), port=PORT,
                         ready_timeout=60) as s:
        con.wait_robot(30)
        yield s


def ex(cl, eid):
    return cl.get(f"/api/executions/{eid}").json()


def until(cl, eid, pred, timeout, what):
    def check():
        d = ex(cl, eid)
        return d if pred(d) else None

    return wait_for(check, timeout, what=what)


def to_base_moved(con, cl) -> str:
    """transfer (reused after the first test) -> execution (truth poses) -> approvals -> Stage I -> drive."""
    t = cl.post("/api/jobs", json={"kind": "transfer", "inputs": {"demo": "sample"}}).json()
    assert con.console.jobs.wait(t["id"], 120)["status"] == "succeeded"
    eid = cl.post("/api/executions", json={"demo": "sample", "live": "sample-live", "align_source": "truth"}).json()["id"]
    x = until(cl, eid, lambda d: d["status"] != "aligning", 30, "first look")
    assert x["status"] == "awaiting_approval", x["error"]
    for obj in x["objects"]:
        assert cl.post(f"/api/executions/{eid}/objects/{obj}/approve", json={"approved": True}).status_code == 200
    assert cl.post(f"/api/executions/{eid}/optimize-base").status_code == 202
    x = until(cl, eid, lambda d: d["base"]["status"] not in ("queued", "running"), 60, "Stage I")
    assert x["status"] == "base_planned", x["error"]
    assert cl.post(f"/api/executions/{eid}/move-base").status_code == 202
    x = until(cl, eid, lambda d: d["base_motion"]["status"] != "moving", 60, "base motion")
    assert x["status"] == "base_moved", x["error"]
    return eid


def run_to_done(cl, eid) -> dict:
    r = cl.post(f"/api/executions/{eid}/execute")
    assert r.status_code == 202, r.text
    x = until(cl, eid, lambda d: d["status"] in ("done", "execution_failed"), 60, "execution")
    assert x["status"] == "done", x["error"]
    return x


def test_closed_loop_by_default_records_the_second_look(con, cl, sim, scene):
    from pipeline.align.score import ScoreConfig

    eid = to_base_moved(con, cl)
    r = cl.post(f"/api/executions/{eid}/optimize-trajectory")  # no body: the defaults
    assert r.status_code == 202 and r.json()["status"] == "looking_again"
    live2 = r.json()["relook"]["live"]
    again = cl.post(f"/api/executions/{eid}/optimize-trajectory", json={})  # a double click: the same look
    assert again.json()["relook"]["live"] == live2
    r = cl.post(f"/api/executions/{eid}/execute")
    assert r.status_code == 409 and "nothing was sent" in r.json()["detail"]
    x = until(cl, eid, lambda d: d["status"] in ("trajectory_planned", "plan_rejected", "base_moved",
                                                 "awaiting_second_look_approval"), 90, "second look + Stage II")
    assert x["status"] == "trajectory_planned", x["error"]
    tr, rl = x["trajectory"], x["relook"]
    assert tr["closed_loop"] is True and tr["live"] == live2 and tr["reference"] == "reference_look2.npz"
    assert rl["status"] == "approved" and rl["frames"] == 5 and set(rl["prompts"]) == {"box", "plate"}
    flag_below = ScoreConfig().flag_below  # the alignment's own calibrated threshold, not the console's
    for name, o in rl["objects"].items():
        assert o["status"] == "succeeded" and o["source"].startswith("align")
        assert o["flag_below"] == pytest.approx(flag_below) and o["flagged"] == (o["score"] < flag_below)
        assert not o["flagged"] and o["approved"] is True and o["approved_by"] == "auto", (name, o)
    assert np.allclose(rl["T_new_old_odom"], x["base_motion"]["T_new_old"])
    # the drift corrected: odometry vs the second look (a few mm here), and each against the truth
    assert rl["drift"]["translation_m"] < 0.05 and rl["drift"]["rotation_rad"] < 0.05
    assert rl["error_vs_truth"]["second_look"]["translation_m"] < 0.02
    d = cl.get(f"/api/demos/{live2}").json()
    assert d["frames"] == 5 and d["role"] == "relook"
    # the demo browser lists demos and live scenes; second looks only when asked for
    assert live2 not in {x["name"] for x in cl.get("/api/demos").json()}
    assert live2 in {x["name"] for x in cl.get("/api/demos?relooks=true").json()}
    exdir = con.config.data / "executions" / eid
    assert (exdir / "reference.npz").is_file() and (exdir / "reference_look2.npz").is_file()
    steps = [(s["step"], s["status"]) for s in x["steps"]]
    for s in (("look again", "started"), ("look again", "recorded"), ("align box (second look)", "succeeded"),
              ("look again", "approved"), ("optimize trajectory", "succeeded")):
        assert s in steps, s
    x = run_to_done(cl, eid)
    assert x["run"]["tracking"]["e_trans"] < 0.01
    assert_grasped_and_placed(con, scene, x)


def assert_grasped_and_placed(con, scene, x) -> None:
    """The run went in rest-to-rest pieces, the gripper closing / opening between them at rest;
    the simulated robot held the box after the close, and its own poses of its objects (what it
    publishes on sim/objects, the ground truth) have the box resting on the plate: the task's goal."""
    import json

    from pipeline.synth import goal_satisfied

    run = x["run"]
    assert x["trajectory"]["warnings"] == []  # the transfer holds at every frame from the grasp to the release
    kinds = [(p["kind"], p.get("command")) for p in run["pieces"]]
    assert ("gripper", "close") in kinds and ("gripper", "open") in kinds, kinds
    assert len(run["plan_ids"]) == sum(k == "move" for k, _ in kinds) >= 3 and run["plan_id"] == run["plan_ids"][0]
    assert run["pieces_done"] == len(run["plan_ids"])
    close = next(e for e in run["gripper"] if e["command"] == "close")
    assert close["attached"] == "box" and run["held"] == "box", run["gripper"]
    opened = [e for e in run["gripper"] if e["command"] == "open" and e["waypoint"] > close["waypoint"]]
    assert opened and opened[-1]["attached"] == "", run["gripper"]  # released
    objs = con.console.robot.robot.sim_objects()  # odom = the scene's world frame
    goal = json.loads((scene / "truth" / "truth.json").read_text())["goal"]
    ok, detail = goal_satisfied(goal, objs["box"], objs["plate"])
    assert ok, (detail, {n: np.round(T[:3, 3], 4).tolist() for n, T in objs.items()})
    assert np.allclose(run["sim_objects_end"]["box"], objs["box"][:3, 3], atol=1e-3)
    with np.load(con.config.data / "executions" / x["id"] / "executed.npz") as z:
        assert len(z["t"]) == run["samples"] and np.all(np.diff(z["t"]) > 0)
        assert sorted(set(z["piece"].tolist())) == list(range(len(run["plan_ids"])))


def test_flagged_second_look_waits_for_the_operator(con, cl, sim):
    eid = to_base_moved(con, cl)
    # a stricter flag threshold than the calibrated one: every new pose is flagged
    r = cl.post(f"/api/executions/{eid}/optimize-trajectory", json={"flag_below": 1.0})
    assert r.status_code == 202
    x = until(cl, eid, lambda d: d["status"] not in ("looking_again",), 90, "second look")
    assert x["status"] == "awaiting_second_look_approval", x["error"]
    rl = x["relook"]
    assert all(o["flagged"] and o["approved"] is None for o in rl["objects"].values())
    assert x["trajectory"] is None
    r = cl.post(f"/api/executions/{eid}/execute")
    assert r.status_code == 409 and "look=second" in r.json()["detail"] and "nothing was sent" in r.json()["detail"]
    r = cl.post(f"/api/executions/{eid}/objects/box/approve?look=second", json={"approved": True})
    assert r.status_code == 200 and r.json()["status"] == "awaiting_second_look_approval"
    r = cl.post(f"/api/executions/{eid}/execute")
    assert r.status_code == 409 and "plate" in r.json()["detail"]
    assert cl.post(f"/api/executions/{eid}/objects/box/approve?look=third", json={"approved": True}).status_code == 422
    r = cl.post(f"/api/executions/{eid}/objects/plate/approve?look=second", json={"approved": True, "note": "looks right"})
    assert r.status_code == 200
    x = until(cl, eid, lambda d: d["status"] in ("trajectory_planned", "plan_rejected", "base_moved"), 60, "Stage II")
    assert x["status"] == "trajectory_planned", x["error"]
    assert x["trajectory"]["closed_loop"] and x["relook"]["objects"]["plate"]["approved_by"] == "operator"
    run_to_done(cl, eid)


def test_open_loop_and_robot_disconnect_mid_execution(con, cl, sim):
    eid = to_base_moved(con, cl)
    r = cl.post(f"/api/executions/{eid}/optimize-trajectory", json={"closed_loop": False})
    assert r.status_code == 202 and r.json()["relook"] is None
    x = until(cl, eid, lambda d: d["trajectory"]["status"] not in ("queued", "running"), 60, "Stage II")
    assert x["status"] == "trajectory_planned" and x["trajectory"]["closed_loop"] is False, x["error"]
    before = {"executions": {e["id"] for e in cl.get("/api/executions").json()},
              "jobs": {j["id"] for j in cl.get("/api/jobs?limit=1000").json()},
              "demos": {d["name"] for d in cl.get("/api/demos").json()}}
    assert cl.post(f"/api/executions/{eid}/execute").status_code == 202
    until(cl, eid, lambda d: (d["run"] or {}).get("status") == "executing" and
          con.console.robot.status().get("mode") == "executing", 20, "plan running")
    time.sleep(0.5)
    t_kill = time.monotonic()
    sim.kill()
    x = until(cl, eid, lambda d: d["status"] != "executing", 15, "the disconnect noticed")
    seconds = time.monotonic() - t_kill
    assert x["status"] == "execution_failed" and x["run"]["state"] == "robot_disconnected"
    assert "robot disconnected mid-execution" in x["error"] and "intact" in x["error"], x["error"]
    assert seconds < 5.0, seconds
    assert ("execute", "failed") in [(s["step"], s["status"]) for s in x["steps"]]
    # nothing lost: every execution, job and demo still there, the console still answers
    assert before["executions"] <= {e["id"] for e in cl.get("/api/executions").json()}
    assert before["jobs"] <= {j["id"] for j in cl.get("/api/jobs?limit=1000").json()}
    assert before["demos"] <= {d["name"] for d in cl.get("/api/demos").json()}
    robot = cl.get("/api/robot").json()
    assert not robot["answering"] and "not answering" in robot["text"]
    r = cl.post(f"/api/executions/{eid}/execute")  # the run is recorded: a second click sends nothing
    assert r.status_code == 200 and r.json()["run"]["state"] == "robot_disconnected"
