"""``hrt1 synth TASK --seed S --out DIR``: a synthetic demo + live scene with ground truth.

Writes ``DIR/demo`` (the human demonstration), ``DIR/live`` (objects and robot moved, a few
static frames) and ``DIR/truth`` (poses, hand keypoints, masks, ideal gripper trajectory, ΔT,
goal, scene description; format in ``pipeline/synth/generate.py``). ``--list`` lists the tasks.
"""
from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth", help="generate a synthetic demo + live scene with ground truth",
        description="Render a synthetic human demonstration (RGB-D from the Fetch head camera, with a "
                    "pinching hand), a live scene with the objects and robot moved, and the ground "
                    "truth. The same task and seed always give byte-identical files.")
    p.add_argument("task", nargs="?", help="task name (see --list)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", help="scene folder to write (demo/, live/, truth/)")
    p.add_argument("--frames", type=int, default=None,
                   help="demo frames (default 100: 10 s at 10 fps; at least 12)")
    p.add_argument("--live-frames", type=int, default=None, help="live frames (default 5)")
    p.add_argument("--overwrite", action="store_true", help="replace DIR if it exists")
    p.add_argument("--no-reach-check", action="store_true",
                   help="skip the IK check that the whole gripper trajectory is reachable")
    p.add_argument("--list", action="store_true", help="list the tasks and exit")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pipeline.errors import InputError
    from pipeline.synth import (
        DEFAULT_FRAMES,
        DEFAULT_LIVE_FRAMES,
        TASKS,
        SynthConfig,
        generate,
        get_task,
    )

    if args.list:
        rows = [spec.describe() for spec in TASKS.values()]
        if args.json:
            print(json.dumps({"tasks": rows}))
        else:
            for r in rows:
                objs = r["manipulated"] + (f" -> {r['secondary']}" if r["secondary"] else "")
                print(f"{r['name']:<16} {r['description']}  [{objs}; {r['grasp']} grasp]")
        return 0
    if not args.task:
        raise InputError("synth: give a TASK (see 'hrt1 synth --list')")
    get_task(args.task)  # names the bad task before anything else
    if not args.out:
        raise InputError("synth: --out DIR is required")
    config = SynthConfig(frames=DEFAULT_FRAMES if args.frames is None else args.frames,
                         live_frames=DEFAULT_LIVE_FRAMES if args.live_frames is None else args.live_frames,
                         check_reach=not args.no_reach_check)
    from tqdm import tqdm

    with tqdm(total=config.frames + config.live_frames, desc=f"synth {args.task}", unit="frame",
              file=sys.stderr, leave=False, disable=None) as bar:  # None: off when not a TTY
        result = generate(args.task, args.seed, args.out, config, overwrite=args.overwrite,
                          progress=bar.update)
    s = result.summary
    if args.json:
        print(json.dumps(s))
    else:
        print(f"wrote {s['out']}: {s['task']} seed {s['seed']}, {s['demo_frames']} demo + "
              f"{s['live_frames']} live frames in {s['total_s']:.1f} s "
              f"(grasp frame {s['grasp_frame']}, release frame {s['release_frame']}; "
              f"goal met at the end: {s['goal_demo_final']})")
    return 0
