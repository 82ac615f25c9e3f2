"""Evidence about a pose beyond its own fit: free-space violations and rotational symmetry.

**Free space** (:func:`free_space_violations`). A correct ΔT puts every demo surface point
either on the live surface or behind it (occluded), never in front of what the live camera sees:
the camera looked through that place. Each demo cloud point d (voxel-filtered) goes to each live
camera j, p = T_cj_ref · ΔT · d, and projects to pixel (u, v) at depth z; with Z̲ the nearest valid
live depth in a (2w+1)² window around (u, v) (a lateral tolerance at silhouettes), the point
violates free space when::

    z + δ(z) < Z̲(u, v),       δ(z) = ``margin`` + 3 σ_z(z),   σ_z(z) = 1.2 mm + 1.9 mm · (z − 0.4)²

(σ_z: Kinect axial noise, Nguyen et al. 2012). The share of violating points among those that
project onto valid depth is a gross-error signal that neither occlusion nor a small view
overlap raises (points the live camera cannot see fall behind the visible surface).

**Rotational symmetry** (:func:`rotational_slippage`). A surface is rotationally symmetric
about an axis when turning it about that axis slides it along itself (slippage analysis,
Gelfand & Guibas 2004). With the points centred on their mean and scaled by their RMS radius
L, each point p with normal n moves off the surface by n · (ω × p + v) = (p × n) · ω + n · v
under the twist (ω, v); with J_k = [p_k × n_k, n_k] and C = Σ J_kᵀ J_k / n = [[A, B], [Bᵀ, D]],
the least constrained rotation (the translation adapting: v = −D⁻¹ Bᵀ ω) is the unit ω
minimising ωᵀ (A − B D⁻¹ Bᵀ) ω, the smallest eigenvector of the Schur complement. Its value
λ_rot (the mean squared normal motion per radian, in units of L²) is near the noise for a
bottle, plate or ball and of order 0.1 for a box; the axis passes through L · (ω × v) (the
pitch ω · v removed, as an axial slide is free on a cylinder anyway).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np

from .icp import Cloud


def depth_sigma(z: np.ndarray) -> np.ndarray:
    """Axial depth noise σ_z [m] of a Kinect-like sensor at depth z [m] (Nguyen et al. 2012)."""
    return 0.0012 + 0.0019 * (np.asarray(z) - 0.4) ** 2


@dataclasses.dataclass(frozen=True)
class Visibility:
    """``free``: share of the checked demo points in the live cameras' free space; ``hidden``:
    share of the checked points facing the camera that lie, outside the object's mask, behind
    everything it sees around them; ``checked`` / ``facing``: the points each share is of
    (summed over the live frames)."""

    free: float
    hidden: float
    checked: int
    facing: int


def visibility_violations(T: np.ndarray, demo: Cloud | np.ndarray, live_depths: Sequence[np.ndarray],
                          live_T_ref_c: Sequence[np.ndarray | None], K_live: np.ndarray,
                          live_masks: Sequence[np.ndarray] | None = None, *, window: int = 2, margin: float = 0.01,
                          hidden_margin: float = 0.03, facing_cos: float = 0.3) -> Visibility:
    """Free-space (module docstring) and hidden-surface violations of the pose ``T``.

    Hidden (needs the normals of a :class:`Cloud` and the live masks): a demo point whose
    outward normal n (the demo cloud's normals face the demo camera, i.e. out of the object)
    faces the live camera after the pose (R n · p̂ < −``facing_cos``), that projects outside the
    object's live mask (grown by ``window`` px) and lies behind the farthest live depth Z̄ of its
    window, z − ``hidden_margin`` − 3σ_z > Z̄: the pose buries it in the table or behind another
    surface. (Inside the mask the object may hide its own inner faces: a bin's far wall.)"""
    if isinstance(demo, Cloud):
        D, nD = demo.points, demo.normals
    else:
        D, nD = np.asarray(demo, float).reshape(-1, 3), None
    if len(D) == 0:
        return Visibility(0.0, 0.0, 0, 0)
    X = D @ T[:3, :3].T + T[:3, 3]  # live reference camera
    N = None if nD is None else nD @ T[:3, :3].T
    k = 2 * window + 1
    kernel = np.ones((k, k), np.uint8)
    free = hidden = checked = facing = 0
    masks = [None] * len(live_depths) if live_masks is None else live_masks
    for depth, T_ref_c, mask in zip(live_depths, live_T_ref_c, masks):
        depth = np.asarray(depth, np.float32)
        H, W = depth.shape
        Xc = X if T_ref_c is None else (X - T_ref_c[:3, 3]) @ T_ref_c[:3, :3]
        z = Xc[:, 2]
        u = np.round(K_live[0, 0] * Xc[:, 0] / np.maximum(z, 1e-6) + K_live[0, 2]).astype(int)
        v = np.round(K_live[1, 1] * Xc[:, 1] / np.maximum(z, 1e-6) + K_live[1, 2]).astype(int)
        sel = (z > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        if not sel.any():
            continue
        valid_d = depth > 0.1
        # nearest / farthest valid depth around each pixel (invalid: no evidence either way)
        near = cv2.erode(np.where(valid_d, depth, np.inf).astype(np.float32), kernel, borderType=cv2.BORDER_REPLICATE)
        far = cv2.dilate(np.where(valid_d, depth, -np.inf).astype(np.float32), kernel,
                         borderType=cv2.BORDER_REPLICATE)
        zp, uu, vv = z[sel], u[sel], v[sel]
        Zn, Zf = near[vv, uu], far[vv, uu]
        ok = np.isfinite(Zn)
        sig3 = 3.0 * depth_sigma(zp)
        checked += int(ok.sum())
        free += int((ok & (zp + margin + sig3 < Zn)).sum())
        if N is not None and mask is not None:
            Nc = N[sel] if T_ref_c is None else N[sel] @ T_ref_c[:3, :3]
            ray = Xc[sel] / np.linalg.norm(Xc[sel], axis=1, keepdims=True)
            grown = cv2.dilate(np.asarray(mask, np.uint8), kernel) > 0
            fac = ok & (np.einsum("ni,ni->n", Nc, ray) < -facing_cos)
            facing += int(fac.sum())
            hidden += int((fac & ~grown[vv, uu] & (zp - hidden_margin - sig3 > Zf)).sum())
    return Visibility(free / checked if checked else 0.0, hidden / facing if facing else 0.0, checked, facing)


def free_space_violations(T: np.ndarray, demo_points: np.ndarray, live_depths: Sequence[np.ndarray],
                          live_T_ref_c: Sequence[np.ndarray | None], K_live: np.ndarray, *, window: int = 2,
                          margin: float = 0.01) -> tuple[float, int]:
    """(share of the (voxel-filtered) demo points in the live cameras' free space, points
    checked): module docstring."""
    vis = visibility_violations(T, np.asarray(demo_points, float), live_depths, live_T_ref_c, K_live, window=window,
                                margin=margin)
    return vis.free, vis.checked


@dataclasses.dataclass(frozen=True)
class Slippage:
    """``ratio``: λ_rot (module docstring; small: turning about ``axis`` slides the surface along
    itself); ``axis`` (3,) unit and ``point`` (3,) [m] on it, in the cloud's frame; ``radius``
    [m] the RMS distance of the points from the axis; ``n`` the points used."""

    ratio: float
    axis: np.ndarray
    point: np.ndarray
    radius: float
    n: int


def rotational_slippage(cloud: Cloud) -> Slippage | None:
    """The least constrained rotation of a surface (module docstring): ``cloud`` voxel-filtered
    points with normals; None for < 30 points."""
    P, nrm = cloud.points, cloud.normals
    if len(P) < 30:
        return None
    c = P.mean(0)
    L = float(np.sqrt(np.mean(np.sum((P - c) ** 2, axis=1))))
    if L <= 1e-6:
        return None
    p = (P - c) / L
    J = np.concatenate([np.cross(p, nrm), nrm], 1)
    C = J.T @ J / len(J)
    A, B, Dm = C[:3, :3], C[:3, 3:], C[3:, 3:]
    Dinv = np.linalg.pinv(Dm + 1e-9 * np.eye(3))
    S = A - B @ Dinv @ B.T
    _, vec = np.linalg.eigh(0.5 * (S + S.T))
    w = vec[:, 0]
    v = -Dinv @ B.T @ w
    v -= np.dot(v, w) * w  # no pitch: an axial slide does not change a surface of revolution's fit
    xi = np.concatenate([w, v])
    ratio = float(xi @ C @ xi)
    point = c + L * np.cross(w, v)
    d = P - point
    radius = float(np.sqrt(np.mean(np.sum(d * d, axis=1) - (d @ w) ** 2)))
    return Slippage(ratio, w, point, radius, len(P))


def symmetry_axis(demo: Slippage | None, live: Slippage | None, T: np.ndarray, max_ratio: float,
                  max_angle: float = float(np.deg2rad(15.0)), max_offset: float = 0.01) -> dict:
    """Rotational symmetry of the object and the agreement of its axes under ΔT = ``T``.

    ``symmetric``: both the demo and the live cloud slip about some axis (ratios below
    ``max_ratio``): a property of the object, whatever the pose. ``sym_consistent``: the demo
    axis mapped by T lies within ``max_angle`` of the live one and its point within
    max(``max_offset``, radius / 4) of the live axis line: evidence for the pose. Also
    ``sym_ratio`` (the larger ratio), ``sym_angle_deg``, ``sym_offset_m``, ``sym_radius_m`` and
    the live axis (``sym_axis``, ``sym_point``, live reference camera)."""
    out = {"symmetric": False, "sym_consistent": False, "sym_ratio": float("nan"), "sym_angle_deg": float("nan"),
           "sym_offset_m": float("nan"), "sym_radius_m": float("nan"), "sym_axis": None, "sym_point": None}
    if demo is None or live is None:
        return out
    a_d = T[:3, :3] @ demo.axis
    c_d = T[:3, :3] @ demo.point + T[:3, 3]
    ang = float(np.arccos(min(1.0, abs(float(np.dot(a_d, live.axis))))))
    r = c_d - live.point
    off = float(np.linalg.norm(r - np.dot(r, live.axis) * live.axis))
    ratio = max(demo.ratio, live.ratio)
    out.update(sym_ratio=ratio, sym_angle_deg=float(np.degrees(ang)), sym_offset_m=off, sym_radius_m=live.radius,
               sym_axis=live.axis.tolist(), sym_point=live.point.tolist(), symmetric=bool(ratio <= max_ratio),
               sym_consistent=bool(ang <= max_angle and off <= max(max_offset, 0.25 * live.radius)))
    return out
