"""A slow, smooth non-holonomic controller that drives the base to a planar pose on odometry.

HRT1 moves the base to the Stage I pose with a PD controller on the robot's odometry. For a
differential base the usable form is the polar-coordinate law of Astolfi (1999) / Siegwart &
Nourbakhsh ("Introduction to Autonomous Mobile Robots", §3.6), with a derivative term on the
heading error, saturations and acceleration limits. With the goal (x_g, y_g, θ_g) and the
pose (x, y, θ), all in the odom frame:

.. math::

    \\rho = \\lVert p_g - p \\rVert,\\quad \\alpha = \\mathrm{wrap}(\\operatorname{atan2}(\\Delta y, \\Delta x) - \\theta),
    \\quad \\beta = \\mathrm{wrap}(\\theta_g - \\theta - \\alpha)

    v = k_\\rho\\,\\rho, \\qquad \\omega = k_\\alpha\\,\\alpha + k_\\beta\\,\\beta + k_d\\,\\dot\\alpha

which converges for k_ρ > 0, k_β < 0, k_α > k_ρ. When the goal lies behind (|α| > π/2) the base
reverses (α, β taken for the reversed heading, v < 0). Within ``position_tol`` the base turns in
place to θ_g with a PD law on the heading error. Both commands are scaled together to the speed
limits (the path's curvature is kept) and rate limited by the acceleration limits.
"""
from __future__ import annotations

import dataclasses
import math

from pipeline.errors import InputError


def wrap(a: float) -> float:
    """Angle in (-π, π]."""
    return math.atan2(math.sin(a), math.cos(a))


@dataclasses.dataclass(frozen=True)
class BaseControllerConfig:
    k_rho: float = 0.6  # [1/s]
    k_alpha: float = 1.8  # [1/s]
    k_beta: float = -0.5  # [1/s]
    k_d: float = 0.15  # [s] derivative gain on the heading error
    k_theta: float = 1.5  # [1/s] turning in place at the goal
    k_theta_d: float = 0.1  # [s]
    max_linear: float = 0.25  # [m/s] slow: HRT1 moves the base gently
    max_angular: float = 0.6  # [rad/s]
    min_linear: float = 0.03  # [m/s] floor while outside position_tol (no endless creep)
    min_angular: float = 0.05  # [rad/s] floor while turning in place outside heading_tol
    max_linear_acc: float = 0.4  # [m/s^2]
    max_angular_acc: float = 1.2  # [rad/s^2]
    position_tol: float = 0.01  # [m]
    heading_tol: float = 0.02  # [rad]
    rate: float = 20.0  # [Hz] control loop of the console-side driver
    allow_reverse: bool = True
    # [s] a robot that stopped for a missed heartbeat (a busy console, a lossy link) while this
    # console is still sending them: wait this long for it to see us again, then drive on from
    # where it stopped (a new command stream from fresh odometry, nothing replayed); 0 = give up
    link_grace: float = 1.0

    def __post_init__(self) -> None:
        if not (self.k_rho > 0 and self.k_beta < 0 and self.k_alpha > self.k_rho):
            raise InputError("BaseControllerConfig: need k_rho > 0, k_beta < 0, k_alpha > k_rho "
                             f"(got {self.k_rho}, {self.k_beta}, {self.k_alpha})")
        if self.max_linear <= 0 or self.max_angular <= 0 or self.rate <= 0:
            raise InputError("BaseControllerConfig: speed limits and rate must be > 0")
        if not self.link_grace >= 0:
            raise InputError(f"BaseControllerConfig: link_grace must be >= 0 [s], got {self.link_grace}")


class BaseController:
    """Stateful (derivative, rate limits): call :meth:`update` once per control period."""

    def __init__(self, goal: tuple[float, float, float], cfg: BaseControllerConfig = BaseControllerConfig()):
        self.goal = tuple(float(g) for g in goal)
        self.cfg = cfg
        self._prev_err: float | None = None
        self._phase = ""
        self._v = 0.0
        self._w = 0.0
        self.done = False

    def _derivative(self, phase: str, err: float, dt: float) -> float:
        d = 0.0
        if phase == self._phase and self._prev_err is not None and dt > 0:
            d = wrap(err - self._prev_err) / dt
        self._phase, self._prev_err = phase, err
        return d

    def halted(self) -> None:
        """The base was stopped from outside (the robot's own safety stop): start again from rest,
        so the acceleration limits hold and no stale derivative kicks in."""
        self._v = self._w = 0.0
        self._prev_err, self._phase = None, ""

    def errors(self, pose) -> tuple[float, float]:
        """(distance [m], heading error [rad]) of ``pose`` to the goal."""
        x, y, th = pose
        xg, yg, thg = self.goal
        return math.hypot(xg - x, yg - y), wrap(thg - th)

    def update(self, pose, dt: float) -> tuple[float, float]:
        """Command (v [m/s], w [rad/s]) for the base at ``pose`` = (x, y, θ) in the goal's frame."""
        c = self.cfg
        x, y, th = (float(p) for p in pose)
        xg, yg, thg = self.goal
        rho, e_th = self.errors(pose)
        if abs(e_th) <= c.heading_tol and (rho <= c.position_tol or (
                self._phase == "turn" and rho <= 3 * c.position_tol)):
            self.done = True
            v_t, w_t = 0.0, 0.0
        elif rho > c.position_tol and not (self._phase == "turn" and rho <= 3 * c.position_tol):
            # (hysteresis: once turning in place, a little drift does not restart the approach)
            alpha = wrap(math.atan2(yg - y, xg - x) - th)
            sign = 1.0
            if c.allow_reverse and abs(alpha) > math.pi / 2:
                sign = -1.0
                alpha = wrap(alpha + math.pi)
            beta = wrap(thg - th - alpha)  # the same for the reversed heading θ + π, goal θ_g + π
            d_alpha = self._derivative("drive", alpha, dt)
            v_t = sign * max(c.k_rho * rho, c.min_linear) * max(0.0, math.cos(alpha))
            w_t = c.k_alpha * alpha + c.k_beta * beta + c.k_d * d_alpha
        else:
            d_e = self._derivative("turn", e_th, dt)
            v_t = 0.0
            w_t = c.k_theta * e_th + c.k_theta_d * d_e
            if abs(w_t) < c.min_angular:
                w_t = math.copysign(c.min_angular, e_th)
        # scale together to the limits (keeps the curvature), then rate limit
        s = max(1.0, abs(v_t) / c.max_linear, abs(w_t) / c.max_angular)
        v_t, w_t = v_t / s, w_t / s
        if dt > 0:
            self._v += max(-c.max_linear_acc * dt, min(c.max_linear_acc * dt, v_t - self._v))
            self._w += max(-c.max_angular_acc * dt, min(c.max_angular_acc * dt, w_t - self._w))
        else:
            self._v, self._w = v_t, w_t
        if self.done:
            self._v = self._w = 0.0
        return self._v, self._w
