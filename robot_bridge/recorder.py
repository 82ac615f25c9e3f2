"""Record every joint_states message of a robot with its receive time (tests, benchmarks).

Its own zenoh session, no heartbeat: it only observes. ``last_motion(t0)`` says when the joints
last changed after ``t0`` (console monotonic clock), which is how the stop latency after an
e-stop or a lost console is measured.
"""
from __future__ import annotations

import itertools
import threading
import time

import numpy as np

from .keys import KeySpace
from .messages import JointStateMsg, MalformedMessageError
from .session import ZenohConfig, open_session


class JointStateRecorder:
    def __init__(self, zenoh: ZenohConfig, prefix: str = "fetch", max_samples: int = 200_000):
        self.samples: list[tuple[float, np.ndarray]] = []
        self._max = max_samples
        self._lock = threading.Lock()
        self.session = open_session(zenoh)
        self.sub = self.session.declare_subscriber(KeySpace(prefix).joint_states, self._cb)

    def _cb(self, sample) -> None:
        try:
            m = JointStateMsg.from_cdr(sample.payload.to_bytes())
        except MalformedMessageError:
            return
        with self._lock:
            self.samples.append((time.monotonic(), m.position.copy()))
            if len(self.samples) > self._max:
                del self.samples[: len(self.samples) - self._max]

    def since(self, t0: float) -> list[tuple[float, np.ndarray]]:
        with self._lock:
            return [s for s in self.samples if s[0] >= t0]

    def last_motion(self, t0: float, tol: float = 1e-7) -> float | None:
        """Receive time of the last joint_states after ``t0`` that differs from the one before."""
        s = self.since(t0 - 0.2)
        last = None
        for (_, a), (tb, b) in itertools.pairwise(s):
            if tb >= t0 and np.max(np.abs(b - a)) > tol:
                last = tb
        return last

    def moving(self, window: float = 0.2, tol: float = 1e-5) -> bool:
        s = self.since(time.monotonic() - window)
        return len(s) >= 2 and float(np.max(np.abs(s[-1][1] - s[0][1]))) > tol

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:  # noqa: BLE001, S110 - already closed
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
