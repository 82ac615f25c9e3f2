"""An analytic ray caster over primitives (numpy, CPU).

One ray per pixel through the pixel centre, ``d = ((u - cx) / fx, (v - cy) / fy, 1)`` in the
camera frame (x right, y down, z forward). Because ``d_z = 1`` the ray parameter ``t`` of a hit is
its depth along the optical axis (what a depth camera reports), not the ray length.

Each primitive is intersected in its own frame, and only over the pixels of its screen-space
bounding rectangle (the projection of its local bounding box), so a small primitive (a finger
capsule) costs only its pixels. Hits are z-tested into a depth buffer; the winner writes its
primitive index into an id buffer and its colour (texture sampled by UV, Lambert + ambient) into
the colour buffer. A :class:`Buffers` can be reused as the starting point of the next render
(``base=``): the scenes render their static part once per camera and the moving part per frame.

Intersections (all exact, in float64):

- plane ``z = 0``: ``t = -o_z / d_z``;
- box: slab method (``t_near = max_i min(t1_i, t2_i)``, ``t_far = min_i max(t1_i, t2_i)``);
- capped cylinder: the quadratic of the infinite side intersected with the slab ``|z| <= h``;
- sphere: the quadratic;
- capsule: the earliest entry of its capped cylinder and the two end spheres (the union of convex
  pieces is entered at the minimum of their entry parameters).
The camera is assumed to be outside every closed primitive.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import cv2
import numpy as np

from ..geometry import invert
from .primitives import Primitive
from .textures import Material

# the 12 edges of the corner list used by RayCaster.screen_rect (corner k = bits (x, y, z))
_BOX_EDGES = np.array([(i, j) for i in range(8) for j in range(8)
                       if i < j and (i ^ j).bit_count() == 1])
_EPS_T = 1e-9  # [m] hits closer than this are ignored
_NEAR = 0.02  # [m] bounding-box corners nearer than this disable the screen rectangle test


# ----------------------------------------------------------------------------- intersections

def intersect_local(kind: str, size: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray parameters t (n,) of the first hit (inf = miss) of rays o + t d (d (n, 3), o (3,))."""
    if kind == "plane":
        return _hit_plane(o, d)
    if kind == "box":
        return _hit_box(size, o, d)
    if kind == "cylinder":
        return _hit_cylinder(size[0], size[1], o, d)
    if kind == "sphere":
        return _hit_sphere(size[0], o, d)
    if kind == "capsule":
        r, h = size[0], size[1]
        t = _hit_cylinder(r, h, o, d)
        c = np.array([0.0, 0.0, h])
        np.minimum(t, _hit_sphere(r, o - c, d), out=t)
        np.minimum(t, _hit_sphere(r, o + c, d), out=t)
        return t
    raise ValueError(f"unknown primitive kind {kind!r}")


def _hit_plane(o, d):
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / dz
    t[~(t > _EPS_T)] = np.inf
    return t


def _hit_box(h, o, d):
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = 1.0 / d
        t1 = (-h - o) * inv
        t2 = (h - o) * inv
    tmin = np.minimum(t1, t2).max(axis=1)
    tmax = np.maximum(t1, t2).min(axis=1)
    hit = (tmin <= tmax) & (tmin > _EPS_T)
    tmin[~hit] = np.inf
    return tmin


def _hit_sphere(r, o, d):
    a = np.einsum("ij,ij->i", d, d)
    b = np.einsum("ij,j->i", d, o)
    c = float(o @ o) - r * r
    disc = b * b - a * c
    hit = disc >= 0.0
    t = np.full(d.shape[0], np.inf)
    t[hit] = (-b[hit] - np.sqrt(disc[hit])) / a[hit]
    t[~(t > _EPS_T)] = np.inf
    return t


def _hit_cylinder(r, h, o, d):
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a = dx * dx + dy * dy
    b = o[0] * dx + o[1] * dy
    c = o[0] * o[0] + o[1] * o[1] - r * r
    disc = b * b - a * c
    n = d.shape[0]
    t_in = np.full(n, -np.inf)
    t_out = np.full(n, np.inf)
    par = a < 1e-18  # ray parallel to the axis: inside the side for all t, or never
    if c > 0:
        t_in[par] = np.inf
    ok = (~par) & (disc >= 0.0)
    sq = np.sqrt(disc[ok])
    t_in[ok] = (-b[ok] - sq) / a[ok]
    t_out[ok] = (-b[ok] + sq) / a[ok]
    t_in[(~par) & (disc < 0.0)] = np.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dz
        z1 = (-h - o[2]) * inv
        z2 = (h - o[2]) * inv
    tn = np.maximum(t_in, np.minimum(z1, z2))
    tf = np.minimum(t_out, np.maximum(z1, z2))
    hit = (tn <= tf) & (tn > _EPS_T)
    tn[~hit] = np.inf
    return tn


# ----------------------------------------------------------------------------- surface attributes

def local_normals(kind: str, size: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Outward unit normals (n, 3) at surface points p (n, 3), in the primitive's frame."""
    if kind == "plane":
        return np.tile([0.0, 0.0, 1.0], (p.shape[0], 1))
    if kind == "box":
        rel = np.abs(p) / size
        ax = np.argmax(rel, axis=1)
        n = np.zeros_like(p)
        n[np.arange(p.shape[0]), ax] = np.sign(p[np.arange(p.shape[0]), ax])
        return n
    if kind == "sphere":
        return p / np.linalg.norm(p, axis=1, keepdims=True)
    if kind == "cylinder":
        r, h = size[0], size[1]
        rho = np.hypot(p[:, 0], p[:, 1])
        cap = np.abs(p[:, 2]) / h >= rho / r
        n = np.zeros_like(p)
        n[:, 0] = p[:, 0] / np.maximum(rho, 1e-12)
        n[:, 1] = p[:, 1] / np.maximum(rho, 1e-12)
        n[cap] = 0.0
        n[cap, 2] = np.sign(p[cap, 2])
        return n
    if kind == "capsule":
        q = p.copy()
        q[:, :2] = 0.0
        q[:, 2] = np.clip(p[:, 2], -size[1], size[1])
        v = p - q
        return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    raise ValueError(f"unknown primitive kind {kind!r}")


def local_uv(kind: str, size: np.ndarray, p: np.ndarray, n: np.ndarray, material: Material) -> np.ndarray:
    """Texture coordinates (n, 2) in texels of ``material.texture`` (wrapping is allowed)."""
    th, tw = material.texture.shape[:2]
    if kind == "plane" or (kind == "box" and material.uv_mode == "metric"):
        if kind == "plane":
            a, b = p[:, 0], p[:, 1]
        else:
            ax = np.argmax(np.abs(n), axis=1)
            a = np.where(ax == 0, p[:, 1], p[:, 0])
            b = np.where(ax == 2, p[:, 1], p[:, 2])
        s = material.metres_per_texture
        return np.stack([(a / s + 0.5) * tw, (b / s + 0.5) * th], 1)
    if kind == "cylinder" and material.uv_mode == "metric":
        r, s = size[0], material.metres_per_texture
        cap = np.abs(n[:, 2]) > 0.5
        a = np.where(cap, p[:, 0], np.arctan2(p[:, 1], p[:, 0]) * r)
        b = np.where(cap, p[:, 1], p[:, 2])
        return np.stack([(a / s + 0.5) * tw, (b / s + 0.5) * th], 1)
    if kind == "box":
        ax = np.argmax(np.abs(n), axis=1)
        sign = n[np.arange(n.shape[0]), ax] > 0
        face = 2 * ax + (~sign)  # +x 0, -x 1, +y 2, -y 3, +z 4, -z 5
        ia = np.where(ax == 0, 1, 0)
        ib = np.where(ax == 2, 1, 2)
        rows = np.arange(p.shape[0])
        a = 0.5 * (p[rows, ia] / size[ia] + 1.0)
        b = 0.5 * (p[rows, ib] / size[ib] + 1.0)
        col = face % 3
        row = face // 3
        return np.stack([(col + np.clip(a, 0, 1)) * (tw / 3.0), (row + np.clip(1 - b, 0, 1)) * (th / 2.0)], 1)
    if kind == "sphere":
        r = size[0]
        u = np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi) + 0.5
        v = np.arccos(np.clip(p[:, 2] / r, -1, 1)) / np.pi
        return np.stack([u * tw, v * th], 1)
    if kind in ("cylinder", "capsule"):
        r, h = size[0], size[1]
        u = np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi) + 0.5
        if kind == "capsule":
            v = 1.0 - (p[:, 2] + h + r) / (2 * (h + r))
            return np.stack([u * tw, v * th], 1)
        v = 1.0 - 0.5 * (p[:, 2] / h + 1.0)
        uv = np.stack([u * tw, np.clip(v, 0, 1) * (0.75 * th)], 1)
        cap = np.abs(n[:, 2]) > 0.5
        if np.any(cap):
            # caps: discs in the lowest quarter of the texture, top cap left, bottom cap right
            side = th / 4.0
            x = 0.5 * (p[cap, 0] / r + 1.0) * side
            y = 0.5 * (p[cap, 1] / r + 1.0) * side
            x = x + np.where(n[cap, 2] > 0, 0.0, side)
            uv[cap] = np.stack([x, 0.75 * th + y], 1)
        return uv
    raise ValueError(f"unknown primitive kind {kind!r}")


def texels_per_metre(kind: str, size: np.ndarray, material: Material) -> float:
    """Rough texture density on a primitive's surface (for choosing the mip-map level)."""
    th, tw = material.texture.shape[:2]
    if kind == "plane" or material.uv_mode == "metric":
        return tw / material.metres_per_texture
    if kind == "box":
        return (tw / 3.0) / (2.0 * float(np.sqrt(np.mean(np.sort(size)[1:] ** 2))))
    if kind in ("cylinder", "sphere"):
        return tw / (2.0 * np.pi * size[0])
    if kind == "capsule":
        return th / (2.0 * (size[0] + size[1]))
    return 1.0


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping texture lookup; uv (n, 2) in texels -> (n, 3) float32."""
    if uv.shape[0] == 0:
        return np.zeros((0, 3), np.float32)
    n = uv.shape[0]
    cols = 1024
    rows = -(-n // cols)
    maps = np.zeros((2, rows * cols), np.float32)
    maps[0, :n] = uv[:, 0]
    maps[1, :n] = uv[:, 1]
    out = cv2.remap(texture, maps[0].reshape(rows, cols), maps[1].reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:n]


# ----------------------------------------------------------------------------- renderer

@dataclasses.dataclass(frozen=True)
class Lighting:
    """Lambert + ambient. Directions point from the surface towards the light, world frame."""

    ambient: float = 0.38
    key_dir_w: tuple[float, float, float] = (-0.35, 0.45, 1.0)
    key: float = 0.62
    fill_dir_w: tuple[float, float, float] = (0.6, -0.5, 0.4)
    fill: float = 0.18


@dataclasses.dataclass
class Buffers:
    """What a render produces. ``depth`` [m] along the optical axis, inf = nothing hit."""

    depth: np.ndarray  # (H, W) float64
    prim: np.ndarray  # (H, W) int16, index into the primitive list, -1 = none
    rgb: np.ndarray  # (H, W, 3) float32 in [0, 1] (linear-ish display values)
    cos: np.ndarray  # (H, W) float32, |n . view| at the hit (0 = grazing), 1 where no hit
    amodal: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # owner -> (H, W) bool

    def rgb_u8(self) -> np.ndarray:
        """The colour buffer as (H, W, 3) uint8 RGB."""
        return np.clip(self.rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def copy(self) -> Buffers:
        return Buffers(self.depth.copy(), self.prim.copy(), self.rgb.copy(), self.cos.copy(),
                       {k: v.copy() for k, v in self.amodal.items()})


class RayCaster:
    """Renders lists of primitives for a pinhole camera ``K`` of ``width`` x ``height`` pixels."""

    def __init__(self, K: np.ndarray, width: int, height: int, lighting: Lighting = Lighting(),
                 background_rgb=(0.0, 0.0, 0.0), cull: bool = True):
        self.K = np.asarray(K, dtype=np.float64)
        self.cull = cull  # False: every primitive tests every pixel (for checking the culling)
        self.width = int(width)
        self.height = int(height)
        self.lighting = lighting
        self.background_rgb = np.asarray(background_rgb, np.float32)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        u = (np.arange(self.width) - cx) / fx
        v = (np.arange(self.height) - cy) / fy
        self.dirs = np.empty((self.height, self.width, 3))
        self.dirs[..., 0] = u[None, :]
        self.dirs[..., 1] = v[:, None]
        self.dirs[..., 2] = 1.0

    def empty(self) -> Buffers:
        H, W = self.height, self.width
        rgb = np.empty((H, W, 3), np.float32)
        rgb[:] = self.background_rgb
        return Buffers(np.full((H, W), np.inf), np.full((H, W), -1, np.int16), rgb,
                       np.ones((H, W), np.float32))

    def screen_rect(self, prim: Primitive, T_cp: np.ndarray) -> tuple[int, int, int, int] | None:
        """(u0, u1, v0, v1) half-open pixel rectangle that contains the primitive, None if none."""
        he = prim.local_half_extents()
        if he is None or not self.cull:
            return 0, self.width, 0, self.height
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * he
        pc = corners @ T_cp[:3, :3].T + T_cp[:3, 3]
        z = pc[:, 2]
        if np.all(z <= _NEAR):
            return None
        if np.any(z <= _NEAR):
            # clip the box at the near plane: its corners in front plus where its edges cross
            front = z > _NEAR
            a, b = _BOX_EDGES[:, 0], _BOX_EDGES[:, 1]
            cross = front[a] != front[b]
            s = (_NEAR - z[a[cross]]) / (z[b[cross]] - z[a[cross]])
            pts = pc[a[cross]] + s[:, None] * (pc[b[cross]] - pc[a[cross]])
            pc = np.concatenate([pc[front], pts])
            pc[:, 2] = np.maximum(pc[:, 2], _NEAR)
            z = pc[:, 2]
        uv = pc[:, :2] / z[:, None]
        us = uv[:, 0] * self.K[0, 0] + self.K[0, 2]
        vs = uv[:, 1] * self.K[1, 1] + self.K[1, 2]
        u0 = max(0, int(np.floor(us.min())))
        u1 = min(self.width, int(np.ceil(us.max())) + 1)
        v0 = max(0, int(np.floor(vs.min())))
        v1 = min(self.height, int(np.ceil(vs.max())) + 1)
        if u0 >= u1 or v0 >= v1:
            return None
        return u0, u1, v0, v1

    def render(self, prims: Sequence[Primitive], T_cw: np.ndarray, materials: dict[str, Material],
               indices: Iterable[int] | None = None, base: Buffers | None = None,
               amodal_owners: Iterable[str] = ()) -> Buffers:
        """Render ``prims[i] for i in indices`` (all by default) on top of ``base`` (copied).

        The id buffer holds the index into ``prims``. ``amodal_owners``: owners whose unoccluded
        silhouette (every pixel any of their primitives covers, whatever is in front) is wanted.
        """
        buf = self.empty() if base is None else base.copy()
        amodal_owners = set(amodal_owners)
        for owner in amodal_owners:
            buf.amodal[owner] = np.zeros((self.height, self.width), bool)
        L = self.lighting
        R_cw = T_cw[:3, :3]
        key_c = R_cw @ _unit(L.key_dir_w)
        fill_c = R_cw @ _unit(L.fill_dir_w)
        for i in range(len(prims)) if indices is None else indices:
            prim = prims[i]
            T_cp = T_cw @ prim.T_wp
            rect = self.screen_rect(prim, T_cp)
            if rect is None:
                continue
            u0, u1, v0, v1 = rect
            R = T_cp[:3, :3]
            o = -R.T @ T_cp[:3, 3]
            d_c = self.dirs[v0:v1, u0:u1].reshape(-1, 3)
            d = np.einsum("ij,jk->ik", d_c, R)  # not '@': multi-threaded BLAS is slow on tiny inner dims
            t = intersect_local(prim.kind, prim.size, o, d).reshape(v1 - v0, u1 - u0)
            if prim.owner in amodal_owners:
                buf.amodal[prim.owner][v0:v1, u0:u1] |= np.isfinite(t)
            zview = buf.depth[v0:v1, u0:u1]
            win = t < zview
            if not win.any():
                continue
            flat = win.reshape(-1)
            tw = t[win]
            zview[win] = tw
            buf.prim[v0:v1, u0:u1][win] = i
            p = o + tw[:, None] * d[flat]
            n_l = local_normals(prim.kind, prim.size, p)
            n_c = np.einsum("ij,kj->ik", n_l, R)
            dc = d_c[flat]
            ndv = np.einsum("ij,ij->i", n_c, dc) / np.sqrt(np.einsum("ij,ij->i", dc, dc))
            flip = ndv > 0  # two-sided (planes seen from behind)
            n_c[flip] *= -1.0
            mat = materials[prim.material]
            if mat.texture.shape[0] > 1:
                uv = local_uv(prim.kind, prim.size, p, n_l, mat)
                if prim.uv_offset != (0.0, 0.0):
                    uv = uv + np.array(prim.uv_offset) * [mat.texture.shape[1], mat.texture.shape[0]]
                # mip-map level from texels per pixel at the primitive's depth (against aliasing);
                # planes: per pixel band of depth would be exact, the median depth is enough
                z_ref = float(np.median(tw)) if prim.kind == "plane" else max(T_cp[2, 3], 0.05)
                ratio = texels_per_metre(prim.kind, prim.size, mat) * z_ref / self.K[0, 0]
                lev = int(np.clip(np.floor(np.log2(max(ratio, 1e-6)) + 0.25), 0, 6))
                tex = mat.level(lev)
                if lev:
                    uv = uv * np.array([tex.shape[1] / mat.texture.shape[1], tex.shape[0] / mat.texture.shape[0]])
                albedo = sample_texture(tex, uv)
            else:
                albedo = np.broadcast_to(mat.texture[0, 0], (tw.shape[0], 3))
            shade = (L.ambient + L.key * np.maximum(np.einsum("ij,j->i", n_c, key_c), 0.0)
                     + L.fill * np.maximum(np.einsum("ij,j->i", n_c, fill_c), 0.0))
            buf.rgb[v0:v1, u0:u1][win] = albedo * shade[:, None].astype(np.float32)
            buf.cos[v0:v1, u0:u1][win] = np.abs(ndv).astype(np.float32)
        return buf


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def camera_T_cw(T_wc: np.ndarray) -> np.ndarray:
    return invert(T_wc)
