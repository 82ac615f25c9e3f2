"""The external-estimator protocol over real zenoh sessions on loopback: a worker process
(``hrt1 align --serve``) runs the default estimator; RemoteEstimator sends it the frames."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from pipeline.align import AlignmentError, FailureReason, PoseEstimator, relative_pose
from pipeline.align.worker import (
    DEFAULT_KEY,
    RemoteEstimator,
    decode_reply,
    decode_request,
    encode_reply,
    encode_request,
)
from pipeline.geometry import pose_error

zenoh = pytest.importorskip("zenoh")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def inputs():
    from server.cli.bench_align import scene_cases

    cases = {obj: (inp, truth) for _c, obj, inp, truth in scene_cases("move_box", 1, 10, 5)}
    return cases["box"]


def test_codec_round_trip_is_lossless_at_millimetres(inputs):
    inp, _ = inputs
    req = decode_request(encode_request(inp["demo_frames"], inp["demo_masks"], inp["live_frames"],
                                        inp["live_masks"], inp["K"]))
    assert len(req["demo_frames"]) == len(inp["demo_frames"]) and req["K_live"] is None
    for a, b, ma, mb in zip(inp["demo_frames"], req["demo_frames"], inp["demo_masks"], req["demo_masks"]):
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(ma, mb)
        assert np.abs(a.depth_m - b.depth_m).max() < 0.0006
    err = AlignmentError(FailureReason.NOT_VISIBLE, "gone")
    with pytest.raises(AlignmentError) as e:
        decode_reply(encode_reply(err))
    assert e.value.reason is FailureReason.NOT_VISIBLE
    with pytest.raises(AlignmentError, match="unreadable"):
        decode_request(b"not an npz")


@pytest.fixture(scope="module")
def worker():
    """``hrt1 align --serve`` in its own process, listening on a free loopback port."""
    from robot_bridge.session import ZenohConfig, open_session

    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("HRT1_ZENOH")}
    cmd = [sys.executable, "-c", "import sys; from server.cli import main; sys.exit(main(sys.argv[1:]))",
           "align", "--serve", "--listen", endpoint]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        line = proc.stdout.readline()  # printed once the queryable is declared
        assert "serving" in line, line
        session = open_session(ZenohConfig(connect=(endpoint,)))
        try:
            # wait until the worker answers (a malformed request gets an error reply at once)
            for _ in range(30):
                if any(r.ok is not None for r in session.get(DEFAULT_KEY, payload=b"ping", timeout=1.0)):
                    break
            else:
                pytest.fail("the worker did not answer within 30 s")
            yield session
        finally:
            session.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:  # pragma: no cover
            proc.kill()


def test_remote_estimator_round_trip_equals_local(worker, inputs):
    inp, _truth = inputs
    remote = RemoteEstimator(worker, timeout=60.0)
    assert isinstance(remote, PoseEstimator)
    t0 = time.perf_counter()
    res = remote.estimate(inp["demo_frames"], inp["demo_masks"], inp["live_frames"], inp["live_masks"], inp["K"])
    assert time.perf_counter() - t0 < 60.0
    local = relative_pose(inp["demo_frames"], inp["demo_masks"], inp["live_frames"], inp["live_masks"], inp["K"])
    dt, dr = pose_error(res.T_delta, local.T_delta)
    assert np.degrees(dr) < 0.5 and dt < 0.01
    assert abs(res.score - local.score) < 0.1 and res.estimator == "remote:features"
    assert "remote_time_s" in res.stats
    # a failure in the worker comes back as the same per-object error
    empty = [np.zeros_like(m) for m in inp["live_masks"]]
    t1 = time.perf_counter()
    with pytest.raises(AlignmentError) as e:
        remote.estimate(inp["demo_frames"], inp["demo_masks"], inp["live_frames"], empty, inp["K"])
    assert e.value.reason is FailureReason.NOT_VISIBLE
    assert time.perf_counter() - t1 < 30.0  # answered, not timed out


def test_no_worker_is_a_bounded_clear_error(worker, inputs):
    inp, _ = inputs
    remote = RemoteEstimator(worker, key="hrt1/align/nobody-serves-this", timeout=1.0)
    t0 = time.perf_counter()
    with pytest.raises(AlignmentError) as e:
        remote.estimate(inp["demo_frames"][:1], inp["demo_masks"][:1], inp["live_frames"][:1], inp["live_masks"][:1],
                        inp["K"])
    assert e.value.reason is FailureReason.ESTIMATOR and "no answer" in str(e.value)
    assert time.perf_counter() - t0 < 10.0
