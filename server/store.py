"""The console's records in SQLite: jobs (with their logs) and executions (with their steps).

One connection shared by the server's threads behind a lock (WAL journal, so readers never wait
on a writer for long). Every record is a row with JSON columns for what varies by kind; the
demo files themselves stay in the demo store, the database only points at them.
"""
from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from pathlib import Path
from typing import Any

JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled", "interrupted")
JOB_FINAL = ("succeeded", "failed", "cancelled", "interrupted")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, kind TEXT NOT NULL, demo TEXT, inputs TEXT NOT NULL, params TEXT NOT NULL,
    cache_key TEXT NOT NULL, status TEXT NOT NULL, progress REAL NOT NULL DEFAULT 0,
    message TEXT NOT NULL DEFAULT '', result TEXT, error TEXT, worker TEXT NOT NULL DEFAULT '',
    reused_from TEXT, execution TEXT, created REAL NOT NULL, started REAL, finished REAL
);
CREATE INDEX IF NOT EXISTS jobs_key ON jobs(cache_key, status);
CREATE INDEX IF NOT EXISTS jobs_demo ON jobs(demo, created);
CREATE INDEX IF NOT EXISTS jobs_created ON jobs(created);
CREATE TABLE IF NOT EXISTS job_log (
    job_id TEXT NOT NULL, seq INTEGER NOT NULL, ts REAL NOT NULL, line TEXT NOT NULL,
    PRIMARY KEY (job_id, seq)
);
CREATE TABLE IF NOT EXISTS executions (
    id TEXT PRIMARY KEY, demo TEXT NOT NULL, live TEXT NOT NULL, status TEXT NOT NULL,
    doc TEXT NOT NULL, created REAL NOT NULL, updated REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS execution_steps (
    execution TEXT NOT NULL, seq INTEGER NOT NULL, ts REAL NOT NULL, step TEXT NOT NULL,
    status TEXT NOT NULL, detail TEXT NOT NULL, PRIMARY KEY (execution, seq)
);
"""


def new_id(prefix: str) -> str:
    return f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"


class Store:
    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._lock = threading.RLock()
        self._closed = False
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._db.close()

    def _q(self, sql: str, args: tuple = ()) -> list[sqlite3.Row]:
        with self._lock:
            if self._closed:
                raise RuntimeError(f"{self.path}: the console's store is closed (shutting down)")
            return self._db.execute(sql, args).fetchall()

    # ------------------------------------------------------------------ jobs

    def insert_job(self, rec: dict[str, Any]) -> None:
        self._q("INSERT INTO jobs (id, kind, demo, inputs, params, cache_key, status, progress, message, result,"
                " error, worker, reused_from, execution, created, started, finished)"
                " VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (rec["id"], rec["kind"], rec.get("demo"), json.dumps(rec["inputs"]), json.dumps(rec["params"]),
                 rec["cache_key"], rec["status"], rec.get("progress", 0.0), rec.get("message", ""),
                 json.dumps(rec["result"]) if rec.get("result") is not None else None, rec.get("error"),
                 rec.get("worker", ""), rec.get("reused_from"), rec.get("execution"), rec["created"],
                 rec.get("started"), rec.get("finished")))

    def update_job(self, job_id: str, **fields) -> None:
        if not fields:
            return
        if "result" in fields and fields["result"] is not None:
            fields["result"] = json.dumps(fields["result"])
        cols = ", ".join(f"{k} = ?" for k in fields)
        self._q(f"UPDATE jobs SET {cols} WHERE id = ?", (*fields.values(), job_id))

    def get_job(self, job_id: str) -> dict[str, Any] | None:
        rows = self._q("SELECT * FROM jobs WHERE id = ?", (job_id,))
        return _job(rows[0]) if rows else None

    def list_jobs(self, demo: str | None = None, status: str | None = None, limit: int = 200) -> list[dict]:
        sql, args = "SELECT * FROM jobs", []
        where = []
        if demo:
            where.append("demo = ?")
            args.append(demo)
        if status:
            where.append("status = ?")
            args.append(status)
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY created DESC LIMIT ?"
        args.append(int(limit))
        return [_job(r) for r in self._q(sql, tuple(args))]

    def find_cached(self, cache_key: str) -> dict[str, Any] | None:
        rows = self._q("SELECT * FROM jobs WHERE cache_key = ? AND status = 'succeeded' AND reused_from IS NULL"
                       " ORDER BY finished DESC LIMIT 1", (cache_key,))
        return _job(rows[0]) if rows else None

    def find_active(self, cache_key: str) -> dict[str, Any] | None:
        rows = self._q("SELECT * FROM jobs WHERE cache_key = ? AND status IN ('queued', 'running')"
                       " ORDER BY created LIMIT 1", (cache_key,))
        return _job(rows[0]) if rows else None

    def mark_interrupted(self) -> list[str]:
        """Jobs left queued or running by a previous server: interrupted (they can be rerun)."""
        rows = self._q("SELECT id FROM jobs WHERE status IN ('queued', 'running')")
        now = time.time()
        for r in rows:
            self._q("UPDATE jobs SET status = 'interrupted', finished = ?, error = ? WHERE id = ?",
                    (now, "the console stopped while this job was queued or running; rerun it", r["id"]))
        return [r["id"] for r in rows]

    def append_log(self, job_id: str, line: str) -> int:
        with self._lock:
            row = self._db.execute("SELECT COALESCE(MAX(seq), -1) + 1 FROM job_log WHERE job_id = ?",
                                   (job_id,)).fetchone()
            seq = int(row[0])
            self._db.execute("INSERT INTO job_log VALUES (?,?,?,?)", (job_id, seq, time.time(), line[:4000]))
        return seq

    def job_log_tail(self, job_id: str, n: int = 30) -> list[str]:
        """The last ``n`` log lines, oldest first (the job view polls this: not the whole log)."""
        rows = self._q("SELECT line FROM job_log WHERE job_id = ? ORDER BY seq DESC LIMIT ?", (job_id, int(n)))
        return [r["line"] for r in reversed(rows)]

    def job_log(self, job_id: str, since: int = 0) -> list[dict]:
        return [dict(r) for r in self._q("SELECT seq, ts, line FROM job_log WHERE job_id = ? AND seq >= ?"
                                         " ORDER BY seq", (job_id, since))]

    # ------------------------------------------------------------------ executions

    def insert_execution(self, ex_id: str, demo: str, live: str, doc: dict) -> None:
        now = time.time()
        self._q("INSERT INTO executions VALUES (?,?,?,?,?,?,?)",
                (ex_id, demo, live, doc.get("status", "created"), json.dumps(doc), now, now))

    def save_execution(self, ex_id: str, doc: dict) -> None:
        self._q("UPDATE executions SET doc = ?, status = ?, updated = ? WHERE id = ?",
                (json.dumps(doc), doc.get("status", ""), time.time(), ex_id))

    def get_execution(self, ex_id: str) -> dict | None:
        rows = self._q("SELECT * FROM executions WHERE id = ?", (ex_id,))
        if not rows:
            return None
        doc = json.loads(rows[0]["doc"])
        doc["steps"] = self.execution_steps(ex_id)
        return doc

    def list_executions(self, limit: int = 200) -> list[dict]:
        rows = self._q("SELECT id, demo, live, status, created, updated FROM executions ORDER BY created DESC"
                       " LIMIT ?", (int(limit),))
        return [dict(r) for r in rows]

    def add_step(self, ex_id: str, step: str, status: str, detail: dict | None = None) -> None:
        with self._lock:
            row = self._db.execute("SELECT COALESCE(MAX(seq), -1) + 1 FROM execution_steps WHERE execution = ?",
                                   (ex_id,)).fetchone()
            self._db.execute("INSERT INTO execution_steps VALUES (?,?,?,?,?,?)",
                             (ex_id, int(row[0]), time.time(), step, status, json.dumps(detail or {})))

    def execution_steps(self, ex_id: str) -> list[dict]:
        out = []
        for r in self._q("SELECT seq, ts, step, status, detail FROM execution_steps WHERE execution = ?"
                         " ORDER BY seq", (ex_id,)):
            d = dict(r)
            d["detail"] = json.loads(d["detail"])
            out.append(d)
        return out


def _job(r: sqlite3.Row) -> dict[str, Any]:
    d = dict(r)
    d["inputs"] = json.loads(d["inputs"])
    d["params"] = json.loads(d["params"])
    d["result"] = json.loads(d["result"]) if d["result"] else None
    return d
