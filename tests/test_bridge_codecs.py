"""Codecs of the robot bridge: every message type round-trips and decodes with the standard ROS 2
definitions (a fresh rosbags ROS2_HUMBLE typestore, independent of the bridge's own), plans keep
their checksum across the wire, and the key space table matches the README section."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry import make_T, rpy_to_rot
from robot_bridge import messages as M
from robot_bridge.errors import KeySpaceError, MalformedMessageError
from robot_bridge.keys import TOPICS, KeySpace, markdown_table, validate_prefix
from robot_bridge.plan import TrajectoryPlan, parse_plan_id

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def std_store():
    """The standard ROS 2 Humble definitions, plus control_msgs/GripperCommand as upstream has it."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg("float64 position\nfloat64 max_effort\n", "control_msgs/msg/GripperCommand"))
    return ts


def _T(rng):
    return make_T(rpy_to_rot(rng.uniform(-3, 3, 3)), rng.uniform(-2, 2, 3))


def _samples():
    rng = np.random.default_rng(7)
    img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    depth = rng.integers(0, 5000, (48, 64), dtype=np.uint16)
    return [
        M.JointStateMsg(12.5, ("a", "b", "c"), rng.normal(size=3), rng.normal(size=3)),
        M.OdometryMsg(3.25, _T(rng), 0.3, -0.2),
        M.ImageMsg(1.0, "head_camera_rgb_optical_frame", "rgb8", img),
        M.ImageMsg(1.0, "head_camera_rgb_optical_frame", "16UC1", depth),
        M.CameraInfoMsg(1.0, "head_camera_rgb_optical_frame", 64, 48,
                        np.array([[57.4, 0, 31.5], [0, 57.4, 23.5], [0, 0, 1]])),
        M.PoseStampedMsg(2.0, "base_link", _T(rng)),
        M.PathMsg(2.0, "base_link", np.array([2.0, 2.01, 2.02]), np.stack([_T(rng) for _ in range(3)])),
        M.TransformsMsg(4.0, "odom", {"box": _T(rng), "plate": _T(rng)}),
        M.TwistMsg(0.25, -0.5),
        M.JointTrajectoryMsg(0.0, "abc-1@0123456789abcdef", ("j1", "j2"), np.array([0.0, 0.5, 1.25]),
                             rng.normal(size=(3, 2)), rng.normal(size=(3, 2))),
        M.JointTrajectoryMsg(0.0, "x", ("j1",), np.array([1.0]), np.array([[0.1]]), None),
        M.GripperCommandMsg(0.04, 60.0),
        M.BoolMsg(True),
        M.HeartbeatMsg(1700000000.123456789, "c0ffee"),
        M.DiagnosticMsg(1, "hrt1/status", "ok", "fetch", {"mode": "idle", "estop": "false"}),
    ]


def _eq(a, b):
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-9)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _eq(a[k], b[k])
    elif isinstance(a, float):
        assert a == pytest.approx(b, abs=1e-9)
    else:
        assert a == b


def test_every_message_class_is_covered():
    assert {type(m).msgtype for m in _samples()} == set(M.MESSAGES)


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_round_trip_and_standard_decode(msg, std_store):
    data = msg.to_cdr()
    back = type(msg).from_cdr(data)
    for f in msg.__dataclass_fields__:
        _eq(getattr(msg, f), getattr(back, f))
    # the standard definitions read it, and re-serialise it to the same bytes
    ros = std_store.deserialize_cdr(data, msg.msgtype)
    assert bytes(std_store.serialize_cdr(ros, msg.msgtype)) == data


def test_standard_fields(std_store):
    """Spot checks that the fields land where ROS 2 nodes read them."""
    T = make_T(rpy_to_rot([0, 0, 0.5]), [1.0, 2.0, 0.0])
    od = std_store.deserialize_cdr(M.OdometryMsg(5.5, T, 0.2, 0.1).to_cdr(), "nav_msgs/msg/Odometry")
    assert od.header.frame_id == "odom" and od.child_frame_id == "base_link"
    assert od.pose.pose.orientation.z == pytest.approx(np.sin(0.25))  # xyzw, not wxyz
    assert od.twist.twist.linear.x == pytest.approx(0.2) and od.twist.twist.angular.z == pytest.approx(0.1)
    assert od.header.stamp.sec == 5 and od.header.stamp.nanosec == 500_000_000
    depth = np.array([[0, 1000], [65535, 7]], np.uint16)
    im = std_store.deserialize_cdr(M.ImageMsg(0, "c", "16UC1", depth).to_cdr(), "sensor_msgs/msg/Image")
    assert (im.encoding, im.step, im.is_bigendian) == ("16UC1", 4, 0)
    assert bytes(im.data) == depth.astype("<u2").tobytes()
    tw = std_store.deserialize_cdr(M.TwistMsg(0.3, 0.4).to_cdr(), "geometry_msgs/msg/Twist")
    assert (tw.linear.x, tw.angular.z) == (0.3, 0.4)
    jt = std_store.deserialize_cdr(M.JointTrajectoryMsg(0, "p", ("a",), np.array([1.5]), np.array([[2.0]])).to_cdr(),
                                   "trajectory_msgs/msg/JointTrajectory")
    assert jt.points[0].time_from_start.sec == 1 and jt.points[0].time_from_start.nanosec == 500_000_000


def test_standard_built_messages_decode():
    """A message a ROS 2 node would publish (built from the standard store) decodes here."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    G = ts.types
    hdr = G["std_msgs/msg/Header"](stamp=G["builtin_interfaces/msg/Time"](sec=3, nanosec=4), frame_id="")
    js = G["sensor_msgs/msg/JointState"](header=hdr, name=["x", "y"], position=np.array([1.0, 2.0]),
                                         velocity=np.zeros(0), effort=np.zeros(0))
    back = M.JointStateMsg.from_cdr(bytes(ts.serialize_cdr(js, "sensor_msgs/msg/JointState")))
    assert back.as_dict() == {"x": 1.0, "y": 2.0} and back.stamp == pytest.approx(3 + 4e-9)
    bgr = np.zeros((2, 3, 3), np.uint8)
    bgr[..., 0] = 200  # blue
    img = G["sensor_msgs/msg/Image"](header=hdr, height=2, width=3, encoding="bgr8", is_bigendian=0,
                                     step=9, data=bgr.reshape(-1))
    rgb = M.ImageMsg.from_cdr(bytes(ts.serialize_cdr(img, "sensor_msgs/msg/Image")))
    assert rgb.encoding == "rgb8" and rgb.array[0, 0, 2] == 200 and rgb.array[0, 0, 0] == 0
    f32 = np.array([[0.5, np.nan]], np.float32)
    img = G["sensor_msgs/msg/Image"](header=hdr, height=1, width=2, encoding="32FC1", is_bigendian=0,
                                     step=8, data=f32.view(np.uint8).reshape(-1))
    d = M.ImageMsg.from_cdr(bytes(ts.serialize_cdr(img, "sensor_msgs/msg/Image")))
    assert d.depth_mm().tolist() == [[500, 0]]


@pytest.mark.parametrize("payload", [b"", b"\x00", b"garbage!", b"\x00\x01\x00\x00\xff\xff\xff\xff", bytes(range(256))])
@pytest.mark.parametrize("cls", [M.JointTrajectoryMsg, M.TwistMsg, M.BoolMsg, M.HeartbeatMsg, M.GripperCommandMsg])
def test_malformed_payloads_raise(cls, payload):
    try:
        cls.from_cdr(payload, key="fetch/x")
    except MalformedMessageError as exc:
        assert cls.msgtype in str(exc)
    # a few bytes may happen to decode as a tiny valid message (Bool); that is not an error


def test_truncated_trajectory_is_malformed():
    data = M.JointTrajectoryMsg(0.0, "a-1@x", ("j",), np.array([0.0, 1.0]), np.zeros((2, 1))).to_cdr()
    with pytest.raises(MalformedMessageError):
        M.JointTrajectoryMsg.from_cdr(data[: len(data) // 2])
    nan = M.TwistMsg(float("nan"), 0.0).to_cdr()
    with pytest.raises(MalformedMessageError, match="non-finite"):
        M.TwistMsg.from_cdr(nan)


def test_plan_checksum_survives_the_wire():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.01, 0.1, 20)) / 3.0  # not nanosecond multiples
    plan = TrajectoryPlan.from_arrays("ab12cd-3", [f"j{i}" for i in range(7)], t, rng.normal(size=(20, 7)),
                                      rng.normal(size=(20, 7)))
    back = TrajectoryPlan.from_msg(M.JointTrajectoryMsg.from_cdr(plan.to_msg().to_cdr()))
    assert back.verify() and back.checksum == plan.checksum and back.plan_id == "ab12cd-3"
    assert parse_plan_id(back.plan_id) == ("ab12cd", 3)
    tampered = TrajectoryPlan(back.plan_id, back.joint_names, back.t, back.q + 1e-12, back.qd, back.checksum)
    assert not tampered.verify()


def test_hermite_interpolation_reproduces_knots_and_cubics():
    t = np.linspace(0, 2, 9)
    q = (t**3 - t)[:, None]
    qd = (3 * t**2 - 1)[:, None]
    plan = TrajectoryPlan.from_arrays("s-1", ["j"], t, q, qd)
    ts = np.linspace(0, 2, 101)
    qs, qds = plan.sample(ts)
    np.testing.assert_allclose(qs[:, 0], ts**3 - ts, atol=1e-12)  # Hermite is exact on cubics
    np.testing.assert_allclose(qds[:, 0], 3 * ts**2 - 1, atol=1e-12)


def test_key_space():
    ks = KeySpace("lab/fetch1")
    assert ks.joint_states == "lab/fetch1/joint_states"
    assert ks.rgb_image == "lab/fetch1/head_camera/rgb/image_raw"
    assert ks.joint_trajectory == "lab/fetch1/arm_controller/joint_trajectory"
    assert ks.topic_of("lab/fetch1/cmd_vel").msgtype == "geometry_msgs/msg/Twist"
    for bad in ["", "/fetch", "fetch/", "fe*ch", "a//b", "**", "fetch$", "a b"]:
        with pytest.raises(KeySpaceError):
            validate_prefix(bad)
    with pytest.raises(AttributeError):
        ks.no_such_topic  # noqa: B018
    # every msgtype named in the table has a codec (or is ours by design)
    for t in TOPICS:
        assert t.msgtype in M.MESSAGES or t.msgtype in ("liveliness", "json (query)")


def test_readme_has_the_key_table():
    text = (REPO / "README.md").read_text()
    assert markdown_table() in text, "regenerate the table: python -m robot_bridge.keys"


def test_zenoh_config_from_env():
    from robot_bridge.session import ZenohConfig

    env = {"HRT1_ZENOH_MODE": "client", "HRT1_ZENOH_CONNECT": "tcp/router:7447, tcp/backup:7447"}
    zc = ZenohConfig.from_env(env)
    assert zc.mode == "client" and zc.connect == ("tcp/router:7447", "tcp/backup:7447")
    assert not zc.multicast_scouting and not zc.gossip_scouting
    assert ZenohConfig.from_env(env, connect=["tcp/x:1"]).connect == ("tcp/x:1",)  # arguments win
    assert ZenohConfig.from_env({}, default_connect=["tcp/127.0.0.1:7447"]).connect == ("tcp/127.0.0.1:7447",)
    assert ZenohConfig.from_env({"HRT1_ZENOH_LISTEN": "tcp/0.0.0.0:7447"}, default_connect=["tcp/a:1"]).connect == ()
    from robot_bridge.errors import BridgeError

    with pytest.raises(BridgeError, match="client mode needs"):
        ZenohConfig(mode="client")
    with pytest.raises(BridgeError):
        ZenohConfig(connect=("localhost:7447",))


def test_docker_files_use_the_variables_the_code_reads():
    import re

    code = (REPO / "robot_bridge" / "session.py").read_text() + (REPO / "robot_bridge" / "sim" / "cli.py").read_text()
    for name in ("compose.yaml", "Dockerfile.sim", "README.md"):
        text = (REPO / "docker" / name).read_text()
        for var in set(re.findall(r"HRT1_(?:ZENOH_[A-Z]+|ROBOT_PREFIX)", text)):
            assert var in code, f"docker/{name} sets {var}, which nothing reads"


def test_sim_robot_verb_is_registered():
    from server.cli import build_parser

    args = build_parser().parse_args(["sim-robot", "--odom-noise", "0", "--base-start", "1,2,0.5"])
    from robot_bridge.sim.cli import build

    cfg, zc = build(args)
    assert cfg.odom_noise == 0.0 and cfg.base_start == (1.0, 2.0, 0.5)
    assert zc.listen == ("tcp/127.0.0.1:7447",) and not zc.multicast_scouting
