"""``hrt1 plan REF.npz --out PLAN.json [--fixed-base] [--method hrt1|ik|paper]``.

REF.npz: ``T_be`` (T, 4, 4) reference gripper poses in the current base frame; optional
``points_b`` (P, 3), ``q_start`` (7,), ``torso_lift`` [m], ``grasp_index``, ``release_index``,
``frames`` (T,) the frame number of each row (``hrt1 transfer-live`` writes it; rows of a sparse
reference are that many 0.1 s frames apart) and ``T_ce`` (without ``torso_lift``, the torso is
inferred from the camera pose T_be · T_ce⁻¹ the reference was built with).
A plan that cannot be found exits non-zero with the reason; nothing is written then.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("plan", help="plan a robot trajectory that tracks a reference (REF.npz)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ref", type=Path, help="REF.npz with T_be and optional points_b, q_start, ...")
    p.add_argument("--out", type=Path, required=True, help="PLAN.json to write")
    p.add_argument("--fixed-base", action="store_true", help="skip Stage I (the base stays where it is)")
    p.add_argument("--method", choices=("hrt1", "ik", "paper"), default="hrt1",
                   help="hrt1 (ours), ik (DITTO-style per-waypoint IK), paper (CasADi+Ipopt)")
    p.set_defaults(func=run)


def run(args) -> int:
    from pipeline.errors import InputError
    from pipeline.planning import PlanRequest, plan, planning_robot

    if args.out.suffix.lower() != ".json":
        raise InputError(f"--out {args.out}: expected a .json file name")
    if not args.out.parent.exists():
        raise InputError(f"--out {args.out}: folder {args.out.parent} does not exist")
    robot = planning_robot(0.0)
    req = PlanRequest.from_npz(args.ref, lower=robot.lower, upper=robot.upper)
    result = plan(req, method=args.method, fixed_base=args.fixed_base)
    data = result.to_json()
    fd, tmp = tempfile.mkstemp(dir=args.out.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f)
    os.replace(tmp, args.out)
    m = result.metrics
    print(f"plan: {args.method}, torso {req.torso_lift:.3f} m, {len(result.kept_indices)} waypoints kept of {len(req.T_be)}, "
          f"E_trans {m.e_trans * 1000:.2f} mm, E_rot {m.e_rot:.4f} rad, "
          f"duration {result.timed.duration:.2f} s -> {args.out}")
    return 0
