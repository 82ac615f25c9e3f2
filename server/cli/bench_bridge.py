"""``hrt1 bench bridge``: the robot bridge benchmark (see :mod:`robot_bridge.bench`).

``add_arguments(parser)`` adds its options to the ``bench bridge`` parser; ``run_bench_bridge(args)``
starts its own simulated robot on loopback and returns
``{"camera_fps", "command_latency_ms_p50", "command_latency_ms_p99", "tracking_e_trans_m",
"tracking_e_rot_rad", "heartbeat_stop_s"}``; the ``bench`` verb prints it (``--json``).
"""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--camera-fps", type=float, default=15.0,
                        help="rate the simulated robot renders its head camera at [Hz]")
    parser.add_argument("--seconds", type=float, default=4.0, help="camera measurement window [s]")
    parser.add_argument("--commands", type=int, default=300, help="commands for the latency figures")
    parser.add_argument("--prefix", default="fetch", help="robot key prefix of the simulated robot")


def run_bench_bridge(args) -> dict:
    import sys

    from robot_bridge.bench import run_bridge_bench

    # the console's zenoh callbacks should not wait out Python's default 5 ms thread slice
    sys.setswitchinterval(0.0005)
    return run_bridge_bench(camera_fps=getattr(args, "camera_fps", 15.0), seconds=getattr(args, "seconds", 4.0),
                            n_commands=getattr(args, "commands", 300), prefix=getattr(args, "prefix", "fetch"))


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - for running it alone
    import json

    p = argparse.ArgumentParser(prog="python -m server.cli.bench_bridge")
    add_arguments(p)
    print(json.dumps(run_bench_bridge(p.parse_args(argv)), indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
