"""Baselines measured side by side with ``hrt1`` (issue 3, item 7).

``ik``: the paper's baseline's execution (DITTO): per-waypoint damped least-squares IK seeded
from the previous waypoint (:func:`pipeline.robot.ik.solve_ik_trajectory`, wrapped, not
rewritten); a waypoint without an IK solution is skipped and the robot goes on to the next.

``paper``: the HRT1 formulation solved directly with CasADi + Ipopt (MUMPS), cold start (every
configuration = q_start, velocities 0), 100 iterations, on the exact costs: c_goal over the m
gripper points (not our 12-residual form), the velocity cost, the collision cost over the arm's
collision spheres against a distance grid of the scene (linear interpolant; the authors use
an SDF grid too), and the constraints q_{i+1} = q_i + q̇_i Δt_i, joint position and velocity
bounds. Self-collision is not in the paper's cost and is left out here.
"""
from __future__ import annotations

import time

import numpy as np

from ..errors import NoSolutionFound
from .collision_field import PointCloudField
from .config import Stage1Config, Stage2Config
from .metrics import per_pose_errors
from .result import PlanStatus, SolverStats, Stage1Result, Stage2Result
from .stage2 import TrajectoryProblem


def _finish(robot, Q, T_target, dt, field, cfg, t0, iters, converged, message, cost=np.nan,
            field_gripper=None):
    # measured with hrt1's allowed contacts (grasped object, support at the release), so the
    # statuses compare
    prob = TrajectoryProblem(kin=robot.kin, goal=robot.goal, T_target=T_target, dt=dt,
                             lower=robot.lower, upper=robot.upper, vlim=robot.vlim, cfg=cfg,
                             spheres=robot.spheres, field=field, field_gripper=field_gripper)
    seconds = time.perf_counter() - t0
    scene, selfd = prob.clearances(Q)
    et, er = per_pose_errors(robot.kin.fk(Q), T_target)
    qd = np.diff(Q, axis=0) / dt[:, None]
    unreached = (et > cfg.reach_tol_m) | (er > cfg.reach_tol_rad)
    status = (PlanStatus.UNREACHABLE if unreached.any() else PlanStatus.COLLISION if min(scene, selfd) < 0
              else PlanStatus.SUCCESS if converged else PlanStatus.MAX_ITERATIONS)
    return Stage2Result(status=status, q=Q, qd=qd, dt=dt, T_target=T_target, trans_err=et, rot_err=er,
                        max_vel_ratio=float(np.max(np.abs(qd) / robot.vlim)) if len(qd) else 0.0,
                        min_clearance=scene, min_self_distance=selfd,
                        stats=SolverStats(iterations=int(iters), seconds=seconds, cost=float(cost),
                                          converged=bool(converged), message=message))


# ---------------------------------------------------------------------- ik (DITTO)

def ik_stage2(robot, T_target, dt, q_start, cfg: Stage2Config, field: PointCloudField | None,
              field_gripper: PointCloudField | None = None):
    """Per-waypoint IK; returns (result over the reached waypoints, keep mask over targets)."""
    from ..robot.ik import solve_ik_trajectory

    t0 = time.perf_counter()
    res = solve_ik_trajectory(robot.model, T_target, q_start, robot.torso, max_iters=100)
    keep = np.asarray(res.success, dtype=bool).copy()
    keep[0] = True  # the standoff row is always executed (as the robot's first waypoint)
    if not res.success[1:].any():
        raise NoSolutionFound("ik: no waypoint has an IK solution", status=PlanStatus.UNREACHABLE.value,
                              details={"unreachable": list(range(len(T_target) - 1))})
    Q = res.q[keep]
    # segment durations over the skipped rows add up
    t_node = np.concatenate([[0.0], np.cumsum(dt)])[keep]
    dts = np.diff(t_node)
    out = _finish(robot, Q, T_target[keep], dts, field, cfg, t0, int(np.sum(res.iterations)), True,
                  f"{int((~keep).sum())} waypoints skipped (no IK solution)", field_gripper=field_gripper)
    return out, keep


# ---------------------------------------------------------------------- paper (CasADi + Ipopt)

def _sdf_grid(field: PointCloudField, lo, hi, res: float = 0.02):
    axes = [np.arange(lo[k], hi[k] + res, res) for k in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    P = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    d, _ = field.distance(P, upper=0.5)
    return axes, d.reshape(X.shape)


def paper_stage2(robot, T_target, dt, q_start, cfg: Stage2Config, field, ref_indices,
                 raise_on_failure: bool = True, field_gripper=None) -> Stage2Result:
    import casadi as ca

    from ..robot.collision import ARM_LINKS
    from ..robot.fk_casadi import casadi_arm_fk, casadi_sphere_centers

    t0 = time.perf_counter()
    N, n = len(T_target), robot.kin.n
    P = robot.gripper_points
    fk = casadi_arm_fk(robot.model, torso=robot.torso)
    q = ca.SX.sym("q", n)
    Tr = ca.SX.sym("Tr", 4, 4)
    T = fk(q)[0]
    Pm = ca.DM(P.T)
    diff = (T[:3, :3] @ Pm + ca.repmat(T[:3, 3], 1, len(P))) - (Tr[:3, :3] @ Pm + ca.repmat(Tr[:3, 3], 1, len(P)))
    c_goal = ca.Function("c_goal", [q, Tr], [ca.sumsqr(diff)]).map(N, "serial")

    opti = ca.Opti()
    Q = opti.variable(n, N)
    Qd = opti.variable(n, N - 1)
    Tref = ca.horzcat(*[ca.DM(Ti) for Ti in T_target])  # 4 x 4N
    cost = cfg.lambda_goal * ca.sum2(c_goal(Q, Tref))
    cost += cfg.lambda_velocity * ca.sumsqr(Qd)
    if field is not None and not field.empty:
        fs, radii = casadi_sphere_centers(robot.model, ARM_LINKS, torso=robot.torso)
        lo = np.minimum(field.points.min(0), -0.5) - 0.3
        hi = np.maximum(field.points.max(0), 1.5) + 0.3
        axes, D = _sdf_grid(field, lo, hi)
        sdf = ca.interpolant("sdf", "linear", axes, D.ravel(order="F"))
        qs = ca.MX.sym("q", n)
        C = fs(qs)  # S x 3
        rho = radii + cfg.collision_margin
        hs = []
        for s in range(len(radii)):
            hs.append(ca.fmax(0, rho[s] - sdf(C[s, :].T)))
        c_col = ca.Function("c_col", [qs], [ca.sumsqr(ca.vertcat(*hs))]).map(N, "serial")
        cost += cfg.lambda_collision * ca.sum2(c_col(Q))
    opti.minimize(cost)
    for i in range(N - 1):
        opti.subject_to(Q[:, i + 1] == Q[:, i] + Qd[:, i] * float(dt[i]))
    opti.subject_to(opti.bounded(ca.repmat(ca.DM(robot.lower), 1, N), Q, ca.repmat(ca.DM(robot.upper), 1, N)))
    V = ca.repmat(ca.DM(robot.vlim), 1, N - 1)
    opti.subject_to(opti.bounded(-V, Qd, V))
    opti.set_initial(Q, np.repeat(np.asarray(q_start)[:, None], N, axis=1))
    opti.set_initial(Qd, 0.0)
    opti.solver("ipopt", {"print_time": False}, {"max_iter": cfg.max_iterations, "print_level": 0,
                                                  "sb": "yes"})
    try:
        sol = opti.solve()
        Qv, conv, stats = np.asarray(sol.value(Q)), True, sol.stats()
    except RuntimeError:
        Qv, conv, stats = np.asarray(opti.debug.value(Q)), False, opti.stats()
    Qv = np.clip(Qv.T.reshape(N, n), robot.lower, robot.upper)
    out = _finish(robot, Qv, T_target, dt, field, cfg, t0, stats.get("iter_count", -1), conv,
                  f"ipopt: {stats.get('return_status', '?')}", field_gripper=field_gripper)
    if raise_on_failure and out.status == PlanStatus.UNREACHABLE:
        bad = np.flatnonzero((out.trans_err > cfg.reach_tol_m) | (out.rot_err > cfg.reach_tol_rad))
        ref = [-1 if i == 0 else int(ref_indices[i - 1]) for i in bad]
        raise NoSolutionFound(f"paper: waypoints out of reach (REF rows; -1 = standoff): {ref[:20]}",
                              status=out.status.value, details={"unreachable": ref, "result": out})
    return out


def paper_stage1(robot, T_be_ref, q_start, cfg: Stage1Config, points_b=None) -> Stage1Result:
    """Stage I as the paper states it, CasADi + Ipopt, cold start (base 0, arm = q_start)."""
    import casadi as ca

    from ..geometry import planar_T
    from ..robot.fk_casadi import casadi_arm_fk

    t0 = time.perf_counter()
    K = len(T_be_ref)
    idx = np.unique(np.round(np.linspace(0, K - 1, min(cfg.n_samples, K))).astype(int))
    T_s = np.asarray(T_be_ref)[idx]
    n, N = robot.kin.n, len(idx)
    fk = casadi_arm_fk(robot.model, torso=robot.torso)
    P = ca.DM(robot.gripper_points.T)
    m = robot.gripper_points.shape[0]
    opti = ca.Opti()
    x = opti.variable(3)
    Q = opti.variable(n, N)
    c, s = ca.cos(x[2]), ca.sin(x[2])
    R_A = ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
    t_A = ca.vertcat(x[0], x[1], 0)
    cost = cfg.lambda_effort * ca.sumsqr(x)
    for k in range(N):
        T = fk(Q[:, k])[0]
        Pb = R_A @ (T[:3, :3] @ P + ca.repmat(T[:3, 3], 1, m)) + ca.repmat(t_A, 1, m)
        Pr = ca.DM(T_s[k, :3, :3]) @ P + ca.repmat(ca.DM(T_s[k, :3, 3]), 1, m)
        cost += cfg.lambda_goal * ca.sumsqr(Pb - Pr)
    opti.minimize(cost)
    opti.subject_to(opti.bounded(-np.pi, x[2], np.pi))
    if points_b is not None and len(points_b):
        lo = points_b[:, :2].min(0) - cfg.bounds_margin
        hi = points_b[:, :2].max(0) + cfg.bounds_margin
        opti.subject_to(opti.bounded(min(lo[0], 0), x[0], max(hi[0], 0)))
        opti.subject_to(opti.bounded(min(lo[1], 0), x[1], max(hi[1], 0)))
    opti.subject_to(opti.bounded(ca.repmat(ca.DM(robot.lower), 1, N), Q, ca.repmat(ca.DM(robot.upper), 1, N)))
    opti.set_initial(x, 0.0)
    opti.set_initial(Q, np.repeat(np.asarray(q_start)[:, None], N, axis=1))
    opti.solver("ipopt", {"print_time": False}, {"max_iter": cfg.max_iterations, "print_level": 0, "sb": "yes"})
    try:
        sol = opti.solve()
        xv, Qv, conv, stats = np.asarray(sol.value(x)), np.asarray(sol.value(Q)), True, sol.stats()
    except RuntimeError:
        xv, Qv, conv, stats = np.asarray(opti.debug.value(x)), np.asarray(opti.debug.value(Q)), False, opti.stats()
    Qv = Qv.reshape(n, N).T
    T_bx = planar_T(*xv)
    et, er = per_pose_errors(T_bx[None] @ robot.kin.fk(Qv), T_s)
    return Stage1Result(status=PlanStatus.SUCCESS if conv else PlanStatus.MAX_ITERATIONS, base=xv,
                        T_bx=T_bx, sample_indices=idx, q_samples=Qv, trans_err=et, rot_err=er,
                        stats=SolverStats(iterations=int(stats.get("iter_count", -1)),
                                          seconds=time.perf_counter() - t0, cost=float("nan"),
                                          converged=conv, message=str(stats.get("return_status"))),
                        starts=1)
