"""A Kinect-like (structured-light, PrimeSense Carmine as on the Fetch head) depth noise model.

Applied to the exact depth ``z`` [m] of each pixel (the ray caster's output), in this order:

1. **Range**: readings outside ``[z_min, z_max]`` are dropped (0 = no reading).
2. **Axial noise**: ``z' = z + sigma(z) * n``, ``sigma(z) = sigma0 + sigma2 * (z - 0.4)^2`` [m]
   (Nguyen, Izadi, Lovell, 3DIMPVT 2012), with ``n`` standard normal truncated at ``+-trunc``
   so that the error is bounded (see :func:`KinectNoise.max_abs_error`). This is the error
   "growing with z^2".
3. **Disparity quantisation**: the sensor measures disparity ``d = fx * baseline / z`` in steps of
   ``disparity_step`` pixels (1/8 px sub-pixel refinement), so ``z'' = fx b / (round(d' / s) s)``:
   depth steps of ``z^2 s / (fx b)`` (about 3 mm at 1 m, 12 mm at 2 m).
4. **Projector shadow**: the IR projector sits ``baseline`` to the side (+x) of the IR camera; a
   pixel that the projector cannot see (a nearer surface to its right covers it,
   ``max_{x'>x} (d[x'] - x') > d[x] - x``) has no reading. This is the band of holes on one side
   of every foreground object.
5. **Depth edges**: pixels within ``edge_radius`` px of a depth jump larger than
   ``edge_abs + edge_rel * z`` lose their reading with probability ``edge_drop``.
6. **Dark and grazing surfaces**: a surface of displayed luminance ``L`` below ``dark_lum`` (or an
   ``ir_dark`` material) drops with probability rising linearly to ``dark_drop`` at
   ``dark_lum - dark_ramp``; surfaces seen at grazing angles (``|cos| < grazing_cos``) drop with
   probability rising to 1 at ``cos = 0``.
7. **Speckle**: isolated random dropouts with probability ``speckle``.
8. **Millimetres**: rounded to uint16 mm.

Everything random comes from the generator passed in, so a frame's noise is fixed by its seed.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class KinectNoise:
    baseline: float = 0.075  # [m] projector - IR camera
    disparity_step: float = 0.125  # [px] disparity quantisation (1/8 px)
    sigma0: float = 0.0012  # [m]
    sigma2: float = 0.0019  # [m / m^2]
    trunc: float = 3.0  # noise truncated at +- trunc sigma
    z_min: float = 0.35  # [m]
    z_max: float = 5.0  # [m]
    edge_abs: float = 0.02  # [m]
    edge_rel: float = 0.02  # [m / m]
    edge_radius: int = 1  # [px]
    edge_drop: float = 0.7
    dark_lum: float = 0.07
    dark_ramp: float = 0.04
    dark_drop: float = 0.95
    grazing_cos: float = 0.10
    speckle: float = 0.002
    shadow: bool = True

    def sigma(self, z):
        """Standard deviation [m] of the axial noise at depth z [m]."""
        z = np.asarray(z, dtype=np.float64)
        return self.sigma0 + self.sigma2 * (z - 0.4) ** 2

    def max_abs_error(self, z, fx: float) -> np.ndarray:
        """Upper bound [m] of |reported - true| depth for a reading reported at depth z [m].

        trunc * sigma + half a disparity step + half a millimetre, each evaluated with slack
        (at 1.05 z) because z is the reported, not the true, depth.
        """
        z = np.asarray(z, dtype=np.float64) * 1.05 + 0.001
        quant = z * z * self.disparity_step / (2.0 * fx * self.baseline) * 1.05
        return self.trunc * self.sigma(z) + quant + 0.0005 + 1e-6

    def apply(self, z: np.ndarray, fx: float, rng: np.random.Generator,
              luminance: np.ndarray | None = None, cos_view: np.ndarray | None = None,
              ir_dark: np.ndarray | None = None) -> np.ndarray:
        """Noisy uint16 millimetre depth from exact depth z (H, W) [m] (inf / 0 = no surface)."""
        z = np.asarray(z)
        H, W = z.shape
        f32 = np.float32
        valid = np.isfinite(z) & (z >= self.z_min) & (z <= self.z_max)
        zc = np.where(valid, z, 1e4).astype(f32)
        fb = f32(fx * self.baseline)
        d_true = fb / zc  # ~0 where nothing is seen

        # 4. projector shadow (computed on the exact geometry)
        if self.shadow:
            e = d_true - np.arange(W, dtype=f32)[None, :]
            rev = np.maximum.accumulate(e[:, ::-1], axis=1)[:, ::-1]
            shadow = np.zeros((H, W), bool)
            shadow[:, :-1] = rev[:, 1:] > e[:, :-1] + f32(0.5)
            valid &= ~shadow

        # 5. depth edges
        thr = f32(self.edge_abs) + f32(self.edge_rel) * np.minimum(zc, f32(10.0))
        jump = np.zeros((H, W), bool)
        dx = np.abs(zc[:, 1:] - zc[:, :-1]) > np.minimum(thr[:, 1:], thr[:, :-1])
        dy = np.abs(zc[1:, :] - zc[:-1, :]) > np.minimum(thr[1:, :], thr[:-1, :])
        jump[:, 1:] |= dx
        jump[:, :-1] |= dx
        jump[1:, :] |= dy
        jump[:-1, :] |= dy
        if self.edge_radius > 0:
            k = 2 * self.edge_radius + 1
            jump = cv2.dilate(jump.view(np.uint8), np.ones((k, k), np.uint8)).view(bool)
        u = rng.random((H, W), dtype=f32)
        drop = jump & (u < f32(self.edge_drop))

        # 6. dark and grazing surfaces, 7. speckle
        p = np.full((H, W), self.speckle, f32)
        if luminance is not None:
            pd = np.clip((f32(self.dark_lum) - luminance) * f32(1.0 / self.dark_ramp), 0.0, 1.0)
            np.maximum(p, pd * f32(self.dark_drop), out=p)
        if ir_dark is not None:
            p[ir_dark] = np.maximum(p[ir_dark], f32(0.6))
        if cos_view is not None:
            pg = np.clip(f32(1.0) - cos_view * f32(1.0 / self.grazing_cos), 0.0, 1.0)
            np.maximum(p, pg, out=p)
        u2 = rng.random((H, W), dtype=f32)
        drop |= u2 < p
        valid &= ~drop

        # 2. axial noise (truncated), 3. disparity quantisation, 8. millimetres
        n = np.clip(rng.standard_normal((H, W), dtype=f32), -self.trunc, self.trunc)
        sig = f32(self.sigma0) + f32(self.sigma2) * (zc - f32(0.4)) ** 2
        zn = zc + sig * n
        step = f32(self.disparity_step)
        with np.errstate(divide="ignore"):  # zn can be 0 where nothing is seen (zc 1e4: huge noise)
            dq = np.round(fb / zn / step) * step
            zq = fb / dq
        valid &= np.isfinite(zq) & (zq > 0) & (zq < 65.0)
        mm = np.round(zq * f32(1000.0))
        mm[~valid] = 0
        return mm.astype(np.uint16)
