"""Executions: one attempt to repeat a demo, every step recorded.

demo + live frames -> alignment per object (jobs) -> the operator's approvals -> Stage I plan
(job ``plan_base``) -> base motion (robot) -> Stage II plan (job ``plan_joints``) -> execution on
the robot -> executed trajectory + tracking error. Nothing is sent to a robot unless every object
pose of the execution was approved and the Stage II plan passed its checks; ``execute`` is
idempotent (one click, one run).
"""
from __future__ import annotations

import json
import logging
import math
import threading
import time
import types
from pathlib import Path

import numpy as np

from pipeline.errors import HRT1Error

from .store import Store, new_id

log = logging.getLogger(__name__)


class ExecutionError(HRT1Error):
    def __init__(self, message: str, status: int = 409):
        self.status = status
        super().__init__(message)


class Executions:
    def __init__(self, store: Store, data: Path, jobs, robot, library, hub):
        self.store = store
        self.data = Path(data)
        self.jobs = jobs
        self.robot = robot
        self.library = library
        self.hub = hub
        self._locks: dict[str, threading.RLock] = {}
        self._glock = threading.Lock()
        self.view = None  # the 3D view, told when an execution changes
        jobs.on_done(self._on_job_done)

    def _lock(self, ex_id: str) -> threading.RLock:
        with self._glock:
            return self._locks.setdefault(ex_id, threading.RLock())

    def dir(self, ex_id: str) -> Path:
        d = self.data / "executions" / ex_id
        d.mkdir(parents=True, exist_ok=True)
        return d

    # ------------------------------------------------------------------ records

    def get(self, ex_id: str) -> dict:
        doc = self.store.get_execution(ex_id)
        if doc is None:
            raise ExecutionError(f"execution {ex_id!r} not found", 404)
        return doc

    def list(self) -> list[dict]:
        return self.store.list_executions()

    def _save(self, doc: dict, step: str | None = None, status: str = "", detail: dict | None = None) -> None:
        doc = {k: v for k, v in doc.items() if k != "steps"}
        self.store.save_execution(doc["id"], doc)
        if step:
            self.store.add_step(doc["id"], step, status, detail)
        self.hub.publish({"type": "execution", "id": doc["id"], "status": doc["status"], "step": step or ""})
        if self.view is not None:
            try:
                self.view.execution_changed(doc["id"])
            except Exception:  # noqa: BLE001 - the 3D view must never break the record
                log.exception("3D view update failed")

    # ------------------------------------------------------------------ create + align

    def create(self, demo: str, live: str, align_source: str = "auto") -> dict:
        dsum = self.library.summary(demo)
        self.library.summary(live)
        if not dsum.get("ok"):
            raise ExecutionError(f"demo {demo!r} is not readable: {dsum.get('error')}", 422)
        tr = (dsum.get("derived") or {}).get("transfer")
        if not tr or not tr.get("key"):
            raise ExecutionError(f"demo {demo!r} has no gripper trajectory yet: run the 'transfer' job first", 409)
        objs = dsum.get("objects") or {}
        roles = {r: n for r, n in objs.items() if n}
        if not roles.get("manipulated"):
            raise ExecutionError(f"demo {demo!r} names no manipulated object in meta.json", 422)
        ex_id = new_id("exe")
        doc = {"id": ex_id, "demo": demo, "live": live, "status": "aligning", "created": time.time(),
               "transfer_key": tr["key"], "primary": roles["manipulated"], "secondary": roles.get("secondary"),
               "objects": {}, "base": None, "base_motion": None, "trajectory": None, "run": None, "error": ""}
        self.store.insert_execution(ex_id, demo, live, doc)
        self.store.add_step(ex_id, "created", "ok", {"demo": demo, "live": live, "transfer": tr["key"]})
        for role, name in roles.items():
            job = self.jobs.submit("align", {"demo": demo, "live": live, "object": name},
                                   {"source": align_source}, execution=ex_id)
            doc["objects"][name] = {"role": role, "job": job["id"], "status": job["status"], "approved": None}
            self.store.add_step(ex_id, f"align {name}", "queued", {"job": job["id"]})
        self._save(doc)
        for o in list(doc["objects"].values()):  # a reused result is done already
            job = self.store.get_job(o["job"])
            if job and job["status"] not in ("queued", "running"):
                self._on_job_done(job)
        return self.get(ex_id)

    def _on_job_done(self, job: dict) -> None:
        ex_id = job.get("execution")
        if not ex_id:
            return
        with self._lock(ex_id):
            doc = self.store.get_execution(ex_id)
            if doc is None:
                return
            kind, ok = job["kind"], job["status"] == "succeeded"
            if kind == "align":
                name = job["inputs"]["object"]
                o = doc["objects"].get(name)
                if o is None or o["job"] != job["id"]:
                    return
                o["status"] = job["status"]
                if ok:
                    r = job["result"]
                    o.update(delta_T=r["delta_T"], score=r["score"], flagged=bool(r["flagged"]), source=r["source"])
                else:
                    o["error"] = job["error"]
                if all(v["status"] not in ("queued", "running") for v in doc["objects"].values()):
                    failed = [n for n, v in doc["objects"].items() if v["status"] != "succeeded"]
                    doc["status"] = "align_failed" if failed else "awaiting_approval"
                    if failed:
                        doc["error"] = "; ".join(f"{n}: {doc['objects'][n].get('error')}" for n in failed)
                self._save(doc, f"align {name}", job["status"], {"job": job["id"], "error": job["error"],
                                                                  "score": o.get("score"), "flagged": o.get("flagged")})
            elif kind == "plan_base":
                if (doc.get("base") or {}).get("job") != job["id"]:
                    return
                doc["base"].update(status=job["status"], error=job["error"])
                if ok:
                    doc["base"].update(job["result"])
                    doc["status"] = "base_planned"
                else:
                    doc["status"], doc["error"] = "approved", f"base optimization failed: {job['error']}"
                self._save(doc, "optimize base", job["status"], {"job": job["id"], "error": job["error"],
                                                                 "base": (job["result"] or {}).get("base")})
            elif kind == "plan_joints":
                if (doc.get("trajectory") or {}).get("job") != job["id"]:
                    return
                doc["trajectory"].update(status=job["status"], error=job["error"])
                if ok:
                    doc["trajectory"].update(job["result"])
                    doc["status"] = "trajectory_planned" if job["result"]["passed"] else "plan_rejected"
                    if not job["result"]["passed"]:
                        doc["error"] = f"the plan failed its checks: {job['result']['checks']}"
                else:
                    doc["status"], doc["error"] = "base_moved", f"trajectory optimization failed: {job['error']}"
                self._save(doc, "optimize trajectory", job["status"], {"job": job["id"], "error": job["error"],
                                                                       "checks": (job["result"] or {}).get("checks")})

    # ------------------------------------------------------------------ approvals

    def approve(self, ex_id: str, obj: str, approved: bool, note: str = "") -> dict:
        with self._lock(ex_id):
            doc = self.get(ex_id)
            o = doc["objects"].get(obj)
            if o is None:
                raise ExecutionError(f"execution {ex_id} has no object {obj!r} (objects: "
                                     f"{', '.join(doc['objects'])})", 404)
            if o["status"] != "succeeded":
                raise ExecutionError(f"the pose of {obj!r} is not estimated yet ({o['status']}); wait for its "
                                     "align job", 409)
            if doc.get("run"):
                raise ExecutionError("this execution already ran; start a new one to change approvals", 409)
            o["approved"] = bool(approved)
            o["note"] = note
            vals = [v.get("approved") for v in doc["objects"].values()]
            if any(v is False for v in vals):
                doc["status"] = "rejected"
            elif all(v is True for v in vals):
                doc["status"] = "approved" if doc["status"] in ("awaiting_approval", "rejected") else doc["status"]
            else:
                doc["status"] = "awaiting_approval"
            # a change of approval invalidates the plans made after it
            if not approved:
                doc["base"] = doc["trajectory"] = None
            self._save(doc, f"{'approve' if approved else 'reject'} {obj}", "ok", {"note": note})
            return self.get(ex_id)

    def _all_approved(self, doc: dict) -> bool:
        return bool(doc["objects"]) and all(v.get("approved") is True for v in doc["objects"].values())

    # ------------------------------------------------------------------ planning

    def _torso(self, doc: dict) -> float:
        live = self.data / "demos" / doc["live"] / "meta.json"
        try:
            meta = json.loads(live.read_text())
            if isinstance(meta.get("torso"), (int, float)):
                return float(meta["torso"])
        except (OSError, ValueError):
            pass
        from .stages import truth_dir_for

        td = truth_dir_for(self.data, doc["demo"])
        truth = td / "truth.json" if td is not None else None
        if truth is not None:
            return float(json.loads(truth.read_text())["robot"]["live"]["torso"])
        if self.robot.connected:
            try:
                return float(self.robot.observation().torso)
            except HRT1Error:
                pass
        return 0.0

    def _q_arm(self) -> list | None:
        if not self.robot.connected:
            return None
        try:
            q = self.robot.observation().q_arm
            return [float(v) for v in q] if np.all(np.isfinite(q)) else None
        except HRT1Error:
            return None

    def optimize_base(self, ex_id: str, params: dict | None = None) -> dict:
        with self._lock(ex_id):
            doc = self.get(ex_id)
            if not self._all_approved(doc):
                raise ExecutionError("approve every object's pose first (nothing is planned on an unchecked pose)")
            if doc.get("run"):
                raise ExecutionError("this execution already ran; start a new one", 409)
            if (doc.get("base") or {}).get("status") in ("queued", "running"):
                return doc
            deltas = {n: o["delta_T"] for n, o in doc["objects"].items()}
            inputs = {"demo": doc["demo"], "live": doc["live"], "execution": ex_id, "deltas": deltas,
                      "primary": doc["primary"], "secondary": doc.get("secondary"),
                      "transfer_key": doc["transfer_key"], "torso": self._torso(doc), "q_start": self._q_arm()}
            job = self.jobs.submit("plan_base", inputs, params or {}, execution=ex_id)
            doc["base"] = {"job": job["id"], "status": job["status"], "torso": inputs["torso"]}
            doc["trajectory"] = None
            doc["base_motion"] = None
            doc["status"] = "planning_base"
            self._save(doc, "optimize base", "queued", {"job": job["id"]})
        if job["status"] not in ("queued", "running"):
            self._on_job_done(job)
        return self.get(ex_id)

    def move_base(self, ex_id: str) -> dict:
        with self._lock(ex_id):
            doc = self.get(ex_id)
            b = doc.get("base") or {}
            if b.get("status") != "succeeded":
                raise ExecutionError("optimize the base first")
            if (doc.get("base_motion") or {}).get("status") == "moving":
                return doc
            robot = self.robot.require()
            od = robot.odometry()
            if od is None:
                raise ExecutionError("no fresh odometry from the robot; cannot drive the base", 503)
            doc["base_motion"] = {"status": "moving", "goal": b["base"], "odom_start": list(od.planar),
                                  "started": time.time()}
            doc["status"] = "moving_base"
            self._save(doc, "move base", "started", {"goal": b["base"]})
        threading.Thread(target=self._drive, args=(ex_id, dict(b["base"]), float(b.get("torso", 0.0))),
                         daemon=True).start()
        return self.get(ex_id)

    def _drive(self, ex_id: str, goal: dict, torso: float) -> None:
        from pipeline.geometry import invert, planar_T

        robot = self.robot.robot
        self.robot.busy = "driving the base"
        detail: dict = {}
        try:
            res = robot.drive_base((goal["x"], goal["y"], goal["theta"]), frame="base", timeout=60.0)
            detail = {"reached": res.reached, "position_error_m": res.position_error,
                      "heading_error_rad": res.heading_error, "seconds": res.seconds, "reason": res.reason}
            if res.reached:
                self._set_torso(robot, torso)
                detail["torso"] = torso
            od = robot.odometry(max_age=None)
            with self._lock(ex_id):
                doc = self.get(ex_id)
                bm = doc["base_motion"]
                T_o_old = planar_T(*bm["odom_start"])
                T_o_new = planar_T(*od.planar)
                bm.update(detail, odom_end=list(od.planar), T_new_old=(invert(T_o_new) @ T_o_old).tolist(),
                          status="succeeded" if res.reached else "failed", finished=time.time())
                doc["status"] = "base_moved" if res.reached else "base_planned"
                if not res.reached:
                    doc["error"] = f"the base did not reach its goal: {res.reason}"
                self._save(doc, "move base", bm["status"], detail)
        except Exception as exc:  # noqa: BLE001 - recorded and shown
            with self._lock(ex_id):
                doc = self.get(ex_id)
                doc["base_motion"].update(status="failed", error=str(exc))
                doc["status"], doc["error"] = "base_planned", f"base motion failed: {exc}"
                self._save(doc, "move base", "failed", {"error": str(exc)})
        finally:
            self.robot.busy = ""

    @staticmethod
    def _set_torso(robot, torso: float) -> None:
        obs = robot.get_observation()
        if abs(obs.torso - torso) < 0.005:
            return
        model = robot.model
        names = tuple(model.arm_joints) + (model.torso_joint,)
        d = torso - obs.torso
        dur = max(1.0, 0.5 * np.pi * abs(d) / 0.07)  # cosine profile, peak 0.07 m/s (limit 0.1)
        t = np.linspace(0.0, dur, 40)
        s = 0.5 * (1 - np.cos(np.pi * t / dur))
        sd = 0.5 * np.pi / dur * np.sin(np.pi * t / dur)
        q = np.column_stack([np.tile(obs.q_arm, (len(t), 1)), obs.torso + s * d])
        qd = np.column_stack([np.zeros((len(t), 7)), sd * d])
        robot.execute(robot.new_plan(t, q, qd, joint_names=names), timeout=dur + 10.0)

    def optimize_trajectory(self, ex_id: str, params: dict | None = None) -> dict:
        with self._lock(ex_id):
            doc = self.get(ex_id)
            bm = doc.get("base_motion") or {}
            if bm.get("status") != "succeeded":
                raise ExecutionError("move the base to the optimized pose first")
            if (doc.get("trajectory") or {}).get("status") in ("queued", "running"):
                return doc
            torso = float((doc.get("base") or {}).get("torso", 0.0))
            if self.robot.connected:
                try:
                    torso = float(self.robot.observation().torso)
                except HRT1Error:
                    pass
            inputs = {"execution": ex_id, "T_new_old": bm["T_new_old"], "q_start": self._q_arm(),
                      "torso": round(torso, 4)}
            job = self.jobs.submit("plan_joints", inputs, params or {}, execution=ex_id)
            doc["trajectory"] = {"job": job["id"], "status": job["status"]}
            doc["status"] = "planning_trajectory"
            self._save(doc, "optimize trajectory", "queued", {"job": job["id"]})
        if job["status"] not in ("queued", "running"):
            self._on_job_done(job)
        return self.get(ex_id)

    # ------------------------------------------------------------------ execute

    def execute(self, ex_id: str) -> tuple[dict, bool]:
        """(record, started): a second click returns the run in progress (or done) unchanged."""
        with self._lock(ex_id):
            doc = self.get(ex_id)
            if doc.get("run"):
                return doc, False
            if not self._all_approved(doc):
                raise ExecutionError("not every object pose of this execution is approved: nothing was sent")
            tr = doc.get("trajectory") or {}
            if tr.get("status") != "succeeded":
                raise ExecutionError("optimize the trajectory first: nothing was sent")
            if not tr.get("passed"):
                raise ExecutionError(f"the plan did not pass its checks ({tr.get('checks')}): nothing was sent")
            robot = self.robot.require()
            st = robot.status()
            if st.estop:
                raise ExecutionError("the robot's e-stop is latched: clear it first; nothing was sent")
            data = json.loads((self.dir(ex_id) / tr["plan"]).read_text())
            plan = self._plan_from_now(robot, data)
            doc["run"] = {"status": "executing", "plan_id": plan.plan_id, "checksum": plan.checksum,
                          "started": time.time(), "duration_s": plan.duration}
            doc["status"] = "executing"
            self._save(doc, "execute", "started", {"plan_id": plan.plan_id, "duration_s": plan.duration})
        threading.Thread(target=self._run, args=(ex_id, plan, data), daemon=True).start()
        return self.get(ex_id), True

    @staticmethod
    def _plan_from_now(robot, data: dict):
        """The Stage II plan, preceded by a rest-to-rest move from the arm's current joints to its
        first waypoint (the standoff pose), timed at most 2/3 of each joint's velocity limit."""
        names = tuple(data["joint_names"])
        t = np.asarray(data["timed"]["t"], float)
        q = np.asarray(data["timed"]["q"], float)
        qd = np.asarray(data["timed"]["qd"], float)
        obs = robot.get_observation()
        q_now = np.array([obs.joints[n] for n in names])
        vlim = np.array([robot.model.velocity_limit[n] for n in names]) if hasattr(robot.model, "velocity_limit") \
            else np.array(robot.model.arm_velocity_limit)
        lead = float(np.max(1.5 * np.abs(q[0] - q_now) / (0.66 * vlim))) + 0.3
        t_all = np.concatenate([[0.0], t - t[0] + lead])
        q_all = np.vstack([q_now, q])
        qd_all = np.vstack([np.zeros(len(names)), qd])
        data["timed"]["waypoint_times"] = [w - t[0] + lead for w in data["timed"].get("waypoint_times", [])]
        return robot.new_plan(t_all, q_all, qd_all, joint_names=names)

    def _gripper_schedule(self, data: dict) -> list[tuple[float, float]]:
        closed = data.get("gripper_closed") or []
        wt = data["timed"].get("waypoint_times") or []
        out, prev = [], None
        for c, t in zip(closed, wt):
            if prev is not None and c != prev:
                out.append((float(t), 0.0 if c else 0.1))
            prev = c
        return out

    def _run(self, ex_id: str, plan, data: dict) -> None:
        from robot_bridge.tracking import tracking_error

        robot = self.robot.robot
        self.robot.busy = "executing a plan"
        run: dict = {}
        try:
            h = robot.send_plan(plan)
            t0 = time.monotonic()
            for t_switch, gap in self._gripper_schedule(data):
                while time.monotonic() - t0 < t_switch and h.state not in ("succeeded", "aborted", "refused"):
                    time.sleep(0.01)
                if h.state in ("aborted", "refused"):
                    break
                try:
                    robot.gripper(gap)
                except HRT1Error as exc:
                    log.warning("gripper command not sent: %s", exc)
            res = h.wait(timeout=plan.duration + 10.0)
            run = {"status": "succeeded" if res.ok else "failed", "state": res.state, "reason": res.reason,
                   "seconds": res.seconds, "finished": time.time()}
            if res.state in ("no_ack", "timeout"):
                run["reason"] = (f"{res.reason}. The robot may have disconnected mid-execution "
                                 f"({self.robot.status()['text']})")
            ex = res.executed
            if ex is not None and len(ex.t):
                from pipeline.demo_store import write_npz_atomic

                write_npz_atomic(self.dir(ex_id) / "executed.npz", t=ex.t, q=ex.q, qd=ex.qd,
                                 T_be=ex.T_be if ex.T_be is not None else np.zeros((0, 4, 4)),
                                 joint_names=np.array(ex.joint_names))
                m = tracking_error(plan, ex, robot.model, torso=float(data.get("torso_lift", 0.0)))
                run["tracking"] = {k: (float(v) if isinstance(v, (int, float, np.floating)) and math.isfinite(v)
                                       else None) for k, v in m.to_dict().items()}
                run["executed"] = "executed.npz"
                run["samples"] = int(len(ex.t))
        except Exception as exc:  # noqa: BLE001 - recorded and shown
            run = {"status": "failed", "reason": f"{type(exc).__name__}: {exc}", "finished": time.time()}
        finally:
            self.robot.busy = ""
        with self._lock(ex_id):
            doc = self.get(ex_id)
            doc["run"].update(run)
            doc["status"] = "done" if run["status"] == "succeeded" else "execution_failed"
            if run["status"] != "succeeded":
                doc["error"] = f"execution {run.get('state', 'failed')}: {run.get('reason', '')}"
            self._save(doc, "execute", run["status"], {k: v for k, v in run.items() if k != "status"})
