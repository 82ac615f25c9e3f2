"""A rigid 3D model of a segmented object, tracked through RGB-D frames (for :mod:`.classical`).

The model is the object's masked depth points (and their normals) of the frame where it was
segmented, back-projected with K, in that frame's camera coordinates; ``T`` [4x4] moves it into
the current frame's camera coordinates. Each frame:

1. **Flow prior.** Dense optical flow pairs pixels of the current frame with pixels of the last
   mask; lifted to 3D by both frames' depth, they give the frame-to-frame rigid motion
   (RANSAC + Kabsch, :func:`flow_motion`).
2. **ICP.** Projective point-to-plane ICP of the model against the current depth
   (:func:`icp`), robust (Huber), damped towards the flow prior so that directions the
   geometry leaves free (a flat plate sliding in its plane) stay where the flow put them;
   pixels of occluders (the hand, other objects) give no correspondences.
3. **Render.** The moved model's z-buffer (:func:`render`); a model pixel is the object where
   the sensor sees the model's depth (within a tolerance), and occluded where it sees something
   nearer (the hand in front): the prior mask is never eroded by a frame's occlusion, and
   comes back whole when the occluder leaves.

Points are float64 metres in the camera optical frame (x right, y down, z forward).
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np


@dataclasses.dataclass
class RigidModel:
    """``X`` (N, 3) model points and ``n`` (N, 3) unit normals (towards the camera that saw them)
    in the model frame; ``T`` (4, 4) the model frame in the current camera frame; ``ref_z`` [m]
    the median depth the model was seen at (its point spacing is about one pixel there)."""

    X: np.ndarray
    n: np.ndarray
    T: np.ndarray
    ref_z: float
    T_prev: np.ndarray | None = None  # the pose one frame before
    lab: np.ndarray | None = None  # (N, 3) float32 CIE Lab colour of each point where it was seen
    lab_sample: np.ndarray | None = None  # a few hundred of ``lab``, for colour tests (classical._model_colours)
    occluder_lab: np.ndarray | None = None  # (S, 3) Lab samples of what was seen in front of the model lately
    last_mask: tuple | None = None  # (T, rendered visible mask, final mask) [full frame] of the last segmentation
    front: np.ndarray | None = None  # (H, W) bool: the pixels seen in front of the model in the last frame
    frac_ref: float = 1.0  # running mean of ICP's matched fraction (1 before the first)
    inlier_frac: float = 1.0  # of the last ICP: the visible model points with a correspondence
    rms: float = 0.0  # [m] of the last ICP's inliers

    @property
    def X_mid(self) -> np.ndarray:
        """The model's median point, in the model frame."""
        return np.median(self.X, axis=0)

    @property
    def centre(self) -> np.ndarray:
        return self.T[:3, :3] @ self.X_mid + self.T[:3, 3]


class PointMap:
    """A frame's depth back-projected once: ``P`` (H, W, 3) [m], ``valid`` (H, W)."""

    def __init__(self, depth_m: np.ndarray, K: np.ndarray):
        H, W = depth_m.shape
        self.K = K
        self.shape = (H, W)
        z = depth_m.astype(np.float64)
        xn = (np.arange(W) - K[0, 2]) / K[0, 0]
        yn = (np.arange(H) - K[1, 2]) / K[1, 1]
        self.P = np.stack([xn[None, :] * z, yn[:, None] * z, z], axis=-1)
        self.valid = z > 0
        self.z = z

    def normals_at(self, ys: np.ndarray, xs: np.ndarray, max_jump: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) unit normals (towards the camera) from central differences, and an ok flag."""
        H, W = self.shape
        xl, xr = np.clip(xs - 1, 0, W - 1), np.clip(xs + 1, 0, W - 1)
        yu, yd = np.clip(ys - 1, 0, H - 1), np.clip(ys + 1, 0, H - 1)
        dx = self.P[ys, xr] - self.P[ys, xl]
        dy = self.P[yd, xs] - self.P[yu, xs]
        nrm = np.cross(dx, dy)
        ln = np.linalg.norm(nrm, axis=1)
        ok = (self.valid[ys, xl] & self.valid[ys, xr] & self.valid[yu, xs] & self.valid[yd, xs]
              & (np.abs(dx[:, 2]) < max_jump) & (np.abs(dy[:, 2]) < max_jump) & (ln > 1e-12))
        nrm = nrm / np.maximum(ln, 1e-12)[:, None]
        P = self.P[ys, xs]
        flip = np.einsum("ij,ij->i", nrm, P) > 0
        nrm[flip] *= -1
        return nrm, ok


def to_lab(rgb: np.ndarray) -> np.ndarray:
    """uint8 RGB -> float32 CIE Lab (L in [0, 100])."""
    return cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)


def build_model(mask: np.ndarray, pm: PointMap, rgb: np.ndarray | None = None, max_points: int = 20000,
                seed: int = 0) -> RigidModel | None:
    """The model from a mask's valid-depth pixels (None with fewer than 50), with their colours."""
    ys, xs = np.nonzero(mask & pm.valid)
    if len(xs) < 50:
        return None
    nrm, ok = pm.normals_at(ys, xs)
    ys, xs, nrm = ys[ok], xs[ok], nrm[ok]
    if len(xs) < 50:
        return None
    if len(xs) > max_points:
        sel = np.random.default_rng(seed).choice(len(xs), max_points, replace=False)
        ys, xs, nrm = ys[sel], xs[sel], nrm[sel]
    X = pm.P[ys, xs]
    lab = to_lab(rgb[ys, xs][None])[0] if rgb is not None else None
    return RigidModel(X, nrm, np.eye(4), float(np.median(X[:, 2])), lab=lab)


def _project(P: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = np.maximum(P[:, 2], 1e-6)
    return P[:, 0] / z * K[0, 0] + K[0, 2], P[:, 1] / z * K[1, 1] + K[1, 2]


def kabsch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The rigid T (4x4) minimising sum |T·A - B|² (rows are points)."""
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def flow_motion(flow_fwd: np.ndarray, prev_mask: np.ndarray, pm_prev: PointMap, pm: PointMap,
                exclude: np.ndarray | None, max_pairs: int = 600, iters: int = 40,
                inlier_m: float = 0.008, seed: int = 0) -> tuple[np.ndarray | None, int]:
    """Rigid motion (4x4, previous camera -> current camera coordinates of the object) from the
    forward ``flow_fwd`` (previous pixel + flow = current pixel) of the last mask's pixels, lifted
    to 3D by both frames' depth (RANSAC + Kabsch; pairs landing on ``exclude`` are left out);
    (None, pairs) when fewer than 30 pairs or inliers."""
    H, W = prev_mask.shape
    qy, qx = np.nonzero(prev_mask & pm_prev.valid)
    if len(qx) == 0:
        return None, 0
    xs = np.rint(qx + flow_fwd[qy, qx, 0]).astype(np.int64)
    ys = np.rint(qy + flow_fwd[qy, qx, 1]).astype(np.int64)
    inside = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
    ys, xs, qx, qy = ys[inside], xs[inside], qx[inside], qy[inside]
    keep = pm.valid[ys, xs]
    if exclude is not None:
        keep &= ~exclude[ys, xs]
    ys, xs, qx, qy = ys[keep], xs[keep], qx[keep], qy[keep]
    n = len(xs)
    if n < 30:
        return None, n
    rng = np.random.default_rng(seed)
    if n > max_pairs:
        sel = rng.choice(n, max_pairs, replace=False)
        ys, xs, qx, qy = ys[sel], xs[sel], qx[sel], qy[sel]
        n = max_pairs
    A, B = pm_prev.P[qy, qx], pm.P[ys, xs]
    best, best_count = None, 0
    for _ in range(iters):
        idx = rng.choice(n, 3, replace=False)
        a = A[idx]
        if np.linalg.norm(np.cross(a[1] - a[0], a[2] - a[0])) < 1e-6:
            continue
        T = kabsch(a, B[idx])
        inl = np.linalg.norm(A @ T[:3, :3].T + T[:3, 3] - B, axis=1) < inlier_m
        c = int(inl.sum())
        if c > best_count:
            best, best_count = inl, c
    if best is None or best_count < max(30, 0.2 * n):
        return None, n
    T = kabsch(A[best], B[best])
    inl = np.linalg.norm(A @ T[:3, :3].T + T[:3, 3] - B, axis=1) < inlier_m
    if inl.sum() >= 30:
        T = kabsch(A[inl], B[inl])
    return T, n


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    """(ω, τ) -> 4x4 (rotation by Rodrigues, translation τ applied after)."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(xi[:3].reshape(3, 1))[0]
    T[:3, 3] = xi[3:]
    return T


def icp(model: RigidModel, T0: np.ndarray, pm: PointMap, exclude: np.ndarray | None,
        iters: int = 10, max_points: int = 1500, dist0_m: float = 0.03, dist1_m: float = 0.01,
        huber_m: float = 0.004, damping: float = 0.05, rotate: bool = True, front_huber_m: float | None = None,
        seed: int = 0, lab: np.ndarray | None = None, colour_max: float = 15.0) -> tuple[np.ndarray, float, float]:
    """Projective point-to-plane ICP of ``model`` from ``T0``; (T, inlier fraction, rms [m]).

    The correspondence distance shrinks from ``dist0_m`` to ``dist1_m``; ``damping`` (a fraction
    of the inlier count, per unit translation [m] and per unit rotation at 0.1 m) pulls towards
    ``T0`` so that directions the geometry does not constrain stay at the prior; ``rotate``
    False holds T0's rotation (a sliver of a mostly hidden object cannot fix a rotation);
    ``front_huber_m`` the Huber knee of residuals where the sensor sees something in front of the
    model point (a finger on a held object pulls it towards the camera; what is behind does not lie).
    With the frame's Lab image ``lab`` (and the model's colours), a correspondence whose pixel
    (or one next to it) is not within ``colour_max`` of the point's colour does not pull (a
    finger touching the object at its depth); the inlier fraction still counts it."""
    K = pm.K
    H, W = pm.shape
    rng = np.random.default_rng(seed)
    N = len(model.X)
    sel = rng.choice(N, max_points, replace=False) if N > max_points else np.arange(N)
    X, nX = model.X[sel], model.n[sel]
    own = model.lab[sel] if (lab is not None and model.lab is not None) else None
    T = T0.copy()
    xi_acc = np.zeros(6)
    frac, rms = 0.0, 0.0
    for it in range(iters):
        R, t = T[:3, :3], T[:3, 3]
        P = X @ R.T + t
        nP = nX @ R.T
        facing = np.einsum("ij,ij->i", nP, P) < 0
        u, v = _project(P, K)
        ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
        vis = facing & (P[:, 2] > 0.05) & (ui >= 1) & (ui < W - 1) & (vi >= 1) & (vi < H - 1)
        nvis = int(vis.sum())
        if nvis < 20:
            return T, 0.0, float("inf")
        idx = np.nonzero(vis)[0]
        ui, vi = ui[idx], vi[idx]
        ok = pm.valid[vi, ui]
        if exclude is not None:
            ok &= ~exclude[vi, ui]
        idx, ui, vi = idx[ok], ui[ok], vi[ok]
        Q = pm.P[vi, ui]
        Pi = P[idx]
        dmax = dist0_m + (dist1_m - dist0_m) * min(it / max(iters - 3, 1), 1.0)
        d = np.linalg.norm(Pi - Q, axis=1)
        nq, nok = pm.normals_at(vi, ui)
        good = (d < dmax) & nok & (np.einsum("ij,ij->i", nq, nP[idx]) > 0.5)
        ng = int(good.sum())
        frac = ng / max(nvis, 1)
        if ng < 20:
            return T, frac, float("inf")
        if own is not None:
            same = _same_colour(lab, vi, ui, own[idx], colour_max)
            if int((good & same).sum()) >= 20:
                good &= same
        Pi, Q, nq = Pi[good], Q[good], nq[good]
        r = np.einsum("ij,ij->i", nq, Pi - Q)
        rms = float(np.sqrt(np.mean(r ** 2)))
        knee = np.where(r < 0, front_huber_m, huber_m) if front_huber_m is not None else huber_m
        w = np.where(np.abs(r) < knee, 1.0, knee / np.maximum(np.abs(r), 1e-12))
        J = np.hstack([np.cross(Pi, nq), nq])  # d r / d(ω, τ) for P -> P + ω×P + τ
        A = (J * w[:, None]).T @ J
        b = -(J * w[:, None]).T @ r
        lam = damping * ng * np.array([0.01, 0.01, 0.01, 1.0, 1.0, 1.0])
        if not rotate:  # translation only: the start's rotation is held
            lam[:3] = 1e6 * ng
        A += np.diag(lam)
        b -= lam * xi_acc
        try:
            dxi = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            break
        T = _exp_se3(dxi) @ T
        xi_acc += dxi
        if np.linalg.norm(dxi[:3]) < 1e-4 and np.linalg.norm(dxi[3:]) < 1e-4:
            break
    return T, frac, rms


@dataclasses.dataclass(frozen=True)
class PoseSupport:
    """How the sensor's depth agrees with the model at a pose, over the model points that face
    the camera inside the image: ``matched`` seen at the model's depth (within ``tol``),
    ``occluded`` behind something nearer (a hand in front: consistent with the pose, no evidence
    for it), ``through`` in front of what the sensor sees (the camera sees through the model
    there: evidence against the pose); pixels without depth or excluded count for nothing.
    With colours, ``matched`` also needs the pixel's colour to be the point's (``unlike``: seen at
    the model's depth in another colour: a flat towel slid onto the table it lies on, whose depth
    alone agrees as well)."""

    visible: int
    matched: int
    occluded: int
    through: int
    unlike: int = 0

    def score(self, through_weight: float = 3.0) -> float:
        """matched - w·through: a pose sunk into a surface, or slid off the object, sees through
        much of the model; a mostly hidden pose is not penalised for what the occluder hides."""
        return self.matched - through_weight * self.through


def pose_support(model: RigidModel, T: np.ndarray, pm: PointMap, exclude: np.ndarray | None,
                 tol_m: float = 0.015, max_points: int = 1500, seed: int = 0, lab: np.ndarray | None = None,
                 colour_max: float = 15.0, win: int = 1, w_L: float = 1.0 / 3.0) -> PoseSupport:
    """:class:`PoseSupport` of pose ``T`` (the same point sample as :func:`icp`'s). With the
    frame's Lab image ``lab`` and the model's colours, a point is matched only where a pixel
    within ``win`` of it is within ``colour_max`` of its colour (the metric of
    :func:`colour_distance`)."""
    H, W = pm.shape
    N = len(model.X)
    sel = np.random.default_rng(seed).choice(N, max_points, replace=False) if N > max_points else np.arange(N)
    P = model.X[sel] @ T[:3, :3].T + T[:3, 3]
    nP = model.n[sel] @ T[:3, :3].T
    u, v = _project(P, pm.K)
    ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    vis = (np.einsum("ij,ij->i", nP, P) < 0) & (P[:, 2] > 0.05) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    ui, vi, z = ui[vis], vi[vis], P[vis, 2]
    ok = pm.valid[vi, ui]
    if exclude is not None:
        ok &= ~exclude[vi, ui]
    zs = pm.z[vi, ui]
    matched = ok & (np.abs(zs - z) <= tol_m)
    unlike = 0
    if lab is not None and model.lab is not None and matched.any():
        k = np.nonzero(matched)[0]
        off = ~_same_colour(lab, vi[k], ui[k], model.lab[sel][vis][k], colour_max, win, w_L)
        unlike = int(off.sum())
        matched[k[off]] = False
    return PoseSupport(int(vis.sum()), int(matched.sum()), int((ok & (zs < z - tol_m)).sum()),
                       int((ok & (zs > z + tol_m)).sum()), unlike)


def _same_colour(lab: np.ndarray, v: np.ndarray, u: np.ndarray, own: np.ndarray, colour_max: float,
                 win: int = 1, w_L: float = 1.0 / 3.0) -> np.ndarray:
    """(M,) bool: a pixel within ``win`` of (v, u) is within ``colour_max`` of the Lab colour
    ``own`` (M, 3) (the metric of :func:`colour_distance`)."""
    H, W = lab.shape[:2]
    wv = np.array([w_L, 1.0, 1.0], np.float32)
    own = own * wv
    best = np.full(len(v), np.inf, np.float32)
    for dy in range(-win, win + 1):
        yy = np.clip(v + dy, 0, H - 1)
        for dx in range(-win, win + 1):
            xx = np.clip(u + dx, 0, W - 1)
            best = np.minimum(best, ((lab[yy, xx] * wv - own) ** 2).sum(axis=1))
    return best <= colour_max ** 2


def render(model: RigidModel, K: np.ndarray, roi, shape) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The moved model's depth (ROI-sized, 0 where no model), footprint and Lab colour (None
    without colours), from its points splatted in a z-buffer, closed by the point spacing at the
    current depth."""
    x0, y0, x1, y1 = roi
    h, w = y1 - y0, x1 - x0
    R, t = model.T[:3, :3], model.T[:3, 3]
    P = model.X @ R.T + t
    nP = model.n @ R.T
    keep = (P[:, 2] > 0.05) & (np.einsum("ij,ij->i", nP, P) < 0)
    P = P[keep]
    lab = model.lab[keep] if model.lab is not None else None
    zbuf = np.full((h, w), np.inf)
    if len(P) == 0:
        return np.zeros((h, w)), np.zeros((h, w), bool), None
    u, v = _project(P, K)
    ui, vi = np.rint(u).astype(np.int64) - x0, np.rint(v).astype(np.int64) - y0
    ins = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    ui, vi, zi = ui[ins], vi[ins], P[ins, 2]
    np.minimum.at(zbuf, (vi, ui), zi)
    hit = np.isfinite(zbuf)
    scale = model.ref_z / max(float(np.median(P[:, 2])), 1e-3)
    r = int(np.clip(np.ceil(scale), 1, 6))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    foot = cv2.morphologyEx(hit.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
    col = None
    if lab is not None:
        col = np.zeros((h, w, 3), np.float32)
        front = zi <= zbuf[vi, ui] + 1e-9  # the nearest point of each pixel
        col[vi[front], ui[front]] = lab[ins][front]
    z = np.where(hit, zbuf, 1e3).astype(np.float32)
    one = np.ones((3, 3), np.uint8)
    for _ in range(r):  # fill the closed holes from their nearest neighbours
        zn = cv2.erode(z, one)
        fill = ~hit & (zn < 1e3 - 1)
        if col is not None and fill.any():  # ... and the mean colour of the filled ones
            hf = hit.astype(np.float32)
            csum = cv2.boxFilter(col * hf[..., None], -1, (3, 3), normalize=False)
            cnt = cv2.boxFilter(hf, -1, (3, 3), normalize=False)
            col[fill] = csum[fill] / np.maximum(cnt[fill], 1.0)[:, None]
        z = np.where(hit, z, zn)
        hit = hit | fill
    z = np.where(foot & (z < 1e3 - 1), z, 0.0).astype(np.float64)
    return z, foot & (z > 0), col


def model_box(model: RigidModel, K: np.ndarray, shape) -> tuple[float, float, float, float] | None:
    """The image box of the moved model's points (clipped to the image); None when none is in view."""
    H, W = shape
    P = model.X @ model.T[:3, :3].T + model.T[:3, 3]
    P = P[P[:, 2] > 0.05]
    if len(P) == 0:
        return None
    u, v = _project(P, K)
    x0, x1 = max(float(u.min()) - 1, 0.0), min(float(u.max()) + 2, float(W))
    y0, y1 = max(float(v.min()) - 1, 0.0), min(float(v.max()) + 2, float(H))
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def colour_distance(lab: np.ndarray, model_lab: np.ndarray, foot: np.ndarray, at: np.ndarray, win: int = 2,
                    w_L: float = 1.0 / 3.0) -> np.ndarray:
    """At the pixels ``at`` (else inf), the smallest Lab distance (lightness weighted ``w_L``:
    shading changes as the object turns) between the observed colour and the rendered model
    colours (``model_lab`` where ``foot``) within ``win`` px: the pose is good to a pixel or
    two, the texture is not."""
    h, w = foot.shape
    ys, xs = np.nonzero(at)
    wv = np.array([w_L, 1.0, 1.0], np.float32)
    obs = lab[ys, xs] * wv
    best = np.full(len(ys), np.inf, np.float32)
    for dy in range(-win, win + 1):
        yy = np.clip(ys + dy, 0, h - 1)
        for dx in range(-win, win + 1):
            xx = np.clip(xs + dx, 0, w - 1)
            d2 = ((obs - model_lab[yy, xx] * wv) ** 2).sum(axis=1)
            best = np.where(foot[yy, xx], np.minimum(best, d2), best)
    out = np.full((h, w), np.inf, np.float32)
    out[ys, xs] = np.sqrt(best)
    return out


def nearest_colour(lab: np.ndarray, samples: np.ndarray, w_L: float = 1.0 / 3.0) -> np.ndarray:
    """(M,) the distance from each of ``lab`` (M, 3) to the nearest of ``samples`` (S, 3), in the
    metric of :func:`colour_distance`."""
    wv = np.array([w_L, 1.0, 1.0], np.float32)
    a, b = lab * wv, samples * wv
    d2 = (a * a).sum(1)[:, None] - 2 * a @ b.T + (b * b).sum(1)[None, :]
    return np.sqrt(np.maximum(d2.min(axis=1), 0.0))


def remember_occluder(model: RigidModel, lab: np.ndarray, keep: int = 400, seed: int = 0) -> None:
    """Add Lab samples (M, 3) of pixels seen in front of the model; the newest ``keep`` are kept
    (half of them from this frame at most)."""
    if len(lab) == 0:
        return
    rng = np.random.default_rng(seed)
    if len(lab) > keep // 2:
        lab = lab[rng.choice(len(lab), keep // 2, replace=False)]
    old = model.occluder_lab if model.occluder_lab is not None else np.zeros((0, 3), np.float32)
    model.occluder_lab = np.concatenate([lab.astype(np.float32), old])[:keep]


def search_shift(model: RigidModel, T: np.ndarray, pm: PointMap, rgb: np.ndarray, search_px: int,
                 w_L: float = 1.0 / 3.0) -> np.ndarray | None:
    """Re-find a model that ICP lost (a fast move: a ring dropped onto its hook): the rendered
    model's colours matched (masked squared difference, Lab) over ``search_px`` around where
    pose ``T`` puts it; the best image shift, lifted to 3D with the depth found there, moves
    ``T``. None when the model shows too little."""
    K = pm.K
    H, W = pm.shape
    moved = dataclasses.replace(model, T=T)
    box = model_box(moved, K, (H, W))
    if box is None:
        return None
    tx0, ty0, tx1, ty1 = int(box[0]), int(box[1]), int(np.ceil(box[2])), int(np.ceil(box[3]))
    zt, foot, col = render(moved, K, (tx0, ty0, tx1, ty1), (H, W))
    if col is None or foot.sum() < 30:
        return None
    sx0, sy0 = max(tx0 - search_px, 0), max(ty0 - search_px, 0)
    sx1, sy1 = min(tx1 + search_px, W), min(ty1 + search_px, H)
    if sx1 - sx0 < tx1 - tx0 or sy1 - sy0 < ty1 - ty0:
        return None
    wv = np.array([w_L, 1.0, 1.0], np.float32)
    img = to_lab(np.ascontiguousarray(rgb[sy0:sy1, sx0:sx1])) * wv
    tpl = np.ascontiguousarray(col * wv)
    m3 = np.repeat(foot[..., None], 3, axis=2).astype(np.float32)
    s = 2 if min(sx1 - sx0, sy1 - sy0) > 200 and min(foot.shape) >= 16 else 1  # a wide search at half size
    if s > 1:
        img = cv2.resize(img, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        tpl = cv2.resize(tpl, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        m3 = (cv2.resize(m3, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA) > 0.99).astype(np.float32)
    res = cv2.matchTemplate(img, tpl, cv2.TM_SQDIFF, mask=m3)
    res = np.where(np.isfinite(res), res, np.inf)
    dy, dx = np.unravel_index(int(np.argmin(res)), res.shape)
    du, dv = sx0 + s * dx - tx0, sy0 + s * dy - ty0
    if du == 0 and dv == 0:
        return None
    fy, fx = np.nonzero(foot)
    ny, nx = fy + ty0 + dv, fx + tx0 + du
    ok = pm.valid[ny, nx]
    if ok.sum() < 20:
        return None
    dz = float(np.median(pm.z[ny[ok], nx[ok]] - zt[fy[ok], fx[ok]]))
    c = moved.centre
    u = c[0] / c[2] * K[0, 0] + K[0, 2] + du
    v = c[1] / c[2] * K[1, 1] + K[1, 2] + dv
    z = c[2] + dz
    if z <= 0.05:
        return None
    c_new = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
    T_new = T.copy()
    T_new[:3, 3] += c_new - c
    return T_new
