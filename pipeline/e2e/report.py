"""The benchmark's report: the paper's table layout as text and Markdown, and two plots (PNG).

Table (as the paper's): one row per task, for each method the grasp successes and task
completions out of the trials; then the totals; then the tracking error per task (E_rot [rad],
E_trans [mm], means over the executed trials) and the time per stage (medians). Plots, drawn
with OpenCV (no plotting library): per-task bars of task completion per method, and the
executed vs reference gripper path of one trial (x, y, z over time, world frame).
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .config import METHOD_HELP

NAMES = {"hrt1": "HRT1 (ours, closed loop)", "hrt1_open": "HRT1 open loop", "ditto": "DITTO-style"}
COLOURS = {"hrt1": (40, 120, 220), "hrt1_open": (120, 180, 240), "ditto": (230, 120, 40)}  # RGB


def _frac(a: int, n: int) -> str:
    return f"{a}/{n}"


def _fmt(v, scale=1.0, digits=3) -> str:
    return "-" if v is None else f"{v * scale:.{digits}f}"


def table_lines(summary: dict) -> list[str]:
    methods = list(summary["methods"])
    head = ["task"] + [f"{NAMES.get(m, m)} {k}" for m in methods for k in ("grasp", "task")]
    rows = []
    for task, per in summary["per_task"].items():
        rows.append([task] + [_frac(per[m][k], per[m]["trials"]) for m in methods
                              for k in ("grasp_success", "task_completion")])
    tot = summary["methods"]
    rows.append(["total"] + [_frac(tot[m][k], tot[m]["trials"]) for m in methods
                             for k in ("grasp_success", "task_completion")])
    return _grid(head, rows)


def tracking_lines(summary: dict) -> list[str]:
    methods = list(summary["methods"])
    head = ["task"] + [f"{NAMES.get(m, m)} {k}" for m in methods for k in ("E_rot [rad]", "E_trans [mm]")]
    rows = []
    for task, per in summary["per_task"].items():
        rows.append([task] + [v for m in methods for v in (_fmt(per[m]["e_rot_mean"]),
                                                            _fmt(per[m]["e_trans_mean"], 1000, 1))])
    tot = summary["methods"]
    rows.append(["mean"] + [v for m in methods for v in (_fmt(tot[m]["e_rot_mean"]),
                                                          _fmt(tot[m]["e_trans_mean"], 1000, 1))])
    return _grid(head, rows)


def timing_lines(summary: dict) -> list[str]:
    keys = ("segment", "align", "stage1", "align2", "stage2", "toppra", "live_side")
    head = ["method"] + [f"{k} [s]" for k in keys]
    rows = [[NAMES.get(m, m)] + [_fmt(s["seconds_median"].get(k), 1, 3) for k in keys]
            for m, s in summary["methods"].items()]
    return _grid(head, rows)


def _grid(head, rows) -> list[str]:
    w = [max(len(str(r[i])) for r in [head] + rows) for i in range(len(head))]
    fmt = lambda r: "| " + " | ".join(str(c).ljust(w[i]) for i, c in enumerate(r)) + " |"
    return [fmt(head), "|" + "|".join("-" * (x + 2) for x in w) + "|"] + [fmt(r) for r in rows]


def failure_lines(rows: list[dict]) -> list[str]:
    out = []
    for r in rows:
        if r["status"] != "ok":
            out.append(f"- {r['task']} placement {r['placement']} {r['method']}: **{r['status']}** at "
                       f"`{r['stage']}`: {r['reason']}")
    return out or ["- none"]


def checks_lines(summary: dict) -> list[str]:
    out = []
    for k, c in summary.get("checks", {}).items():
        op = "<=" if c.get("below") else ">="
        v = c["value"]
        out.append(f"- {k}: {'-' if v is None else round(v, 4)} (target {op} {c['target']}): "
                   f"{'met' if c['ok'] else 'NOT met'}")
    return out


def write_markdown(result: dict, out: Path, plots: dict[str, str]) -> Path:
    s = result["summary"]
    p = s["paper"]
    intro = (f"Tasks: {', '.join(s['config']['tasks'])}; {s['config']['placements']} placements each; "
             f"total {s['total_s']:.0f} s on this machine.")
    paper_table = (f"Paper (16 tasks x 3 placements, real Fetch): HRT1 {p['hrt1']['grasp']} grasp, "
                   f"{p['hrt1']['task']} task; DITTO {p['ditto']['grasp']} grasp, {p['ditto']['task']} task.")
    paper_track = f"Paper: {p['hrt1']['e_rot']} rad / {p['hrt1']['e_trans'] * 1000:.1f} mm (real robot)."
    live = ("live_side = alignment of all objects + Stage I + (second alignment) + Stage II + TOPP-RA; "
            f"paper: {p['hrt1']['live_side_s']}.")
    lines = ["# End-to-end benchmark (`hrt1 bench e2e`)", "", intro, "", "Methods:"]
    lines += [f"- **{NAMES.get(m, m)}** (`{m}`): {METHOD_HELP[m]}" for m in s["methods"]]
    lines += ["", "## Grasp success and task completion (the paper's table layout)", ""] + table_lines(s)
    lines += ["", paper_table, "", "## Tracking error (E_rot, E_trans: RMSE per trial, mean over executed trials)", ""]
    lines += tracking_lines(s) + ["", paper_track, "", "## Time per stage (median seconds per trial)", ""]
    lines += timing_lines(s) + ["", live, "", "## Targets", ""] + checks_lines(s)
    lines += ["", "## Stops and failures", ""] + failure_lines(result["rows"]) + [""]
    for title, path in plots.items():
        lines += [f"## {title}", "", f"![{title}]({Path(path).name})", ""]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    return out


def bars_png(summary: dict, path: Path) -> Path:
    """Per-task bars: task completion fraction per method."""
    tasks = list(summary["per_task"])
    methods = list(summary["methods"])
    W, H, left, bottom, top = max(120 + 110 * len(tasks), 60 + 230 * len(methods)), 420, 60, 110, 50
    img = np.full((H, W, 3), 255, np.uint8)
    ph = H - bottom - top
    for frac in (0.0, 0.5, 1.0):
        y = int(top + ph * (1 - frac))
        cv2.line(img, (left, y), (W - 20, y), (220, 220, 220), 1)
        cv2.putText(img, f"{frac:.1f}", (10, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    bw = max(8, int(90 / max(len(methods), 1)))
    for i, t in enumerate(tasks):
        x0 = left + 10 + 110 * i
        for j, m in enumerate(methods):
            s = summary["per_task"][t][m]
            f = s["task_completion"] / s["trials"] if s["trials"] else 0.0
            x = x0 + j * bw
            cv2.rectangle(img, (x, int(top + ph * (1 - f))), (x + bw - 2, top + ph), COLOURS.get(m, (90, 90, 90)), -1)
        _put_rotated(img, t, x0, top + ph + 8)
    for j, m in enumerate(methods):
        x = left + 230 * j
        cv2.rectangle(img, (x, 15), (x + 14, 29), COLOURS.get(m, (90, 90, 90)), -1)
        cv2.putText(img, NAMES.get(m, m), (x + 20, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (30, 30, 30), 1, cv2.LINE_AA)
    return _write(img, path)


def _put_rotated(img, text, x, y) -> None:
    size, _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.42, 1)
    tile = np.full((size[1] + 8, size[0] + 4, 3), 255, np.uint8)
    cv2.putText(tile, text, (2, size[1] + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (30, 30, 30), 1, cv2.LINE_AA)
    tile = cv2.rotate(tile, cv2.ROTATE_90_CLOCKWISE)
    h, w = tile.shape[:2]
    h = min(h, img.shape[0] - y)
    w = min(w, img.shape[1] - x)
    img[y:y + h, x:x + w] = np.minimum(img[y:y + h, x:x + w], tile[:h, :w])


def trajectory_png(row: dict, path: Path) -> Path:
    """Executed (solid) vs reference (dots at the waypoints) gripper x, y, z over time, world frame."""
    log = row["_log"]
    t, T = np.asarray(log["t"]), np.asarray(log["T_we"])
    wt = np.asarray(row["_waypoint_times"], float)
    ref = np.asarray(row["_reference_w"])
    ok = np.isfinite(wt)
    W, H, left, top, ph = 900, 560, 70, 40, 150
    img = np.full((H, W, 3), 255, np.uint8)
    t0, t1 = float(t[0]), float(t[-1])
    sx = lambda x: int(left + (W - left - 20) * (x - t0) / max(t1 - t0, 1e-9))
    for k, axis in enumerate("xyz"):
        y0 = top + k * (ph + 20)
        vals = np.concatenate([T[:, k, 3], ref[ok, k, 3]])
        lo, hi = float(vals.min()) - 0.01, float(vals.max()) + 0.01
        sy = lambda v: int(y0 + ph * (1 - (v - lo) / (hi - lo)))  # noqa: B023
        cv2.rectangle(img, (left, y0), (W - 20, y0 + ph), (210, 210, 210), 1)
        cv2.putText(img, f"{axis} [m]", (8, y0 + ph // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (40, 40, 40), 1, cv2.LINE_AA)
        cv2.putText(img, f"{hi:.2f}", (left - 48, y0 + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
        cv2.putText(img, f"{lo:.2f}", (left - 48, y0 + ph), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
        pts = np.array([[sx(a), sy(b)] for a, b in zip(t, T[:, k, 3])], np.int32)
        cv2.polylines(img, [pts], False, (40, 120, 220), 2, cv2.LINE_AA)
        for a, b in zip(wt[ok], ref[ok, k, 3]):
            cv2.circle(img, (sx(a), sy(b)), 3, (220, 60, 40), -1, cv2.LINE_AA)
    cv2.putText(img, f"{row['task']} placement {row['placement']} {NAMES.get(row['method'], row['method'])}: "
                "executed (line) vs reference waypoints (dots)", (left, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (20, 20, 20), 1, cv2.LINE_AA)
    cv2.putText(img, f"time [s] {t0:.1f} .. {t1:.1f}", (left, H - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (40, 40, 40), 1, cv2.LINE_AA)
    return _write(img, path)


def _write(img_rgb: np.ndarray, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    return path


def public_rows(rows: list[dict]) -> list[dict]:
    """Rows without the bulky private fields (logs), JSON-ready."""
    out = []
    for r in rows:
        out.append(json.loads(json.dumps({k: v for k, v in r.items() if not k.startswith("_")}, default=_json)))
    return out


def _json(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    return str(v)
