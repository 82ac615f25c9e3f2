"""The zenoh key space of one robot: keys named like the robot's ROS topics, under a prefix.

zenoh-bridge-ros2dds maps a ROS 2 topic ``/a/b`` to the zenoh key ``a/b`` (and, started with
``--namespace`` or a ``pub/sub`` key prefix, to ``<prefix>/a/b``), with the raw CDR of the ROS 2
message as payload. So every topic below is a ROS 2 topic of a robot whose bridge is started with
the same prefix, and the CDR our codecs write (:mod:`robot_bridge.messages`) is what ROS 2 nodes
publish and subscribe there. The ``hrt1/...`` and ``sim/...`` keys are ours: a robot-side agent
(the simulated robot, or a small node on a real robot) answers them; a bare ROS 2 robot does not.

The table :data:`TOPICS` is the one definition; README.md embeds the table generated from it
(:func:`markdown_table`) and a test keeps the two equal.
"""
from __future__ import annotations

import dataclasses
import re
from typing import Literal

from .errors import KeySpaceError

Direction = Literal["robot->console", "console->robot", "sim->console"]


@dataclasses.dataclass(frozen=True)
class Topic:
    """One key of the robot key space, relative to the robot prefix."""

    name: str  # attribute name on KeySpace (``ks.joint_states``)
    key: str  # key relative to the prefix, ROS topic without the leading '/'
    msgtype: str  # ROS 2 message type of the CDR payload (or "liveliness" / "json (query)")
    direction: Direction
    rate: str  # how often it is published, in words
    description: str


TOPICS: tuple[Topic, ...] = (
    # robot -> console: state and sensors
    Topic("joint_states", "joint_states", "sensor_msgs/msg/JointState", "robot->console", "50 Hz",
          "every actuated joint: torso, head, arm, fingers; position [rad or m], velocity"),
    Topic("odom", "odom", "nav_msgs/msg/Odometry", "robot->console", "50 Hz",
          "base_link in odom (quaternion xyzw), body-frame twist"),
    Topic("rgb_image", "head_camera/rgb/image_raw", "sensor_msgs/msg/Image", "robot->console",
          "10 Hz", "head camera colour, encoding rgb8 (bgr8/rgba8/bgra8/mono8 also decoded)"),
    Topic("camera_info", "head_camera/rgb/camera_info", "sensor_msgs/msg/CameraInfo",
          "robot->console", "with each frame", "intrinsics K of the colour (and registered depth) image"),
    Topic("depth_image", "head_camera/depth_registered/image_raw", "sensor_msgs/msg/Image",
          "robot->console", "10 Hz", "depth registered to colour, 16UC1 [mm], 0 = no reading (32FC1 [m] also decoded)"),
    Topic("camera_pose", "head_camera/pose", "geometry_msgs/msg/PoseStamped", "robot->console",
          "with each frame", "T_bc: head_camera_rgb_optical_frame in base_link, stamp = the frame's stamp"),
    Topic("status", "status", "diagnostic_msgs/msg/DiagnosticStatus", "robot->console", "10 Hz",
          "robot mode (idle, executing, holding, no_console, estop), e-stop, heartbeat age, counters"),
    Topic("plan_status", "arm_controller/plan_status", "diagnostic_msgs/msg/DiagnosticStatus",
          "robot->console", "on events + 10 Hz while executing",
          "per plan (hardware_id = plan id): accepted / refused (reason) / executing (progress) / succeeded / aborted"),
    Topic("executed_trajectory", "arm_controller/executed_trajectory",
          "trajectory_msgs/msg/JointTrajectory", "robot->console", "once per plan end",
          "joint positions and velocities as executed, at the 100 Hz control rate; header.frame_id = plan id"),
    Topic("executed_ee_path", "arm_controller/executed_ee_path", "nav_msgs/msg/Path",
          "robot->console", "once per plan end", "T_be (gripper_link in base_link) of every executed sample"),
    # console -> robot: commands
    Topic("joint_trajectory", "arm_controller/joint_trajectory", "trajectory_msgs/msg/JointTrajectory",
          "console->robot", "per approved plan",
          "timed arm plan; header.frame_id = '<plan id>@<checksum>'; no points = stop and hold"),
    Topic("cmd_vel", "cmd_vel", "geometry_msgs/msg/Twist", "console->robot", "20 Hz while driving",
          "base velocity (linear.x [m/s], angular.z [rad/s]); the robot stops after 0.3 s without one"),
    Topic("gripper_command", "gripper_controller/command", "control_msgs/msg/GripperCommand",
          "console->robot", "per command", "position = finger gap [m] (0 closed, 0.1 open), max_effort [N]"),
    Topic("head_command", "head_controller/joint_trajectory", "trajectory_msgs/msg/JointTrajectory",
          "console->robot", "per look", "head_pan_joint / head_tilt_joint [rad]: the head goes to the last "
          "point (a second look after the base move points the camera at the objects)"),
    Topic("estop", "estop", "std_msgs/msg/Bool", "console->robot", "on demand",
          "true = stop now and latch; false = clear the latch"),
    Topic("heartbeat", "heartbeat", "std_msgs/msg/Header", "console->robot", "20 Hz",
          "stamp = console clock, frame_id = console session id; 0.35 s without one stops the robot"),
    # ours: robot-side agent
    Topic("alive", "hrt1/alive", "liveliness", "robot->console", "while running",
          "zenoh liveliness token of the robot-side agent (used to list robots under other prefixes)"),
    Topic("stats", "hrt1/stats", "json (query)", "robot->console", "on query",
          "robot-side receive latencies per command key and counters, as JSON"),
    # simulation only: ground truth
    Topic("sim_objects", "sim/objects", "tf2_msgs/msg/TFMessage", "sim->console", "10 Hz",
          "simulated objects in odom (child_frame_id = object name); ground truth for scoring"),
    Topic("sim_ground_truth", "sim/ground_truth/odom", "nav_msgs/msg/Odometry", "sim->console", "50 Hz",
          "true base pose in odom (odom above carries the configured noise)"),
)

_BY_NAME: dict[str, Topic] = {t.name: t for t in TOPICS}
_PREFIX_RE = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


def validate_prefix(prefix: str) -> str:
    """``prefix`` unchanged when it is a valid robot prefix, else :class:`KeySpaceError`.

    A prefix is one or more '/'-separated chunks of letters, digits, '_' and '-': no wildcard
    (``*``, ``**``), no ``$``, ``#``, ``?``, no empty chunk, no leading or trailing '/'.
    """
    if not isinstance(prefix, str) or not _PREFIX_RE.match(prefix):
        raise KeySpaceError(
            f"robot prefix {prefix!r} is not valid: use chunks of letters, digits, '_' or '-' "
            "separated by '/', e.g. 'fetch' or 'lab/fetch1' (no wildcards, no leading '/')")
    return prefix


@dataclasses.dataclass(frozen=True)
class KeySpace:
    """The keys of one robot: ``KeySpace("fetch").joint_states == "fetch/joint_states"``."""

    prefix: str = "fetch"

    def __post_init__(self) -> None:
        validate_prefix(self.prefix)

    def key(self, name: str) -> str:
        """Full key of the topic called ``name`` in :data:`TOPICS`."""
        try:
            return f"{self.prefix}/{_BY_NAME[name].key}"
        except KeyError:
            raise KeySpaceError(f"no topic {name!r}; topics: {', '.join(_BY_NAME)}") from None

    def __getattr__(self, name: str) -> str:
        if name.startswith("_") or name not in _BY_NAME:
            raise AttributeError(name)
        return f"{self.prefix}/{_BY_NAME[name].key}"

    def topic_of(self, key: str) -> Topic | None:
        """The topic a full key belongs to, None when it is not under this prefix."""
        head = self.prefix + "/"
        if not key.startswith(head):
            return None
        rel = key[len(head):]
        for t in TOPICS:
            if t.key == rel:
                return t
        return None


def topic(name: str) -> Topic:
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeySpaceError(f"no topic {name!r}; topics: {', '.join(_BY_NAME)}") from None


def markdown_table(prefix: str = "<prefix>") -> str:
    """The key space as a Markdown table (README.md embeds this text)."""
    rows = ["| key | type | direction | rate | content |", "| --- | --- | --- | --- | --- |"]
    for t in TOPICS:
        rows.append(f"| `{prefix}/{t.key}` | `{t.msgtype}` | {t.direction} | {t.rate} | {t.description} |")
    return "\n".join(rows)


if __name__ == "__main__":  # pragma: no cover - prints the README table
    print(markdown_table())
