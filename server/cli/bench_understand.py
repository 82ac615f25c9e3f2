"""``hrt1 bench understand [--json]``: the video-understanding stage on a synthetic demo.

Renders (once, cached in ``--synth-dir`` or a temporary folder) a ``--frames``-frame 640x480
demo of ``--task`` with two objects, runs ``understand`` with the defaults (MediaPipe hands with
the tiled search, classical masks from the first-frame boxes), and reports seconds and frames
per second per stage, the mean mask IoU against the truth over every frame and object, the
median 3D keypoint error of the hands found, and peak memory. ``--oracle-hands`` also runs the
oracle hands (3 px, 10-25 cm depth bias) through depth alignment (``hand_kp_err_m_median_oracle``,
over the frames with >= 6 visible keypoints); ``--by-visibility`` adds the mostly hidden hands
(3 to 5 visible) and the aligned error per number of visible keypoints (``hand_kp_err_oracle_by_visible``:
``{"3-5": {"frames", "aligned", "median_m", "p90_m"}, "6-10": ..., "11-15": ..., "16-21": ...}``,
the error over the aligned frames' keypoints; a hand the depth does not support is not aligned).
Targets: 100 frames in <= 60 s; <= 4 GiB peak for 400 frames.

JSON: ``{"frames", "seconds": {stage: s}, "fps": {stage: f}, "mask_iou_mean", "mask_iou":
{object: mean}, "hand_kp_err_m_median", "hand_frames_valid", "hand_kp_err_m_median_oracle",
"peak_rss_mib", "target_s", "ok"}``.
"""
from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

TARGET_S = 60.0
BINS = ((3, 5), (6, 10), (11, 15), (16, 21))  # visible keypoints (--by-visibility)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="box_on_plate", help="synthetic task (default box_on_plate: two objects)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=100, help="demo frames (default 100)")
    p.add_argument("--synth-dir", type=Path, help="keep / reuse the rendered scene here")
    p.add_argument("--hands", default="mediapipe", choices=("mediapipe", "oracle", "none"))
    p.add_argument("--oracle-hands", action="store_true", help="also measure oracle hands + alignment")
    p.add_argument("--by-visibility", action="store_true",
                   help="with --oracle-hands: the aligned error binned by visible keypoints, from 3 visible")
    p.add_argument("--json", action="store_true", help="print only the JSON row")


def _scene(args, tmp: Path) -> Path:
    from pipeline.synth import SynthConfig, generate

    root = args.synth_dir if args.synth_dir is not None else tmp
    scene = Path(root) / f"{args.task}-s{args.seed}-f{args.frames}"
    if not (scene / "truth" / "truth.json").is_file():
        generate(args.task, args.seed, scene, SynthConfig(frames=args.frames, live_frames=2), overwrite=True)
    return scene


def run_bench_understand(args) -> dict:
    import numpy as np

    from pipeline.demo_store import open_demo
    from pipeline.hands.align import align_hand
    from pipeline.hands.oracle import OracleConfig, OracleHands
    from pipeline.objects import Prompt, iou, mask_box
    from pipeline.synth.truth import load_truth
    from pipeline.understand import UnderstandConfig, understand

    with tempfile.TemporaryDirectory(prefix="hrt1-bench-understand-") as tmp:
        t0 = time.perf_counter()
        scene = _scene(args, Path(tmp))
        render_s = time.perf_counter() - t0
        truth, demo = load_truth(scene), open_demo(scene / "demo", check="structure")
        prompts = {n: Prompt(box=mask_box(truth.mask("demo", 0, n))) for n in truth.object_names}
        t0 = time.perf_counter()
        # resegment: the synthetic demo carries its true masks in out/masks/ (moved aside, kept)
        res = understand(demo, UnderstandConfig(hands=args.hands, resegment=True), prompts)
        total = time.perf_counter() - t0
        F = res.frames
        ious = {t.name: float(np.mean([iou(m if m is not None else np.zeros(demo.image_size, bool),
                                           truth.mask("demo", i, t.name)) for i, m in enumerate(t.masks)]))
                for t in res.objects}
        err = float("nan")
        nvalid = 0
        if res.hands is not None:
            v = res.hands.valid
            nvalid = int(v.sum())
            if nvalid:
                err = float(np.median(np.linalg.norm(res.hands.keypoints_3d[v] - truth.demo["hand_kp_c"][v], axis=-1)))
        oracle_err = by_visible = None
        by_vis = getattr(args, "by_visibility", False)
        if args.oracle_hands or by_vis:
            min_visible = OracleConfig().min_visible
            orc = OracleHands(truth, OracleConfig(min_visible=BINS[0][0] if by_vis else min_visible))
            errs = []
            per_bin = {f"{lo}-{hi}": {"frames": 0, "aligned": 0, "err": []} for lo, hi in BINS}
            for i in range(F):
                obs = orc.estimate_frame(i, demo.K)
                if not obs:
                    continue
                a = align_hand(obs[0], demo.depth_m(i), demo.K)
                e = np.linalg.norm(a.keypoints_3d - truth.demo["hand_kp_c"][i], axis=1)
                nv = int(np.sum(truth.demo["hand_kp_visible"][i]))
                if nv >= min_visible:
                    errs.append(e)
                for lo, hi in BINS:
                    if lo <= nv <= hi:
                        b = per_bin[f"{lo}-{hi}"]
                        b["frames"] += 1
                        if a.aligned:
                            b["aligned"] += 1
                            b["err"].append(e)
            oracle_err = float(np.median(np.concatenate(errs))) if errs else None
            if by_vis:
                def stat(errs_bin, q):
                    return round(float(np.percentile(np.concatenate(errs_bin), q)), 4) if errs_bin else None

                by_visible = {k: {"frames": b["frames"], "aligned": b["aligned"],
                                  "median_m": stat(b["err"], 50), "p90_m": stat(b["err"], 90)}
                              for k, b in per_bin.items()}
    seconds = {k: round(v, 3) for k, v in res.seconds.items()}
    seconds["total"] = round(total, 3)
    row = {"bench": "understand", "task": args.task, "frames": F, "seconds": seconds,
           "fps": {k: round(F / v, 2) for k, v in res.seconds.items() if v > 1e-3 and k != "write"},
           "mask_iou_mean": round(float(np.mean(list(ious.values()))), 4) if ious else None,
           "mask_iou": {k: round(v, 4) for k, v in ious.items()},
           "hand_kp_err_m_median": None if np.isnan(err) else round(err, 4), "hand_frames_valid": nvalid,
           "hand_kp_err_m_median_oracle": None if oracle_err is None else round(oracle_err, 4),
           **({"hand_kp_err_oracle_by_visible": by_visible} if by_visible is not None else {}),
           "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
           "render_s": round(render_s, 2), "target_s": TARGET_S * F / 100, "ok": total <= TARGET_S * F / 100}
    if not getattr(args, "json", False):
        print(f"understand {args.task}: {F} frames in {total:.1f} s (target {row['target_s']:.0f} s): "
              + ", ".join(f"{k} {v:.1f} s" for k, v in res.seconds.items()))
        print(f"  mask IoU mean {row['mask_iou_mean']} {row['mask_iou']}; hands on {nvalid}/{F} frames, "
              f"kp error median {row['hand_kp_err_m_median']} m; oracle+align {row['hand_kp_err_m_median_oracle']} m; "
              f"peak RSS {row['peak_rss_mib']} MiB")
        if by_visible is not None:
            for k, b in by_visible.items():
                print(f"  oracle+align, {k:>5} keypoints visible: {b['aligned']}/{b['frames']} frames aligned, "
                      f"kp error median {b['median_m']} m, p90 {b['p90_m']} m")
    return row


def main() -> None:  # pragma: no cover - for running this module alone
    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args()
    print(json.dumps(run_bench_understand(args)))


if __name__ == "__main__":  # pragma: no cover
    main()
