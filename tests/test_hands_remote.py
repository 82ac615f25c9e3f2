"""The zenoh hands worker and its client backend, over a real zenoh session on loopback."""
from __future__ import annotations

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
