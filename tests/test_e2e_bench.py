"""``hrt1 bench e2e --quick``: the benchmark's quick subset, end to end through the CLI, as a user runs it.

Asserts what the subset must show (success rates, the closed loop correcting odometry drift,
one report with its plots) and that a task whose demo cannot be processed is reported per trial
while the run goes on.
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from pipeline.e2e.config import METHODS, QUICK_TASKS


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2e")
    cli = "import sys; from server.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.run([sys.executable, "-c", cli, "bench", "e2e", "--quick", "--json", "--out", str(out)],
                          capture_output=True, text=True, timeout=900)
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    return proc, rows, out


def test_quick_subset_runs_every_trial(quick):
    proc, rows, _ = quick
    trials = [r for r in rows if "bench" not in r]
    assert len(trials) == len(QUICK_TASKS) * len(METHODS), proc.stderr[-2000:]
    for r in trials:
        assert r["status"] in ("ok", "stopped", "failed")
        if r["status"] != "ok":
            assert r["stage"] and r["reason"], r  # every stop and failure says where and why


def test_quick_subset_success_rates(quick):
    _, rows, _ = quick
    s = next(r for r in rows if r.get("bench") == "e2e")
    ours = s["methods"]["hrt1"]
    # the quick subset: ours completes at least half of its trials and grasps in every completed one
    assert ours["task_completion"] >= ours["trials"] / 2, s
    assert ours["grasp_success"] >= ours["task_completion"]
    for m in s["methods"].values():
        assert m["task_completion"] <= m["grasp_success"] <= m["trials"]


def test_closed_loop_corrects_the_odometry_drift(quick):
    _, rows, _ = quick
    by = {(r["task"], r["placement"], r["method"]): r for r in rows if "bench" not in r}
    pairs = [(by[k], by[(k[0], k[1], "hrt1_open")]) for k in by if k[2] == "hrt1" and (k[0], k[1], "hrt1_open") in by]
    both = [(a, b) for a, b in pairs if a.get("tracking") and b.get("tracking")]
    assert both, "no trial executed with both the closed and the open loop"
    for closed, opened in both:
        drift = opened["drive"]["odom_error_m"]
        assert closed["tracking"]["e_trans"] < 0.005
        if drift > 0.005:  # the open loop carries the drift into the arm; the second look removes it
            assert opened["tracking"]["e_trans"] > 0.5 * drift
            assert closed["tracking"]["e_trans"] < opened["tracking"]["e_trans"]


def test_quick_report_is_written(quick):
    _, _, out = quick
    md = (out / "report.md").read_text()
    assert "Grasp success and task completion" in md and "total" in md
    assert (out / "bars.png").stat().st_size > 1000
    res = json.loads((out / "results.json").read_text())
    assert res["summary"]["config"]["tasks"] == list(QUICK_TASKS)


def test_a_demo_that_cannot_be_processed_is_reported_and_the_run_goes_on(tmp_path, monkeypatch):
    import dataclasses

    from pipeline.e2e import prepare, run
    from pipeline.e2e.config import E2EConfig
    from pipeline.errors import InputError

    def broken(task, out, cfg):
        raise InputError(f"{task}: the demo's depth is in metres, expected uint16 millimetres")

    monkeypatch.setattr(prepare, "prepare_demo", broken)
    cfg = dataclasses.replace(E2EConfig(), tasks=("move_box", "box_on_plate"), placements=2)
    res = run.run_benchmark(cfg, tmp_path)
    assert len(res["rows"]) == 2 * 2 * len(METHODS)
    assert all(r["status"] == "failed" and r["stage"] == "demo" and "millimetres" in r["reason"] for r in res["rows"])
    assert res["summary"]["methods"]["hrt1"]["failed"] == 4
    assert res["summary"]["pass"] is False
