"""Batched arm kinematics in product-of-exponentials (PoE) form, extracted from the robot model.

The planners evaluate forward kinematics and Jacobians of the gripper and of every collision
sphere for hundreds of configurations per iteration. Calling the robot model once per
configuration would dominate the run time, so this module extracts the arm's screw axes once
and then evaluates everything vectorised over the batch with numpy.

For a serial chain of revolute joints (Lynch & Park, *Modern Robotics*, Eq. 4.14):

.. math::

    T_{be}(q) = e^{[S_1] q_1} \\cdots e^{[S_n] q_n} M,

with :math:`S_j = (\\omega_j, v_j)` the unit screw of joint j in {b} at q = 0 and M = T_be(0).
The screws are read exactly from the model's own forward kinematics:
:math:`e^{[S_j] a} = T_{be}(a\\,e_j)\\,M^{-1}`, so :math:`S_j = \\log(T_{be}(a e_j) M^{-1}) / a`
(no finite differences; exact to rounding). A point c attached to the link after joint k moves
as :math:`c(q) = e^{[S_1] q_1} \\cdots e^{[S_k] q_k} c(0)`.

Jacobians are "world aligned at the point": column j of :math:`J_v(p)` is
:math:`\\omega'_j \\times (p - o'_j)` and of :math:`J_\\omega` is :math:`\\omega'_j`, where
:math:`\\omega'_j, o'_j` are the joint's current axis and a point on it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import RobotModelError
from ..geometry import so3_log

_PROBE = 0.5  # [rad] joint offset used to read a screw axis from the model's FK


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _rodrigues(w: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Batched rotation matrices exp([w] θ) for a unit axis w (3,) and angles θ (B,)."""
    K = _skew(w)
    s = np.sin(theta)[:, None, None]
    c = np.cos(theta)[:, None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis (length 3), broadcasting; np.cross without its axis shuffling."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


@dataclass(frozen=True)
class ArmKinematics:
    """Screw axes of the arm at one torso height (the torso is held fixed while planning).

    ``axes`` (n, 3) unit joint axes and ``points`` (n, 3) a point on each axis, both in {b} at
    q = 0; ``M`` (4, 4) the gripper_link pose at q = 0.
    """

    axes: np.ndarray
    points: np.ndarray
    M: np.ndarray
    torso: float

    def __post_init__(self):
        K = np.array([_skew(w) for w in self.axes])
        # exp([w] q) = I + sin q K + (1 - cos q) K²; t = o - R o = -(sin q K o + (1 - cos q) K² o)
        object.__setattr__(self, "_K", K)
        object.__setattr__(self, "_I3", np.eye(3))
        object.__setattr__(self, "_K2", K @ K)
        object.__setattr__(self, "_Ko", np.einsum("jab,jb->ja", K, self.points))
        object.__setattr__(self, "_K2o", np.einsum("jab,jb->ja", K @ K, self.points))

    @property
    def n(self) -> int:
        return self.axes.shape[0]

    @classmethod
    def from_fk(cls, fk, n: int, torso: float = 0.0) -> ArmKinematics:
        """Read the screws of ``fk(q) -> T_be`` (a revolute chain of ``n`` joints)."""
        M = np.asarray(fk(np.zeros(n)), dtype=np.float64)
        Minv = np.linalg.inv(M)
        axes, points = np.zeros((n, 3)), np.zeros((n, 3))
        for j in range(n):
            q = np.zeros(n)
            q[j] = _PROBE
            X = np.asarray(fk(q), dtype=np.float64) @ Minv
            w = so3_log(X[:3, :3]) / _PROBE
            nw = np.linalg.norm(w)
            if abs(nw - 1.0) > 1e-6:
                raise RobotModelError(f"joint {j} does not look revolute (|ω| = {nw:.4f})")
            w /= nw
            # X = [R, (I - R) o] for a rotation about the axis through o; solve the least-squares
            # system for o (its component along w is free: pick the minimum-norm one).
            R, t = X[:3, :3], X[:3, 3]
            o, *_ = np.linalg.lstsq(np.eye(3) - R, t, rcond=None)
            axes[j], points[j] = w, o
        return cls(axes=axes, points=points, M=M, torso=float(torso))

    @classmethod
    def from_model(cls, model, torso: float = 0.0) -> ArmKinematics:
        """Screws of ``model.arm_fk`` (a FetchModel) at the given torso height."""
        n = len(model.arm_joints)
        return cls.from_fk(lambda q: model.arm_fk(q, torso), n, torso)

    # ------------------------------------------------------------------ evaluation

    def joint_frames(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cumulative transforms for a batch Q (B, n).

        Returns ``G`` (B, n+1, 4, 4) with G[:, k] = e^{[S_1]q_1}...e^{[S_k]q_k} (G[:, 0] = I),
        the current axes ``W`` (B, n, 3) and points on them ``O`` (B, n, 3).
        """
        Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
        B, n = Q.shape
        # every joint's own motion e^{[S_j] q_j} at once: R_j = I + sin q K + (1 - cos q) K²,
        # t_j = o - R_j o = -(sin q K o + (1 - cos q) K² o) ...
        S, C = np.sin(Q)[:, :, None, None], (1.0 - np.cos(Q))[:, :, None, None]
        R = self._I3 + S * self._K + C * self._K2  # (B, n, 3, 3)
        t = -(S[..., 0] * self._Ko + C[..., 0] * self._K2o)  # (B, n, 3)
        # ... then the products (few, large numpy calls: small ones are overhead-bound)
        G = np.empty((B, n + 1, 4, 4))
        G[:, :, 3, :3] = 0.0
        G[:, :, 3, 3] = 1.0
        G[:, 0, :3, :3] = np.eye(3)
        G[:, 0, :3, 3] = 0.0
        G[:, 1, :3, :3] = R[:, 0]
        G[:, 1, :3, 3] = t[:, 0]
        for j in range(1, n):
            Rp = G[:, j, :3, :3]
            G[:, j + 1, :3, :3] = Rp @ R[:, j]
            G[:, j + 1, :3, 3] = (Rp @ t[:, j, :, None])[:, :, 0] + G[:, j, :3, 3]
        # axis j and a point on it are moved by joints 1..j-1 only
        Rp = G[:, :n, :3, :3]
        W = (Rp @ self.axes[:, :, None])[..., 0]
        O = (Rp @ self.points[:, :, None])[..., 0] + G[:, :n, :3, 3]
        return G, W, O

    def fk(self, Q: np.ndarray) -> np.ndarray:
        """Gripper poses T_be (B, 4, 4) for a batch Q (B, n)."""
        G, _, _ = self.joint_frames(Q)
        return G[:, -1] @ self.M

    def fk_jac(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gripper poses (B, 4, 4) and Jacobians (B, 6, n): rows v (at gripper origin) then ω."""
        G, W, O = self.joint_frames(Q)
        T = G[:, -1] @ self.M
        p = T[:, None, :3, 3]
        Jv = cross3(W, p - O)  # (B, n, 3)
        J = np.concatenate([np.swapaxes(Jv, 1, 2), np.swapaxes(W, 1, 2)], axis=1)
        return T, J

    def points_jac(
        self, G: np.ndarray, W: np.ndarray, O: np.ndarray, c0: np.ndarray, link: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Positions (B, S, 3) and Jacobians (B, S, 3, n) of attached points.

        ``c0`` (S, 3) are the points at q = 0 and ``link`` (S,) how many arm joints move each
        (0 = fixed to the body, n = the gripper).
        """
        n = W.shape[1]
        Gk = G[:, link]  # (B, S, 4, 4)
        c = np.einsum("bsij,sj->bsi", Gk[..., :3, :3], c0) + Gk[..., :3, 3]
        # column j is active for points with link > j
        r = c[:, :, None, :] - O[:, None, :, :]  # (B, S, n, 3)
        Jc = cross3(W[:, None], r)  # (B, S, n, 3)
        mask = (np.arange(n)[None, :] < link[:, None]).astype(np.float64)  # (S, n)
        Jc = Jc * mask[None, :, :, None]
        return c, np.swapaxes(Jc, 2, 3)
