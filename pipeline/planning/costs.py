"""The cost terms of the HRT1 trajectory tracking optimization, each with residual and Jacobian.

Notation: a configuration q (7 arm joints, DESIGN.md §3), the gripper pose T(q) = FK(q) in the
planning base frame, a reference pose T_ref, and m points p_1..p_m sampled on the gripper
surface in gripper_link coordinates.

Goal cost (HRT1, goal term of the Stage I and Stage II objectives):

.. math::

    c_{goal}(T, T_{ref}) = \\sum_{j=1}^{m} \\lVert T p_j - T_{ref} p_j \\rVert^2 .

Exact compact form (ours, used by the solvers): with A = R − R_ref, b = t − t_ref, the centroid
:math:`\\bar p` and the scatter :math:`S = \\sum_j (p_j - \\bar p)(p_j - \\bar p)^T = U\\,
\\mathrm{diag}(s)\\,U^T`,

.. math::

    c_{goal} = m \\lVert A\\bar p + b \\rVert^2 + \\sum_{k=1}^{3} s_k \\lVert A u_k \\rVert^2,

so the m-point cost is the squared norm of 12 residuals
:math:`r = (\\sqrt m\\,(T\\bar p - T_{ref}\\bar p),\\ \\sqrt{s_k}\\,(R - R_{ref})u_k)` whatever m
is. The two are equal to rounding (tested).

Velocity cost (Stage II): :math:`\\sum_i \\lVert \\dot q_i \\rVert^2` with
:math:`\\dot q_i = (q_{i+1} - q_i)/\\Delta t_i`.

Collision cost (Stage II, ours in its exact shape; the paper uses a signed-distance-field cost
on robot surface points): over collision spheres s with centre c_s(q) and radius ρ_s, and the
scene distance field d(·),

.. math::

    c_{collision} = \\sum_s \\max(0,\\ \\rho_s + \\epsilon - d(c_s(q)))^2
                  + \\sum_{(a,b)} \\max(0,\\ \\rho_a + \\rho_b + \\epsilon_{self}
                    - \\lVert c_a - c_b \\rVert)^2 .
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import InputError
from .config import GripperPointsConfig

# ---------------------------------------------------------------- gripper points

def sample_gripper_points(cfg: GripperPointsConfig | None = None) -> np.ndarray:
    """m points (m, 3) on a simplified Fetch gripper surface, in gripper_link coordinates.

    The shape (ours, from the Fetch gripper's published dimensions): a palm box behind the
    fingers (x ∈ [−0.13, −0.03] m, |y| ≤ 0.06, |z| ≤ 0.03) and two finger pads
    (x ∈ [−0.03, 0.03], z ∈ [−0.015, 0.015]) at y = ±opening/2. Points are drawn uniformly on
    the box surfaces, area-weighted, with a fixed seed, so the cost is deterministic.
    """
    cfg = cfg or GripperPointsConfig()
    return _sample_points_cached(cfg.m, cfg.seed, cfg.opening).copy()


@lru_cache(maxsize=16)
def _sample_points_cached(m: int, seed: int, opening: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    boxes = [
        (np.array([-0.13, -0.06, -0.03]), np.array([-0.03, 0.06, 0.03])),  # palm
        (np.array([-0.03, opening / 2, -0.015]), np.array([0.03, opening / 2 + 0.012, 0.015])),
        (np.array([-0.03, -opening / 2 - 0.012, -0.015]), np.array([0.03, -opening / 2, 0.015])),
    ]
    faces = []  # (origin, edge_u, edge_v)
    for lo, hi in boxes:
        d = hi - lo
        for ax in range(3):
            u, v = [a for a in range(3) if a != ax]
            eu, ev = np.zeros(3), np.zeros(3)
            eu[u], ev[v] = d[u], d[v]
            for side in (0.0, 1.0):
                o = lo.copy()
                o[ax] += side * d[ax]
                faces.append((o, eu, ev))
    areas = np.array([np.linalg.norm(np.cross(eu, ev)) for _, eu, ev in faces])
    idx = rng.choice(len(faces), size=m, p=areas / areas.sum())
    st = rng.uniform(size=(m, 2))
    pts = np.array([faces[f][0] + s * faces[f][1] + t * faces[f][2] for f, (s, t) in zip(idx, st)])
    return pts


def gripper_points_from_mesh(path, m: int = 200, seed: int = 0) -> np.ndarray:
    """m points sampled on a gripper mesh file (trimesh), e.g. the HRT1 gripper_objs meshes."""
    import trimesh

    mesh = trimesh.load(path, force="mesh")
    pts, _ = trimesh.sample.sample_surface(mesh, m, seed=seed)
    return np.asarray(pts, dtype=np.float64)


@dataclass(frozen=True)
class GoalModel:
    """The compact, exact form of c_goal for a fixed point set (see the module docstring).

    ``centroid`` (3,), ``axes`` (3, 3) columns u_k, ``weights`` (4,) = (√m, √s_1, √s_2, √s_3).
    """

    centroid: np.ndarray
    axes: np.ndarray
    weights: np.ndarray
    m: int

    @classmethod
    def from_points(cls, points: np.ndarray) -> GoalModel:
        P = np.asarray(points, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 1 or not np.all(np.isfinite(P)):
            raise InputError(f"gripper points: expected finite (m, 3), got {P.shape}")
        c = P.mean(axis=0)
        S = (P - c).T @ (P - c)
        s, U = np.linalg.eigh(S)
        s = np.clip(s, 0.0, None)
        return cls(centroid=c, axes=U, weights=np.concatenate([[np.sqrt(len(P))], np.sqrt(s)]),
                   m=len(P))

    def features(self, T: np.ndarray) -> np.ndarray:
        """Weighted features f(T) (..., 12): c_goal(T1, T2) = ‖f(T1) − f(T2)‖²."""
        R, t = T[..., :3, :3], T[..., :3, 3]
        pc = R @ self.centroid + t
        Ru = R @ self.axes  # (..., 3, 3), column k = R u_k
        f = np.concatenate([self.weights[0] * pc,
                            (np.swapaxes(Ru, -1, -2) * self.weights[1:, None]).reshape(T.shape[:-2] + (9,))],
                           axis=-1)
        return f

    def residual_jac(self, T: np.ndarray, J: np.ndarray, f_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals r = f(T(q)) − f_ref (B, 12) and dr/dq (B, 12, n).

        ``J`` (B, 6, n) is the world-aligned gripper Jacobian (rows v, ω) at the gripper origin.
        """
        R = T[:, :3, :3]
        f = self.features(T)
        Jv, Jw = J[:, :3], J[:, 3:]
        a = R @ self.centroid  # lever from gripper origin to the centroid
        # d(R c + t) = Jv - [a]x Jw ;  d(R u) = -[R u]x Jw
        rows = [self.weights[0] * (Jv - _skew_mul(a, Jw))]
        Ru = R @ self.axes
        for k in range(3):
            rows.append(-self.weights[1 + k] * _skew_mul(Ru[:, :, k], Jw))
        return f - f_ref, np.concatenate(rows, axis=1)


def _skew_mul(a: np.ndarray, M: np.ndarray) -> np.ndarray:
    """[a]x @ M for a (B, 3) and M (B, 3, n) (np.cross along axis 1, without its axis shuffling)."""
    out = np.empty(M.shape)
    a0, a1, a2 = a[:, 0, None], a[:, 1, None], a[:, 2, None]
    out[:, 0] = a1 * M[:, 2] - a2 * M[:, 1]
    out[:, 1] = a2 * M[:, 0] - a0 * M[:, 2]
    out[:, 2] = a0 * M[:, 1] - a1 * M[:, 0]
    return out


def c_goal_points(T: np.ndarray, T_ref: np.ndarray, points: np.ndarray) -> np.ndarray:
    """c_goal by its definition: Σ_j ‖T p_j − T_ref p_j‖² (batched over leading axes)."""
    P = np.asarray(points, dtype=np.float64)
    a = np.einsum("...ij,mj->...mi", T[..., :3, :3], P) + T[..., None, :3, 3]
    b = np.einsum("...ij,mj->...mi", T_ref[..., :3, :3], P) + T_ref[..., None, :3, 3]
    return np.sum((a - b) ** 2, axis=(-1, -2))


def standoff_pose(T_be: np.ndarray, distance: float) -> np.ndarray:
    """The pose ``distance`` metres back along the gripper's approach axis (gripper_link x)."""
    T = np.array(T_be, dtype=np.float64, copy=True)
    T[:3, 3] -= distance * T[:3, 0]
    return T
