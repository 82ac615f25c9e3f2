"""``hrt1 bench align [--json]``: relative object pose on synthetic scenes with ground truth.

Cases: the four synthetic tasks (``pipeline.synth``) x ``--seeds`` seeds, every object of each
scene (move_box has one, the others two). The live placement is the wide one of
:class:`pipeline.synth.generate.LivePlacement`: each object moved up to 0.5 m on the table,
turned up to 90° about the vertical and tilted up to 20°, and the robot base moved 0.1-0.4 m
and turned 5-20° (so the camera moves too). Demo frames: M = 10 spread over the frames before
the grasp (as ``hrt1 align`` picks them), with the demonstrator's hand approaching and partly
covering the manipulated object; live frames: N = 5. Depth has the Kinect-like noise of
``pipeline.synth.depth_noise`` and colour goes through JPEG (quality 95) as in a written demo;
masks are the true visible masks. Only the frames used are rendered (no IK check: reachability
does not matter here).

``--views`` picks the live views (:data:`VIEWS`, default ``wide``): ``wide`` as above; ``far``
the same placement seen from 0.25-0.6 m further back and turned up to 20° (objects 1.0-1.5 m
from the camera instead of ~0.8 m: the end-to-end benchmark's first look, before the base
drives); ``e2e`` the default (narrower) placement seen from there, as pipeline.e2e stages it.

Errors against the truth ΔT: rotation angle ∠(R_est R_trueᵀ) [°] and translation where the
object is: ‖ΔT_est · c − ΔT_true · c‖ [m] with c the object's centre (mid-height above the
centre of its base) in the demo camera, i.e. how far off the transferred grasp would be. (The
translation column of ΔT itself mixes in rotation error times the ~1 m camera distance.) For an
object that is a surface of revolution (:data:`SYMMETRIC_KINDS`: bottle, plate, toy, ring) AND
that the estimator reports as rotationally symmetric (``stats["symmetric"]``), the spin about
its axis is no error (no view fixes it where the texture does not, and any spin of a bottle is
as good to grasp): ``rot_err_deg`` is then the smallest rotation error over all spins about the
true axis, and ``rot_err_full_deg`` keeps the full one. A failed alignment (AlignmentError: no
pose) counts as a bad case, and as flagged.

Rows: one per case ``{"case", "rot_err_deg", "trans_err_m", "score", "flagged", "time_s", ...}``,
then a summary row ``{"bench": "align", ...}`` with the medians, the share of cases under
5° / 2 cm (``good_frac``; ``good_frac_full`` counting spin), the flag rates among bad and good
cases, the median wall and CPU time per object, the same per view (``by_view``) and whether the
targets are met (``pass``): median ≤ 2° / 1 cm, ≥ 95% under 5° / 2 cm, ≥ 90% of the bad cases
flagged and ≤ 10% of the good ones, ≤ 1 s per object.

``--calibrate``: run on the calibration seeds (1000 + ..., disjoint from the benchmark's; by
default all eight synthetic tasks and all three views), fit the score's sign-constrained
logistic weights and the flag threshold (pipeline.align.score) and print them.
"""
from __future__ import annotations

import statistics
import time

TARGETS = {"rot_median_deg": 2.0, "trans_median_m": 0.01, "good_frac": 0.95, "bad_flagged": 0.90,
           "good_flagged": 0.10, "time_s": 1.0}
GOOD_ROT_DEG, GOOD_TRANS_M = 5.0, 0.02
CALIBRATION_SEED0 = 1000
# live views: "wide" the wide placement (LivePlacement) seen from the live robot; "far" the same
# seen from 0.25-0.6 m further back and turned up to 20° (the first look of the end-to-end
# benchmark, objects ~1.0-1.4 m from the camera); "e2e" the default placement seen from there
VIEWS = ("wide", "far", "e2e")
FAR_BACK = (0.25, 0.6)  # [m] as pipeline.e2e.config.E2EConfig.start_back
FAR_TURN = 0.35  # [rad] as E2EConfig.start_turn


BENCH_TASKS = ("move_box", "box_on_plate", "toy_in_bin", "bottle_on_shelf")
CALIBRATION_TASKS = BENCH_TASKS + ("box_from_shelf", "bread_in_toaster", "ring_on_hook", "wipe_plate")
# synthetic objects that are surfaces of revolution about their z axis (the ring: a 12-gon of
# tubes, within 1.5 mm of one)
SYMMETRIC_KINDS = ("bottle", "plate", "toy", "ring")


def add_arguments(p) -> None:
    """Arguments of ``hrt1 bench align`` (the bench verb adds ``--json``)."""
    p.add_argument("--tasks", default=None,
                   help=f"comma-separated tasks (default {','.join(BENCH_TASKS)}; with --calibrate all eight)")
    p.add_argument("--views", default=None,
                   help=f"comma-separated live views of {','.join(VIEWS)} (default wide; with --calibrate all)")
    p.add_argument("--seeds", type=int, default=6, help="seeds per task (default 6: 42 cases)")
    p.add_argument("--seed0", type=int, default=0, help="first seed")
    p.add_argument("-M", type=int, default=10, help="demo frames (paper: 10)")
    p.add_argument("-N", type=int, default=5, help="live frames (paper: 5)")
    p.add_argument("--no-icp", action="store_true", help="feature pose only")
    p.add_argument("--calibrate", action="store_true",
                   help=f"fit the score and flag threshold on seeds {CALIBRATION_SEED0}+ and print them")


def _jpeg(rgb):
    import cv2

    _ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def back_off(plan, seed: int, back: tuple[float, float] = FAR_BACK, turn: float = FAR_TURN):
    """The plan with its live robot moved ``back`` [m] (uniform range) further back along its heading,
    sideways by up to half that, and turned by up to ``turn`` [rad], the head re-aimed at the
    objects: the first look of the end-to-end benchmark (pipeline.e2e.world.sample_placement),
    from its own random stream of ``seed``. The objects stay where they are."""
    import dataclasses

    import numpy as np

    from pipeline.geometry import invert, planar_T
    from pipeline.synth import camera as cam
    from pipeline.synth.generate import get_robot

    rng = np.random.default_rng([int(seed), 77, 3])
    d, side, yaw = rng.uniform(*back), rng.uniform(-0.5, 0.5), rng.uniform(-turn, turn)
    live = plan.robot["live"]
    T_wb = np.asarray(live["T_wb"], float) @ planar_T(-d, side * d, 0.0) @ planar_T(0.0, 0.0, yaw)
    look_w = np.mean(np.asarray(plan.T_wo_live)[:, :3, 3], axis=0) + np.array([0.0, 0.0, 0.03])
    T_bw = invert(T_wb)
    robot, _, _ = get_robot()
    pan, tilt, T_bc = cam.point_head_at(robot, float(live["torso"]), T_bw[:3, :3] @ look_w + T_bw[:3, 3])
    live = dict(live, T_wb=T_wb, T_bc=T_bc, T_wc=T_wb @ T_bc, head_pan=pan, head_tilt=tilt)
    return dataclasses.replace(plan, robot={**plan.robot, "live": live})


def scene_cases(task: str, seed: int, M: int, N: int, view: str = "wide"):
    """Yield (case name, object name, inputs dict, truth dict) for every object of one scene
    (``view``: one of :data:`VIEWS`)."""
    import numpy as np

    from pipeline.align import RGBDFrame
    from pipeline.geometry import invert, pose_error
    from pipeline.synth.generate import LivePlacement, SceneRenderer, SynthConfig, plan_scene

    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r} (known: {', '.join(VIEWS)})")
    placement = None if view == "e2e" else LivePlacement()
    plan = plan_scene(task, seed, SynthConfig(check_reach=False, live_frames=N, live_placement=placement))
    if view in ("far", "e2e"):
        plan = back_off(plan, seed)
    renderer = SceneRenderer(plan)
    g = plan.grasp_frame
    idx = sorted({round(float(x)) for x in np.linspace(0, max(g - 1, 0), min(M, g))})
    demo = [renderer.demo_frame(i) for i in idx]
    live = [renderer.live_frame(i) for i in range(N)]
    demo_f = [RGBDFrame(_jpeg(f.rgb), f.depth_mm.astype(np.float32) * np.float32(1e-3)) for f in demo]
    live_f = [RGBDFrame(_jpeg(f.rgb), f.depth_mm.astype(np.float32) * np.float32(1e-3)) for f in live]
    T_cw_d = invert(plan.robot["demo"]["T_wc"])
    T_cw_l = invert(plan.robot["live"]["T_wc"])
    for k, obj in enumerate(plan.objects):
        T_co_d = T_cw_d @ plan.T_wo_demo[0, k]
        T_co_l = T_cw_l @ plan.T_wo_live[k]
        T_true = T_co_l @ invert(T_co_d)
        centre = T_co_d[:3, :3] @ np.array([0.0, 0.0, obj.height / 2]) + T_co_d[:3, 3]
        shift, turn = pose_error(plan.T_wo_live[k], plan.T_wo_demo[0, k])
        occl = [1.0 - f.masks[k].sum() / max(f.amodal[k].sum(), 1) for f in demo]
        dist = float(np.linalg.norm(T_co_l[:3, 3]))
        yield (f"{task}-s{seed}-{obj.name}" + ("" if view == "wide" else f"-{view}"), obj.name,
               {"demo_frames": demo_f, "demo_masks": [f.masks[k] for f in demo], "live_frames": live_f,
                "live_masks": [f.masks[k] for f in live], "K": plan.K},
               {"T_delta": T_true, "centre": centre, "shift_m": float(shift), "turn_deg": float(np.degrees(turn)),
                "demo_occlusion_max": float(max(occl)), "distance_m": dist,
                "distance_demo_m": float(np.linalg.norm(T_co_d[:3, 3])), "kind": obj.kind,
                "axis_c": T_co_d[:3, 2].copy()})


def errors(T_est, truth, symmetric: bool = False) -> tuple[float, float]:
    """(rotation error [°], translation error at the object's centre [m]); with ``symmetric``
    (the estimator says so) and an object of :data:`SYMMETRIC_KINDS`, the rotation error
    modulo the spin about the object's axis (module docstring).

    With Q = R_trueᵀ R_est = (w, v) as a unit quaternion and a the axis in the demo camera, the
    spin φ about a that best explains Q leaves cos(θ_min / 2) = max_φ |⟨(cos φ/2, sin φ/2 a), Q⟩|
    = √(w² + (v · a)²)."""
    import numpy as np

    from pipeline.geometry import rot_to_quat, rotation_angle

    T_true = truth["T_delta"]
    rot = float(np.degrees(rotation_angle(T_est[:3, :3] @ T_true[:3, :3].T)))
    if symmetric and truth.get("kind") in SYMMETRIC_KINDS and truth.get("axis_c") is not None:
        q = rot_to_quat(T_true[:3, :3].T @ T_est[:3, :3], order="wxyz")
        c_half = min(1.0, float(np.hypot(q[0], np.dot(q[1:], np.asarray(truth["axis_c"], float)))))
        rot = float(np.degrees(2.0 * np.arccos(c_half)))
    c = truth["centre"]
    trans = float(np.linalg.norm((T_est[:3, :3] @ c + T_est[:3, 3]) - (T_true[:3, :3] @ c + T_true[:3, 3])))
    return rot, trans


def run_cases(tasks, seeds, M: int, N: int, config, progress=None, views=("wide",)) -> list[dict]:
    rows = []
    for seed in seeds:
        for view in views:
            for task in tasks:
                for case, obj, inp, truth in scene_cases(task, seed, M, N, view):
                    rows.append(run_case(case, obj, inp, truth, config, task=task, seed=seed, view=view))
                    if progress:
                        progress(rows[-1])
    return rows


def run_case(case: str, obj: str, inp: dict, truth: dict, config, **info) -> dict:
    """One alignment against the truth: the benchmark's row (with the score's features)."""
    from pipeline.align import AlignmentError, relative_pose
    from pipeline.align.score import score_features

    t0, c0 = time.perf_counter(), time.process_time()
    base = {"case": case, **info, "object": obj, "kind": truth.get("kind"), "shift_m": round(truth["shift_m"], 4),
            "turn_deg": round(truth["turn_deg"], 2), "demo_occlusion_max": round(truth["demo_occlusion_max"], 3),
            "distance_m": round(truth.get("distance_m", float("nan")), 3)}
    try:
        res = relative_pose(inp["demo_frames"], inp["demo_masks"], inp["live_frames"], inp["live_masks"],
                            inp["K"], config)
    except AlignmentError as exc:
        return {**base, "rot_err_deg": None, "rot_err_full_deg": None, "trans_err_m": None, "score": 0.0,
                "flagged": True, "time_s": round(time.perf_counter() - t0, 4),
                "cpu_s": round(time.process_time() - c0, 4), "error": exc.reason.value, "message": exc.message}
    sym = bool(res.stats.get("symmetric", False))
    rot, trans = errors(res.T_delta, truth, symmetric=sym)
    rot_full, _ = errors(res.T_delta, truth)
    return {**base, "rot_err_deg": round(rot, 4), "rot_err_full_deg": round(rot_full, 4), "trans_err_m": round(trans, 5),
            "symmetric": sym, "score": round(res.score, 4), "flagged": res.flagged, "time_s": round(res.time_s, 4),
            "cpu_s": round(time.process_time() - c0, 4), "features": score_features(res.stats).round(5).tolist(),
            "start": res.stats.get("start"), "c_feature": round(float(res.stats.get("consistency_feature", float("nan"))), 4)}


def _good(r: dict, key: str = "rot_err_deg") -> bool:
    return r[key] is not None and r[key] <= GOOD_ROT_DEG and r["trans_err_m"] <= GOOD_TRANS_M


def summarise(rows: list[dict], M: int, N: int) -> dict:
    row = _summary(rows)
    row = {"bench": "align", **row, "M": M, "N": N, "targets": TARGETS}
    views = sorted({r.get("view", "wide") for r in rows})
    if len(views) > 1:
        row["by_view"] = {v: _summary([r for r in rows if r.get("view", "wide") == v]) for v in views}
    checks = {
        "rot_median": row["rot_err_deg_median"] is not None and row["rot_err_deg_median"] <= TARGETS["rot_median_deg"],
        "trans_median": row["trans_err_m_median"] is not None and row["trans_err_m_median"] <= TARGETS["trans_median_m"],
        "good_frac": row["good_frac"] is not None and row["good_frac"] >= TARGETS["good_frac"],
        "bad_flagged": row["bad_flagged"] is None or row["bad_flagged"] >= TARGETS["bad_flagged"],
        "good_flagged": row["good_flagged"] is None or row["good_flagged"] <= TARGETS["good_flagged"],
        "time": row["time_s_median"] is not None and row["time_s_median"] <= TARGETS["time_s"],
    }
    row["checks"] = checks
    row["pass"] = all(checks.values())
    return row


def _summary(rows: list[dict]) -> dict:
    import numpy as np

    ok = [r for r in rows if r["rot_err_deg"] is not None]
    good = np.array([_good(r) for r in rows], bool)
    flagged = np.array([r["flagged"] for r in rows], bool)
    rot = [r["rot_err_deg"] for r in ok]
    tr = [r["trans_err_m"] for r in ok]
    # failed cases count as infinitely wrong for the medians
    n_fail = len(rows) - len(ok)
    rot_all = sorted(rot + [float("inf")] * n_fail)
    tr_all = sorted(tr + [float("inf")] * n_fail)
    times = [r["time_s"] for r in rows]
    cpu = [r["cpu_s"] for r in rows if r.get("cpu_s") is not None]
    return {
        "cases": len(rows), "failed": n_fail,
        "rot_err_deg_median": round(float(np.median(rot_all)), 4) if rows else None,
        "trans_err_m_median": round(float(np.median(tr_all)), 5) if rows else None,
        "rot_err_deg_p90": round(float(np.percentile(rot_all, 90)), 3) if rows else None,
        "good_frac": round(float(good.mean()), 4) if rows else None,
        "good_frac_full": round(float(np.mean([_good(r, "rot_err_full_deg") for r in rows])), 4) if rows else None,
        "bad_cases": int((~good).sum()),
        "bad_flagged": round(float(flagged[~good].mean()), 4) if (~good).any() else None,
        "good_flagged": round(float(flagged[good].mean()), 4) if good.any() else None,
        "time_s_median": round(float(statistics.median(times)), 4) if times else None,
        "time_s_p90": round(float(np.percentile(times, 90)), 4) if times else None,
        "cpu_s_median": round(float(statistics.median(cpu)), 4) if cpu else None,
    }


def calibrate(rows: list[dict]) -> dict:
    """Fit the score's weights (signs fixed) and the flag threshold (pipeline.align.score) to the rows."""
    import numpy as np

    from pipeline.align.score import FEATURE_NAMES, SIGNS, choose_threshold, fit_logistic

    fit_rows = [r for r in rows if "features" in r]
    X = np.array([r["features"] for r in fit_rows])
    y = np.array([_good(r) for r in fit_rows], float)
    w, b = fit_logistic(X, y, signs=SIGNS)
    z = X @ w + b
    s = 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))
    th = choose_threshold(s, y > 0.5)
    return {"bench": "align-calibration", "cases": len(fit_rows), "good": int(y.sum()),
            "failed": len(rows) - len(fit_rows), "feature_names": FEATURE_NAMES, "signs": SIGNS,
            "weights": [round(float(v), 4) for v in w], "bias": round(float(b), 4), "flag_below": round(float(th), 4),
            "bad_flagged": float(np.mean(s[y < 0.5] < th)) if (y < 0.5).any() else None,
            "good_flagged": float(np.mean(s[y > 0.5] < th)) if (y > 0.5).any() else None}


def run_bench_align(args) -> list[dict]:
    import dataclasses
    import sys

    from pipeline.align import AlignConfig

    tasks = [t for t in (args.tasks or ",".join(CALIBRATION_TASKS if args.calibrate else BENCH_TASKS)).split(",") if t]
    views = [v for v in (args.views or ",".join(VIEWS if args.calibrate else ("wide",))).split(",") if v]
    bad = [v for v in views if v not in VIEWS]
    if bad:
        raise SystemExit(f"unknown view(s) {bad}; known: {', '.join(VIEWS)}")
    seed0 = CALIBRATION_SEED0 + args.seed0 if args.calibrate else args.seed0
    seeds = range(seed0, seed0 + args.seeds)
    config = AlignConfig(demo_frames=args.M, live_frames=args.N)
    if args.no_icp:
        config = dataclasses.replace(config, icp=dataclasses.replace(config.icp, enabled=False))

    def progress(r):
        if not args.json:
            if r["rot_err_deg"] is None:
                print(f"  {r['case']:36s} FAILED ({r['error']}): {r['message'][:80]}", file=sys.stderr)
            else:
                print(f"  {r['case']:36s} rot {r['rot_err_deg']:7.2f}°  trans {100 * r['trans_err_m']:6.2f} cm  "
                      f"score {r['score']:.3f}{' FLAGGED' if r['flagged'] else '        '}  {r['time_s']:.2f} s",
                      file=sys.stderr)

    rows = run_cases(tasks, seeds, args.M, args.N, config, progress, views)
    summary = calibrate(rows) if args.calibrate else summarise(rows, args.M, args.N)
    if not args.calibrate:  # calibration rows keep their score features (pipeline.align.score)
        for r in rows:
            r.pop("features", None)
    if not args.json:
        s = summary
        if args.calibrate:
            print(f"calibration on {s['cases']} cases ({s['good']} good, {s['failed']} failed): weights {s['weights']}, "
                  f"bias {s['bias']}, flag below {s['flag_below']} (bad flagged {s['bad_flagged']}, good flagged "
                  f"{s['good_flagged']})")
        else:
            print(f"align: {s['cases']} cases ({s['failed']} failed), M={s['M']} N={s['N']}: median rotation "
                  f"{s['rot_err_deg_median']}°, translation {s['trans_err_m_median']} m; "
                  f"{100 * s['good_frac']:.1f}% under 5°/2 cm ({100 * s['good_frac_full']:.1f}% counting spin); "
                  f"bad flagged {s['bad_flagged']}, good flagged {s['good_flagged']}; median {s['time_s_median']} s "
                  f"({s['cpu_s_median']} s CPU) per object -> {'PASS' if s['pass'] else 'FAIL'} {s['checks']}")
    return rows + [summary]
