"""Hands over zenoh: a worker (a queryable) serves any hand estimator; a client backend queries it.

So a GPU machine can run HaMeR (or MediaPipe, or the oracle) for the console::

    # on the GPU machine
    worker = HandsWorker(estimator, open_session(ZenohConfig(listen=("tcp/0.0.0.0:7460",))))
    # on the console
    hands = RemoteHands(ZenohConfig(connect=("tcp/gpu-box:7460",)), timeout_s=10)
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

The client raises :class:`RemoteHandsError` with the key and endpoints when no worker answers
within ``timeout_s``, when the worker reports an error, or when the reply is malformed.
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


class RemoteHandsError(HRT1Error):
    """No hands worker answered, or it answered with an error."""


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
        self._where = (f"listen {list(session.listen)}, connect {list(session.connect)}" if self._own else "")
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
        errors = []
        for reply in self.session.get(self.key, payload=payload, timeout=self.timeout_s):
            if reply.ok is not None:
                self._reset = False
                return decode_hands(reply.ok.payload.to_bytes())
            errors.append(reply.err.payload.to_bytes().decode("utf-8", "replace"))
        if errors:
            raise RemoteHandsError(f"hands worker on {self.key}: {errors[0]}")
        where = f" ({self._where})" if self._where else ""
        raise RemoteHandsError(f"no hands worker answered on {self.key} within {self.timeout_s:g} s"
                               f"{where} (waited {time.monotonic() - t0:.1f} s): start one with "
                               "HandsWorker on the GPU machine, and check the endpoints")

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
