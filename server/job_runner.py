"""One job in its own process: ``python -m server.job_runner`` reads the job spec (JSON) on
stdin and writes events as JSON lines on stdout; anything else the stage prints goes to stderr.

Events: ``{"type": "progress", "progress": 0..1, "message": str}``, ``{"type": "log", "line": str}``,
``{"type": "result", "result": {...}}`` or ``{"type": "error", "error": str, "error_type": str}``.
Both the console's local workers and ``hrt1 worker --connect`` (remote, over zenoh) start jobs
through :func:`start_job_process` and read them with :func:`read_events`: one code path.
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]


def start_job_process(spec: dict) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(_REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("OMP_NUM_THREADS", "2")
    proc = subprocess.Popen([sys.executable, "-m", "server.job_runner"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=str(_REPO), start_new_session=True)
    proc.stdin.write(json.dumps(spec))
    proc.stdin.close()
    return proc


def read_events(proc: subprocess.Popen, on_event: Callable[[dict], None]) -> int:
    """Forward the process's events (and its stderr as log lines) until it exits; its exit code."""
    def pump_err() -> None:
        for line in proc.stderr:
            line = line.rstrip()
            if line:
                on_event({"type": "log", "line": line})

    t = threading.Thread(target=pump_err, daemon=True)
    t.start()
    for line in proc.stdout:
        line = line.strip()
        if not line:
            continue
        try:
            ev = json.loads(line)
        except json.JSONDecodeError:
            ev = {"type": "log", "line": line}
        on_event(ev)
    rc = proc.wait()
    t.join(timeout=2.0)
    return rc


def describe_exit(rc: int) -> str:
    if rc < 0:
        import signal

        try:
            name = signal.Signals(-rc).name
        except ValueError:
            name = str(-rc)
        return f"the worker process was killed ({name}) before the job finished"
    return f"the worker process exited with status {rc} without a result"


def _main() -> int:
    spec = json.loads(sys.stdin.read())
    events = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # what the stage prints (Python or C) goes to stderr -> the job log
    sys.stdout = sys.stderr
    lock = threading.Lock()

    def emit(ev: dict) -> None:
        with lock:
            events.write(json.dumps(ev, default=str) + "\n")
            events.flush()

    class _Handler(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            emit({"type": "log", "line": f"{record.levelname} {record.name}: {record.getMessage()}"})

    logging.basicConfig(level=logging.INFO, handlers=[_Handler()], force=True)
    from pipeline.errors import HRT1Error

    from .stages import KINDS, JobContext, StageNotInstalled

    last = [0.0]

    def progress(p: float, message: str = "") -> None:
        now = time.monotonic()
        if now - last[0] >= 0.05 or p >= 1.0:
            last[0] = now
            emit({"type": "progress", "progress": max(0.0, min(1.0, float(p))), "message": message})

    try:
        kind = KINDS.get(spec["kind"])
        if kind is None:
            raise StageNotInstalled(f"unknown job kind {spec['kind']!r} (known: {sorted(KINDS)})")
        missing = kind.missing()
        if missing:
            raise StageNotInstalled(f"stage {kind.name!r} is not installed (module {', '.join(missing)} is missing)")
        ctx = JobContext(spec["id"], spec["kind"], Path(spec["data"]), spec.get("inputs", {}),
                         {**kind.defaults, **spec.get("params", {})}, progress,
                         lambda line: emit({"type": "log", "line": line}))
        progress(0.0, "started")
        result = kind.run(ctx)
        emit({"type": "result", "result": result})
        return 0
    except HRT1Error as exc:
        emit({"type": "error", "error": str(exc), "error_type": type(exc).__name__})
        return 0
    except Exception as exc:  # a bug in a stage: keep the traceback in the log
        emit({"type": "log", "line": traceback.format_exc()})
        emit({"type": "error", "error": f"{type(exc).__name__}: {exc}", "error_type": type(exc).__name__})
        return 0


def iter_lines(proc) -> Iterator[str]:  # pragma: no cover - convenience
    yield from proc.stdout


if __name__ == "__main__":
    sys.exit(_main())
