"""``hrt1 transfer DEMO``: the demonstrator's hand -> Fetch gripper trajectory (UGCS).

Reads ``DEMO/out/hands.npz`` (written by ``hrt1 understand``), or a synthetic scene's true hand
with ``--hands-from-truth SCENE/truth``, and writes ``DEMO/out/transfer/<params key>/``
``transfer.npz`` (T_ce (F, 4, 4) camera frame, width, residual, ok, status, reason, aperture,
grasp_frame, release_frame) + ``transfer.json`` (summary), and ``out/transfer/latest.json``.
Frames without a hand, with a hand too open to grasp, or with a poor fit are marked (status,
reason) and hold NaN poses. ``--plot-maps OUT.png`` draws the UGCS maps of one frame.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("transfer", help="hand -> Fetch gripper trajectory through UGCS (after 'hrt1 understand')",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("demo", type=Path, help="demo folder")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--hands", type=Path, help="hands file (default DEMO/out/hands.npz)")
    src.add_argument("--hands-from-truth", type=Path, metavar="TRUTH",
                     help="use a synthetic scene's true hand (SCENE/truth or SCENE)")
    p.add_argument("--method", choices=("ugcs", "baseline"), default="ugcs")
    p.add_argument("--paper", action="store_true", help="the paper's optimiser setting: 32 starts x 300 Adam steps")
    p.add_argument("--particles", type=int, help="starts per frame (default 4)")
    p.add_argument("--steps", type=int, help="Adam steps (default 40)")
    p.add_argument("--smooth", type=float, help="temporal smoothness weight λ_s [1/m] (default 30; 0 = off)")
    p.add_argument("--no-mesh", action="store_true", help="ignore hand mesh vertices, use the keypoint surface")
    p.add_argument("--plot-maps", type=Path, metavar="OUT.png", help="write a PNG of the UGCS maps of one frame")
    p.add_argument("--plot-frame", type=int, help="frame for --plot-maps (default: grasp frame)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def build_config(args):
    from pipeline.grasp import PAPER_OPTIMIZE, OptimizeConfig, TransferConfig

    opt = PAPER_OPTIMIZE if args.paper else OptimizeConfig()
    changes = {k: v for k, v in (("particles", args.particles), ("steps", args.steps),
                                 ("smooth_weight", args.smooth)) if v is not None}
    return TransferConfig(optimize=dataclasses.replace(opt, **changes), use_mesh=not args.no_mesh)


def run(args) -> int:
    import cv2
    import numpy as np

    from pipeline.demo_store import open_demo, write_bytes_atomic
    from pipeline.errors import InputError
    from pipeline.grasp import (
        hands_from_truth,
        load_hands_npz,
        transfer,
        transfer_baseline,
        write_transfer,
    )
    from pipeline.grasp.io import HANDS_FILE, transfer_params
    from pipeline.grasp.plot import plot_frame_maps

    demo = open_demo(args.demo, check="structure")
    if args.hands_from_truth is not None:
        hands = hands_from_truth(args.hands_from_truth)
    else:
        hands = load_hands_npz(args.hands or demo.out_dir / HANDS_FILE)
    if hands.num_frames != demo.num_frames:
        raise InputError(f"{hands.source}: {hands.num_frames} hand frames but the demo {demo.root} has "
                         f"{demo.num_frames} frames")
    config = build_config(args)
    mg, mr = demo.meta.grasp_frame, demo.meta.release_frame
    fn = transfer if args.method == "ugcs" else transfer_baseline
    result = fn(hands, config, mg, mr)
    params = transfer_params(config, str(Path(hands.source).resolve()) if hands.source else "", args.method)
    out = write_transfer(demo, result, params)
    summary = result.summary()
    summary["out"] = str(out)
    if args.plot_maps is not None:
        frame = args.plot_frame
        if frame is None:
            ok = np.flatnonzero(result.ok)
            g = result.events.grasp_frame
            frame = g if g is not None and result.ok[g] else (int(ok[0]) if ok.size else 0)
        if not 0 <= frame < hands.num_frames:
            raise InputError(f"--plot-frame {frame}: the demo has {hands.num_frames} frames")
        img = plot_frame_maps(hands, frame, config)
        _, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        write_bytes_atomic(args.plot_maps, buf.tobytes())
        summary["plot"] = str(args.plot_maps)
    if args.json:
        print(json.dumps(summary))
    else:
        st = ", ".join(f"{k} {v}" for k, v in summary["status_counts"].items() if v)
        ev = summary["events"]
        r = summary["residual_m_median"]
        print(f"transfer ({args.method}): {summary['ok_frames']}/{summary['frames']} frames ok ({st}); "
              f"median residual {r * 1000:.1f} mm" if r is not None else "no frame ok")
        print(f"  grasp frame {ev['grasp_frame']} ({ev['grasp_source']}), release frame {ev['release_frame']} "
              f"({ev['release_source']}); {summary['seconds']['total']:.2f} s -> {out}")
        if "plot" in summary:
            print(f"  maps -> {summary['plot']}")
    return 0
