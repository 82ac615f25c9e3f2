"""The pose-verification 3D view (viser, its own port, embedded in the execution page).

For the selected execution, in the live base frame {b} (x forward, z up):

- the live scene point cloud (live frame 0), and each object's demo points moved by its estimated
  ΔT drawn over it in the object's colour (a wrong pose shows as a misplaced copy);
- each object's pose axes in the demo and in the live frame (the centroid of its masked points;
  orientation the camera's), flagged poses listed first and marked;
- the demo's hand keypoints along the trajectory, moved the same way as the gripper;
- the transferred gripper trajectory (axes every few poses and a line through them);
- the robot model at its current base and, after Stage I, at the optimized base, animated along
  the Stage II trajectory once it exists.

GUI: an always-visible E-STOP, approve / reject per object, optimize base, move base, optimize
trajectory, execute. The buttons call the same service methods as the REST API.
"""
from __future__ import annotations

import json
import logging
import threading
import time
from io import StringIO
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

COLOURS = [(255, 80, 80), (80, 160, 255), (90, 220, 110), (250, 200, 50)]


def _wxyz(R: np.ndarray) -> np.ndarray:
    from pipeline.geometry import rot_to_quat

    return rot_to_quat(R, "wxyz")


def _cloud(root: Path, i: int, stride: int, mask_obj: str | None = None):
    """(points in the camera frame (N, 3), colours (N, 3) uint8) of frame i (masked to an object)."""
    from pipeline.demo_store import open_demo

    d = open_demo(root, check="structure")
    depth = d.depth_m(i)
    rgb = d.rgb(i)
    keep = depth > 0
    if mask_obj is not None:
        m = d.mask(mask_obj, i)
        if m is None:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), d
        keep &= m
    v, u = np.mgrid[0:depth.shape[0]:stride, 0:depth.shape[1]:stride]
    sel = keep[v, u]
    u, v = u[sel], v[sel]
    z = depth[v, u]
    K = d.K
    p = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    return p, rgb[v, u], d


def _tf(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


class View3D:
    def __init__(self, console, host: str = "127.0.0.1", port: int = 8080, actions_enabled: bool = True):
        self.console = console
        self.host = host
        self.requested_port = port
        self.actions_enabled = actions_enabled
        self.server = None
        self.current: str | None = None
        self._lock = threading.RLock()
        self._dirty = threading.Event()
        self._stop = threading.Event()
        self._robots: dict[str, object] = {}
        self._traj: np.ndarray | None = None
        self._traj_t: np.ndarray | None = None
        self._traj_names: tuple[str, ...] = ()
        self._obj_buttons: list = []
        self.drawn = 0  # scene redraws (tests)

    @property
    def port(self) -> int | None:
        return self.server.get_port() if self.server is not None else None

    def start(self) -> None:
        import viser

        self.server = viser.ViserServer(host=self.host, port=self.requested_port, label="HRT1 pose check",
                                        verbose=False)
        s = self.server
        s.scene.set_up_direction("+z")
        s.initial_camera.position = (-1.2, -1.6, 1.8)
        s.initial_camera.look_at = (0.8, 0.0, 0.7)
        s.scene.add_grid("/grid", width=4.0, height=4.0, cell_size=0.25, position=(1.0, 0.0, 0.0))
        self.estop_btn = s.gui.add_button("E-STOP", color="red", icon="hand-stop", order=0,
                                          hint="stop the robot now (always available)")
        self.estop_btn.on_click(lambda _: self._safe(self.console.robot.estop))
        self.status_md = s.gui.add_markdown("**No execution selected.** Open one in the console.", order=1)
        self.objects_folder = s.gui.add_folder("Object poses", order=2)
        with s.gui.add_folder("Steps", order=3):
            self.btn_base = s.gui.add_button("Optimize base", disabled=not self.actions_enabled)
            self.btn_move = s.gui.add_button("Move base", disabled=not self.actions_enabled)
            self.btn_traj = s.gui.add_button("Optimize trajectory", disabled=not self.actions_enabled)
            self.btn_exec = s.gui.add_button("Execute", color="green", disabled=not self.actions_enabled)
            self.play = s.gui.add_checkbox("Animate Stage II", initial_value=True)
        ex = self.console.executions
        self.btn_base.on_click(lambda _: self._safe(lambda: ex.optimize_base(self.current)))
        self.btn_move.on_click(lambda _: self._safe(lambda: ex.move_base(self.current)))
        self.btn_traj.on_click(lambda _: self._safe(lambda: ex.optimize_trajectory(self.current)))
        self.btn_exec.on_click(lambda _: self._safe(lambda: ex.execute(self.current)))
        self.message = s.gui.add_markdown("", order=4)
        self._add_robot("current", (0.8, 0.8, 0.85))
        threading.Thread(target=self._loop, name="hrt1-view3d", daemon=True).start()

    def stop(self) -> None:
        self._stop.set()
        if self.server is not None:
            self.server.stop()

    def _safe(self, fn) -> None:
        try:
            if self.current is None and fn is not self.console.robot.estop:
                raise RuntimeError("no execution selected")
            fn()
            self.message.content = ""
        except Exception as exc:  # noqa: BLE001 - shown in the view
            self.message.content = f"**Error:** {exc}"

    def _add_robot(self, name: str, colour) -> None:
        import yourdfpy
        from viser.extras import ViserUrdf

        from pipeline.robot import fetch_urdf

        urdf = yourdfpy.URDF.load(StringIO(fetch_urdf()), build_scene_graph=True, load_meshes=True)
        frame = self.server.scene.add_frame(f"/robot_{name}", show_axes=False)
        r = ViserUrdf(self.server, urdf, root_node_name=f"/robot_{name}", mesh_color_override=colour)
        self._robots[name] = (frame, r, list(r.get_actuated_joint_names()))

    def _set_robot(self, name: str, joints: dict, T: np.ndarray | None = None) -> None:
        frame, r, names = self._robots[name]
        r.update_cfg(np.array([float(joints.get(n, 0.0)) for n in names]))
        if T is not None:
            frame.position = tuple(T[:3, 3])
            frame.wxyz = tuple(_wxyz(T[:3, :3]))

    # ------------------------------------------------------------------ execution

    def show(self, ex_id: str | None) -> None:
        with self._lock:
            self.current = ex_id
        self._dirty.set()

    def execution_changed(self, ex_id: str) -> None:
        if ex_id == self.current:
            self._dirty.set()

    def _loop(self) -> None:
        t_anim = time.monotonic()
        while not self._stop.is_set():
            if self._dirty.wait(0.1):
                self._dirty.clear()
                try:
                    self._redraw()
                except Exception as exc:  # noqa: BLE001
                    log.exception("3D view redraw failed")
                    self.message.content = f"**Error drawing the scene:** {exc}"
            try:
                self._animate(time.monotonic() - t_anim)
            except Exception:  # noqa: BLE001
                log.debug("animation step failed", exc_info=True)

    def _animate(self, t: float) -> None:
        st = self.console.robot.status() if self.console.robot.connected else None
        if st and st.get("joints"):
            self._set_robot("current", st["joints"])
        if "planned" in self._robots and self._traj is not None and self.play.value:
            T = self._traj_t
            tt = t % (T[-1] + 1.0)
            k = int(np.searchsorted(T, tt).clip(0, len(T) - 1))
            self._set_robot("planned", dict(zip(self._traj_names, self._traj[k])))

    def _redraw(self) -> None:
        from pipeline.geometry import invert, make_T, planar_T

        s = self.server
        ex_id = self.current
        for b in self._obj_buttons:
            b.remove()
        self._obj_buttons = []
        if ex_id is None:
            self.status_md.content = "**No execution selected.**"
            return
        doc = self.console.executions.get(ex_id)
        data = self.console.config.data
        demo_root, live_root = data / "demos" / doc["demo"], data / "demos" / doc["live"]
        self.status_md.content = (f"**Execution** `{ex_id}`  \nstatus: **{doc['status']}**  \n"
                                  f"demo `{doc['demo']}`, live `{doc['live']}`"
                                  + (f"  \n**Error:** {doc['error']}" if doc.get("error") else ""))
        # live scene
        p_c, rgb, live = _cloud(live_root, 0, 4)
        T_bc = live.T_bc(0)
        s.scene.add_point_cloud("/live/cloud", _tf(T_bc, p_c).astype(np.float32), rgb, point_size=0.008,
                                point_shape="rounded")
        s.scene.add_frame("/live/camera", position=tuple(T_bc[:3, 3]), wxyz=tuple(_wxyz(T_bc[:3, :3])),
                          axes_length=0.1, axes_radius=0.004)
        # objects, flagged first
        objs = sorted(doc["objects"].items(), key=lambda kv: (not kv[1].get("flagged", False), kv[0]))
        with self.objects_folder:
            for k, (name, o) in enumerate(objs):
                colour = COLOURS[k % len(COLOURS)]
                mark = "⚠ FLAGGED " if o.get("flagged") else ""
                appr = {True: "approved", False: "rejected", None: "not checked"}[o.get("approved")]
                score = f"{o['score']:.2f}" if isinstance(o.get("score"), (int, float)) else o.get("status")
                md = s.gui.add_markdown(f"{mark}**{name}** ({o['role']}): score {score}, {appr}")
                ba = s.gui.add_button(f"Approve {name}", color="green",
                                      disabled=not self.actions_enabled or o.get("status") != "succeeded")
                br = s.gui.add_button(f"Reject {name}", color="orange",
                                      disabled=not self.actions_enabled or o.get("status") != "succeeded")
                ba.on_click(lambda _, n=name: self._safe(lambda: self.console.executions.approve(self.current, n, True)))
                br.on_click(lambda _, n=name: self._safe(lambda: self.console.executions.approve(self.current, n, False)))
                self._obj_buttons += [md, ba, br]
                if o.get("delta_T") is None:
                    continue
                dT = np.asarray(o["delta_T"], float)
                q_c, _, demo = _cloud(demo_root, 0, 3, mask_obj=name)
                if len(q_c) == 0:
                    continue
                T_bc_demo = demo.T_bc(0)
                c_demo = q_c.mean(axis=0)
                moved = _tf(T_bc @ dT, q_c).astype(np.float32)
                s.scene.add_point_cloud(f"/objects/{name}/live_points", moved,
                                        np.tile(np.array(colour, np.uint8), (len(moved), 1)), point_size=0.006)
                T_c_o_demo = make_T(np.eye(3), c_demo)
                T_b_o_demo = T_bc_demo @ T_c_o_demo
                T_b_o_live = T_bc @ dT @ T_c_o_demo
                s.scene.add_frame(f"/objects/{name}/demo_pose", position=tuple(T_b_o_demo[:3, 3]),
                                  wxyz=tuple(_wxyz(T_b_o_demo[:3, :3])), axes_length=0.08, axes_radius=0.003)
                s.scene.add_frame(f"/objects/{name}/live_pose", position=tuple(T_b_o_live[:3, 3]),
                                  wxyz=tuple(_wxyz(T_b_o_live[:3, :3])), axes_length=0.12, axes_radius=0.006)
                s.scene.add_label(f"/objects/{name}/live_pose/label", f"{mark}{name} ({appr})")
        self._draw_second_look(doc)
        # gripper trajectory and hand, in the live base frame
        exdir = data / "executions" / ex_id
        ref = exdir / "reference.npz"
        T_be = alpha = None
        if ref.is_file():
            with np.load(ref) as z:
                T_be = z["T_be"]
                demo_index = z["demo_index"]
                alpha = z["blend_weight"] if "blend_weight" in z.files else None
        elif all(o.get("delta_T") is not None for o in doc["objects"].values()):
            T_be, demo_index, alpha = self._preview_reference(doc, demo_root, T_bc)
        if T_be is not None and len(T_be):
            pts = T_be[:, :3, 3].astype(np.float32)
            seg = np.stack([pts[:-1], pts[1:]], axis=1)
            s.scene.add_line_segments("/gripper/path", seg, colors=(255, 0, 255), thickness=0.006)
            step = max(1, len(T_be) // 15)
            pos = T_be[::step, :3, 3]
            wxyz = np.array([_wxyz(T[:3, :3]) for T in T_be[::step]])
            s.scene.add_batched_axes("/gripper/poses", batched_wxyzs=wxyz, batched_positions=pos,
                                     axes_length=0.05, axes_radius=0.003)
            self._draw_hand(doc, demo_root, T_bc, demo_index, alpha)
        # robots
        base = (doc.get("base") or {}).get("base")
        if base is not None:
            if "planned" not in self._robots:
                self._add_robot("planned", (0.45, 0.75, 1.0))
            self._set_robot("planned", {}, planar_T(base["x"], base["y"], base["theta"]))
        bm = doc.get("base_motion") or {}
        if bm.get("T_new_old"):
            self._set_robot("current", {}, invert(np.asarray(bm["T_new_old"], float)))
        plan_file = exdir / "plan_stage2.json"
        if not plan_file.is_file():
            plan_file = exdir / "plan_stage1.json"
        if plan_file.is_file() and "planned" in self._robots:
            p = json.loads(plan_file.read_text())
            names = tuple(p["joint_names"])
            self._traj = np.column_stack([np.asarray(p["timed"]["q"]), np.full(len(p["timed"]["t"]),
                                                                                 p.get("torso_lift", 0.0))])
            self._traj_t = np.asarray(p["timed"]["t"])
            self._traj_names = names + ("torso_lift_joint",)
        run = doc.get("run") or {}
        if run.get("tracking"):
            tr = run["tracking"]
            self.status_md.content += (f"  \n**Tracking error:** E_trans {1000 * tr['e_trans']:.2f} mm, "
                                       f"E_rot {tr['e_rot']:.4f} rad")
        self.drawn += 1

    def _draw_second_look(self, doc: dict) -> None:
        """The second look's poses (approve / reject, flagged first) and where it puts the base
        after the move, beside where odometry puts it (their difference: the drift corrected)."""
        from pipeline.geometry import invert

        rl = doc.get("relook") or {}
        s = self.server
        if not rl.get("objects"):
            return
        with self.objects_folder:
            objs = sorted(rl["objects"].items(), key=lambda kv: (not kv[1].get("flagged", False), kv[0]))
            for name, o in objs:
                mark = "⚠ FLAGGED " if o.get("flagged") else ""
                appr = {True: "approved", False: "rejected", None: "not checked"}[o.get("approved")]
                score = f"{o['score']:.2f}" if isinstance(o.get("score"), (int, float)) else o.get("status")
                md = s.gui.add_markdown(f"second look: {mark}**{name}**: score {score}, {appr}")
                self._obj_buttons.append(md)
                if rl.get("status") != "awaiting_approval" or o.get("approved") is True:
                    continue
                ba = s.gui.add_button(f"Approve {name} (second look)", color="green", disabled=not self.actions_enabled)
                ba.on_click(lambda _, n=name: self._safe(
                    lambda: self.console.executions.approve(self.current, n, True, look="second")))
                self._obj_buttons.append(ba)
        for key, label in (("T_new_old_odom", "base after the move (odometry)"),
                           ("T_new_old_look", "base after the move (second look)")):
            if rl.get(key):
                T = invert(np.asarray(rl[key], float))
                s.scene.add_frame(f"/second_look/{key}", position=tuple(T[:3, 3]), wxyz=tuple(_wxyz(T[:3, :3])),
                                  axes_length=0.15, axes_radius=0.005)
                s.scene.add_label(f"/second_look/{key}/label", label)

    def _preview_reference(self, doc, demo_root: Path, T_bc):
        from pipeline.grasp import read_transfer

        from .stages import live_trajectory

        tr = read_transfer(demo_root, doc.get("transfer_key"))
        d = {n: np.asarray(o["delta_T"], float) for n, o in doc["objects"].items()}
        traj = live_trajectory(tr, T_bc, d, doc["primary"], doc.get("secondary") if doc.get("secondary") in d else None)
        return traj.T_be, np.asarray(traj.frames), traj.weights

    def _draw_hand(self, doc, demo_root: Path, T_bc, demo_index, alpha=None) -> None:
        """The demo hand moved with the object whose ΔT dominates the reference's blend at each
        row (``alpha``: the primary's weight per row; None: the primary's ΔT throughout)."""
        data = self.console.config.data
        kp = None
        hands = demo_root / "out" / "hands.npz"
        if hands.is_file():
            with np.load(hands) as z:
                kp = np.asarray(z["keypoints_3d"], float)
        else:
            from .stages import truth_dir_for

            td = truth_dir_for(data, doc["demo"])
            truth = td / "demo.npz" if td is not None else None
            if truth is not None and truth.is_file():
                with np.load(truth) as z:
                    kp = np.asarray(z["hand_kp_c"], float)
        if kp is None:
            return
        d = {n: np.asarray(o["delta_T"], float) for n, o in doc["objects"].items()}
        step = max(1, len(demo_index) // 8)
        pts = []
        for row in range(0, len(demo_index), step):
            i = int(demo_index[row])
            if i >= len(kp) or not np.all(np.isfinite(kp[i])):
                continue
            primary = alpha is None or row >= len(alpha) or alpha[row] >= 0.5 or doc.get("secondary") not in d
            dT = d[doc["primary"]] if primary else d[doc["secondary"]]
            pts.append(_tf(T_bc @ dT, kp[i]))
        if pts:
            P = np.concatenate(pts).astype(np.float32)
            self.server.scene.add_point_cloud("/hand/keypoints", P, (255, 200, 150), point_size=0.01,
                                              point_shape="circle")
