"""The simulated Fetch as a plain state machine, stepped with explicit times (no I/O, no threads).

:class:`SimFetch` holds the joints (the project's :class:`~pipeline.robot.model.FetchModel`),
the differential base (true pose and noisy odometry), the gripper and the world's objects. The
zenoh node (:mod:`robot_bridge.sim.node`) feeds it decoded commands with their receive time and
calls :meth:`SimFetch.step` at the control rate; everything it must publish about plans comes
back as :class:`PlanEvent` objects from :meth:`SimFetch.drain_events`.

Safety rules, all checked here:

- nothing moves without a live heartbeat (one within ``heartbeat_timeout``); when it goes
  missing the base stops at once and a running plan is aborted with the arm held where it is;
- the e-stop latches: everything stops and stays stopped, plans and cmd_vel are refused, until
  a clear (``estop = false``) arrives; an aborted plan never resumes;
- a plan is checked before it moves anything (:func:`robot_bridge.plan.check_plan`); a duplicate
  id, an out-of-order sequence number, a plan while another runs, or a plan from a session
  without a live heartbeat is refused with the reason.

A held object follows the gripper rigidly but is never pushed through the surface under it: it
slips up in the fingers instead (:meth:`SimFetch._carry`).

Arm execution: the reference is the plan interpolated at the elapsed time (cubic Hermite); the
joints follow it like a position servo with velocity feed-forward (an error left by the last tick
decays as ``exp(-k dt)``), their velocity clipped to the joint limits, at the control rate.
"""
from __future__ import annotations

import collections
import dataclasses
import logging
import math

import numpy as np

from pipeline.geometry import invert, planar_T

from ..plan import JointLimits, PlanCheckConfig, TrajectoryPlan, check_plan, parse_plan_id
from .config import SimConfig
from .scene import SimWorld

log = logging.getLogger(__name__)

MAX_GAP = 0.1  # [m] finger gap fully open


@dataclasses.dataclass
class PlanEvent:
    plan_id: str
    state: str  # accepted | refused | duplicate | executing | succeeded | aborted
    reason: str = ""
    progress: float = 0.0
    checksum: str = ""
    received_wall: float = 0.0
    executed: dict | None = None  # at the end: {"t", "q", "qd", "joint_names"}


@dataclasses.dataclass
class _Active:
    plan: TrajectoryPlan  # with the start knot
    plan_id: str
    checksum: str
    t0: float  # [s] monotonic start
    idx: np.ndarray  # columns of the plan's joints in SimFetch.names
    t: list = dataclasses.field(default_factory=list)
    q: list = dataclasses.field(default_factory=list)
    qd: list = dataclasses.field(default_factory=list)
    last_progress: float = -1.0
    err: np.ndarray | None = None  # q - q_ref after the last tick
    session: str | None = None  # console session whose heartbeat keeps the plan running


class SimFetch:
    def __init__(self, cfg: SimConfig, model=None, world: SimWorld | None = None):
        if model is None:
            from pipeline.robot.model import FetchModel

            model = FetchModel.default()
        self.cfg = cfg
        self.model = model
        self.world = world
        self.names: tuple[str, ...] = tuple(model.joint_names)
        self._col = {n: i for i, n in enumerate(self.names)}
        neutral = model.neutral_config()
        self.q = np.array([neutral.get(n, 0.0) for n in self.names], np.float64)
        self.qd = np.zeros(len(self.names))
        self.limits = JointLimits.from_model(model)
        arm = tuple(model.arm_joints)
        self.check_cfg = PlanCheckConfig(allowed_joints=arm + (model.torso_joint,), required_joints=arm,
                                         start_tol=cfg.start_tol, velocity_tol=cfg.velocity_tol)
        self._vmax = np.array([self.limits.velocity[n] for n in self.names])
        self._lo = np.array([self.limits.lower[n] for n in self.names])
        self._hi = np.array([self.limits.upper[n] for n in self.names])
        self._fingers = [self._col[n] for n in self.names if "finger" in n]
        self.gap = 2.0 * float(self.q[self._fingers[0]]) if self._fingers else MAX_GAP
        self.gap_target = self.gap
        self.attached: str | None = None
        self.T_eo: np.ndarray | None = None
        # base: true pose and odometry, velocities
        x, y, th = cfg.base_start
        self.base = np.array([x, y, th], np.float64)
        self.odom = self.base.copy()
        self.v = self.w = 0.0
        self.v_cmd = self.w_cmd = 0.0
        self.last_cmd_vel: float | None = None
        self._rng = np.random.default_rng(cfg.odom_seed)
        # safety
        self.estop = False
        self.hb_last: float | None = None
        self.hb: dict[str, float] = {}  # session -> monotonic time of its last heartbeat
        self.hb_session = ""
        self.hb_stamp = 0.0
        self.hb_gap_max = 0.0  # [s] longest time between two heartbeats of one session
        self.stop_reason = ""
        # plans
        self.active: _Active | None = None
        self.seen: collections.OrderedDict[str, str] = collections.OrderedDict()
        self.last_seq: dict[str, int] = {}
        self.last_plan_id = ""
        self.last_plan_state = ""
        self.events: list[PlanEvent] = []
        self.counters = collections.Counter()
        self.now: float | None = None

    # ------------------------------------------------------------------ queries

    def heartbeat_ok(self, now: float, session: str | None = None) -> bool:
        """A heartbeat within the timeout: from ``session``, or from any console when None."""
        last = self.hb_last if session is None else self.hb.get(session)
        return last is not None and now - last <= self.cfg.heartbeat_timeout

    def joint_dict(self) -> dict[str, float]:
        return dict(zip(self.names, self.q.tolist()))

    def mode(self, now: float) -> str:
        if self.estop:
            return "estop"
        if not self.heartbeat_ok(now):
            return "no_console"
        if self.active is not None:
            return "executing"
        if abs(self.v) > 1e-6 or abs(self.w) > 1e-6:
            return "driving"
        return "idle"

    def T_wb(self) -> np.ndarray:
        return planar_T(*self.base)

    def T_be(self) -> np.ndarray:
        arm = [self.q[self._col[n]] for n in self.model.arm_joints]
        return self.model.arm_fk(np.array(arm), float(self.q[self._col[self.model.torso_joint]]))

    def T_bc(self) -> np.ndarray:
        c = self._col
        return self.model.camera_pose(float(self.q[c[self.model.torso_joint]]),
                                      float(self.q[c["head_pan_joint"]]), float(self.q[c["head_tilt_joint"]]))

    def drain_events(self) -> list[PlanEvent]:
        ev, self.events = self.events, []
        return ev

    # ------------------------------------------------------------------ commands

    def on_heartbeat(self, session: str, stamp: float, now: float) -> None:
        if session != self.hb_session:
            log.info("heartbeat from console session %r", session)
        prev = self.hb.get(session)
        if prev is not None:  # how regular the console's heartbeat is (stats: a starved console shows here)
            self.hb_gap_max = max(self.hb_gap_max, now - prev)
            if now - prev > self.cfg.heartbeat_timeout:
                self.counters["heartbeat_gaps"] += 1
        self.hb_last, self.hb_session, self.hb_stamp = now, session, stamp
        self.hb[session] = now
        if len(self.hb) > 64:  # forget the stalest sessions
            for s in sorted(self.hb, key=self.hb.get)[:-32]:
                del self.hb[s]

    def on_estop(self, engaged: bool, now: float) -> None:
        if engaged:
            if not self.estop:
                log.warning("e-stop engaged")
            self.estop = True
            self._halt("e-stop engaged", now)
        elif self.estop:
            log.info("e-stop cleared")
            self.estop = False
            self.stop_reason = ""

    def on_cmd_vel(self, v: float, w: float, now: float) -> None:
        if self.estop or not self.heartbeat_ok(now):
            self.counters["cmd_vel_refused"] += 1
            return
        self.v_cmd = float(np.clip(v, -self.cfg.max_linear, self.cfg.max_linear))
        self.w_cmd = float(np.clip(w, -self.cfg.max_angular, self.cfg.max_angular))
        self.last_cmd_vel = now

    def on_gripper(self, position: float, now: float) -> None:
        if self.estop or not self.heartbeat_ok(now):
            self.counters["gripper_refused"] += 1
            return
        self.gap_target = float(np.clip(position, 0.0, MAX_GAP))

    def on_trajectory(self, plan: TrajectoryPlan, now: float, received_wall: float = 0.0) -> None:
        """A received JointTrajectory (no points = stop the arm and hold)."""
        if len(plan.t) == 0:
            if self.active is not None:
                self._finish("aborted", "stopped by the console (empty trajectory)")
            return
        pid, ck = plan.plan_id, plan.checksum

        def refuse(reason: str, state: str = "refused") -> None:
            self.counters["plans_" + state] += 1
            log.warning("plan %s %s: %s", pid or "<no id>", state, reason)
            self.events.append(PlanEvent(pid, state, reason, checksum=ck, received_wall=received_wall))
            if state == "refused":
                self._remember(pid, "refused")

        if pid in self.seen:
            return refuse(f"duplicate plan id {pid} (already {self.seen[pid]}); ignored", "duplicate")
        if not pid:
            return refuse("plan has no id (header.frame_id must be '<session>-<seq>@<checksum>')")
        if self.estop:
            return refuse("e-stop is latched; clear it before sending a plan")
        if not self.heartbeat_ok(now):
            return refuse("no live heartbeat from the console")
        parsed = parse_plan_id(pid)
        if parsed is not None:
            session, seq = parsed
            if not self.heartbeat_ok(now, session):
                return refuse(f"no live heartbeat from console session {session!r} that sent the plan")
            last = self.last_seq.get(session)
            if last is not None and seq <= last:
                return refuse(f"out of order: sequence {seq} after {last} from session {session!r}")
            self.last_seq[session] = seq
        if self.active is not None:
            return refuse(f"busy: plan {self.active.plan_id} is executing; stop it first")
        reason = check_plan(plan, self.limits, self.joint_dict(), self.check_cfg)
        if reason:
            return refuse(reason)
        idx = np.array([self._col[n] for n in plan.joint_names])
        full = plan.with_start(self.q[idx].copy())
        self.active = _Active(full, pid, ck, now, idx, err=np.zeros(len(idx)),
                              session=parsed[0] if parsed else None)
        self.active.t.append(0.0)
        self.active.q.append(self.q[idx].copy())
        self.active.qd.append(np.zeros(len(idx)))
        self._remember(pid, "accepted")
        self.counters["plans_accepted"] += 1
        self.last_plan_id, self.last_plan_state = pid, "accepted"
        log.info("plan %s accepted: %d points, %.2f s", pid, len(plan.t), plan.duration)
        self.events.append(PlanEvent(pid, "accepted", checksum=ck, received_wall=received_wall))

    def _remember(self, pid: str, state: str) -> None:
        if not pid:
            return
        self.seen[pid] = state
        self.seen.move_to_end(pid)
        while len(self.seen) > 10000:
            self.seen.popitem(last=False)

    # ------------------------------------------------------------------ stepping

    def _halt(self, reason: str, now: float) -> None:
        """Stop now: base at rest, arm held where it is, any plan aborted."""
        self.v = self.w = self.v_cmd = self.w_cmd = 0.0
        self.qd[:] = 0.0
        self.gap_target = self.gap
        self.stop_reason = reason
        if self.active is not None:
            self._finish("aborted", reason)

    def _finish(self, state: str, reason: str = "") -> None:
        a = self.active
        self.active = None
        self.qd[:] = 0.0
        executed = {"joint_names": [self.names[i] for i in a.idx], "t": np.array(a.t),
                    "q": np.array(a.q), "qd": np.array(a.qd)}
        self._remember(a.plan_id, state)
        self.last_plan_id, self.last_plan_state = a.plan_id, state
        self.counters["plans_" + state] += 1
        (log.info if state == "succeeded" else log.warning)("plan %s %s%s", a.plan_id, state,
                                                            f": {reason}" if reason else "")
        self.events.append(PlanEvent(a.plan_id, state, reason, 1.0 if state == "succeeded" else
                                     a.last_progress, a.checksum, executed=executed))

    def step(self, now: float) -> None:
        if self.now is None:
            self.now = now
            return
        dt = now - self.now
        self.now = now
        if dt <= 0:
            return
        dt = min(dt, 0.1)  # a stalled process must not jump
        hb_ok = self.heartbeat_ok(now)
        if not hb_ok and (self.active is not None or self.v or self.w or self.v_cmd or self.w_cmd):
            age = "never received" if self.hb_last is None else f"none for {now - self.hb_last:.2f} s"
            self._halt(f"heartbeat lost ({age})", now)
        elif self.active is not None and not self.heartbeat_ok(now, self.active.session):
            last = self.hb.get(self.active.session)
            age = "never received" if last is None else f"none for {now - last:.2f} s"
            self._halt(f"heartbeat of console session {self.active.session!r} lost ({age})", now)
        self._step_arm(now, dt)
        self._step_base(now, dt, hb_ok)
        self._step_gripper(dt)

    def _step_arm(self, now: float, dt: float) -> None:
        a = self.active
        if a is None:
            self.qd[:] = 0.0
            return
        te = now - a.t0
        q_ref, qd_ref = a.plan.sample(te)
        q_ref, qd_ref = q_ref[0], qd_ref[0]
        idx = a.idx
        q = self.q[idx]
        vmax = self._vmax[idx]
        # the reference moves exactly; the tracking error left from the last tick decays as
        # exp(-k dt) (a servo with velocity feed-forward), and the joints never exceed their limits
        q_target = q_ref + math.exp(-self.cfg.servo_gain * dt) * a.err
        qd = np.clip((q_target - q) / dt, -vmax, vmax)
        q_new = np.clip(q + qd * dt, self._lo[idx], self._hi[idx])
        a.err = q_new - q_ref
        self.qd[:] = 0.0
        self.qd[idx] = (q_new - q) / dt
        self.q[idx] = q_new
        a.t.append(te)
        a.q.append(q_new.copy())
        a.qd.append(self.qd[idx].copy())
        dur = a.plan.duration
        a.last_progress = float(min(1.0, te / dur)) if dur > 0 else 1.0
        if te >= dur and (np.max(np.abs(q_new - a.plan.q[-1])) < 1e-4 or te > dur + 1.0):
            self._finish("succeeded")

    def _step_base(self, now: float, dt: float, hb_ok: bool) -> None:
        c = self.cfg
        if self.estop or not hb_ok:
            self.v = self.w = 0.0
        else:
            if self.last_cmd_vel is None or now - self.last_cmd_vel > c.cmd_vel_timeout:
                self.v_cmd = self.w_cmd = 0.0
            self.v += float(np.clip(self.v_cmd - self.v, -c.max_linear_acc * dt, c.max_linear_acc * dt))
            self.w += float(np.clip(self.w_cmd - self.w, -c.max_angular_acc * dt, c.max_angular_acc * dt))
        if self.v == 0.0 and self.w == 0.0:
            return
        T_wb_before = self.T_wb()
        self.base = _unicycle(self.base, self.v, self.w, dt)
        bv, bw = c.odom_bias
        if c.odom_noise > 0:
            n = self._rng.normal(0.0, c.odom_noise, 2)
            self.odom = _unicycle(self.odom, self.v * (1 + bv + n[0]), self.w * (1 + bw + n[1]), dt)
        else:
            self.odom = _unicycle(self.odom, self.v * (1 + bv), self.w * (1 + bw), dt)
        if self.attached is not None and self.world is not None:  # carried along with the base
            o = self.world.objects[self.attached]
            o.T_wo = self.T_wb() @ invert(T_wb_before) @ o.T_wo

    def _step_gripper(self, dt: float) -> None:
        step = self.cfg.gripper_speed * dt
        target = self.gap_target
        world = self.world
        if self.attached is not None and world is not None:
            o = world.objects[self.attached]
            if target > o.grasp_width + 0.004:  # opening: release
                self._release()
            else:
                target = max(target, o.grasp_width)  # the fingers rest on the object
        elif world is not None and target < self.gap:
            cand = self._grasp_candidate()
            if cand is not None and self.gap - step <= cand.grasp_width <= self.gap + 1e-9:
                self.gap = cand.grasp_width
                self._attach(cand)
                target = self.gap
        self.gap += float(np.clip(target - self.gap, -step, step))
        for i in self._fingers:
            self.q[i] = 0.5 * self.gap
        if self.attached is not None and world is not None:
            self._carry()

    def _carry(self) -> None:
        """The held object follows the gripper rigidly, except that it is not pushed through the
        surface under it: pressed onto it, it slips up in the fingers (a friction grip gives way;
        the kinematic sim has no contact forces), and the grasp offset keeps the slip."""
        T_we = self.T_wb() @ self.T_be()
        o = self.world.objects[self.attached]
        T_wo = T_we @ self.T_eo
        z = self.world.support_height(o.name, T_wo[:3, 3])
        if T_wo[2, 3] < z:
            T_wo[2, 3] = z
            self.T_eo = invert(T_we) @ T_wo
        o.T_wo = T_wo

    def _grasp_candidate(self):
        T_we = self.T_wb() @ self.T_be()
        best, best_d = None, self.cfg.grasp_distance
        for o in self.world.objects.values():
            if not o.graspable or o.grasp_width <= 0:
                continue
            T_wp = o.T_w_pinch()
            if T_wp is None:
                continue
            d = float(np.linalg.norm(T_wp[:3, 3] - T_we[:3, 3]))
            closing_aligned = abs(float(T_wp[:3, 1] @ T_we[:3, 1])) > 0.7  # fingers close along y
            if d < best_d and closing_aligned:
                best, best_d = o, d
        return best

    def _attach(self, o) -> None:
        T_we = self.T_wb() @ self.T_be()
        self.attached = o.name
        self.T_eo = invert(T_we) @ o.T_wo
        log.info("grasped %s", o.name)

    def _release(self) -> None:
        o = self.world.objects[self.attached]
        z = self.world.support_height(o.name, o.T_wo[:3, 3])
        if o.T_wo[2, 3] > z:  # falls straight down onto what is under it
            o.T_wo = o.T_wo.copy()
            o.T_wo[2, 3] = z
        log.info("released %s at %s", o.name, np.round(o.T_wo[:3, 3], 3).tolist())
        self.attached, self.T_eo = None, None


def _unicycle(pose: np.ndarray, v: float, w: float, dt: float) -> np.ndarray:
    """Exact integration of a differential base over dt at constant (v, w)."""
    x, y, th = pose
    if abs(w) < 1e-9:
        x += v * dt * math.cos(th)
        y += v * dt * math.sin(th)
    else:
        x += v / w * (math.sin(th + w * dt) - math.sin(th))
        y -= v / w * (math.cos(th + w * dt) - math.cos(th))
    th = math.atan2(math.sin(th + w * dt), math.cos(th + w * dt))
    return np.array([x, y, th])
