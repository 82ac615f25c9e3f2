"""Cutting a plan at its gripper switches: the pieces that are executed rest-to-rest.

A gripper must not close or open while the arm moves (a simulated Fetch attaches the object only
when the fingers close with the pads at its grasp point; a real one would push it away). So a
Stage II plan (waypoints q_0 .. q_T, gripper state per waypoint) is executed as pieces: the arm
goes from where it is to q_0, then from each switching waypoint (where ``closed`` changes) to
the next one, every piece timed on its own from rest to rest; at the end of a piece whose last
waypoint switches, the arm rests while the gripper closes or opens, then the next piece starts.

``s`` (T+1,): the waypoints' path parameter as the planner timed them (its cumulative
optimisation time, ``[0, cumsum(stage2.dt)]``); each piece keeps its slice, so held demo poses
are not squeezed into a spline kink (with the joint-space distance they would be). Pure: no
timing and no robot here (:func:`pipeline.planning.time_parameterize` times a piece).
"""
from __future__ import annotations

from itertools import pairwise
from typing import NamedTuple

import numpy as np

from ..errors import InputError


class Piece(NamedTuple):
    """One rest-to-rest piece: ``q`` (k, n) its waypoints, ``s`` (k,) their path parameter (None:
    the joint-space distance), ``rows`` (k,) the plan waypoint of each (-1: the start
    configuration), ``gripper_after`` the state to switch the gripper to at rest after the piece
    (True closed, False open, None no switch)."""

    q: np.ndarray
    s: np.ndarray | None
    rows: np.ndarray
    gripper_after: bool | None

    @property
    def moves(self) -> bool:
        """Whether the arm moves in this piece (a piece between two equal poses does not)."""
        return bool(np.linalg.norm(np.diff(self.q, axis=0), axis=1).sum() > 1e-6)


def switch_rows(closed) -> list[int]:
    """Waypoints where the gripper state changes (never 0: the state there is the start's)."""
    c = np.asarray(closed, bool)
    return [i for i in range(1, len(c)) if c[i] != c[i - 1]]


def gripper_pieces(q_waypoints, closed, s=None, q_start=None, lead_in=None, lead_in_tol: float = 0.02) -> list[Piece]:
    """The plan ``q_waypoints`` (T+1, n) with ``closed`` (T+1,) cut at its gripper switches
    (module docstring); with ``q_start`` (n,) a first piece [q_start, q_0] (its ``s`` None),
    along the plan's ``lead_in`` (L, n) (from the start joints it was planned from to q_0) when
    ``q_start`` is within ``lead_in_tol`` [rad] of where it starts (else an error: the arm has
    moved since the plan was made, and the straight move was never checked)."""
    Q = np.asarray(q_waypoints, float)
    c = np.asarray(closed, bool)
    if Q.ndim != 2 or len(Q) < 1:
        raise InputError(f"q_waypoints: expected (T+1, n), got {Q.shape}")
    if c.shape != (len(Q),):
        raise InputError(f"closed: expected ({len(Q)},) like the waypoints, got {c.shape}")
    S = None if s is None else np.asarray(s, float)
    if S is not None and S.shape != (len(Q),):
        raise InputError(f"s: expected ({len(Q)},) like the waypoints, got {S.shape}")
    switch = set(switch_rows(c))
    out = []
    if q_start is not None:
        q0 = np.asarray(q_start, float).reshape(1, -1)
        if q0.shape[1] != Q.shape[1]:
            raise InputError(f"q_start: expected ({Q.shape[1]},), got {np.shape(q_start)}")
        if lead_in is None:
            out.append(Piece(np.vstack([q0, Q[:1]]), None, np.array([-1, 0]), None))
        else:
            L = np.asarray(lead_in, float)
            if L.ndim != 2 or L.shape[1] != Q.shape[1] or len(L) < 2:
                raise InputError(f"lead_in: expected (L >= 2, {Q.shape[1]}), got {L.shape}")
            off = float(np.max(np.abs(L[0] - q0[0])))
            if off > lead_in_tol:
                raise InputError(f"the arm is {off:.3f} rad away from the joints the plan's lead-in starts at "
                                 "(it moved since the plan was made): plan again from where it is")
            out.append(Piece(np.vstack([q0, L[1:-1], Q[:1]]), None, np.r_[np.full(len(L) - 1, -1), 0], None))
    cuts = sorted({0, len(Q) - 1} | switch)
    for a, b in pairwise(cuts):
        out.append(Piece(Q[a:b + 1].copy(), None if S is None else S[a:b + 1].copy(), np.arange(a, b + 1),
                         bool(c[b]) if b in switch else None))
    return out
