"""Synthetic scenes with ground truth (``hrt1 synth``): an analytic ray caster over primitives,
procedural textures, a pinching human hand, a Kinect-like depth noise model and eight tasks.

Entry points: :func:`generate` (write a scene), :func:`plan_scene` (the geometry only),
:func:`goal_satisfied` (score a task's goal), :data:`TASKS`, and :func:`load_truth`.
The truth format is documented in :mod:`pipeline.synth.generate`.
"""
from .generate import (
    DEFAULT_FRAMES,
    DEFAULT_LIVE_FRAMES,
    SynthConfig,
    SynthResult,
    generate,
    plan_scene,
    sample_live_placement,
)
from .tasks import TASKS, Goal, get_task, goal_satisfied
from .truth import Truth, load_truth

__all__ = [
    "DEFAULT_FRAMES",
    "DEFAULT_LIVE_FRAMES",
    "TASKS",
    "Goal",
    "SynthConfig",
    "SynthResult",
    "Truth",
    "generate",
    "get_task",
    "goal_satisfied",
    "load_truth",
    "plan_scene",
    "sample_live_placement",
]
