"""ROS bag import: the tests write ROS 1 and ROS 2 bags with rosbags' own writers, import them
and compare pixels, depth, K and T_bc with what went in (T_bc computed here independently)."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from pipeline import bag_import as bi
from pipeline.bag_import import BagImportConfig, import_bag
from pipeline.demo_store import open_demo
from pipeline.errors import DemoFormatError, HRT1Error

NS = 1_000_000_000
T0 = 1_700_000_000 * NS  # an epoch-like start [ns]
W, H = 32, 24
FX, FY, CX, CY = 50.0, 51.0, 15.5, 11.5
RGB, DEPTH, INFO = (
    "/head_camera/rgb/image_raw",
    "/head_camera/depth_registered/image_raw",
    "/head_camera/rgb/camera_info",
)
BASE, TORSO, HEAD, OPT = (
    "base_link",
    "torso_lift_link",
    "head_camera_link",
    "head_camera_rgb_optical_frame",
)


# ----------------------------------------------------------------------------- ground truth


def rodrigues(axis, angle) -> np.ndarray:
    """Rotation matrix about a unit axis (written here, independent of pipeline.geometry)."""
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def quat_xyzw(axis, angle) -> tuple[float, float, float, float]:
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    s = np.sin(angle / 2)
    return (u[0] * s, u[1] * s, u[2] * s, np.cos(angle / 2))


def hom(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


TORSO_AXIS = (0.2, 0.3, 1.0)


def torso_angle(t_ns) -> float:
    return 0.3 * np.sin(2.0 * (t_ns - T0) / NS)


def torso_t(t_ns) -> np.ndarray:
    return np.array([-0.086875, 0.0, 0.37743 + 0.2 * (t_ns - T0) / NS])


# static edges: (parent, child, axis, angle, t)
STATIC = [
    (TORSO, HEAD, (0.1, 1.0, 0.05), 0.4, (0.2, 0.01, 0.6)),
    (HEAD, OPT, (-1.0, 1.0, -1.0), 2 * np.pi / 3, (0.0, 0.02, 0.0)),  # the optical-frame rotation
]


def T_static(i) -> np.ndarray:
    _, _, axis, angle, t = STATIC[i]
    return hom(rodrigues(axis, angle), t)


def expected_T_bc(t_ns) -> np.ndarray:
    """T_bc at a tf sample stamp: T_b_torso(t) @ T_torso_head @ T_head_opt."""
    return hom(rodrigues(TORSO_AXIS, torso_angle(t_ns)), torso_t(t_ns)) @ T_static(0) @ T_static(1)


def colour(k: int) -> np.ndarray:
    """Smooth, channel-distinct colour (so JPEG keeps it recognisable) plus per-pixel noise."""
    y, x = np.mgrid[0:H, 0:W]
    base = np.stack([x * 200 // W, y * 200 // H, np.full_like(x, 40 + 10 * k)], axis=2)
    noise = np.random.default_rng(100 + k).integers(0, 16, (H, W, 3))
    return (base + noise).astype(np.uint8)


def depth_mm(k: int) -> np.ndarray:
    d = np.random.default_rng(200 + k).integers(400, 3000, (H, W)).astype(np.uint16)
    d[0, :5] = 0
    return d


# ----------------------------------------------------------------------------- bag writing


def typestore(ros: int):
    if ros == 1:
        ts = get_typestore(Stores.ROS1_NOETIC)
        for name in ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"):
            ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", name))
        return ts
    return get_typestore(Stores.ROS2_HUMBLE)


class Msgs:
    """Builds messages for one typestore (ROS 1 Header has seq; CameraInfo K vs k)."""

    def __init__(self, ts):
        self.ts = ts
        self.T = ts.types

    def header(self, t_ns, frame):
        Header, Time = self.T["std_msgs/msg/Header"], self.T["builtin_interfaces/msg/Time"]
        kw = {"seq": 0} if "seq" in Header.__dataclass_fields__ else {}
        return Header(stamp=Time(sec=int(t_ns // NS), nanosec=int(t_ns % NS)), frame_id=frame, **kw)

    def image(self, t_ns, arr, encoding, step=None, bigendian=False, frame=OPT):
        arr = np.ascontiguousarray(arr)
        h, w = arr.shape[:2]
        if bigendian:
            arr = arr.astype(arr.dtype.newbyteorder(">"))
        row = arr.reshape(h, -1).view(np.uint8)
        step = step or row.shape[1]
        data = np.zeros((h, step), np.uint8)
        data[:, : row.shape[1]] = row
        data[:, row.shape[1] :] = 0xAB  # padding garbage must be ignored
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(t_ns, frame),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=int(bigendian),
            step=step,
            data=data.reshape(-1),
        )

    def compressed(self, t_ns, data: bytes, fmt, frame=OPT):
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(t_ns, frame), format=fmt, data=np.frombuffer(data, np.uint8).copy()
        )

    def camera_info(self, t_ns):
        CI = self.T["sensor_msgs/msg/CameraInfo"]
        fields = CI.__dataclass_fields__
        up = "K" in fields
        K = np.array([FX, 0, CX, 0, FY, CY, 0, 0, 1.0])
        P = np.array([FX, 0, CX, 0, 0, FY, CY, 0, 0, 0, 1.0, 0])
        kw = {
            ("D" if up else "d"): np.zeros(5),
            ("K" if up else "k"): K,
            ("R" if up else "r"): np.eye(3).reshape(-1),
            ("P" if up else "p"): P,
        }
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        return CI(
            header=self.header(t_ns, OPT),
            height=H,
            width=W,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **kw,
        )

    def tf(self, msgtype, items):
        """items: (t_ns, parent, child, t, q_xyzw)."""
        G = self.T
        out = []
        for t_ns, parent, child, t, q in items:
            out.append(
                G["geometry_msgs/msg/TransformStamped"](
                    header=self.header(t_ns, parent),
                    child_frame_id=child,
                    transform=G["geometry_msgs/msg/Transform"](
                        translation=G["geometry_msgs/msg/Vector3"](
                            x=float(t[0]), y=float(t[1]), z=float(t[2])
                        ),
                        rotation=G["geometry_msgs/msg/Quaternion"](
                            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
                        ),
                    ),
                )
            )
        return G[msgtype](transforms=out)


def write_bag(
    path: Path,
    ros: int = 2,
    storage: str = "sqlite3",
    n: int = 20,
    period_ns: int = 50_000_000,
    rgb: str = "rgb8",
    depth: str = "16UC1",
    depth_offset_ns: int = 3_000_000,
    tf_period_ns: int = 25_000_000,
    tf_offset_ns: int = 0,
    tf_span_ns: tuple[int, int] | None = None,
    camera_info: bool = True,
    static: tuple[int, ...] = (0, 1),
    skip_depth: tuple[int, ...] = (),
    tf_type: str | None = None,
    rgb_step_pad: int = 4,
    depth_bigendian: bool = False,
    tf: bool = True,
) -> Path:
    """A bag with n colour frames at T0 + k * period, depth, camera_info and tf.

    tf: torso (dynamic) sampled at T0 + tf_offset + j * tf_period over tf_span (default: the
    frames +- 0.1 s), odom -> base_link (dynamic, short), the static edges listed in ``static``.
    """
    ts = typestore(ros)
    m = Msgs(ts)
    tf_type = tf_type or ("tf/msg/tfMessage" if ros == 1 else "tf2_msgs/msg/TFMessage")
    records: list[tuple[str, int, object, str]] = []  # topic, bag time, msg, type
    img_type = "sensor_msgs/msg/Image"
    for k in range(n):
        t = T0 + k * period_ns
        c = colour(k)
        if rgb == "rgb8":
            msg = m.image(t, c, "rgb8", step=W * 3 + rgb_step_pad)
        elif rgb == "bgr8":
            msg = m.image(t, c[:, :, ::-1], "bgr8", step=W * 3 + rgb_step_pad)
        elif rgb == "jpeg":
            ok, buf = cv2.imencode(".jpg", c[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            msg = m.compressed(t, buf.tobytes(), "rgb8; jpeg compressed bgr8")
        else:
            raise ValueError(rgb)
        records.append(
            (
                RGB,
                t + 1_000_000,
                msg,
                "sensor_msgs/msg/CompressedImage" if rgb == "jpeg" else img_type,
            )
        )
        if k in skip_depth:
            continue
        td = t + depth_offset_ns
        d = depth_mm(k)
        if depth == "16UC1":
            dmsg, dtype = m.image(td, d, "16UC1", bigendian=depth_bigendian), img_type
        elif depth == "32FC1":
            dm = d.astype(np.float32) / np.float32(1000.0)
            dm[d == 0] = np.nan
            dmsg, dtype = m.image(td, dm, "32FC1", bigendian=depth_bigendian), img_type
        elif depth == "compressedDepth":
            ok, buf = cv2.imencode(".png", d)
            dmsg = m.compressed(
                td, struct.pack("<iff", 0, 0.0, 0.0) + buf.tobytes(), "16UC1; compressedDepth png"
            )
            dtype = "sensor_msgs/msg/CompressedImage"
        else:
            raise ValueError(depth)
        records.append((DEPTH, td + 2_000_000, dmsg, dtype))
    if camera_info:
        for k in range(0, n, 5):
            records.append(
                (
                    INFO,
                    T0 + k * period_ns + 500_000,
                    m.camera_info(T0 + k * period_ns),
                    "sensor_msgs/msg/CameraInfo",
                )
            )
    lo, hi = tf_span_ns or (T0 - 100_000_000, T0 + n * period_ns + 100_000_000)
    j = 0
    while tf:
        t = T0 + tf_offset_ns + j * tf_period_ns
        j += 1
        if t < lo:
            continue
        if t > hi:
            break
        items = [(t, BASE, TORSO, torso_t(t), quat_xyzw(TORSO_AXIS, torso_angle(t)))]
        if t < T0 + 200_000_000:  # an edge outside the chain with less data: must not matter
            items.append((t, "odom", BASE, (0.01 * j, 0, 0), (0, 0, 0, 1)))
        records.append(("/tf", t, m.tf(tf_type, items), tf_type))
    if static and tf:
        items = [
            (
                T0 - 10 * NS,
                STATIC[i][0],
                STATIC[i][1],
                STATIC[i][4],
                quat_xyzw(STATIC[i][2], STATIC[i][3]),
            )
            for i in static
        ]
        records.append(("/tf_static", T0 - 5 * NS, m.tf(tf_type, items), tf_type))
    records.sort(key=lambda r: r[1])

    if ros == 1:
        writer = Writer1(path)
        ser = ts.serialize_ros1
    else:
        writer = Writer2(
            path,
            version=9,
            storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3,
        )
        ser = ts.serialize_cdr
    with writer as w:
        conns = {}
        for topic, t, msg, typ in records:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t, ser(msg, typ))
    return path


def cfg(**kw) -> BagImportConfig:
    kw.setdefault("rgb_topic", RGB)
    kw.setdefault("depth_topic", DEPTH)
    return BagImportConfig(**kw)


def frame_stamp(k, period_ns=50_000_000) -> int:
    return T0 + k * period_ns


def check_T_bc(demo, stamps_ns, tol=1e-9):
    for i, t in enumerate(stamps_ns):
        np.testing.assert_allclose(demo.T_bc(i), expected_T_bc(t), atol=tol, rtol=0)


# ----------------------------------------------------------------------------- imports that work


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_raw_rgb8_16uc1(tmp_path, storage):
    bag = write_bag(tmp_path / f"demo_{storage}", storage=storage)
    out = tmp_path / "demo"
    rep = import_bag(bag, out, cfg(task="move_box", manipulated="box", secondary="plate"))
    # 20 colour frames at 20 Hz -> every second one at 10 fps
    assert rep.frames_written == 10 and rep.colour_messages == 20 and rep.depth_messages == 20
    assert rep.skipped[bi.SUBSAMPLED] == 10 and rep.skipped[bi.NO_DEPTH_MATCH] == 0
    assert rep.skipped[bi.TF_OUT_OF_RANGE] == 0 and rep.skipped_frames == ()
    assert (
        rep.topics[RGB] == "sensor_msgs/msg/Image" and rep.topics["/tf"] == "tf2_msgs/msg/TFMessage"
    )
    assert (
        rep.intrinsics_source == "camera_info" and rep.camera_info_topic == INFO
    )  # found by convention
    assert rep.image_size == (W, H) and rep.fps == 10.0
    assert rep.time_span == pytest.approx((T0 / NS, (T0 + 18 * 50_000_000) / NS))
    demo = open_demo(out, check="full")
    assert demo.num_frames == 10
    np.testing.assert_allclose(demo.K, [[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
    for i in range(10):
        np.testing.assert_array_equal(demo.rgb(i), colour(2 * i))  # pixel-exact, padding ignored
        np.testing.assert_array_equal(demo.depth_mm(i), depth_mm(2 * i))
    check_T_bc(demo, [frame_stamp(2 * i) for i in range(10)])
    meta = demo.meta
    assert meta.task == "move_box" and meta.manipulated == "box" and meta.secondary == "plate"
    assert meta.fps == 10.0
    src = meta.extra["source"]
    assert src["bag"] == bag.name and src["rgb_topic"] == RGB and src["depth_topic"] == DEPTH
    assert src["camera_info_topic"] == INFO and src["frame_stamps_ns"] == [
        frame_stamp(2 * i) for i in range(10)
    ]


def test_ros1_bgr8_32fc1_nan_to_zero(tmp_path):
    bag = write_bag(tmp_path / "demo.bag", ros=1, rgb="bgr8", depth="32FC1")
    rep = import_bag(bag, tmp_path / "demo", cfg(fps=20.0, camera_info_topic=INFO))
    assert rep.frames_written == 20 and rep.skipped[bi.SUBSAMPLED] == 0
    assert rep.topics["/tf"] == "tf/msg/tfMessage"
    demo = open_demo(tmp_path / "demo", check="full")
    np.testing.assert_allclose(demo.K, [[FX, 0, CX], [0, FY, CY], [0, 0, 1]])  # ROS 1 "K"
    for i in range(20):
        np.testing.assert_array_equal(demo.rgb(i), colour(i))  # BGR swapped back
        d = demo.depth_mm(i)
        np.testing.assert_array_equal(d, depth_mm(i))  # metres -> mm, exact after rounding
        assert np.all(d[0, :5] == 0)  # NaN -> 0
    check_T_bc(demo, [frame_stamp(i) for i in range(20)])


def test_ros1_tf2_message_type_and_big_endian_depth(tmp_path):
    bag = write_bag(
        tmp_path / "demo.bag", ros=1, tf_type="tf2_msgs/msg/TFMessage", depth_bigendian=True, n=6
    )
    rep = import_bag(bag, tmp_path / "demo", cfg(fps=20.0))
    demo = open_demo(tmp_path / "demo", check="full")
    assert rep.frames_written == 6
    for i in range(6):
        np.testing.assert_array_equal(demo.depth_mm(i), depth_mm(i))


def test_ros2_jpeg_and_compressed_depth(tmp_path):
    bag = write_bag(tmp_path / "bag", rgb="jpeg", depth="compressedDepth", n=8)
    rep = import_bag(bag, tmp_path / "demo", cfg(fps=20.0))
    assert rep.frames_written == 8 and rep.topics[RGB] == "sensor_msgs/msg/CompressedImage"
    demo = open_demo(tmp_path / "demo", check="full")
    for i in range(8):
        ok, buf = cv2.imencode(".jpg", colour(i)[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
        want = cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1]
        np.testing.assert_array_equal(demo.rgb(i), want)  # exactly the decoded JPEG, in RGB order
        err = np.abs(demo.rgb(i).astype(int) - colour(i)).mean()
        assert (
            err < 10 and err < np.abs(demo.rgb(i)[:, :, ::-1].astype(int) - colour(i)).mean() / 3
        )  # RGB order
        np.testing.assert_array_equal(demo.depth_mm(i), depth_mm(i))


def test_interpolation_at_midpoints(tmp_path):
    # tf samples 25 ms before and after each frame: every frame stamp is a midpoint
    bag = write_bag(tmp_path / "bag", n=6, tf_period_ns=50_000_000, tf_offset_ns=-25_000_000)
    import_bag(bag, tmp_path / "demo", cfg(fps=20.0))
    demo = open_demo(tmp_path / "demo")
    for i in range(6):
        t = frame_stamp(i)
        ta, tb = t - 25_000_000, t + 25_000_000
        a = 0.5 * (torso_angle(ta) + torso_angle(tb))  # SLERP about a fixed axis: mean angle
        T_b_torso = hom(rodrigues(TORSO_AXIS, a), 0.5 * (torso_t(ta) + torso_t(tb)))
        want = T_b_torso @ T_static(0) @ T_static(1)
        np.testing.assert_allclose(demo.T_bc(i), want, atol=1e-9, rtol=0)
        # the motion is curved: the interpolated pose differs from the true one at t
        assert abs(a - torso_angle(t)) > 1e-5 or i == 0


def test_frames_outside_tf_are_skipped_and_reported(tmp_path):
    # dynamic tf only from frame 3 to frame 14 (colour at 20 Hz, 20 frames)
    span = (frame_stamp(3), frame_stamp(14))
    bag = write_bag(tmp_path / "bag", tf_span_ns=span, skip_depth=(5,))
    rep = import_bag(bag, tmp_path / "demo", cfg(fps=20.0, tf_tolerance=0.01))
    assert rep.skipped[bi.TF_OUT_OF_RANGE] == 3 + 5  # frames 0-2 and 15-19
    assert rep.skipped[bi.NO_DEPTH_MATCH] == 1
    reasons = {f.index: f.reason for f in rep.skipped_frames}
    assert reasons == {
        **{k: bi.TF_OUT_OF_RANGE for k in (0, 1, 2, 15, 16, 17, 18, 19)},
        5: bi.NO_DEPTH_MATCH,
    }
    kept = [k for k in range(3, 15) if k != 5]
    assert rep.frames_written == len(kept)
    assert rep.frame_stamps == pytest.approx([frame_stamp(k) / NS for k in kept])
    demo = open_demo(tmp_path / "demo", check="full")
    check_T_bc(demo, [frame_stamp(k) for k in kept])
    for i, k in enumerate(kept):
        np.testing.assert_array_equal(demo.rgb(i), colour(k))


def test_window_and_max_frames(tmp_path):
    bag = write_bag(tmp_path / "bag")
    rep = import_bag(bag, tmp_path / "demo", cfg(fps=20.0, start=0.2, duration=0.5, max_frames=5))
    # window 0.2..0.7 s holds frames 4..14 (11 frames); the first 5 are kept
    assert rep.skipped[bi.OUTSIDE_WINDOW] == 9 and rep.skipped[bi.MAX_FRAMES] == 6
    assert rep.frame_stamps == pytest.approx([frame_stamp(k) / NS for k in range(4, 9)])


def test_given_K_without_camera_info(tmp_path):
    bag = write_bag(tmp_path / "bag", camera_info=False, n=4)
    calls = []
    rep = import_bag(
        bag,
        tmp_path / "demo",
        cfg(fps=20.0, K=(60.0, 61.0, 16.0, 12.0)),
        progress=lambda done, total: calls.append((done, total)),
    )
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert rep.intrinsics_source == "given" and rep.camera_info_topic is None
    np.testing.assert_allclose(
        open_demo(tmp_path / "demo").K, [[60, 0, 16], [0, 61, 12], [0, 0, 1]]
    )


# ----------------------------------------------------------------------------- errors


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp("bags") / "good", n=6)


def test_missing_bag(tmp_path):
    with pytest.raises(bi.BagImportError, match="does not exist"):
        import_bag(tmp_path / "nope.bag", tmp_path / "demo", cfg())


def test_not_a_bag(tmp_path):
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(bi.BagImportError, match="not a readable"):
        import_bag(tmp_path / "x.txt", tmp_path / "demo", cfg())


def test_missing_topic_lists_topics(good_bag, tmp_path):
    with pytest.raises(bi.BagTopicError) as e:
        import_bag(
            good_bag,
            tmp_path / "demo",
            BagImportConfig(rgb_topic="/camera/color", depth_topic=DEPTH),
        )
    msg = str(e.value)
    assert "'/camera/color' is not in the bag" in msg and str(good_bag) in msg
    assert f"{RGB} [sensor_msgs/msg/Image]" in msg and "/tf [tf2_msgs/msg/TFMessage]" in msg


def test_wrong_type_on_topic(good_bag, tmp_path):
    with pytest.raises(
        bi.BagTopicError,
        match=r"colour topic '/head_camera/rgb/camera_info' carries "
        r"sensor_msgs/msg/CameraInfo, expected sensor_msgs/msg/Image",
    ):
        import_bag(good_bag, tmp_path / "demo", BagImportConfig(rgb_topic=INFO, depth_topic=DEPTH))
    with pytest.raises(
        bi.BagTopicError, match="camera_info topic .* carries sensor_msgs/msg/Image"
    ):
        import_bag(good_bag, tmp_path / "demo", cfg(camera_info_topic=DEPTH))


def test_missing_camera_info(tmp_path):
    bag = write_bag(tmp_path / "noinfo", camera_info=False, n=3)
    with pytest.raises(bi.MissingIntrinsicsError) as e:
        import_bag(bag, tmp_path / "demo", cfg())
    msg = str(e.value)
    assert msg.startswith(f"{bag}: missing intrinsics") and INFO in msg and "--K" in msg
    assert not (tmp_path / "demo").exists()


def test_broken_chain_names_frames(tmp_path):
    bag = write_bag(tmp_path / "nochain", static=(1,), n=3)  # torso -> head_camera_link missing
    with pytest.raises(bi.TFChainError) as e:
        import_bag(bag, tmp_path / "demo", cfg())
    msg = str(e.value)
    assert "'base_link'" in msg and "'head_camera_rgb_optical_frame'" in msg
    assert (
        "frames in the bag: base_link, head_camera_link, head_camera_rgb_optical_frame, odom, "
        "torso_lift_link" in msg
    )


def test_unknown_camera_frame(good_bag, tmp_path):
    with pytest.raises(
        bi.TFChainError,
        match=r"no tf chain from 'base_link' to 'nowhere' \(frame\(s\) 'nowhere' "
        r"not in the tf data\); frames in the bag: base_link, ",
    ):
        import_bag(good_bag, tmp_path / "demo", cfg(camera_frame="nowhere"))


def test_no_tf_topics(tmp_path):
    bag = write_bag(tmp_path / "notf", tf=False, n=3)
    with pytest.raises(bi.TFChainError, match=r"no tf topic \(/tf, /tf_static\) in the bag"):
        import_bag(bag, tmp_path / "demo", cfg())
    with pytest.raises(bi.BagTopicError, match="tf topic '/robot/tf' is not in the bag"):
        import_bag(bag, tmp_path / "demo", cfg(tf_topics=("/robot/tf",)))


def test_zero_matched_frames(tmp_path):
    bag = write_bag(tmp_path / "offset", depth_offset_ns=400_000_000, n=4)
    with pytest.raises(bi.NoFramesError) as e:
        import_bag(bag, tmp_path / "demo", cfg())
    msg = str(e.value)
    assert "no frames to import" in msg and "no_depth_match: 4" in msg and "sync" in msg
    assert not (tmp_path / "demo").exists()


def test_failed_import_leaves_out_untouched(good_bag, tmp_path):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(DemoFormatError, match="already exists"):
        import_bag(good_bag, out, cfg())
    with pytest.raises(bi.TFChainError):  # fails even with overwrite: the old demo stays
        import_bag(good_bag, out, cfg(overwrite=True, camera_frame="nowhere"))
    with pytest.raises(HRT1Error):  # a missing topic, with overwrite
        import_bag(good_bag, out, cfg(overwrite=True, depth_topic=DEPTH + "_missing"))
    assert (
        sorted(p.name for p in out.iterdir()) == ["keep.txt"]
        and (out / "keep.txt").read_text() == "mine"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "demo"
    ]  # no partial folder left beside it
    rep = import_bag(good_bag, out, cfg(overwrite=True, fps=20.0))
    assert rep.frames_written == 6 and not (out / "keep.txt").exists()


def test_failure_during_frame_writing_leaves_nothing(tmp_path, monkeypatch):
    bag = write_bag(tmp_path / "bag", n=6)
    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    real = bi.decode_depth_mm
    calls = {"n": 0}

    def flaky(msg, msgtype):
        calls["n"] += 1
        if calls["n"] == 4:
            raise bi.UnsupportedEncodingError("simulated bad depth")
        return real(msg, msgtype)

    monkeypatch.setattr(bi, "decode_depth_mm", flaky)
    with pytest.raises(bi.UnsupportedEncodingError, match="message 3: simulated bad depth"):
        import_bag(bag, out, cfg(fps=20.0, overwrite=True))
    assert calls["n"] == 4
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "demo"]


def test_config_validation():
    with pytest.raises(bi.InputError, match="fps"):
        cfg(fps=0)
    with pytest.raises(bi.InputError, match="K"):
        cfg(K=(1.0, 2.0, 3.0))
    assert bi.parse_K("574.05, 574.05,319.5,239.5") == (574.05, 574.05, 319.5, 239.5)
    with pytest.raises(bi.InputError):
        bi.parse_K("1,2,3")


# ----------------------------------------------------------------------------- decoders


def test_image_step_and_endianness():
    px = np.arange(2 * 3, dtype=np.uint16).reshape(2, 3) * 1000 + 7
    be = px.astype(">u2").view(np.uint8).reshape(2, 6)
    data = np.concatenate([be, np.full((2, 2), 0xFF, np.uint8)], axis=1).reshape(-1)
    msg = SimpleNamespace(encoding="16UC1", height=2, width=3, step=8, is_bigendian=1, data=data)
    np.testing.assert_array_equal(bi.image_msg_to_array(msg), px)
    with pytest.raises(bi.UnsupportedEncodingError, match="yuv422"):
        bi.image_msg_to_array(
            SimpleNamespace(
                encoding="yuv422",
                height=1,
                width=1,
                step=2,
                is_bigendian=0,
                data=np.zeros(2, np.uint8),
            )
        )
    with pytest.raises(bi.InputError, match="step"):
        bi.image_msg_to_array(
            SimpleNamespace(
                encoding="rgb8",
                height=1,
                width=4,
                step=6,
                is_bigendian=0,
                data=np.zeros(12, np.uint8),
            )
        )


def test_colour_encodings():
    c = colour(0)
    rgba = np.concatenate([c, np.full((H, W, 1), 9, np.uint8)], axis=2)
    for enc, raw in [
        ("rgb8", c),
        ("bgr8", c[:, :, ::-1]),
        ("rgba8", rgba),
        ("bgra8", rgba[:, :, [2, 1, 0, 3]]),
    ]:
        np.testing.assert_array_equal(bi.raw_to_rgb(np.ascontiguousarray(raw), enc), c)
    g = c[:, :, 0]
    np.testing.assert_array_equal(bi.raw_to_rgb(g, "mono8"), np.repeat(g[:, :, None], 3, 2))
    with pytest.raises(bi.UnsupportedEncodingError, match="depth topic"):
        bi.decode_colour(SimpleNamespace(encoding="16UC1"), bi.IMAGE_TYPE)


def test_metres_to_mm():
    d = np.array([np.nan, np.inf, -1.0, 0.0, 0.4004, 1.2344, 70.0], np.float32)
    np.testing.assert_array_equal(bi.metres_to_mm(d), [0, 0, 0, 0, 400, 1234, 0])


def test_compressed_depth_32fc1_inverse_quantisation():
    # as compressed_depth_image_transport encodes 32FC1:
    # v = A / d + B, A = q (q + 1), B = 1 - A / dmax
    q, dmax = 100.0, 10.0
    A, B = q * (q + 1), 1 - q * (q + 1) / dmax
    d = np.array([[1.0, 2.0, np.nan], [0.5, 3.3, 7.0]])
    v = np.where(np.isfinite(d), np.floor(A / np.nan_to_num(d, nan=1.0) + B), 0).astype(np.uint16)
    ok, png = cv2.imencode(".png", v)
    data = struct.pack("<iff", 0, A, B) + png.tobytes()
    got = bi.decode_compressed_depth(data, "32FC1; compressedDepth png")
    want = np.where(v > 0, np.rint(1000 * A / (v.astype(float) - B)), 0)
    np.testing.assert_array_equal(got, want)
    assert abs(int(got[0, 1]) - 2000) <= 1 and got[0, 2] == 0
    with pytest.raises(bi.UnsupportedEncodingError, match="RVL"):
        bi.decode_compressed_depth(data, "16UC1; compressedDepth rvl")
    with pytest.raises(bi.UnsupportedEncodingError, match="no PNG"):
        bi.decode_compressed_depth(b"\0" * 40, "16UC1; compressedDepth png")


def test_subsample_and_match():
    s = np.arange(0, 31) * 33_333_333  # 30 Hz for 1 s
    keep = bi.subsample_to_fps(s, 10.0)
    assert len(keep) == 11 and np.all(np.diff(s[keep]) >= 90_000_000)
    assert list(bi.subsample_to_fps(s[::5], 10.0)) == list(range(7))  # slower stream kept whole
    idx, dt = bi.match_nearest(np.array([0, 100, 205]), np.array([210, 98, 400]), 6)
    assert list(idx) == [-1, 1, 0] and list(dt) == [98, 2, 5]


def test_default_camera_info_topic():
    assert (
        bi.default_camera_info_topic("/head_camera/rgb/image_raw") == "/head_camera/rgb/camera_info"
    )
    assert (
        bi.default_camera_info_topic("/head_camera/rgb/image_raw/compressed")
        == "/head_camera/rgb/camera_info"
    )


# ----------------------------------------------------------------------------- CLI


def test_cli_json(good_bag, tmp_path, capsys):
    from server.cli import main

    out = tmp_path / "demo"
    rc = main(
        [
            "import-bag",
            str(good_bag),
            str(out),
            "--rgb",
            RGB,
            "--depth",
            DEPTH,
            "--fps",
            "20",
            "--task",
            "pour",
            "--manipulated",
            "cup",
            "--json",
        ]
    )
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert (
        rep["frames_written"] == 6
        and rep["out"] == str(out)
        and rep["skipped"]["no_depth_match"] == 0
    )
    assert open_demo(out).meta.task == "pour" and open_demo(out).meta.manipulated == "cup"

    rc = main(
        ["import-bag", str(good_bag), str(tmp_path / "d2"), "--rgb", "/nope", "--depth", DEPTH]
    )
    assert rc == 1
    err = capsys.readouterr().err
    assert err.startswith("hrt1 import-bag: error:") and "'/nope' is not in the bag" in err
    assert not (tmp_path / "d2").exists()

    rc = main(
        [
            "import-bag",
            str(good_bag),
            str(tmp_path / "d3"),
            "--rgb",
            RGB,
            "--depth",
            DEPTH,
            "--K",
            "60,61,16,12",
            "--fps",
            "20",
        ]
    )
    assert rc == 0 and "6 frames" in capsys.readouterr().out
    np.testing.assert_allclose(open_demo(tmp_path / "d3").K[0], [60, 0, 16])
