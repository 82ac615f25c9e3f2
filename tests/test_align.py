"""Relative object pose (pipeline.align): accuracy against synthetic truth, bad input, flagging,
the rigid-fit building blocks, and the single / dual-object transfer."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.align import (
    AlignConfig,
    AlignmentError,
    FailureReason,
    RelativePose,
    blend_weights,
    relative_pose,
    to_base,
    transfer_dual,
    transfer_live,
    transfer_single,
)
from pipeline.align.ransac import RansacConfig, kabsch, ransac_rigid
from pipeline.align.score import ScoreConfig, choose_threshold, fit_logistic, score_pose
from pipeline.align.transfer import select_rows
from pipeline.errors import InputError
from pipeline.geometry import invert, make_T, pose_error, random_rotation, rot_z, so3_exp

# ----------------------------------------------------------------------------- a synthetic scene

@pytest.fixture(scope="module")
def scene():
    """box_on_plate seed 1 with the wide live placement: 10 demo frames before the grasp, 5 live."""
    from server.cli.bench_align import scene_cases

    return {obj: (inp, truth) for _case, obj, inp, truth in scene_cases("box_on_plate", 1, 10, 5)}


def _errors(T, truth):
    from server.cli.bench_align import errors

    return errors(T, truth)


@pytest.mark.parametrize("obj", ["box", "plate"])
def test_relative_pose_matches_the_synthetic_truth(scene, obj):
    inp, truth = scene[obj]
    assert truth["turn_deg"] > 5.0 or truth["shift_m"] > 0.1  # the object really moved
    res = relative_pose(**inp)
    rot, trans = _errors(res.T_delta, truth)
    assert rot < 2.0, f"{obj}: rotation error {rot:.2f} deg"
    assert trans < 0.01, f"{obj}: translation error at the object {trans * 100:.2f} cm"
    assert not res.flagged and res.score > 0.5
    T, s = res  # unpacks as the design's (ΔT, score)
    assert T is res.T_delta and s == res.score
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


def test_icp_refines_the_feature_pose(scene):
    inp, truth = scene["box"]
    no_icp = AlignConfig(icp=dataclasses.replace(AlignConfig().icp, enabled=False))
    feat = relative_pose(**inp, config=no_icp)
    full = relative_pose(**inp)
    assert not feat.stats["icp_applied"] and full.stats["icp_applied"]
    r_feat, _ = _errors(feat.T_delta, truth)
    r_full, _ = _errors(full.T_delta, truth)
    assert r_full <= r_feat + 0.25
    np.testing.assert_allclose(full.stats["T_feat"], feat.T_delta, atol=1e-9)  # ICP starts from it


def test_frame_camera_poses_are_applied(scene):
    """Saying every demo frame was taken from camera pose T_X (T_ref_c) in the reference camera
    puts the demo points at T_X · p, so ΔT becomes ΔT · T_X⁻¹."""
    inp, _ = scene["plate"]
    ref = relative_pose(**inp)
    T_X = make_T(rot_z(np.deg2rad(20.0)) @ so3_exp([0.1, 0.0, 0.0]), [0.1, -0.05, 0.02])
    moved = [dataclasses.replace(f, T_ref_c=T_X) for f in inp["demo_frames"]]
    res = relative_pose(**{**inp, "demo_frames": moved})
    dt, dr = pose_error(res.T_delta, ref.T_delta @ invert(T_X))
    assert np.degrees(dr) < 0.3 and dt < 0.005


# ----------------------------------------------------------------------------- bad input

def test_object_not_visible_in_live_frames(scene):
    inp, _ = scene["box"]
    empty = [np.zeros_like(m) for m in inp["live_masks"]]
    with pytest.raises(AlignmentError) as e:
        relative_pose(**{**inp, "live_masks": empty})
    assert e.value.reason is FailureReason.NOT_VISIBLE and "live" in str(e.value)


def test_too_few_depth_pixels(scene):
    inp, _ = scene["box"]
    holes = [dataclasses.replace(f, depth_m=np.where(m, 0.0, f.depth_m).astype(np.float32))
             for f, m in zip(inp["demo_frames"], inp["demo_masks"])]
    with pytest.raises(AlignmentError) as e:
        relative_pose(**{**inp, "demo_frames": holes})
    assert e.value.reason is FailureReason.TOO_FEW_DEPTH and "depth" in str(e.value)


def test_mask_of_the_wrong_size(scene):
    inp, _ = scene["box"]
    small = [m[::2, ::2] for m in inp["live_masks"]]
    with pytest.raises(AlignmentError) as e:
        relative_pose(**{**inp, "live_masks": small})
    assert e.value.reason is FailureReason.BAD_INPUT
    assert "320x240" in str(e.value) and "640x480" in str(e.value)


def test_other_bad_inputs_are_named(scene):
    inp, _ = scene["box"]
    with pytest.raises(AlignmentError, match="masks"):
        relative_pose(**{**inp, "live_masks": inp["live_masks"][:2]})
    mm = [dataclasses.replace(f, depth_m=(f.depth_m * 1000).astype(np.uint16)) for f in inp["demo_frames"]]
    with pytest.raises(AlignmentError, match="millimetres"):
        relative_pose(**{**inp, "demo_frames": mm})
    with pytest.raises(AlignmentError, match="K must be"):
        relative_pose(**{**inp, "K": np.eye(2)})


def test_a_different_object_is_refused_or_flagged(scene):
    """Demo masks of the box, live masks of the plate: never a confident pose."""
    box, _ = scene["box"]
    plate, _ = scene["plate"]
    try:
        res = relative_pose(**{**box, "live_masks": plate["live_masks"]})
    except AlignmentError as exc:
        assert exc.reason in (FailureReason.NO_CONSENSUS, FailureReason.TOO_FEW_MATCHES)
    else:
        assert res.flagged, f"score {res.score}"


# ----------------------------------------------------------------------------- flagging / score

def _stats(**kw):
    base = {"unique_demo_inliers": 60, "agree_frac": 0.95, "rival_ratio": 0.0, "feat_rms": 0.002,
            "spread": 0.03, "icp_applied": True, "icp_fitness": 0.8}
    return {**base, **kw}


def test_score_flags_weak_evidence_and_passes_strong_evidence():
    cfg = ScoreConfig()
    strong = score_pose(_stats(), cfg)
    assert strong >= cfg.flag_below
    for weak in (_stats(unique_demo_inliers=6, agree_frac=0.0, icp_fitness=0.1, feat_rms=0.005),
                 _stats(agree_frac=0.1, unique_demo_inliers=8, feat_rms=0.006, free_space=0.15),
                 _stats(free_space=0.3)):  # the pose puts the object where the live camera sees through
        assert score_pose(weak, cfg) < cfg.flag_below
    # more agreeing evidence never lowers the score
    assert score_pose(_stats(agree_frac=1.0), cfg) >= score_pose(_stats(agree_frac=0.3), cfg)


def test_logistic_fit_and_threshold_choice_separate_good_from_bad():
    rng = np.random.default_rng(0)
    good = rng.normal([3.0, 0.0], 0.5, (200, 2))
    bad = rng.normal([0.0, 1.0], 0.5, (40, 2))
    X = np.concatenate([good, bad])
    y = np.r_[np.ones(200), np.zeros(40)]
    w, b = fit_logistic(X, y)
    s = 1 / (1 + np.exp(-(X @ w + b)))
    th = choose_threshold(s, y > 0.5)
    assert np.mean(s[y == 0] < th) >= 0.9 and np.mean(s[y == 1] < th) <= 0.1


# ----------------------------------------------------------------------------- rigid fits

def test_kabsch_recovers_a_rigid_motion_and_ransac_ignores_outliers():
    rng = np.random.default_rng(3)
    T = make_T(random_rotation(rng), rng.normal(0, 0.3, 3))
    P = rng.uniform(-0.05, 0.05, (80, 3)) + [0, 0, 1.0]
    Q = P @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(kabsch(P, Q), T, atol=1e-10)
    Qn = Q + rng.normal(0, 0.001, Q.shape)
    out = rng.random(80) < 0.6  # 60 % outliers
    Qn[out] = rng.uniform(-0.05, 0.05, (out.sum(), 3)) + [0, 0, 1.0]
    fit = ransac_rigid(P, Qn, RansacConfig(iterations=500))
    dt, dr = pose_error(fit.T, T)
    assert np.degrees(dr) < 2.0 and dt < 0.01
    assert np.array_equal(fit.inliers[~out], np.ones((~out).sum(), bool)) and fit.inliers[out].mean() < 0.1
    assert ransac_rigid(P[:2], Q[:2]) is None


# ----------------------------------------------------------------------------- transfer

def _traj(n=40, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        out.append(make_T(so3_exp(rng.normal(0, 0.2, 3)), [0.1 * np.sin(i / 7), 0.05 * i / n, 0.9]))
    return np.stack(out)


def test_single_object_transfer_is_delta_times_demo():
    T_demo = _traj()
    D = make_T(rot_z(0.7), [0.2, -0.1, 0.05])
    T_exe = transfer_single(D, T_demo)
    for a, b in zip(T_exe, T_demo):
        np.testing.assert_allclose(a, D @ b, atol=1e-12)
    T_bc = make_T(rot_z(0.3), [0.1, 0.0, 1.2])
    np.testing.assert_allclose(to_base(T_bc, T_exe)[5], T_bc @ T_exe[5], atol=1e-12)
    with pytest.raises(InputError):
        transfer_single(np.eye(3), T_demo)


def test_dual_blend_follows_object_1_early_and_object_2_late_in_position_and_rotation():
    n = 60
    T_demo = np.broadcast_to(make_T(rot_z(0.2), [0.0, 0.0, 1.0]), (n, 4, 4)).copy()
    D1 = make_T(rot_z(np.deg2rad(60.0)), [0.30, 0.00, 0.0])  # object 1 moved right and turned left
    D2 = make_T(rot_z(np.deg2rad(-45.0)), [0.00, -0.20, 0.0])  # object 2 moved up and turned right
    T_exe, alpha = transfer_dual(D1, D2, T_demo)
    A, B = D1 @ T_demo[0], D2 @ T_demo[0]
    np.testing.assert_allclose(T_exe[0], A, atol=1e-12)  # the first pose is the grasp pose (object 1)
    np.testing.assert_allclose(alpha, np.exp(-np.arange(n) ** 2 / (2 * (n / 4) ** 2)))
    assert alpha[0] == 1.0 and np.all(np.diff(alpha) < 0) and alpha[-1] < 1e-3
    dAB_t, dAB_r = pose_error(A, B)
    for i in range(n):
        dA_t, dA_r = pose_error(T_exe[i], A)
        # the same weight for rotation and translation: both have gone 1 - alpha of the way to B
        assert dA_t / dAB_t == pytest.approx(1 - alpha[i], abs=1e-9)
        assert dA_r / dAB_r == pytest.approx(1 - alpha[i], abs=1e-6)
    early, late = slice(0, n // 8), slice(3 * n // 4, n)
    for i in range(n)[early]:
        assert pose_error(T_exe[i], A)[0] < pose_error(T_exe[i], B)[0]
        assert pose_error(T_exe[i], A)[1] < pose_error(T_exe[i], B)[1]
    for i in range(n)[late]:
        assert pose_error(T_exe[i], B)[0] < 0.02 * dAB_t and pose_error(T_exe[i], B)[1] < 0.02 * dAB_r
    assert np.allclose(blend_weights(4, 0.25), np.exp(-np.arange(4) ** 2 / 2.0))


def _pose(T, flagged=False):
    return RelativePose(T, 0.9 if not flagged else 0.1, flagged, {}, 0.1)


def test_transfer_live_starts_at_the_grasp_and_keeps_grasp_release_rows():
    F = 30
    T_demo = _traj(F, 1)
    ok = np.ones(F, bool)
    ok[[5, 20]] = False  # frames the hand transfer could not do
    width = np.linspace(0.08, 0.03, F)
    D1 = make_T(rot_z(0.4), [0.1, 0.2, 0.0])
    D2 = make_T(rot_z(-0.4), [-0.1, 0.0, 0.0])
    T_bc = make_T(rot_z(0.1), [0.0, 0.0, 1.1])
    tr = transfer_live({"box": _pose(D1), "plate": _pose(D2, flagged=True)}, T_demo, width, ok, T_bc,
                       grasp_frame=10, release_frame=20, manipulated="box", secondary="plate")
    assert tr.frames[0] == 10 and 20 not in tr.frames and tr.grasp_index == 0
    assert tr.frames[tr.release_index] == 21  # the failed release frame's nearest ok frame (a tie: the later)
    np.testing.assert_allclose(tr.T_be[0], T_bc @ D1 @ T_demo[10], atol=1e-12)
    np.testing.assert_allclose(tr.width, width[tr.frames])
    assert tr.flagged == ("plate",)
    arrays = tr.npz_arrays()
    assert arrays["T_be"].shape == (len(tr.frames), 4, 4) and int(arrays["release_index"]) == tr.release_index
    single = transfer_live({"box": _pose(D1)}, T_demo, width, ok, T_bc, 10, 20, "box")
    np.testing.assert_allclose(single.T_ce, np.einsum("ij,tjk->tik", D1, T_demo[single.frames]), atol=1e-12)
    frames, gi, ri = select_rows(ok, 5, 20)  # grasp frame 5 failed: frame 4 (the hand closing) stands in
    assert frames[0] == 4 and gi == 0
    gap = ok.copy()
    gap[12:19] = False  # the hand hidden over the placement: not the last frame before the gap (mid-carry)
    frames, gi, ri = select_rows(gap, 10, 17)
    assert frames[ri] == 19
    gap[2:6] = False
    with pytest.raises(InputError, match="grasp frame 5"):
        select_rows(gap, 5, 20)
    with pytest.raises(InputError, match="secondary"):
        transfer_live({"box": _pose(D1)}, T_demo, width, ok, T_bc, 10, 20, "box", "plate")
