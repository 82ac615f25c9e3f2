"""Objects: prompt parsing, classical segmentation + tracking against synthetic ground truth."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.objects import ClassicalSegmenter, Prompt, iou, mask_box


def _scene(tmp_path_factory, task: str, seed: int, frames: int):
    from pipeline.synth import SynthConfig, generate

    out = tmp_path_factory.mktemp("objects") / task
    generate(task, seed, out, SynthConfig(frames=frames, live_frames=2))
    return out


def _tracked_ious(scene, names=None):
    """(truth, {object: per-frame IoU}) of the default tracker from first-frame boxes over the
    whole demo of ``scene`` (``names``: the objects tracked together, default all)."""
    from pipeline.demo_store import open_demo
    from pipeline.synth.truth import load_truth

    truth, demo = load_truth(scene), open_demo(scene / "demo")
    names = list(names or truth.object_names)
    prompts = [(n, Prompt(box=mask_box(truth.mask("demo", 0, n)))) for n in names]
    tracks = ClassicalSegmenter().track(((demo.rgb(i), demo.depth_m(i)) for i in range(demo.num_frames)),
                                        prompts, demo.K)
    none = np.zeros(demo.image_size, bool)
    return truth, {t.name: np.array([iou(none if m is None else m, truth.mask("demo", i, t.name))
                                     for i, m in enumerate(t.masks)]) for t in tracks}


@pytest.fixture(scope="module")
def move_box(tmp_path_factory):
    return _scene(tmp_path_factory, "move_box", 2, 50)


def test_prompt_parsing():
    assert Prompt.parse("10,20,30,40").box == (10, 20, 30, 40)
    assert Prompt.parse([5, 6]).point == (5, 6)
    assert Prompt.parse("red box").text == "red box"
    assert Prompt.parse({"box": [1, 2, 3, 4]}).box == (1, 2, 3, 4)
    with pytest.raises(InputError):
        Prompt.parse([1, 2, 3])
    with pytest.raises(InputError):
        Prompt(box=(10, 10, 5, 20))
    assert Prompt(box=(700, 10, 800, 50)).outside((480, 640))
    assert Prompt(point=(10, 10)).outside((480, 640)) is None


def test_default_masks_track_the_moved_box_with_iou_0_8(move_box):
    """Mean IoU over every frame, including those where the hand covers part of the box."""
    from pipeline.demo_store import open_demo
    from pipeline.synth.truth import load_truth

    truth, demo = load_truth(move_box), open_demo(move_box / "demo")
    (name,) = truth.object_names
    prompt = Prompt(box=mask_box(truth.mask("demo", 0, name)))
    (track,) = ClassicalSegmenter().track(((demo.rgb(i), demo.depth_m(i)) for i in range(demo.num_frames)),
                                          [(name, prompt)], demo.K)
    ious = np.array([iou(m, truth.mask("demo", i, name)) for i, m in enumerate(track.masks)])
    occluded = truth.demo["occlusion"][:, 0] > 0.1
    assert occluded.sum() >= 5  # the hand does cover the box in this demo
    assert ious.mean() >= 0.8, ious.round(2)
    assert ious[occluded].mean() >= 0.7


@pytest.fixture(scope="module")
def box_on_plate(tmp_path_factory):
    return _scene(tmp_path_factory, "box_on_plate", 0, 50)


def test_default_masks_keep_the_lifted_box_and_the_plate_under_it_with_iou_0_8(box_on_plate):
    """Two objects, prompts in understand's order: the box is lifted by the hand (which covers
    it), carried and put down on the plate, which it then covers in part. Each object's mean
    IoU over every frame >= 0.8: a mask that only shrinks under the hand (the 2D tracker before
    the rigid model: box 0.69 on the 100-frame demo) fails this."""
    from pipeline.demo_store import open_demo
    from pipeline.synth.truth import load_truth

    truth, demo = load_truth(box_on_plate), open_demo(box_on_plate / "demo")
    names = truth.object_names
    prompts = [(n, Prompt(box=mask_box(truth.mask("demo", 0, n)))) for n in names]
    tracks = ClassicalSegmenter().track(((demo.rgb(i), demo.depth_m(i)) for i in range(demo.num_frames)),
                                        prompts, demo.K)
    occluded = truth.demo["occlusion"][:, 0] > 0.1
    assert occluded.sum() >= 5  # the hand does cover the box
    for k, track in enumerate(tracks):
        ious = np.array([iou(m, truth.mask("demo", i, track.name)) for i, m in enumerate(track.masks)])
        assert ious.mean() >= 0.8, (track.name, ious.round(2))
        assert ious[-5:].mean() >= 0.8, (track.name, ious.round(2))  # whole again once the hand has left
    box = np.array([iou(m, truth.mask("demo", i, names[0])) for i, m in enumerate(tracks[0].masks)])
    assert box[occluded].mean() >= 0.75, box.round(2)


def test_click_prompt_segments_the_object(move_box):
    from pipeline.demo_store import open_demo
    from pipeline.synth.truth import load_truth

    truth, demo = load_truth(move_box), open_demo(move_box / "demo")
    (name,) = truth.object_names
    gt = truth.mask("demo", 0, name)
    ys, xs = np.nonzero(gt)
    seg = ClassicalSegmenter()
    box = seg.detect(demo.rgb(0), Prompt(point=(float(np.median(xs)), float(np.median(ys)))), demo.depth_m(0), demo.K)
    mask, plane = seg.segment(demo.rgb(0), box, demo.depth_m(0), demo.K)
    assert plane is not None
    assert iou(mask, gt) >= 0.8


def test_bad_prompts_are_messages_not_crashes(move_box):
    from pipeline.demo_store import open_demo
    from pipeline.synth.truth import load_truth

    truth, demo = load_truth(move_box), open_demo(move_box / "demo")
    (name,) = truth.object_names
    frames = [(demo.rgb(i), demo.depth_m(i) if i != 1 else None) for i in range(3)]  # frame 1 has no depth
    good = Prompt(box=mask_box(truth.mask("demo", 0, name)))
    tracks = ClassicalSegmenter().track(iter(frames), [(name, good), ("ghost", Prompt(box=(900, 10, 950, 60)))],
                                        demo.K)
    assert all(m is not None for m in tracks[0].masks)
    assert all(m is None for m in tracks[1].masks)
    assert "outside" in tracks[1].messages[0]
    with pytest.raises(InputError, match="text"):
        ClassicalSegmenter().detect(demo.rgb(0), Prompt(text="box"))


def test_tracking_without_the_rigid_model_still_uses_depth(move_box):
    """``rigid=False``: the carried mask, re-segmented with the support plane and the object's
    sphere (the path taken when a model cannot be built)."""
    from pipeline.demo_store import open_demo
    from pipeline.objects.classical import ClassicalConfig
    from pipeline.synth.truth import load_truth

    truth, demo = load_truth(move_box), open_demo(move_box / "demo")
    (name,) = truth.object_names
    prompt = Prompt(box=mask_box(truth.mask("demo", 0, name)))
    n = 15
    (track,) = ClassicalSegmenter(ClassicalConfig(rigid=False)).track(
        ((demo.rgb(i), demo.depth_m(i)) for i in range(n)), [(name, prompt)], demo.K)
    ious = [iou(m, truth.mask("demo", i, name)) for i, m in enumerate(track.masks)]
    assert np.mean(ious) >= 0.8, np.round(ious, 2)


def test_pose_support_counts_what_the_camera_sees_through(move_box):
    """The rigid model at its true pose is seen where it is; pulled towards the camera the
    sensor sees through it (evidence against the pose); pushed away it hides behind the
    surface the sensor sees (no evidence either way)."""
    from pipeline.demo_store import open_demo
    from pipeline.objects.rigid import PointMap, build_model, pose_support
    from pipeline.synth.truth import load_truth

    truth, demo = load_truth(move_box), open_demo(move_box / "demo")
    (name,) = truth.object_names
    pm = PointMap(demo.depth_m(0), demo.K)
    model = build_model(truth.mask("demo", 0, name), pm, demo.rgb(0))
    ray = model.centre / np.linalg.norm(model.centre)

    def moved(d):
        T = np.eye(4)
        T[:3, 3] = d * ray
        return pose_support(model, T, pm, None)

    at, near, far = moved(0.0), moved(-0.03), moved(+0.03)
    assert at.matched >= 0.9 * at.visible and at.through <= 0.01 * at.visible
    assert near.through >= 0.8 * near.visible and near.score() < 0 < at.score()
    assert far.through <= 0.05 * far.visible and far.occluded >= 0.8 * far.visible


@pytest.fixture(scope="module")
def toy_in_bin(tmp_path_factory):
    return _scene(tmp_path_factory, "toy_in_bin", 0, 100)


def test_default_masks_follow_a_toy_carried_under_the_hand_into_a_bin(toy_in_bin):
    """A small toy, 75-87 % hidden by the hand that carries it and by the bin's wall while it is
    lowered in: followed through it (rotation held, the hand's colours and depth in front of it
    not taken for it), and whole again in the bin once the hand has gone."""
    from pipeline.synth.truth import load_truth

    toy = load_truth(toy_in_bin).object_names[0]
    truth, ious = _tracked_ious(toy_in_bin, [toy])
    ious = ious[toy]
    hidden = truth.demo["occlusion"][:, 0] >= 0.7
    assert hidden.sum() >= 25  # the toy is mostly hidden for a good part of this demo
    assert ious.mean() >= 0.72, ious.round(2)
    assert ious[hidden].mean() >= 0.35 and ious[hidden].min() >= 0.1, ious[hidden].round(2)
    assert ious[-5:].min() >= 0.85, ious[-5:].round(2)


@pytest.fixture(scope="module")
def wipe_plate(tmp_path_factory):
    return _scene(tmp_path_factory, "wipe_plate", 1, 100)


def test_default_masks_follow_a_towel_wiped_back_and_forth_under_the_hand(wipe_plate):
    """A flat towel, half under the wiping hand, moved 20-35 mm (about 25 px) back and forth
    between frames. Its depth agrees just as well with the flat plate beside it, so the pose is
    chosen by what is seen at the model's depth *in the model's colour*, and the optical flow
    must follow a 25 px motion (DIS 'fast' loses it: the towel was lost for 20-40 frames)."""
    from pipeline.synth.truth import load_truth

    towel = load_truth(wipe_plate).object_names[0]
    truth, ious = _tracked_ious(wipe_plate, [towel])
    ious = ious[towel]
    hidden = truth.demo["occlusion"][:, 0] >= 0.4
    assert hidden.sum() >= 40
    assert ious.mean() >= 0.85, ious.round(2)
    assert ious[hidden].min() >= 0.5, ious[hidden].round(2)


def test_pose_support_needs_the_model_colour_where_only_colour_tells(toy_in_bin):
    """A model slid onto another surface at the same depth is 'matched' by depth alone; with the
    frame's colours those points are counted as unlike instead."""
    import dataclasses

    from pipeline.demo_store import open_demo
    from pipeline.objects.rigid import PointMap, build_model, pose_support, to_lab
    from pipeline.synth.truth import load_truth

    truth, demo = load_truth(toy_in_bin), open_demo(toy_in_bin / "demo")
    bin_name = truth.object_names[1]
    pm = PointMap(demo.depth_m(0), demo.K)
    model = build_model(truth.mask("demo", 0, bin_name), pm, demo.rgb(0))
    lab = to_lab(demo.rgb(0))
    at = pose_support(model, np.eye(4), pm, None, lab=lab)
    assert at.unlike <= 0.05 * at.visible and at.matched >= 0.85 * at.visible
    # the model's colours scrambled: the same depth, none of its colour
    shuffled = dataclasses.replace(model, lab=model.lab[:, ::-1] * [1, -1, -1] + [0, 60, 60])
    off = pose_support(shuffled, np.eye(4), pm, None, lab=lab)
    depth_only = pose_support(shuffled, np.eye(4), pm, None)
    assert depth_only.matched >= 0.85 * depth_only.visible
    assert off.unlike >= 0.8 * depth_only.matched and off.matched <= 0.2 * depth_only.matched


@pytest.fixture(scope="module")
def toy_in_bin_s2(tmp_path_factory):
    return _scene(tmp_path_factory, "toy_in_bin", 2, 100)


def test_default_masks_reach_the_bar_on_the_hardest_demo(toy_in_bin_s2):
    """toy_in_bin seed 2, the hardest of the 24 synthetic demos: the toy is 85-97 % hidden for
    40 frames, held by fingers that touch it at its depth. ICP pulls only on pixels of the
    model's colour while it is mostly hidden (the fingers used to drag it 3 cm off), so the
    demo's mean mask IoU reaches the issue's 0.8 (0.79 before)."""
    _, ious = _tracked_ious(toy_in_bin_s2)
    per_object = [v.mean() for v in ious.values()]
    assert np.mean(per_object) >= 0.8, np.round(per_object, 3)
