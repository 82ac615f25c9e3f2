"""``hrt1 bench plan [--json]``: planning benchmark, all methods side by side in one run.

Cases: procedurally generated hand-like pick-and-place trajectories (pipeline.planning.synthetic)
of 50, 100, 200 and 400 waypoints, clean and noisy (σ 5 mm and 3° per axis, 5 % outliers),
with and without obstacles near the path, and a partly out-of-reach one; fixed base (Stage II
compared alone) and, for some, the base chosen by Stage I. Plus the synthetic tasks
(``hrt1 synth``, pipeline.synth; generated once into ``--synth-dir`` and reused, the same seed
giving the same files): ``synth-TASK`` tracks the ideal gripper trajectory T_be = T_bc · T_ce of
the demo at the demo's torso height, fixed base, in the scene of that trajectory: the head
camera's depth of demo frame 0 (its objects where the demo has them: the manipulated object at
its start, the secondary one where the release puts the object), in the demo base frame, where
the demonstrator's hand or arm is the nearest surface replaced by the ray-cast depth of the
world behind it (pipeline.synth's primitives), so the demonstrator is no obstacle. (The live
frames are not that scene: their objects were moved.) ``synth-TASK-noisy`` is the same with the
benchmark's noise and outliers added, planned with Stage I. Errors are against the CLEAN
reference at every REF row (rows a method dropped or skipped get the joint-space interpolation
of their neighbours). Row keys: case, waypoints, method, status, stage1_s, stage2_s, toppra_s,
e_trans_m, e_rot_rad, max_vel_ratio, min_clearance_m, reached_frac. ``status`` is ``success``
only when every run gave a plan with every waypoint executed and reached and no collision
(else the first run's failure: unreachable, collision, max_iterations, ...); a run without a
plan has no errors (null), it is not scored.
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
    p.add_argument("--synth", default="move_box,box_on_plate,toy_in_bin,bottle_on_shelf",
                   help="comma-separated synthetic tasks to add as cases ('' for none)")
    p.add_argument("--synth-seed", type=int, default=0, help="seed of the synthetic scenes")
    p.add_argument("--synth-dir", default=None,
                   help="folder of generated scenes (default: <tmp>/hrt1-bench-synth); made if missing")


def synth_cases(tasks, seed: int, folder):
    """(case, n, T_clean, T_in, points_b, fixed_base, torso, grasp, release) of synthetic scenes."""
    import os
    import tempfile
    from pathlib import Path

    import numpy as np

    try:
        from pipeline.demo_store import open_demo
        from pipeline.synth import generate, load_truth
    except ImportError as exc:  # pragma: no cover - the synth package is optional here
        print(f"bench plan: synthetic tasks skipped ({exc})", file=sys.stderr)
        return
    from pipeline.planning.synthetic import add_noise

    root = Path(folder or os.path.join(tempfile.gettempdir(), "hrt1-bench-synth"))
    root.mkdir(parents=True, exist_ok=True)
    for task in tasks:
        scene = root / f"{task}-{seed}"
        if not (scene / "truth" / "truth.json").is_file():
            print(f"bench plan: generating {scene} ...", file=sys.stderr, flush=True)
            generate(task, seed, scene, overwrite=True)
        truth = load_truth(scene)
        T_bc = np.asarray(truth.demo["T_bc"], dtype=np.float64)
        T_be = T_bc[None] @ truth.demo["T_ce"]
        torso = float(truth.info["robot"]["demo"]["torso"])
        P_b = demo_scene_points(truth, open_demo(scene / "demo"))
        n = len(T_be)
        g, r = truth.grasp_frame, truth.release_frame
        yield f"synth-{task}", n, T_be, T_be, P_b, True, torso, g, r
        Tn, _ = add_noise(T_be, np.random.default_rng([seed, n, len(task)]), protect=(0, g, r))
        yield f"synth-{task}-noisy", n, T_be, Tn, P_b, False, torso, g, r


def demo_scene_points(truth, demo, voxel: float = 0.01, grow: int = 2):
    """The scene of the demo trajectory as the head camera sees it at demo frame 0, without the
    demonstrator (module docstring), in the demo base frame [m], one point per ``voxel``; the
    demonstrator's pixels grown by ``grow`` px (the depth noise moves silhouettes a little)."""
    import cv2
    import numpy as np

    from pipeline.synth.raycast import RayCaster, intersect_local

    rob = truth.info["robot"]["demo"]
    D = np.asarray(demo.depth_m(0), dtype=np.float64)
    H, W = D.shape
    rc = RayCaster(truth.K, W, H)
    T_cw = np.linalg.inv(np.asarray(rob["T_wc"], dtype=np.float64))
    prims = truth.primitives("demo", 0)

    def hits(prim, d):  # ray depths (d_z = 1) of the camera rays d (k, 3) on one primitive
        T_cp = T_cw @ prim.T_wp
        R = T_cp[:3, :3]
        return intersect_local(prim.kind, prim.size, -R.T @ T_cp[:3, 3], d @ R)

    hand = np.zeros((H, W), dtype=bool)
    for prim in prims:
        rect = rc.screen_rect(prim, T_cw @ prim.T_wp) if prim.owner == "hand" else None
        if rect is not None:  # only the pixels the (small) hand primitive can cover
            u0, u1, v0, v1 = rect
            hand[v0:v1, u0:u1] |= np.isfinite(hits(prim, rc.dirs[v0:v1, u0:u1].reshape(-1, 3))).reshape(v1 - v0, u1 - u0)
    hand = cv2.dilate(hand.astype(np.uint8), np.ones((2 * grow + 1, 2 * grow + 1), np.uint8)) > 0
    z = D.copy()
    if hand.any():  # behind the demonstrator: the world as ray-cast
        d = rc.dirs[hand]
        t = np.full(len(d), np.inf)
        for prim in prims:
            if prim.owner != "hand":
                np.minimum(t, hits(prim, d), out=t)
        z[hand] = t
    ok = np.isfinite(z) & (z > 0.2) & (z < 3.0)
    P_c = rc.dirs[ok] * z[ok][:, None]
    T_bc = np.asarray(rob["T_bc"], dtype=np.float64)
    P_b = P_c @ T_bc[:3, :3].T + T_bc[:3, 3]
    P_b = P_b[P_b[:, 2] > 0.02]  # the floor is not an obstacle of the arm
    _, first = np.unique(np.floor(P_b / voxel).astype(np.int64), axis=0, return_index=True)
    return P_b[np.sort(first)]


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


def row_status(p, n: int) -> str:
    """What a plan that came back is: ``success`` only when every reference waypoint is executed
    and reached and nothing collides (a plan of ``ik`` or ``paper`` can come back colliding or
    with skipped waypoints; theirs is not a plan ``hrt1 plan`` would write)."""
    s2 = p.stage2
    if s2.status.value not in ("success", "max_iterations"):
        return s2.status.value  # unreachable / collision
    if s2.min_clearance < 0.0 or s2.min_self_distance < 0.0:
        return "collision"
    if p.method == "ik" and len(p.kept_indices) < n:  # ik executes the raw reference: skipped rows
        return "unreachable"
    return s2.status.value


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

    logging.getLogger("toppra").setLevel(logging.WARNING)
    logging.getLogger("pipeline.planning").setLevel(logging.WARNING)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    sizes = [int(s) for s in args.sizes.split(",")]
    rows = []
    synth = [t.strip() for t in (getattr(args, "synth", "") or "").split(",") if t.strip()]
    all_cases = [c + (0.0, 0, c[1] - 1) for c in cases(sizes, args.quick)]

    def _cases():
        yield from all_cases
        if not args.quick and synth:
            yield from synth_cases(synth, getattr(args, "synth_seed", 0), getattr(args, "synth_dir", None))

    for case, n, T_clean, T_in, pts, fixed, torso, grasp, release in _cases():
        robot = planning_robot(round(torso, 6))
        req = PlanRequest.build(T_in, points_b=pts, torso_lift=torso, grasp_index=grasp, release_index=release)
        for method in methods:
            if method == "paper" and n > args.paper_max:
                continue
            runs = []
            for _ in range(args.repeat):
                try:
                    p = plan(req, method=method, fixed_base=fixed, robot=robot)
                except NoSolutionFound as exc:
                    # no plan: a status and the time spent, never errors (nothing to score)
                    s2 = exc.details.get("result")
                    runs.append({"status": exc.status or "failed",
                                 "stage2_s": None if s2 is None else s2.stats.seconds})
                    continue
                m, within = evaluate(n, T_clean, p.stage2, robot, p.kept_indices, planar_T(*p.base))
                runs.append({"status": row_status(p, n), "stage1_s": p.seconds.get("stage1"),
                             "stage2_s": p.seconds.get("stage2"), "toppra_s": p.seconds.get("toppra"),
                             "e_trans_m": m.e_trans, "e_rot_rad": m.e_rot,
                             "max_vel_ratio": p.stage2.max_vel_ratio,
                             "min_clearance_m": None if not np.isfinite(p.stage2.min_clearance)
                             else p.stage2.min_clearance,
                             "reached_frac": within})
            bad = [r["status"] for r in runs if r["status"] != "success"]
            row = {"case": case, "waypoints": n, "method": method, "status": bad[0] if bad else "success"}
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
