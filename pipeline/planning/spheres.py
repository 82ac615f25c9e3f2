"""The robot's collision spheres (pipeline.robot.collision) in the planners' batched PoE form.

With the torso held fixed, the body spheres (base, torso, head) are static in {b} and every arm
sphere is attached to the link after some arm joint k: its centre at configuration q is
``G_k(q) c(0)`` (see :mod:`.kinematics`). Self-collision is evaluated per checked link pair
(:data:`pipeline.robot.collision.SELF_COLLISION_PAIRS`) as the deepest sphere-pair hinge of that
checked sphere pair. Arm links checked against every body link use a k-d tree over the body
spheres (the k nearest centres, which hold every pair close enough to count); the rest (the
shoulder links, checked against some body links only, and the arm-arm pairs) are listed
sphere pair by sphere pair and evaluated in one vectorised pass.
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
    body_tree: object = None  # cKDTree over body_c

    @property
    def n_arm(self) -> int:
        return len(self.radius)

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
        return cls(c0=centers[arm], radius=radii[arm], depth=depth[arm],
                   link_of=np.concatenate([link_idx[arm], link_idx[~arm]]),
                   body_c=body_c, body_r=radii[~arm], links=links, kd_arm=kd_arm,
                   pair_I=np.concatenate(I).astype(np.int64), pair_J=np.concatenate(J).astype(np.int64),
                   body_tree=cKDTree(body_c))

    def self_pairs(self, C: np.ndarray, margin: float, k: int = 8):
        """Checked sphere pairs within reach at every node of C (B, S, 3).

        Returns node b, arm sphere i, partner j (arm index, or S + body index), the hinge
        h = r_i + r_j + margin − ‖c_i − c_j‖ (all listed pairs, h may be ≤ 0), the unit vector
        u from partner to sphere, and the signed distances ‖c_i − c_j‖ − r_i − r_j.
        """
        S = self.n_arm
        rb = np.concatenate([self.radius, self.body_r])
        # k-d tree part
        q = C[:, self.kd_arm].reshape(-1, 3)
        ub = float(self.radius.max() + self.body_r.max() + margin)
        kk = min(k, len(self.body_r))
        dd, jj = self.body_tree.query(q, k=kk, distance_upper_bound=ub)
        dd, jj = dd.reshape(len(q), kk), jj.reshape(len(q), kk)
        rows, cols = np.nonzero(np.isfinite(dd))
        b1 = rows // len(self.kd_arm)
        i1 = self.kd_arm[rows % len(self.kd_arm)]
        j1 = S + jj[rows, cols]
        ci = C[b1, i1]
        diff1 = ci - self.body_c[j1 - S]
        # explicit pairs, evaluated on (B, P) arrays
        Pa = self.pair_J < S
        parts_b, parts_i, parts_j, parts_diff = [b1], [i1], [j1], [diff1]
        for sel in (Pa, ~Pa):
            I, J = self.pair_I[sel], self.pair_J[sel]
            if len(I) == 0:
                continue
            other = C[:, J] if sel is Pa else self.body_c[J - S][None]
            diff = C[:, I] - other  # (B, P, 3)
            dist = np.sqrt(np.einsum("bpk,bpk->bp", diff, diff))
            near = dist < self.radius[I][None] + rb[J][None] + margin + 1e-9
            bb, pp = np.nonzero(near)
            parts_b.append(bb)
            parts_i.append(I[pp])
            parts_j.append(J[pp])
            parts_diff.append(diff[bb, pp])
        b = np.concatenate(parts_b)
        i = np.concatenate(parts_i)
        j = np.concatenate(parts_j)
        diff = np.concatenate(parts_diff)
        dist = np.linalg.norm(diff, axis=1)
        sd = dist - self.radius[i] - rb[j]
        u = diff / np.maximum(dist, 1e-12)[:, None]
        return b, i, j, margin - sd, u, sd

    def pair_terms(self, C: np.ndarray, b, i, j, margin: float):
        """Same outputs as :meth:`self_pairs` for a given candidate list (b, i, j)."""
        S = self.n_arm
        rb = np.concatenate([self.radius, self.body_r])
        body = j >= S
        cj = np.empty((len(b), 3))
        cj[body] = self.body_c[j[body] - S]
        cj[~body] = C[b[~body], j[~body]]
        diff = C[b, i] - cj
        dist = np.linalg.norm(diff, axis=1)
        sd = dist - self.radius[i] - rb[j]
        u = diff / np.maximum(dist, 1e-12)[:, None]
        return b, i, j, margin - sd, u, sd
