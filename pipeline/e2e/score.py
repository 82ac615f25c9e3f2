"""Scoring one trial from what the simulated robot did (world frame, the simulator's truth).

- **Grasp success**: the manipulated object was held by the gripper and rose at least
  ``lift_min`` above its start height while held ("the object leaves its support with the
  gripper").
- **Task completion**: grasp success, the task's goal condition on the final poses
  (:func:`pipeline.synth.goal_satisfied`: obj1 relative to obj2, or to obj1's own start pose for a
  single-object task; path goals such as wiping get the executed object path), and the path
  condition: every held sample of the object lies within ``path_tol`` of the *ideal* path, the
  demo's true object path moved to the live placement with the true pose changes (the same
  single / dual-object transfer the pipeline applies to the gripper).
- **Tracking error** (the paper's E_trans, E_rot: RMSE over the waypoints): the true gripper
  pose when each Stage II waypoint was due, against that waypoint's target placed in the world
  where the robot perceived it (so odometry drift after the look counts as error; Stage II's
  own standoff waypoint is left out).
"""
from __future__ import annotations

import inspect

import numpy as np

from ..align.transfer import transfer_dual, transfer_single
from ..geometry import invert, slerp_T
from ..planning.metrics import tracking_metrics


def ideal_object_path(plan, T_wo_live: dict[str, np.ndarray], first: int, last: int) -> np.ndarray:
    """(K, 4, 4) world poses of obj1 from demo frame ``first`` to ``last``, moved to the live placement
    (the blend weights run over ``first`` .. the demo's end, as the pipeline's trajectory does)."""
    names = plan.object_names
    P = plan.T_wo_demo[first:, 0]
    d1 = T_wo_live[names[0]] @ invert(plan.T_wo_demo[0, 0])
    if len(names) == 1:
        return transfer_single(d1, P)[: last - first + 1]
    d2 = T_wo_live[names[1]] @ invert(plan.T_wo_demo[0, 1])
    return transfer_dual(d1, d2, P)[0][: last - first + 1]


def path_deviation(points: np.ndarray, path: np.ndarray) -> float:
    """Largest distance [m] of ``points`` (K, 3) to the polyline through ``path`` (L, 3)."""
    if len(points) == 0:
        return float("inf")
    a, b = path[:-1], path[1:]
    ab = b - a
    L2 = np.maximum((ab ** 2).sum(1), 1e-12)
    worst = 0.0
    for p in points:
        s = np.clip(((p - a) * ab).sum(1) / L2, 0.0, 1.0)
        d = np.linalg.norm(a + s[:, None] * ab - p, axis=1).min()
        worst = max(worst, float(d))
    return worst


def _goal(goal, T1, T2, path):
    from ..synth import goal_satisfied

    if "path_w_obj1" in inspect.signature(goal_satisfied).parameters:
        return goal_satisfied(goal, T1, T2, path_w_obj1=path)
    return goal_satisfied(goal, T1, T2)


def score_trial(plan, T_wo_start: dict[str, np.ndarray], log: dict, lift_min: float, path_tol: float) -> dict:
    names = plan.object_names
    m = names[0]
    held = np.array([a == m for a in log["attached"]], bool)
    T1 = log["T_wo"][m]
    z0 = float(T_wo_start[m][2, 3])
    rise = float((T1[held, 2, 3] - z0).max()) if held.any() else 0.0
    grasped = bool(held.any() and rise >= lift_min)
    T1_final = T1[-1]
    T2_final = log["T_wo"][names[1]][-1] if len(names) > 1 else T_wo_start[m]
    ok_goal, details = _goal(plan.inst.goal, T1_final, T2_final, T1)
    g, r = plan.grasp_frame, plan.release_frame
    ideal = ideal_object_path(plan, T_wo_start, g, r)
    dev = path_deviation(T1[held, :3, 3], ideal[:, :3, 3]) if held.any() else float("inf")
    ok_path = bool(dev <= path_tol)
    released = bool(held.any() and not held[-1])
    return {"grasp_success": grasped, "task_completion": bool(grasped and ok_goal and ok_path and released),
            "goal_ok": bool(ok_goal), "path_ok": ok_path, "path_deviation_m": dev, "released": released,
            "lift_m": rise, "goal": {k: v for k, v in details.items() if k != "T_obj2_obj1"}}


def interpolate_poses(t: np.ndarray, T: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Poses (4, 4) at times ``tq`` from samples (t, T): linear in translation, SLERP in rotation."""
    out = np.zeros((len(tq), 4, 4))
    for k, x in enumerate(tq):
        j = int(np.clip(np.searchsorted(t, x), 1, len(t) - 1))
        w = float(np.clip((x - t[j - 1]) / max(t[j] - t[j - 1], 1e-12), 0.0, 1.0))
        out[k] = slerp_T(T[j - 1], T[j], w)
    return out


def tracking(log: dict, waypoint_times: np.ndarray, T_target_x: np.ndarray, T_wx: np.ndarray) -> dict:
    """E_trans [m], E_rot [rad] of the executed gripper against the targets (rows 1..T, module docstring)."""
    wt = np.asarray(waypoint_times, float)
    rows = [i for i in range(1, len(wt)) if np.isfinite(wt[i])]
    if not rows:
        return {"e_trans": None, "e_rot": None, "n": 0}
    T_exe = interpolate_poses(log["t"], log["T_we"], wt[rows])
    T_ref = np.einsum("ij,njk->nik", T_wx, T_target_x[rows])
    m = tracking_metrics(T_exe, T_ref)
    return {"e_trans": m.e_trans, "e_rot": m.e_rot, "max_trans": m.max_trans, "max_rot": m.max_rot, "n": m.n}
