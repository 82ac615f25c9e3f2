"""``hrt1 transfer-live DEMO LIVE --out REF.npz``: the demo gripper trajectory, moved to the live scene.

1. Aligns the manipulated object of the demo's meta.json (and the secondary one, if any) from
   the demo to the live frames (as ``hrt1 align``).
2. Reads the demo gripper trajectory T_ce,i of ``hrt1 transfer`` (``DEMO/out/transfer``).
3. One object: T_ce,i^exe = ΔT · T_ce,i; two: the Gaussian SLERP blend of both objects'
   transfers (σ = T/4: early waypoints follow the manipulated object, late ones the secondary).
   The trajectory starts at the grasp pose.
4. T_be,i = T_bc^live · T_ce,i^exe with the live reference camera's pose, written to REF.npz in
   the format ``hrt1 plan`` reads (T_be, grasp_index, release_index; plus T_ce, width, frames,
   blend_weight, objects, T_delta, score, flagged) and REF.json (a summary).

A pose that failed gives no trajectory (exit status 1, one error line per object). Flagged poses
are written, listed first, and must be checked by the operator before the plan runs.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .align import Aligner, add_alignment_arguments


def register(subparsers) -> None:
    p = subparsers.add_parser("transfer-live", help="the demo gripper trajectory moved to the live scene (REF.npz for 'hrt1 plan')",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("demo", type=Path, help="demo folder (after 'hrt1 transfer')")
    p.add_argument("live", type=Path, help="live folder")
    p.add_argument("--out", type=Path, required=True, help="REF.npz to write")
    p.add_argument("--transfer-key", help="which out/transfer/<key> of the demo (default: the latest)")
    p.add_argument("--single", action="store_true", help="single-object transfer even when there is a secondary object")
    p.add_argument("--torso", type=float, help="torso_lift [m] of the live robot, stored in REF.npz")
    add_alignment_arguments(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from pipeline.align import AlignmentError, transfer_live
    from pipeline.demo_store import write_json_atomic, write_npz_atomic
    from pipeline.errors import InputError
    from pipeline.grasp.io import read_transfer

    aligner = Aligner(args)
    meta = aligner.demo.meta
    manipulated, secondary = meta.manipulated, None if args.single else meta.secondary
    if not manipulated:
        aligner.close()
        raise InputError(f"{args.demo}/meta.json names no manipulated object (objects.manipulated)")
    tr = read_transfer(args.demo, args.transfer_key)
    rows, errors = {}, {}
    try:
        for name in [manipulated] + ([secondary] if secondary else []):
            try:
                rows[name] = aligner.align(name)
            except AlignmentError as exc:
                errors[name] = exc
    finally:
        aligner.close()
    if errors:
        for name, exc in errors.items():
            print(f"hrt1 transfer-live: error: {exc}", file=sys.stderr)
        if args.json:
            print(json.dumps({"ok": False, "errors": {k: {"reason": e.reason.value, "message": e.message}
                                                      for k, e in errors.items()}}))
        print("hrt1 transfer-live: no trajectory written (a pose failed)", file=sys.stderr)
        return 1
    grasp = int(tr["grasp_frame"]) if int(tr.get("grasp_frame", -1)) >= 0 else meta.grasp_frame
    release = int(tr["release_frame"]) if int(tr.get("release_frame", -1)) >= 0 else meta.release_frame
    T_bc_live = np.asarray(rows[manipulated]["T_bc_live"])
    traj = transfer_live({k: r["_result"] for k, r in rows.items()}, tr["T_ce"], tr["width"], tr["ok"], T_bc_live,
                         grasp, release, manipulated, secondary)
    arrays = traj.npz_arrays()
    if args.torso is not None:
        arrays["torso_lift"] = np.float64(args.torso)
    else:  # the torso the live camera pose was taken at (a fit of the head's kinematics to T_bc)
        from pipeline.planning.reference import torso_from_camera

        fit = torso_from_camera(T_bc_live)
        if fit[3] < 2e-3 and fit[4] < 1e-2:
            arrays["torso_lift"] = np.float64(fit[0])
    write_npz_atomic(args.out, **arrays)
    summary = {
        "ok": True, "out": str(args.out), "poses": len(traj.T_be), "grasp_index": traj.grasp_index,
        "release_index": traj.release_index, "mode": "dual" if secondary else "single",
        "flagged": list(traj.flagged),
        "objects": [{k: v for k, v in rows[n].items() if k not in ("_result", "T_bc_live")}
                    for n in sorted(rows, key=lambda n: (not rows[n]["flagged"], n))],
    }
    write_json_atomic(Path(args.out).with_suffix(".json"), summary)
    if args.json:
        print(json.dumps(summary))
        return 0
    for o in summary["objects"]:
        tag = "FLAGGED: check this pose before planning" if o["flagged"] else "ok"
        print(f"{o['object']}: score {o['score']:.3f} ({tag}), {o['time_s']:.2f} s")
    print(f"wrote {args.out}: {len(traj.T_be)} poses ({summary['mode']} object), grasp row {traj.grasp_index}, "
          f"release row {traj.release_index}")
    return 0
