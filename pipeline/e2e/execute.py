"""Driving the simulated Fetch through a trial, in simulated time.

The robot is :class:`robot_bridge.sim.fetch.SimFetch`, the state machine behind ``hrt1
sim-robot`` (same plan checks, servo, odometry noise, heartbeat and grasp rules), stepped here at
its control rate on a simulated clock instead of through zenoh in real time: a trial's ~30 s of
robot motion runs in about a second, and runs the same on a loaded machine. The console's
heartbeat is sent every step (a trial never loses it).

- :func:`drive_base`: the console's non-holonomic controller (:mod:`robot_bridge.base_control`)
  on the robot's *odometry*, to the Stage I pose given in the base frame at the start.
- :func:`execute_plan`: the Stage II plan cut at its gripper switches into rest-to-rest pieces
  (:func:`pipeline.planning.segments.gripper_pieces`, which the console uses too),
  each timed by TOPP-RA; the arm rests while the gripper closes or opens (``grasp_dwell``).
  Every control step records the true gripper pose in the world, the finger gap, which object
  is held, and every object's pose.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..geometry import invert, planar_T

SESSION = "e2e"


class SimClock:
    """Steps ``sim`` at its control rate with a heartbeat; ``record`` (optional) after each step."""

    def __init__(self, sim, rate: float):
        self.sim, self.dt, self.t = sim, 1.0 / float(rate), 0.0
        self.log: Log | None = None
        self.plans = 0  # plans sent: their ids count up (the robot refuses an out-of-order one)
        sim.on_heartbeat(SESSION, 0.0, 0.0)
        sim.step(0.0)

    def next_id(self, prefix: str = SESSION) -> str:
        self.plans += 1
        return f"{prefix}-{self.plans}"

    def tick(self) -> None:
        self.t += self.dt
        self.sim.on_heartbeat(SESSION, self.t, self.t)
        self.sim.step(self.t)
        if self.log is not None:
            self.log.add(self.t, self.sim)

    def run(self, seconds: float, until=None) -> bool:
        """Tick for ``seconds`` or until ``until()`` is true (returns whether it became true)."""
        end = self.t + seconds
        while self.t < end:
            if until is not None and until():
                return True
            self.tick()
        return until is not None and until()


@dataclasses.dataclass
class Log:
    """What happened, per control step (world frame)."""

    t: list = dataclasses.field(default_factory=list)
    T_we: list = dataclasses.field(default_factory=list)
    gap: list = dataclasses.field(default_factory=list)
    attached: list = dataclasses.field(default_factory=list)
    T_wo: dict = dataclasses.field(default_factory=dict)  # name -> list of (4, 4)

    def add(self, t: float, sim) -> None:
        self.t.append(t)
        self.T_we.append(sim.T_wb() @ sim.T_be())
        self.gap.append(sim.gap)
        self.attached.append(sim.attached)
        for n, o in sim.world.objects.items():
            self.T_wo.setdefault(n, []).append(o.T_wo.copy())

    def arrays(self) -> dict:
        return {"t": np.asarray(self.t), "T_we": np.asarray(self.T_we), "gap": np.asarray(self.gap),
                "attached": list(self.attached), "T_wo": {n: np.asarray(v) for n, v in self.T_wo.items()}}


@dataclasses.dataclass
class DriveResult:
    reached: bool
    seconds: float  # simulated
    T_new_old: np.ndarray  # (4, 4) the start base in the new base frame, from odometry
    T_wb_true: np.ndarray  # (4, 4) where the robot truly is
    odom_error_m: float  # ‖true - odometry‖ of the displacement [m]
    odom_error_rad: float


def drive_base(clock: SimClock, goal_b: tuple[float, float, float], timeout: float) -> DriveResult:
    """Drive to ``goal_b`` = (x, y, θ) in the base frame at the start, on odometry."""
    from robot_bridge.base_control import BaseController

    sim = clock.sim
    T_o_old = planar_T(*sim.odom)
    T_w_old = sim.T_wb()
    T_o_goal = T_o_old @ planar_T(*goal_b)
    goal = (float(T_o_goal[0, 3]), float(T_o_goal[1, 3]), float(np.arctan2(T_o_goal[1, 0], T_o_goal[0, 0])))
    ctl = BaseController(goal)
    period = 1.0 / ctl.cfg.rate
    t0 = clock.t
    next_cmd = clock.t
    while clock.t - t0 < timeout and not ctl.done:
        if clock.t >= next_cmd - 1e-9:
            v, w = ctl.update(tuple(sim.odom), period)
            sim.on_cmd_vel(v, w, clock.t)
            next_cmd += period
        clock.tick()
    sim.on_cmd_vel(0.0, 0.0, clock.t)
    clock.run(1.0, until=lambda: abs(sim.v) < 1e-4 and abs(sim.w) < 1e-4)
    T_o_new = planar_T(*sim.odom)
    T_new_old = invert(T_o_new) @ T_o_old
    T_true_new_old = invert(sim.T_wb()) @ T_w_old
    E = invert(T_true_new_old) @ T_new_old
    return DriveResult(bool(ctl.done), clock.t - t0, T_new_old, sim.T_wb(), float(np.linalg.norm(E[:2, 3])),
                       float(abs(np.arctan2(E[1, 0], E[0, 0]))))


@dataclasses.dataclass
class ExecResult:
    ok: bool
    reason: str
    waypoint_times: np.ndarray  # (T+1,) simulated time at which each plan waypoint was commanded
    seconds: float


def _piece(q: np.ndarray, vlim: np.ndarray, timing, s, limits):
    from ..planning import time_parameterize

    return time_parameterize(q, vlim, timing, s_waypoints=s, position_limits=limits)


def execute_plan(clock: SimClock, q_waypoints: np.ndarray, closed: np.ndarray, vlim: np.ndarray, *,
                 dwell: float, open_gap: float = 0.1, timing=None, plan_prefix: str = "e2e",
                 s_waypoints: np.ndarray | None = None, lead_in: np.ndarray | None = None) -> ExecResult:
    """Run the waypoints (T+1, 7) on the robot (module docstring); ``closed`` (T+1,) per waypoint.

    ``s_waypoints`` (T+1,): the path parameter of the waypoints, as the planner times them (its
    cumulative optimisation time: held poses of the demo are then not squeezed into a spline
    kink); default the joint-space distance."""
    from robot_bridge.plan import TrajectoryPlan

    from ..planning.segments import gripper_pieces

    sim = clock.sim
    arm = list(sim.model.arm_joints)
    cols = [sim._col[n] for n in arm]
    Q = np.asarray(q_waypoints, float)
    closed = np.asarray(closed, bool)
    t_start = clock.t
    # open the gripper at rest first
    sim.on_gripper(open_gap, clock.t)
    clock.run(1.5, until=lambda: abs(sim.gap - open_gap) < 1e-4)
    # pieces (pipeline.planning.segments): [current -> waypoint 0], then cut where the gripper
    # state changes: the arm arrives at rest at the switching waypoint, the gripper moves, then
    # the next piece starts
    pieces = gripper_pieces(Q, closed, s_waypoints, q_start=sim.q[cols], lead_in=lead_in)
    wp_times = np.full(len(Q), np.nan)
    for seq, piece in enumerate(pieces, 1):
        t0 = clock.t
        if piece.moves:
            timed = _piece(piece.q, vlim, timing, piece.s, (sim.model.arm_lower, sim.model.arm_upper))
            plan = TrajectoryPlan.from_timed(clock.next_id(plan_prefix), timed, arm)
            sim.on_trajectory(plan, clock.t)
            refused = [e for e in sim.drain_events() if e.state in ("refused", "duplicate")]
            if refused:
                return ExecResult(False, f"the robot refused piece {seq}: {refused[0].reason}", wp_times,
                                  clock.t - t_start)
            wt = np.asarray(timed.waypoint_times, float)
            for r, tw in zip(piece.rows, wt):
                if r >= 0 and np.isnan(wp_times[r]):
                    wp_times[r] = t0 + float(tw)
            done = clock.run(plan.duration + 5.0, until=lambda: sim.active is None)
            aborted = [e for e in sim.drain_events() if e.state == "aborted"]
            if aborted or not done:
                return ExecResult(False, f"piece {seq} was aborted: {aborted[0].reason if aborted else 'timeout'}",
                                  wp_times, clock.t - t_start)
        else:
            for r in piece.rows:
                if r >= 0 and np.isnan(wp_times[r]):
                    wp_times[r] = t0
        if piece.gripper_after is not None:
            sim.on_gripper(0.0 if piece.gripper_after else open_gap, clock.t)
            clock.run(dwell)
    return ExecResult(True, "", wp_times, clock.t - t_start)


def move_torso(clock: SimClock, torso: float) -> bool:
    """Raise or lower the torso to ``torso`` [m] with the arm held (a cosine profile at <= 0.07
    m/s, as the console moves it); False when the robot refuses or does not get there."""
    from robot_bridge.plan import TrajectoryPlan, torso_move

    sim = clock.sim
    arm = list(sim.model.arm_joints)
    names = arm + [sim.model.torso_joint]
    t0 = float(sim.q[sim._col[sim.model.torso_joint]])
    if abs(float(torso) - t0) < 0.005:
        return True
    t, q, qd = torso_move(sim.q[[sim._col[n] for n in arm]], t0, torso)
    sim.on_trajectory(TrajectoryPlan.from_arrays(clock.next_id(), names, t, q, qd), clock.t)
    if any(e.state in ("refused", "duplicate") for e in sim.drain_events()):
        return False
    done = clock.run(float(t[-1]) + 5.0, until=lambda: sim.active is None)
    return bool(done and abs(float(sim.q[sim._col[sim.model.torso_joint]]) - torso) < 0.005)
