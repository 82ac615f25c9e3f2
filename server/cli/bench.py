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

BENCHMARKS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], Row]]] = {
    "synth": ("render and write a synthetic demo (target: 100 frames in < 30 s)", _synth_args, _synth_run),
}
from .bench_plan import bench_args as _plan_args, bench_run as _plan_run  # noqa: E402

BENCHMARKS["plan"] = ("trajectory planning: hrt1 vs ik vs paper, side by side", _plan_args, _plan_run)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (synth, ...) printing figures and JSON",
                       description="Run a benchmark; prints its figures and a JSON row (only the row with --json).")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    for name, (help_text, add_args, _run) in BENCHMARKS.items():
        bp = bsub.add_parser(name, help=help_text, description=help_text)
        add_args(bp)
        bp.add_argument("--json", action="store_true", help="print only the JSON row")
    p.set_defaults(func=run, _bench_parser=p)


def run(args: argparse.Namespace) -> int:
    if not getattr(args, "bench", None):
        args._bench_parser.print_help()
        return 2
    row = BENCHMARKS[args.bench][2](args)
    print(json.dumps(row))
    return 0 if row.get("pass", True) else 1
