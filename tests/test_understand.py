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
    gt_before = {n: sorted(p.name for p in demo.mask_dir(n).iterdir()) for n in truth.object_names}
    res = understand(demo, UnderstandConfig(hands="oracle", objects="classical", resegment=True), prompts)
    for n in truth.object_names:  # the synthetic truth masks that were there are kept, whole
        (prev,) = (root / "demo" / "out" / "masks.prev" / n).iterdir()
        assert sorted(p.name for p in prev.iterdir()) == gt_before[n]
        assert res.written[f"masks_prev:{n}"] == str(prev)
        assert np.array_equal(cv2.imread(str(prev / "000007.png"), cv2.IMREAD_GRAYSCALE) > 0, truth.mask("demo", 7, n))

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


def test_given_masks_are_used_and_never_overwritten(scene, tmp_path, capsys):
    """Masks already in out/masks/<object>/ (here the synthetic truth) are that object's masks."""
    import hashlib

    from pipeline.demo_store import open_demo
    from pipeline.objects import Prompt, iou, mask_box
    from pipeline.synth.truth import load_truth
    from pipeline.understand import UnderstandConfig, understand
    from server.cli import main

    shutil.copytree(scene, tmp_path / "s")
    root = tmp_path / "s"
    truth, demo = load_truth(root), open_demo(root / "demo", check="structure")
    box, plate = truth.object_names  # manipulated first
    shutil.rmtree(demo.mask_dir(plate))  # the plate has no masks: it is segmented
    (demo.mask_dir(box) / "000002.png").unlink()  # a gap in the given masks stays a gap

    def digest():
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(demo.mask_dir(box).iterdir())}

    before = digest()
    prompts = {n: Prompt(box=mask_box(truth.mask("demo", 0, n))) for n in (box, plate)}
    res = understand(demo, UnderstandConfig(hands="none", objects="classical"), prompts, frames=range(5))
    assert digest() == before
    assert not (root / "demo" / "out" / "masks.prev").exists()
    tb, tp = res.objects
    assert (tb.name, tb.backend, tp.name, tp.backend) == (box, "given", plate, "classical")
    assert tb.masks[2] is None and all(np.array_equal(tb.masks[i], truth.mask("demo", i, box)) for i in (0, 1, 3))
    assert any("using the given masks" in m["message"] for m in res.messages if m["stage"] == f"objects:{box}")
    for i in range(5):  # the plate never takes the given box's pixels
        assert not (tp.masks[i] & truth.mask("demo", i, box)).any()
        assert iou(demo.mask(plate, i), truth.mask("demo", i, plate)) > 0.7
    summary = json.loads((root / "demo" / "out" / "understand.json").read_text())
    assert summary["objects"][box]["backend"] == "given"

    # the CLI without --resegment: the same, nothing moved; every object given -> nothing segmented
    rc = main(["understand", str(root / "demo"), "--hands", "none", "--prompts-from-truth"])
    assert rc == 0 and "given masks, not segmented" in capsys.readouterr().out
    assert digest() == before and not (root / "demo" / "out" / "masks.prev").exists()
