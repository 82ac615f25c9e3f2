"""``hrt1 synth`` and ``hrt1 bench synth`` on the command line."""
from __future__ import annotations

import importlib
import json

import pytest

from server.cli import main

gen_mod = importlib.import_module("pipeline.synth.generate")


def test_list_tasks(capsys):
    assert main(["synth", "--list"]) == 0
    out = capsys.readouterr().out
    for name in ("move_box", "box_on_plate", "toy_in_bin", "bottle_on_shelf"):
        assert name in out
    assert main(["synth", "--list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["tasks"]
    assert {r["name"] for r in rows} >= {"move_box", "box_on_plate", "toy_in_bin", "bottle_on_shelf"}
    assert all("description" in r and "secondary" in r for r in rows)


def test_bad_task_is_named(capsys, tmp_path):
    assert main(["synth", "box_on_moon", "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert "box_on_moon" in err and "box_on_plate" in err
    assert not (tmp_path / "x").exists()
    assert main(["synth", "--out", str(tmp_path / "x")]) == 1  # no task at all
    assert "TASK" in capsys.readouterr().err


def test_refuses_to_overwrite_and_names_the_folder(capsys, tmp_path):
    out = tmp_path / "scene"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["synth", "move_box", "--seed", "1", "--out", str(out), "--frames", "12"]) == 1
    err = capsys.readouterr().err
    assert str(out) in err and "--overwrite" in err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]  # no partial sibling either
    # with --overwrite it is replaced by a scene, and the JSON summary goes to stdout
    rc = main(["synth", "move_box", "--seed", "1", "--out", str(out), "--frames", "12",
               "--live-frames", "2", "--overwrite", "--json"])
    cap = capsys.readouterr()
    assert rc == 0
    summary = json.loads(cap.out)
    assert summary["task"] == "move_box" and summary["demo_frames"] == 12 and summary["live_frames"] == 2
    assert summary["goal_demo_final"] and not summary["goal_demo_initial"] and summary["reachable"]
    assert "frame/s" not in cap.err  # no progress bar when stderr is not a terminal (CI logs)
    assert sorted(p.name for p in out.iterdir()) == ["demo", "live", "truth"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


def test_a_failed_run_leaves_nothing(monkeypatch, tmp_path, capsys):
    calls = {"n": 0}
    real = gen_mod.SceneRenderer.demo_frame

    def failing(self, i):
        calls["n"] += 1
        if i == 6:
            raise RuntimeError("disk on fire")
        return real(self, i)

    monkeypatch.setattr(gen_mod.SceneRenderer, "demo_frame", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        main(["synth", "box_on_plate", "--out", str(tmp_path / "scene"), "--frames", "12"])
    assert calls["n"] == 7
    assert list(tmp_path.iterdir()) == []


def test_too_few_frames_is_refused(capsys, tmp_path):
    assert main(["synth", "move_box", "--out", str(tmp_path / "s"), "--frames", "5"]) == 1
    assert "--frames" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_bench_synth_prints_figures_and_a_json_row(capsys):
    assert main(["bench", "synth", "--frames", "12", "--live-frames", "1"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert any("median" in line for line in lines)
    row = json.loads(lines[-1])
    assert row["bench"] == "synth" and row["frames"] == 12
    assert row["frame_ms_median"] > 0 and row["total_s"] > 0 and row["pass"]
    assert main(["bench", "synth", "--frames", "12", "--live-frames", "1", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and json.loads(out[0])["bench"] == "synth"
