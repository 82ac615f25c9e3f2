"""``hrt1 bench NAME``: benchmarks that print their figures and one JSON row.

Each benchmark is a sub-command registered in :data:`BENCHMARKS` (name -> (add_arguments, run)).
Add one (e.g. ``plan``) by writing its two functions and one entry in the table; ``run`` returns
the JSON row (a dict) and prints its human-readable figures unless ``--json`` is given.
"""
from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

Row = dict[str, Any]


# ----------------------------------------------------------------------------- synth

SYNTH_TARGET_S = 30.0  # a 100-frame 640x480 demo rendered and written in under 30 s


def _synth_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="box_on_plate", help="task to render (default box_on_plate)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=100, help="demo frames (default 100)")
    p.add_argument("--live-frames", type=int, default=5)
    p.add_argument("--keep", help="write the scene here instead of a temporary folder")


def _synth_run(args: argparse.Namespace) -> Row:
    import numpy as np

    from pipeline.synth import SynthConfig, generate

    config = SynthConfig(frames=args.frames, live_frames=args.live_frames)
    with tempfile.TemporaryDirectory(prefix="hrt1-bench-synth-") as tmp:
        out = Path(args.keep) if args.keep else Path(tmp) / "scene"
        t0 = time.perf_counter()
        result = generate(args.task, args.seed, out, config, overwrite=bool(args.keep))
        total = time.perf_counter() - t0
    ms = np.asarray(result.frame_ms)
    row = {
        "bench": "synth", "task": args.task, "seed": args.seed, "frames": args.frames,
        "live_frames": args.live_frames, "image": [640, 480],
        "frame_ms_median": round(float(np.median(ms)), 2),
        "frame_ms_p90": round(float(np.percentile(ms, 90)), 2),
        "frames_s": round(float(ms.sum()) / 1000.0, 3),
        "plan_s": result.summary["plan_s"],
        "total_s": round(total, 3),
        "target_s": SYNTH_TARGET_S * max(args.frames, 100) / 100,  # the 100-frame budget
        "machine": f"{platform.machine()} {_cpu_count()} cpu",
    }
    row["pass"] = bool(row["total_s"] < row["target_s"])
    if not args.json:
        print(f"synth {args.task} seed {args.seed}: {args.frames} demo frames + {args.live_frames} live, 640x480")
        print(f"  per demo frame (render + noise + encode + write): median {row['frame_ms_median']:.1f} ms, "
              f"p90 {row['frame_ms_p90']:.1f} ms")
        print(f"  planning (incl. IK reachability) {row['plan_s']:.2f} s; total {row['total_s']:.2f} s "
              f"(target < {row['target_s']:.0f} s: {'PASS' if row['pass'] else 'FAIL'})")
    return row


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


# ----------------------------------------------------------------------------- registry

# name -> (help, module in server.cli or "" for this one, add-arguments function, run function).
# The modules are imported only when their benchmark runs, so `hrt1 bench --help` stays fast.
BENCHMARKS: dict[str, tuple[str, str, str, str]] = {
    "align": ("relative object pose: features + depth + RANSAC + ICP on synthetic scenes, errors, flags, time",
              "bench_align", "add_arguments", "run_bench_align"),
    "synth": ("render and write a synthetic demo (target: 100 frames in < 30 s)", "", "_synth_args", "_synth_run"),
    "plan": ("trajectory planning: hrt1 vs ik vs paper, side by side", "bench_plan", "bench_args", "bench_run"),
    "transfer": ("hand-to-gripper transfer: ugcs vs baseline vs the paper's setting", "bench_transfer",
                 "add_arguments", "run_bench_transfer"),
    "bridge": ("robot bridge on loopback: camera fps, command latency, tracking, heartbeat stop",
               "bench_bridge", "add_arguments", "run_bench_bridge"),
    "console": ("operator console: read p99 under 20 clients during a job, overlay time, idle RSS",
                "bench_console", "add_arguments", "run_bench_console"),
    "understand": ("video understanding: masks and hands on a synthetic demo", "bench_understand",
                   "add_arguments", "run_bench_understand"),
    "e2e": ("the paper's task table end to end on the simulated Fetch: ours (closed / open loop) vs DITTO-style",
            "bench_e2e", "add_arguments", "run_bench_e2e"),
}


def _function(module: str, name: str) -> Callable:
    import importlib
    import sys

    mod = importlib.import_module(f"{__package__}.{module}") if module else sys.modules[__name__]
    return getattr(mod, name)


def _available(module: str) -> bool:
    import importlib.util

    return not module or importlib.util.find_spec(f"{__package__}.{module}") is not None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (synth, plan, transfer, bridge, ...) printing figures and JSON",
                       description="Run a benchmark; prints its figures and JSON rows (only the rows with --json). "
                                   "Exit status 1 when a benchmark reports a missed target.")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    for name, (help_text, module, add_args, _run) in BENCHMARKS.items():
        if not _available(module):
            continue
        bp = bsub.add_parser(name, help=help_text, description=help_text)
        _function(module, add_args)(bp)
        if not any("--json" in a.option_strings for a in bp._actions):
            bp.add_argument("--json", action="store_true", help="print only the JSON rows")
    p.set_defaults(func=run, _bench_parser=p)


def run(args: argparse.Namespace) -> int:
    if not getattr(args, "bench", None):
        args._bench_parser.print_help()
        return 2
    _help, module, _add, run_name = BENCHMARKS[args.bench]
    result = _function(module, run_name)(args)
    rows = result if isinstance(result, list) else [result]
    for row in rows:
        print(json.dumps(row))
    return 0 if all(r.get("pass", True) for r in rows) else 1
