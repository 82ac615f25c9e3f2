"""Damped least-squares IK of the Fetch arm: reachability, failure, limits, trajectories."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.geometry import make_T, pose_error, rpy_to_rot
from pipeline.robot.ik import IKResult, solve_ik, solve_ik_trajectory
from pipeline.robot.model import FetchModel


@pytest.fixture(scope="module")
def robot() -> FetchModel:
    return FetchModel.default()


@pytest.fixture(scope="module")
def q_neutral(robot) -> np.ndarray:
    config = robot.neutral_config()
    return np.array([config[n] for n in robot.arm_joints])


def _random_arm(robot, rng):
    return rng.uniform(np.maximum(robot.arm_lower, -np.pi), np.minimum(robot.arm_upper, np.pi))


def _check_result(robot, res: IKResult, T_target, torso=None):
    assert np.all(res.q >= robot.arm_lower - 1e-12) and np.all(res.q <= robot.arm_upper + 1e-12)
    assert robot.torso_lower <= res.torso <= robot.torso_upper
    if torso is not None:
        assert res.torso == torso
    dt, dr = pose_error(robot.arm_fk(res.q, res.torso), T_target)
    assert dt == pytest.approx(res.pos_err, abs=1e-12)
    assert dr == pytest.approx(res.rot_err, abs=1e-9)
    if res.success:
        assert dt <= 1e-4 and dr <= 1e-3


def test_reaches_random_reachable_targets(robot, q_neutral):
    rng = np.random.default_rng(2024)
    n, ok, its = 100, 0, []
    for i in range(n):
        torso = float(rng.uniform(0.0, 0.386))
        T_target = robot.arm_fk(_random_arm(robot, rng), torso)
        res = solve_ik(robot, T_target, q_neutral, torso, restarts=3, rng=i)
        _check_result(robot, res, T_target, torso)
        ok += res.success
        its.append(res.iterations)
    print(f"\nIK success {ok}/{n} (neutral seed, <= 3 restarts), median {np.median(its):.0f} iterations")
    assert ok / n >= 0.93


def test_single_seed_success_rate_without_restarts(robot, q_neutral):
    rng = np.random.default_rng(99)
    n = 60
    ok = sum(solve_ik(robot, robot.arm_fk(_random_arm(robot, rng), 0.1), q_neutral, 0.1).success
             for _ in range(n))
    print(f"\nIK success without restarts: {ok}/{n}")
    assert ok / n >= 0.75


def test_target_3m_away_fails_cleanly(robot, q_neutral):
    T_target = make_T(np.eye(3), [3.0, 0.0, 1.0])
    res = solve_ik(robot, T_target, q_neutral, 0.0, restarts=2, rng=0)
    assert isinstance(res, IKResult)
    assert res.success is False
    assert res.pos_err > 1.5
    assert res.tries == 3
    _check_result(robot, res, T_target, 0.0)


def test_ik_with_torso(robot, q_neutral):
    rng = np.random.default_rng(5)
    n, ok = 30, 0
    for i in range(n):
        T_target = robot.arm_fk(_random_arm(robot, rng), float(rng.uniform(0, 0.386)))
        res = solve_ik(robot, T_target, q_neutral, 0.0, with_torso=True, restarts=3, rng=i)
        _check_result(robot, res, T_target)
        ok += res.success
    assert ok / n >= 0.9
    # a target only the torso can reach: above the arm's reach at torso 0
    T_high = robot.arm_fk(np.array([0.0, -0.5, 0.0, 0.3, 0.0, 0.2, 0.0]), 0.35)
    assert not solve_ik(robot, T_high, q_neutral, 0.0, restarts=3, rng=1).success
    res = solve_ik(robot, T_high, q_neutral, 0.0, with_torso=True, restarts=3, rng=1)
    assert res.success and res.torso > 0.2


def test_seed_at_solution_converges_immediately(robot):
    q = np.array([0.3, -0.2, 0.5, 1.2, -0.4, 0.8, 0.1])
    res = solve_ik(robot, robot.arm_fk(q, 0.1), q, 0.1)
    assert res.success and res.iterations == 0
    np.testing.assert_allclose(res.q, q)


def test_respects_joint_limits_when_target_needs_more(robot, q_neutral):
    # shoulder pan is limited to ±1.6056: a target behind the robot cannot be reached
    T_target = make_T(rpy_to_rot([0, 0, np.pi]), [-0.6, 0.0, 0.9])
    res = solve_ik(robot, T_target, q_neutral, 0.0, max_iters=100)
    _check_result(robot, res, T_target)
    assert abs(res.q[0]) <= 1.6056 + 1e-12


def test_trajectory_is_seeded_from_previous_waypoint(robot):
    q_a = np.array([0.2, -0.3, 0.4, 1.3, -0.2, 0.6, 0.3])
    q_b = np.array([-0.4, 0.2, 1.0, 0.9, 0.5, 1.1, -0.6])
    s = np.linspace(0.0, 1.0, 40)[:, None]
    q_path = (1 - s) * q_a + s * q_b
    T_seq = np.array([robot.arm_fk(q, 0.1) for q in q_path])
    out = solve_ik_trajectory(robot, T_seq, q_a, 0.1)
    assert out.q.shape == (40, 7) and out.success.shape == (40,)
    assert out.all_success, f"failed waypoints: {np.flatnonzero(~out.success)}"
    assert out.success_rate == 1.0
    steps = np.abs(np.diff(out.q, axis=0)).max()
    assert steps < 0.2, f"joint jump of {steps:.3f} rad between waypoints"
    # a 7-dof arm may drift along its self-motion: the pose is what must match, not q_b
    dt, dr = pose_error(robot.arm_fk(out.q[-1], 0.1), T_seq[-1])
    assert dt <= 1e-4 and dr <= 1e-3
    assert np.all(out.iterations <= 50)


def test_input_validation(robot, q_neutral):
    T = robot.arm_fk(q_neutral)
    with pytest.raises(InputError, match="q_arm"):
        solve_ik(robot, T, q_neutral[:6])
    with pytest.raises(InputError, match="T_be_target"):
        solve_ik(robot, np.eye(3), q_neutral)
    with pytest.raises(InputError, match="T_be_target"):
        solve_ik(robot, 2 * np.eye(4), q_neutral)
    with pytest.raises(InputError, match="torso"):
        solve_ik(robot, T, q_neutral, torso=1.0)
    with pytest.raises(InputError, match="T_be_seq"):
        solve_ik_trajectory(robot, T, q_neutral)
