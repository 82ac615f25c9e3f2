"""``hrt1 hands IMAGE [--depth D --K FILE] [--hamer NPZ] --json``: the hands of one frame.

Prints ``{"hands": [{"side", "score", "keypoints_2d" (21 x 2 px), "keypoints_3d" (21 x 3,
camera frame, metres, after depth alignment), "translation_before", "translation_after",
"aligned", "notes"}], "dropped": [...]}``, keypoints in MediaPipe / OpenPose order (wrist, thumb 1-4, index 5-8,
middle 9-12, ring 13-16, pinky 17-20). D is a uint16 millimetre depth PNG, FILE a 3x3 text
matrix. Without --K only 2D keypoints are given (keypoints_3d null); without --depth the 3D
placement is the estimator's own (not aligned). ``--hamer`` reads a HaMeR output file instead
of running the detector. A hand the depth sees nowhere along its ray (a detection on a
texture) is moved to ``dropped``, its last note saying why.

``hrt1 hands --serve [--listen tcp/0.0.0.0:7461]`` serves an estimator as a zenoh hands worker
(pipeline/hands/remote.py) until Ctrl-C, for ``hrt1 understand DEMO --hands remote --connect
tcp/THIS-HOST:7461`` elsewhere: MediaPipe by default, or ``--backend oracle --truth SCENE/truth``
(a synthetic scene's hand, for checks). Any other estimator (HaMeR on a GPU) is served the same
way from Python: ``HandsWorker(estimator, session)``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("hands", help="the hands of one image (MediaPipe or a HaMeR file), depth-aligned; --serve: a zenoh hands worker",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("image", type=Path, nargs="?", help="colour image (PNG / JPEG)")
    p.add_argument("--depth", type=Path, help="uint16 millimetre depth PNG, registered to the image")
    p.add_argument("--K", type=Path, help="3x3 intrinsics text file")
    p.add_argument("--hamer", type=Path, help="HaMeR output .npz for this image (instead of the detector)")
    p.add_argument("--no-tiles", action="store_true", help="MediaPipe on the whole image only (no tiled search)")
    p.add_argument("--json", action="store_true", help="print JSON (default: a short table)")
    p.add_argument("--serve", action="store_true", help="serve the estimator as a zenoh hands worker until Ctrl-C")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="--serve: zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:7461)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="--serve: also connect to this endpoint (a zenoh router; repeatable)")
    p.add_argument("--hands-prefix", default=None, help="--serve: key prefix (default hrt1/hands)")
    p.add_argument("--backend", choices=("mediapipe", "oracle"), default="mediapipe", help="--serve: the estimator")
    p.add_argument("--truth", type=Path, help="--serve --backend oracle: the synthetic scene's truth folder")
    p.set_defaults(func=run)


def serve(args) -> int:
    from pipeline.errors import InputError
    from pipeline.hands.remote import DEFAULT_ENDPOINT, DEFAULT_PREFIX, HandsWorker

    from ._worker_loop import serve_until_stopped

    if args.backend == "oracle":
        from pipeline.hands.oracle import OracleHands
        from pipeline.synth.truth import load_truth

        if args.truth is None:
            raise InputError("--backend oracle needs --truth SCENE/truth")
        estimator = OracleHands(load_truth(args.truth))
    else:
        from pipeline.hands.mediapipe_backend import MediaPipeHands

        estimator = MediaPipeHands()

    def make_worker(session):
        worker = HandsWorker(estimator, session, args.hands_prefix or DEFAULT_PREFIX, args.backend)
        return worker, worker.key

    return serve_until_stopped(make_worker, args.listen or [], args.connect or [], DEFAULT_ENDPOINT,
                               f"hrt1 hands: {args.backend} worker")


def run(args) -> int:
    if args.serve:
        return serve(args)
    if args.image is None:
        print("hrt1 hands: error: give IMAGE (or --serve)", file=sys.stderr)
        return 2
    import numpy as np

    from pipeline.demo_store import read_depth_mm, read_intrinsics, read_rgb
    from pipeline.errors import InputError
    from pipeline.hands.align import align_hand, rejected

    rgb = read_rgb(args.image)
    K = read_intrinsics(args.K) if args.K else None
    depth = None
    if args.depth:
        d = read_depth_mm(args.depth)
        if d.shape != rgb.shape[:2]:
            raise InputError(f"{args.depth}: depth {d.shape[::-1]} and image {rgb.shape[1::-1]} differ in size (W x H)")
        depth = d.astype(np.float32) * np.float32(1e-3)
    if args.hamer:
        from pipeline.hands.hamer import read_hamer

        if K is None:
            raise InputError("--hamer needs --K (the camera intrinsics place HaMeR's hand in the camera)")
        hands = read_hamer(args.hamer, K)
    else:
        import dataclasses

        from pipeline.hands.mediapipe_backend import MediaPipeConfig, MediaPipeHands

        cfg = MediaPipeConfig()
        if args.no_tiles:
            cfg = dataclasses.replace(cfg, tiled=False)
        hands = MediaPipeHands(cfg).estimate(rgb, K)
    out, dropped = [], []
    for h in hands:
        if K is not None and h.keypoints_3d is not None:
            h = align_hand(h, depth, K)
        (dropped if rejected(h) else out).append(h.to_json())  # the depth sees no hand there
    if args.json:
        print(json.dumps({"hands": out, "dropped": dropped}))
    else:
        if not out:
            print("no hand found")
        for h in dropped:
            print(f"dropped a {h['side'] or '?'} hand (score {h['score']:.2f}): {h['notes'][-1]}")
        for h in out:
            t = h["translation_after"]
            where = f" at {np.round(t, 3).tolist()} m" if t is not None else ""
            print(f"{h['side'] or '?':>5} hand, score {h['score']:.2f}{where}{' (depth-aligned)' if h['aligned'] else ''}")
            for n in h["notes"]:
                print(f"       {n}")
    return 0
