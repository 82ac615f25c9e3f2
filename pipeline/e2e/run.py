"""The whole benchmark: every task's demo once, every placement, every method; then the summary.

A task whose demo cannot be processed gives one failed row per (placement, method) with the stage
``demo`` and the reason, and the run goes on; so does a trial that fails (:mod:`.trial`).
"""
from __future__ import annotations

import dataclasses
import statistics
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from .config import E2EConfig

TARGETS = {"task_completion": 0.92, "grasp_success": 0.98, "e_rot": 0.05, "e_trans": 0.003, "live_side_s": 3.0,
           "total_s": 1200.0, "quick_total_s": 180.0}
PAPER = {"hrt1": {"grasp": "47/48", "task": "44/48", "e_rot": 0.119, "e_trans": 0.0038,
                  "live_side_s": "~9.6 s per object + 2.2 s + 2.8 s"},
         "ditto": {"grasp": "28/48", "task": "10/48"}}


def run_benchmark(cfg: E2EConfig, workdir: Path, progress: Callable[[dict], None] | None = None,
                  seeds: list[int] | None = None) -> dict:
    """Rows (one per trial), demos (per task) and the summary. ``seeds``: the placement seeds
    (default ``placement_seed0`` + 0 .. ``placements`` - 1). Only the first executed trial keeps
    its log (``_log``: for the report's trajectory plot)."""
    from .perception import DemoFrames
    from .prepare import prepare_demo
    from .trial import run_trial
    from .world import sample_placement

    t_start = time.perf_counter()
    workdir = Path(workdir)
    rows: list[dict] = []
    demos: dict[str, dict] = {}
    seeds = list(seeds) if seeds is not None else [cfg.placement_seed0 + k for k in range(cfg.placements)]
    cfg = dataclasses.replace(cfg, placements=len(seeds))
    kept_log = False
    for task in cfg.tasks:
        t0 = time.perf_counter()
        try:
            prep = prepare_demo(task, workdir / task / "scene", cfg)
            demo = DemoFrames(prep.demo_root, prep.names, cfg.align_demo_frames)
        except Exception as exc:  # noqa: BLE001 - reported per trial, the run goes on
            reason = f"{type(exc).__name__}: {exc}"
            demos[task] = {"ok": False, "reason": reason, "traceback": traceback.format_exc(limit=6)}
            for seed in seeds:
                for m in cfg.methods:
                    row = {"task": task, "placement": seed, "method": m, "status": "failed",
                           "stage": "demo", "reason": reason, "grasp_success": False, "task_completion": False,
                           "seconds": {}}
                    rows.append(row)
                    if progress:
                        progress(row)
            continue
        demos[task] = {"ok": True, "seconds": prep.seconds, "hands_valid": prep.hands_valid,
                       "transfer_ok": int(prep.ok.sum()), "frames": len(prep.ok),
                       "wall_s": time.perf_counter() - t0}
        for seed in seeds:
            pl = sample_placement(prep.plan, seed, cfg.start_back, cfg.start_turn)
            for m in cfg.methods:
                t1 = time.perf_counter()
                row = run_trial(prep, demo, pl, m, cfg, workdir / task / f"placement{seed}" / m)
                row["wall_s"] = time.perf_counter() - t1
                if "_log" in row and (kept_log or m != "hrt1"):
                    for k in ("_log", "_reference_w", "_waypoint_times"):
                        row.pop(k, None)
                elif "_log" in row:
                    kept_log = True
                rows.append(row)
                if progress:
                    progress(row)
    total = time.perf_counter() - t_start
    return {"rows": rows, "demos": demos, "summary": summarize(rows, cfg, total)}


def _median(xs):
    xs = [x for x in xs if x is not None]
    return float(statistics.median(xs)) if xs else None


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(sum(xs) / len(xs)) if xs else None


def method_summary(rows: list[dict]) -> dict:
    n = len(rows)
    executed = [r for r in rows if r.get("tracking")]
    stages: dict[str, int] = {}
    for r in rows:
        if r["status"] != "ok":
            key = f"{r['status']}:{r['stage']}"
            stages[key] = stages.get(key, 0) + 1
    return {"trials": n, "grasp_success": sum(bool(r["grasp_success"]) for r in rows),
            "task_completion": sum(bool(r["task_completion"]) for r in rows),
            "stopped": sum(r["status"] == "stopped" for r in rows),
            "failed": sum(r["status"] == "failed" for r in rows), "by_stage": stages,
            "e_rot_mean": _mean([r["tracking"]["e_rot"] for r in executed]),
            "e_trans_mean": _mean([r["tracking"]["e_trans"] for r in executed]),
            "live_side_s_median": _median([r["seconds"].get("live_side") for r in rows if r["seconds"].get("stage2")]),
            # over the trials that got as far as a Stage II plan (a stop at the look has no plan times)
            "seconds_median": {k: _median([r["seconds"].get(k) for r in rows if r["seconds"].get("stage2")])
                               for k in ("segment", "align", "stage1", "align2", "stage2", "toppra", "live_side")}}


def summarize(rows: list[dict], cfg: E2EConfig, total_s: float) -> dict:
    methods = {m: method_summary([r for r in rows if r["method"] == m]) for m in cfg.methods}
    per_task = {}
    for t in cfg.tasks:
        per_task[t] = {m: method_summary([r for r in rows if r["method"] == m and r["task"] == t])
                       for m in cfg.methods}
    ours = methods.get("hrt1")
    checks = {}
    if ours and ours["trials"]:
        n = ours["trials"]
        checks = {
            "task_completion": {"value": ours["task_completion"] / n, "target": TARGETS["task_completion"]},
            "grasp_success": {"value": ours["grasp_success"] / n, "target": TARGETS["grasp_success"]},
            "e_rot": {"value": ours["e_rot_mean"], "target": TARGETS["e_rot"], "below": True},
            "e_trans": {"value": ours["e_trans_mean"], "target": TARGETS["e_trans"], "below": True},
            "live_side_s": {"value": ours["live_side_s_median"], "target": TARGETS["live_side_s"], "below": True},
            "total_s": {"value": total_s, "target": TARGETS["total_s"], "below": True},
        }
        for c in checks.values():
            v = c["value"]
            c["ok"] = v is not None and (v <= c["target"] if c.get("below") else v >= c["target"])
    return {"methods": methods, "per_task": per_task, "checks": checks, "total_s": total_s,
            "pass": bool(checks) and all(c["ok"] for c in checks.values()), "paper": PAPER,
            "config": {"tasks": list(cfg.tasks), "placements": cfg.placements, "methods": list(cfg.methods),
                       "demo_frames": cfg.demo_frames, "odom_noise": cfg.odom_noise,
                       "odom_bias_std": list(cfg.odom_bias_std), "hand_noise_px": cfg.hand_noise_px,
                       "hand_depth_bias": list(cfg.hand_depth_bias)}}
