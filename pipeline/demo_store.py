"""The demo store: read, validate and write demo folders (DESIGN.md §4).

A demo is one folder in the layout the HRT1 authors' capture code writes, so their recordings
load unchanged::

    <demo>/rgb/NNNNNN.jpg       colour (read by content: some ".jpg" files are PNG-encoded)
    <demo>/depth/NNNNNN.png     uint16 millimetres, 0 = no reading
    <demo>/pose/NNNNNN.npz      key RT_camera = T_bc (head_camera_rgb_optical_frame in base_link)
    <demo>/cam_K.txt            3x3 intrinsics
    <demo>/meta.json            ours (optional for HRT1 recordings): task, objects, fps, ...
    <demo>/out/...              derived results, written atomically
    <demo>/out/masks/<object>/NNNNNN.png   object masks where given (uint8, nonzero = object)

Frames are identified by their file stem ("000135"), so recordings that do not start at 0 keep
their numbering; ``Demo`` indexes them 0..num_frames-1 in numeric order.

Every problem is reported as :class:`DemoFormatError` naming the file and what is wrong.
Writers never leave a half-written folder: :class:`DemoWriter` builds the demo in a hidden
sibling folder and renames it into place only after it validates.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
import uuid
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from .errors import DemoFormatError, InputError
from .geometry import check_rigid

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
RGB_SUFFIXES = (".jpg", ".jpeg", ".png")
_FRAME_RE = re.compile(r"^\d+$")
_POSE_RIGID_TOL = 1e-5  # tf writes float64 from float quaternions: allow a little slack
# A uint16 depth image whose valid readings all lie below this is almost surely in metres
# (or decimetres): a head camera sees nothing real closer than 0.2 m = 200 mm.
_METRES_SUSPECT_MAX = 50


# ----------------------------------------------------------------------------- meta

@dataclasses.dataclass(frozen=True)
class DemoMeta:
    """Our per-demo annotation (``meta.json``); HRT1's own recordings have none (defaults)."""

    task: str = ""
    objects: Mapping[str, str | None] = dataclasses.field(
        default_factory=lambda: {"manipulated": None, "secondary": None}
    )  # text prompts / object names, by role
    fps: float = 10.0  # [Hz]
    hand_side: Literal["right", "left"] = "right"
    grasp_frame: int | None = None  # index (0-based, into the demo's frames) of gripper close
    release_frame: int | None = None  # index of gripper open
    robot: str = "fetch"
    created: str = ""  # ISO 8601
    format_version: int = FORMAT_VERSION
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # keys we do not know

    @property
    def manipulated(self) -> str | None:
        return self.objects.get("manipulated")

    @property
    def secondary(self) -> str | None:
        return self.objects.get("secondary")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["objects"] = dict(self.objects)
        extra = d.pop("extra")
        d.update(extra)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str | Path = "meta.json") -> DemoMeta:
        if not isinstance(d, Mapping):
            raise DemoFormatError(source, f"expected a JSON object, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        kw = {k: d[k] for k in known if k in d}
        extra = {k: v for k, v in d.items() if k not in known}
        objects = kw.get("objects", {"manipulated": None, "secondary": None})
        if not isinstance(objects, Mapping) or not all(
            v is None or isinstance(v, str) for v in objects.values()
        ):
            raise DemoFormatError(source, "'objects' must map roles to names, e.g. "
                                          '{"manipulated": "box", "secondary": "plate"}')
        kw["objects"] = dict(objects)
        fps = kw.get("fps", 10.0)
        if not isinstance(fps, (int, float)) or not np.isfinite(fps) or fps <= 0:
            raise DemoFormatError(source, f"'fps' must be a positive number, got {fps!r}")
        kw["fps"] = float(fps)
        if kw.get("hand_side", "right") not in ("right", "left"):
            raise DemoFormatError(source, f"'hand_side' must be 'right' or 'left', got {kw['hand_side']!r}")
        for key in ("grasp_frame", "release_frame"):
            v = kw.get(key)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
                raise DemoFormatError(source, f"'{key}' must be a non-negative integer or null, got {v!r}")
        version = kw.get("format_version", FORMAT_VERSION)
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise DemoFormatError(
                source, f"format_version {version!r} is newer than this software reads ({FORMAT_VERSION})"
            )
        return cls(**kw, extra=extra)


# ----------------------------------------------------------------------------- readers

def read_intrinsics(path: Path) -> np.ndarray:
    """3x3 K from ``cam_K.txt`` (9 numbers, whitespace or comma separated)."""
    if not path.is_file():
        raise DemoFormatError(path, "missing intrinsics (cam_K.txt with the 3x3 camera matrix)")
    try:
        values = [float(v) for v in re.split(r"[\s,\[\]]+", path.read_text().strip()) if v]
    except (ValueError, UnicodeDecodeError) as exc:
        raise DemoFormatError(path, f"intrinsics are not numbers ({exc})") from None
    if len(values) != 9:
        raise DemoFormatError(path, f"intrinsics must hold 9 numbers (3x3), found {len(values)}")
    K = np.array(values).reshape(3, 3)
    return check_intrinsics(K, path)


def check_intrinsics(K, source: str | Path = "K") -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise DemoFormatError(source, f"intrinsics must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise DemoFormatError(source, "intrinsics contain NaN or inf")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DemoFormatError(source, f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-9 or abs(K[1, 0]) > 1e-9:
        raise DemoFormatError(source, f"not a camera matrix (last row must be 0 0 1): {K.tolist()}")
    return K


def read_rgb(path: Path) -> np.ndarray:
    """H x W x 3 uint8 RGB, decoded by content (PNG or JPEG whatever the suffix)."""
    img = _decode_image(path, "unreadable colour image (not a valid PNG/JPEG)")
    if img.dtype != np.uint8:
        raise DemoFormatError(path, f"colour image must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        raise DemoFormatError(path, "colour image is single-channel (is this a depth image?)")
    if img.shape[2] == 4:
        img = img[:, :, :3]
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_mm(path: Path) -> np.ndarray:
    """H x W uint16 millimetres; rejects 8-bit, colour, float and metre-scaled images."""
    img = _decode_image(path, "unreadable depth image (expected a 16-bit PNG)")
    check_depth_mm(img, path)
    return img


def check_depth_mm(depth, source: str | Path = "depth") -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise DemoFormatError(source, f"depth must be single-channel, got shape {depth.shape}")
    if depth.dtype != np.uint16:
        hint = " (metres as float? convert: (d * 1000).astype(uint16))" if depth.dtype.kind == "f" else ""
        raise DemoFormatError(source, f"depth must be uint16 millimetres, got {depth.dtype}{hint}")
    valid = depth[depth > 0]
    if valid.size and int(valid.max()) <= _METRES_SUSPECT_MAX:
        raise DemoFormatError(
            source,
            f"depth looks like metres, not millimetres (max reading {int(valid.max())}); "
            "store uint16 millimetres",
        )
    return depth


def read_pose(path: Path) -> np.ndarray:
    """T_bc from ``pose/NNNNNN.npz`` (key RT_camera)."""
    try:
        with np.load(_as_file(path), allow_pickle=False) as data:
            if "RT_camera" not in data:
                raise DemoFormatError(path, f"no key 'RT_camera' (keys: {sorted(data.keys())})")
            T = np.array(data["RT_camera"], dtype=np.float64)
    except DemoFormatError:
        raise
    except Exception as exc:  # zipfile / pickle / value errors all mean the same to a user
        raise DemoFormatError(path, f"unreadable pose file ({type(exc).__name__}: {exc})") from None
    if T.shape != (4, 4):
        raise DemoFormatError(path, f"RT_camera must be 4x4, got shape {T.shape}")
    try:
        check_rigid(T, "RT_camera", tol=_POSE_RIGID_TOL)
    except InputError as exc:
        raise DemoFormatError(path, str(exc)) from None
    return T


def read_mask(path: Path) -> np.ndarray:
    img = _decode_image(path, "unreadable mask image")
    if img.ndim == 3:
        img = img.max(axis=2)
    return img > 0


def _decode_image(path: Path, problem: str) -> np.ndarray:
    """Decode an image file by its content (any bit depth and channel count, as stored)."""
    img = cv2.imdecode(np.frombuffer(_read_bytes(path), np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DemoFormatError(path, problem)
    return img


def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise DemoFormatError(path, "file is missing")
    try:
        return path.read_bytes()
    except OSError as exc:
        raise DemoFormatError(path, f"cannot read ({exc.strerror})") from None


def _as_file(path: Path) -> Path:
    if not path.is_file():
        raise DemoFormatError(path, "file is missing")
    return path


# ----------------------------------------------------------------------------- the demo

def _frame_files(folder: Path, suffixes: Iterable[str]) -> dict[str, Path]:
    if not folder.is_dir():
        raise DemoFormatError(folder, "folder is missing")
    out: dict[str, Path] = {}
    for p in folder.iterdir():
        if p.suffix.lower() in suffixes and _FRAME_RE.match(p.stem):
            if p.stem in out:
                raise DemoFormatError(p, f"two files for frame {p.stem} ({out[p.stem].name}, {p.name})")
            out[p.stem] = p
    return out


class Demo:
    """A demo folder, opened and checked. Frames are read lazily (and checked as they are read).

    ``open_demo`` checks the structure, the intrinsics, meta.json, the frame lists and the first
    frame; ``check="full"`` reads every frame once.
    """

    def __init__(self, root: Path, K: np.ndarray, meta: DemoMeta, frame_ids: list[str],
                 rgb_files: dict[str, Path], has_meta: bool):
        self.root = root
        self.K = K
        self.meta = meta
        self.frame_ids = frame_ids
        self._rgb_files = rgb_files
        self.has_meta = has_meta
        self._shape: tuple[int, int] | None = None

    # -- frames
    @property
    def num_frames(self) -> int:
        return len(self.frame_ids)

    def __len__(self) -> int:
        return self.num_frames

    def _fid(self, i: int) -> str:
        if not -self.num_frames <= i < self.num_frames:
            raise IndexError(f"{self.root}: frame index {i} out of range (0..{self.num_frames - 1})")
        return self.frame_ids[i]

    def rgb_path(self, i: int) -> Path:
        return self._rgb_files[self._fid(i)]

    def depth_path(self, i: int) -> Path:
        return self.root / "depth" / f"{self._fid(i)}.png"

    def pose_path(self, i: int) -> Path:
        return self.root / "pose" / f"{self._fid(i)}.npz"

    def rgb(self, i: int) -> np.ndarray:
        img = read_rgb(self.rgb_path(i))
        self._check_shape(img.shape[:2], self.rgb_path(i))
        return img

    def depth_mm(self, i: int) -> np.ndarray:
        d = read_depth_mm(self.depth_path(i))
        self._check_shape(d.shape, self.depth_path(i))
        return d

    def depth_m(self, i: int) -> np.ndarray:
        """Depth in metres (float32), 0 where there is no reading."""
        return self.depth_mm(i).astype(np.float32) * np.float32(1e-3)

    def T_bc(self, i: int) -> np.ndarray:
        return read_pose(self.pose_path(i))

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the frames."""
        if self._shape is None:
            self._shape = read_rgb(self.rgb_path(0)).shape[:2]
        return self._shape

    def _check_shape(self, shape, path: Path) -> None:
        shape = tuple(shape)
        if self._shape is None:
            self._shape = shape
        elif shape != self._shape:
            raise DemoFormatError(path, f"image size {shape[::-1]} differs from the demo's {self._shape[::-1]} (W x H)")

    # -- masks
    def mask_dir(self, obj: str) -> Path:
        return self.root / "out" / "masks" / obj

    def mask_objects(self) -> list[str]:
        d = self.root / "out" / "masks"
        return sorted(p.name for p in d.iterdir() if p.is_dir()) if d.is_dir() else []

    def has_masks(self, obj: str) -> bool:
        return self.mask_dir(obj).is_dir()

    def mask(self, obj: str, i: int) -> np.ndarray | None:
        """Boolean H x W mask of ``obj`` at frame i, or None where no mask was given."""
        p = self.mask_dir(obj) / f"{self._fid(i)}.png"
        if not p.is_file():
            return None
        m = read_mask(p)
        self._check_shape(m.shape, p)
        return m

    # -- derived results
    @property
    def out_dir(self) -> Path:
        return self.root / "out"

    def result_dir(self, stage: str, params: Mapping[str, Any]) -> Path:
        """``out/<stage>/<hash of params>/``, created with its ``params.json``.

        Results are versioned by the parameters that made them, so a re-run with other
        parameters never mixes with an old result.
        """
        key = params_key(params)
        d = self.out_dir / stage / key
        d.mkdir(parents=True, exist_ok=True)
        if not (d / "params.json").exists():
            write_json_atomic(d / "params.json", dict(params))
        return d

    def __repr__(self) -> str:
        return f"Demo({str(self.root)!r}, frames={self.num_frames}, task={self.meta.task!r})"


def params_key(params: Mapping[str, Any]) -> str:
    blob = json.dumps(params, sort_keys=True, default=_json_default, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def open_demo(path: str | Path, check: Literal["structure", "quick", "full"] = "quick") -> Demo:
    """Open a demo folder; raise :class:`DemoFormatError` (file + problem) if it is not one.

    ``check``: "structure" reads no frame, "quick" also reads the first, "full" reads all.
    """
    root = Path(path)
    if not root.is_dir():
        raise DemoFormatError(root, "demo folder does not exist" if not root.exists() else "not a folder")
    K = read_intrinsics(root / "cam_K.txt")
    meta_path = root / "meta.json"
    has_meta = meta_path.is_file()
    if has_meta:
        try:
            meta_raw = json.loads(meta_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DemoFormatError(meta_path, f"not valid JSON ({exc})") from None
        meta = DemoMeta.from_dict(meta_raw, meta_path)
    else:
        meta = DemoMeta()
    rgb = _frame_files(root / "rgb", RGB_SUFFIXES)
    depth = _frame_files(root / "depth", (".png",))
    pose = _frame_files(root / "pose", (".npz",))
    if not rgb:
        raise DemoFormatError(root / "rgb", "no colour frames (expected NNNNNN.jpg or .png)")
    sets = {"rgb": set(rgb), "depth": set(depth), "pose": set(pose)}
    if not sets["rgb"] == sets["depth"] == sets["pose"]:
        counts = ", ".join(f"{k}/ {len(v)}" for k, v in sets.items())
        every = set.union(*sets.values())
        missing = sorted((fid, k) for k, v in sets.items() for fid in every - v)
        fid, k = missing[0]
        raise DemoFormatError(
            root, f"frame counts differ between rgb/depth/pose ({counts}); "
                  f"first gap: frame {fid} has no {k}/ file ({len(missing)} gaps in all)"
        )
    frame_ids = sorted(rgb, key=int)
    for key in ("grasp_frame", "release_frame"):
        v = getattr(meta, key)
        if v is not None and v >= len(frame_ids):
            raise DemoFormatError(meta_path, f"'{key}' = {v} but the demo has {len(frame_ids)} frames")
    demo = Demo(root, K, meta, frame_ids, rgb, has_meta)
    indices = {"structure": [], "quick": [0], "full": range(demo.num_frames)}[check]
    for i in indices:
        _check_frame(demo, i)
    return demo


def _check_frame(demo: Demo, i: int) -> None:
    rgb = demo.rgb(i)
    depth = demo.depth_mm(i)
    demo.T_bc(i)
    if rgb.shape[:2] != depth.shape:
        raise DemoFormatError(demo.depth_path(i), f"depth size {depth.shape[::-1]} != colour size {rgb.shape[1::-1]}")
    for obj in demo.mask_objects():
        demo.mask(obj, i)


def validate_demo(path: str | Path) -> list[DemoFormatError]:
    """Every problem of a demo folder (for ``hrt1 check``); an empty list means it is fine."""
    try:
        demo = open_demo(path, check="structure")
    except DemoFormatError as exc:
        return [exc]
    problems: list[DemoFormatError] = []
    for i in range(demo.num_frames):
        try:
            _check_frame(demo, i)
        except DemoFormatError as exc:
            problems.append(exc)
    return problems


# ----------------------------------------------------------------------------- atomic writes

def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temp file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    return write_bytes_atomic(path, (json.dumps(obj, indent=2, default=_json_default) + "\n").encode())


def write_npz_atomic(path: str | Path, **arrays) -> Path:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return write_bytes_atomic(path, buf.getvalue())


def encode_png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise InputError(f"cannot PNG-encode an image of shape {img.shape} and dtype {img.dtype}")
    return buf.tobytes()


# ----------------------------------------------------------------------------- writer

class DemoWriter:
    """Write a demo folder frame by frame; it appears at ``path`` only when complete and valid.

    >>> with DemoWriter(out, K, DemoMeta(task="move_box")) as w:   # doctest: +SKIP
    ...     w.add_frame(rgb, depth_mm, T_bc)
    ...     w.add_mask("box", 0, mask)

    The frames go into a hidden sibling folder; on a clean exit the folder is validated (every
    frame) and renamed into place. With ``overwrite=True`` an existing demo is replaced only
    after the new one is complete; without it an existing ``path`` is an error raised before
    any work. On an exception the partial folder is removed and ``path`` is untouched.
    """

    def __init__(self, path: str | Path, K, meta: DemoMeta | None = None, *,
                 overwrite: bool = False, rgb_format: Literal["jpg", "png"] = "jpg",
                 jpeg_quality: int = 95, first_frame_id: int = 0):
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise DemoFormatError(self.path, "already exists (pass overwrite=True / --overwrite to replace it)")
        self.K = check_intrinsics(K, "K")
        self.meta = meta or DemoMeta()
        self.overwrite = overwrite
        self.rgb_format = rgb_format
        self.jpeg_quality = int(jpeg_quality)
        self._next_id = int(first_frame_id)
        self._ids: list[str] = []
        self._shape: tuple[int, int] | None = None
        self._tmp: Path | None = None

    # -- context manager
    def __enter__(self) -> DemoWriter:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.parent / f".{self.path.name}.partial-{uuid.uuid4().hex[:8]}"
        for sub in ("rgb", "depth", "pose"):
            (self._tmp / sub).mkdir(parents=True)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
            return
        self.commit()

    @property
    def num_frames(self) -> int:
        return len(self._ids)

    @property
    def staging_dir(self) -> Path:
        if self._tmp is None:
            raise RuntimeError("DemoWriter must be used as a context manager (with DemoWriter(...) as w:)")
        return self._tmp

    def add_frame(self, rgb: np.ndarray, depth_mm: np.ndarray, T_bc: np.ndarray) -> str:
        """Add one frame (RGB uint8, depth uint16 mm, T_bc 4x4); returns its frame id."""
        d = self.staging_dir
        fid = f"{self._next_id:06d}"
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise InputError(f"frame {fid}: rgb must be H x W x 3 uint8, got {rgb.shape} {rgb.dtype}")
        check_depth_mm(depth_mm, f"frame {fid} depth")
        if depth_mm.shape != rgb.shape[:2]:
            raise InputError(f"frame {fid}: depth {depth_mm.shape} and rgb {rgb.shape[:2]} sizes differ")
        if self._shape is None:
            self._shape = rgb.shape[:2]
        elif rgb.shape[:2] != self._shape:
            raise InputError(f"frame {fid}: size {rgb.shape[:2]} differs from the first frame's {self._shape}")
        T_bc = check_rigid(np.asarray(T_bc, dtype=np.float64), f"frame {fid} T_bc")
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if self.rgb_format == "jpg":
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise InputError(f"frame {fid}: JPEG encoding failed")
            (d / "rgb" / f"{fid}.jpg").write_bytes(buf.tobytes())
        else:
            (d / "rgb" / f"{fid}.png").write_bytes(encode_png(bgr))
        (d / "depth" / f"{fid}.png").write_bytes(encode_png(depth_mm))
        np.savez(d / "pose" / f"{fid}.npz", RT_camera=T_bc)
        self._ids.append(fid)
        self._next_id += 1
        return fid

    def add_mask(self, obj: str, frame_index: int, mask: np.ndarray) -> None:
        """Mask of ``obj`` at the frame_index-th added frame (bool or uint8, nonzero = object)."""
        if not re.match(r"^[A-Za-z0-9_.-]+$", obj):
            raise InputError(f"object name {obj!r}: use letters, digits, '_', '-' or '.'")
        if not 0 <= frame_index < len(self._ids):
            raise InputError(f"mask of {obj!r}: frame index {frame_index} not added yet ({len(self._ids)} frames)")
        mask = np.asarray(mask)
        if mask.shape != self._shape:
            raise InputError(f"mask of {obj!r} at frame {frame_index}: shape {mask.shape} != frame {self._shape}")
        d = self.staging_dir / "out" / "masks" / obj
        d.mkdir(parents=True, exist_ok=True)
        (d / f"{self._ids[frame_index]}.png").write_bytes(encode_png((mask > 0).astype(np.uint8) * 255))

    def write_extra(self, relpath: str, data: bytes) -> Path:
        """Any other file inside the demo folder (e.g. ``out/...``), written with the demo."""
        p = self.staging_dir / relpath
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
        return p

    def abort(self) -> None:
        if self._tmp is not None and self._tmp.exists():
            shutil.rmtree(self._tmp, ignore_errors=True)
        self._tmp = None

    def commit(self) -> Demo:
        d = self.staging_dir
        try:
            if not self._ids:
                raise InputError(f"{self.path}: no frames were added")
            np.savetxt(d / "cam_K.txt", self.K, fmt="%.10g")
            meta = self.meta
            if not meta.created:
                meta = dataclasses.replace(meta, created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
            (d / "meta.json").write_text(json.dumps(meta.to_dict(), indent=2, default=_json_default) + "\n")
            open_demo(d, check="full")
            _move_into_place(d, self.path, self.overwrite)
        except BaseException:
            self.abort()
            raise
        self._tmp = None
        return open_demo(self.path)


def _move_into_place(src: Path, dst: Path, overwrite: bool) -> None:
    """Rename ``src`` to ``dst``; an existing ``dst`` is kept aside until the rename succeeded."""
    if dst.exists():
        if not overwrite:
            raise DemoFormatError(dst, "already exists (pass overwrite=True / --overwrite to replace it)")
        aside = dst.parent / f".{dst.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(dst, aside)
        try:
            os.replace(src, dst)
        except BaseException:
            os.replace(aside, dst)
            raise
        shutil.rmtree(aside, ignore_errors=True)
    else:
        os.replace(src, dst)


def staged_folder(path: str | Path, overwrite: bool = False):
    """Context manager for writers of whole folders (e.g. a synthetic scene with demo/live/truth).

    Yields a hidden sibling folder to fill; on a clean exit it replaces ``path`` (only if
    ``overwrite``), on an exception it is deleted and ``path`` stays as it was.
    """
    return _StagedFolder(Path(path), overwrite)


class _StagedFolder:
    def __init__(self, path: Path, overwrite: bool):
        self.path = path
        self.overwrite = overwrite
        if path.exists() and not overwrite:
            raise DemoFormatError(path, "already exists (pass --overwrite to replace it)")
        self.tmp = path.parent / f".{path.name}.partial-{uuid.uuid4().hex[:8]}"

    def __enter__(self) -> Path:
        self.tmp.mkdir(parents=True)
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return
        try:
            _move_into_place(self.tmp, self.path, self.overwrite)
        except BaseException:
            shutil.rmtree(self.tmp, ignore_errors=True)
            raise


def assemble_demo(out: str | Path, rgb_files: list[str | Path], depth_files: list[str | Path],
                  pose_files: list[str | Path], K, meta: DemoMeta | None = None,
                  mask_files: Mapping[str, list[str | Path | None]] | None = None,
                  overwrite: bool = False) -> Demo:
    """Arrange loose HRT1 files (colour, uint16 depth, RT_camera npz) into a demo folder.

    Files are copied byte for byte (a PNG-encoded ".jpg" stays as it was) under their own frame
    numbers, taken from the colour file stems; every file is checked first.
    """
    if not (len(rgb_files) == len(depth_files) == len(pose_files)) or not rgb_files:
        raise InputError(
            f"assemble_demo: need the same non-zero number of rgb/depth/pose files, "
            f"got {len(rgb_files)}/{len(depth_files)}/{len(pose_files)}"
        )
    K = check_intrinsics(K, "K")
    for r, d, p in zip(rgb_files, depth_files, pose_files):
        read_rgb(Path(r))
        read_depth_mm(Path(d))
        read_pose(Path(p))
    with staged_folder(out, overwrite) as tmp:
        for sub in ("rgb", "depth", "pose"):
            (tmp / sub).mkdir()
        ids = []
        for r, d, p in zip(rgb_files, depth_files, pose_files):
            r, d, p = Path(r), Path(d), Path(p)
            fid = r.stem if _FRAME_RE.match(r.stem) else f"{len(ids):06d}"
            ids.append(fid)
            shutil.copyfile(r, tmp / "rgb" / f"{fid}{r.suffix.lower()}")
            shutil.copyfile(d, tmp / "depth" / f"{fid}.png")
            shutil.copyfile(p, tmp / "pose" / f"{fid}.npz")
        for obj, files in (mask_files or {}).items():
            for fid, m in zip(ids, files):
                if m is not None:
                    (tmp / "out" / "masks" / obj).mkdir(parents=True, exist_ok=True)
                    mask = read_mask(Path(m))
                    (tmp / "out" / "masks" / obj / f"{fid}.png").write_bytes(
                        encode_png(mask.astype(np.uint8) * 255))
        np.savetxt(tmp / "cam_K.txt", K, fmt="%.10g")
        if meta is not None:
            (tmp / "meta.json").write_text(json.dumps(meta.to_dict(), indent=2, default=_json_default) + "\n")
        open_demo(tmp, check="full")
    return open_demo(out)
