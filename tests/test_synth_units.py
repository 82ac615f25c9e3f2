"""Pieces of the synthetic scenes: hand model, depth noise, goals, tasks, motion, textures."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.geometry import make_T, pose_error, rot_z, so3_exp
from pipeline.synth import TASKS, Goal, get_task, goal_satisfied
from pipeline.synth.depth_noise import KinectNoise
from pipeline.synth.hand import BONES, HandModel, pinch_frame
from pipeline.synth.motion import MIN_FRAMES, key_frames
from pipeline.synth.textures import object_texture, value_noise, wood_texture

FX = 574.0527954101562


# ----------------------------------------------------------------------------- hand

@pytest.mark.parametrize("side", ["right", "left"])
def test_hand_pinch_has_fixed_bones_and_the_requested_aperture(side):
    hand = HandModel(side, scale=1.03)
    T = hand.T_h_pinch()
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    lengths, offsets = [], []
    for a in np.linspace(0.01, 0.12, 12):
        kp = hand.keypoints_hand(a)
        lengths.append([np.linalg.norm(kp[i] - kp[j]) for i, j in BONES])
        # the pads (not the tip keypoints) are on the closing line, ``a`` apart about the pinch point
        pads = hand.pads_hand(a)
        goal = T[:3, 3] + np.outer([-0.5 * a, 0.5 * a], T[:3, 1])
        assert np.abs(pads - goal).max() < 1e-6
        # the tips are outside the held width and off the pinch point (what a tip rule gets wrong)
        assert np.linalg.norm(kp[8] - kp[4]) > a + 0.008
        offsets.append(np.linalg.norm(0.5 * (kp[4] + kp[8]) - T[:3, 3]))
    assert np.ptp(np.array(lengths), axis=0).max() < 1e-9  # rigid bones, only joints move
    assert 0.004 < np.median(offsets) < 0.012


def test_hand_placed_by_its_pinch_frame():
    hand = HandModel("right")
    T_w_pinch = make_T(so3_exp([0.3, -1.2, 0.4]), [0.2, -0.1, 0.8])
    kp, T_wh = hand.keypoints_world(T_w_pinch, 0.06)
    dt, dr = pose_error(T_wh @ hand.T_h_pinch(), T_w_pinch)
    assert dt < 1e-12 and dr < 1e-9
    # a keypoint-only pinch frame is close, not exact
    dt, dr = pose_error(pinch_frame(kp), T_w_pinch)
    assert 0.002 < dt < 0.015 and dr < np.radians(25)
    # the thumb is on the hand frame's +y side for a right hand, -y for a left one
    kp_r = HandModel("right").keypoints_hand(0.05)
    kp_l = HandModel("left").keypoints_hand(0.05)
    assert kp_r[1, 1] > 0 > kp_l[1, 1]
    assert np.allclose(kp_l * [1, -1, 1], kp_r)
    prims = hand.primitives(kp, T_wh, shoulder_w=[0.0, -0.6, 1.4])
    assert all(p.owner == "hand" for p in prims) and len(prims) > 20


# ----------------------------------------------------------------------------- depth noise

def test_depth_noise_is_bounded_and_grows_with_depth():
    noise = KinectNoise()
    H, W = 200, 300
    z = np.tile(np.linspace(0.5, 4.0, W), (H, 1))
    mm = noise.apply(z, FX, np.random.default_rng(0))
    ok = mm > 0
    err = mm / 1000.0 - z
    assert ok.mean() > 0.95
    assert np.all(np.abs(err[ok]) <= noise.max_abs_error(mm[ok] / 1000.0, FX))
    near, far = err[:, :50][ok[:, :50]], err[:, -50:][ok[:, -50:]]
    assert np.std(far) > 5 * np.std(near)
    assert np.array_equal(mm, noise.apply(z, FX, np.random.default_rng(0)))  # seeded
    assert not np.array_equal(mm, noise.apply(z, FX, np.random.default_rng(1)))


def test_depth_noise_holes_at_edges_projector_shadow_and_dark_surfaces():
    noise = KinectNoise(speckle=0.0)
    H, W = 120, 160
    z = np.full((H, W), 2.0)
    z[40:80, 60:100] = 1.0  # a box in front of a wall
    lum = np.full((H, W), 0.5, np.float32)
    lum[:, :20] = 0.01  # a black strip
    mm = noise.apply(z, FX, np.random.default_rng(0), luminance=lum)
    valid = mm > 0
    # shadow: the projector (to the right) cannot light the wall just left of the box
    shadow_px = FX * noise.baseline * (1 / 1.0 - 1 / 2.0)  # disparity difference [px]
    band = valid[45:75, int(60 - 0.8 * shadow_px):58]
    assert band.mean() < 0.05
    assert valid[45:75, 102:140].mean() > 0.95  # the right side of the box is lit
    assert valid[45:75, 62:98].mean() > 0.95  # the box itself reads
    assert valid[:, :20].mean() < 0.1  # dark strip
    edge = valid[39:41, 62:98]  # the top edge of the box
    assert edge.mean() < 0.6


# ----------------------------------------------------------------------------- goals and tasks

def _upright(x, y, z, yaw=0.0):
    return make_T(rot_z(yaw), [x, y, z])


def test_goal_on_top_of_a_plate():
    goal = get_task("box_on_plate").nominal_goal()
    plate = _upright(0.1, 0.2, 0.72)
    top = goal.params["support_z"]
    ok, det = goal_satisfied(goal, _upright(0.11, 0.19, 0.72 + top, 0.4), plate)
    assert ok and det["score"] > 0.5
    assert not goal_satisfied(goal, _upright(0.1, 0.2, 0.72), plate)[0]  # sunk into the table level
    assert not goal_satisfied(goal, _upright(0.1, 0.2, 0.72 + top + 0.06), plate)[0]  # hovering
    assert not goal_satisfied(goal, _upright(0.25, 0.2, 0.72 + top), plate)[0]  # beside it
    tilted = _upright(0.1, 0.2, 0.72 + top) @ make_T(so3_exp([0.5, 0.0, 0.0]))
    ok, det = goal_satisfied(goal, tilted, plate)
    assert not ok and not det["criteria"]["tilt"]["ok"]
    assert goal_satisfied("box_on_plate", _upright(0.1, 0.2, 0.72 + top), plate)[0]  # by task name
    assert goal_satisfied(goal.to_dict(), _upright(0.1, 0.2, 0.72 + top), plate)[0]  # as stored


def test_goal_inside_a_bin_and_on_a_shelf_and_displacement():
    g_bin = get_task("toy_in_bin").nominal_goal()
    b = _upright(0.0, 0.0, 0.7, 0.3)
    inside = b @ _upright(0.02, -0.01, g_bin.params["support_z"])
    assert goal_satisfied(g_bin, inside, b)[0]
    assert not goal_satisfied(g_bin, b @ _upright(0.3, 0.0, g_bin.params["support_z"]), b)[0]
    assert not goal_satisfied(g_bin, b @ _upright(0.0, 0.0, 0.2), b)[0]
    g_shelf = get_task("bottle_on_shelf").nominal_goal()
    s = _upright(0.5, 0.1, 0.72, -1.5)
    assert goal_satisfied(g_shelf, s @ _upright(0.0, 0.0, g_shelf.params["support_z"]), s)[0]
    assert not goal_satisfied(g_shelf, s @ _upright(0.0, 0.0, 0.0), s)[0]  # on the table under it
    g_move = get_task("move_box").nominal_goal()
    start = _upright(0.3, -0.1, 0.72, 0.5)
    target = start @ np.asarray(g_move.params["T_ref_target"])
    assert goal_satisfied(g_move, target, start)[0]
    assert not goal_satisfied(g_move, start, start)[0]
    moved = _upright(1.0, 0.5, 0.0, 1.0)  # the goal is relative: it moves with the start pose
    assert goal_satisfied(g_move, moved @ np.linalg.inv(start) @ target, moved)[0]
    with pytest.raises(InputError):
        goal_satisfied("no_such_task", start, start)
    with pytest.raises(InputError):
        goal_satisfied(Goal("teleport", {}), start, start)


def test_tasks_registry_and_sampled_instances():
    assert set(TASKS) >= {"move_box", "box_on_plate", "toy_in_bin", "bottle_on_shelf"}
    assert TASKS["move_box"].secondary is None
    assert all(TASKS[t].secondary for t in ("box_on_plate", "toy_in_bin", "bottle_on_shelf"))
    with pytest.raises(InputError, match="unknown task 'nope'"):
        get_task("nope")
    for spec in TASKS.values():
        for seed in range(20):
            inst = spec.sample(np.random.default_rng(seed))
            o = inst.manipulated
            # fits the Fetch gripper (0.1 m) with room (a ring is pinched across its ~2 cm tube)
            assert (0.015 if o.kind == "ring" else 0.03) < o.grasp_width < 0.08
            assert o.T_o_pinch is not None and 0 < o.T_o_pinch[2, 3] < o.height
            if inst.secondary is not None and not inst.start_on_secondary:
                # footprints (rectangles) lie apart along the robot's y
                def y_interval(obj, T):
                    hx, hy = obj.half_xy
                    c = np.array([[sx * hx, sy * hy, 0, 1] for sx in (-1, 1) for sy in (-1, 1)]) @ T.T
                    return c[:, 1].min(), c[:, 1].max()

                _, hi1 = y_interval(o, inst.T_b_o1_demo)
                lo2, _ = y_interval(inst.secondary, inst.T_b_o2_demo)
                assert hi1 + 0.03 < lo2
            assert 0.5 <= inst.T_b_o1_demo[0, 3] <= 0.85


# ----------------------------------------------------------------------------- motion and textures

@pytest.mark.parametrize("n", [MIN_FRAMES, 13, 40, 100, 120])
def test_keyframes_are_strictly_increasing(n):
    k = key_frames(n, np.random.default_rng(0))
    assert k[0] == 0 and k[-1] == n - 1 and np.all(np.diff(k) >= 1)


def test_too_few_frames_is_an_input_error():
    with pytest.raises(InputError, match="at least"):
        key_frames(MIN_FRAMES - 1)


def test_textures_are_seeded_tileable_and_feature_rich():
    a = object_texture(np.random.default_rng(1))
    assert np.array_equal(a, object_texture(np.random.default_rng(1)))
    assert not np.array_equal(a, object_texture(np.random.default_rng(2)))
    n = value_noise(np.random.default_rng(0), 128, 128, octaves=4, base=4)
    # tileable: the wrap-around step is no larger than the steps inside
    assert np.abs(n[:, 0] - n[:, -1]).max() <= 1.5 * np.abs(np.diff(n, axis=1)).max() + 1e-6
    w = wood_texture(np.random.default_rng(0))
    assert np.abs(w[:, 0] - w[:, -1]).mean() < 3 * np.abs(np.diff(w, axis=1)).mean()
    # ORB finds and matches features of an object texture under a similarity transform
    img = (a * 255).astype(np.uint8)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    M = cv2.getRotationMatrix2D((256, 192), 20, 0.7)
    warped = cv2.warpAffine(gray, M, (512, 384))
    orb = cv2.ORB_create(1000)
    k1, d1 = orb.detectAndCompute(gray, None)
    k2, d2 = orb.detectAndCompute(warped, None)
    assert len(k1) > 300
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d1, d2)
    p1 = np.array([k1[m.queryIdx].pt for m in matches])
    p2 = np.array([k2[m.trainIdx].pt for m in matches])
    pred = p1 @ M[:, :2].T + M[:, 2]
    assert (np.linalg.norm(pred - p2, axis=1) < 3).sum() > 80
