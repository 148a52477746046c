"""ArUco markers end to end: appearance in the robot file, rendering, detection, the detector registry.

Truth is the renderer's projected marker centre (the ArUco patch is mapped
through the lens model pixel by pixel, so its drawn centre is that
projection); OpenCV's own corner refinement is the independent baseline the
edge fit must beat.
"""

import tomllib

import cv2
import numpy as np
import pytest
from tdcr.calib import FileFormatError as CalibFileFormatError
from tdcr.calib.robot import _ROBOT_DIR, Marker, Robot, builtin_robot, load_robot, robot_to_dict, save_robot
from tdcr.control.eyes import marker_specs, marker_targets
from tdcr.control.robots import marker_appearances, open_robot
from tdcr.control.sim.render import SceneRenderer, planar_cc_pose
from tdcr.tracking.appearance import ArucoSquare, ColourDisc, aruco_dictionary
from tdcr.tracking.aruco import ArucoSpec, ArucoTracker, diagonal_centre
from tdcr.tracking.camera import default_camera
from tdcr.tracking.detectors import DETECTORS, CompositeDetector, MarkerTarget, make_detector
from tdcr.tracking.exceptions import FileFormatError, InputError
from tdcr.tracking.markers import MarkerSpec, MarkerTracker

ARUCO = builtin_robot("mosqueda2018_aruco")
CAM = default_camera(ARUCO)


def _frames(robot, cam, kappas, seed=0):
    r = SceneRenderer(cam, robot, seed=seed, occlusion_rate=0.0)
    return [r.render(*planar_cc_pose(robot, k), i / 15.0) for i, k in enumerate(kappas)]


def _detector(robot=ARUCO, cam=CAM):
    return make_detector(marker_targets(robot, cam), camera_matrix=cam.camera_matrix, dist_coeffs=cam.dist_coeffs)


def test_builtin_aruco_robot_is_the_seed_robot_with_aruco_markers():
    seed = builtin_robot("mosqueda2018")
    assert ARUCO.segments == seed.segments and ARUCO.actuators == seed.actuators
    assert [(m.name, m.s, m.offset) for m in ARUCO.markers] == [(m.name, m.s, m.offset) for m in seed.markers]
    apps = marker_appearances(ARUCO)
    assert all(isinstance(a, ArucoSquare) for a in apps.values())
    assert sorted(a.marker_id for a in apps.values()) == list(range(7))
    # detectable at the default distance: >= 4 px per bit cell (OpenCV needs ~3)
    t = marker_targets(ARUCO, CAM)
    cells = aruco_dictionary("DICT_4X4_50").markerSize + 2
    assert min(x.size_px for x in t) / cells >= 4


def test_centre_accuracy_against_the_rendered_truth():
    """Centres from full-frame detection and from tracking, against the projected centre.

    Measured on 15 bends x 7 markers (35 px squares, noise 2 DN): 0.024 px
    RMS (2D), max 0.085 px; OpenCV's CORNER_REFINE_SUBPIX corners alone give
    0.074 px RMS. Bounds: 0.04 px RMS, 0.15 px max, and at least 2x better
    than OpenCV's corners.
    """
    det = _detector()
    cv_det = cv2.aruco.ArucoDetector(aruco_dictionary("DICT_4X4_50"), _subpix())
    ids = {a.marker_id: n for n, a in marker_appearances(ARUCO).items()}
    e_full, e_track, e_cv = [], [], []
    for img, truth, _ in _frames(ARUCO, CAM, np.linspace(-1 / 0.15, 1 / 0.15, 15)):
        full = det.detect(img)
        # the tracking path starts from the last corners, moved by the prediction (0.8 px off here)
        tracked = det.detect(img, {n: truth[n] + [0.6, -0.5] for n in truth})
        for n in truth:
            assert full[n].ok and tracked[n].ok and full[n].quality > 0.9, (n, full[n])
            e_full.append(full[n].uv - truth[n])
            e_track.append(tracked[n].uv - truth[n])
        corners, found, _ = cv_det.detectMarkers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
        for c, i in zip(corners, found.ravel()):
            e_cv.append(diagonal_centre(c.reshape(4, 2)) - truth[ids[int(i)]])
    rms = {k: float(np.sqrt(np.mean(np.sum(np.square(e), 1)))) for k, e in
           (("full", e_full), ("track", e_track), ("opencv", e_cv))}
    print("ArUco centre RMS px:", {k: round(v, 4) for k, v in rms.items()},
          f"max {np.abs(e_full).max():.3f} px")
    assert len(e_cv) == len(e_full)
    assert rms["full"] <= 0.04 and rms["track"] <= 0.04
    assert np.abs(e_full).max() <= 0.15 and np.abs(e_track).max() <= 0.15
    assert rms["full"] <= rms["opencv"] / 2


def _subpix():
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return p


def test_rendered_pose_follows_the_backbone():
    """The patch turns with the disk: its edges are along the projected backbone tangent at the marker."""
    cv_det = cv2.aruco.ArucoDetector(aruco_dictionary("DICT_4X4_50"), _subpix())
    names = [m.name for m in ARUCO.markers]
    for kappa in (-5.0, 4.0):
        img, truth, _ = _frames(ARUCO, CAM, [kappa])[0]
        corners, ids, _ = cv_det.detectMarkers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
        assert sorted(ids.ravel()) == list(range(7))
        for c, i in zip(corners, ids.ravel()):
            c = c.reshape(4, 2)
            up = c[0] - c[3]                      # marker rows run tip -> base: its "up" points to the tip
            m = ARUCO.markers[int(i)]
            s = m.s
            # planar bend: tangent angle kappa s from +z, toward +x; the image has x right, z up
            theta = kappa * s
            want = np.array([np.sin(theta), -np.cos(theta)])
            ang = np.degrees(np.arccos(np.clip(up @ want / np.linalg.norm(up), -1, 1)))
            assert ang < 1.5, (names[int(i)], kappa, ang)


def test_partial_occlusion_is_flagged_not_wrong():
    """A grey occluder over part of a marker: either flagged (quality < 0.8, or not found) or still right."""
    det = _detector()
    img0, truth, _ = _frames(ARUCO, CAM, [2.0])[0]
    name = "disk4"
    half = marker_targets(ARUCO, CAM)[3].size_px / 2
    rng = np.random.default_rng(3)
    flagged, right = 0, 0
    for _ in range(24):
        img = img0.copy()
        d = rng.normal(size=2)
        c = truth[name] + d / np.linalg.norm(d) * rng.uniform(0.6, 1.6) * half
        cv2.circle(img, tuple(int(round(x)) for x in c), int(rng.uniform(0.4, 0.9) * half), (105, 108, 110), -1,
                   cv2.LINE_AA)
        for preds in (None, {n: truth[n] for n in truth}):
            det.forget()
            r = det.detect(img, preds)[name]
            if not r.ok or r.quality < 0.8:
                flagged += 1
            else:
                assert np.hypot(*(r.uv - truth[name])) <= 0.15, r
                right += 1
    print(f"partial occlusion: {flagged} flagged, {right} used and right")
    assert flagged >= 24  # most covers cut an edge or a bit cell


def test_fully_covered_marker_is_missing_and_others_unaffected():
    r = SceneRenderer(CAM, ARUCO, seed=2, occlusion_rate=0.0)
    img, truth, occ = r.render(*planar_cc_pose(ARUCO, 3.0), 0.0, occlude=("tip",))
    assert occ["tip"]
    out = _detector().detect(img)
    assert not out["tip"].ok and np.isnan(out["tip"].u)
    assert all(out[n].ok for n in truth if n != "tip")


def test_markers_of_ids_the_robot_does_not_carry_are_ignored():
    # the image carries id 9 where the robot file says the tip is id 6
    apps = {m.name: dict(m.appearance) for m in ARUCO.markers}
    apps["tip"]["aruco_id"] = 9
    other = Robot("other", ARUCO.segments, ARUCO.actuators,
                  tuple(Marker(m.name, m.s, m.offset, apps[m.name]) for m in ARUCO.markers))
    img, truth, _ = _frames(other, CAM, [3.0])[0]
    det = _detector()
    for preds in (None, {n: truth[n] for n in truth}):
        out = det.detect(img, preds)
        assert not out["tip"].ok
        for n in truth:
            if n != "tip":
                assert out[n].ok and np.hypot(*(out[n].uv - truth[n])) < 0.15
    # and a tracker for id 9 alone finds it there
    only9 = ArucoTracker([ArucoSpec("x", 9, "DICT_4X4_50", None, 0)])
    assert np.hypot(*(only9.detect(img)["x"].uv - truth["tip"])) < 0.15


def test_registry_picks_the_detector_by_appearance(monkeypatch):
    colour = builtin_robot("mosqueda2018")
    assert isinstance(make_detector(marker_targets(colour, CAM)), MarkerTracker)
    assert isinstance(_detector(), ArucoTracker)
    # a robot with both kinds: one detector each, results merged, each marker found by its own
    mixed_markers = tuple(a if k % 2 else c for k, (a, c) in enumerate(zip(ARUCO.markers, colour.markers)))
    mixed = Robot("mixed", ARUCO.segments, ARUCO.actuators, mixed_markers)
    det = make_detector(marker_targets(mixed, CAM), camera_matrix=CAM.camera_matrix, dist_coeffs=CAM.dist_coeffs)
    assert isinstance(det, CompositeDetector)
    assert sorted(type(p).__name__ for p in det.parts) == ["ArucoTracker", "MarkerTracker"]
    img, truth, _ = _frames(mixed, CAM, [-3.0])[0]
    out = det.detect(img)
    assert list(out) == [m.name for m in mixed.markers]
    for n in truth:
        assert out[n].ok and np.hypot(*(out[n].uv - truth[n])) < 0.1, (n, out[n])
    # a new kind is one registry entry
    seen = []

    class Fake:
        kind = "fake"
        size = 0.01

    def factory(targets, **context):
        seen.append([t.name for t in targets])
        return MarkerTracker([MarkerSpec(t.name, ((0, 0, 0, 1, 1, 1),), None, t.order) for t in targets])

    monkeypatch.setitem(DETECTORS, "fake", factory)
    make_detector([MarkerTarget("a", Fake(), None, 0)])
    assert seen == [["a"]]
    with pytest.raises(InputError, match="no detector for markers of kind 'nope'"):
        make_detector([MarkerTarget("a", type("N", (), {"kind": "nope"})(), None, 0)])


@pytest.mark.parametrize("name", ["mosqueda2018", "armlab_tdcr", "opencr_ftdcr_v4"])
def test_old_colour_robot_files_load_identically(tmp_path, name):
    """The colour-disc files of before: same keys written back, same colours, sizes and tracker specs."""
    raw = tomllib.loads((_ROBOT_DIR / f"{name}.toml").read_text())
    robot = open_robot(name)
    apps = marker_appearances(robot)
    for table, m in zip(raw.get("markers", []), robot.markers):
        a = apps[m.name]
        assert isinstance(a, ColourDisc)
        assert a.hsv_ranges == tuple(tuple(r) for r in table.get("hsv_ranges", []))
        assert a.diameter == table.get("diameter_m", 0.01)
        assert (m.s, m.offset) == (table["s_m"], tuple(float(v) for v in table.get("offset_m", (0, 0, 0))))
    written = robot_to_dict(robot)["markers"]
    assert written == [{"offset_m": [0.0, 0.0, 0.0], **t} for t in raw.get("markers", [])]
    save_robot(robot, tmp_path / "r.toml")
    assert load_robot(tmp_path / "r.toml").markers == robot.markers  # (angles: degrees in the file, equal to rounding)
    if robot.markers and all(t.get("hsv_ranges") for t in raw["markers"]):  # (armlab_tdcr has no colours)
        cam = default_camera(robot)
        T = cam.base2camera
        for spec, table in zip(marker_specs(robot, cam), raw["markers"]):
            p = np.array(table["offset_m"]) + [0, 0, table["s_m"]]
            depth = T[2, :3] @ p + T[2, 3]
            want = MarkerSpec(table["name"], tuple(tuple(r) for r in table["hsv_ranges"]),
                              cam.focal_px * table["diameter_m"] / depth, spec.order)
            assert spec == want


def _write(tmp_path, markers):
    p = tmp_path / "bad.toml"
    p.write_text("name = 'x'\n[[segments]]\nlength_m = 0.2\ntendon_offset_m = 0.03\n[[markers]]\nname = 'a'\n"
                 "s_m = 0.1\n" + markers)
    return p


@pytest.mark.parametrize("markers, field, expected", [
    ("hsv_ranges = [[0, 0, 0]]\n", "markers[0].hsv_ranges", "h_lo"),
    ("colour = 1\n", "markers[0]", "unknown key"),
    ("aruco_id = 3\n", "markers[0].size_m", "missing"),
    ("aruco_id = 50\nsize_m = 0.02\n", "markers[0].aruco_id", "0..49"),
    ("aruco_id = 1\naruco_dict = 'DICT_9X9'\nsize_m = 0.02\n", "markers[0].aruco_dict", "predefined"),
    ("aruco_id = 1\nsize_m = 0.02\nhsv_ranges = [[0, 0, 0, 1, 1, 1]]\n", "markers[0]", "do not apply"),
    ("aruco_id = 1\nsize_m = -0.02\n", "markers[0].size_m", "> 0"),
])
def test_bad_appearance_names_file_and_field(tmp_path, markers, field, expected):
    path = _write(tmp_path, markers)
    load_robot(path)  # calib reads where the marker sits; the appearance is not its business
    with pytest.raises(FileFormatError) as e:
        open_robot(path)
    msg = str(e.value)
    assert "bad.toml" in msg and field in msg and expected in msg, msg
    assert isinstance(e.value, ValueError) and not isinstance(e.value, CalibFileFormatError)


@pytest.mark.slow
def test_aruco_session_closes_the_loop(tmp_path):
    """The ArUco robot through a whole quick session: excitation, fit, closed loop to <= 0.5 mm true RMSE.

    ``--quick 4`` (the CLI's default quick): at ``--quick 8`` the trajectory
    steps are too large for the 2 s holds with either robot (seed 0, two
    cameras: ArUco 1.77 mm, the colour robot 1.78 mm, per-sample errors
    equal within 0.05 mm; the first step alone ends 4.6 mm off), so that
    figure measures the controller, not the markers. Measured at quick 4:
    0.21 mm true RMSE, fit held-out 0.30 mm, live tip vs truth 0.15 mm.
    """
    import csv
    import json

    from tdcr.control.session import SessionOptions, run_session
    opts = SessionOptions(seed=0, quick=4, modes=("closed_loop",), video=False, rerun=False, progress=False,
                          task_rounds=0)   # the task rounds' tracking is the excitation's again
    report = run_session(tmp_path, ARUCO, opts)
    saved = json.loads((tmp_path / "report.json").read_text())
    rmse = saved["modes"]["closed_loop"]["rmse_true_m"]
    print(f"ArUco closed loop: {rmse * 1e3:.3f} mm true RMSE; fit held-out {saved['fit']['held_out']['rmse'] * 1e3:.3f} mm")
    assert report["modes"]["closed_loop"]["rmse_true_m"] == rmse <= 0.5e-3
    # --modes closed_loop still runs the excitation and the fit the loop uses
    assert (tmp_path / "excitation").is_dir() and saved["fit"]["held_out"]["rmse"] < 1e-3
    # the live measurement (what the markers give) agrees with the truth
    track = list(csv.DictReader(open(tmp_path / "closed_loop" / "track.csv")))
    truth = list(csv.DictReader(open(tmp_path / "closed_loop" / "truth.csv")))
    seen = np.array([[float(r[f"tip_{a}_m"] or "nan") for a in "xyz"] for r in track])
    true = np.array([[float(r[f"tip_{a}"]) for a in "xyz"] for r in truth])
    e = np.linalg.norm(seen - true, axis=1)
    assert np.mean(np.isfinite(e)) >= 0.9 and np.sqrt(np.nanmean(e ** 2)) <= 0.3e-3


def test_the_detector_example_of_docs_extending(tmp_path, monkeypatch):
    """docs/extending.md's detector plug-in, as written there, replaces the ArUco detector of the eyes."""
    import re
    import sys
    from pathlib import Path

    from tdcr.control.eyes import FrameTracker
    text = (Path(__file__).resolve().parents[1] / "docs" / "extending.md").read_text(encoding="utf-8")
    code = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if b.startswith("# plain_aruco.py\n"))
    (tmp_path / "plain_aruco.py").write_text(code, encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(DETECTORS, "aruco", DETECTORS["aruco"])  # restored after the test
    monkeypatch.delitem(sys.modules, "plain_aruco", raising=False)
    import plain_aruco
    eyes = FrameTracker(CAM, ARUCO)
    assert isinstance(eyes.tracker, plain_aruco.PlainAruco)
    img, truth, _ = _frames(ARUCO, CAM, [4.0])[0]
    out = eyes.tracker.detect(img)
    for n in truth:  # OpenCV's corners: 0.079 px RMS, max 0.14 px (test_centre_accuracy_against_the_rendered_truth)
        assert out[n].ok and np.hypot(*(out[n].uv - truth[n])) < 0.3


def test_replay_of_an_aruco_video_through_the_cli(tmp_path):
    """``tdcr replay`` with the ArUco robot on the recording codec: the filtered tip against the truth.

    Measured (45 frames, JPEG q80, one camera, ray-plane): 0.028 mm RMS; bound 0.1 mm, as for the colour robot
    (tests/test_replay.py).
    """
    import csv

    from tdcr.control.cli import main
    from tdcr.tracking.camera import save_camera
    from tdcr.tracking.video import CODECS, DEFAULT_CODEC, VideoWriter
    r = SceneRenderer(CAM, ARUCO, seed=11, occlusion_rate=0.0)
    video = tmp_path / ("video" + CODECS[DEFAULT_CODEC][1])
    truth = []
    with VideoWriter(video, 30, CAM.size, DEFAULT_CODEC) as w:
        for i in range(45):
            mk, fr = planar_cc_pose(ARUCO, 6.0 * np.sin(2 * np.pi * i / 30 / 24.0) + 1.0)
            w.write(r.render(mk, fr, i / 30)[0])
            truth.append(mk["tip"])
    save_camera(CAM, tmp_path / "cam.yaml")
    assert main(["replay", str(video), "--camera", str(tmp_path / "cam.yaml"), "--robot", "mosqueda2018_aruco",
                 "--out", str(tmp_path / "out"), "--no-rrd"]) == 0
    rows = list(csv.DictReader(open(tmp_path / "out" / "track.csv")))
    tip = np.array([[float(x[f"tip_filt_{a}_m"]) for a in "xyz"] for x in rows])
    err = np.linalg.norm(tip - np.array(truth), axis=1)[10:]
    rms = float(np.sqrt(np.mean(err ** 2)))
    print(f"ArUco {DEFAULT_CODEC} replay: filtered tip RMS {rms * 1e3:.4f} mm")
    assert len(rows) == 45 and rms <= 1e-4
    assert all(x["coasting"] in ("0", "False") for x in rows)
