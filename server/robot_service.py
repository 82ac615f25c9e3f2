"""The console's one robot: a :class:`robot_bridge.client.ZenohRobot` kept connected in the
background, its status in words, e-stop, the head camera as JPEG frames, and capture into a
new demo (the HoloLens REST API drives it)."""
from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import HRT1Error

log = logging.getLogger(__name__)


class RobotOffline(HRT1Error):
    """The robot is not connected or not answering: nothing was sent."""


class RobotService:
    def __init__(self, prefix: str = "fetch", connect: tuple[str, ...] = (), enabled: bool = True,
                 hub=None):
        self.prefix = prefix
        self.connect_endpoints = connect
        self.enabled = enabled
        self.hub = hub
        self.robot = None
        self.error = "" if enabled else "robot connection disabled (--no-robot)"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.busy = ""  # what a background robot task is doing ("driving base", "executing plan")

    def start(self) -> None:
        if not self.enabled:
            return
        self._thread = threading.Thread(target=self._connect_loop, name="hrt1-robot", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        r = self.robot
        if r is not None:
            r.disconnect()

    def _connect_loop(self) -> None:
        from robot_bridge.client import ZenohRobot
        from robot_bridge.session import DEFAULT_ROBOT_ENDPOINT, ZenohConfig

        zc = ZenohConfig.from_env(connect=self.connect_endpoints, default_connect=(DEFAULT_ROBOT_ENDPOINT,))
        robot = ZenohRobot(self.prefix, zc)
        while not self._stop.is_set():
            try:
                robot.connect(wait_for_robot=2.0)
                self.robot = robot
                self.error = ""
                log.info("robot %r connected (%s)", self.prefix, list(zc.connect) or list(zc.listen))
                return
            except HRT1Error as exc:
                self.error = str(exc)
            except Exception as exc:  # noqa: BLE001 - zenoh errors: keep trying
                self.error = f"{type(exc).__name__}: {exc}"
            self._stop.wait(1.0)

    # ------------------------------------------------------------------ status

    @property
    def connected(self) -> bool:
        return self.robot is not None and self.robot.is_connected

    def status(self) -> dict:
        if not self.connected:
            return {"prefix": self.prefix, "connected": False, "answering": False, "mode": "offline",
                    "estop": False, "text": f"robot offline: {self.error or 'connecting...'}",
                    "joints": {}, "base": None, "busy": self.busy}
        r = self.robot
        st = r.status()
        js = r.joint_state(max_age=None)
        od = r.odometry(max_age=None)
        return {"prefix": self.prefix, "connected": True, "answering": st.answering, "mode": st.mode,
                "estop": st.estop, "stop_reason": st.stop_reason, "text": st.text(), "plan_id": st.plan_id,
                "plan_state": st.plan_state, "progress": st.progress, "warnings": list(st.warnings),
                "joints": {} if js is None else {n: float(v) for n, v in js.as_dict().items()},
                "base": None if od is None else dict(zip(("x", "y", "theta"), (float(v) for v in od.planar))),
                "camera_frames": r.frames_received, "busy": self.busy}

    def require(self):
        if not self.connected:
            raise RobotOffline(f"robot offline: {self.error or 'not connected yet'}; nothing was sent")
        st = self.robot.status()
        if not st.answering:
            raise RobotOffline(f"{st.text()}; nothing was sent")
        return self.robot

    def estop(self) -> dict:
        r = self.robot
        if r is None or not r.is_connected:
            raise RobotOffline("robot offline: the e-stop could not be sent (use the robot's own e-stop)")
        t0 = time.monotonic()
        r.estop()
        if self.hub:
            self.hub.publish({"type": "robot", "event": "estop"})
        return {"estop": True, "sent_in_s": time.monotonic() - t0}

    def clear_estop(self) -> dict:
        r = self.require()
        r.clear_estop()
        return {"estop": False}

    def observation(self):
        return self.require().get_observation()

    def record_look(self, out: Path, frames: int, meta, timeout: float = 30.0) -> int:
        """``frames`` new RGB-D frames with their camera poses, taken after this call, into the
        demo-layout folder ``out`` (the second look after the base move). The first new frame is
        skipped: it may have been exposed while the head was still moving. Raises RobotOffline
        (nothing written) when the camera stops sending or sends no camera pose."""
        from pipeline.demo_store import DemoWriter

        r = self.require()
        latest = r.latest_frame()
        newer = latest.stamp if latest is not None else -math.inf
        got, skip = [], True
        t_end = time.monotonic() + timeout
        while len(got) < frames:
            left = t_end - time.monotonic()
            f = r.wait_frame(min(3.0, left), newer_than=newer) if left > 0 else None
            if f is None:
                raise RobotOffline(f"the robot's camera sent {len(got)} of {frames} frames with a camera pose "
                                   f"within {timeout:.0f} s; nothing was recorded")
            newer = f.stamp
            if not skip and f.T_bc is not None:
                got.append(f)
            skip = False
        with DemoWriter(out, got[0].K, meta) as w:
            for f in got:
                w.add_frame(f.rgb, f.depth_mm, np.asarray(f.T_bc))
        return len(got)

    # ------------------------------------------------------------------ camera

    def jpeg_frame(self, quality: int = 75) -> tuple[bytes, float] | None:
        if not self.connected:
            return None
        f = self.robot.latest_frame()
        if f is None:
            return None
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        return (buf.tobytes(), f.stamp) if ok else None


class Capture:
    """stream / begin / stop: record the robot's RGB-D frames and camera poses into a new demo."""

    def __init__(self, robot: RobotService, demos_dir: Path, hub=None):
        self.robot = robot
        self.demos_dir = Path(demos_dir)
        self.hub = hub
        self.state = "idle"  # idle | streaming | recording
        self.demo_name = ""
        self.frames = 0
        self.last_error = ""
        self.last_demo = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()

    def status(self) -> dict:
        return {"state": self.state, "recording": self.demo_name if self.state == "recording" else "",
                "frames": self.frames, "last_demo": self.last_demo, "error": self.last_error}

    def stream(self) -> dict:
        self.robot.require()
        with self._lock:
            if self.state == "idle":
                self.state = "streaming"
        return self.status()

    def begin(self, name: str | None = None, task: str = "", fps: float = 10.0, max_frames: int = 600) -> dict:
        from .library import check_name

        self.robot.require()
        with self._lock:
            if self.state == "recording":
                return self.status()  # a second "begin capture" changes nothing
            name = check_name(name or time.strftime("capture-%Y%m%d-%H%M%S"))
            if (self.demos_dir / name).exists():
                from .library import LibraryError

                raise LibraryError(f"demo {name!r} already exists", 409)
            self.state, self.demo_name, self.frames, self.last_error = "recording", name, 0, ""
            self._stop.clear()
            self._thread = threading.Thread(target=self._record, args=(name, task, fps, max_frames), daemon=True)
            self._thread.start()
        return self.status()

    def stop(self, timeout: float = 10.0) -> dict:
        with self._lock:
            if self.state != "recording":
                self.state = "idle"
                return self.status()
            self._stop.set()
            t = self._thread
        if t is not None:
            t.join(timeout)
        return self.status()

    def _record(self, name: str, task: str, fps: float, max_frames: int) -> None:
        from pipeline.demo_store import DemoMeta, DemoWriter

        r = self.robot.robot
        period = 1.0 / max(fps, 0.1)
        try:
            first = r.wait_frame(3.0)
            if first is None:
                raise RobotOffline("no camera frame from the robot within 3 s; nothing recorded")
            torso = float("nan")
            try:
                torso = float(r.get_observation().torso)
            except HRT1Error:
                pass
            meta = DemoMeta(task=task, fps=fps, extra={"role": "capture", "source": f"robot {r.prefix}",
                                                      **({"torso": torso} if math.isfinite(torso) else {})})
            with DemoWriter(self.demos_dir / name, first.K, meta) as w:
                last = -math.inf
                t_next = time.monotonic()
                while not self._stop.is_set() and w.num_frames < max_frames:
                    f = r.wait_frame(1.0, newer_than=last)
                    if f is None:
                        raise RobotOffline("the robot's camera stopped sending frames; the capture was discarded")
                    last = f.stamp
                    if time.monotonic() < t_next:
                        continue
                    t_next += period
                    if f.T_bc is None:
                        continue
                    w.add_frame(f.rgb, f.depth_mm, np.asarray(f.T_bc))
                    self.frames = w.num_frames
                if w.num_frames == 0:
                    raise RobotOffline("no frame with a camera pose was received; nothing recorded")
            self.last_demo = name
            if self.hub:
                self.hub.publish({"type": "capture", "event": "saved", "demo": name, "frames": self.frames})
        except Exception as exc:  # noqa: BLE001 - the page shows it
            self.last_error = str(exc)
            log.warning("capture %s failed: %s", name, exc)
        finally:
            with self._lock:
                self.state = "idle"
                self.demo_name = ""
