"""The simulated head camera rendered in a child process, so it never holds the robot's GIL.

Ray casting a 640x480 frame is tens of milliseconds of numpy work; in the robot's own process
it would delay the zenoh callbacks that receive commands (the command latency figure). The
:class:`CameraWorker` is a :class:`~robot_bridge.sim.scene.CameraSource` whose ``render`` sends
the camera pose and object poses to a spawned child that rebuilds the same world (from task,
seed and table height), renders with :class:`~robot_bridge.sim.scene.SynthCamera`, and writes
colour and depth into shared memory; the parent waits on a pipe (GIL released) and copies out.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
from multiprocessing import shared_memory

import numpy as np

from ..errors import BridgeError

log = logging.getLogger(__name__)


def _task_camera(task: str, seed: int, table_height: float, width: int, height: int):
    from .scene import SimWorld, SynthCamera

    return SynthCamera(SimWorld.from_task(task, seed, table_height), width, height, seed)


def _serve(conn, make_camera, args: tuple, shm_name: str) -> None:
    """Child process: build the camera with ``make_camera(*args)``, then render each (T_wc, poses)
    it is sent into the shared memory, answering "done"; ``None`` ends it."""
    cam = make_camera(*args)
    shm = shared_memory.SharedMemory(name=shm_name)
    rgb = np.ndarray((cam.height, cam.width, 3), np.uint8, shm.buf, 0)
    depth = np.ndarray((cam.height, cam.width), np.uint16, shm.buf, rgb.nbytes)
    try:
        conn.send(("ready", cam.K))
        while True:
            msg = conn.recv()
            if msg is None:
                break
            rgb[...], depth[...] = cam.render(*msg)
            conn.send("done")
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        del rgb, depth
        shm.close()


class ProcessCamera:
    """A :class:`~robot_bridge.sim.scene.CameraSource` rendered by ``make_camera(*args)`` (a
    picklable, module-level factory) in a spawned child process; frames come back through
    shared memory."""

    def __init__(self, make_camera, args: tuple, width: int, height: int, name: str = "sim-camera",
                 start_timeout: float = 60.0):
        self.width, self.height = int(width), int(height)
        self._shm = shared_memory.SharedMemory(create=True, size=self.width * self.height * 5)
        self._rgb = np.ndarray((self.height, self.width, 3), np.uint8, self._shm.buf, 0)
        self._depth = np.ndarray((self.height, self.width), np.uint16, self._shm.buf, self._rgb.nbytes)
        ctx = mp.get_context("spawn")  # never fork a process that runs zenoh threads
        self._conn, child_conn = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child_conn, make_camera, tuple(args), self._shm.name),
                                 daemon=True, name=name)
        self._proc.start()
        if not self._conn.poll(start_timeout):
            self.close()
            raise BridgeError(f"the camera worker ({name}) did not start within {start_timeout:.0f} s")
        _tag, K = self._conn.recv()
        self.K = np.asarray(K)

    def render(self, T_wc: np.ndarray, object_poses: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        self._conn.send((np.asarray(T_wc), object_poses))
        if not self._conn.poll(10.0) or self._conn.recv() != "done":
            raise BridgeError("the camera worker did not answer within 10 s")
        return self._rgb.copy(), self._depth.copy()

    def close(self) -> None:
        try:
            if self._proc.is_alive():
                self._conn.send(None)
                self._proc.join(timeout=2.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=2.0)
        except (OSError, ValueError, BrokenPipeError):
            pass
        finally:
            self._rgb = self._depth = None
            try:
                self._shm.close()
                self._shm.unlink()
            except (FileNotFoundError, BufferError):
                pass


class CameraWorker(ProcessCamera):
    """The task scene's camera (world rebuilt in the child from task, seed and table height)."""

    def __init__(self, task: str, seed: int, table_height: float, width: int = 640, height: int = 480,
                 start_timeout: float = 60.0):
        super().__init__(_task_camera, (task, seed, table_height, int(width), int(height)), width, height,
                         "sim-camera", start_timeout)
