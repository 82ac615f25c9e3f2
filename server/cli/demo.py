"""``hrt1 demo``: the main job. Generates the sample synthetic demo + live scene if absent
(``hrt1 quickstart``), puts it into the console's data dir (demo ``sample``, live frames
``sample-live``, ground truth for the synthetic scene), starts the simulated Fetch standing in
that scene's live placement (``hrt1 sim-robot --scene DATA/scenes/sample``: the sample's own
objects on its table, so the second look after the base move sees them) and the console, and
prints the URL: click through the whole flow without a robot.

``--check`` starts everything, verifies it is up (HTTP 200 from the API, the 3D view's port
answering, the simulated robot connected), prints the summary and exits (0 = all up).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import threading
import time
import urllib.request
from pathlib import Path

SAMPLE = "sample"


def register(sub) -> None:
    from .serve import add_console_arguments

    p = sub.add_parser("demo", help="the main job: sample scene + simulated robot + console, prints the URL",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_console_arguments(p)
    p.add_argument("--scene", type=Path, default=Path("runs/quickstart"), help="sample scene folder")
    p.add_argument("--sim-port", type=int, default=0, help="zenoh port of the simulated robot (0 = any free)")
    p.add_argument("--camera-fps", type=float, default=5.0, help="simulated head camera rate [Hz]")
    p.add_argument("--check", action="store_true", help="start, verify everything is up, print, exit")
    p.add_argument("--check-timeout", type=float, default=60.0, help="[s] for --check")
    p.set_defaults(func=run, _demo=True)


def install_sample(scene: Path, data: Path, name: str = SAMPLE) -> list[str]:
    """Copy the synthetic scene into the data dir once (DATA/scenes/NAME/{demo,live,truth}) and
    list it as demos NAME and NAME-live (links in DATA/demos/)."""
    done = []
    demos = data / "demos"
    demos.mkdir(parents=True, exist_ok=True)
    dst = data / "scenes" / name
    if not dst.exists():
        tmp = dst.parent / f".{name}.copy"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(scene, tmp, ignore=shutil.ignore_patterns("transfer", "hands.npz", "understand.json",
                                                                  "contact_sheet.png"))
        tmp.rename(dst)
        done.append(str(dst))
        _add_prompts(dst / "demo", dst / "truth")
    for part, link in (("demo", demos / name), ("live", demos / f"{name}-live")):
        if not link.exists() and not link.is_symlink():
            link.symlink_to(Path("..") / "scenes" / name / part, target_is_directory=True)
            done.append(str(link))
    return done


def _add_prompts(demo: Path, truth_dir: Path) -> None:
    """Object prompts (boxes on the first frame, as an operator would draw them) into meta.json,
    so that ``understand`` runs on the sample as on an annotated recording."""
    from pipeline.demo_store import write_json_atomic
    from pipeline.synth import load_truth

    meta_p = demo / "meta.json"
    meta = json.loads(meta_p.read_text())
    if meta.get("prompts"):
        return
    try:
        from pipeline.objects.types import mask_box
    except ImportError:
        return
    truth = load_truth(truth_dir)
    prompts = {}
    for obj in truth.object_names:
        b = mask_box(truth.mask("demo", 0, obj))
        if b is not None:
            prompts[obj] = [float(v) for v in b]
    meta["prompts"] = prompts
    write_json_atomic(meta_p, meta)


def ensure_scene(scene: Path) -> None:
    from . import quickstart

    if (scene / "demo").is_dir() and (scene / "live").is_dir() and (scene / "truth").is_dir():
        return
    print(f"generating the sample scene into {scene} (once) ...", flush=True)
    ns = argparse.Namespace(out=str(scene), seed=0, task=quickstart.SAMPLE_TASK, regenerate=False)
    rc = quickstart.run(ns)
    if rc:
        raise SystemExit(rc)


def _get(url: str, timeout: float = 2.0) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read()
    except Exception as exc:  # noqa: BLE001
        return 0, str(exc).encode()


def run(args) -> int:
    from robot_bridge.sim.process import SimRobotProcess

    from .serve import config_from_args, make_server, print_banner

    ensure_scene(args.scene)
    installed = install_sample(args.scene, args.data)
    if installed:
        print("sample installed: " + ", ".join(installed), flush=True)
    scene = (args.data / "scenes" / SAMPLE).resolve()  # the installed copy: what the console's demos are
    sim = SimRobotProcess("--camera-fps", str(args.camera_fps), "--scene", str(scene), prefix=args.robot_prefix,
                          port=args.sim_port or None, ready_timeout=60.0)
    print(f"starting the simulated Fetch on {sim.endpoint} in the sample's live placement ({scene}) ...",
          flush=True)
    sim.start()
    try:
        config = config_from_args(args, robot_connect=(sim.endpoint,), robot=True)
        console, server = make_server(config)
        t = threading.Thread(target=server.run, name="uvicorn", daemon=True)
        t.start()
        t_end = time.monotonic() + args.check_timeout
        while not server.started and t.is_alive() and time.monotonic() < t_end:
            time.sleep(0.05)
        if not server.started:
            print("the console did not start (is the port free?)", file=sys.stderr)
            return 1
        print_banner(console, config)
        print(f"  simulated robot: prefix {args.robot_prefix} on {sim.endpoint}, in the live placement of "
              f"{scene}; demo '{SAMPLE}', live frames '{SAMPLE}-live'", flush=True)
        if args.check:
            return _check(console, config, t_end, scene)
        try:
            while t.is_alive():
                t.join(0.5)
        except KeyboardInterrupt:
            pass
        server.should_exit = True
        t.join(10.0)
        return 0
    finally:
        if args.check:
            try:
                server.should_exit = True
                t.join(10.0)
            except NameError:
                pass
        sim.stop()


def _in_scene(console, scene: Path) -> bool:
    """The simulated robot stands where the sample's live frames were taken (its true base pose,
    which only a simulated robot publishes, is the scene's live base)."""
    import numpy as np

    r = console.robot.robot
    gt = r.ground_truth_base() if r is not None and console.robot.connected else None
    if gt is None:
        return False
    T = np.asarray(json.loads((scene / "truth" / "truth.json").read_text())["robot"]["live"]["T_wb"], float)
    x, y, th = gt.planar
    return bool(np.hypot(x - T[0, 3], y - T[1, 3]) < 0.01 and abs(np.angle(np.exp(1j * (th - np.arctan2(T[1, 0], T[0, 0]))))) < 0.01)


def _check(console, config, t_end: float, scene: Path | None = None) -> int:
    base = f"http://127.0.0.1:{config.port}"
    checks = {"api": False, "demos": False, "viser": False, "robot": False}
    if scene is not None:
        checks["scene"] = False
    detail = {}
    while time.monotonic() < t_end and not all(checks.values()):
        if scene is not None and not checks["scene"]:
            checks["scene"] = _in_scene(console, scene)
        code, body = _get(f"{base}/api/health")
        checks["api"] = code == 200
        if code == 200:
            h = json.loads(body)
            detail["health"] = h
            checks["robot"] = bool(h.get("robot_connected")) and "not answering" not in h.get("robot", "")
            vp = h.get("viser_port")
            if vp:
                vcode, _ = _get(f"http://127.0.0.1:{vp}/")
                checks["viser"] = vcode == 200
        code, body = _get(f"{base}/api/demos")
        if code == 200:
            names = [d["name"] for d in json.loads(body)]
            detail["demos"] = names
            checks["demos"] = SAMPLE in names and f"{SAMPLE}-live" in names
        if not all(checks.values()):
            time.sleep(0.3)
    print("check: " + ", ".join(f"{k} {'OK' if v else 'FAILED'}" for k, v in checks.items()), flush=True)
    h = detail.get("health", {})
    print(f"  API {base}/api/health -> {'200' if checks['api'] else 'no answer'}; 3D view port "
          f"{h.get('viser_port')}; robot: {h.get('robot')}; demos: {', '.join(detail.get('demos', []))}"
          + (f"; simulated robot {'in' if checks['scene'] else 'NOT in'} the live placement of {scene}"
             if scene is not None else ""), flush=True)
    return 0 if all(checks.values()) else 1
