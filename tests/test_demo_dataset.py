"""The committed demo session: replay and compare work on it right after install."""

import json
from pathlib import Path

import numpy as np
import pytest
from tdcr.control.cli import main
from tdcr.control.compare import compare, load_run

DEMO = Path(__file__).resolve().parents[1] / "datasets" / "demo_session"


def test_demo_is_small_enough_to_commit():
    size = sum(p.stat().st_size for p in DEMO.rglob("*") if p.is_file())
    assert size <= 30e6


def test_compare_on_the_demo_reproduces_its_report():
    report = json.loads((DEMO / "report.json").read_text())
    rows = {r["run"]: r for r in compare([DEMO])}
    assert list(rows) == ["open_loop_nominal", "open_loop_calibrated", "closed_loop"]
    for mode, s in report["modes"].items():
        assert rows[mode]["rmse_true_m"] == pytest.approx(s["rmse_true_m"], rel=1e-6)
        assert rows[mode]["rmse_vision_m"] == pytest.approx(s["rmse_vision_m"], rel=1e-6)


def test_replay_of_a_demo_recording_tracks_the_tip_in_3d(tmp_path, capsys):
    out = tmp_path / "replay"
    assert main(["replay", str(DEMO / "closed_loop"), "--out", str(out), "--no-rrd", "--max-frames", "40"]) == 0
    # a simulated rig's recording: the replay scores itself against truth.csv, as computed here below
    import re
    said = re.search(r"truth.csv \(the simulated rig's truth\), (\d+) frames: filtered tip ([\d.]+) mm RMS",
                     capsys.readouterr().out)
    assert said and int(said.group(1)) == 40
    import csv
    rows = list(csv.DictReader((out / "track.csv").open()))
    tip = np.array([[float(r[f"tip_filt_{a}_m"]) for a in "xyz"] for r in rows])
    truth = load_run(DEMO / "closed_loop").tip_true[: len(tip)]
    ok = np.array([r["accepted"] == "1" for r in rows])
    # two cameras, triangulated from mp4v video: sub-millimetre against the rig's truth
    assert ok.mean() > 0.9 and np.sqrt(np.mean(np.sum((tip[ok] - truth[ok]) ** 2, axis=1))) < 0.5e-3
    every = np.isfinite(tip).all(1)
    assert float(said.group(2)) == pytest.approx(np.sqrt(np.mean(np.sum((tip[every] - truth[every]) ** 2, 1))) * 1e3,
                                                 abs=5e-4)
