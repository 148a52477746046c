"""Marker detection on rendered frames with known sub-pixel truth."""

import cv2
import numpy as np
import pytest
from tdcr.calib.robot import builtin_robot
from tdcr.control.eyes import marker_specs
from tdcr.control.sim.render import SceneRenderer, planar_cc_pose
from tdcr.tracking.camera import default_camera, project
from tdcr.tracking.markers import MarkerSpec, MarkerTracker, hsv_mask, propose_hsv_range


@pytest.fixture(scope="module")
def robot():
    return builtin_robot()


def _frames(robot, cam, kappas, seed=0, **kw):
    r = SceneRenderer(cam, robot, seed=seed, occlusion_rate=0.0, **kw)
    out = []
    for k, kappa in enumerate(kappas):
        mk, fr = planar_cc_pose(robot, kappa)
        out.append(r.render(mk, fr, k / 30.0))
    return out


@pytest.mark.parametrize("distance", [0.6, 1.3])
def test_centroid_rms_on_lossless_frames(robot, distance):
    """Acceptance 1 (lossless part): <= 0.05 px RMS for markers >= 10 px across."""
    cam = default_camera(robot, distance=distance)
    specs = marker_specs(robot, cam)
    assert min(s.diameter_px for s in specs) >= 10
    tracker = MarkerTracker(specs, chain_start_px=project(cam, [0, -0.041, 0]))
    errs_full, errs_win = [], []
    for img, truth, _ in _frames(robot, cam, np.linspace(-7, 7, 8)):
        full = tracker.detect(img, None)
        win = tracker.detect(img, {n: truth[n] + [1.3, -0.8] for n in truth})
        for n in truth:
            assert full[n].ok and win[n].ok, n
            errs_full.append(full[n].uv - truth[n])
            errs_win.append(win[n].uv - truth[n])
    rms_full = np.sqrt(np.mean(np.sum(np.square(errs_full), 1)))
    rms_win = np.sqrt(np.mean(np.sum(np.square(errs_win), 1)))
    print(f"markers {min(s.diameter_px for s in specs):.1f}-{max(s.diameter_px for s in specs):.1f} px: "
          f"centroid RMS {rms_full:.4f} px (full frame), {rms_win:.4f} px (windows)")
    assert rms_full <= 0.05 and rms_win <= 0.05
    np.testing.assert_allclose(errs_full, errs_win, atol=1e-4)  # same pixels, same answer (float32 in the tile path)


def test_fraction_weighting_beats_binary_mask_moments(robot):
    cam = default_camera(robot)
    specs = marker_specs(robot, cam)
    tracker = MarkerTracker(specs)
    e_w, e_b = [], []
    for img, truth, _ in _frames(robot, cam, np.linspace(-5, 5, 4), seed=4):
        det = tracker.detect(img, None)
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        for s in specs:
            u, v = truth[s.name]
            x0, y0 = int(u) - 20, int(v) - 20
            m = hsv_mask(hsv[y0:y0 + 41, x0:x0 + 41], s.hsv_ranges)
            mo = cv2.moments(m, binaryImage=True)
            e_b.append(np.hypot(mo["m10"] / mo["m00"] + x0 - u, mo["m01"] / mo["m00"] + y0 - v))
            e_w.append(np.hypot(*(det[s.name].uv - truth[s.name])))
    rms_w, rms_b = np.sqrt(np.mean(np.square(e_w))), np.sqrt(np.mean(np.square(e_b)))
    print(f"fraction-weighted {rms_w:.4f} px vs binary-mask moments {rms_b:.4f} px")
    assert rms_w < 0.5 * rms_b


def test_identity_of_same_coloured_markers_by_chain_order(robot):
    cam = default_camera(robot)
    tracker = MarkerTracker(marker_specs(robot, cam), chain_start_px=project(cam, [0, -0.041, 0]))
    for img, truth, _ in _frames(robot, cam, [-7.0, -2.0, 0.0, 3.0, 7.0], seed=5):
        det = tracker.detect(img, None)  # no predictions: disk1/disk4 etc. share colours
        for n in truth:
            assert np.hypot(*(det[n].uv - truth[n])) < 0.5, n


def test_window_search_and_no_lock_on_when_occluded(robot):
    cam = default_camera(robot)
    tracker = MarkerTracker(marker_specs(robot, cam))
    mk, fr = planar_cc_pose(robot, 4.0)
    r = SceneRenderer(cam, robot, seed=6, occlusion_rate=0.0)
    img, truth, occ = r.render(mk, fr, 0.0, occlude=["tip", "disk4"])
    assert occ["tip"] and occ["disk4"] and not occ["disk1"]
    preds = {n: truth[n] for n in truth}
    det = tracker.detect(img, preds)
    assert not det["tip"].ok and not det["disk4"].ok  # disk1 shares disk4's colour but is outside its window
    assert det["disk1"].ok and np.hypot(*(det["disk1"].uv - truth["disk1"])) < 0.1
    # a prediction far from the marker: its window holds nothing
    img2, truth2, _ = r.render(mk, fr, 0.0)
    far = tracker.detect(img2, {"tip": truth2["tip"] + [150, 0]})
    assert not far["tip"].ok
    # full-frame reacquisition finds it again
    assert tracker.detect(img2, None)["tip"].ok


def test_partial_occlusion_lowers_quality(robot):
    cam = default_camera(robot)
    specs = marker_specs(robot, cam)
    tracker = MarkerTracker(specs)
    mk, fr = planar_cc_pose(robot, 2.0)
    img, truth, _ = SceneRenderer(cam, robot, seed=7, occlusion_rate=0.0).render(mk, fr, 0.0)
    clean = tracker.detect(img, {n: truth[n] for n in truth})["tip"]
    r_px = specs[-1].diameter_px / 2
    u, v = truth["tip"]
    cv2.circle(img, (int(u + 1.2 * r_px), int(v)), int(r_px), (105, 108, 110), -1, cv2.LINE_AA)
    part = tracker.detect(img, {n: truth[n] for n in truth})["tip"]
    print(f"quality clean {clean.quality:.3f}, partly covered {part.quality:.3f}")
    assert clean.quality > 0.9 and part.quality < 0.8


def test_red_needs_both_hue_ranges():
    img = np.full((60, 120, 3), 128, np.uint8)
    hsv = np.array([[[2, 220, 220]], [[177, 220, 220]]], np.uint8)
    c1, c2 = (tuple(int(v) for v in cv2.cvtColor(h[None], cv2.COLOR_HSV2BGR)[0, 0]) for h in hsv)
    cv2.circle(img, (30, 30), 9, c1, -1, cv2.LINE_AA)
    cv2.circle(img, (90, 30), 9, c2, -1, cv2.LINE_AA)
    both = ((0, 120, 70, 8, 255, 255), (172, 120, 70, 180, 255, 255))
    a = MarkerTracker([MarkerSpec("a", both, 18, 0), MarkerSpec("b", both, 18, 1)], chain_start_px=(0, 30))
    det = a.detect(img, None)
    assert det["a"].ok and det["b"].ok
    assert abs(det["a"].u - 30) < 0.3 and abs(det["b"].u - 90) < 0.3
    one = MarkerTracker([MarkerSpec("a", both[:1], 18, 0), MarkerSpec("b", both[:1], 18, 1)])
    det1 = one.detect(img, None)
    assert sum(d.ok for d in det1.values()) == 1
    ranges = propose_hsv_range(img, 90, 30)
    assert len(ranges) == 2 and ranges[0][0] == 0 and ranges[1][3] == 180


def test_propose_hsv_range_finds_the_marker_it_was_given(robot):
    cam = default_camera(robot)
    (img, truth, _), = _frames(robot, cam, [3.0], seed=8)
    u, v = truth["disk2"]
    ranges = propose_hsv_range(img, u, v)
    det = MarkerTracker([MarkerSpec("x", ranges, None, 0)]).detect(img, {"x": (u + 2, v - 2)})["x"]
    assert det.ok and np.hypot(det.u - u, det.v - v) < 0.1
