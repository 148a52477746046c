"""Calibration: synthetic recovery with honest standard errors (acceptance 1),
identifiability warnings, statistics, the held-out split, and the real datasets
through the CLI (acceptance 2 and 3)."""

import json

import numpy as np
import pytest
from conftest import DATA
from tdcr.calib import builtin_robot
from tdcr.calib.fit import FitSpec, evaluate, fit, kabsch, split
from tdcr.calib.model import CalibratedModel
from tdcr.control.cli import main

ARMLAB = DATA / "armlab-tdcr" / "Dataset.txt"
OPENCR = DATA / "opencr-ftdcr" / "ftdcr_v4" / "tdcr_sysid_20260511-183002_{}.csv"
needs_data = pytest.mark.skipif(not ARMLAB.is_file() or not OPENCR.parent.is_dir(),
                                reason=f"real datasets not found beside the checkout ({DATA})")


def synthetic_truth(robot, rng, kind):
    """Parameters drawn around nominal, the sensor frame somewhere in front of the robot."""
    L = np.array([s.length for s in robot.segments])
    d = np.array([s.tendon_offset for s in robot.segments])
    base = np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.2, 0.2, 3)])
    return CalibratedModel.nominal(robot, kind, length=L * rng.uniform(0.85, 1.15, L.size),
                                   offset=d * rng.uniform(0.85, 1.15, d.size), base2sensor=base)


@pytest.mark.parametrize("kind", ["extensible", "inextensible"])
def test_recovered_parameters_within_3_standard_errors_in_95_percent_of_100_trials(kind):
    robot = builtin_robot("armlab_tdcr")
    spec = FitSpec(kind=kind, free=("length", "offset", "base"), loss="linear", starts=1, slack=False)
    hits = 0
    for seed in range(100):
        rng = np.random.default_rng(seed)
        truth = synthetic_truth(robot, rng, kind)
        q = rng.uniform(0, 0.01, (80, 3))
        tip = truth.tip(q) + rng.normal(0, 1e-4, (80, 3))          # 0.1 mm noise
        res = fit(q, tip, robot, spec)
        true = np.concatenate([truth.length, truth.offset, truth.base2sensor])
        hits += bool(np.all(np.abs(res.values - true) <= 3 * res.se))
        assert res.rank == 8
    assert hits >= 95, f"only {hits} of 100 trials within 3 standard errors"


def test_slack_model_standard_errors_cover_the_truth_too():
    """The default model (inextensible, slack) with tendon zero offsets free: released
    cables (q < 0) go slack, so the zero offsets are identified only by the taut ones."""
    robot = builtin_robot("armlab_tdcr")
    spec = FitSpec(free=("length", "offset", "base", "zero"), loss="linear")
    hits = 0
    for seed in range(100):
        rng = np.random.default_rng(seed)
        truth = synthetic_truth(robot, rng, "inextensible").replace(zero=rng.uniform(-5e-4, 5e-4, 3))
        q = rng.uniform(-0.005, 0.01, (80, 3))
        tip = truth.tip(q) + rng.normal(0, 1e-4, (80, 3))
        res = fit(q, tip, robot, spec)
        true = np.concatenate([truth.length, truth.offset, truth.zero, truth.base2sensor])   # vector order
        hits += bool(np.all(np.abs(res.values - true) <= 3 * res.se))
    assert hits >= 95, f"only {hits} of 100 trials within 3 standard errors"


def test_slack_model_is_recovered_on_a_three_segment_robot():
    robot = builtin_robot("opencr_ftdcr_v4")
    rng = np.random.default_rng(11)
    truth = synthetic_truth(robot, rng, "inextensible").replace(
        zero=rng.uniform(-5e-4, 5e-4, 9), stiffness=rng.uniform(0.05, 0.3, 3))
    q = rng.uniform(-0.01, 0.006, (400, 9))
    tip = truth.tip(q) + rng.normal(0, 1e-4, (400, 3))
    spec = FitSpec(free=("length", "offset", "base", "rotation[1,2]", "zero", "stiffness"), loss="linear",
                   starts=1)
    res = fit(q[:300], tip[:300], robot, spec)
    held = evaluate(res.model, q[300:], tip[300:])
    assert held["rmse"] < 2e-4                      # the 0.1 mm noise (x sqrt 3), not model error
    np.testing.assert_allclose(res.model.length, truth.length, atol=4 * res.se[:3].max() + 1e-6)


def test_base_yaw_and_first_pattern_rotation_are_flagged_as_one_motion():
    robot = builtin_robot("armlab_tdcr")
    rng = np.random.default_rng(3)
    truth = synthetic_truth(robot, rng, "extensible")
    q = rng.uniform(0, 0.01, (60, 3))
    res = fit(q, truth.tip(q), robot, FitSpec(kind="extensible", free=("length", "offset", "rotation", "base"),
                                             loss="linear", starts=1))
    assert res.rank == 8
    assert any("rank deficient" in w and "rotation[s0]" in w for w in res.warnings), res.warnings
    ident = dict(zip(res.names, res.identified()))
    assert ident["rotation[s0]"] == "no: rank deficient" and ident["base.rx"] == "yes", ident
    # 60 samples of one segment: length and the base distance move the tip alike, and the table says so
    i, j = res.names.index("length[s0]"), res.names.index("base.tz")
    if abs(res.corr[i, j]) > 0.99:
        assert ident["length[s0]"] == f"no: correlation {res.corr[i, j]:+.3f} with base.tz"
    assert "identified by the data" in res.table()


def test_a_parameter_pushed_against_its_physical_range_is_not_identified():
    robot = builtin_robot("armlab_tdcr")
    rng = np.random.default_rng(5)
    truth = synthetic_truth(robot, rng, "extensible")
    q = rng.uniform(0, 0.01, (80, 3))
    true_len = truth.length[0]
    res = fit(q, truth.tip(q), robot, FitSpec(kind="extensible", free=("length", "offset", "base"), loss="linear",
                                             bounds={"length": (0.5 * true_len, 0.9 * true_len)}))
    ident = dict(zip(res.names, res.identified()))
    assert ident["length[s0]"] == "no: at its bound", ident
    # the table names the bound in mm, as its rows are (the bound asked for: 0.5 and 0.9 of the true length)
    [line] = [ln for ln in res.table().splitlines() if "at their bounds" in ln]
    assert f"length[s0] beyond [{0.5 * true_len * 1e3:.4g}, {0.9 * true_len * 1e3:.4g}] mm" in line


def test_planar_data_are_flagged():
    robot = builtin_robot("armlab_tdcr")
    rng = np.random.default_rng(4)
    truth = CalibratedModel.nominal(robot, "extensible")
    t = rng.uniform(0, 0.008, 50)
    q = np.stack([t, np.zeros_like(t), np.zeros_like(t)], axis=1)      # one cable: one bending plane
    res = fit(q, truth.tip(q), robot, FitSpec(kind="extensible", free=("length", "offset", "rotation"),
                                             loss="linear", starts=1))
    assert any("plane" in w for w in res.warnings), res.warnings


def test_evaluate_statistics_and_the_mean_offset_aligned_rmse():
    robot = builtin_robot("mosqueda2018")
    model = CalibratedModel.nominal(robot)
    q = np.random.default_rng(5).uniform(0, 0.01, (50, 3))
    s = evaluate(model, q, model.tip(q) + [0.003, 0.0, -0.004])      # a pure offset of 5 mm
    assert s["rmse"] == pytest.approx(0.005) and s["max"] == pytest.approx(0.005)
    assert s["aligned_rmse"] < 1e-12
    np.testing.assert_allclose(s["mean_offset"], [-0.003, 0.0, 0.004])


def test_split_is_seeded_disjoint_and_sized():
    tr, te = split(30, 1 / 3, seed=7)
    assert len(te) == 10 and len(tr) == 20 and not set(tr) & set(te)
    assert np.array_equal(split(30, 1 / 3, seed=7)[1], te) and not np.array_equal(split(30, 1 / 3, 8)[1], te)
    with pytest.raises(ValueError):
        split(30, 1.5)


def test_kabsch_recovers_a_rigid_motion():
    rng = np.random.default_rng(6)
    from scipy.spatial.transform import Rotation
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    src = rng.normal(size=(20, 3))
    R2, t2 = kabsch(src, src @ R.T + [1, 2, 3])
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, [1, 2, 3], atol=1e-12)


def test_fit_result_json_and_table(tmp_path):
    robot = builtin_robot("armlab_tdcr")
    rng = np.random.default_rng(8)
    truth = synthetic_truth(robot, rng, "inextensible")
    q = rng.uniform(0, 0.01, (60, 3))
    res = fit(q, truth.tip(q), robot, FitSpec(free=("length", "offset", "base"), starts=1))
    d = json.loads(res.to_json())
    assert d["model"]["format"] == "tdcr.calibrated_model" and len(d["parameters"]) == 8
    back = CalibratedModel.from_dict(d["model"])
    np.testing.assert_allclose(back.tip(q), res.model.tip(q), atol=1e-15)
    assert "length[s0]" in res.table() and "mm" in res.table()


# ---------------------------------------------------------------- real data, through the CLI

@needs_data
@pytest.mark.slow
def test_armlab_held_out_rmse_beats_the_plain_cc_fit(tmp_path, capsys):
    out = tmp_path / "fit.json"
    # the extensible backbone: what the data choose here (README), and a 2 s fit
    assert main(["fit", f"armlab:{ARMLAB}", "--robot", "armlab_tdcr", "--out", str(out),
                 "--holdout", "0.3333333333", "--seed", "0", "--kind", "extensible"]) == 0
    r = json.loads(out.read_text())
    assert r["data"] == {"train": f"armlab:{ARMLAB}", "holdout": 0.3333333333, "seed": 0,
                         "n_train": 20000, "n_test": 10000}
    assert r["test"]["rmse"] <= 2.5e-3, r["test"]
    # evaluate reads the fit back and scores the held-out third the same way
    capsys.readouterr()
    assert main(["evaluate", f"armlab:{ARMLAB}", "--robot", "armlab_tdcr", "--params", str(out), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["n"] == 30000 and ev["rmse"] < 2.5e-3


@needs_data
def test_opencr_val_rmse_beats_the_labs_mujoco_model(tmp_path, capsys):
    out = tmp_path / "fit.json"
    train, val = str(OPENCR).format("train"), str(OPENCR).format("val")
    assert main(["fit", f"opencr:{train}", "--test", f"opencr:{val}", "--robot", "opencr_ftdcr_v4",
                 "--out", str(out), "--json"]) == 0  # default loss: linear
    r = json.loads(out.read_text())
    assert r["data"]["n_train"] == 1620 and r["data"]["n_test"] == 443
    # the lab's calibrated MuJoCo model: 9.38 mm on val, mean-offset-aligned (data README)
    assert r["test"]["aligned_rmse"] < 9.38e-3 and r["test"]["rmse"] < 9.38e-3, r["test"]
    capsys.readouterr()
    assert main(["evaluate", f"opencr:{val}", "--robot", "opencr_ftdcr_v4", "--params", str(out), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["rmse"] == pytest.approx(r["test"]["rmse"], rel=1e-9)


def test_cli_fits_a_generic_csv_with_a_seeded_holdout(tmp_path, capsys):
    from tdcr.calib.tipdata import TipData, save_csv
    robot = builtin_robot("armlab_tdcr")
    rng = np.random.default_rng(12)
    truth = synthetic_truth(robot, rng, "extensible")
    q = rng.uniform(0, 0.01, (200, 3))
    save_csv(TipData(q, truth.tip(q) + rng.normal(0, 1e-4, (200, 3))), tmp_path / "d.csv")
    out = tmp_path / "f.json"
    assert main(["fit", str(tmp_path / "d.csv"), "--robot", "armlab_tdcr", "--out", str(out), "--holdout", "0.25",
                 "--seed", "3", "--kind", "extensible", "--extensions", "none"]) == 0
    r = json.loads(out.read_text())
    assert (r["data"]["n_train"], r["data"]["n_test"], r["data"]["seed"]) == (150, 50, 3)
    assert r["test"]["rmse"] < 3e-4 and r["model"]["kind"] == "extensible"
    assert "held out, fitted" in capsys.readouterr().out


def test_cli_rejects_a_robot_that_does_not_match_the_data(tmp_path, capsys):
    p = tmp_path / "d.csv"
    p.write_text("q0_m,q1_m,q2_m,q3_m,x_m,y_m,z_m\n0,0,0,0,0,0,0.1\n")
    assert main(["fit", str(p), "--robot", "mosqueda2018", "--out", str(tmp_path / "f.json")]) == 2
    assert "4 tendon columns" in capsys.readouterr().err


def test_cli_flags_reach_the_fit_spec():
    from tdcr.control.cli import build_parser
    from tdcr.control.cli.fit import spec_from_args
    robot = builtin_robot("opencr_ftdcr_v4")

    def spec(*flags, kind=None):
        args = build_parser().parse_args(["fit", "D", "--robot", "R", "--out", "F", *flags])
        return spec_from_args(args, robot, kind) if kind or "--kind" in flags else (args.kind, args)

    # the default fits both kinds (a choice, not one spec); each kind's spec carries the flags
    kind, args = spec()
    assert kind == "auto"
    with pytest.raises(ValueError, match="both backbone kinds"):
        spec_from_args(args, robot)
    s = spec(kind="inextensible")
    assert s.kind == "inextensible" and s.slack and s.loss == "soft_l1" and s.f_scale == pytest.approx(0.02)
    # physical recipe: relative gains per segment, d carries their common scale; ranges bound
    assert "base" in s.free and "rotation[1,2]" in s.free and "offset" in s.free and "stiffness" in s.free
    assert "gain[1,2,4,5,7,8]" in s.free and s.bounds["gain"] == (0.7, 1.3)
    s = spec("--unconstrained", kind="inextensible")
    assert "offset" not in s.free and "gain" in s.free and s.bounds == {}
    s = spec("--kind", "extensible", "--extensions", "none", "--base-known", "--loss", "huber", "--f-scale-mm", "3",
             "--starts", "4")
    assert s.kind == "extensible" and s.free == ("length", "offset", "rotation") and s.loss == "huber"
    assert s.f_scale == pytest.approx(0.003) and s.starts == 4 and s.prior == {}
    s = spec("--no-slack", "--extensions", "zero,stiffness", kind="inextensible")
    assert not s.slack and "zero" in s.free and "stiffness" not in s.free and s.prior == {"zero": 2e-3}
    with pytest.raises(ValueError, match="unknown"):
        spec("--extensions", "magic", kind="extensible")


def test_evaluate_prints_mm_and_json_in_si(tmp_path, capsys):
    from tdcr.calib.tipdata import TipData, save_csv
    robot = builtin_robot("armlab_tdcr")
    model = CalibratedModel.nominal(robot, "extensible")
    q = np.random.default_rng(9).uniform(0, 0.01, (20, 3))
    save_csv(TipData(q, model.tip(q) + [0.002, 0, 0]), tmp_path / "d.csv")
    (tmp_path / "m.json").write_text(model.to_json())
    assert main(["evaluate", str(tmp_path / "d.csv"), "--robot", "armlab_tdcr", "--params",
                 str(tmp_path / "m.json")]) == 0
    assert "rmse 2.000" in capsys.readouterr().out
    assert main(["evaluate", str(tmp_path / "d.csv"), "--robot", "armlab_tdcr", "--params",
                 str(tmp_path / "m.json"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rmse"] == pytest.approx(0.002)
    assert main(["evaluate", str(tmp_path / "d.csv"), "--robot", "opencr_ftdcr_v4", "--params",
                 str(tmp_path / "m.json")]) == 2


def test_body_markers_pin_down_what_the_tip_alone_leaves_loose():
    """Two segments: the tip alone trades one segment's length for the other's; a marker
    between them separates them (smaller standard errors), and both fits find the truth."""
    from tdcr.calib import Marker, Robot, Segment
    robot = Robot("two", (Segment(0.1, 0.01, (np.pi / 2, 7 * np.pi / 6, 11 * np.pi / 6)),
                          Segment(0.1, 0.008, (0.0, 2 * np.pi / 3, 4 * np.pi / 3))),
                  markers=(Marker("mid", 0.1), Marker("tip", 0.2)))
    rng = np.random.default_rng(10)
    truth = CalibratedModel.nominal(robot, "extensible", length=[0.105, 0.094], offset=[0.0104, 0.0077])
    q = rng.uniform(0, 0.006, (120, 6))
    tip = truth.tip(q) + rng.normal(0, 1e-4, (120, 3))
    body = truth.markers(q) + rng.normal(0, 1e-4, (120, 2, 3))
    body[:, 1] = np.nan                                      # the tip column: carried by `tip`
    body[rng.random(120) < 0.3, 0] = np.nan                  # the mid marker occluded now and then
    spec = FitSpec(kind="extensible", free=("length", "offset"), loss="linear")
    tip_only = fit(q, tip, robot, spec)
    both = fit(q, tip, robot, spec, markers=body)
    for res in (tip_only, both):
        assert np.all(np.abs(res.values - np.r_[truth.length, truth.offset]) < 4 * res.se)
    assert both.se[0] < 0.7 * tip_only.se[0]
    with pytest.raises(ValueError, match="markers must have shape"):
        fit(q, tip, robot, spec, markers=body[:, :1])


def test_the_recipe_keeps_the_optional_groups_the_data_have_and_drops_the_others():
    """A tendon toe 15x the nominal is kept by the blocked cross-validation; with the nominal toe nothing is."""
    from tdcr.calib.recipe import Recipe
    robot = builtin_robot("mosqueda2018")
    rng = np.random.default_rng(0)
    t = np.linspace(0, 20 * np.pi, 240)
    q = 0.01 * np.stack([np.sin(t), np.sin(1.3 * t + 2.1), np.sin(0.7 * t + 4.2)], 1)
    for width, kept in ((2e-4, ()), (3e-3, ("slack_width",))):
        truth = CalibratedModel.nominal(robot, length=[0.21], slack_width=width, stiffness=[0.05])
        r = Recipe(residual=False, uncertainty=False).fit(q, truth.tip(q) + rng.normal(0, 5e-5, q.shape), robot)
        assert r.groups_ == kept, r.groups_report_
        assert set(r.groups_report_["groups"]) == {"slack_width", "friction"}     # through, tendon: one segment
        assert "optional groups, cross-validated on 6 held-out blocks of the fit data (3 in recording order" in r.result_.table()
