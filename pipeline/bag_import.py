"""Import a ROS bag (ROS 1 ``.bag`` or ROS 2 folder, sqlite3 or mcap) into a demo folder.

The result is a demo in the layout of DESIGN.md §4, written through :class:`DemoWriter` (so a
failed import leaves nothing behind and an existing demo is replaced only with ``overwrite``):

- colour from ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8 and their 8UC1/3/4 aliases)
  or ``sensor_msgs/CompressedImage`` (JPEG/PNG, as ``compressed_image_transport`` writes it);
- depth from ``sensor_msgs/Image`` 16UC1 / mono16 (millimetres) or 32FC1 (metres, converted to
  uint16 mm; NaN, inf, <= 0 and > 65.535 m become 0), or ``CompressedImage`` as PNG or as
  ``compressed_depth_image_transport``'s "compressedDepth" (12-byte header + PNG, 16UC1 and
  inverse-depth-quantised 32FC1);
- intrinsics K from ``sensor_msgs/CameraInfo`` (field ``K`` in ROS 1, ``k`` in ROS 2) or given;
- T_bc (camera in base) per frame from ``/tf`` + ``/tf_static`` (``tf2_msgs/TFMessage``, ROS 1
  ``tf/tfMessage`` too): the chain base -> ... -> camera through the tf tree, each dynamic edge
  interpolated at the frame stamp (translation linear, rotation SLERP), static edges constant.

Frames are the colour messages, timed by their header stamps: each is paired with the nearest
depth message (within ``sync_tolerance``), kept only where every dynamic tf edge of the chain
covers its stamp (within ``tf_tolerance``), then subsampled to ``fps`` on a regular time grid.
Every frame left out is counted in the :class:`ImportReport` with its reason.

The bag is read twice: once for the stamps (cheap: rosbags deserialises image data as views),
once to decode only the selected frames, so memory stays bounded by a few frames.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import struct
from collections import Counter, defaultdict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from .demo_store import DemoMeta, DemoWriter, check_intrinsics
from .errors import DemoFormatError, HRT1Error, InputError
from .geometry import compose, invert, make_T, quat_slerp, quat_to_rot

log = logging.getLogger(__name__)

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)

DEFAULT_TF_TOPICS = ("/tf", "/tf_static")

_NS = 1_000_000_000
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# compressed_depth_image_transport's ConfigHeader: int32 format + float32 depthParam[2]
_COMPRESSED_DEPTH_HEADER = 12
_MAX_LISTED_FRAMES = 8  # frames named in a message or a log line before "..."

# Skip reasons, as they appear in the report.
OUTSIDE_WINDOW = "outside_window"  # before --start or after --start + --duration
NO_DEPTH_MATCH = "no_depth_match"  # no depth message within sync_tolerance of the colour stamp
TF_OUT_OF_RANGE = "tf_out_of_range"  # outside a dynamic tf edge's data (beyond tolerance)
SUBSAMPLED = "subsampled"  # dropped to reach the requested fps
MAX_FRAMES = "max_frames"  # beyond --max-frames
SKIP_REASONS = (OUTSIDE_WINDOW, NO_DEPTH_MATCH, TF_OUT_OF_RANGE, SUBSAMPLED, MAX_FRAMES)


# ----------------------------------------------------------------------------- errors


class BagImportError(HRT1Error):
    """A bag cannot be imported as asked; the message names the bag and what is wrong."""


class BagTopicError(BagImportError):
    """A topic is not in the bag or carries the wrong message type."""


class MissingIntrinsicsError(BagImportError):
    """No camera_info in the bag and no K given."""


class TFChainError(BagImportError):
    """The tf tree in the bag does not connect the base and camera frames."""


class UnsupportedEncodingError(BagImportError):
    """An image encoding or compression format this importer does not decode."""


class NoFramesError(BagImportError):
    """No colour frame survived synchronisation, tf lookup and the time window."""


# ----------------------------------------------------------------------------- config / report


@dataclasses.dataclass(frozen=True)
class BagImportConfig:
    """What to import from a bag and how; units in brackets."""

    rgb_topic: str
    depth_topic: str
    camera_info_topic: str | None = None  # None: <rgb namespace>/camera_info if the bag has it
    K: tuple[float, float, float, float] | None = None  # (fx, fy, cx, cy) [px], over camera_info
    base_frame: str = "base_link"
    camera_frame: str = "head_camera_rgb_optical_frame"
    tf_topics: tuple[str, ...] = DEFAULT_TF_TOPICS  # a name ending in "tf_static" is static
    fps: float = 10.0  # [Hz] frame rate of the demo (HRT1 records ~10 fps)
    start: float = 0.0  # [s] after the first colour frame
    duration: float | None = None  # [s] from start; None = to the end
    max_frames: int | None = None
    sync_tolerance: float | None = None  # [s] colour-depth stamp difference; None = 1 / (2 fps)
    tf_tolerance: float = 0.02  # [s] how far a stamp may lie outside a dynamic tf edge's data
    rgb_format: Literal["png", "jpg"] = "png"  # png keeps raw colour pixel-exact
    task: str = ""
    manipulated: str | None = None
    secondary: str | None = None
    overwrite: bool = False

    def __post_init__(self):
        if not self.rgb_topic or not self.depth_topic:
            raise InputError("bag import: rgb_topic and depth_topic are required")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise InputError(f"bag import: fps must be a positive number [Hz], got {self.fps!r}")
        if not (np.isfinite(self.start) and self.start >= 0):
            raise InputError(f"bag import: start must be >= 0 [s], got {self.start!r}")
        if self.duration is not None and not (np.isfinite(self.duration) and self.duration > 0):
            raise InputError(f"bag import: duration must be > 0 [s], got {self.duration!r}")
        if self.max_frames is not None and (
            isinstance(self.max_frames, bool)
            or int(self.max_frames) != self.max_frames
            or self.max_frames < 1
        ):
            raise InputError(
                f"bag import: max_frames must be a positive integer, got {self.max_frames!r}"
            )
        if self.sync_tolerance is not None and not (
            np.isfinite(self.sync_tolerance) and self.sync_tolerance >= 0
        ):
            raise InputError(
                f"bag import: sync_tolerance must be >= 0 [s], got {self.sync_tolerance!r}"
            )
        if not (np.isfinite(self.tf_tolerance) and self.tf_tolerance >= 0):
            raise InputError(
                f"bag import: tf_tolerance must be >= 0 [s], got {self.tf_tolerance!r}"
            )
        if self.K is not None:
            if len(self.K) != 4 or not all(np.isfinite(v) for v in self.K):
                raise InputError(
                    f"bag import: K must be 4 numbers fx, fy, cx, cy [px], got {self.K!r}"
                )
            if self.K[0] <= 0 or self.K[1] <= 0:
                raise InputError(
                    "bag import: focal lengths must be positive, "
                    f"got fx={self.K[0]}, fy={self.K[1]}"
                )
        if self.rgb_format not in ("png", "jpg"):
            raise InputError(
                f"bag import: rgb_format must be 'png' or 'jpg', got {self.rgb_format!r}"
            )
        if not self.tf_topics:
            raise InputError("bag import: tf_topics must name at least one topic")

    @property
    def sync_tolerance_s(self) -> float:
        """Colour-depth pairing tolerance [s]."""
        return self.sync_tolerance if self.sync_tolerance is not None else 0.5 / self.fps


@dataclasses.dataclass(frozen=True)
class SkippedFrame:
    """One colour message left out, with why (one of :data:`SKIP_REASONS`)."""

    index: int  # ordinal of the colour message on its topic
    stamp: float  # [s] header stamp (epoch or sim time, as recorded)
    reason: str
    detail: str = ""


@dataclasses.dataclass(frozen=True)
class ImportReport:
    """What an import did: frames written, frames skipped and why, time span, topics."""

    bag: str
    out: str
    frames_written: int
    colour_messages: int
    depth_messages: int
    skipped: Mapping[str, int]  # reason -> count (every reason in SKIP_REASONS is present)
    skipped_frames: tuple[SkippedFrame, ...]  # the ones worth naming: no depth match, no tf
    time_span: tuple[float, float]  # [s] header stamps of the first and last written frame
    fps: float  # [Hz] written to meta.json
    achieved_fps: float  # [Hz] mean rate of the written frames
    topics: Mapping[str, str]  # every topic in the bag -> its message type
    rgb_topic: str
    depth_topic: str
    camera_info_topic: str | None
    intrinsics_source: str  # "camera_info" or "given"
    K: tuple[tuple[float, ...], ...]
    image_size: tuple[int, int]  # (width, height) [px]
    base_frame: str
    camera_frame: str
    frame_stamps: tuple[float, ...]  # [s] header stamp of each written frame
    warnings: tuple[str, ...] = ()

    @property
    def duration(self) -> float:
        """[s] between the first and the last written frame."""
        return self.time_span[1] - self.time_span[0]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["skipped"] = dict(self.skipped)
        d["topics"] = dict(self.topics)
        d["duration"] = self.duration
        return d

    def summary(self) -> str:
        """A few lines for people."""
        skipped = ", ".join(f"{k} {v}" for k, v in self.skipped.items() if v) or "none"
        lines = [
            f"{self.out}: {self.frames_written} frames "
            f"({self.image_size[0]} x {self.image_size[1]}) "
            f"from {self.bag}",
            f"  time span {self.duration:.2f} s at {self.achieved_fps:.2f} fps "
            f"(meta fps {self.fps:g}); {self.colour_messages} colour, "
            f"{self.depth_messages} depth messages",
            f"  skipped: {skipped}",
            f"  K from {self.intrinsics_source}"
            + (f" ({self.camera_info_topic})" if self.intrinsics_source == "camera_info" else "")
            + f"; T_bc = {self.camera_frame} in {self.base_frame}",
        ]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


# ----------------------------------------------------------------------------- image decoding

# encoding -> (numpy dtype, channels)
_RAW_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "8uc1": ("u1", 1),
    "8uc3": ("u1", 3),
    "8uc4": ("u1", 4),
    "16uc1": ("u2", 1),
    "mono16": ("u2", 1),
    "32fc1": ("f4", 1),
}
COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC1", "8UC3", "8UC4")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")


def image_msg_to_array(msg) -> np.ndarray:
    """Pixels of a ``sensor_msgs/Image`` as (H, W) or (H, W, C), native byte order.

    Honours ``step`` (row stride in bytes, may include padding) and ``is_bigendian``.
    """
    enc = str(msg.encoding)
    if enc.lower() not in _RAW_ENCODINGS:
        raise UnsupportedEncodingError(
            f"image encoding {enc!r} is not supported (colour: {', '.join(COLOUR_ENCODINGS)}; "
            f"depth: {', '.join(DEPTH_ENCODINGS)})"
        )
    kind, channels = _RAW_ENCODINGS[enc.lower()]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = int(kind[1])
    row_bytes = w * channels * itemsize
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if h <= 0 or w <= 0:
        raise InputError(f"image of {w} x {h} pixels ({enc})")
    if step < row_bytes:
        raise InputError(
            f"image step {step} is smaller than a row "
            f"({w} px x {channels} x {itemsize} B = {row_bytes})"
        )
    if data.size < step * (h - 1) + row_bytes:
        raise InputError(
            f"image data holds {data.size} bytes, {w} x {h} {enc} with step {step} needs "
            f"{step * (h - 1) + row_bytes}"
        )
    if data.size < step * h:  # the last row's padding may be absent
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[: step * h].reshape(h, step)[:, :row_bytes]
    dtype = (
        np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
        if itemsize > 1
        else np.dtype(kind)
    )
    px = np.ascontiguousarray(rows).view(dtype).astype(np.dtype(kind), copy=False)
    return px.reshape(h, w) if channels == 1 else px.reshape(h, w, channels)


def raw_to_rgb(px: np.ndarray, encoding: str) -> np.ndarray:
    """H x W x 3 uint8 RGB from raw pixels in a colour ``encoding``."""
    enc = encoding.lower()
    if enc not in ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8uc1", "8uc3", "8uc4"):
        raise UnsupportedEncodingError(
            f"colour encoding {encoding!r} is not supported "
            f"(use one of {', '.join(COLOUR_ENCODINGS)})"
        )
    if enc in ("mono8", "8uc1"):
        return np.repeat(px[:, :, None], 3, axis=2)
    if enc == "rgb8":
        return np.ascontiguousarray(px)
    if enc == "rgba8":
        return np.ascontiguousarray(px[:, :, :3])
    # bgr8, 8UC3 (OpenCV's BGR by convention), bgra8, 8UC4
    return np.ascontiguousarray(px[:, :, 2::-1])


def decode_compressed_rgb(data: bytes, fmt: str) -> np.ndarray:
    """H x W x 3 uint8 RGB from a ``CompressedImage`` (JPEG or PNG).

    ``compressed_image_transport`` writes ``format`` as "<encoding>; jpeg compressed bgr8"
    (older: just "jpeg"); the encoded image is BGR unless its target encoding is rgb.
    """
    if "compresseddepth" in fmt.lower():
        raise UnsupportedEncodingError(
            f"colour topic carries compressedDepth images (format {fmt!r})"
        )
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UnsupportedEncodingError(
            f"compressed colour image (format {fmt!r}) is not a decodable JPEG/PNG"
        )
    if img.dtype != np.uint8:
        raise UnsupportedEncodingError(
            f"compressed colour image (format {fmt!r}) is {img.dtype}, expected 8-bit"
        )
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    target = (
        fmt.lower().split("compressed", 1)[1].strip() if "compressed" in fmt.lower() else "bgr8"
    )
    if target.startswith("rgb"):  # encoder was handed RGB bytes as if they were BGR
        return np.ascontiguousarray(img[:, :, :3])
    return np.ascontiguousarray(img[:, :, 2::-1])


def metres_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """uint16 millimetres from float metres; NaN, inf, <= 0 and beyond 65.535 m become 0."""
    d = np.asarray(depth_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        mm = np.rint(d * 1000.0)
        ok = np.isfinite(mm) & (mm > 0) & (mm <= np.iinfo(np.uint16).max)
    return np.where(ok, mm, 0).astype(np.uint16)


def decode_compressed_depth(data: bytes, fmt: str) -> np.ndarray:
    """uint16 mm from a "compressedDepth" message (``compressed_depth_image_transport``).

    ``data`` is a 12-byte ConfigHeader (int32 format, float32 depthQuantA, depthQuantB; little
    endian) then a 16-bit PNG. For 16UC1 the PNG holds the millimetres; for 32FC1 it holds the
    quantised inverse depth v, depth = depthQuantA / (v - depthQuantB) [m], v = 0 meaning none.
    """
    encoding = fmt.split(";", 1)[0].strip().lower()
    if "rvl" in fmt.lower():
        raise UnsupportedEncodingError(
            f"compressedDepth with RVL compression (format {fmt!r}) is not supported; "
            "record raw depth or compressedDepth png"
        )
    raw = bytes(data)
    quant = None
    if raw[:8] == _PNG_MAGIC:  # some early versions wrote no header
        png = raw
    elif raw[_COMPRESSED_DEPTH_HEADER : _COMPRESSED_DEPTH_HEADER + 8] == _PNG_MAGIC:
        _, quant_a, quant_b = struct.unpack("<iff", raw[:_COMPRESSED_DEPTH_HEADER])
        quant = (float(quant_a), float(quant_b))
        png = raw[_COMPRESSED_DEPTH_HEADER:]
    else:
        raise UnsupportedEncodingError(
            f"compressedDepth message (format {fmt!r}) holds no PNG after its "
            f"{_COMPRESSED_DEPTH_HEADER}-byte header"
        )
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise UnsupportedEncodingError(
            f"compressedDepth PNG (format {fmt!r}) is not a single-channel 16-bit image"
        )
    if encoding in ("16uc1", "mono16"):
        return img
    if encoding == "32fc1":
        if quant is None:
            raise UnsupportedEncodingError(
                f"compressedDepth 32FC1 (format {fmt!r}) without its quantisation header"
            )
        a, b = quant
        inv = img.astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth_m = np.where(img > 0, a / (inv - b), np.nan)
        return metres_to_mm(depth_m)
    raise UnsupportedEncodingError(
        f"compressedDepth of encoding {encoding!r} (format {fmt!r}) is not supported "
        "(16UC1 or 32FC1)"
    )


def decode_colour(msg, msgtype: str) -> np.ndarray:
    """H x W x 3 uint8 RGB from an Image or CompressedImage message."""
    if msgtype == COMPRESSED_TYPE:
        return decode_compressed_rgb(np.asarray(msg.data, np.uint8).tobytes(), str(msg.format))
    enc = str(msg.encoding)
    if enc.lower() in ("16uc1", "mono16", "32fc1"):
        raise UnsupportedEncodingError(
            f"colour topic carries {enc} images (is this the depth topic?)"
        )
    return raw_to_rgb(image_msg_to_array(msg), enc)


def decode_depth_mm(msg, msgtype: str) -> np.ndarray:
    """H x W uint16 millimetres from an Image (16UC1, mono16, 32FC1) or CompressedImage message."""
    if msgtype == COMPRESSED_TYPE:
        fmt = str(msg.format)
        data = np.asarray(msg.data, np.uint8).tobytes()
        if "compresseddepth" in fmt.lower():
            return decode_compressed_depth(data, fmt)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16 or img.ndim != 2:
            raise UnsupportedEncodingError(
                f"compressed depth (format {fmt!r}) must be a 16-bit single-channel PNG "
                "or compressedDepth"
            )
        return img
    enc = str(msg.encoding).lower()
    if enc not in ("16uc1", "mono16", "32fc1"):
        raise UnsupportedEncodingError(
            f"depth encoding {msg.encoding!r} is not supported "
            f"(use one of {', '.join(DEPTH_ENCODINGS)})"
        )
    px = image_msg_to_array(msg)
    return metres_to_mm(px) if enc == "32fc1" else px


# ----------------------------------------------------------------------------- tf


@dataclasses.dataclass(frozen=True)
class TFEdge:
    """Samples of T_parent_child (child pose in parent) on one tf edge, sorted by stamp."""

    parent: str
    child: str
    static: bool
    stamps_ns: np.ndarray  # (n,) int64
    t: np.ndarray  # (n, 3) [m]
    q_xyzw: np.ndarray  # (n, 4) unit quaternions, ROS order

    @property
    def span_ns(self) -> tuple[int, int]:
        return int(self.stamps_ns[0]), int(self.stamps_ns[-1])


def normalise_frame(name: str) -> str:
    """tf frame id without the leading '/' that ROS 1 tolerated."""
    return str(name).lstrip("/")


def stamp_ns(stamp) -> int:
    """Nanoseconds of a builtin_interfaces/Time (ROS 1 time is mapped to it by rosbags)."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def build_tf_tree(
    samples: Sequence[tuple[str, str, int, Sequence[float], Sequence[float], bool]],
    warnings: list[str] | None = None,
) -> dict[str, TFEdge]:
    """Edges keyed by child frame from samples (parent, child, stamp_ns, t, q_xyzw, static).

    Repeated stamps keep the last sample; a static edge keeps its latest sample only (tf2
    semantics). A child published under two parents keeps the parent with more samples.
    """
    grouped: dict[tuple[str, str], list] = defaultdict(list)
    static_edges: set[tuple[str, str]] = set()
    for parent, child, t_ns, t, q, static in samples:
        key = (normalise_frame(parent), normalise_frame(child))
        grouped[key].append((int(t_ns), t, q))
        if static:
            static_edges.add(key)
    by_child: dict[str, list[tuple[str, str]]] = defaultdict(list)
    for parent, child in grouped:
        by_child[child].append((parent, child))
    tree: dict[str, TFEdge] = {}
    for child, keys in by_child.items():
        key = max(keys, key=lambda k: len(grouped[k]))
        if len(keys) > 1:
            msg = (
                f"tf frame {child!r} has several parents "
                f"({', '.join(sorted(k[0] for k in keys))}); "
                f"using {key[0]!r}"
            )
            log.warning(msg)
            if warnings is not None:
                warnings.append(msg)
        rows = sorted(enumerate(grouped[key]), key=lambda r: (r[1][0], r[0]))
        stamps = np.array([r[1][0] for r in rows], dtype=np.int64)
        keep = np.append(stamps[1:] != stamps[:-1], True)  # last of equal stamps
        static = key in static_edges
        if static:
            keep = np.zeros(len(rows), bool)
            keep[-1] = True
        t = np.array([r[1][1] for r in rows], dtype=np.float64)[keep]
        q = np.array([r[1][2] for r in rows], dtype=np.float64)[keep]
        n = np.linalg.norm(q, axis=1, keepdims=True)
        if not np.all(np.isfinite(q)) or np.any(n < 1e-9) or not np.all(np.isfinite(t)):
            raise TFChainError(
                f"tf edge {key[0]} -> {child} has a NaN or zero-norm quaternion / translation"
            )
        tree[child] = TFEdge(key[0], child, static, stamps[keep], t, q / n)
    return tree


def tf_frames(tree: Mapping[str, TFEdge]) -> list[str]:
    """Every frame named in the tree, sorted."""
    return sorted({e.child for e in tree.values()} | {e.parent for e in tree.values()})


def _path_to_root(tree: Mapping[str, TFEdge], frame: str) -> list[str]:
    path = [frame]
    while path[-1] in tree:
        parent = tree[path[-1]].parent
        if parent in path:
            raise TFChainError(
                f"tf tree has a cycle through {parent!r}: {' -> '.join(path + [parent])}"
            )
        path.append(parent)
    return path


def tf_chain(
    tree: Mapping[str, TFEdge], target: str, source: str
) -> tuple[list[TFEdge], list[TFEdge]]:
    """Edges from ``target`` up to the common ancestor and from ``source`` up to it.

    T_target_source = inv(T_root_target) @ T_root_source with each T_root_x the product of the
    edges on x's path (root first). Raises :class:`TFChainError` naming both frames and the
    frames the tree has when they are not connected.
    """
    target, source = normalise_frame(target), normalise_frame(source)
    up_t, up_s = _path_to_root(tree, target), _path_to_root(tree, source)
    common = next((f for f in up_t if f in set(up_s)), None)
    if common is None:
        frames = tf_frames(tree)
        missing = [f for f in (target, source) if f not in frames]
        why = (
            f"frame(s) {', '.join(repr(f) for f in missing)} not in the tf data"
            if missing
            else f"{target!r} is under {up_t[-1]!r} and {source!r} under {up_s[-1]!r}, "
            "two separate trees"
        )
        raise TFChainError(
            f"no tf chain from {target!r} to {source!r} ({why}); frames in the bag: "
            f"{', '.join(frames) if frames else '(none: no tf messages)'}"
        )
    edges_t = [tree[f] for f in up_t[: up_t.index(common)]]
    edges_s = [tree[f] for f in up_s[: up_s.index(common)]]
    return edges_t, edges_s


def interpolate_edge(
    edge: TFEdge, stamps_ns: np.ndarray, tol_ns: int
) -> tuple[np.ndarray, np.ndarray]:
    """T_parent_child (n, 4, 4) at ``stamps_ns`` and a mask of stamps the edge covers.

    Static: constant, always valid. Dynamic: linear translation and SLERP between the two
    neighbouring samples; within ``tol_ns`` outside the data the end sample is held; further
    out the stamp is invalid (its T is the held end sample, not to be used).
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    n = stamps_ns.shape[0]
    if edge.static or len(edge.stamps_ns) == 1:
        T = np.broadcast_to(
            make_T(quat_to_rot(edge.q_xyzw[-1], "xyzw"), edge.t[-1]), (n, 4, 4)
        ).copy()
        if edge.static:
            return T, np.ones(n, bool)
        return T, np.abs(stamps_ns - edge.stamps_ns[0]) <= tol_ns
    ts = edge.stamps_ns
    i = np.clip(np.searchsorted(ts, stamps_ns, side="right") - 1, 0, len(ts) - 2)
    t0, t1 = ts[i], ts[i + 1]
    s = np.clip((stamps_ns - t0).astype(np.float64) / (t1 - t0).astype(np.float64), 0.0, 1.0)
    q = quat_slerp(edge.q_xyzw[i], edge.q_xyzw[i + 1], s, "xyzw")
    t = (1.0 - s)[:, None] * edge.t[i] + s[:, None] * edge.t[i + 1]
    valid = (stamps_ns >= ts[0] - tol_ns) & (stamps_ns <= ts[-1] + tol_ns)
    return make_T(quat_to_rot(q, "xyzw"), t), valid


def lookup_transform(
    tree: Mapping[str, TFEdge], target: str, source: str, stamps_ns, tol_ns: int = 0
) -> tuple[np.ndarray, np.ndarray, list[TFEdge]]:
    """T_target_source (n, 4, 4) at each stamp, a validity mask, and the dynamic edges used.

    A stamp is valid where every dynamic edge of the chain covers it (within ``tol_ns``).
    """
    stamps_ns = np.atleast_1d(np.asarray(stamps_ns, dtype=np.int64))
    edges_t, edges_s = tf_chain(tree, target, source)
    n = stamps_ns.shape[0]
    valid = np.ones(n, bool)

    def root_T(edges: list[TFEdge]) -> np.ndarray:
        nonlocal valid
        T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        for e in reversed(edges):  # root-most edge first
            T_e, ok = interpolate_edge(e, stamps_ns, tol_ns)
            T = T @ T_e
            valid &= ok
        return T

    T_root_target = root_T(edges_t)
    T_root_source = root_T(edges_s)
    dynamic = [e for e in edges_t + edges_s if not e.static]
    return compose(invert(T_root_target), T_root_source), valid, dynamic


# ----------------------------------------------------------------------------- synchronisation


def match_nearest(
    query_ns: np.ndarray, ref_ns: np.ndarray, tol_ns: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per query stamp: index of the nearest ref stamp (-1 beyond ``tol_ns``), and |dt| [ns]."""
    query_ns = np.asarray(query_ns, dtype=np.int64)
    ref_ns = np.asarray(ref_ns, dtype=np.int64)
    if ref_ns.size == 0:
        return np.full(query_ns.shape, -1), np.full(query_ns.shape, np.iinfo(np.int64).max)
    order = np.argsort(ref_ns, kind="stable")
    r = ref_ns[order]
    j = np.clip(np.searchsorted(r, query_ns), 1, max(len(r) - 1, 1))
    if len(r) == 1:
        best = np.zeros(query_ns.shape, int)
    else:
        best = np.where(np.abs(query_ns - r[j - 1]) <= np.abs(r[j] - query_ns), j - 1, j)
    dt = np.abs(query_ns - r[best])
    idx = np.where(dt <= tol_ns, order[best], -1)
    return idx, dt


def subsample_to_fps(stamps_ns: np.ndarray, fps: float) -> np.ndarray:
    """Indices (ascending) of the stamps nearest to a regular grid t0 + k / fps.

    Each grid point takes the nearest stamp within half a period, each stamp at most once, so a
    faster stream comes out at ``fps`` on average and a slower one is kept whole.
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    if stamps_ns.size == 0:
        return np.zeros(0, int)
    order = np.argsort(stamps_ns, kind="stable")
    s = stamps_ns[order]
    period = _NS / fps
    # the last grid point lies at most a quarter period past the last stamp
    n_grid = int(np.floor((s[-1] - s[0] + period / 4) / period)) + 1
    grid = s[0] + np.rint(np.arange(n_grid) * period).astype(np.int64)
    j = np.clip(np.searchsorted(s, grid), 1, max(len(s) - 1, 1))
    if len(s) == 1:
        best = np.zeros(n_grid, int)
    else:
        best = np.where(np.abs(grid - s[j - 1]) <= np.abs(s[j] - grid), j - 1, j)
    ok = np.abs(s[best] - grid) <= period / 2
    return np.unique(order[best[ok]])


# ----------------------------------------------------------------------------- bag access


def _resolve_topic(
    name: str, topics: Mapping[str, Any], bag: Path, role: str, allowed: Sequence[str]
) -> str:
    """The bag's spelling of topic ``name`` (with or without leading '/'), type-checked."""
    candidates = [name, "/" + name.lstrip("/"), name.lstrip("/")]
    found = next((c for c in candidates if c in topics), None)
    if found is None:
        raise BagTopicError(
            f"{bag}: {role} topic {name!r} is not in the bag; topics: {_topic_list(topics)}"
        )
    msgtype = topics[found].msgtype
    if msgtype not in allowed:
        raise BagTopicError(
            f"{bag}: {role} topic {found!r} carries {msgtype or 'several types'}, expected "
            f"{' or '.join(allowed)}"
        )
    return found


def _topic_list(topics: Mapping[str, Any]) -> str:
    if not topics:
        return "(none)"
    return ", ".join(f"{name} [{info.msgtype}]" for name, info in sorted(topics.items()))


def default_camera_info_topic(rgb_topic: str) -> str:
    """``/ns/image_raw[/compressed]`` -> ``/ns/camera_info`` (the image_transport convention)."""
    parts = rgb_topic.rstrip("/").split("/")
    if parts and parts[-1] in ("compressed", "compressedDepth", "theora", "zstd"):
        parts = parts[:-1]
    return "/".join(parts[:-1] + ["camera_info"]) if len(parts) > 1 else "camera_info"


def _open_reader(bag: Path):
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    if not bag.exists():
        raise BagImportError(f"{bag}: bag does not exist")
    if bag.is_file() and bag.name == "metadata.yaml":
        bag = bag.parent
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as exc:
        raise BagImportError(
            f"{bag}: not a readable ROS 1 bag or ROS 2 bag folder ({type(exc).__name__}: {exc})"
        ) from None
    return reader


def _deserialize(reader, raw: bytes, msgtype: str, topic: str, bag: Path):
    from rosbags.highlevel import AnyReaderError

    try:
        return reader.deserialize(raw, msgtype)
    except (AnyReaderError, ValueError, KeyError, IndexError, struct.error) as exc:
        raise BagImportError(
            f"{bag}: cannot decode a {msgtype} message on {topic} ({exc})"
        ) from None


def _read_intrinsics(
    reader, topic: str, bag: Path, warnings: list[str]
) -> tuple[np.ndarray, tuple[int, int]]:
    """K and (width, height) from the first CameraInfo message on ``topic``."""
    conns = reader.topics[topic].connections
    for conn, _, raw in reader.messages(connections=conns):
        msg = _deserialize(reader, raw, conn.msgtype, topic, bag)
        k = getattr(msg, "k", None)
        if k is None:
            k = msg.K  # ROS 1 spelling
        K = np.asarray(k, dtype=np.float64).reshape(3, 3)
        if not np.any(K):
            raise MissingIntrinsicsError(
                f"{bag}: camera_info on {topic} has an all-zero K (uncalibrated camera); "
                "pass K (--K fx,fy,cx,cy)"
            )
        try:
            K = check_intrinsics(K, f"{bag}: camera_info on {topic}")
        except DemoFormatError as exc:
            raise BagImportError(str(exc)) from None
        D = np.asarray(getattr(msg, "d", getattr(msg, "D", [])), dtype=np.float64)
        if D.size and np.any(np.abs(D) > 1e-12):
            warnings.append(
                f"camera_info on {topic} has non-zero distortion {np.round(D, 5).tolist()} "
                f"({msg.distortion_model}); frames are stored as recorded, not rectified"
            )
        return K, (int(msg.width), int(msg.height))
    raise MissingIntrinsicsError(
        f"{bag}: missing intrinsics: camera_info topic {topic} has no messages; "
        "pass K (--K fx,fy,cx,cy)"
    )


def _read_tf(reader, topics: Sequence[str], bag: Path, warnings: list[str]) -> dict[str, TFEdge]:
    samples = []
    for topic in topics:
        static = topic.rstrip("/").endswith("tf_static")
        conns = reader.topics[topic].connections
        for conn, _, raw in reader.messages(connections=conns):
            msg = _deserialize(reader, raw, conn.msgtype, topic, bag)
            for tr in msg.transforms:
                v, r = tr.transform.translation, tr.transform.rotation
                samples.append(
                    (
                        tr.header.frame_id,
                        tr.child_frame_id,
                        stamp_ns(tr.header.stamp),
                        (v.x, v.y, v.z),
                        (r.x, r.y, r.z, r.w),
                        static,
                    )
                )
    log.debug("%d tf samples from %s", len(samples), ", ".join(topics))
    return build_tf_tree(samples, warnings)


@dataclasses.dataclass
class _Stream:
    """Stamps and shapes of one image topic (first pass)."""

    topic: str
    msgtype: str
    stamps_ns: np.ndarray  # header stamps (bag time where the header's is 0)
    frame_ids: list[str]
    keys: dict[
        tuple[int, int], list[int]
    ]  # (bag time, raw header stamp) -> ordinals, to find them again


def _scan_stamps(reader, topic: str, bag: Path, warnings: list[str]) -> _Stream:
    """Header stamps of every message on ``topic`` (bag receive time where the header's is 0)."""
    conns = reader.topics[topic].connections
    stamps, frame_ids, zero = [], set(), 0
    keys: dict[tuple[int, int], list[int]] = defaultdict(list)
    msgtype = conns[0].msgtype
    for conn, t_bag, raw in reader.messages(connections=conns):
        msg = _deserialize(reader, raw, conn.msgtype, topic, bag)
        t = stamp_ns(msg.header.stamp)
        keys[(int(t_bag), t)].append(len(stamps))
        if t == 0:
            zero += 1
            t = int(t_bag)
        stamps.append(t)
        frame_ids.add(normalise_frame(msg.header.frame_id))
    if zero:
        warnings.append(
            f"{zero} messages on {topic} have a zero header stamp; their bag time is used"
        )
    return _Stream(topic, msgtype, np.array(stamps, dtype=np.int64), sorted(frame_ids), dict(keys))


# ----------------------------------------------------------------------------- selection


@dataclasses.dataclass(frozen=True)
class _Selection:
    rgb_index: np.ndarray  # ordinals on the colour topic, in frame order
    depth_index: np.ndarray  # paired ordinals on the depth topic
    T_bc: np.ndarray  # (n, 4, 4)
    skipped: dict[str, int]
    skipped_frames: tuple[SkippedFrame, ...]


def select_frames(
    rgb_ns: np.ndarray, depth_ns: np.ndarray, tree: Mapping[str, TFEdge], config: BagImportConfig
) -> _Selection:
    """Apply window, colour-depth pairing, tf coverage, fps and max_frames; look up T_bc."""
    rgb_ns = np.asarray(rgb_ns, dtype=np.int64)
    skipped = {r: 0 for r in SKIP_REASONS}
    named: list[SkippedFrame] = []
    idx = np.argsort(rgb_ns, kind="stable")
    if idx.size == 0:
        return _Selection(idx, idx, np.zeros((0, 4, 4)), skipped, ())
    t0 = rgb_ns[idx[0]] + int(round(config.start * _NS))
    in_win = rgb_ns[idx] >= t0
    if config.duration is not None:
        in_win &= rgb_ns[idx] <= t0 + int(round(config.duration * _NS))
    skipped[OUTSIDE_WINDOW] = int((~in_win).sum())
    idx = idx[in_win]

    d_idx, d_dt = match_nearest(rgb_ns[idx], depth_ns, int(round(config.sync_tolerance_s * _NS)))
    for i, dt in zip(idx[d_idx < 0], d_dt[d_idx < 0], strict=True):
        detail = (
            f"nearest depth {dt / _NS:.3f} s away"
            if dt < np.iinfo(np.int64).max
            else "no depth messages"
        )
        named.append(SkippedFrame(int(i), rgb_ns[i] / _NS, NO_DEPTH_MATCH, detail))
    skipped[NO_DEPTH_MATCH] = int((d_idx < 0).sum())
    idx, d_idx = idx[d_idx >= 0], d_idx[d_idx >= 0]

    T_bc, ok, dynamic = lookup_transform(
        tree,
        config.base_frame,
        config.camera_frame,
        rgb_ns[idx],
        int(round(config.tf_tolerance * _NS)),
    )
    if (~ok).any():
        spans = "; ".join(
            f"{e.parent}->{e.child} {e.span_ns[0] / _NS:.3f}..{e.span_ns[1] / _NS:.3f} s"
            for e in dynamic
        )
        for i in idx[~ok]:
            named.append(
                SkippedFrame(int(i), rgb_ns[i] / _NS, TF_OUT_OF_RANGE, f"tf data: {spans}")
            )
    skipped[TF_OUT_OF_RANGE] = int((~ok).sum())
    idx, d_idx, T_bc = idx[ok], d_idx[ok], T_bc[ok]

    keep = subsample_to_fps(rgb_ns[idx], config.fps)
    skipped[SUBSAMPLED] = int(idx.size - keep.size)
    idx, d_idx, T_bc = idx[keep], d_idx[keep], T_bc[keep]
    if config.max_frames is not None and idx.size > config.max_frames:
        skipped[MAX_FRAMES] = int(idx.size - config.max_frames)
        idx, d_idx, T_bc = (
            idx[: config.max_frames],
            d_idx[: config.max_frames],
            T_bc[: config.max_frames],
        )
    named.sort(key=lambda f: f.index)
    return _Selection(idx, d_idx, T_bc, skipped, tuple(named))


def _no_frames_message(
    bag: Path, n_rgb: int, n_depth: int, sel: _Selection, config: BagImportConfig
) -> str:
    why = ", ".join(f"{k}: {v}" for k, v in sel.skipped.items() if v)
    hints = []
    if sel.skipped[NO_DEPTH_MATCH]:
        near = [f.detail for f in sel.skipped_frames if f.reason == NO_DEPTH_MATCH][:1]
        hints.append(
            f"no depth within {config.sync_tolerance_s:.3f} s of the colour stamps "
            f"({near[0] if near else ''}; raise sync_tolerance / --sync-tolerance?)"
        )
    if sel.skipped[TF_OUT_OF_RANGE]:
        detail = [f.detail for f in sel.skipped_frames if f.reason == TF_OUT_OF_RANGE][:1]
        hints.append(f"colour stamps outside the tf data ({detail[0] if detail else ''})")
    return (
        f"{bag}: no frames to import from {n_rgb} colour and {n_depth} depth messages "
        f"({why or 'colour topic is empty'})" + ("; " + "; ".join(hints) if hints else "")
    )


# ----------------------------------------------------------------------------- the import


def import_bag(
    bag_path: str | Path,
    out_path: str | Path,
    config: BagImportConfig,
    progress: Callable[[int, int], None] | None = None,
) -> ImportReport:
    """Import colour + depth + intrinsics + T_bc from a ROS bag into the demo folder ``out_path``.

    ``progress(done, total)`` is called after each frame written. Raises a
    :class:`BagImportError` subclass (or :class:`DemoFormatError` when ``out_path`` exists
    without ``overwrite``); on any error ``out_path`` is left as it was.
    """
    bag = Path(bag_path)
    out = Path(out_path)
    if out.exists() and not config.overwrite:
        raise DemoFormatError(
            out, "already exists (pass overwrite=True / --overwrite to replace it)"
        )
    warnings: list[str] = []
    reader = _open_reader(bag)
    try:
        return _import(reader, bag, out, config, progress, warnings)
    except _reader_errors() as exc:  # a truncated or corrupt bag, found while reading
        raise BagImportError(f"{bag}: cannot read the bag ({type(exc).__name__}: {exc})") from None
    finally:
        reader.close()


def _reader_errors() -> tuple[type[Exception], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2

    return (AnyReaderError, ReaderError1, ReaderError2)


def _import(
    reader,
    bag: Path,
    out: Path,
    config: BagImportConfig,
    progress: Callable[[int, int], None] | None,
    warnings: list[str],
) -> ImportReport:
    """The body of :func:`import_bag`, on an open reader."""
    topics = reader.topics
    topic_types = {name: (info.msgtype or "?") for name, info in sorted(topics.items())}
    rgb_topic = _resolve_topic(config.rgb_topic, topics, bag, "colour", IMAGE_TYPES)
    depth_topic = _resolve_topic(config.depth_topic, topics, bag, "depth", IMAGE_TYPES)
    if depth_topic == rgb_topic:
        raise BagTopicError(f"{bag}: colour and depth topics are the same ({rgb_topic})")
    tf_topics = _tf_topics(config, topics, bag)

    info_topic = _camera_info_topic(config, rgb_topic, topics, bag)
    if config.K is not None:
        fx, fy, cx, cy = (float(v) for v in config.K)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        info_size = None
        k_source = "given"
    else:
        K, info_size = _read_intrinsics(reader, info_topic, bag, warnings)
        k_source = "camera_info"

    if not tf_topics:
        raise TFChainError(
            f"{bag}: no tf topic ({', '.join(config.tf_topics)}) in the bag, so no T_bc "
            f"({config.camera_frame} in {config.base_frame}); topics: {_topic_list(topics)}"
        )
    tree = _read_tf(reader, tf_topics, bag, warnings)
    try:  # fail before reading any image
        tf_chain(tree, config.base_frame, config.camera_frame)
    except TFChainError as exc:
        raise TFChainError(f"{bag}: {exc}") from None

    rgb = _scan_stamps(reader, rgb_topic, bag, warnings)
    depth = _scan_stamps(reader, depth_topic, bag, warnings)
    cam = normalise_frame(config.camera_frame)
    if rgb.frame_ids and rgb.frame_ids != [cam]:
        warnings.append(
            f"colour images are in frame {', '.join(rgb.frame_ids)}, T_bc is for {cam!r}"
        )
    sel = select_frames(rgb.stamps_ns, depth.stamps_ns, tree, config)
    if sel.rgb_index.size == 0:
        raise NoFramesError(
            _no_frames_message(bag, rgb.stamps_ns.size, depth.stamps_ns.size, sel, config)
        )
    for f in sel.skipped_frames[:_MAX_LISTED_FRAMES]:
        log.info(
            "skipped colour message %d at %.3f s: %s (%s)", f.index, f.stamp, f.reason, f.detail
        )

    stamps = rgb.stamps_ns[sel.rgb_index]
    achieved = (len(stamps) - 1) * _NS / (stamps[-1] - stamps[0]) if len(stamps) > 1 else config.fps
    fps = config.fps
    if len(stamps) > 2 and abs(achieved - config.fps) > 0.1 * config.fps:
        warnings.append(
            f"frames come at {achieved:.2f} fps, not the requested {config.fps:g}; "
            f"meta.json says {achieved:.3f}"
        )
        fps = round(float(achieved), 3)
    meta = DemoMeta(
        task=config.task,
        objects={"manipulated": config.manipulated, "secondary": config.secondary},
        fps=fps,
        extra={
            "source": {
                "bag": bag.name,
                "rgb_topic": rgb_topic,
                "depth_topic": depth_topic,
                "camera_info_topic": info_topic if k_source == "camera_info" else None,
                "intrinsics": k_source,
                "tf_topics": list(tf_topics),
                "base_frame": normalise_frame(config.base_frame),
                "camera_frame": cam,
                "frame_stamps_ns": [int(s) for s in stamps],
            }
        },
    )
    image_size = _write_frames(
        reader, bag, out, K, meta, config, rgb, depth, sel, info_size, progress
    )
    for w in warnings:
        log.warning("%s", w)
    report = ImportReport(
        bag=str(bag),
        out=str(out),
        frames_written=int(sel.rgb_index.size),
        colour_messages=int(rgb.stamps_ns.size),
        depth_messages=int(depth.stamps_ns.size),
        skipped=dict(sel.skipped),
        skipped_frames=sel.skipped_frames,
        time_span=(float(stamps[0]) / _NS, float(stamps[-1]) / _NS),
        fps=float(fps),
        achieved_fps=float(achieved),
        topics=topic_types,
        rgb_topic=rgb_topic,
        depth_topic=depth_topic,
        camera_info_topic=info_topic if k_source == "camera_info" else None,
        intrinsics_source=k_source,
        K=tuple(tuple(float(v) for v in row) for row in K),
        image_size=image_size,
        base_frame=normalise_frame(config.base_frame),
        camera_frame=cam,
        frame_stamps=tuple(float(s) / _NS for s in stamps),
        warnings=tuple(warnings),
    )
    log.info("imported %d frames from %s into %s", report.frames_written, bag, out)
    return report


def _tf_topics(config: BagImportConfig, topics: Mapping[str, Any], bag: Path) -> list[str]:
    """The tf topics present in the bag (type-checked); the defaults may be absent."""
    found = []
    for name in config.tf_topics:
        spelled = next((c for c in (name, "/" + name.lstrip("/")) if c in topics), None)
        if spelled is None:
            if tuple(config.tf_topics) != DEFAULT_TF_TOPICS:
                raise BagTopicError(
                    f"{bag}: tf topic {name!r} is not in the bag; topics: {_topic_list(topics)}"
                )
            continue
        found.append(_resolve_topic(spelled, topics, bag, "tf", TF_TYPES))
    return found


def _camera_info_topic(
    config: BagImportConfig, rgb_topic: str, topics: Mapping[str, Any], bag: Path
) -> str:
    """The camera_info topic to read K from; "missing intrinsics" if there is none and no K."""
    if config.camera_info_topic is not None:
        return _resolve_topic(
            config.camera_info_topic, topics, bag, "camera_info", (CAMERA_INFO_TYPE,)
        )
    guess = default_camera_info_topic(rgb_topic)
    if guess in topics and topics[guess].msgtype == CAMERA_INFO_TYPE:
        return guess
    if config.K is not None:
        return guess
    infos = [name for name, info in topics.items() if info.msgtype == CAMERA_INFO_TYPE]
    raise MissingIntrinsicsError(
        f"{bag}: missing intrinsics: no camera_info topic {guess} for colour topic {rgb_topic}"
        + (
            f" (CameraInfo topics in the bag: {', '.join(sorted(infos))}; pass --camera-info TOPIC)"
            if infos
            else " and no CameraInfo topic in the bag"
        )
        + "; or pass K (--K fx,fy,cx,cy)"
    )


def _write_frames(
    reader,
    bag: Path,
    out: Path,
    K: np.ndarray,
    meta: DemoMeta,
    config: BagImportConfig,
    rgb: _Stream,
    depth: _Stream,
    sel: _Selection,
    info_size: tuple[int, int] | None,
    progress: Callable[[int, int], None] | None,
) -> tuple[int, int]:
    """Second pass: decode the selected messages and write them in frame order."""
    want_rgb = {int(i): k for k, i in enumerate(sel.rgb_index)}
    want_depth: dict[int, list[int]] = defaultdict(list)
    for k, j in enumerate(sel.depth_index):
        want_depth[int(j)].append(k)
    n = len(want_rgb)
    colour: dict[int, np.ndarray] = {}
    depth_of: dict[int, np.ndarray] = {}  # frame k -> its depth (shared arrays)
    size: tuple[int, int] | None = None
    conns = reader.topics[rgb.topic].connections + reader.topics[depth.topic].connections
    # Messages are found again by (bag time, header stamp), not by position: a storage may order
    # equal bag times differently when asked for other topics.
    seen: Counter = Counter()
    written = 0
    with DemoWriter(
        out, K, meta, overwrite=config.overwrite, rgb_format=config.rgb_format
    ) as writer:
        for conn, t_bag, raw in reader.messages(connections=conns):
            topic = conn.topic
            stream = rgb if topic == rgb.topic else depth
            msg = _deserialize(reader, raw, conn.msgtype, topic, bag)
            key = (int(t_bag), stamp_ns(msg.header.stamp))
            ordinals = stream.keys.get(key, ())
            ordinal = ordinals[min(seen[(topic, key)], len(ordinals) - 1)] if ordinals else -1
            seen[(topic, key)] += 1
            if topic == rgb.topic and ordinal in want_rgb:
                img = _decode(decode_colour, msg, conn.msgtype, topic, ordinal, bag)
                colour[want_rgb[ordinal]] = img
            if topic == depth.topic and ordinal in want_depth:
                d = _decode(decode_depth_mm, msg, conn.msgtype, topic, ordinal, bag)
                for k in want_depth[ordinal]:
                    depth_of[k] = d
            while written in colour and written in depth_of:
                img, d = colour.pop(written), depth_of.pop(written)
                if size is None:
                    size = (img.shape[1], img.shape[0])
                    _check_sizes(bag, size, info_size, rgb.topic)
                if d.shape != img.shape[:2]:
                    raise BagImportError(
                        f"{bag}: depth on {depth.topic} is {d.shape[1]} x {d.shape[0]} but colour "
                        f"on {rgb.topic} is {img.shape[1]} x {img.shape[0]} (frame {written}); "
                        "use a depth topic registered to the colour camera"
                    )
                writer.add_frame(img, d, sel.T_bc[written])
                written += 1
                if progress is not None:
                    progress(written, n)
        if written != n:
            raise BagImportError(
                f"{bag}: only {written} of {n} selected frames were found on the second read "
                "(is the bag being written to?)"
            )
    return size


def _decode(fn, msg, msgtype: str, topic: str, ordinal: int, bag: Path) -> np.ndarray:
    """Run a decoder, naming the bag, topic and message in its errors."""
    try:
        return fn(msg, msgtype)
    except UnsupportedEncodingError as exc:
        raise UnsupportedEncodingError(f"{bag}: {topic} message {ordinal}: {exc}") from None
    except InputError as exc:
        raise BagImportError(f"{bag}: {topic} message {ordinal}: {exc}") from None


def _check_sizes(bag: Path, size: tuple[int, int], info_size, rgb_topic: str) -> None:
    """The camera_info's image size (where it gives one) must be the colour images' size."""
    if info_size is not None and info_size != (0, 0) and tuple(info_size) != tuple(size):
        raise BagImportError(
            f"{bag}: camera_info is for {info_size[0]} x {info_size[1]} images but {rgb_topic} "
            f"has {size[0]} x {size[1]}; its K does not fit (pass --camera-info or --K)"
        )


_K_RE = re.compile(r"^\s*[^,]+(,[^,]+){3}\s*$")


def parse_K(text: str) -> tuple[float, float, float, float]:
    """``"fx,fy,cx,cy"`` -> a tuple of four floats [px]."""
    if not _K_RE.match(text or ""):
        raise InputError(f"K must be 'fx,fy,cx,cy' (four numbers), got {text!r}")
    try:
        return tuple(float(v) for v in text.split(","))  # type: ignore[return-value]
    except ValueError:
        raise InputError(f"K must be 'fx,fy,cx,cy' (four numbers), got {text!r}") from None
