"""A minimal console process: connect, send one slow plan, report, then idle until killed.

``python -m robot_bridge.probe_console --connect tcp/127.0.0.1:7447 --seconds 8`` sends a smooth
plan (a few joints swing and come back) from the robot's current arm configuration and prints
``EXECUTING <plan id>`` once the robot reports it running. Tests and ``hrt1 bench bridge`` kill
this process to check that the robot stops without its console. It exits by itself after
``--max-seconds``.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def swing_plan(robot, q0: np.ndarray, seconds: float, amplitude: float = 0.25, n: int = 200):
    """Plan from ``q0``: joints 1, 3, 5 out by ``amplitude`` [rad] and back, at rest at both ends."""
    t = np.linspace(0.0, seconds, n)
    s = 0.5 * (1 - np.cos(2 * np.pi * t / seconds))
    sd = np.pi / seconds * np.sin(2 * np.pi * t / seconds)
    d = np.zeros(7)
    d[[1, 3, 5]] = amplitude * np.array([-1.0, 1.0, -1.0])
    lo, hi = robot.model.arm_lower, robot.model.arm_upper
    d = np.where(q0 + d > hi - 0.05, -d, d)
    d = np.where(q0 + d < lo + 0.05, -d, d)
    return robot.new_plan(t, q0 + s[:, None] * d, sd[:, None] * d)


def main(argv: list[str] | None = None) -> int:
    from .client import ZenohRobot
    from .errors import RobotNotAnsweringError
    from .session import ZenohConfig

    p = argparse.ArgumentParser(prog="python -m robot_bridge.probe_console")
    p.add_argument("--connect", action="append", required=True)
    p.add_argument("--prefix", default="fetch")
    p.add_argument("--seconds", type=float, default=8.0, help="plan duration [s]")
    p.add_argument("--max-seconds", type=float, default=60.0, help="exit after this long")
    a = p.parse_args(argv)
    robot = ZenohRobot(a.prefix, ZenohConfig(connect=tuple(a.connect)))
    robot.connect(wait_for_robot=10.0)
    # the robot's status can arrive before its first joint_states (separate keys): wait for both
    deadline = time.monotonic() + 10.0
    while True:
        try:
            obs = robot.get_observation()
            break
        except RobotNotAnsweringError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    h = robot.send_plan(swing_plan(robot, obs.q_arm, a.seconds))
    state = h.wait_ack(3.0)
    if state not in ("accepted", "executing"):
        print(f"REFUSED {h.plan_id} {state} {h.reason}", flush=True)
        robot.disconnect()
        return 1
    print(f"EXECUTING {h.plan_id}", flush=True)
    t_end = time.monotonic() + a.max_seconds
    while time.monotonic() < t_end:
        time.sleep(0.1)
    robot.disconnect()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
