"""The relative object pose ΔT from M demo frames and N live frames (the default estimator).

Steps, for one object (frames and ΔT as in :mod:`.types`):

1. **Features** (:mod:`.features`): SIFT keypoints inside each frame's mask, detected with the
   object at the same apparent size in both sets (:func:`~.features.matched_scales`: a live
   view from further back than the demo's is not compared at a finer resolution than it has),
   lifted to 3D in the set's reference camera with the depth of a plane fitted around each
   keypoint; the masked clouds.
2. **Pairs**: for each of the M x N (demo i, live j) pairs, descriptor matches by Lowe's ratio
   test (nearest / second nearest < ``ratio``), then RANSAC (:mod:`.ransac`) on the 3D-3D
   matches: one hypothesis T_ij per pair with at least ``min_inliers`` inliers.
3. **Combine**: the matches of all pairs are pooled (the object is static within each set, so
   every pair sees the same ΔT) and merged into distinct correspondences (one per pair of
   demo / live voxels: the M x N views repeat the same match); two more hypotheses come from
   RANSAC on the pool and on the distinct correspondences; each hypothesis is scored by its
   MSAC cost on the distinct correspondences (a chance match that the views repeat a dozen
   times is still one piece of evidence), the best one wins, and Kabsch on all its pooled
   inliers gives the feature pose T_feat. Pairs whose own hypothesis lies within 5° / 2 cm of
   it "agree", within 3 of its own standard errors "are consistent"; the best hypothesis that
   disagrees (more than 10° or 3 cm away) measures ambiguity. The clouds keep only what the
   frames of their set agree on (:func:`~.features.static_support`: not a passing hand).
4. **Search** (:mod:`.search`): coarse ICP from T_feat, from the best other distinct RANSAC
   hypotheses and from yaw-rotated starts about the support plane's normal, each result
   verified by its masked depth / colour consistency C in both views; another start replaces
   T_feat when its C is larger by ``search.switch_margin``; with no feature consensus (a
   turned, far object) the best searched pose stands if its C reaches ``search.min_consistency``.
   **ICP** (:mod:`.icp`): anchored point-to-plane ICP of the merged demo cloud onto the merged
   live cloud (anchors: the matches consistent with the start), kept unless it lowers C.
5. **Evidence** (:mod:`.evidence`): the share of the demo cloud the pose puts in the live
   cameras' free space; the share of frame pairs whose matches support the pose; whether the
   object is rotationally symmetric (slippage of both clouds, and each view's silhouette
   unchanged by a turn about the axis: :func:`~.search.spin_violations`), with its axis, so
   that a spin about it that no texture fixes is recognised as such.
6. **Score** (:mod:`.score`): a sign-constrained logistic model of the predicted rotation error,
   the distinct inliers, the free-space violations and the ICP fit,
   calibrated on the alignment benchmark's calibration seeds (near and far views), and the flag.

Bad input raises :class:`~.types.AlignmentError` (``BAD_INPUT``, ``NOT_VISIBLE``,
``TOO_FEW_DEPTH``, ``TOO_FEW_MATCHES``, ``NO_CONSENSUS``); nothing is returned for a pose that
failed.

Estimators: :class:`PoseEstimator` is the protocol every backend follows (this one, and remote
ones such as a BundleSDF / FoundationPose worker reached over zenoh: :mod:`.worker`);
:data:`ESTIMATORS` is the registry.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from ..errors import InputError
from ..geometry import check_rigid, pose_error
from .evidence import rotational_slippage, symmetry_axis, visibility_violations
from .features import (
    FeatureConfig,
    FrameFeatures,
    check_visible,
    extract,
    keep_points,
    matched_scales,
    static_support,
    voxel_keys,
)
from .icp import IcpConfig, icp_refine, prepare_cloud
from .ransac import RansacConfig, msac_cost, ransac_rigid, refit, residuals
from .score import ScoreConfig, score_pose
from .search import (
    SearchConfig,
    coarse_clouds,
    make_view,
    score_both,
    search,
    spin_violations,
    support_normal,
    yaw_starts,
    yaw_steps,
)
from .types import AlignmentError, FailureReason, RelativePose, RGBDFrame

log = logging.getLogger(__name__)

PAPER_M = 10  # demo frames (HRT1 §IV: BundleSDF on M = 10 demo frames ...)
PAPER_N = 5  # ... and N = 5 live frames


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    """The default estimator's parameters (paper defaults M = 10, N = 5 for frame selection)."""

    demo_frames: int = PAPER_M  # M: used by the frame selection of the CLI / loaders
    live_frames: int = PAPER_N  # N
    features: FeatureConfig = dataclasses.field(default_factory=FeatureConfig)
    ransac: RansacConfig = dataclasses.field(default_factory=RansacConfig)
    icp: IcpConfig = dataclasses.field(default_factory=IcpConfig)
    score: ScoreConfig = dataclasses.field(default_factory=ScoreConfig)
    search: SearchConfig = dataclasses.field(default_factory=SearchConfig)
    ratio: float = 0.8  # Lowe's ratio test
    min_depth_px: int = 50  # [px] valid depth readings a set needs in its best frame's mask
    min_unique_inliers: int = 6  # distinct demo points among the pooled inliers, below: NO_CONSENSUS
    agree_rot: float = float(np.deg2rad(5.0))  # [rad] a pair "agrees" within 5° ...
    agree_trans: float = 0.02  # [m] ... and 2 cm
    rival_rot: float = float(np.deg2rad(10.0))  # [rad] a "rival" hypothesis differs by more
    rival_trans: float = 0.03  # [m]
    max_pairs: int = 0  # 0: all M x N pairs; else the pairs with most matches
    pooled_iterations: int = 1000  # RANSAC triplets drawn from all pairs' matches together
    max_pooled_matches: int = 2000  # pooled matches used to draw and score hypotheses (random subset)
    symmetry_ratio: float = 0.06  # slippage ratio below which a cloud counts as rotationally symmetric
    symmetry_max_spin_violations: float = 0.045  # ... and turned about its axis, at most this share leaves the view
    static_frac: float = 0.3  # points must lie in voxels this share of a set's frames fill (0: off)
    static_voxel: float = 0.01  # [m] the voxels of that test
    vote_voxel: float = 0.004  # [m] matches within the same demo and live voxels are one correspondence

    def __post_init__(self):
        if self.demo_frames < 1 or self.live_frames < 1:
            raise ValueError(f"AlignConfig: need at least one demo and one live frame, got "
                             f"M={self.demo_frames}, N={self.live_frames}")
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"AlignConfig.ratio must be in (0, 1], got {self.ratio}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@runtime_checkable
class PoseEstimator(Protocol):
    """Every relative-pose backend: same inputs, same :class:`RelativePose` out (or an
    :class:`AlignmentError`). ``name`` goes into the result."""

    name: str

    def estimate(self, demo_frames: Sequence[RGBDFrame], demo_masks: Sequence[np.ndarray],
                 live_frames: Sequence[RGBDFrame], live_masks: Sequence[np.ndarray],
                 K: np.ndarray, K_live: np.ndarray | None = None) -> RelativePose: ...


# ----------------------------------------------------------------------------- input checks

def check_inputs(demo_frames, demo_masks, live_frames, live_masks, K) -> tuple[np.ndarray, tuple[int, int]]:
    """Validate shapes and sizes; :class:`AlignmentError` (BAD_INPUT) naming what is wrong."""
    bad = FailureReason.BAD_INPUT
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise AlignmentError(bad, f"K must be a 3x3 camera matrix with positive focal lengths, got {K.tolist()}")
    if len(demo_frames) == 0 or len(live_frames) == 0:
        raise AlignmentError(bad, f"need at least one demo and one live frame, got {len(demo_frames)} "
                                  f"and {len(live_frames)}")
    shape = None
    for part, frames, masks in (("demo", demo_frames, demo_masks), ("live", live_frames, live_masks)):
        if len(masks) != len(frames):
            raise AlignmentError(bad, f"{len(frames)} {part} frames but {len(masks)} {part} masks")
        for k, (f, m) in enumerate(zip(frames, masks)):
            rgb, depth = np.asarray(f.rgb), np.asarray(f.depth_m)
            if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
                raise AlignmentError(bad, f"{part} frame {k}: colour must be (H, W, 3) uint8, got "
                                          f"{rgb.shape} {rgb.dtype}")
            if depth.shape != rgb.shape[:2]:
                raise AlignmentError(bad, f"{part} frame {k}: depth {depth.shape} and colour "
                                          f"{rgb.shape[:2]} differ in size")
            if depth.dtype.kind != "f":
                raise AlignmentError(bad, f"{part} frame {k}: depth must be float metres, got {depth.dtype} "
                                          "(uint16 millimetres? divide by 1000)")
            m = np.asarray(m)
            if m.shape != rgb.shape[:2]:
                raise AlignmentError(bad, f"{part} mask {k} is {m.shape[1]}x{m.shape[0]} (W x H) but the "
                                          f"frame is {rgb.shape[1]}x{rgb.shape[0]}: masks must match their frames")
            if f.T_ref_c is not None:
                try:
                    check_rigid(f.T_ref_c, f"{part} frame {k} T_ref_c")
                except InputError as exc:
                    raise AlignmentError(bad, str(exc)) from None
            if shape is None:
                shape = rgb.shape[:2]
    return K, shape


# ----------------------------------------------------------------------------- matching

_MATCHERS: dict[int, cv2.BFMatcher] = {}


def match_ratio(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float) -> np.ndarray:
    """(k, 2) indices (a, b) passing Lowe's ratio test, best b per a, unique in b."""
    if len(desc_a) < 1 or len(desc_b) < 2:
        return np.zeros((0, 2), int)
    norm = cv2.NORM_L2 if desc_a.dtype == np.float32 else cv2.NORM_HAMMING
    if norm not in _MATCHERS:
        _MATCHERS[norm] = cv2.BFMatcher(norm)
    knn = _MATCHERS[norm].knnMatch(desc_a, desc_b, k=2)
    out = [(m[0].queryIdx, m[0].trainIdx, m[0].distance) for m in knn
           if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if not out:
        return np.zeros((0, 2), int)
    arr = np.array(out)
    # keep the best match per live feature
    order = np.argsort(arr[:, 2])
    _, first = np.unique(arr[order, 1].astype(int), return_index=True)
    keep = order[first]
    return arr[keep, :2].astype(int)


# ----------------------------------------------------------------------------- the estimator

def relative_pose(demo_frames: Sequence[RGBDFrame], demo_masks: Sequence[np.ndarray],
                  live_frames: Sequence[RGBDFrame], live_masks: Sequence[np.ndarray], K: np.ndarray,
                  config: AlignConfig = AlignConfig(), *, K_live: np.ndarray | None = None) -> RelativePose:
    """ΔT (demo reference camera -> live reference camera) of the masked object, its score and
    flag (module docstring). ``K`` the intrinsics (of the demo frames, when ``K_live`` gives
    the live camera's own). Raises :class:`AlignmentError` when no pose can be trusted."""
    t_start = time.perf_counter()
    K, _shape = check_inputs(demo_frames, demo_masks, live_frames, live_masks, K)
    K_l = K if K_live is None else check_inputs(live_frames[:1], live_masks[:1], live_frames[:1],
                                                live_masks[:1], K_live)[0]
    fc = config.features
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    s_d, s_l = matched_scales([int(np.count_nonzero(m)) for m in demo_masks],
                              [int(np.count_nonzero(m)) for m in live_masks], fc)
    demo_f = [extract(f.rgb, f.depth_m, m, K, f.T_ref_c, fc, scale=s)
              for f, m, s in zip(demo_frames, demo_masks, s_d)]
    live_f = [extract(f.rgb, f.depth_m, m, K_l, f.T_ref_c, fc, scale=s)
              for f, m, s in zip(live_frames, live_masks, s_l)]
    if config.static_frac > 0:  # clouds without what moves within a set (a hand in a bled mask)
        demo_f, live_f = (_static_only(fs, config) for fs in (demo_f, live_f))
    timing["features"] = time.perf_counter() - t0
    check_visible(live_f, fc, "live", config.min_depth_px)
    check_visible(demo_f, fc, "demo", config.min_depth_px)
    # pairs
    t0 = time.perf_counter()
    pairs = _pair_matches(demo_f, live_f, config.ratio, config.max_pairs)
    n_matches = int(sum(len(m) for _, _, m in pairs))
    if pairs:
        P = np.concatenate([demo_f[i].xyz[m[:, 0]] for i, j, m in pairs])
        Q = np.concatenate([live_f[j].xyz[m[:, 1]] for i, j, m in pairs])
        pair_id = np.concatenate([np.full(len(m), k) for k, (_, _, m) in enumerate(pairs)])
    else:
        P, Q, pair_id = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int)
    timing["match"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    feat, alternatives = _feature_pose(P, Q, pair_id, pairs, n_matches, demo_f, live_f, config)
    timing["ransac"] = time.perf_counter() - t0
    sc = config.search
    if isinstance(feat, AlignmentError) and not sc.enabled:
        raise feat
    # clouds
    crng = np.random.default_rng(config.ransac.seed)
    demo_pts = np.concatenate([f.cloud for f in demo_f])
    live_pts = np.concatenate([f.cloud for f in live_f])
    D = prepare_cloud(demo_pts, config.icp, crng)
    L = prepare_cloud(live_pts, config.icp, crng)
    tau = config.ransac.inlier_threshold
    # search: multi-hypothesis coarse ICP verified by masked depth and colour (.search)
    t0 = time.perf_counter()
    T_start = None if isinstance(feat, AlignmentError) else feat["T_feat"]
    start_kind = "feature"
    sres = None
    consistency = c_feat = float("nan")
    if sc.enabled:
        srng = np.random.default_rng(config.ransac.seed)
        i_d = int(np.argmax([int(np.count_nonzero(m)) for m in demo_masks]))
        i_l = int(np.argmax([int(np.count_nonzero(m)) for m in live_masks]))
        v_d = make_view(demo_frames[i_d].rgb, demo_frames[i_d].depth_m, demo_masks[i_d], K, demo_frames[i_d].T_ref_c,
                        sc, srng)
        v_l = make_view(live_frames[i_l].rgb, live_frames[i_l].depth_m, live_masks[i_l], K_l,
                        live_frames[i_l].T_ref_c, sc, srng)
        c_feat = score_both(T_start, v_d, v_l, sc) if T_start is not None else -np.inf
        consistency = c_feat if T_start is not None else float("nan")
        if c_feat < sc.skip_above:  # a feature pose the cameras confirm this well needs no search
            Dc, Lc = coarse_clouds(demo_pts, live_pts, sc, srng)
            starts: list[tuple[str, np.ndarray]] = []
            if T_start is not None:
                starts.append(("feature", T_start))
            starts += [("ransac", H) for H in alternatives[:sc.top_hypotheses]]
            up_d = support_normal(demo_frames[i_d].depth_m, demo_masks[i_d], K, demo_frames[i_d].T_ref_c, sc, srng)
            up_l = support_normal(live_frames[i_l].depth_m, live_masks[i_l], K_l, live_frames[i_l].T_ref_c, sc, srng)
            if up_d is not None and up_l is not None and len(Dc) and len(Lc):
                starts += [("yaw", T) for T in yaw_starts(up_d, up_l, Dc.points.mean(0), Lc.points.mean(0),
                                                          yaw_steps(Lc.points, sc))]
            sres = search(starts, Dc, Lc, v_d, v_l, sc) if starts else None
            if sres is not None:
                consistency = max(sres.consistency, c_feat)
                if T_start is None or (sres.start != "feature" and sres.consistency > c_feat + sc.switch_margin):
                    T_start, start_kind = sres.T, sres.start
    timing["search"] = time.perf_counter() - t0
    if T_start is None:
        raise feat if isinstance(feat, AlignmentError) else AlignmentError(
            FailureReason.NO_CONSENSUS, "no pose hypothesis: no feature consensus and no support plane to search from")
    if start_kind == "feature":
        fit, n_unique = feat["fit"], feat["n_unique"]
    else:  # the matches consistent with the searched pose
        fit = refit(T_start, P, Q, tau, rounds=1) if len(P) >= 3 else None
        n_unique = _unique_count(P[fit.inliers]) if fit is not None else 0
        if isinstance(feat, AlignmentError) and (not np.isfinite(consistency) or consistency < sc.min_consistency):
            raise feat
    inl_fit = fit.inliers if fit is not None else np.zeros(len(P), bool)
    T_feat = T_start
    # ICP
    t0 = time.perf_counter()
    T = T_feat
    icp = None
    icp_reverted = False
    if config.icp.enabled:
        icp = icp_refine(T_feat, D, L, P[inl_fit], Q[inl_fit], config.icp)
        if icp.applied:
            T = icp.T
            if sc.enabled:  # ICP must not make what the cameras see less consistent
                c_icp = score_both(T, v_d, v_l, sc)
                c_start = score_both(T_feat, v_d, v_l, sc)
                if c_icp < c_start - sc.icp_keep_margin:
                    T = T_feat
                    icp_reverted = True
                consistency = max(c_icp, c_start) if icp_reverted else c_icp
    timing["icp"] = time.perf_counter() - t0
    # evidence beyond the fit: free space, support across pairs, symmetry
    t0 = time.perf_counter()
    r_final = residuals(T, P, Q) if len(P) else np.zeros(0)
    inl_final = r_final < tau
    vis = visibility_violations(T, D, [f.depth_m for f in live_frames], [f.T_ref_c for f in live_frames], K_l,
                                live_masks)
    n_pm = np.bincount(pair_id, minlength=len(pairs))
    n_pi = np.bincount(pair_id[inl_final], minlength=len(pairs))
    judged = n_pm >= 8
    support = float(np.mean(n_pi[judged] >= 3)) if judged.any() else float("nan")
    slip_d, slip_l = rotational_slippage(D), rotational_slippage(L)
    sym = symmetry_axis(slip_d, slip_l, T, config.symmetry_ratio)
    sym["sym_spin_violations"] = float("nan")
    if sym["symmetric"] and sc.enabled:
        # a surface that slips may still have a silhouette that does not turn with it (a hook's
        # square base plate about its post): turned about the axis, its points must stay in view
        spin = max(spin_violations(v_d, slip_d.axis, slip_d.point, sc),
                   spin_violations(v_l, slip_l.axis, slip_l.point, sc))
        sym["sym_spin_violations"] = spin
        if not spin <= config.symmetry_max_spin_violations:
            sym["symmetric"] = False
    sig_spin = sig_perp = float("nan")
    if icp is not None and icp.applied and icp.cov is not None:
        Crr = icp.cov[:3, :3]
        if sym["symmetric"]:
            a = np.asarray(sym["sym_axis"])
            Pp = np.eye(3) - np.outer(a, a)
            sig_spin = float(np.sqrt(max(a @ Crr @ a, 0.0)))
            sig_perp = float(np.sqrt(max(np.linalg.eigvalsh(Pp @ Crr @ Pp).max(), 0.0)))
    timing["evidence"] = time.perf_counter() - t0
    # stats and score
    spread = _spread(P[inl_fit])
    icp_dt, icp_dr = pose_error(T, T_feat)
    n_inl = int(inl_fit.sum())
    fstats = feat if isinstance(feat, dict) else {}
    n_pair_hyps = int(fstats.get("pairs_with_pose", 0))
    stats = {
        "demo_features": [f.n for f in demo_f], "live_features": [f.n for f in live_f],
        "demo_mask_px": [f.mask_px for f in demo_f], "live_mask_px": [f.mask_px for f in live_f],
        "pairs": len(pairs), "pairs_with_pose": n_pair_hyps, "pairs_agree": int(fstats.get("pairs_agree", 0)),
        "agree_frac": float(fstats.get("agree_frac", 0.0)),
        "consistent_frac": float(fstats.get("consistent_frac", 0.0)),
        "pair_support": support, "pairs_judged": int(judged.sum()),
        "free_space": float(vis.free), "free_space_checked": int(vis.checked), "hidden": float(vis.hidden),
        "hidden_checked": int(vis.facing),
        **sym, "icp_sigma_spin": sig_spin, "icp_sigma_perp": sig_perp,
        "matches": n_matches, "inliers": n_inl, "inliers_final": int(inl_final.sum()),
        "inlier_frac": float(n_inl / max(n_matches, 1)),
        "unique_demo_inliers": int(n_unique),
        "feat_rms": float(fit.rms) if fit is not None and n_inl else float("nan"), "spread": float(spread),
        "rival_ratio": float(fstats.get("rival_ratio", 0.0)),
        "feature_consensus": isinstance(feat, dict),
        "start": start_kind, "consistency": float(consistency), "icp_reverted": icp_reverted,
        "search_starts": int(sres.starts) if sres is not None else 0, "consistency_feature": float(c_feat),
        "icp_applied": bool(icp is not None and icp.applied),
        "icp_fitness": float(icp.fitness) if icp is not None else 0.0,
        "icp_rms": float(icp.rms_plane) if icp is not None and icp.applied else float("nan"),
        "icp_sigma_rot": float(icp.sigma_rot) if icp is not None and icp.applied else float("nan"),
        "icp_sigma_trans": float(icp.sigma_trans) if icp is not None and icp.applied else float("nan"),
        "icp_shift_m": float(icp_dt), "icp_turn_rad": float(icp_dr),
        "timing": timing,
    }
    score = score_pose(stats, config.score)
    flagged = bool(score < config.score.flag_below)
    stats["T_feat"] = T_feat.tolist()
    return RelativePose(T, score, flagged, stats, time.perf_counter() - t_start, "features")


def _feature_pose(P: np.ndarray, Q: np.ndarray, pair_id: np.ndarray, pairs: list, n_matches: int,
                  demo_f: list[FrameFeatures], live_f: list[FrameFeatures],
                  config: AlignConfig) -> tuple[dict | AlignmentError, list[np.ndarray]]:
    """Steps 2-3 of the module docstring: the feature pose ``T_feat`` with its fit and the pairs'
    agreement, or the :class:`AlignmentError` saying why there is no feature consensus (the
    search may still find a pose); and the distinct hypotheses other than ``T_feat``, best first
    by MSAC cost (with no consensus: all distinct ones), as starts for the search."""
    if n_matches < 3:
        return AlignmentError(FailureReason.TOO_FEW_MATCHES,
                              f"no demo/live frame pair has feature matches ({n_matches} in all; "
                              f"{sum(f.n for f in demo_f)} demo and {sum(f.n for f in live_f)} live features): "
                              "too little texture, or not the same object?",
                              details={"demo_features": [f.n for f in demo_f],
                                       "live_features": [f.n for f in live_f]}), []
    rc = config.ransac
    rng = np.random.default_rng(rc.seed)
    hyps, pair_sig = [], []
    for k in range(len(pairs)):
        sel = pair_id == k
        pf = ransac_rigid(P[sel], Q[sel], rc, rng)
        if pf is not None and pf.n_inliers >= rc.min_inliers:
            hyps.append(pf.T)
            # the pair's own predicted rotation / centroid error (as the score's σ̂_θ, σ̂_t)
            n_k = pf.n_inliers
            pair_sig.append((pf.rms / (max(_spread(P[sel][pf.inliers]), 1e-3) * np.sqrt(n_k)),
                             pf.rms / np.sqrt(n_k)))
    n_pair_hyps = len(hyps)
    # pooled hypotheses: triplets drawn from all pairs' matches at once (few matches per pair)
    sub = (rng.choice(len(P), config.max_pooled_matches, replace=False)
           if len(P) > config.max_pooled_matches else np.arange(len(P)))
    pooled = ransac_rigid(P[sub], Q[sub], dataclasses.replace(rc, iterations=config.pooled_iterations), rng)
    if pooled is not None and pooled.n_inliers >= rc.min_inliers:
        hyps.append(pooled.T)
    # and from the distinct correspondences: a demo / live point pair that several frame pairs
    # matched counts once, drawn in proportion to how many pairs found it
    Pu, Qu, votes = _distinct_matches(P, Q, config.vote_voxel)
    voted = ransac_rigid(Pu, Qu, dataclasses.replace(rc, iterations=config.pooled_iterations), rng, weights=votes)
    if voted is not None and voted.n_inliers >= 3:
        hyps.append(voted.T)
    if not hyps:
        return AlignmentError(FailureReason.NO_CONSENSUS,
                              f"no frame pair has a rigid motion with {rc.min_inliers}+ inlier matches "
                              f"({n_matches} matches over {len(pairs)} pairs)",
                              details={"matches": n_matches, "pairs": len(pairs)}), []
    Hs = np.stack(hyps)
    tau = rc.inlier_threshold
    # the winner explains the most distinct correspondences (not the most repeated ones)
    cost = msac_cost(residuals(Hs, Pu, Qu), tau)
    order = np.argsort(cost)
    best = int(order[0])
    fit = refit(Hs[best], P, Q, tau, rounds=3)
    T_feat = fit.T
    n_unique = _unique_count(P[fit.inliers])
    # the other distinct hypotheses, best first (more than 10° or 3 cm from the ones before)
    alternatives: list[np.ndarray] = []
    for k in order[1:]:
        cand = [T_feat] + alternatives
        dt, dr = _pose_error_at(np.stack(cand), Hs[k], P[fit.inliers] if fit.n_inliers else P)
        if np.all((dt > config.rival_trans) | (dr > config.rival_rot)):
            alternatives.append(Hs[k])
    if n_unique < config.min_unique_inliers:
        return AlignmentError(FailureReason.NO_CONSENSUS,
                              f"the best rigid motion is supported by only {n_unique} distinct demo features "
                              f"({fit.n_inliers} matches; need {config.min_unique_inliers}): the demo and live "
                              "views share too little of the object's surface",
                              details={"inliers": fit.n_inliers, "unique_inliers": n_unique,
                                       "hypotheses": 1 + len(alternatives)}), [T_feat] + alternatives
    # agreement of the pairs' own poses, and rivals: hypotheses explaining other matches
    dt, dr = _pose_error_at(Hs[:n_pair_hyps], T_feat, P[fit.inliers])
    agree = (dt <= config.agree_trans) & (dr <= config.agree_rot)
    # a pair is consistent when its pose lies within 3 of its own standard errors of the winner
    sig = np.array(pair_sig).reshape(-1, 2)
    consistent = (dr <= np.maximum(config.agree_rot, 3.0 * sig[:, 0])) & (dt <= np.maximum(config.agree_trans,
                                                                                              3.0 * sig[:, 1]))
    inl_h = residuals(Hs, P[sub], Q[sub]) < tau
    overlap = (inl_h & fit.inliers[sub][None]).sum(1) / np.maximum(inl_h.sum(1), 1)
    rival = overlap < 0.5
    rival_inl = int(inl_h.sum(1)[rival].max()) if rival.any() else 0
    rival_ratio = rival_inl / max(int(fit.inliers[sub].sum()), 1)
    return {"T_feat": T_feat, "fit": fit, "n_unique": n_unique,
            "pairs_with_pose": n_pair_hyps, "pairs_agree": int(agree.sum()),
            "agree_frac": float(agree.sum() / max(n_pair_hyps, 1)),
            "consistent_frac": float(consistent.sum() / max(n_pair_hyps, 1)),
            "rival_ratio": float(rival_ratio)}, alternatives

def _distinct_matches(P: np.ndarray, Q: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pooled matches with one per (demo voxel, live voxel) pair, and how many each stands for."""
    key = np.stack([voxel_keys(P, voxel), voxel_keys(Q, voxel)], 1)
    _, first, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    return P[first], Q[first], counts.astype(np.float64)


def _static_only(feats: list[FrameFeatures], config: AlignConfig) -> list[FrameFeatures]:
    """The frames' clouds without what moves within the set (:func:`~.features.static_support`).
    The keypoints stay: a keypoint on a passing hand finds no match that RANSAC would keep,
    while testing keypoints near the mask's border against a voxel grid would lose good ones."""
    ok = static_support([f.cloud for f in feats], config.static_voxel, config.static_frac)
    return [keep_points(f, ok(f.cloud), np.ones(f.n, bool)) for f in feats]


def _pair_matches(demo_f: list[FrameFeatures], live_f: list[FrameFeatures], ratio: float,
                  max_pairs: int) -> list[tuple[int, int, np.ndarray]]:
    pairs = []
    for i, a in enumerate(demo_f):
        if a.n == 0:
            continue
        for j, b in enumerate(live_f):
            if b.n < 2:
                continue
            m = match_ratio(a.desc, b.desc, ratio)
            if len(m) >= 3:
                pairs.append((i, j, m))
    if max_pairs and len(pairs) > max_pairs:
        pairs = sorted(pairs, key=lambda p: -len(p[2]))[:max_pairs]
    return pairs


def _pose_error_at(Ts: np.ndarray, T_ref: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation angle and the displacement of the points' centroid between each T and T_ref
    (the error where the object is, not at the camera's origin)."""
    c = P.mean(0) if len(P) else np.zeros(3)
    a = np.einsum("kij,j->ki", Ts[:, :3, :3], c) + Ts[:, :3, 3]
    b = T_ref[:3, :3] @ c + T_ref[:3, 3]
    _, dr = pose_error(Ts, T_ref[None])
    return np.linalg.norm(a - b, axis=1), dr


def _spread(P: np.ndarray) -> float:
    """RMS distance [m] of points from their centroid (the lever arm of the rotation)."""
    if len(P) == 0:
        return 0.0
    return float(np.sqrt(np.mean(np.sum((P - P.mean(0)) ** 2, axis=1))))


def _unique_count(P: np.ndarray, res: float = 0.002) -> int:
    if len(P) == 0:
        return 0
    return len(np.unique(np.floor(P / res).astype(np.int64), axis=0))


# ----------------------------------------------------------------------------- backends

@dataclasses.dataclass(frozen=True)
class FeatureEstimator:
    """The embedded default: features + depth + RANSAC + ICP (:func:`relative_pose`)."""

    config: AlignConfig = AlignConfig()
    name: str = "features"

    def estimate(self, demo_frames, demo_masks, live_frames, live_masks, K, K_live=None) -> RelativePose:
        return relative_pose(demo_frames, demo_masks, live_frames, live_masks, K, self.config, K_live=K_live)


def _remote_factory(**kw) -> PoseEstimator:
    from .worker import RemoteEstimator

    return RemoteEstimator(**kw)


# name -> factory(**options): the one registry of relative-pose backends
ESTIMATORS: dict[str, Callable[..., PoseEstimator]] = {
    "features": lambda **kw: FeatureEstimator(**kw),
    "remote": _remote_factory,
}


def get_estimator(name: str, **options) -> PoseEstimator:
    if name not in ESTIMATORS:
        raise AlignmentError(FailureReason.BAD_INPUT, f"unknown estimator {name!r} (known: {', '.join(ESTIMATORS)})")
    return ESTIMATORS[name](**options)


def transform_check(T_delta: np.ndarray) -> np.ndarray:
    """ΔT validated as a rigid transform (for poses that come from outside)."""
    return check_rigid(T_delta, "T_delta", tol=1e-5)


__all__ = [
    "ESTIMATORS",
    "AlignConfig",
    "FeatureEstimator",
    "PoseEstimator",
    "check_inputs",
    "get_estimator",
    "relative_pose",
]
