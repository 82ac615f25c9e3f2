"""Grasp transfer through UGCS (pipeline.grasp): maps, correspondences, fit, bad input, CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.geometry import make_T, pose_error, random_rotation
from pipeline.grasp import (
    CorrespondenceConfig,
    FrameStatus,
    HandTrack,
    OptimizeConfig,
    TransferConfig,
    detect_events,
    fetch_gripper_surface,
    hand_map,
    haversine,
    haversine_matrix,
    load_hamer_npz,
    mutual_nearest,
    transfer,
    transfer_baseline,
)
from pipeline.grasp.ugcs import (
    GRIPPER_FINGER_SIDE,
    GRIPPER_THUMB_SIDE,
    INDEX,
    MIDDLE,
    PALM,
    THUMB,
    coords_to_directions,
    directions_to_coords,
)

HAMER = ("data", "hrt1-real-frames", "irvl_data", "whiteboard-erase-000135")


@pytest.fixture(scope="module")
def scenes():
    """Two synthetic demos (planner only, no rendering): keypoints and ideal T_ce in the camera frame."""
    from pipeline.synth import SynthConfig, plan_scene

    out = []
    for task in ("move_box", "bottle_on_shelf"):
        p = plan_scene(task, 3, SynthConfig(frames=40, check_reach=False))
        T_cw = np.linalg.inv(p.robot["demo"]["T_wc"])
        kp = p.hand_kp_w @ T_cw[:3, :3].T + T_cw[:3, 3]
        out.append((kp, np.einsum("ij,fjk->fik", T_cw, p.T_we), p))
    return out


def _track(kp, side="right"):
    return HandTrack(kp, side, np.ones(len(kp), dtype=bool))


def _axis_err_deg(A, B):
    return np.degrees(np.arccos(np.clip(np.einsum("fi,fi->f", A[:, :3, 0], B[:, :3, 0]), -1, 1)))


# ----------------------------------------------------------------------------- UGCS maps

def test_haversine_formula_matches_matrix_identity_and_angles():
    rng = np.random.default_rng(0)
    a, b = rng.random((50, 2)), rng.random((30, 2))
    M = haversine_matrix(a, b)
    direct = haversine(a[:, None], b[None])
    np.testing.assert_allclose(M, direct, atol=1e-7)
    ua, ub = coords_to_directions(a), coords_to_directions(b)
    np.testing.assert_allclose(M, np.arccos(np.clip(ua @ ub.T, -1, 1)), atol=1e-6)
    np.testing.assert_allclose(directions_to_coords(ua), a, atol=1e-9)


def test_gripper_map_sides_and_geometry():
    g = fetch_gripper_surface()
    thumb, finger = g.part == GRIPPER_THUMB_SIDE, g.part == GRIPPER_FINGER_SIDE
    assert np.all(g.side[thumb] < 0) and np.all(g.side[finger] > 0)
    # thumb side (l finger, -y) around lon -90° (φ = 0.25), finger side around +90° (φ = 0.75)
    assert abs(g.coords[thumb, 1].mean() - 0.25) < 1e-9 and abs(g.coords[finger, 1].mean() - 0.75) < 1e-9
    assert abs(g.coords[:, 0].mean() - 0.5) < 1e-9
    p = g.points(0.06)
    np.testing.assert_allclose(np.abs(p[:, 1]), 0.03)


def test_hand_map_thumb_on_one_side_index_middle_on_the_other(scenes):
    kp, _, _ = scenes[0]
    hm = hand_map(kp, "right")
    m = hm.map
    assert hm.ok.all()
    for f in (0, len(kp) // 2):
        phi = m.coords[f, :, 1]
        sel = m.mask[f]
        assert np.median(phi[sel & (m.part == THUMB)]) < 0.4
        assert np.median(phi[sel & (m.part == INDEX)]) > 0.6
        if np.any(sel & (m.part == MIDDLE)):
            assert np.median(phi[sel & (m.part == MIDDLE)]) > 0.6
        # the palm faces the approach direction from behind: longitude near 180° (φ near 0 or 1)
        palm = phi[sel & (m.part == PALM)]
        assert np.median(np.minimum(palm, 1 - palm)) < 0.2
    g = fetch_gripper_surface()
    corr = mutual_nearest(m.coords, m.mask, g.coords, CorrespondenceConfig())
    parts = np.broadcast_to(m.part, m.mask.shape)
    paired = corr.valid
    hand_part = np.take_along_axis(parts, np.where(paired, corr.hand_index, 0), axis=1)
    thumb_side = paired & (g.side < 0)[None]
    finger_side = paired & (g.side > 0)[None]
    assert np.mean(hand_part[thumb_side] == THUMB) > 0.95
    assert np.mean(np.isin(hand_part[finger_side], (INDEX, MIDDLE))) > 0.95


def test_mutual_nearest_is_mutual():
    rng = np.random.default_rng(1)
    h = rng.random((1, 40, 2))
    g = rng.random((15, 2))
    c = mutual_nearest(h, np.ones((1, 40), bool), g, CorrespondenceConfig(max_angle_deg=180))
    D = haversine_matrix(h[0], g)
    for j, i in enumerate(c.hand_index[0]):
        if i >= 0:
            assert np.argmin(D[:, j]) == i and np.argmin(D[i]) == j


def test_plot_maps_png(scenes, tmp_path):
    from pipeline.grasp.plot import plot_frame_maps

    img = plot_frame_maps(_track(scenes[0][0]), 20)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[1] > 3 * 300
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 5


def test_plotted_pairs_are_the_transfers_side_gated_pairs(scenes):
    """The plot and the transfer pair points the same way: thumb points with the thumb-side pad only,
    index / middle points with the finger-side pad only, the fingertip contacts with the pad centres."""
    from pipeline.grasp.gripper_surface import fetch_gripper_surface
    from pipeline.grasp.hand_surface import hand_map
    from pipeline.grasp.trajectory import TransferConfig, hand_sides, pair_points

    track = _track(scenes[0][0])
    cfg, g = TransferConfig(), fetch_gripper_surface()
    hm = hand_map(track.keypoints[18:23], track.side[18:23], None, cfg.hand)
    pairs = pair_points(hm, g, cfg.correspondence)
    side = hand_sides(hm.map.part)
    side = np.broadcast_to(side, pairs.shape[:1] + side.shape[-1:])
    f, j = np.nonzero(pairs >= 0)
    assert len(f) >= 5 * 2 * cfg.correspondence.min_pairs_per_side
    assert np.all(side[f, pairs[f, j]] == g.side[j])
    anchors = np.flatnonzero(hm.anchor)
    assert np.all(pairs[:, -2:] == anchors[None])


# ----------------------------------------------------------------------------- accuracy

def test_synthetic_accuracy_and_baseline(scenes):
    kp = np.concatenate([s[0] for s in scenes])
    T = np.concatenate([s[1] for s in scenes])
    rng = np.random.default_rng(5)
    rows = {}
    for noise in (0.0, 0.004):
        hands = _track(kp + rng.normal(scale=noise, size=kp.shape) if noise else kp)
        r = transfer(hands)
        b = transfer_baseline(hands)
        assert r.ok.mean() > 0.95
        pos, _ = pose_error(r.T_ce[r.ok], T[r.ok])
        bpos, _ = pose_error(b.T_ce[b.ok], T[b.ok])
        ax, bax = _axis_err_deg(r.T_ce[r.ok], T[r.ok]), _axis_err_deg(b.T_ce[b.ok], T[b.ok])
        rows[noise] = (np.median(pos), np.median(ax), np.median(bpos), np.median(bax))
        assert np.median(pos) < 0.01, rows  # within 1 cm median
        assert np.median(ax) < 10.0, rows  # approach within 10° median
        assert np.median(ax) < np.median(bax), rows  # better approach than the baseline
        # better position: the pads hold the object, the tip keypoints lie past them (a tip rule
        # puts the gripper several millimetres too deep)
        assert np.median(pos) < 0.6 * np.median(bpos), rows
        assert np.all(r.width[r.ok] >= 0) and np.all(r.width[r.ok] <= 0.1)
    # no systematic offset on exact keypoints (pad contacts + pad centres); without the smoothness
    # term, which lags a little on these 40-frame demos (fast motion per frame)
    r0 = transfer(_track(kp), TransferConfig(optimize=OptimizeConfig(smooth_weight=0.0)))
    pos0, _ = pose_error(r0.T_ce[r0.ok], T[r0.ok])
    assert np.median(pos0) < 0.0015, np.median(pos0)


def test_equivariance_under_rigid_motion(scenes):
    kp = scenes[1][0][::4]
    hands = _track(kp)
    cfg = TransferConfig(optimize=OptimizeConfig(smooth_weight=0.0))
    r0 = transfer(hands, cfg)
    rng = np.random.default_rng(2)
    for _ in range(2):
        M = make_T(random_rotation(rng), rng.normal(size=3))
        r1 = transfer(hands.rigidly_moved(M), cfg)
        assert np.array_equal(r0.ok, r1.ok)
        dt, dr = pose_error(M @ r0.T_ce[r0.ok], r1.T_ce[r1.ok])
        assert dt.max() < 2e-4 and np.degrees(dr.max()) < 0.05
        np.testing.assert_allclose(r0.width[r0.ok], r1.width[r1.ok], atol=2e-4)


def test_optimizer_lowers_the_energy_from_perturbed_starts(scenes):
    kp = scenes[0][0][10:14]
    one = transfer(_track(kp), TransferConfig(optimize=OptimizeConfig(steps=0, particles=1, smooth_weight=0)))
    many = transfer(_track(kp), TransferConfig(optimize=OptimizeConfig(smooth_weight=0)))
    assert np.all(many.residual <= one.residual + 1e-4)


def test_paper_setting_runs_and_agrees(scenes):
    kp = scenes[0][0]
    kp = kp[::8]
    fast = transfer(_track(kp))
    paper = transfer(_track(kp), TransferConfig(optimize=OptimizeConfig(particles=32, steps=300, smooth_weight=0)))
    dt, _ = pose_error(fast.T_ce, paper.T_ce)
    assert np.median(dt) < 0.005


# ----------------------------------------------------------------------------- bad input

def test_no_hand_and_too_open_are_marked_not_posed(scenes):
    kp = scenes[0][0][:10].copy()
    valid = np.ones(10, bool)
    kp[2] = np.nan  # no hand
    valid[5] = False  # hand flagged invalid by the estimator
    # frame 7: the index finger stretched far from the thumb: 16 cm apart
    d = kp[7, 8] - kp[7, 4]
    kp[7, 5:9] += d / np.linalg.norm(d) * (0.16 - np.linalg.norm(d))
    r = transfer(HandTrack(kp, "right", valid))
    assert r.status[2] == FrameStatus.NO_HAND.value and r.status[5] == FrameStatus.NO_HAND.value
    assert r.status[7] == FrameStatus.TOO_OPEN.value and "too open" in r.reason[7]
    for i in (2, 5, 7):
        assert not r.ok[i] and np.all(np.isnan(r.T_ce[i])) and np.isnan(r.width[i]) and r.reason[i]
    assert r.ok[[0, 1, 3, 4, 6, 8, 9]].all()
    b = transfer_baseline(HandTrack(kp, "right", valid))
    assert not b.ok[[2, 5, 7]].any()


def test_a_hand_the_depth_did_not_place_gives_no_gripper_pose(scenes, tmp_path):
    """understand's hands.npz says per frame whether the depth placed the hand (Eq. 1); a hand
    placed by the RGB estimate alone is 10-25 cm off in depth and must not become a gripper pose."""
    from pipeline.errors import DemoFormatError
    from pipeline.grasp import load_hands_npz

    kp = scenes[0][0][:6].copy()
    aligned = np.array([True, True, False, True, False, True])
    np.savez(tmp_path / "hands.npz", keypoints_3d=kp, side=np.full(6, "right"), valid=np.ones(6, bool),
             aligned=aligned)
    hands = load_hands_npz(tmp_path / "hands.npz")
    assert np.array_equal(hands.aligned, aligned)
    for r in (transfer(hands), transfer_baseline(hands)):
        assert list(r.status[[2, 4]]) == [FrameStatus.NOT_ALIGNED.value] * 2
        assert "not depth-aligned" in r.reason[2] and np.all(np.isnan(r.T_ce[[2, 4]]))
        assert r.ok[aligned].all() and not r.ok[~aligned].any()
    assert transfer(hands, TransferConfig(use_unaligned=True)).ok.all()
    np.savez(tmp_path / "bad.npz", keypoints_3d=kp, aligned=np.ones(4, bool))
    with pytest.raises(DemoFormatError, match="aligned: expected"):
        load_hands_npz(tmp_path / "bad.npz")


def test_events_from_aperture_and_meta(scenes):
    for kp, _, p in scenes:
        hm = hand_map(kp, "right")
        e = detect_events(hm.aperture)
        assert abs(e.grasp_frame - p.grasp_frame) <= 2 and abs(e.release_frame - p.release_frame) <= 2
        assert e.grasp_source == "aperture"
    e = detect_events(hm.aperture, meta_grasp=3, meta_release=30)
    assert (e.grasp_frame, e.release_frame, e.grasp_source) == (3, 30, "meta")
    assert detect_events(np.full(20, 0.05)).grasp_frame is None


# ----------------------------------------------------------------------------- real HaMeR hand

def test_real_hamer_hand_pads_on_fingertips_and_clear_of_palm(shared):
    from pipeline.grasp.hand_surface import _mesh_surface

    root = shared(*HAMER)
    hands = load_hamer_npz(root / "hamer_out" / "000135.npz", ply=root / "3dhand" / "000135.ply")
    assert hands.side[0] == "left"
    kp, v = hands.keypoints[0], hands.vertices[0]
    nrm, part, distal, _ = (a[0] for a in _mesh_surface(kp[None], v[None]))

    def pad(tip, other, label):  # fingertip pad: distal vertices near the tip facing the other finger
        u = kp[other] - v
        face = np.einsum("ni,ni->n", nrm, u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9)) > 0.3
        sel = (part == label) & distal & (np.linalg.norm(v - kp[tip], axis=1) < 0.015) & face
        assert sel.sum() >= 3
        return v[sel].mean(0)

    for use_mesh in (True, False):
        r = transfer(hands, TransferConfig(use_mesh=use_mesh))
        assert r.ok[0], r.reason
        T, w = r.T_ce[0], r.width[0]
        pad_thumb_side = T[:3, :3] @ [0, -w / 2, 0] + T[:3, 3]
        pad_finger_side = T[:3, :3] @ [0, w / 2, 0] + T[:3, 3]
        assert np.linalg.norm(pad_thumb_side - pad(4, 8, THUMB)) < 0.02
        assert np.linalg.norm(pad_finger_side - pad(8, 4, INDEX)) < 0.02
        # no palm vertex inside either finger, and the whole palm behind the pads (approach side clear)
        ve = (v - T[:3, 3]) @ T[:3, :3]
        in_finger = ((ve[:, 0] > -0.029) & (ve[:, 0] < 0.031) & (np.abs(ve[:, 1]) > w / 2)
                     & (np.abs(ve[:, 1]) < w / 2 + 0.0143) & (np.abs(ve[:, 2]) < 0.01315))
        assert not np.any(in_finger & (part == PALM))
        assert ve[part == PALM, 0].max() < -0.02


def test_hamer_translation_without_ply_projects_onto_the_hand(shared):
    root = shared(*HAMER)
    K = np.array([[574.0527954101562, 0, 319.5], [0, 574.0527954101562, 239.5], [0, 0, 1]])
    a = load_hamer_npz(root / "hamer_out" / "000135.npz", ply=root / "3dhand" / "000135.ply")
    b = load_hamer_npz(root / "hamer_out" / "000135.npz", K=K)

    def uv(h):
        p = h.keypoints[0]
        return p[:, :2] / p[:, 2:] * K[0, 0] + K[:2, 2]

    assert np.abs(uv(a) - uv(b)).max() < 5.0  # pixels
    np.testing.assert_allclose(a.keypoints[0] - a.keypoints[0, 0], b.keypoints[0] - b.keypoints[0, 0], atol=1e-9)


# ----------------------------------------------------------------------------- CLI and files

def test_cli_transfer_on_a_synthetic_scene(tmp_path):
    from pipeline.synth import SynthConfig, generate
    from server.cli import main

    scene = tmp_path / "scene"
    generate("box_on_plate", 0, scene, SynthConfig(frames=12, live_frames=1, check_reach=False))
    demo = scene / "demo"
    assert main(["transfer", str(demo)]) == 1  # no hands.npz yet: an error naming it
    png = tmp_path / "maps.png"
    assert main(["transfer", str(demo), "--hands-from-truth", str(scene / "truth"), "--plot-maps", str(png)]) == 0
    assert png.stat().st_size > 1000
    from pipeline.grasp import read_transfer

    out = read_transfer(demo)
    assert out["T_ce"].shape == (12, 4, 4) and out["ok"].any()
    meta = json.loads((demo / "meta.json").read_text())
    assert int(out["grasp_frame"]) == meta["grasp_frame"]  # the annotation wins


def test_cli_missing_hands_message(tmp_path, capsys):
    from pipeline.errors import DemoFormatError
    from pipeline.grasp import load_hands_npz

    with pytest.raises(DemoFormatError, match="hrt1 understand"):
        load_hands_npz(tmp_path / "out" / "hands.npz")


def test_hands_npz_roundtrip(tmp_path, scenes):
    from pipeline.grasp import load_hands_npz

    kp = scenes[0][0][:5].copy()
    kp[1] = np.nan
    np.savez(tmp_path / "hands.npz", keypoints_3d=kp, side=np.array(["right"] * 5), valid=np.isfinite(kp).all((1, 2)),
             confidence=np.ones(5))
    h = load_hands_npz(tmp_path / "hands.npz")
    r = transfer(h)
    assert r.status[1] == "no_hand" and r.ok[[0, 2, 3, 4]].all()
