"""The wire schema of the robot bridge: ROS 2 messages in CDR, one dataclass per message used.

Every payload on the robot keys (:mod:`robot_bridge.keys`) is the CDR serialisation (little
endian, with the 4-byte encapsulation header) of a standard ROS 2 Humble message, written and
read with ``rosbags`` (no ROS installation). The dataclasses here are the only definition of what
the bridge sends; each has ``to_cdr() -> bytes`` and ``from_cdr(data) -> instance``, and
``from_cdr`` raises :class:`~robot_bridge.errors.MalformedMessageError` on anything that is not
valid CDR of the expected type (truncated, wrong type, non-finite where numbers must be finite).

Conventions at this boundary (DESIGN.md §3):

- poses are 4x4 ``T_ab`` float64 matrices; ROS quaternions are **xyzw**, converted here;
- stamps are float seconds of the sender's wall clock (``builtin_interfaces/Time`` sec + nanosec);
- durations (``time_from_start``) are float seconds, quantised to whole nanoseconds on the wire;
- depth images are uint16 millimetres (``16UC1``), 0 = no reading; colour is ``rgb8``.

``control_msgs/msg/GripperCommand`` is not in rosbags' Humble store; it is registered from its
upstream definition (two float64 fields), so the store here is the Humble store plus that type.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from pipeline.geometry import make_T, quat_to_rot, rot_to_quat

from .errors import MalformedMessageError

#: control_msgs/msg/GripperCommand, verbatim from ros-controls/control_msgs (Humble).
GRIPPER_COMMAND_MSG = "float64 position\nfloat64 max_effort\n"

_TYPESTORE = None


def typestore():
    """The rosbags ROS 2 Humble typestore with control_msgs/msg/GripperCommand added."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        ts = get_typestore(Stores.ROS2_HUMBLE)
        ts.register(get_types_from_msg(GRIPPER_COMMAND_MSG, "control_msgs/msg/GripperCommand"))
        _TYPESTORE = ts
    return _TYPESTORE


def _T(name: str):
    return typestore().types[name]


def serialize(ros_msg: Any, msgtype: str) -> bytes:
    """CDR bytes (little endian) of a rosbags message object of type ``msgtype``."""
    return bytes(typestore().serialize_cdr(ros_msg, msgtype))


def deserialize(data: bytes | bytearray | memoryview, msgtype: str, key: str = "") -> Any:
    """The rosbags message object in ``data``; MalformedMessageError when it is not valid CDR."""
    buf = bytes(data) if not isinstance(data, bytes) else data
    if len(buf) < 4:
        raise MalformedMessageError(msgtype, f"{len(buf)} bytes, shorter than the CDR header", key)
    if buf[0] != 0 or buf[1] not in (0, 1):
        raise MalformedMessageError(msgtype, f"bad CDR encapsulation header {buf[:4].hex()}", key)
    ts = typestore()
    try:
        msg = ts.deserialize_cdr(buf, msgtype)
        size = len(ts.serialize_cdr(msg, msgtype))
    except Exception as exc:  # noqa: BLE001 - rosbags raises struct.error, IndexError, UnicodeDecodeError, ...
        raise MalformedMessageError(msgtype, f"{type(exc).__name__}: {exc}", key) from None
    # CDR has no framing of its own: bytes that are not this type may still parse. A real message
    # is exactly as long as its own serialisation, up to 3 bytes of alignment padding at the end.
    if not 0 <= len(buf) - size <= 3:
        raise MalformedMessageError(msgtype, f"{len(buf)} bytes where the content it parses to takes "
                                    f"{size}", key)
    return msg


# ----------------------------------------------------------------------------- small helpers

def to_time(stamp: float):
    """builtin_interfaces/Time of float seconds (>= 0)."""
    stamp = max(0.0, float(stamp))
    sec = math.floor(stamp)
    nsec = round((stamp - sec) * 1e9)
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return _T("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec)


def from_time(t) -> float:
    return float(t.sec) + 1e-9 * float(t.nanosec)


def to_duration(seconds: float):
    ns = round(float(seconds) * 1e9)
    sec, nsec = divmod(ns, 1_000_000_000)
    return _T("builtin_interfaces/msg/Duration")(sec=int(sec), nanosec=int(nsec))


def from_duration(d) -> float:
    return float(d.sec) + 1e-9 * float(d.nanosec)


def header(stamp: float, frame_id: str = ""):
    return _T("std_msgs/msg/Header")(stamp=to_time(stamp), frame_id=str(frame_id))


def _pose(T: np.ndarray):
    T = np.asarray(T, dtype=np.float64)
    q = rot_to_quat(T[:3, :3], "xyzw")
    G = _T
    return G("geometry_msgs/msg/Pose")(
        position=G("geometry_msgs/msg/Point")(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
        orientation=G("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def _from_pose(p, msgtype: str, key: str) -> np.ndarray:
    q = np.array([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w], dtype=np.float64)
    t = np.array([p.position.x, p.position.y, p.position.z], dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))) or n < 1e-6:
        raise MalformedMessageError(msgtype, f"pose is not finite or its quaternion is zero ({q})", key)
    return make_T(quat_to_rot(q / n, "xyzw"), t)


def _vec3(x=0.0, y=0.0, z=0.0):
    return _T("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=float(z))


def _finite(a: np.ndarray, what: str, msgtype: str, key: str) -> np.ndarray:
    if not np.all(np.isfinite(a)):
        raise MalformedMessageError(msgtype, f"{what} holds non-finite values", key)
    return a


class _Message:
    """Shared ``to_cdr`` / ``from_cdr`` over ``to_ros`` / ``from_ros``."""

    msgtype: ClassVar[str]

    def to_ros(self) -> Any:  # pragma: no cover - every subclass defines it
        raise NotImplementedError

    @classmethod
    def from_ros(cls, msg: Any, key: str = ""):  # pragma: no cover
        raise NotImplementedError

    def to_cdr(self) -> bytes:
        return serialize(self.to_ros(), self.msgtype)

    @classmethod
    def from_cdr(cls, data, key: str = ""):
        msg = deserialize(data, cls.msgtype, key)
        try:
            return cls.from_ros(msg, key)
        except MalformedMessageError:
            raise
        except Exception as exc:  # noqa: BLE001 - shape / value problems found while converting
            raise MalformedMessageError(cls.msgtype, f"{type(exc).__name__}: {exc}", key) from None


# ----------------------------------------------------------------------------- sensor state

@dataclasses.dataclass
class JointStateMsg(_Message):
    """sensor_msgs/msg/JointState: names, positions [rad | m], velocities (may be empty)."""

    msgtype: ClassVar[str] = "sensor_msgs/msg/JointState"
    stamp: float
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    effort: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))

    def as_dict(self) -> dict[str, float]:
        return dict(zip(self.names, self.position.tolist()))

    def to_ros(self):
        return _T(self.msgtype)(
            header=header(self.stamp), name=list(self.names),
            position=np.asarray(self.position, np.float64), velocity=np.asarray(self.velocity, np.float64),
            effort=np.asarray(self.effort, np.float64))

    @classmethod
    def from_ros(cls, m, key: str = ""):
        names = tuple(m.name)
        pos = np.asarray(m.position, np.float64)
        vel = np.asarray(m.velocity, np.float64)
        if len(pos) != len(names) or len(vel) not in (0, len(names)):
            raise MalformedMessageError(cls.msgtype, f"{len(names)} names but {len(pos)} positions, "
                                        f"{len(vel)} velocities", key)
        return cls(from_time(m.header.stamp), names, pos, vel, np.asarray(m.effort, np.float64))


@dataclasses.dataclass
class OdometryMsg(_Message):
    """nav_msgs/msg/Odometry: ``T_ob`` (child in frame), body twist (v [m/s], w [rad/s])."""

    msgtype: ClassVar[str] = "nav_msgs/msg/Odometry"
    stamp: float
    T_ob: np.ndarray
    v: float = 0.0
    w: float = 0.0
    frame_id: str = "odom"
    child_frame_id: str = "base_link"

    @property
    def planar(self) -> tuple[float, float, float]:
        """(x [m], y [m], θ [rad]) of the base in the odom frame."""
        T = self.T_ob
        return float(T[0, 3]), float(T[1, 3]), float(math.atan2(T[1, 0], T[0, 0]))

    def to_ros(self):
        G = _T
        cov = np.zeros(36)
        return G(self.msgtype)(
            header=header(self.stamp, self.frame_id), child_frame_id=self.child_frame_id,
            pose=G("geometry_msgs/msg/PoseWithCovariance")(pose=_pose(self.T_ob), covariance=cov),
            twist=G("geometry_msgs/msg/TwistWithCovariance")(
                twist=G("geometry_msgs/msg/Twist")(linear=_vec3(self.v), angular=_vec3(0, 0, self.w)),
                covariance=cov.copy()))

    @classmethod
    def from_ros(cls, m, key: str = ""):
        T = _from_pose(m.pose.pose, cls.msgtype, key)
        v, w = float(m.twist.twist.linear.x), float(m.twist.twist.angular.z)
        _finite(np.array([v, w]), "twist", cls.msgtype, key)
        return cls(from_time(m.header.stamp), T, v, w, m.header.frame_id, m.child_frame_id)


_ENCODINGS = {  # encoding -> (dtype, channels)
    "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
    "mono8": (np.uint8, 1), "8UC1": (np.uint8, 1), "8UC3": (np.uint8, 3),
    "16UC1": (np.uint16, 1), "mono16": (np.uint16, 1), "32FC1": (np.float32, 1),
}


@dataclasses.dataclass
class ImageMsg(_Message):
    """sensor_msgs/msg/Image. ``array`` is (H, W, C) uint8 colour or (H, W) uint16 / float32."""

    msgtype: ClassVar[str] = "sensor_msgs/msg/Image"
    stamp: float
    frame_id: str
    encoding: str
    array: np.ndarray

    def to_ros(self):
        a = np.ascontiguousarray(self.array)
        if self.encoding not in _ENCODINGS:
            raise MalformedMessageError(self.msgtype, f"unsupported encoding {self.encoding!r}")
        dtype, ch = _ENCODINGS[self.encoding]
        if a.dtype != dtype or a.ndim not in (2, 3) or (a.shape[2] if a.ndim == 3 else 1) != ch:
            raise MalformedMessageError(self.msgtype, f"{self.encoding} needs {ch}-channel {np.dtype(dtype)}, "
                                        f"got {a.dtype} {a.shape}")
        h, w = a.shape[:2]
        data = a.astype(a.dtype.newbyteorder("<"), copy=False).reshape(-1).view(np.uint8)
        return _T(self.msgtype)(header=header(self.stamp, self.frame_id), height=h, width=w,
                                encoding=self.encoding, is_bigendian=0, step=w * ch * a.itemsize,
                                data=data)

    @classmethod
    def from_ros(cls, m, key: str = ""):
        enc = m.encoding
        if enc not in _ENCODINGS:
            raise MalformedMessageError(cls.msgtype, f"unsupported encoding {enc!r}", key)
        dtype, ch = _ENCODINGS[enc]
        item = np.dtype(dtype).itemsize
        h, w, step = int(m.height), int(m.width), int(m.step)
        data = np.asarray(m.data, np.uint8)
        if step < w * ch * item or len(data) < h * step:
            raise MalformedMessageError(cls.msgtype, f"{h}x{w} {enc} with step {step} needs "
                                        f"{h * step} bytes, got {len(data)}", key)
        rows = data[: h * step].reshape(h, step)[:, : w * ch * item]
        dt = np.dtype(dtype).newbyteorder(">" if m.is_bigendian else "<")
        arr = np.ascontiguousarray(rows).view(dt).reshape((h, w, ch) if ch > 1 else (h, w))
        arr = arr.astype(np.dtype(dtype), copy=False)
        if enc == "bgr8":
            arr, enc = np.ascontiguousarray(arr[..., ::-1]), "rgb8"
        elif enc in ("rgba8", "bgra8"):
            arr = arr[..., :3] if enc == "rgba8" else arr[..., 2::-1]
            arr, enc = np.ascontiguousarray(arr), "rgb8"
        return cls(from_time(m.header.stamp), m.header.frame_id, enc, arr)

    def depth_mm(self) -> np.ndarray:
        """uint16 millimetres of a depth image (32FC1 metres converted; NaN / inf -> 0)."""
        if self.array.dtype == np.uint16:
            return self.array
        if self.array.dtype == np.float32:
            d = np.nan_to_num(self.array.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
            return np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16)
        raise MalformedMessageError(self.msgtype, f"{self.encoding} is not a depth encoding")


@dataclasses.dataclass
class CameraInfoMsg(_Message):
    """sensor_msgs/msg/CameraInfo: size, K (3x3), distortion (plumb_bob, D may be zeros)."""

    msgtype: ClassVar[str] = "sensor_msgs/msg/CameraInfo"
    stamp: float
    frame_id: str
    width: int
    height: int
    K: np.ndarray
    D: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(5))
    distortion_model: str = "plumb_bob"

    def to_ros(self):
        K = np.asarray(self.K, np.float64).reshape(3, 3)
        P = np.zeros((3, 4))
        P[:, :3] = K
        G = _T
        return G(self.msgtype)(
            header=header(self.stamp, self.frame_id), height=int(self.height), width=int(self.width),
            distortion_model=self.distortion_model, d=np.asarray(self.D, np.float64),
            k=K.reshape(-1).copy(), r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0, binning_y=0,
            roi=G("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0,
                                                      do_rectify=False))

    @classmethod
    def from_ros(cls, m, key: str = ""):
        K = _finite(np.asarray(m.k, np.float64).reshape(3, 3), "K", cls.msgtype, key)
        return cls(from_time(m.header.stamp), m.header.frame_id, int(m.width), int(m.height), K,
                   np.asarray(m.d, np.float64), m.distortion_model)


@dataclasses.dataclass
class PoseStampedMsg(_Message):
    """geometry_msgs/msg/PoseStamped: ``T`` = pose of the (implied) child frame in ``frame_id``."""

    msgtype: ClassVar[str] = "geometry_msgs/msg/PoseStamped"
    stamp: float
    frame_id: str
    T: np.ndarray

    def to_ros(self):
        return _T(self.msgtype)(header=header(self.stamp, self.frame_id), pose=_pose(self.T))

    @classmethod
    def from_ros(cls, m, key: str = ""):
        return cls(from_time(m.header.stamp), m.header.frame_id, _from_pose(m.pose, cls.msgtype, key))


@dataclasses.dataclass
class PathMsg(_Message):
    """nav_msgs/msg/Path: poses ``T`` (N, 4, 4) in ``frame_id`` with their stamps (N,)."""

    msgtype: ClassVar[str] = "nav_msgs/msg/Path"
    stamp: float
    frame_id: str
    stamps: np.ndarray
    T: np.ndarray

    def to_ros(self):
        G = _T
        PS = G("geometry_msgs/msg/PoseStamped")
        poses = [PS(header=header(float(s), self.frame_id), pose=_pose(T)) for s, T in zip(self.stamps, self.T)]
        return G(self.msgtype)(header=header(self.stamp, self.frame_id), poses=poses)

    @classmethod
    def from_ros(cls, m, key: str = ""):
        stamps = np.array([from_time(p.header.stamp) for p in m.poses], np.float64)
        T = np.array([_from_pose(p.pose, cls.msgtype, key) for p in m.poses]).reshape(-1, 4, 4)
        return cls(from_time(m.header.stamp), m.header.frame_id, stamps, T)


@dataclasses.dataclass
class TransformsMsg(_Message):
    """tf2_msgs/msg/TFMessage: ``{child_frame_id: T_parent_child}`` all under one parent."""

    msgtype: ClassVar[str] = "tf2_msgs/msg/TFMessage"
    stamp: float
    parent: str
    transforms: dict[str, np.ndarray]

    def to_ros(self):
        G = _T
        out = []
        for child, T in self.transforms.items():
            p = _pose(T)
            tr = G("geometry_msgs/msg/Transform")(
                translation=_vec3(p.position.x, p.position.y, p.position.z), rotation=p.orientation)
            out.append(G("geometry_msgs/msg/TransformStamped")(
                header=header(self.stamp, self.parent), child_frame_id=child, transform=tr))
        return G(self.msgtype)(transforms=out)

    @classmethod
    def from_ros(cls, m, key: str = ""):
        G = _T
        tfs: dict[str, np.ndarray] = {}
        stamp, parent = 0.0, ""
        for ts in m.transforms:
            tr = ts.transform
            pose = G("geometry_msgs/msg/Pose")(
                position=G("geometry_msgs/msg/Point")(x=tr.translation.x, y=tr.translation.y, z=tr.translation.z),
                orientation=tr.rotation)
            tfs[ts.child_frame_id] = _from_pose(pose, cls.msgtype, key)
            stamp, parent = from_time(ts.header.stamp), ts.header.frame_id
        return cls(stamp, parent, tfs)


# ----------------------------------------------------------------------------- commands

@dataclasses.dataclass
class TwistMsg(_Message):
    """geometry_msgs/msg/Twist for a differential base: v = linear.x [m/s], w = angular.z [rad/s]."""

    msgtype: ClassVar[str] = "geometry_msgs/msg/Twist"
    v: float = 0.0
    w: float = 0.0

    def to_ros(self):
        return _T(self.msgtype)(linear=_vec3(self.v), angular=_vec3(0, 0, self.w))

    @classmethod
    def from_ros(cls, m, key: str = ""):
        vals = np.array([m.linear.x, m.linear.y, m.linear.z, m.angular.x, m.angular.y, m.angular.z])
        _finite(vals, "twist", cls.msgtype, key)
        return cls(float(m.linear.x), float(m.angular.z))


@dataclasses.dataclass
class JointTrajectoryMsg(_Message):
    """trajectory_msgs/msg/JointTrajectory: points (K) with positions (K, n), velocities (K, n) or
    none, and time_from_start ``t`` (K,) [s]. ``stamp`` 0 means "start on receipt" (what the
    bridge sends: it never relies on the two machines' clocks agreeing)."""

    msgtype: ClassVar[str] = "trajectory_msgs/msg/JointTrajectory"
    stamp: float
    frame_id: str
    joint_names: tuple[str, ...]
    t: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray | None = None

    def to_ros(self):
        G = _T
        P = G("trajectory_msgs/msg/JointTrajectoryPoint")
        empty = np.zeros(0)
        q = np.asarray(self.positions, np.float64).reshape(len(self.t), -1) if len(self.t) else np.zeros((0, 0))
        qd = None if self.velocities is None else np.asarray(self.velocities, np.float64).reshape(q.shape)
        points = [P(positions=q[k].copy(), velocities=(qd[k].copy() if qd is not None else empty),
                    accelerations=empty, effort=empty, time_from_start=to_duration(self.t[k]))
                  for k in range(len(self.t))]
        return G(self.msgtype)(header=header(self.stamp, self.frame_id),
                               joint_names=list(self.joint_names), points=points)

    @classmethod
    def from_ros(cls, m, key: str = ""):
        names = tuple(m.joint_names)
        n, K = len(names), len(m.points)
        q = np.zeros((K, n))
        qd = np.zeros((K, n))
        has_v = K > 0 and all(len(p.velocities) == n for p in m.points)
        t = np.zeros(K)
        for k, p in enumerate(m.points):
            if len(p.positions) != n:
                raise MalformedMessageError(cls.msgtype, f"point {k} has {len(p.positions)} positions "
                                            f"for {n} joints", key)
            if len(p.velocities) not in (0, n):
                raise MalformedMessageError(cls.msgtype, f"point {k} has {len(p.velocities)} velocities "
                                            f"for {n} joints", key)
            q[k] = p.positions
            if has_v:
                qd[k] = p.velocities
            t[k] = from_duration(p.time_from_start)
        return cls(from_time(m.header.stamp), m.header.frame_id, names, t, q, qd if has_v else None)


@dataclasses.dataclass
class GripperCommandMsg(_Message):
    """control_msgs/msg/GripperCommand: position = finger gap [m], max_effort [N] (0 = default)."""

    msgtype: ClassVar[str] = "control_msgs/msg/GripperCommand"
    position: float
    max_effort: float = 0.0

    def to_ros(self):
        return _T(self.msgtype)(position=float(self.position), max_effort=float(self.max_effort))

    @classmethod
    def from_ros(cls, m, key: str = ""):
        _finite(np.array([m.position, m.max_effort]), "position/max_effort", cls.msgtype, key)
        return cls(float(m.position), float(m.max_effort))


@dataclasses.dataclass
class BoolMsg(_Message):
    """std_msgs/msg/Bool (the e-stop: true engages and latches, false clears)."""

    msgtype: ClassVar[str] = "std_msgs/msg/Bool"
    data: bool

    def to_ros(self):
        return _T(self.msgtype)(data=bool(self.data))

    @classmethod
    def from_ros(cls, m, key: str = ""):
        return cls(bool(m.data))


@dataclasses.dataclass
class HeartbeatMsg(_Message):
    """std_msgs/msg/Header as a heartbeat: stamp = console wall clock, frame_id = session id."""

    msgtype: ClassVar[str] = "std_msgs/msg/Header"
    stamp: float
    session: str

    def to_ros(self):
        return header(self.stamp, self.session)

    @classmethod
    def from_ros(cls, m, key: str = ""):
        return cls(from_time(m.stamp), m.frame_id)


# ----------------------------------------------------------------------------- status

LEVEL_OK, LEVEL_WARN, LEVEL_ERROR, LEVEL_STALE = 0, 1, 2, 3


@dataclasses.dataclass
class DiagnosticMsg(_Message):
    """diagnostic_msgs/msg/DiagnosticStatus: level, name, message, hardware_id, key/value strings."""

    msgtype: ClassVar[str] = "diagnostic_msgs/msg/DiagnosticStatus"
    level: int
    name: str
    message: str
    hardware_id: str
    values: dict[str, str] = dataclasses.field(default_factory=dict)

    def to_ros(self):
        G = _T
        KV = G("diagnostic_msgs/msg/KeyValue")
        return G(self.msgtype)(level=int(self.level), name=self.name, message=self.message,
                               hardware_id=self.hardware_id,
                               values=[KV(key=str(k), value=str(v)) for k, v in self.values.items()])

    @classmethod
    def from_ros(cls, m, key: str = ""):
        return cls(int(m.level), m.name, m.message, m.hardware_id, {kv.key: kv.value for kv in m.values})

    def get_float(self, name: str, default: float = float("nan")) -> float:
        try:
            return float(self.values[name])
        except (KeyError, ValueError):
            return default


#: Every message class of the bridge, by ROS 2 type (the codec round-trip test covers them all).
MESSAGES: Mapping[str, type[_Message]] = {c.msgtype: c for c in (
    JointStateMsg, OdometryMsg, ImageMsg, CameraInfoMsg, PoseStampedMsg, PathMsg, TransformsMsg,
    TwistMsg, JointTrajectoryMsg, GripperCommandMsg, BoolMsg, HeartbeatMsg, DiagnosticMsg)}


def decode_any(data, msgtype: str, key: str = ""):
    """Decode ``data`` with the class registered for ``msgtype``."""
    return MESSAGES[msgtype].from_cdr(data, key)


def pack_values(values: Mapping[str, Any]) -> dict[str, str]:
    """Status values as strings (floats with repr precision, bools as 'true'/'false')."""
    out = {}
    for k, v in values.items():
        if isinstance(v, bool):
            out[k] = "true" if v else "false"
        elif isinstance(v, float):
            out[k] = repr(v)
        elif isinstance(v, (list, tuple)) and not isinstance(v, str):
            out[k] = ",".join(str(x) for x in v)
        else:
            out[k] = str(v)
    return out


def as_sequence(x: Sequence[float] | np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)
