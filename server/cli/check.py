"""``hrt1 check DEMO``: validate a demo folder, listing every problem with its file."""
from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check", help="validate a demo folder (layout of DESIGN.md §4)",
                       description="Read every frame of a demo folder and list every problem, "
                                   "each with the file it is in. Exit 0 when the demo is valid.")
    p.add_argument("demo", help="demo folder (rgb/, depth/, pose/, cam_K.txt, meta.json)")
    p.add_argument("--json", action="store_true", help="print a JSON report")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pipeline.demo_store import open_demo, validate_demo

    problems = validate_demo(args.demo)
    report = {"demo": args.demo, "valid": not problems,
              "problems": [{"file": str(p.path), "problem": p.problem} for p in problems]}
    if not problems:
        demo = open_demo(args.demo, check="structure")
        report.update(frames=demo.num_frames, task=demo.meta.task, masks=demo.mask_objects(),
                      image_size=list(demo.image_size[::-1]))
    if args.json:
        print(json.dumps(report, indent=2))
    elif problems:
        for p in problems:
            print(f"{p.path}: {p.problem}")
        print(f"{len(problems)} problem(s) in {args.demo}")
    else:
        print(f"{args.demo}: valid demo, {report['frames']} frames "
              f"{report['image_size'][0]}x{report['image_size'][1]}, task {report['task']!r}, "
              f"masks: {', '.join(report['masks']) or 'none'}")
    return 0 if not problems else 1
