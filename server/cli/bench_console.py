"""``hrt1 bench console``: the console's speed on loopback.

Starts the sample console (simulated robot, 3D view), then with ``--clients`` concurrent clients
hammers the read endpoints (from a separate process, :mod:`server.cli.http_load`) while a pipeline job (transfer) runs, and reports p50/p99 latency
(target p99 <= 50 ms), the time to serve a frame overlay image not yet cached (target <= 100 ms),
and the idle console's resident memory, server + 3D view (target < 1.5 GiB). Self-stopping.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

P99_TARGET_MS = 50.0
OVERLAY_TARGET_MS = 100.0
RSS_TARGET_GIB = 1.5


def add_arguments(p) -> None:
    p.add_argument("--clients", type=int, default=20)
    p.add_argument("--seconds", type=float, default=8.0, help="load duration [s] (bounded)")
    p.add_argument("--frames", type=int, default=30, help="frames of the sample scene")
    p.add_argument("--job-steps", type=int, default=4000,
                   help="Adam steps of the transfer job that runs during the load (long enough to outlast it)")
    p.add_argument("--json", action="store_true")


def _rss_bytes() -> int:
    import psutil

    return int(psutil.Process().memory_info().rss)


def run_bench_console(args) -> dict:
    import numpy as np

    from robot_bridge.sim.process import SimRobotProcess
    from server.testing import make_scene, sample_console

    seconds = min(float(args.seconds), 60.0)
    with tempfile.TemporaryDirectory(prefix="hrt1-bench-console-") as tmp:
        tmp = Path(tmp)
        scene = make_scene(tmp / "scene", frames=args.frames, live_frames=2)
        with SimRobotProcess("--camera-fps", "2") as sim, sample_console(tmp / "data", scene, sim.endpoint) as c:
            c.wait_robot()
            time.sleep(2.0)
            rss_idle = _rss_bytes()
            with c.client() as cl:
                cl.get("/api/demos/sample/frames/0/colour.jpg")
                over = []
                for i in range(1, 6):  # uncached overlays
                    t0 = time.perf_counter()
                    r = cl.get(f"/api/demos/sample/frames/{i}/overlay.jpg")
                    over.append((time.perf_counter() - t0) * 1000)
                    r.raise_for_status()
                job = cl.post("/api/jobs", json={"kind": "transfer", "inputs": {"demo": "sample"},
                                                 "params": {"hands": "truth", "steps": args.job_steps},
                                                 "force": True}).json()
            paths = ["/api/demos", "/api/demos/sample", "/api/jobs?limit=20", "/api/robot", "/api/health",
                     f"/api/jobs/{job['id']}", "/api/demos/sample/frames/3/thumb.jpg"]
            # the clients in their own process (as browsers are): their work must not share the
            # console's interpreter and count as the console's latency
            out = subprocess.run([sys.executable, "-m", "server.cli.http_load", c.url, str(seconds),
                                  str(args.clients), *paths], capture_output=True, text=True,
                                 timeout=seconds + 60, check=True)
            load = json.loads(out.stdout)
            job_status = c.console.store.get_job(job["id"])["status"]
            c.console.jobs.cancel(job["id"])
    if job_status != "running":
        raise RuntimeError(f"the transfer job was {job_status!r} at the end of the load, not running: "
                           "raise --job-steps so the load is measured while a job runs")
    if load["error_count"]:
        raise RuntimeError(f"{load['error_count']} requests failed under load, e.g. {load['errors'][:3]}")
    lat = [v for vs in load["latency_ms"].values() for v in vs]
    per_path = {p: round(float(np.percentile(v, 99)), 1) for p, v in load["latency_ms"].items() if v}
    a = np.asarray(lat)
    row = {"bench": "console", "clients": args.clients, "seconds": seconds, "requests": int(len(a)),
           "rps": round(len(a) / seconds, 1), "p50_ms": round(float(np.percentile(a, 50)), 2),
           "p99_ms": round(float(np.percentile(a, 99)), 2), "p99_ms_per_path": per_path,
           "job_during_load": job_status,
           "overlay_ms_max": round(max(over), 2), "overlay_ms_median": round(float(np.median(over)), 2),
           "idle_rss_gib": round(rss_idle / 2**30, 3),
           "targets": {"p99_ms": P99_TARGET_MS, "overlay_ms": OVERLAY_TARGET_MS, "idle_rss_gib": RSS_TARGET_GIB}}
    row["pass"] = bool(row["p99_ms"] <= P99_TARGET_MS and row["overlay_ms_max"] <= OVERLAY_TARGET_MS
                       and row["idle_rss_gib"] < RSS_TARGET_GIB)
    if not args.json:
        print(f"console on loopback: {args.clients} clients x {seconds:.0f} s while a transfer job runs "
              f"({row['requests']} requests, {row['rps']} req/s)")
        print(f"  read endpoints p50 {row['p50_ms']} ms, p99 {row['p99_ms']} ms (target <= {P99_TARGET_MS})")
        print(f"  frame overlay (uncached) median {row['overlay_ms_median']} ms, max {row['overlay_ms_max']} ms "
              f"(target <= {OVERLAY_TARGET_MS})")
        print(f"  idle console (server + 3D view) RSS {row['idle_rss_gib']} GiB (target < {RSS_TARGET_GIB})")
    return row
