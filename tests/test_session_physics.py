"""Sessions on physics and setups they were not tuned to (issue 12; slow: three quick sessions).

The rod plant (inextensible, gravity, 2.3 % shorter than its robot file at seed 0) must be recognised
as inextensible from its own excitation, survive that excitation, and say that the unreachable targets,
not the control, limit its RMSE; one camera must calibrate from rays; ``--strict`` must fail a session
whose closed loop is worse than its open loop.
"""

import json

import pytest
from tdcr.calib import builtin_robot
from tdcr.control.cli import main
from tdcr.control.session import SessionOptions, run_session

pytestmark = pytest.mark.slow
ROBOT = builtin_robot()


@pytest.fixture(scope="module")
def rod_session(tmp_path_factory):
    out = tmp_path_factory.mktemp("rod")
    opts = SessionOptions(plant="rod", quick=8, video=False, rerun=False, progress=False)
    return out, run_session(out, ROBOT, opts)


def test_the_rod_is_recognised_as_inextensible_and_both_kinds_are_reported(rod_session):
    _, report = rod_session
    f = report["fit"]
    assert f["kind"] == "inextensible" and f["chosen_by"].startswith("3-fold")
    assert f["kinds"]["inextensible"]["cv_rmse"] < f["kinds"]["extensible"]["cv_rmse"]
    assert report["excitation"]["samples"] >= 16                   # the excitation ran to its end
    assert report["modes"]["open_loop_calibrated"]["fault"] is None


def test_the_rods_unreachable_targets_set_a_floor_that_is_said(rod_session):
    out, report = rod_session
    m = report["modes"]
    floor = report["reachability"]["rmse_floor_m"]
    # seed 0's rod is 5 mm short of the straight start: every target is out of reach by millimetres
    assert report["reachability"]["out_of_reach"] == report["reachability"]["samples"]
    assert 3e-3 < floor < 6e-3
    assert floor <= m["open_loop_calibrated"]["rmse_true_m"] + 2e-4    # nothing beats the floor (truth, 0.2 mm)
    assert m["open_loop_calibrated"]["rmse_true_m"] < floor + 1.5e-3   # and the calibrated model comes close
    assert m["open_loop_calibrated"]["rmse_true_m"] < m["open_loop_nominal"]["rmse_true_m"]
    assert any("reachability floor" in msg and "open_loop_calibrated" in msg for _, msg in report["events"])
    md = (out / "report.md").read_text()
    assert "floor (mm)" in md and "cross-validated" in md
    assert json.loads((out / "report.json").read_text())["modes"]["closed_loop"]["rmse_floor_m"] > 3e-3


def test_one_camera_calibrates_from_rays(tmp_path):
    opts = SessionOptions(n_cameras=1, quick=8, video=False, rerun=False, progress=False)
    report = run_session(tmp_path, ROBOT, opts)
    m = report["modes"]
    assert report["fit"]["kind"] == "extensible"
    assert report["fit"]["held_out"]["metric"] == "distance to the camera ray"
    # issue 12 measured 81.8 mm calibrated and 77.3 mm closed loop (quick 8) before the ray fit
    assert m["open_loop_calibrated"]["rmse_true_m"] < 3.5e-3
    # issue 20: the loop corrects across the ray what the camera sees, the depth is the model's
    assert m["closed_loop"]["rmse_true_m"] <= 0.5e-3 < m["open_loop_calibrated"]["rmse_true_m"]
    assert m["open_loop_calibrated"]["rmse_true_m"] < m["open_loop_nominal"]["rmse_true_m"] / 3


def test_on_the_rod_the_closed_loop_beats_the_open_loop_where_the_targets_are_reachable(rod_session, tmp_path):
    # the seed trajectory's targets moved to the nearest tip the rod session's calibrated model reaches
    # within the actuator limits (docs/closed_loop.md): a trajectory inside the calibrated reachable set
    from tdcr.calib.hybrid import model_from_dict
    from tdcr.control.controllers import Limits
    from tdcr.control.trajectories import seed_bend
    out, _ = rod_session
    model = model_from_dict(json.loads((out / "fit.json").read_text())["model"])
    lim = Limits.from_robot(ROBOT)
    traj = seed_bend(ROBOT)
    tip = model.tip(model.inverse(traj.tip, q_min=lim.q_min, q_max=lim.q_max, pretension=lim.pretension))
    csv_path = tmp_path / "reachable.csv"
    csv_path.write_text("t_s,x_m,y_m,z_m\n" + "".join(f"{float(t)!r},{float(p[0])!r},{float(p[1])!r},{float(p[2])!r}\n"
                                                    for t, p in zip(traj.t_s, tip)))
    opts = SessionOptions(plant="rod", quick=8, video=False, rerun=False, progress=False, trajectory=str(csv_path),
                          modes=("open_loop_calibrated", "closed_loop"))
    m = run_session(tmp_path / "s", ROBOT, opts)["modes"]
    assert m["closed_loop"]["rmse_floor_m"] < 0.1e-3                         # the targets are in reach
    assert m["closed_loop"]["rmse_true_m"] < 0.7 * m["open_loop_calibrated"]["rmse_true_m"]


def test_strict_fails_a_session_whose_closed_loop_is_worse(tmp_path, capsys):
    # the extensible model forced on the rod: its closed loop pulls the common mode it believes shortens
    # the robot and ends far worse than its open loop (issue 12: the closed loop faulted with a stall)
    rc = main(["session", "--out", str(tmp_path / "s"), "--plant", "rod", "--kind", "extensible", "--quick", "16",
               "--modes", "open_loop_calibrated", "closed_loop", "--no-video", "--no-rerun", "--task-rounds", "0",
               "--strict"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "WARNING: the closed loop" in err and "--strict" in err
    report = json.loads((tmp_path / "s" / "report.json").read_text())
    assert report["warnings"] and report["fit"]["chosen_by"] == "--kind"
