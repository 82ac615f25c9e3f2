"""SE(3) and SO(3) helpers over numpy arrays (float64).

Conventions (DESIGN.md §3): ``T_ba`` is the pose of frame {a} in frame {b}; compose as
``T_ca = T_cb @ T_ba``. Quaternions are named by their order at every boundary: functions take
an explicit ``order="wxyz"`` (viser) or ``order="xyzw"`` (scipy, ROS). Everything accepts a
single transform (4, 4) or a batch (..., 4, 4) unless said otherwise.
"""
from __future__ import annotations

from typing import Literal

import numpy as np

from .errors import InputError

QuatOrder = Literal["wxyz", "xyzw"]

_RIGID_TOL = 1e-6  # max |R^T R - I| and |det R - 1| accepted as a rotation


def _as_array(x, name: str, tail: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape[a.ndim - len(tail):] != tail:
        raise InputError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {a.shape}")
    return a


def make_T(R=None, t=None) -> np.ndarray:
    """Homogeneous transform from a rotation (..., 3, 3) and a translation (..., 3)."""
    R = np.eye(3) if R is None else _as_array(R, "R", (3, 3))
    t = np.zeros(3) if t is None else _as_array(t, "t", (3,))
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T) -> np.ndarray:
    """Inverse of a rigid transform, using R^T rather than a general matrix inverse."""
    T = _as_array(T, "T", (4, 4))
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def compose(*Ts) -> np.ndarray:
    """``compose(T_ab, T_bc, T_cd) = T_ab @ T_bc @ T_cd``."""
    if not Ts:
        return np.eye(4)
    out = _as_array(Ts[0], "T", (4, 4))
    for T in Ts[1:]:
        out = out @ _as_array(T, "T", (4, 4))
    return out


def transform_points(T, p) -> np.ndarray:
    """Apply T (4, 4) to points p (..., 3)."""
    T = _as_array(T, "T", (4, 4))
    p = _as_array(p, "points", (3,))
    return p @ T[:3, :3].T + T[:3, 3]


def check_rigid(T, name: str = "T", tol: float = _RIGID_TOL) -> np.ndarray:
    """Return T as float64 (..., 4, 4) or raise InputError naming what is wrong.

    Rejects NaN/inf, a bottom row other than [0 0 0 1], and rotations that are not orthonormal
    with determinant +1 (within ``tol``).
    """
    T = _as_array(T, name, (4, 4))
    if not np.all(np.isfinite(T)):
        bad = np.argwhere(~np.isfinite(T).all(axis=(-1, -2)).reshape(-1))
        raise InputError(f"{name}: contains NaN or inf (first bad index {int(bad[0][0]) if bad.size else 0})")
    bottom = T[..., 3, :]
    if np.abs(bottom - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        raise InputError(f"{name}: bottom row must be [0 0 0 1], got {bottom.reshape(-1, 4)[0]}")
    R = T[..., :3, :3]
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-1, -2))
    det = np.linalg.det(R)
    bad = (ortho > tol) | (np.abs(det - 1.0) > tol)
    if np.any(bad):
        i = int(np.argwhere(bad.reshape(-1))[0][0])
        raise InputError(
            f"{name}: not a rigid transform at index {i} "
            f"(|R^T R - I| = {ortho.reshape(-1)[i]:.2e}, det R = {det.reshape(-1)[i]:.6f})"
        )
    return T


# ---------------------------------------------------------------- rotations

def skew(v) -> np.ndarray:
    v = _as_array(v, "v", (3,))
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [np.stack([z, -v[..., 2], v[..., 1]], -1),
         np.stack([v[..., 2], z, -v[..., 0]], -1),
         np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def so3_exp(w) -> np.ndarray:
    """Rotation matrix of the rotation vector w (..., 3) (Rodrigues)."""
    w = _as_array(w, "w", (3,))
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    A = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    B = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + A * K + B * (K @ K)


def so3_log(R) -> np.ndarray:
    """Rotation vector (..., 3) of R (..., 3, 3); robust near 0 and near pi."""
    return quat_to_rotvec(rot_to_quat(R, order="wxyz"), order="wxyz")


def rotation_angle(R) -> np.ndarray:
    """Geodesic angle of R in [0, pi], computed stably from the quaternion."""
    q = rot_to_quat(R, order="wxyz")
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def rot_to_quat(R, order: QuatOrder) -> np.ndarray:
    """Unit quaternion (w >= 0) of R, returned in the requested component order."""
    R = _as_array(R, "R", (3, 3))
    m = R.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    tr = np.trace(m, axis1=1, axis2=2)
    # Shepperd's method: pick the largest of w, x, y, z to divide by.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], 1)
    k = np.argmax(cand, 1)
    for i in range(m.shape[0]):
        M = m[i]
        if k[i] == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr[i], 1e-300))
            q[i] = [0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s]
        elif k[i] == 1:
            s = 2.0 * np.sqrt(max(1.0 + M[0, 0] - M[1, 1] - M[2, 2], 1e-300))
            q[i] = [(M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s]
        elif k[i] == 2:
            s = 2.0 * np.sqrt(max(1.0 + M[1, 1] - M[0, 0] - M[2, 2], 1e-300))
            q[i] = [(M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + M[2, 2] - M[0, 0] - M[1, 1], 1e-300))
            q[i] = [(M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q = q.reshape(R.shape[:-2] + (4,))
    return _reorder_out(q, order)


def quat_to_rot(q, order: QuatOrder) -> np.ndarray:
    """Rotation matrix of a quaternion given in ``order``; normalises, rejects zero norm."""
    q = _reorder_in(_as_array(q, "q", (4,)), order)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n < 1e-12):
        raise InputError("quaternion: must be finite with non-zero norm")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_to_rotvec(q, order: QuatOrder) -> np.ndarray:
    q = _reorder_in(_as_array(q, "q", (4,)), order)
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    scale = np.where(s < 1e-12, 2.0 / np.maximum(q[..., :1], 1e-12), angle / np.maximum(s, 1e-300))
    return v * scale


def _reorder_in(q: np.ndarray, order: QuatOrder) -> np.ndarray:
    if order == "wxyz":
        return q
    if order == "xyzw":
        return q[..., [3, 0, 1, 2]]
    raise InputError(f"quaternion order must be 'wxyz' or 'xyzw', got {order!r}")


def _reorder_out(q_wxyz: np.ndarray, order: QuatOrder) -> np.ndarray:
    if order == "wxyz":
        return q_wxyz
    if order == "xyzw":
        return q_wxyz[..., [1, 2, 3, 0]]
    raise InputError(f"quaternion order must be 'wxyz' or 'xyzw', got {order!r}")


def T_to_pos_quat(T, order: QuatOrder) -> tuple[np.ndarray, np.ndarray]:
    T = _as_array(T, "T", (4, 4))
    return T[..., :3, 3].copy(), rot_to_quat(T[..., :3, :3], order)


def pos_quat_to_T(p, q, order: QuatOrder) -> np.ndarray:
    return make_T(quat_to_rot(q, order), p)


def rpy_to_rot(rpy) -> np.ndarray:
    """URDF convention: R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    r, p, y = np.asarray(rpy, dtype=np.float64)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def rot_to_rpy(R) -> np.ndarray:
    """Inverse of :func:`rpy_to_rot` (roll, pitch, yaw)."""
    R = _as_array(R, "R", (3, 3))
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(np.cos(pitch)) < 1e-9:  # gimbal lock: put everything into yaw
        return np.array([0.0, pitch, np.arctan2(-R[0, 1], R[1, 1])])
    return np.array([np.arctan2(R[2, 1], R[2, 2]), pitch, np.arctan2(R[1, 0], R[0, 0])])


def rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def planar_T(x: float, y: float, theta: float) -> np.ndarray:
    """Base pose (x, y, θ) on the floor as a 4x4 transform."""
    return make_T(rot_z(theta), [x, y, 0.0])


# ---------------------------------------------------------------- interpolation and errors

def quat_slerp(q0, q1, s, order: QuatOrder) -> np.ndarray:
    """Spherical linear interpolation, shortest arc; s in [0, 1] (scalar or array)."""
    a = _reorder_in(_as_array(q0, "q0", (4,)), order)
    b = _reorder_in(_as_array(q1, "q1", (4,)), order)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    s = np.asarray(s, dtype=np.float64)[..., None]
    d = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    omega = np.arccos(np.clip(d, -1.0, 1.0))
    so = np.sin(omega)
    lin = so < 1e-9
    wa = np.where(lin, 1.0 - s, np.sin((1.0 - s) * omega) / np.where(lin, 1.0, so))
    wb = np.where(lin, s, np.sin(s * omega) / np.where(lin, 1.0, so))
    q = wa * a + wb * b
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return _reorder_out(q, order)


def slerp_T(T0, T1, s) -> np.ndarray:
    """Interpolate two poses: rotation by SLERP and translation linearly, with the same weight s."""
    T0 = _as_array(T0, "T0", (4, 4))
    T1 = _as_array(T1, "T1", (4, 4))
    q = quat_slerp(rot_to_quat(T0[..., :3, :3], "wxyz"), rot_to_quat(T1[..., :3, :3], "wxyz"), s, "wxyz")
    s_arr = np.asarray(s, dtype=np.float64)[..., None]
    t = (1.0 - s_arr) * T0[..., :3, 3] + s_arr * T1[..., :3, 3]
    return make_T(quat_to_rot(q, "wxyz"), t)


def pose_error(T_a, T_b) -> tuple[np.ndarray, np.ndarray]:
    """Translation error ‖t_a − t_b‖ [m] and geodesic rotation angle ∠(R_aᵀ R_b) [rad]."""
    T_a = _as_array(T_a, "T_a", (4, 4))
    T_b = _as_array(T_b, "T_b", (4, 4))
    dt = np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)
    dR = np.swapaxes(T_a[..., :3, :3], -1, -2) @ T_b[..., :3, :3]
    return dt, rotation_angle(dR)


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniformly distributed rotation(s), from normalised Gaussian quaternions."""
    q = rng.normal(size=(1 if n is None else n, 4))
    R = quat_to_rot(q, "wxyz")
    return R[0] if n is None else R


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_wc of an optical camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise InputError("look_at: viewing direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], 1), eye)
