"""Synthetic tasks: their objects, how they are grasped, where they go, and their goal conditions.

Object frames {o}: origin at the centre of the object's bottom face, z up when the object stands
upright, x along the object's grasp axis where it has one (box: its width, the axis the fingers
close along). All parts of an object are primitives placed by ``T_op`` in {o}.

Goal conditions are scored predicates on the final pose of the manipulated object (obj1)
relative to the secondary object (obj2), both given in the world frame (z up) so that
"upright" and "resting on" are defined. For a single-object task (``move_box``) obj2 is the
manipulated object's *initial* pose: the goal is a displacement relative to where it started.
``goal_satisfied(goal, T_w_obj1, T_w_obj2, path_w_obj1=None) -> (ok, details)`` takes a goal
(the task's :class:`Goal`, the ``goal`` dict stored in ``truth.json``, or a task name for the
task's nominal goal); ``details`` holds every criterion with its value, tolerance and verdict,
and a ``score`` in [0, 1] (1 - the worst value/tolerance ratio, clipped). Goals with a path
criterion (``wipe_travel``) also need obj1's world poses over time (``path_w_obj1``, (K, 4, 4),
obj2 static at ``T_w_obj2``) and fail without them; the other goals ignore the path.

Goal kinds (``params`` in metres / radians; obj1's pose in obj2's frame)::

    displacement  position / rotation error to ``T_ref_target``, tilt; optional ``z_tol``
                  (resting height: |z - target z|)
    on_top        centre in a disc / rectangle of the support, resting height band, tilt
    inside        centre in a rectangle, resting height band, tilt; optional ``yaw_tol`` with
                  ``yaw_period`` (x axes aligned up to the period: a slice in a slot)
    around        obj1 (a ring) encircles obj2's vertical axis: centre within ``radius`` of it,
                  height of obj1's origin in [z_min, z_max] (value: metres outside, tol 0), tilt
    (any kind)    optional ``wipe_travel`` (the demo's travel on the support [m]),
                  ``wipe_min_fraction``, ``wipe_radius``: obj1's xy travel while within
                  ``wipe_radius`` of obj2's axis and in the resting band (``support_z`` +
                  [z_min, z_max]) must be at least that fraction of the demo's

Tasks::

    move_box          slide a box on the table by ~12-20 cm (lifted ~3 cm), turning it a little
    box_on_plate      pick a box and place it on a plate
    toy_in_bin        pick a toy and put it into a bin (resting on the bin's floor)
    bottle_on_shelf   pick a bottle from the side and place it upright on a shelf board
    box_from_shelf    take a box off a shelf's top board and put it on the table beside the shelf
                      (a stacked start: the box starts on the shelf, in the live scenes too)
    bread_in_toaster  lower an upright bread slice into a toaster's slot, aligned with the slot
    ring_on_hook      lift a flat ring by its rim and drop it over a vertical post
    wipe_plate        put a towel on a plate and wipe: 2-3 strokes of 5-7 cm before letting go
                      (goal: on the plate and a path criterion on the wiping travel)
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry import make_T, rot_z, rotation_angle, so3_exp
from .motion import RETREAT_B, Wipe
from .primitives import Primitive, frame_along

UP = np.array([0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------- objects

@dataclasses.dataclass
class Part:
    kind: str
    size: tuple[float, float, float]
    T_op: np.ndarray


@dataclasses.dataclass
class SceneObject:
    """An object instance: its parts in {o}, material, and the geometry the tasks need."""

    name: str
    kind: str  # box, plate, toy, bin, bottle, shelf, bread, toaster, ring, hook, towel
    parts: list[Part]
    material: str
    dims: dict[str, float]  # kind-specific sizes [m] (also written to truth)
    footprint: float  # [m] radius of a circle in the xy plane of {o} that contains it
    height: float  # [m]
    grasp_width: float = 0.0  # [m] distance between the faces the fingers touch
    T_o_pinch: np.ndarray | None = None  # grasp (pinch) frame in {o}; x approach, y closing
    support_z: float = 0.0  # [m] height in {o} of the surface things are put on / into
    half_xy: tuple[float, float] = (0.0, 0.0)  # [m] half extents of the footprint rectangle in {o}
    open_extra: float = 0.035  # [m] how much wider than grasp_width the hand opens (the
    # demonstrator's habit: not in the truth, where gripper_width records it)

    def primitives(self, T_wo: np.ndarray, dynamic: bool) -> list[Primitive]:
        # each part samples its own region of the object's texture (no repeated patches)
        return [Primitive(f"{self.name}.{k}", p.kind, np.array(p.size, float), T_wo @ p.T_op,
                          self.material, self.name, dynamic, ((0.37 * k) % 1.0, (0.61 * k) % 1.0))
                for k, p in enumerate(self.parts)]

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "material": self.material,
                "dims": {k: float(v) for k, v in self.dims.items()}, "footprint": self.footprint,
                "height": self.height, "grasp_width": self.grasp_width, "support_z": self.support_z,
                "half_xy": list(self.half_xy),
                "T_o_pinch": None if self.T_o_pinch is None else self.T_o_pinch.tolist(),
                "parts": [{"kind": p.kind, "size": list(map(float, p.size)), "T_op": p.T_op.tolist()}
                          for p in self.parts]}


def _t(x=0.0, y=0.0, z=0.0) -> np.ndarray:
    return make_T(t=[x, y, z])


def _top_pinch(z: float) -> np.ndarray:
    """Pinch frame for a grasp from above: approach -z_o, closing +x_o, pinch at height z."""
    # columns: x_pinch = -z_o, y_pinch = +x_o, z_pinch = x × y = -y_o
    R = np.stack([-UP, np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])], 1)
    return make_T(R, [0.0, 0.0, z])


def _side_pinch(z: float) -> np.ndarray:
    """Pinch frame for a grasp from the side: approach +x_o, closing -y_o (thumb up), at height z."""
    R = np.stack([np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]), -UP], 1)
    return make_T(R, [0.0, 0.0, z])


def make_box(rng: np.random.Generator, name: str = "box") -> SceneObject:
    hx, hy, hz = rng.uniform(0.026, 0.033), rng.uniform(0.045, 0.062), rng.uniform(0.035, 0.048)
    depth_in = min(0.022, 0.45 * hz)
    return SceneObject(name, "box", [Part("box", (hx, hy, hz), _t(z=hz))], name,
                       {"hx": hx, "hy": hy, "hz": hz}, float(np.hypot(hx, hy)), 2 * hz,
                       grasp_width=2 * hx, T_o_pinch=_top_pinch(2 * hz - depth_in), support_z=2 * hz,
                       half_xy=(hx, hy))


def make_plate(rng: np.random.Generator, name: str = "plate") -> SceneObject:
    r, hh = rng.uniform(0.10, 0.12), 0.007
    return SceneObject(name, "plate", [Part("cylinder", (r, hh, 0.0), _t(z=hh))], name,
                       {"radius": r, "half_height": hh}, r, 2 * hh, support_z=2 * hh, half_xy=(r, r))


def make_toy(rng: np.random.Generator, name: str = "toy") -> SceneObject:
    r, hl = rng.uniform(0.024, 0.028), rng.uniform(0.012, 0.02)
    rh = 0.9 * r
    zc = r + hl
    parts = [Part("capsule", (r, hl, 0.0), _t(z=zc)), Part("sphere", (rh, 0.0, 0.0), _t(z=2 * zc + 0.6 * rh))]
    height = 2 * zc + 1.6 * rh
    return SceneObject(name, "toy", parts, name, {"body_radius": r, "body_half_length": hl, "head_radius": rh},
                       r, height, grasp_width=2 * r, T_o_pinch=_top_pinch(zc), support_z=height,
                       half_xy=(r, r))


def make_bin(rng: np.random.Generator, name: str = "bin") -> SceneObject:
    hx, hy = rng.uniform(0.12, 0.14), rng.uniform(0.10, 0.115)
    t, tf, H = 0.008, 0.008, rng.uniform(0.075, 0.09)
    parts = [Part("box", (hx + t, hy + t, tf / 2), _t(z=tf / 2))]
    for s in (-1, 1):
        parts.append(Part("box", (t / 2, hy + t, H / 2), _t(x=s * (hx + t / 2), z=H / 2)))
        parts.append(Part("box", (hx, t / 2, H / 2), _t(y=s * (hy + t / 2), z=H / 2)))
    return SceneObject(name, "bin", parts, name,
                       {"inner_hx": hx, "inner_hy": hy, "wall": t, "floor": tf, "wall_height": H},
                       float(np.hypot(hx + t, hy + t)), H, support_z=tf, half_xy=(hx + t, hy + t))


def make_bottle(rng: np.random.Generator, name: str = "bottle") -> SceneObject:
    r, hb = rng.uniform(0.028, 0.032), rng.uniform(0.075, 0.088)
    rn, hn, rc, hc = 0.45 * r, 0.022, 0.5 * r, 0.008
    parts = [Part("cylinder", (r, hb, 0.0), _t(z=hb)),
             Part("cylinder", (rn, hn, 0.0), _t(z=2 * hb + hn)),
             Part("cylinder", (rc, hc, 0.0), _t(z=2 * hb + 2 * hn + hc))]
    height = 2 * hb + 2 * hn + 2 * hc
    return SceneObject(name, "bottle", parts, name,
                       {"radius": r, "body_half_height": hb, "neck_radius": rn, "height": height},
                       r, height, grasp_width=2 * r, T_o_pinch=_side_pinch(1.15 * hb), support_z=height,
                       half_xy=(r, r))


def make_shelf(rng: np.random.Generator, name: str = "shelf") -> SceneObject:
    bw, bd, t, Hs = rng.uniform(0.17, 0.20), rng.uniform(0.11, 0.13), 0.018, rng.uniform(0.12, 0.15)
    hp = (Hs - t) / 2
    parts = [Part("box", (bw, bd, t / 2), _t(z=Hs - t / 2)),
             Part("box", (t / 2, bd, hp), _t(x=-(bw - t / 2), z=hp)),
             Part("box", (t / 2, bd, hp), _t(x=bw - t / 2, z=hp)),
             Part("box", (bw - t, t / 2, hp), _t(y=bd - t / 2, z=hp))]
    return SceneObject(name, "shelf", parts, name,
                       {"board_hx": bw, "board_hy": bd, "board_thickness": t, "height": Hs},
                       float(np.hypot(bw, bd)), Hs, support_z=Hs, half_xy=(bw, bd))


def make_bread(rng: np.random.Generator, name: str = "bread") -> SceneObject:
    """An upright slice: thin along x (the fingers close across its thickness), wide along y."""
    hx, hy, hz = rng.uniform(0.0155, 0.0175), rng.uniform(0.045, 0.05), rng.uniform(0.0525, 0.06)
    # pinched 1.4 cm below its top: the fingertips stay above a toaster's rim
    return SceneObject(name, "bread", [Part("box", (hx, hy, hz), _t(z=hz))], name,
                       {"hx": hx, "hy": hy, "hz": hz}, float(np.hypot(hx, hy)), 2 * hz,
                       grasp_width=2 * hx, T_o_pinch=_top_pinch(2 * hz - 0.014), support_z=2 * hz,
                       half_xy=(hx, hy))


def make_toaster(rng: np.random.Generator, bread: SceneObject, name: str = "toaster") -> SceneObject:
    """A block with one slot a little wider than ``bread``; deep enough that the slice, standing
    on the slot's floor, sticks out 3-3.5 cm above the rim. Slot along y, like the slice."""
    cx, cy = rng.uniform(0.006, 0.008), rng.uniform(0.008, 0.012)  # clearance per side [m]
    sx, sy = bread.dims["hx"] + cx, bread.dims["hy"] + cy  # slot half extents
    wx, wy, tf = rng.uniform(0.035, 0.045), rng.uniform(0.02, 0.025), 0.012
    H = bread.height - rng.uniform(0.03, 0.035) + tf
    hx, hy = sx + wx, sy + wy
    parts = [Part("box", (hx, hy, tf / 2), _t(z=tf / 2))]
    for s in (-1, 1):
        parts.append(Part("box", (wx / 2, hy, H / 2), _t(x=s * (sx + wx / 2), z=H / 2)))
        parts.append(Part("box", (sx, wy / 2, H / 2), _t(y=s * (sy + wy / 2), z=H / 2)))
    return SceneObject(name, "toaster", parts, name,
                       {"slot_hx": sx, "slot_hy": sy, "clearance_x": cx, "clearance_y": cy,
                        "wall_x": wx, "wall_y": wy, "floor": tf, "height": H},
                       float(np.hypot(hx, hy)), H, support_z=tf, half_xy=(hx, hy))


RING_SEGMENTS = 12
RING_APPROACH_TILT = float(np.deg2rad(10.0))  # [rad] from the vertical, the hand outside the ring
RING_RELEASE_DEPTH = 0.05  # [m] how far below the post's top the ring's bottom is when let go


def make_ring(rng: np.random.Generator, name: str = "ring") -> SceneObject:
    """A flat torus of ``RING_SEGMENTS`` capsules (a polygon whose corners lie on a circle of
    radius R, tube radius r), centred on the z axis of {o}. Pinched across the tube at the middle
    of the segment on +x_o: closing axis radial (thumb inside), the approach from above tilted
    ``RING_APPROACH_TILT`` outwards so that the thumb and palm lean away from the ring's middle
    (where a post will be). The forearm points back over the ring's middle: the sampler turns
    the ring so that the pinch is on the rim's far side, the forearm towards the demonstrator.

    The hole is sized for the thumb: with the ring over a post of radius <= 11 mm the thumb
    (its tip ~17.5 mm inside the tube's inner face, 4 mm more when the hand opens by
    ``open_extra``) stays clear of the post."""
    r, inner = rng.uniform(0.009, 0.0095), rng.uniform(0.0335, 0.036)
    n = RING_SEGMENTS
    R = (inner + r) / np.cos(np.pi / n)  # the inner radius is the smallest one: mid-segment
    Ro = R + r
    ang = (2 * np.arange(n + 1) - 1) * np.pi / n  # corners at odd multiples of pi/n
    pts = np.stack([R * np.cos(ang), R * np.sin(ang), np.full(n + 1, r)], 1)
    parts = [Part("capsule", (r, 0.5 * float(np.linalg.norm(pts[k + 1] - pts[k])), 0.0),
                  frame_along(pts[k], pts[k + 1])) for k in range(n)]
    r_mid = R * np.cos(np.pi / n)  # the tube's centre line is nearest to the centre mid-segment
    # turned about the tube's axis (z of the pinch frame): the round tube is as wide either way
    pinch = _top_pinch(r) @ make_T(so3_exp([0.0, 0.0, -RING_APPROACH_TILT]))
    pinch[0, 3] = r_mid
    return SceneObject(name, "ring", parts, name,
                       {"outer_radius": Ro, "tube_radius": r, "centre_radius": R,
                        "inner_radius": r_mid - r},
                       Ro, 2 * r, grasp_width=2 * r, T_o_pinch=pinch, support_z=2 * r, half_xy=(Ro, Ro),
                       open_extra=0.008)


def make_hook(rng: np.random.Generator, name: str = "hook") -> SceneObject:
    """A vertical post (cylinder) standing in the middle of a flat base plate."""
    bx, by, bt = rng.uniform(0.06, 0.07), rng.uniform(0.06, 0.07), 0.01
    rp, hp = rng.uniform(0.010, 0.011), rng.uniform(0.12, 0.15)
    parts = [Part("box", (bx, by, bt / 2), _t(z=bt / 2)),
             Part("cylinder", (rp, hp / 2, 0.0), _t(z=bt + hp / 2))]
    return SceneObject(name, "hook", parts, name,
                       {"base_hx": bx, "base_hy": by, "base_thickness": bt, "post_radius": rp,
                        "post_height": hp, "post_top": bt + hp},
                       float(np.hypot(bx, by)), bt + hp, support_z=bt, half_xy=(bx, by))


def make_towel(rng: np.random.Generator, name: str = "towel") -> SceneObject:
    """A folded towel: a flat soft block 2.5-3 cm thick, pinched 5 mm below its top across its
    width (x). (Thick enough, and the hand opening little enough, that the open fingers, which
    reach ~16 mm below the pinch point, stay above the surface it lies on.)"""
    hx, hy, hz = rng.uniform(0.024, 0.027), rng.uniform(0.033, 0.037), rng.uniform(0.0125, 0.015)
    return SceneObject(name, "towel", [Part("box", (hx, hy, hz), _t(z=hz))], name,
                       {"hx": hx, "hy": hy, "hz": hz}, float(np.hypot(hx, hy)), 2 * hz,
                       grasp_width=2 * hx, T_o_pinch=_top_pinch(2 * hz - 0.005), support_z=2 * hz,
                       half_xy=(hx, hy), open_extra=0.02)


# ----------------------------------------------------------------------------- goals

@dataclasses.dataclass(frozen=True)
class Goal:
    """A scored goal predicate (see the module docstring). ``params`` are metres / radians."""

    kind: str  # "displacement" | "on_top" | "inside" | "around"
    params: Mapping[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "params": {k: _jsonable(v) for k, v in self.params.items()}}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Goal:
        if not isinstance(d, Mapping) or "kind" not in d or "params" not in d:
            raise InputError(f"goal: expected {{'kind': ..., 'params': {{...}}}}, got {d!r}")
        return Goal(str(d["kind"]), dict(d["params"]))


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _tilt(T_w: np.ndarray) -> float:
    return float(np.arccos(np.clip(T_w[:3, 2] @ UP, -1.0, 1.0)))


def _crit(value: float, tol: float) -> dict[str, Any]:
    return {"value": float(value), "tol": float(tol), "ok": bool(value <= tol)}


def _yaw_offset(T_21: np.ndarray, period: float) -> float:
    """|angle| [rad] between obj1's and obj2's x axes about the vertical, modulo ``period``."""
    yaw = np.arctan2(T_21[1, 0], T_21[0, 0])
    return float(abs((yaw + 0.5 * period) % period - 0.5 * period))


def support_travel(params: Mapping[str, Any], path_w_obj1, T_w_obj2) -> float:
    """xy distance [m] that obj1 travels along ``path_w_obj1`` ((K, 4, 4) world poses) while it
    rests on obj2's support: within ``wipe_radius`` of obj2's z axis and with its origin in the
    resting band ``support_z`` + [z_min, z_max] of obj2's frame, at both ends of a step."""
    path = np.asarray(path_w_obj1, dtype=np.float64)
    if path.ndim != 3 or path.shape[1:] != (4, 4):
        raise InputError(f"goal_satisfied: path_w_obj1 must be (K, 4, 4), got {path.shape}")
    p = np.einsum("ij,kj->ki", np.linalg.inv(np.asarray(T_w_obj2, dtype=np.float64)),
                  np.concatenate([path[:, :3, 3], np.ones((len(path), 1))], 1))[:, :3]
    dz = p[:, 2] - params["support_z"]
    on = (np.hypot(p[:, 0], p[:, 1]) <= params["wipe_radius"]) & (dz >= params["z_min"]) & (dz <= params["z_max"])
    step = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
    return float(step[on[1:] & on[:-1]].sum())


def _wipe_criterion(p: Mapping[str, Any], path_w_obj1, T2: np.ndarray) -> dict[str, Any]:
    """Missing fraction of the demo's wiping travel; tolerance 1 - ``wipe_min_fraction``."""
    tol = 1.0 - float(p["wipe_min_fraction"])
    if path_w_obj1 is None:
        return {"value": 1.0, "tol": tol, "ok": False,
                "detail": "no path: the wipe criterion needs path_w_obj1, obj1's (K, 4, 4) world "
                          "poses over time"}
    travel = support_travel(p, path_w_obj1, T2)
    c = _crit(max(0.0, 1.0 - travel / max(float(p["wipe_travel"]), 1e-9)), tol)
    c["travel"] = travel
    c["demo_travel"] = float(p["wipe_travel"])
    return c


def _evaluate(goal: Goal, T_w_obj1: np.ndarray, T_w_obj2: np.ndarray,
              path_w_obj1=None) -> tuple[bool, dict[str, Any]]:
    p = goal.params
    T1 = np.asarray(T_w_obj1, dtype=np.float64)
    T2 = np.asarray(T_w_obj2, dtype=np.float64)
    if T1.shape != (4, 4) or T2.shape != (4, 4):
        raise InputError(f"goal_satisfied: poses must be 4x4, got {T1.shape} and {T2.shape}")
    T_21 = np.linalg.inv(T2) @ T1  # obj1 in obj2's frame
    pos = T_21[:3, 3]
    crit: dict[str, dict[str, Any]] = {}
    if goal.kind == "displacement":
        target = np.asarray(p["T_ref_target"], dtype=np.float64)
        err = np.linalg.inv(target) @ T_21
        crit["position"] = _crit(np.linalg.norm(err[:3, 3]), p["pos_tol"])
        crit["rotation"] = _crit(rotation_angle(err[:3, :3]), p["rot_tol"])
        crit["tilt"] = _crit(_tilt(T1), p["tilt_tol"])
        if "z_tol" in p:  # resting (not hovering) at the target's height
            crit["rest_height"] = _crit(abs(pos[2] - target[2, 3]), p["z_tol"])
    elif goal.kind == "on_top":
        if p["region"] == "disc":
            crit["centre_xy"] = _crit(np.hypot(pos[0], pos[1]), p["radius"])
        else:
            crit["x"] = _crit(abs(pos[0]), p["hx"])
            crit["y"] = _crit(abs(pos[1]), p["hy"])
        dz = pos[2] - p["support_z"]
        crit["rest_height"] = _crit(abs(dz - 0.5 * (p["z_max"] + p["z_min"])), 0.5 * (p["z_max"] - p["z_min"]))
        crit["tilt"] = _crit(_tilt(T1), p["tilt_tol"])
    elif goal.kind == "inside":
        crit["x"] = _crit(abs(pos[0]), p["hx"])
        crit["y"] = _crit(abs(pos[1]), p["hy"])
        dz = pos[2] - p["support_z"]
        crit["rest_height"] = _crit(abs(dz - 0.5 * (p["z_max"] + p["z_min"])), 0.5 * (p["z_max"] - p["z_min"]))
        crit["tilt"] = _crit(_tilt(T1), p["tilt_tol"])
        if "yaw_tol" in p:
            crit["yaw"] = _crit(_yaw_offset(T_21, p["yaw_period"]), p["yaw_tol"])
    elif goal.kind == "around":
        crit["centre_xy"] = _crit(np.hypot(pos[0], pos[1]), p["radius"])
        # anywhere on the post will do (a ring rests at the band's bottom): the value is how
        # far [m] obj1 is outside the band, which must be 0
        crit["height"] = _crit(max(p["z_min"] - pos[2], pos[2] - p["z_max"], 0.0), 0.0)
        crit["tilt"] = _crit(_tilt(T1), p["tilt_tol"])
    else:
        raise InputError(f"goal: unknown kind {goal.kind!r} (displacement, on_top, inside, around)")
    if "wipe_travel" in p:
        crit["wipe_travel"] = _wipe_criterion(p, path_w_obj1, T2)
    worst = max(c["value"] / max(c["tol"], 1e-12) for c in crit.values())
    ok = all(c["ok"] for c in crit.values())
    return ok, {"kind": goal.kind, "criteria": crit, "score": float(np.clip(1.0 - worst, 0.0, 1.0)),
                "ok": ok, "T_obj2_obj1": T_21.tolist()}


def goal_satisfied(task, T_w_obj1, T_w_obj2, *, path_w_obj1=None) -> tuple[bool, dict[str, Any]]:
    """Is the goal met with obj1 at ``T_w_obj1`` and obj2 (or the start pose) at ``T_w_obj2``?

    ``task``: a task name (its nominal goal), a :class:`Goal`, or a goal dict from truth.json.
    ``path_w_obj1``: optional (K, 4, 4) world poses of obj1 over time (obj2 static at
    ``T_w_obj2``), for goals with a path criterion (``wipe_travel``; they fail without it);
    the other goals ignore it.
    """
    if isinstance(task, Goal):
        goal = task
    elif isinstance(task, Mapping):
        goal = Goal.from_dict(task.get("goal", task))
    elif isinstance(task, str):
        goal = get_task(task).nominal_goal()
    else:
        raise InputError(f"goal_satisfied: task must be a name, a Goal or a goal dict, got {type(task).__name__}")
    return _evaluate(goal, T_w_obj1, T_w_obj2, path_w_obj1)


# ----------------------------------------------------------------------------- tasks

@dataclasses.dataclass(frozen=True)
class StackedStart:
    """obj1 starts resting on obj2 (at ``T_o2_o1`` in obj2's frame), in the demo and in every
    live placement; a live placement moves it with obj2, shifted on the support by up to
    ``max_shift`` (uniform in the disc) and turned by up to ``max_yaw`` about its vertical."""

    T_o2_o1: np.ndarray
    max_shift: float = 0.015  # [m]
    max_yaw: float = float(np.deg2rad(15.0))  # [rad]


@dataclasses.dataclass(frozen=True)
class WipeStrokes:
    """Wiping strokes after the place (see :class:`pipeline.synth.motion.Wipe`), their direction
    given in obj2's frame (a horizontal unit vector)."""

    direction_o2: tuple[float, float]
    length: float  # [m] peak to peak
    strokes: int

    def in_world(self, T_w_o2: np.ndarray) -> Wipe:
        d = np.asarray(T_w_o2, dtype=np.float64)[:3, :2] @ np.asarray(self.direction_o2, dtype=np.float64)
        d[2] = 0.0
        return Wipe(tuple(float(v) for v in d / np.linalg.norm(d)), float(self.length), int(self.strokes))


@dataclasses.dataclass
class TaskInstance:
    """One sampled instance of a task (the scene planner places and moves it)."""

    task: str
    manipulated: SceneObject
    secondary: SceneObject | None
    T_b_o1_demo: np.ndarray  # initial pose of obj1 in the demo robot's base frame (on the table;
    # with a stacked start: on obj2, its z the height above the table)
    T_b_o2_demo: np.ndarray | None
    T_o2_o1_goal: np.ndarray  # where obj1 ends up, in obj2's frame (or in obj1's start frame)
    goal: Goal
    lift: float  # [m] carry clearance above the start / target
    grasp_tilt: float  # [rad] tilt of the approach about the closing axis
    stacked_start: StackedStart | None = None  # obj1 starts on obj2 (demo and live scenes)
    wipe: WipeStrokes | None = None  # strokes on obj2 between place and release
    drop: float = 0.0  # [m] obj1 is let go this high above T_o2_o1_goal and falls onto it
    retreat_b: tuple[float, float, float] = RETREAT_B  # [m] the hand's retreat after letting go
    # (robot frame; motion.plan_motion)

    @property
    def start_on_secondary(self) -> bool:
        return self.stacked_start is not None


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    name: str
    description: str
    manipulated: str
    secondary: str | None
    grasp: str  # "top" | "side"

    def nominal_goal(self) -> Goal:
        rng = np.random.default_rng(0)
        return self.sample(rng).goal

    def sample(self, rng: np.random.Generator) -> TaskInstance:
        return _SAMPLERS[self.name](self, rng)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description, "manipulated": self.manipulated,
                "secondary": self.secondary, "grasp": self.grasp}


def _planar_b(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    return make_T(rot_z(yaw), [x, y, z])


def _sample_move_box(spec: TaskSpec, rng) -> TaskInstance:
    box = make_box(rng)
    yaw = rng.uniform(np.deg2rad(25), np.deg2rad(55))
    T_b_o1 = _planar_b(rng.uniform(0.62, 0.70), rng.uniform(-0.16, -0.08), yaw)
    d = rng.uniform(0.12, 0.20)
    ang = rng.uniform(np.deg2rad(70), np.deg2rad(110))  # mostly to the robot's left
    dyaw = rng.uniform(-np.deg2rad(25), np.deg2rad(25))
    # the target in the start frame of the box (a turn about the vertical keeps it upright)
    T_b_final = make_T(rot_z(yaw + dyaw), T_b_o1[:3, 3] + [d * np.cos(ang), d * np.sin(ang), 0.0])
    T_ref_target = np.linalg.inv(T_b_o1) @ T_b_final
    goal = Goal("displacement", {"T_ref_target": T_ref_target, "pos_tol": 0.03,
                                 "rot_tol": np.deg2rad(15), "tilt_tol": np.deg2rad(10)})
    return TaskInstance(spec.name, box, None, T_b_o1, None, T_ref_target, goal, 0.03,
                        rng.uniform(0.0, np.deg2rad(15)))


def _extent_y(obj: SceneObject, yaw: float) -> float:
    """Half extent along the robot's y axis of obj's footprint rectangle turned by yaw."""
    hx, hy = obj.half_xy
    return abs(hx * np.sin(yaw)) + abs(hy * np.cos(yaw))


def _place_pair(rng, o1: SceneObject, o2: SceneObject, yaw1: float, yaw2: float, x1=(0.60, 0.68),
                x2=(0.64, 0.72), y1=(-0.20, -0.08), gap=(0.05, 0.10)) -> tuple[np.ndarray, np.ndarray]:
    """obj1 on the robot's right, obj2 to its left with a free gap between their footprints."""
    y_1 = rng.uniform(*y1)
    y_2 = y_1 + _extent_y(o1, yaw1) + _extent_y(o2, yaw2) + rng.uniform(*gap)
    return _planar_b(rng.uniform(*x1), y_1, yaw1), _planar_b(rng.uniform(*x2), y_2, yaw2)


def _sample_dual(spec: TaskSpec, rng, make1, make2) -> tuple:
    o1, o2 = make1(rng), make2(rng)
    yaw1 = rng.uniform(np.deg2rad(25), np.deg2rad(55))
    yaw2 = rng.uniform(-np.deg2rad(20), np.deg2rad(20))
    T_b_o1, T_b_o2 = _place_pair(rng, o1, o2, yaw1, yaw2)
    return o1, o2, T_b_o1, T_b_o2


def _final_in_o2(T_b_o1, T_b_o2, support_z, dxy, dyaw) -> np.ndarray:
    """obj1 resting at ``support_z`` on obj2, offset dxy (in obj2's frame), turned by dyaw from its start."""
    yaw1 = np.arctan2(T_b_o1[1, 0], T_b_o1[0, 0])
    yaw2 = np.arctan2(T_b_o2[1, 0], T_b_o2[0, 0])
    return make_T(rot_z(yaw1 + dyaw - yaw2), [dxy[0], dxy[1], support_z])


def _sample_box_on_plate(spec: TaskSpec, rng) -> TaskInstance:
    box, plate, T1, T2 = _sample_dual(spec, rng, make_box, make_plate)
    off = rng.uniform(-0.015, 0.015, 2)
    T_goal = _final_in_o2(T1, T2, plate.support_z, off, rng.uniform(-np.deg2rad(20), np.deg2rad(20)))
    goal = Goal("on_top", {"region": "disc", "radius": plate.dims["radius"] - 0.04,
                           "support_z": plate.support_z, "z_min": -0.01, "z_max": 0.02,
                           "tilt_tol": np.deg2rad(15)})
    return TaskInstance(spec.name, box, plate, T1, T2, T_goal, goal, 0.06, rng.uniform(0.0, np.deg2rad(15)))


def _sample_toy_in_bin(spec: TaskSpec, rng) -> TaskInstance:
    toy, bin_, T1, T2 = _sample_dual(spec, rng, make_toy, make_bin)
    off = rng.uniform(-0.015, 0.015, 2)
    T_goal = _final_in_o2(T1, T2, bin_.support_z, off, rng.uniform(-np.deg2rad(20), np.deg2rad(20)))
    goal = Goal("inside", {"hx": bin_.dims["inner_hx"] - 0.02, "hy": bin_.dims["inner_hy"] - 0.02,
                           "support_z": bin_.support_z, "z_min": -0.01, "z_max": 0.03,
                           "tilt_tol": np.deg2rad(30)})
    return TaskInstance(spec.name, toy, bin_, T1, T2, T_goal, goal, bin_.height + 0.03,
                        rng.uniform(0.0, np.deg2rad(10)))


def _sample_bottle_on_shelf(spec: TaskSpec, rng) -> TaskInstance:
    bottle, shelf = make_bottle(rng), make_shelf(rng)
    # the bottle's x axis is its approach direction: forward-left from the robot (the
    # demonstrator, at the robot's right, reaches in from the right); both objects a little
    # further away than in the other tasks (a side grasp pulls the wrist towards the body);
    # the shelf's open front (-y) faces the robot
    yaw1 = rng.uniform(np.deg2rad(35), np.deg2rad(55))
    yaw2 = -np.pi / 2 + rng.uniform(-np.deg2rad(15), np.deg2rad(15))
    T1, T2 = _place_pair(rng, bottle, shelf, yaw1, yaw2, x1=(0.66, 0.74), x2=(0.69, 0.77),
                         y1=(-0.12, -0.04), gap=(0.04, 0.07))
    off = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.0)])
    T_goal = _final_in_o2(T1, T2, shelf.support_z, off, rng.uniform(-np.deg2rad(10), np.deg2rad(10)))
    goal = Goal("on_top", {"region": "rect", "hx": shelf.dims["board_hx"] - 0.03,
                           "hy": shelf.dims["board_hy"] - 0.03, "support_z": shelf.support_z,
                           "z_min": -0.01, "z_max": 0.02, "tilt_tol": np.deg2rad(10)})
    return TaskInstance(spec.name, bottle, shelf, T1, T2, T_goal, goal, shelf.height + 0.03, 0.0)


def _yaw(T: np.ndarray) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


# The tasks below pose the demonstrator's hand so that the robot's head camera sees it: the
# grasp axis turned so that the forearm points back right, towards the demonstrator (who stands
# at the robot's right; at the robot's left that takes a grasp axis further round), and the hand
# leaning 12-22 deg about the closing axis (``grasp_tilt``), which turns the forearm further
# towards the demonstrator and shows the camera the hand from its side. With the grasp axes of
# the first four tasks and an upright hand, the forearm (and the sleeve behind it) can point
# along the camera's view of the hand and hide it: no keypoint visible for many frames.
LEAN = (np.deg2rad(15), np.deg2rad(20))  # [rad] the hand's lean about the closing axis


def _sample_box_from_shelf(spec: TaskSpec, rng) -> TaskInstance:
    box, shelf = make_box(rng), make_shelf(rng)
    # the shelf's open front (-y) faces the robot, a little to its left; the box stands on the
    # top board (towards the front: a live shift must keep it on the board) and goes onto the
    # table at the shelf's right, the demonstrator's side
    yaw2 = -np.pi / 2 + rng.uniform(-np.deg2rad(15), np.deg2rad(15))
    T2 = _planar_b(rng.uniform(0.66, 0.72), rng.uniform(0.04, 0.10), yaw2)
    # grasp axis (x) further round on the shelf, at the robot's left, than on the table
    yaw1 = rng.uniform(np.deg2rad(45), np.deg2rad(70))
    off = [rng.uniform(-0.04, 0.04), rng.uniform(-0.02, 0.0)]
    T_o2_o1 = make_T(rot_z(yaw1 - yaw2), [off[0], off[1], shelf.support_z])
    T1 = T2 @ T_o2_o1
    dyaw = rng.uniform(np.deg2rad(30), np.deg2rad(55)) - yaw1  # put down at 30-55 deg
    y_f = T2[1, 3] - _extent_y(shelf, yaw2) - _extent_y(box, yaw1 + dyaw) - rng.uniform(0.04, 0.07)
    T_b_final = _planar_b(rng.uniform(0.60, 0.66), y_f, yaw1 + dyaw)
    T_goal = np.linalg.inv(T2) @ T_b_final  # on the table: z = 0 in the shelf's frame
    goal = Goal("displacement", {"T_ref_target": T_goal, "pos_tol": 0.03, "rot_tol": np.deg2rad(15),
                                 "tilt_tol": np.deg2rad(10), "z_tol": 0.015})
    # leaning a little less than elsewhere: more is often out of the robot's reach on the shelf
    lean = rng.uniform(LEAN[0] - np.deg2rad(3), LEAN[1] - np.deg2rad(3))
    return TaskInstance(spec.name, box, shelf, T1, T2, T_goal, goal, 0.04, lean,
                        stacked_start=StackedStart(T_o2_o1))


def _sample_bread_in_toaster(spec: TaskSpec, rng) -> TaskInstance:
    bread = make_bread(rng)
    toaster = make_toaster(rng, bread)
    yaw1 = rng.uniform(np.deg2rad(25), np.deg2rad(55))
    # the slot's direction at 35-70 deg, either way round (the toaster is symmetric under a half
    # turn): the hand holding the slice across it points back right (a slot at any angle could
    # turn the forearm towards the camera for the whole place)
    yaw2 = rng.uniform(np.deg2rad(35), np.deg2rad(70)) - (np.pi if rng.uniform() < 0.5 else 0.0)
    T1, T2 = _place_pair(rng, bread, toaster, yaw1, yaw2)
    # the slice's x axis goes across the slot: of the two aligned yaws, the nearer to the start
    rel = _yaw(T1) - yaw2
    flip = np.pi if abs((rel + np.pi) % (2 * np.pi) - np.pi) > np.pi / 2 else 0.0
    off = [rng.uniform(-0.0015, 0.0015), rng.uniform(-0.003, 0.003)]
    T_goal = make_T(rot_z(flip), [off[0], off[1], toaster.support_z])
    d = toaster.dims
    goal = Goal("inside", {"hx": d["clearance_x"], "hy": d["clearance_y"], "support_z": toaster.support_z,
                           "z_min": -0.005, "z_max": 0.01, "tilt_tol": np.deg2rad(10),
                           "yaw_tol": np.deg2rad(10), "yaw_period": np.pi})
    return TaskInstance(spec.name, bread, toaster, T1, T2, T_goal, goal, toaster.height + 0.03,
                        rng.uniform(*LEAN))


def _sample_ring_on_hook(spec: TaskSpec, rng) -> TaskInstance:
    ring, hook = make_ring(rng), make_hook(rng)
    # pinched on its far rim, front left (closing forward left, thumb inside): the forearm, over
    # the ring's middle, points back right. (Pinched on the front right, the forearm pointed at
    # the camera and hid the hand from before the grasp to the lift.) Both objects a little
    # nearer than in the other tasks: with the lean, the carry over the post is often out of
    # the robot's reach further away.
    yaw1 = rng.uniform(np.deg2rad(30), np.deg2rad(50))
    yaw2 = rng.uniform(-np.deg2rad(20), np.deg2rad(20))
    T1, T2 = _place_pair(rng, ring, hook, yaw1, yaw2, x1=(0.58, 0.64), x2=(0.60, 0.66))
    # dropped over the post: resting on the base plate, nearly centred on the post, a little
    # towards the hand (the thumb inside the ring, and the curled fingers, stay off the post)
    off = np.array([rng.uniform(0.003, 0.008), rng.uniform(-0.003, 0.003)])
    dyaw = rng.uniform(0.0, np.deg2rad(20))  # turned to the left, the way the hand goes
    a = yaw1 + dyaw - yaw2  # the ring's x axis (towards the pinch) in the hook's frame
    T_goal = _final_in_o2(T1, T2, hook.support_z, rot_z(a)[:2, :2] @ off, dyaw)
    margin = 0.003
    goal = Goal("around", {"radius": ring.dims["inner_radius"] - hook.dims["post_radius"] - margin,
                           "z_min": hook.support_z - 0.005,
                           "z_max": hook.dims["post_top"] - ring.height, "tilt_tol": np.deg2rad(20)})
    # let go once well over the post (lower, the fingers would touch it): it drops onto the base
    drop = max(0.0, hook.dims["post_top"] - RING_RELEASE_DEPTH - hook.support_z)
    # lift: the ring's bottom clears the post's top by 3 cm; the hand lets go and rises straight
    # up off the post (to the right, the thumb in the ring would sweep into it)
    return TaskInstance(spec.name, ring, hook, T1, T2, T_goal, goal, hook.height + 0.03,
                        rng.uniform(*LEAN), drop=drop, retreat_b=(0.0, 0.0, 0.08))


def _sample_wipe_plate(spec: TaskSpec, rng) -> TaskInstance:
    towel, plate, T1, T2 = _sample_dual(spec, rng, make_towel, make_plate)
    off = rng.uniform(-0.01, 0.01, 2)
    # put down with its grasp axis at 35-70 deg: over the plate, at the robot's left, the hand
    # points back right (less far round, the forearm could hide the hand through the wipe)
    dyaw = rng.uniform(np.deg2rad(35), np.deg2rad(70)) - _yaw(T1)
    T_goal = _final_in_o2(T1, T2, plate.support_z, off, dyaw)
    # strokes mostly across the robot's view (its y axis), given in the plate's frame
    a = rng.uniform(np.deg2rad(60), np.deg2rad(120)) - _yaw(T2)
    wipe = WipeStrokes((float(np.cos(a)), float(np.sin(a))), float(rng.uniform(0.05, 0.07)),
                       int(rng.integers(2, 4)))
    goal = Goal("on_top", {"region": "disc", "radius": plate.dims["radius"] - 0.04,
                           "support_z": plate.support_z, "z_min": -0.01, "z_max": 0.02,
                           "tilt_tol": np.deg2rad(15),
                           # the nominal travel; a planned scene stores its demo's measured one
                           "wipe_travel": 2.0 * wipe.strokes * wipe.length, "wipe_min_fraction": 0.6,
                           "wipe_radius": plate.dims["radius"]})
    # leaning a little more than elsewhere: the camera sees the hand low over the plate
    lean = rng.uniform(LEAN[0] + np.deg2rad(2), LEAN[1] + np.deg2rad(2))
    return TaskInstance(spec.name, towel, plate, T1, T2, T_goal, goal, 0.06, lean, wipe=wipe)


_SAMPLERS = {
    "move_box": _sample_move_box,
    "box_on_plate": _sample_box_on_plate,
    "toy_in_bin": _sample_toy_in_bin,
    "bottle_on_shelf": _sample_bottle_on_shelf,
    "box_from_shelf": _sample_box_from_shelf,
    "bread_in_toaster": _sample_bread_in_toaster,
    "ring_on_hook": _sample_ring_on_hook,
    "wipe_plate": _sample_wipe_plate,
}

TASKS: dict[str, TaskSpec] = {
    "move_box": TaskSpec("move_box", "slide a box across the table (single object)", "box", None, "top"),
    "box_on_plate": TaskSpec("box_on_plate", "pick a box and place it on a plate", "box", "plate", "top"),
    "toy_in_bin": TaskSpec("toy_in_bin", "pick a toy and put it in a bin", "toy", "bin", "top"),
    "bottle_on_shelf": TaskSpec("bottle_on_shelf", "pick a bottle and place it on a shelf", "bottle",
                                "shelf", "side"),
    "box_from_shelf": TaskSpec("box_from_shelf", "take a box off a shelf and put it on the table",
                               "box", "shelf", "top"),
    "bread_in_toaster": TaskSpec("bread_in_toaster", "put a slice of bread into a toaster's slot",
                                 "bread", "toaster", "top"),
    "ring_on_hook": TaskSpec("ring_on_hook", "drop a ring over a hook's post", "ring", "hook", "top"),
    "wipe_plate": TaskSpec("wipe_plate", "put a towel on a plate and wipe it", "towel", "plate", "top"),
}


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise InputError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    return TASKS[name]
