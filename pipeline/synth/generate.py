"""``hrt1 synth``: a synthetic demo + live scene with ground truth.

``generate(task, seed, out)`` writes::

    out/demo/    the human demonstration, demo layout (DESIGN.md §4), with masks of both objects
                 in out/masks/<object>/ and meta.json (task, objects, fps, hand side, grasp and
                 release frames)
    out/live/    the same task with the objects placed elsewhere and the robot base moved: a few
                 static frames without the hand (demo layout, with masks); an object that starts
                 on the other (a stacked start, ``TaskInstance.stacked_start``) is placed on it
    out/truth/   truth.json + demo.npz + live.npz (format below)

Everything is a pure function of (task, seed, frames, live_frames): the same arguments give
byte-identical files (meta.json's ``created`` is a fixed timestamp for that reason). A failed
run leaves nothing: the scene is built in a hidden sibling folder and renamed into place.

Frames and conventions (DESIGN.md §3): {w} the world (floor z = 0, z up; the table's centre is
above the origin), {b} the robot base (``base_link``) at ``T_wb``, {c} the head camera optical
frame, ``T_wc = T_wb · T_bc`` with ``T_bc`` the robot model's head camera FK at the stored torso
height and head pan / tilt. {o} object frames (centre of the bottom face, z up; see
``tasks.py``), {e} the Fetch ``gripper_link``.

Truth format (``truth/``)
-------------------------
``truth.json``::

    format_version, generator, task, task_description, seed, fps, image_size [W, H], K (3x3),
    hand_side, hand_scale (the thumb and index fingertip pads touch the grasped faces; the tip
    keypoints lie about a finger radius beyond them: ``hand.HandModel``), num_frames {demo, live}, grasp_frame, release_frame,
    phases [names: motion.PHASES, or motion.WIPE_PHASES for a task that wipes],
    keyframes [first frame of each phase, then the last frame],
    keypoint_names [21, MediaPipe order], hand_bones [[i, j]...],
    objects: [{name, role: manipulated|secondary, kind, material, dims, footprint, half_xy,
               height, grasp_width, support_z, T_o_pinch, parts: [{kind, size, T_op}]}]
             (order = the N axis of the npz arrays; manipulated first)
    table: {height, hx, hy, thickness, centre_xy}
    robot: {demo: {T_wb, T_bc, T_wc, torso, head_pan, head_tilt},
            live: {...same...}, gripper_pad_center_e, gripper_max_opening}
    delta_T: {object: 4x4}     ΔT with T_co^live = ΔT · T_co^demo[frame 0] (camera frames of each)
    goal: {kind, params}        for goal_satisfied(goal, T_w_obj1, T_w_obj2[, path_w_obj1=...])
                                (a wipe goal's ``wipe_travel`` is the demo's measured travel)
    goal_results: {demo_initial, demo_final, ideal_transfer}   (goal_satisfied details; the ideal
                  transfer puts obj1's final pose at ΔT_ref · T_co1^demo[last] in the live camera,
                  ref = the secondary object, or obj1 itself for a single-object task; each
                  with obj1's path: frame 0 only, all demo frames, the demo path transferred)
    reachability: {checked, reachable, max_pos_err, max_rot_err, torso, ...}
                  IK of T_be = T_bc · T_ce for every demo frame, robot at the demo base pose
    planning_attempts: scenes sampled until one was reachable
    depth_noise: the KinectNoise parameters (see depth_noise.py)
    scene: {primitives: [{name, kind, size, material, owner, dynamic, uv_offset}] (demo; order =
            the P axis of the npz arrays), live_primitives: [...], materials: {name: {uv_mode,
            metres_per_texture, ir_dark}}}
    npz: {key: description} for both npz files

``demo.npz`` (F = demo frames, N = objects, P = primitives; float64 unless said)::

    T_wo (F, N, 4, 4), T_co (F, N, 4, 4)     object poses, world and camera frame
    hand_kp_w (F, 21, 3), hand_kp_c (F, 21, 3)  hand keypoints [m], world / camera frame
    hand_kp_2d (F, 21, 2)                    pixel coordinates (u right, v down; pixel centres integer)
    hand_kp_visible (F, 21) bool             inside the image and nothing > 2 cm in front of it
    T_we (F, 4, 4), T_ce (F, 4, 4)           ideal gripper_link poses
    gripper_width (F,)                       [m] opening: object width while grasped, wider else
    grasped (F,) bool, phase (F,) int8       grasp_frame <= i <= release_frame; index into phases
    T_w_pinch (F, 4, 4)                      pinch frame of the hand (gripper frame at the pad centre)
    masks (F, N, H, ceil(W/8)) uint8         visible masks, np.packbits along the image rows (axis -1)
    amodal (F, N, H, ceil(W/8)) uint8        unoccluded silhouettes, packed the same way
    occlusion (F, N)                          1 - |visible| / |amodal|
    prim_T_wp (F, P, 4, 4), prim_size (F, P, 3)   the scene description per frame (primitives.py)
    T_wc, T_bc, T_wb (4, 4)
``live.npz``: the same keys without the hand and gripper ones (L = live frames), plus
``delta_T (N, 4, 4)`` (as in truth.json).

Masks unpack with ``np.unpackbits(m, axis=-1)[..., :W].astype(bool)``.
"""
from __future__ import annotations

import dataclasses
import io
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import InputError
from ..geometry import invert, make_T, planar_T, rot_z, so3_exp
from . import camera as cam
from .depth_noise import KinectNoise
from .hand import BONES, KEYPOINT_NAMES, HandModel, gripper_pose_from_pinch
from .motion import MIN_FRAMES, PHASES, plan_motion
from .primitives import Primitive, box, plane
from .raycast import Buffers, RayCaster
from .tasks import (
    Goal,
    SceneObject,
    StackedStart,
    TaskInstance,
    get_task,
    goal_satisfied,
    support_travel,
)
from .textures import (
    Material,
    cloth_texture,
    floor_texture,
    object_texture,
    skin_texture,
    wall_texture,
    wood_texture,
)

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
GENERATOR = "hrt1.synth/1"
CREATED = "2000-01-01T00:00:00+00:00"  # fixed: the same seed gives byte-identical files
DEFAULT_FRAMES = 100  # 10 s at 10 fps
DEFAULT_LIVE_FRAMES = 5

# random streams (numpy SeedSequence entropy [seed, stream, ...])
_S_TASK, _S_TEX, _S_NOISE_DEMO, _S_NOISE_LIVE, _S_WORLD, _S_EXTRA_LIVE = 1, 2, 3, 4, 5, 6


@dataclasses.dataclass(frozen=True)
class LivePlacement:
    """Wider live placements (the alignment benchmark): each object is moved up to ``max_shift``
    on the table from where it stood in the demo (world frame, uniform in the disc), turned by up
    to ``max_yaw`` about the vertical and tilted by up to ``max_tilt`` about a random horizontal
    axis (then raised so that its footprint's lowest corner touches the table). It must end up
    in front of the live robot (x in ``x_range``, |y| <= ``y_max`` in the live base frame) and
    clear of the other objects. ``None`` in :class:`SynthConfig` keeps the default placement."""

    max_shift: float = 0.5  # [m]
    max_yaw: float = float(np.deg2rad(90.0))  # [rad]
    max_tilt: float = float(np.deg2rad(20.0))  # [rad]
    x_range: tuple[float, float] = (0.55, 0.95)  # [m] live base frame
    y_max: float = 0.30  # [m]

    def __post_init__(self):
        if not (self.max_shift >= 0 and self.max_yaw >= 0 and 0 <= self.max_tilt < np.pi / 2):
            raise InputError(f"LivePlacement: shift, yaw >= 0 and tilt in [0, 90 deg) expected, got {self}")


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    frames: int = DEFAULT_FRAMES
    live_frames: int = DEFAULT_LIVE_FRAMES
    fps: float = cam.FPS  # [Hz]
    hand_side: str = "right"
    check_reach: bool = True  # IK of every demo frame; resample the scene until reachable
    max_attempts: int = 30
    jpeg_quality: int = 95
    rgb_noise: float = 0.008  # std of the colour sensor noise (0..1 scale)
    noise: KinectNoise = dataclasses.field(default_factory=KinectNoise)
    live_placement: LivePlacement | None = None  # None: the default live placement

    def __post_init__(self):
        if self.frames < MIN_FRAMES:
            raise InputError(f"--frames must be at least {MIN_FRAMES}, got {self.frames}")
        if self.live_frames < 1:
            raise InputError(f"--live-frames must be at least 1, got {self.live_frames}")
        if self.hand_side not in ("right", "left"):
            raise InputError(f"hand side must be 'right' or 'left', got {self.hand_side!r}")


# ----------------------------------------------------------------------------- the robot

def _robot_api():
    """The project's Fetch model (pipeline.robot); imported lazily."""
    from ..robot.model import GRIPPER_MAX_OPENING, GRIPPER_PAD_CENTER_E, FetchModel

    return FetchModel, np.asarray(GRIPPER_PAD_CENTER_E, float), float(GRIPPER_MAX_OPENING)


_ROBOT_CACHE: dict[str, Any] = {}


def get_robot():
    """(robot model, pad centre in {e}, max opening) of the project's Fetch model, cached."""
    if "robot" not in _ROBOT_CACHE:
        FetchModel, pad, max_open = _robot_api()
        robot = FetchModel.default() if hasattr(FetchModel, "default") else FetchModel()
        _ROBOT_CACHE["robot"] = (robot, pad, max_open)
    return _ROBOT_CACHE["robot"]


def _arm_neutral(robot) -> np.ndarray:
    from ..robot.description import ARM_JOINTS

    q = robot.neutral_config()
    if isinstance(q, dict):
        q = [q[n] for n in ARM_JOINTS]
    return np.asarray(q, dtype=np.float64)


def check_reachability(robot, T_be_seq: np.ndarray, torso: float, pos_tol: float = 1e-3,
                       rot_tol: float = 1e-2) -> dict[str, Any]:
    """IK of every pose (first one with seeded restarts, then each seeded from the previous one);
    returns the worst errors of FK(solution) against the targets."""
    from ..geometry import pose_error
    from ..robot.ik import solve_ik, solve_ik_trajectory

    first = solve_ik(robot, T_be_seq[0], _arm_neutral(robot), torso=torso, restarts=12,
                     rng=np.random.default_rng(0))
    traj = solve_ik_trajectory(robot, T_be_seq, first.q, torso=torso)
    results = list(getattr(traj, "results", traj))
    # a waypoint the warm-started solve missed gets seeded restarts (reachability is per pose)
    for i, r in enumerate(results):
        if not r.success:
            seed_q = results[i - 1].q if i > 0 else first.q
            retry = solve_ik(robot, T_be_seq[i], seed_q, torso=torso, restarts=20,
                             rng=np.random.default_rng(i))
            if retry.success:
                results[i] = retry
    pos, rot = [], []
    for T, r in zip(T_be_seq, results):
        dt, dr = pose_error(robot.arm_fk(np.asarray(r.q), torso=torso), T)
        pos.append(float(dt))
        rot.append(float(dr))
    pos_a, rot_a = np.array(pos), np.array(rot)
    bad = np.flatnonzero((pos_a > pos_tol) | (rot_a > rot_tol))
    return {"checked": True, "reachable": bool(bad.size == 0), "max_pos_err": float(pos_a.max()),
            "max_rot_err": float(rot_a.max()), "torso": float(torso), "pos_tol": pos_tol,
            "rot_tol": rot_tol, "unreachable_frames": bad[:20].tolist(),
            "q": [np.asarray(r.q, float).tolist() for r in results]}


# ----------------------------------------------------------------------------- the world

@dataclasses.dataclass
class Table:
    height: float  # [m] top surface
    hx: float
    hy: float
    thickness: float = 0.035
    centre_xy: tuple[float, float] = (0.0, 0.0)

    def contains(self, p_w: np.ndarray, margin: float) -> bool:
        return (abs(p_w[0] - self.centre_xy[0]) <= self.hx - margin
                and abs(p_w[1] - self.centre_xy[1]) <= self.hy - margin)

    def primitives(self) -> list[Primitive]:
        cx, cy = self.centre_xy
        top = box("table.top", (self.hx, self.hy, self.thickness / 2),
                  make_T(t=[cx, cy, self.height - self.thickness / 2]), "table", "table")
        legs = []
        lh = (self.height - self.thickness) / 2
        for k, (sx, sy) in enumerate(((-1, -1), (-1, 1), (1, -1), (1, 1))):
            legs.append(box(f"table.leg{k}", (0.025, 0.025, lh),
                            make_T(t=[cx + sx * (self.hx - 0.06), cy + sy * (self.hy - 0.06), lh]),
                            "table_leg", "table"))
        return [top] + legs


def _wall(name: str, origin, normal, x_axis) -> Primitive:
    """A wall plane through ``origin`` facing ``normal``; texture x along ``x_axis``, y downwards."""
    z = np.asarray(normal, float)
    x = np.asarray(x_axis, float)
    return plane(name, make_T(np.stack([x, np.cross(z, x), z], 1), origin), "wall")


def _background() -> list[Primitive]:
    return [
        plane("floor", np.eye(4), "floor"),
        _wall("wall.front", [2.3, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
        _wall("wall.left", [0.0, 2.6, 0.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]),
        _wall("wall.right", [0.0, -2.6, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]),
    ]


def _materials(rng: np.random.Generator, inst: TaskInstance) -> dict[str, Material]:
    m = {
        "floor": Material(floor_texture(rng), "metric", 1.2),
        "wall": Material(wall_texture(rng), "metric", 1.6),
        "table": Material(wood_texture(rng, base_rgb=rng.uniform([0.55, 0.38, 0.22], [0.72, 0.5, 0.32])),
                          "metric", 0.6),
        "table_leg": Material(np.full((1, 1, 3), 0.08, np.float32), ir_dark=True),
        "skin": Material(skin_texture(rng, base_rgb=rng.uniform([0.78, 0.55, 0.42], [0.92, 0.72, 0.6])),
                         "atlas"),
        "sleeve": Material(cloth_texture(rng, base_rgb=rng.uniform(0.15, 0.6, 3)), "atlas"),
    }
    for obj in (inst.manipulated, inst.secondary):
        if obj is None:
            continue
        if obj.kind == "shelf":
            m[obj.material] = Material(wood_texture(rng, h=768, w=768, base_rgb=(0.8, 0.7, 0.55), marks=14.0,
                                                    grain_contrast=0.12),
                                       "metric", 0.6)
        elif obj.kind == "plate":
            m[obj.material] = Material(object_texture(rng, h=512, w=512, base_rgb=rng.uniform(0.8, 0.95, 3)),
                                       "metric", 0.3)
        elif obj.kind in ("bin", "toaster", "hook"):
            m[obj.material] = Material(object_texture(rng, h=768, w=768, base_rgb=rng.uniform(0.35, 0.7, 3),
                                                      density=2.0), "metric", 0.3)
        elif obj.kind == "bread":  # crust-coloured (the marks keep it feature-rich)
            m[obj.material] = Material(object_texture(rng, base_rgb=rng.uniform([0.78, 0.58, 0.34],
                                                                                 [0.9, 0.72, 0.48])), "atlas")
        else:
            m[obj.material] = Material(object_texture(rng), "atlas")
    return m


# ----------------------------------------------------------------------------- planning

@dataclasses.dataclass
class ScenePlan:
    """Everything about a scene except the pixels."""

    task: str
    seed: int
    config: SynthConfig
    inst: TaskInstance
    table: Table
    objects: list[SceneObject]  # [manipulated, secondary?]
    materials: dict[str, Material]
    hand: HandModel
    K: np.ndarray
    robot: dict[str, dict[str, Any]]  # demo / live: T_wb, T_bc, T_wc, torso, head_pan, head_tilt
    prims_demo: list[Primitive]  # template (frame 0) of the demo's primitive list
    static_demo: list[int]  # indices that do not move during the demo
    prim_T_wp_demo: np.ndarray  # (F, P, 4, 4)
    prim_size_demo: np.ndarray  # (F, P, 3)
    prims_live: list[Primitive]
    T_wo_demo: np.ndarray  # (F, N, 4, 4)
    T_wo_live: np.ndarray  # (N, 4, 4)
    hand_kp_w: np.ndarray  # (F, 21, 3)
    T_w_pinch: np.ndarray
    T_we: np.ndarray  # (F, 4, 4)
    gripper_width: np.ndarray  # (F,)
    phase: np.ndarray
    keyframes: np.ndarray
    grasp_frame: int
    release_frame: int
    pad_center_e: np.ndarray
    max_opening: float
    reach: dict[str, Any]
    attempts: int
    phases: tuple[str, ...] = PHASES  # the names ``phase`` indexes

    def demo_prims(self, i: int) -> list[Primitive]:
        out = []
        for j, p in enumerate(self.prims_demo):
            out.append(dataclasses.replace(p, T_wp=self.prim_T_wp_demo[i, j], size=self.prim_size_demo[i, j]))
        return out

    @property
    def object_names(self) -> list[str]:
        return [o.name for o in self.objects]


def _translate_z(T: np.ndarray, dz: float) -> np.ndarray:
    out = T.copy()
    out[2, 3] += dz
    return out


def _on_table(T_b: np.ndarray, T_wb: np.ndarray, table: Table) -> np.ndarray:
    T = T_wb @ T_b
    T[2, 3] = table.height
    return T


def _sample_live(rng, T_wb_demo, table: Table, objects, T_wo0, placement: LivePlacement | None = None,
                 stacked: StackedStart | None = None):
    """Robot base moved 0.1-0.4 m and turned 5-20 deg; objects placed elsewhere on the table
    (by :func:`_place_live_objects`, or by :func:`_place_live_wide` with a ``placement``).
    With a ``stacked`` start only obj2 is placed so; obj1 goes onto it (:func:`_stack_on`)."""
    for _ in range(200):
        d = rng.uniform(0.10, 0.40)
        ang = rng.uniform(-np.pi, np.pi)
        dth = rng.uniform(np.deg2rad(5), np.deg2rad(20)) * rng.choice([-1.0, 1.0])
        T_wb = T_wb_demo @ planar_T(d * np.cos(ang), d * np.sin(ang), dth)
        front = table.centre_xy[0] - table.hx
        if not (front - 0.55 <= T_wb[0, 3] <= front - 0.34) or abs(T_wb[1, 3]) > 0.4:
            continue
        if abs(np.arctan2(T_wb[1, 0], T_wb[0, 0])) > np.deg2rad(25):
            continue
        free = slice(1, None) if stacked is not None else slice(None)
        if placement is None:
            placed = _place_live_objects(rng, T_wb, table, objects[free], T_wo0[free])
        else:
            placed = _place_live_wide(rng, T_wb, table, objects[free], T_wo0[free], placement)
        if placed is not None and stacked is not None:
            placed = [_stack_on(rng, placed[0], stacked)] + placed
        if placed is not None:
            return T_wb, placed
    raise InputError("could not place the live robot base and objects")  # pragma: no cover


def _place_live_objects(rng, T_wb, table: Table, objects, T_wo0):
    placed: list[np.ndarray] = []
    yaw_b = np.arctan2(T_wb[1, 0], T_wb[0, 0])
    for k, obj in enumerate(objects):
        for _ in range(300):
            x, y = rng.uniform(0.58, 0.90), rng.uniform(-0.25, 0.25)
            yaw0 = np.arctan2(T_wo0[k][1, 0], T_wo0[k][0, 0]) - yaw_b
            dyaw = rng.uniform(-np.deg2rad(25), np.deg2rad(25))
            T = _on_table(make_T(rot_z(yaw0 + dyaw), [x, y, 0.0]), T_wb, table)
            if not table.contains(T[:3, 3], obj.footprint + 0.01):
                continue
            if np.linalg.norm(T[:2, 3] - T_wo0[k][:2, 3]) < 0.06:
                continue
            if any(np.linalg.norm(T[:2, 3] - P[:2, 3]) < obj.footprint + objects[j].footprint + 0.04
                   for j, P in enumerate(placed)):
                continue
            placed.append(T)
            break
        else:
            return None
    return placed


def _stack_on(rng, T_w_o2: np.ndarray, st: StackedStart) -> np.ndarray:
    """obj1 on obj2 at its stacked start pose, shifted on the support (in obj2's frame) and
    turned about its own vertical by random amounts within the bounds of ``st``."""
    r = st.max_shift * np.sqrt(rng.uniform())
    a = rng.uniform(-np.pi, np.pi)
    dyaw = rng.uniform(-st.max_yaw, st.max_yaw)
    return T_w_o2 @ make_T(t=[r * np.cos(a), r * np.sin(a), 0.0]) @ st.T_o2_o1 @ make_T(rot_z(dyaw))


def sample_live_placement(plan: ScenePlan, seed: int, placement: LivePlacement | None = None
                          ) -> tuple[np.ndarray, list[np.ndarray]]:
    """An extra live placement of a planned scene: ``(T_wb_live (4, 4), [T_wo_live (4, 4) per
    object, in plan.objects order])``, sampled as the scene's own live placement is (robot base
    moved, objects placed from their demo start poses; a stacked start stays stacked), from its
    own random stream: a pure function of (plan.seed, ``seed``). ``placement`` None: the default
    placement (not the plan's ``config.live_placement``), else the wider one it describes."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"placement seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([plan.seed, _S_EXTRA_LIVE, int(seed)])
    T_wo0 = [plan.T_wo_demo[0, k].copy() for k in range(len(plan.objects))]
    T_wb, placed = _sample_live(rng, plan.robot["demo"]["T_wb"], plan.table, plan.objects, T_wo0, placement,
                                plan.inst.stacked_start)
    return T_wb, [np.asarray(T, dtype=np.float64) for T in placed]


def _place_live_wide(rng, T_wb, table: Table, objects, T_wo0, pl: LivePlacement):
    """Objects moved / turned / tilted from their demo poses as :class:`LivePlacement` says."""
    placed: list[np.ndarray] = []
    T_bw = invert(T_wb)
    for k, obj in enumerate(objects):
        for _ in range(300):
            r = pl.max_shift * np.sqrt(rng.uniform())
            a = rng.uniform(-np.pi, np.pi)
            dyaw = rng.uniform(-pl.max_yaw, pl.max_yaw)
            tilt, tilt_dir = rng.uniform(0.0, pl.max_tilt), rng.uniform(-np.pi, np.pi)
            xy = T_wo0[k][:2, 3] + r * np.array([np.cos(a), np.sin(a)])
            p_b = T_bw[:3, :3] @ np.array([xy[0], xy[1], table.height]) + T_bw[:3, 3]
            if not (pl.x_range[0] <= p_b[0] <= pl.x_range[1] and abs(p_b[1]) <= pl.y_max):
                continue
            if not table.contains(np.array([xy[0], xy[1], 0.0]), obj.footprint + 0.01):
                continue
            if any(np.linalg.norm(xy - P[:2, 3]) < obj.footprint + objects[j].footprint + 0.04
                   for j, P in enumerate(placed)):
                continue
            axis = np.array([np.cos(tilt_dir), np.sin(tilt_dir), 0.0])
            R_tilt = so3_exp(tilt * axis)
            R = R_tilt @ rot_z(dyaw) @ T_wo0[k][:3, :3]
            hx, hy = obj.half_xy
            corners = np.array([[sx * hx, sy * hy, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
            lift = max(0.0, float(-(corners @ R.T)[:, 2].min()))
            placed.append(make_T(R, [xy[0], xy[1], table.height + lift]))
            break
        else:
            return None
    return placed


def plan_scene(task: str, seed: int, config: SynthConfig = SynthConfig()) -> ScenePlan:
    """Sample the task instance, world, robot poses and the demonstrator's motion; check reach."""
    spec = get_task(task)
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    robot, pad, max_open = get_robot()
    K = cam.fetch_K()
    attempts = 0
    while True:
        attempts += 1
        rng = np.random.default_rng([seed, _S_TASK, attempts])
        inst = spec.sample(rng)
        table = Table(height=float(rng.uniform(0.70, 0.75)), hx=0.40, hy=0.60)
        T_wb = planar_T(-0.85 + rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05), rng.uniform(-0.08, 0.08))
        torso = float(rng.uniform(0.30, 0.38))
        objs = [inst.manipulated] + ([inst.secondary] if inst.secondary is not None else [])
        T_w_o2 = _on_table(inst.T_b_o2_demo, T_wb, table) if inst.secondary is not None else None
        if inst.stacked_start is not None:  # obj1 starts on obj2
            T_w_o1 = T_w_o2 @ inst.stacked_start.T_o2_o1
        else:
            T_w_o1 = _on_table(inst.T_b_o1_demo, T_wb, table)
        ref = T_w_o2 if T_w_o2 is not None else T_w_o1
        T_w_o1_target = ref @ inst.T_o2_o1_goal
        ok_table = all(table.contains(T[:3, 3], o.footprint + 0.03)
                       for T, o in ((T_w_o1, inst.manipulated), (T_w_o1_target, inst.manipulated)))
        if not ok_table:
            continue
        width = inst.manipulated.grasp_width
        open_width = min(width + inst.manipulated.open_extra, max_open)
        hand = HandModel(config.hand_side, scale=float(rng.uniform(0.94, 1.06)))
        T_w_o1_release = _translate_z(T_w_o1_target, inst.drop)
        motion = plan_motion(config.frames, rng, T_w_o_start=T_w_o1, T_w_o_target=T_w_o1_release,
                             T_o_pinch=inst.manipulated.T_o_pinch, grasp_tilt=inst.grasp_tilt,
                             lift=inst.lift, width=width, open_width=open_width, R_wb=T_wb[:3, :3],
                             wipe=None if inst.wipe is None else inst.wipe.in_world(T_w_o2), drop=inst.drop,
                             retreat_b=inst.retreat_b)
        # camera: look at the middle of the action, a little above the table
        pts = [T_w_o1[:3, 3], T_w_o1_target[:3, 3]] + ([T_w_o2[:3, 3]] if T_w_o2 is not None else [])
        look_w = np.mean(pts, axis=0) + np.array([0.0, 0.0, 0.05])
        look_b = invert(T_wb)[:3, :3] @ look_w + invert(T_wb)[:3, 3]
        pan, tilt, T_bc = cam.point_head_at(robot, torso, look_b)
        T_wc = T_wb @ T_bc
        # hand keypoints and the ideal gripper
        F = config.frames
        kp_w = np.zeros((F, 21, 3))
        T_wh = np.zeros((F, 4, 4))
        T_we = np.zeros((F, 4, 4))
        for i in range(F):
            kp_w[i], T_wh[i] = hand.keypoints_world(motion.T_w_pinch[i], motion.aperture[i])
            T_we[i] = gripper_pose_from_pinch(motion.T_w_pinch[i], pad)
        grip_w = np.minimum(motion.aperture, max_open)
        if config.check_reach:
            T_be = np.einsum("ij,fjk->fik", invert(T_wb), T_we)
            reach = check_reachability(robot, T_be, torso)
            if not reach["reachable"]:
                log.debug("attempt %d: unreachable frames %s", attempts, reach["unreachable_frames"])
                if attempts >= config.max_attempts:
                    raise InputError(f"{task} seed {seed}: no reachable scene in {attempts} attempts "
                                     f"(worst IK error {reach['max_pos_err']:.4f} m)")
                continue
        else:
            reach = {"checked": False}
        break
    if "wipe_travel" in inst.goal.params:  # the scorer compares with what this demo wiped
        travel = support_travel(inst.goal.params, motion.T_w_obj, T_w_o2)
        inst.goal = Goal(inst.goal.kind, {**inst.goal.params, "wipe_travel": travel})
    # live scene
    rng_w = np.random.default_rng([seed, _S_WORLD])
    T_wo0 = [T_w_o1] + ([T_w_o2] if T_w_o2 is not None else [])
    T_wb_live, T_wo_live = _sample_live(rng_w, T_wb, table, objs, T_wo0, config.live_placement,
                                        inst.stacked_start)
    look_w = np.mean([T[:3, 3] for T in T_wo_live], axis=0) + np.array([0.0, 0.0, 0.03])
    look_b = invert(T_wb_live)[:3, :3] @ look_w + invert(T_wb_live)[:3, 3]
    pan_l, tilt_l, T_bc_live = cam.point_head_at(robot, torso, look_b)
    materials = _materials(np.random.default_rng([seed, _S_TEX]), inst)
    # primitives: background, table, secondary (static), manipulated, hand (dynamic)
    static = _background() + table.primitives()
    if T_w_o2 is not None:
        static += inst.secondary.primitives(T_w_o2, dynamic=False)
    n_static = len(static)
    shoulder_b = np.array([0.30, -0.50, 1.40])
    shoulder_anchor = T_wb[:3, :3] @ shoulder_b + T_wb[:3, 3]
    per_frame: list[list[Primitive]] = []
    for i in range(F):
        dyn = inst.manipulated.primitives(motion.T_w_obj[i], dynamic=True)
        elbow, _ = hand.arm_points(T_wh[i], shoulder_anchor)
        d = shoulder_anchor - elbow
        shoulder = elbow + hand.upper_arm_length * hand.scale * d / np.linalg.norm(d)
        dyn += hand.primitives(kp_w[i], T_wh[i], shoulder)
        per_frame.append(static + dyn)
    prim_T = np.stack([[p.T_wp for p in frame] for frame in per_frame])
    prim_s = np.stack([[p.size for p in frame] for frame in per_frame])
    T_wo_demo = np.stack([motion.T_w_obj] + ([np.broadcast_to(T_w_o2, (F, 4, 4))] if T_w_o2 is not None else []), 1)
    prims_live = _background() + table.primitives()
    for obj, T in zip(objs, T_wo_live):
        prims_live += obj.primitives(T, dynamic=False)
    robot_info = {
        "demo": {"T_wb": T_wb, "T_bc": T_bc, "T_wc": T_wc, "torso": torso, "head_pan": pan, "head_tilt": tilt},
        "live": {"T_wb": T_wb_live, "T_bc": T_bc_live, "T_wc": T_wb_live @ T_bc_live, "torso": torso,
                 "head_pan": pan_l, "head_tilt": tilt_l},
    }
    return ScenePlan(task, int(seed), config, inst, table, objs, materials, hand, K, robot_info,
                     per_frame[0], list(range(n_static)), prim_T, prim_s, prims_live, T_wo_demo,
                     np.stack(T_wo_live), kp_w, motion.T_w_pinch, T_we, grip_w, motion.phase,
                     motion.keyframes, motion.grasp_frame, motion.release_frame, pad, max_open, reach,
                     attempts, motion.phases)


# ----------------------------------------------------------------------------- rendering

@dataclasses.dataclass
class RenderedFrame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16, noisy
    depth: np.ndarray  # (H, W) float64 exact depth [m], inf = nothing
    prim: np.ndarray  # (H, W) int16 primitive index
    masks: np.ndarray  # (N, H, W) bool visible
    amodal: np.ndarray  # (N, H, W) bool


class SceneRenderer:
    """Renders a planned scene frame by frame (the static part once per camera)."""

    def __init__(self, plan: ScenePlan):
        self.plan = plan
        self.caster = RayCaster(plan.K, cam.WIDTH, cam.HEIGHT)
        self.T_cw_demo = invert(plan.robot["demo"]["T_wc"])
        self.T_cw_live = invert(plan.robot["live"]["T_wc"])
        self._static_demo: Buffers | None = None
        names = plan.object_names
        self._owner_demo = self._owner_table(plan.prims_demo, names)
        self._owner_live = self._owner_table(plan.prims_live, names)
        self._dark_demo = np.array([plan.materials[p.material].ir_dark for p in plan.prims_demo] + [False])
        self._dark_live = np.array([plan.materials[p.material].ir_dark for p in plan.prims_live] + [False])
        self._live: Buffers | None = None

    @staticmethod
    def _owner_table(prims, names) -> np.ndarray:
        # owner code per primitive index, last slot for "nothing" (id -1)
        codes = [names.index(p.owner) if p.owner in names else -1 for p in prims]
        return np.array(codes + [-1], np.int16)

    def _masks(self, buf: Buffers, owner_table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        names = self.plan.object_names
        code = owner_table[buf.prim]  # prim -1 indexes the last slot
        masks = np.stack([code == k for k in range(len(names))])
        amodal = np.stack([buf.amodal.get(n, masks[k]) for k, n in enumerate(names)])
        return masks, amodal | masks

    def _finish(self, buf: Buffers, rng: np.random.Generator, dark_table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        plan = self.plan
        rgb = cv2.GaussianBlur(buf.rgb, (3, 3), 0.5)
        lum = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        depth_mm = plan.config.noise.apply(buf.depth, plan.K[0, 0], rng, luminance=lum, cos_view=buf.cos,
                                           ir_dark=dark_table[buf.prim])
        noisy = rng.standard_normal(rgb.shape, dtype=np.float32)
        noisy *= np.float32(plan.config.rgb_noise * 255.0)
        noisy += rgb * np.float32(255.0)
        noisy += np.float32(0.5)
        rgb_u8 = np.clip(noisy, 0, 255).astype(np.uint8)
        return rgb_u8, depth_mm

    def render_demo_exact(self, i: int) -> Buffers:
        """Noiseless buffers (exact depth, ids, colour) of demo frame i."""
        plan = self.plan
        prims = plan.demo_prims(i)
        if self._static_demo is None:
            owners = [plan.inst.secondary.name] if plan.inst.secondary is not None else []
            self._static_demo = self.caster.render(prims, self.T_cw_demo, plan.materials,
                                                   indices=plan.static_demo, amodal_owners=owners)
        dyn = range(len(plan.static_demo), len(prims))
        return self.caster.render(prims, self.T_cw_demo, plan.materials, indices=dyn, base=self._static_demo,
                                  amodal_owners=[plan.inst.manipulated.name])

    def render_live_exact(self) -> Buffers:
        if self._live is None:
            plan = self.plan
            self._live = self.caster.render(plan.prims_live, self.T_cw_live, plan.materials,
                                            amodal_owners=plan.object_names)
        return self._live

    def demo_frame(self, i: int) -> RenderedFrame:
        buf = self.render_demo_exact(i)
        if self._static_demo is not None:
            for name, m in self._static_demo.amodal.items():
                buf.amodal.setdefault(name, m)
        rng = np.random.default_rng([self.plan.seed, _S_NOISE_DEMO, i])
        rgb, depth_mm = self._finish(buf, rng, self._dark_demo)
        masks, amodal = self._masks(buf, self._owner_demo)
        return RenderedFrame(rgb, depth_mm, buf.depth, buf.prim, masks, amodal)

    def live_frame(self, i: int) -> RenderedFrame:
        buf = self.render_live_exact()
        rng = np.random.default_rng([self.plan.seed, _S_NOISE_LIVE, i])
        rgb, depth_mm = self._finish(buf, rng, self._dark_live)
        masks, amodal = self._masks(buf, self._owner_live)
        return RenderedFrame(rgb, depth_mm, buf.depth, buf.prim, masks, amodal)


# ----------------------------------------------------------------------------- truth

def _pack(masks: np.ndarray) -> np.ndarray:
    return np.packbits(masks.astype(bool), axis=-1)


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _kp_visible(K, kp_c: np.ndarray, kp_2d: np.ndarray, depth: np.ndarray) -> np.ndarray:
    H, W = depth.shape
    u = np.round(kp_2d[:, 0]).astype(int)
    v = np.round(kp_2d[:, 1]).astype(int)
    inside = (kp_c[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    vis = np.zeros(len(kp_c), bool)
    vis[inside] = depth[v[inside], u[inside]] >= kp_c[inside, 2] - 0.02
    return vis


_NPZ_DOC_DEMO = {
    "T_wo": "(F, N, 4, 4) object poses in the world", "T_co": "(F, N, 4, 4) object poses in the camera frame",
    "hand_kp_w": "(F, 21, 3) hand keypoints, world [m]", "hand_kp_c": "(F, 21, 3) hand keypoints, camera [m]",
    "hand_kp_2d": "(F, 21, 2) pixels", "hand_kp_visible": "(F, 21) bool",
    "T_we": "(F, 4, 4) ideal gripper_link in the world", "T_ce": "(F, 4, 4) ideal gripper_link in the camera frame",
    "gripper_width": "(F,) [m]", "grasped": "(F,) bool", "phase": "(F,) int8 index into phases",
    "T_w_pinch": "(F, 4, 4) pinch frame", "masks": "(F, N, H, ceil(W/8)) packbits visible masks",
    "amodal": "(F, N, H, ceil(W/8)) packbits unoccluded masks", "occlusion": "(F, N) 1 - visible/amodal",
    "prim_T_wp": "(F, P, 4, 4) primitive poses", "prim_size": "(F, P, 3) primitive sizes",
    "T_wc": "(4, 4)", "T_bc": "(4, 4)", "T_wb": "(4, 4)",
}


def _objects_json(plan: ScenePlan) -> list[dict[str, Any]]:
    out = []
    for k, o in enumerate(plan.objects):
        d = o.describe()
        d["role"] = "manipulated" if k == 0 else "secondary"
        out.append(d)
    return out


def _truth(plan: ScenePlan, demo_masks, demo_amodal, live_masks, live_amodal, kp_vis) -> tuple[dict, bytes, bytes]:
    K = plan.K
    rd, rl = plan.robot["demo"], plan.robot["live"]
    T_cw = invert(rd["T_wc"])
    T_cw_l = invert(rl["T_wc"])
    F = plan.config.frames
    L = plan.config.live_frames
    T_co = np.einsum("ij,fnjk->fnik", T_cw, plan.T_wo_demo)
    T_co_live = np.einsum("ij,njk->nik", T_cw_l, plan.T_wo_live)
    kp_c = plan.hand_kp_w @ T_cw[:3, :3].T + T_cw[:3, 3]
    kp_2d = cam.project(K, kp_c)
    T_ce = np.einsum("ij,fjk->fik", T_cw, plan.T_we)
    grasped = np.zeros(F, bool)
    grasped[plan.grasp_frame:plan.release_frame + 1] = True
    area_v = demo_masks.reshape(F, len(plan.objects), -1).sum(-1)
    area_a = demo_amodal.reshape(F, len(plan.objects), -1).sum(-1)
    occl = 1.0 - area_v / np.maximum(area_a, 1)
    live_T_wp = np.stack([[p.T_wp for p in plan.prims_live]] * L)
    live_size = np.stack([[p.size for p in plan.prims_live]] * L)
    area_vl = live_masks.reshape(L, len(plan.objects), -1).sum(-1)
    area_al = live_amodal.reshape(L, len(plan.objects), -1).sum(-1)
    demo_npz = _npz_bytes(
        T_wo=plan.T_wo_demo, T_co=T_co, hand_kp_w=plan.hand_kp_w, hand_kp_c=kp_c, hand_kp_2d=kp_2d,
        hand_kp_visible=kp_vis, T_we=plan.T_we, T_ce=T_ce, gripper_width=plan.gripper_width,
        grasped=grasped, phase=plan.phase.astype(np.int8), T_w_pinch=plan.T_w_pinch,
        masks=_pack(demo_masks), amodal=_pack(demo_amodal), occlusion=occl,
        prim_T_wp=plan.prim_T_wp_demo, prim_size=plan.prim_size_demo,
        T_wc=rd["T_wc"], T_bc=rd["T_bc"], T_wb=rd["T_wb"])
    live_npz = _npz_bytes(
        T_wo=np.broadcast_to(plan.T_wo_live, (L,) + plan.T_wo_live.shape).copy(),
        T_co=np.broadcast_to(T_co_live, (L,) + T_co_live.shape).copy(),
        masks=_pack(live_masks), amodal=_pack(live_amodal), occlusion=1.0 - area_vl / np.maximum(area_al, 1),
        prim_T_wp=live_T_wp, prim_size=live_size, T_wc=rl["T_wc"], T_bc=rl["T_bc"], T_wb=rl["T_wb"],
        delta_T=np.stack([T_co_live[k] @ invert(T_co[0, k]) for k in range(len(plan.objects))]))
    delta = {o.name: T_co_live[k] @ invert(T_co[0, k]) for k, o in enumerate(plan.objects)}
    # goal checks: demo start, demo end, and the ideal transfer to the live scene
    goal = plan.inst.goal
    o1_0, o1_f = plan.T_wo_demo[0, 0], plan.T_wo_demo[-1, 0]
    if len(plan.objects) > 1:
        ref0 = ref_f = plan.T_wo_demo[0, 1]
        ref_live = plan.T_wo_live[1]
        # dual object: the trajectory ends following the secondary object's relative pose
        T_move = plan.T_wo_live[1] @ invert(plan.T_wo_demo[0, 1])
    else:
        ref0 = ref_f = o1_0
        ref_live = plan.T_wo_live[0]
        T_move = plan.T_wo_live[0] @ invert(o1_0)
    exe_f = T_move @ o1_f
    path = plan.T_wo_demo[:, 0]  # obj1's path (for goals with a path criterion)
    results = {}
    for key, (a, b, pth) in {"demo_initial": (o1_0, ref0, path[:1]), "demo_final": (o1_f, ref_f, path),
                             "ideal_transfer": (exe_f, ref_live, T_move @ path)}.items():
        results[key] = goal_satisfied(goal, a, b, path_w_obj1=pth)[1]
    prim_desc = [p.describe() for p in plan.prims_demo]
    truth = {
        "format_version": FORMAT_VERSION,
        "generator": GENERATOR,
        "task": plan.task,
        "task_description": get_task(plan.task).description,
        "seed": plan.seed,
        "fps": plan.config.fps,
        "image_size": [cam.WIDTH, cam.HEIGHT],
        "K": K.tolist(),
        "hand_side": plan.hand.side,
        "hand_scale": plan.hand.scale,
        "num_frames": {"demo": F, "live": L},
        "grasp_frame": plan.grasp_frame,
        "release_frame": plan.release_frame,
        "phases": list(plan.phases),
        "keyframes": plan.keyframes.tolist(),
        "keypoint_names": list(KEYPOINT_NAMES),
        "hand_bones": [list(b) for b in BONES],
        "objects": _objects_json(plan),
        "table": dataclasses.asdict(plan.table),
        "robot": {
            "demo": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in rd.items()},
            "live": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in rl.items()},
            "gripper_pad_center_e": plan.pad_center_e.tolist(),
            "gripper_max_opening": plan.max_opening,
        },
        "delta_T": {k: v.tolist() for k, v in delta.items()},
        "delta_T_definition": "T_co^live = delta_T · T_co^demo[0] (camera frames of live and demo frame 0)",
        "goal": goal.to_dict(),
        "goal_results": results,
        "reachability": {k: v for k, v in plan.reach.items() if k != "q"},
        "planning_attempts": plan.attempts,
        "depth_noise": dataclasses.asdict(plan.config.noise),
        "scene": {
            "primitives": prim_desc,
            "live_primitives": [p.describe() for p in plan.prims_live],
            "materials": {k: {"uv_mode": m.uv_mode, "metres_per_texture": m.metres_per_texture,
                              "ir_dark": m.ir_dark} for k, m in plan.materials.items()},
        },
        "npz": {"demo.npz": _NPZ_DOC_DEMO,
                "live.npz": {**{k: v.replace("(F,", "(L,") for k, v in _NPZ_DOC_DEMO.items()
                                if k in ("T_wo", "T_co", "masks", "amodal", "occlusion", "prim_T_wp",
                                         "prim_size", "T_wc", "T_bc", "T_wb")},
                             "delta_T": "(N, 4, 4) T_co^live = delta_T · T_co^demo[0]"}},
    }
    return truth, demo_npz, live_npz


# ----------------------------------------------------------------------------- writing

@dataclasses.dataclass
class SynthResult:
    out: Path
    summary: dict[str, Any]
    frame_ms: list[float]  # per demo frame: render + noise + encode + write [ms]


def generate(task: str, seed: int, out: str | Path, config: SynthConfig = SynthConfig(), *,
             overwrite: bool = False, progress: Callable[[int], None] | None = None) -> SynthResult:
    """Plan, render and write a synthetic scene to ``out`` (see the module docstring).

    ``progress(n)`` is called after each written frame (demo frames, then live frames).
    Raises DemoFormatError if ``out`` exists and not ``overwrite``, InputError for bad arguments.
    """
    from ..demo_store import DemoMeta, DemoWriter, staged_folder

    t_start = time.perf_counter()
    out = Path(out)
    get_task(task)
    with staged_folder(out, overwrite=overwrite) as tmp:
        t0 = time.perf_counter()
        plan = plan_scene(task, seed, config)
        t_plan = time.perf_counter() - t0
        renderer = SceneRenderer(plan)
        names = plan.object_names
        objects_meta = {"manipulated": names[0], "secondary": names[1] if len(names) > 1 else None}
        extra = {"synthetic": True, "seed": int(seed), "generator": GENERATOR}
        meta = DemoMeta(task=task, objects=objects_meta, fps=config.fps, hand_side=config.hand_side,
                        grasp_frame=plan.grasp_frame, release_frame=plan.release_frame, robot="fetch",
                        created=CREATED, extra={**extra, "role": "demo"})
        F, L = config.frames, config.live_frames
        H, W = cam.HEIGHT, cam.WIDTH
        N = len(names)
        demo_masks = np.zeros((F, N, H, W), bool)
        demo_amodal = np.zeros((F, N, H, W), bool)
        kp_vis = np.zeros((F, 21), bool)
        T_cw = invert(plan.robot["demo"]["T_wc"])
        frame_ms: list[float] = []
        T_bc = plan.robot["demo"]["T_bc"]
        with DemoWriter(tmp / "demo", plan.K, meta, jpeg_quality=config.jpeg_quality) as w:
            for i in range(F):
                t0 = time.perf_counter()
                fr = renderer.demo_frame(i)
                w.add_frame(fr.rgb, fr.depth_mm, T_bc)
                for k, n in enumerate(names):
                    w.add_mask(n, i, fr.masks[k])
                demo_masks[i], demo_amodal[i] = fr.masks, fr.amodal
                kp_c = plan.hand_kp_w[i] @ T_cw[:3, :3].T + T_cw[:3, 3]
                kp_vis[i] = _kp_visible(plan.K, kp_c, cam.project(plan.K, kp_c), fr.depth)
                frame_ms.append(1000.0 * (time.perf_counter() - t0))
                if progress:
                    progress(1)
        meta_live = dataclasses.replace(meta, grasp_frame=None, release_frame=None,
                                        extra={**extra, "role": "live"})
        live_masks = np.zeros((L, N, H, W), bool)
        live_amodal = np.zeros((L, N, H, W), bool)
        with DemoWriter(tmp / "live", plan.K, meta_live, jpeg_quality=config.jpeg_quality) as w:
            for i in range(L):
                fr = renderer.live_frame(i)
                w.add_frame(fr.rgb, fr.depth_mm, plan.robot["live"]["T_bc"])
                for k, n in enumerate(names):
                    w.add_mask(n, i, fr.masks[k])
                live_masks[i], live_amodal[i] = fr.masks, fr.amodal
                if progress:
                    progress(1)
        truth, demo_npz, live_npz = _truth(plan, demo_masks, demo_amodal, live_masks, live_amodal, kp_vis)
        (tmp / "truth").mkdir()
        (tmp / "truth" / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
        (tmp / "truth" / "demo.npz").write_bytes(demo_npz)
        (tmp / "truth" / "live.npz").write_bytes(live_npz)
    total = time.perf_counter() - t_start
    occl = truth["goal_results"]
    summary = {
        "task": task, "seed": int(seed), "out": str(out), "demo_frames": F, "live_frames": L,
        "grasp_frame": plan.grasp_frame, "release_frame": plan.release_frame,
        "objects": objects_meta, "goal_demo_final": occl["demo_final"]["ok"],
        "goal_ideal_transfer": occl["ideal_transfer"]["ok"], "goal_demo_initial": occl["demo_initial"]["ok"],
        "reachable": plan.reach.get("reachable"), "planning_attempts": plan.attempts,
        "plan_s": round(t_plan, 3), "total_s": round(total, 3),
        "frame_ms_median": round(float(np.median(frame_ms)), 2),
    }
    return SynthResult(out, summary, frame_ms)
