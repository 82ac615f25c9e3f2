"""A human hand as 21 keypoints and skinned capsules, posed for a two-finger pinch.

Keypoints are in MediaPipe's 21-joint order (= OpenPose's = MANO/HaMeR's), defined once in
:mod:`pipeline.hand_keypoints`.

The hand frame {h} (right hand): origin at the wrist, x towards the middle MCP, y towards the
thumb side, z = x × y out of the back of the hand. A left hand is the mirror image (y -> -y).

The demonstrators of HRT1 grasp like a parallel gripper: thumb tip and index tip on opposite
faces of the object. The model poses exactly that: for an aperture ``A`` the index tip is put at
``P + A/2 c`` and the thumb tip at ``P - A/2 c`` (``P``, ``c``: a fixed pinch point and closing
direction in {h}), each finger solved as a planar chain with coupled distal joints; the other
three fingers curl by an amount that grows as the hand closes.

The **pinch frame** (= the ideal gripper frame, up to the pad offset) is computed from keypoints
alone (:func:`pinch_frame`): origin midway between thumb tip and index tip, y from thumb tip to
index tip (closing direction), x from the back of the hand (mean of wrist and the four finger
MCPs) towards the pinch point, made orthogonal to y (the approach direction), z = x × y. With
the construction above it is the same for every aperture, so a grasp frame in the world fixes the
hand's pose: ``T_wh = T_w_pinch · inv(T_h_pinch)``.
"""
from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from ..geometry import invert, make_T
from ..hand_keypoints import BONES, INDEX_TIP, KEYPOINT_NAMES, THUMB_TIP  # noqa: F401 (re-exported)
from .primitives import Primitive, capsule_between

BACK_OF_HAND = (0, 5, 9, 13, 17)

# rest geometry of a right hand in {h} [m] (adult, about the 50th percentile)
_MCP = {"index": (0.092, 0.026, 0.000), "middle": (0.095, 0.004, 0.002),
        "ring": (0.089, -0.016, 0.000), "pinky": (0.080, -0.034, -0.004)}
_THUMB_CMC = (0.028, 0.030, -0.012)
_LENGTHS = {"thumb": (0.040, 0.032, 0.027), "index": (0.042, 0.024, 0.020),
            "middle": (0.046, 0.028, 0.021), "ring": (0.043, 0.027, 0.021), "pinky": (0.034, 0.020, 0.019)}
_RADII = {"thumb": (0.0125, 0.0105, 0.0095), "index": (0.0100, 0.0090, 0.0080),
          "middle": (0.0105, 0.0095, 0.0085), "ring": (0.0098, 0.0088, 0.0078),
          "pinky": (0.0088, 0.0078, 0.0070)}
_SPLAY = {"middle": 0.0, "ring": -0.10, "pinky": -0.22}  # [rad] about z_h
# curl (MCP, PIP, DIP) [rad] of the three free fingers, hand open -> closed
_CURL_OPEN = np.array([0.55, 0.75, 0.45])
_CURL_CLOSED = np.array([1.10, 1.45, 0.80])
_PINCH_P = np.array([0.115, 0.012, -0.050])  # pinch point in {h}
_PINCH_C = np.array([0.77, 0.0, 0.64])  # closing direction (thumb -> index) in {h}


def pinch_frame(kp: np.ndarray) -> np.ndarray:
    """Pinch frame T (4, 4) from 21 keypoints (any frame; see the module docstring)."""
    kp = np.asarray(kp, dtype=np.float64)
    p = 0.5 * (kp[THUMB_TIP] + kp[INDEX_TIP])
    y = kp[INDEX_TIP] - kp[THUMB_TIP]
    y /= np.linalg.norm(y)
    back = kp[list(BACK_OF_HAND)].mean(axis=0)
    x = p - back
    x -= (x @ y) * y
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    return make_T(np.stack([x, y, z], 1), p)


def gripper_pose_from_keypoints(kp: np.ndarray, pad_center_e) -> np.ndarray:
    """Ideal gripper_link pose (same frame as kp): pad centre at the pinch, axes of the pinch frame."""
    T = pinch_frame(kp)
    T[:3, 3] -= T[:3, :3] @ np.asarray(pad_center_e, dtype=np.float64)
    return T


def _planar_chain(base, target, bend, lengths, coupling, max_flex: float = 2.2) -> np.ndarray:
    """Joint positions (n+1, 3) of a planar chain from ``base`` whose end reaches ``target``.

    The chain lies in the plane spanned by (target - base) and ``bend``, curls towards ``bend``
    (its joints bulge to the other side); joint k >= 2 flexes ``coupling[k-2]`` times joint 1's
    flexion. Out of reach -> straight towards the target.
    """
    base = np.asarray(base, float)
    rel = np.asarray(target, float) - base
    dist = np.linalg.norm(rel)
    e1 = rel / dist
    e2 = np.asarray(bend, float) - (np.asarray(bend, float) @ e1) * e1
    e2 /= np.linalg.norm(e2)
    L = np.asarray(lengths, float)
    mult = np.concatenate([[0.0], [1.0], np.asarray(coupling, float)])  # proximal angle free

    def shape(theta):
        ang = np.cumsum(mult * theta)[: len(L)] if len(mult) >= len(L) else None
        pts = np.zeros((len(L) + 1, 2))
        for k in range(len(L)):
            pts[k + 1] = pts[k] + L[k] * np.array([np.cos(ang[k]), np.sin(ang[k])])
        return pts

    lo, hi = 0.0, max_flex
    if np.linalg.norm(shape(lo)[-1]) <= dist:
        theta = lo
    else:
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if np.linalg.norm(shape(mid)[-1]) > dist:
                lo = mid
            else:
                hi = mid
        theta = 0.5 * (lo + hi)
    pts = shape(theta)
    beta = np.arctan2(pts[-1, 1], pts[-1, 0])
    c, s = np.cos(-beta), np.sin(-beta)
    pts = pts @ np.array([[c, s], [-s, c]])
    return base + pts[:, :1] * e1 + pts[:, 1:] * e2


@dataclasses.dataclass(frozen=True)
class HandModel:
    """A hand of a given side and size; ``tip_clearance`` is the fingertip skin thickness [m]."""

    side: Literal["right", "left"] = "right"
    scale: float = 1.0
    tip_clearance: float = 0.008  # [m] thumb / index tip keypoints sit this far outside the faces
    forearm_length: float = 0.27  # [m]
    upper_arm_length: float = 0.30  # [m]

    def _mirror(self, p: np.ndarray) -> np.ndarray:
        if self.side == "left":
            p = p.copy()
            p[..., 1] *= -1.0
        return p

    def keypoints_hand(self, aperture: float) -> np.ndarray:
        """21 keypoints (21, 3) in {h} with thumb tip and index tip ``aperture + 2 tip_clearance`` apart."""
        s = self.scale
        A = aperture + 2.0 * self.tip_clearance
        closed = float(np.clip(1.0 - (aperture - 0.02) / 0.09, 0.0, 1.0))
        kp = np.zeros((21, 3))
        P, c = _PINCH_P * s, _PINCH_C / np.linalg.norm(_PINCH_C)
        palmar = np.array([0.0, 0.0, -1.0])
        # index: planar chain to P + A/2 c, curling towards the palm
        mcp = np.array(_MCP["index"]) * s
        kp[5:9] = _planar_chain(mcp, P + 0.5 * A * c, palmar, np.array(_LENGTHS["index"]) * s, [0.75])
        # thumb: from the CMC to P - A/2 c, curling towards the index (joints bulge radially)
        cmc = np.array(_THUMB_CMC) * s
        bend = np.array([0.0, -0.8, -0.3])
        kp[1:5] = _planar_chain(cmc, P - 0.5 * A * c, bend, np.array(_LENGTHS["thumb"]) * s, [0.8])
        # middle, ring, pinky: fixed curl, more when closed
        curl = _CURL_OPEN + closed * (_CURL_CLOSED - _CURL_OPEN)
        for base_idx, name in ((9, "middle"), (13, "ring"), (17, "pinky")):
            m = np.array(_MCP[name]) * s
            psi = _SPLAY[name]
            u = np.array([np.cos(psi), np.sin(psi), 0.0])
            ang = np.cumsum(curl)
            pts = [m]
            for k, Lk in enumerate(np.array(_LENGTHS[name]) * s):
                pts.append(pts[-1] + Lk * (np.cos(ang[k]) * u + np.sin(ang[k]) * palmar))
            kp[base_idx:base_idx + 4] = pts
        return self._mirror(kp)

    def T_h_pinch(self) -> np.ndarray:
        """Pinch frame in {h} (independent of the aperture by construction)."""
        return pinch_frame(self.keypoints_hand(0.05))

    def keypoints_world(self, T_w_pinch: np.ndarray, aperture: float) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints (21, 3) in {w}, T_wh) for the pinch frame placed at ``T_w_pinch``."""
        kp_h = self.keypoints_hand(aperture)
        T_wh = T_w_pinch @ invert(pinch_frame(kp_h))
        return kp_h @ T_wh[:3, :3].T + T_wh[:3, 3], T_wh

    def arm_points(self, T_wh: np.ndarray, shoulder_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(elbow, shoulder) in {w}: the forearm continues the back of the hand, the upper arm
        goes from the elbow to ``shoulder_w`` (it is shortened or lengthened to reach it)."""
        s = self.scale
        wrist = T_wh[:3, 3]
        back_dir = -(T_wh[:3, :3] @ np.array([1.0, 0.0, 0.25]))
        back_dir /= np.linalg.norm(back_dir)
        elbow = wrist + self.forearm_length * s * back_dir
        return elbow, np.asarray(shoulder_w, float)

    def primitives(self, kp_w: np.ndarray, T_wh: np.ndarray, shoulder_w: np.ndarray,
                   prefix: str = "hand") -> list[Primitive]:
        """Skin capsules of fingers, palm, wrist and forearm, and a sleeved upper arm (all owner 'hand')."""
        s = self.scale
        prims: list[Primitive] = []

        def cap(name, a, b, r, material="skin"):
            prims.append(capsule_between(f"{prefix}.{name}", a, b, r * s, material, "hand", True))

        fingers = (("thumb", (1, 2, 3, 4)), ("index", (5, 6, 7, 8)), ("middle", (9, 10, 11, 12)),
                   ("ring", (13, 14, 15, 16)), ("pinky", (17, 18, 19, 20)))
        for name, idx in fingers:
            radii = _RADII[name]
            for k in range(3):
                a, b = kp_w[idx[k]], kp_w[idx[k + 1]]
                r = radii[k]
                if k == 2:  # the skin ends at the tip keypoint
                    d = b - a
                    b = b - d / np.linalg.norm(d) * r * s
                cap(f"{name}{k}", a, b, r)
        R = T_wh[:3, :3]
        wrist = kp_w[0]
        for k, (m, r) in enumerate(((5, 0.015), (9, 0.016), (13, 0.015), (17, 0.013))):
            cap(f"palm{k}", wrist + R @ np.array([0.012, 0.0, 0.0]) * s, kp_w[m], r)
        cap("knuckle0", kp_w[5], kp_w[9], 0.012)
        cap("knuckle1", kp_w[9], kp_w[13], 0.012)
        cap("knuckle2", kp_w[13], kp_w[17], 0.011)
        cap("thenar", wrist + R @ np.array([0.01, 0.012, -0.004]) * s, kp_w[2], 0.014)
        cap("web", kp_w[2], kp_w[5], 0.007)
        side = 1.0 if self.side == "right" else -1.0
        cap("wrist", wrist + R @ np.array([0.0, 0.022 * side, 0.0]) * s,
            wrist + R @ np.array([0.0, -0.022 * side, 0.0]) * s, 0.020)
        elbow, shoulder = self.arm_points(T_wh, shoulder_w)
        cap("forearm", wrist + (elbow - wrist) * 0.08, elbow, 0.030)
        cap("upper_arm", elbow, shoulder, 0.045, material="sleeve")
        return prims
