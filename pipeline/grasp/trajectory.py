"""Hand track -> demo gripper trajectory ``T_ce,i`` (camera frame) with opening and residual.

:func:`transfer` runs, for all frames at once: the hand's UGCS map (``hand_surface``), the
checks that mark bad input, mutual-nearest correspondences with the gripper map
(``correspondence``), the batched Adam fit (``optimize``) and the grasp / release frames
(``events``). :func:`transfer_baseline` is the simple baseline under the same checks.

Bad input never becomes a pose: such a frame has ``ok`` False, ``status`` (:class:`FrameStatus`)
and a human-readable ``reason``, and NaN in ``T_ce`` / ``width``; later stages skip it.
"""
from __future__ import annotations

import dataclasses
import enum
import time

import numpy as np

from ..robot.model import GRIPPER_MAX_OPENING
from .baseline import baseline_poses
from .correspondence import CorrespondenceConfig, mutual_nearest
from .events import EventConfig, GraspEvents, detect_events
from .gripper_surface import GripperSurface, fetch_gripper_surface
from .hand_surface import HandMap, HandSurfaceConfig, hand_map
from .io import HandTrack
from .optimize import OptimizeConfig, optimize_gripper
from .ugcs import INDEX, MIDDLE, THUMB


class FrameStatus(str, enum.Enum):
    OK = "ok"
    NO_HAND = "no_hand"
    TOO_OPEN = "too_open"
    DEGENERATE = "degenerate"
    FEW_CORRESPONDENCES = "few_correspondences"
    HIGH_RESIDUAL = "high_residual"
    NOT_ALIGNED = "not_aligned"


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    hand: HandSurfaceConfig = dataclasses.field(default_factory=HandSurfaceConfig)
    correspondence: CorrespondenceConfig = dataclasses.field(default_factory=CorrespondenceConfig)
    optimize: OptimizeConfig = dataclasses.field(default_factory=OptimizeConfig)
    events: EventConfig = dataclasses.field(default_factory=EventConfig)
    # a hand the depth did not place (its depth from the RGB estimate alone: often 10-25 cm off)
    # gives no gripper pose unless this is set
    use_unaligned: bool = False
    max_aperture: float = float(GRIPPER_MAX_OPENING) + 0.02  # [m] a wider hand is "too open"
    max_residual: float = 0.02  # [m] mean distance of corresponding points above this: marked
    use_mesh: bool = True  # use the hand mesh where the track has one

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class TransferResult:
    """Per frame (F,): ``T_ce`` (F, 4, 4) gripper_link in the camera frame, ``width`` [m] opening,
    ``residual`` [m], ``ok``, ``status`` (str values of :class:`FrameStatus`), ``reason``,
    ``aperture`` [m] of the hand, ``num_pairs`` correspondences; ``T_cs`` the hand's sphere
    frames; ``events`` grasp / release; ``method`` 'ugcs' or 'baseline'; ``seconds`` by step."""

    T_ce: np.ndarray
    width: np.ndarray
    residual: np.ndarray
    ok: np.ndarray
    status: np.ndarray
    reason: np.ndarray
    aperture: np.ndarray
    num_pairs: np.ndarray
    T_cs: np.ndarray
    events: GraspEvents
    method: str
    seconds: dict

    @property
    def num_frames(self) -> int:
        return int(self.ok.shape[0])

    def summary(self) -> dict:
        st = {s.value: int(np.sum(self.status == s.value)) for s in FrameStatus}
        r = self.residual[self.ok]
        return {"method": self.method, "frames": self.num_frames, "ok_frames": int(self.ok.sum()),
                "status_counts": st, "residual_m_median": float(np.median(r)) if r.size else None,
                "events": self.events.to_dict(), "seconds": self.seconds}


def hand_sides(part: np.ndarray) -> np.ndarray:
    """Side label of hand points for the correspondences: -1 thumb, +1 index / middle, 0 other."""
    return np.where(part == THUMB, -1, np.where((part == INDEX) | (part == MIDDLE), 1, 0))


def pair_points(hm: HandMap, gripper: GripperSurface, config: CorrespondenceConfig,
                ok: np.ndarray | None = None) -> np.ndarray:
    """Hand point index (F, G) paired with each gripper point (-1: none), as the transfer uses
    them: side-gated mutual nearest neighbours in UGCS (``config.by_side``), the two fingertip
    contacts paired with the two pad centres. ``ok`` (F,): frames to pair (default all)."""
    ok = np.ones(len(hm.map.mask), dtype=bool) if ok is None else np.asarray(ok, dtype=bool)
    sides = (hand_sides(hm.map.part), gripper.side) if config.by_side else (None, None)
    mask = hm.map.mask & ok[:, None]
    anchors = np.flatnonzero(hm.anchor) if hm.anchor is not None else np.zeros(0, dtype=int)
    n_c = gripper.num_points - gripper.centres if gripper.centres and anchors.size == 2 else gripper.num_points
    if n_c < gripper.num_points:
        # the two pad contacts pair with the two pad centres by construction (equal coordinates);
        # the rest by mutual nearest neighbours (a tie must not decide the anchors' partners)
        mask[:, anchors] = False
        sides = (sides[0], None if sides[1] is None else sides[1][:n_c])
    hand_index = mutual_nearest(hm.map.coords, mask, gripper.coords[:n_c], config, *sides).hand_index
    if n_c < gripper.num_points:
        fixed = np.where(hm.map.mask[:, anchors] & ok[:, None], anchors[None], -1)
        hand_index = np.concatenate([hand_index, fixed], axis=1)
    return hand_index


def _gather_pairs(hm: HandMap, corr_idx: np.ndarray, gripper: GripperSurface,
                  cfg: CorrespondenceConfig | None = None):
    """Hand partner of each gripper point in {s} (F, G, 3), validity (F, G), weight (F, G) and
    pad offset (F, G) [m] (``CorrespondenceConfig.bone_offset`` / ``contact_sigma``)."""
    cfg = cfg or CorrespondenceConfig()
    valid = corr_idx >= 0
    f = np.arange(corr_idx.shape[0])[:, None]
    i = np.where(valid, corr_idx, 0)
    skin = hm.map.points[f, i]  # (F, G, 3) camera
    if cfg.bone_offset and hm.bone is not None:
        p, off = hm.bone[f, i], hm.depth[f, i]
    else:
        p, off = skin, np.zeros(valid.shape)
    if cfg.contact_sigma > 0:
        contact = np.where((gripper.side < 0)[None, :, None], hm.contact_thumb[:, None], hm.contact_index[:, None])
        d2 = np.sum((skin - contact) ** 2, axis=-1)
        weight = np.exp(-0.5 * d2 / cfg.contact_sigma ** 2)
    else:
        weight = np.ones(valid.shape)
    if hm.anchor is not None and np.any(hm.anchor):
        weight = np.where(hm.anchor[i], cfg.anchor_weight, weight)
    weight = np.where(valid, np.nan_to_num(weight), 0.0)
    off = np.where(valid, np.nan_to_num(off), 0.0)
    R = hm.T_xs[:, :3, :3]
    c = hm.T_xs[:, :3, 3]
    return np.einsum("fgi,fij->fgj", p - c[:, None], R), valid, weight, off


def _drop_unaligned(hands: HandTrack, present: np.ndarray, status: np.ndarray, reason: np.ndarray,
                    config: TransferConfig) -> np.ndarray:
    """``present`` without the frames whose hand the depth did not place (status NOT_ALIGNED)."""
    if hands.aligned is None or config.use_unaligned:
        return present
    off = present & ~hands.aligned
    status[off] = FrameStatus.NOT_ALIGNED.value
    reason[off] = ("hand not depth-aligned (its depth is the RGB estimate's alone, often 10-25 cm off): "
                   "no gripper pose from it")
    return present & ~off


def transfer(hands: HandTrack, config: TransferConfig = TransferConfig(),
             meta_grasp: int | None = None, meta_release: int | None = None,
             gripper: GripperSurface | None = None) -> TransferResult:
    """The UGCS transfer of every frame of ``hands`` (see the module docstring)."""
    t0 = time.perf_counter()
    gripper = gripper or fetch_gripper_surface()
    F = hands.num_frames
    status = np.full(F, FrameStatus.OK.value, dtype=object)
    reason = np.full(F, "", dtype=object)
    present = hands.valid & np.all(np.isfinite(hands.keypoints), axis=(1, 2))
    status[~present] = FrameStatus.NO_HAND.value
    reason[~present] = "no hand in this frame"
    present = _drop_unaligned(hands, present, status, reason, config)
    kp = np.where(present[:, None, None], hands.keypoints, np.nan)
    verts = hands.vertices if (config.use_mesh and hands.vertices is not None) else None
    if verts is not None:
        verts = np.where(present[:, None, None], verts, np.nan)
    hm = hand_map(kp, hands.side, verts, config.hand)
    t_map = time.perf_counter()
    bad = present & ~hm.ok
    status[bad] = FrameStatus.DEGENERATE.value
    reason[bad] = hm.reason[bad]
    ok = present & hm.ok
    too_open = ok & (hm.aperture > config.max_aperture)
    status[too_open] = FrameStatus.TOO_OPEN.value
    for i in np.flatnonzero(too_open):
        reason[i] = (f"hand too open to grasp: thumb-index aperture {hm.aperture[i] * 100:.1f} cm "
                     f"> {config.max_aperture * 100:.1f} cm")
    ok &= ~too_open

    hand_index = pair_points(hm, gripper, config.correspondence, ok)
    h_s, valid, weight, offset = _gather_pairs(hm, hand_index, gripper, config.correspondence)
    n_thumb = (valid & (gripper.side < 0)[None]).sum(-1)
    n_finger = (valid & (gripper.side > 0)[None]).sum(-1)
    few = ok & ((n_thumb < config.correspondence.min_pairs_per_side) | (n_finger < config.correspondence.min_pairs_per_side))
    status[few] = FrameStatus.FEW_CORRESPONDENCES.value
    for i in np.flatnonzero(few):
        reason[i] = f"too few correspondences (thumb side {n_thumb[i]}, finger side {n_finger[i]})"
    ok &= ~few
    t_corr = time.perf_counter()

    idx = np.flatnonzero(ok)
    res = optimize_gripper(h_s[idx], valid[idx], gripper, hm.aperture[idx], hm.T_xs[idx], config.optimize,
                           weight[idx], offset[idx])
    T_ce = np.full((F, 4, 4), np.nan)
    width = np.full(F, np.nan)
    residual = np.full(F, np.nan)
    T_ce[idx] = hm.T_xs[idx] @ res.T_se
    # the soft limit lets w overshoot by a fraction of a millimetre: the command is clipped
    width[idx] = np.clip(res.width, config.optimize.width_min, config.optimize.width_max)
    residual[idx] = res.residual
    high = np.zeros(F, dtype=bool)
    high[idx] = res.residual > config.max_residual
    status[high] = FrameStatus.HIGH_RESIDUAL.value
    for i in np.flatnonzero(high):
        reason[i] = f"poor fit: mean distance of corresponding points {residual[i] * 1000:.1f} mm"
    ok &= ~high
    T_ce[~ok] = np.nan
    width[~ok] = np.nan
    events = detect_events(np.where(present & hm.ok, hm.aperture, np.nan), meta_grasp, meta_release, config.events)
    t_end = time.perf_counter()
    seconds = {"map": t_map - t0, "correspondence": t_corr - t_map, "optimize": res.seconds,
               "total": t_end - t0}
    return TransferResult(T_ce, width, residual, ok, status.astype(str), reason.astype(str), hm.aperture,
                          (hand_index >= 0).sum(-1), hm.T_xs, events, "ugcs", seconds)


def transfer_baseline(hands: HandTrack, config: TransferConfig = TransferConfig(),
                      meta_grasp: int | None = None, meta_release: int | None = None) -> TransferResult:
    """The simple baseline (``baseline``) with the same no-hand / too-open checks."""
    t0 = time.perf_counter()
    F = hands.num_frames
    present = hands.valid & np.all(np.isfinite(hands.keypoints), axis=(1, 2))
    status = np.where(present, FrameStatus.OK.value, FrameStatus.NO_HAND.value).astype(object)
    reason = np.where(present, "", "no hand in this frame").astype(object)
    present = _drop_unaligned(hands, present, status, reason, config)
    kp = np.where(present[:, None, None], hands.keypoints, np.nan)
    T_ce, width = baseline_poses(kp)
    from .baseline import TIP_SKIN

    aperture = np.linalg.norm(kp[:, 8] - kp[:, 4], axis=-1) - 2.0 * TIP_SKIN
    too_open = present & (aperture > config.max_aperture)
    status[too_open] = FrameStatus.TOO_OPEN.value
    reason[too_open] = "hand too open to grasp"
    ok = present & ~too_open
    T_ce[~ok] = np.nan
    width[~ok] = np.nan
    events = detect_events(np.where(present, aperture, np.nan), meta_grasp, meta_release, config.events)
    return TransferResult(T_ce, width, np.where(ok, 0.0, np.nan), ok, status.astype(str), reason.astype(str),
                          aperture, np.zeros(F, dtype=int), np.full((F, 4, 4), np.nan), events, "baseline",
                          {"total": time.perf_counter() - t0})
