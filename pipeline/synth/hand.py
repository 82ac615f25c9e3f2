"""A human hand as 21 keypoints and skinned capsules, posed for a two-finger pinch.

Keypoints are in MediaPipe's 21-joint order (= OpenPose's = MANO/HaMeR's), defined once in
:mod:`pipeline.hand_keypoints`.

The hand frame {h} (right hand): origin at the wrist, x towards the middle MCP, y towards the
thumb side, z = x × y out of the back of the hand. A left hand is the mirror image (y -> -y).

The demonstrators of HRT1 grasp like a parallel gripper: thumb and index finger on opposite
faces of the object. They touch it with their fingertip *pads*, not with the tip keypoints
(MediaPipe's / MANO's tip keypoint is the end of the finger): each fingertip ends in a half
sphere of the last phalanx's radius, and that sphere touches the face. The model poses exactly
that: for an aperture ``A`` the index pad is put at ``P + A/2 c`` and the thumb pad at
``P - A/2 c`` (``P``, ``c``: a fixed pinch point and closing direction in {h}), i.e. the
fingertip sphere centres one radius further out; each finger is solved as a planar chain with
coupled distal joints whose end is that sphere centre (rigid on the last phalanx); the other
three fingers curl by an amount that grows as the hand closes. The tip keypoints then sit a
radius beyond the sphere centres along each finger, 5 to 8 mm off the pinch point (more along
the approach than across it), by amounts that depend on how each finger bends. (The distal
capsules press up to ~3 mm into the held object, as a fingertip's pulp does.)

The **pinch frame** (= the ideal gripper frame, up to the pad offset) is fixed in {h}
(:meth:`HandModel.T_h_pinch`): origin ``P``, y along ``c`` (thumb -> index, the closing
direction), x from the back of the hand (mean of wrist and the four finger MCPs, which do not
move) towards ``P``, made orthogonal to y (the approach direction), z = x × y. So a grasp frame
in the world fixes the hand's pose: ``T_wh = T_w_pinch · inv(T_h_pinch)``, and the ideal gripper
does not depend on any keypoint. :func:`pinch_frame` builds the same axes from keypoints alone
(origin midway between the tip keypoints): that is what a keypoint-only rule can see.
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
_LENGTHS = {"thumb": (0.050, 0.032, 0.027), "index": (0.042, 0.024, 0.020),
            "middle": (0.046, 0.028, 0.021), "ring": (0.043, 0.027, 0.021), "pinky": (0.034, 0.020, 0.019)}
_RADII = {"thumb": (0.0125, 0.0105, 0.0095), "index": (0.0100, 0.0090, 0.0080),
          "middle": (0.0105, 0.0095, 0.0085), "ring": (0.0098, 0.0088, 0.0078),
          "pinky": (0.0088, 0.0078, 0.0070)}
_SPLAY = {"middle": 0.0, "ring": -0.10, "pinky": -0.22}  # [rad] about z_h
# curl (MCP, PIP, DIP) [rad] of the three free fingers, hand open -> closed
_CURL_OPEN = np.array([0.55, 0.75, 0.45])
_CURL_CLOSED = np.array([1.10, 1.45, 0.80])
_PINCH_P = np.array([0.115, 0.012, -0.050])  # pinch point (midway between the pads) in {h}
_PINCH_C = np.array([0.77, 0.0, 0.64])  # closing direction (thumb -> index) in {h}
_INDEX_BEND = np.array([0.0, 0.0, -1.0])  # the index finger curls towards the palm
_THUMB_BEND = np.array([0.0, -0.8, -0.3])  # the thumb towards the index finger


def _frame(p: np.ndarray, y: np.ndarray, back: np.ndarray) -> np.ndarray:
    """Origin ``p``, y along ``y``, x from ``back`` towards ``p`` made orthogonal to y, z = x × y."""
    y = y / np.linalg.norm(y)
    x = p - back
    x = x - (x @ y) * y
    x /= np.linalg.norm(x)
    return make_T(np.stack([x, y, np.cross(x, y)], 1), p)


def pinch_frame(kp: np.ndarray) -> np.ndarray:
    """Pinch frame T (4, 4) from 21 keypoints alone: origin midway between the tip keypoints."""
    kp = np.asarray(kp, dtype=np.float64)
    return _frame(0.5 * (kp[THUMB_TIP] + kp[INDEX_TIP]), kp[INDEX_TIP] - kp[THUMB_TIP],
                  kp[list(BACK_OF_HAND)].mean(axis=0))


def gripper_pose_from_pinch(T_pinch: np.ndarray, pad_center_e) -> np.ndarray:
    """Ideal gripper_link pose: pad centre at the pinch point, axes of the pinch frame."""
    T = np.array(T_pinch, dtype=np.float64)
    T[:3, 3] -= T[:3, :3] @ np.asarray(pad_center_e, dtype=np.float64)
    return T


def _planar_chain(base, target, bend, lengths, coupling, max_flex: float = 2.2,
                  end_back: float = 0.0) -> np.ndarray:
    """Joint positions (n+1, 3) of a planar chain from ``base`` whose end reaches ``target``.

    The chain lies in the plane spanned by (target - base) and ``bend``, curls towards ``bend``
    (its joints bulge to the other side); joint k >= 2 flexes ``coupling[k-2]`` times joint 1's
    flexion. The end is the point ``end_back`` before the last joint along the last link (0: the
    last joint). Out of reach -> straight towards the target.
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
        ang = np.cumsum(mult * theta)[: len(L)]
        pts = np.zeros((len(L) + 1, 2))
        for k in range(len(L)):
            pts[k + 1] = pts[k] + L[k] * np.array([np.cos(ang[k]), np.sin(ang[k])])
        return pts, pts[-1] - end_back * np.array([np.cos(ang[-1]), np.sin(ang[-1])])

    lo, hi = 0.0, max_flex
    if np.linalg.norm(shape(lo)[1]) <= dist:
        theta = lo
    else:
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if np.linalg.norm(shape(mid)[1]) > dist:
                lo = mid
            else:
                hi = mid
        theta = 0.5 * (lo + hi)
    pts, end = shape(theta)
    beta = np.arctan2(end[1], end[0])
    c, s = np.cos(-beta), np.sin(-beta)
    pts = pts @ np.array([[c, s], [-s, c]])
    return base + pts[:, :1] * e1 + pts[:, 1:] * e2


@dataclasses.dataclass(frozen=True)
class HandModel:
    """A hand of a given side and size."""

    side: Literal["right", "left"] = "right"
    scale: float = 1.0
    forearm_length: float = 0.27  # [m]
    upper_arm_length: float = 0.30  # [m]

    def _mirror(self, p: np.ndarray) -> np.ndarray:
        if self.side == "left":
            p = p.copy()
            p[..., 1] *= -1.0
        return p

    def _pinch_fingers(self, aperture: float):
        """(thumb joints (4, 3), index joints (4, 3), thumb pad, index pad) in {h}, unmirrored.

        The skin of a finger ends at its tip keypoint in a half sphere of the last phalanx's
        radius ``r``: its centre is ``r`` before the tip along the last link (rigid on it, so
        each chain is solved for that centre directly). The two spheres touch the pinch line
        ``aperture`` apart: centres at ``P ∓ (aperture/2 + r) c``, pads (the touching points) at
        ``P ∓ aperture/2 c``.
        """
        s = self.scale
        P, c = _PINCH_P * s, _PINCH_C / np.linalg.norm(_PINCH_C)
        L_i, L_t = np.array(_LENGTHS["index"]) * s, np.array(_LENGTHS["thumb"]) * s
        r_i, r_t = _RADII["index"][2] * s, _RADII["thumb"][2] * s
        pad_i, pad_t = P + 0.5 * aperture * c, P - 0.5 * aperture * c
        index = _planar_chain(np.array(_MCP["index"]) * s, pad_i + r_i * c, _INDEX_BEND, L_i, [0.75],
                              end_back=r_i)
        thumb = _planar_chain(np.array(_THUMB_CMC) * s, pad_t - r_t * c, _THUMB_BEND, L_t, [0.8],
                              end_back=r_t)
        return thumb, index, pad_t, pad_i

    def keypoints_hand(self, aperture: float) -> np.ndarray:
        """21 keypoints (21, 3) in {h} with the thumb and index pads ``aperture`` apart."""
        s = self.scale
        closed = float(np.clip(1.0 - (aperture - 0.02) / 0.09, 0.0, 1.0))
        kp = np.zeros((21, 3))
        palmar = _INDEX_BEND  # the free fingers curl towards the palm too
        kp[1:5], kp[5:9], _, _ = self._pinch_fingers(aperture)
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
        """Pinch frame in {h}: fixed (the back-of-hand keypoints do not move with the aperture)."""
        back = np.array([[0.0, 0.0, 0.0]] + [_MCP[f] for f in ("index", "middle", "ring", "pinky")])
        P = self._mirror(_PINCH_P * self.scale)
        c = self._mirror(_PINCH_C / np.linalg.norm(_PINCH_C))
        return _frame(P, c, self._mirror(back.mean(axis=0) * self.scale))

    def pads_hand(self, aperture: float) -> np.ndarray:
        """(thumb pad, index pad) (2, 3) in {h}."""
        _, _, pad_t, pad_i = self._pinch_fingers(aperture)
        return self._mirror(np.stack([pad_t, pad_i]))

    def keypoints_world(self, T_w_pinch: np.ndarray, aperture: float) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints (21, 3) in {w}, T_wh) for the pinch frame placed at ``T_w_pinch``."""
        kp_h = self.keypoints_hand(aperture)
        T_wh = T_w_pinch @ invert(self.T_h_pinch())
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
