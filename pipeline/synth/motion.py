"""The demonstrator's hand motion: key poses of the pinch frame, timed and interpolated.

Phases (keyframe k -> k+1), in this order::

    0 approach  start -> pre-grasp (``pregrasp`` m back along the approach axis), hand open
    1 descend   pre-grasp -> grasp pose (pinch point in the object), hand open
    2 close     hand closes on the object (pose held); the last frame is ``grasp_frame``
    3 lift      straight up to the carry height
    4 carry     to above the target (straight line at constant height)
    5 place     straight down to the target pose
    6 hold      pose held, hand closed; the last frame is ``release_frame``
    7 open      hand opens (pose held)
    8 retreat   back along the approach axis and away

Between ``grasp_frame`` and ``release_frame`` (inclusive) the object is rigidly attached to the
pinch frame; before it rests at its start pose, after it at its target pose. Segments are
interpolated with a minimum-jerk profile (translation linear, rotation SLERP, both with the
profile's weight); free segments (approach, descend, carry, retreat) get a small smooth wobble
that vanishes at their ends, so that the hand does not move like a robot.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from ..geometry import make_T, rot_z, slerp_T, so3_exp

PHASES: tuple[str, ...] = ("approach", "descend", "close", "lift", "carry", "place", "hold", "open", "retreat")
# keyframe times as fractions of the demo; 10 keyframes bound the 9 phases
_KEY_FRACTIONS = np.array([0.0, 0.22, 0.31, 0.37, 0.46, 0.67, 0.78, 0.82, 0.87, 1.0])
_WOBBLY = {0, 1, 4, 8}
MIN_FRAMES = 12


def min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


def key_frames(n_frames: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """Frame index of each keyframe, strictly increasing, first 0 and last n_frames - 1."""
    if n_frames < MIN_FRAMES:
        raise InputError(f"a demo needs at least {MIN_FRAMES} frames, got {n_frames}")
    f = _KEY_FRACTIONS.copy()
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
    aperture: np.ndarray  # (F,) [m] object-facing distance between thumb and index (tip keypoints are
    # ``tip_clearance`` further out each)
    phase: np.ndarray  # (F,) int index into PHASES
    grasp_frame: int
    release_frame: int
    T_w_obj: np.ndarray  # (F, 4, 4) the manipulated object
    keyframes: np.ndarray  # (10,) frame indices


def _translate_w(d) -> np.ndarray:
    return make_T(t=d)


def plan_motion(n_frames: int, rng: np.random.Generator, *, T_w_o_start: np.ndarray,
                T_w_o_target: np.ndarray, T_o_pinch: np.ndarray, grasp_tilt: float,
                lift: float, width: float, open_width: float, R_wb: np.ndarray,
                pregrasp: float = 0.09) -> DemoMotion:
    """Key poses and per-frame pinch poses / apertures / object poses for one demonstration.

    ``R_wb``: rotation of the robot base in the world (start / retreat offsets are given in the
    robot's frame: the demonstrator stands at the robot's right).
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
    off_ret = R_wb @ np.array([0.0, -0.06, 0.08])
    T_retreat = _translate_w(off_ret) @ T_place @ make_T(t=[-0.06, 0.0, 0.0])
    poses = [T_start, T_pre, T_grasp, T_grasp, T_lift, T_above, T_place, T_place, T_place, T_retreat]
    apert = [open_width + 0.01, open_width, open_width, width, width, width, width, width, open_width,
             open_width + 0.01]
    k = key_frames(n_frames, rng)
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
        T_seg = slerp_T(poses[j], poses[j + 1], w)
        if j in _WOBBLY:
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
    phase[-1] = len(PHASES) - 1
    grasp_frame, release_frame = int(k[3]), int(k[7])
    T_pinch_o = np.linalg.inv(T_grasp) @ T_w_o_start
    T_obj = np.zeros((F, 4, 4))
    T_obj[:grasp_frame] = T_w_o_start
    for i in range(grasp_frame, release_frame + 1):
        T_obj[i] = T[i] @ T_pinch_o
    T_obj[release_frame + 1:] = T_obj[release_frame]
    return DemoMotion(T, ap, phase, grasp_frame, release_frame, T_obj, k)


def _about_z(T: np.ndarray, angle: float) -> np.ndarray:
    """T turned by ``angle`` about the vertical through its own origin."""
    out = T.copy()
    out[:3, :3] = rot_z(angle) @ T[:3, :3]
    return out
