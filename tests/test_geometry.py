"""SE(3)/SO(3) helpers: round trips, identities and invariances (Hypothesis), against scipy."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from pipeline import geometry as g
from pipeline.errors import InputError

seeds = st.integers(0, 2**32 - 1)


def _T(seed):
    rng = np.random.default_rng(seed)
    return g.make_T(g.random_rotation(rng), rng.normal(size=3))


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_invert_and_compose(seed):
    T = _T(seed)
    np.testing.assert_allclose(g.compose(T, g.invert(T)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(g.invert(T), np.linalg.inv(T), atol=1e-12)
    A, B = _T(seed + 1), _T(seed + 2)
    np.testing.assert_allclose(g.invert(A @ B), g.invert(B) @ g.invert(A), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_quaternion_orders_match_scipy(seed):
    R = _T(seed)[:3, :3]
    q_xyzw = Rotation.from_matrix(R).as_quat()
    q_xyzw *= np.sign(q_xyzw[3]) or 1.0
    np.testing.assert_allclose(g.rot_to_quat(R, "xyzw"), q_xyzw, atol=1e-12)
    np.testing.assert_allclose(g.rot_to_quat(R, "wxyz"), np.roll(q_xyzw, 1), atol=1e-12)
    np.testing.assert_allclose(g.quat_to_rot(q_xyzw, "xyzw"), R, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_rot(np.roll(q_xyzw, 1), "wxyz"), R, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_exp_log_and_angle(seed):
    R = _T(seed)[:3, :3]
    w = g.so3_log(R)
    np.testing.assert_allclose(g.so3_exp(w), R, atol=1e-10)
    np.testing.assert_allclose(w, Rotation.from_matrix(R).as_rotvec(), atol=1e-9)
    assert abs(g.rotation_angle(R) - np.linalg.norm(w)) < 1e-10


def test_log_near_pi_and_identity():
    for axis in np.eye(3):
        R = g.so3_exp(axis * (np.pi - 1e-9))
        assert abs(np.linalg.norm(g.so3_log(R)) - np.pi) < 1e-6
    np.testing.assert_allclose(g.so3_log(np.eye(3)), 0, atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(seeds, st.floats(0, 1))
def test_slerp_matches_scipy_and_uses_one_weight(seed, s):
    A, B = _T(seed), _T(seed + 7)
    T = g.slerp_T(A, B, s)
    ref = Slerp([0, 1], Rotation.from_matrix([A[:3, :3], B[:3, :3]]))([s]).as_matrix()[0]
    np.testing.assert_allclose(T[:3, :3], ref, atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], (1 - s) * A[:3, 3] + s * B[:3, 3], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_pose_error_is_invariant_under_rigid_motion(seed):
    A, B, M = _T(seed), _T(seed + 3), _T(seed + 5)
    dt, dr = g.pose_error(A, B)
    dt2, dr2 = g.pose_error(M @ A, M @ B)
    # translation error is invariant under a common left motion, rotation under any
    assert abs(dr - dr2) < 1e-9 and abs(dt - dt2) < 1e-9


def test_rpy_round_trip_and_urdf_convention():
    rpy = np.array([0.3, -0.4, 1.2])
    R = g.rpy_to_rot(rpy)
    np.testing.assert_allclose(R, Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g.rot_to_rpy(R), rpy, atol=1e-12)


def test_check_rigid_names_problem():
    T = np.eye(4)
    assert g.check_rigid(T) is not None
    bad = T.copy()
    bad[0, 3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        g.check_rigid(bad, "T_bc")
    bad = T.copy()
    bad[:3, :3] *= 2
    with pytest.raises(InputError, match="T_ce: not a rigid"):
        g.check_rigid(bad, "T_ce")
    with pytest.raises(InputError, match=r"shape \(..., 4, 4\)"):
        g.check_rigid(np.eye(3))
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(InputError, match="det R"):
        g.check_rigid(mirror)


def test_batch_shapes():
    rng = np.random.default_rng(0)
    Ts = g.make_T(g.random_rotation(rng, 5), rng.normal(size=(5, 3)))
    assert g.invert(Ts).shape == (5, 4, 4)
    assert g.rot_to_quat(Ts[:, :3, :3], "wxyz").shape == (5, 4)
    dt, dr = g.pose_error(Ts, Ts)
    assert dt.shape == dr.shape == (5,) and np.all(dr < 1e-7)


def test_look_at_points_optical_axis():
    T_wc = g.look_at([0, 0, 1.0], [1.0, 0, 1.0])
    np.testing.assert_allclose(T_wc[:3, 2], [1, 0, 0], atol=1e-12)  # z forward
    np.testing.assert_allclose(T_wc[:3, 1], [0, 0, -1], atol=1e-12)  # y down
