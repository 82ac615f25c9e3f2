"""API tests of the operator console (httpx against a real uvicorn on 127.0.0.1, the simulated
Fetch over zenoh, job worker processes): every endpoint, auth, bad input, kill, restart."""
from __future__ import annotations

import io
import json
import os
import signal
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")

from pipeline.demo_store import open_demo  # noqa: E402
from server.testing import RunningConsole, free_port, make_scene, sample_console, wait_for  # noqa: E402


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("scene") / "s", frames=20, live_frames=2)


@pytest.fixture(scope="module")
def sim(scene):
    from robot_bridge.sim.process import SimRobotProcess

    with pytest.MonkeyPatch.context() as mp:  # the robot stands in the sample's live placement
        mp.setenv("HRT1_SIM_SCENE", str(scene))
        with SimRobotProcess("--camera-fps", "2", ready_timeout=60) as s:
            yield s


@pytest.fixture(scope="module")
def con(tmp_path_factory, scene, sim):
    root = tmp_path_factory.mktemp("console")
    with sample_console(root, scene, sim.endpoint, max_upload_mb=16) as c:
        c.wait_robot()
        yield c


@pytest.fixture(scope="module")
def cl(con):
    with con.client() as c:
        yield c


def zip_folder(folder: Path, prefix: str = "") -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                z.write(p, prefix + str(p.relative_to(folder)))
    return buf.getvalue()


def ex_status(cl, ex_id):
    return cl.get(f"/api/executions/{ex_id}").json()


# ----------------------------------------------------------------------------- basics + auth

def test_health_docs_and_openapi_errors(con, cl):
    h = cl.get("/api/health").json()
    assert h["ok"] and h["viser_port"] and h["robot_connected"]
    assert httpx.get(f"http://127.0.0.1:{h['viser_port']}/").status_code == 200
    assert cl.get("/docs").status_code == 200
    spec = cl.get("/openapi.json").json()
    post_paths = [(p, m) for p, ms in spec["paths"].items() for m in ms if m in ("post", "delete")]
    assert len(post_paths) >= 15
    for p, m in post_paths:  # every changing endpoint documents 401 and its other errors
        responses = spec["paths"][p][m]["responses"]
        assert "401" in responses, (p, m)
        assert any(c[0] in "45" and c != "401" for c in responses) or p.endswith("stop"), (p, m)
    assert cl.get("/").status_code == 200 and "E-STOP" in cl.get("/").text


MUTATING = [("POST", "/api/jobs"), ("POST", "/api/jobs/x/cancel"), ("POST", "/api/jobs/x/rerun"),
            ("POST", "/api/demos/import"), ("DELETE", "/api/demos/sample"), ("POST", "/api/trash/a@1/restore"),
            ("DELETE", "/api/trash/a@1"), ("POST", "/api/executions"), ("POST", "/api/executions/x/execute"),
            ("POST", "/api/executions/x/objects/box/approve"), ("POST", "/api/executions/x/optimize-base"),
            ("POST", "/api/executions/x/move-base"), ("POST", "/api/executions/x/optimize-trajectory"),
            ("POST", "/api/robot/estop"), ("POST", "/api/robot/clear-estop"), ("POST", "/api/capture/stream"),
            ("POST", "/api/capture/begin"), ("POST", "/api/capture/stop"), ("POST", "/api/voice")]


@pytest.mark.parametrize("method,path", MUTATING)
def test_401_without_token(con, method, path):
    with con.client(auth=False) as anon:
        r = anon.request(method, path, json={})
        assert r.status_code == 401, r.text
        assert "token" in r.json()["detail"]
        r = anon.request(method, path, json={}, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401 and "wrong token" in r.json()["detail"]


def test_reads_open_on_loopback_and_token_everywhere_beyond(con, tmp_path):
    with con.client(auth=False) as anon:
        assert anon.get("/api/demos").status_code == 200
    from server.app import create_app
    from server.config import ConsoleConfig

    cfg = ConsoleConfig(data=tmp_path, host="0.0.0.0", viser=False, robot=False, token="t0k")
    app = create_app(cfg)
    from fastapi.testclient import TestClient

    c = TestClient(app)  # no lifespan: only the request layer
    assert c.get("/api/demos").status_code == 401
    assert c.get("/api/demos", headers={"Authorization": "Bearer t0k"}).status_code == 200


# ----------------------------------------------------------------------------- demos

def test_demo_list_detail_images(cl):
    names = [d["name"] for d in cl.get("/api/demos").json()]
    assert {"sample", "sample-live"} <= set(names)
    d = cl.get("/api/demos/sample").json()
    assert d["frames"] == 20 and d["objects"]["manipulated"] == "box" and len(d["frame_ids"]) == 20
    for kind in ("colour", "depth", "overlay", "thumb"):
        r = cl.get(f"/api/demos/sample/frames/3/{kind}.jpg")
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content[:2] == b"\xff\xd8"
    r = cl.get("/api/demos/sample/frames/99/colour.jpg")
    assert r.status_code == 404 and "0..19" in r.json()["detail"]
    assert cl.get("/api/demos/sample/frames/0/x.jpg").status_code == 404
    r = cl.get("/api/demos/nope")
    assert r.status_code == 404 and "'nope' not found" in r.json()["detail"]
    assert r.headers["x-content-type-options"] == "nosniff"  # on errors too (the ASGI middleware)


def test_demo_detail_is_cached_until_the_demo_changes_on_disk(scene, tmp_path):
    """The pages poll the detail: it is kept per demo and rebuilt when its files change."""
    import json
    import shutil

    from server.library import Library

    lib = Library(tmp_path)
    shutil.copytree(scene / "demo", lib.demos_dir / "d")
    d1 = lib.detail("d")
    n = len(d1["frame_ids"])
    d1["meta"]["task"] = "changed by the caller"  # a copy: the cache is not touched
    assert lib.detail("d")["meta"]["task"] != "changed by the caller"
    last = sorted((lib.demos_dir / "d" / "rgb").iterdir())[-1]
    last.unlink()
    for sub in ("depth", "pose"):
        next((lib.demos_dir / "d" / sub).glob(last.stem + ".*")).unlink()
    d2 = lib.detail("d")
    assert d2.get("ok"), d2
    assert len(d2["frame_ids"]) == n - 1 and lib.summary("d")["frames"] == n - 1
    meta = json.loads((lib.demos_dir / "d" / "meta.json").read_text())
    meta["task"] = "a new task text"
    (lib.demos_dir / "d" / "meta.json").write_text(json.dumps(meta))
    assert lib.detail("d")["meta"]["task"] == "a new task text"


def test_bad_names_and_traversal(cl):
    for bad in ("..%2F..%2Fetc", "..", "a..b"):
        r = cl.get(f"/api/demos/{bad}")
        assert r.status_code in (404, 422), (bad, r.text)
    r = cl.post("/api/demos/import?name=../evil", content=b"x", headers={"Content-Type": "application/zip"})
    assert r.status_code == 422 and "not allowed" in r.json()["detail"]
    r = cl.post("/api/jobs", json={"kind": "transfer", "inputs": {"demo": "../sample"}})
    assert r.status_code == 422 and "not allowed" in r.json()["detail"]


def test_import_errors(con, cl, scene):
    r = cl.post("/api/demos/import", content=b"not a zip", headers={"Content-Type": "application/zip"})
    assert r.status_code == 422 and "not a zip" in r.json()["detail"]
    r = cl.post("/api/demos/import", content=b"{}", headers={"Content-Type": "text/plain"})
    assert r.status_code == 415
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("../../evil.txt", "x")
    r = cl.post("/api/demos/import?name=evil", content=buf.getvalue(), headers={"Content-Type": "application/zip"})
    assert r.status_code == 422 and "unsafe path" in r.json()["detail"]
    assert not (con.config.data.parent / "evil.txt").exists()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("readme.txt", "hello")
    r = cl.post("/api/demos/import?name=notademo", content=buf.getvalue(), headers={"Content-Type": "application/zip"})
    assert r.status_code == 422 and r.json()["detail"].startswith("not a demo")
    assert "notademo" not in [d["name"] for d in cl.get("/api/demos").json()]
    huge = b"0" * (con.config.max_upload_bytes + 10)
    r = cl.post("/api/demos/import?name=huge", content=huge, headers={"Content-Type": "application/zip"})
    assert r.status_code == 413 and "limit" in r.json()["detail"]


def test_import_delete_restore_purge(cl, scene):
    data = zip_folder(scene / "demo", "mydemo/")
    r = cl.post("/api/demos/import", files={"file": ("mydemo.zip", data, "application/zip")})
    assert r.status_code == 201, r.text
    assert r.json() == {"name": "mydemo", "frames": 20}
    assert cl.post("/api/demos/import", files={"file": ("mydemo.zip", data)}).status_code == 409
    r = cl.delete("/api/demos/mydemo")
    assert r.status_code == 409 and "confirm" in r.json()["detail"]
    r = cl.delete("/api/demos/mydemo?confirm=mydemo")
    assert r.status_code == 200
    tid = r.json()["trash_id"]
    assert "mydemo" not in [d["name"] for d in cl.get("/api/demos").json()]
    assert tid in [t["trash_id"] for t in cl.get("/api/trash").json()]
    assert cl.post(f"/api/trash/{tid}/restore").json() == {"restored": "mydemo"}
    assert cl.get("/api/demos/mydemo").status_code == 200
    tid = cl.delete("/api/demos/mydemo?confirm=mydemo").json()["trash_id"]
    assert cl.delete(f"/api/trash/{tid}").status_code == 409
    assert cl.delete(f"/api/trash/{tid}?confirm={tid}").status_code == 200
    assert cl.post(f"/api/trash/{tid}/restore").status_code == 404


# ----------------------------------------------------------------------------- jobs

def test_job_kinds_and_bad_requests(cl):
    kinds = {k["kind"]: k for k in cl.get("/api/job-kinds").json()}
    assert {"understand", "transfer", "align", "plan_base", "plan_joints", "import_bag"} <= set(kinds)
    assert all("installed" in k for k in kinds.values())
    r = cl.post("/api/jobs", json={"kind": "nope", "inputs": {}})
    assert r.status_code == 404 and "unknown job kind" in r.json()["detail"]
    r = cl.post("/api/jobs", json={"kind": "transfer", "inputs": {}})
    assert r.status_code == 422 and "demo" in r.json()["detail"]
    r = cl.post("/api/jobs", json={"kind": "transfer", "inputs": {"demo": "ghost"}})
    assert r.status_code == 404
    r = cl.post("/api/jobs", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "invalid request" in r.json()["detail"]
    r = cl.post("/api/jobs", json={"kind": "transfer", "inputs": {}, "bogus": 1})
    assert r.status_code == 422 and "bogus" in r.json()["detail"]
    assert cl.get("/api/jobs/job-nope").status_code == 404
    assert cl.post("/api/jobs/job-nope/cancel").status_code == 404


def test_job_sse_progress_and_cancel(cl):
    j = cl.post("/api/jobs", json={"kind": "selftest", "inputs": {}, "params": {"seconds": 0.6}}).json()
    events = []
    with cl.stream("GET", f"/api/jobs/{j['id']}/events") as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("data: "):
                events.append(json.loads(line[6:]))
    assert events[-1]["status"] == "succeeded"
    assert any(e.get("type") == "job" and 0 < (e.get("progress") or 0) < 1 for e in events)
    j = cl.post("/api/jobs", json={"kind": "selftest", "inputs": {}, "params": {"seconds": 20}}).json()
    wait_for(lambda: cl.get(f"/api/jobs/{j['id']}").json()["status"] == "running", 20)
    cl.post(f"/api/jobs/{j['id']}/cancel")
    rec = wait_for(lambda: (lambda x: x if x["status"] == "cancelled" else None)(cl.get(f"/api/jobs/{j['id']}").json()), 10)
    assert "cancelled" in rec["error"]


def test_killed_job_is_recorded_and_demo_intact(con, cl, scene):
    data = zip_folder(scene / "demo")
    cl.post("/api/demos/import?name=killme", content=data, headers={"Content-Type": "application/zip"})
    j = cl.post("/api/jobs", json={"kind": "transfer", "inputs": {"demo": "killme"},
                                   "params": {"hands": "truth", "steps": 400}}).json()
    assert j["status"] in ("queued", "running")  # no truth for an imported copy: it fails or is killed
    rec = wait_for(lambda: (lambda x: x if x["status"] != "queued" else None)(cl.get(f"/api/jobs/{j['id']}").json()), 20)
    pid = con.console.jobs.running_pids().get(j["id"])
    if pid is not None:
        os.killpg(pid, signal.SIGKILL)
    rec = wait_for(lambda: (lambda x: x if x["status"] in ("failed", "succeeded") else None)(
        cl.get(f"/api/jobs/{j['id']}").json()), 20)
    assert rec["status"] == "failed"
    assert "killed (SIGKILL)" in rec["error"] or "ground truth" in rec["error"]
    open_demo(con.config.data / "demos" / "killme", check="full")  # intact
    assert not (con.config.data / "demos" / "killme" / "out" / "transfer" / "latest.json").exists()
    # a real mid-run kill: a long selftest
    j = cl.post("/api/jobs", json={"kind": "selftest", "inputs": {"demo": "killme"}, "params": {"seconds": 30}}).json()
    wait_for(lambda: con.console.jobs.running_pids().get(j["id"]), 20)
    os.killpg(con.console.jobs.running_pids()[j["id"]], signal.SIGKILL)
    rec = wait_for(lambda: (lambda x: x if x["status"] == "failed" else None)(cl.get(f"/api/jobs/{j['id']}").json()), 20)
    assert "killed (SIGKILL)" in rec["error"] and "intact" in rec["error"]
    open_demo(con.config.data / "demos" / "killme", check="full")
    r = cl.post(f"/api/jobs/{j['id']}/rerun")
    assert r.status_code == 202 and r.json()["id"] != j["id"]
    cl.post(f"/api/jobs/{r.json()['id']}/cancel")


# ----------------------------------------------------------------------------- the whole execution

def test_full_execution_flow(con, cl):
    j = cl.post("/api/jobs", json={"kind": "understand", "inputs": {"demo": "sample"}}).json()
    job = con.console.jobs.wait(j["id"], 120)
    assert job["status"] == "succeeded", job["error"]
    assert job["result"]["hands"] and set(job["result"]["masks"]) == {"box", "plate"}
    t = cl.post("/api/jobs", json={"kind": "transfer", "inputs": {"demo": "sample"}}).json()
    t = con.console.jobs.wait(t["id"], 120)
    assert t["status"] == "succeeded", t["error"]
    again = cl.post("/api/jobs", json={"kind": "transfer", "inputs": {"demo": "sample"}}).json()
    assert again["status"] == "succeeded" and again["reused_from"] == t["id"]  # identical inputs: reused
    r = cl.post("/api/executions", json={"demo": "sample", "live": "nope"})
    assert r.status_code == 404
    ex = cl.post("/api/executions", json={"demo": "sample", "live": "sample-live"}).json()
    eid = ex["id"]
    r = cl.post(f"/api/executions/{eid}/optimize-base")
    assert r.status_code == 409 and "approve" in r.json()["detail"]
    wait_for(lambda: ex_status(cl, eid)["status"] == "awaiting_approval", 60, what="alignment")
    assert cl.post(f"/api/executions/{eid}/objects/mug/approve", json={"approved": True}).status_code == 404
    assert cl.post(f"/api/executions/{eid}/objects/box/approve", json={"approved": "maybe"}).status_code == 422
    r = cl.post(f"/api/executions/{eid}/execute")
    assert r.status_code == 409 and "nothing was sent" in r.json()["detail"]
    for obj in ("box", "plate"):
        assert cl.post(f"/api/executions/{eid}/objects/{obj}/approve", json={"approved": True}).status_code == 200
    assert cl.post(f"/api/executions/{eid}/optimize-base").status_code == 202
    x = wait_for(lambda: (lambda d: d if d["base"]["status"] not in ("queued", "running") else None)(ex_status(cl, eid)), 60)
    assert x["status"] == "base_planned", x["error"]
    assert cl.post(f"/api/executions/{eid}/move-base").status_code == 202
    x = wait_for(lambda: (lambda d: d if d["base_motion"]["status"] != "moving" else None)(ex_status(cl, eid)), 60)
    assert x["status"] == "base_moved", x["error"]
    assert cl.post(f"/api/executions/{eid}/optimize-trajectory").status_code == 202  # closed loop: looks again
    x = wait_for(lambda: (lambda d: d if d["status"] in ("trajectory_planned", "plan_rejected", "base_moved",
                                                         "awaiting_second_look_approval") else None)(
        ex_status(cl, eid)), 90)
    assert x["status"] == "trajectory_planned", x["error"]
    assert x["trajectory"]["closed_loop"] and x["relook"]["status"] == "approved"
    # a double click: one execution
    rs = []
    ts = [threading.Thread(target=lambda: rs.append(cl.post(f"/api/executions/{eid}/execute"))) for _ in range(2)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert sorted(r.status_code for r in rs) == [200, 202]
    assert len({r.json()["run"]["plan_id"] for r in rs}) == 1
    x = wait_for(lambda: (lambda d: d if d["status"] in ("done", "execution_failed") else None)(ex_status(cl, eid)), 60)
    assert x["status"] == "done", x["error"]
    tr = x["run"]["tracking"]
    assert tr["e_trans"] < 0.01 and tr["e_rot"] < 0.05 and tr["n"] > 10
    # rest-to-rest pieces, the gripper closed at rest at the grasp waypoint: the robot held the box
    # (whether it is then put on the plate depends on the transfer here: tests/test_console_closed_loop.py)
    assert len(x["run"]["plan_ids"]) >= 3 and x["run"]["held"] == "box", x["run"].get("gripper")
    steps = [s["step"] for s in x["steps"]]
    for s in ("created", "align box", "approve box", "optimize base", "move base", "optimize trajectory", "execute"):
        assert s in steps
    assert (con.config.data / "executions" / eid / "executed.npz").is_file()
    assert cl.get("/api/executions").json()[0]["id"] == eid
    assert cl.post(f"/api/executions/{eid}/view").json()["viewing"] == eid
    assert cl.post(f"/api/executions/{eid}/objects/box/approve", json={"approved": False}).status_code == 409


# ----------------------------------------------------------------------------- robot + capture

def test_robot_status_estop_and_clear(cl):
    s = cl.get("/api/robot").json()
    assert s["connected"] and "arm" not in s["text"].lower() or s["joints"]
    assert cl.post("/api/robot/estop").json()["estop"] is True
    wait_for(lambda: cl.get("/api/robot").json()["estop"], 5)
    cl.post("/api/robot/clear-estop")
    wait_for(lambda: not cl.get("/api/robot").json()["estop"], 5)


def test_capture_voice_and_mjpeg(con, cl):
    with cl.stream("GET", "/api/stream.mjpg?frames=2&fps=10") as r:
        assert r.headers["content-type"].startswith("multipart/x-mixed-replace")
        body = b"".join(r.iter_bytes())
    assert body.count(b"\xff\xd8") >= 1 and b"--frame" in body
    r = cl.post("/api/voice", json={"text": "sing a song"})
    assert r.status_code == 422 and "not understood" in r.json()["detail"]
    assert cl.post("/api/voice", json={"text": "Stream"}).json()["capture"]["state"] == "streaming"
    r = cl.post("/api/capture/begin", json={"name": "cap1", "fps": 5})
    assert r.status_code == 200 and r.json()["state"] == "recording"
    assert cl.post("/api/capture/begin", json={"name": "cap1"}).json()["recording"] == "cap1"  # idempotent
    wait_for(lambda: cl.get("/api/capture").json()["frames"] >= 3, 20)
    r = cl.post("/api/voice", json={"text": "stop capture"})
    assert r.status_code == 200
    wait_for(lambda: cl.get("/api/capture").json()["state"] == "idle", 10)
    d = cl.get("/api/demos/cap1").json()
    assert d["frames"] >= 3 and d["role"] == "capture"
    open_demo(con.config.data / "demos" / "cap1", check="full")
    assert cl.post("/api/capture/begin", json={"name": "../x"}).status_code == 422


def test_robot_offline_is_a_clear_error(tmp_path):
    with RunningConsole(tmp_path, robot_endpoint=f"tcp/127.0.0.1:{free_port()}", viser=False) as c, c.client() as cl:
        s = cl.get("/api/robot").json()
        assert not s["connected"] and "offline" in s["text"]
        r = cl.post("/api/robot/estop")
        assert r.status_code == 503 and "offline" in r.json()["detail"]
        r = cl.post("/api/capture/begin", json={})
        assert r.status_code == 503
        assert cl.get("/api/stream.mjpg").status_code == 503


# ----------------------------------------------------------------------------- restart + remote worker

def test_restart_keeps_jobs_and_executions(tmp_path, scene):
    with sample_console(tmp_path, scene, None, viser=False) as c, c.client() as cl:
        done = cl.post("/api/jobs", json={"kind": "selftest", "inputs": {"demo": "sample"}, "params": {"seconds": 0.2}}).json()
        c.console.jobs.wait(done["id"], 20)
        long = cl.post("/api/jobs", json={"kind": "selftest", "inputs": {}, "params": {"seconds": 30}}).json()
        wait_for(lambda: cl.get(f"/api/jobs/{long['id']}").json()["status"] == "running", 20)
        c.console.store.insert_execution("exe-test", "sample", "sample-live", {"id": "exe-test", "status": "created",
                                                                                 "objects": {}})
    with RunningConsole(tmp_path, None, viser=False) as c2, c2.client() as cl:
        jobs = {j["id"]: j for j in cl.get("/api/jobs").json()}
        assert jobs[done["id"]]["status"] == "succeeded"
        assert jobs[long["id"]]["status"] == "interrupted" and "rerun" in jobs[long["id"]]["error"]
        assert "exe-test" in [x["id"] for x in cl.get("/api/executions").json()]
        r = cl.post(f"/api/jobs/{long['id']}/rerun")
        assert r.status_code == 202
        cl.post(f"/api/jobs/{r.json()['id']}/cancel")


def test_remote_worker_over_zenoh_loopback(tmp_path, scene):
    from server.remote_worker import RemoteWorker

    ep = f"tcp/127.0.0.1:{free_port()}"
    with sample_console(tmp_path, scene, None, viser=False, workers=0, jobs_endpoint=ep) as c, c.client() as cl:
        w = RemoteWorker(ep, poll=0.1)
        t = threading.Thread(target=w.run, kwargs={"max_seconds": 60}, daemon=True)
        t.start()
        j = cl.post("/api/jobs", json={"kind": "selftest", "inputs": {}, "params": {"seconds": 0.3}}).json()
        rec = c.console.jobs.wait(j["id"], 30)
        assert rec["status"] == "succeeded" and rec["worker"].startswith("remote:")
        assert rec["result"]["steps"] == 3
        w.stop()
        t.join(10)
