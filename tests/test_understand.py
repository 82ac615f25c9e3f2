"""The understand stage and its CLI: hands.npz in the contract the grasp transfer reads, masks, messages."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pipeline.synth import SynthConfig, generate

    out = tmp_path_factory.mktemp("understand") / "scene"
    generate("box_on_plate", 0, out, SynthConfig(frames=20, live_frames=2))
    return out


def test_understand_oracle_hands_classical_objects_writes_the_contract(scene, tmp_path):
    from pipeline.demo_store import open_demo
    from pipeline.grasp.io import load_hands_npz
    from pipeline.objects import Prompt, iou, mask_box
    from pipeline.synth.truth import load_truth
    from pipeline.understand import UnderstandConfig, understand

    shutil.copytree(scene, tmp_path / "s")
    root = tmp_path / "s"
    import cv2

    cv2.imwrite(str(root / "demo" / "depth" / "000003.png"), np.zeros((480, 640), np.uint16))  # no readings
    (root / "demo" / "depth" / "000004.png").write_bytes(b"not a png")  # unreadable
    truth, demo = load_truth(root), open_demo(root / "demo", check="structure")
    prompts = {n: Prompt(box=mask_box(truth.mask("demo", 0, n))) for n in truth.object_names}
    prompts["ghost"] = Prompt(box=(700, 500, 720, 520))  # outside the 640x480 image
    res = understand(demo, UnderstandConfig(hands="oracle", objects="classical"), prompts)

    with np.load(root / "demo" / "out" / "hands.npz") as d:
        F = demo.num_frames
        assert d["keypoints_3d"].shape == (F, 21, 3) and d["keypoints_3d"].dtype == np.float64
        assert d["keypoints_2d"].shape == (F, 21, 2)
        assert d["side"].shape == (F,) and d["side"].dtype.kind == "U"
        for k in ("confidence", "valid", "translation_before", "translation_after"):
            assert d[k].shape[0] == F
        valid = d["valid"]
        assert np.isnan(d["keypoints_3d"][~valid]).all()
        assert np.isfinite(d["keypoints_3d"][valid]).all()
        assert set(d["side"][valid]) == {"right"}
    track = load_hands_npz(root / "demo" / "out" / "hands.npz")  # the grasp transfer's reader
    assert track.num_frames == demo.num_frames and track.valid.sum() >= 10
    with np.load(root / "demo" / "out" / "hands.npz") as d:
        ok = d["valid"] & d["aligned"]
        assert not d["aligned"][[3, 4]].any()  # no depth there
    err = np.linalg.norm(track.keypoints[ok] - truth.demo["hand_kp_c"][ok], axis=-1)
    assert np.median(err) <= 0.015
    # masks where Demo.mask reads them
    for n in truth.object_names:
        ious = [iou(demo.mask(n, i), truth.mask("demo", i, n)) for i in range(F) if demo.mask(n, i) is not None]
        assert len(ious) == F and np.mean(ious[:3]) > 0.8  # accuracy over a whole video: test_objects
    # per-frame messages, and the other frames are fine
    for f in (3, 4):
        assert any("missing depth" in m["message"] for m in res.messages if m["frame"] == f), f
    assert any("outside" in m["message"] for m in res.messages if m["stage"] == "objects:ghost")
    summary = json.loads((root / "demo" / "out" / "understand.json").read_text())
    assert summary["frames"] == F and "hands" in summary["seconds"]


def test_cli_understand_mediapipe_reports_no_hand_per_frame(scene, tmp_path, capsys):
    pytest.importorskip("mediapipe")
    from server.cli import main

    shutil.copytree(scene / "live", tmp_path / "live")  # frames without a hand
    rc = main(["understand", str(tmp_path / "live"), "--objects", "none", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["hands"]["valid_frames"] == 0
    assert sum(m["message"] == "no hand found" for m in out["messages"]) == out["frames"]
    with np.load(tmp_path / "live" / "out" / "hands.npz") as d:
        assert not d["valid"].any() and np.isnan(d["keypoints_3d"]).all()


def test_cli_understand_bad_backend_is_an_error(scene, capsys):
    from server.cli import main

    with pytest.raises(SystemExit):
        main(["understand", str(scene / "demo"), "--hands", "nope"])
