"""The simulated Fetch as a zenoh peer: the robot keys of :mod:`robot_bridge.keys`, real CDR.

Threads: zenoh's callbacks decode each command (a malformed payload is logged, counted and
dropped there) and queue it with its receive time; the control thread applies the queue to the
:class:`~robot_bridge.sim.fetch.SimFetch` and steps it at ``control_rate`` (100 Hz), publishing
state, status and plan events at their rates; the camera thread renders and publishes the head
camera's RGB-D at ``camera_fps``. All stamps the robot sends are its wall clock plus
``clock_offset`` (0 unless simulating clock skew); its own timing uses only the monotonic clock.

The head is commanded like a ROS 2 Fetch's ``head_controller``: a JointTrajectory of
``head_pan_joint`` / ``head_tilt_joint`` on ``head_controller/joint_trajectory``; the head goes
to the last point at the joints' velocity limits (refused under e-stop or without a heartbeat).

``scene`` (or the environment variable ``HRT1_SIM_SCENE``): a synthetic scene folder (``hrt1
synth`` / the console's sample, with ``truth/``). The robot then stands in that scene's *live*
placement: the base where the live frames were taken (odom = the scene's world frame), torso and
head as then, the scene's own objects on its table, and the head camera renders them with the
scene's renderer, materials and depth noise, so what it sees is what the live frames show (a
second look after a base move sees the same objects from the new pose).
"""
from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import queue
import struct
import threading
import time

import numpy as np

from .. import messages as M
from ..errors import BridgeError
from ..keys import KeySpace
from ..plan import TrajectoryPlan
from ..session import ZenohConfig, open_session
from .config import SimConfig
from .fetch import PlanEvent, SimFetch
from .scene import CameraSource, SimWorld, SynthCamera

log = logging.getLogger(__name__)

CAMERA_FRAME = "head_camera_rgb_optical_frame"

#: command keys -> message class
_COMMANDS = {
    "joint_trajectory": M.JointTrajectoryMsg,
    "cmd_vel": M.TwistMsg,
    "gripper_command": M.GripperCommandMsg,
    "estop": M.BoolMsg,
    "heartbeat": M.HeartbeatMsg,
    "head_command": M.JointTrajectoryMsg,
}

HEAD_JOINTS = ("head_pan_joint", "head_tilt_joint")
SCENE_ENV = "HRT1_SIM_SCENE"


def unpack_pub_time(attachment) -> int | None:
    """The sender's wall-clock publish time [ns] of a command (an 8-byte attachment), or None."""
    if attachment is None:
        return None
    raw = attachment.to_bytes()
    if len(raw) != 8:
        return None
    return struct.unpack("<q", raw)[0]


class SimRobotNode:
    """A running simulated robot. ``start()`` opens the session and threads, ``close()`` ends them."""

    def __init__(self, cfg: SimConfig, zenoh_cfg: ZenohConfig, camera: CameraSource | None | str = "auto",
                 model=None, scene: str | os.PathLike | None = None):
        """``camera``: "auto" (rendered in a child process), "thread" (in this process), a
        :class:`CameraSource` of your own, or None (no camera). ``scene``: a synthetic scene
        folder whose live placement the robot stands in (default: ``$HRT1_SIM_SCENE``)."""
        scene = scene if scene is not None else (os.environ.get(SCENE_ENV) or None)
        self.scene = SceneSetup.load(scene) if scene else None
        if self.scene is not None:  # the scene decides where the robot and the objects are
            cfg = dataclasses.replace(cfg, base_start=self.scene.base_start, task=self.scene.plan.task,
                                      table_height=float(self.scene.plan.table.height))
            self.world = self.scene.world()
        else:
            self.world = SimWorld.from_task(cfg.task, cfg.scene_seed, cfg.table_height)
        self.cfg = cfg
        self.zenoh_cfg = zenoh_cfg
        self.keys = KeySpace(cfg.prefix)
        self.robot = SimFetch(cfg, model, self.world)
        if self.scene is not None:
            for name, v in self.scene.joints.items():
                self.robot.q[self.robot._col[name]] = v
        self._head_target: np.ndarray | None = None  # (pan, tilt) being moved to
        self._head_cols = [self.robot._col[n] for n in HEAD_JOINTS]
        self._head_vmax = np.array([self.robot.limits.velocity[n] for n in HEAD_JOINTS])
        self._own_camera = camera in ("auto", "thread")
        if cfg.camera_fps <= 0 and camera in ("auto", "thread"):
            camera = None
        elif self.scene is not None and camera == "auto":
            camera = scene_camera_worker(self.scene.plan)
        elif self.scene is not None and camera == "thread":
            camera = SceneCamera(self.scene.plan)
        elif camera == "auto":  # rendered in a child process: the robot's GIL stays free
            from .camera_worker import CameraWorker

            camera = CameraWorker(cfg.task, cfg.scene_seed, cfg.table_height, cfg.camera_width, cfg.camera_height)
        elif camera == "thread":
            camera = SynthCamera(self.world, cfg.camera_width, cfg.camera_height, cfg.scene_seed)
        self.camera: CameraSource | None = camera
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()  # guards self.robot between the control and camera threads
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._latency: dict[str, collections.deque] = {k: collections.deque(maxlen=5000) for k in _COMMANDS}
        self.malformed = collections.Counter()
        self.loop_overruns = 0
        self.frames_sent = 0
        self.session = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> SimRobotNode:
        s = self.session = open_session(self.zenoh_cfg)
        import zenoh

        k = self.keys
        drop = {"congestion_control": zenoh.CongestionControl.DROP}
        block = {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": zenoh.Priority.INTERACTIVE_HIGH}
        self._pub = {
            "joint_states": s.declare_publisher(k.joint_states, **drop),
            "odom": s.declare_publisher(k.odom, **drop),
            "sim_ground_truth": s.declare_publisher(k.sim_ground_truth, **drop),
            "status": s.declare_publisher(k.status, **block),
            "plan_status": s.declare_publisher(k.plan_status, **block),
            "executed_trajectory": s.declare_publisher(k.executed_trajectory, **block),
            "executed_ee_path": s.declare_publisher(k.executed_ee_path, **block),
            "sim_objects": s.declare_publisher(k.sim_objects, **drop),
        }
        cam = {"congestion_control": zenoh.CongestionControl.DROP, "priority": zenoh.Priority.DATA_LOW}
        for name in ("rgb_image", "depth_image", "camera_info", "camera_pose"):
            self._pub[name] = s.declare_publisher(k.key(name), **cam)
        self._subs = [s.declare_subscriber(k.key(name), self._make_callback(name)) for name in _COMMANDS]
        self._stats_q = s.declare_queryable(k.stats, self._on_stats_query)
        self._token = s.liveliness().declare_token(k.alive)
        self._threads = [threading.Thread(target=self._control_loop, name="sim-control", daemon=True)]
        if self.camera is not None and self.cfg.camera_fps > 0:
            self._threads.append(threading.Thread(target=self._camera_loop, name="sim-camera", daemon=True))
        for t in self._threads:
            t.start()
        log.info("simulated Fetch on prefix %r (listen %s, connect %s), task %s, camera %s%s",
                 self.cfg.prefix, list(self.zenoh_cfg.listen), list(self.zenoh_cfg.connect), self.cfg.task,
                 f"{self.cfg.camera_fps:g} fps" if len(self._threads) > 1 else "off",
                 f", in the live placement of scene {self.scene.root}" if self.scene is not None else "")
        return self

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._own_camera and hasattr(self.camera, "close"):
            self.camera.close()
        if self.session is not None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001, S110 - closing twice
                pass
            self.session = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def wait(self, stop: threading.Event | None = None) -> None:
        """Block until ``stop`` (or :meth:`close`)."""
        while not self._stop.is_set() and not (stop is not None and stop.is_set()):
            time.sleep(0.1)

    # ------------------------------------------------------------------ input

    def _make_callback(self, name: str):
        cls = _COMMANDS[name]
        key = self.keys.key(name)
        lat = self._latency[name]

        def callback(sample) -> None:
            recv_ns = time.time_ns()
            mono = time.monotonic()
            t_pub = unpack_pub_time(sample.attachment)
            if t_pub is not None:
                lat.append((recv_ns - t_pub) * 1e-6)
            try:
                msg = cls.from_cdr(sample.payload.to_bytes(), key)
            except M.MalformedMessageError as exc:
                self.malformed[name] += 1
                log.warning("ignored %s (%d so far on this key)", exc, self.malformed[name])
                return
            self._inbox.put((name, msg, mono, recv_ns * 1e-9))

        return callback

    def _apply(self, name: str, msg, mono: float, wall: float) -> None:
        r = self.robot
        if name == "heartbeat":
            r.on_heartbeat(msg.session, msg.stamp, mono)
        elif name == "estop":
            r.on_estop(msg.data, mono)
        elif name == "cmd_vel":
            r.on_cmd_vel(msg.v, msg.w, mono)
        elif name == "gripper_command":
            r.on_gripper(msg.position, mono)
        elif name == "joint_trajectory":
            r.on_trajectory(TrajectoryPlan.from_msg(msg), mono, wall)
        elif name == "head_command":
            self._on_head(msg, mono)

    def _on_head(self, msg, now: float) -> None:
        """A head JointTrajectory: go to its last point (joints not named keep their position)."""
        r = self.robot
        if r.estop or not r.heartbeat_ok(now):
            r.counters["head_refused"] += 1
            log.warning("head command refused: %s", "e-stop latched" if r.estop else "no live heartbeat")
            return
        unknown = [n for n in msg.joint_names if n not in HEAD_JOINTS]
        if unknown or len(msg.t) == 0 or not np.all(np.isfinite(msg.positions)):
            r.counters["head_refused"] += 1
            log.warning("head command refused: %s", f"unknown joints {unknown} (head joints: {HEAD_JOINTS})"
                        if unknown else "no points or non-finite positions")
            return
        target = np.array([r.q[c] for c in self._head_cols])
        for j, n in enumerate(msg.joint_names):
            k = HEAD_JOINTS.index(n)
            target[k] = np.clip(float(msg.positions[-1][j]), r.limits.lower[n], r.limits.upper[n])
        self._head_target = target
        r.counters["head_commands"] += 1

    def _step_head(self, dt: float, now: float) -> None:
        r = self.robot
        if self._head_target is None:
            return
        if r.estop or not r.heartbeat_ok(now):  # stops where it is, like everything else
            self._head_target = None
            return
        q = np.array([r.q[c] for c in self._head_cols])
        step = np.clip(self._head_target - q, -self._head_vmax * dt, self._head_vmax * dt)
        for c, v, sv in zip(self._head_cols, q + step, step):
            r.q[c] = v
            r.qd[c] = sv / dt if dt > 0 else 0.0
        if np.all(np.abs(self._head_target - (q + step)) < 1e-6):
            self._head_target = None

    def _on_stats_query(self, query) -> None:
        with self._lock:
            counters = dict(self.robot.counters)
        body = {"latency_ms": {k: list(v) for k, v in self._latency.items()},
                "malformed": dict(self.malformed), "counters": counters,
                "loop_overruns": self.loop_overruns, "frames_sent": self.frames_sent,
                "heartbeat_gap_max_s": round(self.robot.hb_gap_max, 4)}
        query.reply(self.keys.stats, json.dumps(body))

    # ------------------------------------------------------------------ output

    def stamp(self) -> float:
        return time.time() + self.cfg.clock_offset

    def _control_loop(self) -> None:
        cfg = self.cfg
        dt = 1.0 / cfg.control_rate
        every_state = max(1, round(cfg.control_rate / cfg.state_rate))
        every_status = max(1, round(cfg.control_rate / cfg.status_rate))
        t_next = time.monotonic()
        k = 0
        while not self._stop.is_set():
            try:
                now = time.monotonic()
                with self._lock:
                    while True:
                        try:
                            name, msg, mono, wall = self._inbox.get_nowait()
                        except queue.Empty:
                            break
                        self._apply(name, msg, mono, wall)
                    self.robot.step(now)
                    self._step_head(dt, now)
                    events = self.robot.drain_events()
                    if k % every_state == 0:
                        self._publish_state()
                    if k % every_status == 0 or events:  # a plan event updates the status at once
                        self._publish_status(now)
                for ev in events:
                    self._publish_event(ev)
            except Exception:
                log.exception("control tick failed")
                with self._lock:
                    self.robot._halt("internal error in the control loop", time.monotonic())
            k += 1
            t_next += dt
            sleep = t_next - time.monotonic()
            if sleep > 0:
                self._stop.wait(sleep)
            else:
                self.loop_overruns += 1
                if sleep < -0.05:  # far behind: skip ahead instead of bursting
                    t_next = time.monotonic()

    def _publish_state(self) -> None:
        r = self.robot
        stamp = self.stamp()
        self._pub["joint_states"].put(M.JointStateMsg(stamp, r.names, r.q.copy(), r.qd.copy()).to_cdr())
        from pipeline.geometry import planar_T

        self._pub["odom"].put(M.OdometryMsg(stamp, planar_T(*r.odom), r.v, r.w).to_cdr())
        self._pub["sim_ground_truth"].put(M.OdometryMsg(stamp, planar_T(*r.base), r.v, r.w).to_cdr())

    def _publish_status(self, now: float) -> None:
        r = self.robot
        stamp = self.stamp()
        mode = r.mode(now)
        level = {"idle": M.LEVEL_OK, "executing": M.LEVEL_OK, "driving": M.LEVEL_OK}.get(mode, M.LEVEL_WARN)
        age = -1.0 if r.hb_last is None else now - r.hb_last
        values = {
            "mode": mode, "estop": r.estop, "stop_reason": r.stop_reason,
            "heartbeat_age_s": round(age, 4), "heartbeat_session": r.hb_session,
            "consoles": ",".join(sorted(sess for sess in r.hb if r.heartbeat_ok(now, sess))),
            "plan_id": r.active.plan_id if r.active else r.last_plan_id,
            "plan_state": "executing" if r.active else r.last_plan_state,
            "progress": round(r.active.last_progress, 4) if r.active else (1.0 if r.last_plan_state == "succeeded" else 0.0),
            "malformed": sum(self.malformed.values()), "plans_refused": r.counters["plans_refused"],
            "wall_time": repr(stamp), "robot": "sim-fetch", "task": self.cfg.task,
            "gripper_gap": round(r.gap, 5), "attached": r.attached or "",
            "base_v": round(r.v, 4), "base_w": round(r.w, 4),
            "frames_sent": self.frames_sent,
        }
        msg = M.DiagnosticMsg(level, "hrt1/status", r.stop_reason if mode in ("estop", "no_console") else mode,
                              self.cfg.prefix, M.pack_values(values))
        self._pub["status"].put(msg.to_cdr())
        if r.active is not None:
            a = r.active
            p = M.DiagnosticMsg(M.LEVEL_OK, "arm_controller/plan", "executing", a.plan_id,
                                M.pack_values({"state": "executing", "progress": round(a.last_progress, 4),
                                               "checksum": a.checksum, "elapsed_s": round(now - a.t0, 4)}))
            self._pub["plan_status"].put(p.to_cdr())
        if self.world is not None:
            self._pub["sim_objects"].put(M.TransformsMsg(stamp, "odom", self.world.poses()).to_cdr())

    def _publish_event(self, ev: PlanEvent) -> None:
        stamp = self.stamp()
        if ev.executed is not None:  # executed trajectory first, so it is there when "succeeded" is
            ex = ev.executed
            self._pub["executed_trajectory"].put(M.JointTrajectoryMsg(
                stamp, ev.plan_id, tuple(ex["joint_names"]), ex["t"], ex["q"], ex["qd"]).to_cdr())
            T_be = self._ee_path(ex)
            self._pub["executed_ee_path"].put(M.PathMsg(stamp, ev.plan_id, ex["t"], T_be).to_cdr())
        level = {"accepted": M.LEVEL_OK, "succeeded": M.LEVEL_OK, "duplicate": M.LEVEL_WARN}.get(ev.state, M.LEVEL_ERROR)
        values = {"state": ev.state, "reason": ev.reason, "progress": round(ev.progress, 4),
                  "checksum": ev.checksum, "received_wall": repr(ev.received_wall + self.cfg.clock_offset)
                  if ev.received_wall else ""}
        self._pub["plan_status"].put(M.DiagnosticMsg(level, "arm_controller/plan", ev.reason or ev.state,
                                                     ev.plan_id, M.pack_values(values)).to_cdr())

    def _ee_path(self, ex: dict) -> np.ndarray:
        """T_be of every executed sample (the path frame_id is the plan id; poses are in base_link)."""
        model = self.robot.model
        names = list(ex["joint_names"])
        arm_idx = [names.index(n) for n in model.arm_joints]
        torso_col = names.index(model.torso_joint) if model.torso_joint in names else None
        torso_now = float(self.robot.q[self.robot._col[model.torso_joint]])
        q = ex["q"]
        return np.stack([model.arm_fk(q[i, arm_idx], float(q[i, torso_col]) if torso_col is not None else torso_now)
                         for i in range(len(q))]) if len(q) else np.zeros((0, 4, 4))

    def _camera_loop(self) -> None:
        period = 1.0 / self.cfg.camera_fps
        t_next = time.monotonic()
        K = self.camera.K
        while not self._stop.is_set():
            try:
                with self._lock:
                    T_wb = self.robot.T_wb()
                    T_bc = self.robot.T_bc()
                    poses = self.world.poses() if self.world is not None else {}
                stamp = self.stamp()
                rgb, depth = self.camera.render(T_wb @ T_bc, poses)
                info = M.CameraInfoMsg(stamp, CAMERA_FRAME, self.camera.width, self.camera.height, K)
                # pose first, then the images: a console pairing by stamp has T_bc when the images land
                self._pub["camera_pose"].put(M.PoseStampedMsg(stamp, "base_link", T_bc).to_cdr())
                self._pub["camera_info"].put(info.to_cdr())
                self._pub["depth_image"].put(M.ImageMsg(stamp, CAMERA_FRAME, "16UC1", depth).to_cdr())
                self._pub["rgb_image"].put(M.ImageMsg(stamp, CAMERA_FRAME, "rgb8", rgb).to_cdr())
                self.frames_sent += 1
            except Exception:
                log.exception("camera frame failed")
            t_next += period
            sleep = t_next - time.monotonic()
            if sleep > 0:
                self._stop.wait(sleep)
            else:
                t_next = time.monotonic()


# ---------------------------------------------------------------------------- a synthetic scene's live placement

@dataclasses.dataclass
class SceneSetup:
    """The live placement of a synthetic scene, rebuilt from its seed and checked against its
    ``truth/truth.json`` (the generator is deterministic: the same task, seed and frame counts
    give the same scene; a mismatch is refused rather than simulated wrongly)."""

    root: str
    plan: object  # pipeline.synth.generate.ScenePlan
    base_start: tuple[float, float, float]  # (x, y, θ) of the live base in the scene's world (= odom)
    joints: dict[str, float]  # torso and head as when the live frames were taken

    @classmethod
    def load(cls, scene: str | os.PathLike) -> SceneSetup:
        from pathlib import Path

        from pipeline.synth import SynthConfig
        from pipeline.synth.generate import plan_scene

        root = Path(scene)
        truth = root / "truth" / "truth.json"
        if not truth.is_file():
            raise BridgeError(f"sim scene {root}: no truth/truth.json (give the folder `hrt1 synth` wrote)")
        info = json.loads(truth.read_text())
        frames = info["num_frames"]
        plan = plan_scene(info["task"], int(info["seed"]),
                          SynthConfig(frames=int(frames["demo"]), live_frames=int(frames["live"])))
        live = info["robot"]["live"]
        if np.abs(plan.robot["live"]["T_wb"] - np.asarray(live["T_wb"])).max() > 1e-6:
            raise BridgeError(f"sim scene {root}: rebuilding {info['task']} seed {info['seed']} does not give "
                              "the live placement in its truth.json (another generator version?)")
        T = np.asarray(live["T_wb"], float)
        base = (float(T[0, 3]), float(T[1, 3]), float(np.arctan2(T[1, 0], T[0, 0])))
        joints = {"torso_lift_joint": float(live["torso"]), "head_pan_joint": float(live["head_pan"]),
                  "head_tilt_joint": float(live["head_tilt"])}
        return cls(str(root), plan, base, joints)

    def world(self) -> SimWorld:
        from .scene import SimObject, Table

        plan = self.plan
        t = plan.table
        objects = {o.name: SimObject(o.name, o, np.asarray(plan.T_wo_live[k], float).copy(), graspable=(k == 0))
                   for k, o in enumerate(plan.objects)}
        w = SimWorld(plan.task, int(plan.seed), Table(centre_xy=tuple(t.centre_xy), half_xy=(t.hx, t.hy),
                                                      height=t.height, thickness=t.thickness),
                     objects, plan.inst.goal)
        w.T_w_o2_initial = objects[plan.objects[-1].name].T_wo.copy()
        return w


class SceneCamera:
    """The head camera in a synthetic scene: the scene's renderer (materials, depth noise) with the
    objects where the simulation has them. The static render is redone only when the camera or an
    object moved; each frame gets its own noise. 640 x 480 (the scene's camera)."""

    def __init__(self, plan):
        from pipeline.synth import camera as cam

        self.plan = plan
        self.K = np.asarray(plan.K, float)
        self.width, self.height = cam.WIDTH, cam.HEIGHT
        self._key: bytes | None = None
        self._renderer = None
        self._i = 0

    def render(self, T_wc: np.ndarray, object_poses: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        from pipeline.synth.generate import SceneRenderer

        plan = self.plan
        names = plan.object_names
        poses = [np.asarray(object_poses.get(n, plan.T_wo_live[k]), float) for k, n in enumerate(names)]
        key = np.round(np.concatenate([np.asarray(T_wc, float).ravel()] + [p.ravel() for p in poses]), 5).tobytes()
        if key != self._key:
            prims = [p for p in plan.prims_live if p.owner not in names]
            for o, T in zip(plan.objects, poses):
                prims += o.primitives(T, dynamic=False)
            live = dict(plan.robot["live"], T_wc=np.asarray(T_wc, float))
            view = dataclasses.replace(plan, robot={**plan.robot, "live": live}, prims_live=prims,
                                       T_wo_live=np.stack(poses))
            self._renderer, self._key = SceneRenderer(view), key
        fr = self._renderer.live_frame(self._i)
        self._i += 1
        return fr.rgb, fr.depth_mm


def _scene_camera(plan):
    return SceneCamera(plan)


def scene_camera_worker(plan, start_timeout: float = 60.0):
    """:class:`SceneCamera` in a spawned child process (:class:`.camera_worker.ProcessCamera`):
    ray casting never holds the robot's GIL. The plan travels pickled (~15 MB, milliseconds):
    rebuilding it in the child would take seconds."""
    from pipeline.synth import camera as cam

    from .camera_worker import ProcessCamera

    return ProcessCamera(_scene_camera, (plan,), cam.WIDTH, cam.HEIGHT, "sim-scene-camera", start_timeout)

