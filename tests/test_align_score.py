"""The alignment's score and its evidence: signs and monotonicity of the score, the
sign-constrained fit, free-space violations, rotational symmetry (slippage), the spin-free
benchmark error, resolution-matched features and plane-fitted keypoint depth, and a far but
accurate view that must not be flagged."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.align import AlignConfig, relative_pose
from pipeline.align.evidence import free_space_violations, rotational_slippage, symmetry_axis
from pipeline.align.features import FeatureConfig, _window_depth, matched_scales
from pipeline.align.icp import IcpConfig, prepare_cloud
from pipeline.align.score import (
    FEATURE_NAMES,
    SIGNS,
    ScoreConfig,
    fit_logistic,
    predicted_rotation_error,
    score_features,
    score_pose,
)
from pipeline.geometry import make_T, rot_z, so3_exp

# ----------------------------------------------------------------------------- the score


def _stats(**kw):
    base = {"unique_demo_inliers": 40, "agree_frac": 0.9, "consistent_frac": 0.9, "feat_rms": 0.003,
            "spread": 0.03, "free_space": 0.01, "icp_applied": True, "icp_fitness": 0.7}
    return {**base, **kw}


def test_weights_have_the_signs_of_their_features():
    cfg = ScoreConfig()
    assert len(cfg.weights) == len(FEATURE_NAMES) == len(SIGNS)
    for name, w, s in zip(FEATURE_NAMES, cfg.weights, SIGNS):
        assert w * s >= 0.0, f"{name}: weight {w} against its sign {s}"
    assert 0.0 < cfg.flag_below < 1.0


@pytest.mark.parametrize("key, values, rising", [
    ("unique_demo_inliers", [6, 12, 25, 50, 100, 400], True),  # more distinct support: never lower
    ("feat_rms", [0.001, 0.002, 0.004, 0.008], False),  # a larger predicted error: never higher
    ("spread", [0.01, 0.02, 0.04, 0.08], True),  # a longer lever arm: a smaller predicted error
    ("free_space", [0.0, 0.01, 0.05, 0.2, 0.5], False),
    ("icp_fitness", [0.1, 0.4, 0.7, 1.0], True),
])
def test_score_is_monotone_in_each_piece_of_evidence(key, values, rising):
    s = np.array([score_pose(_stats(**{key: v})) for v in values])
    d = np.diff(s) if rising else -np.diff(s)
    assert np.all(d >= -1e-12), f"{key}: {s}"
    assert s[-1] != s[0]  # and it matters


def test_predicted_error_is_the_kabsch_one_and_the_residual_counts_only_through_it():
    st = _stats(feat_rms=0.004, spread=0.04, unique_demo_inliers=25)
    assert predicted_rotation_error(st) == pytest.approx(0.004 / (0.04 * 5.0))
    # twice the depth noise (twice as far) and four times the inliers: the same prediction, the same score
    far = _stats(feat_rms=0.008, spread=0.04, unique_demo_inliers=100)
    x, y = score_features(st), score_features(far)
    assert x[0] == pytest.approx(y[0])
    assert score_pose(far) >= score_pose(st)


def test_missing_statistics_fall_back():
    old = {"unique_demo_inliers": 60, "agree_frac": 0.95, "rival_ratio": 0.0, "feat_rms": 0.002,
           "spread": 0.03, "icp_applied": True, "icp_fitness": 0.8}
    x = score_features(old)
    assert np.all(np.isfinite(x)) and x[2] == 0.0 and x[3] == pytest.approx(0.8)
    assert np.isfinite(score_pose({**old, "free_space": float("nan"), "feat_rms": float("nan")}))
    assert score_features({**old, "icp_applied": False})[3] == 0.0


def test_sign_constrained_fit_cannot_turn_a_feature_round():
    """Two correlated features where the unconstrained fit gives one a negative weight (the
    old score's "more inliers is worse"): with both signs fixed to +, neither goes below 0."""
    rng = np.random.default_rng(1)
    a = rng.normal(0, 1, 400)
    b = a + rng.normal(0, 0.3, 400)
    y = (2.0 * a - 0.8 * b + rng.normal(0, 0.5, 400)) > 0
    X = np.stack([a, b], 1)
    w_free, _ = fit_logistic(X, y)
    w_sign, _ = fit_logistic(X, y, signs=(1, 1))
    assert w_free[1] < 0 and np.all(w_sign >= 0)


# ----------------------------------------------------------------------------- evidence


def _cylinder(rng, r=0.03, h=0.16, n=3000, arc=np.pi, noise=0.0005):
    """The visible half (``arc``) of a cylinder along z_c, 1 m in front of the camera."""
    phi = rng.uniform(-arc / 2, arc / 2, n) + np.pi / 2
    z = rng.uniform(0, h, n)
    P = np.stack([r * np.cos(phi), z - h / 2, -r * np.sin(phi) + 1.0], 1)  # axis along y, facing the camera
    return P + rng.normal(0, noise, P.shape)


def _box(rng, hx=0.03, hy=0.05, hz=0.04, n=3000, noise=0.0005):
    """Three faces of a box (front, top, side) 1 m in front of the camera."""
    u, v = rng.uniform(-1, 1, (2, n))
    face = rng.integers(0, 3, n)
    P = np.where(face[:, None] == 0, np.stack([u * hx, v * hy, np.full(n, -hz)], 1),
                 np.where(face[:, None] == 1, np.stack([u * hx, np.full(n, -hy), v * hz], 1),
                          np.stack([np.full(n, -hx), u * hy, v * hz], 1)))
    P = P @ (so3_exp([0.3, 0.4, 0.0])).T + [0.0, 0.0, 1.0]
    return P + rng.normal(0, noise, P.shape)


def test_slippage_tells_a_cylinder_from_a_box():
    rng = np.random.default_rng(0)
    cfg = IcpConfig()
    cyl = rotational_slippage(prepare_cloud(_cylinder(rng), cfg, rng))
    box = rotational_slippage(prepare_cloud(_box(rng), cfg, rng))
    th = AlignConfig().symmetry_ratio
    assert cyl.ratio < th < box.ratio
    assert np.degrees(np.arccos(abs(cyl.axis[1]))) < 3.0  # the cylinder's axis: y
    assert abs(cyl.point[0]) < 0.005 and abs(cyl.point[2] - 1.0) < 0.005
    assert cyl.radius == pytest.approx(0.03, abs=0.003)
    # the same cylinder turned and moved: the axes agree under the true motion, not under a tilted one
    T = make_T(so3_exp([0.0, 0.0, 0.4]), [0.05, 0.0, 0.1])
    P2 = _cylinder(rng) @ T[:3, :3].T + T[:3, 3]
    cyl2 = rotational_slippage(prepare_cloud(P2, cfg, rng))
    good = symmetry_axis(cyl, cyl2, T, th)
    assert good["symmetric"] and good["sym_consistent"]
    bad = symmetry_axis(cyl, cyl2, make_T(so3_exp([0.6, 0.0, 0.0])) @ T, th)
    assert bad["symmetric"] and not bad["sym_consistent"]


def test_free_space_violations_catch_a_pose_in_front_of_the_surface():
    """A wall 1.2 m away with a box in front of it: the box's own points under the true pose
    violate nothing; pushed 5 cm towards the camera, or 15 cm sideways, they float in free space."""
    K = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])
    rng = np.random.default_rng(2)
    dense = _box(rng, n=200000, noise=0.0)  # splatted into a depth image, nearest last (a z-buffer)
    depth = np.full((480, 640), 1.2, np.float32)
    u = np.round(K[0, 0] * dense[:, 0] / dense[:, 2] + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * dense[:, 1] / dense[:, 2] + K[1, 2]).astype(int)
    order = np.argsort(-dense[:, 2])
    depth[v[order], u[order]] = dense[order, 2]
    pts = prepare_cloud(_box(rng), IcpConfig(), rng).points
    ok, n_ok = free_space_violations(np.eye(4), pts, [depth], [None], K)
    near, _ = free_space_violations(make_T(t=[0.0, 0.0, -0.05]), pts, [depth], [None], K)
    side, _ = free_space_violations(make_T(t=[0.15, 0.0, 0.0]), pts, [depth], [None], K)
    assert n_ok > 100 and ok < 0.02
    assert near > 0.5 and side > 0.5


def test_spin_about_a_symmetric_axis_is_no_error_for_the_benchmark():
    from server.cli.bench_align import errors

    axis = np.array([0.0, -0.6, 0.8])
    c = np.array([0.1, 0.0, 0.9])
    T_true = make_T(rot_z(0.3), [0.05, 0.02, 0.0])
    spin = make_T(so3_exp(0.7 * axis), c - so3_exp(0.7 * axis) @ c)  # 40° about the axis through c
    truth = {"T_delta": T_true, "centre": c, "kind": "bottle", "axis_c": axis}
    rot_full, tr = errors(T_true @ spin, truth)
    rot_sym, tr_sym = errors(T_true @ spin, truth, symmetric=True)
    assert rot_full == pytest.approx(np.degrees(0.7), abs=1e-6) and rot_sym < 1e-4 and tr == pytest.approx(tr_sym)
    # a tilt stays an error; a box is never symmetric for the benchmark
    tilt = make_T(so3_exp([0.1, 0.0, 0.0]))
    assert errors(T_true @ spin @ tilt, truth, symmetric=True)[0] > 3.0
    assert errors(T_true @ spin, {**truth, "kind": "box"}, symmetric=True)[0] == pytest.approx(rot_full)


# ----------------------------------------------------------------------------- features


def test_matched_scales_show_the_object_at_the_far_view_size():
    cfg = FeatureConfig()
    s_d, s_l = matched_scales([16000] * 10, [4000] * 5, cfg)  # demo 2x closer than live
    assert s_l[0] == 2.0  # the small live object: upscaled as before
    assert s_d[0] == pytest.approx(1.0)  # the demo brought to the live view's size (x2)
    assert np.allclose(s_d, s_d[0]) and len(s_d) == 10 and len(s_l) == 5
    # similar sizes (less than 2x in area): each set as it would be on its own
    s_d, s_l = matched_scales([9000] * 3, [5000] * 3, cfg)
    assert s_d[0] == 1.0 and s_l[0] == 2.0


def test_keypoint_depth_follows_a_grazing_plane_and_rejects_an_edge():
    cfg = FeatureConfig()
    vv, uu = np.mgrid[0:60, 0:60]
    slope = 1.4 + 0.01 * vv  # 1 cm per pixel: a plate far away, seen at a grazing angle
    good = np.ones((60, 60), bool)
    pts = np.array([[30.3, 30.4], [20.0, 10.0]])
    z, ok = _window_depth(slope.astype(np.float32), good, pts, cfg)
    assert ok.all() and z[0] == pytest.approx(1.4 + 0.304, abs=1e-4)
    step = np.where(uu < 30, 1.0, 1.1).astype(np.float32)  # a 10 cm depth edge
    _, ok = _window_depth(step, good, np.array([[30.0, 30.0], [10.0, 10.0]]), cfg)
    assert not ok[0] and ok[1]


# ----------------------------------------------------------------------------- a far view


@pytest.fixture(scope="module")
def far_scene():
    """box_on_plate seed 3 as the end-to-end benchmark first sees it: the default placement from
    0.25-0.6 m further back (objects ~1.3 m away; the demo's at ~0.8 m)."""
    from server.cli.bench_align import scene_cases

    return {obj: (inp, truth) for _c, obj, inp, truth in scene_cases("box_on_plate", 3, 10, 5, "e2e")}


@pytest.mark.parametrize("obj", ["box", "plate"])
def test_a_far_but_accurate_view_is_not_flagged(far_scene, obj):
    from server.cli.bench_align import errors

    inp, truth = far_scene[obj]
    assert truth["distance_m"] > 1.2 and truth["distance_demo_m"] < 0.9
    res = relative_pose(**inp)
    rot, trans = errors(res.T_delta, truth, symmetric=res.stats["symmetric"])
    assert rot < 2.0 and trans < 0.01, (rot, trans)
    assert not res.flagged, f"{obj}: score {res.score:.3f} (flag below {ScoreConfig().flag_below})"
    assert res.stats["free_space"] < 0.05


def test_a_far_pose_pushed_off_is_flagged(far_scene):
    """The same evidence with the pose moved 4 cm towards the live camera: the demo cloud then
    floats in front of the live surface, and the free-space share and the score show it."""
    from pipeline.align.features import extract

    inp, truth = far_scene["box"]
    res = relative_pose(**inp)
    cfg = AlignConfig()
    D = prepare_cloud(np.concatenate([extract(f.rgb, f.depth_m, m, inp["K"], None, cfg.features).cloud
                                      for f, m in zip(inp["demo_frames"], inp["demo_masks"])]),
                      cfg.icp, np.random.default_rng(0))
    c = res.T_delta[:3, :3] @ truth["centre"] + res.T_delta[:3, 3]
    T_off = make_T(t=-0.04 * c / np.linalg.norm(c)) @ res.T_delta
    depths = [f.depth_m for f in inp["live_frames"]]
    free_ok, _ = free_space_violations(res.T_delta, D.points, depths, [None] * len(depths), inp["K"])
    free_off, _ = free_space_violations(T_off, D.points, depths, [None] * len(depths), inp["K"])
    assert free_ok < 0.05 and free_off > 0.3
    assert score_pose({**res.stats, "free_space": free_off}) < ScoreConfig().flag_below
