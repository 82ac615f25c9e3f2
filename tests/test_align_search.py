"""The alignment's multi-hypothesis search (pipeline.align.search): starts about the support's
normal, the masked depth / colour consistency that picks among them, the coarse ICP's capped
steps, the silhouette test that tells a hook from a surface of revolution, and the hard cases
of the benchmark that the feature pose alone got wrong or could not pose at all."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.align import AlignConfig, relative_pose
from pipeline.align.icp import IcpConfig, icp_refine, prepare_cloud
from pipeline.align.search import SearchConfig, View, consistency, yaw_starts
from pipeline.geometry import make_T, rotation_angle, so3_exp

K = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])


def test_yaw_starts_turn_the_demo_support_onto_the_live_one_and_about_it():
    up_d = np.array([0.0, -0.7, -0.7]) / np.sqrt(0.98)
    up_l = so3_exp([0.3, 0.0, 0.1]) @ up_d
    c_d, c_l = np.array([0.1, 0.0, 0.9]), np.array([-0.2, 0.05, 1.2])
    Ts = yaw_starts(up_d, up_l, c_d, c_l, 12)
    assert len(Ts) == 12
    for k, T in enumerate(Ts):
        np.testing.assert_allclose(T[:3, :3] @ up_d, up_l, atol=1e-9)
        np.testing.assert_allclose(T[:3, :3] @ c_d + T[:3, 3], c_l, atol=1e-9)
        # consecutive starts differ by 30° about the live support normal
        R_rel = Ts[(k + 1) % 12][:3, :3] @ T[:3, :3].T
        assert np.degrees(rotation_angle(R_rel)) == pytest.approx(30.0, abs=1e-6)


def _box_view(T_co: np.ndarray, colours: bool = True) -> View:
    """A textured box (two colours on its two halves) 1 m in front of a camera, as a View."""
    H, W = 480, 640
    vv, uu = np.mgrid[0:H, 0:W]
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu, float)], -1)
    # ray-box intersection in the box frame (half sizes 5, 4, 3 cm)
    h = np.array([0.05, 0.04, 0.03])
    R, t = T_co[:3, :3], T_co[:3, 3]
    o = -R.T @ t
    d = rays @ R  # directions in the box frame
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-h - o) / d, (h - o) / d
    tn = np.nanmax(np.minimum(t1, t2), -1)
    tf = np.nanmin(np.maximum(t1, t2), -1)
    hit = (tn < tf) & (tn > 0)
    depth = np.where(hit, tn * 1.0, 0.0).astype(np.float32)  # rays have z = 1: tn is the depth
    p_o = o + d * tn[..., None]
    rgb = np.full((H, W, 3), 90, np.uint8)
    left = p_o[..., 0] < 0
    rgb[hit & left] = (200, 60, 40) if colours else (120, 120, 120)
    rgb[hit & ~left] = (40, 80, 200) if colours else (120, 120, 120)
    depth_bg = np.where(hit, depth, 1.5).astype(np.float32)  # a wall behind
    from pipeline.align.search import make_view

    return make_view(rgb, depth_bg, hit, K, None, SearchConfig(), np.random.default_rng(0))


def test_consistency_prefers_the_true_pose_over_a_turned_or_shifted_one():
    T_co_d = make_T(so3_exp([0.5, 0.6, 0.0]), [0.0, 0.0, 1.0])
    R = so3_exp([0.0, 0.7, 0.0])  # turned 40° about its centre, moved 5 cm right and back
    c = T_co_d[:3, 3]
    T_delta = make_T(R, c - R @ c + [0.05, 0.0, 0.05])
    T_co_l = T_delta @ T_co_d
    demo, live = _box_view(T_co_d), _box_view(T_co_l)
    cfg = SearchConfig()

    def C(T):
        e1, v1, n1 = consistency(T, demo, live, cfg)
        e2, v2, n2 = consistency(np.linalg.inv(T), live, demo, cfg)
        return (e1 + e2 - cfg.violation_weight * (v1 + v2)) / (n1 + n2)

    c_true = C(T_delta)
    centre = T_co_l[:3, 3]
    spin = make_T(so3_exp(T_co_l[:3, 2] * np.pi), centre - so3_exp(T_co_l[:3, 2] * np.pi) @ centre)
    assert c_true > 0.5
    assert C(make_T(t=[0.03, 0.0, 0.0]) @ T_delta) < c_true - 0.2  # shifted: outside the silhouette
    assert C(make_T(t=[0.0, 0.0, -0.04]) @ T_delta) < c_true - 0.2  # in front: in free space
    assert C(spin @ T_delta) < c_true - 0.2  # turned 180°: the same shape, the colours swapped


def test_capped_steps_keep_a_sphere_from_flying_off():
    """A sphere leaves its spin free: an undamped Gauss-Newton step about it is unbounded
    (noise decides it); the search's coarse ICP caps and damps its steps."""
    rng = np.random.default_rng(3)
    n = rng.normal(size=(3000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = n[n[:, 2] < 0]  # the half facing the camera
    P = 0.03 * n + [0.0, 0.0, 1.0]
    Q = P + rng.normal(0.0, 0.001, P.shape)
    cfg = SearchConfig().icp
    T0 = make_T(so3_exp([0.0, 0.05, 0.0]), [0.01, 0.0, 0.0])
    r = icp_refine(T0, prepare_cloud(P, cfg, rng), prepare_cloud(Q, cfg, rng), np.zeros((0, 3)), np.zeros((0, 3)),
                   cfg)
    c = np.array([0.0, 0.0, 1.0])
    assert np.linalg.norm(r.T[:3, :3] @ c + r.T[:3, 3] - c) < 0.004  # the centre found
    assert np.degrees(rotation_angle(r.T[:3, :3])) < 30.0  # and no wild spin
    assert isinstance(cfg, IcpConfig) and cfg.max_step_rot > 0


# ----------------------------------------------------------------------------- benchmark cases


def _case(task: str, seed: int, view: str, obj: str):
    from server.cli.bench_align import scene_cases

    for _c, name, inp, truth in scene_cases(task, seed, 10, 5, view):
        if name == obj:
            return inp, truth
    raise KeyError(obj)


def test_the_hook_is_not_a_surface_of_revolution_but_the_ring_is():
    """The hook (a post on a square base plate) slips about the post like the ring does (plane
    and cylinder both turn along themselves), but its plate's corners, turned, leave the
    silhouette: only the ring is symmetric."""
    from server.cli.bench_align import scene_cases

    found = {}
    for _c, name, inp, _truth in scene_cases("ring_on_hook", 0, 10, 5, "wide"):
        res = relative_pose(**inp)
        found[name] = res.stats
    assert found["hook"]["sym_ratio"] < AlignConfig().symmetry_ratio  # the slippage alone says "symmetric"
    assert not found["hook"]["symmetric"], found["hook"]["sym_spin_violations"]
    assert found["ring"]["symmetric"], found["ring"]["sym_spin_violations"]


@pytest.mark.parametrize("task, seed, view, obj", [
    ("bottle_on_shelf", 0, "far", "bottle"),  # turned 67°, 1.25 m: 5 distinct feature inliers (no pose before)
    ("toy_in_bin", 0, "far", "toy"),  # turned 67°, 1.24 m, demo 65 % hidden: 30° off before
    ("box_on_plate", 3, "wide", "box"),  # turned 43°: a coincidental feature consensus 133° off before
])
def test_hard_cases_are_aligned_within_5_deg_and_2_cm(task, seed, view, obj):
    from server.cli.bench_align import errors

    inp, truth = _case(task, seed, view, obj)
    res = relative_pose(**inp)
    rot, trans = errors(res.T_delta, truth, symmetric=res.stats["symmetric"])
    assert rot < 5.0 and trans < 0.02, (rot, trans, res.stats["start"])


def test_a_feature_pose_the_cameras_confirm_skips_the_search_and_keeps_its_result():
    """The search runs only where the feature pose's consistency is below ``skip_above``; where it
    is skipped the pose is the one the full search keeps (the benchmark's 126 cases: all equal)."""
    import dataclasses

    inp, _truth = _case("move_box", 0, "wide", "box")
    res = relative_pose(**inp)
    assert res.stats["consistency_feature"] >= SearchConfig().skip_above and res.stats["search_starts"] == 0
    full = AlignConfig(search=dataclasses.replace(SearchConfig(), skip_above=float("inf")))
    res_full = relative_pose(**{**inp, "config": full})
    assert res_full.stats["search_starts"] > 0 and res_full.stats["start"] == "feature"
    np.testing.assert_allclose(res.T_delta, res_full.T_delta, atol=1e-9)
    assert res.score == pytest.approx(res_full.score, abs=1e-9)
