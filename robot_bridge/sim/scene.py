"""The simulated robot's world and head camera: a table with a task's objects, ray cast.

World frame = the simulated robot's ``odom`` frame {w} (z up); the robot starts at its
``base_start`` pose in it. Objects come from a synthetic task (:mod:`pipeline.synth.tasks`), placed
on a table whose top is at ``table_height`` [m]: ``T_wo = Tz(table_height) @ T_b_o_demo`` (the
task samples object poses in front of a base at the origin, which is where the robot starts by
default).

The camera is pluggable: anything with ``K``, ``width``, ``height`` and
``render(T_wc, object_poses) -> (rgb uint8 (H, W, 3), depth_mm uint16 (H, W))`` is a
:class:`CameraSource`. :class:`SynthCamera` renders with the foundation's ray caster
(:class:`pipeline.synth.raycast.RayCaster`): the static part (floor, table, objects that are not
attached to the gripper and have not moved) is rendered once per camera pose and reused; what
moves is drawn on top each frame.
"""
from __future__ import annotations

import dataclasses
import logging
import threading
from typing import Protocol

import numpy as np

from pipeline.geometry import invert, make_T

log = logging.getLogger(__name__)


class CameraSource(Protocol):
    K: np.ndarray
    width: int
    height: int

    def render(self, T_wc: np.ndarray, object_poses: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        ...


@dataclasses.dataclass
class SimObject:
    """One movable object of the world: its geometry (a synth SceneObject) and pose T_wo."""

    name: str
    obj: object  # pipeline.synth.tasks.SceneObject
    T_wo: np.ndarray
    graspable: bool

    @property
    def grasp_width(self) -> float:
        return float(getattr(self.obj, "grasp_width", 0.0))

    def T_w_pinch(self) -> np.ndarray | None:
        T_op = getattr(self.obj, "T_o_pinch", None)
        return None if T_op is None else self.T_wo @ T_op


@dataclasses.dataclass
class Table:
    centre_xy: tuple[float, float] = (0.85, 0.0)  # [m] in the world
    half_xy: tuple[float, float] = (0.33, 0.6)  # [m]
    height: float = 0.72  # [m] top surface
    thickness: float = 0.03  # [m]

    def contains_xy(self, p) -> bool:
        return (abs(p[0] - self.centre_xy[0]) <= self.half_xy[0]
                and abs(p[1] - self.centre_xy[1]) <= self.half_xy[1])


@dataclasses.dataclass
class SimWorld:
    """Table + objects; ``task`` and ``seed`` say where they came from."""

    task: str
    seed: int
    table: Table
    objects: dict[str, SimObject]
    goal: object | None = None  # pipeline.synth.tasks.Goal of the task
    T_w_o2_initial: np.ndarray | None = None

    @classmethod
    def from_task(cls, task: str = "box_on_plate", seed: int = 0, table_height: float = 0.72) -> SimWorld:
        from pipeline.synth.tasks import get_task

        inst = get_task(task).sample(np.random.default_rng(seed))
        T_wt = make_T(t=[0.0, 0.0, table_height])
        objects = {inst.manipulated.name: SimObject(inst.manipulated.name, inst.manipulated,
                                                    T_wt @ inst.T_b_o1_demo, True)}
        if inst.secondary is not None:
            objects[inst.secondary.name] = SimObject(inst.secondary.name, inst.secondary,
                                                     T_wt @ inst.T_b_o2_demo, False)
        w = cls(task, seed, Table(height=table_height), objects, inst.goal)
        w.T_w_o2_initial = (objects[inst.secondary.name].T_wo.copy() if inst.secondary is not None
                            else objects[inst.manipulated.name].T_wo.copy())
        return w

    def poses(self) -> dict[str, np.ndarray]:
        return {n: o.T_wo.copy() for n, o in self.objects.items()}

    def support_height(self, name: str, p_w) -> float:
        """Height [m] of the highest surface under ``p_w`` (xy) other than object ``name``'s own."""
        best = self.table.height if self.table.contains_xy(p_w) else 0.0
        for other in self.objects.values():
            if other.name == name:
                continue
            d = np.linalg.norm(np.asarray(p_w[:2]) - other.T_wo[:2, 3])
            if d <= float(getattr(other.obj, "footprint", 0.0)):
                best = max(best, float(other.T_wo[2, 3]) + float(getattr(other.obj, "support_z", 0.0)))
        return best


class SynthCamera:
    """Head camera of ``world`` rendered with the synth ray caster (Fetch intrinsics, 640x480)."""

    def __init__(self, world: SimWorld, width: int | None = None, height: int | None = None, seed: int = 0):
        from pipeline.synth import camera as cam
        from pipeline.synth import primitives as P
        from pipeline.synth import textures as TX
        from pipeline.synth.raycast import RayCaster

        self.world = world
        self.width = int(width or cam.WIDTH)
        self.height = int(height or cam.HEIGHT)
        K = cam.fetch_K()
        if (self.width, self.height) != (cam.WIDTH, cam.HEIGHT):
            K = K.copy()
            K[0] *= self.width / cam.WIDTH
            K[1] *= self.height / cam.HEIGHT
        self.K = K
        self._rc = RayCaster(K, self.width, self.height, background_rgb=(0.55, 0.6, 0.65))
        rng = np.random.default_rng(seed)
        self._mats = {"floor": TX.Material(TX.floor_texture(rng), "metric", 2.0),
                      "wall": TX.Material(TX.wall_texture(rng), "metric", 2.0),
                      "wood": TX.Material(TX.wood_texture(rng), "metric", 1.0)}
        for name, o in world.objects.items():
            self._mats[getattr(o.obj, "material", name)] = TX.Material(TX.object_texture(rng))
        t = world.table
        cx, cy = t.centre_xy
        hx, hy = t.half_xy
        self._static = [P.plane("floor", np.eye(4), "floor", "background"),
                        P.plane("wall", make_T(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float),
                                               [cx + hx + 1.5, 0, 0]), "wall", "background"),
                        P.box("table.top", [hx, hy, t.thickness / 2],
                              make_T(t=[cx, cy, t.height - t.thickness / 2]), "wood", "table")]
        leg_h = (t.height - t.thickness) / 2
        for sx in (-1, 1):
            for sy in (-1, 1):
                self._static.append(P.box(f"table.leg{sx}{sy}", [0.025, 0.025, leg_h],
                                          make_T(t=[cx + sx * (hx - 0.05), cy + sy * (hy - 0.05), leg_h]),
                                          "wood", "table"))
        self._lock = threading.Lock()
        self._cache_key: bytes | None = None
        self._cache = None
        self.renders = 0
        self.static_renders = 0

    def _object_prims(self, poses: dict[str, np.ndarray]):
        prims = []
        for name, o in self.world.objects.items():
            prims += o.obj.primitives(poses.get(name, o.T_wo), True)
        return prims

    def render(self, T_wc: np.ndarray, object_poses: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        T_cw = invert(np.asarray(T_wc, np.float64))
        key = np.round(T_cw, 6).tobytes()
        with self._lock:
            if key != self._cache_key:
                self._cache = self._rc.render(self._static, T_cw, self._mats)
                self._cache_key = key
                self.static_renders += 1
            prims = self._static + self._object_prims(object_poses)
            buf = self._rc.render(prims, T_cw, self._mats, indices=range(len(self._static), len(prims)),
                                  base=self._cache)
            self.renders += 1
        rgb = (np.clip(buf.rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        d = buf.depth
        depth_mm = np.where(np.isfinite(d) & (d < 65.0), np.round(d * 1000.0), 0).astype(np.uint16)
        return rgb, depth_mm
