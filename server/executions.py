"""Executions: one attempt to repeat a demo, every step recorded.

demo + live frames -> alignment per object (jobs) -> the operator's approvals -> Stage I plan
(job ``plan_base``) -> base motion (robot) -> **the second look** -> Stage II plan (job
``plan_joints``) -> execution on the robot -> executed trajectory + tracking error. Nothing is
sent to a robot unless every object pose of the execution was approved and the Stage II plan
passed its checks; ``execute`` is idempotent (one click, one run).

The execution (as the e2e harness's, :func:`pipeline.planning.segments.gripper_pieces`): the
gripper never closes or opens while the arm moves. The plan is cut at the waypoints where the
gripper state changes; each piece is timed rest-to-rest by TOPP-RA on the planner's path
parameter (``s_waypoints`` of the plan) and sent as its own plan (consecutive ids, each checked by
the robot); the arm comes to rest at the grasp waypoint, the gripper closes and the arm waits for
it (at least ``GRIPPER_DWELL``), then the next piece; the same at the release. The record names
every piece, the gripper's switches with what the robot reports holding after each (the
simulated Fetch's ``attached``), the executed samples of all pieces one after the other, and
one tracking error over them.

The second look (closed loop, the default of ``optimize_trajectory``; the paper ran open loop
here, so the drift of the drive went into the arm's trajectory): with the base at its Stage I
pose the head is pointed at where the first look put the objects (moved by the odometry's
T_new_old), N = 5 new frames are recorded into a demo-layout folder ``<execution>-look<k>``,
the objects are segmented on them (job ``understand``, hands off, one box prompt per object:
the first look's object points moved by T_new_old and projected into the new camera, grown by
15 %), every object is aligned demo -> new frames (jobs ``align``), and Stage II plans from the
reference rebuilt from those poses and the new frames' T_bc (no odometry in it). The record
keeps the look's folder, scores, and T_new_old from odometry and from the look: their
difference is the drift that was corrected.

Approval rule of the second look: a new pose that the alignment flags (its calibrated score
threshold) stops the execution for the operator (``approve(..., look="second")``); a pose that
is not flagged is approved automatically, which is allowed only because the operator approved
that object's first-look pose (the first look's approvals are required before Stage I).
``closed_loop=False`` plans open loop, as the paper did.
"""
from __future__ import annotations

import json
import logging
import math
import threading
import time
from pathlib import Path

import numpy as np

from pipeline.errors import HRT1Error, InputError

from .store import Store, new_id

log = logging.getLogger(__name__)

LOOK_FRAMES = 5  # N live frames of a look (the paper's N = 5)
GRIPPER_DWELL = 1.0  # [s] at least this long the arm rests while the gripper closes / opens (its travel)
OPEN_GAP = 0.1  # [m] finger gap of the open gripper
FINAL_PLAN = ("succeeded", "aborted", "refused")


class ExecutionError(HRT1Error):
    def __init__(self, message: str, status: int = 409):
        self.status = status
        super().__init__(message)


class RobotDisconnected(HRT1Error):
    """The robot stopped answering while a plan ran."""


_SILENCE_S = 1.0  # [s] without a robot status (beyond the client's 1 s staleness) = disconnected


def _follow(robot, h, deadline: float, until: float | None = None) -> str | None:
    """Wait while plan ``h`` runs: its final state, None at ``until`` (monotonic), "timeout" at
    ``deadline``, or "disconnected" when the robot's status stays stale for ``_SILENCE_S``."""
    silent_since = None
    while h.state not in FINAL_PLAN:
        now = time.monotonic()
        if until is not None and now >= until:
            return None
        if now >= deadline:
            return "timeout"
        if robot.status().answering:
            silent_since = None
        elif silent_since is None:
            silent_since = now
        elif now - silent_since > _SILENCE_S:
            return "disconnected"
        time.sleep(0.02)
    return h.state


def _pose_from(o: dict, r: dict) -> None:
    """An object's record from its align job's result (the flag is the alignment's own)."""
    o.update(delta_T=r["delta_T"], score=r["score"], flagged=bool(r["flagged"]), flag_below=r.get("flag_below"),
             source=r["source"])


class Executions:
    def __init__(self, store: Store, data: Path, jobs, robot, library, hub):
        self.store = store
        self.data = Path(data)
        self.jobs = jobs
        self.robot = robot
        self.library = library
        self.hub = hub
        self._locks: dict[str, threading.RLock] = {}
        self._looks: dict[str, threading.Thread] = {}  # execution -> its second look's thread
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
               "objects": {}, "base": None, "base_motion": None, "relook": None, "trajectory": None, "run": None,
               "error": ""}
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
            rl = doc.get("relook") or {}
            if kind == "understand" and (rl.get("understand") or {}).get("job") == job["id"]:
                self._relook_segmented(doc, job)
            elif kind == "align" and (rl.get("objects") or {}).get(job["inputs"]["object"], {}).get("job") == job["id"]:
                self._relook_object_aligned(doc, job)
            elif kind == "align":
                name = job["inputs"]["object"]
                o = doc["objects"].get(name)
                if o is None or o["job"] != job["id"]:
                    return
                o["status"] = job["status"]
                if ok:
                    _pose_from(o, job["result"])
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

    # ------------------------------------------------------------------ the second look (closed loop)

    def _look_again(self, ex_id: str, frames: int) -> None:
        """Point the head at the objects, record the look, submit its segmentation (thread)."""
        from pipeline.demo_store import DemoMeta, open_demo

        from .stages import box_prompt, object_points_b

        try:
            doc = self.get(ex_id)
            rl = doc["relook"]
            T_no = np.asarray(doc["base_motion"]["T_new_old"], float)
            names = list(doc["objects"])  # the manipulated object first: segmentation order
            first = self.data / "demos" / doc["live"]
            P = {n: object_points_b(first, n) for n in names}
            P = {n: p @ T_no[:3, :3].T + T_no[:3, 3] for n, p in P.items()}  # expected, in the new base frame
            pan, tilt = self._point_head(np.mean([p.mean(0) for p in P.values()], axis=0) + [0.0, 0.0, 0.03])
            self._relook_update(ex_id, "capturing", "look again", "head pointed",
                                {"head": {"pan": pan, "tilt": tilt}})
            meta = DemoMeta(task=doc.get("task", ""), objects={"manipulated": doc["primary"],
                                                               "secondary": doc.get("secondary")},
                            extra={"role": "relook", "execution": ex_id, "source": f"robot {self.robot.prefix}"})
            out = self.data / "demos" / rl["live"]
            self.robot.record_look(out, frames, meta)
            look = open_demo(out, check="structure")
            prompts = {}
            for n in names:
                box = box_prompt(P[n], look.T_bc(0), look.K, look.depth_m(0).shape)
                if box is None:
                    raise ExecutionError(f"{n} is not in the second look's view where the first look and the "
                                         "odometry put it; plan open loop (closed_loop: false) or move the base again")
                prompts[n] = box
            with self._lock(ex_id):
                doc = self.get(ex_id)
                job = self.jobs.submit("understand", {"demo": rl["live"]},
                                       {"hands": "none", "objects": "classical", "prompts": prompts}, execution=ex_id)
                doc["relook"].update(status="segmenting", prompts=prompts, understand={"job": job["id"],
                                                                                       "status": job["status"]})
                self._save(doc, "look again", "recorded", {"live": rl["live"], "frames": frames, "job": job["id"]})
            if job["status"] not in ("queued", "running"):
                self._on_job_done(self.store.get_job(job["id"]))
        except Exception as exc:  # noqa: BLE001 - recorded and shown
            log.warning("second look of %s failed: %s", ex_id, exc)
            self._relook_failed(ex_id, f"{type(exc).__name__}: {exc}" if not isinstance(exc, HRT1Error) else str(exc))

    def _relook_busy(self, ex_id: str, doc: dict) -> bool:
        """The second look is still under way: its thread alive, or its jobs queued or running
        (a look that a restart interrupted is not: optimize-trajectory starts a new one)."""
        rl = doc.get("relook") or {}
        st = rl.get("status")
        if st in ("pointing_head", "capturing"):
            t = self._looks.get(ex_id)
            return t is not None and t.is_alive()
        jobs = [(rl.get("understand") or {}).get("job")] if st == "segmenting" else \
            [o.get("job") for o in (rl.get("objects") or {}).values()] if st == "aligning" else []
        return any((self.store.get_job(j) or {}).get("status") in ("queued", "running") for j in jobs if j)

    def _point_head(self, p_b) -> tuple[float, float]:
        from pipeline.synth.camera import point_head_at

        robot = self.robot.require()
        obs = robot.get_observation()
        pan, tilt, _ = point_head_at(robot.model, float(obs.torso), np.asarray(p_b, float),
                                     pan0=float(obs.joints.get("head_pan_joint", 0.0)),
                                     tilt0=float(obs.joints.get("head_tilt_joint", 0.8)))
        return robot.move_head(pan, tilt, wait=10.0)

    def _relook_update(self, ex_id: str, status: str, step: str, step_status: str, fields: dict) -> None:
        with self._lock(ex_id):
            doc = self.get(ex_id)
            doc["relook"].update(fields, status=status)
            self._save(doc, step, step_status, fields)

    def _relook_failed(self, ex_id: str, why: str) -> None:
        with self._lock(ex_id):
            doc = self.get(ex_id)
            if doc.get("relook") is None:
                return
            self._fail_relook(doc, why)

    def _fail_relook(self, doc: dict, why: str) -> None:
        doc["relook"].update(status="failed", error=why, finished=time.time())
        doc["status"] = "base_moved"
        doc["error"] = (f"second look failed: {why}. Look again (optimize trajectory) or plan open loop "
                        "(closed_loop: false)")
        self._save(doc, "look again", "failed", {"error": why})

    def _relook_segmented(self, doc: dict, job: dict) -> None:
        rl = doc["relook"]
        rl["understand"]["status"] = job["status"]
        if job["status"] != "succeeded":
            return self._fail_relook(doc, f"segmenting the new frames failed: {job['error']}")
        missing = [n for n in doc["objects"] if n not in (job["result"] or {}).get("masks", [])]
        if missing:
            return self._fail_relook(doc, f"no mask of {', '.join(missing)} on the new frames")
        params = {"source": "align", **({"flag_below": rl["flag_below"]} if rl.get("flag_below") is not None else {})}
        jobs = []
        for name, o in doc["objects"].items():
            j = self.jobs.submit("align", {"demo": doc["demo"], "live": rl["live"], "object": name}, params,
                                 execution=doc["id"])
            rl.setdefault("objects", {})[name] = {"role": o["role"], "job": j["id"], "status": j["status"],
                                                  "approved": None}
            jobs.append(j)
        rl["status"] = "aligning"
        self._save(doc, "look again", "segmented", {"job": job["id"], "align_jobs": [j["id"] for j in jobs]})
        for j in jobs:  # a failed-at-once job (stage not installed) is final already
            if j["status"] not in ("queued", "running"):
                self._on_job_done(self.store.get_job(j["id"]))

    def _relook_object_aligned(self, doc: dict, job: dict) -> None:
        rl = doc["relook"]
        name = job["inputs"]["object"]
        o = rl["objects"][name]
        o["status"] = job["status"]
        if job["status"] == "succeeded":
            _pose_from(o, job["result"])
        else:
            o["error"] = job["error"]
        self._save(doc, f"align {name} (second look)", job["status"],
                   {"job": job["id"], "error": job["error"], "score": o.get("score"), "flagged": o.get("flagged")})
        if any(v["status"] in ("queued", "running") for v in rl["objects"].values()):
            return
        failed = [n for n, v in rl["objects"].items() if v["status"] != "succeeded"]
        if failed:
            return self._fail_relook(doc, "; ".join(f"alignment of {n} failed: {rl['objects'][n].get('error')}"
                                                    for n in failed))
        self._relook_drift(doc)
        for n, v in rl["objects"].items():  # the approval rule (module docstring)
            if not v.get("flagged") and doc["objects"][n].get("approved") is True:
                v.update(approved=True, approved_by="auto", note="not flagged; its first-look pose was approved")
        waiting = [n for n, v in rl["objects"].items() if v.get("approved") is not True]
        if waiting:
            rl["status"] = "awaiting_approval"
            doc["status"] = "awaiting_second_look_approval"
            self._save(doc, "look again", "awaiting approval", {"flagged": waiting})
            return
        rl["status"] = "approved"
        self._save(doc, "look again", "approved", {"auto": list(rl["objects"])})
        self._plan_closed_loop(doc)

    def _relook_drift(self, doc: dict) -> None:
        """T_new_old as the two looks see it (per object, and the primary's as the estimate) and
        its difference from the odometry's: the drift the closed loop corrects."""
        from pipeline.demo_store import open_demo

        from .stages import base_motion_from_looks, pose_difference

        rl = doc["relook"]
        T_bc1 = open_demo(self.data / "demos" / doc["live"], check="structure").T_bc(0)
        T_bc2 = open_demo(self.data / "demos" / rl["live"], check="structure").T_bc(0)
        T_odom = np.asarray(doc["base_motion"]["T_new_old"], float)
        per = {n: base_motion_from_looks(T_bc1, doc["objects"][n]["delta_T"], T_bc2, v["delta_T"])
               for n, v in rl["objects"].items()}
        T_look = per[doc["primary"]]
        rl["T_new_old_odom"] = T_odom.tolist()
        rl["T_new_old_look"] = T_look.tolist()
        rl["drift"] = pose_difference(T_odom, T_look)
        rl["drift_per_object"] = {n: pose_difference(T_odom, T) for n, T in per.items()}
        T_true = doc["base_motion"].get("T_new_old_truth")
        if T_true is not None:  # simulation: how far each estimate is from the true base motion
            rl["error_vs_truth"] = {"odometry": pose_difference(np.asarray(T_true), T_odom),
                                    "second_look": pose_difference(np.asarray(T_true), T_look)}

    def _plan_closed_loop(self, doc: dict) -> None:
        rl = doc["relook"]
        inputs = {"execution": doc["id"], "closed_loop": True, "demo": doc["demo"], "live": rl["live"],
                  "deltas": {n: v["delta_T"] for n, v in rl["objects"].items()}, "primary": doc["primary"],
                  "secondary": doc.get("secondary"), "transfer_key": doc["transfer_key"],
                  "torso": rl.get("torso", float((doc.get("base") or {}).get("torso", 0.0))), "q_start": self._q_arm()}
        job = self.jobs.submit("plan_joints", inputs, rl.get("plan_params") or {}, execution=doc["id"])
        doc["trajectory"] = {"job": job["id"], "status": job["status"], "closed_loop": True, "live": rl["live"]}
        doc["status"] = "planning_trajectory"
        self._save(doc, "optimize trajectory", "queued", {"job": job["id"], "closed_loop": True})
        if job["status"] not in ("queued", "running"):
            self._on_job_done(self.store.get_job(job["id"]))

    # ------------------------------------------------------------------ approvals

    def approve(self, ex_id: str, obj: str, approved: bool, note: str = "", look: str = "first") -> dict:
        """The operator's pose check of ``obj``: of the first look, or (``look="second"``) of the
        second look after the base move, whose approval lets Stage II plan from it."""
        if look == "second":
            return self._approve_second(ex_id, obj, approved, note)
        if look != "first":
            raise ExecutionError(f"look must be 'first' or 'second', got {look!r}", 422)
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
                doc["base"] = doc["trajectory"] = doc["relook"] = None
            self._save(doc, f"{'approve' if approved else 'reject'} {obj}", "ok", {"note": note})
            return self.get(ex_id)

    def _approve_second(self, ex_id: str, obj: str, approved: bool, note: str) -> dict:
        with self._lock(ex_id):
            doc = self.get(ex_id)
            rl = doc.get("relook") or {}
            o = (rl.get("objects") or {}).get(obj)
            if o is None:
                raise ExecutionError(f"execution {ex_id} has no second-look pose of {obj!r} (optimize the trajectory "
                                     "with closed_loop after the base move first)", 404 if rl else 409)
            if rl.get("status") not in ("awaiting_approval", "approved") or o["status"] != "succeeded":
                raise ExecutionError(f"the second look's pose of {obj!r} is not waiting for a check "
                                     f"(second look {rl.get('status')}, pose {o['status']})", 409)
            if doc.get("run"):
                raise ExecutionError("this execution already ran; start a new one to change approvals", 409)
            o.update(approved=bool(approved), approved_by="operator", note=note)
            step = f"{'approve' if approved else 'reject'} {obj} (second look)"
            if not approved:
                rl["status"] = "rejected"
                doc["status"], doc["trajectory"] = "base_moved", None
                doc["error"] = (f"the second look's pose of {obj} was rejected: look again (optimize trajectory) or "
                                "plan open loop (closed_loop: false)")
                self._save(doc, step, "ok", {"note": note})
            elif all(v.get("approved") is True for v in rl["objects"].values()) and rl["status"] != "approved":
                rl["status"] = "approved"
                doc["error"] = ""
                self._save(doc, step, "ok", {"note": note})
                self._plan_closed_loop(doc)
            else:
                self._save(doc, step, "ok", {"note": note})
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
            gt = robot.ground_truth_base()
            if gt is not None:  # a simulated robot's true pose: for the record only, never for control
                doc["base_motion"]["truth_start"] = list(gt.planar)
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
                      "heading_error_rad": res.heading_error, "seconds": res.seconds, "reason": res.reason,
                      "link_pauses": res.link_pauses}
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
                gt = robot.ground_truth_base()
                if gt is not None and bm.get("truth_start"):
                    bm["truth_end"] = list(gt.planar)
                    bm["T_new_old_truth"] = (invert(planar_T(*gt.planar)) @ planar_T(*bm["truth_start"])).tolist()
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
        from robot_bridge.plan import torso_move

        model = robot.model
        names = tuple(model.arm_joints) + (model.torso_joint,)
        t, q, qd = torso_move(obs.q_arm, obs.torso, torso)
        robot.execute(robot.new_plan(t, q, qd, joint_names=names), timeout=float(t[-1]) + 10.0)

    def optimize_trajectory(self, ex_id: str, params: dict | None = None, closed_loop: bool = True,
                            frames: int = LOOK_FRAMES, flag_below: float | None = None) -> dict:
        """Stage II. Closed loop (default): look again from the new base pose first (module
        docstring; ``frames`` new frames, ``flag_below`` overrides the alignment's calibrated flag
        threshold for the new poses); open loop: the first look's reference moved by odometry."""
        with self._lock(ex_id):
            doc = self.get(ex_id)
            bm = doc.get("base_motion") or {}
            if bm.get("status") != "succeeded":
                raise ExecutionError("move the base to the optimized pose first")
            if doc.get("run"):
                raise ExecutionError("this execution already ran; start a new one", 409)
            if (doc.get("trajectory") or {}).get("status") in ("queued", "running"):
                return doc
            if self._relook_busy(ex_id, doc):
                return doc  # a double click while the second look runs
            torso = float((doc.get("base") or {}).get("torso", 0.0))
            if self.robot.connected:
                try:
                    torso = float(self.robot.observation().torso)
                except HRT1Error:
                    pass
            if closed_loop:
                self.robot.require()
                k = int((doc.get("relook") or {}).get("attempt", 1)) + (1 if doc.get("relook") else 0)
                doc["relook"] = {"status": "pointing_head", "attempt": k, "live": f"{ex_id}-look{k + 1}",
                                 "frames": int(frames), "flag_below": flag_below, "plan_params": params or {},
                                 "torso": round(torso, 4), "started": time.time(), "objects": {}}
                doc["trajectory"], doc["error"] = None, ""
                doc["status"] = "looking_again"
                self._save(doc, "look again", "started", {"live": doc["relook"]["live"], "frames": int(frames)})
                t = self._looks[ex_id] = threading.Thread(target=self._look_again, args=(ex_id, int(frames)),
                                                          daemon=True, name=f"look-{ex_id}")
                t.start()
                return self.get(ex_id)
            inputs = {"execution": ex_id, "closed_loop": False, "T_new_old": bm["T_new_old"], "q_start": self._q_arm(),
                      "torso": round(torso, 4)}
            job = self.jobs.submit("plan_joints", inputs, params or {}, execution=ex_id)
            doc["trajectory"] = {"job": job["id"], "status": job["status"], "closed_loop": False}
            doc["status"] = "planning_trajectory"
            self._save(doc, "optimize trajectory", "queued", {"job": job["id"], "closed_loop": False})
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
            rl = doc.get("relook") or {}
            if rl.get("status") == "awaiting_approval":
                waiting = [n for n, v in rl["objects"].items() if v.get("approved") is not True]
                raise ExecutionError(f"the second look's poses of {', '.join(waiting)} are flagged and wait for your "
                                     "check (approve them with look=second): nothing was sent")
            tr = doc.get("trajectory") or {}
            if tr.get("status") != "succeeded":
                raise ExecutionError("optimize the trajectory first: nothing was sent")
            if not tr.get("passed"):
                raise ExecutionError(f"the plan did not pass its checks ({tr.get('checks')}): nothing was sent")
            if tr.get("closed_loop") and not (rl.get("objects") and all(
                    v.get("approved") is True for v in rl["objects"].values())):
                raise ExecutionError("not every pose of the second look is approved: nothing was sent")
            robot = self.robot.require()
            st = robot.status()
            if st.estop:
                raise ExecutionError("the robot's e-stop is latched: clear it first; nothing was sent")
            data = json.loads((self.dir(ex_id) / tr["plan"]).read_text())
            steps = self._steps_from_now(robot, data)
            plans = [st["plan"] for st in steps if st["kind"] == "move"]
            if not plans:
                raise ExecutionError("the plan does not move the arm: nothing was sent", 422)
            duration = sum(p.duration for p in plans) + sum(st["dwell"] for st in steps if st["kind"] == "gripper")
            doc["run"] = {"status": "executing", "plan_id": plans[0].plan_id, "checksum": plans[0].checksum,
                          "plan_ids": [p.plan_id for p in plans], "pieces": [_describe(st) for st in steps],
                          "started": time.time(), "duration_s": duration}
            doc["status"] = "executing"
            self._save(doc, "execute", "started", {"plan_id": plans[0].plan_id, "plan_ids": doc["run"]["plan_ids"],
                                                   "duration_s": duration})
        threading.Thread(target=self._run, args=(ex_id, steps, float(data.get("torso_lift", 0.0))),
                         daemon=True).start()
        return self.get(ex_id), True

    @staticmethod
    def _steps_from_now(robot, data: dict) -> list[dict]:
        """The Stage II plan as the robot runs it (pipeline.planning.segments, as the e2e harness
        does): the gripper set to the first waypoint's state at rest, a rest-to-rest move from the
        arm's current joints to the first waypoint (the standoff pose), then the plan cut at the
        waypoints where the gripper state changes; each move timed rest-to-rest by TOPP-RA on the
        planner's path parameter, and after a move that ends on a switch the arm rests while the
        gripper closes or opens (``GRIPPER_DWELL``). Steps: ``{"kind": "gripper", "closed",
        "waypoint", "dwell"}`` or ``{"kind": "move", "plan", "rows"}``; the plans get this
        console's consecutive ids here, so the record names them all before anything moves."""
        from pipeline.errors import NoSolutionFound
        from pipeline.planning import time_parameterize
        from pipeline.planning.config import TimingConfig
        from pipeline.planning.segments import gripper_pieces

        names = tuple(data["joint_names"])
        Q = np.asarray(data["q_waypoints"], float)
        closed = np.asarray(data.get("gripper_closed") or [False] * len(Q), bool)
        # the planner's path parameter [0, cumsum(Stage II dt)]; a plan written before it was kept
        # falls back on the planner's own waypoint times (monotone in that parameter)
        s = data.get("s_waypoints") or data["timed"].get("waypoint_times")
        obs = robot.get_observation()
        q_now = np.array([obs.joints[n] for n in names])
        vlim = np.array([robot.model.velocity_limit[n] for n in names]) if hasattr(robot.model, "velocity_limit") \
            else np.array(robot.model.arm_velocity_limit)
        lo = np.array([robot.model.lower[n] for n in names])
        hi = np.array([robot.model.upper[n] for n in names])
        timing = TimingConfig()  # the planner's (its default PlanConfig)
        steps: list[dict] = [{"kind": "gripper", "closed": bool(closed[0]), "waypoint": 0, "dwell": 0.0}]
        try:
            pieces = gripper_pieces(Q, closed, s, q_start=q_now, lead_in=data.get("lead_in_q"))
        except InputError as exc:
            raise ExecutionError(f"{exc}; nothing was sent", 409) from None
        for k, piece in enumerate(pieces):
            if piece.moves:
                try:
                    timed = time_parameterize(piece.q, vlim, timing, s_waypoints=piece.s,
                                              position_limits=(lo, hi))
                except NoSolutionFound as exc:
                    raise ExecutionError(f"timing piece {k + 1} of the plan (waypoints {int(piece.rows[0])}.."
                                         f"{int(piece.rows[-1])}) failed: {exc}; nothing was sent", 409) from None
                steps.append({"kind": "move", "plan": robot.plan_from_timed(timed, names),
                              "rows": (int(piece.rows[0]), int(piece.rows[-1]))})
            if piece.gripper_after is not None:
                steps.append({"kind": "gripper", "closed": bool(piece.gripper_after),
                              "waypoint": int(piece.rows[-1]), "dwell": GRIPPER_DWELL})
        return steps

    @staticmethod
    def _gripper_at_rest(robot, step: dict, t_start: float) -> tuple[dict, str | None]:
        """Close or open the gripper with the arm at rest and wait for the fingers: at least
        ``step["dwell"]`` and until the finger gap stops changing (at most 3 s more). Returns its
        record (gap reached; the object the robot reports held, when it reports one: the
        simulated Fetch's status ``attached``) and None, "estop" or "disconnected"."""
        from robot_bridge.errors import EStopActiveError, RobotNotAnsweringError

        gap = 0.0 if step["closed"] else OPEN_GAP
        ev = {"waypoint": step["waypoint"], "command": "close" if step["closed"] else "open", "gap_cmd_m": gap,
              "t_s": round(time.monotonic() - t_start, 3)}
        try:
            robot.gripper(gap)
        except RobotNotAnsweringError:
            return ev, "disconnected"
        except EStopActiveError as exc:
            ev["error"] = str(exc)
            return ev, "estop"
        t0 = time.monotonic()
        last = still = silent = None
        lost = None
        while True:
            now = time.monotonic()
            st = robot.status()
            if st.answering:
                silent = None
            elif silent is None:
                silent = now
            elif now - silent > _SILENCE_S:
                lost = "disconnected"
                break
            if st.estop:
                lost = "estop"
                break
            js = robot.joint_state()
            g = None if js is None else sum(v for n, v in js.as_dict().items() if "finger" in n)
            if g is not None and last is not None and abs(g - last) < 1e-5:
                still = still or now
            else:
                still = None
            last = g if g is not None else last
            if now - t0 >= step["dwell"] and still is not None and now - still > 0.15:
                break
            if now - t0 > step["dwell"] + 3.0:
                break
            time.sleep(0.02)
        st = robot.status()
        ev.update(gap_m=None if last is None else round(float(last), 5), seconds=round(time.monotonic() - t0, 3))
        if "attached" in st.values:  # a robot that reports what it holds (the simulated Fetch)
            ev["attached"] = st.values.get("attached") or ""
        return ev, lost

    def _run(self, ex_id: str, steps: list[dict], torso: float) -> None:
        """Run the steps of :meth:`_steps_from_now` one after the other: each move sent as its own
        plan (checked by the robot as any plan) once the one before it succeeded, the gripper
        switched between them at rest. Stops at the first move that does not succeed, at an
        e-stop or when the robot stops answering; records what was executed."""
        from robot_bridge.errors import EStopActiveError, RobotNotAnsweringError

        robot = self.robot.robot
        self.robot.busy = "executing a plan"
        run: dict = {}
        done: list = []  # (plan, PlanResult, offset [s] of its start from the run's start)
        grip: list = []
        t_start = time.monotonic()
        try:
            state, reason = "succeeded", ""
            for k, st in enumerate(steps):
                if st["kind"] == "gripper":
                    ev, lost = self._gripper_at_rest(robot, st, t_start)
                    grip.append(ev)
                    if lost == "disconnected":
                        raise RobotDisconnected(self._lost_text(f"the gripper {ev['command']}d at waypoint "
                                                                f"{st['waypoint']}", done))
                    if lost:
                        state, reason = "aborted", (f"the e-stop latched while the gripper {ev['command']}d at "
                                                    f"waypoint {st['waypoint']}; nothing more was sent")
                        break
                    continue
                plan = st["plan"]
                try:
                    h = robot.send_plan(plan)
                except RobotNotAnsweringError:
                    raise RobotDisconnected(self._lost_text(f"plan {plan.plan_id} was to be sent", done)) from None
                except EStopActiveError as exc:
                    state, reason = "aborted", f"{exc}; plan {plan.plan_id} and the rest were not sent"
                    break
                offset = time.monotonic() - t_start
                deadline = time.monotonic() + plan.duration + 10.0
                lost = _follow(robot, h, deadline)
                if lost == "disconnected":
                    raise RobotDisconnected(self._lost_text(f"plan {plan.plan_id} was {h.state} at "
                                                            f"{100 * h.progress:.0f} %", done))
                res = h.wait(timeout=max(0.5, deadline - time.monotonic()))
                done.append((plan, res, offset))
                if not res.ok:
                    state, reason = res.state, f"plan {plan.plan_id} (piece {len(done)}): {res.reason}"
                    if res.state in ("no_ack", "timeout"):
                        reason += f". The robot may have disconnected mid-execution ({self.robot.status()['text']})"
                    break
            run = {"status": "succeeded" if state == "succeeded" else "failed", "state": state, "reason": reason,
                   "seconds": time.monotonic() - t_start, "finished": time.time(),
                   "pieces_done": len(done)}
        except RobotDisconnected as exc:
            run = {"status": "failed", "state": "robot_disconnected", "reason": str(exc), "finished": time.time(),
                   "pieces_done": len(done)}
        except Exception as exc:  # noqa: BLE001 - recorded and shown
            log.exception("execution %s failed", ex_id)
            run = {"status": "failed", "reason": f"{type(exc).__name__}: {exc}", "finished": time.time(),
                   "pieces_done": len(done)}
        finally:
            self.robot.busy = ""
        run["gripper"] = grip
        closes = [e for e in grip if e["command"] == "close" and "attached" in e]
        if closes:  # what the robot reported holding once the gripper had closed
            run["held"] = closes[0]["attached"]
        try:
            self._record_executed(ex_id, run, done, robot, torso)
        except Exception as exc:  # noqa: BLE001 - the run's outcome is recorded all the same
            log.exception("recording the executed trajectory of %s failed", ex_id)
            run["executed_error"] = f"{type(exc).__name__}: {exc}"
        with self._lock(ex_id):
            doc = self.get(ex_id)
            doc["run"].update(run)
            doc["status"] = "done" if run["status"] == "succeeded" else "execution_failed"
            if run["status"] != "succeeded":
                doc["error"] = f"execution {run.get('state', 'failed')}: {run.get('reason', '')}"
            self._save(doc, "execute", run["status"], {k: v for k, v in run.items() if k not in ("status", "gripper")})

    def _lost_text(self, where: str, done: list) -> str:
        st = self.robot.status()
        back = (f"the executed trajectory of the {len(done)} piece(s) that finished came back, the rest did not"
                if done else "the executed trajectory did not come back")
        return (f"the robot disconnected mid-execution: no status from it for over {_SILENCE_S:.0f} s while {where} "
                f"({st['text']}); the robot stops by itself without the console's heartbeat. {back}; the record "
                "and the store are intact")

    def _record_executed(self, ex_id: str, run: dict, done: list, robot, torso: float) -> None:
        """executed.npz: the pieces' executed samples one after the other (``t`` from the run's
        start: each piece's own time plus when it was sent; ``piece`` the piece of each sample),
        the tracking error over all of them against their plans; and, on a simulated robot, where
        its objects ended (its own poses of them, in odom: for the record only)."""
        from pipeline.demo_store import write_npz_atomic
        from robot_bridge.tracking import tracking_error

        sim_objects = getattr(robot, "sim_objects", None)
        objs = sim_objects() if callable(sim_objects) else {}
        if objs:
            run["sim_objects_end"] = {n: [round(float(v), 4) for v in np.asarray(T)[:3, 3]] for n, T in objs.items()}
        parts = [(p, r.executed, off) for p, r, off in done if r.executed is not None and len(r.executed.t)]
        if not parts:
            return
        ex0 = parts[0][1]
        T_be = [ex.T_be for _, ex, _ in parts]
        write_npz_atomic(self.dir(ex_id) / "executed.npz",
                         t=np.concatenate([ex.t + off for _, ex, off in parts]),
                         q=np.concatenate([ex.q for _, ex, _ in parts]),
                         qd=np.concatenate([ex.qd for _, ex, _ in parts]),
                         T_be=np.concatenate(T_be) if all(T is not None for T in T_be) else np.zeros((0, 4, 4)),
                         joint_names=np.array(ex0.joint_names),
                         piece=np.concatenate([np.full(len(ex.t), k, np.int64) for k, (_, ex, _) in enumerate(parts)]),
                         plan_ids=np.array([p.plan_id for p, _, _ in parts]))
        ms = [tracking_error(p, ex, robot.model, torso=torso) for p, ex, _ in parts]
        run["tracking"] = {k: (float(v) if isinstance(v, (int, float, np.floating)) and math.isfinite(v) else None)
                           for k, v in _combine_tracking(ms).items()}
        run["executed"] = "executed.npz"
        run["samples"] = int(sum(len(ex.t) for _, ex, _ in parts))


def _combine_tracking(ms: list) -> dict:
    """One tracking error over consecutive pieces from each piece's (exact: RMSE over all samples)."""
    n = np.array([m.n for m in ms], float)
    w = n / n.sum()
    return {"e_trans": float(np.sqrt(np.sum(w * np.array([m.e_trans for m in ms]) ** 2))),
            "e_rot": float(np.sqrt(np.sum(w * np.array([m.e_rot for m in ms]) ** 2))),
            "max_trans": float(max(m.max_trans for m in ms)), "max_rot": float(max(m.max_rot for m in ms)),
            "frac_within": float(np.sum(w * np.array([m.frac_within for m in ms]))), "n": int(n.sum())}


def _describe(step: dict) -> dict:
    """A step of the execution for the record (no plan objects in JSON)."""
    if step["kind"] == "gripper":
        return {"kind": "gripper", "command": "close" if step["closed"] else "open", "waypoint": step["waypoint"],
                "dwell_s": step["dwell"]}
    p = step["plan"]
    return {"kind": "move", "plan_id": p.plan_id, "checksum": p.checksum, "duration_s": p.duration,
            "waypoints": list(step["rows"])}
