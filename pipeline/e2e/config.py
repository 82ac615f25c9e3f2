"""Configuration of the end-to-end benchmark (one frozen dataclass; units in comments).

Paper values: M = 10 demo and N = 5 live frames for the alignment, 3 placements per task.
Everything else is ours and says so: the hand noise imitates HaMeR (the oracle backend's
defaults, DESIGN.md §5), the odometry noise is the simulated Fetch's multiplicative noise on
the measured v and ω (1 %, the sim's default) plus a scale error per trial (3 % on v, 5 % on ω,
standard deviations) so that the drift over a 0.3-1 m drive is a few centimetres and a degree or
two, as wheel odometry on a lab floor gives (per-step noise alone averages out).
"""
from __future__ import annotations

import dataclasses

from ..errors import InputError
from ..planning.planner import GIVE_WAY_M, GIVE_WAY_RAD

# the paper's task kinds that the synthetic scenes carry (pipeline.synth.tasks)
PAPER_TASKS: tuple[str, ...] = ("move_box", "box_on_plate", "toy_in_bin", "bottle_on_shelf",
                                "box_from_shelf", "bread_in_toaster", "ring_on_hook", "wipe_plate")
QUICK_TASKS: tuple[str, ...] = ("box_on_plate", "move_box")
METHODS: tuple[str, ...] = ("hrt1", "hrt1_open", "ditto")
METHOD_HELP = {
    "hrt1": "ours: Stage I, base motion, a second look from the new pose, Stage II, TOPP-RA",
    "hrt1_open": "ours open-loop after Stage I (as the paper): Stage II on the odometry-moved reference",
    "ditto": "DITTO-style: object-pose trajectory, antipodal grasp nearest the transferred one, IK per waypoint",
}


@dataclasses.dataclass(frozen=True)
class E2EConfig:
    tasks: tuple[str, ...] = PAPER_TASKS
    placements: int = 3  # new placements of objects and robot base per task (paper: 3)
    demo_seed: int = 0  # synthetic scene seed of each task's one demo
    placement_seed0: int = 100  # placement k uses seed placement_seed0 + k
    methods: tuple[str, ...] = METHODS
    demo_frames: int = 60  # [frames] of the rendered demo (6 s at 10 fps; ours)
    align_demo_frames: int = 10  # M (paper)
    live_frames: int = 5  # N (paper)
    hand_noise_px: float = 3.0  # [px] oracle hands: 2D keypoint noise (HaMeR-like; ours)
    hand_depth_bias: tuple[float, float] = (0.10, 0.25)  # [m] oracle hands: depth error range (HaMeR-like)
    hand_min_visible: int = 3  # oracle hands: reported when >= 3 keypoints are visible (HaMeR finds the hand
    #                            with a body-keypoint detector and completes self-occluded fingers; ours)
    odom_noise: float = 0.01  # [-] std of the per-step multiplicative noise on measured v, ω (the sim's default)
    odom_bias_std: tuple[float, float] = (0.03, 0.05)  # [-] std of the per-trial scale error of measured (v, ω):
    #                                                     the drift of real wheel odometry (ours)
    start_back: tuple[float, float] = (0.25, 0.6)  # [m] the robot starts this much further back than the
    #                                                synthetic live placement, so that the base really drives (ours)
    start_turn: float = 0.35  # [rad] and turned by up to this much
    drive_timeout: float = 60.0  # [s] simulated time to reach the Stage I pose
    control_rate: float = 100.0  # [Hz] simulated robot (as hrt1 sim-robot)
    grasp_dwell: float = 1.0  # [s] the arm rests while the gripper closes / opens
    path_tol: float = 0.05  # [m] the carried object's path vs the ideal one ("did what the demo did")
    lift_min: float = 0.01  # [m] grasp success: the object rises this much with the gripper
    base_retries: int = 2  # ours: times the closed loop may place the base again when the second look's
    #                        reference is out of reach from where the base stopped, or reached only by
    #                        giving way by more than:
    replace_max_trans: float = GIVE_WAY_M  # [m] ours: the plan's largest position deviation from its reference
    replace_max_rot: float = GIVE_WAY_RAD  # [rad] ours: and the largest rotation deviation
    first_look_base_only: bool = True  # ours: the closed loop's first look places only the base (its flags
    #                                    are recorded; the second look's flags stop the trial)
    flag_stops: bool = True  # a flagged alignment is a stop (the operator would check it)

    def __post_init__(self):
        if self.placements < 1:
            raise InputError(f"E2EConfig.placements must be >= 1, got {self.placements}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise InputError(f"unknown method(s) {bad}; known: {', '.join(METHODS)}")
        if self.demo_frames < 20:
            raise InputError(f"E2EConfig.demo_frames must be >= 20, got {self.demo_frames}")
        if self.odom_noise < 0:
            raise InputError(f"E2EConfig.odom_noise must be >= 0, got {self.odom_noise}")
