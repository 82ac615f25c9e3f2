"""Helpers for the console's tests and benchmark: a sample scene, a console on loopback."""
from __future__ import annotations

import contextlib
import socket
import threading
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_scene(out: Path, frames: int = 30, live_frames: int = 2, task: str = "box_on_plate", seed: int = 0) -> Path:
    """A synthetic scene (demo/, live/, truth/) written once into ``out``."""
    from pipeline.synth import SynthConfig, generate

    if not (out / "demo").is_dir():
        generate(task, seed, out, SynthConfig(frames=frames, live_frames=live_frames), overwrite=out.exists())
    return out


class RunningConsole:
    """``hrt1 serve`` in this process (uvicorn in a thread), bound to 127.0.0.1 on free ports."""

    def __init__(self, data: Path, robot_endpoint: str | None = None, viser: bool = True, workers: int = 2,
                 jobs_endpoint: str = "", **over):
        from server.config import ConsoleConfig

        self.config = ConsoleConfig(data=Path(data), host="127.0.0.1", port=free_port(), viser=viser,
                                    viser_port=free_port(), workers=workers, jobs_endpoint=jobs_endpoint,
                                    robot=robot_endpoint is not None,
                                    robot_connect=(robot_endpoint,) if robot_endpoint else (), **over)
        self.console = None
        self.server = None
        self._thread = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.config.port}"

    @property
    def token(self) -> str:
        return self.console.token

    def start(self, timeout: float = 30.0) -> RunningConsole:
        from server.cli.serve import make_server

        self.console, self.server = make_server(self.config)
        self._thread = threading.Thread(target=self.server.run, daemon=True, name="uvicorn-test")
        self._thread.start()
        t_end = time.monotonic() + timeout
        while not self.server.started:
            if time.monotonic() > t_end or not self._thread.is_alive():
                raise RuntimeError("the console did not start")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        if self.server is not None:
            self.server.should_exit = True
            self._thread.join(15.0)
            self.server = None

    def client(self, auth: bool = True, timeout: float = 30.0):
        import httpx

        headers = {"Authorization": f"Bearer {self.token}"} if auth else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def wait_robot(self, timeout: float = 20.0) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.console.robot.connected and self.console.robot.status().get("answering"):
                return
            time.sleep(0.05)
        raise RuntimeError(f"robot not connected: {self.console.robot.error}")

    def __enter__(self) -> RunningConsole:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def wait_for(fn, timeout: float = 60.0, period: float = 0.1, what: str = "condition"):
    t_end = time.monotonic() + timeout
    last = None
    while time.monotonic() < t_end:
        last = fn()
        if last:
            return last
        time.sleep(period)
    raise TimeoutError(f"{what} not reached within {timeout} s (last: {last!r})")


@contextlib.contextmanager
def sample_console(root: Path, scene: Path, robot_endpoint: str | None = None, **kw):
    """A console whose data dir holds the sample (demo 'sample', live 'sample-live', truth)."""
    from server.cli.demo import install_sample

    install_sample(scene, root)
    with RunningConsole(root, robot_endpoint, **kw) as c:
        yield c
