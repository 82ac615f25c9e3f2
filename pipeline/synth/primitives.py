"""Analytic scene primitives of the synthetic scenes.

Every primitive is defined in its own local frame {p} and placed by ``T_wp`` (pose of {p} in the
world). The shapes, in {p}, with ``size = (s0, s1, s2)`` [m]:

=========  ===========================================  ===================================
kind       surface in {p}                               size
=========  ===========================================  ===================================
plane      z = 0 (infinite, two-sided)                  (0, 0, 0)
box        |x| <= s0, |y| <= s1, |z| <= s2              half extents (hx, hy, hz)
cylinder   x^2 + y^2 <= s0^2, |z| <= s1 (capped)        (radius, half height, 0)
sphere     |p| <= s0                                    (radius, 0, 0)
capsule    dist(p, segment z in [-s1, s1]) <= s0        (radius, half length, 0)
=========  ===========================================  ===================================

The size vector is always 3 floats so that a scene's primitives can be stored as arrays
(``prim_T_wp`` (F, P, 4, 4), ``prim_size`` (F, P, 3)). ``owner`` says which scene object a
primitive belongs to ("background", "table", "hand" or an object name); masks are unions of
the primitives of one owner.
"""
from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from ..errors import InputError
from ..geometry import make_T

Kind = Literal["plane", "box", "cylinder", "sphere", "capsule"]
KINDS: tuple[str, ...] = ("plane", "box", "cylinder", "sphere", "capsule")
KIND_CODE = {k: i for i, k in enumerate(KINDS)}


@dataclasses.dataclass
class Primitive:
    """One analytic shape, placed in the world (see the module docstring for the shapes)."""

    name: str
    kind: Kind
    size: np.ndarray  # (3,) [m], meaning by kind
    T_wp: np.ndarray  # (4, 4) pose of the primitive's frame in the world
    material: str  # key into the scene's material table
    owner: str  # "background", "table", "hand" or an object name
    dynamic: bool = False  # moves during the demo (hand, manipulated object)
    uv_offset: tuple[float, float] = (0.0, 0.0)  # shift of the texture, in texture widths/heights


    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"primitive {self.name!r}: unknown kind {self.kind!r} (one of {KINDS})")
        self.size = np.asarray(self.size, dtype=np.float64).reshape(3)
        self.T_wp = np.asarray(self.T_wp, dtype=np.float64).reshape(4, 4)

    def local_half_extents(self) -> np.ndarray | None:
        """Half extents of the local axis-aligned bounding box, None for an (infinite) plane."""
        s0, s1, s2 = self.size
        if self.kind == "box":
            return np.array([s0, s1, s2])
        if self.kind == "cylinder":
            return np.array([s0, s0, s1])
        if self.kind == "sphere":
            return np.array([s0, s0, s0])
        if self.kind == "capsule":
            return np.array([s0, s0, s1 + s0])
        return None

    def describe(self) -> dict:
        """JSON-able description (without the per-frame pose)."""
        return {"name": self.name, "kind": self.kind, "size": [float(v) for v in self.size],
                "material": self.material, "owner": self.owner, "dynamic": bool(self.dynamic),
                "uv_offset": [float(v) for v in self.uv_offset]}


def box(name: str, half_extents, T_wp, material: str, owner: str, dynamic: bool = False) -> Primitive:
    return Primitive(name, "box", np.asarray(half_extents, float), T_wp, material, owner, dynamic)


def cylinder(name: str, radius: float, half_height: float, T_wp, material: str, owner: str,
             dynamic: bool = False) -> Primitive:
    return Primitive(name, "cylinder", np.array([radius, half_height, 0.0]), T_wp, material, owner, dynamic)


def sphere(name: str, radius: float, centre, material: str, owner: str, dynamic: bool = False) -> Primitive:
    return Primitive(name, "sphere", np.array([radius, 0.0, 0.0]), make_T(t=centre), material, owner, dynamic)


def plane(name: str, T_wp, material: str, owner: str = "background") -> Primitive:
    return Primitive(name, "plane", np.zeros(3), T_wp, material, owner, False)


def frame_along(a, b) -> np.ndarray:
    """T_wp whose origin is the midpoint of a, b and whose z axis points from a to b."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    z = b - a
    n = np.linalg.norm(z)
    z = z / n if n > 1e-12 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], 1), 0.5 * (a + b))


def capsule_between(name: str, a, b, radius: float, material: str, owner: str,
                    dynamic: bool = True) -> Primitive:
    """Capsule of ``radius`` around the segment a-b (both in the world frame)."""
    half = 0.5 * float(np.linalg.norm(np.asarray(b, float) - np.asarray(a, float)))
    return Primitive(name, "capsule", np.array([radius, half, 0.0]), frame_along(a, b), material, owner, dynamic)
