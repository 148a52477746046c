"""A two-segment session end to end on the spring plant (slow: one quick session).

The spring plant is the extensible model's physics, so the data must choose that kind; the excitation is
sized to the two-segment fit's parameters and bends each segment on its own, and the calibrated open loop
must then be as good as a one-segment robot's (issue 21: 1.0 mm at ``--quick 8``). Truth is the plant's
own tip marker, which no step of the session sees.
"""

import pytest
from tdcr.calib import builtin_robot
from tdcr.calib.fit import n_free_parameters
from tdcr.calib.specs import excitation_spec
from tdcr.control.session import SessionOptions, run_session

pytestmark = pytest.mark.slow


def test_a_two_segment_quick_session_chooses_the_plants_kind_and_calibrates_its_open_loop(tmp_path):
    robot = builtin_robot("seed_two_segment")
    report = run_session(tmp_path / "session", robot,
                         SessionOptions(quick=8, video=False, rerun=False, progress=False))
    assert report["fit"]["kind"] == "extensible"
    kinds = report["fit"]["kinds"]
    assert kinds["extensible"]["cv_rmse"] < kinds["inextensible"]["cv_rmse"]
    # the spiral alone has more settled samples than the richer fit has parameters
    k = n_free_parameters(robot, excitation_spec("inextensible", hysteresis=True))
    assert report["excitation"]["samples"] > k
    m = report["modes"]
    assert m["open_loop_nominal"]["rmse_true_m"] >= 5e-3            # something to calibrate
    assert m["open_loop_calibrated"]["rmse_true_m"] <= 1.0e-3
    assert m["closed_loop"]["rmse_true_m"] <= m["open_loop_calibrated"]["rmse_true_m"]
