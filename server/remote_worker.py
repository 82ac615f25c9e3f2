"""``hrt1 worker --connect <zenoh endpoint>``: take jobs from a console over zenoh.

The worker claims a queued job (a zenoh query on ``hrt1/console/claim``), runs it through the
same job runner process as the console's local workers, and publishes its events on
``hrt1/console/jobs/<id>/events`` (the last one ``{"type": "exit", "outcome": ...}``). A put on
``hrt1/console/jobs/<id>/cancel`` stops it. The worker's liveliness token tells the console when
it goes away, and its running job is then marked interrupted.

Files: job specs name paths in the console's data dir. The worker must see that folder (the same
machine, or a shared file system); ``--data DIR`` maps the console's path to a local one.
"""
from __future__ import annotations

import json
import logging
import secrets
import threading
import time

from .jobs import JOBS_PREFIX

log = logging.getLogger(__name__)


class RemoteWorker:
    def __init__(self, connect: str, data: str | None = None, kinds: list[str] | None = None,
                 poll: float = 0.5, worker_id: str | None = None):
        self.connect = connect
        self.data = data
        self.kinds = kinds
        self.poll = poll
        self.worker_id = worker_id or f"w{secrets.token_hex(4)}"
        self._stop = threading.Event()
        self._current = None
        self._cancel: set[str] = set()
        self.jobs_done = 0

    def stop(self) -> None:
        self._stop.set()

    def run(self, max_jobs: int | None = None, max_seconds: float | None = None) -> int:
        from robot_bridge.session import ZenohConfig, open_session

        from .job_runner import describe_exit, read_events, start_job_process

        s = open_session(ZenohConfig(connect=(self.connect,)))
        token = s.liveliness().declare_token(f"{JOBS_PREFIX}/workers/{self.worker_id}")
        cancel_sub = s.declare_subscriber(f"{JOBS_PREFIX}/jobs/*/cancel", self._on_cancel)
        t_end = time.monotonic() + max_seconds if max_seconds else None
        print(f"worker {self.worker_id} ready: connected to {self.connect}", flush=True)
        try:
            while not self._stop.is_set():
                if t_end is not None and time.monotonic() > t_end:
                    break
                if max_jobs is not None and self.jobs_done >= max_jobs:
                    break
                spec = self._claim(s)
                if spec is None:
                    self._stop.wait(self.poll)
                    continue
                if self.data:
                    spec["data"] = self.data
                job_id = spec["id"]
                key = f"{JOBS_PREFIX}/jobs/{job_id}/events"
                log.info("running %s (%s)", job_id, spec["kind"])
                outcome: dict = {}

                def forward(ev: dict, key=key, outcome=outcome) -> None:
                    if ev.get("type") in ("result", "error"):
                        outcome[ev["type"]] = ev.get(ev["type"])
                    s.put(key, json.dumps(ev, default=str).encode())

                proc = start_job_process(spec)
                self._current = (job_id, proc)
                rc = read_events(proc, forward)
                self._current = None
                s.put(key, json.dumps({"type": "exit", "rc": rc, "exit_text": describe_exit(rc),
                                       "outcome": outcome}, default=str).encode())
                self.jobs_done += 1
        finally:
            cancel_sub.undeclare()
            token.undeclare()
            s.close()
        return 0

    def _claim(self, s) -> dict | None:
        payload = json.dumps({"worker": self.worker_id, "kinds": self.kinds}).encode()
        try:
            for reply in s.get(f"{JOBS_PREFIX}/claim", payload=payload, timeout=2.0):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes()).get("job")
        except Exception as exc:  # noqa: BLE001 - console not there yet
            log.debug("claim failed: %s", exc)
        return None

    def _on_cancel(self, sample) -> None:
        job_id = str(sample.key_expr).split("/")[-2]
        cur = self._current
        if cur is not None and cur[0] == job_id:
            import os
            import signal

            try:
                os.killpg(cur[1].pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
