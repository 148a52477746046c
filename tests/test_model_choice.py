"""Model choice from data, the one-camera ray fit and the session's warnings (issue 12).

Data are made by known models (each backbone kind, perturbed as a real robot is) at the session's own
excitation, with tracking noise; the session's fit must say which kind made them."""

import numpy as np
import pytest
from tdcr.calib import builtin_robot
from tdcr.calib.model import CalibratedModel
from tdcr.calib.recipe import fit_rays, fit_session_model
from tdcr.control.session.report import warnings as session_warnings
from tdcr.control.trajectories import excitation_trajectory


@pytest.fixture(scope="module")
def robot():
    return builtin_robot()


def _truth(robot, kind):
    L = robot.segments[0].length
    return CalibratedModel.nominal(robot, kind=kind, length=[0.977 * L], offset=[robot.segments[0].tendon_offset * 1.05],
                                   rotation=[0.06], zero=[1.5e-3, -1e-3, 0.5e-3], stiffness=[0.03],
                                   base2sensor=[0.01, -0.015, 0.0, 1e-3, -2e-3, 0.5e-3])


def _data(robot, truth, n=30, noise=1e-4, seed=0):
    q = excitation_trajectory(robot, n, 1.0).q
    rng = np.random.default_rng(seed)
    return q, truth.tip(q) + rng.normal(0, noise, (n, 3))


@pytest.mark.parametrize("kind", ["extensible", "inextensible"])
def test_auto_chooses_the_kind_that_made_the_data_and_reports_both(robot, kind):
    q, tip = _data(robot, _truth(robot, kind))
    res, scores = fit_session_model(robot, q, tip, "auto")
    assert scores["kind"] == kind == res.model.kind
    other = {"extensible": "inextensible", "inextensible": "extensible"}[kind]
    assert set(scores["kinds"]) == {kind, other}
    assert scores["kinds"][kind]["cv_rmse"] < scores["kinds"][other]["cv_rmse"]
    assert scores["kinds"][kind]["cv_rmse"] < 5e-4            # near the 0.1 mm noise (x sqrt 3)


def test_an_explicit_kind_is_forced(robot):
    q, tip = _data(robot, _truth(robot, "inextensible"))
    res, scores = fit_session_model(robot, q, tip, "extensible")
    assert res.model.kind == "extensible" and list(scores["kinds"]) == ["extensible"]
    assert scores["chosen_by"] == "--kind"


def test_one_camera_fit_to_rays_recovers_what_a_plane_intersection_spoils(robot):
    # one camera at 0.5 m looking along +y: a tip off the plane y = y0 is seen where its ray meets the plane.
    # Fitting those points is wrong by the out-of-plane motion; fitting the rays is not.
    # the base's position comes from the camera's calibration (one camera sees no scale along its rays)
    truth = _truth(robot, "extensible").replace(base=[0.01, -0.015, 0.0, 0.0, 0.0, 0.0])
    q, tip = _data(robot, truth, noise=0.0)
    c = np.array([0.0, -0.55, 0.12])
    y0 = float(robot.tip_marker.offset[1])
    d = tip - c
    seen = c + d * ((y0 - c[1]) / d[:, 1])[:, None]          # ray-plane points, what the eyes report
    plane = fit_session_model(robot, q, seen, "extensible", residual=False)[0].model
    rays = fit_session_model(robot, q, seen, "extensible", center=c)
    err_plane = np.sqrt(np.mean(np.sum((plane.tip(q) - tip) ** 2, axis=1)))
    err_rays = np.sqrt(np.mean(np.sum((rays[0].model.tip(q) - tip) ** 2, axis=1)))
    assert err_plane > 3e-3                                  # the spiral leaves the plane by up to 0.1 m
    assert err_rays < 5e-4
    assert rays[1]["held_out"]["metric"] == "distance to the camera ray"


def test_fit_rays_without_a_centre_is_the_plain_fit(robot):
    from tdcr.calib.fit import fit
    from tdcr.calib.recipe import excitation_spec as _fit_spec
    q, tip = _data(robot, _truth(robot, "extensible"), n=16)
    a = fit_rays(q, tip, robot, _fit_spec("extensible")).model
    b = fit(q, tip, robot, _fit_spec("extensible")).model
    np.testing.assert_allclose(a.tip(q), b.tip(q), atol=1e-12)


def _report(held, nominal, ol, cl, fault=None):
    return {"fit": {"kind": "extensible", "held_out": {"rmse": held}, "held_out_nominal": {"rmse": nominal}},
            "modes": {"open_loop_calibrated": {"rmse_true_m": ol, "rmse_floor_m": 0.0},
                      "closed_loop": {"rmse_true_m": cl, "rmse_floor_m": 0.0, "fault": fault}}}


def test_warnings_say_what_got_worse_and_nothing_else():
    said = []
    assert session_warnings(_report(1e-3, 5e-3, 2e-3, 1e-3), said.append) == []
    w = session_warnings(_report(6e-3, 5e-3, 2e-3, 1e-3), said.append)
    assert len(w) == 1 and "worse than the nominal" in w[0]
    w = session_warnings(_report(1e-3, 5e-3, 2e-3, 3e-3), said.append)
    assert len(w) == 1 and "closed loop is worse" in w[0]
    # both at the same floor, within the samples' noise (the rod plant at --quick 8: 4.3295 against 4.3292 mm): the same
    assert session_warnings(_report(1e-3, 5e-3, 4.330e-3, 4.332e-3), said.append) == []
    w = session_warnings(_report(1e-3, 5e-3, 4.330e-3, 4.45e-3), said.append)
    assert len(w) == 1 and "closed loop is worse" in w[0] and "4.450" in w[0]
    w = session_warnings(_report(1e-3, 5e-3, 2e-3, None, fault="actuator 1 stalled"), said.append)
    assert len(w) == 1 and "fault" in w[0]
    assert all(m.startswith("WARNING") for m in said)


def test_a_dominating_reachability_floor_is_said():
    said = []
    r = _report(1e-3, 5e-3, 4.3e-3, 4.2e-3)
    r["modes"]["closed_loop"]["rmse_floor_m"] = 4.0e-3
    session_warnings(r, said.append)
    assert any("reachability floor" in m and "closed_loop" in m for m in said)


# ------------------------------------------------- `tdcr fit --kind auto` (the default) on data of a known kind

def _bends_and_common_mode(robot, rng, n):
    """Bends up to 12 mm of tendon travel in every direction plus a common-mode pull of 0 to 2 % of the
    length (what tells a backbone that shortens from one that does not), displacements (n, 3) in m."""
    sigma = np.radians([90.0, 210.0, 330.0])
    phi, amp = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 0.012, n)
    return amp[:, None] * np.cos(sigma[None] - phi[:, None]) + rng.uniform(0, 0.02 * robot.length, (n, 1))


def _extensible_model_data(robot, seed, n=150):
    """The extensible CC model, perturbed as a real robot is, with 0.1 mm tracking noise."""
    rng = np.random.default_rng(seed)
    s0 = robot.segments[0]
    truth = CalibratedModel.nominal(robot, kind="extensible", length=[s0.length * rng.uniform(0.96, 1.04)],
                                    offset=[s0.tendon_offset * rng.uniform(0.95, 1.05)],
                                    rotation=[rng.uniform(-0.1, 0.1)], zero=rng.uniform(-1.5e-3, 1.5e-3, 3),
                                    base2sensor=[0.01, -0.015, 0.0, 1e-3, -2e-3, 0.5e-3])
    q = _bends_and_common_mode(robot, rng, n)
    return q, truth.tip(q) + rng.normal(0, 1e-4, (n, 3))


def _rod_plant_data(robot, seed, n=150):
    """The virtual rig's inextensible rod plant (its own quasi-static mechanics, true parameters drawn from
    the seed), stepped through the displacements in order, with 0.1 mm tracking noise."""
    from tdcr.control.sim.plants import RodPlant, draw_rod_params
    rng = np.random.default_rng(seed)
    plant = RodPlant(robot, draw_rod_params(robot, np.random.default_rng(seed + 100)))
    q = _bends_and_common_mode(robot, rng, n)
    tip = []
    for qk in q:
        assert plant.step(qk).converged
        tip.append(plant.tip())
    return q, np.array(tip) + rng.normal(0, 1e-4, (n, 3))


@pytest.mark.parametrize(("made_by", "kind"), [(_extensible_model_data, "extensible"), (_rod_plant_data, "inextensible")],
                         ids=["extensible-model", "rod-plant"])
def test_tdcr_fit_by_default_keeps_the_kind_that_made_the_data_and_says_by_what_figures(robot, tmp_path, capsys,
                                                                                       made_by, kind):
    import json

    from tdcr.calib.tipdata import TipData, save_csv
    from tdcr.control.cli import main
    q, tip = made_by(robot, seed=1)
    save_csv(TipData(q, tip), tmp_path / "d.csv")
    # the residual is learned after the kind is chosen: physics only keeps the test short
    argv = ["fit", str(tmp_path / "d.csv"), "--robot", "mosqueda2018", "--residual", "none"]
    assert main([*argv, "--out", str(tmp_path / "auto.json")]) == 0
    out = capsys.readouterr().out
    fit = json.loads((tmp_path / "auto.json").read_text())
    choice, other = fit["kind_choice"], {"extensible": "inextensible", "inextensible": "extensible"}[kind]
    assert choice["kind"] == kind == fit["model"]["kind"] and choice["n"] == fit["data"]["n_train"]
    cv = choice["cv_rmse_m"]
    assert set(cv) == {kind, other} and cv[kind] < cv[other] and cv[kind] < 5e-4   # near the noise (x sqrt 3)
    if kind == "inextensible":
        assert cv[other] > 2 * cv[kind]          # the CC model's length follows the pulls; the rod's does not
    line = next(ln for ln in out.splitlines() if ln.startswith("backbone:"))
    assert line.startswith(f"backbone: {kind}, chosen by 3-fold cross-validated RMSE")
    assert f"{kind} {cv[kind] * 1e3:.3f} mm" in line and f"{other} {cv[other] * 1e3:.3f} mm" in line
    # an explicit kind is fitted as given, and said so
    assert main([*argv, "--kind", other, "--out", str(tmp_path / "given.json")]) == 0
    given = json.loads((tmp_path / "given.json").read_text())
    assert given["model"]["kind"] == other and given["kind_choice"] is None
    assert f"backbone: {other} (given, not chosen)" in capsys.readouterr().out
