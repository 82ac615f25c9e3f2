"""``hrt1 bench plan [--json]``: planning benchmark, all methods side by side in one run.

Cases: procedurally generated hand-like pick-and-place trajectories (pipeline.planning.synthetic)
of 50, 100, 200 and 400 waypoints, clean and noisy (σ 5 mm and 3° per axis, 5 % outliers),
with and without obstacles near the path, and a partly out-of-reach one; fixed base (Stage II
compared alone) and, for some, the base chosen by Stage I. Errors are against the CLEAN
reference at every REF row (rows a method dropped or skipped get the joint-space interpolation
of their neighbours). Row keys: case, waypoints, method, status, stage1_s, stage2_s, toppra_s,
e_trans_m, e_rot_rad, max_vel_ratio, min_clearance_m, reached_frac.
"""
from __future__ import annotations

import json
import logging
import statistics
import sys


def register_into(sub) -> None:
    """Add the ``plan`` sub-command to the ``bench`` verb's sub-parsers."""
    p = sub.add_parser("plan", help="planning benchmark (hrt1 vs ik vs paper)", description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON row per case and method")
    bench_args(p)


def bench_args(p) -> None:
    """Arguments of ``hrt1 bench plan`` (the bench verb adds ``--json`` itself)."""
    p.add_argument("--methods", default="hrt1,ik,paper", help="comma-separated methods")
    p.add_argument("--sizes", default="50,100,200,400", help="comma-separated waypoint counts")
    p.add_argument("--repeat", type=int, default=1, help="runs per case (medians reported)")
    p.add_argument("--paper-max", type=int, default=400, help="largest size the paper method runs on")
    p.add_argument("--quick", action="store_true", help="fixed-base clean + noisy cases only")


def cases(sizes, quick: bool):
    import numpy as np

    from pipeline.planning.synthetic import add_noise, hand_like_reference, obstacle_cloud

    for n in sizes:
        rng = np.random.default_rng(n)
        T = hand_like_reference(n)
        Tn, _ = add_noise(T, rng)
        obst = obstacle_cloud(T, rng)
        yield f"clean-{n}", n, T, T, None, True
        yield f"noisy-{n}", n, T, Tn, None, True
        if quick:
            continue
        yield f"clean-obst-{n}", n, T, T, obst, True
        yield f"noisy-obst-{n}", n, T, Tn, obst, True
        # Stage I: the task placed 0.6 m further ahead and turned 0.4 rad
        from pipeline.geometry import planar_T

        A = planar_T(0.6, 0.3, 0.4)
        yield f"base-{n}", n, A[None] @ T, A[None] @ Tn, None, False
        if n == 100:
            Tfar = hand_like_reference(n, carry=(0.0, 1.0, 0.0))
            yield f"partly-out-of-reach-{n}", n, Tfar, Tfar, None, True


def evaluate(n, T_clean, res, robot, kept, base_T):
    """Errors against the clean reference at every REF row."""
    import numpy as np

    from pipeline.planning.metrics import WITHIN_M, WITHIN_RAD, per_pose_errors, tracking_metrics

    Q = res.q[1:]
    rows = np.asarray(kept)
    Qi = np.stack([np.interp(np.arange(n), rows, Q[:, j]) for j in range(Q.shape[1])], 1)
    T_fk = base_T[None] @ robot.kin.fk(Qi)
    m = tracking_metrics(T_fk, T_clean)
    et, er = per_pose_errors(T_fk, T_clean)
    return m, float(np.mean((et <= WITHIN_M) & (er <= WITHIN_RAD)))


def bench_run(args) -> dict:
    """``hrt1 bench plan``: the rows (printed one per line) and a summary row for the bench verb."""
    rows = collect(args)
    return {"bench": "plan", "rows": rows, "medians": summarize(rows)}


def summarize(rows) -> dict:
    out = {}
    for key in ("stage1_s", "stage2_s", "toppra_s", "e_trans_m", "e_rot_rad", "max_vel_ratio"):
        for method in sorted({r["method"] for r in rows}):
            vals = [r[key] for r in rows if r["method"] == method and r.get(key) is not None]
            if vals:
                out[f"{method}.{key}"] = statistics.median(vals)
    return out


def run(args) -> int:
    collect(args)
    return 0


def collect(args) -> list:
    import numpy as np

    from pipeline.errors import NoSolutionFound
    from pipeline.geometry import planar_T
    from pipeline.planning import PlanRequest, plan, planning_robot
    from pipeline.planning.refine import refine_reference

    logging.getLogger("toppra").setLevel(logging.WARNING)
    logging.getLogger("pipeline.planning").setLevel(logging.WARNING)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    sizes = [int(s) for s in args.sizes.split(",")]
    robot = planning_robot(0.0)
    rows = []
    for case, n, T_clean, T_in, pts, fixed in cases(sizes, args.quick):
        req = PlanRequest.build(T_in, points_b=pts, grasp_index=0, release_index=n - 1)
        for method in methods:
            if method == "paper" and n > args.paper_max:
                continue
            runs = []
            for _ in range(args.repeat):
                status = "success"
                try:
                    p = plan(req, method=method, fixed_base=fixed, robot=robot)
                    s2, kept, secs = p.stage2, p.kept_indices, p.seconds
                    base_T = planar_T(*p.base)
                except NoSolutionFound as exc:
                    status = exc.status or "failed"
                    s2 = exc.details.get("result")
                    secs = {}
                    if s2 is None:
                        runs.append({"status": status})
                        continue
                    kept = refine_reference(T_in, 0, n - 1).kept_indices
                    secs = {"stage2": s2.stats.seconds}
                    base_T = np.eye(4)
                    if len(s2.q) - 1 != len(kept):
                        runs.append({"status": status})
                        continue
                m, within = evaluate(n, T_clean, s2, robot, kept, base_T)
                runs.append({"status": status, "stage1_s": secs.get("stage1"), "stage2_s": secs.get("stage2"),
                             "toppra_s": secs.get("toppra"), "e_trans_m": m.e_trans, "e_rot_rad": m.e_rot,
                             "max_vel_ratio": s2.max_vel_ratio,
                             "min_clearance_m": None if not np.isfinite(s2.min_clearance) else s2.min_clearance,
                             "reached_frac": within})
            row = {"case": case, "waypoints": n, "method": method, "status": runs[-1]["status"]}
            for k in ("stage1_s", "stage2_s", "toppra_s", "e_trans_m", "e_rot_rad", "max_vel_ratio",
                      "min_clearance_m", "reached_frac"):
                vals = [r[k] for r in runs if r.get(k) is not None]
                row[k] = statistics.median(vals) if vals else None
            rows.append(row)
            if args.json:
                print(json.dumps(row), flush=True)
            else:
                f = lambda v, s="{:.4f}": "-" if v is None else s.format(v)
                print(f"{case:24s} {method:6s} {row['status']:12s} s1 {f(row['stage1_s'], '{:.3f}')} "
                      f"s2 {f(row['stage2_s'], '{:.3f}')} topp {f(row['toppra_s'], '{:.3f}')} "
                      f"Et {f(row['e_trans_m'] and row['e_trans_m'] * 1000, '{:.2f}')}mm "
                      f"Er {f(row['e_rot_rad'])} v {f(row['max_vel_ratio'], '{:.2f}')} "
                      f"clr {f(row['min_clearance_m'], '{:.3f}')} reach {f(row['reached_frac'], '{:.2f}')}",
                      flush=True)
    sys.stdout.flush()
    return rows


def register(subparsers) -> None:  # standalone use: ``python -m`` style registration
    p = subparsers.add_parser("bench_plan", help="planning benchmark (same as 'bench plan')")
    add_arguments(p)
    p.set_defaults(func=run)
