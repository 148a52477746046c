"""Test trajectories: the seed's bend, point to point, circle, and user CSV files.

Closed forms: a planar arc (phi = 0) of curvature kappa and length ell ends at
x = (1 - cos theta) / kappa, z = sin theta / kappa, theta = kappa ell, and its
tip frame is turned about y, so the tip marker's y offset is kept (Webster &
Jones 2010, Eq. 1 with phi = 0).
"""


import numpy as np
import pytest
from tdcr.calib import builtin_robot, kinematics
from tdcr.calib.model import CalibratedModel
from tdcr.control.exceptions import FileFormatError
from tdcr.control.trajectories import circle, load_trajectory_csv, point_to_point, seed_bend

ROBOT = builtin_robot()
L = ROBOT.segments[0].length
TIP = ROBOT.tip_marker


def test_seed_bend_is_the_papers_test():
    tr = seed_bend(ROBOT)
    assert len(tr.t_s) == 82 and tr.t_s[0] == 0 and tr.duration == 162.0
    np.testing.assert_allclose(np.diff(tr.t_s), 2.0, rtol=1e-12)
    assert np.all(tr.phi == 0)
    k = tr.kappa[:, 0]
    assert k.max() == pytest.approx(1 / 0.14, rel=1e-12) and k[0] == 0 and k[-1] == 0
    up, down = k[:41], k[41:]
    assert np.all(np.diff(up) > 0) and np.all(np.diff(down) < 0)       # up to the peak, then back
    np.testing.assert_array_equal(k[40], k[41])                          # the peak held one interval
    np.testing.assert_array_equal(tr.ell, L)
    # the desired tip is the tip marker of the nominal CC model ...
    np.testing.assert_array_equal(
        tr.tip, kinematics.marker_positions(tr.kappa, tr.phi, tr.ell, ROBOT, markers=(TIP,))[:, 0, :])
    # ... which, for a planar arc, is the closed form plus the marker's y offset
    theta = np.maximum(k * L, 1e-300)
    x = np.where(k > 0, (1 - np.cos(theta)) / np.where(k > 0, k, 1), 0.0)
    z = np.where(k > 0, np.sin(theta) / np.where(k > 0, k, 1), L)
    np.testing.assert_allclose(tr.tip, np.stack([x, np.full_like(x, TIP.offset[1]), z], 1), atol=1e-12)


def _bend_xy(tr):
    """Bend vectors theta (cos phi, sin phi) of a one-segment trajectory (rad)."""
    theta = tr.kappa[:, 0] * tr.ell[:, 0]
    return np.stack([theta * np.cos(tr.phi[:, 0]), theta * np.sin(tr.phi[:, 0])], 1)


def _path(points):
    """Length of the polyline from the origin (straight robot) through ``points``."""
    return np.sum(np.linalg.norm(np.diff(np.vstack([np.zeros(points.shape[1]), points]), axis=0), axis=1))


def test_point_to_point_stays_in_the_seeds_range_and_is_ordered_nearest_first():
    tr = point_to_point(ROBOT, n_points=12, hold=6.0, seed=3)
    assert len(tr.t_s) == 12
    np.testing.assert_allclose(np.diff(tr.t_s), 6.0)
    assert np.all(tr.kappa >= 0) and np.all(tr.kappa <= 1 / 0.14 * (1 + 1e-12))
    np.testing.assert_array_equal(tr.ell, L)
    pts = _bend_xy(tr)
    # nearest neighbour from straight: each target is the closest of those still to visit
    cur = np.zeros(2)
    for k in range(len(pts)):
        d = np.linalg.norm(pts[k:] - cur, axis=1)
        assert d[0] == pytest.approx(d.min(), abs=1e-15)
        cur = pts[k]
    # the same targets in the order they were drawn (the documented seeded draw) make a longer path
    rng = np.random.default_rng(3)
    theta = np.sqrt(rng.uniform(0, 1, 12)) * L / 0.14
    phi = rng.uniform(-np.pi, np.pi, 12)
    drawn = np.stack([theta * np.cos(phi), theta * np.sin(phi)], 1)
    assert sorted(map(tuple, np.round(drawn, 12))) == sorted(map(tuple, np.round(pts, 12)))
    assert _path(pts) <= _path(drawn)
    # and it is no longer than any of a set of random orders of the same targets
    perm = np.random.default_rng(4)
    assert all(_path(pts) <= _path(pts[perm.permutation(12)]) for _ in range(50))


def test_circle_turns_once_and_its_arcs_put_the_tip_marker_on_it():
    tr = circle(ROBOT, n_samples=60, duration=120.0, bend_fraction=0.6)
    ang = np.unwrap(np.arctan2(tr.tip[:, 1], tr.tip[:, 0]))
    np.testing.assert_allclose(np.diff(ang), 2 * np.pi / 60, rtol=1e-12)       # once round, evenly
    # the arcs and displacements it carries reproduce its tips (nominal CC model)
    tips = kinematics.marker_positions(tr.kappa, tr.phi, tr.ell, ROBOT, markers=(ROBOT.tip_marker,))[:, 0]
    np.testing.assert_allclose(tips, tr.tip, atol=1e-6)
    np.testing.assert_allclose(kinematics.displacements_from_arcs(tr.kappa, tr.phi, tr.ell, ROBOT), tr.q, atol=1e-9)
    # and its radius is the tip marker's at 0.6 of the seed's bend
    theta = 0.6 / 0.14 * L
    assert np.hypot(*tr.tip[0, :2]) > (1 - np.cos(theta)) / (0.6 / 0.14) * 0.9


def test_circle_desired_tips_are_on_a_circle():
    tr = circle(ROBOT)
    np.testing.assert_allclose(tr.tip[:, 2], tr.tip[0, 2], atol=1e-6)
    np.testing.assert_allclose(np.hypot(tr.tip[:, 0], tr.tip[:, 1]), np.hypot(*tr.tip[0, :2]), atol=1e-6)


# ----------------------------------------------------------------- CSV files

def _write(path, lines):
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_csv_round_trip_of_tips(tmp_path):
    seed = seed_bend(ROBOT)
    idx = np.arange(0, 41, 8)                       # straight to the peak bend
    lines = ["# desired tips of the seed's ramp", "t_s,x_m,y_m,z_m"]
    lines += [",".join(repr(float(v)) for v in (t, *p)) for t, p in zip(seed.t_s[idx], seed.tip[idx])]
    tr = load_trajectory_csv(_write(tmp_path / "ramp.csv", lines), ROBOT)
    assert tr.name == "ramp"
    np.testing.assert_array_equal(tr.t_s, seed.t_s[idx])
    np.testing.assert_array_equal(tr.tip, seed.tip[idx])
    # the nominal inverse puts the model's tip on them, and recovers the arcs they came from
    model = CalibratedModel.nominal(ROBOT, kind="extensible")
    assert np.max(np.abs(model.tip(tr.q) - tr.tip)) < 1e-9
    np.testing.assert_allclose(tr.kappa, seed.kappa[idx], atol=1e-5)
    np.testing.assert_allclose(tr.ell, seed.ell[idx], atol=1e-8)


@pytest.mark.parametrize("lines, line, what", [
    (["t,x,y,z", "0,0,0,0.22"], 1, "header"),
    (["# a comment", "", "t_s,x_m,y_m"], 3, "header"),
    (["t_s,x_m,y_m,z_m", "0,0,-0.041,0.22", "2,0.01,-0.041,zero"], 3, "expected numbers"),
    (["t_s,x_m,y_m,z_m", "0,0,-0.041,0.22", "", "# held", "2,0.01,-0.041,0.219", "2,0.02,-0.041,0.218"],
     6, "increasing"),
    (["t_s,x_m,y_m,z_m", "0,0,-0.041,0.22", "4,0.01,-0.041,0.219", "3,0.02,-0.041,0.218"], 4, "increasing"),
    (["t_s,x_m,y_m,z_m", "1,0,-0.041,0.22"], 2, "first time"),
    (["t_s,x_m,y_m,z_m", "0,0,-0.041"], 2, "4 columns"),
])
def test_bad_csv_names_the_file_and_the_line(tmp_path, lines, line, what):
    path = _write(tmp_path / "bad.csv", lines)
    with pytest.raises(FileFormatError, match=what) as e:
        load_trajectory_csv(path, ROBOT)
    assert e.value.path == path and e.value.line == line
    assert str(e.value).startswith(f"{path}:{line}")


def test_a_quick_trajectory_holds_long_enough_to_travel_and_settle():
    from tdcr.control.trajectories import quick_trajectory
    full = seed_bend(ROBOT)
    q8 = quick_trajectory(full, 8, speed=ROBOT.actuators.speed, settle_s=1.0)
    np.testing.assert_array_equal(q8.q, full.q[::8])
    step = np.max(np.abs(np.diff(q8.q, axis=0)))
    hold = float(np.median(np.diff(q8.t_s)))
    assert hold == pytest.approx(step / ROBOT.actuators.speed + 1.0)
    assert hold > 2.0                                         # the seed's own hold is too short at quick 8
    # without a speed, or when the steps are small, the original hold stays
    assert np.median(np.diff(quick_trajectory(full, 8).t_s)) == pytest.approx(2.0)
    assert np.median(np.diff(quick_trajectory(full, 1, speed=ROBOT.actuators.speed).t_s)) == pytest.approx(2.0)
