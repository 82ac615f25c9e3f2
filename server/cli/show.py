"""``hrt1 show PATH``: a contact sheet (PNG) of a demo, or of a synthetic scene with its truth."""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "show", help="write a contact sheet (PNG) of a demo's frames, depth and masks",
        description="Lay out evenly spaced frames of a demo as colour (with object masks and, for "
                    "synthetic scenes, the true hand keypoints and gripper axes) and colourised depth. "
                    "PATH is a demo folder or a folder written by 'hrt1 synth' (demo/, live/, truth/).")
    p.add_argument("path", help="demo folder or synthetic scene folder")
    p.add_argument("--frames", type=int, default=6, help="how many frames to show (default 6)")
    p.add_argument("--out", help="PNG to write (default: PATH/contact_sheet.png)")
    p.add_argument("--json", action="store_true", help="print {'sheet': path, ...} as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import cv2

    from pipeline.demo_store import open_demo, write_bytes_atomic
    from pipeline.errors import InputError

    from . import _scene_overlays

    if args.frames < 1:
        raise InputError("--frames must be at least 1")
    root = Path(args.path)
    scene = (root / "demo").is_dir()
    demo = open_demo(root / "demo" if scene else root)
    overlay = _scene_overlays.loader(root) if scene else None
    n = min(args.frames, demo.num_frames)
    picks = sorted({round(k * (demo.num_frames - 1) / max(n - 1, 1)) for k in range(n)})
    tiles = []
    for i in picks:
        colour, depth = _scene_overlays.frame_tiles(demo, i, overlay, "demo")
        tiles += [colour, depth]
    if scene and (root / "live").is_dir():
        live = open_demo(root / "live")
        colour, depth = _scene_overlays.frame_tiles(live, 0, None, "live")
        tiles += [colour, depth]
    from pipeline.viz import contact_sheet

    sheet = contact_sheet(tiles, columns=4)
    out = Path(args.out) if args.out else root / "contact_sheet.png"
    ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    write_bytes_atomic(out, buf.tobytes())
    info = {"sheet": str(out), "frames": picks, "demo": str(demo.root), "task": demo.meta.task}
    print(json.dumps(info) if args.json else f"wrote {out} ({len(picks)} frames of {demo.root})")
    return 0
