"""The DITTO-style baseline of the end-to-end benchmark (issue #9, part 4), as pure functions.

HRT1 compares against DITTO (Heppert et al. 2024): the demo's *object* trajectory, not the
hand's, is transferred, a grasp comes from a grasp sampler on the live object, the gripper stays
rigidly on the object from the grasp on, and each waypoint is reached by IK alone (waypoints
without a solution are skipped). The pieces, in the order a trial uses them:

1. :func:`object_track`: the demo object's motion in the (static) demo camera frame. With
   O_i = T_{c,o}(i) the object's pose at demo frame i and the reference (pre-grasp) frames
   where it rests, the track is D_i = O_i · O_ref⁻¹ (4x4, demo reference camera), estimated as
   the alignment's ΔT with the reference frames as "demo" and frame i as "live"
   (:func:`pipeline.align.relative_pose`, unchanged).
2. :func:`object_cloud`: the masked depth points of the live frames (live camera frame).
3. :func:`antipodal_grasps`: a simple antipodal sampler on that cloud -> gripper_link poses.
4. :func:`nearest_grasp`: the candidate nearest the transferred grasp ΔT · T_ce^demo(grasp).
5. :func:`ditto_reference`: the live gripper trajectory T_ce,i (live camera frame).
6. :func:`ditto_plan`: IK per waypoint through the planner's ``ik`` method (not rewritten).

Frames (DESIGN.md §3): {c} camera optical frame, {o} object, {e} ``gripper_link`` (x the
approach axis, the fingers close along y, z = x × y; its origin is the pad centre,
``GRIPPER_PAD_CENTER_E`` = 0). Units: metres, radians, seconds.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..align import AlignConfig, AlignmentError, RGBDFrame, relative_pose
from ..align.icp import voxel_filter
from ..align.io import resolve_object, select_demo_frames
from ..align.transfer import SIGMA_FRACTION, blend_weights
from ..errors import DemoFormatError, InputError
from ..geometry import check_rigid, invert, make_T, rotation_angle, slerp_T
from ..robot.description import FINGER_HALF_HEIGHT, FINGER_PAD_X, FINGER_THICKNESS
from ..robot.model import GRIPPER_MAX_OPENING

log = logging.getLogger(__name__)

_RIGID_TOL = 1e-5  # poses that went through float32 files or many products


# ============================================================================ 1. object track

@dataclasses.dataclass(frozen=True)
class ObjectTrack:
    """The demo object's pose change per requested demo frame (:func:`object_track`).

    ``frames`` (T,) demo frame indices; ``D`` (T, 4, 4) D_i = O_i · O_ref⁻¹ in the demo
    reference camera (the camera of ``ref_frames[0]``; the static head camera), every row
    filled in; ``ok`` (T,) True where D_i is trusted: ``static`` rows (before the grasp frame,
    identity by assumption) and unflagged estimates. ``source`` (T,) how each row was obtained:
    ``static``, ``estimate`` (ΔT from the reference frames), ``chain`` (ΔT from the previous
    trusted estimate, composed), ``interp`` (between two trusted rows: stride-skipped, failed
    or flagged), ``hold`` (before the first / after the last trusted row: the nearest one held).
    ``failed`` (T,) an estimate was attempted and failed or was flagged (and no chained one
    replaced it), ``reason`` why (also for rows a chained estimate rescued).
    ``score`` (T,) the alignment score of the estimate used or rejected (NaN: none).
    ``D_raw`` (T, 4, 4) the estimate as returned (NaN where none), flagged ones included.
    ``seconds`` (T,) wall time per row [s], ``time_s`` total [s]. ``grasp_frame``: first frame
    estimated (rows before it are static). ``T_bc_ref`` (4, 4) the reference camera in base_link.
    """

    obj: str
    frames: np.ndarray
    D: np.ndarray
    ok: np.ndarray
    source: np.ndarray
    failed: np.ndarray
    reason: tuple[str, ...]
    score: np.ndarray
    D_raw: np.ndarray
    seconds: np.ndarray
    time_s: float
    ref_frames: tuple[int, ...]
    grasp_frame: int
    T_bc_ref: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)

    def row(self, frame: int) -> int:
        """The row of demo frame ``frame`` (InputError when it was not requested)."""
        hit = np.flatnonzero(self.frames == int(frame))
        if not len(hit):
            raise InputError(f"object track of {self.obj!r}: demo frame {frame} is not in the track "
                             f"(frames {int(self.frames[0])}..{int(self.frames[-1])})")
        return int(hit[0])

    def summary(self) -> dict:
        src, n = np.unique(self.source, return_counts=True)
        return {"obj": self.obj, "rows": len(self), "ok": int(self.ok.sum()), "failed": int(self.failed.sum()),
                "sources": {str(s): int(c) for s, c in zip(src, n)}, "time_s": float(self.time_s),
                "ref_frames": list(self.ref_frames), "grasp_frame": int(self.grasp_frame)}


def _demo_frame(demo, i: int, T_bc_ref_inv: np.ndarray) -> RGBDFrame:
    # T_ref_c = (T_bc^ref)⁻¹ · T_bc^i: a camera that moved is accounted for (identity if static)
    return RGBDFrame(demo.rgb(i), demo.depth_m(i), T_bc_ref_inv @ demo.T_bc(i))


def _demo_mask(demo, obj: str, i: int, shape) -> np.ndarray:
    m = demo.mask(obj, i)
    return np.zeros(shape, bool) if m is None else m  # no mask file: not visible there


def fill_track(frames: np.ndarray, D: np.ndarray, good: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fill the rows of ``D`` (T, 4, 4) that are not ``good`` (T,) from the good ones.

    A row between two good rows a < i < b is interpolated in frame time, s = (f_i − f_a) /
    (f_b − f_a): rotation by SLERP, translation linearly (:func:`pipeline.geometry.slerp_T`);
    a row before the first / after the last good row holds that row; with no good row at all,
    identity (the object did not move). Returns (D filled, source (T,) "interp" / "hold" / "").
    """
    frames = np.asarray(frames, dtype=np.float64)
    good = np.asarray(good, dtype=bool)
    out = np.array(D, dtype=np.float64, copy=True)
    source = np.full(len(out), "", dtype="U8")
    idx = np.flatnonzero(good)
    for i in np.flatnonzero(~good):
        if not len(idx):
            out[i] = np.eye(4)
            source[i] = "hold"
            continue
        k = np.searchsorted(idx, i)
        if k == 0 or k == len(idx):
            out[i] = out[idx[0] if k == 0 else idx[-1]]
            source[i] = "hold"
            continue
        a, b = idx[k - 1], idx[k]
        s = (frames[i] - frames[a]) / (frames[b] - frames[a])
        out[i] = slerp_T(out[a], out[b], s)
        source[i] = "interp"
    return out, source


def object_track(demo_root: str | Path, obj: str, frames: Sequence[int] | None = None,
                 ref_frames: Sequence[int] | None = None, config: AlignConfig | None = None, *,
                 stride: int = 1, grasp_frame: int | None = None, chain: bool = True,
                 chain_gap: int = 4) -> ObjectTrack:
    """The demo object's pose change D_i from the reference frames to each demo frame i.

    ``demo_root`` a demo folder (DESIGN.md §4) with masks of ``obj`` (a name, or the role
    ``manipulated`` / ``secondary``) in ``out/masks/<obj>/``; ``frames`` the demo frames wanted
    (default: all), ``ref_frames`` the frames where the object rests (default: the alignment's
    own M frames before the grasp, :func:`pipeline.align.io.select_demo_frames`); ``config``
    the alignment's (default :class:`~pipeline.align.AlignConfig`).

    For each frame i ≥ ``grasp_frame`` (default: meta.json's grasp frame; 0 when it has none)
    ΔT_i = :func:`~pipeline.align.relative_pose`(reference frames, [frame i]) with both sets in
    the demo reference camera, so that O_i = ΔT_i · O_ref and D_i = ΔT_i (the paper's ΔT with
    frame i as the "live" set). Frames before the grasp frame are D_i = I without an estimate:
    the object rests until it is grasped (this is what makes the track cheap).
    ``stride`` > 1 estimates every stride-th of those frames (and the last one); the others are
    interpolated (:func:`fill_track`). A failed or flagged estimate is marked (``ok`` False,
    ``failed`` True) and, with ``chain``, retried against the previous trusted estimate j when
    it is at most ``chain_gap`` frames back (D_i = ΔT_{j→i} · D_j, ``source`` "chain": drift,
    but it follows large turns the reference view no longer matches; over a longer gap a
    two-frame estimate is wrong too often, unflagged); what still fails is interpolated between
    the trusted rows.
    """
    from ..demo_store import open_demo

    t_start = time.perf_counter()
    config = config or AlignConfig()
    if stride < 1:
        raise InputError(f"object_track: stride must be >= 1, got {stride}")
    try:
        demo = open_demo(demo_root)
    except DemoFormatError as exc:
        raise InputError(f"object_track: {exc}") from None
    name = resolve_object(demo, obj)
    if not demo.mask_dir(name).is_dir():
        known = demo.mask_objects()
        raise InputError(f"object_track: no masks of {name!r} in {demo.mask_dir(name)} (run 'hrt1 understand "
                         f"{demo.root}' first" + (f"; masks exist for: {', '.join(known)})" if known else ")"))
    F = demo.num_frames
    rows = np.arange(F) if frames is None else np.asarray(list(frames), dtype=np.int64)
    if rows.ndim != 1 or len(rows) == 0:
        raise InputError("object_track: no frames requested")
    if rows.min() < 0 or rows.max() >= F:
        raise InputError(f"object_track: frames must lie in 0..{F - 1}, got {int(rows.min())}..{int(rows.max())}")
    if np.any(np.diff(rows) <= 0):
        raise InputError("object_track: frames must be increasing and distinct")
    g = demo.meta.grasp_frame if grasp_frame is None else int(grasp_frame)
    g = 0 if g is None else int(g)
    refs = list(ref_frames) if ref_frames else select_demo_frames(demo, config.demo_frames)
    for r in refs:
        if not 0 <= int(r) < F:
            raise InputError(f"object_track: reference frame {r} is outside 0..{F - 1}")
    T_bc_ref = demo.T_bc(int(refs[0]))
    T_ref_b = invert(T_bc_ref)
    ref_f = [_demo_frame(demo, int(r), T_ref_b) for r in refs]
    shape = ref_f[0].depth_m.shape
    ref_m = [_demo_mask(demo, name, int(r), shape) for r in refs]

    T = len(rows)
    D = np.tile(np.eye(4), (T, 1, 1))
    D_raw = np.full((T, 4, 4), np.nan)
    source = np.full(T, "", dtype="U8")
    failed = np.zeros(T, bool)
    reason = [""] * T
    score = np.full(T, np.nan)
    seconds = np.zeros(T)
    static = rows < g
    source[static] = "static"
    moving = np.flatnonzero(~static)
    todo = set(moving[::stride].tolist()) | ({int(moving[-1])} if len(moving) else set())
    last_good: tuple[int, RGBDFrame, np.ndarray] | None = None  # (row, frame, mask) of a trusted estimate
    for k in sorted(todo):
        t0 = time.perf_counter()
        i = int(rows[k])
        fr, m = _demo_frame(demo, i, T_ref_b), _demo_mask(demo, name, i, shape)
        est, why = _estimate(ref_f, ref_m, fr, m, demo.K, config)
        if est is not None:
            D_raw[k], score[k] = est.T_delta, est.score
        if est is not None and not est.flagged:
            D[k], source[k] = est.T_delta, "estimate"
        else:
            failed[k], reason[k] = True, why
            if chain and last_good is not None and i - int(rows[last_good[0]]) <= chain_gap:
                j, fj, mj = last_good
                est2, why2 = _estimate([fj], [mj], fr, m, demo.K, config)
                if est2 is not None and not est2.flagged:
                    D[k], source[k], score[k] = est2.T_delta @ D[j], "chain", est2.score
                    failed[k] = False
                    reason[k] = f"{why}; chained from frame {int(rows[j])}"
                else:
                    reason[k] = f"{why}; chain from frame {int(rows[j])}: {why2}"
        if source[k] in ("estimate", "chain"):
            last_good = (k, fr, m)
        seconds[k] = time.perf_counter() - t0
    ok = np.isin(source, ("static", "estimate", "chain"))
    D, filled = fill_track(rows, D, ok)
    source = np.where(ok, source, filled)
    n_bad = int(failed.sum())
    if n_bad:
        log.info("object track of %s: %d of %d estimates failed or flagged", name, n_bad, len(todo))
    return ObjectTrack(obj=name, frames=rows, D=D, ok=ok, source=source, failed=failed, reason=tuple(reason),
                       score=score, D_raw=D_raw, seconds=seconds, time_s=time.perf_counter() - t_start,
                       ref_frames=tuple(int(r) for r in refs), grasp_frame=g, T_bc_ref=T_bc_ref)


def _estimate(ref_f, ref_m, frame, mask, K, config):
    """(RelativePose, "") or (None, reason); a flagged pose comes back with its reason."""
    try:
        est = relative_pose(ref_f, ref_m, [frame], [mask], K, config)
    except AlignmentError as exc:
        return None, f"{exc.reason.value}: {exc.message}"
    return est, (f"flagged (score {est.score:.2f})" if est.flagged else "")


# ============================================================================ 2. object cloud

def object_cloud(frames: Sequence, masks: Sequence[np.ndarray], K: np.ndarray,
                 T_c0_ci: Sequence[np.ndarray] | np.ndarray | None = None, *, voxel: float = 0.003,
                 erode: int = 2, depth_range: tuple[float, float] = (0.2, 5.0)) -> np.ndarray:
    """The masked depth points (P, 3) [m] of one object in the camera frame {c0} of frame 0.

    ``frames``: :class:`~pipeline.align.RGBDFrame` (their ``depth_m``) or depth images (H, W)
    in float metres; ``masks`` bool (H, W) per frame; ``K`` (3, 3). Each valid pixel (u, v) with
    depth z inside the mask eroded by ``erode`` px (border pixels mix object and background
    depth) and inside ``depth_range`` gives p_ci = z · K⁻¹ [u, v, 1]ᵀ, then
    p_c0 = T_c0_ci · p_ci (``T_c0_ci`` per frame; default each RGBDFrame's ``T_ref_c``, else
    identity: a static camera). The frames' points are fused and replaced by the centroid of
    each occupied ``voxel`` [m] (averages the depth noise of N static frames).
    InputError for mismatched inputs or when no point is left (an empty or depthless mask).
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"object_cloud: K must be a 3x3 camera matrix, got {np.asarray(K).tolist()}")
    if len(frames) == 0 or len(frames) != len(masks):
        raise InputError(f"object_cloud: need one mask per frame, got {len(frames)} frames and {len(masks)} masks")
    if T_c0_ci is not None and len(T_c0_ci) != len(frames):
        raise InputError(f"object_cloud: T_c0_ci has {len(T_c0_ci)} poses for {len(frames)} frames")
    pts = []
    for k, (f, m) in enumerate(zip(frames, masks)):
        depth = np.asarray(f.depth_m if isinstance(f, RGBDFrame) else f)
        if depth.ndim != 2 or depth.dtype.kind != "f":
            raise InputError(f"object_cloud: frame {k}: depth must be (H, W) float metres, got "
                             f"{depth.shape} {depth.dtype}")
        m = np.asarray(m, dtype=bool)
        if m.shape != depth.shape:
            raise InputError(f"object_cloud: mask {k} is {m.shape} but its depth image is {depth.shape}")
        if erode > 0 and m.any():
            size = 2 * erode + 1
            inner = cv2.erode(m.astype(np.uint8), np.ones((size, size), np.uint8), borderValue=0) > 0
            m = inner if inner.sum() >= 0.25 * m.sum() else m  # a thin object: keep the raw mask
        v, u = np.nonzero(m & (depth > depth_range[0]) & (depth < depth_range[1]))
        z = depth[v, u].astype(np.float64)
        p = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        T = T_c0_ci[k] if T_c0_ci is not None else (f.T_ref_c if isinstance(f, RGBDFrame) else None)
        if T is not None:
            T = check_rigid(np.asarray(T, dtype=np.float64), f"T_c0_ci[{k}]", tol=_RIGID_TOL)
            p = p @ T[:3, :3].T + T[:3, 3]
        pts.append(p)
    P = np.concatenate(pts)
    if len(P) == 0:
        raise InputError(f"object_cloud: empty cloud: the {len(frames)} masks hold no valid depth pixel "
                         f"(mask sizes {[int(np.asarray(m).sum()) for m in masks]} px)")
    if voxel > 0:
        P = voxel_filter(P, voxel, len(P), np.random.default_rng(0))
    return P


# ============================================================================ 3. antipodal sampler

@dataclasses.dataclass(frozen=True)
class AntipodalConfig:
    """The sampler's parameters (the gripper's sizes default to the Fetch's, description.py)."""

    friction_deg: float = 15.0  # [deg] half-angle θ of the friction cone at each contact
    knn: int = 16  # neighbours of the local PCA normals
    max_variation: float = 0.04  # contact seeds need surface variation λ₀ / Σλ below this (no edges)
    axis_seeds: int = 100  # centre seeds (any point), each with axis_angles closing axes ⊥ the approach
    axis_angles: int = 8  # closing axes over 180°
    pad_half: float = 0.5 * (FINGER_PAD_X[1] - FINGER_PAD_X[0])  # [m] pad half-length along x
    finger_half_height: float = FINGER_HALF_HEIGHT  # [m] pad half-height along z
    finger_thickness: float = FINGER_THICKNESS  # [m] along y
    # the pad's upper edge at or above the object's top, so the palm stays clear. Off by default:
    # the benchmark's simulator does not model the palm (nor do the synthetic tasks' own grasps:
    # the toy's pinch lies deeper than the palm allows); on for a real robot
    palm_check: bool = False
    palm_half_height: float = 0.03  # [m] |z| of the palm box (planning/costs.py)
    clearance: float = 0.005  # [m] each side between a finger and the object when open
    min_width: float = 0.01  # [m] narrower: no far side was seen (or a sheet: not for this sampler)
    patch_tol: float = 0.004  # [m] a contact patch: points this close to the extreme along y
    patch_edge: float = 0.5  # a patch wholly beyond this share of the pad's half-height, on one side: rejected
    observed_frac: float = 0.3  # share of a patch's normals in the cone to call the contact observed
    hidden_cos: float = 0.25  # a face whose normal makes cos < this with the view is unobservable
    hidden_quality: float = 0.5  # contact quality of an inferred (unobservable) contact
    min_across: int = 5  # an inferred contact needs this many normals within θ of ±y on the object
    support_tol: float = 0.005  # [m] contacts must lie this far above the cloud's lowest point (with up)
    # [deg] each contact seed's approach directions are also turned about y by these
    approach_turns_deg: tuple[float, ...] = (0.0, 30.0, -30.0, 60.0, -60.0)
    min_approach_proj: float = 0.5  # |a ⊥ y| below this: the approach is too close to y, skipped
    max_rise: float = 0.26  # with up: approaches with x · up above this (from below, > 15° up) skipped
    max_candidates: int = 5000

    def __post_init__(self):
        if not 0.0 < self.friction_deg < 90.0:
            raise InputError(f"AntipodalConfig.friction_deg must be in (0, 90), got {self.friction_deg}")
        if self.knn < 3:
            raise InputError(f"AntipodalConfig.knn must be >= 3, got {self.knn}")
        if self.axis_seeds < 0 or self.axis_angles < 1:
            raise InputError(f"AntipodalConfig: axis_seeds >= 0 and axis_angles >= 1 expected, got "
                             f"{self.axis_seeds}, {self.axis_angles}")


@dataclasses.dataclass(frozen=True)
class GraspCandidates:
    """Grasps on one cloud, best score first: ``T`` (K, 4, 4) gripper_link poses in the cloud's
    frame (origin = pad centre, x approach, y closing), ``width`` (K,) [m] distance between the
    two contacts (the object's width there; open to at least width + 2 · clearance),
    ``score`` (K,) in (0, 1], ``contacts`` (K, 2, 3) the contacts on the −y and +y fingers,
    ``observed`` (K, 2) bool: that contact's surface was seen with its normal in the friction
    cone (False: inferred on a face the camera cannot see), ``seconds`` the sampler's wall time
    [s], ``seeds`` (contact seeds, centre seeds) tried."""

    T: np.ndarray
    width: np.ndarray
    score: np.ndarray
    contacts: np.ndarray
    observed: np.ndarray
    seconds: float
    seeds: tuple[int, int]

    def __len__(self) -> int:
        return len(self.T)


def estimate_normals(points: np.ndarray, k: int = 16, viewpoint=(0.0, 0.0, 0.0),
                     orient: str = "viewpoint") -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (P, 3) by local PCA over the k nearest neighbours (the smallest eigenvector of
    their covariance), and the surface variation λ₀ / (λ₀ + λ₁ + λ₂) (P,) (0 on a plane, ~1/3
    on an isotropic blob). ``orient``: "viewpoint" turns them towards ``viewpoint`` (the camera:
    n · (v − p) ≥ 0; right for a single view), "outward" away from the cloud's centroid (a
    fused all-round cloud of a convex object, whose far faces point away from the camera)."""
    if orient not in ("viewpoint", "outward"):
        raise InputError(f"estimate_normals: orient must be 'viewpoint' or 'outward', got {orient!r}")
    P = np.asarray(points, dtype=np.float64)
    k = min(k, len(P))
    _, idx = cKDTree(P).query(P, k=k)
    nb = P[idx] - P[idx].mean(1, keepdims=True)
    w, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    n = vec[:, :, 0]
    if orient == "viewpoint":
        flip = np.einsum("ni,ni->n", n, np.asarray(viewpoint, dtype=np.float64) - P) < 0
    else:
        flip = np.einsum("ni,ni->n", n, P - P.mean(0)) < 0
    n[flip] *= -1.0
    var = w[:, 0] / np.maximum(w.sum(1), 1e-300)
    return n, var


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b of two 3-vectors (np.cross's axis handling costs more than the product here)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _perp(y: np.ndarray, refs: Sequence[np.ndarray], min_proj: float) -> list[np.ndarray]:
    """Each reference direction projected onto the plane ⊥ y (unit), where it is long enough."""
    out = []
    for r in refs:
        x0 = r - (r @ y) * y
        if np.linalg.norm(x0) >= min_proj:
            out.append(_unit(x0))
    return out


def _turns(x0: np.ndarray, axis: np.ndarray, angles: Sequence[float]) -> list[np.ndarray]:
    """x0 turned about the unit ``axis`` (⊥ x0) by each angle (Rodrigues for a perpendicular axis)."""
    c = _cross(axis, x0)
    return [np.cos(a) * x0 + np.sin(a) * c for a in angles]


def _dedupe(dirs: list[np.ndarray], cos_min: float = float(np.cos(np.deg2rad(5.0)))) -> list[np.ndarray]:
    out: list[np.ndarray] = []
    for d in dirs:
        if all(d @ o < cos_min for o in out):
            out.append(d)
    return out


@dataclasses.dataclass(frozen=True)
class _Cloud:
    """The sampler's per-call constants."""

    P: np.ndarray
    N: np.ndarray
    v: np.ndarray  # viewpoint
    up: np.ndarray
    has_up: bool
    h_floor: float  # lowest point along up [m]
    max_width: float
    cos_t: float
    cfg: AntipodalConfig


def _piece(uy: np.ndarray, at: float, gap: float) -> np.ndarray:
    """Mask of the values of ``uy`` in the run around ``at`` (the value nearest it) that no gap
    wider than ``gap`` interrupts."""
    order = np.argsort(uy, kind="stable")
    s = uy[order]
    k = int(np.argmin(np.abs(s - at)))
    breaks = np.flatnonzero(np.diff(s) > gap)  # a break after index b
    first = int(breaks[breaks < k].max()) + 1 if np.any(breaks < k) else 0
    last = int(breaks[breaks >= k].min()) if np.any(breaks >= k) else len(s) - 1
    keep = np.zeros(len(uy), bool)
    keep[order[first:last + 1]] = True
    return keep


def _evaluate(c: _Cloud, p: np.ndarray, xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], contact_seed: bool):
    """The hypotheses (reference point p, approach xs[a], closing ys[a]) of one seed: a list of
    (T, width, score, contacts, observed) for those that pass (the rules of
    :func:`antipodal_grasps`). The full-cloud steps run for all of them at once."""
    if not len(xs):
        return []
    cfg, ph, hf = c.cfg, c.cfg.pad_half, c.cfg.finger_half_height
    X, Y = np.asarray(xs), np.asarray(ys)
    Rs = np.stack([X, Y, np.cross(X, Y)], 2)  # (A, 3, 3): columns x, y, z
    U = np.matmul(c.P - p, Rs)  # (A, P, 3) gripper coordinates of every point
    reach = c.max_width + cfg.finger_thickness + cfg.clearance
    lo = -(cfg.finger_thickness + cfg.clearance) if contact_seed else -reach
    band = (U[..., 1] >= lo) & (U[..., 1] <= reach)
    absz = np.abs(U[..., 2])
    t_top = np.where(band & (absz <= cfg.palm_half_height), U[..., 0], np.inf).min(1)
    t_top = np.where(np.isfinite(t_top), t_top, 0.0)
    if cfg.palm_check:
        x_c = np.minimum(0.0, t_top + ph)  # deeper below the top than the pad reaches: skipped below
    else:
        x_c = np.zeros(len(X))
    # the closing region: the pad's slab, from the palm side down to the pad's lower end (a face
    # hidden from the camera shows only where a visible face ends above it: its top edge)
    regs = band & (absz <= hf) & (U[..., 0] <= (x_c + ph)[:, None])
    # a hidden face is taken parallel to a visible one (a box's, a cylinder's): somewhere on the
    # object a face squarely across the closing axis must have been seen
    across = (np.abs(c.N @ Y.T) >= c.cos_t).sum(0) >= cfg.min_across
    out = []
    for a in range(len(X)):
        if cfg.palm_check and t_top[a] < -2.0 * ph:
            continue  # the reference point lies deeper below the top than the pad reaches
        r = _one(c, p, Rs[a], U[a], np.flatnonzero(regs[a]), float(x_c[a]), float(t_top[a]), bool(across[a]),
                 contact_seed)
        if r is not None:
            out.append(r)
    return out


def _one(c: _Cloud, p, R, u, idx, x_c: float, t_top: float, across: bool, contact_seed: bool):
    """The rest of one hypothesis, on the points ``idx`` of its closing region."""
    cfg, ph = c.cfg, c.cfg.pad_half
    if len(idx) < 3:
        return None
    # only the piece of the object around p: a gap a finger fits into splits the region (a ring)
    idx = idx[_piece(u[idx, 1], 0.0, cfg.finger_thickness + cfg.clearance)]
    uy = u[idx, 1]
    y_lo, y_hi = float(uy.min()), float(uy.max())
    if contact_seed:
        if y_lo < -cfg.patch_tol:
            return None  # something is nearer than the seed: another seed covers that contact
        y_lo = min(y_lo, 0.0)
    w = y_hi - y_lo
    if w < cfg.min_width or w > c.max_width - 2.0 * cfg.clearance:
        return None
    y = R[:, 1]
    Pr, Nr, uz_r = c.P[idx], c.N[idx], u[idx, 2]
    qual, obs, pts = [], [], []
    for sign, ext in ((-1.0, y_lo), (1.0, y_hi)):
        rn = sign * y  # the outward normal this contact needs
        patch = np.abs(uy - ext) <= cfg.patch_tol
        uz = uz_r[patch]
        if (np.all(uz > 0) or np.all(uz < 0)) and np.abs(uz).min() > cfg.patch_edge * cfg.finger_half_height:
            return None  # the extreme is only where the slab's side cuts a face obliquely
        cont = p + R @ np.array([x_c, ext, 0.0])
        in_cone = (Nr[patch] @ rn) >= c.cos_t
        if in_cone.mean() >= cfg.observed_frac:
            n_mean = _unit(Nr[patch][in_cone].sum(0))
            qual.append(0.5 + 0.5 * (float(n_mean @ rn) - c.cos_t) / (1.0 - c.cos_t))
            obs.append(True)
            pts.append(Pr[patch][in_cone].mean(0))
        elif across and rn @ _unit(c.v - cont) < cfg.hidden_cos and float(_unit(Nr[patch].sum(0)) @ -rn) < c.cos_t:
            # unobservable (back-facing or grazing), and the patch is another face's edge (not
            # the opposite face again: the region only cut a corner)
            qual.append(cfg.hidden_quality)
            obs.append(False)
            pts.append(cont)
        else:
            return None  # a visible surface there, but not one the fingers can squeeze
    if all(obs):  # the line between the contacts, in the pad's plane (contacts slide along x)
        line = (pts[1] - pts[0]) @ R
        line[0] = 0.0
        if np.linalg.norm(line) < 1e-9 or line[1] / np.linalg.norm(line) < c.cos_t:
            return None
    c_lo, c_hi = p + R @ np.array([x_c, y_lo, 0.0]), p + R @ np.array([x_c, y_hi, 0.0])
    if c.has_up and min(float(c_lo @ c.up), float(c_hi @ c.up)) < c.h_floor + cfg.support_tol:
        return None  # a contact on the face the object rests on: the support is in the way
    overlap = float(np.clip((x_c + ph - max(x_c - ph, t_top)) / (2.0 * ph), 0.0, 1.0))
    x = R[:, 0]
    view = c.v - p
    pref = max(float(x @ -c.up), float(x @ -_unit(view)) if np.linalg.norm(view) > 1e-9 else 0.0, 0.0)
    score = qual[0] * qual[1] * overlap * (0.5 + 0.5 * pref)
    T = make_T(R, p + R @ np.array([x_c, 0.5 * (y_lo + y_hi), 0.0]))
    return T, w, score, np.stack([c_lo, c_hi]), tuple(obs)


def antipodal_grasps(points: np.ndarray, normals: np.ndarray | None = None, max_width: float = GRIPPER_MAX_OPENING,
                     n: int = 200, rng: np.random.Generator | int | None = 0, *, up=None,
                     viewpoint=(0.0, 0.0, 0.0), orient: str = "viewpoint",
                     config: AntipodalConfig = AntipodalConfig()) -> GraspCandidates:
    """Antipodal parallel-jaw grasps on an object cloud ``points`` (P, 3) (e.g. camera frame).

    Normals: ``normals`` (P, 3) outward, or local PCA (:func:`estimate_normals`) turned
    towards ``viewpoint`` (the camera; the origin of a camera-frame cloud), or away from the
    centroid with ``orient="outward"`` (an all-round cloud). Hypotheses (point p, approach x,
    closing y, z = x × y), drawn with ``rng`` (a Generator or a seed: same seed, same
    candidates):

    - ``n`` *contact seeds* p among the flat points (surface variation ≤ ``max_variation``; the
      n flattest on a curved object) with y = −n_p (into the object); approaches x from
      "from above" (−``up``, the world's up in the cloud's frame; default the optical frame's
      −y), "from the camera" (p − viewpoint) and "level" (that direction made horizontal),
      projected ⊥ y and turned about y by each of ``approach_turns_deg`` (none rising more
      than ``max_rise`` towards ``up``: nothing comes from under the object);
    - ``config.axis_seeds`` *centre seeds* p (any point) with x one of those three and
      ``config.axis_angles`` closing axes y ⊥ x over 180° (thin or curved objects whose side
      faces give few flat seeds).

    Each hypothesis, in its gripper axes u = Rᵀ (q − p) of the cloud's points q:

    - pad centre depth x_c = min(0, t + pad_half) with ``palm_check`` (t = min u_x under the
      palm: the pad's upper edge at or above the object's top, so the palm stays clear;
      deeper than 2 · pad_half below the top: skipped), else x_c = 0 (at p's depth);
    - the closing region: |u_z| ≤ finger half-height, u_x ≤ x_c + pad_half (the slab above the
      pad's lower end: a hidden face shows only where a visible one ends above it), cut to the
      piece around p that no gap a finger fits into interrupts (a ring's far side is not in
      it); its extreme points along y are the two contacts (a contact seed's own face must be
      the near one), width w = y_hi − y_lo ∈ [min_width, max_width − 2 · clearance]; the pad
      centre at (x_c, (y_lo + y_hi) / 2, 0): the pair's midpoint;
    - each contact patch (the points within ``patch_tol`` of an extreme) must reach into the
      inner ``patch_edge`` of the pad's height (a patch wholly at one side of the slab is only
      where the slab cuts a face obliquely);
    - each contact needs the outward normal ∓y: *observed* when ≥ ``observed_frac`` of its
      patch's normals lie in the friction cone θ, or, since a single view never sees the face
      opposite a visible one, *inferred* when a face with that normal could not be seen
      (cos ∠(normal, view) < ``hidden_cos``), the patch is not the opposite face again, and a
      face squarely across y was seen somewhere on the object (≥ ``min_across`` normals within
      θ of ±y: the hidden face is taken parallel to a visible one, as on a box or a cylinder);
      else rejected. Both observed: the line between them (in the pad's plane) within θ of y;
    - with ``up``: both contacts ``support_tol`` above the cloud's lowest point (none on the
      face the object rests on; fingertips are left to the planner's collision model).

    Score = q₋ · q₊ · overlap · (0.5 + 0.5 · preference): q = 0.5 + 0.5 · (cos ∠ − cos θ) /
    (1 − cos θ) for an observed contact, ``hidden_quality`` for an inferred one; overlap the
    share of the pad below the object's top; preference = max(x · (−up), x · view, 0).
    Returns :class:`GraspCandidates` best first (at most ``config.max_candidates``).
    InputError: an empty / non-finite cloud, bad normals, or no candidate within ``max_width``.
    """
    t_start = time.perf_counter()
    cfg = config
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"antipodal_grasps: points must be (P, 3), got {P.shape}")
    if len(P) < cfg.knn:
        raise InputError(f"antipodal_grasps: the cloud has {len(P)} points (need >= {cfg.knn}): empty or tiny mask?")
    if not np.all(np.isfinite(P)):
        raise InputError("antipodal_grasps: points contain NaN or inf")
    if not max_width > 0:
        raise InputError(f"antipodal_grasps: max_width must be positive, got {max_width}")
    v = np.asarray(viewpoint, dtype=np.float64).reshape(3)
    N, var = estimate_normals(P, cfg.knn, v, orient)  # the variation picks flat seeds either way
    if normals is not None:
        N = np.asarray(normals, dtype=np.float64)
        if N.shape != P.shape or not np.all(np.isfinite(N)):
            raise InputError(f"antipodal_grasps: normals must be finite and shaped like points {P.shape}, "
                             f"got {N.shape}")
        N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    up_v = np.array([0.0, -1.0, 0.0]) if up is None else _unit(np.asarray(up, dtype=np.float64).reshape(3))
    c = _Cloud(P, N, v, up_v, up is not None, float((P @ up_v).min()), float(max_width),
               float(np.cos(np.deg2rad(cfg.friction_deg))), cfg)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    flat = np.flatnonzero(var <= cfg.max_variation)
    if len(flat) < n:  # a curved object (ring, toy): the flattest points instead
        flat = np.argsort(var, kind="stable")[:min(n, len(P))]
    seeds = gen.choice(flat, size=min(n, len(flat)), replace=False)
    centres = gen.choice(len(P), size=min(cfg.axis_seeds, len(P)), replace=False)
    turns = np.deg2rad(np.asarray(cfg.approach_turns_deg, dtype=np.float64))

    def downward(xs):
        """Approaches that do not come up from under the object (with ``up``)."""
        return [x for x in xs if up is None or x @ up_v <= cfg.max_rise]

    def refs(p):
        """From above, from the camera, and from the camera's side level (horizontal)."""
        d = p - v
        view = _unit(d) if np.linalg.norm(d) > 1e-9 else -up_v
        level = view - (view @ up_v) * up_v
        return [-up_v, view] + ([_unit(level)] if np.linalg.norm(level) > 0.2 else [])

    found, n_hyp = [], 0
    for s in seeds:
        y = -N[s]
        xs = downward(_dedupe([t for x0 in _perp(y, refs(P[s]), cfg.min_approach_proj) for t in _turns(x0, y, turns)]))
        found += _evaluate(c, P[s], xs, [y] * len(xs), True)
        n_hyp += len(xs)
    angles = np.arange(cfg.axis_angles) * np.pi / cfg.axis_angles
    for s in centres:
        xs, ys = [], []
        for x in downward(_dedupe(refs(P[s]))):
            y0 = _unit(_cross(x, up_v if abs(x @ up_v) < 0.9 else np.array([1.0, 0.0, 0.0])))
            for y in _turns(y0, x, angles):
                xs.append(x)
                ys.append(y)
        found += _evaluate(c, P[s], xs, ys, False)
        n_hyp += len(xs)
    if not found:
        ext = P.max(0) - P.min(0)
        raise InputError(f"antipodal_grasps: no antipodal candidate within max_width={max_width:.3f} m from "
                         f"{n_hyp} hypotheses ({len(seeds)} contact + {len(centres)} centre seeds) on "
                         f"{len(P)} points (cloud extent {np.round(ext, 3).tolist()} m)")
    score = np.array([f[2] for f in found])
    order = np.argsort(-score, kind="stable")[:cfg.max_candidates]
    return GraspCandidates(T=np.stack([f[0] for f in found])[order], width=np.array([f[1] for f in found])[order],
                           score=score[order], contacts=np.stack([f[3] for f in found])[order],
                           observed=np.array([f[4] for f in found], dtype=bool)[order],
                           seconds=time.perf_counter() - t_start, seeds=(len(seeds), len(centres)))


# ============================================================================ 4. nearest grasp

_FLIP_X = make_T(np.diag([1.0, -1.0, -1.0]))  # 180° about the approach axis x: the same grasp


def grasp_distance(T: np.ndarray, T_ref: np.ndarray, rot_weight: float = 0.1) -> np.ndarray:
    """d = ‖t − t_ref‖ + rot_weight · min(∠(R_refᵀ R), ∠(R_refᵀ R R_x(π))) [m] for T (..., 4, 4).

    The parallel-jaw gripper is symmetric under a 180° turn about its approach axis (the
    fingers swap), so a pose and its turned twin are the same grasp; ``rot_weight`` [m/rad]
    (0.1: 10° counts as 1.7 cm)."""
    T = check_rigid(np.asarray(T, dtype=np.float64), "T", tol=_RIGID_TOL)
    T_ref = check_rigid(np.asarray(T_ref, dtype=np.float64), "T_ref", tol=_RIGID_TOL)
    dt = np.linalg.norm(T[..., :3, 3] - T_ref[:3, 3], axis=-1)
    Rrel = T_ref[:3, :3].T @ T[..., :3, :3]
    ang = np.minimum(rotation_angle(Rrel), rotation_angle(Rrel @ _FLIP_X[:3, :3]))
    return dt + rot_weight * ang


def nearest_grasp(candidates: GraspCandidates | np.ndarray, T_ref: np.ndarray, rot_weight: float = 0.1) -> int:
    """Index of the candidate nearest ``T_ref`` (the transferred grasp, same frame) under
    :func:`grasp_distance`; ties go to the first (the better scored)."""
    T = candidates.T if isinstance(candidates, GraspCandidates) else np.asarray(candidates, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise InputError(f"nearest_grasp: expected (K, 4, 4) candidates with K >= 1, got {T.shape}")
    return int(np.argmin(grasp_distance(T, T_ref, rot_weight)))


def aligned_grasp(T: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """``T`` or its 180° twin about x (the same grasp), whichever turns least from ``T_ref``:
    the trajectory then does not spin the wrist by 180° for nothing."""
    T = check_rigid(np.asarray(T, dtype=np.float64), "T", tol=_RIGID_TOL)
    T_ref = check_rigid(np.asarray(T_ref, dtype=np.float64), "T_ref", tol=_RIGID_TOL)
    twin = T @ _FLIP_X
    a = rotation_angle(T_ref[:3, :3].T @ T[:3, :3])
    b = rotation_angle(T_ref[:3, :3].T @ twin[:3, :3])
    return twin if b < a else T


# ============================================================================ 5. live reference

def ditto_weights(n: int, grasp_index: int, sigma_fraction: float = SIGMA_FRACTION) -> np.ndarray:
    """w_i (n,): the secondary object's weight per row: 0 before the grasp row g, and
    1 − α_{i−g} from it (α of :func:`pipeline.align.transfer.blend_weights` over the n − g rows
    from the grasp on, σ = sigma_fraction · (n − g)): the trajectory follows the manipulated
    object at the grasp and the secondary one towards the end, as the HRT1 / DITTO blend."""
    if not 0 <= grasp_index < n:
        raise InputError(f"ditto_weights: grasp_index {grasp_index} is outside 0..{n - 1}")
    w = np.zeros(n)
    w[grasp_index:] = 1.0 - blend_weights(n - grasp_index, sigma_fraction)
    return w


def ditto_reference(D: np.ndarray, dT_primary: np.ndarray, dT_secondary: np.ndarray | None,
                    weights: np.ndarray | None, T_c_grasp_live: np.ndarray, grasp_index: int, *,
                    pregrasp: float = 0.10) -> np.ndarray:
    """The baseline's live gripper trajectory T_ce (T, 4, 4), live camera frame.

    ``D`` (T, 4, 4) the demo object track over the trajectory's demo frames (D_i = O_i O_ref⁻¹,
    :func:`object_track`), ``dT_primary`` / ``dT_secondary`` (4, 4) the alignment's ΔT of the
    manipulated / secondary object (``dT_secondary`` None: one object), ``weights`` (T,) w_i in
    [0, 1] the secondary's weight (None: :func:`ditto_weights` with two objects, zeros with
    one), ``T_c_grasp_live`` (4, 4) the chosen grasp G (live camera), ``grasp_index`` g the
    row of the grasp. With the blended alignment

        A_i = blend(ΔT₁, ΔT₂; w_i)      (SLERP of the rotation, linear translation, one weight)

    the live object is at A_i · D_i · O_ref^demo, and the gripper, rigid on it from the grasp::

        G_i = A_i · D_i · D_g⁻¹ · A_g⁻¹ · G          i ≥ g       (G_g = G)

    Before the grasp, the approach: from the pre-grasp G − ``pregrasp`` [m] along G's approach
    axis x (row 0) straight to G (row g), same rotation, rows evenly spaced. (The planner still
    puts its own standoff in front of row 0.)
    """
    D = np.asarray(D, dtype=np.float64)
    if D.ndim != 3 or D.shape[1:] != (4, 4) or len(D) == 0:
        raise InputError(f"ditto_reference: D must be (T, 4, 4) with T >= 1, got {D.shape}")
    D = check_rigid(D, "D", tol=_RIGID_TOL)
    T = len(D)
    g = int(grasp_index)
    if not 0 <= g < T:
        raise InputError(f"ditto_reference: grasp_index {grasp_index} is outside 0..{T - 1}")
    A1 = check_rigid(np.asarray(dT_primary, dtype=np.float64), "dT_primary", tol=_RIGID_TOL)
    G = check_rigid(np.asarray(T_c_grasp_live, dtype=np.float64), "T_c_grasp_live", tol=_RIGID_TOL)
    if dT_secondary is None:
        if weights is not None and np.any(np.asarray(weights, dtype=np.float64) != 0.0):
            raise InputError("ditto_reference: weights for a secondary object, but dT_secondary is None")
        A = np.broadcast_to(A1, (T, 4, 4))
    else:
        A2 = check_rigid(np.asarray(dT_secondary, dtype=np.float64), "dT_secondary", tol=_RIGID_TOL)
        w = ditto_weights(T, g) if weights is None else np.asarray(weights, dtype=np.float64)
        if w.shape != (T,) or not np.all(np.isfinite(w)) or w.min() < 0.0 or w.max() > 1.0:
            raise InputError(f"ditto_reference: weights must be (T,) = ({T},) in [0, 1], got shape {w.shape}")
        A = slerp_T(A1, A2, w)  # s = w: 0 -> ΔT₁, 1 -> ΔT₂
    # the object's live motion since the grasp, applied to the grasp: G_i = (A_i D_i)(A_g D_g)⁻¹ G
    O = A @ D
    out = np.empty((T, 4, 4))
    out[g:] = O[g:] @ (invert(O[g]) @ G)
    if g > 0:
        pre = G.copy()
        pre[:3, 3] -= pregrasp * G[:3, 0]
        out[:g] = slerp_T(pre, G, np.arange(g) / g)
    return check_rigid(out, "T_ce", tol=_RIGID_TOL)


# ============================================================================ 6. IK per waypoint

@dataclasses.dataclass(frozen=True)
class DittoPlan:
    """The planner's ``ik`` plan of a DITTO reference: ``plan`` (:class:`pipeline.planning.Plan`;
    waypoint 0 is its standoff), ``valid_rows`` the reference rows IK reached (executed; the
    others skipped), ``valid`` (T,) the same as a mask, ``seconds`` the wall time [s]."""

    plan: object
    valid_rows: np.ndarray
    valid: np.ndarray
    seconds: float

    @property
    def skipped(self) -> np.ndarray:
        return np.flatnonzero(~self.valid)


def ditto_plan(T_be: np.ndarray, *, points_b: np.ndarray | None = None, q_start: np.ndarray | None = None,
               torso_lift: float = 0.0, grasp_index: int | None = None, release_index: int | None = None,
               config=None) -> DittoPlan:
    """IK per waypoint of the base-frame reference ``T_be`` (T, 4, 4) = T_bc · T_ce through
    ``pipeline.planning.plan(req, method="ik", fixed_base=True)`` (damped least squares seeded
    from the previous waypoint, failures skipped: :mod:`pipeline.planning.baselines`), with
    the request built as the server's Stage II job builds it. The base is where it stands (give
    ``T_be`` in the base frame after any base motion). Raises NoSolutionFound when no waypoint
    has an IK solution (or the timed trajectory breaks the limits)."""
    from ..planning import PlanConfig, PlanRequest, plan, planning_robot

    t0 = time.perf_counter()
    cfg = config or PlanConfig()
    robot = planning_robot(round(float(torso_lift), 6), cfg.gripper.m, cfg.gripper.seed, cfg.gripper.opening)
    req = PlanRequest.build(T_be, points_b=points_b, q_start=q_start, torso_lift=torso_lift, grasp_index=grasp_index,
                            release_index=release_index, lower=robot.lower, upper=robot.upper)
    res = plan(req, method="ik", fixed_base=True, config=cfg, robot=robot)
    valid = np.zeros(len(req.T_be), bool)
    valid[np.asarray(res.kept_indices, dtype=np.int64)] = True
    return DittoPlan(plan=res, valid_rows=np.flatnonzero(valid), valid=valid, seconds=time.perf_counter() - t0)
