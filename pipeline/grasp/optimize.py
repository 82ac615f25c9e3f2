"""Gripper pose and opening from UGCS correspondences: batched Adam in torch.

Unknowns per frame ``f`` and start ("particle") ``p``, all in the hand's sphere frame {s}
(``hand_surface``): the gripper pose ``T_se = (R, t)``, R from the continuous 6D representation
of Zhou et al. (CVPR 2019: two columns, Gram-Schmidt), and the opening ``w`` [m]. Working in {s}
keeps the result exactly equivariant: rotate or move the hand and the answer rotates or moves
with it (Adam's per-coordinate steps are not rotation invariant in the camera frame).

Gripper point ``j`` at opening ``w``: ``g_j(w) = (x_j, σ_j w / 2, z_j)`` (``gripper_surface``);
its hand partner ``h_j`` (``correspondence``), ``v_j ∈ {0, 1}`` whether it has one.

Energy (what Adam minimises, all terms in metres):

.. math::

    E_{match} = \\frac{\\sum_j v_j \\left(\\sqrt{\\lVert R g_j(w) + t - h_j \\rVert^2 + ε^2} - ε\\right)}{\\sum_j v_j}
    \\qquad \\text{(mean distance of corresponding points, smoothed at 0 by } ε)

.. math::

    E_{limit} = κ \\left( \\max(0, w_{min} - w)^2 + \\max(0, w - w_{max})^2 \\right)
    \\qquad \\text{(finger opening outside } [0, 0.1] \\text{ m; } κ \\text{ in 1/m)}

.. math::

    E_{smooth} = \\frac{λ_s}{|\\mathcal{N}|} \\sum_{(f, f+1) \\in \\mathcal{N}}
        \\lVert t^c_f - t^c_{f+1} \\rVert^2 + \\frac{\\ell^2}{2} \\lVert R^c_f - R^c_{f+1} \\rVert_F^2
    \\qquad \\text{(optional; camera-frame poses of neighbouring frames)}

``E_smooth`` couples frames, so it runs as a second phase on the best start of each frame.
``ℓ`` turns a rotation difference into metres at the pads' lever arm; ``λ_s`` is in 1/m.
The residual reported per frame is E_match itself: the pair-weighted, ε-smoothed mean distance of
corresponding points [m] (what Adam lowers; a few tenths of a mm below the plain mean distance).
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from ..errors import InputError
from ..robot.model import GRIPPER_MAX_OPENING

_CM = 0.01  # translations and the opening are optimised in centimetres (well scaled for Adam)


@dataclasses.dataclass(frozen=True)
class OptimizeConfig:
    """Adam over all frames and starts at once. The paper runs 32 starts x 300 steps per frame
    (:data:`PAPER_OPTIMIZE`); starting from the hand's sphere frame, 4 x 40 reach the same energy
    (the benchmark measures both)."""

    particles: int = 4  # starts per frame (paper: 32)
    steps: int = 40  # Adam steps (paper: 300)
    lr: float = 0.05  # Adam step size [cm] for t and w, [1] for the 6D rotation
    lr_final: float = 0.005  # cosine decay to this
    init_rot_deg: float = 12.0  # [deg] spread of the starts' rotations about {s}
    init_trans: float = 0.006  # [m] spread of the starts' translations
    init_width: float = 0.004  # [m] spread of the starts' openings about the hand's aperture
    seed: int = 0
    eps: float = 0.001  # [m] ε of the smoothed distance
    limit_weight: float = 1000.0  # [1/m] κ
    width_min: float = 0.0  # [m]
    width_max: float = float(GRIPPER_MAX_OPENING)  # [m]
    smooth_weight: float = 300.0  # [1/m] λ_s; 0 = off (the paper has no such term)
    smooth_lever: float = 0.05  # [m] ℓ
    smooth_steps: int = 30
    smooth_order: int = 2  # 1: neighbours' differences (velocities); 2: second differences (accelerations)
    smooth_lr: float = 0.01  # Adam step size of the smoothing phase [cm]
    # [m] neighbours whose sphere frames are further apart than this are not coupled (a cut
    # between recordings or a lost hand: no smoothing across it)
    smooth_break: float = 0.03
    threads: int | None = None  # torch intra-op threads (None: leave as is)

    def __post_init__(self):
        if self.particles < 1 or self.steps < 0 or self.smooth_steps < 0:
            raise InputError("OptimizeConfig: particles >= 1, steps >= 0 and smooth_steps >= 0 required")
        if self.lr <= 0 or self.lr_final <= 0:
            raise InputError("OptimizeConfig: learning rates must be positive")
        if not self.width_min < self.width_max:
            raise InputError("OptimizeConfig: width_min must be below width_max")


#: The paper's reference setting: 32 particles x 300 Adam steps per frame, no smoothness term.
PAPER_OPTIMIZE = OptimizeConfig(particles=32, steps=300, smooth_weight=0.0)


@dataclasses.dataclass(frozen=True)
class OptimizeResult:
    """Per frame: ``T_se`` (F, 4, 4) gripper_link in {s}, ``width`` (F,) [m], ``residual`` (F,)
    mean distance of corresponding points [m], ``energy`` (F,) the minimised energy,
    ``particle`` (F,) the winning start; ``seconds`` the wall time."""

    T_se: np.ndarray
    width: np.ndarray
    residual: np.ndarray
    energy: np.ndarray
    particle: np.ndarray
    seconds: float


def rotation_from_6d(r6):
    """(..., 6) -> (..., 3, 3): columns b1 = a1/|a1|, b2 = a2 ⊥ b1 normalised, b3 = b1 × b2."""
    import torch

    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def _start_rotations(rng: np.random.Generator, n: int, spread_deg: float) -> np.ndarray:
    """n rotations: the identity first, then random axes with angles ~ |N(0, spread)|."""
    from ..geometry import so3_exp

    R = np.repeat(np.eye(3)[None], n, axis=0)
    if n > 1:
        axis = rng.normal(size=(n - 1, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        ang = np.radians(spread_deg) * rng.normal(size=(n - 1, 1))
        R[1:] = so3_exp(axis * ang)
    return R


def match_energy(R, t, w, gx, gs, gz, h, v, eps: float, off=None):
    """Mean smoothed distance (...,) of corresponding points; torch tensors (see module doc).

    R (..., 3, 3), t (..., 3), w (...) [m]; gx, gs, gz (G,); h (..., G, 3); v (..., G) weights;
    ``off`` (..., G) [m] or None: each pad point pushed this much out of its pad, away from the
    other pad (the radius of the finger whose bone point it is paired with).
    Written as broadcast products (no einsum): the fastest form on a CPU.
    """
    import torch

    gy = 0.5 * w[..., None] * gs  # (..., G)
    if off is not None:
        gy = gy + off * gs
    R = R[..., None, :, :]  # (..., 1, 3, 3)
    px = R[..., 0, 0] * gx + R[..., 0, 1] * gy + R[..., 0, 2] * gz + t[..., None, 0]
    py = R[..., 1, 0] * gx + R[..., 1, 1] * gy + R[..., 1, 2] * gz + t[..., None, 1]
    pz = R[..., 2, 0] * gx + R[..., 2, 1] * gy + R[..., 2, 2] * gz + t[..., None, 2]
    d2 = (px - h[..., 0]) ** 2 + (py - h[..., 1]) ** 2 + (pz - h[..., 2]) ** 2
    d = torch.sqrt(d2 + eps * eps) - eps
    return (d * v).sum(-1) / v.sum(-1).clamp_min(1e-9)


def optimize_gripper(h_s: np.ndarray, valid: np.ndarray, gripper, width0: np.ndarray,
                     T_cs: np.ndarray | None = None, config: OptimizeConfig = OptimizeConfig(),
                     weight: np.ndarray | None = None, offset: np.ndarray | None = None) -> OptimizeResult:
    """Minimise the energy for F frames at once.

    ``h_s`` (F, G, 3): each gripper point's hand partner in {s} [m] (anything where ``valid`` (F, G)
    is False); ``gripper``: a :class:`~pipeline.grasp.gripper_surface.GripperSurface`;
    ``width0`` (F,) [m] the starting opening (the hand's aperture); ``T_cs`` (F, 4, 4): {s} in
    the camera, needed only for the smoothness term (frames given in time order).
    ``weight`` (F, G): optional weight of each pair in E_match (default 1 where valid);
    ``offset`` (F, G) [m]: optional pad offset of each pair (:func:`match_energy`; default 0).
    """
    import torch

    t0 = time.perf_counter()
    h_s = np.asarray(h_s, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    F, G = valid.shape
    if h_s.shape != (F, G, 3) or gripper.num_points != G:
        raise InputError(f"optimize_gripper: h_s {h_s.shape}, valid {valid.shape} and gripper ({gripper.num_points} points) disagree")
    if config.threads:
        torch.set_num_threads(int(config.threads))
    if F == 0:
        e = np.zeros(0)
        return OptimizeResult(np.zeros((0, 4, 4)), e, e, e, np.zeros(0, dtype=int), 0.0)
    P, cfg = config.particles, config
    dt = torch.float32
    rng = np.random.default_rng(cfg.seed)
    R0 = _start_rotations(rng, P, cfg.init_rot_deg)  # the same starts for every frame: equivariant
    t0_ = np.zeros((P, 3))
    w0_ = np.zeros(P)
    if P > 1:
        t0_[1:] = rng.normal(scale=cfg.init_trans, size=(P - 1, 3))
        w0_[1:] = rng.normal(scale=cfg.init_width, size=P - 1)
    w_init = np.clip(np.asarray(width0, dtype=np.float64), cfg.width_min, cfg.width_max)[:, None] + w0_[None]

    with torch.no_grad():
        r6 = torch.tensor(np.concatenate([R0[:, :, 0], R0[:, :, 1]], -1), dtype=dt)[None].repeat(F, 1, 1)
        t = torch.tensor(t0_ / _CM, dtype=dt)[None].repeat(F, 1, 1)
        w = torch.tensor(w_init / _CM, dtype=dt)
    r6.requires_grad_(True)
    t.requires_grad_(True)
    w.requires_grad_(True)
    gx = torch.tensor(gripper.x, dtype=dt)
    gs = torch.tensor(gripper.side, dtype=dt)
    gz = torch.tensor(gripper.z, dtype=dt)
    h = torch.tensor(np.where(valid[..., None], h_s, 0.0), dtype=dt)[:, None]  # (F, 1, G, 3)
    wv = valid.astype(np.float64) if weight is None else np.where(valid, np.asarray(weight, dtype=np.float64), 0.0)
    v = torch.tensor(wv, dtype=dt)[:, None]  # (F, 1, G)
    off = None if offset is None else torch.tensor(np.where(valid, offset, 0.0), dtype=dt)[:, None]
    kappa, wmin, wmax = cfg.limit_weight, cfg.width_min, cfg.width_max

    def energy(r6_, t_, w_):
        w_m = w_ * _CM
        E = match_energy(rotation_from_6d(r6_), t_ * _CM, w_m, gx, gs, gz, h, v, cfg.eps, off)
        lim = torch.relu(wmin - w_m) ** 2 + torch.relu(w_m - wmax) ** 2
        return E + kappa * lim, E

    opt = torch.optim.Adam([r6, t, w], lr=cfg.lr)
    for k in range(cfg.steps):
        lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1.0 + math.cos(math.pi * k / max(cfg.steps, 1)))
        for group in opt.param_groups:
            group["lr"] = lr
        opt.zero_grad(set_to_none=True)
        total, _ = energy(r6, t, w)
        total.sum().backward()
        opt.step()
    with torch.no_grad():
        total, _ = energy(r6, t, w)
        best = torch.argmin(total, dim=1)  # (F,)
        idx = torch.arange(F)
        r6_b, t_b, w_b = r6[idx, best].clone(), t[idx, best].clone(), w[idx, best].clone()

    if cfg.smooth_weight > 0 and cfg.smooth_steps > 0 and T_cs is not None and F > 1:
        r6_b, t_b, w_b = _smooth_phase(r6_b, t_b, w_b, energy, np.asarray(T_cs, dtype=np.float64), cfg)

    with torch.no_grad():
        R = rotation_from_6d(r6_b[:, None])[:, 0]
        total, _ = energy(r6_b[:, None], t_b[:, None], w_b[:, None])
        wm = (w_b * _CM)[:, None]
        gy = 0.5 * wm * gs + (0.0 if off is None else off[:, 0] * gs)
        g = torch.stack([gx.expand(F, G), gy, gz.expand(F, G)], -1)
        p = torch.einsum("fij,fgj->fgi", R, g) + (t_b * _CM)[:, None]
        d = torch.sqrt(((p - h[:, 0]) ** 2).sum(-1) + cfg.eps ** 2) - cfg.eps
        resid = (d * v[:, 0]).sum(-1) / v[:, 0].sum(-1).clamp_min(1e-9)  # weighted as in E_match
    T_se = np.zeros((F, 4, 4))
    T_se[:, :3, :3] = R.double().numpy()
    T_se[:, :3, 3] = (t_b * _CM).double().numpy()
    T_se[:, 3, 3] = 1.0
    return OptimizeResult(T_se, (w_b * _CM).double().numpy(), resid.double().numpy(),
                          total[:, 0].double().numpy(), best.numpy().astype(int), time.perf_counter() - t0)


def _smooth_phase(r6_b, t_b, w_b, energy, T_cs: np.ndarray, cfg: OptimizeConfig):
    """Second phase: every frame's best start, jointly, with E_smooth between neighbours."""
    import torch

    dt = r6_b.dtype
    Rc = torch.tensor(T_cs[:, :3, :3], dtype=dt)
    tc = torch.tensor(T_cs[:, :3, 3], dtype=dt)
    r6_b = r6_b.clone().requires_grad_(True)
    t_b = t_b.clone().requires_grad_(True)
    w_b = w_b.clone().requires_grad_(True)
    opt = torch.optim.Adam([r6_b, t_b, w_b], lr=cfg.smooth_lr)
    lam, lever = cfg.smooth_weight, cfg.smooth_lever
    jump = np.linalg.norm(T_cs[1:, :3, 3] - T_cs[:-1, :3, 3], axis=-1)
    links = torch.tensor(jump <= cfg.smooth_break, dtype=dt)  # (F-1,) neighbours coupled
    for _ in range(cfg.smooth_steps):
        opt.zero_grad(set_to_none=True)
        total, _ = energy(r6_b[:, None], t_b[:, None], w_b[:, None])
        R = rotation_from_6d(r6_b)
        R_ce = Rc @ R
        t_ce = torch.einsum("fij,fj->fi", Rc, t_b * _CM) + tc
        if cfg.smooth_order == 2 and R.shape[0] > 2:  # accelerations: constant velocity is free
            dt_ = t_ce[2:] - 2.0 * t_ce[1:-1] + t_ce[:-2]
            dR_ = R_ce[2:] - 2.0 * R_ce[1:-1] + R_ce[:-2]
        else:  # velocities
            dt_ = t_ce[1:] - t_ce[:-1]
            dR_ = R_ce[1:] - R_ce[:-1]
        link = links if dt_.shape[0] == links.shape[0] else links[1:] * links[:-1]
        dtr = (dt_ ** 2).sum(-1) * link
        drot = (dR_ ** 2).sum((-1, -2)) * link
        smooth = lam * (dtr + 0.5 * lever * lever * drot).sum()
        (total.sum() + smooth).backward()
        opt.step()
    return r6_b.detach(), t_b.detach(), w_b.detach()
