"""The console's ROS bag import endpoint: a small ROS 1 bag the test writes (rosbags' own writer,
the helpers of test_bag_import) -> an import job -> a new demo listed; a corrupt bag and a bag
without the asked-for topic -> the job's clear error, nothing created, nothing lost."""
from __future__ import annotations

from pathlib import Path

import pytest

httpx = pytest.importorskip("httpx")
pytest.importorskip("rosbags")

from test_bag_import import H, W, write_bag

from pipeline.demo_store import open_demo
from server.testing import RunningConsole


@pytest.fixture(scope="module")
def con(tmp_path_factory):
    with RunningConsole(tmp_path_factory.mktemp("console"), None, viser=False) as c:
        yield c


@pytest.fixture(scope="module")
def cl(con):
    with con.client() as c:
        yield c


def upload(cl, data: bytes, filename: str, **query):
    return cl.post("/api/demos/import", params=query, files={"file": (filename, data, "application/octet-stream")})


def test_bag_upload_becomes_a_demo(con, cl, tmp_path):
    bag = write_bag(tmp_path / "fetch.bag", ros=1, n=10)
    r = upload(cl, bag.read_bytes(), "fetch.bag", name="from-bag", task="move the box")
    assert r.status_code == 201, r.text
    assert r.json()["name"] == "from-bag" and r.json()["job"]["kind"] == "import_bag"
    job = con.console.jobs.wait(r.json()["job"]["id"], 60)
    assert job["status"] == "succeeded", job["error"]
    assert job["params"]["rgb_topic"] == "/head_camera/rgb/image_raw"  # the Fetch's topics by default
    d = cl.get("/api/demos/from-bag").json()
    assert d["frames"] == 5 and d["task"] == "move the box"  # 20 Hz colour in, 10 fps out
    assert "from-bag" in [x["name"] for x in cl.get("/api/demos").json()]
    demo = open_demo(con.config.data / "demos" / "from-bag", check="full")
    assert demo.rgb(0).shape == (H, W, 3)
    assert cl.get("/api/demos/from-bag/frames/0/overlay.jpg").status_code == 200
    # the stored upload goes once the demo holds its frames
    assert job["result"]["upload_removed"] is True and not Path(job["inputs"]["bag"]).exists()
    r = upload(cl, bag.read_bytes(), "fetch.bag", name="from-bag")  # the name is taken
    assert r.status_code == 409 and "already exists" in r.json()["detail"]


def test_corrupt_bag_and_missing_topic_are_clear_errors(con, cl, tmp_path):
    before = {x["name"] for x in cl.get("/api/demos").json()}
    r = upload(cl, b"#ROSBAG V2.0\n" + b"\x00garbage" * 200, "broken.bag", name="broken")
    assert r.status_code == 201, r.text
    job = con.console.jobs.wait(r.json()["job"]["id"], 60)
    assert job["status"] == "failed" and "broken" in job["error"] and "bag" in job["error"].lower(), job["error"]
    bag = write_bag(tmp_path / "fetch.bag", ros=1, n=4)
    r = upload(cl, bag.read_bytes(), "fetch.bag", name="wrongtopic", rgb_topic="/nope/image_raw")
    job = con.console.jobs.wait(r.json()["job"]["id"], 60)
    assert job["status"] == "failed" and "/nope/image_raw" in job["error"], job["error"]
    assert Path(job["inputs"]["bag"]).is_file()  # a failed import keeps the upload for a rerun
    after = {x["name"] for x in cl.get("/api/demos").json()}
    assert after == before  # no half-imported demo, nothing lost
    assert not (con.config.data / "demos" / "broken").exists()
    assert not (con.config.data / "demos" / "wrongtopic").exists()
    for name in before:
        assert cl.get(f"/api/demos/{name}").status_code == 200
    r = cl.get(f"/api/jobs/{job['id']}")
    assert r.json()["status"] == "failed"  # the record stays, for the page's job table
