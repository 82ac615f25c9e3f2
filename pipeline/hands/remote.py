"""Hands over zenoh: a worker (a queryable) serves any hand estimator; a client backend queries it.

So a GPU machine can run HaMeR (or MediaPipe, or the oracle) for the console::

    # on the GPU machine (or: hrt1 hands --serve --listen tcp/0.0.0.0:7461)
    worker = HandsWorker(estimator, open_session(ZenohConfig(listen=("tcp/0.0.0.0:7461",))))
    # on the console (or: hrt1 understand DEMO --hands remote --connect tcp/gpu-box:7461)
    hands = RemoteHands(ZenohConfig(connect=("tcp/gpu-box:7461",)), timeout_s=10)
    hands.estimate(rgb, K)  # -> [HandObservation], the same protocol as every backend

Wire format (both ways an ``.npz`` archive, ``allow_pickle=False``):

- request, on key ``<prefix>/estimate`` (default ``hrt1/hands/estimate``): ``rgb`` (H, W, 3)
  uint8; optionally ``depth`` (H, W) float32 metres, ``K`` (3, 3) float64, ``frame`` () int64
  (the frame index: the oracle needs it), ``reset`` () bool (forget the followed hand first);
- reply: ``meta`` () str, JSON ``{"hands": [{"side", "score", "aligned", "depth_relative",
  "source", "notes"}], "backend", "seconds"}``; per hand k the arrays ``h<k>_keypoints_2d``
  (21, 2), and where present ``h<k>_keypoints_3d`` (21, 3), ``h<k>_vertices`` (V, 3),
  ``h<k>_faces`` (T, 3), ``h<k>_translation_before`` / ``h<k>_translation_after`` (3,);
- an error is a zenoh error reply whose payload is the message (UTF-8).

The client raises :class:`RemoteHandsError` with the key and endpoints when the worker reports
an error or the reply is malformed, and :class:`HandsWorkerTimeout` when no answer came within
``timeout_s``: either no worker was reachable for that whole time (zenoh answers a query that
no queryable matches at once, so the client asks again until the deadline: that also covers a
link still coming up), or a worker took the query but was too slow.

:class:`RemoteHandSource` is the per-video use (``understand --hands remote``): it sends the
frame index and depth with each frame, and gives up on the worker (:class:`HandsWorkerGone`)
when none was reachable for the first frame's whole timeout, or when ``max_misses``
consecutive frames went unanswered, so an absent worker costs one timeout, not one per frame.
"""
from __future__ import annotations

import io
import json
import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from ..errors import HRT1Error, InputError
from .types import HandObservation, check_rgb

log = logging.getLogger(__name__)

DEFAULT_PREFIX = "hrt1/hands"
DEFAULT_TIMEOUT_S = 10.0
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7461"  # beside the align worker's 7460
DEFAULT_MAX_MISSES = 3
_RETRY_S = 0.05  # between queries that no queryable matched


class RemoteHandsError(HRT1Error):
    """No hands worker answered, or it answered with an error."""


class HandsWorkerTimeout(RemoteHandsError):
    """No answer within the timeout; ``worker_seen``: a worker took the query (slow, not absent)."""

    def __init__(self, message: str, worker_seen: bool):
        super().__init__(message)
        self.worker_seen = worker_seen


class HandsWorkerGone(RemoteHandsError):
    """The worker is absent or lost for good: stop asking it for the rest of the video."""


# ----------------------------------------------------------------------------- codec

def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _load(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def encode_request(rgb: np.ndarray, K: np.ndarray | None = None, depth_m: np.ndarray | None = None,
                   frame: int | None = None, reset: bool = False) -> bytes:
    arrays: dict[str, np.ndarray] = {"rgb": check_rgb(rgb), "reset": np.array(bool(reset))}
    if K is not None:
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3):
            raise InputError(f"K: expected a 3x3 matrix, got {K.shape}")
        arrays["K"] = K
    if depth_m is not None:
        d = np.asarray(depth_m, np.float32)
        if d.shape != arrays["rgb"].shape[:2]:
            raise InputError(f"depth {d.shape} and image {arrays['rgb'].shape[:2]} differ in size")
        arrays["depth"] = d
    if frame is not None:
        arrays["frame"] = np.array(int(frame), np.int64)
    return _npz(**arrays)


def decode_request(data: bytes) -> dict:
    try:
        a = _load(data)
    except Exception as exc:  # zipfile / ValueError: not an npz
        raise InputError(f"hands request: not an .npz archive ({exc})") from exc
    if "rgb" not in a:
        raise InputError("hands request: no 'rgb' array")
    return {"rgb": check_rgb(a["rgb"]), "K": a.get("K"), "depth": a.get("depth"),
            "frame": int(a["frame"]) if "frame" in a else None, "reset": bool(a.get("reset", False))}


_ARRAYS = ("keypoints_2d", "keypoints_3d", "vertices", "faces", "translation_before", "translation_after")


def encode_hands(hands: list[HandObservation], backend: str = "", seconds: float = 0.0) -> bytes:
    meta = {"hands": [], "backend": backend, "seconds": round(float(seconds), 4)}
    arrays: dict[str, np.ndarray] = {}
    for k, h in enumerate(hands):
        meta["hands"].append({"side": h.side, "score": float(h.score), "aligned": bool(h.aligned),
                              "depth_relative": bool(h.depth_relative), "source": h.source,
                              "notes": [str(n) for n in h.notes]})
        for name in _ARRAYS:
            v = getattr(h, name)
            if v is not None:
                arrays[f"h{k}_{name}"] = np.asarray(v, np.int64 if name == "faces" else np.float64)
    return _npz(meta=np.array(json.dumps(meta)), **arrays)


def decode_hands(data: bytes) -> list[HandObservation]:
    try:
        a = _load(data)
        meta = json.loads(str(a["meta"]))
        out = []
        for k, m in enumerate(meta["hands"]):
            kw = {name: a.get(f"h{k}_{name}") for name in _ARRAYS}
            out.append(HandObservation(side=m["side"], score=m["score"], aligned=m["aligned"],
                                       depth_relative=m["depth_relative"], source=m["source"] or "remote",
                                       notes=list(m["notes"]), **kw))
        return out
    except HRT1Error:
        raise
    except Exception as exc:
        raise RemoteHandsError(f"hands worker: malformed reply ({type(exc).__name__}: {exc})") from exc


# ----------------------------------------------------------------------------- worker

EstimateFn = Callable[..., list[HandObservation]]


def as_estimate_fn(estimator) -> EstimateFn:
    """``fn(rgb, K, depth=None, frame=None) -> [HandObservation]`` from a backend: an object with
    ``estimate(rgb, K)`` (MediaPipe, any HandEstimator), with ``estimate_frame(i, K)`` (the
    oracle, the HaMeR results; needs the request's ``frame``), or such a callable itself."""
    if hasattr(estimator, "estimate"):
        return lambda rgb, K, depth=None, frame=None: estimator.estimate(rgb, K)
    if hasattr(estimator, "estimate_frame"):
        def by_frame(rgb, K, depth=None, frame=None):
            if frame is None:
                raise InputError(f"the {getattr(estimator, 'name', 'hand')} backend needs the frame index "
                                 "(request 'frame')")
            return estimator.estimate_frame(frame, K)
        return by_frame
    if callable(estimator):
        return estimator
    raise InputError(f"not a hand estimator: {estimator!r}")


class HandsWorker:
    """Serves one estimator on ``<prefix>/estimate`` of ``session`` until :meth:`close`.

    Queries are answered one at a time (estimators keep per-video state and are not
    thread-safe); an estimator error becomes an error reply, never a dead worker.
    """

    def __init__(self, estimator, session, prefix: str = DEFAULT_PREFIX, name: str | None = None):
        self.fn = as_estimate_fn(estimator)
        self.estimator = estimator
        self.name = name or getattr(estimator, "name", type(estimator).__name__)
        self.key = f"{prefix.rstrip('/')}/estimate"
        self.session = session
        self.served = 0
        self._lock = threading.Lock()
        self._q = session.declare_queryable(self.key, self._on_query)
        log.info("hands worker (%s) serving %s", self.name, self.key)

    def _on_query(self, query) -> None:
        t0 = time.perf_counter()
        try:
            if query.payload is None:
                raise InputError("hands request without a payload (send encode_request(...))")
            req = decode_request(query.payload.to_bytes())
            with self._lock:
                if req["reset"] and hasattr(self.estimator, "reset"):
                    self.estimator.reset()
                hands = self.fn(req["rgb"], req["K"], depth=req["depth"], frame=req["frame"])
            body = encode_hands(list(hands), self.name, time.perf_counter() - t0)
        except Exception as exc:  # every failure is the client's error reply
            msg = str(exc) if isinstance(exc, HRT1Error) else f"{type(exc).__name__}: {exc}"
            log.warning("hands worker: %s", msg)
            query.reply_err(msg.encode())
            return
        self.served += 1
        query.reply(query.key_expr, body)

    def close(self) -> None:
        try:
            self._q.undeclare()
        except Exception:  # session already closed
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ----------------------------------------------------------------------------- client

def _endpoints(cfg) -> str:
    """'connect tcp/a:1, listen tcp/b:2' of a ZenohConfig, for the messages."""
    return "; ".join(f"{k} {', '.join(v)}" for k, v in (("connect", cfg.connect), ("listen", cfg.listen)) if v)


class RemoteHands:
    """A hand backend (``estimate(rgb, K)``) that asks a :class:`HandsWorker` over zenoh.

    ``session``: an open zenoh session, or a ``robot_bridge.session.ZenohConfig`` to open one
    (closed by :meth:`close`). ``timeout_s`` bounds each query.
    """

    name = "remote"

    def __init__(self, session, prefix: str = DEFAULT_PREFIX, timeout_s: float = DEFAULT_TIMEOUT_S):
        from robot_bridge.session import ZenohConfig, open_session

        if timeout_s <= 0:
            raise InputError(f"timeout_s must be > 0, got {timeout_s}")
        self._own = isinstance(session, ZenohConfig)
        self._where = _endpoints(session) if self._own else ""
        self.session = open_session(session) if self._own else session
        self.key = f"{prefix.rstrip('/')}/estimate"
        self.timeout_s = float(timeout_s)
        self._reset = False

    def reset(self) -> None:
        self._reset = True  # sent with the next query

    def estimate(self, rgb: np.ndarray, K: np.ndarray | None = None, depth_m: np.ndarray | None = None,
                 frame: int | None = None) -> list[HandObservation]:
        payload = encode_request(rgb, K, depth_m, frame, self._reset)
        t0 = time.monotonic()
        deadline = t0 + self.timeout_s
        while True:
            replies = list(self.session.get(self.key, payload=payload, timeout=max(deadline - time.monotonic(), 0.01)))
            for reply in replies:
                if reply.ok is not None:
                    self._reset = False
                    return decode_hands(reply.ok.payload.to_bytes())
            if replies:  # error replies only
                msg = replies[0].err.payload.to_bytes().decode("utf-8", "replace")
                if msg == "Timeout":  # zenoh's own: a worker has the query but did not answer in time
                    raise HandsWorkerTimeout(f"the hands worker on {self.key}{self._at()} did not answer within "
                                             f"{self.timeout_s:g} s (busy or slow: raise the timeout)", True)
                raise RemoteHandsError(f"hands worker on {self.key}: {msg}")
            if time.monotonic() >= deadline:
                break
            time.sleep(_RETRY_S)  # no queryable matched (yet): the worker or the link may still come up
        raise HandsWorkerTimeout(f"no hands worker answered on {self.key} within {self.timeout_s:g} s{self._at()} "
                                 f"(waited {time.monotonic() - t0:.1f} s): start one on the GPU machine "
                                 "(hrt1 hands --serve), and check the endpoints", False)

    def _at(self) -> str:
        return f" ({self._where})" if self._where else ""

    def estimate_frame(self, i: int, K: np.ndarray, rgb: np.ndarray | None = None) -> list[HandObservation]:
        if rgb is None:
            raise InputError("RemoteHands.estimate_frame needs the frame's rgb")
        return self.estimate(rgb, K, frame=i)

    def close(self) -> None:
        if self._own:
            self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ----------------------------------------------------------------------------- per video

def client_zenoh_config(connect=()):
    """The client's session: ``connect`` endpoints, else ``$HRT1_ZENOH_CONNECT`` (a router),
    else :data:`DEFAULT_ENDPOINT`. It never listens: ``$HRT1_ZENOH_LISTEN`` is the robot side's
    port, and taking it here would collide."""
    import dataclasses

    from robot_bridge.session import ZenohConfig

    env = ZenohConfig.from_env()
    return dataclasses.replace(env, connect=tuple(connect) or env.connect or (DEFAULT_ENDPOINT,), listen=())


class RemoteHandSource:
    """``understand``'s hand source over a worker: ``source(i, rgb, K, depth)`` -> hands.

    Sends the frame index (the oracle and per-frame result files need it) and the depth, and
    ``reset`` with the first frame (a new video: the worker forgets the hand it followed).
    Gives up with :class:`HandsWorkerGone` when no worker was reachable for the whole first
    timeout (absent from the start: one clear error, not one timeout per frame), or after
    ``max_misses`` consecutive unanswered frames (lost mid-run); a single slow frame, or an
    error reply (the worker is alive), is only that frame's error.
    """

    def __init__(self, session, prefix: str = DEFAULT_PREFIX, timeout_s: float = DEFAULT_TIMEOUT_S,
                 max_misses: int = DEFAULT_MAX_MISSES):
        if max_misses < 1:
            raise InputError(f"max_misses must be >= 1, got {max_misses}")
        self.client = RemoteHands(session, prefix, timeout_s)
        self.client.reset()
        self.max_misses = int(max_misses)
        self.answered = 0  # frames the worker answered (hands or an error)
        self.misses = 0  # consecutive frames without an answer

    def __call__(self, i: int, rgb: np.ndarray, K: np.ndarray | None, depth: np.ndarray | None = None):
        try:
            hands = self.client.estimate(rgb, K, depth, frame=i)
        except HandsWorkerTimeout as exc:
            self.misses += 1
            if not self.answered and not exc.worker_seen:
                raise HandsWorkerGone(f"{exc}; hands not estimated") from exc
            if self.misses >= self.max_misses:
                raise HandsWorkerGone(f"{exc}; {self.misses} frames in a row unanswered: "
                                      "the worker is gone, the remaining frames were not asked") from exc
            raise
        except RemoteHandsError:
            self.misses, self.answered = 0, self.answered + 1
            raise
        self.misses, self.answered = 0, self.answered + 1
        return hands

    def close(self) -> None:
        self.client.close()
