"""The ``hrt1`` command line.

Each verb lives in its own module of this package with two functions:
``register(subparsers)`` adds its parser, and the parser's ``func`` runs it. The list below is
the one explicit registry of verbs; a verb's heavy imports happen inside its ``run`` so that
``hrt1 --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from pipeline.errors import HRT1Error

# module name inside server.cli  ->  one line for the overview
VERBS: dict[str, str] = {
    "quickstart": "the main job on the embedded sample scene",
    "synth": "generate a synthetic demo + live scene with ground truth",
    "show": "write a contact sheet (PNG) of a demo's frames, depth and masks",
    "check": "validate a demo folder and print what is wrong",
    "import_bag": "import a ROS 1 / ROS 2 bag into a demo folder",
    "robot": "the project's Fetch robot model (URDF, FK)",
    "transfer": "hand -> Fetch gripper trajectory through UGCS (after understand)",
    "bench": "benchmarks (synth, ...) printing figures and JSON",
    "sim_robot": "run a simulated Fetch on the zenoh robot bridge",
    "plan": "plan a robot trajectory (refine, base, joints, TOPP-RA) for a reference",
    "align": "relative object pose demo -> live (features + depth + RANSAC + ICP), score, flag",
    "transfer_live": "the demo gripper trajectory moved to the live scene (REF.npz for 'hrt1 plan')",
    "serve": "run the operator console (web pages, REST API, 3D view)",
    "worker": "take console jobs over zenoh (a remote GPU box)",
    "demo": "the main job: sample scene + simulated robot + console, prints the URL",
    "understand": "object masks and per-frame 3D hands of a demo (video understanding)",
    "hands": "the hands of one image (MediaPipe or a HaMeR file), depth-aligned; --serve: a hands worker",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hrt1",
        description="One-shot human-to-robot trajectory transfer for the Fetch robot "
        "(a reimplementation of HRT1). Run 'hrt1 VERB --help' for each verb.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for module_name in VERBS:
        try:
            module = importlib.import_module(f"{__name__}.{module_name}")
        except ModuleNotFoundError as exc:  # a verb whose module is not written yet
            if exc.name == f"{__name__}.{module_name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except HRT1Error as exc:
        print(f"hrt1 {args.verb}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and friends
        sys.stderr.close()
        return 0
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
