"""``hrt1 bench e2e [--json] [--tasks ...] [--seeds ...] [--quick]``: the paper's task table, in simulation.

For each task: one synthetic demo processed once by the full pipeline with the embedded defaults
(classical masks from a box prompt, oracle hands with HaMeR-like noise + the depth alignment of
Eq. 1, UGCS grasp transfer); then for each placement (a new pose of every object and of the
robot, further back so that the base must drive) and each method (``hrt1``: ours with the second
look after the base move; ``hrt1_open``: the same, open loop as the paper; ``ditto``: the
DITTO-style baseline) one trial on the simulated Fetch (pipeline.e2e.trial), scored on the
simulator's truth (pipeline.e2e.score). See pipeline/e2e/ for every definition.

Prints the table (grasp success / task completion per task and method, totals), the tracking
error per task, the time per stage and the targets; writes ``OUT/report.md`` (with ``bars.png``
and ``trajectory.png``) and ``OUT/results.json``; prints one JSON row per trial and a summary row
``{"bench": "e2e", ..., "pass"}`` (exit status 1 when a target is missed).
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path


def add_arguments(p) -> None:
    from pipeline.e2e.config import METHODS, PAPER_TASKS, QUICK_TASKS

    p.add_argument("--tasks", default=None, help=f"comma-separated tasks (default: {','.join(PAPER_TASKS)})")
    p.add_argument("--seeds", default=None, help="comma-separated placement seeds (default 100,101,102)")
    p.add_argument("--placements", type=int, default=None, help="placements per task (seeds 100, 101, ...)")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, of {', '.join(METHODS)}")
    p.add_argument("--demo-seed", type=int, default=0, help="synthetic scene seed of each task's demo")
    p.add_argument("--quick", action="store_true",
                   help=f"the subset the tests run: {','.join(QUICK_TASKS)}, one placement each (<= 3 min)")
    p.add_argument("--out", type=Path, default=Path("runs/e2e"), help="report folder (default runs/e2e)")
    p.add_argument("--work", type=Path, default=None, help="keep the scenes and live frames here (default: temporary)")


def config_from_args(args):
    import dataclasses

    from pipeline.e2e.config import QUICK_TASKS, E2EConfig

    cfg = E2EConfig()
    changes = {"methods": tuple(m for m in args.methods.split(",") if m), "demo_seed": args.demo_seed}
    if args.quick:
        changes.update(tasks=QUICK_TASKS, placements=1)
    if args.tasks:
        changes["tasks"] = tuple(t for t in args.tasks.split(",") if t)
    if args.placements:
        changes["placements"] = args.placements
    cfg = dataclasses.replace(cfg, **changes)
    seeds = [int(s) for s in args.seeds.split(",") if s] if args.seeds else None
    return cfg, seeds


def run_bench_e2e(args) -> list[dict]:
    import logging

    from pipeline.e2e import report
    from pipeline.e2e.run import run_benchmark
    from pipeline.synth import get_task

    for name in ("toppra", "robot_bridge.sim", "pipeline.planning"):  # per-piece chatter of 100s of trials
        logging.getLogger(name).setLevel(logging.WARNING)
    cfg, seeds = config_from_args(args)
    for t in cfg.tasks:
        get_task(t)  # an unknown task is an error before any work
    say = (lambda *a: None) if args.json else (lambda *a: print(*a, flush=True))

    def progress(row):
        t = row.get("tracking") or {}
        et = "" if not t.get("e_trans") else f" E_trans {t['e_trans'] * 1000:.1f} mm E_rot {t['e_rot']:.3f} rad"
        print(f"e2e {row['task']} p{row['placement']} {row['method']}: {row['status']}"
              f"{' (' + row['stage'] + ': ' + row['reason'] + ')' if row['status'] != 'ok' else ''}; grasp "
              f"{'yes' if row['grasp_success'] else 'no'}, task {'yes' if row['task_completion'] else 'no'}{et}",
              file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory(prefix="hrt1-e2e-") as tmp:
        work = args.work or Path(tmp)
        result = run_benchmark(cfg, work, progress, seeds)
    out = Path(args.out)
    plots = {"Task completion per task": str(report.bars_png(result["summary"], out / "bars.png"))}
    shown = next((r for r in result["rows"] if r.get("_log") is not None and r["method"] == "hrt1"), None) \
        or next((r for r in result["rows"] if r.get("_log") is not None), None)
    if shown is not None:
        plots["Executed vs reference gripper path"] = str(report.trajectory_png(shown, out / "trajectory.png"))
    rows = report.public_rows(result["rows"])
    md = report.write_markdown({**result, "rows": rows}, out / "report.md", plots)
    import json

    (out / "results.json").write_text(json.dumps({"rows": rows, "summary": result["summary"],
                                                  "demos": result["demos"]}, indent=1, default=str))
    s = result["summary"]
    for line in report.table_lines(s) + [""] + report.tracking_lines(s) + [""] + report.timing_lines(s) + [""] \
            + report.checks_lines(s) + [f"report: {md}"]:
        say(line)
    summary_row = {"bench": "e2e", "tasks": list(cfg.tasks), "placements": s["config"]["placements"],
                   "methods": {m: {k: v for k, v in ms.items() if k != "seconds_median"} for m, ms in s["methods"].items()},
                   "checks": s["checks"], "total_s": round(s["total_s"], 1), "report": str(md), "pass": s["pass"]}
    return rows + [summary_row]
