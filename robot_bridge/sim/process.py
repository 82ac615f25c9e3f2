"""Run the simulated Fetch as a child process (tests, benchmarks): start, wait until ready, stop.

``SimRobotProcess`` is a context manager; leaving it always ends the child (SIGTERM, then
SIGKILL after ``stop_timeout``). The child's log (stderr) goes to ``log_path`` so a caller can
read what the robot said (e.g. that it ignored a malformed payload).
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from ..errors import BridgeError

_REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class SimRobotProcess:
    def __init__(self, *args: str, prefix: str = "fetch", port: int | None = None,
                 log_path: str | Path | None = None, ready_timeout: float = 30.0, stop_timeout: float = 3.0):
        self.prefix = prefix
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.args = list(args)
        self.ready_timeout = ready_timeout
        self.stop_timeout = stop_timeout
        self._own_log = log_path is None
        self.log_path = Path(log_path) if log_path else Path(tempfile.mkstemp(prefix="sim-robot-", suffix=".log")[1])
        self.proc: subprocess.Popen | None = None

    @property
    def command(self) -> list[str]:
        return [sys.executable, "-m", "robot_bridge.sim", "--prefix", self.prefix, "--listen", self.endpoint,
                *self.args]

    def start(self) -> SimRobotProcess:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(_REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        for k in ("HRT1_ZENOH_CONNECT", "HRT1_ZENOH_LISTEN", "HRT1_ZENOH_MODE"):
            env.pop(k, None)  # the child gets its endpoints from the command line only
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(self.command, cwd=str(_REPO), env=env, stdout=subprocess.PIPE,
                                     stderr=self._log, text=True)
        ready = threading.Event()

        def watch() -> None:
            for line in self.proc.stdout:
                if line.startswith("sim-robot ready"):
                    ready.set()

        threading.Thread(target=watch, daemon=True).start()
        t0 = time.monotonic()
        while not ready.wait(0.05):
            if self.proc.poll() is not None or time.monotonic() - t0 > self.ready_timeout:
                self.stop()
                raise BridgeError(f"sim-robot did not start ({' '.join(self.command)}); its log:\n"
                                  f"{self.log_text()[-3000:]}")
        return self

    def log_text(self) -> str:
        try:
            return self.log_path.read_text()
        except OSError:
            return ""

    def kill(self) -> None:
        """SIGKILL now (the robot dies without cleaning up)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=5)

    def stop(self) -> None:
        p = self.proc
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=self.stop_timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        if getattr(self, "_log", None) is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> SimRobotProcess:  # noqa: PYI034
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
        if self._own_log:
            try:
                self.log_path.unlink()
            except OSError:
                pass


class ProbeConsole:
    """``python -m robot_bridge.probe_console`` as a child process: a console executing one plan.

    ``start()`` returns once the robot reports the plan executing (BridgeError naming what it
    saw otherwise, within ``ready_timeout``); ``kill()`` SIGKILLs it; leaving the context always
    ends it. Its output is read by a thread, so a silent or chatty child never blocks the caller.
    """

    def __init__(self, endpoint: str, prefix: str = "fetch", seconds: float = 6.0, ready_timeout: float = 20.0):
        self.command = [sys.executable, "-m", "robot_bridge.probe_console", "--connect", endpoint,
                        "--prefix", prefix, "--seconds", str(seconds), "--max-seconds", "60"]
        self.ready_timeout = ready_timeout
        self.proc: subprocess.Popen | None = None
        self.lines: list[str] = []

    def start(self) -> ProbeConsole:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(_REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen(self.command, cwd=str(_REPO), env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        got = threading.Event()

        def read() -> None:
            for line in self.proc.stdout:
                self.lines.append(line.rstrip())
                if line.startswith(("EXECUTING", "REFUSED")):
                    got.set()
            got.set()  # EOF: the child ended

        threading.Thread(target=read, daemon=True).start()
        got.wait(self.ready_timeout)
        if not any(x.startswith("EXECUTING") for x in self.lines):
            tail = "\n".join(self.lines[-30:])
            self.kill()
            raise BridgeError(f"the probe console did not get a plan executing within {self.ready_timeout:.0f} s:\n{tail}")
        return self

    def kill(self) -> None:
        p = self.proc
        if p is not None and p.poll() is None:
            p.kill()
            p.wait(timeout=5)

    def __enter__(self) -> ProbeConsole:  # noqa: PYI034
        return self.start()

    def __exit__(self, *exc) -> None:
        self.kill()
