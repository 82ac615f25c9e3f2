"""The job kinds: one explicit registry of the pipeline stages the console runs as jobs.

Each kind runs inside a job worker process (:mod:`server.job_runner`), never in the server:
``run(ctx)`` gets a :class:`JobContext` (paths, inputs, parameters, ``progress()``, ``log()``)
and returns a JSON-able result. A stage whose pipeline module is not installed yet is still
listed (``installed: false``) and its jobs fail with :class:`StageNotInstalled` saying which
module is missing.

Frames (DESIGN.md §3): ``T_ce`` gripper in the camera, ``T_bc`` camera in base_link, ``ΔT`` the
object's relative motion demo -> live in camera coordinates (``T_co^live = ΔT · T_co^demo``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import io
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import HRT1Error, InputError


class StageNotInstalled(HRT1Error):
    """A job kind whose pipeline module is not part of this installation (yet)."""


@dataclasses.dataclass
class JobContext:
    job_id: str
    kind: str
    data: Path  # the console's data dir
    inputs: dict[str, Any]
    params: dict[str, Any]
    progress: Callable[[float, str], None]
    log: Callable[[str], None]

    def demo_path(self, key: str = "demo") -> Path:
        name = self.inputs.get(key)
        if not name:
            raise InputError(f"job {self.kind}: input {key!r} is missing")
        return self.data / "demos" / name

    def execution_dir(self) -> Path:
        ex = self.inputs.get("execution")
        if not ex:
            raise InputError(f"job {self.kind}: input 'execution' is missing")
        d = self.data / "executions" / ex
        d.mkdir(parents=True, exist_ok=True)
        return d


@dataclasses.dataclass(frozen=True)
class JobKind:
    name: str
    title: str
    requires: tuple[str, ...]  # python modules that must be importable
    run: Callable[[JobContext], dict]
    inputs: tuple[str, ...]  # required input keys
    defaults: dict = dataclasses.field(default_factory=dict)  # parameter defaults

    def missing(self) -> list[str]:
        return [m for m in self.requires if importlib.util.find_spec(m) is None]

    @property
    def installed(self) -> bool:
        try:
            return not self.missing()
        except (ImportError, ValueError):
            return False

    def describe(self) -> dict:
        return {"kind": self.name, "title": self.title, "installed": self.installed,
                "missing": self.missing(), "inputs": list(self.inputs), "defaults": self.defaults}


def _cli(argv: list[str], ctx: JobContext) -> str:
    """Run an ``hrt1`` verb in this (job) process; its stdout is returned and logged."""
    from server.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(argv)
    out = buf.getvalue()
    for line in out.splitlines()[-40:]:
        ctx.log(line)
    if rc:
        raise HRT1Error(f"hrt1 {' '.join(argv[:1])} failed (exit {rc}); see the job log")
    return out


def _last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            return json.loads(line)
    raise HRT1Error("the stage printed no JSON summary")


# ----------------------------------------------------------------------------- understand

REMOTE_HAND_PARAMS = {"hands_connect": lambda v: v if isinstance(v, str) else tuple(str(e) for e in v),
                      "hands_prefix": str, "hands_timeout_s": float, "hands_max_misses": int}


def run_understand(ctx: JobContext) -> dict:
    from pipeline.demo_store import open_demo
    from pipeline.objects.types import Prompt
    from pipeline.understand import UnderstandConfig, understand

    demo = open_demo(ctx.demo_path().resolve(), check="structure")
    p = ctx.params
    synthetic = truth_dir_for(ctx.data, ctx.inputs["demo"]) is not None
    # hands "remote": a hands worker elsewhere; hands_connect (endpoint or list, default
    # $HRT1_ZENOH_CONNECT of the job process), hands_prefix, hands_timeout_s as UnderstandConfig's
    remote = {k: cast(p[k]) for k, cast in REMOTE_HAND_PARAMS.items() if p.get(k) is not None}
    # a synthetic hand is no MediaPipe hand: the oracle backend (truth + HaMeR-like errors) stands in
    config = UnderstandConfig(hands=p.get("hands", "oracle" if synthetic else "mediapipe"), objects=p.get("objects", "classical"),
                              search_every=int(p.get("search_every", 4)), **remote)
    prompts = None
    if p.get("prompts"):
        prompts = {str(k): Prompt.parse(",".join(str(x) for x in v) if isinstance(v, (list, tuple)) else str(v))
                   for k, v in p["prompts"].items()}
    counts: dict[str, int] = {}

    def progress(stage: str, i: int, n: int) -> None:
        counts[stage] = counts.get(stage, 0) + 1
        ctx.progress(0.05 + 0.9 * min(1.0, counts[stage] / max(n, 1)), f"{stage}: frame {counts[stage]}/{n}")

    ctx.progress(0.02, f"understanding {demo.num_frames} frames (hands {config.hands}, objects {config.objects})")
    result = understand(demo, config, prompts, progress=progress)
    summary = result.summary()
    for m in result.messages[:20]:
        ctx.log(f"frame {m.get('frame_id')}: {m.get('stage')}: {m.get('message')}")
    if result.errors:  # the other stages' results are written; the job still fails with the reason
        raise HRT1Error("; ".join(f"{stage}: {why}" for stage, why in result.errors.items()))
    return {"summary": summary, "hands": (demo.out_dir / "hands.npz").is_file(), "masks": demo.mask_objects()}


# ----------------------------------------------------------------------------- transfer

def truth_dir_for(data: Path, demo: str) -> Path | None:
    """A synthetic scene's ground truth: ``truth/`` beside the (resolved) demo folder, as
    ``hrt1 synth`` writes a scene (the console keeps scenes in DATA/scenes/<name>/)."""
    d = (data / "demos" / demo).resolve().parent / "truth"
    return d if (d / "truth.json").is_file() else None


def run_transfer(ctx: JobContext) -> dict:
    from pipeline.demo_store import open_demo
    from pipeline.grasp import hands_from_truth, load_hands_npz, transfer, transfer_baseline, write_transfer
    from pipeline.grasp.io import HANDS_FILE, transfer_params
    from server.cli.transfer import build_config

    demo = open_demo(ctx.demo_path(), check="structure")
    source = ctx.params.get("hands", "auto")
    hands_file = demo.out_dir / HANDS_FILE
    truth = truth_dir_for(ctx.data, ctx.inputs["demo"])
    if source == "auto":
        source = "understand" if hands_file.is_file() else ("truth" if truth is not None else "understand")
    ctx.progress(0.1, f"loading hands ({source})")
    if source == "truth":
        if truth is None:
            raise InputError(f"demo {ctx.inputs['demo']!r} has no synthetic ground truth; use hands=understand")
        hands = hands_from_truth(truth)
    elif source == "understand":
        if not hands_file.is_file():
            raise InputError(f"{hands_file}: missing: run the 'understand' job on this demo first")
        hands = load_hands_npz(hands_file)
    else:
        raise InputError(f"hands must be 'auto', 'understand' or 'truth', got {source!r}")
    if hands.num_frames != demo.num_frames:
        raise InputError(f"{hands.source}: {hands.num_frames} hand frames but the demo has {demo.num_frames}")
    ns = type("A", (), {"paper": bool(ctx.params.get("paper", False)), "particles": ctx.params.get("particles"),
                        "steps": ctx.params.get("steps"), "smooth": ctx.params.get("smooth"),
                        "no_mesh": bool(ctx.params.get("no_mesh", False))})
    config = build_config(ns)
    method = ctx.params.get("method", "ugcs")
    fn = transfer if method == "ugcs" else transfer_baseline
    ctx.progress(0.2, f"fitting the gripper to {hands.num_frames} hand frames ({method})")
    result = fn(hands, config, demo.meta.grasp_frame, demo.meta.release_frame)
    ctx.progress(0.9, "writing out/transfer")
    params = transfer_params(config, str(Path(hands.source).resolve()) if hands.source else "", method)
    out = write_transfer(demo, result, params)
    summary = result.summary()
    summary["key"] = out.name
    summary["hands_source"] = source
    return summary


# ----------------------------------------------------------------------------- align

def align_flag_below(params: dict) -> float | None:
    """The score below which a pose is flagged: the alignment's own calibrated threshold
    (:class:`pipeline.align.score.ScoreConfig`), unless the job's ``flag_below`` parameter sets
    another (a stricter check, say); None when pipeline.align is not installed."""
    if params.get("flag_below") is not None:
        return float(params["flag_below"])
    if importlib.util.find_spec("pipeline.align") is None:
        return None
    from pipeline.align.score import ScoreConfig

    return float(ScoreConfig().flag_below)


def run_align(ctx: JobContext) -> dict:
    obj = ctx.inputs.get("object")
    if not obj:
        raise InputError("align: input 'object' is missing")
    source = ctx.params.get("source", "auto")
    truth = truth_dir_for(ctx.data, ctx.inputs["demo"])
    if source == "auto":
        source = "align" if importlib.util.find_spec("pipeline.align") else ("truth" if truth else "align")
    ctx.progress(0.1, f"aligning {obj} ({source})")
    if source == "truth":
        if truth is None:
            raise InputError(f"demo {ctx.inputs['demo']!r} has no synthetic ground truth; use source=align")
        info = json.loads((truth / "truth.json").read_text())
        live_truth = truth_dir_for(ctx.data, ctx.inputs["live"])
        if live_truth is None or live_truth.resolve() != truth.resolve():
            raise InputError(f"the ground truth of {ctx.inputs['demo']!r} is not the live frames "
                             f"{ctx.inputs.get('live')!r}' scene")
        if obj not in info["delta_T"]:
            raise InputError(f"object {obj!r} not in the scene ({sorted(info['delta_T'])})")
        dT = np.asarray(info["delta_T"][obj], float)
        fb = align_flag_below(ctx.params)
        return {"object": obj, "delta_T": dT.tolist(), "score": 1.0, "flagged": bool(fb is not None and 1.0 < fb),
                "flag_below": fb, "source": "truth (synthetic ground truth)"}
    if importlib.util.find_spec("pipeline.align") is None:
        raise StageNotInstalled("stage 'align' is not installed (module pipeline.align is missing)")
    from pipeline.align import AlignConfig, RGBDFrame, relative_pose
    from pipeline.demo_store import open_demo
    from pipeline.geometry import invert

    demo = open_demo(ctx.demo_path(), check="structure")
    live = open_demo(ctx.demo_path("live"), check="structure")
    M, N = int(ctx.params.get("demo_frames", 10)), int(ctx.params.get("live_frames", 5))
    last = demo.meta.grasp_frame if demo.meta.grasp_frame is not None else demo.num_frames - 1
    d_idx = sorted(set(np.linspace(0, max(0, last - 1), M).round().astype(int).tolist()))
    l_idx = sorted(set(np.linspace(0, live.num_frames - 1, min(N, live.num_frames)).round().astype(int).tolist()))

    def frames(d, idx):
        T0 = invert(d.T_bc(idx[0]))
        fr, ms = [], []
        for i in idx:
            m = d.mask(obj, i)
            if m is None:
                continue
            fr.append(RGBDFrame(d.rgb(i), d.depth_m(i), T0 @ d.T_bc(i)))
            ms.append(m)
        if not fr:
            raise InputError(f"{d.root}: no masks of {obj!r} on the frames used for alignment "
                             f"(run 'understand' on it first)")
        return fr, ms

    df, dm = frames(demo, d_idx)
    lf, lm = frames(live, l_idx)
    ctx.progress(0.3, f"aligning {obj}: {len(df)} demo x {len(lf)} live frames")
    cfg = AlignConfig()
    if ctx.params.get("flag_below") is not None:
        from pipeline.align.score import ScoreConfig

        cfg = dataclasses.replace(cfg, score=dataclasses.replace(ScoreConfig(),
                                                                 flag_below=float(ctx.params["flag_below"])))
    rp = relative_pose(df, dm, lf, lm, demo.K, cfg, K_live=live.K)
    # the flag is the alignment's own (RelativePose.flagged, its calibrated threshold)
    return {"object": obj, "delta_T": np.asarray(rp.T_delta).tolist(), "score": float(rp.score),
            "flagged": bool(rp.flagged), "flag_below": float(cfg.score.flag_below),
            "source": f"align ({rp.estimator})", "time_s": rp.time_s}


# ----------------------------------------------------------------------------- reference + planning

def live_trajectory(tr: dict, T_bc_live: np.ndarray, deltas: dict, primary: str, secondary: str | None = None):
    """The live reference of the console: :func:`pipeline.align.transfer.transfer_live` (the one
    ``hrt1 transfer-live`` and the e2e benchmark use), from the grasp frame on, with the Gaussian
    SLERP blend of the two objects' ΔT when there is a secondary object. ``tr``: the demo's
    transfer (:func:`pipeline.grasp.read_transfer`), ``deltas``: object -> ΔT (the approved
    poses). Returns its :class:`~pipeline.align.transfer.LiveTrajectory` (``T_be``, ``frames``
    the demo frame per row, ``grasp_index``, ``release_index``, ``weights`` α of the primary)."""
    from pipeline.align.transfer import TransferLiveConfig, transfer_live
    from pipeline.align.types import RelativePose

    g = int(tr["grasp_frame"]) if int(tr["grasp_frame"]) >= 0 else None
    r = int(tr["release_frame"]) if int(tr["release_frame"]) >= 0 else None
    # the operator approved these poses: scores and flags were checked before (the execution's record)
    poses = {n: RelativePose(np.asarray(deltas[n], float), 1.0, False, {}, 0.0, "approved")
             for n in (primary, secondary) if n}
    ok = np.asarray(tr["ok"]).astype(bool)
    width = np.asarray(tr["width"], float) if "width" in tr else np.zeros(len(ok))
    return transfer_live(poses, tr["T_ce"], width, ok, T_bc_live, g, r, primary, secondary or None,
                         TransferLiveConfig(start="grasp" if g is not None else "first"))


def live_points_b(live_root: Path, stride: int = 6, voxel: float = 0.02, exclude: tuple[str, ...] = ()) -> np.ndarray:
    """Live frame 0 as a point cloud in base_link [m], voxel-subsampled (the planner's obstacles)."""
    from pipeline.demo_store import open_demo
    from pipeline.scene_cloud import scene_points_b

    live = open_demo(live_root, check="structure")
    masks = [m for m in (live.mask(obj, 0) for obj in exclude) if m is not None]
    ex = np.any(masks, axis=0) if masks else None
    return scene_points_b(live.depth_m(0), live.K, live.T_bc(0), ex, stride=stride, voxel=voxel)


# ----------------------------------------------------------------------------- the second look

def object_points_b(live_root: Path, obj: str, i: int = 0) -> np.ndarray:
    """(P, 3) [m] the points of ``obj``'s mask in live frame ``i``, in that frame's base frame."""
    from pipeline.demo_store import open_demo
    from pipeline.scene_cloud import scene_points_b

    live = open_demo(live_root, check="structure")
    m = live.mask(obj, i)
    if m is None:
        raise InputError(f"{live_root}: no mask of {obj!r} on frame {i} (run 'understand' on it first)")
    return scene_points_b(live.depth_m(i), live.K, live.T_bc(i), ~m, stride=2, voxel=0.005)


def box_prompt(P_b: np.ndarray, T_bc: np.ndarray, K: np.ndarray, shape: tuple[int, int],
               margin_px: float = 12.0, grow: float = 0.15) -> list[float] | None:
    """The image box [x0, y0, x1, y1] of base-frame points seen from camera T_bc, grown by
    ``grow`` of its size (at least ``margin_px``) for the drift it must absorb; None when no point
    is in view."""
    from pipeline.geometry import invert, transform_points

    p_c = transform_points(invert(T_bc), P_b)
    p_c = p_c[p_c[:, 2] > 0.1]
    if not len(p_c):
        return None
    uv = p_c[:, :2] / p_c[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    H, W = shape
    uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)]
    if len(uv) < 10:
        return None
    lo, hi = uv.min(0), uv.max(0)
    pad = np.maximum(margin_px, grow * (hi - lo))
    lo, hi = np.maximum(lo - pad, 0), np.minimum(hi + pad, [W - 1, H - 1])
    return [round(float(v), 1) for v in (*lo, *hi)]


def base_motion_from_looks(T_bc1, dT1, T_bc2, dT2) -> np.ndarray:
    """T_new_old (old base in the new base frame) as the two looks see it: an object that did not
    move sits at T_bc1 · ΔT1 · T_co^demo before and T_bc2 · ΔT2 · T_co^demo after the base move."""
    from pipeline.geometry import invert

    return np.asarray(T_bc2) @ np.asarray(dT2) @ invert(dT1) @ invert(T_bc1)


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> dict:
    """T_a⁻¹ · T_b in words: dx, dy, dz [m], yaw [rad], translation [m] and rotation [rad]."""
    from pipeline.geometry import invert, pose_error

    D = invert(T_a) @ np.asarray(T_b)
    _, dr = pose_error(np.asarray(T_a), np.asarray(T_b))
    return {"dx_m": float(D[0, 3]), "dy_m": float(D[1, 3]), "dz_m": float(D[2, 3]),
            "yaw_rad": float(np.arctan2(D[1, 0], D[0, 0])), "translation_m": float(np.linalg.norm(D[:3, 3])),
            "rotation_rad": float(dr)}


def _write_plan(path: Path, plan) -> dict:
    from pipeline.demo_store import write_json_atomic

    data = plan.to_json()
    # the waypoints' path parameter as the planner timed them (Plan.to_json does not keep Stage
    # II's Δt): the console times each rest-to-rest piece of the execution on it
    data["s_waypoints"] = np.concatenate([[0.0], np.cumsum(np.asarray(plan.stage2.dt, float))]).tolist()
    write_json_atomic(path, data)
    return data


def build_reference(ctx: JobContext, live_key: str, out_name: str) -> dict:
    """The live reference from the transfer and each object's ΔT in the live folder
    ``inputs[live_key]`` (its frame 0's T_bc is the base frame), and the planner's obstacles
    from that frame; written to ``out_name`` in the execution folder. Stage I uses the first
    look's; a closed-loop Stage II the second look's (no odometry in it)."""
    from pipeline.demo_store import open_demo, write_npz_atomic
    from pipeline.grasp import read_transfer

    inp = ctx.inputs
    tr = read_transfer(ctx.demo_path(), inp.get("transfer_key"))
    live = open_demo(ctx.demo_path(live_key), check="structure")
    deltas = {k: np.asarray(v, float) for k, v in inp["deltas"].items()}
    primary = inp["primary"]
    secondary = inp.get("secondary")
    traj = live_trajectory(tr, live.T_bc(0), deltas, primary, secondary if secondary in deltas else None)
    T_be, idx = traj.T_be, np.asarray(traj.frames)
    if len(T_be) < 2:
        raise InputError("the transfer has fewer than 2 usable gripper poses; rerun transfer")
    points = live_points_b(ctx.demo_path(live_key), exclude=(primary,)) if ctx.params.get("collision", True) \
        else np.zeros((0, 3))
    # the secondary object's points: the fingers may pass close to them at the release (planner)
    target = np.zeros((0, 3))
    if len(points) and secondary:
        try:
            target = object_points_b(ctx.demo_path(live_key), secondary)
        except InputError:
            pass
    gi = traj.grasp_index if int(tr["grasp_frame"]) >= 0 else None
    ri = traj.release_index
    warnings = []
    r = int(tr["release_frame"])
    if ri is not None and 0 <= r and int(idx[ri]) < r - 1:  # the transfer failed on the frames before the release
        warnings.append(f"the gripper opens at demo frame {int(idx[ri])}, {r - int(idx[ri])} frames before the "
                        f"demo's release (frame {r}): the transfer failed on frames {int(idx[ri]) + 1}.."
                        f"{int(idx[ri + 1]) - 1 if ri + 1 < len(idx) else len(tr['ok']) - 1}, so the object is let "
                        "go where the hand was then; rerun the transfer (another hand source) before executing")
    if inp.get("torso") is not None:
        torso = float(inp["torso"])
    else:  # no robot state: the torso the live camera pose was taken at (its head kinematics fit)
        from pipeline.planning.reference import torso_from_camera

        fit = torso_from_camera(live.T_bc(0))
        torso = float(fit[0]) if fit[3] < 2e-3 and fit[4] < 1e-2 else 0.0
    write_npz_atomic(ctx.execution_dir() / out_name, T_be=T_be, demo_index=idx, points_b=points, target_b=target,
                     torso_lift=np.float64(torso), grasp_index=np.int64(-1 if gi is None else gi),
                     release_index=np.int64(-1 if ri is None else ri), blend_weight=traj.weights)
    return {"T_be": T_be, "demo_index": idx, "points_b": points, "target_b": target, "torso_lift": torso,
            "grasp_index": -1 if gi is None else gi, "release_index": -1 if ri is None else ri, "warnings": warnings}


def _request(T_be, points, q_start, torso: float, gi: int, ri: int, frames=None, target=None):
    """The planner's request; ``frames`` the demo frame of each reference row (a reference from
    the grasp on skips the frames whose transfer failed: Stage II's Δt follows the frame time)."""
    from pipeline.planning import PlanRequest, planning_robot

    robot = planning_robot(round(torso, 6))
    return PlanRequest.build(T_be, points_b=points if points is not None and len(points) else None,
                             q_start=q_start, torso_lift=torso, grasp_index=None if gi < 0 else gi,
                             release_index=None if ri < 0 else ri, lower=robot.lower, upper=robot.upper,
                             frames=None if frames is None else np.asarray(frames, np.int64),
                             target_b=target if target is not None and len(target) else None)


def run_plan_base(ctx: JobContext) -> dict:
    """Reference from the approved ΔT of each object, then Stage I (base) + Stage II + TOPP-RA;
    when no base pose reaches the reference at the robot's torso height, other heights are tried
    (:func:`pipeline.planning.plan_base`) and the result's ``torso`` is the one to drive with."""
    from pipeline.planning import plan_base

    inp = ctx.inputs
    exdir = ctx.execution_dir()
    ctx.progress(0.05, "building the live reference from the approved poses")
    ref = build_reference(ctx, "live", "reference.npz")
    T_be, torso = ref["T_be"], ref["torso_lift"]
    q_start = np.asarray(inp["q_start"], float) if inp.get("q_start") is not None else None
    ctx.progress(0.2, f"Stage I: base pose with {len(T_be)} waypoints")
    req = _request(T_be, ref["points_b"], q_start, torso, ref["grasp_index"], ref["release_index"],
                   ref["demo_index"], ref.get("target_b"))
    t0 = time.perf_counter()
    res = plan_base(req, method=ctx.params.get("method", "hrt1"))
    data = _write_plan(exdir / "plan_stage1.json", res)
    ctx.progress(1.0, "base optimized")
    return {"base": data["base"], "torso": float(res.torso_lift), "torso_changed": bool(abs(res.torso_lift - torso) > 1e-3),
            "plan": "plan_stage1.json", "seconds": time.perf_counter() - t0,
            "waypoints": len(T_be), "metrics": data["metrics"], "solver": data["solver"],
            "points": len(ref["points_b"]), "warnings": ref["warnings"]}


def run_plan_joints(ctx: JobContext) -> dict:
    """Stage II in the base frame reached after the base motion.

    Closed loop (``inputs.closed_loop``, the console's default): the reference is rebuilt from the
    second look (its live folder ``inputs.live``, its ΔT per object), so it is in the new base
    frame as perceived from there. Open loop (the paper): the first look's reference moved into
    the new base frame by the odometry's ``inputs.T_new_old`` (odometry drift goes into the arm's
    trajectory)."""
    from pipeline.planning import plan
    from pipeline.planning.result import lead_in_ok

    inp = ctx.inputs
    exdir = ctx.execution_dir()
    closed = bool(inp.get("closed_loop"))
    if closed:
        ctx.progress(0.05, f"building the reference from the second look ({inp.get('live')})")
        ref = build_reference(ctx, "live", "reference_look2.npz")
        T_be, P, Tg = ref["T_be"], ref["points_b"], ref.get("target_b")
        gi, ri = ref["grasp_index"], ref["release_index"]
        warnings = ref["warnings"]
    else:
        if inp.get("T_new_old") is None:
            raise InputError("plan_joints: open loop needs input 'T_new_old' (the odometry's base motion)")
        with np.load(exdir / "reference.npz") as z:
            ref = {k: z[k] for k in z.files}
        T_nb = np.asarray(inp["T_new_old"], float)  # old base in the new base frame
        T_be = T_nb[None] @ ref["T_be"]
        P = ref["points_b"]
        P = P @ T_nb[:3, :3].T + T_nb[:3, 3] if len(P) else P
        Tg = ref.get("target_b")
        Tg = Tg @ T_nb[:3, :3].T + T_nb[:3, 3] if Tg is not None and len(Tg) else None
        gi, ri = int(ref["grasp_index"]), int(ref["release_index"])
        warnings = []
    torso = float(inp.get("torso", float(ref["torso_lift"])))
    q_start = np.asarray(inp["q_start"], float) if inp.get("q_start") is not None else None
    req = _request(T_be, P, q_start, torso, gi, ri, ref.get("demo_index"), Tg)
    ctx.progress(0.2, f"Stage II: joint trajectory over {len(T_be)} waypoints ({'closed' if closed else 'open'} loop)")
    t0 = time.perf_counter()
    res = plan(req, method=ctx.params.get("method", "hrt1"), fixed_base=True)
    data = _write_plan(exdir / "plan_stage2.json", res)
    ctx.progress(1.0, "trajectory optimized")
    s = data["solver"]
    checks = {"status": s["status"], "limits_ok": max(s["timed_max_ratios"]) <= 1.02,  # the robot accepts 2 % over
              "collision_ok": s["min_clearance_m"] is None or s["min_clearance_m"] > -1e-3,
              # the straight move from the arm's joints to the standoff, which execution runs first
              "lead_in_ok": lead_in_ok(s)}
    return {"plan": "plan_stage2.json", "seconds": time.perf_counter() - t0, "metrics": data["metrics"],
            "solver": s, "duration_s": data["timed"]["t"][-1], "checks": checks, "closed_loop": closed,
            "reference": "reference_look2.npz" if closed else "reference.npz", "warnings": warnings,
            "passed": bool(checks["limits_ok"] and checks["collision_ok"] and checks["lead_in_ok"])}


# ----------------------------------------------------------------------------- import

#: the Fetch head camera's topics (what its own recordings hold); the import endpoint can override them
FETCH_BAG_TOPICS = {"rgb_topic": "/head_camera/rgb/image_raw",
                    "depth_topic": "/head_camera/depth_registered/image_raw"}


def run_import_bag(ctx: JobContext) -> dict:
    from pipeline.bag_import import BagImportConfig, import_bag

    bag = Path(ctx.inputs["bag"])
    out = ctx.data / "demos" / ctx.inputs["name"]
    cfg_fields = {f.name for f in dataclasses.fields(BagImportConfig)}
    unknown = sorted(set(ctx.params) - cfg_fields)
    if unknown:
        raise InputError(f"import_bag: unknown parameter(s) {', '.join(unknown)} (known: {', '.join(sorted(cfg_fields))})")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in ctx.params.items()}  # JSON lists -> tuples
    cfg = BagImportConfig(**kw)
    ctx.progress(0.05, f"reading {bag.name}")
    report = import_bag(bag, out, cfg, progress=lambda d, n: ctx.progress(0.1 + 0.85 * d / max(n, 1),
                                                                          f"frame {d}/{n}"))
    # an upload the console stored only for this job goes once the demo holds its frames (a failed
    # import keeps it, so the job can be rerun); a bag named by path elsewhere is the user's
    removed = bag.resolve().parent == (ctx.data / "uploads").resolve()
    if removed:
        bag.unlink(missing_ok=True)
    return {"demo": ctx.inputs["name"], "report": dataclasses.asdict(report) if dataclasses.is_dataclass(report)
            else str(report), "upload_removed": removed}


def run_selftest(ctx: JobContext) -> dict:
    """A diagnostic job: ``seconds`` of progress, optionally writing one file into the demo's out/."""
    n = max(1, round(float(ctx.params.get("seconds", 1.0)) / 0.1))
    for i in range(n):
        time.sleep(0.1)
        ctx.progress((i + 1) / n, f"step {i + 1}/{n}")
    return {"steps": n}


# ----------------------------------------------------------------------------- registry

KINDS: dict[str, JobKind] = {k.name: k for k in (
    JobKind("understand", "objects + hands on every demo frame (out/hands.npz, out/masks/)",
            ("pipeline.understand",), run_understand, ("demo",)),
    JobKind("transfer", "hand -> Fetch gripper trajectory (UGCS)", ("pipeline.grasp",), run_transfer, ("demo",),
            {"method": "ugcs", "hands": "auto"}),
    JobKind("align", "relative pose demo -> live of one object", (), run_align, ("demo", "live", "object"),
            {"source": "auto"}),
    JobKind("plan_base", "live reference + Stage I base pose (+ Stage II check)", ("pipeline.planning",),
            run_plan_base, ("demo", "live", "execution", "deltas", "primary"), {"method": "hrt1"}),
    JobKind("plan_joints", "Stage II joint trajectory + TOPP-RA after the base motion (closed loop: from the "
            "second look)", ("pipeline.planning",), run_plan_joints, ("execution",), {"method": "hrt1"}),
    JobKind("import_bag", "import a ROS bag into a demo", ("pipeline.bag_import", "rosbags"), run_import_bag,
            ("bag", "name"), dict(FETCH_BAG_TOPICS)),
    JobKind("selftest", "diagnostic: progress for a few seconds", (), run_selftest, ()),
)}
