"""The zenoh hands worker and its client backend, over a real zenoh session on loopback."""
from __future__ import annotations

import json
import time
import types

import numpy as np
import pytest

pytest.importorskip("zenoh")

from pipeline.errors import InputError  # noqa: E402
from pipeline.hands.remote import (HandsWorker, RemoteHands, RemoteHandsError, decode_hands,  # noqa: E402
                                   encode_hands, encode_request)
from robot_bridge.session import ZenohConfig, open_session  # noqa: E402
from robot_bridge.sim.process import free_port  # noqa: E402

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])


def _truth(F=3):
    """The parts of a synthetic scene's truth the oracle reads: a hand 0.6 m in front of the camera."""
    rng = np.random.default_rng(0)
    kp = np.array([0.0, 0.0, 0.6]) + rng.normal(0, 0.03, size=(F, 21, 3))
    return types.SimpleNamespace(demo={"hand_kp_c": kp, "hand_kp_visible": np.ones((F, 21), bool)},
                                 info={"hand_side": "right"})


@pytest.fixture()
def link():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    server = open_session(ZenohConfig(listen=(ep,)))
    client_cfg = ZenohConfig(connect=(ep,))
    yield server, client_cfg
    server.close()


def _first(client, *args, **kw):
    """The first answer, retried while the loopback link comes up (at most 5 s)."""
    t_end = time.monotonic() + 5
    while True:
        try:
            return client.estimate(*args, **kw)
        except RemoteHandsError as exc:
            if "no hands worker" not in str(exc) or time.monotonic() > t_end:
                raise


def test_codec_round_trip_keeps_the_contract():
    from pipeline.hands.oracle import OracleHands

    (h,) = OracleHands(_truth()).estimate_frame(1, K)
    h.vertices, h.faces = np.zeros((778, 3)), np.zeros((1538, 3), np.int64)
    (g,) = decode_hands(encode_hands([h], "oracle"))
    for name in ("keypoints_2d", "keypoints_3d", "vertices", "translation_before"):
        np.testing.assert_array_equal(getattr(g, name), getattr(h, name))
    assert g.faces.dtype == np.int64 and g.translation_after is None
    assert (g.side, g.score, g.notes) == (h.side, h.score, h.notes)
    with pytest.raises(InputError):
        encode_request(np.zeros((4, 4), np.uint8))
    with pytest.raises(RemoteHandsError, match="malformed"):
        decode_hands(b"garbage")


def test_worker_serves_the_oracle_over_zenoh(link):
    from pipeline.hands.oracle import OracleHands

    server, cfg = link
    orc = OracleHands(_truth())
    rgb = np.zeros((480, 640, 3), np.uint8)
    with HandsWorker(orc, server) as worker, RemoteHands(cfg, timeout_s=2.0) as client:
        (h,) = _first(client, rgb, K, frame=2)
        (want,) = orc.estimate_frame(2, K)
        np.testing.assert_allclose(h.keypoints_3d, want.keypoints_3d)
        np.testing.assert_allclose(h.keypoints_2d, want.keypoints_2d)
        assert h.side == "right" and h.source == "oracle"
        with pytest.raises(RemoteHandsError, match="frame index"):  # the worker's error, not a timeout
            client.estimate(rgb, K)
        assert worker.served == 1
        worker.close()
        t0 = time.monotonic()
        with pytest.raises(RemoteHandsError, match="no hands worker answered on hrt1/hands/estimate within 0.5 s"):
            client.timeout_s = 0.5
            client.estimate(rgb, K, frame=0)
        assert time.monotonic() - t0 < 3.0  # bounded


def test_worker_serves_mediapipe_no_hand_on_an_empty_image(link):
    pytest.importorskip("mediapipe")
    from pipeline.hands.mediapipe_backend import MediaPipeConfig, MediaPipeHands

    server, cfg = link
    with HandsWorker(MediaPipeHands(MediaPipeConfig(tiled=False)), server), RemoteHands(cfg, timeout_s=10.0) as client:
        assert _first(client, np.full((240, 320, 3), 128, np.uint8), K) == []
        client.reset()
        assert client.estimate(np.full((240, 320, 3), 128, np.uint8), None) == []


# ----------------------------------------------------------------------------- understand --hands remote

@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pipeline.synth import SynthConfig, generate

    out = tmp_path_factory.mktemp("remote") / "scene"
    generate("box_on_plate", 0, out, SynthConfig(frames=12, live_frames=2))
    return out


@pytest.fixture(scope="module")
def local_oracle(scene, tmp_path_factory):
    """hands.npz of the oracle run here, the reference a remote oracle must give."""
    import shutil

    from pipeline.demo_store import open_demo
    from pipeline.understand import UnderstandConfig, understand

    root = tmp_path_factory.mktemp("local") / "s"
    shutil.copytree(scene, root)
    understand(open_demo(root / "demo", check="structure"), UnderstandConfig(hands="oracle", objects="none"))
    with np.load(root / "demo" / "out" / "hands.npz") as d:
        return {k: d[k] for k in d.files}


def _copy(scene, tmp_path):
    import shutil

    shutil.copytree(scene, tmp_path / "s")
    return tmp_path / "s"


class _Recorder:
    """The oracle as a worker's estimator, noting what each request carried."""

    def __init__(self, truth, on_frame=None):
        from pipeline.hands.oracle import OracleHands

        self.orc, self.on_frame = OracleHands(truth), on_frame
        self.frames, self.depths, self.resets = [], [], 0

    def reset(self):
        self.resets += 1

    def __call__(self, rgb, K, depth=None, frame=None):
        self.frames.append(frame)
        self.depths.append(depth is not None and depth.shape == rgb.shape[:2])
        if self.on_frame:
            self.on_frame(frame)
        return self.orc.estimate_frame(frame, K)


def _assert_same_hands(got, want):
    for k in ("valid", "aligned", "side"):
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    for k in ("keypoints_3d", "keypoints_2d", "translation_after"):
        np.testing.assert_allclose(got[k], want[k], atol=1e-9, err_msg=k)  # NaN where no hand, on both


def test_understand_remote_oracle_gives_the_local_hands(scene, local_oracle, link, tmp_path, monkeypatch):
    import robot_bridge.session as rs
    from pipeline.demo_store import open_demo
    from pipeline.synth.truth import load_truth
    from pipeline.understand import UnderstandConfig, understand

    opened = []
    real_open = rs.open_session
    monkeypatch.setattr(rs, "open_session", lambda cfg: opened.append(real_open(cfg)) or opened[-1])
    server, cfg = link
    root = _copy(scene, tmp_path)
    truth, demo = load_truth(root), open_demo(root / "demo", check="structure")
    rec = _Recorder(truth)
    with HandsWorker(rec, server, prefix="gpu0/hands"):
        res = understand(demo, UnderstandConfig(hands="remote", objects="none", hands_connect=cfg.connect,
                                                hands_prefix="gpu0/hands", hands_timeout_s=5.0))
    assert res.errors == {} and res.hands is not None
    F = demo.num_frames
    assert rec.frames == list(range(F)) and all(rec.depths) and rec.resets == 1  # index, depth, a new video
    assert len(opened) == 1 and opened[0].is_closed()  # the client's session is not leaked
    with np.load(root / "demo" / "out" / "hands.npz") as d:
        got = {k: d[k] for k in d.files}
    _assert_same_hands(got, local_oracle)
    assert str(got["backend"]) == "remote"
    ok = got["valid"] & got["aligned"]
    assert ok.sum() >= F // 2
    err = np.linalg.norm(got["keypoints_3d"][ok] - truth.demo["hand_kp_c"][ok], axis=-1)
    assert np.median(err) <= 0.015


def test_understand_remote_without_worker_fails_fast_and_writes_the_masks(scene, tmp_path, capsys):
    from pipeline.demo_store import open_demo
    from server.cli import main

    root = _copy(scene, tmp_path)
    ep = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    t0 = time.monotonic()
    rc = main(["understand", str(root / "demo"), "--hands", "remote", "--connect", ep, "--hands-timeout", "0.5",
               "--prompts-from-truth", "--resegment", "--json"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "no hands worker answered on hrt1/hands/estimate within 0.5 s" in err and ep in err
    summary = json.loads((root / "demo" / "out" / "understand.json").read_text())
    assert summary["seconds"]["hands"] < 2.0  # one timeout, not one per frame
    assert ep in summary["errors"]["hands"] and summary["hands"] is None
    assert not (root / "demo" / "out" / "hands.npz").exists()  # no file that says "no hand anywhere"
    stopped = [m for m in summary["messages"] if m["stage"] == "hands" and m["frame"] is None]
    assert len(stopped) == 1 and "11 frames after it not estimated" in stopped[0]["message"]
    demo = open_demo(root / "demo", check="structure")
    for name in ("box", "plate"):  # the object stage ran and wrote its masks anyway
        assert summary["objects"][name]["backend"] == "classical"
        assert sum(demo.mask(name, i) is not None for i in range(demo.num_frames)) == demo.num_frames
    assert time.monotonic() - t0 < 60
    # an earlier run's hands.npz is kept, and the error says it is not this run's
    old = root / "demo" / "out" / "hands.npz"
    np.savez(old, keypoints_3d=np.zeros((demo.num_frames, 21, 3)))
    before = old.read_bytes()
    assert main(["understand", str(root / "demo"), "--hands", "remote", "--connect", ep, "--hands-timeout", "0.5",
                 "--objects", "none", "--json"]) == 1
    assert old.read_bytes() == before
    summary = json.loads((root / "demo" / "out" / "understand.json").read_text())
    assert "is an earlier run's hands" in summary["errors"]["hands"] and "kept" in summary["errors"]["hands"]
    assert "earlier run's hands" in capsys.readouterr().err


def test_understand_remote_keeps_frames_when_the_worker_errs_or_is_lost(scene, local_oracle, link, tmp_path):
    from pipeline.demo_store import open_demo
    from pipeline.synth.truth import load_truth
    from pipeline.understand import UnderstandConfig, understand

    def on_frame(i):
        if i == 1:
            raise InputError("frame 1 is bad")  # an error reply: the worker is alive
        if i >= 5:
            time.sleep(0.6)  # past the client's 0.4 s: lost from here on

    server, cfg = link
    root = _copy(scene, tmp_path)
    truth, demo = load_truth(root), open_demo(root / "demo", check="structure")
    with HandsWorker(_Recorder(truth, on_frame), server):
        t0 = time.monotonic()
        res = understand(demo, UnderstandConfig(hands="remote", objects="none", hands_connect=cfg.connect,
                                                hands_timeout_s=0.4, hands_max_misses=3))
        took = time.monotonic() - t0
    assert "3 frames in a row unanswered" in res.errors["hands"]
    by_frame = {f: [m["message"] for m in res.messages if m["frame"] == f and m["stage"] == "hands"] for f in range(12)}
    assert any("frame 1 is bad" in m for m in by_frame[1]) and not any("no hand found" in m for m in by_frame[1])
    assert all(any("did not answer within 0.4 s" in m for m in by_frame[f]) for f in (5, 6, 7))
    assert not any(by_frame[f] for f in range(8, 12))  # not asked
    with np.load(root / "demo" / "out" / "hands.npz") as d:  # what was answered is kept
        v, kp = d["valid"], d["keypoints_3d"]
    assert not v[[1] + list(range(5, 12))].any()
    keep = [0, 2, 3, 4]
    assert local_oracle["valid"][keep].all() and v[keep].all()
    err = np.linalg.norm(kp[keep] - truth.demo["hand_kp_c"][keep], axis=-1)
    assert np.median(err) <= 0.015
    assert took < 10  # three timeouts, not nine


def test_cli_serves_a_hands_worker_for_understand(scene, local_oracle, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from server.cli import main

    root = _copy(scene, tmp_path)
    ep = f"tcp/127.0.0.1:{free_port()}"
    repo = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": repo}
    for k in ("HRT1_ZENOH_CONNECT", "HRT1_ZENOH_LISTEN"):
        env.pop(k, None)
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from server.cli import main; sys.exit(main(sys.argv[1:]))",
                             "hands", "--serve", "--listen", ep, "--backend", "oracle", "--truth", str(root / "truth")],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env, cwd=repo)
    try:
        line = proc.stdout.readline()  # printed once it serves
        assert "oracle worker serving hrt1/hands/estimate" in line, line
        rc = main(["understand", str(root / "demo"), "--hands", "remote", "--connect", ep, "--hands-timeout", "5",
                   "--objects", "none", "--json"])
        assert rc == 0
        with np.load(root / "demo" / "out" / "hands.npz") as d:
            _assert_same_hands({k: d[k] for k in d.files}, local_oracle)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_console_understand_job_takes_the_remote_hands_parameters(scene, tmp_path):
    import shutil

    from pipeline.errors import HRT1Error
    from server.stages import JobContext, run_understand

    shutil.copytree(scene / "demo", tmp_path / "demos" / "d")
    ep = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    ctx = JobContext("j1", "understand", tmp_path, {"demo": "d"},
                     {"hands": "remote", "hands_connect": [ep], "hands_prefix": "gpu0/hands", "hands_timeout_s": 0.5,
                      "objects": "none"}, lambda f, m: None, lambda line: None)
    t0 = time.monotonic()
    with pytest.raises(HRT1Error, match=f"no hands worker answered on gpu0/hands/estimate within 0.5 s.*{ep}"):
        run_understand(ctx)
    assert time.monotonic() - t0 < 5
