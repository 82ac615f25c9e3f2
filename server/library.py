"""The console's demo library: list, detail, frame images, import, delete (to trash) and restore.

Demos live in ``DATA/demos/<name>/`` in the demo layout (DESIGN.md §4); deleted ones move to
``DATA/trash/<name>@<time>/`` until purged. Names are checked against :data:`NAME_RE` before they
touch the file system (no path traversal). Images are rendered on demand and kept in a small
LRU cache; nothing here writes into a demo folder.
"""
from __future__ import annotations

import collections
import copy
import io
import json
import re
import shutil
import threading
import time
import zipfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.demo_store import open_demo
from pipeline.errors import DemoFormatError, HRT1Error

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,79}$")
IMAGE_KINDS = ("colour", "depth", "overlay", "thumb")


class LibraryError(HRT1Error):
    def __init__(self, message: str, status: int = 422):
        self.status = status
        super().__init__(message)


def check_name(name: str, what: str = "demo name") -> str:
    if not isinstance(name, str) or not NAME_RE.match(name) or ".." in name:
        raise LibraryError(f"{what} {name!r} is not allowed: use letters, digits, '_', '-', '.' "
                           "(up to 80, starting with a letter or digit, no '..')", 422)
    return name


class _LRU:
    def __init__(self, size: int):
        self.size = size
        self._d: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return self._d[key]
        return None

    def put(self, key, value) -> None:
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._d.clear()


def _mtime(p: Path) -> int:
    try:
        return p.stat().st_mtime_ns
    except OSError:
        return 0


class Library:
    def __init__(self, data: Path):
        self.data = Path(data)
        self.demos_dir = self.data / "demos"
        self.trash_dir = self.data / "trash"
        self.demos_dir.mkdir(parents=True, exist_ok=True)
        self.trash_dir.mkdir(parents=True, exist_ok=True)
        self._images = _LRU(512)
        self._summaries: dict[str, tuple[tuple, dict]] = {}
        self._details: dict[str, tuple[tuple, dict]] = {}
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ reading

    def path(self, name: str) -> Path:
        check_name(name)
        p = self.demos_dir / name
        if not p.is_dir():
            raise LibraryError(f"demo {name!r} not found", 404)
        return p

    def _stamp(self, p: Path) -> tuple:
        out = p / "out"
        return (_mtime(p), _mtime(p / "meta.json"), _mtime(p / "rgb"), _mtime(out), _mtime(out / "masks"),
                _mtime(out / "hands.npz"), _mtime(out / "transfer" / "latest.json"))

    def list(self) -> list[dict]:
        out = []
        for p in sorted(self.demos_dir.iterdir()):
            if p.name.startswith(".") or not p.is_dir() or not NAME_RE.match(p.name):
                continue
            out.append(self.summary(p.name))
        return out

    def summary(self, name: str) -> dict:
        p = self.path(name)
        stamp = self._stamp(p)
        cached = self._summaries.get(name)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        try:
            demo = open_demo(p, check="structure")
            s = {"name": name, "ok": True, "frames": demo.num_frames, "task": demo.meta.task,
                 "objects": dict(demo.meta.objects), "role": demo.meta.extra.get("role", "demo"),
                 "fps": demo.meta.fps, "created": demo.meta.created,
                 "synthetic": bool(demo.meta.extra.get("synthetic", False)),
                 "truth": (p.resolve().parent / "truth" / "truth.json").is_file(),
                 "derived": self._derived(demo), "thumbnail": f"/api/demos/{name}/frames/0/thumb.jpg"}
        except DemoFormatError as exc:
            s = {"name": name, "ok": False, "error": str(exc), "frames": 0, "derived": {}}
        self._summaries[name] = (stamp, s)
        return s

    def _derived(self, demo) -> dict:
        out = demo.out_dir
        d: dict[str, Any] = {"masks": demo.mask_objects(), "hands": (out / "hands.npz").is_file(),
                             "transfer": None}
        latest = out / "transfer" / "latest.json"
        if latest.is_file():
            try:
                key = json.loads(latest.read_text())["dir"]
                summ = out / "transfer" / key / "transfer.json"
                d["transfer"] = {"key": key, **(json.loads(summ.read_text()) if summ.is_file() else {})}
            except (OSError, ValueError, KeyError):
                d["transfer"] = {"error": "unreadable out/transfer/latest.json"}
        return d

    def detail(self, name: str) -> dict:
        p = self.path(name)
        s = dict(self.summary(name))
        if not s.get("ok"):
            return s
        stamp = self._stamp(p)
        cached = self._details.get(name)
        if cached is None or cached[0] != stamp:  # the page polls this: open the demo only when it changed
            demo = open_demo(p, check="structure")
            cached = (stamp, {"frame_ids": demo.frame_ids, "K": demo.K.tolist(), "meta": demo.meta.to_dict(),
                              "image_size": list(demo.image_size[::-1]),
                              "images": {k: f"/api/demos/{name}/frames/{{i}}/{k}.jpg" for k in IMAGE_KINDS}})
            self._details[name] = cached
        s.update(copy.deepcopy(cached[1]))
        return s

    # ------------------------------------------------------------------ images

    def cached_image(self, name: str, index: int, kind: str) -> bytes | None:
        """The JPEG if it is cached and the demo has not changed since (a few stat() calls), else None."""
        if kind not in IMAGE_KINDS:
            return None
        return self._images.get((name, index, kind, self._stamp(self.path(name))))

    def image(self, name: str, index: int, kind: str) -> bytes:
        if kind not in IMAGE_KINDS:
            raise LibraryError(f"image kind {kind!r} unknown; use one of {', '.join(IMAGE_KINDS)}", 404)
        p = self.path(name)
        key = (name, index, kind, self._stamp(p))
        hit = self._images.get(key)
        if hit is not None:
            return hit
        demo = open_demo(p, check="structure")
        if not 0 <= index < demo.num_frames:
            raise LibraryError(f"frame {index} out of range: demo {name!r} has frames 0..{demo.num_frames - 1}", 404)
        img = self._render(demo, index, kind)
        quality = 70 if kind == "thumb" else 85
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise LibraryError("JPEG encoding failed", 500)
        data = buf.tobytes()
        self._images.put(key, data)
        return data

    def _render(self, demo, i: int, kind: str) -> np.ndarray:
        from pipeline import viz

        if kind == "depth":
            return viz.colourise_depth(demo.depth_m(i))
        rgb = demo.rgb(i)
        if kind == "thumb":
            h, w = rgb.shape[:2]
            return cv2.resize(rgb, (160, max(1, round(160 * h / w))), interpolation=cv2.INTER_AREA)
        if kind == "colour":
            return rgb
        masks = [demo.mask(o, i) for o in demo.mask_objects()]
        img = viz.overlay_masks(rgb, masks)
        hands = self._hands(demo)
        if hands is not None and i < len(hands) and np.all(np.isfinite(hands[i])):
            img = viz.draw_hand(img, viz.project(demo.K, hands[i]))
        T_ce = self._gripper(demo)
        if T_ce is not None and i < len(T_ce) and np.all(np.isfinite(T_ce[i])):
            img = viz.draw_axes(img, demo.K, T_ce[i], length=0.06)
        return img

    def _hands(self, demo) -> np.ndarray | None:
        p = demo.out_dir / "hands.npz"
        key = ("hands", str(p), _mtime(p))
        hit = self._images.get(key)
        if hit is not None or not p.is_file():
            return hit
        try:
            with np.load(p, allow_pickle=False) as z:
                kp = np.asarray(z["keypoints_3d"], float)
        except Exception:  # noqa: BLE001 - an unreadable file draws no hand
            return None
        self._images.put(key, kp)
        return kp

    def _gripper(self, demo) -> np.ndarray | None:
        latest = demo.out_dir / "transfer" / "latest.json"
        key = ("grip", str(latest), _mtime(latest))
        hit = self._images.get(key)
        if hit is not None or not latest.is_file():
            return hit
        try:
            from pipeline.grasp.io import read_transfer

            T = read_transfer(demo.root)["T_ce"]
        except Exception:  # noqa: BLE001
            return None
        self._images.put(key, T)
        return T

    # ------------------------------------------------------------------ import / delete

    def import_zip(self, data: bytes, name: str | None, max_bytes: int, overwrite: bool = False) -> dict:
        """A zipped demo folder (the layout at the zip's root or inside one top folder)."""
        try:
            zf = zipfile.ZipFile(io.BytesIO(data))
        except zipfile.BadZipFile:
            raise LibraryError("the upload is not a zip file (zip the demo folder: rgb/, depth/, pose/, "
                               "cam_K.txt, meta.json)", 422) from None
        infos = zf.infolist()
        total = sum(i.file_size for i in infos)
        if total > 4 * max_bytes:
            raise LibraryError(f"the zip expands to {total / 2**20:.0f} MiB, over the limit of "
                               f"{4 * max_bytes / 2**20:.0f} MiB", 413)
        names = [i.filename for i in infos]
        for n in names:
            parts = Path(n).parts
            if n.startswith("/") or "\\" in n or any(p == ".." for p in parts) or (parts and ":" in parts[0]):
                raise LibraryError(f"the zip holds an unsafe path {n!r} (absolute or with '..')", 422)
        for i in infos:
            if (i.external_attr >> 16) & 0o170000 == 0o120000:
                raise LibraryError(f"the zip holds a symbolic link {i.filename!r}", 422)
        tops = {Path(n).parts[0] for n in names if Path(n).parts}
        prefix = ""
        if "cam_K.txt" not in tops and len(tops) == 1:
            prefix = next(iter(tops)) + "/"
        if name is None:
            name = prefix.rstrip("/") or "imported"
        check_name(name)
        dst = self.demos_dir / name
        if dst.exists() and not overwrite:
            raise LibraryError(f"demo {name!r} already exists (choose another name)", 409)
        tmp = self.demos_dir / f".{name}.upload-{int(time.time() * 1000)}"
        try:
            tmp.mkdir(parents=True)
            for i in infos:
                if i.is_dir() or not i.filename.startswith(prefix):
                    continue
                rel = i.filename[len(prefix):]
                if not rel:
                    continue
                target = (tmp / rel).resolve()
                if tmp.resolve() not in target.parents:
                    raise LibraryError(f"the zip holds an unsafe path {i.filename!r}", 422)
                target.parent.mkdir(parents=True, exist_ok=True)
                with zf.open(i) as src, open(target, "wb") as f:
                    shutil.copyfileobj(src, f)
            try:
                demo = open_demo(tmp, check="full")
            except DemoFormatError as exc:
                problem = str(exc).replace(str(tmp), name)
                raise LibraryError(f"not a demo: {problem}", 422) from None
            n_frames = demo.num_frames
            if dst.exists():
                shutil.rmtree(dst)
            tmp.rename(dst)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        self._images.clear()
        return {"name": name, "frames": n_frames}

    def delete(self, name: str, confirm: str | None) -> dict:
        p = self.path(name)
        if confirm != name:
            raise LibraryError(f"deleting demo {name!r} must be confirmed: repeat its name as ?confirm={name} "
                               "(it goes to the trash and can be restored until purged)", 409)
        tid = f"{name}@{time.strftime('%Y%m%d-%H%M%S')}-{int(time.time() * 1000) % 1000:03d}"
        p.rename(self.trash_dir / tid)
        self._summaries.pop(name, None)
        self._details.pop(name, None)
        self._images.clear()
        return {"deleted": name, "trash_id": tid, "restore": f"/api/trash/{tid}/restore"}

    def trash(self) -> list[dict]:
        out = []
        for p in sorted(self.trash_dir.iterdir()):
            if p.is_dir() and "@" in p.name:
                out.append({"trash_id": p.name, "name": p.name.split("@")[0], "deleted": p.name.split("@")[1]})
        return out

    def _trash_path(self, tid: str) -> Path:
        name, _, when = tid.partition("@")
        check_name(name, "trash id")
        if not re.match(r"^[0-9-]+$", when):
            raise LibraryError(f"trash id {tid!r} is not valid", 422)
        p = self.trash_dir / tid
        if not p.is_dir():
            raise LibraryError(f"trash item {tid!r} not found", 404)
        return p

    def restore(self, tid: str, name: str | None = None) -> dict:
        p = self._trash_path(tid)
        name = check_name(name or tid.split("@")[0])
        dst = self.demos_dir / name
        if dst.exists():
            raise LibraryError(f"demo {name!r} exists again; restore under another name (?name=...)", 409)
        p.rename(dst)
        return {"restored": name}

    def purge(self, tid: str, confirm: str | None) -> dict:
        p = self._trash_path(tid)
        if confirm != tid:
            raise LibraryError(f"purging {tid!r} deletes it for good: confirm with ?confirm={tid}", 409)
        shutil.rmtree(p)
        return {"purged": tid}
