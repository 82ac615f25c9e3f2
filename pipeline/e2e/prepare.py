"""Each task's one demo, processed once by the full pipeline with the embedded defaults.

1. ``hrt1 synth``: the task's scene (seed ``demo_seed``), its demo rendered (RGB-D + hand).
2. Video understanding: object masks from a box prompt on the first frame (the classical
   segmenter; the scene's true masks are moved aside, never used), hands from the synthetic truth
   through the oracle backend with HaMeR-like noise (``hand_noise_px`` 2D noise, a depth bias in
   ``hand_depth_bias``), then the depth alignment of the paper's Eq. 1 and the temporal filter.
   (MediaPipe, the default hand backend, finds the rendered hand on too few frames to be the
   benchmark's hands; see the README's status.)
3. Grasp transfer through the UGCS (defaults): the demo gripper trajectory T_ce,i.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from .config import E2EConfig


@dataclasses.dataclass
class PreparedDemo:
    task: str
    root: Path  # scene folder (demo/, live/, truth/)
    plan: object  # pipeline.synth.generate.ScenePlan (the truth: for placements and scoring only)
    names: list[str]  # [manipulated, secondary?]
    T_ce: np.ndarray  # (F, 4, 4) demo gripper trajectory, camera frame
    width: np.ndarray  # (F,) [m]
    ok: np.ndarray  # (F,) bool
    grasp_frame: int | None
    release_frame: int | None
    seconds: dict[str, float]
    hands_valid: int

    @property
    def demo_root(self) -> Path:
        return self.root / "demo"


def prepare_demo(task: str, out: Path, cfg: E2EConfig) -> PreparedDemo:
    from ..demo_store import open_demo
    from ..grasp import TransferConfig, load_hands_npz, transfer, write_transfer
    from ..grasp.io import HANDS_FILE, transfer_params
    from ..objects.types import Prompt, mask_box
    from ..synth import SynthConfig, generate, plan_scene
    from ..synth.truth import load_truth
    from ..understand import UnderstandConfig, understand

    seconds = {}
    t0 = time.perf_counter()
    scfg = SynthConfig(frames=cfg.demo_frames, live_frames=cfg.live_frames)
    generate(task, cfg.demo_seed, out, scfg, overwrite=True)
    plan = plan_scene(task, cfg.demo_seed, scfg)
    seconds["render"] = time.perf_counter() - t0
    demo = open_demo(out / "demo", check="structure")
    truth = load_truth(out / "truth")
    prompts = {}
    for name in truth.object_names:
        b = mask_box(truth.mask("demo", 0, name))
        if b is not None:
            prompts[name] = Prompt(box=b)
    t0 = time.perf_counter()
    ucfg = UnderstandConfig(hands="oracle", objects="classical", resegment=True, oracle_noise_px=cfg.hand_noise_px,
                            oracle_depth_bias=tuple(cfg.hand_depth_bias), oracle_min_visible=cfg.hand_min_visible)
    res = understand(demo, ucfg, prompts)
    seconds["understand"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    hands = load_hands_npz(demo.out_dir / HANDS_FILE)
    tcfg = TransferConfig()
    tr = transfer(hands, tcfg, demo.meta.grasp_frame, demo.meta.release_frame)
    write_transfer(demo, tr, transfer_params(tcfg, str(demo.out_dir / HANDS_FILE), "ugcs"))
    seconds["transfer"] = time.perf_counter() - t0
    ok = np.asarray(tr.ok, bool)
    if ok.sum() < 2:
        raise InputError(f"{task}: the grasp transfer gave {int(ok.sum())} usable gripper poses")
    g, r = tr.events.grasp_frame, tr.events.release_frame
    return PreparedDemo(task, Path(out), plan, list(plan.object_names), np.asarray(tr.T_ce), np.asarray(tr.width),
                        ok, None if g is None else int(g), None if r is None else int(r), seconds,
                        int(res.hands.valid.sum()) if res.hands is not None else 0)
