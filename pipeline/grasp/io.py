"""Reading hands for the transfer and writing its result into the demo store.

- :class:`HandTrack`: F frames of one hand (21 keypoints in the camera frame, side, validity,
  optional mesh vertices + faces).
- :func:`load_hands_npz`: ``<demo>/out/hands.npz`` of the video-understanding stage.
- :func:`hands_from_truth`: a synthetic scene's true hand (``<scene>/truth``).
- :func:`load_hamer_npz`: one HaMeR output file (``pred_vertices`` / ``pred_keypoints_3d``),
  placed in the camera frame (see its docstring for what is done with ``pred_cam_t``).
- :func:`write_transfer` / :func:`read_transfer`: ``<demo>/out/transfer/<params key>/``.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from ..errors import DemoFormatError, InputError

HANDS_FILE = "hands.npz"
TRANSFER_STAGE = "transfer"


@dataclasses.dataclass(frozen=True)
class HandTrack:
    """``keypoints`` (F, 21, 3) [m] camera frame, NaN rows where no hand; ``side`` (F,) 'right'
    / 'left' / ''; ``valid`` (F,) bool; ``vertices`` (F, V, 3) and ``faces`` (T, 3) optional;
    ``source`` where it came from; ``aligned`` (F,) bool, optional: whether each frame's hand was
    placed by the depth (Eq. 1) rather than by the RGB estimate alone (None: not recorded)."""

    keypoints: np.ndarray
    side: np.ndarray
    valid: np.ndarray
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    source: str = ""
    aligned: np.ndarray | None = None

    def __post_init__(self):
        kp = np.asarray(self.keypoints, dtype=np.float64)
        if kp.ndim != 3 or kp.shape[1:] != (21, 3):
            raise InputError(f"HandTrack.keypoints: expected (F, 21, 3) [m], got {kp.shape}")
        F = kp.shape[0]
        side = np.asarray(self.side, dtype=str)
        if side.ndim == 0:
            side = np.full(F, str(side))
        valid = np.asarray(self.valid, dtype=bool)
        if side.shape != (F,) or valid.shape != (F,):
            raise InputError(f"HandTrack: side {side.shape} and valid {valid.shape} must be ({F},)")
        object.__setattr__(self, "keypoints", kp)
        object.__setattr__(self, "side", side)
        object.__setattr__(self, "valid", valid)
        if self.aligned is not None:
            aligned = np.asarray(self.aligned, dtype=bool)
            if aligned.shape != (F,):
                raise InputError(f"HandTrack: aligned {aligned.shape} must be ({F},)")
            object.__setattr__(self, "aligned", aligned)
        if self.vertices is not None:
            v = np.asarray(self.vertices, dtype=np.float64)
            if v.ndim != 3 or v.shape[0] != F or v.shape[2] != 3:
                raise InputError(f"HandTrack.vertices: expected ({F}, V, 3), got {v.shape}")
            object.__setattr__(self, "vertices", v)

    @property
    def num_frames(self) -> int:
        return int(self.keypoints.shape[0])

    def rigidly_moved(self, T: np.ndarray) -> HandTrack:
        """The same hand under the rigid motion T (4, 4) (for equivariance checks)."""
        R, t = T[:3, :3], T[:3, 3]
        kp = self.keypoints @ R.T + t
        v = None if self.vertices is None else self.vertices @ R.T + t
        return dataclasses.replace(self, keypoints=kp, vertices=v)


def load_hands_npz(path: str | Path) -> HandTrack:
    """``hands.npz`` of ``hrt1 understand`` (keys: keypoints_3d, side, valid, optional aligned,
    vertices, faces)."""
    path = Path(path)
    if not path.is_file():
        raise DemoFormatError(path, "missing: run 'hrt1 understand' on the demo first "
                                    "(or pass --hands-from-truth SCENE/truth for a synthetic scene)")
    try:
        with np.load(path, allow_pickle=False) as d:
            data = {k: d[k] for k in d.files}
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a format error
        raise DemoFormatError(path, f"not a readable npz ({exc})") from None
    if "keypoints_3d" not in data:
        raise DemoFormatError(path, f"has no 'keypoints_3d' (keys: {sorted(data)})")
    kp = np.asarray(data["keypoints_3d"], dtype=np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (21, 3):
        raise DemoFormatError(path, f"keypoints_3d: expected (F, 21, 3), got {kp.shape}")
    F = kp.shape[0]
    valid = np.asarray(data.get("valid", np.all(np.isfinite(kp), axis=(1, 2))), dtype=bool)
    side = np.asarray(data.get("side", np.full(F, "")), dtype=str)
    verts = data.get("vertices")
    aligned = data.get("aligned")
    if aligned is not None and np.shape(aligned) != (F,):
        raise DemoFormatError(path, f"aligned: expected ({F},), got {np.shape(aligned)}")
    return HandTrack(kp, side, valid, verts, data.get("faces"), str(path), aligned)


def hands_from_truth(truth_dir: str | Path) -> HandTrack:
    """A synthetic scene's true hand: ``hand_kp_c`` (camera frame), every frame valid."""
    from ..synth.truth import load_truth

    truth = load_truth(truth_dir)
    kp = np.asarray(truth.demo["hand_kp_c"], dtype=np.float64)
    F = kp.shape[0]
    return HandTrack(kp, np.full(F, str(truth.info.get("hand_side", "right"))), np.ones(F, dtype=bool),
                     source=str(truth.root))


def load_hamer_npz(path: str | Path, K: np.ndarray | None = None, image_size: tuple[int, int] = (640, 480),
                   ply: str | Path | None = None) -> HandTrack:
    """One HaMeR prediction as a one-frame :class:`HandTrack` in the camera frame.

    HaMeR (Pavlakos et al. 2024) predicts a *right* hand: for a left hand (``right == 0``) it
    runs on the horizontally flipped crop, so ``pred_vertices`` / ``pred_keypoints_3d`` are the
    mirror image of the real hand, root-relative, in the crop's camera. We

    1. un-mirror: ``x -> -x`` when ``right == 0`` (the result is a left hand again);
    2. translate into the real camera frame by ``t``:

       - with ``ply`` (IRVL hamer-depth's ``3dhand/NNNNNN.ply``, the same 778 vertices placed in
         the camera frame, 1e-15 m after step 1), ``t`` is the PLY's offset, so the hand sits
         exactly where HRT1's pipeline put it;
       - otherwise HaMeR's own ``cam_crop_to_full`` with the real focal length ``f``:
         ``pred_cam_t = (t_x', t_y', 2 f_crop / (256 s))`` places the mirrored hand in the
         256-px crop at ``f_crop`` = 5000 px (``s`` the weak-perspective scale); with the box
         size ``b`` (the detector box grown by HaMeR's rescale factor 2.0, widened to 192:256)
         and centre ``(u_b, v_b)``: ``t_z = 2 f / (b s)``, ``t_x = 2 (u_b - c_x) / (b s) ± t_x'``
         (minus for a left hand: the mirror), ``t_y = 2 (v_b - c_y) / (b s) + t_y'``. On frame
         000135 this lands 0.36 m deeper than the PLY (box size unknown to us); its image
         position agrees within a few pixels.

    Either way only a rigid translation is applied, so the hand's shape is untouched.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=True) as d:
            data = {k: d[k] for k in d.files}
    except Exception as exc:  # noqa: BLE001
        raise DemoFormatError(path, f"not a readable HaMeR npz ({exc})") from None
    for key in ("pred_vertices", "pred_keypoints_3d", "right"):
        if key not in data:
            raise DemoFormatError(path, f"has no '{key}' (not HaMeR output?)")
    v = np.asarray(data["pred_vertices"], dtype=np.float64)[0]
    kp = np.asarray(data["pred_keypoints_3d"], dtype=np.float64)[0]
    right = int(np.asarray(data["right"]).reshape(-1)[0])
    sgn = np.array([1.0 if right else -1.0, 1.0, 1.0])
    v, kp = v * sgn, kp * sgn
    if ply is not None:
        import trimesh

        pv = np.asarray(trimesh.load(str(ply), process=False).vertices, dtype=np.float64)
        if pv.shape != v.shape:
            raise DemoFormatError(Path(ply), f"{pv.shape[0]} vertices, the HaMeR file has {v.shape[0]}")
        t = (pv - v).mean(axis=0)
    else:
        if K is None:
            raise InputError("load_hamer_npz: give the camera intrinsics K (or the 3dhand ply)")
        K = np.asarray(K, dtype=np.float64)
        cam_t = np.asarray(data["pred_cam_t"], dtype=np.float64)[0]  # raw: belongs to the mirrored hand
        box = np.asarray(data["bboxes"], dtype=np.float64)[0]
        focal_crop = float(np.asarray(data.get("focal_length", [[5000.0]])).reshape(-1)[0])
        scale = 2.0 * focal_crop / (256.0 * cam_t[2])  # HaMeR's weak-perspective scale s
        centre = 0.5 * (box[:2] + box[2:])
        w, h = 2.0 * (box[2:] - box[:2])  # HaMeR rescale_factor 2.0
        if w / h > 192.0 / 256.0:  # expand_to_aspect_ratio(192:256)
            h = w * 256.0 / 192.0
        else:
            w = h * 192.0 / 256.0
        bs = max(w, h) * scale
        f = 0.5 * (K[0, 0] + K[1, 1])
        tz = 2.0 * f / bs
        tx = 2.0 * (centre[0] - K[0, 2]) / bs + (cam_t[0] if right else -cam_t[0])
        ty = 2.0 * (centre[1] - K[1, 2]) / bs + cam_t[1]
        t = np.array([tx, ty, tz])
    side = "right" if right else "left"
    return HandTrack((kp + t)[None], np.array([side]), np.array([True]), (v + t)[None], source=str(path))


# ----------------------------------------------------------------------------- results

def transfer_params(config, hands_source: str, method: str = "ugcs") -> dict:
    return {"stage": TRANSFER_STAGE, "method": method, "hands": hands_source, "config": config.to_dict(),
            "version": 1}


def write_transfer(demo, result, params: dict) -> Path:
    """Write ``transfer.npz`` + ``transfer.json`` into ``demo.result_dir('transfer', params)``
    and point ``out/transfer/latest.json`` at it. Returns the folder."""
    from ..demo_store import write_json_atomic, write_npz_atomic

    d = demo.result_dir(TRANSFER_STAGE, params)
    ev = result.events
    write_npz_atomic(
        d / "transfer.npz", T_ce=result.T_ce, width=result.width, residual=result.residual, ok=result.ok,
        status=result.status.astype("U32"), reason=result.reason.astype("U160"), aperture=result.aperture,
        num_pairs=result.num_pairs, T_cs=result.T_cs,
        grasp_frame=np.int64(-1 if ev.grasp_frame is None else ev.grasp_frame),
        release_frame=np.int64(-1 if ev.release_frame is None else ev.release_frame))
    write_json_atomic(d / "transfer.json", result.summary())
    write_json_atomic(d.parent / "latest.json", {"dir": d.name, "method": result.method})
    return d


def read_transfer(demo_root: str | Path, key: str | None = None) -> dict:
    """The arrays of a written transfer (the latest one unless ``key`` names another)."""
    root = Path(demo_root) / "out" / TRANSFER_STAGE
    if key is None:
        latest = root / "latest.json"
        if not latest.is_file():
            raise DemoFormatError(latest, "missing: run 'hrt1 transfer' on the demo first")
        key = json.loads(latest.read_text())["dir"]
    p = root / key / "transfer.npz"
    if not p.is_file():
        raise DemoFormatError(p, "missing")
    with np.load(p, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}
