"""The demonstrator's hand motion: key poses of the pinch frame, timed and interpolated.

Phases (keyframe k -> k+1), in this order (``ALL_PHASES``)::

    approach  start -> pre-grasp (``pregrasp`` m back along the approach axis), hand open
    descend   pre-grasp -> grasp pose (pinch point in the object), hand open
    close     hand closes on the object (pose held); its last frame is ``grasp_frame``
    lift      straight up to the carry height
    carry     to above the target (straight line at constant height)
    place     straight down to the target pose
    wipe      (only with a :class:`Wipe`) back and forth on the support surface, ending at
              the target pose again
    hold      pose held, hand closed; its last frame is ``release_frame``
    open      hand opens (pose held)
    retreat   back along the approach axis and away

A demo without a wipe has the nine phases of ``PHASES`` (indices 0-8, as before the wipe
phase existed); one with a wipe has the ten of ``WIPE_PHASES``. ``DemoMotion.phases`` names
the list a demo's ``phase`` indices refer to.

Between ``grasp_frame`` and ``release_frame`` (inclusive) the object is rigidly attached to the
pinch frame (through the wipe too); before it rests at its start pose, after it at its target
pose (or, let go ``drop`` above where it comes to rest, it falls straight down onto that over
the next ``FALL_FRAMES`` frames). Segments are interpolated with a minimum-jerk profile (translation linear, rotation SLERP,
both with the profile's weight; the wipe follows its strokes with the same profile); free
segments (approach, descend, carry, retreat) get a small smooth wobble that vanishes at their
ends, so that the hand does not move like a robot.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from ..geometry import make_T, rot_z, slerp_T, so3_exp

ALL_PHASES: tuple[str, ...] = ("approach", "descend", "close", "lift", "carry", "place", "wipe", "hold",
                                "open", "retreat")
PHASES: tuple[str, ...] = tuple(p for p in ALL_PHASES if p != "wipe")
WIPE_PHASES: tuple[str, ...] = ALL_PHASES
# keyframe times as fractions of the demo; n + 1 keyframes bound the n phases
_KEY_FRACTIONS = np.array([0.0, 0.22, 0.31, 0.37, 0.46, 0.67, 0.78, 0.82, 0.87, 1.0])
# with a wipe: everything a little quicker, a quarter of the demo for the strokes
_KEY_FRACTIONS_WIPE = np.array([0.0, 0.17, 0.24, 0.29, 0.36, 0.50, 0.58, 0.82, 0.86, 0.89, 1.0])
_WOBBLY = {"approach", "descend", "carry", "retreat"}
MIN_FRAMES = 12
RETREAT_B = (0.0, -0.06, 0.08)  # [m] robot frame: up and to the right, the demonstrator's side
FALL_FRAMES = 2  # a drop of ~0.1 m takes ~0.15 s: one or two frames at 10 fps


@dataclasses.dataclass(frozen=True)
class Wipe:
    """Wiping strokes on the support surface: ``strokes`` back-and-forth cycles, each from the
    target pose ``length / 2`` along ``direction_w`` (a horizontal unit vector in the world), to
    ``length / 2`` the other way and back. The pinch path travels ``2 · strokes · length`` [m]."""

    direction_w: tuple[float, float, float]
    length: float  # [m] peak to peak
    strokes: int

    @property
    def travel(self) -> float:
        return 2.0 * self.strokes * self.length


def min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


def key_frames(n_frames: int, rng: np.random.Generator | None = None, wipe: bool = False) -> np.ndarray:
    """Frame index of each keyframe, strictly increasing, first 0 and last n_frames - 1
    (10 keyframes, or 11 with a wipe phase)."""
    if n_frames < MIN_FRAMES:
        raise InputError(f"a demo needs at least {MIN_FRAMES} frames, got {n_frames}")
    f = (_KEY_FRACTIONS_WIPE if wipe else _KEY_FRACTIONS).copy()
    if rng is not None:
        f[1:-1] += rng.uniform(-0.015, 0.015, len(f) - 2)
    k = np.round(f * (n_frames - 1)).astype(int)
    for j in range(1, len(k)):
        k[j] = max(k[j], k[j - 1] + 1)
    k[-1] = n_frames - 1
    for j in range(len(k) - 2, -1, -1):
        k[j] = min(k[j], k[j + 1] - 1)
    return k


@dataclasses.dataclass
class DemoMotion:
    T_w_pinch: np.ndarray  # (F, 4, 4)
    aperture: np.ndarray  # (F,) [m] distance between the thumb and index pads (the tip keypoints
    # lie about a finger radius beyond them: ``hand.HandModel``)
    phase: np.ndarray  # (F,) int index into PHASES
    grasp_frame: int
    release_frame: int
    T_w_obj: np.ndarray  # (F, 4, 4) the manipulated object
    keyframes: np.ndarray  # (len(phases) + 1,) frame indices
    phases: tuple[str, ...] = PHASES  # the names ``phase`` indexes


def _translate_w(d) -> np.ndarray:
    return make_T(t=d)


def plan_motion(n_frames: int, rng: np.random.Generator, *, T_w_o_start: np.ndarray,
                T_w_o_target: np.ndarray, T_o_pinch: np.ndarray, grasp_tilt: float,
                lift: float, width: float, open_width: float, R_wb: np.ndarray,
                pregrasp: float = 0.09, wipe: Wipe | None = None, drop: float = 0.0,
                retreat_b: tuple[float, float, float] = RETREAT_B) -> DemoMotion:
    """Key poses and per-frame pinch poses / apertures / object poses for one demonstration.

    ``R_wb``: rotation of the robot base in the world (start / retreat offsets are given in the
    robot's frame: the demonstrator stands at the robot's right). ``wipe``: strokes after the
    place phase (see :class:`Wipe`); None for a plain pick and place. ``drop`` [m]: the object,
    let go at ``T_w_o_target``, falls this far straight down after the release. ``retreat_b``:
    where the hand goes after letting go, in the robot's frame from the target pose backed off
    6 cm along the approach (default: up and to the right, towards the demonstrator).
    """
    tilt = make_T(so3_exp(np.array([0.0, grasp_tilt, 0.0])))
    T_grasp = T_w_o_start @ T_o_pinch @ tilt
    T_place = T_w_o_target @ T_o_pinch @ tilt
    back = make_T(t=[-pregrasp, 0.0, 0.0])
    T_pre = T_grasp @ back
    # the demonstrator stands at the robot's right: the hand comes in from the right (a side
    # grasp already approaches from there: only from a little higher up)
    side = abs(T_grasp[2, 0]) < 0.5
    off_start = R_wb @ (np.array([0.0, -0.03, 0.06]) if side else np.array([-0.05, -0.12, 0.07]))
    T_start = _translate_w(off_start) @ _about_z(T_pre, np.deg2rad(-15))
    carry_z = max(T_grasp[2, 3] + lift, T_place[2, 3] + 0.04)
    T_lift = T_grasp.copy()
    T_lift[2, 3] = carry_z
    T_above = T_place.copy()
    T_above[2, 3] = carry_z
    off_ret = R_wb @ np.asarray(retreat_b, dtype=np.float64)
    T_retreat = _translate_w(off_ret) @ T_place @ make_T(t=[-0.06, 0.0, 0.0])
    poses = [T_start, T_pre, T_grasp, T_grasp, T_lift, T_above, T_place, T_place, T_place, T_retreat]
    apert = [open_width + 0.01, open_width, open_width, width, width, width, width, width, open_width,
             open_width + 0.01]
    phases = PHASES
    if wipe is not None:  # the wipe ends where it started: one more keyframe at the target pose
        phases = WIPE_PHASES
        poses.insert(7, T_place)
        apert.insert(7, width)
    k = key_frames(n_frames, rng, wipe=wipe is not None)
    F = n_frames
    T = np.zeros((F, 4, 4))
    ap = np.zeros(F)
    phase = np.zeros(F, int)
    # a smooth random wobble per free segment: rotation [rad] and translation [m]
    for j in range(len(k) - 1):
        i0, i1 = k[j], k[j + 1]
        idx = np.arange(i0, i1 + 1)
        s = (idx - i0) / (i1 - i0)
        w = min_jerk(s)
        if phases[j] == "wipe":
            T_seg = _wipe_segment(T_place, wipe, w)
        else:
            T_seg = slerp_T(poses[j], poses[j + 1], w)
        if phases[j] in _WOBBLY:
            env = np.sin(np.pi * s)[:, None]
            freq = rng.uniform(0.5, 1.5, (2, 3))
            ph = rng.uniform(0, 2 * np.pi, (2, 3))
            rot = 0.035 * env * np.sin(np.pi * freq[0] * s[:, None] + ph[0])
            trans = 0.004 * env * np.sin(np.pi * freq[1] * s[:, None] + ph[1])
            for m in range(len(idx)):
                Tm = T_seg[m].copy()
                Tm[:3, :3] = so3_exp(rot[m]) @ Tm[:3, :3]
                Tm[:3, 3] += trans[m]
                T_seg[m] = Tm
        T[idx] = T_seg
        ap[idx] = apert[j] + (apert[j + 1] - apert[j]) * w
        phase[idx[:-1]] = j
    phase[-1] = len(phases) - 1
    grasp_frame, release_frame = int(k[phases.index("lift")]), int(k[phases.index("open")])
    T_pinch_o = np.linalg.inv(T_grasp) @ T_w_o_start
    T_obj = np.zeros((F, 4, 4))
    T_obj[:grasp_frame] = T_w_o_start
    for i in range(grasp_frame, release_frame + 1):
        T_obj[i] = T[i] @ T_pinch_o
    T_obj[release_frame + 1:] = T_obj[release_frame]
    for n in range(1, FALL_FRAMES + 1):  # free fall: the height lost grows with the time squared
        T_obj[release_frame + n:, 2, 3] = T_obj[release_frame, 2, 3] - drop * (n / FALL_FRAMES) ** 2
    return DemoMotion(T, ap, phase, grasp_frame, release_frame, T_obj, k, phases)


def _wipe_segment(T_place: np.ndarray, wipe: Wipe, w: np.ndarray) -> np.ndarray:
    """Pinch poses (n, 4, 4) of the wiping strokes: the target pose shifted along the stroke
    direction by ``length / 2 · sin(2π · strokes · w)`` (w: the segment's profile, 0 -> 1, so
    the strokes start and end at rest)."""
    d = np.asarray(wipe.direction_w, dtype=np.float64)
    off = 0.5 * wipe.length * np.sin(2.0 * np.pi * wipe.strokes * np.asarray(w))
    out = np.broadcast_to(T_place, (len(off), 4, 4)).copy()
    out[:, :3, 3] += off[:, None] * d
    return out


def _about_z(T: np.ndarray, angle: float) -> np.ndarray:
    """T turned by ``angle`` about the vertical through its own origin."""
    out = T.copy()
    out[:3, :3] = rot_z(angle) @ T[:3, :3]
    return out
