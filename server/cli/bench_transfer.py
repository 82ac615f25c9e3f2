"""``hrt1 bench transfer [--json]``: hand -> gripper transfer, UGCS vs baseline vs the paper's setting.

Scenes: the synthetic planner (``pipeline.synth.plan_scene``: the demonstrator's hand and the
ideal gripper trajectory, no rendering) of the four tasks, ``--frames`` each (400 frames in
all by default). Hands: the true 21 keypoints in the camera frame plus Gaussian noise of
``--noise`` metres per coordinate (each level in the list; 0 = the exact hand; a real hand
estimator is off by several millimetres). Methods, timed side by side in one process after a
warm-up, medians over ``--repeats``:

- ``ugcs``: our default (4 starts x 40 Adam steps, temporal smoothness on);
- ``paper``: the same code with the paper's 32 starts x 300 Adam steps, no smoothness term;
- ``baseline``: gripper between thumb and index tips, approach along the palm.

Errors against the scene's ideal ``T_ce``: pad-centre position [m] and approach-axis angle [deg]
(gripper_link x), medians over the frames each method marked ok; the opening's error; grasp and
release frames from the aperture against the truth.

Two truths. ``kp`` (the scene's ``T_we``, ``pipeline.synth.hand.gripper_pose_from_pinch``): the
pads at the hand's pinch point (where its thumb and index fingertip pads hold the object; the tip
keypoints lie about a finger radius beyond them, 5 to 8 mm off it), axes of the pinch frame (x
from the back of the hand towards it), all frames. ``obj`` (held frames only, grasp..release):
the pads on the manipulated object's faces at its grasp point, ``T_c_o(i) · T_o_pinch ·
tilt(grasp_tilt)`` with the object's ``grasp_width`` (``T_o_pinch`` / ``grasp_width`` are in
truth.json), independent of the hand. Rows carry ``*_kp`` (all frames) and ``*_obj`` (held
frames) errors; ``pos_err_m_median`` / ``axis_err_deg_median`` are the ``kp`` ones. (Until the
synthetic hand touched with its pads, its tip keypoints were posed on the faces and ``kp`` was
the baseline's own construction: baseline position error exactly 0.)
``--noise`` 0.004 per coordinate is a mean 3D
keypoint error of 6.4 mm, about HaMeR's Procrustes-aligned error (PA-MPJPE ~6 mm on FreiHAND);
0.008 (12.8 mm) is about its error without the alignment. One row per (method, noise); the ugcs row
says whether 400 frames took at most 2 s (``pass``). ``cold_seconds``: the first call in the
process (torch's start-up included).
"""
from __future__ import annotations

import json
import statistics
import time


def add_arguments(p) -> None:
    """Arguments of ``hrt1 bench transfer`` (the bench verb adds ``--json``)."""
    p.add_argument("--tasks", default="move_box,box_on_plate,toy_in_bin,bottle_on_shelf")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--frames", type=int, default=100, help="frames per task (default 100: 400 in all)")
    p.add_argument("--noise", default="0,0.004,0.008", help="comma-separated keypoint noise σ [m]")
    p.add_argument("--repeats", type=int, default=5, help="timed runs of ugcs and baseline (median)")
    p.add_argument("--paper-repeats", type=int, default=1, help="timed runs of the paper setting")
    p.add_argument("--methods", default="ugcs,baseline,paper")


def _scenes(tasks, seed: int, frames: int):
    import numpy as np

    from pipeline.geometry import make_T, so3_exp
    from pipeline.synth import SynthConfig, plan_scene

    kp, T, W, ev, TO, WO, HELD = [], [], [], [], [], [], []
    for task in tasks:
        plan = plan_scene(task, seed, SynthConfig(frames=frames, check_reach=False))
        T_cw = np.linalg.inv(plan.robot["demo"]["T_wc"])
        kp.append(plan.hand_kp_w @ T_cw[:3, :3].T + T_cw[:3, 3])
        T.append(np.einsum("ij,fjk->fik", T_cw, plan.T_we))
        W.append(plan.gripper_width)
        ev.append((plan.grasp_frame, plan.release_frame, plan.hand.side))
        # object-based truth: the pads on the object's faces at its grasp point (held frames)
        obj = plan.inst.manipulated
        tilt = make_T(so3_exp(np.array([0.0, plan.inst.grasp_tilt, 0.0])))
        T_co = np.einsum("ij,fjk->fik", T_cw, plan.T_wo_demo[:, 0])
        T_obj = T_co @ obj.T_o_pinch @ tilt
        T_obj[:, :3, 3] -= T_obj[:, :3, :3] @ np.asarray(plan.pad_center_e, dtype=np.float64)
        held = np.zeros(frames, dtype=bool)
        held[plan.grasp_frame:plan.release_frame + 1] = True
        TO.append(T_obj)
        WO.append(np.full(frames, obj.grasp_width))
        HELD.append(held)
    return kp, T, W, ev, TO, WO, HELD


def _errors(T_est, T_true):
    import numpy as np

    ok = np.all(np.isfinite(T_est), axis=(1, 2))
    pos = np.linalg.norm(T_est[ok, :3, 3] - T_true[ok, :3, 3], axis=-1)
    cosang = np.einsum("fi,fi->f", T_est[ok, :3, 0], T_true[ok, :3, 0])
    return pos, np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0))), ok


def run_bench_transfer(args) -> list[dict]:

    import numpy as np

    from pipeline.grasp import (
        PAPER_OPTIMIZE,
        HandTrack,
        TransferConfig,
        transfer,
        transfer_baseline,
    )

    tasks = [t for t in args.tasks.split(",") if t]
    methods = [m for m in args.methods.split(",") if m]
    noises = [float(x) for x in args.noise.split(",") if x != ""]
    kp_list, T_list, W_list, ev_list, TO_list, WO_list, held_list = _scenes(tasks, args.seed, args.frames)
    T_obj = np.concatenate(TO_list)
    W_obj = np.concatenate(WO_list)
    held = np.concatenate(held_list)
    # how far apart the two truths are on the held frames
    d_pos, d_ax, _ = _errors(np.concatenate(T_list)[held], T_obj[held])
    truth_gap = {"pos_m_max": float(d_pos.max()), "axis_deg_max": float(d_ax.max())}
    T_true = np.concatenate(T_list)
    W_true = np.concatenate(W_list)
    F = len(T_true)
    configs = {"ugcs": TransferConfig(), "paper": TransferConfig(optimize=PAPER_OPTIMIZE), "baseline": TransferConfig()}
    rows: list[dict] = []
    cold = None
    for noise in noises:
        rng = np.random.default_rng([args.seed, 7])
        kp = np.concatenate(kp_list)
        kp = kp + rng.normal(scale=noise, size=kp.shape) if noise > 0 else kp
        side = np.concatenate([np.full(len(k), e[2]) for k, e in zip(kp_list, ev_list)])
        hands = HandTrack(kp, side, np.ones(F, dtype=bool), source="synthetic")
        if cold is None and "ugcs" in methods:
            t0 = time.perf_counter()
            transfer(hands, configs["ugcs"])
            cold = time.perf_counter() - t0
        times: dict[str, list[float]] = {m: [] for m in methods}
        results = {}
        reps = max(args.repeats, args.paper_repeats if "paper" in methods else 0)
        for k in range(reps):  # interleaved, so the machine's load hits every method alike
            for m in methods:
                if k >= (args.paper_repeats if m == "paper" else args.repeats):
                    continue
                t0 = time.perf_counter()
                if m == "baseline":
                    res = transfer_baseline(hands, configs[m])
                else:
                    res = transfer(hands, configs[m])
                times[m].append(time.perf_counter() - t0)
                results[m] = res
        for m in methods:
            res = results[m]
            pos, ax, ok = _errors(res.T_ce, T_true)
            werr = np.abs(res.width[ok] - W_true[ok])
            # events per scene (the aperture alone, no annotation)
            ev_err = []
            start = 0
            for kpi, (g, r, _) in zip(kp_list, ev_list):
                n = len(kpi)
                from pipeline.grasp import detect_events

                e = detect_events(res.aperture[start:start + n])
                if e.grasp_frame is not None:
                    ev_err += [abs(e.grasp_frame - g), abs(e.release_frame - r)]
                else:
                    ev_err += [n, n]
                start += n
            pos_o, ax_o, ok_o = _errors(res.T_ce[held], T_obj[held])
            werr_o = np.abs(res.width[held][ok_o] - W_obj[held][ok_o])
            sec = statistics.median(times[m])
            cfg = configs[m].optimize
            row = {
                "method": m, "frames": F, "noise_m": noise, "ok_frames": int(ok.sum()),
                "pos_err_m_median": float(np.median(pos)), "pos_err_m_p90": float(np.percentile(pos, 90)),
                "axis_err_deg_median": float(np.median(ax)), "axis_err_deg_p90": float(np.percentile(ax, 90)),
                "width_err_m_median": float(np.median(werr)),
                "pos_err_m_median_kp": float(np.median(pos)), "axis_err_deg_median_kp": float(np.median(ax)),
                "held_frames": int(held.sum()), "ok_held_frames": int(ok_o.sum()),
                "pos_err_m_median_obj": float(np.median(pos_o)), "axis_err_deg_median_obj": float(np.median(ax_o)),
                "width_err_m_median_obj": float(np.median(werr_o)), "truth_gap_kp_vs_obj": truth_gap,
                "event_frame_err_median": float(np.median(ev_err)),
                "seconds_per_frame": sec / F, "seconds_total": sec, "runs": len(times[m]),
                "setting": ("tips + palm axis" if m == "baseline" else
                            f"{cfg.particles} starts x {cfg.steps} Adam steps, smooth {cfg.smooth_weight:g}"),
            }
            if m == "ugcs":
                row["cold_seconds"] = cold
                row["target_s_per_400"] = 2.0
                row["pass"] = bool(sec * 400.0 / F <= 2.0)
            rows.append(row)
    if not getattr(args, "json", False):
        for r in rows:
            print(f"{r['method']:8s} noise {r['noise_m'] * 1000:3.0f} mm: {r['ok_frames']}/{r['frames']} ok, "
                  f"pos {r['pos_err_m_median'] * 1000:5.1f} mm (p90 {r['pos_err_m_p90'] * 1000:5.1f}), "
                  f"axis {r['axis_err_deg_median']:5.1f} deg (p90 {r['axis_err_deg_p90']:5.1f}), "
                  f"width {r['width_err_m_median'] * 1000:4.1f} mm | obj truth ({r['ok_held_frames']} held): "
                  f"pos {r['pos_err_m_median_obj'] * 1000:5.1f} mm, axis {r['axis_err_deg_median_obj']:5.1f} deg, "
                  f"width {r['width_err_m_median_obj'] * 1000:4.1f} mm | events ±{r['event_frame_err_median']:.0f} fr, "
                  f"{r['seconds_per_frame'] * 1000:7.3f} ms/frame ({r['seconds_total']:.2f} s, {r['runs']} runs) "
                  f"[{r['setting']}]")
    return rows


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m server.cli.bench_transfer [--json]``."""
    import argparse

    p = argparse.ArgumentParser(prog="bench_transfer", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    rows = run_bench_transfer(args)
    if args.json:
        for r in rows:
            print(json.dumps(r))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
