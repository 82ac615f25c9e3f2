"""``hrt1 quickstart``: the main job on the embedded default sample.

Generates the sample synthetic scene once (``runs/quickstart``), validates its demo and live
folders and writes a contact sheet of frames with their ground truth.
"""
from __future__ import annotations

import argparse
from pathlib import Path

SAMPLE_TASK = "box_on_plate"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("quickstart", help="run the main job on the embedded sample scene",
                       description="Generate the sample synthetic scene (task box_on_plate, seed 0) "
                                   "if it is not there yet, validate it and write its contact sheet.")
    p.add_argument("--out", default="runs/quickstart", help="scene folder (default runs/quickstart)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", default=SAMPLE_TASK)
    p.add_argument("--regenerate", action="store_true", help="render the scene again")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from . import main as cli_main

    out = Path(args.out)
    if args.regenerate or not (out / "demo").is_dir():
        synth = ["synth", args.task, "--seed", str(args.seed), "--out", str(out)]
        rc = cli_main(synth + (["--overwrite"] if out.exists() else []))
        if rc:
            return rc
    for part in ("demo", "live"):
        rc = cli_main(["check", str(out / part)])
        if rc:
            return rc
    return cli_main(["show", str(out)])
