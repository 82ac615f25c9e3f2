"""The robot's collision spheres (pipeline.robot.collision) in the planners' batched PoE form.

With the torso held fixed, the body spheres (base, torso, head) are static in {b} and every arm
sphere is attached to the link after some arm joint k: its centre at configuration q is
``G_k(q) c(0)`` (see :mod:`.kinematics`). Self-collision is evaluated per checked link pair
(:data:`pipeline.robot.collision.SELF_COLLISION_PAIRS`), sphere pair by sphere pair. A broad
phase runs first: every link's spheres are split into small groups (at most
:data:`GROUP_SIZE` spheres, by recursive median splits along the longest extent), every group
gets a bounding sphere (rigid with its link, so it stays a bound at every configuration), and
only the group pairs of checked link pairs whose bounding spheres come within the margin at a
node are expanded into their sphere pairs. The result is exactly the set of sphere pairs the
narrow phase would keep, found without testing the ~1000 sphere pairs at every node. Groups,
not whole links: the body links are large (the base's bounding sphere has a 0.42 m radius), so
whole-link bounds near the shoulder expanded ~600 sphere pairs per node of which a handful
were within reach.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: arm link -> number of arm joints (DESIGN.md §3 order) that move it
ARM_LINK_DEPTH: dict[str, int] = {
    "shoulder_pan_link": 1, "shoulder_lift_link": 2, "upperarm_roll_link": 3,
    "elbow_flex_link": 4, "forearm_roll_link": 5, "wrist_flex_link": 6, "wrist_roll_link": 7,
    "gripper_link": 7, "r_gripper_finger_link": 7, "l_gripper_finger_link": 7,
}

#: the most spheres in a broad-phase group (see the module docstring)
GROUP_SIZE = 4

#: the links that hold the object: their spheres may touch the support at the release (stage2)
GRIPPER_LINKS: tuple[str, ...] = ("gripper_link", "r_gripper_finger_link", "l_gripper_finger_link")


@dataclass(frozen=True)
class RobotSpheres:
    """Arm spheres (moving) and body spheres (static) at one torso height and finger opening."""

    c0: np.ndarray  # (S, 3) arm sphere centres at q_arm = 0 [m]
    radius: np.ndarray  # (S,) [m]
    depth: np.ndarray  # (S,) int, arm joints moving each sphere
    link_of: np.ndarray  # (S,) int, index into ``links`` (arm links then body links)
    body_c: np.ndarray  # (Sb, 3) static body sphere centres [m]
    body_r: np.ndarray  # (Sb,) [m]
    links: tuple[str, ...]
    kd_arm: np.ndarray  # arm spheres checked against all body spheres through the k-d tree
    pair_I: np.ndarray  # (P,) explicit pairs: arm sphere index
    pair_J: np.ndarray  # (P,) partner: arm sphere index, or S + body sphere index
    body_tree: object = None  # unused (kept for callers that read it)
    link_members: tuple = ()  # per link of ``links``: combined sphere indices (arm < S <= body)
    lp_a: np.ndarray | None = None  # (Lp,) group pairs of the checked link pairs: group a (arm)
    lp_b: np.ndarray | None = None  # (Lp,) partner group
    lp_off: np.ndarray | None = None  # (Lp+1,) CSR offsets into lp_I / lp_J
    lp_I: np.ndarray | None = None  # sphere pairs of the group pairs: arm sphere index
    lp_J: np.ndarray | None = None  # partner: arm index or S + body index
    group_members: tuple = ()  # broad-phase groups: combined sphere indices (one link each)

    def __post_init__(self):
        gripper = np.array([self.links[k] in GRIPPER_LINKS for k in self.link_of[:len(self.radius)]], dtype=bool)
        object.__setattr__(self, "_gripper", gripper)
        if self.lp_a is None:
            return
        S = self.n_arm
        rb = np.concatenate([self.radius, self.body_r])
        allc0 = np.concatenate([self.c0, self.body_c])
        groups = self.group_members or self.link_members
        nL = len(groups)
        centre = np.zeros((nL, 3))
        R = np.zeros(nL)
        avg = np.zeros((nL, S))  # group centre = mean of its arm sphere centres (rigid motion)
        for k, mem in enumerate(groups):
            if len(mem) == 0:
                continue
            centre[k] = allc0[mem].mean(0)
            R[k] = float(np.max(np.linalg.norm(allc0[mem] - centre[k], axis=1) + rb[mem]))
            if mem[0] < S:
                avg[k, mem] = 1.0 / len(mem)
        object.__setattr__(self, "_rb", rb)
        object.__setattr__(self, "_link_c0", centre)
        object.__setattr__(self, "_link_R", R)
        object.__setattr__(self, "_link_avg", avg)
        object.__setattr__(self, "_link_is_arm", np.array([len(m) > 0 and m[0] < S for m in groups]))
        object.__setattr__(self, "_lp_count", np.diff(self.lp_off))
        groups = [(int(d), np.flatnonzero(self.depth == d)) for d in np.unique(self.depth)]
        object.__setattr__(self, "_depth_groups", groups)

    def centers(self, G: np.ndarray) -> np.ndarray:
        """Arm sphere centres (B, S, 3) from the cumulative transforms G (B, n+1, 4, 4)."""
        C = np.empty((G.shape[0], self.n_arm, 3))
        for d, idx in self._depth_groups:
            Gd = G[:, d]
            C[:, idx] = np.swapaxes(Gd[:, :3, :3] @ self.c0[idx].T, 1, 2) + Gd[:, None, :3, 3]
        return C

    def _all_centers(self, C: np.ndarray) -> np.ndarray:
        """(B, S + Sb, 3): arm sphere centres then the static body ones."""
        B = C.shape[0]
        out = np.empty((B, self.n_arm + len(self.body_r), 3))
        out[:, :self.n_arm] = C
        out[:, self.n_arm:] = self.body_c
        return out

    @property
    def n_arm(self) -> int:
        return len(self.radius)

    @property
    def gripper(self) -> np.ndarray:
        """(S,) bool: the arm spheres on :data:`GRIPPER_LINKS` (palm and fingers)."""
        return self._gripper

    @classmethod
    def from_model(cls, model, torso: float = 0.0, finger: float = 0.05,
                   arm_joints=None) -> RobotSpheres:
        from ..robot import collision as rc

        arm_joints = list(arm_joints if arm_joints is not None else model.arm_joints)
        config = {name: 0.0 for name in arm_joints}
        config["torso_lift_joint"] = float(torso)
        for f in ("r_gripper_finger_joint", "l_gripper_finger_joint"):
            config[f] = float(finger)
        links = tuple(rc.ARM_LINKS) + tuple(rc.BODY_LINKS)
        ss = rc.sphere_set(links)
        centers, radii = rc.sphere_centers(model, config, links)
        names = ss.sphere_links
        arm = np.array([n in ARM_LINK_DEPTH for n in names])
        depth = np.array([ARM_LINK_DEPTH.get(n, 0) for n in names], dtype=np.int64)
        # combined index: arm spheres first (0..S-1), then body spheres (S..S+Sb-1)
        order = np.concatenate([np.flatnonzero(arm), np.flatnonzero(~arm)])
        pos = np.empty(len(order), dtype=np.int64)
        pos[order] = np.arange(len(order))
        link_idx = np.asarray(ss.link_index)
        from scipy.spatial import cKDTree

        body_links = set(rc.BODY_LINKS)
        partners: dict[str, set[str]] = {}
        for a, b in rc.SELF_COLLISION_PAIRS:
            partners.setdefault(a, set()).add(b)
        full_body = {a for a, ps in partners.items() if body_links <= ps}
        I, J = [], []
        for a, b in rc.SELF_COLLISION_PAIRS:
            if a in full_body and b in body_links:
                continue  # handled by the k-d tree
            ka, kb = links.index(a), links.index(b)
            ia = pos[np.flatnonzero(link_idx == ka)]
            jb = pos[np.flatnonzero(link_idx == kb)]
            gi, gj = np.meshgrid(ia, jb, indexing="ij")
            I.append(gi.ravel())
            J.append(gj.ravel())
        arm_names = [n for n in names if n in ARM_LINK_DEPTH]
        kd_arm = np.array([i for i, n in enumerate(arm_names) if n in full_body], dtype=np.int64)
        body_c = centers[~arm]
        members = tuple(np.sort(pos[np.flatnonzero(link_idx == k)]).astype(np.int64) for k in range(len(links)))
        allc = np.concatenate([centers[arm], body_c])
        groups, of_link = [], []
        for k, mem in enumerate(members):
            for grp in _split_groups(mem, allc):
                groups.append(grp)
                of_link.append(k)
        of_link = np.array(of_link)
        lp_a, lp_b, off, LI, LJ = [], [], [0], [], []
        for a, b in rc.SELF_COLLISION_PAIRS:
            ka, kb = links.index(a), links.index(b)
            for ga in np.flatnonzero(of_link == ka):
                for gb in np.flatnonzero(of_link == kb):
                    gi, gj = np.meshgrid(groups[ga], groups[gb], indexing="ij")
                    lp_a.append(ga)
                    lp_b.append(gb)
                    LI.append(gi.ravel())
                    LJ.append(gj.ravel())
                    off.append(off[-1] + gi.size)
        return cls(c0=centers[arm], radius=radii[arm], depth=depth[arm],
                   link_of=np.concatenate([link_idx[arm], link_idx[~arm]]),
                   body_c=body_c, body_r=radii[~arm], links=links, kd_arm=kd_arm,
                   pair_I=np.concatenate(I).astype(np.int64), pair_J=np.concatenate(J).astype(np.int64),
                   body_tree=cKDTree(body_c), link_members=members,
                   lp_a=np.array(lp_a, np.int64), lp_b=np.array(lp_b, np.int64),
                   lp_off=np.array(off, np.int64), lp_I=np.concatenate(LI).astype(np.int64),
                   lp_J=np.concatenate(LJ).astype(np.int64), group_members=tuple(groups))

    def self_pairs(self, C: np.ndarray, margin: float, k: int = 8):
        """Checked sphere pairs within reach at every node of C (B, S, 3).

        Returns node b, arm sphere i, partner j (arm index, or S + body index), the hinge
        h = r_i + r_j + margin − ‖c_i − c_j‖, the unit vector u from partner to sphere, and the
        signed distances ‖c_i − c_j‖ − r_i − r_j, for every checked pair with a signed distance
        below ``margin`` (a few farther ones may be listed too, with h ≤ 0). ``k`` is unused.
        """
        # broad phase: group bounding spheres
        Lc = np.matmul(self._link_avg, C)  # arm groups (rows of body groups are 0); not einsum: 60x slower
        Lc[:, ~self._link_is_arm] = self._link_c0[~self._link_is_arm]
        d = Lc[:, self.lp_a] - Lc[:, self.lp_b]  # (B, Lp, 3)
        reach = self._link_R[self.lp_a] + self._link_R[self.lp_b] + margin
        near = np.einsum("bpk,bpk->bp", d, d) < (reach * reach)[None]
        bb, pp = np.nonzero(near)
        cnt = self._lp_count[pp]
        total = int(cnt.sum())
        if total == 0:
            e = np.zeros(0, np.int64)
            return e, e, e, np.zeros(0), np.zeros((0, 3)), np.zeros(0)
        start = np.repeat(self.lp_off[pp] - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt)
        sp = start + np.arange(total)
        b = np.repeat(bb, cnt)
        i, j = self.lp_I[sp], self.lp_J[sp]
        b, i, j, h, u, sd = self.pair_terms(C, b, i, j, margin)
        keep = sd < margin
        return b[keep], i[keep], j[keep], h[keep], u[keep], sd[keep]

    def pair_terms(self, C: np.ndarray, b, i, j, margin: float):
        """Same outputs as :meth:`self_pairs` for a given candidate list (b, i, j)."""
        Ca = self._all_centers(C).reshape(-1, 3)
        stride = self.n_arm + len(self.body_r)
        diff = Ca[b * stride + i] - Ca[b * stride + j]
        dist = np.sqrt(np.einsum("ki,ki->k", diff, diff))
        sd = dist - self._rb[i] - self._rb[j]
        u = diff / np.maximum(dist, 1e-12)[:, None]
        return b, i, j, margin - sd, u, sd


def _split_groups(idx: np.ndarray, centres: np.ndarray, size: int = GROUP_SIZE) -> list[np.ndarray]:
    """Sphere indices ``idx`` split into groups of at most ``size`` by recursive median splits
    along the longest extent of their ``centres`` (rows of the combined index)."""
    idx = np.asarray(idx, dtype=np.int64)
    if len(idx) <= size:
        return [np.sort(idx)] if len(idx) else []
    P = centres[idx]
    ax = int(np.argmax(P.max(0) - P.min(0)))
    order = idx[np.argsort(P[:, ax], kind="stable")]
    h = len(order) // 2
    return _split_groups(order[:h], centres, size) + _split_groups(order[h:], centres, size)
