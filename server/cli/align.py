"""``hrt1 align DEMO LIVE --object NAME [--json]``: the object's pose change ΔT from demo to live.

Prints ``{"object", "T_delta" (4x4, camera frame, the paper's ΔT: T_co^live = ΔT · T_co^demo),
"score" (calibrated probability of being within 5° / 2 cm), "flagged" (operator must check),
"time_s"}`` (+ "symmetric": the object is rotationally symmetric, so its spin about the axis
is not counted as an error, the frames used and the estimator). Masks come from ``out/masks/NAME/`` of each
folder; NAME may also be a role of the demo's meta.json (``manipulated`` / ``secondary``).

Frames: ``--demo-frames`` / ``--live-frames`` ("0,3,5", "0-9", "0-40:4"); by default M = 10
demo frames spread over those before the grasp frame of the demo's meta.json (its first M
frames when it has none) and the first N = 5 live frames.

Remote estimator: ``hrt1 align --serve [--listen tcp/0.0.0.0:7460]`` runs the default
estimator as a zenoh worker; ``hrt1 align DEMO LIVE --object NAME --estimator remote
--connect tcp/HOST:7460`` sends the frames there (a BundleSDF / FoundationPose worker speaks
the same protocol: pipeline/align/worker.py).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

DEFAULT_WORKER_ENDPOINT = "tcp/127.0.0.1:7460"


def register(subparsers) -> None:
    p = subparsers.add_parser("align", help="relative object pose demo -> live (features + depth + RANSAC + ICP)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("demo", type=Path, nargs="?", help="demo folder")
    p.add_argument("live", type=Path, nargs="?", help="live folder (the same layout)")
    p.add_argument("--object", help="object name (or role: manipulated / secondary)")
    add_alignment_arguments(p)
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--serve", action="store_true", help="run the default estimator as a zenoh worker")
    p.add_argument("--listen", default=None, help=f"--serve: zenoh endpoint to listen on (default {DEFAULT_WORKER_ENDPOINT})")
    p.set_defaults(func=run)


def add_alignment_arguments(p) -> None:
    """Options shared with ``hrt1 transfer-live``."""
    p.add_argument("--demo-frames", help="demo frames, e.g. '0-9' or '0,5,10' (default: M before the grasp)")
    p.add_argument("--live-frames", help="live frames (default: the first N)")
    p.add_argument("-M", type=int, default=10, help="demo frames to pick by default (paper: 10)")
    p.add_argument("-N", type=int, default=5, help="live frames to pick by default (paper: 5)")
    p.add_argument("--no-icp", action="store_true", help="feature pose only (no ICP refinement)")
    p.add_argument("--estimator", choices=("features", "remote"), default="features")
    p.add_argument("--connect", default=None,
                   help=f"--estimator remote: zenoh endpoint of the worker (default {DEFAULT_WORKER_ENDPOINT})")
    p.add_argument("--key", default=None, help="zenoh key of the worker (default hrt1/align/estimate)")
    p.add_argument("--timeout", type=float, default=60.0, help="--estimator remote: seconds to wait for the answer")


class Aligner:
    """Opens the folders and the estimator once; aligns objects one by one."""

    def __init__(self, args):
        import dataclasses

        from pipeline.align import AlignConfig, FeatureEstimator
        from pipeline.align.io import open_folder, parse_frames

        self.args = args
        self.demo = open_folder(args.demo, "demo")
        self.live = open_folder(args.live, "live")
        self.config = AlignConfig(demo_frames=args.M, live_frames=args.N)
        if args.no_icp:
            self.config = dataclasses.replace(self.config, icp=dataclasses.replace(self.config.icp, enabled=False))
        self.demo_idx = parse_frames(args.demo_frames)
        self.live_idx = parse_frames(args.live_frames)
        self._session = None
        if args.estimator == "remote":
            from pipeline.align.worker import DEFAULT_KEY, RemoteEstimator
            from robot_bridge.session import ZenohConfig, open_session

            cfg = ZenohConfig.from_env(connect=[args.connect] if args.connect else [],
                                       default_connect=(DEFAULT_WORKER_ENDPOINT,))
            self._session = open_session(cfg)
            self.estimator = RemoteEstimator(self._session, args.key or DEFAULT_KEY, args.timeout)
        else:
            self.estimator = FeatureEstimator(self.config)

    def align(self, name: str) -> dict:
        """The CLI's result dict for one object; AlignmentError (naming it) when it fails."""
        import numpy as np

        from pipeline.align import AlignmentError
        from pipeline.align.io import (
            load_object_frames,
            resolve_object,
            select_demo_frames,
            select_live_frames,
        )

        obj = resolve_object(self.demo, name)
        t0 = time.perf_counter()
        try:
            d = load_object_frames(self.demo, obj, select_demo_frames(self.demo, self.config.demo_frames,
                                                                      self.demo_idx), "demo")
            lv = load_object_frames(self.live, obj, select_live_frames(self.live, self.config.live_frames,
                                                                       self.live_idx), "live")
            load_s = time.perf_counter() - t0
            K_live = None if np.allclose(d.K, lv.K) else lv.K
            res = self.estimator.estimate(d.frames, d.masks, lv.frames, lv.masks, d.K,
                                          **({"K_live": K_live} if K_live is not None else {}))
        except AlignmentError as exc:
            raise exc if exc.obj else exc.for_object(obj) from None
        return {"object": obj, "T_delta": np.asarray(res.T_delta).tolist(), "score": round(float(res.score), 4),
                "flagged": bool(res.flagged), "symmetric": bool(res.stats.get("symmetric", False)),
                "time_s": round(float(res.time_s), 4),
                "load_s": round(load_s, 4), "estimator": res.estimator,
                "demo_frames": list(d.indices), "live_frames": list(lv.indices),
                "T_bc_live": lv.T_bc_ref.tolist(), "_result": res}

    def close(self) -> None:
        if self._session is not None:
            self._session.close()


def run(args) -> int:
    if args.serve:
        return serve(args)
    if args.demo is None or args.live is None or not args.object:
        print("hrt1 align: error: give DEMO LIVE --object NAME (or --serve)", file=sys.stderr)
        return 2
    from pipeline.align import AlignmentError

    aligner = Aligner(args)
    try:
        row = aligner.align(args.object)
    except AlignmentError as exc:
        if args.json:
            print(json.dumps({"object": exc.obj, "error": exc.message, "reason": exc.reason.value}))
        print(f"hrt1 align: error: {exc}", file=sys.stderr)
        return 1
    finally:
        aligner.close()
    row.pop("_result")
    row.pop("T_bc_live")
    if args.json:
        print(json.dumps(row))
        return 0
    import numpy as np

    T = np.asarray(row["T_delta"])
    from pipeline.geometry import rotation_angle

    print(f"{row['object']}: score {row['score']:.3f}{'  FLAGGED: check this pose' if row['flagged'] else ''}"
          f"{'  (rotationally symmetric: its spin about the axis is free)' if row['symmetric'] else ''}")
    print(f"  ΔT (camera frame): turn {np.degrees(rotation_angle(T[:3, :3])):.2f}°, shift "
          f"{np.linalg.norm(T[:3, 3]):.3f} m; {row['time_s']:.2f} s ({row['estimator']}), frames demo "
          f"{row['demo_frames']} live {row['live_frames']}")
    for r in T:
        print("  " + " ".join(f"{v:+.5f}" for v in r))
    return 0


def serve(args) -> int:
    from pipeline.align import AlignConfig, FeatureEstimator
    from pipeline.align.worker import DEFAULT_KEY, EstimatorWorker

    from ._worker_loop import serve_until_stopped

    key = args.key or DEFAULT_KEY
    return serve_until_stopped(lambda session: (EstimatorWorker(session, FeatureEstimator(AlignConfig()), key), key),
                               [args.listen] if args.listen else [], [args.connect] if args.connect else [],
                               DEFAULT_WORKER_ENDPOINT, "hrt1 align: worker")
