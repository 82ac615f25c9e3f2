"""Collision spheres of the Fetch, per link, for planners' collision costs and self-collision.

Each link carries a few spheres ``(cx, cy, cz, r)``: centre in that link's frame [m] and
radius [m]. Together they cover the link's reference collision mesh (``*_collision.STL`` of
fetch_description; for the gripper and the fingers, the meshes the URDF uses for collision).

How the numbers were made (a one-off script, outside the project; only its output is kept):
the mesh surface was sampled (~4000 points plus every vertex); candidate centres were the
points of a regular grid that lie inside the mesh (generalised winding number > 1/2, which
also works for the torso's mesh of overlapping closed parts); each candidate got the radius
``d(c) + m``, where ``d(c)`` is the distance from ``c`` to the surface and ``m`` a per-link
margin. A ball ``B(c, d(c) + m)`` lies inside the mesh dilated by ``m`` (``B(c, d(c))`` is
inside the mesh), so every sphere sticks out of the link by at most ``m``. A greedy set cover
chose candidates until every sample point was covered, redundant spheres were dropped, and
each radius was shrunk to the farthest sample point it alone has to cover, plus 1 mm.
Margins: base 7 cm, torso 6 cm, head 3 to 4 cm, arm links 2.5 cm, gripper 2 cm, fingers 1.5 cm.

Signed distance between two spheres: ``‖c_i − c_j‖ − r_i − r_j`` (negative = overlap). The
self-collision distance of a configuration is the minimum of that over the sphere pairs of
:data:`SELF_COLLISION_PAIRS`.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import RobotModelError

if TYPE_CHECKING:  # pragma: no cover
    from .model import FetchModel

log = logging.getLogger(__name__)

#: link -> spheres (cx, cy, cz, r) in that link's frame [m]
LINK_SPHERES: dict[str, tuple[tuple[float, float, float, float], ...]] = {
    "base_link": (
        (-0.0969, 0.0659, 0.1700, 0.2377),
        (0.1431, 0.0059, 0.1300, 0.2005),
        (0.0831, -0.1541, 0.1500, 0.1775),
        (0.1031, 0.1459, 0.1500, 0.1754),
        (0.1031, -0.2341, 0.3300, 0.0923),
        (0.0831, 0.2259, 0.3300, 0.0944),
        (0.2231, -0.0941, 0.3300, 0.0879),
        (0.2231, 0.1059, 0.3300, 0.0937),
        (-0.1969, 0.0459, 0.2700, 0.1531),
        (0.2031, 0.0059, 0.3300, 0.0928),
        (0.1431, 0.1459, 0.3300, 0.0958),
        (-0.1169, -0.0541, 0.1900, 0.2286),
        (0.1831, -0.1341, 0.3300, 0.0883),
        (-0.0569, 0.1059, 0.2500, 0.1786),
        (-0.0769, -0.1141, 0.1900, 0.2161),
        (0.0631, -0.0541, 0.3300, 0.0940),
        (0.1431, -0.0941, 0.1500, 0.1801),
        (-0.0969, 0.1259, 0.1300, 0.1909),
        (-0.0769, -0.1741, 0.2700, 0.1433),
        (0.0231, 0.0259, 0.3300, 0.0990),
    ),
    "torso_fixed_link": (
        (-0.1033, -0.0603, 0.3464, 0.1255),
        (-0.1033, 0.0597, 0.0664, 0.1220),
        (-0.0933, 0.0897, 0.3464, 0.1192),
        (-0.0933, -0.0903, 0.0764, 0.1216),
        (-0.1033, 0.0597, 0.2064, 0.1259),
        (-0.0933, -0.1003, 0.2164, 0.1128),
        (-0.1033, -0.0603, 0.3764, 0.1237),
        (-0.0933, 0.0897, 0.0564, 0.1171),
        (-0.0933, -0.0903, 0.0464, 0.1209),
        (-0.1033, 0.0897, 0.3864, 0.1149),
        (-0.1033, -0.1403, 0.4264, 0.0752),
        (-0.1133, 0.0897, 0.1364, 0.1061),
    ),
    "torso_lift_link": (
        (-0.1027, -0.0133, 0.4860, 0.1380),
        (-0.1027, 0.0467, 0.1260, 0.1424),
        (0.0773, 0.0017, 0.2310, 0.1104),
        (-0.0877, -0.0883, 0.2910, 0.1269),
        (-0.0877, 0.0917, 0.5010, 0.1294),
        (-0.0877, -0.0883, 0.1110, 0.1301),
        (-0.0877, 0.0917, 0.3210, 0.1277),
        (-0.0877, -0.0883, 0.5010, 0.1280),
        (0.0473, 0.0017, 0.5760, 0.0823),
        (-0.0877, 0.0917, 0.1110, 0.1267),
        (0.0173, -0.0283, 0.4410, 0.0809),
        (0.0173, -0.0283, 0.0660, 0.0802),
        (0.0173, 0.0767, 0.4410, 0.0790),
        (-0.0877, -0.0883, 0.3660, 0.1273),
        (0.0023, 0.1067, 0.0510, 0.0774),
        (-0.0877, 0.0917, 0.2160, 0.1299),
        (-0.0877, -0.0883, 0.2160, 0.1293),
        (-0.1027, 0.0317, 0.3510, 0.1426),
        (-0.0127, -0.1333, 0.0360, 0.0673),
        (0.0323, -0.0583, 0.5760, 0.0802),
        (0.0923, -0.0133, 0.2460, 0.0993),
        (0.0023, -0.0133, 0.3210, 0.0731),
        (-0.0877, 0.0767, 0.4110, 0.1299),
        (0.0023, 0.0917, 0.5460, 0.0702),
        (-0.0877, -0.1033, 0.3810, 0.1259),
        (0.0473, 0.0317, 0.5610, 0.0841),
        (-0.0877, 0.0617, 0.1410, 0.1289),
        (0.0623, 0.0017, 0.5760, 0.0771),
        (-0.1777, -0.0733, 0.0360, 0.0581),
        (-0.0877, -0.1183, 0.5460, 0.0976),
    ),
    "head_pan_link": (
        (0.0201, -0.0680, 0.0520, 0.0949),
        (0.0201, 0.0720, 0.0520, 0.0942),
        (0.1301, 0.0720, 0.0620, 0.0921),
        (0.1301, -0.0780, 0.0620, 0.0908),
        (-0.0799, 0.0020, 0.0320, 0.0726),
        (-0.0799, -0.0780, 0.0320, 0.0519),
        (-0.0799, 0.0520, 0.0320, 0.0685),
        (0.1101, -0.0080, 0.0520, 0.0911),
        (0.0301, 0.0920, 0.0520, 0.0919),
        (0.0301, -0.0980, 0.0520, 0.0842),
    ),
    "head_tilt_link": (
        (0.0000, 0.0400, 0.0000, 0.0854),
        (0.0100, 0.0600, 0.0100, 0.0750),
        (0.0100, -0.0800, 0.0300, 0.0539),
        (0.0000, -0.0400, 0.0000, 0.0854),
    ),
    "shoulder_pan_link": (
        (0.0160, -0.0065, 0.0120, 0.0759),
        (0.1200, -0.0305, 0.0600, 0.0701),
        (0.0560, -0.0225, 0.0600, 0.0728),
        (0.0000, 0.0015, 0.0040, 0.0757),
        (0.0720, -0.0225, 0.0200, 0.0727),
        (0.0880, -0.0465, 0.0920, 0.0526),
        (-0.0240, -0.0385, 0.0520, 0.0316),
        (0.0800, -0.0385, 0.0120, 0.0593),
    ),
    "shoulder_lift_link": (
        (0.1120, 0.0080, 0.0003, 0.0782),
        (-0.0160, 0.0320, 0.0003, 0.0641),
        (0.1200, 0.0000, 0.0003, 0.0731),
        (0.0160, 0.0240, -0.0157, 0.0682),
        (0.0160, 0.0240, 0.0163, 0.0679),
        (0.0320, 0.0240, 0.0003, 0.0716),
    ),
    "upperarm_roll_link": (
        (0.0040, -0.0025, 0.0000, 0.0764),
        (0.1240, -0.0265, 0.0000, 0.0684),
        (0.0520, -0.0185, 0.0000, 0.0711),
        (0.1320, -0.0345, 0.0000, 0.0602),
    ),
    "elbow_flex_link": (
        (0.1120, 0.0000, 0.0000, 0.0755),
        (0.0000, 0.0320, 0.0000, 0.0611),
        (0.0320, 0.0240, 0.0000, 0.0720),
    ),
    "forearm_roll_link": (
        (0.0200, -0.0190, 0.0000, 0.0721),
        (0.1320, -0.0590, 0.0000, 0.0532),
        (0.0040, 0.0050, 0.0000, 0.0617),
        (0.1000, -0.0510, -0.0160, 0.0601),
        (0.1000, -0.0510, 0.0160, 0.0601),
        (-0.0280, 0.0050, -0.0480, 0.0273),
        (-0.0280, 0.0050, 0.0320, 0.0291),
    ),
    "wrist_flex_link": (
        (0.0000, 0.0060, 0.0000, 0.0778),
        (0.0640, 0.0060, 0.0000, 0.0777),
        (0.0000, -0.0020, 0.0000, 0.0770),
    ),
    "wrist_roll_link": (
        (-0.0020, -0.0069, 0.0110, 0.0468),
        (-0.0020, 0.0111, -0.0190, 0.0451),
        (-0.0020, 0.0171, 0.0170, 0.0460),
        (-0.0020, -0.0249, -0.0130, 0.0444),
        (-0.0200, -0.0489, -0.0010, 0.0271),
        (-0.0200, 0.0291, -0.0190, 0.0281),
    ),
    "gripper_link": (
        (-0.1150, 0.0240, -0.0009, 0.0579),
        (-0.0670, -0.0240, -0.0009, 0.0543),
        (-0.1150, -0.0240, -0.0009, 0.0579),
        (-0.0670, 0.0300, 0.0051, 0.0537),
        (-0.1330, 0.0240, 0.0171, 0.0406),
        (-0.0730, -0.0300, 0.0051, 0.0537),
        (-0.1510, -0.0540, 0.0111, 0.0237),
    ),
    "r_gripper_finger_link": (
        (0.0145, -0.0082, 0.0003, 0.0226),
        (-0.0155, -0.0082, -0.0027, 0.0227),
    ),
    "l_gripper_finger_link": (
        (0.0145, 0.0089, 0.0003, 0.0227),
        (-0.0155, 0.0089, -0.0027, 0.0227),
    ),
}

#: links of the robot's body (never move relative to each other except by torso / head joints)
BODY_LINKS: tuple[str, ...] = (
    "base_link", "torso_fixed_link", "torso_lift_link", "head_pan_link", "head_tilt_link",
)
#: links that the arm moves, base of the arm first
ARM_LINKS: tuple[str, ...] = (
    "shoulder_pan_link", "shoulder_lift_link", "upperarm_roll_link", "elbow_flex_link",
    "forearm_roll_link", "wrist_flex_link", "wrist_roll_link", "gripper_link",
    "r_gripper_finger_link", "l_gripper_finger_link",
)
COLLISION_LINKS: tuple[str, ...] = BODY_LINKS + ARM_LINKS

#: pairs never checked, with the reason
EXCLUDED_PAIRS: dict[tuple[str, str], str] = {
    ("shoulder_pan_link", "torso_lift_link"): "adjacent (shoulder_pan_joint)",
    # One joint apart: the shoulder housing's spheres overlap the torso's shoulder mount in ~28 %
    # of random valid configurations, while the reference meshes never came closer than 11 mm
    # (1500 random configurations checked once against the meshes).
    ("shoulder_lift_link", "torso_lift_link"): "mechanically clear; spheres overlap by margin only",
}
EXCLUDED_PAIRS = {tuple(sorted(k)): v for k, v in EXCLUDED_PAIRS.items()}

#: arm-arm pairs at least three joints apart along the chain (the wrist and gripper can fold
#: back onto the upper arm when the elbow is flexed)
_ARM_ARM_PAIRS = (
    ("shoulder_pan_link", "forearm_roll_link"), ("shoulder_pan_link", "wrist_flex_link"),
    ("shoulder_pan_link", "wrist_roll_link"), ("shoulder_pan_link", "gripper_link"),
    ("shoulder_pan_link", "r_gripper_finger_link"), ("shoulder_pan_link", "l_gripper_finger_link"),
    ("shoulder_lift_link", "wrist_flex_link"), ("shoulder_lift_link", "wrist_roll_link"),
    ("shoulder_lift_link", "gripper_link"), ("shoulder_lift_link", "r_gripper_finger_link"),
    ("shoulder_lift_link", "l_gripper_finger_link"),
    ("upperarm_roll_link", "wrist_roll_link"), ("upperarm_roll_link", "gripper_link"),
    ("upperarm_roll_link", "r_gripper_finger_link"), ("upperarm_roll_link", "l_gripper_finger_link"),
)


def _make_pairs() -> tuple[tuple[str, str], ...]:
    pairs = [(a, b) for a in ARM_LINKS for b in BODY_LINKS]
    pairs += list(_ARM_ARM_PAIRS)
    return tuple(p for p in pairs if tuple(sorted(p)) not in EXCLUDED_PAIRS)


#: link pairs whose spheres :func:`self_collision_distance` checks: every arm link against
#: every body link (base, torso, head) and arm links at least three joints apart, less
#: :data:`EXCLUDED_PAIRS`
SELF_COLLISION_PAIRS: tuple[tuple[str, str], ...] = _make_pairs()


@dataclass(frozen=True)
class SphereSet:
    """Spheres of some links, flattened: row ``i`` belongs to ``links[link_index[i]]``."""

    links: tuple[str, ...]
    link_index: np.ndarray  # (S,) int
    centers_local: np.ndarray  # (S, 3) [m], in the owning link's frame
    radii: np.ndarray  # (S,) [m]

    def __len__(self) -> int:
        return len(self.radii)

    @property
    def sphere_links(self) -> tuple[str, ...]:
        """Name of the link of every sphere, (S,)."""
        return tuple(self.links[i] for i in self.link_index)


def sphere_set(links: Sequence[str] | None = None) -> SphereSet:
    """The spheres of ``links`` (default: every covered link, :data:`COLLISION_LINKS` order)."""
    links = tuple(COLLISION_LINKS if links is None else links)
    unknown = [name for name in links if name not in LINK_SPHERES]
    if unknown:
        raise RobotModelError(
            f"no collision spheres for link(s) {unknown}; covered links: {list(LINK_SPHERES)}")
    rows = [(k, s) for k, name in enumerate(links) for s in LINK_SPHERES[name]]
    data = np.array([s for _, s in rows], dtype=np.float64).reshape(-1, 4)
    idx = np.array([k for k, _ in rows], dtype=np.int64)
    data.flags.writeable = False
    idx.flags.writeable = False
    return SphereSet(links, idx, data[:, :3], data[:, 3])


_DEFAULT_SET = sphere_set()


def sphere_centers(model: FetchModel, config: Mapping[str, float],
                   links: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World (base_link) centres (S, 3) [m] and radii (S,) [m] of the spheres of ``links``.

    ``c_b = R_bl c_l + t_bl`` for every sphere, with ``T_bl`` the pose of its link from one
    forward-kinematics pass (:meth:`FetchModel.frame_poses`).
    """
    spheres = _DEFAULT_SET if links is None else sphere_set(links)
    T_bl = model.frame_poses(config, spheres.links)  # (L, 4, 4)
    R = T_bl[spheres.link_index, :3, :3]
    t = T_bl[spheres.link_index, :3, 3]
    centers = np.einsum("sij,sj->si", R, spheres.centers_local) + t
    return centers, spheres.radii.copy()


class _PairTable:
    """Sphere index pairs of :data:`SELF_COLLISION_PAIRS`, grouped by link pair."""

    def __init__(self, pairs: Sequence[tuple[str, str]]):
        self.pairs = tuple(pairs)
        rows = {name: np.flatnonzero(_DEFAULT_SET.link_index == k)
                for k, name in enumerate(_DEFAULT_SET.links)}
        I, J, starts = [], [], []
        n = 0
        for a, b in self.pairs:
            ia, jb = np.meshgrid(rows[a], rows[b], indexing="ij")
            starts.append(n)
            I.append(ia.ravel())
            J.append(jb.ravel())
            n += ia.size
        self.I = np.concatenate(I)
        self.J = np.concatenate(J)
        self.starts = np.array(starts, dtype=np.int64)
        self.r_sum = _DEFAULT_SET.radii[self.I] + _DEFAULT_SET.radii[self.J]

    def distances(self, centers: np.ndarray) -> np.ndarray:
        d = np.linalg.norm(centers[self.I] - centers[self.J], axis=1) - self.r_sum
        return np.minimum.reduceat(d, self.starts)


_PAIR_TABLE: _PairTable | None = None


def _pair_table() -> _PairTable:
    global _PAIR_TABLE
    if _PAIR_TABLE is None:
        _PAIR_TABLE = _PairTable(SELF_COLLISION_PAIRS)
    return _PAIR_TABLE


def pair_distances(config: Mapping[str, float], model: FetchModel | None = None) -> dict[tuple[str, str], float]:
    """Signed sphere distance [m] of every pair in :data:`SELF_COLLISION_PAIRS`."""
    model = _default_model() if model is None else model
    centers, _ = sphere_centers(model, config)
    table = _pair_table()
    return dict(zip(table.pairs, table.distances(centers).tolist()))


def self_collision_distance(config: Mapping[str, float], model: FetchModel | None = None) -> float:
    """Smallest signed distance [m] between the spheres of any checked link pair.

    ``min_{(a,b) ∈ pairs} min_{i ∈ a, j ∈ b} ‖c_i − c_j‖ − r_i − r_j``; negative means the
    sphere models overlap (a self-collision, or too close to call at the spheres' margin).
    """
    model = _default_model() if model is None else model
    centers, _ = sphere_centers(model, config)
    return float(_pair_table().distances(centers).min())


def _default_model() -> FetchModel:
    from .model import FetchModel

    return FetchModel.default()
