"""``hrt1 robot``: the project's Fetch model.

    hrt1 robot urdf                     print the URDF (primitive visuals, sphere collisions)
    hrt1 robot info [--json]            joints, limits, velocity limits, frames, spheres
    hrt1 robot fk --q a,b,c,d,e,f,g [--torso 0.1] [--head-pan 0] [--head-tilt 0.6] [--json]
                                        T_be (gripper_link) and T_bc (camera optical frame)
"""
from __future__ import annotations

import argparse
import json
import sys


def register(subparsers) -> None:
    parser = subparsers.add_parser("robot", help="the project's Fetch robot model (URDF, FK)",
                                   description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="robot_cmd", metavar="CMD", required=True)

    p = sub.add_parser("urdf", help="print the Fetch URDF to stdout")
    p.set_defaults(func=run, robot_cmd="urdf")

    p = sub.add_parser("info", help="joints, limits, velocity limits, frames")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run, robot_cmd="info")

    p = sub.add_parser("fk", help="T_be of gripper_link and T_bc of the head camera")
    p.add_argument("--q", required=True, help="7 arm angles [rad], comma separated, DESIGN.md §3 order")
    p.add_argument("--torso", type=float, default=0.0, help="torso lift [m] (default 0)")
    p.add_argument("--head-pan", type=float, default=None, help="head pan [rad] (default: neutral)")
    p.add_argument("--head-tilt", type=float, default=None, help="head tilt [rad] (default: neutral)")
    p.add_argument("--json", action="store_true", help="print JSON instead of matrices")
    p.set_defaults(func=run, robot_cmd="fk")
    parser.set_defaults(func=run)


def _info(as_json: bool) -> int:
    from pipeline.robot.collision import LINK_SPHERES, SELF_COLLISION_PAIRS
    from pipeline.robot.model import GRIPPER_MAX_OPENING, GRIPPER_PAD_CENTER_E, FetchModel

    robot = FetchModel.default()
    d = robot.description
    joints = []
    for name in robot.joint_names:
        j = d.joint(name)
        joints.append({
            "name": name, "type": j.type, "parent": j.parent, "child": j.child,
            "axis": list(j.axis), "urdf_lower": j.lower, "urdf_upper": j.upper,
            "lower": robot.lower[name], "upper": robot.upper[name],
            "velocity": robot.velocity_limit[name], "effort": robot.effort_limit[name],
        })
    info = {
        "robot": d.name, "base_frame": "base_link", "ee_frame": "gripper_link",
        "camera_frame": "head_camera_rgb_optical_frame",
        "arm_joints": list(robot.arm_joints), "joints": joints,
        "neutral_config": robot.neutral_config(), "frames": list(robot.link_names),
        "gripper_pad_center_e": GRIPPER_PAD_CENTER_E.tolist(),
        "gripper_max_opening": GRIPPER_MAX_OPENING,
        "collision_spheres": {k: len(v) for k, v in LINK_SPHERES.items()},
        "self_collision_pairs": [list(p) for p in SELF_COLLISION_PAIRS],
    }
    if as_json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{d.name}: {len(joints)} actuated joints, {len(robot.link_names)} links, base {info['base_frame']}")
    print(f"{'joint':24s} {'type':10s} {'lower':>9s} {'upper':>9s} {'vel':>7s} {'effort':>8s}")
    for j in joints:
        note = "  (planning bounds; URDF: continuous)" if j["type"] == "continuous" else ""
        print(f"{j['name']:24s} {j['type']:10s} {j['lower']:9.4f} {j['upper']:9.4f} "
              f"{j['velocity']:7.3f} {j['effort']:8.2f}{note}")
    print("frames: " + ", ".join(info["frames"]))
    print(f"gripper pad centre (gripper_link): {info['gripper_pad_center_e']}, "
          f"max opening {GRIPPER_MAX_OPENING} m")
    print(f"collision spheres: {sum(info['collision_spheres'].values())} on "
          f"{len(info['collision_spheres'])} links; {len(SELF_COLLISION_PAIRS)} self-collision pairs")
    return 0


def _fk(args) -> int:
    import numpy as np

    from pipeline.errors import InputError
    from pipeline.geometry import rot_to_quat
    from pipeline.robot.model import FetchModel

    try:
        q = [float(v) for v in args.q.split(",")]
    except ValueError:
        raise InputError(f"--q: expected 7 comma-separated numbers, got {args.q!r}") from None
    if len(q) != 7:
        raise InputError(f"--q: expected 7 arm angles, got {len(q)}")
    robot = FetchModel.default()
    config = robot.arm_config(q, args.torso)
    if args.head_pan is not None:
        config["head_pan_joint"] = args.head_pan
    if args.head_tilt is not None:
        config["head_tilt_joint"] = args.head_tilt
    T_be = robot.fk(config, "gripper_link")
    T_bc = robot.fk(config, "head_camera_rgb_optical_frame")
    if args.json:
        out = {"config": config}
        for key, T in (("T_be", T_be), ("T_bc", T_bc)):
            out[key] = T.tolist()
            out[key + "_quat_xyzw"] = rot_to_quat(T[:3, :3], "xyzw").tolist()
        print(json.dumps(out, indent=2))
        return 0
    with np.printoptions(precision=6, suppress=True):
        print("T_be (gripper_link in base_link):")
        print(T_be)
        print("T_bc (head_camera_rgb_optical_frame in base_link):")
        print(T_bc)
    return 0


def run(args) -> int:
    cmd = getattr(args, "robot_cmd", None)
    if cmd == "urdf":
        from pipeline.robot.urdf import fetch_urdf

        sys.stdout.write(fetch_urdf())
        return 0
    if cmd == "info":
        return _info(args.json)
    if cmd == "fk":
        return _fk(args)
    print("usage: hrt1 robot {urdf,info,fk} ...", file=sys.stderr)
    return 2
