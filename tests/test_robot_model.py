"""The project's Fetch model against the upstream reference URDF, CasADi FK, spheres, CLI."""
from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from pipeline.errors import InputError, RobotModelError
from pipeline.geometry import pose_error, rotation_angle
from pipeline.robot import collision
from pipeline.robot.description import (
    ARM_JOINTS,
    FETCH,
    FINGER_FACE_Y,
    FINGER_PAD_X,
)
from pipeline.robot.model import (
    GRIPPER_MAX_OPENING,
    GRIPPER_PAD_CENTER_E,
    FetchModel,
)

SHARED = Path(__file__).resolve().parents[2] / "shared"
REF_DIR = SHARED / "reference" / "fetch_description"
REF_URDF = REF_DIR / "robots" / "fetch.urdf"


def _require_reference() -> None:
    if not REF_URDF.is_file():
        pytest.skip(f"reference Fetch URDF not found at {REF_URDF} (shared/ absent)")


@pytest.fixture(scope="module")
def robot() -> FetchModel:
    return FetchModel.default()


@pytest.fixture(scope="module")
def reference():
    """(Pinocchio model, data, parsed XML) of the upstream URDF; meshes are not loaded."""
    _require_reference()
    text = REF_URDF.read_text()
    model = pin.buildModelFromXML(text)
    return model, model.createData(), ET.fromstring(text)


def _random_config(robot: FetchModel, rng: np.random.Generator) -> dict[str, float]:
    return {n: float(rng.uniform(robot.lower[n], robot.upper[n])) for n in robot.joint_names}


def _ref_q(ref_model, config) -> np.ndarray:
    q = pin.neutral(ref_model)
    for name, value in config.items():
        j = ref_model.joints[ref_model.getJointId(name)]
        if j.nq == 1:
            q[j.idx_q] = value
        else:
            q[j.idx_q], q[j.idx_q + 1] = math.cos(value), math.sin(value)
    return q


# ----------------------------------------------------------------------------- vs reference

def test_fk_matches_reference_on_1000_random_configurations(robot, reference):
    ref, ref_data, _ = reference
    rng = np.random.default_rng(1234)
    frames = ("gripper_link", "head_camera_rgb_optical_frame")
    worst = {f: [0.0, 0.0] for f in frames}
    for _ in range(1000):
        config = _random_config(robot, rng)
        pin.forwardKinematics(ref, ref_data, _ref_q(ref, config))
        T_ours = robot.frame_poses(config, frames)
        for k, frame in enumerate(frames):
            T_ref = pin.updateFramePlacement(ref, ref_data, ref.getFrameId(frame)).homogeneous
            dt, dr = pose_error(T_ours[k], T_ref)
            worst[frame][0] = max(worst[frame][0], float(dt))
            worst[frame][1] = max(worst[frame][1], float(dr))
    for frame, (dt, dr) in worst.items():
        assert dt < 1e-6, f"{frame}: translation off by {dt:.3e} m"
        assert dr < 1e-6, f"{frame}: rotation off by {dr:.3e} rad"


def test_other_frames_match_reference(robot, reference):
    ref, ref_data, _ = reference
    rng = np.random.default_rng(7)
    for _ in range(50):
        config = _random_config(robot, rng)
        pin.forwardKinematics(ref, ref_data, _ref_q(ref, config))
        for frame in robot.link_names:
            T_ref = pin.updateFramePlacement(ref, ref_data, ref.getFrameId(frame)).homogeneous
            np.testing.assert_allclose(robot.fk(config, frame), T_ref, atol=1e-9, err_msg=frame)


def test_joint_limits_velocities_and_axes_match_reference(robot, reference):
    _, _, root = reference
    ref_joints = {j.get("name"): j for j in root.findall("joint")}
    for joint in FETCH.joints:
        ref = ref_joints[joint.name]
        assert ref.get("type") == joint.type, joint.name
        assert ref.find("parent").get("link") == joint.parent
        assert ref.find("child").get("link") == joint.child
        if not joint.actuated:
            continue
        axis = [float(v) for v in ref.find("axis").get("xyz").split()]
        np.testing.assert_allclose(joint.axis, axis, err_msg=joint.name)
        limit = ref.find("limit")
        assert float(limit.get("velocity")) == joint.velocity == robot.velocity_limit[joint.name]
        assert float(limit.get("effort")) == joint.effort
        if joint.type == "continuous":
            assert limit.get("lower") is None and joint.lower is None
            assert robot.lower[joint.name] == -2 * math.pi and robot.upper[joint.name] == 2 * math.pi
        else:
            assert float(limit.get("lower")) == joint.lower == robot.lower[joint.name]
            assert float(limit.get("upper")) == joint.upper == robot.upper[joint.name]
    expected_v = [float(ref_joints[n].find("limit").get("velocity")) for n in ARM_JOINTS]
    np.testing.assert_array_equal(robot.arm_velocity_limit, expected_v)


def test_joint_limits_match_reference_pinocchio_model(robot, reference):
    ref, _, _ = reference
    ours = robot.model
    for name in robot.joint_names:
        jr, jo = ref.joints[ref.getJointId(name)], ours.joints[ours.getJointId(name)]
        assert jr.shortname() == jo.shortname(), name
        assert ref.velocityLimit[jr.idx_v] == ours.velocityLimit[jo.idx_v]
        if jr.nq == 1:
            assert ref.lowerPositionLimit[jr.idx_q] == ours.lowerPositionLimit[jo.idx_q]
            assert ref.upperPositionLimit[jr.idx_q] == ours.upperPositionLimit[jo.idx_q]


# ----------------------------------------------------------------------------- API

def test_api_names_and_bounds(robot):
    assert robot.arm_joints == ARM_JOINTS
    assert robot.arm_joints == (
        "shoulder_pan_joint", "shoulder_lift_joint", "upperarm_roll_joint", "elbow_flex_joint",
        "forearm_roll_joint", "wrist_flex_joint", "wrist_roll_joint")
    assert set(robot.arm_joints) < set(robot.joint_names)
    assert "torso_lift_joint" in robot.joint_names
    assert robot.arm_lower.shape == robot.arm_upper.shape == robot.arm_velocity_limit.shape == (7,)
    assert np.all(robot.arm_lower < robot.arm_upper)
    for n in robot.continuous_joints:
        assert FETCH.joint(n).type == "continuous"
        assert (FETCH.joint(n).planning_lower, FETCH.joint(n).planning_upper) == (-2 * math.pi, 2 * math.pi)
    assert set(robot.continuous_joints) == {"upperarm_roll_joint", "forearm_roll_joint", "wrist_roll_joint"}
    assert FetchModel.default() is FetchModel.default()


def test_neutral_config_is_valid_and_collision_free(robot):
    config = robot.neutral_config()
    assert set(config) == set(robot.joint_names)
    assert config["torso_lift_joint"] == 0.0
    assert robot.within_limits(config)
    assert collision.self_collision_distance(config, robot) > 0.01
    T_bc = robot.fk(config, "head_camera_rgb_optical_frame")
    view = T_bc[:3, 2]  # camera z = viewing direction
    assert view[0] > 0.5 and view[2] < -0.1, f"head should look forward and down, looks {view}"
    config["head_pan_joint"] = 99.0
    config.clear()
    assert robot.neutral_config()["torso_lift_joint"] == 0.0  # fresh copy each call


def test_continuous_joint_takes_one_angle(robot):
    q = np.zeros(7)
    q[2] = 0.7
    T1 = robot.arm_fk(q)
    q[2] = 0.7 + 2 * math.pi
    np.testing.assert_allclose(robot.arm_fk(q), T1, atol=1e-12)
    config = robot.arm_config(q)
    back = robot.from_pin_q(robot.to_pin_q(config))
    assert back["upperarm_roll_joint"] == pytest.approx(0.7)


def test_arm_fk_agrees_with_fk_of_config(robot):
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(robot.arm_lower, robot.arm_upper)
        torso = rng.uniform(0, 0.38)
        np.testing.assert_allclose(robot.arm_fk(q, torso), robot.fk(robot.arm_config(q, torso), "gripper_link"),
                                   atol=1e-12)


def test_fk_missing_joints_are_neutral(robot):
    np.testing.assert_allclose(robot.fk({}, "gripper_link"),
                               robot.fk(robot.neutral_config(), "gripper_link"))


def test_camera_pose_is_optical_and_moves_with_torso(robot):
    T0 = robot.camera_pose(0.0, 0.0, 0.0)
    T1 = robot.camera_pose(0.3, 0.0, 0.0)
    np.testing.assert_allclose(T1[:3, 3] - T0[:3, 3], [0, 0, 0.3], atol=1e-12)
    # optical frame at zero head angles: z forward (= base x), x right (= -base y), y down
    np.testing.assert_allclose(T0[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-9)
    T_pan = robot.camera_pose(0.0, 0.5, 0.0)
    assert T_pan[1, 2] > 0.4  # panning left (+z) turns the view towards +y


def test_unknown_frame_and_joint_raise_robot_model_error(robot):
    with pytest.raises(RobotModelError, match="no_such_link"):
        robot.fk({}, "no_such_link")
    with pytest.raises(RobotModelError, match="gripper_lnik"):
        robot.arm_fk(np.zeros(7), frame="gripper_lnik")
    with pytest.raises(RobotModelError, match="elbow_joint"):
        robot.fk({"elbow_joint": 0.1}, "gripper_link")
    with pytest.raises(InputError, match="q_arm"):
        robot.arm_fk(np.zeros(6))
    with pytest.raises(InputError):
        robot.arm_jacobian([0, 0, 0, 0, 0, 0, float("nan")])


def test_gripper_constants_from_finger_geometry(robot):
    assert GRIPPER_MAX_OPENING == pytest.approx(0.1)
    assert GRIPPER_PAD_CENTER_E.shape == (3,)
    for opening in (0.0, 0.04, 0.1):
        config = robot.neutral_config()
        config["r_gripper_finger_joint"] = config["l_gripper_finger_joint"] = opening / 2
        T_be = robot.fk(config, "gripper_link")
        T_er = np.linalg.inv(T_be) @ robot.fk(config, "r_gripper_finger_link")
        T_el = np.linalg.inv(T_be) @ robot.fk(config, "l_gripper_finger_link")
        face_r = T_er[:3, :3] @ [0, FINGER_FACE_Y, 0] + T_er[:3, 3]
        face_l = T_el[:3, :3] @ [0, -FINGER_FACE_Y, 0] + T_el[:3, 3]
        assert face_r[1] - face_l[1] == pytest.approx(opening - 0.0006, abs=1e-6)
        np.testing.assert_allclose(GRIPPER_PAD_CENTER_E[1:], 0.5 * (face_r + face_l)[1:], atol=1e-9)
    assert FINGER_PAD_X[0] < GRIPPER_PAD_CENTER_E[0] < FINGER_PAD_X[1]


def test_gripper_pad_center_matches_reference_finger_meshes(robot, reference):
    trimesh = pytest.importorskip("trimesh")
    _, _, root = reference
    half = 0.03
    centroids = []
    for side, sign in (("r", 1.0), ("l", -1.0)):
        link = f"{side}_gripper_finger_link"
        mesh, xyz = _reference_collision_mesh(root, link, trimesh)
        mesh.apply_translation(xyz)
        config = robot.neutral_config()
        config[f"{side}_gripper_finger_joint"] = half
        T_ef = np.linalg.inv(robot.fk(config, "gripper_link")) @ robot.fk(config, link)
        inner = mesh.face_normals[:, 1] * sign < -0.9  # faces turned towards the other finger
        c = (mesh.triangles_center[inner] * mesh.area_faces[inner, None]).sum(0) / mesh.area_faces[inner].sum()
        centroids.append(T_ef[:3, :3] @ c + T_ef[:3, 3])
    np.testing.assert_allclose(0.5 * (centroids[0] + centroids[1]), GRIPPER_PAD_CENTER_E, atol=1e-3)
    assert centroids[0][1] - centroids[1][1] == pytest.approx(2 * half, abs=1e-3)


# ----------------------------------------------------------------------------- Jacobian

def _fd_jacobian(fk, q, h=1e-6):
    """Central differences of (p, log(R(q+h) R(q-h)^T) / 2h) -> (6, n)."""
    J = np.zeros((6, len(q)))
    for k in range(len(q)):
        dq = np.zeros(len(q))
        dq[k] = h
        Tp, Tm = fk(q + dq), fk(q - dq)
        J[:3, k] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        J[3:, k] = pin.log3(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)
    return J


def test_pinocchio_jacobian_matches_finite_differences(robot):
    rng = np.random.default_rng(11)
    for _ in range(10):
        q = rng.uniform(robot.arm_lower, robot.arm_upper)
        torso = 0.2
        J = robot.arm_jacobian(q, torso)
        assert J.shape == (6, 7)
        np.testing.assert_allclose(J, _fd_jacobian(lambda x, t=torso: robot.arm_fk(x, t), q), atol=1e-7)
        x = np.append(q, torso)
        J8 = robot.arm_jacobian(q, torso, with_torso=True)
        assert J8.shape == (6, 8)
        np.testing.assert_allclose(J8, _fd_jacobian(lambda x: robot.arm_fk(x[:7], x[7]), x), atol=1e-7)
        np.testing.assert_allclose(J8[:, 7], [0, 0, 1, 0, 0, 0], atol=1e-12)


# ----------------------------------------------------------------------------- CasADi

def test_casadi_fk_equals_pinocchio(robot):
    from pipeline.robot.fk_casadi import casadi_arm_fk

    f = casadi_arm_fk(robot)
    f_torso = casadi_arm_fk(robot, with_torso=True)
    f_wrist = casadi_arm_fk(robot, frame="wrist_flex_link", torso=0.15)
    rng = np.random.default_rng(5)
    for _ in range(200):
        q = rng.uniform(robot.arm_lower, robot.arm_upper)
        torso = rng.uniform(0.0, 0.386)
        T, p, R = (np.array(v) for v in f(q))
        T_pin = robot.arm_fk(q)
        assert np.abs(T - T_pin).max() < 1e-9
        assert np.abs(p.ravel() - T_pin[:3, 3]).max() < 1e-9
        assert np.abs(R - T_pin[:3, :3]).max() < 1e-9
        T8 = np.array(f_torso(np.append(q, torso))[0])
        assert np.abs(T8 - robot.arm_fk(q, torso)).max() < 1e-9
        Tw = np.array(f_wrist(q)[0])
        assert np.abs(Tw - robot.arm_fk(q, 0.15, frame="wrist_flex_link")).max() < 1e-9


def test_casadi_jacobian_equals_pinocchio_and_finite_differences(robot):
    from pipeline.robot.fk_casadi import casadi_arm_fk, casadi_arm_jacobian

    J7 = casadi_arm_jacobian(robot, torso=0.1)
    J8 = casadi_arm_jacobian(robot, with_torso=True)
    f7 = casadi_arm_fk(robot, torso=0.1)
    rng = np.random.default_rng(6)
    for _ in range(50):
        q = rng.uniform(robot.arm_lower, robot.arm_upper)
        Jc = np.array(J7(q))
        assert np.abs(Jc - robot.arm_jacobian(q, 0.1)).max() < 1e-9
        x = np.append(q, 0.3)
        assert np.abs(np.array(J8(x)) - robot.arm_jacobian(q, 0.3, with_torso=True)).max() < 1e-9
    q = rng.uniform(robot.arm_lower, robot.arm_upper)
    np.testing.assert_allclose(np.array(J7(q)), _fd_jacobian(lambda x: np.array(f7(x)[0]), q), atol=1e-7)


def test_casadi_sphere_centers_equal_numeric(robot):
    from pipeline.robot.fk_casadi import casadi_sphere_centers

    f, radii = casadi_sphere_centers(robot, torso=0.2)
    rng = np.random.default_rng(8)
    for _ in range(10):
        q = rng.uniform(robot.arm_lower, robot.arm_upper)
        c, r = collision.sphere_centers(robot, robot.arm_config(q, 0.2), collision.ARM_LINKS)
        np.testing.assert_allclose(np.array(f(q)), c, atol=1e-9)
        np.testing.assert_array_equal(radii, r)


def test_fk_and_jacobian_timing(robot):
    """Loose bound (shared CI machines); the figures are printed for the report."""
    import time

    from pipeline.robot.fk_casadi import casadi_arm_fk, casadi_arm_jacobian

    q = np.array([0.1, -0.2, 0.3, 1.0, 0.2, 0.5, 0.1])
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        robot.arm_fk_jacobian(q, 0.1)
    t_pin = (time.perf_counter() - t0) / n
    f, J = casadi_arm_fk(robot), casadi_arm_jacobian(robot)
    t0 = time.perf_counter()
    for _ in range(n):
        f(q)
        J(q)
    t_ca = (time.perf_counter() - t0) / n
    print(f"\nFK+Jacobian per call: pinocchio {t_pin * 1e6:.1f} us, casadi (numeric call) {t_ca * 1e6:.1f} us")
    assert t_pin < 1e-3


# ----------------------------------------------------------------------------- collision spheres

def _reference_collision_mesh(root, link, trimesh):
    el = next(e for e in root.findall("link") if e.get("name") == link)
    coll = el.find("collision")
    xyz = np.array([float(v) for v in coll.find("origin").get("xyz").split()])
    rpy = [float(v) for v in coll.find("origin").get("rpy").split()]
    assert rpy == [0.0, 0.0, 0.0]
    fn = coll.find("geometry/mesh").get("filename").split("/")[-1]
    return trimesh.load(REF_DIR / "meshes" / fn, force="mesh"), xyz


@pytest.mark.parametrize("link", collision.COLLISION_LINKS)
def test_spheres_cover_reference_collision_mesh(link, reference):
    trimesh = pytest.importorskip("trimesh")
    from scipy.spatial import cKDTree

    _, _, root = reference
    mesh, xyz = _reference_collision_mesh(root, link, trimesh)
    vertices = mesh.vertices + xyz
    S = np.array(collision.LINK_SPHERES[link])
    C, R = S[:, :3], S[:, 3]
    outside = (np.linalg.norm(vertices[:, None] - C[None], axis=-1) - R[None]).min(1)
    assert outside.max() <= 0.005, f"{link}: a vertex lies {outside.max() * 1000:.1f} mm outside the spheres"

    # not absurdly large: the union's boundary stays within the fitting margin of the mesh
    samples, _ = trimesh.sample.sample_surface(mesh, 20000, seed=0)
    tree = cKDTree(np.vstack([samples, mesh.vertices]) + xyz)
    u = np.random.default_rng(0).normal(size=(len(C), 200, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    P = (C[:, None] + R[:, None, None] * u).reshape(-1, 3)
    on_boundary = (np.linalg.norm(P[:, None] - C[None], axis=-1) >= R[None] - 1e-9).all(1)
    d, _ = tree.query(P[on_boundary])
    bound = 0.08 if link in collision.BODY_LINKS else 0.03
    assert d.max() <= bound, f"{link}: spheres reach {d.max():.3f} m away from the link"


def test_sphere_sizes_are_sane():
    total = sum(len(v) for v in collision.LINK_SPHERES.values())
    assert 15 <= total <= 160
    for link, spheres in collision.LINK_SPHERES.items():
        radii = np.array(spheres)[:, 3]
        assert np.all(radii > 0.005), link
        assert radii.max() <= (0.25 if link in collision.BODY_LINKS else 0.08), link
    assert set(collision.COLLISION_LINKS) == set(collision.LINK_SPHERES)


def test_sphere_centers_follow_fk(robot):
    rng = np.random.default_rng(9)
    config = _random_config(robot, rng)
    centers, radii = collision.sphere_centers(robot, config)
    spheres = collision.sphere_set()
    assert centers.shape == (len(spheres), 3) and radii.shape == (len(spheres),)
    for i in (0, len(spheres) // 2, len(spheres) - 1):
        link = spheres.sphere_links[i]
        T = robot.fk(config, link)
        np.testing.assert_allclose(centers[i], T[:3, :3] @ spheres.centers_local[i] + T[:3, 3], atol=1e-12)
    with pytest.raises(RobotModelError, match="head_camera_link"):
        collision.sphere_set(["head_camera_link"])


def test_self_collision_distance_detects_arm_in_base(robot):
    # arm straight down through the base
    config = robot.arm_config([0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0], 0.0)
    assert collision.self_collision_distance(config, robot) < -0.05
    pairs = collision.pair_distances(config, robot)
    assert pairs[("gripper_link", "base_link")] < 0
    # arm stretched forward: far from everything
    config = robot.arm_config([0.0, -0.3, 0.0, 0.0, 0.0, 0.0, 0.0], 0.2)
    assert collision.self_collision_distance(config, robot) > 0.05


def test_self_collision_pairs_are_not_adjacent():
    parents = {j.child: j.parent for j in FETCH.joints}
    for a, b in collision.SELF_COLLISION_PAIRS:
        assert parents.get(a) != b and parents.get(b) != a, (a, b)
        assert a in collision.LINK_SPHERES and b in collision.LINK_SPHERES
    assert ("gripper_link", "base_link") in collision.SELF_COLLISION_PAIRS


# ----------------------------------------------------------------------------- URDF and CLI

def test_cli_urdf_loads_in_pinocchio(robot, capsys):
    from server.cli import main

    assert main(["robot", "urdf"]) == 0
    text = capsys.readouterr().out
    model = pin.buildModelFromXML(text)
    assert model.nq == robot.model.nq and model.nv == robot.model.nv
    for name in ("gripper_link", "head_camera_rgb_optical_frame", "torso_fixed_link", "base_link"):
        assert model.existFrame(name), name
    root = ET.fromstring(text)
    types = {j.get("name"): j.get("type") for j in root.findall("joint")}
    assert types["upperarm_roll_joint"] == "continuous" and types["torso_lift_joint"] == "prismatic"
    assert len(root.findall(".//collision/geometry/sphere")) == sum(map(len, collision.LINK_SPHERES.values()))
    assert "package://" not in text and "<mesh" not in text
    data = model.createData()
    q = robot.to_pin_q(robot.neutral_config())
    pin.forwardKinematics(model, data, q)
    T = pin.updateFramePlacement(model, data, model.getFrameId("gripper_link")).homogeneous
    np.testing.assert_allclose(T, robot.fk(robot.neutral_config(), "gripper_link"), atol=1e-12)


def test_cli_info_json(capsys):
    from server.cli import main

    assert main(["robot", "info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["arm_joints"] == list(ARM_JOINTS)
    by_name = {j["name"]: j for j in info["joints"]}
    assert by_name["shoulder_pan_joint"]["velocity"] == 1.256
    assert by_name["wrist_roll_joint"]["type"] == "continuous"
    assert by_name["wrist_roll_joint"]["urdf_lower"] is None
    assert "head_camera_rgb_optical_frame" in info["frames"]
    assert main(["robot", "info"]) == 0
    assert "torso_lift_joint" in capsys.readouterr().out


def test_cli_fk(robot, capsys):
    from server.cli import main

    q = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]
    assert main(["robot", "fk", "--q", ",".join(map(str, q)), "--torso", "0.1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(out["T_be"], robot.arm_fk(q, 0.1), atol=1e-12)
    np.testing.assert_allclose(out["T_bc"], robot.fk(out["config"], "head_camera_rgb_optical_frame"), atol=1e-12)
    assert rotation_angle(np.array(out["T_bc"])[:3, :3]) > 0
    assert main(["robot", "fk", "--q", "0,0,0"]) == 1
    assert "7" in capsys.readouterr().err
    assert main(["robot", "fk", "--q", ",".join(map(str, q))]) == 0
    assert "T_be" in capsys.readouterr().out
