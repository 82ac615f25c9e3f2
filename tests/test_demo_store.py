"""Demo store: layout, validation messages that name the file, atomic writes."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.demo_store import (
    DemoMeta, DemoWriter, assemble_demo, open_demo, validate_demo, write_json_atomic,
)
from pipeline.errors import DemoFormatError, InputError
from pipeline.geometry import make_T, rot_z

K = np.array([[574.05, 0, 319.5], [0, 574.05, 239.5], [0, 0, 1.0]])


def _frames(n=3, h=48, w=64, seed=0):
    rng = np.random.default_rng(seed)
    for i in range(n):
        rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        depth = rng.integers(400, 3000, (h, w)).astype(np.uint16)
        depth[:4] = 0
        yield rgb, depth, make_T(rot_z(0.1 * i), [0.1, 0.0, 1.1])


def _write(tmp_path, name="demo", n=3, **kw):
    meta = DemoMeta(task="move_box", objects={"manipulated": "box", "secondary": None},
                    grasp_frame=1, release_frame=n - 1)
    with DemoWriter(tmp_path / name, K, meta, rgb_format="png", **kw) as w:
        for i, (rgb, d, T) in enumerate(_frames(n)):
            w.add_frame(rgb, d, T)
            w.add_mask("box", i, d > 1500)
    return tmp_path / name


def test_round_trip_keeps_data(tmp_path):
    path = _write(tmp_path)
    demo = open_demo(path, check="full")
    assert demo.num_frames == 3 and demo.frame_ids == ["000000", "000001", "000002"]
    for i, (rgb, d, T) in enumerate(_frames(3)):
        np.testing.assert_array_equal(demo.rgb(i), rgb)
        np.testing.assert_array_equal(demo.depth_mm(i), d)
        np.testing.assert_allclose(demo.depth_m(i), d / 1000.0, rtol=1e-6)
        np.testing.assert_array_equal(demo.T_bc(i), T)
        np.testing.assert_array_equal(demo.mask("box", i), d > 1500)
    np.testing.assert_allclose(demo.K, K)
    assert demo.meta.task == "move_box" and demo.meta.manipulated == "box"
    assert demo.meta.grasp_frame == 1 and demo.meta.created
    assert demo.mask("plate", 0) is None and demo.mask_objects() == ["box"]


def test_jpeg_frames_are_close(tmp_path):
    with DemoWriter(tmp_path / "d", K, rgb_format="jpg") as w:
        rgb = np.full((48, 64, 3), (200, 80, 30), np.uint8)
        w.add_frame(rgb, np.full((48, 64), 900, np.uint16), np.eye(4))
    back = open_demo(tmp_path / "d").rgb(0)
    assert np.abs(back.astype(int) - rgb).max() <= 3  # RGB order kept (no BGR swap)


def test_refuses_to_overwrite_and_failed_write_keeps_old(tmp_path):
    path = _write(tmp_path)
    with pytest.raises(DemoFormatError, match="already exists"):
        DemoWriter(path, K)
    before = sorted(p.relative_to(path) for p in path.rglob("*"))
    with pytest.raises(RuntimeError):
        with DemoWriter(path, K, overwrite=True) as w:
            rgb, d, T = next(_frames(1, seed=5))
            w.add_frame(rgb, d, T)
            raise RuntimeError("crash mid-write")
    assert sorted(p.relative_to(path) for p in path.rglob("*")) == before
    np.testing.assert_array_equal(open_demo(path).rgb(0), next(_frames(1))[0])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no partial left


def test_overwrite_replaces_when_complete(tmp_path):
    path = _write(tmp_path)
    _write(tmp_path, n=2, overwrite=True)
    assert open_demo(path).num_frames == 2


def test_writer_rejects_bad_frames(tmp_path):
    with DemoWriter(tmp_path / "d", K) as w:
        rgb, d, T = next(_frames(1))
        with pytest.raises(DemoFormatError, match="uint16"):
            w.add_frame(rgb, d.astype(np.float32) / 1000, T)
        with pytest.raises(DemoFormatError, match="metres"):
            w.add_frame(rgb, np.full(d.shape, 2, np.uint16), T)
        T_bad = T.copy()
        T_bad[0, 0] = np.nan
        with pytest.raises(InputError, match="NaN"):
            w.add_frame(rgb, d, T_bad)
        T_bad = T.copy()
        T_bad[:3, :3] *= 1.1
        with pytest.raises(InputError, match="not a rigid"):
            w.add_frame(rgb, d, T_bad)
        w.add_frame(rgb, d, T)
    assert open_demo(tmp_path / "d").num_frames == 1


def _expect(path, match):
    with pytest.raises(DemoFormatError, match=match) as info:
        open_demo(path, check="full")
    return info.value


def test_missing_intrinsics_named(tmp_path):
    path = _write(tmp_path)
    (path / "cam_K.txt").unlink()
    err = _expect(path, "missing intrinsics")
    assert err.path == path / "cam_K.txt" and str(path / "cam_K.txt") in str(err)


def test_bad_intrinsics(tmp_path):
    path = _write(tmp_path)
    (path / "cam_K.txt").write_text("574 0 319\n0 574 239\n")
    _expect(path, "9 numbers")
    (path / "cam_K.txt").write_text("-574 0 319 0 574 239 0 0 1")
    _expect(path, "focal lengths")


def test_depth_in_metres_named(tmp_path):
    path = _write(tmp_path)
    p = path / "depth" / "000001.png"
    cv2.imwrite(str(p), np.full((48, 64), 2, np.uint16))
    err = _expect(path, "looks like metres")
    assert err.path == p


def test_depth_not_uint16_named(tmp_path):
    path = _write(tmp_path)
    p = path / "depth" / "000002.png"
    cv2.imwrite(str(p), np.full((48, 64), 200, np.uint8))
    assert _expect(path, "uint16").path == p


def test_frame_counts_differ(tmp_path):
    path = _write(tmp_path)
    (path / "pose" / "000001.npz").unlink()
    err = _expect(path, "frame counts differ")
    assert "000001" in str(err) and "pose/" in str(err)


def test_unreadable_image_named(tmp_path):
    path = _write(tmp_path)
    p = path / "rgb" / "000002.png"
    p.write_bytes(b"\x89PNG not really")
    assert _expect(path, "unreadable colour image").path == p


def test_nan_and_nonrigid_poses_named(tmp_path):
    path = _write(tmp_path)
    p = path / "pose" / "000000.npz"
    T = np.eye(4)
    T[1, 3] = np.nan
    np.savez(p, RT_camera=T)
    assert _expect(path, "NaN").path == p
    T = np.eye(4)
    T[:3, :3] = [[1, 0.2, 0], [0, 1, 0], [0, 0, 1]]
    np.savez(p, RT_camera=T)
    _expect(path, "not a rigid")
    np.savez(p, other=np.eye(4))
    _expect(path, "RT_camera")


def test_bad_meta_named(tmp_path):
    path = _write(tmp_path)
    (path / "meta.json").write_text("{not json")
    assert _expect(path, "not valid JSON").path == path / "meta.json"
    (path / "meta.json").write_text(json.dumps({"fps": -3}))
    _expect(path, "fps")
    (path / "meta.json").write_text(json.dumps({"grasp_frame": 7}))
    _expect(path, "grasp_frame")


def test_meta_keeps_unknown_keys(tmp_path):
    path = _write(tmp_path)
    d = json.loads((path / "meta.json").read_text())
    d["operator_note"] = "second take"
    (path / "meta.json").write_text(json.dumps(d))
    meta = open_demo(path).meta
    assert meta.to_dict()["operator_note"] == "second take"


def test_validate_collects_every_problem(tmp_path):
    path = _write(tmp_path)
    for fid in ("000000", "000002"):
        (path / "rgb" / f"{fid}.png").write_bytes(b"junk")
    problems = validate_demo(path)
    assert [p.path.name for p in problems] == ["000000.png", "000002.png"]
    assert validate_demo(_write(tmp_path, "ok")) == []


def test_result_dir_versioned_by_params(tmp_path):
    demo = open_demo(_write(tmp_path))
    a = demo.result_dir("transfer", {"steps": 300, "particles": 32})
    b = demo.result_dir("transfer", {"particles": 32, "steps": 300})
    c = demo.result_dir("transfer", {"steps": 100, "particles": 32})
    assert a == b != c
    assert json.loads((a / "params.json").read_text()) == {"steps": 300, "particles": 32}
    write_json_atomic(a / "result.json", {"x": np.arange(3)})
    assert json.loads((a / "result.json").read_text()) == {"x": [0, 1, 2]}
    assert not [p for p in a.iterdir() if p.name.startswith(".")]


def test_real_hrt1_frames_load(tmp_path, shared):
    """The two real frames from the HRT1 lab's Fetch, arranged in the layout, load and check."""
    base = shared("data", "hrt1-real-frames", "irvl_data")
    wb = base / "whiteboard-erase-000135"
    K_real = np.array([[574.0527954101562, 0, 319.5], [0, 574.0527954101562, 239.5], [0, 0, 1]])
    demo = assemble_demo(
        tmp_path / "real", [base / "000100.jpg", base / "000135.jpg"],
        [base / "000100.png", wb / "depth" / "000135.png"],
        [base / "000100.npz", wb / "pose" / "000135.npz"], K_real,
        mask_files={"eraser": [None, wb / "samv2_obj_masks" / "000135.png"]},
    )
    demo = open_demo(demo.root, check="full")
    assert demo.frame_ids == ["000100", "000135"]
    rgb = demo.rgb(1)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    d = demo.depth_m(0)
    assert 0.15 < np.mean(d == 0) < 0.25 and abs(d.max() - 4.329) < 1e-3  # 19% holes, max 4329 mm
    T_bc = demo.T_bc(0)
    assert 0.9 < T_bc[2, 3] < 1.6  # the head camera sits ~1.1 m above base_link
    assert demo.mask("eraser", 0) is None and 50 < demo.mask("eraser", 1).sum() < 200
