"""One trial: a processed demo, a new placement, one method, from the first look to the score.

``hrt1`` (ours, the console's default flow):

1. look: N live frames from the start pose -> masks -> ΔT per object (M x N frames) -> flag
   (only recorded: this look places the base, not the arm; ``first_look_base_only``);
2. the live reference T_be (single-object transfer, or the dual Gaussian SLERP blend), the
   obstacle cloud from live frame 0;
3. Stage I (base pose) -> the base driven there on odometry (with its noise);
4. **a second look from the new pose** (closed loop): new live frames, new ΔT, the reference
   and the cloud rebuilt in the new base frame: the drift of the drive does not reach the arm;
   an object whose alignment to the demo fails or is flagged here is aligned to the first look's
   frames and chained through it (:func:`.perception.look`); a flagged pose is a stop (the
   operator would check it);
5. Stage II + TOPP-RA -> the plan's checks (limits, clearance) -> execution -> score. When the
   corrected reference is out of reach from where the base stopped (the drive's drift moved it
   past the arm's reach), or reached only by giving way (``replace_max_trans`` / ``_rot``), Stage I
   places the base again for it, the base drives, the robot looks
   once more, and Stage II plans from that look (at most ``base_retries`` times).

``hrt1_open``: the same without step 4 (the paper): Stage II tracks the first look's reference
moved into the new base frame by the odometry's displacement.

``ditto``: the DITTO-style baseline (:mod:`.ditto`): the object's demo pose track moved by the
alignment, a grasp from an antipodal sampler on the live object cloud (the candidate nearest our
transferred grasp), the gripper rigidly on the object from the grasp on; the base goes to a
Stage I pose for that reference (DITTO has no base placement of its own: we give it ours), open
loop; per-waypoint IK, waypoints without a solution skipped.

A trial never raises: a failing stage ends it with ``status`` "failed" (or "stopped" for a
flagged pose, the operator's check), the stage and the reason.
"""
from __future__ import annotations

import time
import traceback
from pathlib import Path

import numpy as np

from ..align import AlignConfig, transfer_live
from ..errors import HRT1Error
from ..geometry import invert
from .config import E2EConfig
from .execute import Log, SimClock, drive_base, execute_plan, move_torso
from .perception import DemoFrames, Look, look
from .prepare import PreparedDemo
from .score import score_trial, tracking
from .world import Placement, capture, make_sim


class TrialStop(Exception):
    def __init__(self, status: str, stage: str, reason: str):
        super().__init__(reason)
        self.status, self.stage, self.reason = status, stage, reason


def _look(prep: PreparedDemo, demo: DemoFrames, sim, folder: Path, cfg: E2EConfig, noise_seed: int,
          stage: str, flag_stops: bool = True, chain_from: Look | None = None,
          aim_b: np.ndarray | None = None) -> Look:
    acfg = AlignConfig(demo_frames=cfg.align_demo_frames, live_frames=cfg.live_frames)
    folder, _, masks0 = capture(prep.plan, sim, folder, cfg.live_frames, noise_seed, aim_b)
    lk = look(demo, folder, prep.names, masks0, acfg, chain_from)
    if lk.errors:
        name, why = next(iter(lk.errors.items()))
        raise TrialStop("failed", stage, f"alignment of {name} failed: {why}")
    if cfg.flag_stops and flag_stops and lk.flagged:
        raise TrialStop("stopped", stage, f"flagged pose of {', '.join(lk.flagged)} (the operator would check it)")
    return lk


def hrt1_reference(prep: PreparedDemo, lk: Look):
    """(T_be (T, 4, 4) in the base frame of the look, grasp row, release row, demo frames)."""
    names = prep.names
    traj = transfer_live(lk.poses, prep.T_ce, prep.width, prep.ok, lk.T_bc, prep.grasp_frame,
                         prep.release_frame, names[0], names[1] if len(names) > 1 else None)
    return traj.T_be, traj.grasp_index, traj.release_index, np.asarray(traj.frames)


def _request(T_be, points, q_start, torso, gi, ri, frames, target=None):
    from ..planning import PlanRequest, planning_robot

    robot = planning_robot(round(torso, 6))
    return PlanRequest.build(T_be, points_b=points if points is not None and len(points) else None,
                             q_start=q_start, torso_lift=torso, grasp_index=gi, release_index=ri,
                             lower=robot.lower, upper=robot.upper, frames=frames, target_b=target), robot


def _checks(res, collision: bool = True) -> tuple[bool, str]:
    """The console's checks before a plan is sent: limits (the robot refuses 2 % over), clearance
    (DITTO runs without a collision check: ``collision`` False)."""
    d = res.to_json()["solver"]
    if max(d["timed_max_ratios"]) > 1.02:
        return False, f"timed trajectory over the joint limits ({max(d['timed_max_ratios']):.3f} x)"
    c = d["min_clearance_m"]
    if collision and c is not None and c < -1e-3:
        return False, f"the arm would collide with the scene (clearance {c * 1000:.1f} mm)"
    from ..planning.result import lead_in_ok

    ls, lo = d.get("lead_in_clearance_m"), d.get("lead_in_self_distance_m")
    if collision and not lead_in_ok(d):
        mm = lambda v: "-" if v is None else f"{v * 1000:.1f} mm"  # noqa: E731
        return False, (f"the move from the arm's current joints to the standoff would collide "
                       f"(scene clearance {mm(ls)}, self distance {mm(lo)})")
    return True, ""


def _drive(clock: SimClock, p1, torso: float, cfg: E2EConfig, row: dict, stage: str):
    """The base to Stage I's pose on odometry, then the torso to its height: (drive result, torso)."""
    dr = drive_base(clock, tuple(p1.base), cfg.drive_timeout)
    if not dr.reached:
        raise TrialStop("failed", stage, f"the base did not reach its goal in {cfg.drive_timeout:.0f} s")
    return dr, _set_torso(clock, p1, torso, row)


def _aim_after_drive(last: Look, T_new_old: np.ndarray) -> np.ndarray | None:
    """Where the next look points the head, in the new base frame: the mean of the last look's
    object centres (3 cm up), moved by the drive's odometry (the robot's belief, not the truth)."""
    if not last.centres_b:
        return None
    c = np.mean(list(last.centres_b.values()), axis=0) + np.array([0.0, 0.0, 0.03])
    return T_new_old[:3, :3] @ c + T_new_old[:3, 3]


def _look_again(prep: PreparedDemo, demo: DemoFrames, sim, workdir: Path, cfg: E2EConfig, seed: int, k: int,
                first: Look, last: Look, T_new_old: np.ndarray):
    """The closed loop's look number ``k`` + 2 (chained through the ``first`` look where needed), the
    head pointed where the ``last`` look saw the objects, moved by odometry, and the reference
    rebuilt from it: (look, (T_be, grasp row, release row, frames))."""
    lk = _look(prep, demo, sim, workdir / f"look{1 + k}", cfg, seed * 10 + 2 + k, "look_again", chain_from=first,
               aim_b=_aim_after_drive(last, T_new_old))
    return lk, hrt1_reference(prep, lk)


def _set_torso(clock: SimClock, p1, torso: float, row: dict) -> float:
    """The torso to Stage I's height (:func:`pipeline.planning.plan_base` may choose another)."""
    if abs(p1.torso_lift - torso) < 0.005:
        return torso
    if not move_torso(clock, p1.torso_lift):
        raise TrialStop("failed", "torso", f"the torso did not reach {p1.torso_lift:.3f} m")
    row.setdefault("torso_moves", []).append([round(torso, 4), round(float(p1.torso_lift), 4)])
    return float(p1.torso_lift)


def _poor_plan(p, cfg: E2EConfig) -> str:
    """Why the Stage II plan ``p`` only reaches its reference by giving way ("" when it does not)."""
    m = p.metrics
    if m.max_trans > cfg.replace_max_trans or m.max_rot > cfg.replace_max_rot:
        return f"gives way by up to {m.max_trans * 1000:.0f} mm / {m.max_rot:.2f} rad"
    return ""


def run_trial(prep: PreparedDemo, demo: DemoFrames, placement: Placement, method: str, cfg: E2EConfig,
              workdir: Path) -> dict:
    from ..errors import NoSolutionFound
    from ..planning import plan, plan_base

    row: dict = {"task": prep.task, "placement": placement.seed, "method": method, "status": "ok", "stage": "",
                 "reason": "", "grasp_success": False, "task_completion": False, "seconds": {}}
    sec = row["seconds"]
    bias = np.random.default_rng([placement.seed, 91]).normal(0.0, cfg.odom_bias_std)
    sim = make_sim(prep.plan, placement, cfg.odom_noise, odom_seed=placement.seed, control_rate=cfg.control_rate,
                   odom_bias=tuple(bias))
    row["odom_bias"] = [float(b) for b in bias]
    clock = SimClock(sim, cfg.control_rate)
    T_wo_start = {n: T.copy() for n, T in placement.T_wo.items()}
    arm_cols = [sim._col[n] for n in sim.model.arm_joints]
    torso = float(sim.q[sim._col[sim.model.torso_joint]])
    workdir = Path(workdir)
    stage = "look"
    try:
        # the closed loop's first look only places the base: the arm's plan comes from the second
        # look, and that one must pass the check (a flag here is recorded, not a stop)
        lk = _look(prep, demo, sim, workdir / "look0", cfg, placement.seed * 10 + 1, "look",
                   flag_stops=not (method == "hrt1" and cfg.first_look_base_only))
        row["flagged_first_look"] = lk.flagged
        sec["segment"], sec["align"] = lk.seconds["segment"], lk.seconds["align"]
        row["scores"] = {n: float(p.score) for n, p in lk.poses.items()}
        stage = "reference"
        if method == "ditto":
            from .ditto_trial import ditto_reference_b

            t0 = time.perf_counter()
            T_be, gi, ri, frames, info = ditto_reference_b(prep, lk)
            sec["ditto_reference"] = time.perf_counter() - t0
            row["ditto"] = info
        else:
            T_be, gi, ri, frames = hrt1_reference(prep, lk)
        stage = "plan_base"
        req, robot = _request(T_be, lk.points_b, sim.q[arm_cols].copy(), torso, gi, ri, frames, lk.target_b)
        try:
            p1 = plan_base(req, method="hrt1")
        except NoSolutionFound as exc:
            raise TrialStop("failed", stage, str(exc)) from None
        sec["stage1"] = float(p1.seconds.get("stage1", 0.0))
        row["base_goal"] = [float(v) for v in p1.base]
        stage = "drive"
        clock.log = Log()
        dr, torso = _drive(clock, p1, torso, cfg, row, stage)
        row["drive"] = {"reached": dr.reached, "seconds": dr.seconds, "odom_error_m": dr.odom_error_m,
                        "odom_error_rad": dr.odom_error_rad}
        if method == "hrt1":
            stage = "look_again"
            row["base_retries"] = 0
            lk2, (T_be2, gi, ri, frames) = _look_again(prep, demo, sim, workdir, cfg, placement.seed, 0, lk, lk,
                                                       dr.T_new_old)
            sec["segment2"], sec["align2"] = lk2.seconds["segment"], lk2.seconds["align"]
            row["chained"] = [n for n, p in lk2.poses.items() if p.stats.get("chained")]
            points2, target2 = lk2.points_b, lk2.target_b
            T_w_frame = sim.T_wb()  # the frame the reference was perceived in, truly
        else:
            T_nb = dr.T_new_old
            T_be2 = T_nb[None] @ T_be
            points2 = lk.points_b @ T_nb[:3, :3].T + T_nb[:3, 3] if len(lk.points_b) else lk.points_b
            target2 = None if lk.target_b is None else lk.target_b @ T_nb[:3, :3].T + T_nb[:3, 3]
            T_w_frame = placement.T_wb @ invert(T_nb)  # the first look's base, as the robot believes it moved
        stage = "plan_joints"
        while True:
            req2, robot = _request(T_be2, points2, sim.q[arm_cols].copy(), torso, gi, ri, frames, target2)
            retry = method == "hrt1" and row["base_retries"] < cfg.base_retries
            try:
                p2 = plan(req2, method="ik" if method == "ditto" else "hrt1", fixed_base=True)
                why = _poor_plan(p2, cfg)
                if not (retry and why):
                    break
            except NoSolutionFound as exc:
                if not (retry and exc.status == "unreachable"):
                    raise TrialStop("failed", stage, str(exc)) from None
                p2, why = None, "out of reach"
            # closed loop: the corrected reference is out of reach, or only reached by giving way,
            # from where the base stopped (the drive's drift): place the base again for it,
            # drive, look again
            row["base_retries"] += 1
            row.setdefault("replaced_because", []).append(why)
            stage = "plan_base_again"
            try:
                p1 = plan_base(req2, method="hrt1")
            except NoSolutionFound as exc:
                if p2 is not None:  # keep the plan we have: it is valid, if not as close
                    stage = "plan_joints"
                    break
                raise TrialStop("failed", stage, str(exc)) from None
            stage = "drive_again"
            T_wb_then = sim.T_wb()
            dr, torso = _drive(clock, p1, torso, cfg, row, stage)
            row.setdefault("drive_again", []).append({"seconds": dr.seconds, "odom_error_m": dr.odom_error_m,
                                                      "moved_m": float(np.linalg.norm(
                                                          (invert(T_wb_then) @ sim.T_wb())[:2, 3]))})
            stage = "look_again"
            lk2, (T_be2, gi, ri, frames) = _look_again(prep, demo, sim, workdir, cfg, placement.seed,
                                                       row["base_retries"], lk, lk2, dr.T_new_old)
            sec["align2"] += lk2.seconds["align"]
            sec["stage1"] += float(p1.seconds.get("stage1", 0.0))
            points2, target2 = lk2.points_b, lk2.target_b
            T_w_frame = sim.T_wb()
            stage = "plan_joints"
        sec["stage2"] = float(p2.seconds.get("stage2", 0.0))
        sec["toppra"] = float(p2.seconds.get("toppra", 0.0))
        row["plan"] = {"waypoints": len(p2.q_waypoints), "kept": len(p2.kept_indices),
                       "reference_rows": len(T_be2), "status": p2.stage2.status.value,
                       "metrics": p2.metrics.to_dict()}
        ok, why = _checks(p2, collision=method != "ditto")
        if not ok:
            raise TrialStop("failed", stage, why)
        stage = "execute"
        clock.log = Log()
        s_w = np.concatenate([[0.0], np.cumsum(p2.stage2.dt)])
        ex = execute_plan(clock, p2.q_waypoints, p2.gripper_closed, robot.vlim, dwell=cfg.grasp_dwell, s_waypoints=s_w,
                          lead_in=p2.stage2.q_lead_in)
        log = clock.log.arrays()
        row["executed_s"] = ex.seconds
        row["tracking"] = tracking(log, ex.waypoint_times, p2.stage2.T_target, T_w_frame)
        row.update(score_trial(prep.plan, T_wo_start, log, cfg.lift_min, cfg.path_tol))
        row["_log"] = log
        row["_reference_w"] = np.einsum("ij,njk->nik", T_w_frame, p2.stage2.T_target)
        row["_waypoint_times"] = ex.waypoint_times
        if not ex.ok:  # the plan did not run to its end: not a completed task, whatever the poses say
            row["task_completion"] = False
            raise TrialStop("failed", stage, ex.reason)
        if not row["task_completion"]:
            row["status"], row["stage"] = "failed", "score"
            row["reason"] = _why_failed(row)
    except TrialStop as exc:
        row.update(status=exc.status, stage=exc.stage, reason=exc.reason)
    except HRT1Error as exc:
        row.update(status="failed", stage=stage, reason=f"{type(exc).__name__}: {exc}")
    except Exception as exc:  # noqa: BLE001 - a trial reports, the run goes on
        row.update(status="failed", stage=stage, reason=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc(limit=6))
    live = [sec.get(k, 0.0) for k in ("align", "stage1", "align2", "stage2", "toppra")]
    sec["live_side"] = float(sum(live))
    return row


def _why_failed(row: dict) -> str:
    if not row["grasp_success"]:
        return "grasp failed: the object was not lifted with the gripper"
    if not row["released"]:
        return "the object was never released"
    bad = [f"{k} {c['value']:.4g} > {c['tol']:.4g}" for k, c in row["goal"].get("criteria", {}).items() if not c["ok"]]
    if bad:
        return "goal not met: " + ", ".join(bad)
    if not row["path_ok"]:
        return f"the object's path left the demo's by {row['path_deviation_m'] * 100:.1f} cm"
    return "task not completed"
