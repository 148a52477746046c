"""Changes after calibration (issue 20): a payload, a creeping tendon, a bumped base, each unknown to the fit.

One quick session is calibrated once; each case resumes a copy of it with ``--after-fit`` (the cameras,
the excitation and the fit are reused, the test runs are redone on the changed robot). The closed loop
must hold the tip where the calibrated open loop drifts.
"""

from __future__ import annotations

import json
import shutil

import pytest
from tdcr.control.cli import main

pytestmark = pytest.mark.slow

QUICK = ["--quick", "8", "--no-video", "--no-rerun", "--modes", "open_loop_calibrated", "closed_loop"]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    out = tmp_path_factory.mktemp("after_fit") / "base"
    assert main(["session", *QUICK, "--out", str(out)]) == 0
    return out


def test_unchanged_the_closed_loop_passes_the_deadband_and_vision_agrees(calibrated):
    # issue 20: the actuators stop within 0.05 mm of their command; the loop must still put the tip within
    # 0.10 mm, as the cameras measure it to 0.05 mm
    m = json.loads((calibrated / "report.json").read_text())["modes"]
    cl = m["closed_loop"]
    assert cl["rmse_true_m"] <= 0.10e-3 < m["open_loop_calibrated"]["rmse_true_m"]
    assert abs(cl["rmse_vision_m"] - cl["rmse_true_m"]) <= 0.05e-3


@pytest.mark.parametrize("change", ["payload:0.02", "creep:1:0.5", "bump:0.5,0.3"])
def test_the_closed_loop_holds_the_tip_after_a_change_the_fit_never_saw(calibrated, tmp_path, change):
    out = tmp_path / "s"
    shutil.copytree(calibrated, out)
    assert main(["session", *QUICK, "--after-fit", change, "--out", str(out), "--resume"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert {"cameras", "excitation", "fit"} <= set(report["reused"])      # the model was not refitted
    assert report["after_fit"] == [change]
    ol, cl = (report["modes"][m]["rmse_true_m"] for m in ("open_loop_calibrated", "closed_loop"))
    base = json.loads((calibrated / "report.json").read_text())["modes"]["open_loop_calibrated"]["rmse_true_m"]
    assert ol > base + 1e-4                      # the change moved the calibrated open loop off its targets
    assert cl <= 3e-4 and cl < ol                # the closed loop put it back
    assert "the closed loop is the best mode" in report["verdict"]
    meta = json.loads((out / "closed_loop" / "recording.json").read_text())
    assert meta["after_fit"] == [change]


def test_a_change_the_rig_cannot_apply_is_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["session", *QUICK, "--after-fit", "payload:-1", "--out", str(out)]) == 2
    assert "payload" in capsys.readouterr().err and not out.exists()
