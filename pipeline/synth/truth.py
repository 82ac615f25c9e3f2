"""Reading a synthetic scene's ground truth (``<scene>/truth/``; format in ``generate.py``)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import DemoFormatError
from .hand import BONES
from .primitives import Primitive


class Truth:
    """``truth.json`` as ``.info`` and the arrays of ``demo.npz`` / ``live.npz`` as ``.demo`` / ``.live``."""

    def __init__(self, root: Path, info: dict[str, Any], demo: dict[str, np.ndarray], live: dict[str, np.ndarray]):
        self.root = root
        self.info = info
        self.demo = demo
        self.live = live

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.info["K"], dtype=np.float64)

    @property
    def object_names(self) -> list[str]:
        return [o["name"] for o in self.info["objects"]]

    @property
    def grasp_frame(self) -> int:
        return int(self.info["grasp_frame"])

    @property
    def release_frame(self) -> int:
        return int(self.info["release_frame"])

    def delta_T(self, obj: str) -> np.ndarray:
        return np.asarray(self.info["delta_T"][obj], dtype=np.float64)

    def mask(self, part: str, i: int, obj: str, amodal: bool = False) -> np.ndarray:
        """(H, W) bool mask of ``obj`` in frame i of ``part`` ("demo" or "live")."""
        arr = getattr(self, part)["amodal" if amodal else "masks"]
        W = int(self.info["image_size"][0])
        k = self.object_names.index(obj)
        return np.unpackbits(arr[i, k], axis=-1)[:, :W].astype(bool)

    def primitives(self, part: str, i: int) -> list[Primitive]:
        """The scene's primitives at frame i of ``part`` (world frame), as rendered."""
        desc = self.info["scene"]["primitives" if part == "demo" else "live_primitives"]
        arrays = getattr(self, part)
        return [Primitive(d["name"], d["kind"], arrays["prim_size"][i, j], arrays["prim_T_wp"][i, j],
                          d["material"], d["owner"], d["dynamic"], tuple(d.get("uv_offset", (0.0, 0.0))))
                for j, d in enumerate(desc)]

    def draw_overlay(self, rgb: np.ndarray, i: int) -> np.ndarray:
        """Demo frame i with the true hand skeleton and the ideal gripper axes drawn on it."""
        img = np.ascontiguousarray(rgb.copy())
        kp = self.demo["hand_kp_2d"][i]
        for a, b in BONES:
            cv2.line(img, tuple(round(v) for v in kp[a]), tuple(round(v) for v in kp[b]),
                     (255, 255, 255), 1, cv2.LINE_AA)
        for j, p in enumerate(kp):
            colour = (255, 80, 80) if j in (4, 8) else (80, 255, 80)
            cv2.circle(img, (round(p[0]), round(p[1])), 2, colour, -1, cv2.LINE_AA)
        T = self.demo["T_ce"][i]
        K = self.K
        pts = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]], float) @ T[:3, :3].T + T[:3, 3]
        if np.all(pts[:, 2] > 0.05):
            uv = pts[:, :2] / pts[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            o = tuple(round(v) for v in uv[0])
            for k, colour in ((1, (255, 0, 0)), (2, (0, 255, 0)), (3, (0, 0, 255))):
                cv2.line(img, o, tuple(round(v) for v in uv[k]), colour, 2, cv2.LINE_AA)
        return img


def load_truth(path: str | Path) -> Truth:
    """Open ``<scene>/truth`` (or the scene folder itself)."""
    root = Path(path)
    if (root / "truth").is_dir():
        root = root / "truth"
    info_path = root / "truth.json"
    if not info_path.is_file():
        raise DemoFormatError(info_path, "missing (not a synthetic scene's truth folder)")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise DemoFormatError(info_path, f"not valid JSON ({exc})") from None
    arrays = {}
    for part in ("demo", "live"):
        p = root / f"{part}.npz"
        if not p.is_file():
            raise DemoFormatError(p, "missing")
        with np.load(p, allow_pickle=False) as data:
            arrays[part] = {k: data[k] for k in data.files}
    return Truth(root, info, arrays["demo"], arrays["live"])
