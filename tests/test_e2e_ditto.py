"""The DITTO-style baseline's pieces (pipeline/e2e/ditto.py): object track, cloud, antipodal
sampler, nearest grasp, live reference, IK per waypoint.

The scene tests use one small synthetic scene (box_on_plate, seed 3, 40 frames) generated once
per module; its truth (object poses per frame, ΔT, the pinch frame) is the reference.
"""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.align import RGBDFrame
from pipeline.demo_store import open_demo
from pipeline.e2e.ditto import (
    GraspCandidates,
    aligned_grasp,
    antipodal_grasps,
    ditto_plan,
    ditto_reference,
    ditto_weights,
    fill_track,
    grasp_distance,
    nearest_grasp,
    object_cloud,
    object_track,
)
from pipeline.errors import InputError
from pipeline.geometry import invert, look_at, make_T, pose_error, random_rotation, rot_z, so3_exp
from pipeline.synth import SynthConfig, generate, load_truth

TASK, SEED, FRAMES = "box_on_plate", 3, 40


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("ditto") / "scene"
    generate(TASK, SEED, out, SynthConfig(frames=FRAMES))
    return out, load_truth(out)


@pytest.fixture(scope="module")
def track(scene):
    root, _ = scene
    return object_track(root / "demo", "manipulated", stride=2)


def _true_D(truth, k: int = 0) -> np.ndarray:
    T_co = truth.demo["T_co"][:, k]
    return T_co @ invert(T_co[0])[None]


def _centre_error(D, D_true, c):
    """Displacement [m] of the object's centre c under D vs D_true, and the rotation angle [rad]."""
    a = np.einsum("tij,j->ti", D[:, :3, :3], c) + D[:, :3, 3]
    b = np.einsum("tij,j->ti", D_true[:, :3, :3], c) + D_true[:, :3, 3]
    return np.linalg.norm(a - b, axis=1), pose_error(D, D_true)[1]


# ----------------------------------------------------------------------------- 1. object track

def test_object_track_matches_truth(scene, track):
    _, truth = scene
    g = truth.grasp_frame
    assert track.obj == "box" and track.grasp_frame == g and len(track) == FRAMES
    assert np.all(track.source[:g] == "static") and np.allclose(track.D[:g], np.eye(4))
    est = np.isin(track.source, ("estimate", "chain"))
    assert est.sum() >= (FRAMES - g) // 2  # every other frame from the grasp on (stride 2)
    assert set(track.source[g:]) <= {"estimate", "chain", "interp", "hold"}
    assert np.all(track.ok == np.isin(track.source, ("static", "estimate", "chain")))
    # the object's centre (its box's middle) in the demo camera at frame 0
    c = truth.demo["T_co"][0, 0] @ np.array([0.0, 0.0, truth.info["objects"][0]["dims"]["hz"], 1.0])
    dt, dr = _centre_error(track.D, _true_D(truth), c[:3])
    visible = truth.demo["occlusion"][:, 0] < 0.7
    sel = est & visible
    assert sel.sum() >= 8
    assert dt[sel].max() < 0.005 and np.rad2deg(dr[sel].max()) < 3.0, (dt[sel], np.rad2deg(dr[sel]))
    # interpolated rows (the stride) follow the motion closely too
    assert dt[g:].max() < 0.015 and np.rad2deg(dr[g:].max()) < 5.0
    assert track.time_s > 0 and np.all(track.seconds[est] > 0)


def test_fill_track_interpolates_and_holds():
    frames = np.array([0, 1, 2, 4, 5])
    D = np.tile(np.eye(4), (5, 1, 1))
    D[0] = make_T(t=[0.0, 0.0, 0.0])
    D[3] = make_T(so3_exp([0.0, 0.0, 0.4]), [0.4, 0.0, 0.0])
    good = np.array([True, False, False, True, False])
    out, src = fill_track(frames, D, good)
    assert list(src) == ["", "interp", "interp", "", "hold"]
    assert np.allclose(out[1][:3, 3], [0.1, 0.0, 0.0]) and np.allclose(out[2][:3, 3], [0.2, 0.0, 0.0])
    assert np.isclose(pose_error(out[2], np.eye(4))[1], 0.2)
    assert np.allclose(out[4], D[3])
    out, src = fill_track(frames, D, np.zeros(5, bool))
    assert np.allclose(out, np.eye(4)) and set(src) == {"hold"}


def test_object_track_bad_input(scene):
    root, _ = scene
    with pytest.raises(InputError, match="no masks"):
        object_track(root / "demo", "teapot", frames=[20])
    with pytest.raises(InputError, match="frames must lie"):
        object_track(root / "demo", "box", frames=[FRAMES + 3])
    with pytest.raises(InputError, match="stride"):
        object_track(root / "demo", "box", stride=0)


# ----------------------------------------------------------------------------- 2.-3. cloud, sampler

HX, HY, HZ = 0.031, 0.0585, 0.039  # half sizes of the test box [m] (x the narrow width)


def box_cloud(T_co: np.ndarray, eye_o, step: float = 0.003, noise: float = 0.0007, full: bool = False,
              seed: int = 0, half=(HX, HY, HZ), centre=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Points (camera frame) on the faces of a box (object frame: bottom centre, z up; the box
    shifted by ``centre`` in x, y) seen from a camera at ``eye_o`` (object frame), grazing views
    dropped; ``full``: all five faces (no bottom)."""
    rng = np.random.default_rng(seed)
    half = np.asarray(half, dtype=np.float64)
    off = np.array([centre[0], centre[1], half[2]])
    pts = []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            if ax == 2 and sgn < 0:
                continue  # the bottom rests on the table
            o = [a for a in range(3) if a != ax]
            g0 = np.arange(-half[o[0]], half[o[0]] + 1e-9, step)
            g1 = np.arange(-half[o[1]], half[o[1]] + 1e-9, step)
            A, B = np.meshgrid(g0, g1, indexing="ij")
            p = np.zeros((A.size, 3))
            p[:, o[0]], p[:, o[1]], p[:, ax] = A.ravel(), B.ravel(), sgn * half[ax]
            p += off
            n = np.zeros(3)
            n[ax] = sgn
            view = np.asarray(eye_o) - p
            cos = view @ n / np.linalg.norm(view, axis=1)
            pts.append(p if full else p[cos > 0.15])
    P = np.concatenate(pts)
    P += rng.normal(scale=noise, size=P.shape)
    return P @ T_co[:3, :3].T + T_co[:3, 3], T_co


def box_view(yaw: float = 0.3):
    """A camera 0.8 m from a yawed box, looking down ~40°: (T_co, eye in {o}, up in {c})."""
    T_wo = make_T(rot_z(yaw), [0.0, 0.0, 0.75])
    eye_w = np.array([-0.55, 0.25, 1.30])
    T_wc = look_at(eye_w, T_wo[:3, 3] + [0.0, 0.0, HZ])
    T_co = invert(T_wc) @ T_wo
    eye_o = (invert(T_wo) @ np.append(eye_w, 1.0))[:3]
    return T_co, eye_o, T_wc[:3, :3].T @ np.array([0.0, 0.0, 1.0])


@pytest.mark.parametrize("full", [False, True])
def test_antipodal_box_closes_across_the_narrow_width(full):
    T_co, eye_o, up = box_view()
    P, _ = box_cloud(T_co, eye_o, full=full)
    c = antipodal_grasps(P, up=up, rng=1, orient="outward" if full else "viewpoint")
    assert isinstance(c, GraspCandidates) and len(c) > 10 and c.seeds == (200, 100)
    assert np.all(np.diff(c.score) <= 0) and np.all((c.score > 0) & (c.score <= 1))
    assert np.all(c.width <= 0.10) and np.allclose(np.linalg.det(c.T[:, :3, :3]), 1.0)
    R_o = T_co[:3, :3]
    y_o = np.abs(np.einsum("ij,ki->kj", R_o, c.T[:, :3, 1]))  # closing axis in the box's frame
    assert y_o[0, 0] > np.cos(np.deg2rad(15.0)), y_o[0]  # the best closes along x (2·HX = 6.2 cm)
    assert abs(c.width[0] - 2 * HX) < 0.01, c.width[0]
    # nothing closes across the 11.7 cm length (wider than the gripper)
    assert not np.any(y_o[:, 1] > np.cos(np.deg2rad(20.0)))
    # the pad centre lies inside the box
    p_o = (invert(T_co) @ np.append(c.T[0, :3, 3], 1.0))[:3]
    assert np.all(np.abs(p_o[:2]) <= [HX + 0.004, HY + 0.004]) and 0.0 < p_o[2] < 2 * HZ + 0.004
    if full:
        assert c.observed[:, 1].any()  # both faces seen: true antipodal pairs
    else:
        assert not c.observed[0, 1]  # one view: the far face is inferred (hidden from the camera)


def test_antipodal_is_deterministic_and_rejects_bad_clouds():
    T_co, eye_o, up = box_view(yaw=-0.5)
    P, _ = box_cloud(T_co, eye_o)
    a = antipodal_grasps(P, up=up, rng=7, n=60)
    b = antipodal_grasps(P, up=up, rng=np.random.default_rng(7), n=60)
    assert np.array_equal(a.T, b.T) and np.array_equal(a.score, b.score)
    with pytest.raises(InputError, match="points"):
        antipodal_grasps(np.zeros((0, 3)))
    with pytest.raises(InputError, match="NaN"):
        antipodal_grasps(np.where(np.arange(len(P))[:, None] == 3, np.nan, P))
    with pytest.raises(InputError, match="normals"):
        antipodal_grasps(P, normals=np.zeros((3, 3)))
    with pytest.raises(InputError, match="no antipodal candidate within max_width"):
        antipodal_grasps(P, up=up, max_width=0.04)  # every width of the box is over 4 cm


def test_antipodal_does_not_span_a_gap_a_finger_fits_into():
    """Two 2 cm wide blocks 5 cm apart: a grasp across x closes on one block, not both."""
    T_co, eye_o, up = box_view(yaw=0.0)
    half = (0.01, 0.03, 0.035)
    P = np.concatenate([box_cloud(T_co, eye_o, half=half, centre=(dx, 0.0), seed=k)[0]
                        for k, dx in enumerate((-0.035, 0.035))])
    c = antipodal_grasps(P, up=up, rng=2)
    y_o = np.abs(np.einsum("ij,ki->kj", T_co[:3, :3], c.T[:, :3, 1]))
    across_x = y_o[:, 0] > np.cos(np.deg2rad(15.0))
    assert across_x.any()
    assert np.all(c.width[across_x] < 0.035), c.width[across_x].max()  # ~2 cm (oblique: more), never 9 cm


def test_object_cloud_fuses_masked_depth():
    K = np.array([[500.0, 0.0, 32.0], [0.0, 500.0, 24.0], [0.0, 0.0, 1.0]])
    depth = np.full((48, 64), 0.8)
    mask = np.zeros((48, 64), bool)
    mask[10:30, 20:40] = True
    T = make_T(t=[0.0, 0.0, 0.1])  # the second camera 10 cm behind the first
    P = object_cloud([RGBDFrame(np.zeros((48, 64, 3), np.uint8), depth), depth - 0.1], [mask, mask], K,
                     T_c0_ci=[np.eye(4), T], voxel=0.002)
    assert P.shape[1] == 3 and len(P) > 50
    assert np.allclose(P[:, 2], 0.8)  # both frames see the same plane at 0.8 m in {c0}
    u = P[:, 0] / P[:, 2] * 500 + 32
    assert u.min() >= 22 - 0.5 and u.max() <= 37 + 0.5  # inside the eroded mask
    with pytest.raises(InputError, match="empty cloud"):
        object_cloud([depth], [np.zeros_like(mask)], K)
    with pytest.raises(InputError, match="one mask per frame"):
        object_cloud([depth, depth], [mask], K)


# ----------------------------------------------------------------------------- 4. nearest grasp

def test_nearest_grasp_with_the_180_degree_symmetry():
    rng = np.random.default_rng(3)
    T = make_T(random_rotation(rng, 20), rng.uniform(-0.1, 0.1, (20, 3)))
    flip = make_T(np.diag([1.0, -1.0, -1.0]))  # 180° about the approach axis x
    T_ref = T[7] @ flip @ make_T(so3_exp([0.05, 0.0, 0.02]), [0.004, 0.0, 0.0])
    assert nearest_grasp(T, T_ref) == 7
    assert grasp_distance(T[7], T_ref) < 0.01
    # a candidate at the reference's position but turned 90° loses to one 2 cm off in the right axes
    T2 = np.stack([make_T(so3_exp([0.0, 0.0, np.pi / 2]), [0.0, 0.0, 0.0]), make_T(t=[0.02, 0.0, 0.0])])
    assert nearest_grasp(T2, np.eye(4)) == 1
    assert nearest_grasp(T2, np.eye(4), rot_weight=0.0) == 0
    assert np.allclose(aligned_grasp(T[7], T_ref), T[7] @ flip)
    with pytest.raises(InputError):
        nearest_grasp(np.zeros((0, 4, 4)), np.eye(4))


# ----------------------------------------------------------------------------- 5. live reference

def test_ditto_reference_identity_is_a_constant_grasp():
    G = make_T(so3_exp([0.3, -1.2, 0.4]), [0.1, 0.05, 0.7])
    D = np.tile(np.eye(4), (12, 1, 1))
    out = ditto_reference(D, np.eye(4), None, None, G, 4)
    assert np.allclose(out[4:], G)
    assert np.allclose(out[0][:3, 3], G[:3, 3] - 0.10 * G[:3, 0])  # the pre-grasp, 10 cm back along x
    assert np.allclose(out[:4, :3, :3], G[:3, :3])
    assert np.all(np.diff(np.linalg.norm(out[:5, :3, 3] - G[:3, 3], axis=1)) < 0)  # straight in
    assert np.allclose(ditto_reference(D, np.eye(4), np.eye(4), None, G, 0), G)


def test_ditto_reference_keeps_the_gripper_on_the_object():
    rng = np.random.default_rng(5)
    Tn, g = 15, 3
    D = make_T(so3_exp(rng.normal(scale=0.2, size=(Tn, 3))), rng.normal(scale=0.1, size=(Tn, 3)))
    D[:g] = np.eye(4)
    A1 = make_T(so3_exp([0.1, 0.2, -0.3]), [0.2, -0.1, 0.05])
    A2 = make_T(so3_exp([-0.2, 0.0, 0.4]), [-0.1, 0.1, 0.0])
    O_ref = make_T(so3_exp([0.5, 0.1, 0.0]), [0.0, 0.1, 0.9])
    G = make_T(so3_exp([1.0, 0.0, 0.5]), [0.05, 0.1, 0.85])
    out = ditto_reference(D, A1, None, None, G, g)
    O = A1[None] @ D @ O_ref[None]  # the live object
    rel = invert(O[g:]) @ out[g:]
    assert np.allclose(rel, rel[0], atol=1e-9) and np.allclose(out[g], G)
    # dual: the blend follows ΔT₁ at the grasp and turns towards ΔT₂
    w = ditto_weights(Tn, g)
    assert np.all(w[:g + 1] == 0) and np.all(np.diff(w[g:]) > 0) and w[-1] > 0.9
    out2 = ditto_reference(D, A1, A2, w, G, g)
    assert np.allclose(out2[g], G)
    assert np.allclose(ditto_reference(D, A1, A2, np.zeros(Tn), G, g), out)
    assert np.allclose(ditto_reference(D, A1, A2, np.ones(Tn), G, g)[g + 1:],
                       ((A2[None] @ D) @ invert(A2 @ D[g]) @ G)[g + 1:])
    bad = D.copy()
    bad[5, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        ditto_reference(bad, A1, None, None, G, g)
    with pytest.raises(InputError, match="secondary"):
        ditto_reference(D, A1, None, w, G, g)
    with pytest.raises(InputError, match="grasp_index"):
        ditto_reference(D, A1, None, None, G, Tn)


def test_scene_grasp_at_the_pinch_and_on_the_object(scene, track):
    """True ΔT, the live cloud of the true live masks, the sampler, the candidate nearest the
    transferred ideal grasp: the gripper at the grasp row lies at the true pinch point, and the
    reference follows the pinch on the moving object (single-object, the box's ΔT)."""
    root, truth = scene
    live = open_demo(root / "live")
    frames = [RGBDFrame(live.rgb(i), live.depth_m(i)) for i in range(live.num_frames)]
    P = object_cloud(frames, [live.mask("box", i) for i in range(live.num_frames)], live.K)
    up = live.T_bc(0)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    cands = antipodal_grasps(P, up=up, rng=0)
    dT = truth.delta_T("box")
    g = truth.grasp_frame
    T_ref = dT @ truth.demo["T_ce"][g]
    G = aligned_grasp(cands.T[nearest_grasp(cands, T_ref)], T_ref)
    T_o_pinch = np.asarray(truth.info["objects"][0]["T_o_pinch"])
    T_pinch_live = truth.live["T_co"][0, 0] @ T_o_pinch
    assert np.linalg.norm(G[:3, 3] - T_pinch_live[:3, 3]) < 0.02
    assert abs(cands.width[nearest_grasp(cands, T_ref)] - truth.info["objects"][0]["grasp_width"]) < 0.01
    gi = track.row(g)
    out = ditto_reference(track.D, dT, None, None, G, gi)
    assert np.allclose(out[gi], G)
    # the ideal: the pinch frame on the demo object's true path, moved by ΔT
    ideal = dT[None] @ truth.demo["T_co"][track.frames, 0] @ T_o_pinch[None]
    err = np.linalg.norm(out[gi:, :3, 3] - ideal[gi:, :3, 3], axis=1)
    assert err.max() < 0.025, err


# ----------------------------------------------------------------------------- 6. IK per waypoint

def test_ditto_plan_skips_unreachable_waypoints(scene):
    _, truth = scene
    g = truth.grasp_frame
    T_be = truth.demo["T_bc"][None] @ truth.demo["T_ce"][g::3]
    T_be[4, :3, 3] += [3.0, 0.0, 0.0]  # 3 m out of reach
    torso = float(truth.info["reachability"]["torso"])
    res = ditto_plan(T_be, torso_lift=torso, grasp_index=0)
    assert not res.valid[4] and res.valid.sum() == len(T_be) - 1
    assert list(res.skipped) == [4] and 4 not in res.valid_rows
    assert res.plan.method == "ik" and len(res.plan.q_waypoints) == len(res.valid_rows) + 1
    assert res.plan.metrics.e_trans < 0.005
