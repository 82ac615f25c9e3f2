"""``hrt1 sim-robot``: a simulated Fetch speaking the robot bridge's keys over zenoh.

The arguments and the run loop live in :mod:`robot_bridge.sim.cli` (also ``python -m
robot_bridge.sim``); this module only registers the verb.
"""
from __future__ import annotations


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sim-robot",
        help="run a simulated Fetch (zenoh peer, ROS 2 messages in CDR)",
        description="A simulated Fetch on the robot bridge's key space: executes joint trajectories at "
        "100 Hz, drives a differential base with odometry noise, renders its head camera's RGB-D of a "
        "synthetic table scene, grasps objects kinematically, stops on a lost heartbeat or e-stop. "
        "See the README's 'Robot bridge' section for the keys.",
    )
    from robot_bridge.sim.cli import add_arguments, run

    add_arguments(p)
    p.set_defaults(func=run)


