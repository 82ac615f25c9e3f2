"""Jobs: every pipeline stage runs in a worker process, its record persisted in SQLite.

:class:`JobManager` queues jobs, runs up to ``workers`` of them at once in local processes
(:mod:`server.job_runner`), hands others to remote workers that claim them over zenoh
(``hrt1 worker --connect``, same runner), streams their events to subscribers (the SSE
endpoints), cancels them (the process group is killed), and reuses a stored result when a job
with identical inputs, parameters and input files already succeeded. On start, jobs that a
previous server left queued or running are marked interrupted (they can be rerun).
"""
from __future__ import annotations

import asyncio
import collections
import hashlib
import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .stages import KINDS
from .store import JOB_FINAL, Store, new_id

log = logging.getLogger(__name__)

JOBS_PREFIX = "hrt1/console"


class JobError(Exception):
    """A job request that cannot be accepted (unknown kind, missing input): HTTP 4xx."""

    def __init__(self, message: str, status: int = 422):
        self.status = status
        super().__init__(message)


def _stat(p: Path) -> list:
    try:
        s = p.stat()
        return [p.name, s.st_size, s.st_mtime_ns]
    except OSError:
        return [p.name, None]


_INPUT_FILES = {  # the files each kind reads (its own outputs are not its inputs)
    "understand": ("meta.json", "rgb"),
    "transfer": ("meta.json", "rgb", "out/hands.npz"),
    "align": ("meta.json", "rgb", "out/masks"),
}


def fingerprint(data: Path, kind: str, inputs: dict) -> list:
    """What the input files look like now (a changed demo gives a new cache key)."""
    fp = []
    for key in ("demo", "live"):
        name = inputs.get(key)
        if isinstance(name, str):
            root = data / "demos" / name
            fp.append([key] + [_stat(root / f) for f in _INPUT_FILES.get(kind, ("meta.json", "rgb"))])
    return fp


class EventHub:
    """Fan-out of job / execution / robot events to asyncio subscribers (SSE) from any thread."""

    def __init__(self):
        self._subs: list[tuple[asyncio.AbstractEventLoop, asyncio.Queue, Callable[[dict], bool]]] = []
        self._lock = threading.Lock()
        self.recent: collections.deque = collections.deque(maxlen=200)

    def subscribe(self, accept: Callable[[dict], bool] = lambda ev: True) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(maxsize=1000)
        with self._lock:
            self._subs.append((asyncio.get_running_loop(), q, accept))
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        with self._lock:
            self._subs = [s for s in self._subs if s[1] is not q]

    def publish(self, ev: dict) -> None:
        ev = {**ev, "ts": time.time()}
        self.recent.append(ev)
        with self._lock:
            subs = list(self._subs)
        for loop, q, accept in subs:
            if not accept(ev):
                continue
            try:
                loop.call_soon_threadsafe(_put_nowait, q, ev)
            except RuntimeError:  # loop closed
                pass


def _put_nowait(q: asyncio.Queue, ev: dict) -> None:
    try:
        q.put_nowait(ev)
    except asyncio.QueueFull:
        pass


class JobManager:
    def __init__(self, store: Store, data: Path, hub: EventHub, workers: int = 2,
                 jobs_endpoint: str = ""):
        self.store = store
        self.data = Path(data)
        self.hub = hub
        self.workers = int(workers)
        self.jobs_endpoint = jobs_endpoint
        self._lock = threading.Lock()
        self._queue: collections.deque[str] = collections.deque()
        self._procs: dict[str, Any] = {}  # job id -> Popen (local)
        self._remote: dict[str, str] = {}  # job id -> worker id
        self._cancel_requested: set[str] = set()
        self._listeners: list[Callable[[dict], None]] = []
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._zenoh = None
        self.remote_workers: dict[str, float] = {}  # worker id -> last claim (monotonic)
        self.interrupted_on_start: list[str] = []

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self.interrupted_on_start = self.store.mark_interrupted()
        if self.interrupted_on_start:
            log.warning("%d jobs were interrupted by the last shutdown: %s", len(self.interrupted_on_start),
                        ", ".join(self.interrupted_on_start))
        self._thread = threading.Thread(target=self._schedule_loop, name="hrt1-jobs", daemon=True)
        self._thread.start()
        if self.jobs_endpoint:
            self._start_zenoh()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        with self._lock:
            procs = list(self._procs.items())
        for job_id, proc in procs:
            self._kill(proc)
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        for t in getattr(self, "_followers", []):
            t.join(timeout=5.0)
        if self._zenoh is not None:
            try:
                self._zenoh.close()
            except Exception:  # noqa: BLE001
                pass
            self._zenoh = None

    def on_done(self, fn: Callable[[dict], None]) -> None:
        self._listeners.append(fn)

    # ------------------------------------------------------------------ submit / query

    def kinds(self) -> list[dict]:
        return [k.describe() for k in KINDS.values()]

    def submit(self, kind: str, inputs: dict, params: dict | None = None, execution: str | None = None,
               force: bool = False) -> dict:
        k = KINDS.get(kind)
        if k is None:
            raise JobError(f"unknown job kind {kind!r}; known kinds: {', '.join(sorted(KINDS))}", 404)
        missing = [i for i in k.inputs if inputs.get(i) in (None, "")]
        if missing:
            raise JobError(f"job {kind!r} needs input(s) {', '.join(missing)}")
        for key in ("demo", "live"):
            name = inputs.get(key)
            if name is not None and not (self.data / "demos" / str(name)).is_dir():
                raise JobError(f"{key} {name!r} not found", 404)
        params = {**k.defaults, **(params or {})}
        blob = json.dumps([kind, inputs, params, fingerprint(self.data, kind, inputs)], sort_keys=True, default=str)
        key = hashlib.sha256(blob.encode()).hexdigest()[:20]
        now = time.time()
        rec = {"id": new_id("job"), "kind": kind, "demo": inputs.get("demo"), "inputs": inputs, "params": params,
               "cache_key": key, "status": "queued", "created": now, "execution": execution}
        with self._lock:
            if not force:
                active = self.store.find_active(key)
                if active is not None:  # a double click: the same job, not a second one
                    return active
                cached = self.store.find_cached(key)
                if cached is not None and self._result_still_there(cached):
                    rec.update(status="succeeded", progress=1.0, message="reused the stored result",
                               result=cached["result"], reused_from=cached["id"], started=now, finished=now)
                    self.store.insert_job(rec)
                    self._publish(rec["id"])
                    self._notify(rec["id"])
                    return self.store.get_job(rec["id"])
            if not k.installed:
                rec.update(status="failed", finished=now, error=f"stage {kind!r} is not installed (module "
                           f"{', '.join(k.missing())} is missing)", message="stage not installed")
                self.store.insert_job(rec)
                self._publish(rec["id"])
                self._notify(rec["id"])
                return self.store.get_job(rec["id"])
            self.store.insert_job(rec)
            self._queue.append(rec["id"])
        self._publish(rec["id"])
        self._wake.set()
        return self.store.get_job(rec["id"])

    def _result_still_there(self, job: dict) -> bool:
        r = job.get("result") or {}
        if job["kind"] == "transfer" and r.get("key"):
            return (self.data / "demos" / job["inputs"]["demo"] / "out" / "transfer" / r["key"]).is_dir()
        if job["kind"] in ("plan_base", "plan_joints") and r.get("plan"):
            return (self.data / "executions" / job["inputs"]["execution"] / r["plan"]).is_file()
        if job["kind"] == "understand":
            return (self.data / "demos" / job["inputs"]["demo"] / "out" / "hands.npz").is_file()
        return job["kind"] != "import_bag"

    def rerun(self, job_id: str) -> dict:
        job = self.store.get_job(job_id)
        if job is None:
            raise JobError(f"job {job_id!r} not found", 404)
        return self.submit(job["kind"], job["inputs"], job["params"], job.get("execution"), force=True)

    def cancel(self, job_id: str) -> dict:
        job = self.store.get_job(job_id)
        if job is None:
            raise JobError(f"job {job_id!r} not found", 404)
        if job["status"] in JOB_FINAL:
            return job
        with self._lock:
            self._cancel_requested.add(job_id)
            if job_id in self._queue:
                self._queue.remove(job_id)
                self._finish(job_id, "cancelled", error="cancelled by the operator before it started")
                return self.store.get_job(job_id)
            proc = self._procs.get(job_id)
            worker = self._remote.get(job_id)
        if proc is not None:
            self._kill(proc)
        elif worker is not None and self._zenoh is not None:
            self._zenoh.put(f"{JOBS_PREFIX}/jobs/{job_id}/cancel", b"cancel")
        return self.store.get_job(job_id)

    def wait(self, job_id: str, timeout: float = 60.0) -> dict:
        """Block until the job is final (tests, CLI)."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            job = self.store.get_job(job_id)
            if job and job["status"] in JOB_FINAL:
                return job
            time.sleep(0.05)
        raise TimeoutError(f"job {job_id} still not done after {timeout} s")

    def running_pids(self) -> dict[str, int]:
        with self._lock:
            return {j: p.pid for j, p in self._procs.items()}

    # ------------------------------------------------------------------ running

    def spec(self, job: dict) -> dict:
        return {"id": job["id"], "kind": job["kind"], "data": str(self.data.resolve()), "inputs": job["inputs"],
                "params": job["params"]}

    def _schedule_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            while not self._stop.is_set():
                with self._lock:
                    if len(self._procs) >= self.workers or not self._queue:
                        break
                    job_id = self._queue.popleft()
                job = self.store.get_job(job_id)
                if job is None or job["status"] != "queued":
                    continue
                self._run_local(job)

    def _run_local(self, job: dict) -> None:
        from .job_runner import start_job_process

        proc = start_job_process(self.spec(job))
        with self._lock:
            self._procs[job["id"]] = proc
            self._followers = [t for t in getattr(self, "_followers", []) if t.is_alive()]
        self.store.update_job(job["id"], status="running", started=time.time(), worker=f"local:{proc.pid}")
        self._publish(job["id"])
        t = threading.Thread(target=self._follow_local, args=(job["id"], proc), daemon=True,
                             name=f"job-{job['id']}")
        self._followers.append(t)
        t.start()

    def _follow_local(self, job_id: str, proc) -> None:
        from .job_runner import describe_exit, read_events

        outcome: dict = {}
        rc = read_events(proc, lambda ev: self._on_event(job_id, ev, outcome))
        with self._lock:
            self._procs.pop(job_id, None)
        self._conclude(job_id, outcome, rc, describe_exit(rc))
        self._wake.set()

    def _conclude(self, job_id: str, outcome: dict, rc: int, exit_text: str) -> None:
        if self._stop.is_set() and "result" not in outcome:
            self._finish(job_id, "interrupted", error="the console stopped while this job ran; rerun it")
        elif "result" in outcome:
            self._finish(job_id, "succeeded", result=outcome["result"])
        elif job_id in self._cancel_requested:
            self._finish(job_id, "cancelled", error="cancelled by the operator; the worker process was stopped "
                                                    "(the demo's files were written atomically and are intact)")
        elif "error" in outcome:
            self._finish(job_id, "failed", error=outcome["error"])
        else:
            self._finish(job_id, "failed", error=f"{exit_text} (exit status {rc}); the demo's files were written "
                                                 "atomically and are intact; rerun the job")

    def _on_event(self, job_id: str, ev: dict, outcome: dict) -> None:
        t = ev.get("type")
        if t == "progress":
            self.store.update_job(job_id, progress=float(ev.get("progress", 0.0)), message=str(ev.get("message", "")))
            self.hub.publish({"type": "job", "id": job_id, "progress": ev.get("progress"),
                              "message": ev.get("message", ""), "status": "running"})
        elif t == "log":
            line = str(ev.get("line", ""))
            seq = self.store.append_log(job_id, line)
            self.hub.publish({"type": "job_log", "id": job_id, "seq": seq, "line": line})
        elif t == "result":
            outcome["result"] = ev.get("result")
        elif t == "error":
            outcome["error"] = str(ev.get("error", "unknown error"))

    def _finish(self, job_id: str, status: str, result=None, error: str | None = None) -> None:
        fields: dict[str, Any] = {"status": status, "finished": time.time()}
        if status == "succeeded":
            fields.update(progress=1.0, result=result, message="done")
        if error is not None:
            fields.update(error=error, message=status)
        self.store.update_job(job_id, **fields)
        self._cancel_requested.discard(job_id)
        self._remote.pop(job_id, None)
        self._publish(job_id)
        self._notify(job_id)

    def _publish(self, job_id: str) -> None:
        job = self.store.get_job(job_id)
        if job is not None:
            self.hub.publish({"type": "job", "id": job_id, "status": job["status"], "progress": job["progress"],
                              "message": job["message"], "error": job["error"], "kind": job["kind"],
                              "execution": job.get("execution")})

    def _notify(self, job_id: str) -> None:
        job = self.store.get_job(job_id)
        for fn in self._listeners:
            try:
                fn(job)
            except Exception:  # a listener's bug must not stop the jobs
                log.exception("job listener failed")

    @staticmethod
    def _kill(proc) -> None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except (ProcessLookupError, PermissionError):
            return
        try:
            proc.wait(timeout=2.0)
        except Exception:  # noqa: BLE001 - still alive
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    # ------------------------------------------------------------------ remote workers (zenoh)

    def _start_zenoh(self) -> None:
        import zenoh

        from robot_bridge.session import ZenohConfig, open_session

        s = self._zenoh = open_session(ZenohConfig(listen=(self.jobs_endpoint,)))
        self._claim_q = s.declare_queryable(f"{JOBS_PREFIX}/claim", self._on_claim)
        self._events_sub = s.declare_subscriber(f"{JOBS_PREFIX}/jobs/*/events", self._on_remote_event)
        self._live_sub = s.liveliness().declare_subscriber(f"{JOBS_PREFIX}/workers/*", self._on_worker_liveliness,
                                                            history=True)
        self._zenoh_mod = zenoh
        log.info("remote job workers: listening on %s", self.jobs_endpoint)

    def _on_claim(self, query) -> None:
        try:
            req = json.loads(query.payload.to_bytes()) if query.payload is not None else {}
        except (json.JSONDecodeError, AttributeError):
            req = {}
        worker = str(req.get("worker", "?"))
        kinds = set(req.get("kinds") or KINDS)
        self.remote_workers[worker] = time.monotonic()
        job = None
        with self._lock:
            for job_id in list(self._queue):
                rec = self.store.get_job(job_id)
                if rec is not None and rec["status"] == "queued" and rec["kind"] in kinds:
                    self._queue.remove(job_id)
                    self._remote[job_id] = worker
                    job = rec
                    break
        if job is not None:
            self.store.update_job(job["id"], status="running", started=time.time(), worker=f"remote:{worker}")
            self._publish(job["id"])
            payload = json.dumps({"job": self.spec(job)})
        else:
            payload = json.dumps({"job": None})
        query.reply(query.key_expr, payload.encode())

    def _on_remote_event(self, sample) -> None:
        try:
            job_id = str(sample.key_expr).split("/")[-2]
            ev = json.loads(sample.payload.to_bytes())
        except (ValueError, IndexError):
            return
        if job_id not in self._remote:
            return
        outcome: dict = {}
        if ev.get("type") == "exit":
            outcome = ev.get("outcome") or {}
            self._conclude(job_id, outcome, int(ev.get("rc", 0)), str(ev.get("exit_text", "")))
            return
        self._on_event(job_id, ev, outcome)

    def _on_worker_liveliness(self, sample) -> None:
        worker = str(sample.key_expr).split("/")[-1]
        if sample.kind == self._zenoh_mod.SampleKind.DELETE:
            self.remote_workers.pop(worker, None)
            with self._lock:
                lost = [j for j, w in self._remote.items() if w == worker]
            for job_id in lost:
                self._finish(job_id, "interrupted", error=f"remote worker {worker} went away mid-job; rerun it")
        else:
            self.remote_workers[worker] = time.monotonic()
