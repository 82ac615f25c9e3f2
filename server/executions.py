"""Executions: one attempt to repeat a demo, every step recorded.

demo + live frames -> alignment per object (jobs) -> the operator's approvals -> Stage I plan
(job ``plan_base``) -> base motion (robot) -> **the second look** -> Stage II plan (job
``plan_joints``) -> execution on the robot -> executed trajectory + tracking error. Nothing is
sent to a robot unless every object pose of the execution was approved and the Stage II plan
passed its checks; ``execute`` is idempotent (one click, one run).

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
import types
from pathlib import Path

import numpy as np

from pipeline.errors import HRT1Error

from .store import Store, new_id

log = logging.getLogger(__name__)

LOOK_FRAMES = 5  # N live frames of a look (the paper's N = 5)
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
            deadline = t0 + plan.duration + 10.0
            lost = None
            for t_switch, gap in self._gripper_schedule(data):
                lost = _follow(robot, h, deadline, until=t0 + t_switch)
                if lost is not None:
                    break
                try:
                    robot.gripper(gap)
                except HRT1Error as exc:
                    log.warning("gripper command not sent: %s", exc)
            lost = lost or _follow(robot, h, deadline)
            if lost == "disconnected":
                st = self.robot.status()
                raise RobotDisconnected(f"the robot disconnected mid-execution: no status from it for over "
                                        f"{_SILENCE_S:.0f} s while plan {plan.plan_id} was "
                                        f"{h.state} at {100 * h.progress:.0f} % ({st['text']}); the robot stops "
                                        "by itself without the console's heartbeat. The executed trajectory did "
                                        "not come back; the record and the store are intact")
            res = h.wait(timeout=max(0.5, deadline - time.monotonic()))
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
        except RobotDisconnected as exc:
            run = {"status": "failed", "state": "robot_disconnected", "reason": str(exc), "finished": time.time()}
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
