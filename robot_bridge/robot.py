"""The console's robot interface (lerobot's shape) and the types it returns.

:class:`Robot` is ``connect / get_observation / send_action / disconnect``, usable as a context
manager; :class:`robot_bridge.client.ZenohRobot` implements it over zenoh (a real robot through
zenoh-bridge-ros2dds, or ``hrt1 sim-robot``). ``send_action`` returns what was actually sent
after clipping to the robot's limits.
"""
from __future__ import annotations

import abc
import dataclasses
import time

import numpy as np


@dataclasses.dataclass(frozen=True)
class CameraFrame:
    """One head-camera RGB-D frame: colour and depth share ``stamp`` and ``K``."""

    stamp: float  # [s] robot clock
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16 [mm], 0 = no reading
    K: np.ndarray  # (3, 3)
    T_bc: np.ndarray | None  # (4, 4) camera in base_link at this stamp, None if not received
    received: float  # [s] console monotonic clock


@dataclasses.dataclass(frozen=True)
class RobotStatus:
    """What the console knows about the robot right now (all in words an operator can act on)."""

    prefix: str
    answering: bool  # a status arrived within the staleness limit
    age_s: float  # since the last status [s] (inf = never)
    mode: str  # idle | executing | driving | no_console | estop | not_answering
    estop: bool
    stop_reason: str
    plan_id: str
    plan_state: str
    progress: float
    clock_skew_s: float  # robot clock - console clock (median), nan until known
    malformed: int  # payloads the robot ignored as malformed
    warnings: tuple[str, ...]
    values: dict

    @property
    def ok(self) -> bool:
        return self.answering and not self.estop and self.mode not in ("no_console", "not_answering")

    def text(self) -> str:
        if not self.answering:
            return (f"robot {self.prefix!r} not answering (no status for {self.age_s:.1f} s)"
                    if np.isfinite(self.age_s) else f"robot {self.prefix!r} not answering (never heard from)")
        parts = [f"robot {self.prefix!r}: {self.mode}"]
        if self.estop:
            parts.append("E-STOP LATCHED (clear it to move)")
        if self.stop_reason and self.mode in ("estop", "no_console"):
            parts.append(self.stop_reason)
        if self.plan_id:
            parts.append(f"plan {self.plan_id} {self.plan_state} {100 * self.progress:.0f}%")
        parts.extend(self.warnings)
        return "; ".join(parts)


@dataclasses.dataclass(frozen=True)
class Observation:
    joints: dict  # name -> position [rad | m]
    joint_velocities: dict
    q_arm: np.ndarray  # (7,) DESIGN.md §3 order
    torso: float  # [m]
    odom: tuple[float, float, float]  # (x, y, θ) base in odom
    base_velocity: tuple[float, float]  # (v [m/s], w [rad/s])
    frame: CameraFrame | None
    status: RobotStatus
    stamp: float  # [s] robot clock of the joint state
    received: float  # [s] console monotonic clock


@dataclasses.dataclass(frozen=True)
class ExecutedTrajectory:
    """What the robot reports it did for one plan (time from the plan's start)."""

    plan_id: str
    joint_names: tuple[str, ...]
    t: np.ndarray  # (N,) [s]
    q: np.ndarray  # (N, n)
    qd: np.ndarray  # (N, n)
    T_be: np.ndarray | None  # (N, 4, 4) gripper_link in base_link (robot's FK), None if not received


@dataclasses.dataclass(frozen=True)
class PlanResult:
    plan_id: str
    state: str  # succeeded | aborted | refused | no_ack | timeout
    reason: str
    executed: ExecutedTrajectory | None
    seconds: float  # [s] from sending to the final state

    @property
    def ok(self) -> bool:
        return self.state == "succeeded"


@dataclasses.dataclass(frozen=True)
class DriveResult:
    reached: bool
    position_error: float  # [m] to the goal, by odometry
    heading_error: float  # [rad]
    seconds: float
    reason: str = ""
    link_pauses: int = 0  # robot stops for a missed heartbeat that the drive waited out


class Robot(abc.ABC):
    """connect / get_observation / send_action / disconnect (a context manager)."""

    name: str = "robot"

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool: ...

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def disconnect(self) -> None: ...

    @abc.abstractmethod
    def get_observation(self) -> Observation: ...

    @abc.abstractmethod
    def send_action(self, action: dict) -> dict:
        """``{"base": (v, w)}`` and/or ``{"gripper": gap}``; returns what was sent after clipping."""

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.disconnect()


def monotonic() -> float:
    return time.monotonic()
