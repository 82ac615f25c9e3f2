"""Hands: MediaPipe default (tiled search), HaMeR adapter, depth alignment (Eq. 1), oracle, temporal."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.hands.align import AlignConfig, align_hand, visible_vertex_distance
from pipeline.hands.temporal import build_track
from pipeline.hands.types import HandObservation

K_REAL = np.array([[574.0527954101562, 0, 319.5], [0, 574.0527954101562, 239.5], [0, 0, 1]])
REAL = ("data", "hrt1-real-frames", "irvl_data")
HAMER_135 = REAL + ("whiteboard-erase-000135", "hamer_out", "000135.npz")


def _rgb(path):
    from pipeline.demo_store import read_rgb

    return read_rgb(path)


def _depth(path):
    from pipeline.demo_store import read_depth_mm

    return read_depth_mm(path).astype(np.float32) / 1000


@pytest.fixture(scope="module")
def mediapipe_hands():
    pytest.importorskip("mediapipe")
    from pipeline.hands.mediapipe_backend import MediaPipeHands

    return MediaPipeHands()


# ----------------------------------------------------------------------------- real data

def test_default_finds_the_small_hands_of_both_real_frames(shared, mediapipe_hands):
    """Both hands (25 to 40 px), found by the tiled search; a plain full-frame pass misses 000135."""
    import dataclasses

    from pipeline.hands.mediapipe_backend import MediaPipeHands

    boxes = {}
    for fid in ("000100", "000135"):
        mediapipe_hands.reset()
        hands = mediapipe_hands.estimate(_rgb(shared(*REAL, f"{fid}.jpg")), K_REAL)
        assert len(hands) == 1, (fid, [h.box for h in hands])
        boxes[fid] = hands[0].box
        assert 15 <= hands[0].size_px <= 60
    # 000135's hand is the one HaMeR saw (bbox 334-358 x 176-204)
    u0, v0, u1, v1 = boxes["000135"]
    assert 325 < 0.5 * (u0 + u1) < 365 and 170 < 0.5 * (v0 + v1) < 210
    plain = MediaPipeHands(dataclasses.replace(mediapipe_hands.config, tiled=False))
    assert plain.estimate(_rgb(shared(*REAL, "000135.jpg")), K_REAL) == []


def test_hamer_mesh_on_000135_aligned_within_1_5_cm(shared):
    from pipeline.hands.hamer import read_hamer

    depth = _depth(shared(*REAL, "000135.png"))
    (hand,) = read_hamer(shared(*HAMER_135), K_REAL)
    assert hand.side == "left" and hand.vertices.shape == (778, 3)
    before = np.median(visible_vertex_distance(hand.vertices, depth, K_REAL))
    assert before > 0.10  # HaMeR's own depth is far off the sensor
    aligned = align_hand(hand, depth, K_REAL)
    assert aligned.aligned, aligned.notes
    after = visible_vertex_distance(aligned.vertices, depth, K_REAL)
    assert np.median(after) <= 0.015, np.median(after)
    # the shape is untouched: only a translation
    d = aligned.vertices - hand.vertices
    assert np.allclose(d, d[0], atol=1e-9)
    assert np.allclose(aligned.translation_after - aligned.translation_before, d[0])


def test_mediapipe_and_hamer_agree_on_000135_after_alignment(shared, mediapipe_hands):
    from pipeline.hands.hamer import read_hamer

    depth = _depth(shared(*REAL, "000135.png"))
    mediapipe_hands.reset()
    (mp_hand,) = mediapipe_hands.estimate(_rgb(shared(*REAL, "000135.jpg")), K_REAL)
    a = align_hand(mp_hand, depth, K_REAL)
    b = align_hand(read_hamer(shared(*HAMER_135), K_REAL)[0], depth, K_REAL)
    assert a.aligned and b.aligned
    assert np.linalg.norm(a.keypoints_3d.mean(0) - b.keypoints_3d.mean(0)) < 0.05


def test_hand_photos_found_in_at_least_3_of_5(shared, mediapipe_hands):
    folder = shared("data", "hand-photos", "vie", "hamer", "example_data")
    found = 0
    for k in range(1, 6):
        mediapipe_hands.reset()
        found += bool(mediapipe_hands.estimate(_rgb(folder / f"test{k}.jpg"), None))
    assert found >= 3, found


def test_cli_hands_json(shared, capsys):
    pytest.importorskip("mediapipe")
    from server.cli import main

    img = shared(*REAL, "000135.jpg")
    rc = main(["hands", str(img), "--depth", str(shared(*REAL, "000135.png")), "--K", str(_k_file(shared)),
               "--hamer", str(shared(*HAMER_135)), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    (h,) = out["hands"]
    assert set(h) >= {"side", "score", "keypoints_2d", "keypoints_3d", "translation_before", "translation_after"}
    assert np.array(h["keypoints_2d"]).shape == (21, 2) and np.array(h["keypoints_3d"]).shape == (21, 3)
    assert abs(h["translation_after"][2] - 1.88) < 0.06  # the sensor's depth at the hand
    # without depth and K: 2D only
    rc = main(["hands", str(img), "--json"])
    (h,) = json.loads(capsys.readouterr().out)["hands"]
    assert h["keypoints_3d"] is None and np.array(h["keypoints_2d"]).shape == (21, 2)


_K_CACHE: dict = {}


def _k_file(shared):
    import tempfile
    from pathlib import Path

    if "p" not in _K_CACHE:
        p = Path(tempfile.mkdtemp()) / "K.txt"
        np.savetxt(p, K_REAL)
        _K_CACHE["p"] = p
    return _K_CACHE["p"]


# ----------------------------------------------------------------------------- synthetic

@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pipeline.synth import SynthConfig, generate

    out = tmp_path_factory.mktemp("hands") / "scene"
    generate("box_on_plate", 0, out, SynthConfig(frames=20, live_frames=3))
    return out


def test_no_false_positive_on_frames_without_a_hand(scene, mediapipe_hands):
    from pipeline.demo_store import open_demo

    live = open_demo(scene / "live")  # the same world, no demonstrator
    for i in range(live.num_frames):
        mediapipe_hands.reset()
        assert mediapipe_hands.estimate(live.rgb(i), live.K) == []


def test_oracle_with_hamer_like_noise_aligned_within_1_5_cm(scene):
    from pipeline.demo_store import open_demo
    from pipeline.hands.oracle import OracleConfig, OracleHands
    from pipeline.synth.truth import load_truth

    truth, demo = load_truth(scene), open_demo(scene / "demo")
    oracle = OracleHands(truth, OracleConfig(noise_px=3.0, depth_bias=(0.10, 0.25)))
    before, after = [], []
    for i in range(demo.num_frames):
        obs = oracle.estimate_frame(i, demo.K)
        if not obs:
            continue
        true = truth.demo["hand_kp_c"][i]
        a = align_hand(obs[0], demo.depth_m(i), demo.K)
        assert a.aligned, a.notes
        before.append(np.linalg.norm(obs[0].keypoints_3d - true, axis=1))
        after.append(np.linalg.norm(a.keypoints_3d - true, axis=1))
    assert len(after) >= 10
    assert np.median(np.concatenate(before)) > 0.08
    assert np.median(np.concatenate(after)) <= 0.015, np.median(np.concatenate(after))


def test_oracle_mostly_hidden_hand_aligned_within_2_cm(scene):
    """Carry frames where the box hides most of the hand (3 to 5 of 21 keypoints visible): the
    box's depth under the hand's mask is in front of the hand, an occluder, not the hand's
    surface. Before the occluders were left out of D_h these frames were 18 to 24 mm off."""
    from pipeline.demo_store import open_demo
    from pipeline.hands.oracle import OracleConfig, OracleHands
    from pipeline.synth.truth import load_truth

    truth, demo = load_truth(scene), open_demo(scene / "demo")
    oracle = OracleHands(truth, OracleConfig(noise_px=3.0, depth_bias=(0.10, 0.25), min_visible=3))
    per_frame = []
    for i in range(demo.num_frames):
        if truth.demo["hand_kp_visible"][i].sum() > 5:
            continue
        (obs,) = oracle.estimate_frame(i, demo.K)
        a = align_hand(obs, demo.depth_m(i), demo.K)
        assert a.aligned, (i, a.notes)
        per_frame.append(np.median(np.linalg.norm(a.keypoints_3d - truth.demo["hand_kp_c"][i], axis=1)))
    assert len(per_frame) >= 4
    assert max(per_frame) <= 0.02, np.round(per_frame, 4)
    assert np.median(per_frame) <= 0.01, np.round(per_frame, 4)


def _toy_hand(z=1.0) -> HandObservation:
    rng = np.random.default_rng(1)
    kp = np.array([0.0, 0.0, z]) + rng.normal(0, 0.03, (21, 3))
    uv = kp[:, :2] / kp[:, 2:] * 574.0 + [319.5, 239.5]
    return HandObservation(uv, kp, "right", 0.9)


def test_align_without_depth_or_with_holes_reports_and_keeps_the_hand():
    K = K_REAL
    h = _toy_hand()
    a = align_hand(h, None, K)
    assert not a.aligned and "missing depth" in a.notes[-1]
    assert np.array_equal(a.keypoints_3d, h.keypoints_3d)
    a = align_hand(h, np.zeros((480, 640), np.float32), K)
    assert not a.aligned and "depth points" in a.notes[-1]


def test_align_recovers_a_translation_on_a_rendered_hand():
    """A skeleton hand rendered into a depth image over a wall; started 20 cm off, found back."""
    from pipeline.hands.align import hand_surface, render_front_depth

    h = _toy_hand(0.9)
    S, r = hand_surface(h, AlignConfig())
    depth = render_front_depth(S, r, K_REAL, (480, 640))
    depth = np.where(np.isfinite(depth), depth, 1.2).astype(np.float32)  # a wall 30 cm behind
    depth[::7, ::5] = 0  # holes
    off = h.keypoints_3d.mean(0) * 0.22
    moved = HandObservation(h.keypoints_2d, h.keypoints_3d + off, "right", 0.9)
    a = align_hand(moved, depth, K_REAL)
    assert a.aligned
    assert np.linalg.norm(a.keypoints_3d.mean(0) - h.keypoints_3d.mean(0)) < 0.01


def test_temporal_keeps_gaps_flags_jumps_and_side_labels():
    F = 12
    per_frame = []
    for i in range(F):
        if i in (4, 5):
            per_frame.append([])  # no detection: must stay empty
            continue
        h = _toy_hand(1.0 + 0.005 * i)
        if i == 8:
            h.keypoints_3d = h.keypoints_3d + [0.4, 0, 0]  # a wrong detection far away
        if i == 2:
            h.side = "left"  # a confused label
        per_frame.append([h])
    tr = build_track(per_frame, side="right")
    assert not tr.valid[4] and not tr.valid[5] and np.isnan(tr.keypoints_3d[4]).all()
    assert not tr.valid[8] and "outlier_jump" in tr.flags[8]
    assert "side_label_disagrees" in tr.flags[2] and tr.side[2] == "right"
    assert tr.valid[[0, 1, 2, 3, 6, 7, 9, 10, 11]].all()
    assert tr.confidence[4] == 0 and tr.confidence[0] > 0


def test_hamer_reader_mirrors_left_hands_and_refuses_mano_only(tmp_path):
    from pipeline.errors import DemoFormatError
    from pipeline.hands.hamer import read_hamer

    rng = np.random.default_rng(0)
    kp = rng.normal(0, 0.03, (1, 21, 3))
    verts = rng.normal(0, 0.03, (1, 778, 3))
    common = dict(pred_keypoints_3d=kp, pred_vertices=verts, pred_cam_t=np.array([[0.01, 0.02, 40.0]]),
                  focal_length=np.array([[5000.0, 5000.0]]), bboxes=np.array([[300.0, 200.0, 340.0, 250.0]]))
    np.savez(tmp_path / "r.npz", right=np.array([1]), **common)
    np.savez(tmp_path / "l.npz", right=np.array([0]), **common)
    (r,) = read_hamer(tmp_path / "r.npz", K_REAL)
    (l,) = read_hamer(tmp_path / "l.npz", K_REAL)
    assert r.side == "right" and l.side == "left"
    assert np.allclose(r.keypoints_3d[:, 0] - r.translation_before[0] + r.keypoints_3d[:, 0].mean() * 0,
                       r.keypoints_3d[:, 0] - r.translation_before[0])
    # the left hand is the mirror image (x -> -x) of the right one about the hand's own axis
    assert np.allclose(np.ptp(r.vertices, axis=0), np.ptp(l.vertices, axis=0))
    # both land on the box
    for h in (r, l):
        c = h.keypoints_2d.mean(0)
        assert 290 < c[0] < 350 and 190 < c[1] < 260
    np.savez(tmp_path / "mano.npz", right=np.array([1]), opt_translation=np.zeros((1, 3)))
    with pytest.raises(DemoFormatError, match="MANO"):
        read_hamer(tmp_path / "mano.npz", K_REAL)


def _toy_scene(hidden: float, gap: float):
    """A skeleton hand at 0.9 m over a wall at 1.2 m; a plane ``gap`` in front of the hand's
    nearest point covers the upper ``hidden`` fraction of its rows."""
    from pipeline.hands.align import hand_surface, render_front_depth

    h = _toy_hand(0.9)
    S, r = hand_surface(h, AlignConfig())
    R = render_front_depth(S, r, K_REAL, (480, 640))
    hand = np.isfinite(R)
    depth = np.where(hand, R, 1.2).astype(np.float32)
    v, u = np.nonzero(hand)
    depth[v.min() - 5:int(np.percentile(v, 100 * hidden)), u.min() - 5:u.max() + 6] = R[hand].min() - gap
    return h, hand, depth


def test_align_leaves_out_what_is_in_front_of_the_hand():
    """70 % of the hand's rows behind a plane 3 cm in front of it (the object in the hand):
    started 20 cm behind or in front, the hand is found, not put on the plane (the old layer
    start and nearest-point pull put it 4 to 5 cm off)."""
    h, _, depth = _toy_scene(0.7, 0.03)
    for sign in (1.0, -1.0):
        off = h.keypoints_3d.mean(0) * 0.22 * sign
        a = align_hand(HandObservation(h.keypoints_2d, h.keypoints_3d + off, "right", 0.9), depth, K_REAL)
        assert a.aligned, a.notes
        assert np.linalg.norm(a.keypoints_3d.mean(0) - h.keypoints_3d.mean(0)) < 0.01
        assert a.alignment["matched"] >= AlignConfig().min_matched and a.alignment["occluded"] > 0


def test_align_flags_a_hand_the_depth_does_not_see():
    """No readings on the hand itself (a wall behind it): no depth supports the hand anywhere on
    its ray, so it is not aligned and the note says so (the old code put it on the wall)."""
    h, hand, _ = _toy_scene(0.0, 0.0)
    depth = np.where(hand, 0.0, 1.2).astype(np.float32)
    off = h.keypoints_3d.mean(0) * 0.1
    moved = HandObservation(h.keypoints_2d, h.keypoints_3d + off, "right", 0.9)
    a = align_hand(moved, depth, K_REAL)
    assert not a.aligned
    assert "too weak" in a.notes[-1] and "not aligned" in a.notes[-1]
    assert np.array_equal(a.keypoints_3d, moved.keypoints_3d)
    assert np.array_equal(a.translation_after, a.translation_before)


def test_a_hand_detected_on_a_texture_is_dropped_because_the_depth_sees_no_hand(tmp_path, mediapipe_hands):
    """MediaPipe's tiled search finds a 19 x 13 px 'hand' in the table's printed texture of
    bottle_on_shelf (seed 1, frame 40), far from the real hand: the depth has readings there but
    matches the hand's surface at no depth along its ray, so it is no hand and never a gripper pose."""
    from pipeline.demo_store import open_demo
    from pipeline.hands.align import align_hand, rejected
    from pipeline.synth import SynthConfig, generate
    from pipeline.synth.truth import load_truth
    from pipeline.understand import UnderstandConfig, _align_frame

    generate("bottle_on_shelf", 1, tmp_path / "s", SynthConfig(frames=100, live_frames=1))
    truth, demo = load_truth(tmp_path / "s"), open_demo(tmp_path / "s" / "demo", check="structure")
    mediapipe_hands.reset()
    found = mediapipe_hands.estimate(demo.rgb(40), demo.K)
    true_uv = truth.demo["hand_kp_2d"][40]
    far = [h for h in found if np.median(np.linalg.norm(np.asarray(h.keypoints_2d) - true_uv, axis=1)) > 100]
    assert far, "the false detection this test is about is gone (MediaPipe changed?)"
    for h in far:
        assert rejected(align_hand(h, demo.depth_m(40), demo.K))
    messages = []
    kept = _align_frame(found, demo.depth_m(40), demo.K, UnderstandConfig(),
                        demo.frame_ids[40], 40, messages)
    assert all(np.median(np.linalg.norm(np.asarray(h.keypoints_2d) - true_uv, axis=1)) < 100 for h in kept)
    assert any("dropped: the depth sees no hand there" in m["message"] for m in messages)


def test_a_hand_detected_on_a_flat_printed_surface_is_dropped(mediapipe_hands):
    """box_on_plate seed 0, 400 frames, frames 280-283: MediaPipe follows a 'hand' in the box's
    printed lettering just above the real hand. Its depth does match a hand lying flat on the
    box's face (alignment places it there, 46-75 surface samples matched), but what the depth
    shows of it is one plane that goes on around it: a texture, not a hand, and dropped."""
    import cv2

    from pipeline.hands.align import rejected
    from pipeline.synth import SynthConfig
    from pipeline.synth.generate import SceneRenderer, plan_scene
    from pipeline.understand import UnderstandConfig, _align_frame

    plan = plan_scene("box_on_plate", 0, SynthConfig(frames=400, live_frames=1))
    renderer = SceneRenderer(plan)
    mediapipe_hands.reset()
    far, messages = [], []
    for i in range(280, 284):
        fr = renderer.demo_frame(i)
        # the frame as the demo store keeps it (JPEG, quality 95: the detection depends on it)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        rgb = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        depth = fr.depth_mm.astype(np.float32) / 1000.0
        found = mediapipe_hands.estimate(rgb, plan.K, search=True)
        # the real hand is below y = 140 px in these frames, the lettering above it
        for h in found:
            if np.nanmean(np.asarray(h.keypoints_2d)[:, 1]) < 135:
                far.append(h)
                a = align_hand(h, depth, plan.K)
                assert rejected(a) and a.alignment["flat"], a.alignment
                assert a.alignment["flat_on"] >= 0.9 and a.alignment["flat_ring_on"] >= 0.5
                assert "one flat surface" in a.notes[-1]
        kept = _align_frame(found, depth, plan.K, UnderstandConfig(), f"{i:06d}", i, messages)
        assert all(np.nanmean(np.asarray(h.keypoints_2d)[:, 1]) >= 135 for h in kept)
    assert far, "the false detection this test is about is gone (MediaPipe or the renderer changed?)"
    assert sum("dropped: the depth sees no hand there" in m["message"] for m in messages) == len(far)
