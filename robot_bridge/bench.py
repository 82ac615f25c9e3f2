"""The bridge benchmark: a simulated Fetch in its own process, the console client, loopback zenoh.

Figures (all measured on the console side unless said otherwise):

- ``camera_fps``: complete 640x480 RGB + depth frames (colour, depth, camera_info and pose of one
  stamp) received per second over ``seconds``, while commands are being sent;
- ``command_latency_ms_p50`` / ``_p99``: publish (console wall clock, in the command's zenoh
  attachment) to receipt in the robot's subscriber callback (robot wall clock; same machine, so
  same clock), over ``n_commands`` gripper commands (the command QoS: reliable, blocking,
  real-time priority, express) sent at 100 Hz during the camera window;
- ``tracking_e_trans_m`` / ``tracking_e_rot_rad``: E_trans / E_rot (RMSE) of a 3 s seven-joint
  plan as executed and reported back by the robot, zero odometry noise;
- ``heartbeat_stop_s``: a console process executing a plan is killed (SIGKILL); time from the
  kill to the last change of the robot's joint_states.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from .client import ZenohRobot
from .recorder import JointStateRecorder
from .session import ZenohConfig
from .sim.process import ProbeConsole, SimRobotProcess
from .tracking import tracking_error

log = logging.getLogger(__name__)


def _swing(robot, seconds: float):
    from .probe_console import swing_plan

    return swing_plan(robot, robot.get_observation().q_arm, seconds, amplitude=0.3, n=301)


def _kill_console_stop_time(sim: SimRobotProcess, rec: JointStateRecorder) -> float:
    with ProbeConsole(sim.endpoint, sim.prefix, seconds=6.0) as probe:
        time.sleep(0.6)
        if not rec.moving():
            raise RuntimeError("the arm is not moving under the probe console's plan")
        t_kill = time.monotonic()
        probe.kill()
    time.sleep(1.0)
    last = rec.last_motion(t_kill)
    return 0.0 if last is None else last - t_kill


def run_bridge_bench(camera_fps: float = 15.0, seconds: float = 4.0, n_commands: int = 300,
                     prefix: str = "fetch") -> dict:
    """Run the benchmark (about 20 s) and return the figures (see the module docstring)."""
    out: dict = {}
    with SimRobotProcess("--odom-noise", "0", "--camera-fps", str(camera_fps), prefix=prefix) as sim:
        zc = ZenohConfig(connect=(sim.endpoint,))
        robot = ZenohRobot(prefix, zc)
        robot.connect(wait_for_robot=15.0)
        rec = JointStateRecorder(zc, prefix)
        try:
            # camera frames and command latency, together
            first = robot.wait_frame(timeout=10.0)
            if first is None:
                raise RuntimeError("no camera frame from the simulated robot within 10 s")
            n0, t0 = robot.frames_received, time.monotonic()
            period = 1.0 / 100.0
            t_next = time.monotonic()
            for _ in range(n_commands):
                robot.send_action({"gripper": 0.1})  # already open: no motion
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
            while time.monotonic() - t0 < seconds:
                time.sleep(0.02)
            frames = robot.frames_received - n0
            out["camera_fps"] = frames / (time.monotonic() - t0)
            time.sleep(0.2)
            stats = robot.stats(timeout=2.0) or {}
            lat = np.array(stats.get("latency_ms", {}).get("gripper_command", [])[-n_commands:])
            out["command_latency_ms_p50"] = float(np.percentile(lat, 50)) if len(lat) else float("nan")
            out["command_latency_ms_p99"] = float(np.percentile(lat, 99)) if len(lat) else float("nan")
            log.info("camera: %d frames in %.1f s; commands: %d latencies received", frames, seconds, len(lat))
            # tracking
            plan = _swing(robot, 3.0)
            res = robot.execute(plan, timeout=15.0)
            m = tracking_error(plan, res.executed, robot.model)
            out["tracking_e_trans_m"] = m.e_trans
            out["tracking_e_rot_rad"] = m.e_rot
            # heartbeat loss
            out["heartbeat_stop_s"] = _kill_console_stop_time(sim, rec)
        finally:
            rec.close()
            robot.disconnect()
    return out
