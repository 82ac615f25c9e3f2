"""``hrt1 align`` and ``hrt1 transfer-live`` on demo / live folders written from a synthetic scene,
and ``hrt1 bench align`` on one scene."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pipeline.geometry import invert, pose_error
from server.cli import main


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A short demo (24 frames, grasp at 12) and 5 live frames of box_on_plate seed 1 with the wide
    live placement, written in the demo layout with masks, plus the truth."""
    from pipeline.demo_store import DemoMeta, DemoWriter
    from pipeline.synth.generate import LivePlacement, SceneRenderer, SynthConfig, plan_scene

    root = tmp_path_factory.mktemp("align-cli")
    plan = plan_scene("box_on_plate", 1, SynthConfig(frames=100, check_reach=False, live_placement=LivePlacement()))
    r = SceneRenderer(plan)
    g = plan.grasp_frame
    demo_idx = list(np.linspace(0, g - 1, 12).round().astype(int)) + list(range(g, min(g + 12, 100)))
    names = plan.object_names
    T_cw_d, T_cw_l = invert(plan.robot["demo"]["T_wc"]), invert(plan.robot["live"]["T_wc"])
    meta = DemoMeta(task="box_on_plate", objects={"manipulated": "box", "secondary": "plate"}, grasp_frame=12,
                    release_frame=len(demo_idx) - 2)
    with DemoWriter(root / "demo", plan.K, meta) as w:
        for k, i in enumerate(demo_idx):
            fr = r.demo_frame(int(i))
            w.add_frame(fr.rgb, fr.depth_mm, plan.robot["demo"]["T_bc"])
            for n, name in enumerate(names):
                w.add_mask(name, k, fr.masks[n])
    with DemoWriter(root / "live", plan.K, None) as w:  # no meta.json in the live folder
        for k in range(5):
            fr = r.live_frame(k)
            w.add_frame(fr.rgb, fr.depth_mm, plan.robot["live"]["T_bc"])
            for n, name in enumerate(names):
                w.add_mask(name, k, fr.masks[n])
    truth = {name: (T_cw_l @ plan.T_wo_live[n]) @ invert(T_cw_d @ plan.T_wo_demo[0, n]) for n, name in enumerate(names)}
    T_ce = np.einsum("ij,fjk->fik", T_cw_d, plan.T_we[demo_idx])
    centre = {name: (T_cw_d @ plan.T_wo_demo[0, n])[:3, 3] for n, name in enumerate(names)}
    return {"root": root, "truth": truth, "T_ce": T_ce, "T_bc_live": plan.robot["live"]["T_bc"], "centre": centre}


def _err_at(T, T_true, c):
    return (np.linalg.norm((T[:3, :3] @ c + T[:3, 3]) - (T_true[:3, :3] @ c + T_true[:3, 3])),
            np.degrees(pose_error(T, T_true)[1]))


def test_align_json_matches_truth(folders, capsys):
    root = folders["root"]
    rc = main(["align", str(root / "demo"), str(root / "live"), "--object", "manipulated", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert {"object", "T_delta", "score", "flagged", "time_s"} <= set(out)
    assert out["object"] == "box" and out["live_frames"] == [0, 1, 2, 3, 4]
    assert len(out["demo_frames"]) == 10 and max(out["demo_frames"]) < 12  # M frames before the grasp
    dt, dr = _err_at(np.array(out["T_delta"]), folders["truth"]["box"], folders["centre"]["box"])
    assert dr < 2.0 and dt < 0.01 and not out["flagged"] and 0.0 <= out["score"] <= 1.0


def test_align_without_meta_and_explicit_frames(folders, tmp_path, capsys):
    demo = tmp_path / "demo-no-meta"
    shutil.copytree(folders["root"] / "demo", demo)
    (demo / "meta.json").unlink()
    rc = main(["align", str(demo), str(folders["root"] / "live"), "--object", "plate", "--demo-frames", "0-5",
               "--live-frames", "0,2", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["demo_frames"] == [0, 1, 2, 3, 4, 5] and out["live_frames"] == [0, 2]
    dt, dr = _err_at(np.array(out["T_delta"]), folders["truth"]["plate"], folders["centre"]["plate"])
    assert dr < 2.0 and dt < 0.01


def test_align_errors_name_the_object_and_the_problem(folders, tmp_path, capsys):
    root = folders["root"]
    rc = main(["align", str(root / "demo"), str(root / "live"), "--object", "mug", "--json"])
    cap = capsys.readouterr()
    assert rc == 1 and "mug" in cap.err and "out/masks/mug" in cap.err
    assert json.loads(cap.out)["reason"] == "bad_input"
    # the box's masks cleared in the live folder: not visible
    live = tmp_path / "live-empty"
    shutil.copytree(root / "live", live)
    import cv2

    for p in (live / "out" / "masks" / "box").iterdir():
        cv2.imwrite(str(p), np.zeros((480, 640), np.uint8))
    rc = main(["align", str(root / "demo"), str(live), "--object", "box", "--json"])
    cap = capsys.readouterr()
    assert rc == 1 and json.loads(cap.out)["reason"] == "not_visible" and "'box'" in cap.err
    # a mask of the wrong size
    cv2.imwrite(str(live / "out" / "masks" / "box" / "000000.png"), np.full((240, 320), 255, np.uint8))
    rc = main(["align", str(root / "demo"), str(live), "--object", "box"])
    assert rc == 1 and "differs" in capsys.readouterr().err


def _write_transfer(demo, T_ce, grasp, release):
    d = demo / "out" / "transfer" / "test"
    d.mkdir(parents=True)
    F = len(T_ce)
    np.savez(d / "transfer.npz", T_ce=T_ce, width=np.full(F, 0.06), ok=np.ones(F, bool),
             grasp_frame=np.int64(grasp), release_frame=np.int64(release))
    (demo / "out" / "transfer" / "latest.json").write_text(json.dumps({"dir": "test"}))


def test_transfer_live_writes_a_plan_request(folders, tmp_path, capsys):
    from pipeline.planning.reference import PlanRequest

    demo = tmp_path / "demo"
    shutil.copytree(folders["root"] / "demo", demo)
    F = len(folders["T_ce"])
    _write_transfer(demo, folders["T_ce"], 12, F - 2)
    ref = tmp_path / "REF.npz"
    rc = main(["transfer-live", str(demo), str(folders["root"] / "live"), "--out", str(ref), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and summary["mode"] == "dual" and summary["grasp_index"] == 0
    req = PlanRequest.from_npz(ref)
    assert req.grasp_index == 0 and req.release_index == F - 2 - 12 and len(req.T_be) == F - 12
    # the first pose is the grasp pose moved with the box, the last follows the plate
    T_bc = folders["T_bc_live"]
    want0 = T_bc @ folders["truth"]["box"] @ folders["T_ce"][12]
    want1 = T_bc @ folders["truth"]["plate"] @ folders["T_ce"][-1]
    dt0, dr0 = pose_error(req.T_be[0], want0)
    dt1, dr1 = pose_error(req.T_be[-1], want1)
    assert dt0 < 0.015 and np.degrees(dr0) < 2.0
    assert dt1 < 0.015 and np.degrees(dr1) < 2.0
    assert (tmp_path / "REF.json").is_file()


def test_transfer_live_writes_nothing_when_a_pose_fails(folders, tmp_path, capsys):
    import cv2

    demo = tmp_path / "demo"
    shutil.copytree(folders["root"] / "demo", demo)
    _write_transfer(demo, folders["T_ce"], 12, len(folders["T_ce"]) - 2)
    live = tmp_path / "live"
    shutil.copytree(folders["root"] / "live", live)
    for p in (live / "out" / "masks" / "plate").iterdir():
        cv2.imwrite(str(p), np.zeros((480, 640), np.uint8))
    ref = tmp_path / "REF.npz"
    rc = main(["transfer-live", str(demo), str(live), "--out", str(ref)])
    err = capsys.readouterr().err
    assert rc == 1 and not ref.exists() and "'plate'" in err and "no trajectory" in err


def test_bench_align_rows(capsys):
    rc = main(["bench", "align", "--tasks", "move_box", "--seeds", "1", "--seed0", "1", "--json"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    case, summary = rows[0], rows[-1]
    assert {"case", "rot_err_deg", "trans_err_m", "score", "flagged", "time_s"} <= set(case)
    assert summary["bench"] == "align" and summary["cases"] == 1 and "pass" in summary
    assert case["rot_err_deg"] < 5.0 and case["trans_err_m"] < 0.02
    assert rc in (0, 1)
