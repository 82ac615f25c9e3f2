"""Planning: a live reference as ``hrt1 transfer-live`` writes it (sparse rows, no torso_lift).

The regression of the synthetic box_on_plate chain (seed 3): 32 rows over demo frames 36-99
with gaps of 11 and 18 frames (the hand pose failed there), a top-down grasp at ~0.85 m, the
robot at torso 0.314 m. Planned on row numbers as time and at torso 0, 13 of 32 poses were
dropped as outliers and Stage II reported a self-collision.
"""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.geometry import make_T
from pipeline.planning import PlanRequest, plan, planning_robot, refine_reference
from pipeline.planning.reference import torso_from_camera
from pipeline.planning.synthetic import min_jerk

FRAMES = np.array(list(range(36, 53)) + [63] + list(range(65, 69)) + [73] + list(range(91, 100)))
TORSO = 0.3141725
GRASP_ROW, RELEASE_ROW = 0, 22  # frame 36, and frame 73 (the last row before the release at 80)


def _phase(f, a, b):
    return min_jerk(np.clip((f - a) / (b - a), 0.0, 1.0))


def _live_reference() -> np.ndarray:
    """Top-down (gripper x along −z) pick and place: lift 6 cm (frames 36-46), carry 23 cm
    sideways (46-67), lower 2 cm (67-80), retreat 10 cm up (80-99), on the demo frame time."""
    f = FRAMES.astype(np.float64)
    p = np.zeros((len(f), 3))
    p[:, 0] = 0.70
    p[:, 1] = -0.20 + 0.23 * _phase(f, 46, 67)
    p[:, 2] = 0.80 + 0.06 * _phase(f, 36, 46) - 0.02 * _phase(f, 67, 80) + 0.10 * _phase(f, 80, 99)
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # x_e = −z_b
    return np.stack([make_T(R, q) for q in p])


@pytest.fixture(scope="module")
def ref_npz(tmp_path_factory):
    from pipeline.robot.model import FetchModel

    T_be = _live_reference()
    T_bc = FetchModel.default().camera_pose(TORSO, -0.12, 0.72)
    T_ce = np.linalg.inv(T_bc)[None] @ T_be
    path = tmp_path_factory.mktemp("ref") / "REF.npz"
    np.savez(path, T_be=T_be, T_ce=T_ce, frames=FRAMES, grasp_index=np.int64(GRASP_ROW),
             release_index=np.int64(RELEASE_ROW))  # no torso_lift, as transfer-live without --torso
    return path


def test_torso_is_inferred_from_the_camera_pose(ref_npz):
    req = PlanRequest.from_npz(ref_npz)
    assert req.torso_lift == pytest.approx(TORSO, abs=1e-3)
    np.testing.assert_array_equal(req.frames, FRAMES)


def test_camera_fit_recovers_torso_and_head():
    from pipeline.robot.model import FetchModel

    model = FetchModel.default()
    for x in ((0.05, 0.4, 0.9), (0.35, -0.8, 0.2)):
        torso, pan, tilt, et, er = torso_from_camera(model.camera_pose(*x), model)
        np.testing.assert_allclose([torso, pan, tilt], x, atol=1e-4)
        assert et < 1e-6 and er < 1e-6


def _outliers(r) -> set[int]:
    return {i for i, why in r.dropped if why.startswith("outlier")}


def test_sparse_rows_are_not_outliers():
    """The 20 cm carry across the 11-frame gap is motion, not a jump: no outlier. (Rows where
    the hand rests are near-duplicates; dropping them keeps the timing, see the Δt below.)"""
    r = refine_reference(_live_reference(), GRASP_ROW, RELEASE_ROW, frames=FRAMES)
    assert _outliers(r) == set()


def test_outliers_are_still_found_in_a_sparse_reference():
    T = _live_reference()
    T[5, :3, 3] += [0.0, 0.06, 0.04]  # a 7 cm jump inside the dense part
    T[19, :3, 3] += [0.05, 0.0, -0.05]  # one right after the 11-frame gap
    r = refine_reference(T, GRASP_ROW, RELEASE_ROW, frames=FRAMES)
    assert _outliers(r) == {5, 19}


@pytest.mark.parametrize("fixed_base", [True, False])
def test_live_reference_plans(ref_npz, fixed_base):
    req = PlanRequest.from_npz(ref_npz)
    robot = planning_robot(round(req.torso_lift, 6))
    p = plan(req, "hrt1", fixed_base=fixed_base, robot=robot)
    assert _outliers(p) == set()
    assert p.metrics.e_trans <= 2e-3 and p.metrics.e_rot <= 0.02
    assert p.stage2.min_self_distance >= 0.0
    # Δt of each segment is the frame time between the kept rows, not 0.1 s per row
    np.testing.assert_allclose(p.stage2.dt[1:], 0.1 * np.diff(FRAMES[p.kept_indices]))
    assert p.stage2.max_vel_ratio <= 1.0 + 1e-9


def test_frames_must_increase():
    T = _live_reference()
    bad = FRAMES.copy()
    bad[3] = bad[2]
    with pytest.raises(InputError, match="frames"):
        PlanRequest.build(T, frames=bad)
    with pytest.raises(InputError, match="frames"):
        PlanRequest.build(T, frames=FRAMES[:-1])
