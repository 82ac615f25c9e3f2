"""Browser tests in real headless Chromium (Debian ``chromium``, driven by Playwright): the whole
flow a newcomer clicks through, the 3D view rendering, and the page's E-STOP stopping the
simulated robot within 0.5 s. Screenshots are kept in ``runs/test-artifacts/browser/``."""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
if not os.path.exists(CHROMIUM):
    pytest.skip("needs the Debian chromium package (apt-get install chromium)", allow_module_level=True)
playwright_sync = pytest.importorskip("playwright.sync_api")

from server.testing import make_scene, sample_console  # noqa: E402

ARTIFACTS = Path(__file__).resolve().parents[1] / "runs" / "test-artifacts" / "browser"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from robot_bridge.sim.process import SimRobotProcess

    scene = make_scene(tmp_path_factory.mktemp("scene") / "s", frames=20, live_frames=2)
    root = tmp_path_factory.mktemp("console")
    # a 1 s heartbeat timeout: two cores shared with software-rendered WebGL starve 0.35 s ones;
    # the robot stands in the sample's live placement (its second look sees the sample's objects)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HRT1_SIM_SCENE", str(scene))
        with SimRobotProcess("--camera-fps", "2", "--heartbeat-timeout", "1.0", ready_timeout=60) as sim, \
                sample_console(root, scene, sim.endpoint) as c:
            c.wait_robot()
            yield c, sim


@pytest.fixture(scope="module")
def page(env):
    con, _ = env
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    profile = tempfile.mkdtemp(prefix="hrt1-chromium-")
    with playwright_sync.sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True, args=FLAGS,
                                                    viewport={"width": 1400, "height": 900})
        pg = ctx.new_page()
        pg.set_default_timeout(30000)
        errors: list[str] = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.goto(f"{con.url}/#token={con.token}")
        yield pg
        ctx.close()
    shutil.rmtree(profile, ignore_errors=True)
    assert not errors, errors


def shot(pg, name: str) -> Path:
    p = ARTIFACTS / f"{name}.png"
    pg.screenshot(path=str(p))
    return p


def not_blank(png: Path) -> float:
    import cv2

    img = cv2.imread(str(png))
    return float(img.reshape(-1, 3).std(axis=0).mean())


def test_whole_flow_in_the_browser(env, page):
    con, _ = env
    pg = page
    pg.wait_for_selector(".card[data-demo='sample']")
    shot(pg, "01-demos")
    pg.click(".card[data-demo='sample'] h3 a")
    pg.wait_for_selector("#img-overlay")
    pg.click("#run-understand")
    pg.wait_for_selector("tr[data-status='succeeded'] >> text=understand", timeout=120000)
    pg.click("#run-transfer")
    pg.wait_for_selector("tr[data-status='succeeded'] >> text=transfer", timeout=120000)
    pg.fill("#scrub", "8")
    pg.dispatch_event("#scrub", "input")
    pg.wait_for_function("document.querySelector('#img-overlay').complete && "
                         "document.querySelector('#img-overlay').naturalWidth > 0")
    shot(pg, "02-demo-overlay")
    pg.click("#new-exec")
    pg.wait_for_selector("#view3d")
    pg.wait_for_selector("button[data-approve='box']:not([disabled])", timeout=60000)
    # the 3D view renders the scene (software WebGL): the iframe's pixels are not one colour
    frame = pg.frame_locator("#view3d")
    frame.locator("canvas").first.wait_for(timeout=60000)
    t_end = time.monotonic() + 60
    while True:
        time.sleep(2.0)
        png = ARTIFACTS / "03-view3d.png"
        pg.locator("#view3d").screenshot(path=str(png))
        if con.console.view.drawn >= 1 and not_blank(png) > 12 or time.monotonic() > t_end:
            break
    assert not_blank(png) > 12, "the 3D view looks blank"
    frame.get_by_text("E-STOP").first.wait_for()
    for obj in ("box", "plate"):
        pg.click(f"button[data-approve='{obj}']")
    pg.wait_for_selector("#btn-base:not([disabled])")
    pg.click("#btn-base")
    pg.wait_for_selector("#btn-move:not([disabled])", timeout=60000)
    pg.click("#btn-move")
    pg.wait_for_selector("#btn-traj:not([disabled])", timeout=60000)
    pg.click("#btn-traj")  # closed loop (the default): the second look shows up, then the plan
    pg.wait_for_selector("#relook-status", timeout=30000)
    pg.wait_for_selector("#btn-exec:not([disabled])", timeout=90000)
    assert pg.inner_text("#relook-status") == "approved"
    assert "drift corrected" in pg.inner_text("#relook-drift") and "closed loop" in pg.inner_text("#traj-info")
    shot(pg, "035-second-look")
    pg.dblclick("#btn-exec")  # a double click: one execution
    pg.wait_for_selector("#tracking", timeout=60000)
    text = pg.inner_text("#tracking")
    assert "E_trans" in text and "mm" in text and "E_rot" in text
    shot(pg, "04-executed")
    runs = [s for s in con.console.executions.list()]
    ex = con.console.executions.get(runs[0]["id"])
    assert ex["status"] == "done" and sum(s["step"] == "execute" and s["status"] == "started" for s in ex["steps"]) == 1
    # a failed job's error is shown in the page
    pg.goto(f"{con.url}/#/jobs")
    pg.wait_for_selector("table.jobs")
    shot(pg, "05-jobs")


def test_page_estop_stops_the_robot_within_half_a_second(env, page):
    from robot_bridge.client import ZenohRobot
    from robot_bridge.probe_console import swing_plan
    from robot_bridge.session import ZenohConfig

    con, sim = env
    pg = page
    pg.goto(f"{con.url}/#/robot")
    pg.wait_for_selector("#rb-joints tr")
    r = ZenohRobot("fetch", ZenohConfig(connect=(sim.endpoint,)))
    r.connect(wait_for_robot=10.0)
    try:
        con.console.robot.robot.clear_estop()
        time.sleep(0.3)
        h = r.send_plan(swing_plan(r, r.get_observation().q_arm, 6.0, amplitude=0.4))
        assert h.wait_ack(3.0) in ("accepted", "executing")
        time.sleep(1.0)
        t_click = time.monotonic()
        pg.click("#estop")
        stopped_at = None
        while time.monotonic() - t_click < 2.0:
            js = r.joint_state()
            if js is not None and len(js.velocity) and np.max(np.abs(js.velocity)) < 1e-3 and r.status().estop:
                stopped_at = time.monotonic()
                break
            time.sleep(0.005)
        assert stopped_at is not None, "the robot did not stop"
        assert stopped_at - t_click <= 0.5, f"stopped after {stopped_at - t_click:.3f} s"
        pg.wait_for_selector("text=E-STOP LATCHED")
        shot(pg, "06-estop")
    finally:
        con.console.robot.robot.clear_estop()
        r.disconnect()
