"""Time parameterization of the planned joint path with TOPP-RA (Pham & Pham, 2018).

The waypoints q_0..q_T are interpolated by a clamped cubic spline over a path parameter
(the optimization's cumulative time, so the shape follows the planned velocities); TOPP-RA
then finds the time-optimal speed profile under joint velocity and acceleration limits, at rest
at both ends (q̇_0 = q̇_T = 0). TOPP-RA enforces the limits at its grid points only, so the
sampled output is checked everywhere; if any sample exceeds a limit by more than the tolerance
(1 %), the limits are shrunk by the excess and the parameterization is repeated.

A cubic spline through waypoints that rest on a joint's position limit (the planner's bounds are
the limits themselves) overshoots it between them by about a milliradian, and a robot that checks
its plans refuses that. With ``position_limits`` the samples are clipped to the limits when the
overshoot is within ``TimingConfig.position_overshoot`` (the path never asked for more). Where
the cubic swings further (sharp turns at close path parameters), the piece is timed again on a
monotone piecewise cubic (PCHIP), which stays between neighbouring waypoints; an excess left
then (waypoints outside the limits) is an error naming the joint.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, NoSolutionFound
from .config import TimingConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TimedTrajectory:
    """Sampled timed trajectory: t (K,), q, qd, qdd (K, n); waypoint_times (T+1,)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    waypoint_times: np.ndarray
    velocity_limit: np.ndarray
    acceleration_limit: np.ndarray
    seconds: float  # [s] wall time of the parameterization
    retries: int

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def max_ratios(self) -> tuple[float, float]:
        """max |q̇|/limit and max |q̈|/limit over all samples."""
        return (float(np.max(np.abs(self.qd) / self.velocity_limit)),
                float(np.max(np.abs(self.qdd) / self.acceleration_limit)))


def time_parameterize(q_waypoints, velocity_limit, cfg: TimingConfig | None = None,
                      s_waypoints=None, position_limits=None) -> TimedTrajectory:
    """TOPP-RA over the waypoints (T+1, n); ``s_waypoints`` the path parameter of each (default:
    cumulative joint-space distance); ``position_limits`` (lower (n,), upper (n,)) clip the
    spline's overshoot at the limits (module docstring)."""
    import toppra as ta

    cfg = cfg or TimingConfig()
    t0 = time.perf_counter()
    Q = np.asarray(q_waypoints, dtype=np.float64)
    if Q.ndim != 2 or len(Q) < 2 or not np.all(np.isfinite(Q)):
        raise InputError(f"q_waypoints: need finite (T+1 >= 2, n), got {Q.shape}")
    vmax = np.asarray(velocity_limit, dtype=np.float64) * cfg.velocity_scale
    amax = np.full(Q.shape[1], cfg.acceleration_limit * cfg.acceleration_scale)
    if s_waypoints is None:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Q, axis=0), axis=1))])
    else:
        s = np.asarray(s_waypoints, dtype=np.float64).copy()
    # drop repeated path points (a spline needs strictly increasing s)
    keep = np.concatenate([[True], np.diff(s) > 1e-9])
    keep_q = np.concatenate([[True], np.linalg.norm(np.diff(Q, axis=0), axis=1) > 1e-9])
    keep &= keep_q
    if keep.sum() < 2:  # no motion at all: a single rest sample
        return TimedTrajectory(t=np.zeros(1), q=Q[:1].copy(), qd=np.zeros((1, Q.shape[1])),
                               qdd=np.zeros((1, Q.shape[1])), waypoint_times=np.zeros(len(Q)),
                               velocity_limit=vmax, acceleration_limit=amax,
                               seconds=time.perf_counter() - t0, retries=0)
    s_k, Q_k = s[keep], Q[keep]
    s_k = (s_k - s_k[0]) / (s_k[-1] - s_k[0])
    n_grid = int(min(2000, max(100, cfg.gridpoints_per_segment * len(s_k))))
    grid = np.linspace(0.0, 1.0, n_grid)
    inst, t, q, qd, qdd, attempt = _toppra(ta.SplineInterpolator(s_k, Q_k, bc_type="clamped"), grid, vmax, amax, cfg)
    if position_limits is not None:
        try:
            q = _clip_overshoot(q, position_limits, cfg.position_overshoot)
        except NoSolutionFound:
            # the cubic swings past a limit between waypoints (sharp turns close together): a
            # monotone piecewise cubic never leaves the waypoints' range (C1 only, so TOPP-RA's
            # sampled acceleration is checked and shrunk like any other)
            log.debug("cubic path overshoots a position limit; retiming on a PCHIP path")
            inst, t, q, qd, qdd, attempt = _toppra(_PchipPath(s_k, Q_k), grid, vmax, amax, cfg)
            try:
                q = _clip_overshoot(q, position_limits, cfg.position_overshoot)
            except NoSolutionFound as exc:  # PCHIP stays within the waypoints: they are outside
                raise NoSolutionFound(f"waypoints outside the joint limits: {exc}", status="POSITION_LIMIT",
                                      details=exc.details) from None
    # time of each waypoint: the constant-acceleration parametrizer's own time grid,
    # dt_i = 2 (s_{i+1} - s_i) / (ṡ_i + ṡ_{i+1}), inverted at the waypoints' path parameters
    data = inst.problem_data
    g = np.asarray(data.gridpoints, dtype=np.float64)
    sd = np.asarray(data.sd_vec, dtype=np.float64)
    tg = np.concatenate([[0.0], np.cumsum(2.0 * np.diff(g) / np.maximum(sd[:-1] + sd[1:], 1e-12))])
    s_w = np.clip((s - s[keep][0]) / (s[keep][-1] - s[keep][0]), 0.0, 1.0)
    wt = np.interp(s_w, g, tg)
    return TimedTrajectory(t=t, q=q, qd=qd, qdd=qdd, waypoint_times=wt, velocity_limit=vmax,
                           acceleration_limit=amax, seconds=time.perf_counter() - t0,
                           retries=attempt)


def _clip_overshoot(q: np.ndarray, position_limits, overshoot: float) -> np.ndarray:
    """Samples ``q`` (K, n) clipped to the limits where they pass them by <= ``overshoot``."""
    lo, hi = (np.asarray(v, dtype=np.float64).reshape(-1) for v in position_limits)
    if lo.shape != (q.shape[1],) or hi.shape != (q.shape[1],):
        raise InputError(f"position_limits: expected two ({q.shape[1]},) arrays, got {lo.shape} and {hi.shape}")
    excess = np.maximum(q - hi, lo - q).max(axis=0)
    if np.any(excess > overshoot):
        j = int(np.argmax(excess))
        raise NoSolutionFound(f"the timed path passes joint {j}'s limit by {excess[j]:.4f} "
                              f"(> {overshoot} accepted as spline overshoot)",
                              status="POSITION_LIMIT", details={"joint": j, "excess": float(excess[j])})
    return np.clip(q, lo, hi)


def _toppra(path, grid: np.ndarray, vmax: np.ndarray, amax: np.ndarray, cfg: TimingConfig):
    """TOPP-RA on ``path`` with the limits shrunk until the sampled output keeps them (module
    docstring): (instance, t, q, q̇, q̈, retries)."""
    import toppra.algorithm as algo
    from toppra import constraint

    scale_v, scale_a = 1.0, 1.0
    for attempt in range(cfg.max_retries + 1):
        pc_vel = constraint.JointVelocityConstraint(np.stack([-vmax * scale_v, vmax * scale_v], 1))
        pc_acc = constraint.JointAccelerationConstraint(np.stack([-amax * scale_a, amax * scale_a], 1))
        inst = algo.TOPPRA([pc_vel, pc_acc], path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
        traj = inst.compute_trajectory(0.0, 0.0)
        if traj is None:
            raise NoSolutionFound("TOPP-RA found no feasible time parameterization",
                                  status=str(inst.problem_data.return_code))
        K = max(2, int(np.ceil(traj.duration / cfg.sample_dt)) + 1)
        t = np.linspace(0.0, traj.duration, K)
        q, qd, qdd = traj(t), traj(t, 1), traj(t, 2)
        rv = float(np.max(np.abs(qd) / vmax))
        ra = float(np.max(np.abs(qdd) / amax))
        if rv <= 1.0 + cfg.tolerance and ra <= 1.0 + cfg.tolerance:
            return inst, t, q, qd, qdd, attempt
        log.debug("TOPP-RA sample exceeds limits (v %.4f, a %.4f); shrinking", rv, ra)
        scale_v /= max(rv, 1.0) * 1.002
        scale_a /= max(ra, 1.0) * 1.002
    raise NoSolutionFound("TOPP-RA output exceeds the joint limits after retries",
                          status="LIMITS_EXCEEDED", details={"vel_ratio": rv, "acc_ratio": ra})


class _PchipPath:
    """A geometric path for TOPP-RA through the waypoints by monotone piecewise cubics (SciPy's
    PCHIP, per joint): within each interval it stays between the two waypoints."""

    def __init__(self, s: np.ndarray, Q: np.ndarray):
        from scipy.interpolate import PchipInterpolator

        # duck-typed as toppra's AbstractGeometricPath (TOPP-RA uses only these members)
        self._f = PchipInterpolator(s, Q, axis=0)
        self._d = [self._f, self._f.derivative(1), self._f.derivative(2)]
        self._s, self._Q = s, Q

    def __call__(self, path_positions, order: int = 0) -> np.ndarray:
        return self._d[order](path_positions)

    @property
    def dof(self) -> int:
        return int(self._Q.shape[1])

    @property
    def path_interval(self) -> np.ndarray:
        return np.array([self._s[0], self._s[-1]])

    @property
    def waypoints(self):
        return self._s, self._Q
