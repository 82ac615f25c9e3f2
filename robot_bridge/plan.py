"""Timed joint plans as they cross the bridge: id, checksum, interpolation, limit checks.

A :class:`TrajectoryPlan` is what the console sends after the operator approves: joint names
(the arm joints in DESIGN.md §3 order, optionally torso_lift_joint), knot times ``t`` (K,) [s]
from the start of execution, positions ``q`` (K, n) and velocities ``qd`` (K, n) (or none).
On the wire it is a ``trajectory_msgs/JointTrajectory`` whose ``header.frame_id`` is
``"<plan id>@<checksum>"`` and whose ``header.stamp`` is 0 (start on receipt), so a ROS 2
``joint_trajectory_controller`` behind zenoh-bridge-ros2dds executes it unchanged.

Plan ids are ``"<session>-<seq>"``: the console's session id (random per client) and a sequence
number that grows by one per plan. The robot side refuses a duplicate id and, within a session,
a sequence number not above the last one it saw (out of order or replayed).

The checksum is the first 16 hex digits of SHA-256 over the joint names, the knot times in whole
nanoseconds (as the wire carries them) and the float64 positions and velocities, little endian.

Interpolation is what a joint trajectory controller does: cubic Hermite between knots when
velocities are given, linear when they are not; before the first knot (when it is later than 0)
the robot moves from where it is, at rest, to that knot.
"""
from __future__ import annotations

import dataclasses
import hashlib
import re
from collections.abc import Mapping, Sequence

import numpy as np

from pipeline.errors import InputError

from .messages import JointTrajectoryMsg

_ID_RE = re.compile(r"^(?P<session>[A-Za-z0-9_]+)-(?P<seq>\d{1,12})$")
MAX_POINTS = 20000
MAX_DURATION = 600.0  # [s]


def plan_checksum(joint_names: Sequence[str], t: np.ndarray, q: np.ndarray, qd: np.ndarray | None) -> str:
    h = hashlib.sha256()
    h.update("\n".join(joint_names).encode())
    h.update(b"\0t")
    h.update(np.round(np.asarray(t, np.float64) * 1e9).astype("<i8").tobytes())
    h.update(b"\0q")
    h.update(np.ascontiguousarray(q, dtype="<f8").tobytes())
    if qd is not None:
        h.update(b"\0qd")
        h.update(np.ascontiguousarray(qd, dtype="<f8").tobytes())
    return h.hexdigest()[:16]


def parse_plan_id(plan_id: str) -> tuple[str, int] | None:
    """(session, seq) of a ``"<session>-<seq>"`` id, None for any other id."""
    m = _ID_RE.match(plan_id or "")
    return (m.group("session"), int(m.group("seq"))) if m else None


@dataclasses.dataclass(frozen=True)
class TrajectoryPlan:
    """A timed joint plan with its id and checksum (see the module docstring)."""

    plan_id: str
    joint_names: tuple[str, ...]
    t: np.ndarray  # (K,) [s] time_from_start, strictly increasing, >= 0
    q: np.ndarray  # (K, n) [rad | m]
    qd: np.ndarray | None  # (K, n) [rad/s | m/s] or None
    checksum: str

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_arrays(cls, plan_id: str, joint_names: Sequence[str], t, q, qd=None) -> TrajectoryPlan:
        """Validate shapes, quantise ``t`` to nanoseconds and compute the checksum."""
        names = tuple(str(n) for n in joint_names)
        t = np.round(np.asarray(t, np.float64).reshape(-1) * 1e9) / 1e9
        q = np.asarray(q, np.float64)
        if q.ndim != 2 or q.shape != (len(t), len(names)):
            raise InputError(f"plan {plan_id}: q must be (K={len(t)}, n={len(names)}), got {q.shape}")
        if qd is not None:
            qd = np.asarray(qd, np.float64)
            if qd.shape != q.shape:
                raise InputError(f"plan {plan_id}: qd must have q's shape {q.shape}, got {qd.shape}")
        if "@" in plan_id:
            raise InputError(f"plan id {plan_id!r} must not contain '@'")
        return cls(plan_id, names, t, q, qd, plan_checksum(names, t, q, qd))

    @classmethod
    def from_timed(cls, plan_id: str, timed, joint_names: Sequence[str] | None = None,
                   max_points: int | None = None) -> TrajectoryPlan:
        """From :class:`pipeline.planning.timing.TimedTrajectory` (t, q, qd), arm order by default.

        ``max_points`` keeps every k-th sample (always the last) when there are more.
        """
        from pipeline.robot.description import ARM_JOINTS

        names = tuple(joint_names) if joint_names is not None else ARM_JOINTS
        t, q, qd = np.asarray(timed.t), np.asarray(timed.q), np.asarray(timed.qd)
        if max_points is not None and len(t) > max_points:
            idx = np.unique(np.append(np.linspace(0, len(t) - 1, max_points).round().astype(int), len(t) - 1))
            t, q, qd = t[idx], q[idx], qd[idx]
        return cls.from_arrays(plan_id, names, t, q, qd)

    # ------------------------------------------------------------------ wire

    @property
    def frame_id(self) -> str:
        return f"{self.plan_id}@{self.checksum}"

    def to_msg(self) -> JointTrajectoryMsg:
        return JointTrajectoryMsg(0.0, self.frame_id, self.joint_names, self.t, self.q, self.qd)

    @classmethod
    def from_msg(cls, msg: JointTrajectoryMsg) -> TrajectoryPlan:
        """The plan in a received message, with the checksum *it claims* (see :meth:`verify`)."""
        plan_id, _, checksum = msg.frame_id.partition("@")
        return cls(plan_id, tuple(msg.joint_names), np.asarray(msg.t, np.float64),
                   np.asarray(msg.positions, np.float64).reshape(len(msg.t), len(msg.joint_names)),
                   None if msg.velocities is None else np.asarray(msg.velocities, np.float64),
                   checksum)

    def verify(self) -> bool:
        """True when the claimed checksum matches the content."""
        return self.checksum == plan_checksum(self.joint_names, self.t, self.q, self.qd)

    # ------------------------------------------------------------------ evaluation

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    def with_start(self, q_start: np.ndarray) -> TrajectoryPlan:
        """This plan with a knot at t = 0 at ``q_start`` (at rest) when the first knot is later."""
        if len(self.t) and self.t[0] > 1e-9:
            t = np.concatenate([[0.0], self.t])
            q = np.vstack([q_start, self.q])
            qd = None if self.qd is None else np.vstack([np.zeros(len(self.joint_names)), self.qd])
            return dataclasses.replace(self, t=t, q=q, qd=qd)
        return self

    def sample(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities (len(t), n) at times ``t`` (clamped to [t_0, t_end])."""
        ts = np.atleast_1d(np.asarray(t, np.float64))
        K = len(self.t)
        if K == 1:
            return np.repeat(self.q, len(ts), 0), np.zeros((len(ts), self.q.shape[1]))
        ts = np.clip(ts, self.t[0], self.t[-1])
        i = np.clip(np.searchsorted(self.t, ts, side="right") - 1, 0, K - 2)
        h = (self.t[i + 1] - self.t[i])[:, None]
        s = (ts[:, None] - self.t[i][:, None]) / h
        q0, q1 = self.q[i], self.q[i + 1]
        if self.qd is None:
            return q0 + s * (q1 - q0), (q1 - q0) / h
        v0, v1 = self.qd[i] * h, self.qd[i + 1] * h
        s2, s3 = s * s, s * s * s
        q = (2 * s3 - 3 * s2 + 1) * q0 + (s3 - 2 * s2 + s) * v0 + (-2 * s3 + 3 * s2) * q1 + (s3 - s2) * v1
        dq = ((6 * s2 - 6 * s) * q0 + (3 * s2 - 4 * s + 1) * v0 + (-6 * s2 + 6 * s) * q1 + (3 * s2 - 2 * s) * v1) / h
        return q, dq


def torso_move(q_arm, torso_from: float, torso_to: float, peak_speed: float = 0.07, points: int = 40):
    """(t, q, qd) of a torso move with the arm held at ``q_arm``: a cosine speed profile peaking at
    ``peak_speed`` [m/s] (the joint's limit is 0.1), at least 1 s; q's columns are the arm joints
    then the torso."""
    q_arm = np.asarray(q_arm, dtype=np.float64)
    d = float(torso_to) - float(torso_from)
    dur = max(1.0, 0.5 * np.pi * abs(d) / peak_speed)
    t = np.linspace(0.0, dur, points)
    s = 0.5 * (1.0 - np.cos(np.pi * t / dur))
    sd = 0.5 * np.pi / dur * np.sin(np.pi * t / dur)
    q = np.column_stack([np.tile(q_arm, (points, 1)), float(torso_from) + s * d])
    qd = np.column_stack([np.zeros((points, len(q_arm))), sd * d])
    return t, q, qd


@dataclasses.dataclass(frozen=True)
class JointLimits:
    """Position bounds and velocity limits per joint name."""

    lower: Mapping[str, float]
    upper: Mapping[str, float]
    velocity: Mapping[str, float]

    @classmethod
    def from_model(cls, model) -> JointLimits:
        return cls(dict(model.lower), dict(model.upper), dict(model.velocity_limit))


@dataclasses.dataclass(frozen=True)
class PlanCheckConfig:
    allowed_joints: tuple[str, ...]  # joints a plan may name (the arm, optionally the torso)
    required_joints: tuple[str, ...]  # joints a plan must name (the arm)
    position_tol: float = 1e-3  # [rad | m] beyond the bounds
    velocity_tol: float = 0.02  # [-] fraction above the velocity limit
    start_tol: float = 0.02  # [rad | m] first knot at t = 0 vs the current state
    check_dt: float = 0.005  # [s] sampling of the interpolated reference


def check_plan(plan: TrajectoryPlan, limits: JointLimits, q_now: Mapping[str, float],
               cfg: PlanCheckConfig) -> str:
    """'' when the plan may be executed from ``q_now``, else the first reason it may not.

    Checks, in order: checksum, joint names, shapes and finiteness, knot times, position bounds
    and velocity limits at the knots, the start (a knot at t = 0 must be where the robot is), and
    position / velocity limits of the interpolated reference sampled every ``check_dt`` (what the
    robot would really do, including the move to a first knot later than 0).
    """
    names = plan.joint_names
    if not plan.verify():
        return f"checksum mismatch (claimed {plan.checksum or 'none'}, content gives " \
               f"{plan_checksum(names, plan.t, plan.q, plan.qd)})"
    if len(set(names)) != len(names):
        return f"duplicate joint names {list(names)}"
    unknown = [n for n in names if n not in cfg.allowed_joints]
    if unknown:
        return f"unknown or not commandable joints {unknown}; allowed: {list(cfg.allowed_joints)}"
    missing = [n for n in cfg.required_joints if n not in names]
    if missing:
        return f"missing joints {missing}"
    K = len(plan.t)
    if K == 0:
        return "no points"
    if K > MAX_POINTS:
        return f"{K} points, more than {MAX_POINTS}"
    if not (np.all(np.isfinite(plan.t)) and np.all(np.isfinite(plan.q))
            and (plan.qd is None or np.all(np.isfinite(plan.qd)))):
        return "non-finite time, position or velocity"
    if plan.t[0] < 0 or np.any(np.diff(plan.t) <= 0):
        return "time_from_start must start >= 0 and increase strictly"
    if plan.duration > MAX_DURATION:
        return f"duration {plan.duration:.1f} s exceeds {MAX_DURATION:.0f} s"
    lo = np.array([limits.lower[n] for n in names])
    hi = np.array([limits.upper[n] for n in names])
    vmax = np.array([limits.velocity[n] for n in names])

    def pos_violation(q: np.ndarray, where: str) -> str:
        bad = (q < lo - cfg.position_tol) | (q > hi + cfg.position_tol)
        if bad.any():
            k, j = np.argwhere(bad)[0]
            return (f"joint limit: {names[j]} = {q[k, j]:.4f} outside [{lo[j]:.4f}, {hi[j]:.4f}] "
                    f"{where} {k}")
        return ""

    def vel_violation(qd: np.ndarray, where: str, t: np.ndarray | None = None) -> str:
        ratio = np.abs(qd) / vmax
        if np.any(ratio > 1.0 + cfg.velocity_tol):
            k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
            at = f"at t = {t[k]:.3f} s" if t is not None else f"{where} {k}"
            return (f"velocity limit: {names[j]} at {abs(qd[k, j]):.3f} > {vmax[j]:.3f} "
                    f"({ratio[k, j]:.2f}x the limit) {at}")
        return ""

    r = pos_violation(plan.q, "at point")
    if r:
        return r
    if plan.qd is not None:
        r = vel_violation(plan.qd, "at point")
        if r:
            return r
    q_start = np.array([float(q_now.get(n, np.nan)) for n in names])
    if not np.all(np.isfinite(q_start)):
        return "the robot's current joint state is unknown"
    if plan.t[0] <= 1e-9:
        dev = np.abs(plan.q[0] - q_start)
        if np.any(dev > cfg.start_tol):
            j = int(np.argmax(dev))
            return (f"start mismatch: {names[j]} is at {q_start[j]:.4f} but the plan starts at "
                    f"{plan.q[0, j]:.4f} (tolerance {cfg.start_tol})")
    full = plan.with_start(q_start)
    ts = np.unique(np.concatenate([np.arange(0.0, full.duration, cfg.check_dt), full.t]))
    q_s, qd_s = full.sample(ts)
    r = pos_violation(q_s, "in the interpolated trajectory at sample")
    if r:
        return r
    return vel_violation(qd_s, "", ts)
