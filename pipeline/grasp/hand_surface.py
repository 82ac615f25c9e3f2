"""The human hand's UGCS map, from 21 keypoints (a capsule surface model) or from a mesh.

Keypoints are in MediaPipe / MANO / HaMeR order (``pipeline.synth.hand`` lists the names):
0 wrist, 1-4 thumb (CMC, MCP, IP, tip), 5-8 index (MCP, PIP, DIP, tip), 9-12 middle,
13-16 ring, 17-20 pinky. A tip keypoint is the end of the finger's skin.

How a hand becomes a map, step by step (all vectorised over frames):

1. **Surface.** From keypoints: every finger segment is a capsule of a typical adult radius
   (scaled by the hand's size ‖kp9 - kp0‖ / 95 mm) sampled on rings around the bone; the distal
   capsule ends one radius short of the tip keypoint and is closed by a cap that reaches it; the
   palm is a sheet spanning wrist and knuckles, one palm half-thickness on its palmar side, plus a
   thenar capsule (wrist -> thumb CMC). Each point has an outward normal and a part label. From a
   mesh (MANO's 778 vertices): the vertices are the points; each takes the part of its nearest
   bone and the normal pointing away from it.
2. **Contact.** A pinching hand holds an object between its thumb and index fingertip pads.
   Each fingertip ends in a half sphere of the last phalanx's radius ``r`` (the distal capsule's
   end: the tip keypoint is the end of the skin), centred ``S = tip - r u`` (``u`` along the last
   phalanx, from its proximal joint to the tip). An object held between the two tips touches both
   spheres on the line joining their centres: contacts ``S_t + r_t y`` and ``S_i - r_i y``, ``y``
   from ``S_t`` to ``S_i``; ``aperture a = ‖S_i - S_t‖ - r_t - r_i`` is the width of what the hand
   holds. The tip keypoints themselves lie about a radius beyond the contacts along each finger
   (a tip-to-tip rule puts the pinch several millimetres too deep). (Closest points of the two
   whole distal capsules were tried first: a thumb whose last phalanx points away from the index
   finger puts that "contact" at the thumb's IP joint, 2 to 3 cm from where the object is held.)
3. **Sphere frame {s}** (``ugcs`` module): origin ``c`` = midpoint of the contacts, ``y_s`` thumb
   -> index contact, ``x_s`` from the back of the hand (mean of wrist and the four knuckles)
   towards ``c``, made orthogonal to ``y_s``.
4. **Canonical configuration.** The hand is re-opened (for the labels only) to hold the canonical
   sphere of radius ``R`` = :data:`~pipeline.grasp.ugcs.CANONICAL_RADIUS`: every thumb point moves
   by ``-(R - a/2) y_s``, every finger point by ``+(R - a/2) y_s``, the palm stays. Then the
   contacts lie at ``c ± R y_s``, exactly where the Fetch pads touch its canonical sphere.
5. **Interior + coordinates.** A point is on the interior surface when, in the canonical
   configuration, its normal faces the sphere centre (``n · (c - p') / ‖c - p'‖ ≥ cos θ_face``)
   and it is the first surface seen from ``c`` in its direction (a middle finger behind the
   index finger is hidden: the sphere could not touch it); its (λ, φ) are the spherical
   coordinates of ``p' - c`` in {s}. The map keeps the points at their
   *observed* positions, with the canonical coordinates attached.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from .ugcs import CANONICAL_RADIUS, INDEX, MIDDLE, PALM, PINKY, RING, THUMB, UGCSMap, sphere_coords

_REF_HAND_LENGTH = 0.095  # [m] wrist -> middle MCP of the reference hand the radii belong to
_FINGERS = ((THUMB, (1, 2, 3, 4)), (INDEX, (5, 6, 7, 8)), (MIDDLE, (9, 10, 11, 12)),
            (RING, (13, 14, 15, 16)), (PINKY, (17, 18, 19, 20)))
# capsule radii of the three segments of each finger [m] (adult, about the 50th percentile)
_RADII = {THUMB: (0.0120, 0.0100, 0.0090), INDEX: (0.0095, 0.0085, 0.0078),
          MIDDLE: (0.0100, 0.0090, 0.0082), RING: (0.0095, 0.0085, 0.0076),
          PINKY: (0.0085, 0.0076, 0.0068)}
_BACK_OF_HAND = (0, 5, 9, 13, 17)


@dataclasses.dataclass(frozen=True)
class HandSurfaceConfig:
    n_along: int = 4  # rings per finger segment
    n_around: int = 8  # points per ring
    palm_grid: tuple[int, int] = (4, 5)  # (wrist -> knuckles, across the knuckles)
    palm_half_thickness: float = 0.012  # [m] bone plane -> palmar skin (reference hand)
    thenar_radius: float = 0.016  # [m]
    facing_deg: float = 60.0  # [deg] a point is interior when its normal is within this of c
    visibility_cell_deg: float = 6.0  # [deg] cell of the "first surface seen from c" test; 0 = off
    visibility_depth: float = 0.006  # [m] a point this much behind the nearest one of its cell is hidden
    canonical_radius: float = CANONICAL_RADIUS  # [m]
    # add the two fingertip pad contacts as map points (part thumb / index, normal along the
    # closing direction, depth 0): where the hand actually touches what it holds; their (λ, φ) are
    # exactly those of the two pad centres
    contact_points: bool = True

    def __post_init__(self):
        if self.n_along < 2 or self.n_around < 3:
            raise InputError("HandSurfaceConfig: need n_along >= 2 and n_around >= 3")
        if not 0.0 < self.facing_deg < 180.0:
            raise InputError(f"HandSurfaceConfig.facing_deg must be in (0, 180), got {self.facing_deg}")


@dataclasses.dataclass(frozen=True)
class HandMap:
    """The UGCS map of F hands and what was derived on the way.

    ``map``: points (F, N, 3) in the input frame (camera), coords (F, N, 2), part (N,) or
    (F, N), mask (F, N). ``T_xs`` (F, 4, 4): the sphere frame {s} in the input frame {x};
    ``aperture`` (F,) [m]; ``contact_thumb`` / ``contact_index`` (F, 3); ``ok`` (F,) bool: the
    frame could be built (finite keypoints, thumb and index apart from the palm); ``reason`` (F,).
    """

    map: UGCSMap
    T_xs: np.ndarray
    aperture: np.ndarray
    contact_thumb: np.ndarray
    contact_index: np.ndarray
    ok: np.ndarray
    reason: np.ndarray
    bone: np.ndarray | None = None  # (F, N, 3): each point's bone point (point - depth * normal)
    depth: np.ndarray | None = None  # (F, N) [m]: skin point -> bone (the local finger radius)
    anchor: np.ndarray | None = None  # (N,) bool: the point is one of the two pad contacts


def _unit(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps)


def palmar_normal(kp: np.ndarray, side: np.ndarray) -> np.ndarray:
    """Unit normal (F, 3) of the palm pointing out of its palmar side.

    ``n = (kp5 - kp0) × (kp17 - kp0)`` points palmar for a right hand and dorsal for a left hand;
    where the side is unknown ('') the sign that puts the curled middle/ring/pinky tips on the
    palmar side is taken.
    """
    n = _unit(np.cross(kp[:, 5] - kp[:, 0], kp[:, 17] - kp[:, 0]))
    sign = np.where(side == "left", -1.0, 1.0)
    unknown = (side != "left") & (side != "right")
    if np.any(unknown):
        centre = kp[:, list(_BACK_OF_HAND)].mean(axis=1)
        curl = np.einsum("fki,fi->f", kp[:, [12, 16, 20]] - centre[:, None], n)
        sign = np.where(unknown, np.where(curl >= 0, 1.0, -1.0), sign)
    return n * sign[:, None]


def _ring_frames(a: np.ndarray, b: np.ndarray, ref: np.ndarray):
    e1 = _unit(b - a)
    e2 = ref - np.einsum("fi,fi->f", ref, e1)[:, None] * e1
    bad = np.linalg.norm(e2, axis=-1) < 1e-6
    if np.any(bad):  # bone parallel to the palm normal: any perpendicular will do
        alt = np.cross(e1, np.array([1.0, 0.0, 0.0]))
        alt = np.where(np.linalg.norm(alt, axis=-1, keepdims=True) < 1e-6, np.cross(e1, [0.0, 1.0, 0.0]), alt)
        e2 = np.where(bad[:, None], alt, e2)
    e2 = _unit(e2)
    return e1, e2, np.cross(e1, e2)


def _side_array(side, F: int) -> np.ndarray:
    s = np.asarray(side if side is not None else "", dtype=str)
    if s.ndim == 0:
        s = np.full(F, str(s))
    if s.shape != (F,):
        raise InputError(f"side: expected a string or shape ({F},), got {s.shape}")
    return s


def _check_keypoints(keypoints) -> np.ndarray:
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim == 2:
        kp = kp[None]
    if kp.ndim != 3 or kp.shape[1:] != (21, 3):
        raise InputError(f"hand keypoints: expected shape (F, 21, 3) [m], got {kp.shape}")
    return kp


def _keypoint_surface(kp: np.ndarray, n_p: np.ndarray, scale: np.ndarray, cfg: HandSurfaceConfig):
    """Points, normals (F, N, 3), part (N,) and depth (F, N) of the capsule surface model.

    ``depth``: how far below the skin point its bone (capsule axis, palm plane) lies along the
    normal, i.e. the local radius: ``point - depth * normal`` is the bone point.
    """
    F = kp.shape[0]
    pts, nrm, part, dep = [], [], [], []
    alpha = np.linspace(0.0, 2.0 * np.pi, cfg.n_around, endpoint=False)
    ca, sa = np.cos(alpha), np.sin(alpha)
    ts = np.linspace(0.0, 1.0, cfg.n_along)
    for label, idx in _FINGERS:
        for k in range(3):
            a, b = kp[:, idx[k]], kp[:, idx[k + 1]]
            r = _RADII[label][k] * scale  # (F,)
            e1, e2, e3 = _ring_frames(a, b, n_p)
            if k == 2:  # distal: the skin ends at the tip keypoint
                L = np.linalg.norm(b - a, axis=-1)
                b = a + e1 * np.maximum(L - r, 0.25 * L)[:, None]
            radial = ca[None, :, None] * e2[:, None] + sa[None, :, None] * e3[:, None]  # (F, A, 3)
            centre = a[:, None] + ts[None, :, None] * (b - a)[:, None]  # (F, T, 3)
            p = centre[:, :, None] + r[:, None, None, None] * radial[:, None]  # (F, T, A, 3)
            pts.append(p.reshape(F, -1, 3))
            nrm.append(np.broadcast_to(radial[:, None], p.shape).reshape(F, -1, 3))
            part += [label] * (p.shape[1] * p.shape[2])
            dep.append(np.repeat(r[:, None], p.shape[1] * p.shape[2], axis=1))
            if k == 2:  # cap: two rings and the tip
                for beta in (np.pi / 6.0, np.pi / 3.0):
                    d = np.cos(beta) * radial + np.sin(beta) * e1[:, None]
                    pts.append(b[:, None] + r[:, None, None] * d)
                    nrm.append(d)
                    part += [label] * cfg.n_around
                    dep.append(np.repeat(r[:, None], cfg.n_around, axis=1))
                pts.append((b + r[:, None] * e1)[:, None])
                nrm.append(e1[:, None])
                part.append(label)
                dep.append(r[:, None])
    # palm sheet: wrist -> knuckle line, across the knuckles, on the palmar side
    nu, nv = cfg.palm_grid
    u = np.linspace(0.2, 1.0, nu)
    v = np.linspace(0.0, 1.0, nv)
    knuckles = kp[:, [5, 9, 13, 17]]  # (F, 4, 3)
    pos = v * 3.0
    i0 = np.minimum(np.floor(pos).astype(int), 2)
    fr = pos - i0
    q = knuckles[:, i0] * (1 - fr)[None, :, None] + knuckles[:, i0 + 1] * fr[None, :, None]  # (F, nv, 3)
    lateral = _unit(kp[:, 5] - kp[:, 17])
    wrist = kp[:, 0][:, None] + (0.5 - v)[None, :, None] * (0.045 * scale)[:, None, None] * lateral[:, None]
    sheet = (1 - u)[None, :, None, None] * wrist[:, None] + u[None, :, None, None] * q[:, None]  # (F, nu, nv, 3)
    sheet = sheet + (cfg.palm_half_thickness * scale)[:, None, None, None] * n_p[:, None, None]
    pts.append(sheet.reshape(F, -1, 3))
    nrm.append(np.broadcast_to(n_p[:, None], (F, nu * nv, 3)))
    part += [PALM] * (nu * nv)
    dep.append(np.repeat((cfg.palm_half_thickness * scale)[:, None], nu * nv, axis=1))
    # thenar: wrist -> thumb CMC
    a, b = kp[:, 0], kp[:, 1]
    e1, e2, e3 = _ring_frames(a, b, n_p)
    radial = ca[None, :, None] * e2[:, None] + sa[None, :, None] * e3[:, None]
    centre = a[:, None] + ts[None, :, None] * (b - a)[:, None]
    p = centre[:, :, None] + (cfg.thenar_radius * scale)[:, None, None, None] * radial[:, None]
    pts.append(p.reshape(F, -1, 3))
    nrm.append(np.broadcast_to(radial[:, None], p.shape).reshape(F, -1, 3))
    part += [PALM] * (p.shape[1] * p.shape[2])
    dep.append(np.repeat((cfg.thenar_radius * scale)[:, None], p.shape[1] * p.shape[2], axis=1))
    return (np.concatenate(pts, axis=1), np.concatenate(nrm, axis=1), np.asarray(part, dtype=np.int64),
            np.concatenate(dep, axis=1))


def _bones():
    """(a, b, part, distal) of every bone used to label mesh vertices."""
    out = [(0, 1, PALM, False)] + [(0, m, PALM, False) for m in (5, 9, 13, 17)]
    for label, idx in _FINGERS:
        for k in range(3):
            out.append((idx[k], idx[k + 1], label, k == 2))
    return out


def _mesh_surface(kp: np.ndarray, vertices: np.ndarray):
    """Normals (F, V, 3), part (F, V), distal flag (F, V) and depth (F, V) of mesh vertices by
    nearest bone (depth: the vertex's distance from that bone, the local radius)."""
    bones = _bones()
    A = kp[:, [b[0] for b in bones]]  # (F, B, 3)
    B = kp[:, [b[1] for b in bones]]
    AB = B - A
    t = np.einsum("fvbi,fbi->fvb", vertices[:, :, None] - A[:, None], AB) / np.maximum(
        np.einsum("fbi,fbi->fb", AB, AB), 1e-12)[:, None]
    t = np.clip(t, 0.0, 1.0)
    closest = A[:, None] + t[..., None] * AB[:, None]  # (F, V, B, 3)
    dist = np.linalg.norm(vertices[:, :, None] - closest, axis=-1)
    j = np.argmin(dist, axis=-1)  # (F, V)
    c = np.take_along_axis(closest, j[..., None, None].repeat(3, -1), axis=2)[:, :, 0]
    normals = _unit(vertices - c)
    parts = np.array([b[2] for b in bones])[j]
    distal = np.array([b[3] for b in bones])[j]
    depth = np.take_along_axis(dist, j[..., None], axis=2)[..., 0]
    return normals, parts, distal, depth


def _first_surface(coords: np.ndarray, radius: np.ndarray, mask: np.ndarray, cfg: HandSurfaceConfig) -> np.ndarray:
    """(F, N) bool: the point is among the first surface seen from the sphere centre.

    Directions are binned into cells of ``visibility_cell_deg`` in latitude and longitude; in each
    cell only points within ``visibility_depth`` of the cell's nearest (canonical) point count:
    the sphere touches the first surface along a ray, not a finger hidden behind another.
    """
    F, N = mask.shape
    n_lat = max(round(180.0 / cfg.visibility_cell_deg), 1)
    n_lon = max(round(360.0 / cfg.visibility_cell_deg), 1)
    c = np.nan_to_num(coords, nan=0.0)
    cell = (np.minimum((c[..., 0] * n_lat).astype(np.int64), n_lat - 1) * n_lon
            + np.minimum((c[..., 1] * n_lon).astype(np.int64), n_lon - 1))
    flat = (np.arange(F)[:, None] * (n_lat * n_lon) + cell).ravel()
    r = np.where(mask, radius, np.inf).ravel()
    best = np.full(F * n_lat * n_lon, np.inf)
    np.minimum.at(best, flat, r)
    return (r <= best[flat] + cfg.visibility_depth).reshape(F, N)


def hand_map(keypoints, side=None, vertices=None, config: HandSurfaceConfig = HandSurfaceConfig()) -> HandMap:
    """The UGCS map of F hands (see the module docstring).

    ``keypoints`` (F, 21, 3) or (21, 3) [m]; ``side`` 'right' / 'left' / '' (unknown) or (F,);
    ``vertices`` (F, V, 3) an optional mesh in the same frame (then its vertices are the points).
    Frames with non-finite keypoints come back with ``ok`` False and a reason; their arrays are
    NaN.
    """
    kp = _check_keypoints(keypoints)
    F = kp.shape[0]
    side = _side_array(side, F)
    ok = np.all(np.isfinite(kp), axis=(1, 2))
    reason = np.where(ok, "", "no hand (keypoints missing)").astype(object)
    kp = np.where(ok[:, None, None], kp, 0.0)
    if vertices is not None:
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.ndim == 2:
            vertices = vertices[None]
        if vertices.ndim != 3 or vertices.shape[0] != F or vertices.shape[2] != 3:
            raise InputError(f"hand vertices: expected shape ({F}, V, 3), got {vertices.shape}")
        vok = np.all(np.isfinite(vertices), axis=(1, 2))
        vertices = np.where(vok[:, None, None], vertices, 0.0)
        bad_v = ok & ~vok
        reason[bad_v] = "no hand (mesh vertices missing)"
        ok = ok & vok
    length = np.linalg.norm(kp[:, 9] - kp[:, 0], axis=-1)
    scale = np.clip(length / _REF_HAND_LENGTH, 0.6, 1.6)
    tiny = ok & (length < 0.03)
    reason[tiny] = "hand too small (wrist to middle knuckle < 30 mm)"
    ok = ok & ~tiny
    n_p = palmar_normal(kp, side)

    if vertices is None:
        pts, nrm, part, depth = _keypoint_surface(kp, n_p, scale, config)
        part_f = np.broadcast_to(part, pts.shape[:2])
    else:
        pts = vertices
        nrm, part_f, _, depth = _mesh_surface(kp, vertices)
        part = part_f
    # contacts: where the two fingertip end spheres face each other (module docstring, step 2)
    r_t = _RADII[THUMB][2] * scale
    r_i = _RADII[INDEX][2] * scale
    S_t = kp[:, 4] - r_t[:, None] * _unit(kp[:, 4] - kp[:, 3])
    S_i = kp[:, 8] - r_i[:, None] * _unit(kp[:, 8] - kp[:, 7])
    d = S_i - S_t
    tip_dist = np.linalg.norm(d, axis=-1)
    close = ok & (tip_dist < 1e-3)
    reason[close] = "degenerate hand (thumb and index tips coincide)"
    ok = ok & ~close
    y = _unit(d)
    c_t = S_t + r_t[:, None] * y
    c_i = S_i - r_i[:, None] * y
    anchor = np.zeros(pts.shape[1], dtype=bool)
    if config.contact_points:
        pts = np.concatenate([pts, c_t[:, None], c_i[:, None]], axis=1)
        nrm = np.concatenate([nrm, y[:, None], -y[:, None]], axis=1)
        depth = np.concatenate([depth, np.zeros((F, 2))], axis=1)
        extra = np.array([THUMB, INDEX])
        part = np.concatenate([part, extra]) if part.ndim == 1 else np.concatenate([part, np.broadcast_to(extra, (F, 2))], axis=1)
        part_f = np.broadcast_to(part, pts.shape[:2])
        anchor = np.concatenate([anchor, [True, True]])
    aperture = tip_dist - r_t - r_i
    c = 0.5 * (c_t + c_i)
    back = kp[:, list(_BACK_OF_HAND)].mean(axis=1)
    x = c - back
    x = x - np.einsum("fi,fi->f", x, y)[:, None] * y
    flat_x = ok & (np.linalg.norm(x, axis=-1) < 1e-3 * scale)
    reason[flat_x] = "degenerate hand (pinch point on the thumb-index line of the palm)"
    ok = ok & ~flat_x
    x = _unit(x)
    z = np.cross(x, y)
    R_xs = np.stack([x, y, z], axis=-1)
    T_xs = np.zeros((F, 4, 4))
    T_xs[:, :3, :3] = R_xs
    T_xs[:, :3, 3] = c
    T_xs[:, 3, 3] = 1.0

    # canonical configuration: thumb and fingers apart until the contacts are 2R apart
    R = config.canonical_radius
    sigma = np.where(part_f == THUMB, -1.0, np.where(part_f == PALM, 0.0, 1.0))
    shift = (R - 0.5 * np.maximum(aperture, 0.0))[:, None] * sigma
    p_canon = pts + shift[..., None] * y[:, None]
    to_c = c[:, None] - p_canon
    facing = np.einsum("fni,fni->fn", nrm, _unit(to_c)) >= np.cos(np.radians(config.facing_deg))
    rel_s = np.einsum("fni,fij->fnj", p_canon - c[:, None], R_xs)
    coords = sphere_coords(rel_s)
    mask = facing & ok[:, None] & np.all(np.isfinite(coords), axis=-1)
    if config.visibility_cell_deg > 0:
        # the pad contacts neither hide nor are hidden (they sit exactly on a cell boundary, λ = ½)
        seen = _first_surface(coords, np.linalg.norm(rel_s, axis=-1), mask & ~anchor[None], config)
        mask &= seen | anchor[None]

    nan = ~ok
    bone = np.where(nan[:, None, None], np.nan, pts - depth[..., None] * nrm)
    depth = np.where(nan[:, None], np.nan, depth)
    pts = np.where(nan[:, None, None], np.nan, pts)
    coords = np.where(nan[:, None, None], np.nan, coords)
    T_xs[nan] = np.nan
    aperture = np.where(ok, aperture, np.nan)
    c_t = np.where(ok[:, None], c_t, np.nan)
    c_i = np.where(ok[:, None], c_i, np.nan)
    return HandMap(UGCSMap(pts, coords, part, mask), T_xs, aperture, c_t, c_i, ok, reason, bone, depth, anchor)
