"""``hrt1 understand DEMO``: object masks and per-frame 3D hands of a demo (the video stage).

Writes ``DEMO/out/hands.npz`` (keypoints_3d (F, 21, 3) camera frame [m] with NaN rows where no
hand, keypoints_2d, side, confidence, valid, aligned, translation_before / translation_after),
``DEMO/out/masks/<object>/NNNNNN.png`` (255 = object) and ``DEMO/out/understand.json`` (timings
and every per-frame message). Object prompts come from ``--prompt NAME=x0,y0,x1,y1`` (or
``NAME=u,v`` for a click; repeat per object, the one that ends on top first) or from meta.json's
``"prompts"``; ``--prompts-from-truth`` takes boxes from a synthetic scene's first-frame masks.
An object whose ``out/masks/<object>/`` already holds masks (ground truth, a user's masks, an
earlier run's) is not segmented: those masks are used, and never overwritten; ``--resegment``
segments it anew and moves the old masks, whole, to ``out/masks.prev/<object>/<timestamp>/``.
Problems of single frames (no hand, missing depth, no object at the prompt) are reported per
frame and never stop the run.

``--hands remote --connect tcp/GPU:7461``: a hands worker on another machine (``hrt1 hands
--serve`` there) estimates the hands; ``--hands-prefix`` is its key prefix, ``--hands-timeout``
the seconds one frame may take. A frame it does not answer is that frame's message; if no worker
answers the first frame within the timeout, or 3 frames in a row go unanswered, the hands stop
there (the objects still run and are written) and the command exits 1 naming the key and endpoint.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("understand", help="object masks and per-frame 3D hands of a demo",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("demo", type=Path, help="demo folder")
    p.add_argument("--hands", choices=("mediapipe", "hamer", "oracle", "remote", "none"), default="mediapipe",
                   help="hand backend (default mediapipe)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="--hands remote: zenoh endpoint of the hands worker (repeatable; default "
                        "$HRT1_ZENOH_CONNECT, else tcp/127.0.0.1:7461)")
    p.add_argument("--hands-prefix", default=None, help="--hands remote: the worker's key prefix (default hrt1/hands)")
    p.add_argument("--hands-timeout", type=float, default=None, metavar="S",
                   help="--hands remote: seconds one frame may take (default 10)")
    p.add_argument("--objects", choices=("classical", "hf", "oracle", "none"), default="classical",
                   help="object backend (default classical)")
    p.add_argument("--prompt", action="append", default=[], metavar="NAME=BOX",
                   help="object prompt: NAME=x0,y0,x1,y1 (box) or NAME=u,v (click); repeatable")
    p.add_argument("--prompts-from-truth", action="store_true",
                   help="synthetic scene: boxes from the true first-frame masks (SCENE/truth)")
    p.add_argument("--hamer-dir", type=Path, help="HaMeR results folder (NNNNNN.npz per frame)")
    p.add_argument("--search-every", type=int, default=4,
                   help="while no hand is followed, run the tiled hand search every N frames (default 4)")
    p.add_argument("--hand-occluders", action="store_true", help="cut the hands' pixels out of object masks")
    p.add_argument("--dino", help="--objects hf: GroundingDINO folder or cached model id")
    p.add_argument("--sam2", help="--objects hf: SAM2 folder or cached model id")
    p.add_argument("--resegment", action="store_true",
                   help="segment objects that already have masks in out/masks/ (default: use those); "
                        "the old masks are moved to out/masks.prev/<object>/<timestamp>/")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def parse_prompts(values: list[str]) -> dict:
    from pipeline.errors import InputError
    from pipeline.objects.types import Prompt

    out = {}
    for v in values:
        if "=" not in v:
            raise InputError(f"--prompt: expected NAME=x0,y0,x1,y1 or NAME=u,v, got {v!r}")
        name, val = v.split("=", 1)
        out[name.strip()] = Prompt.parse(val)
    return out


def truth_prompts(demo) -> dict:
    from pipeline.errors import InputError
    from pipeline.objects.types import Prompt, mask_box
    from pipeline.understand import find_truth

    truth = find_truth(demo)
    if truth is None:
        raise InputError(f"--prompts-from-truth: no synthetic truth next to {demo.root}")
    out = {}
    for name in truth.object_names:  # manipulated first: it ends on top
        b = mask_box(truth.mask("demo", 0, name))
        if b is not None:
            out[name] = Prompt(box=b)
    return out


def run(args) -> int:
    from tqdm import tqdm

    from pipeline.demo_store import open_demo
    from pipeline.understand import UnderstandConfig, understand

    demo = open_demo(args.demo, check="structure")
    remote = {"hands_connect": tuple(args.connect)}
    if args.hands_prefix:
        remote["hands_prefix"] = args.hands_prefix
    if args.hands_timeout is not None:
        remote["hands_timeout_s"] = args.hands_timeout
    config = UnderstandConfig(hands=args.hands, objects=args.objects, search_every=args.search_every,
                              hamer_dir=str(args.hamer_dir) if args.hamer_dir else None,
                              hand_occluders=args.hand_occluders, resegment=args.resegment,
                              hf_dino=args.dino, hf_sam2=args.sam2, **remote)
    prompts = parse_prompts(args.prompt) if args.prompt else (truth_prompts(demo) if args.prompts_from_truth else None)
    bars: dict[str, tqdm] = {}

    def progress(stage, i, n):
        if stage not in bars:
            bars[stage] = tqdm(total=n, desc=f"understand {stage}", unit="frame", file=sys.stderr, leave=False)
        bars[stage].update(1)

    try:
        result = understand(demo, config, prompts, progress=progress)
    finally:
        for b in bars.values():
            b.close()
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        h = summary["hands"]
        if h is not None:
            print(f"hands: {h['valid_frames']}/{result.frames} frames, {h['aligned_frames']} depth-aligned "
                  f"-> {result.written.get('hands')}")
        for name, o in summary["objects"].items():
            how = " (given masks, not segmented)" if o["backend"] == "given" else ""
            print(f"{name}: masks on {o['frames_with_mask']}/{result.frames} frames{how} -> "
                  f"{result.written.get('masks:' + name)}")
            if result.written.get("masks_prev:" + name):
                print(f"  the earlier masks of {name} were moved to {result.written['masks_prev:' + name]}")
        print("seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in summary["seconds"].items()))
        shown = [m for m in result.messages if m["message"] != "no hand found"]
        nohand = sum(m["message"] == "no hand found" for m in result.messages)
        if nohand:
            print(f"no hand found on {nohand} frames")
        for m in shown[:20]:
            print(f"  frame {m['frame_id']}: {m['stage']}: {m['message']}")
        if len(shown) > 20:
            print(f"  ... {len(shown) - 20} more messages in {demo.out_dir / 'understand.json'}")
    for stage, why in result.errors.items():  # the other stages' results above are written
        print(f"hrt1 understand: error: {stage}: {why}", file=sys.stderr)
    return 1 if result.errors else 0
