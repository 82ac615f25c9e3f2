"""Tracking error of an executed plan against the plan, as HRT1 reports it (E_trans, E_rot RMSE).

The reference at each executed sample time is the plan interpolated exactly as the robot does
(:meth:`robot_bridge.plan.TrajectoryPlan.sample`, with the robot's start state as knot 0); both
are mapped to gripper_link poses in base_link with the project's FK, and compared with
:func:`pipeline.planning.metrics.tracking_metrics`.
"""
from __future__ import annotations

import numpy as np

from pipeline.errors import InputError

from .plan import TrajectoryPlan
from .robot import ExecutedTrajectory


def _fk(model, names, q, torso_default: float) -> np.ndarray:
    names = list(names)
    arm = [names.index(n) for n in model.arm_joints]
    tc = names.index(model.torso_joint) if model.torso_joint in names else None
    return np.stack([model.arm_fk(q[i, arm], float(q[i, tc]) if tc is not None else torso_default)
                     for i in range(len(q))])


def tracking_error(plan: TrajectoryPlan, executed: ExecutedTrajectory, model, torso: float = 0.0,
                   use_robot_fk: bool = True):
    """:class:`~pipeline.planning.metrics.TrackingMetrics` of ``executed`` against ``plan``.

    ``torso`` [m] is used when neither names torso_lift_joint. With ``use_robot_fk`` the robot's
    reported T_be path is the executed pose (else FK of the executed joints here).
    """
    from pipeline.planning.metrics import tracking_metrics

    if tuple(executed.joint_names) != tuple(plan.joint_names):
        raise InputError(f"executed joints {executed.joint_names} differ from the plan's {plan.joint_names}")
    if len(executed.t) == 0:
        raise InputError(f"plan {plan.plan_id}: the executed trajectory is empty")
    full = plan.with_start(executed.q[0])
    q_ref, _ = full.sample(executed.t)
    T_ref = _fk(model, plan.joint_names, q_ref, torso)
    if use_robot_fk and executed.T_be is not None:
        T_exe = executed.T_be
    else:
        T_exe = _fk(model, executed.joint_names, executed.q, torso)
    return tracking_metrics(T_exe, T_ref)
