"""Command line of the simulated Fetch: ``python -m robot_bridge.sim`` and ``hrt1 sim-robot``."""
from __future__ import annotations

import argparse
import sys


def _triple(text: str) -> tuple[float, float, float]:
    try:
        x, y, th = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,THETA (metres, metres, radians), got {text!r}") from None
    return x, y, th


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--prefix", default=None, help="robot key prefix (env HRT1_ROBOT_PREFIX, default fetch)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (repeatable; env HRT1_ZENOH_LISTEN; "
                        "default tcp/127.0.0.1:7447 when nothing is given to connect to)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. a router tcp/host:7447 (env HRT1_ZENOH_CONNECT)")
    p.add_argument("--mode", choices=["peer", "client"], default=None, help="zenoh mode (env HRT1_ZENOH_MODE)")
    p.add_argument("--scene", default=None, metavar="DIR",
                   help="a synthetic scene folder (`hrt1 synth`, the console's sample: with truth/): the robot "
                        "stands in its live placement with its objects, and the head camera sees them as the "
                        "live frames do (env HRT1_SIM_SCENE; overrides --task, --seed, --table-height, "
                        "--base-start)")
    p.add_argument("--task", default="box_on_plate", help="synthetic task whose objects stand on the table")
    p.add_argument("--seed", type=int, default=0, help="scene seed")
    p.add_argument("--camera-fps", type=float, default=10.0, help="head camera rate [Hz], 0 = off")
    p.add_argument("--odom-noise", type=float, default=0.01,
                   help="std of the multiplicative noise on measured base velocities (0 = exact odometry)")
    p.add_argument("--heartbeat-timeout", type=float, default=0.35, help="[s] stop when no heartbeat for this long")
    p.add_argument("--base-start", type=_triple, default=(0.0, 0.0, 0.0), metavar="X,Y,THETA",
                   help="start pose of the base in odom")
    p.add_argument("--table-height", type=float, default=0.72, help="[m]")
    p.add_argument("--clock-offset", type=float, default=0.0,
                   help="[s] added to every stamp the robot sends (simulates clock skew)")
    p.add_argument("--duration", type=float, default=0.0, help="[s] exit after this long (0 = run until stopped)")


def build(args):
    """(SimConfig, ZenohConfig) from parsed arguments and the environment."""
    import os

    from robot_bridge.session import DEFAULT_ROBOT_ENDPOINT, ZenohConfig
    from robot_bridge.sim.config import SimConfig

    zc = ZenohConfig.from_env(connect=args.connect, listen=args.listen, mode=args.mode)
    if not zc.listen and not zc.connect:
        zc = ZenohConfig(mode=zc.mode, listen=(DEFAULT_ROBOT_ENDPOINT,))
    prefix = args.prefix or os.environ.get("HRT1_ROBOT_PREFIX", "fetch")
    cfg = SimConfig(prefix=prefix, camera_fps=args.camera_fps, odom_noise=args.odom_noise,
                    heartbeat_timeout=args.heartbeat_timeout, task=args.task, scene_seed=args.seed,
                    table_height=args.table_height, base_start=tuple(args.base_start),
                    clock_offset=args.clock_offset)
    return cfg, zc


def run(args) -> int:
    import signal
    import threading
    import time

    from robot_bridge.sim.node import SimRobotNode

    # the camera thread must not hold up command callbacks for Python's default 5 ms slice
    sys.setswitchinterval(0.0005)
    cfg, zc = build(args)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    node = SimRobotNode(cfg, zc, scene=args.scene).start()
    # the imports (pinocchio, numpy, the renderer) leave many long-lived objects: frozen, a full
    # garbage collection does not walk them and stall the command callbacks
    import gc

    gc.collect()
    gc.freeze()
    where = f", scene {node.scene.root}" if node.scene is not None else ""
    print(f"sim-robot ready: prefix {cfg.prefix}, listen {list(zc.listen)}, connect {list(zc.connect)}{where}",
          flush=True)
    t_end = time.monotonic() + args.duration if args.duration > 0 else None
    try:
        while not stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            stop.wait(0.1)
    finally:
        node.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    import logging

    p = argparse.ArgumentParser(prog="python -m robot_bridge.sim", description="simulated Fetch on zenoh")
    p.add_argument("-v", "--verbose", action="store_true")
    add_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    return run(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
