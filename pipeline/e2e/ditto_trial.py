"""The DITTO-style baseline's live reference for a trial (the pieces are in :mod:`.ditto`).

1. the demo object track D_i of the manipulated object, from the grasp frame to the demo's end
   (estimated once per demo, every ``TRACK_STRIDE``-th frame, the rest interpolated);
2. the live object cloud from the look's frames and masks (live camera frame), antipodal grasp
   candidates on it, the one nearest our transferred grasp ΔT · T_ce^demo(grasp);
3. the gripper rigid on the object from the grasp on: G_i = A_i D_i D_g⁻¹ A_g⁻¹ G with the
   blended alignment A_i (:func:`.ditto.ditto_reference`), then T_be,i = T_bc^live · G_i.
The release is the demo's release frame (the gripper opens there).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

TRACK_STRIDE = 2


def demo_track(prep):
    """The manipulated object's demo track, cached on the prepared demo."""
    from .ditto import object_track

    track = getattr(prep, "_ditto_track", None)
    if track is None:
        F = len(prep.ok)
        g = prep.grasp_frame if prep.grasp_frame is not None else 0
        track = object_track(prep.demo_root, prep.names[0], list(range(g, F)), stride=TRACK_STRIDE, grasp_frame=g)
        prep._ditto_track = track
    return track


def ditto_reference_b(prep, lk):
    """(T_be (T, 4, 4) in the look's base frame, grasp row, release row, demo frames, info)."""
    from ..align import transfer_live
    from ..align.io import load_object_frames, select_live_frames
    from ..demo_store import open_demo
    from .ditto import aligned_grasp, antipodal_grasps, ditto_reference, nearest_grasp, object_cloud

    names = prep.names
    track = demo_track(prep)
    # our transferred grasp, live camera frame: the baseline's grasp is the candidate nearest it
    ours = transfer_live(lk.poses, prep.T_ce, prep.width, prep.ok, lk.T_bc, prep.grasp_frame,
                         prep.release_frame, names[0], names[1] if len(names) > 1 else None)
    T_ref = ours.T_ce[ours.grasp_index]
    live = open_demo(lk.folder, check="structure")
    lv = load_object_frames(live, names[0], select_live_frames(live, 5), "live")
    cloud = object_cloud(lv.frames, lv.masks, lv.K)
    up_c = np.linalg.inv(lk.T_bc)[:3, :3] @ np.array([0.0, 0.0, 1.0])  # the world's up in the camera frame
    cands = antipodal_grasps(cloud, up=up_c)
    k = nearest_grasp(cands, T_ref)
    G = aligned_grasp(cands.T[k], T_ref)
    dT1 = lk.poses[names[0]].T_delta
    dT2 = lk.poses[names[1]].T_delta if len(names) > 1 else None
    T_ce = ditto_reference(track.D, dT1, dT2, None, G, 0)
    T_be = np.einsum("ij,njk->nik", lk.T_bc, T_ce)
    frames = np.asarray(track.frames)
    r = prep.release_frame
    ri = None
    if r is not None and frames[0] <= r <= frames[-1]:
        ri = int(np.searchsorted(frames, r))
    if len(T_be) < 2:
        raise InputError("ditto: fewer than 2 waypoints in the object track")
    info = {"candidates": len(cands.T), "grasp_offset_m": float(np.linalg.norm(G[:3, 3] - T_ref[:3, 3])),
            "grasp_width_m": float(cands.width[k]), "track": track.summary()}
    return T_be, 0, ri, frames, info
