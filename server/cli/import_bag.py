"""``hrt1 import-bag BAG OUT --rgb TOPIC --depth TOPIC ...``: a ROS 1 / 2 bag into a demo."""

from __future__ import annotations

import argparse
import json
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "import-bag",
        help="import a ROS 1 / ROS 2 bag into a demo folder",
        description="Import colour + depth + intrinsics + T_bc (camera in base, from tf) "
        "from a ROS 1 .bag or a ROS 2 bag folder (sqlite3 or mcap) into a demo folder "
        "(DESIGN.md §4). Frames are the colour messages paired with the nearest depth "
        "message, where tf covers them, subsampled to --fps.",
    )
    p.add_argument("bag", help="ROS 1 .bag file or ROS 2 bag folder (or its .db3 / .mcap file)")
    p.add_argument("out", help="demo folder to write (must not exist unless --overwrite)")
    p.add_argument(
        "--rgb",
        required=True,
        metavar="TOPIC",
        help="colour topic: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or CompressedImage",
    )
    p.add_argument(
        "--depth",
        required=True,
        metavar="TOPIC",
        help="depth topic registered to the colour camera: Image 16UC1 / mono16 [mm] or 32FC1 [m], "
        "or CompressedImage (PNG, compressedDepth)",
    )
    p.add_argument(
        "--camera-info",
        metavar="TOPIC",
        default=None,
        help="sensor_msgs/CameraInfo topic for K (default: camera_info beside the colour topic)",
    )
    p.add_argument(
        "--K", metavar="fx,fy,cx,cy", default=None, help="intrinsics [px], instead of camera_info"
    )
    p.add_argument(
        "--base-frame",
        default="base_link",
        help="tf frame of the robot base (default: %(default)s)",
    )
    p.add_argument(
        "--camera-frame",
        default="head_camera_rgb_optical_frame",
        help="tf frame of the colour camera's optical frame (default: %(default)s)",
    )
    p.add_argument(
        "--tf-topic",
        action="append",
        default=None,
        metavar="TOPIC",
        help="tf topic(s) to read, repeatable; a name ending in tf_static is static "
        "(default: /tf and /tf_static)",
    )
    p.add_argument(
        "--fps", type=float, default=10.0, help="frame rate of the demo [Hz] (default: %(default)s)"
    )
    p.add_argument(
        "--start",
        type=float,
        default=0.0,
        metavar="S",
        help="skip the first S seconds after the first colour frame",
    )
    p.add_argument(
        "--duration", type=float, default=None, metavar="D", help="import D seconds from --start"
    )
    p.add_argument(
        "--max-frames", type=int, default=None, metavar="N", help="write at most N frames"
    )
    p.add_argument(
        "--sync-tolerance",
        type=float,
        default=None,
        metavar="S",
        help="max colour-depth stamp difference [s] (default: 1 / (2 fps))",
    )
    p.add_argument(
        "--tf-tolerance",
        type=float,
        default=0.02,
        metavar="S",
        help="how far a frame may lie outside the tf data [s] (default: %(default)s)",
    )
    p.add_argument(
        "--rgb-format",
        choices=("png", "jpg"),
        default="png",
        help="how colour frames are stored (default: %(default)s, lossless)",
    )
    p.add_argument("--task", default="", help="task name for meta.json")
    p.add_argument(
        "--manipulated", default=None, metavar="NAME", help="manipulated object prompt / name"
    )
    p.add_argument(
        "--secondary", default=None, metavar="NAME", help="secondary object prompt / name"
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace OUT (only once the new demo is complete)"
    )
    p.add_argument("--json", action="store_true", help="print the import report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pipeline.bag_import import DEFAULT_TF_TOPICS, BagImportConfig, import_bag, parse_K

    config = BagImportConfig(
        rgb_topic=args.rgb,
        depth_topic=args.depth,
        camera_info_topic=args.camera_info,
        K=parse_K(args.K) if args.K is not None else None,
        base_frame=args.base_frame,
        camera_frame=args.camera_frame,
        tf_topics=tuple(args.tf_topic) if args.tf_topic else DEFAULT_TF_TOPICS,
        fps=args.fps,
        start=args.start,
        duration=args.duration,
        max_frames=args.max_frames,
        sync_tolerance=args.sync_tolerance,
        tf_tolerance=args.tf_tolerance,
        rgb_format=args.rgb_format,
        task=args.task,
        manipulated=args.manipulated,
        secondary=args.secondary,
        overwrite=args.overwrite,
    )
    bar = None
    progress = None
    if not args.json and sys.stderr.isatty():
        from tqdm import tqdm

        def progress(done: int, total: int) -> None:
            nonlocal bar
            if bar is None:
                bar = tqdm(total=total, unit="frame", desc="import-bag", file=sys.stderr)
            bar.update(done - bar.n)

    try:
        report = import_bag(args.bag, args.out, config, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(report.summary())
    return 0
