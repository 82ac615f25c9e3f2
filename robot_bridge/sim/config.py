"""Configuration of the simulated Fetch (one frozen dataclass, units in comments)."""
from __future__ import annotations

import dataclasses

from pipeline.errors import InputError


@dataclasses.dataclass(frozen=True)
class SimConfig:
    prefix: str = "fetch"
    control_rate: float = 100.0  # [Hz] trajectory execution and base integration
    state_rate: float = 50.0  # [Hz] joint_states, odom, ground truth
    status_rate: float = 10.0  # [Hz] status, plan progress, sim objects
    camera_fps: float = 10.0  # [Hz] head camera RGB-D; 0 = no camera
    camera_width: int = 640  # [px]
    camera_height: int = 480  # [px]
    heartbeat_timeout: float = 0.35  # [s] without a heartbeat -> stop base, hold arm
    cmd_vel_timeout: float = 0.3  # [s] without cmd_vel -> base decelerates to rest
    servo_gain: float = 40.0  # [1/s] joint position servo (with velocity feed-forward)
    start_tol: float = 0.02  # [rad | m] a plan's knot at t = 0 vs the current joints
    velocity_tol: float = 0.02  # [-] fraction over a joint velocity limit still accepted
    odom_noise: float = 0.01  # [-] std of the multiplicative noise on measured v and w
    odom_seed: int = 0
    odom_bias: tuple[float, float] = (0.0, 0.0)  # [-] systematic scale error of the measured (v, w): a wheel
    #                                               radius / track width off by this fraction (drift that
    #                                               grows with the distance, as real odometry's does)
    max_linear: float = 1.0  # [m/s] Fetch base
    max_angular: float = 1.5  # [rad/s]
    max_linear_acc: float = 1.0  # [m/s^2]
    max_angular_acc: float = 2.0  # [rad/s^2]
    gripper_speed: float = 0.1  # [m/s] change of the finger gap
    grasp_distance: float = 0.03  # [m] pad centre to the object's grasp point to attach
    task: str = "box_on_plate"  # synthetic task whose objects stand on the table
    scene_seed: int = 0
    table_height: float = 0.72  # [m]
    base_start: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (x [m], y [m], θ [rad]) in odom
    clock_offset: float = 0.0  # [s] added to every stamp the robot sends (simulates clock skew)

    def __post_init__(self) -> None:
        for name in ("control_rate", "state_rate", "status_rate"):
            if getattr(self, name) <= 0:
                raise InputError(f"SimConfig.{name} must be > 0 [Hz], got {getattr(self, name)}")
        if self.camera_fps < 0:
            raise InputError(f"SimConfig.camera_fps must be >= 0 [Hz], got {self.camera_fps}")
        if self.heartbeat_timeout <= 0 or self.cmd_vel_timeout <= 0:
            raise InputError("SimConfig: heartbeat_timeout and cmd_vel_timeout must be > 0 [s]")
        if self.odom_noise < 0:
            raise InputError(f"SimConfig.odom_noise must be >= 0, got {self.odom_noise}")
        if len(self.base_start) != 3:
            raise InputError(f"SimConfig.base_start must be (x, y, theta), got {self.base_start}")
