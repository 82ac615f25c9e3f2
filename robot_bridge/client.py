"""The console side of the robot bridge: :class:`ZenohRobot`.

One zenoh session (peer or client mode, endpoints configurable, loopback by default) that

- sends a heartbeat every ``heartbeat_period`` (the robot stops when it goes missing);
- publishes approved, timed joint plans (:class:`~robot_bridge.plan.TrajectoryPlan`, each with
  an id and a checksum) and follows their acknowledgement, progress and end
  (:class:`PlanHandle`), then collects the executed trajectory the robot reports;
- drives the base to a pose with the non-holonomic controller of :mod:`robot_bridge.base_control`
  on the robot's odometry;
- sends gripper and head commands, e-stop and its clear;
- subscribes to joint states, odometry, status and the head camera (frames assembled by stamp).

Every command carries an 8-byte zenoh attachment with the console's wall-clock publish time
[ns, int64 LE]; the robot side uses it only to measure latency (ROS 2 nodes never see it).
Nothing here trusts the robot's clock: its stamps are compared with ours only to *report* clock
skew (``RobotStatus.clock_skew_s`` and a warning); timeouts use the console's monotonic clock.
"""
from __future__ import annotations

import collections
import logging
import math
import secrets
import struct
import threading
import time
from collections.abc import Sequence

import numpy as np

from . import messages as M
from .base_control import BaseController, BaseControllerConfig
from .errors import (
    DeviceNotConnectedError,
    EStopActiveError,
    PlanFailedError,
    PlanRefusedError,
    RobotNotAnsweringError,
)
from .keys import KeySpace
from .plan import TrajectoryPlan
from .robot import (
    CameraFrame,
    DriveResult,
    ExecutedTrajectory,
    Observation,
    PlanResult,
    Robot,
    RobotStatus,
)
from .session import DEFAULT_ROBOT_ENDPOINT, ZenohConfig, open_session

log = logging.getLogger(__name__)

FINAL_STATES = ("succeeded", "aborted", "refused")


def pub_time_attachment() -> bytes:
    return struct.pack("<q", time.time_ns())


class PlanHandle:
    """Follows one sent plan: ``wait_ack()``, ``wait()``, ``state``, ``progress``, ``executed``."""

    def __init__(self, plan: TrajectoryPlan, cond: threading.Condition):
        self.plan = plan
        self.plan_id = plan.plan_id
        self.sent_at = time.monotonic()
        self.state = "sent"
        self.reason = ""
        self.progress = 0.0
        self.warnings: list[str] = []
        self.events: list[tuple[float, str, str]] = []  # (monotonic, state, reason)
        self.executed_raw: M.JointTrajectoryMsg | None = None
        self.ee_path: M.PathMsg | None = None
        self.final_at: float | None = None
        self._cond = cond

    def _on_status(self, msg: M.DiagnosticMsg) -> None:
        st = msg.values.get("state", "")
        reason = msg.values.get("reason", "")
        now = time.monotonic()
        if st == "duplicate":  # an echo of this plan was ignored by the robot: note it, change nothing
            self.warnings.append(reason)
            return
        if self.state in FINAL_STATES:
            return
        if st == "executing":
            self.progress = msg.get_float("progress", self.progress)
            if self.state in ("sent", "accepted"):
                self.state = "executing"
            return
        self.events.append((now, st, reason))
        self.state, self.reason = st, reason
        if st == "succeeded":
            self.progress = 1.0
        if st in FINAL_STATES:
            self.final_at = now

    @property
    def acknowledged(self) -> bool:
        return self.state != "sent"

    @property
    def executed(self) -> ExecutedTrajectory | None:
        ex = self.executed_raw
        if ex is None:
            return None
        T = self.ee_path.T if self.ee_path is not None and len(self.ee_path.T) == len(ex.t) else None
        qd = ex.velocities if ex.velocities is not None else np.zeros_like(ex.positions)
        return ExecutedTrajectory(self.plan_id, tuple(ex.joint_names), ex.t, ex.positions, qd, T)

    def wait_ack(self, timeout: float = 1.0) -> str:
        """The first state after 'sent' ('no_ack' when none came within ``timeout`` [s])."""
        with self._cond:
            self._cond.wait_for(lambda: self.state != "sent", timeout)
        return self.state if self.state != "sent" else "no_ack"

    def wait(self, timeout: float | None = None, ack_timeout: float = 1.0,
             executed_timeout: float = 2.0) -> PlanResult:
        """Block until the plan ends (or ``timeout`` [s], default duration + 5 s)."""
        if timeout is None:
            timeout = self.plan.duration + 5.0
        deadline = self.sent_at + timeout
        with self._cond:
            if not self._cond.wait_for(lambda: self.state != "sent", max(0.0, min(deadline, self.sent_at + ack_timeout) - time.monotonic())):
                return PlanResult(self.plan_id, "no_ack", f"the robot did not acknowledge plan {self.plan_id} "
                                  f"within {ack_timeout:.1f} s (is it running, on this prefix?)", None,
                                  time.monotonic() - self.sent_at)
            if not self._cond.wait_for(lambda: self.state in FINAL_STATES, max(0.0, deadline - time.monotonic())):
                return PlanResult(self.plan_id, "timeout", f"plan {self.plan_id} still {self.state} after "
                                  f"{timeout:.1f} s", None, time.monotonic() - self.sent_at)
            if self.state != "refused":
                self._cond.wait_for(lambda: self.executed_raw is not None and self.ee_path is not None,
                                    executed_timeout)
        return PlanResult(self.plan_id, self.state, self.reason, self.executed,
                          (self.final_at or time.monotonic()) - self.sent_at)


class ZenohRobot(Robot):
    """The console's handle on one robot over zenoh (see the module docstring)."""

    name = "zenoh_robot"

    def __init__(self, prefix: str = "fetch", zenoh: ZenohConfig | None = None, model=None,
                 heartbeat_period: float = 0.05, status_timeout: float = 1.0, max_clock_skew: float = 0.5,
                 send_heartbeat: bool = True):
        """``send_heartbeat=False`` makes a monitor: it observes, and the robot does not wait for it
        (its plans are refused: the robot needs a live heartbeat from the session that sends one)."""
        self.keys = KeySpace(prefix)
        self.prefix = prefix
        self.zenoh_cfg = zenoh or ZenohConfig(connect=(DEFAULT_ROBOT_ENDPOINT,))
        self._model = model
        self.heartbeat_period = float(heartbeat_period)
        self.send_heartbeat = bool(send_heartbeat)
        self.status_timeout = float(status_timeout)
        self.max_clock_skew = float(max_clock_skew)
        self.session_id = secrets.token_hex(4)
        self._seq = 0
        self._session = None
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self._handles: dict[str, PlanHandle] = {}
        self._joint_state: M.JointStateMsg | None = None
        self._joint_state_at = -math.inf
        self._odom: M.OdometryMsg | None = None
        self._odom_at = -math.inf
        self._ground_truth: M.OdometryMsg | None = None
        self._objects: M.TransformsMsg | None = None
        self._status: M.DiagnosticMsg | None = None
        self._status_at = -math.inf
        self._skews: collections.deque = collections.deque(maxlen=21)
        self._skew = float("nan")  # [s] median robot clock - console clock
        self._cam: dict[str, dict[float, object]] = {k: {} for k in ("rgb", "depth", "info", "pose")}
        self._pose_pending: set[float] = set()  # complete frames held back for their camera pose
        self._sends_pose = True
        self._frame: CameraFrame | None = None
        self.frames_received = 0
        self.decode_errors = collections.Counter()

    # ------------------------------------------------------------------ lifecycle

    @property
    def is_connected(self) -> bool:
        return self._session is not None

    @property
    def model(self):
        if self._model is None:
            from pipeline.robot.model import FetchModel

            self._model = FetchModel.default()
        return self._model

    def connect(self, wait_for_robot: float | None = 3.0) -> None:
        """Open the session, start the heartbeat; with ``wait_for_robot`` [s] wait for its status
        and raise :class:`RobotNotAnsweringError` (naming the robots that do answer) if none came."""
        if self._session is not None:
            return
        import zenoh

        s = self._session = open_session(self.zenoh_cfg)
        k = self.keys
        cmd = {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": zenoh.Priority.REAL_TIME,
               "express": True}
        self._pubs = {name: s.declare_publisher(k.key(name), **cmd)
                      for name in ("joint_trajectory", "cmd_vel", "gripper_command", "estop", "heartbeat",
                                   "head_command")}
        subs = {"joint_states": (M.JointStateMsg, self._on_joint_state), "odom": (M.OdometryMsg, self._on_odom),
                "status": (M.DiagnosticMsg, self._on_status), "plan_status": (M.DiagnosticMsg, self._on_plan_status),
                "executed_trajectory": (M.JointTrajectoryMsg, self._on_executed),
                "executed_ee_path": (M.PathMsg, self._on_ee_path),
                "rgb_image": (M.ImageMsg, lambda m: self._on_cam("rgb", m)),
                "depth_image": (M.ImageMsg, lambda m: self._on_cam("depth", m)),
                "camera_info": (M.CameraInfoMsg, lambda m: self._on_cam("info", m)),
                "camera_pose": (M.PoseStampedMsg, lambda m: self._on_cam("pose", m)),
                "sim_objects": (M.TransformsMsg, self._on_objects),
                "sim_ground_truth": (M.OdometryMsg, self._on_ground_truth)}
        self._subs = [s.declare_subscriber(k.key(name), self._callback(name, cls, fn))
                      for name, (cls, fn) in subs.items()]
        self._stop.clear()
        if self.send_heartbeat:
            self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="hrt1-heartbeat", daemon=True)
            self._hb_thread.start()
        if wait_for_robot and not self.wait_for_robot(wait_for_robot):
            others = self.list_robots()
            self.disconnect()
            hint = (f"robots answering: {', '.join(others)}" if others else
                    "no robot answers at all: is `hrt1 sim-robot` (or the robot's zenoh bridge) running, "
                    f"and reachable at {list(self.zenoh_cfg.connect) or list(self.zenoh_cfg.listen)}?")
            raise RobotNotAnsweringError(f"no status from robot {self.prefix!r} on {self.keys.status} "
                                         f"within {wait_for_robot:.1f} s; {hint}")

    def disconnect(self) -> None:
        self._stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=1.0)
            self._hb_thread = None
        if self._session is not None:
            try:
                self._session.close()
            except Exception as exc:  # noqa: BLE001 - closing a session that is already gone
                log.debug("closing the zenoh session: %s", exc)
            self._session = None

    def wait_for_robot(self, timeout: float) -> bool:
        """True once a robot status arrived that shows this console's heartbeat (so a plan sent
        now is not refused for want of one)."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self._status is not None and (not self.send_heartbeat or self._listed()), timeout)

    def _listed(self) -> bool:
        """Whether the last robot status lists this session among its live consoles (call under the lock)."""
        v = self._status.values if self._status is not None else {}
        return self.session_id in str(v.get("consoles", "")).split(",")

    def list_robots(self, timeout: float = 0.5) -> list[str]:
        """Prefixes of the robot-side agents that answer on this network (their liveliness tokens)."""
        self._require()
        out = []
        try:
            for reply in self._session.liveliness().get("**/hrt1/alive", timeout=timeout):
                if reply.ok is not None:
                    key = str(reply.ok.key_expr)
                    out.append(key[: -len("/hrt1/alive")])
        except Exception as exc:  # noqa: BLE001 - a closing session
            log.debug("liveliness query failed: %s", exc)
        return sorted(set(out))

    def _require(self) -> None:
        if self._session is None:
            raise DeviceNotConnectedError(f"robot {self.prefix!r}")

    # ------------------------------------------------------------------ incoming

    def _callback(self, name: str, cls, fn):
        key = self.keys.key(name)

        def callback(sample) -> None:
            try:
                msg = cls.from_cdr(sample.payload.to_bytes(), key)
            except M.MalformedMessageError as exc:
                self.decode_errors[name] += 1
                log.warning("ignored %s", exc)
                return
            try:
                fn(msg)
            except Exception:  # a bug in a handler must not kill zenoh's thread
                log.exception("handling %s failed", key)

        return callback

    def _on_joint_state(self, m: M.JointStateMsg) -> None:
        with self._cond:
            self._joint_state, self._joint_state_at = m, time.monotonic()
            self._cond.notify_all()

    def _on_odom(self, m: M.OdometryMsg) -> None:
        with self._cond:
            self._odom, self._odom_at = m, time.monotonic()
            self._cond.notify_all()

    def _on_ground_truth(self, m: M.OdometryMsg) -> None:
        with self._lock:
            self._ground_truth = m

    def _on_objects(self, m: M.TransformsMsg) -> None:
        with self._lock:
            self._objects = m

    def _on_status(self, m: M.DiagnosticMsg) -> None:
        now_wall = time.time()
        with self._cond:
            self._status, self._status_at = m, time.monotonic()
            wt = m.get_float("wall_time")
            if math.isfinite(wt):
                self._skews.append(wt - now_wall)
                self._skew = float(np.median(self._skews))  # here, not on every status() read
            self._cond.notify_all()

    def _on_plan_status(self, m: M.DiagnosticMsg) -> None:
        with self._cond:
            h = self._handles.get(m.hardware_id)
            if h is None:
                st = m.values.get("state")
                if st != "executing":
                    log.info("plan status for a plan this console did not send: %s %s %s",
                             m.hardware_id, st, m.values.get("reason", ""))
                return
            h._on_status(m)
            self._cond.notify_all()

    def _on_executed(self, m: M.JointTrajectoryMsg) -> None:
        with self._cond:
            h = self._handles.get(m.frame_id)
            if h is not None:
                h.executed_raw = m
                self._cond.notify_all()

    def _on_ee_path(self, m: M.PathMsg) -> None:
        with self._cond:
            h = self._handles.get(m.frame_id)
            if h is not None:
                h.ee_path = m
                self._cond.notify_all()

    def _on_cam(self, kind: str, m) -> None:
        with self._cond:
            parts = self._cam
            parts[kind][m.stamp] = m
            for d in parts.values():  # keep a few stamps only
                while len(d) > 4:
                    d.pop(next(iter(d)))
            st = m.stamp
            rgb, depth = parts["rgb"].get(st), parts["depth"].get(st)
            if rgb is None or depth is None:
                return
            info = parts["info"].get(st) or (next(reversed(parts["info"].values())) if parts["info"] else None)
            if info is None:
                return
            pose = parts["pose"].get(st)
            if pose is None and self._sends_pose:
                # Wait for the pose: zenoh delivers each key on its own thread, so it can land after the
                # images, and the first frame's pose can precede our subscription. Only several frames in a
                # row without one mean the robot sends none.
                self._pose_pending.add(st)
                if len(self._pose_pending) < 3:
                    return
                self._sends_pose = False
            if pose is not None:
                self._sends_pose = True
            self._pose_pending.clear()
            if self._frame is not None and st <= self._frame.stamp:  # a late pose for a frame already passed
                for d in parts.values():
                    d.pop(st, None)
                return
            self._frame = CameraFrame(st, rgb.array, depth.depth_mm(), info.K, None if pose is None else pose.T,
                                      time.monotonic())
            self.frames_received += 1
            for d in parts.values():
                d.pop(st, None)
            self._cond.notify_all()

    # ------------------------------------------------------------------ outgoing

    def _put(self, name: str, msg) -> None:
        self._require()
        self._pubs[name].put(msg.to_cdr(), attachment=pub_time_attachment())

    def _heartbeat_loop(self) -> None:
        t_next = time.monotonic()
        while not self._stop.is_set():
            try:
                self._put("heartbeat", M.HeartbeatMsg(time.time(), self.session_id))
            except Exception as exc:  # noqa: BLE001 - session closing
                log.debug("heartbeat not sent: %s", exc)
            t_next += self.heartbeat_period
            self._stop.wait(max(0.0, t_next - time.monotonic()))

    # ------------------------------------------------------------------ status and observation

    def status(self) -> RobotStatus:
        with self._lock:
            m, at, skew = self._status, self._status_at, self._skew
        age = time.monotonic() - at
        answering = m is not None and age <= self.status_timeout
        warnings = []
        if math.isfinite(skew) and abs(skew) > self.max_clock_skew:
            warnings.append(f"clock skew {skew:+.2f} s between robot and console (stamps are shown as "
                            "sent; control does not use them; sync the clocks, e.g. chrony)")
        if m is None:
            return RobotStatus(self.prefix, False, math.inf, "not_answering", False, "", "", "", 0.0, skew, 0,
                               tuple(warnings), {})
        v = m.values
        mode = v.get("mode", "") if answering else "not_answering"
        return RobotStatus(self.prefix, answering, age, mode, v.get("estop") == "true", v.get("stop_reason", ""),
                           v.get("plan_id", ""), v.get("plan_state", ""), m.get_float("progress", 0.0), skew,
                           int(m.get_float("malformed", 0)), tuple(warnings), dict(v))

    def joint_state(self, max_age: float | None = 0.5) -> M.JointStateMsg | None:
        with self._lock:
            js, at = self._joint_state, self._joint_state_at
        if js is None or (max_age is not None and time.monotonic() - at > max_age):
            return None
        return js

    def odometry(self, max_age: float | None = 0.5) -> M.OdometryMsg | None:
        with self._lock:
            od, at = self._odom, self._odom_at
        if od is None or (max_age is not None and time.monotonic() - at > max_age):
            return None
        return od

    def ground_truth_base(self) -> M.OdometryMsg | None:
        """The simulated robot's true base pose (None on a real robot)."""
        with self._lock:
            return self._ground_truth

    def sim_objects(self) -> dict[str, np.ndarray]:
        """Simulated objects' poses in odom (empty on a real robot)."""
        with self._lock:
            return {} if self._objects is None else dict(self._objects.transforms)

    def latest_frame(self) -> CameraFrame | None:
        with self._lock:
            return self._frame

    def wait_frame(self, timeout: float = 2.0, newer_than: float = -math.inf) -> CameraFrame | None:
        """The next camera frame with a stamp after ``newer_than`` (None after ``timeout`` [s])."""
        with self._cond:
            self._cond.wait_for(lambda: self._frame is not None and self._frame.stamp > newer_than, timeout)
            f = self._frame
        return f if f is not None and f.stamp > newer_than else None

    def get_observation(self) -> Observation:
        self._require()
        js = self.joint_state(max_age=None)
        od = self.odometry(max_age=None)
        st = self.status()
        if js is None:
            raise RobotNotAnsweringError(f"no joint_states from robot {self.prefix!r} yet ({st.text()})")
        joints = js.as_dict()
        vel = dict(zip(js.names, js.velocity.tolist())) if len(js.velocity) else {n: 0.0 for n in js.names}
        arm = self.model.arm_joints
        q_arm = np.array([joints.get(n, np.nan) for n in arm])
        with self._lock:
            received = self._joint_state_at
        return Observation(joints, vel, q_arm, float(joints.get(self.model.torso_joint, 0.0)),
                           od.planar if od is not None else (math.nan,) * 3,
                           (od.v, od.w) if od is not None else (0.0, 0.0), self.latest_frame(), st,
                           js.stamp, received)

    # ------------------------------------------------------------------ commands

    def _check_can_move(self) -> None:
        self._require()
        st = self.status()
        if not st.answering:
            raise RobotNotAnsweringError(f"{st.text()}: nothing was sent")
        if st.estop:
            raise EStopActiveError(f"robot {self.prefix!r} has its e-stop latched ({st.stop_reason}); "
                                   "clear it first (clear_estop())")

    def send_action(self, action: dict) -> dict:
        """``{"base": (v, w)}`` [m/s, rad/s] clipped to the controller's limits, ``{"gripper": gap}`` [m]."""
        self._check_can_move()
        sent = {}
        if "base" in action:
            cfg = BaseControllerConfig()
            v, w = action["base"]
            v = float(np.clip(v, -cfg.max_linear, cfg.max_linear))
            w = float(np.clip(w, -cfg.max_angular, cfg.max_angular))
            self._put("cmd_vel", M.TwistMsg(v, w))
            sent["base"] = (v, w)
        if "gripper" in action:
            gap = float(np.clip(action["gripper"], 0.0, 0.1))
            self._put("gripper_command", M.GripperCommandMsg(gap, 60.0))
            sent["gripper"] = gap
        return sent

    def new_plan(self, t, q, qd=None, joint_names: Sequence[str] | None = None) -> TrajectoryPlan:
        """A plan with this console's next id (``<session>-<seq>``) and its checksum."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        names = tuple(joint_names) if joint_names is not None else tuple(self.model.arm_joints)
        return TrajectoryPlan.from_arrays(f"{self.session_id}-{seq}", names, t, q, qd)

    def plan_from_timed(self, timed, joint_names: Sequence[str] | None = None,
                        max_points: int | None = 2000) -> TrajectoryPlan:
        """A plan from :class:`pipeline.planning.timing.TimedTrajectory` (arm order by default)."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        return TrajectoryPlan.from_timed(f"{self.session_id}-{seq}", timed, joint_names, max_points)

    def send_plan(self, plan: TrajectoryPlan, check: bool = True) -> PlanHandle:
        """Publish ``plan`` and return its handle (the robot acknowledges it on plan_status)."""
        if check:
            self._check_can_move()
        else:
            self._require()
        h = PlanHandle(plan, self._cond)
        with self._lock:
            self._handles[plan.plan_id] = h
            if len(self._handles) > 200:
                for pid in list(self._handles)[:50]:
                    if self._handles[pid].state in FINAL_STATES:
                        del self._handles[pid]
        log.info("sending plan %s (%d points, %.2f s, checksum %s)", plan.plan_id, len(plan.t),
                 plan.duration, plan.checksum)
        self._put("joint_trajectory", plan.to_msg())
        return h

    def execute(self, plan: TrajectoryPlan, timeout: float | None = None) -> PlanResult:
        """Send and wait; PlanRefusedError / PlanFailedError / RobotNotAnsweringError on failure."""
        res = self.send_plan(plan).wait(timeout)
        if res.state == "refused":
            raise PlanRefusedError(plan.plan_id, res.reason)
        if res.state == "no_ack":
            raise RobotNotAnsweringError(res.reason)
        if res.state != "succeeded":
            raise PlanFailedError(plan.plan_id, res.state, res.reason)
        return res

    def stop(self) -> None:
        """Stop the arm (an empty trajectory: hold) and the base (zero twist)."""
        self._require()
        self._put("joint_trajectory", M.JointTrajectoryMsg(0.0, "", tuple(self.model.arm_joints),
                                                           np.zeros(0), np.zeros((0, 7))))
        self._put("cmd_vel", M.TwistMsg(0.0, 0.0))

    def estop(self) -> None:
        """Engage the robot's e-stop (it latches until :meth:`clear_estop`). Sent three times."""
        self._require()
        for _ in range(3):
            self._put("estop", M.BoolMsg(True))
            time.sleep(0.005)

    def clear_estop(self) -> None:
        self._require()
        self._put("estop", M.BoolMsg(False))

    def gripper(self, gap: float, max_effort: float = 60.0, wait: float | None = None) -> float:
        """Command the finger gap [m] (0 closed .. 0.1 open); with ``wait`` [s] block until the
        fingers stop moving and return the gap reached."""
        self._check_can_move()
        gap = float(np.clip(gap, 0.0, 0.1))
        self._put("gripper_command", M.GripperCommandMsg(gap, max_effort))
        if not wait:
            return gap
        deadline = time.monotonic() + wait
        last, still_since = None, None
        time.sleep(0.1)
        while time.monotonic() < deadline:
            js = self.joint_state()
            if js is not None:
                d = js.as_dict()
                g = sum(v for n, v in d.items() if "finger" in n)
                now = time.monotonic()
                if last is not None and abs(g - last) < 1e-5:
                    still_since = still_since or now
                    if now - still_since > 0.15:
                        return g
                else:
                    still_since = None
                last = g
            time.sleep(0.02)
        return last if last is not None else float("nan")

    def move_head(self, pan: float, tilt: float, wait: float | None = None, tol: float = 0.005) -> tuple[float, float]:
        """Point the head: (pan, tilt) [rad] as a one-point JointTrajectory on
        ``head_controller/joint_trajectory``. With ``wait`` [s] block until the joint states show
        the head there (within ``tol``) and return (pan, tilt) reached; RobotNotAnsweringError
        when it did not get there in time (a robot without a commandable head)."""
        self._check_can_move()
        names = ("head_pan_joint", "head_tilt_joint")
        target = np.clip([float(pan), float(tilt)], [self.model.lower[n] for n in names],
                         [self.model.upper[n] for n in names])
        # time_from_start 0: the controller goes there at its own speed (the sim: velocity limits)
        self._put("head_command", M.JointTrajectoryMsg(0.0, "", names, np.zeros(1), target[None, :]))
        if not wait:
            return float(target[0]), float(target[1])
        deadline = time.monotonic() + wait
        now = (math.nan, math.nan)
        while time.monotonic() < deadline:
            js = self.joint_state()
            if js is not None:
                d = js.as_dict()
                now = (float(d.get(names[0], math.nan)), float(d.get(names[1], math.nan)))
                if abs(now[0] - target[0]) < tol and abs(now[1] - target[1]) < tol:
                    return now
            time.sleep(0.02)
        raise RobotNotAnsweringError(f"the head of robot {self.prefix!r} did not reach pan {target[0]:.3f}, "
                                     f"tilt {target[1]:.3f} rad within {wait:.1f} s (now {now[0]:.3f}, "
                                     f"{now[1]:.3f}): is its head controller running?")

    def drive_base(self, goal, frame: str = "base", cfg: BaseControllerConfig | None = None,
                   timeout: float = 60.0) -> DriveResult:
        """Drive to ``goal`` = (x, y, θ), given in the current base frame (``frame="base"``: the
        Stage I pose T_bx) or in odom, with :class:`BaseController` on odometry at ``cfg.rate``.

        Stops the base (zero twist) on return. Raises RobotNotAnsweringError / EStopActiveError
        when it cannot start; stops and returns ``reached=False`` with the reason when odometry
        goes stale, the robot stops answering or reports e-stop / no console on the way.
        """
        cfg = cfg or BaseControllerConfig()
        self._check_can_move()
        od = self.odometry()
        if od is None:
            raise RobotNotAnsweringError(f"no fresh odometry from robot {self.prefix!r}")
        if frame == "base":
            from pipeline.geometry import planar_T

            T = od.T_ob @ planar_T(*goal)
            goal_odom = (float(T[0, 3]), float(T[1, 3]), float(math.atan2(T[1, 0], T[0, 0])))
        elif frame == "odom":
            goal_odom = tuple(float(g) for g in goal)
        else:
            raise ValueError(f"frame must be 'base' or 'odom', got {frame!r}")
        ctl = BaseController(goal_odom, cfg)
        t0 = time.monotonic()
        period = 1.0 / cfg.rate
        t_prev = t0
        reason = ""
        pauses = 0
        try:
            while True:
                now = time.monotonic()
                od = self.odometry(max_age=0.5)
                if od is None:
                    reason = "odometry went stale (no odom for 0.5 s)"
                    break
                st = self.status()
                if st.answering and not st.estop and st.mode == "no_console" and self._sending_heartbeats():
                    st = self._wait_seen_again(cfg.link_grace)
                    if st.ok:
                        pauses += 1
                        log.warning("drive: robot %r stopped for a missed heartbeat; seen again, driving on "
                                    "(pause %d)", self.prefix, pauses)
                        ctl.halted()
                        t_prev = time.monotonic()
                        continue
                if not st.answering or st.estop or st.mode == "no_console":
                    reason = f"stopped: {st.text()}"
                    if st.mode == "no_console" and self._sending_heartbeats():
                        reason += f" (it did not see this console's heartbeat again within {cfg.link_grace:.1f} s)"
                    break
                v, w = ctl.update(od.planar, now - t_prev)
                t_prev = now
                if ctl.done:
                    break
                if now - t0 > timeout:
                    reason = f"did not reach the goal within {timeout:.0f} s"
                    break
                self._put("cmd_vel", M.TwistMsg(v, w))
                time.sleep(max(0.0, period - (time.monotonic() - now)))
        finally:
            if self._session is not None:
                self._put("cmd_vel", M.TwistMsg(0.0, 0.0))
        od = self.odometry(max_age=None)
        rho, eth = ctl.errors(od.planar) if od is not None else (math.nan, math.nan)
        return DriveResult(ctl.done, rho, eth, time.monotonic() - t0, reason, pauses)

    def _sending_heartbeats(self) -> bool:
        return self._hb_thread is not None and self._hb_thread.is_alive()

    def _wait_seen_again(self, grace: float) -> RobotStatus:
        """Wait up to ``grace`` [s] for the robot's status to list this session among its live
        consoles again; an e-stop or a silent robot ends the wait. The last status."""
        def done() -> bool:
            return self._listed() or (self._status is not None and self._status.values.get("estop") == "true")

        with self._cond:
            self._cond.wait_for(done, grace)
        return self.status()

    def stats(self, timeout: float = 1.0) -> dict | None:
        """The robot side's JSON stats (receive latencies per command key, counters)."""
        import json

        self._require()
        for reply in self._session.get(self.keys.stats, timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None
