"""A relative-pose estimator reached over zenoh: the wire format, the worker, the client.

An external estimator (BundleSDF or FoundationPose on a GPU machine, or this package's own
default served remotely) runs as a zenoh **queryable** on ``key`` (default
:data:`DEFAULT_KEY`). A request carries the same inputs as :func:`~.relative_pose.relative_pose`
and the reply the same outputs (ΔT, score, flag, statistics) or the failure reason, so
:class:`RemoteEstimator` is a :class:`~.relative_pose.PoseEstimator` like any other.

Wire format (one message each way; this module is its only definition): an uncompressed
``.npz`` archive with

- ``header``: UTF-8 JSON as uint8, ``{"format": "hrt1.align/1", ...}``. Request: ``K``
  (3x3), ``K_live`` (3x3 or null), ``demo`` / ``live``: per frame ``{"T_ref_c": 4x4 or null}``.
  Reply: ``{"ok": true, "T_delta": 4x4, "score", "flagged", "time_s", "estimator", "stats"}``
  or ``{"ok": false, "reason": FailureReason value, "message"}``.
- request arrays per frame k of part p ∈ {demo, live}: ``p_rgb_k`` (PNG bytes of the RGB
  image), ``p_depth_k`` (PNG bytes of the depth in uint16 millimetres: 0.5 mm rounding),
  ``p_mask_k`` (PNG bytes, 0 / 255).

This module never opens a network connection itself: the caller hands it an open zenoh
session (``robot_bridge.session.open_session``: peer mode, scouting off, explicit endpoints),
so ``pipeline`` stays free of transport configuration.
"""
from __future__ import annotations

import io
import json
import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from .types import AlignmentError, FailureReason, RelativePose, RGBDFrame

log = logging.getLogger(__name__)

DEFAULT_KEY = "hrt1/align/estimate"
WIRE_FORMAT = "hrt1.align/1"


# ----------------------------------------------------------------------------- codec

def _png(img: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:  # pragma: no cover - cv2 encodes any uint8/uint16 image
        raise AlignmentError(FailureReason.BAD_INPUT, "could not encode an image as PNG")
    return np.frombuffer(buf.tobytes(), np.uint8)


def _unpng(arr: np.ndarray) -> np.ndarray:
    img = cv2.imdecode(np.asarray(arr, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise AlignmentError(FailureReason.BAD_INPUT, "request holds an unreadable PNG")
    return img


def _npz(header: dict, **arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
    return buf.getvalue()


def _unnpz(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        header = json.loads(arrays.pop("header").tobytes().decode())
    except Exception as exc:  # noqa: BLE001 - anything unreadable is a bad message
        raise AlignmentError(FailureReason.BAD_INPUT, f"unreadable alignment message ({exc})") from None
    if header.get("format") != WIRE_FORMAT:
        raise AlignmentError(FailureReason.BAD_INPUT,
                             f"alignment message format {header.get('format')!r}, expected {WIRE_FORMAT!r}")
    return header, arrays


def encode_request(demo_frames: Sequence[RGBDFrame], demo_masks, live_frames: Sequence[RGBDFrame], live_masks,
                   K: np.ndarray, K_live: np.ndarray | None = None) -> bytes:
    header: dict[str, Any] = {"format": WIRE_FORMAT, "K": np.asarray(K, float).tolist(),
                              "K_live": None if K_live is None else np.asarray(K_live, float).tolist()}
    arrays = {}
    for part, frames, masks in (("demo", demo_frames, demo_masks), ("live", live_frames, live_masks)):
        header[part] = []
        for k, (f, m) in enumerate(zip(frames, masks)):
            header[part].append({"T_ref_c": None if f.T_ref_c is None else np.asarray(f.T_ref_c, float).tolist()})
            arrays[f"{part}_rgb_{k}"] = _png(cv2.cvtColor(np.ascontiguousarray(f.rgb), cv2.COLOR_RGB2BGR))
            mm = np.clip(np.round(np.asarray(f.depth_m, np.float64) * 1000.0), 0, 65535).astype(np.uint16)
            arrays[f"{part}_depth_{k}"] = _png(mm)
            arrays[f"{part}_mask_{k}"] = _png(np.asarray(m, bool).astype(np.uint8) * 255)
        if len(masks) != len(frames):
            raise AlignmentError(FailureReason.BAD_INPUT, f"{len(frames)} {part} frames but {len(masks)} masks")
    return _npz(header, **arrays)


def decode_request(data: bytes) -> dict[str, Any]:
    """-> {"demo_frames", "demo_masks", "live_frames", "live_masks", "K", "K_live"}."""
    header, arrays = _unnpz(data)
    out: dict[str, Any] = {"K": np.asarray(header["K"], float),
                           "K_live": None if header.get("K_live") is None else np.asarray(header["K_live"], float)}
    for part in ("demo", "live"):
        frames, masks = [], []
        for k, fh in enumerate(header.get(part, [])):
            try:
                bgr = _unpng(arrays[f"{part}_rgb_{k}"])
                depth = _unpng(arrays[f"{part}_depth_{k}"]).astype(np.float32) * np.float32(1e-3)
                mask = _unpng(arrays[f"{part}_mask_{k}"]) > 0
            except KeyError as exc:
                raise AlignmentError(FailureReason.BAD_INPUT, f"request misses array {exc}") from None
            T = None if fh.get("T_ref_c") is None else np.asarray(fh["T_ref_c"], float)
            frames.append(RGBDFrame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth, T))
            masks.append(mask)
        out[f"{part}_frames"], out[f"{part}_masks"] = frames, masks
    return out


def encode_reply(result: RelativePose | AlignmentError) -> bytes:
    if isinstance(result, AlignmentError):
        return _npz({"format": WIRE_FORMAT, "ok": False, "reason": result.reason.value, "message": result.message})
    d = result.to_dict()
    return _npz({"format": WIRE_FORMAT, "ok": True, **d})


def decode_reply(data: bytes, name: str = "remote") -> RelativePose:
    """The reply as a RelativePose; a failure reply raises its AlignmentError."""
    header, _ = _unnpz(data)
    if not header.get("ok"):
        raise AlignmentError(header.get("reason", FailureReason.ESTIMATOR.value),
                             f"{name} estimator: {header.get('message', 'failed')}")
    from .relative_pose import transform_check

    T = transform_check(np.asarray(header["T_delta"], float))
    return RelativePose(T, float(header["score"]), bool(header["flagged"]), header.get("stats", {}),
                        float(header.get("time_s", 0.0)), f"{name}:{header.get('estimator', '?')}")


# ----------------------------------------------------------------------------- worker

class EstimatorWorker:
    """Serves ``estimator`` (any PoseEstimator) as a zenoh queryable on ``key`` of an open
    session. Requests are handled one at a time; :meth:`close` (or ``with``) undeclares it."""

    def __init__(self, session, estimator, key: str = DEFAULT_KEY):
        self.key = key
        self.estimator = estimator
        self.served = 0
        self._lock = threading.Lock()
        self._queryable = session.declare_queryable(key, self._handle)
        log.info("alignment worker %r serving on %s", getattr(estimator, "name", "?"), key)

    def _answer(self, payload) -> bytes:
        """The reply bytes for one request payload (never raises)."""
        try:
            if payload is None:
                raise AlignmentError(FailureReason.BAD_INPUT, "empty request")
            req = decode_request(payload.to_bytes())
            with self._lock:
                kwargs = {"K_live": req["K_live"]} if req["K_live"] is not None else {}
                return encode_reply(self.estimator.estimate(
                    req["demo_frames"], req["demo_masks"], req["live_frames"], req["live_masks"], req["K"], **kwargs))
        except AlignmentError as exc:
            return encode_reply(AlignmentError(exc.reason, exc.message))
        except Exception as exc:  # the worker must answer, whatever happened
            log.exception("alignment worker: estimator failed")
            return encode_reply(AlignmentError(FailureReason.ESTIMATOR, f"{type(exc).__name__}: {exc}"))

    def _handle(self, query) -> None:
        t0 = time.perf_counter()
        data = self._answer(query.payload)
        self.served += 1
        # express: send at once, not batched (a small reply to a large request otherwise waited
        # for the client's timeout here)
        query.reply(query.key_expr, data, express=True)
        query.drop()  # finish the query now, whatever still refers to it
        log.debug("alignment request answered in %.3f s", time.perf_counter() - t0)

    def close(self) -> None:
        self._queryable.undeclare()

    def __enter__(self) -> EstimatorWorker:  # noqa: PYI034
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemoteEstimator:
    """A PoseEstimator whose work is done by an :class:`EstimatorWorker` over zenoh.

    ``session``: an open zenoh session that reaches the worker; ``timeout`` [s] bounds the whole
    round trip (AlignmentError ``ESTIMATOR`` when no reply comes)."""

    def __init__(self, session, key: str = DEFAULT_KEY, timeout: float = 30.0, name: str = "remote"):
        self.session = session
        self.key = key
        self.timeout = float(timeout)
        self.name = name

    def estimate(self, demo_frames, demo_masks, live_frames, live_masks, K, K_live=None) -> RelativePose:
        t0 = time.perf_counter()
        request = encode_request(demo_frames, demo_masks, live_frames, live_masks, K, K_live)
        errors = []
        for reply in self.session.get(self.key, payload=request, timeout=self.timeout):
            if reply.ok is not None:
                result = decode_reply(reply.ok.payload.to_bytes(), self.name)
                return RelativePose(result.T_delta, result.score, result.flagged,
                                    {**result.stats, "remote_time_s": result.time_s}, time.perf_counter() - t0,
                                    result.estimator)
            errors.append(str(reply.err.payload.to_string()) if reply.err is not None else "error")
        raise AlignmentError(FailureReason.ESTIMATOR,
                             f"no answer from an alignment worker on {self.key!r} within {self.timeout:.0f} s"
                             + (f" ({'; '.join(errors)})" if errors else "")
                             + ": is the worker running and reachable (zenoh endpoints)?")
