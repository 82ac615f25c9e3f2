"""The live world of one trial: the demo's objects at a new placement, the simulated Fetch, its head camera.

World frame {w} = the synthetic scene's world (z up, table around the origin) = the simulated
robot's odom frame at the start (its odometry starts at the true base pose). The objects are the
demo's own (:class:`pipeline.synth.tasks.SceneObject`, same sizes and textures), so the live
frames look like the demo to the alignment, as real objects do.

The head camera renders with the synthetic scene's ray caster, materials, Kinect-like depth noise
and JPEG (as ``hrt1 synth`` renders its live frames): :func:`capture` points the head at the
objects from wherever the robot truly is, renders N frames and writes a live folder in the demo
layout (``pose/`` holds T_bc from the head's kinematics, which the robot knows exactly; the base
pose is not in the folder: the pipeline never sees the truth).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..geometry import invert, planar_T


@dataclasses.dataclass
class Placement:
    """Where things stand at the start of a trial (world frame)."""

    seed: int
    T_wb: np.ndarray  # (4, 4) true base pose
    T_wo: dict[str, np.ndarray]  # object name -> (4, 4)


def sample_placement(plan, seed: int, back: tuple[float, float] = (0.0, 0.0), turn: float = 0.0) -> Placement:
    """A new placement of the robot base and the objects (the synthetic live placement), the robot
    then moved ``back`` [m] (uniform range) further back along its heading and turned by up to
    ``turn`` [rad], so that it must drive to a base pose from where it can do the task."""
    import importlib

    G = importlib.import_module("pipeline.synth.generate")  # the module (the package exports a function of that name)
    fn = getattr(G, "sample_live_placement", None)
    if fn is not None:
        T_wb, T_wo = fn(plan, seed)
    else:  # older generators: the default live placement with this seed
        rng = np.random.default_rng([plan.seed, 5, 1000 + seed])
        T_wo0 = [plan.T_wo_demo[0, k] for k in range(len(plan.objects))]
        T_wb, T_wo = G._sample_live(rng, plan.robot["demo"]["T_wb"], plan.table, plan.objects, T_wo0)
    rng = np.random.default_rng([int(seed), 77])
    d, yaw = rng.uniform(*back), rng.uniform(-turn, turn)
    T_wb = np.asarray(T_wb, float) @ planar_T(-d, rng.uniform(-0.5, 0.5) * d, 0.0) @ planar_T(0.0, 0.0, yaw)
    return Placement(int(seed), T_wb, {o.name: np.asarray(T, float) for o, T in zip(plan.objects, T_wo)})


def planar(T: np.ndarray) -> tuple[float, float, float]:
    return float(T[0, 3]), float(T[1, 3]), float(np.arctan2(T[1, 0], T[0, 0]))


def make_sim(plan, placement: Placement, odom_noise: float, odom_seed: int, control_rate: float = 100.0,
             odom_bias: tuple[float, float] = (0.0, 0.0)):
    """The simulated Fetch (robot_bridge.sim.fetch.SimFetch) at the placement, torso and arm as in the demo."""
    from robot_bridge.sim.config import SimConfig
    from robot_bridge.sim.fetch import SimFetch
    from robot_bridge.sim.scene import SimObject, SimWorld, Table

    t = plan.table
    objects = {}
    for k, o in enumerate(plan.objects):
        objects[o.name] = SimObject(o.name, o, placement.T_wo[o.name].copy(), graspable=(k == 0))
    world = SimWorld(plan.task, int(plan.seed), Table(centre_xy=tuple(t.centre_xy), half_xy=(t.hx, t.hy),
                                                      height=t.height, thickness=t.thickness),
                     objects, plan.inst.goal)
    world.T_w_o2_initial = (placement.T_wo[plan.objects[1].name].copy() if len(plan.objects) > 1
                            else placement.T_wo[plan.objects[0].name].copy())
    cfg = SimConfig(control_rate=control_rate, camera_fps=0.0, odom_noise=odom_noise, odom_seed=odom_seed,
                    odom_bias=tuple(odom_bias), base_start=planar(placement.T_wb), task=plan.task, table_height=t.height)
    sim = SimFetch(cfg, world=world)
    sim.q[sim._col[sim.model.torso_joint]] = float(plan.robot["live"]["torso"])
    return sim


def look_at_objects(sim, names, aim_b: np.ndarray | None = None) -> tuple[float, float, np.ndarray]:
    """Point the simulated head: at ``aim_b`` (base_link, where the robot believes the objects
    are: the last look's estimate moved by odometry) or, without it, at the objects' true mean
    3 cm up (the first look: the operator points the head at the table). Sets pan/tilt,
    returns (pan, tilt, T_bc)."""
    from ..synth import camera as cam
    from ..synth.generate import get_robot

    robot, _, _ = get_robot()
    if aim_b is not None:
        look_b = np.asarray(aim_b, dtype=np.float64)
    else:
        T_bw = invert(sim.T_wb())
        look_w = np.mean([sim.world.objects[n].T_wo[:3, 3] for n in names], axis=0) + np.array([0.0, 0.0, 0.03])
        look_b = T_bw[:3, :3] @ look_w + T_bw[:3, 3]
    torso = float(sim.q[sim._col[sim.model.torso_joint]])
    pan, tilt, T_bc = cam.point_head_at(robot, torso, look_b)
    sim.q[sim._col["head_pan_joint"]] = pan
    sim.q[sim._col["head_tilt_joint"]] = tilt
    return pan, tilt, T_bc


def capture(plan, sim, out: Path, frames: int, noise_seed: int,
            aim_b: np.ndarray | None = None) -> tuple[Path, np.ndarray, dict[str, np.ndarray]]:
    """Render ``frames`` live frames from the robot's true pose into ``out`` (a demo-layout folder),
    the head pointed as :func:`look_at_objects` (``aim_b``) says.

    Returns (folder, T_bc used, true visible masks of frame 0 by object: for the operator's prompt
    boxes only; the pipeline segments the frames itself).
    """
    from ..demo_store import DemoMeta, DemoWriter
    from ..synth.generate import SceneRenderer, _background

    names = [o.name for o in plan.objects]
    _, _, T_bc = look_at_objects(sim, names, aim_b)
    T_wb = sim.T_wb()
    prims = _background() + plan.table.primitives()
    for o in plan.objects:
        prims += o.primitives(sim.world.objects[o.name].T_wo, dynamic=False)
    live = dict(plan.robot["live"], T_wb=T_wb, T_bc=T_bc, T_wc=T_wb @ T_bc)
    view = dataclasses.replace(plan, seed=int(noise_seed), robot={**plan.robot, "live": live}, prims_live=prims,
                               T_wo_live=np.stack([sim.world.objects[n].T_wo for n in names]))
    renderer = SceneRenderer(view)
    meta = DemoMeta(task=plan.task, objects={"manipulated": names[0], "secondary": names[1] if len(names) > 1 else None},
                    fps=plan.config.fps, robot="fetch", extra={"synthetic": True, "role": "live", "e2e": True})
    masks0 = {}
    with DemoWriter(out, plan.K, meta, overwrite=True, jpeg_quality=plan.config.jpeg_quality) as w:
        for i in range(frames):
            fr = renderer.live_frame(i)
            w.add_frame(fr.rgb, fr.depth_mm, T_bc)
            if i == 0:
                masks0 = {n: fr.masks[k] for k, n in enumerate(names)}
    return Path(out), T_bc, masks0


def T_w_gripper(sim) -> np.ndarray:
    return sim.T_wb() @ sim.T_be()
