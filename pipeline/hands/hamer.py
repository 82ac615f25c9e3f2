"""HaMeR results adapter: bring HaMeR's (Pavlakos et al. 2024) output computed on a GPU elsewhere.

Two file kinds are read:

1. HaMeR's own per-frame output (``demo.py`` of HaMeR / IRVL hamer-depth's ``hamer_out/NNNNNN.npz``):
   ``pred_vertices`` (N, 778, 3), ``pred_keypoints_3d`` (N, 21, 3), ``pred_cam_t`` (N, 3) =
   (t_x', t_y', 2 f_crop / (256 s)) of the crop's weak-perspective camera (s its scale),
   ``focal_length`` (f_crop = 5000 px),
   ``bboxes`` (N, 4) the detector boxes (x0, y0, x1, y1), ``right`` (N,), optionally
   ``pred_keypoints_2d`` (N, 21, 2) in normalised crop coordinates.
2. The HRT1 authors' processed files (``out/hamer/model/NNNNNN.npz``): ``right``,
   ``pred_mano_params`` and ``opt_translation`` (their depth-aligned translation), with the
   vertices / keypoints where the file has them. MANO parameters alone cannot be turned into a
   mesh without the MANO model (not redistributable): such a file is refused with a message.

HaMeR predicts a *right* hand: a left hand is run on the mirrored crop, so its vertices are
un-mirrored (``x -> -x``) and ``t_x`` negated. The crop camera is moved to the full image with
HaMeR's ``cam_crop_to_full`` but with the real focal length and principal point::

    b   = max(expand_to_aspect_ratio(2.0 * box size, 192:256))   # HaMeR's rescale 2.0, 192x256 crop
    bs  = b * s
    t_z = 2 f / bs,  t_x = 2 (u_box - c_x) / bs ± t_x',  t_y = 2 (v_box - c_y) / bs + t_y'

HaMeR's depth from this is often 0.1 to 0.4 m off (the weak perspective camera): the result
is meant for :func:`pipeline.hands.align.align_hand`, which fixes it with the depth image.
Files are read with ``allow_pickle=False`` except for ``pred_mano_params`` (a pickled dict in
HaMeR's files), which is read only when asked (``with_mano=True``): open only files you trust.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DemoFormatError, InputError
from .types import HandObservation

HAMER_FOCAL = 5000.0
HAMER_RESCALE = 2.0
HAMER_CROP_ASPECT = (192.0, 256.0)  # (w, h)


def _box_size(box: np.ndarray) -> tuple[np.ndarray, float]:
    centre = 0.5 * (box[:2] + box[2:])
    w, h = HAMER_RESCALE * (box[2:] - box[:2])
    aw, ah = HAMER_CROP_ASPECT
    if w > h * aw / ah:
        h = w * ah / aw
    else:
        w = h * aw / ah
    return centre, float(max(w, h))


def _read(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DemoFormatError(path, "HaMeR output file is missing")
    try:
        with np.load(path, allow_pickle=False) as d:
            out = {}
            for k in d.files:
                try:
                    out[k] = d[k]
                except ValueError:  # a pickled object array (pred_mano_params): skipped
                    pass
    except DemoFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a format error
        raise DemoFormatError(path, f"not a readable npz ({type(exc).__name__}: {exc})") from None
    return out


def read_hamer(path: str | Path, K: np.ndarray, faces: np.ndarray | None = None) -> list[HandObservation]:
    """The hands of one HaMeR output file, placed in the camera frame with intrinsics ``K``."""
    path = Path(path)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"read_hamer: K must be 3x3, got {K.shape}")
    d = _read(path)
    if "right" not in d:
        raise DemoFormatError(path, f"has no 'right' (not HaMeR output? keys: {sorted(d)})")
    right = np.asarray(d["right"]).reshape(-1).astype(int)
    n = len(right)
    if "pred_vertices" not in d and "pred_keypoints_3d" not in d:
        raise DemoFormatError(path, "has MANO parameters but no vertices / keypoints: turning MANO "
                                    "parameters into a mesh needs the MANO model, which is not shipped; "
                                    "save HaMeR's pred_vertices and pred_keypoints_3d with them")
    verts = np.asarray(d["pred_vertices"], np.float64).reshape(n, -1, 3) if "pred_vertices" in d else None
    kps = np.asarray(d["pred_keypoints_3d"], np.float64).reshape(n, 21, 3) if "pred_keypoints_3d" in d else None
    out = []
    for i in range(n):
        sgn = np.array([1.0 if right[i] else -1.0, 1.0, 1.0])
        v = None if verts is None else verts[i] * sgn
        kp = kps[i] * sgn if kps is not None else None
        if kp is None:
            raise DemoFormatError(path, "has no pred_keypoints_3d")
        notes = []
        if "opt_translation" in d:  # HRT1's processed file: already placed by their alignment
            t = np.asarray(d["opt_translation"], np.float64).reshape(n, 3)[i]
            notes.append("placed by the file's opt_translation")
            kp2_ref = None
        else:
            for key in ("pred_cam_t", "bboxes"):
                if key not in d:
                    raise DemoFormatError(path, f"has no '{key}' (needed to place the hand in the camera)")
            # pred_cam_t = (t_x', t_y', 2 f_crop / (256 s)) straight from the model (HaMeR's demo
            # negates t_x of pred_cam in place for left hands, so pred_cam is not used)
            tx, ty, tz_crop = np.asarray(d["pred_cam_t"], np.float64).reshape(n, 3)[i]
            f_crop = float(np.asarray(d.get("focal_length", [[HAMER_FOCAL]]), np.float64).reshape(-1)[0])
            s = 2.0 * f_crop / (256.0 * tz_crop)
            box = np.asarray(d["bboxes"], np.float64).reshape(n, 4)[i]
            centre, b = _box_size(box)
            bs = b * s
            f = 0.5 * (K[0, 0] + K[1, 1])
            t = np.array([2.0 * (centre[0] - K[0, 2]) / bs + (tx if right[i] else -tx),
                          2.0 * (centre[1] - K[1, 2]) / bs + ty,
                          2.0 * f / bs])
            kp2_ref = None
            if "pred_keypoints_2d" in d:
                k2 = np.asarray(d["pred_keypoints_2d"], np.float64).reshape(n, 21, 2)[i] * [sgn[0], 1.0]
                kp2_ref = centre + k2 * b
        kp3 = kp + t
        uv = kp3[:, :2] / kp3[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        obs = HandObservation(keypoints_2d=uv if kp2_ref is None else kp2_ref, keypoints_3d=kp3,
                              side="right" if right[i] else "left", score=1.0,
                              vertices=None if v is None else v + t, faces=faces,
                              translation_before=kp3.mean(axis=0), source=f"hamer:{path.name}", notes=notes)
        out.append(obs)
    return out


class HamerResults:
    """A hand backend over a folder of HaMeR output files named by frame (``NNNNNN.npz``).

    ``estimate_frame(frame_id, K)`` returns the hands of that frame's file, ``[]`` with a note
    when there is none (HaMeR found no hand there).
    """

    name = "hamer"

    def __init__(self, folder: str | Path, faces: np.ndarray | None = None):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DemoFormatError(self.folder, "HaMeR results folder is missing (expected NNNNNN.npz per frame)")
        self.faces = faces

    def path(self, frame_id: str) -> Path:
        return self.folder / f"{frame_id}.npz"

    def estimate_frame(self, frame_id: str, K: np.ndarray) -> list[HandObservation]:
        p = self.path(frame_id)
        if not p.is_file():
            return []
        return read_hamer(p, K, self.faces)

    def reset(self) -> None:
        pass


def find_hamer_folder(demo_root: Path) -> Path | None:
    """Where a demo keeps HaMeR results: ``out/hamer/model`` (HRT1) or ``hamer_out`` (hamer-depth)."""
    for rel in ("out/hamer/model", "out/hamer", "hamer_out"):
        p = demo_root / rel
        if p.is_dir() and any(p.glob("*.npz")):
            return p
    return None
