"""The synthetic tasks added for the end-to-end benchmark: box_from_shelf (a stacked start),
bread_in_toaster, ring_on_hook (a drop over a post) and wipe_plate (a wipe phase and a path goal);
and ``sample_live_placement``."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.geometry import invert, make_T, rot_z, so3_exp
from pipeline.synth import SynthConfig, generate, get_task, goal_satisfied, load_truth, plan_scene
from pipeline.synth import camera as cam
from pipeline.synth.generate import LivePlacement, SceneRenderer, sample_live_placement
from pipeline.synth.motion import FALL_FRAMES, PHASES, WIPE_PHASES
from pipeline.synth.tasks import support_travel

NEW_TASKS = ("box_from_shelf", "bread_in_toaster", "ring_on_hook", "wipe_plate")
FRAMES = 40


@pytest.fixture(scope="module")
def plans():
    return {t: plan_scene(t, 0, SynthConfig(frames=FRAMES)) for t in NEW_TASKS}


def _rel(T_w2, T_w1):
    return invert(T_w2) @ T_w1


def _yaw(T):
    return float(np.arctan2(T[1, 0], T[0, 0]))


# ----------------------------------------------------------------------------- every new task

@pytest.mark.parametrize("task", NEW_TASKS)
def test_new_task_plans_reachable_with_its_goal_met_only_at_the_end(plans, task):
    plan = plans[task]
    assert plan.reach["reachable"] and plan.inst.secondary is not None
    goal = plan.inst.goal
    T1, T2 = plan.T_wo_demo[:, 0], plan.T_wo_demo[0, 1]
    ok_end, det = goal_satisfied(goal, T1[-1], T2, path_w_obj1=T1)
    assert ok_end, det["criteria"]
    assert not goal_satisfied(goal, T1[0], T2, path_w_obj1=T1[:1])[0]
    assert not goal_satisfied(goal, T1[plan.grasp_frame + 1], T2, path_w_obj1=T1[:plan.grasp_frame + 2])[0]
    # the goal is relative to obj2: it holds wherever the pair is moved together
    M = make_T(rot_z(0.7), [0.3, -0.2, 0.0])
    assert goal_satisfied(goal.to_dict(), M @ T1[-1], M @ T2, path_w_obj1=M @ T1)[0]
    # held from grasp to release; at rest (not moving) before and after
    assert np.allclose(T1[:plan.grasp_frame], T1[0])
    assert np.allclose(T1[plan.release_frame + FALL_FRAMES:], T1[-1])


def _visible_keypoints(plan, renderer, i: int) -> int:
    """How many hand keypoints the head camera sees in demo frame i: inside the image and
    nothing more than 2 cm in front of them (the definition of truth's hand_kp_visible)."""
    T_cw = invert(plan.robot["demo"]["T_wc"])
    kp_c = plan.hand_kp_w[i] @ T_cw[:3, :3].T + T_cw[:3, 3]
    uv = np.round(cam.project(plan.K, kp_c)).astype(int)
    depth = renderer.render_demo_exact(i).depth
    H, W = depth.shape
    inside = (kp_c[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    u, v = uv[inside, 0], uv[inside, 1]
    return int(np.count_nonzero(depth[v, u] >= kp_c[inside, 2] - 0.02))


@pytest.mark.parametrize("task", NEW_TASKS)
def test_the_camera_sees_the_hand_around_the_grasp_and_through_the_carry(plans, task):
    # the demonstrator's forearm must not hide the hand (HaMeR has to find it to transfer the
    # grasp): at least 6 of the 21 keypoints visible (the ring's far-rim pinch shows ~10)
    plan = plans[task]
    renderer = SceneRenderer(plan)
    g, r = plan.grasp_frame, plan.release_frame
    frames = [g - 3, g, g + 3, (g + r) // 2, r]
    seen = {i: _visible_keypoints(plan, renderer, i) for i in frames}
    # 6 or more on 4 of the 5 frames, never fewer than 4 (the e2e's oracle reports a hand from
    # 3): a hand pinching with its pads hides its own index finger behind the thumb at some
    # grasps (bread_in_toaster: 4 at the grasp frame, covered by the thumb and the bread)
    assert sorted(seen.values())[1] >= 6 and min(seen.values()) >= 4, seen
    if task == "ring_on_hook":
        assert seen[g] >= 8, seen


def test_new_tasks_are_registered_with_a_top_grasp():
    for t in NEW_TASKS:
        spec = get_task(t)
        assert spec.grasp == "top" and spec.secondary is not None
        assert spec.nominal_goal().kind in ("displacement", "inside", "around", "on_top")


# ----------------------------------------------------------------------------- box_from_shelf

def test_box_from_shelf_starts_on_the_shelf_in_the_demo_and_in_every_live_placement(plans):
    plan = plans["box_from_shelf"]
    inst = plan.inst
    shelf = inst.secondary
    assert inst.start_on_secondary and inst.stacked_start is not None
    board = shelf.support_z
    rel0 = _rel(plan.T_wo_demo[0, 1], plan.T_wo_demo[0, 0])
    assert np.allclose(rel0, inst.stacked_start.T_o2_o1)
    assert rel0[2, 3] == pytest.approx(board) and plan.T_wo_demo[0, 0][2, 3] > plan.table.height + board - 1e-9
    # the end: on the table beside the shelf, not on it
    end = _rel(plan.T_wo_demo[0, 1], plan.T_wo_demo[-1, 0])
    assert abs(end[2, 3]) < 1e-6 and np.hypot(end[0, 3], end[1, 3]) > shelf.footprint
    box = inst.manipulated

    def on_board(rel):
        corners = np.array([[sx * box.half_xy[0], sy * box.half_xy[1], 0, 1] for sx in (-1, 1) for sy in (-1, 1)])
        c = corners @ rel.T
        return (rel[2, 3] == pytest.approx(board, abs=1e-9) and abs(rel[2, 2] - 1.0) < 1e-9
                and np.all(np.abs(c[:, 0]) <= shelf.dims["board_hx"]) and np.all(np.abs(c[:, 1]) <= shelf.dims["board_hy"]))

    placements = [(plan.robot["live"]["T_wb"], list(plan.T_wo_live))]
    placements += [sample_live_placement(plan, s) for s in range(6)]
    placements += [sample_live_placement(plan, s, LivePlacement()) for s in range(4)]
    shifts = []
    for T_wb, T_wo in placements:
        assert len(T_wo) == 2 and T_wb.shape == (4, 4)
        rel = _rel(T_wo[1], T_wo[0])
        assert on_board(rel)
        d = invert(inst.stacked_start.T_o2_o1) @ rel  # the random shift / turn on the board
        shifts.append(np.hypot(rel[0, 3] - inst.stacked_start.T_o2_o1[0, 3], rel[1, 3] - inst.stacked_start.T_o2_o1[1, 3]))
        assert shifts[-1] <= inst.stacked_start.max_shift + 1e-9
        assert abs(_yaw(d)) <= inst.stacked_start.max_yaw + 1e-9
        # the shelf itself moved on the table
        assert np.linalg.norm(T_wo[1][:2, 3] - plan.T_wo_demo[0, 1][:2, 3]) > 1e-3
    assert max(shifts) > 1e-3  # not merely copied


def test_sample_live_placement_is_deterministic_in_its_seed(plans):
    plan = plans["box_from_shelf"]
    a, b, c = (sample_live_placement(plan, s) for s in (3, 3, 4))
    assert np.array_equal(a[0], b[0]) and all(np.array_equal(x, y) for x, y in zip(a[1], b[1]))
    assert not np.array_equal(a[0], c[0])
    w1, w2 = sample_live_placement(plan, 3, LivePlacement()), sample_live_placement(plan, 3, LivePlacement())
    assert all(np.array_equal(x, y) for x, y in zip(w1[1], w2[1]))
    # a task without a stacked start: both objects placed on the table, apart
    plain = plans["wipe_plate"]
    _, (T1, T2) = sample_live_placement(plain, 0)
    for T, o in ((T1, plain.objects[0]), (T2, plain.objects[1])):
        assert T[2, 3] == pytest.approx(plain.table.height)
        assert plain.table.contains(T[:3, 3], o.footprint)
    assert np.linalg.norm(T1[:2, 3] - T2[:2, 3]) > plain.objects[0].footprint + plain.objects[1].footprint
    with pytest.raises(InputError):
        sample_live_placement(plain, -1)


# ----------------------------------------------------------------------------- bread_in_toaster

def test_bread_goal_needs_the_slice_in_the_slot_upright_and_aligned(plans):
    plan = plans["bread_in_toaster"]
    goal, toaster, bread = plan.inst.goal, plan.inst.secondary, plan.inst.manipulated
    T2 = plan.T_wo_demo[0, 1]
    final = plan.T_wo_demo[-1, 0]
    rel = _rel(T2, final)
    assert abs(np.sin(_yaw(rel))) < 1e-9  # x across the slot (either way round)
    # of the two aligned yaws, the one nearer the start yaw
    yaw0 = _yaw(plan.T_wo_demo[0, 0])
    turn = abs((_yaw(final) - yaw0 + np.pi) % (2 * np.pi) - np.pi)
    assert turn <= np.pi / 2 + 1e-9
    # standing on the slot's floor, its top above the rim
    assert rel[2, 3] == pytest.approx(toaster.support_z)
    assert 0.025 < toaster.support_z + bread.height - toaster.height < 0.04
    assert toaster.dims["slot_hx"] - bread.dims["hx"] < 0.009  # a slot only a little wider

    def at(dx=0.0, dy=0.0, dz=0.0, yaw=0.0, tilt=0.0):
        return final @ make_T(so3_exp([0.0, tilt, 0.0])) @ make_T(rot_z(yaw), [dx, dy, dz])

    assert goal_satisfied(goal, at(yaw=np.pi), T2)[0]  # the other way round fits too
    for bad, crit in ((at(dx=toaster.dims["slot_hx"]), "x"), (at(dy=0.06), "y"),
                      (at(dz=toaster.height), "rest_height"), (at(yaw=np.pi / 2), "yaw"),
                      (at(tilt=0.3), "tilt")):
        ok, det = goal_satisfied(goal, bad, T2)
        assert not ok and not det["criteria"][crit]["ok"], crit
    beside = T2 @ make_T(t=[0.0, 0.2, 0.0]) @ rel
    assert not goal_satisfied(goal, beside, T2)[0]


# ----------------------------------------------------------------------------- ring_on_hook

def test_ring_is_dropped_over_the_post_and_encircles_it(plans):
    plan = plans["ring_on_hook"]
    goal, ring, hook = plan.inst.goal, plan.inst.manipulated, plan.inst.secondary
    assert goal.kind == "around" and len(ring.parts) >= 8 and {p.kind for p in ring.parts} == {"capsule"}
    assert 0.045 <= ring.dims["outer_radius"] <= 0.058 and 0.009 <= ring.dims["tube_radius"] <= 0.012
    T1, T2 = plan.T_wo_demo[:, 0], plan.T_wo_demo[0, 1]
    r = plan.release_frame
    post_top = hook.dims["post_top"]
    # carried above the post's top, let go around the post, then resting on the base
    held = _rel(T2, T1[plan.grasp_frame:r + 1])
    above = held[np.hypot(held[:, 0, 3], held[:, 1, 3]) < ring.dims["inner_radius"]]
    assert above[0, 2, 3] > post_top  # it arrives over the post from above
    rel_r = _rel(T2, T1[r])
    assert hook.support_z < rel_r[2, 3] < post_top - ring.height and plan.inst.drop > 0.05
    rel_f = _rel(T2, T1[-1])
    assert rel_f[2, 3] == pytest.approx(hook.support_z)
    assert np.allclose(rel_f[:2, 3], rel_r[:2, 3])  # straight down
    # the goal: around the post anywhere between the base and the post's top
    for z in (hook.support_z, 0.5 * (hook.support_z + post_top)):
        T = T2 @ make_T(rot_z(0.3), [0.005, -0.004, z])
        assert goal_satisfied(goal, T, T2)[0]
    gap = ring.dims["inner_radius"] - hook.dims["post_radius"]
    for bad, crit in ((T2 @ make_T(t=[0.15, 0.0, 0.0]), "centre_xy"),  # beside the post, on the table
                      (T2 @ make_T(t=[gap + 0.002, 0.0, hook.support_z]), "centre_xy"),  # through the post
                      (T2 @ make_T(t=[0.0, 0.0, post_top + 0.02]), "height"),  # above it
                      (T2 @ make_T(so3_exp([0.8, 0.0, 0.0]), [0, 0, hook.support_z]), "tilt")):
        ok, det = goal_satisfied(goal, bad, T2)
        assert not ok and not det["criteria"][crit]["ok"], crit


# ----------------------------------------------------------------------------- wipe_plate

def test_wipe_phase_moves_the_held_towel_back_and_forth_on_the_plate(plans):
    plan = plans["wipe_plate"]
    assert plan.phases == WIPE_PHASES and "wipe" not in PHASES and len(plan.keyframes) == len(WIPE_PHASES) + 1
    assert PHASES == ("approach", "descend", "close", "lift", "carry", "place", "hold", "open", "retreat")
    assert plans["ring_on_hook"].phases == PHASES
    k = plan.keyframes
    w = WIPE_PHASES.index("wipe")
    frames = np.arange(k[w], k[w + 1] + 1)
    assert np.all(plan.phase[frames[:-1]] == w)
    assert plan.grasp_frame < frames[0] and frames[-1] <= plan.release_frame  # held while wiping
    T1, T2 = plan.T_wo_demo[:, 0], plan.T_wo_demo[0, 1]
    rel = _rel(T2, T1[frames])
    assert np.allclose(rel[:, 2, 3], plan.inst.secondary.support_z)  # on the plate's surface
    assert np.allclose(rel[0], rel[-1])  # the strokes end where they started
    d = rel[:, :2, 3] - rel[0, :2, 3]
    assert np.abs(d).max() > 0.02  # they do go somewhere
    # the towel stays attached to the pinch through the wipe
    T_po = invert(plan.T_w_pinch[frames]) @ T1[frames]
    assert np.allclose(T_po, T_po[0], atol=1e-9)
    # the goal stores the demo's own travel on the plate
    params = plan.inst.goal.params
    assert params["wipe_travel"] == pytest.approx(support_travel(params, T1, T2))
    assert params["wipe_travel"] > 0.05


def test_wipe_goal_needs_a_path_with_enough_travel_on_the_plate(plans):
    plan = plans["wipe_plate"]
    goal = plan.inst.goal
    T1, T2 = plan.T_wo_demo[:, 0], plan.T_wo_demo[0, 1]
    ok, det = goal_satisfied(goal, T1[-1], T2)  # no path
    c = det["criteria"]["wipe_travel"]
    assert not ok and not c["ok"] and "path_w_obj1" in c["detail"]
    assert all(v["ok"] for n, v in det["criteria"].items() if n != "wipe_travel")
    # put down without wiping: the travel on the plate is only what the place phase moved (none)
    w = WIPE_PHASES.index("wipe")
    no_wipe = np.concatenate([T1[:plan.keyframes[w] + 1], T1[plan.keyframes[w + 1]:]])
    ok, det = goal_satisfied(goal, T1[-1], T2, path_w_obj1=no_wipe)
    assert not ok and det["criteria"]["wipe_travel"]["value"] > 0.9
    # half the strokes: too little (60% needed); the whole wipe: enough
    frames = np.arange(plan.keyframes[w], plan.keyframes[w + 1] + 1)
    half = np.concatenate([T1[:frames[len(frames) // 3]], T1[frames[-1]:]])
    travel = support_travel(goal.params, half, T2)
    assert travel < 0.6 * goal.params["wipe_travel"]
    assert not goal_satisfied(goal, T1[-1], T2, path_w_obj1=half)[0]
    ok, det = goal_satisfied(goal, T1[-1], T2, path_w_obj1=T1)
    assert ok and det["criteria"]["wipe_travel"]["value"] == pytest.approx(0.0)
    # wiping in the air over the plate does not count
    lifted = T1.copy()
    lifted[frames, 2, 3] += 0.05
    assert not goal_satisfied(goal, T1[-1], T2, path_w_obj1=lifted)[0]
    with pytest.raises(InputError):
        goal_satisfied(goal, T1[-1], T2, path_w_obj1=T1[:, :3])
    # goals without a path criterion ignore the path
    g_plate = get_task("box_on_plate").nominal_goal()
    a = goal_satisfied(g_plate, T1[-1], T2)[1]
    b = goal_satisfied(g_plate, T1[-1], T2, path_w_obj1=T1)[1]
    assert a == b and "wipe_travel" not in a["criteria"]


# ----------------------------------------------------------------------------- written scenes

def test_written_wipe_and_shelf_scenes_record_phases_goals_and_the_stacked_live_start(tmp_path):
    for task in ("wipe_plate", "box_from_shelf"):
        res = generate(task, 0, tmp_path / task, SynthConfig(frames=16, live_frames=1, check_reach=False))
        assert res.summary["goal_demo_final"] and not res.summary["goal_demo_initial"]
        assert res.summary["goal_ideal_transfer"]
        truth = load_truth(res.out)
        info = truth.info
        assert info["phases"] == list(WIPE_PHASES if task == "wipe_plate" else PHASES)
        assert len(info["keyframes"]) == len(info["phases"]) + 1
        json.dumps(info["goal"])  # stored as JSON
        T_wo_live = truth.live["T_wo"][0]
        if task == "box_from_shelf":
            rel = invert(T_wo_live[1]) @ T_wo_live[0]
            assert rel[2, 3] == pytest.approx(info["objects"][1]["support_z"])
        else:
            assert "wipe_travel" in info["goal_results"]["demo_final"]["criteria"]
