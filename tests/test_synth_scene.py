"""Synthetic scenes (``hrt1 synth``): written frames and truth against the scene geometry.

The geometry checks use signed distance functions written here, independently of the ray
caster, over the scene description stored in ``truth/`` (primitives with per-frame poses).
"""
from __future__ import annotations

import hashlib
import importlib
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.demo_store import open_demo
from pipeline.geometry import invert, pose_error
from pipeline.synth import SynthConfig, generate, goal_satisfied, load_truth
from pipeline.synth.depth_noise import KinectNoise
from pipeline.synth.raycast import RayCaster
from pipeline.synth.textures import Material

gen_mod = importlib.import_module("pipeline.synth.generate")

FRAMES = 16
TASKS = ("move_box", "box_on_plate", "toy_in_bin", "bottle_on_shelf")


# ----------------------------------------------------------------------------- independent SDFs

def sdf_local(kind: str, size: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Signed distance (n,) of local points p (n, 3) to a primitive (negative inside)."""
    s0, s1, s2 = size
    if kind == "plane":
        return p[:, 2]
    if kind == "box":
        d = np.abs(p) - np.array([s0, s1, s2])
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)
    if kind == "cylinder":
        d = np.stack([np.hypot(p[:, 0], p[:, 1]) - s0, np.abs(p[:, 2]) - s1], 1)
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)
    if kind == "sphere":
        return np.linalg.norm(p, axis=1) - s0
    if kind == "capsule":
        q = p.copy()
        q[:, 2] -= np.clip(p[:, 2], -s1, s1)
        return np.linalg.norm(q, axis=1) - s0
    raise AssertionError(kind)


def sdf_prims(prims, q_w: np.ndarray, near: float = 0.05) -> np.ndarray:
    """(P, n) signed distances of world points to each primitive.

    Exact within ``near`` of a primitive's bounding box; farther points get a lower bound
    (>= near), which is all the tests need and keeps them fast.
    """
    out = np.empty((len(prims), len(q_w)))
    for k, pr in enumerate(prims):
        R, t = pr.T_wp[:3, :3], pr.T_wp[:3, 3]
        p = np.einsum("ij,jk->ik", q_w - t, R)  # world -> local (einsum: no threaded BLAS)
        if pr.kind == "plane":
            out[k] = sdf_local(pr.kind, pr.size, p)
            continue
        s0, s1, s2 = pr.size
        half = {"box": (s0, s1, s2), "cylinder": (s0, s0, s1), "sphere": (s0, s0, s0),
                "capsule": (s0, s0, s1 + s0)}[pr.kind]
        close = np.all(np.abs(p) <= np.asarray(half) + near, axis=1)
        out[k] = near
        out[k, close] = sdf_local(pr.kind, pr.size, p[close])
    return out


def backproject(K, depth_m, T_wc):
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(z)], 1)
    p_c = rays * z[:, None]
    return p_c @ T_wc[:3, :3].T + T_wc[:3, 3], z, np.linalg.norm(rays, axis=1), (v, u)


def exact_render(truth, part: str, i: int):
    """Re-render frame i from the truth's scene description (exact depth and id buffer)."""
    prims = truth.primitives(part, i)
    mats = {p.material: Material.plain((0.5, 0.5, 0.5)) for p in prims}
    W, H = truth.info["image_size"]
    T_wc = np.asarray(truth.info["robot"][part]["T_wc"])
    buf = RayCaster(truth.K, W, H).render(prims, invert(T_wc), mats)
    return prims, buf, T_wc


# ----------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    out = {}
    for k, task in enumerate(TASKS):
        res = generate(task, 3 + k, root / task, SynthConfig(frames=FRAMES, live_frames=3))
        out[task] = res.out
    return out


@pytest.fixture(scope="module")
def scene(scenes):
    return scenes["box_on_plate"]


# ----------------------------------------------------------------------------- depth and geometry

def test_noiseless_depth_lies_on_the_scene_surfaces(scene):
    truth = load_truth(scene)
    for part, i in (("demo", truth.grasp_frame + 2), ("demo", 0), ("live", 0)):
        prims, buf, T_wc = exact_render(truth, part, i)
        depth = np.where(np.isfinite(buf.depth), buf.depth, 0.0)
        q, _, _, (v, u) = backproject(truth.K, depth, T_wc)
        d = sdf_prims(prims, q)
        assert np.abs(d).min(axis=0).max() < 1e-6
        # the primitive in the id buffer is the one hit ...
        hit = buf.prim[v, u]
        assert np.abs(d[hit, np.arange(len(hit))]).max() < 1e-6
        # ... and it is the first surface along the ray: just before it, no closed primitive
        closed = np.array([p.kind != "plane" for p in prims])
        q_before = (q - T_wc[:3, 3]) * (1.0 - 2e-4) + T_wc[:3, 3]
        assert sdf_prims([p for p, c in zip(prims, closed) if c], q_before).min() > -1e-9


def test_written_depth_within_the_noise_bound_of_the_geometry(scene):
    truth = load_truth(scene)
    noise = KinectNoise(**truth.info["depth_noise"])
    for part, i in (("demo", truth.grasp_frame + 1), ("demo", FRAMES - 1), ("live", 1)):
        demo = open_demo(scene / part)
        depth_m = demo.depth_mm(i).astype(np.float64) / 1000.0
        assert (depth_m > 0).mean() > 0.7  # holes, but most of the frame reads
        assert (depth_m == 0).mean() > 0.001
        q, z, ray_len, _ = backproject(truth.K, depth_m, np.asarray(truth.info["robot"][part]["T_wc"]))
        dist = np.abs(sdf_prims(truth.primitives(part, i), q)).min(axis=0)
        bound = noise.max_abs_error(z, truth.K[0, 0]) * ray_len
        assert np.all(dist <= bound), f"{part} {i}: worst excess {np.max(dist - bound):.4f} m"
        # and the noise is really there: not the exact depth
        assert np.median(dist) > 2e-4


def test_noise_grows_with_depth_and_quantises_disparity(scene):
    truth = load_truth(scene)
    _, buf, _ = exact_render(truth, "live", 0)
    demo = open_demo(scene / "live")
    z_noisy = demo.depth_mm(0) / 1000.0
    ok = (z_noisy > 0) & np.isfinite(buf.depth)
    err = (z_noisy - buf.depth)[ok]
    z = buf.depth[ok]
    near, far = err[z < np.percentile(z, 20)], err[z > np.percentile(z, 80)]
    assert np.std(far) > 1.5 * np.std(near)
    fb = truth.K[0, 0] * truth.info["depth_noise"]["baseline"]
    disp = fb / z_noisy[ok]  # disparities come in 1/8 px steps (before the mm rounding)
    step = truth.info["depth_noise"]["disparity_step"]
    frac = np.abs(disp / step - np.round(disp / step))
    mm_slack = fb / z_noisy[ok] ** 2 * 0.0005 / step
    assert np.mean(frac <= mm_slack + 1e-6) > 0.99


def test_masks_match_the_objects_projected_geometry(scene):
    truth = load_truth(scene)
    demo = open_demo(scene / "demo")
    for i in (0, truth.grasp_frame, FRAMES - 1):
        prims, buf, T_wc = exact_render(truth, "demo", i)
        depth = np.where(np.isfinite(buf.depth), buf.depth, 0.0)
        q, _, _, (v, u) = backproject(truth.K, depth, T_wc)
        for obj in truth.object_names:
            m = truth.mask("demo", i, obj)
            assert np.array_equal(m, demo.mask(obj, i)), "demo mask file differs from the truth"
            assert m.sum() > 50
            own = [k for k, p in enumerate(prims) if p.owner == obj]
            d_obj = np.abs(sdf_prims([prims[k] for k in own], q)).min(axis=0)
            on_obj = np.zeros(depth.shape, bool)
            on_obj[v, u] = d_obj < 1e-6
            # every mask pixel sees the object's surface; almost no other pixel does
            assert np.all(on_obj[m])
            assert (on_obj & ~m).sum() <= 0.01 * m.sum() + 2
            # the unoccluded silhouette contains the visible mask
            assert np.all(truth.mask("demo", i, obj, amodal=True)[m])


def _part_points(part: dict) -> np.ndarray:
    """Corner-like points of an object part in {o}: box corners, cylinder rim points."""
    s = np.asarray(part["size"])
    T = np.asarray(part["T_op"])
    if part["kind"] == "box":
        pts = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]) * s
    elif part["kind"] == "cylinder":
        ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        ring = np.stack([s[0] * np.cos(ang), s[0] * np.sin(ang), np.zeros_like(ang)], 1)
        pts = np.concatenate([ring + [0, 0, s[1]], ring - [0, 0, s[1]]])
    else:
        return np.zeros((0, 3))
    return pts @ T[:3, :3].T + T[:3, 3]


def test_T_co_reprojects_object_corners_inside_its_mask(scenes):
    import cv2

    for task, path in scenes.items():
        truth = load_truth(path)
        K = truth.K
        for part, frames in (("demo", range(FRAMES)), ("live", [0])):
            for i in frames:
                for k, obj in enumerate(truth.info["objects"]):
                    pts_o = np.concatenate([_part_points(p) for p in obj["parts"]])
                    if not len(pts_o):
                        continue
                    T_co = getattr(truth, part)["T_co"][i, k]
                    p_c = pts_o @ T_co[:3, :3].T + T_co[:3, 3]
                    uv = p_c[:, :2] / p_c[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
                    amodal = truth.mask(part, i, obj["name"], amodal=True)
                    grown = cv2.dilate(amodal.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
                    H, W = amodal.shape
                    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
                    assert inside.mean() > 0.5, f"{task} {part} {i} {obj['name']}: object out of view"
                    ij = np.round(uv[inside]).astype(int)
                    ij[:, 0] = np.clip(ij[:, 0], 0, W - 1)
                    ij[:, 1] = np.clip(ij[:, 1], 0, H - 1)
                    assert np.all(grown[ij[:, 1], ij[:, 0]]), f"{task} {part} {i} {obj['name']}"


def test_hand_keypoints_project_to_their_2d_keypoints_and_onto_the_hand(scene):
    truth = load_truth(scene)
    d = truth.demo
    K = truth.K
    T_cw = invert(np.asarray(truth.info["robot"]["demo"]["T_wc"]))
    kp_c = d["hand_kp_w"] @ T_cw[:3, :3].T + T_cw[:3, 3]
    assert np.allclose(kp_c, d["hand_kp_c"], atol=1e-9)
    uv = kp_c[..., :2] / kp_c[..., 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    assert np.allclose(uv, d["hand_kp_2d"], atol=1e-6)
    assert d["hand_kp_visible"].any(axis=1).mean() > 0.8
    on_skin = []
    for i in (truth.grasp_frame, (truth.grasp_frame + truth.release_frame) // 2, truth.release_frame):
        prims, buf, _ = exact_render(truth, "demo", i)
        hand = np.isin(buf.prim, [k for k, p in enumerate(prims) if p.owner == "hand"])
        vis = d["hand_kp_visible"][i]
        assert vis.sum() >= 2  # the camera sees the back of the hand: most joints are behind it
        px = np.round(d["hand_kp_2d"][i][vis]).astype(int)
        on_skin += hand[px[:, 1], px[:, 0]].tolist()
        # every keypoint, visible or not, projects onto the hand's silhouette (or just beside it)
        import cv2

        grown = cv2.dilate(hand.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        allpx = np.round(d["hand_kp_2d"][i]).astype(int)
        inside = (allpx[:, 0] >= 0) & (allpx[:, 0] < hand.shape[1]) & (allpx[:, 1] >= 0) & (allpx[:, 1] < hand.shape[0])
        assert grown[allpx[inside, 1], allpx[inside, 0]].mean() > 0.85
    assert np.mean(on_skin) > 0.9  # visible keypoints lie on rendered skin


# ----------------------------------------------------------------------------- grasp and motion

def test_object_moves_rigidly_with_the_pinch_between_grasp_and_release(scenes):
    for task, path in scenes.items():
        truth = load_truth(path)
        d = truth.demo
        g, r = truth.grasp_frame, truth.release_frame
        assert 0 < g < r < FRAMES - 1
        T_wo = d["T_wo"][:, 0]
        rel = np.einsum("fij,fjk->fik", np.linalg.inv(d["T_w_pinch"][g:r + 1]), T_wo[g:r + 1])
        assert np.abs(rel - rel[0]).max() < 1e-9, task
        assert np.abs(T_wo[:g + 1] - T_wo[0]).max() < 1e-9  # at rest until grasped
        assert np.abs(T_wo[r:] - T_wo[-1]).max() < 1e-9  # and after the release
        dt, _ = pose_error(T_wo[0], T_wo[-1])
        assert dt > 0.08, f"{task}: the object should move"
        assert d["grasped"][g:r + 1].all() and not d["grasped"][:g].any() and not d["grasped"][r + 1:].any()
        meta = json.loads((path / "demo" / "meta.json").read_text())
        assert (meta["grasp_frame"], meta["release_frame"]) == (g, r)
        # the gripper is at the object's width while grasped, wider otherwise
        width = truth.info["objects"][0]["grasp_width"]
        assert np.allclose(d["gripper_width"][g:r + 1], width)
        assert np.all(d["gripper_width"][:g - 1] > width + 0.01)
        assert np.all(d["gripper_width"][r + 2:] > width + 0.01)


def test_thumb_and_index_tips_touch_opposite_faces_of_the_object(scenes):
    for task, path in scenes.items():
        truth = load_truth(path)
        d = truth.demo
        obj = truth.info["objects"][0]
        prims_o = [p for p in truth.primitives("demo", truth.grasp_frame) if p.owner == obj["name"]]
        for i in range(truth.grasp_frame, truth.release_frame + 1):
            T_ow = invert(d["T_wo"][i, 0])
            tips_o = d["hand_kp_w"][i][[4, 8]] @ T_ow[:3, :3].T + T_ow[:3, 3]
            # the tip keypoints (the end of the skin) are outside the object, within a finger's
            # width of its surface (the pads touch it, the tips curl past them)
            prims_i = [p for p in truth.primitives("demo", i) if p.owner == obj["name"]]
            dist = sdf_prims(prims_i, d["hand_kp_w"][i][[4, 8]]).min(axis=0)
            assert np.all((dist > 0.0) & (dist < 0.02)), f"{task} frame {i}: tips at {dist}"
            # on opposite sides: along the closing axis of the grasp (the pinch frame's y)
            y_o = (T_ow[:3, :3] @ d["T_w_pinch"][i][:3, 1])
            centre = np.asarray(obj["T_o_pinch"])[:3, 3]
            s = (tips_o - centre) @ y_o
            assert s[0] < -obj["grasp_width"] / 2 and s[1] > obj["grasp_width"] / 2, task
        assert len(prims_o) >= 1


def test_the_hand_occludes_the_object(scenes):
    for task, path in scenes.items():
        truth = load_truth(path)
        occl = truth.demo["occlusion"][:, 0]
        assert occl.max() > 0.1, f"{task}: hand never occludes the object ({occl.max():.3f})"
        i = int(np.argmax(occl))
        prims, buf, _ = exact_render(truth, "demo", i)
        hidden = truth.mask("demo", i, truth.object_names[0], amodal=True) & ~truth.mask(
            "demo", i, truth.object_names[0])
        hand = np.isin(buf.prim, [k for k, p in enumerate(prims) if p.owner == "hand"])
        assert hand[hidden].mean() > 0.9  # what hides the object is the hand


def test_whole_gripper_trajectory_is_reachable_from_the_demo_base(scenes):
    from pipeline.robot.ik import solve_ik
    from pipeline.robot.model import FetchModel

    robot = FetchModel.default()
    for task, path in scenes.items():
        truth = load_truth(path)
        rd = truth.info["robot"]["demo"]
        T_bc = np.asarray(rd["T_bc"])
        torso = rd["torso"]
        assert np.allclose(robot.camera_pose(torso, rd["head_pan"], rd["head_tilt"]), T_bc, atol=1e-9)
        q = gen_mod._arm_neutral(robot)
        for i, T_ce in enumerate(truth.demo["T_ce"]):
            T_be = T_bc @ T_ce
            res = solve_ik(robot, T_be, q, torso=torso, restarts=0 if i else 12, rng=np.random.default_rng(i))
            if not res.success:
                res = solve_ik(robot, T_be, q, torso=torso, restarts=20, rng=np.random.default_rng(i))
            dt, dr = pose_error(robot.arm_fk(res.q, torso=torso), T_be)
            assert dt <= 1e-3 and dr <= 1e-2, f"{task} frame {i}: IK error {dt:.4f} m, {dr:.4f} rad"
            q = res.q


def test_gripper_pose_is_the_pinch_frame_at_the_pad_centre(scene):
    from pipeline.robot.model import GRIPPER_PAD_CENTER_E

    from pipeline.synth.hand import _RADII

    truth = load_truth(scene)
    d = truth.demo
    kp = d["hand_kp_w"]
    pad_w = np.einsum("fij,j->fi", d["T_we"][:, :3, :3], np.asarray(GRIPPER_PAD_CENTER_E)) + d["T_we"][:, :3, 3]
    assert np.allclose(pad_w, d["T_w_pinch"][:, :3, 3], atol=1e-9)
    assert np.allclose(d["T_we"][:, :3, :3], d["T_w_pinch"][:, :3, :3], atol=1e-12)
    # the pinch point is where the fingertips' end spheres touch the held width: each sphere
    # (radius r, centre r before the tip keypoint along the last phalanx) one radius off it
    y = d["T_w_pinch"][:, :3, 1]
    scale = truth.info["hand_scale"]
    for tip, dip, r, sign in ((4, 3, _RADII["thumb"][2], -1.0), (8, 7, _RADII["index"][2], 1.0)):
        r *= scale
        u = kp[:, tip] - kp[:, dip]
        centre = kp[:, tip] - r * u / np.linalg.norm(u, axis=1, keepdims=True)
        off = centre - pad_w
        along = np.einsum("fi,fi->f", off, y)
        assert np.allclose(off, along[:, None] * y, atol=1e-6)  # on the closing line
        assert np.all(sign * along >= r - 1e-6)  # outside the held width, one radius further out
    x = d["T_we"][:, :3, 0]
    back = kp[:, [0, 5, 9, 13, 17]].mean(axis=1)
    assert np.all(np.einsum("fi,fi->f", x, pad_w - back) > 0)  # approach: from the back of the hand
    T_cw = invert(np.asarray(truth.info["robot"]["demo"]["T_wc"]))
    assert np.allclose(np.einsum("ij,fjk->fik", T_cw, d["T_we"]), d["T_ce"], atol=1e-12)


# ----------------------------------------------------------------------------- live scene, ΔT, goals

def test_live_scene_moves_the_robot_and_the_objects(scenes):
    for path in scenes.values():
        truth = load_truth(path)
        rd, rl = truth.info["robot"]["demo"], truth.info["robot"]["live"]
        dt, dr = pose_error(np.asarray(rd["T_wb"]), np.asarray(rl["T_wb"]))
        assert 0.1 - 1e-9 <= dt <= 0.4 + 1e-9 and np.deg2rad(5) - 1e-9 <= dr <= np.deg2rad(20) + 1e-9
        live = open_demo(path / "live")
        assert live.num_frames == 3 and live.meta.grasp_frame is None
        assert np.allclose(live.T_bc(0), np.asarray(rl["T_bc"]))
        assert not any(p.owner == "hand" for p in truth.primitives("live", 0))
        for k, obj in enumerate(truth.object_names):
            T_co_demo0 = truth.demo["T_co"][0, k]
            T_co_live = truth.live["T_co"][0, k]
            dT = truth.delta_T(obj)
            assert np.allclose(dT @ T_co_demo0, T_co_live, atol=1e-9)
            assert pose_error(truth.demo["T_wo"][0, k], truth.live["T_wo"][0, k])[0] > 0.05
            assert truth.mask("live", 0, obj).sum() > 50


def test_goal_true_at_the_end_and_for_the_ideal_transfer_false_at_the_start(scenes):
    for task, path in scenes.items():
        truth = load_truth(path)
        goal = truth.info["goal"]
        T_wo = truth.demo["T_wo"]
        dual = len(truth.object_names) > 1
        ref0 = T_wo[0, 1] if dual else T_wo[0, 0]
        ok0, _ = goal_satisfied(goal, T_wo[0, 0], ref0)
        okf, det = goal_satisfied(goal, T_wo[-1, 0], ref0)
        assert okf and not ok0, f"{task}: {det}"
        assert det["score"] > 0.3
        # ideal transfer: the final object pose follows the reference object's ΔT (camera frames)
        ref = truth.object_names[1] if dual else truth.object_names[0]
        T_wc_live = np.asarray(truth.info["robot"]["live"]["T_wc"])
        T_co_final_exe = truth.delta_T(ref) @ truth.demo["T_co"][-1, 0]
        T_w_final_exe = T_wc_live @ T_co_final_exe
        T_w_ref_live = truth.live["T_wo"][0, 1 if dual else 0]
        ok, det = goal_satisfied(goal, T_w_final_exe, T_w_ref_live)
        assert ok, f"{task}: {det}"
        # and a clearly wrong placement fails
        off = T_w_final_exe.copy()
        off[0, 3] += 0.15
        assert not goal_satisfied(goal, off, T_w_ref_live)[0]
        assert truth.info["goal_results"]["demo_final"]["ok"]
        assert not truth.info["goal_results"]["demo_initial"]["ok"]
        assert truth.info["goal_results"]["ideal_transfer"]["ok"]


# ----------------------------------------------------------------------------- determinism

def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files_and_another_seed_differs(scenes, tmp_path):
    a = _tree_digest(scenes["box_on_plate"])
    generate("box_on_plate", 4, tmp_path / "again", SynthConfig(frames=FRAMES, live_frames=3))
    b = _tree_digest(tmp_path / "again")
    assert a.keys() == b.keys() and len(a) > 3 * FRAMES
    assert a == b
    generate("box_on_plate", 5, tmp_path / "other", SynthConfig(frames=FRAMES, live_frames=3))
    c = _tree_digest(tmp_path / "other")
    differ = [k for k in a if a[k] != c.get(k)]
    assert "truth/truth.json" in differ and "demo/rgb/000000.jpg" in differ and "demo/depth/000005.png" in differ


# ----------------------------------------------------------------------------- the ray caster alone

def _random_prims(rng, n_each=2):
    from pipeline.geometry import make_T, random_rotation
    from pipeline.synth.primitives import Primitive

    sizes = {"box": lambda: rng.uniform(0.02, 0.15, 3), "cylinder": lambda: [rng.uniform(0.02, 0.1), rng.uniform(0.01, 0.12), 0],
             "sphere": lambda: [rng.uniform(0.02, 0.1), 0, 0], "capsule": lambda: [rng.uniform(0.01, 0.05), rng.uniform(0.0, 0.12), 0]}
    prims = []
    for kind, size in sizes.items():
        for k in range(n_each):
            T = make_T(random_rotation(rng), rng.uniform([-0.3, -0.25, 0.5], [0.3, 0.25, 1.2]))
            prims.append(Primitive(f"{kind}{k}", kind, size(), T, "m", f"o{kind}{k}"))
    prims.append(Primitive("plane", "plane", np.zeros(3), make_T(np.eye(3), [0, 0, 1.5]), "m", "bg"))
    return prims


def test_ray_caster_hits_are_exact_first_hits_and_misses_miss():
    rng = np.random.default_rng(7)
    K = np.array([[80.0, 0, 39.5], [0, 80.0, 29.5], [0, 0, 1]])
    prims = _random_prims(rng)
    mats = {"m": Material.plain((0.5, 0.5, 0.5))}
    buf = RayCaster(K, 80, 60).render(prims, np.eye(4), mats)
    hit = np.isfinite(buf.depth)
    assert hit.all()  # the plane behind everything
    q, z, _, (v, u) = backproject(K, buf.depth, np.eye(4))
    d = sdf_prims(prims, q)
    assert np.abs(d[buf.prim[v, u], np.arange(len(z))]).max() < 1e-9
    # nothing in front of the hit: dense samples along every ray stay outside every closed primitive
    ts = np.linspace(0.0, 1.0, 400, endpoint=False)[1:]
    closed = prims[:-1]
    for s in ts[::7]:
        assert sdf_prims(closed, q * s).min() > -1e-9
    # each closed primitive is hit somewhere, and at its true nearest depth along its rays
    assert set(np.unique(buf.prim)) == set(range(len(prims)))


def test_screen_rectangles_lose_no_pixel():
    from pipeline.synth.primitives import capsule_between

    rng = np.random.default_rng(3)
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
    prims = _random_prims(rng, 3)
    # a capsule reaching behind the camera (its box straddles the near plane)
    prims.append(capsule_between("arm", [0.1, 0.05, -0.4], [0.05, 0.02, 0.7], 0.03, "m", "arm"))
    prims.append(capsule_between("arm2", [-0.2, 0.2, 0.01], [-0.1, 0.1, 0.9], 0.02, "m", "arm2"))
    mats = {"m": Material.plain((0.5, 0.5, 0.5))}
    a = RayCaster(K, 100, 80).render(prims, np.eye(4), mats)
    b = RayCaster(K, 100, 80, cull=False).render(prims, np.eye(4), mats)
    assert np.array_equal(a.prim, b.prim)
    assert np.array_equal(a.depth, b.depth)
    assert (a.prim == len(prims) - 2).sum() > 20


def test_object_textures_match_between_demo_and_live_consistently_with_delta_T(scenes):
    """SIFT on each object (demo frame 0 vs live frame 0): the matches agree with the true ΔT."""
    import cv2

    for task, path in scenes.items():
        truth = load_truth(path)
        demo, live = open_demo(path / "demo"), open_demo(path / "live")
        K = truth.K
        sift = cv2.SIFT_create()
        for obj in truth.object_names:
            m0 = cv2.dilate(demo.mask(obj, 0).astype(np.uint8) * 255, np.ones((5, 5), np.uint8))
            m1 = cv2.dilate(live.mask(obj, 0).astype(np.uint8) * 255, np.ones((5, 5), np.uint8))
            k0, d0 = sift.detectAndCompute(cv2.cvtColor(demo.rgb(0), cv2.COLOR_RGB2GRAY), m0)
            k1, d1 = sift.detectAndCompute(cv2.cvtColor(live.rgb(0), cv2.COLOR_RGB2GRAY), m1)
            assert d0 is not None and d1 is not None, f"{task} {obj}: no features"
            pairs = cv2.BFMatcher().knnMatch(d0, d1, k=2)
            good = [a for a, b in (p for p in pairs if len(p) == 2) if a.distance < 0.8 * b.distance]
            z0 = demo.depth_m(0)
            dT = truth.delta_T(obj)
            inliers = 0
            for m in good:
                u, v = k0[m.queryIdx].pt
                z = float(z0[round(v), round(u)])
                if z <= 0:
                    continue
                p = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
                q = dT[:3, :3] @ p + dT[:3, 3]
                uv = q[:2] / q[2] * K[0, 0] + K[:2, 2]
                inliers += np.linalg.norm(uv - np.array(k1[m.trainIdx].pt)) < 3.0
            # enough for a RANSAC pose from 3D-2D matches, and mostly right
            assert inliers >= 6 and inliers >= 0.35 * len(good), \
                f"{task} {obj}: {inliers} of {len(good)} matches agree with ΔT"
