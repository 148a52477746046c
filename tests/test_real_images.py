"""Camera calibration on images tdcr's renderer did not draw.

Two sets (tests/data, each with a README saying where it comes from):
OpenCV's real stereo photographs (13 pairs, 640x480, a hand-held 9x6 board;
no ground truth, so the calibrations are judged by views they did not see)
and 14 MuJoCo views with lights, shadows, lens, blur, vignetting, noise and
JPEG (true camera known; ``seed1`` was kept aside until the refinement was
chosen on ``seed0`` and the real photographs).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from tdcr.control.cli import main
from tdcr.tracking.calibration import (
    BoardPoints,
    blend_estimates,
    calibrate_views,
    combine_estimates,
    detect_points,
    heldout_errors,
    parse_board,
)
from tdcr.tracking.coverage import coverage

DATA = Path(__file__).resolve().parent / "data"
BOARD = parse_board("chessboard:9x6:0.025")
CRIT = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)


def _grey(paths):
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]


@pytest.fixture(scope="module")
def left():
    return _grey(sorted((DATA / "opencv_stereo").glob("left*.jpg")))


@pytest.fixture(scope="module")
def mujoco():
    d = DATA / "mujoco_board" / "seed1"
    truth = json.loads((d / "truth.json").read_text())
    return _grey(d / v["name"] for v in truth["views"]), truth


@pytest.fixture(scope="module")
def mujoco_points(mujoco):
    return [detect_points(g, BOARD, sector=True) for g in mujoco[0]]


def _plain(gray):
    ok, c = cv2.findChessboardCorners(gray, BOARD.pattern_size)
    return cv2.cornerSubPix(gray, c, (11, 11), (-1, -1), CRIT).reshape(-1, 2).astype(np.float64) if ok else None


def _sb(gray):
    ok, c = cv2.findChessboardCornersSB(gray, BOARD.pattern_size,
                                        flags=cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE)
    return np.asarray(c, np.float64).reshape(-1, 2) if ok else None


def _pts(c):
    return BoardPoints(BOARD.object_points(), c, len(c))


def _heldout_on(train, score, size):
    """Two-fold held-out RMS: intrinsics from ``train`` corners of one fold, pose and residual on ``score``'s."""
    errs = []
    for f in (0, 1):
        _, K, d, _, _ = cv2.calibrateCamera([BOARD.object_points().astype(np.float32)] * len(train[f ^ 1::2]),
                                            [c.astype(np.float32).reshape(-1, 1, 2) for c in train[f ^ 1::2]],
                                            size, None, None)
        for c in score[f::2]:
            ok, r, t = cv2.solvePnP(BOARD.object_points(), c, K, d)
            p, _ = cv2.projectPoints(BOARD.object_points(), r, t, K, d)
            errs.append(np.mean(np.sum((p.reshape(-1, 2) - c) ** 2, axis=1)))
    return float(np.sqrt(np.mean(errs)))


def test_real_photographs_board_found_and_predicted_better_than_opencv_plain(left):
    """Found wherever OpenCV's finders find it; held-out RMS below the tutorial recipe's, on its own and on SB's corners."""
    ours = [detect_points(g, BOARD) for g in left]
    plain = [_plain(g) for g in left]
    sb = [_sb(g) for g in left]
    for i, p in enumerate(ours):
        if plain[i] is not None or sb[i] is not None:
            assert isinstance(p, BoardPoints), f"view {i}: {p}"
    both = [i for i in range(len(left)) if plain[i] is not None and sb[i] is not None]
    assert len(both) >= 12
    size = left[0].shape[::-1]
    ours_c = [ours[i].image_points for i in both]
    plain_c = [plain[i] for i in both]
    ref = [sb[i] for i in both]
    # scored on the same reference corners (OpenCV's SB finder's), then each on its own corners
    assert _heldout_on(ours_c, ref, size) < _heldout_on(plain_c, ref, size)
    assert _heldout_on(ours_c, ours_c, size) < 0.8 * _heldout_on(plain_c, plain_c, size)


@pytest.mark.parametrize("side", ["left", "right"])
def test_real_photographs_predicted_no_worse_than_the_better_opencv_recipe(side):
    """The issue's figure on both real cameras: held out, scored on SB's corners, tdcr <= min(plain, SB) + 0.5 %.

    Two folds (view k in fold k % 2), every recipe's calibration scored on the
    SB finder's corners of the views it did not see, which favours the SB
    recipe (its intrinsics absorb part of its own corners' bias). tdcr's
    corners are those calibrate_views uses: the saddle points and SB's own
    estimate, weighed by their scatter (blend_estimates). 0.5 %: one
    split of these 13 views moves the ratio of two recipes' figures by 2.6-5 %
    (std over 20 random half splits), so a difference below 0.5 % is no
    difference; with the saddle points alone tdcr was 2.1 % behind on the right
    camera.
    """
    images = _grey(sorted((DATA / "opencv_stereo").glob(f"{side}*.jpg")))
    size = images[0].shape[::-1]
    found = [detect_points(g, BOARD, sector=True) for g in images]
    plain, sb = [_plain(g) for g in images], [_sb(g) for g in images]
    assert all(isinstance(p, BoardPoints) for p in found) and all(c is not None for c in plain + sb)
    ours, w = blend_estimates(found, size)  # what calibrate_views does with them
    assert 0.5 < w < 0.8  # SB's corners scatter more than the saddle points on these photographs
    ref = sb
    ours_c = [_aligned(p.image_points, r) for p, r in zip(ours, ref)]
    plain_c = [_aligned(c, r) for c, r in zip(plain, ref)]
    h_ours, h_plain, h_sb = (_heldout_on(c, ref, size) for c in (ours_c, plain_c, sb))
    print(f"{side}: held-out on SB corners: tdcr {h_ours:.4f}, plain {h_plain:.4f}, SB {h_sb:.4f} px")
    assert h_ours <= 1.005 * min(h_plain, h_sb)
    # scored on the plain recipe's corners instead, SB's calibration falls behind tdcr's: SB's lead on its
    # own corners is its corners' bias, not better intrinsics
    assert _heldout_on(ours_c, plain_c, size) < _heldout_on(sb, plain_c, size)


def _aligned(c, ref):
    return c[::-1] if np.abs(c[::-1] - ref).mean() < np.abs(c - ref).mean() else c


def test_refined_corners_are_nearer_the_truth_than_the_sector_finders_on_another_renderer(mujoco, mujoco_points):
    """On MuJoCo views kept aside, tdcr's corners are closer to the true projections than SB's own corners."""
    images, truth = mujoco
    err_ours, err_sb = [], []
    for g, v, p in zip(images, truth["views"], mujoco_points):
        t = np.asarray(v["corners_px"])
        s = _sb(g)
        assert isinstance(p, BoardPoints) and s is not None
        for c, acc in ((p.image_points, err_ours), (s, err_sb)):
            flip = np.abs(c[::-1] - t).mean() < np.abs(c - t).mean()
            acc.append(np.sum(((c[::-1] if flip else c) - t) ** 2, axis=1))
    rms_ours, rms_sb = np.sqrt(np.mean(np.concatenate(err_ours))), np.sqrt(np.mean(np.concatenate(err_sb)))
    print(f"corner RMS against the truth: tdcr {rms_ours:.4f} px, SB {rms_sb:.4f} px")
    assert rms_ours < 0.06 and rms_ours < 0.7 * rms_sb


def test_calibration_on_another_renderer_within_its_own_uncertainty(mujoco, mujoco_points):
    """14 held-aside MuJoCo views: focal and principal point within 3 sigma of OpenCV's own covariance."""
    images, truth = mujoco
    size = images[0].shape[::-1]
    cam, res = calibrate_views([(p, size) for p in mujoco_points], heldout_folds=0)
    K0 = np.asarray(truth["camera_matrix"])
    df = abs(cam.camera_matrix[0, 0] - K0[0, 0])
    dc = np.abs(cam.camera_matrix[:2, 2] - K0[:2, 2])
    print(f"focal {df / K0[0, 0]:.4%} (sigma {res.std_focal_px / K0[0, 0]:.4%}), pp {dc} px "
          f"(sigma {res.std_principal_px})")
    assert res.n_used == 14
    assert df < 3 * res.std_focal_px and np.all(dc < 3 * np.asarray(res.std_principal_px))
    assert df / K0[0, 0] < 5e-4 and dc.max() < 1.0


def test_refine_corners_meets_the_issue_target_on_another_renderer(mujoco, mujoco_points):
    """``--refine-corners`` on 14 held-aside MuJoCo views: focal within 0.02 %, principal point within 0.3 px.

    The issue's target; and the refined corners nearer the true projections than the unrefined blend
    (calibrate_views' corners without the images).
    """
    images, truth = mujoco
    size = images[0].shape[::-1]
    K0 = np.asarray(truth["camera_matrix"])
    out = {}
    for refine in (False, True):
        pts, _ = combine_estimates(mujoco_points, size, images=images if refine else None)
        err = []
        for p, v in zip(pts, truth["views"]):
            t = np.asarray(v["corners_px"])
            c = p.image_points[::-1] if np.abs(p.image_points[::-1] - t).mean() < np.abs(p.image_points - t).mean() \
                else p.image_points
            err.append(np.sum((c - t) ** 2, axis=1))
        cam, _ = calibrate_views([(p, size) for p in pts], heldout_folds=0)
        K = cam.camera_matrix
        out[refine] = (float(np.sqrt(np.mean(np.concatenate(err)))),
                       float(np.abs(K[[0, 1], [0, 1]] / K0[[0, 1], [0, 1]] - 1).max()), float(np.abs(K[:2, 2] - K0[:2, 2]).max()))
    print(f"corner RMS / focal / pp: unrefined {out[False]}, refined {out[True]}")
    assert out[True][0] < 0.6 * out[False][0]
    assert out[True][1] < 2e-4 and out[True][2] < 0.3


def _synthetic_views(rng, n, sigma, centre_only=False):
    """Exact projections of the board through a known camera, plus Gaussian noise (px per coordinate)."""
    K = np.array([[800.0, 0, 640], [0, 800, 360], [0, 0, 1]])
    d = np.array([-0.2, 0.05, 0, 0, 0])
    views = []
    for _ in range(n):
        axis = rng.normal(size=3)
        axis[2] = 0
        rv = axis / np.linalg.norm(axis) * np.radians(rng.uniform(15, 40))
        R = cv2.Rodrigues(rv)[0]
        centre = BOARD.object_points().mean(axis=0)
        shift = [0, 0] if centre_only else rng.uniform([-0.25, -0.12], [0.25, 0.12])
        t = np.array([shift[0], shift[1], rng.uniform(0.45, 0.7)]) - R @ centre
        uv, _ = cv2.projectPoints(BOARD.object_points(), rv, t, K, d)
        views.append((_pts(uv.reshape(-1, 2) + rng.normal(0, sigma, (len(uv), 2))), (1280, 720)))
    return views


def test_heldout_rms_is_the_noise_and_the_training_rms_is_below_it():
    """Corners with 0.1 px noise per coordinate: residual norm RMS 0.1 sqrt(2); training fits some noise, held-out cannot."""
    rng = np.random.default_rng(3)
    sigma = 0.1
    views = _synthetic_views(rng, 14, sigma)
    _, res = calibrate_views(views)
    expect = sigma * np.sqrt(2)
    assert res.rms_px < res.heldout_rms_px
    assert 0.9 * expect < res.heldout_rms_px < 1.2 * expect
    held = heldout_errors([p for p, _ in views], (1280, 720))
    assert np.allclose(np.sqrt(np.mean(held ** 2)), res.heldout_rms_px, rtol=1e-9)


def test_blend_weighs_two_estimates_by_their_scatter_and_scatters_less_than_either():
    """Two independent noisy estimates of every corner (0.04 and 0.08 px): w = 0.08^2 / (0.04^2 + 0.08^2) = 0.8.

    The inverse-variance mean has sigma 0.04 * 0.08 / sqrt(0.04^2 + 0.08^2) = 0.036 px, below both.
    """
    rng = np.random.default_rng(5)
    exact = _synthetic_views(rng, 14, 0.0)
    s1, s2 = 0.04, 0.08
    views = [BoardPoints(p.object_points, p.image_points + rng.normal(0, s1, p.image_points.shape), p.of, "SB",
                         p.image_points + rng.normal(0, s2, p.image_points.shape)) for p, _ in exact]
    blended, w = blend_estimates(views, (1280, 720))
    assert abs(w - s2 ** 2 / (s1 ** 2 + s2 ** 2)) < 0.05
    err = np.concatenate([b.image_points - p.image_points for b, (p, _) in zip(blended, exact)])
    sigma = np.sqrt(np.mean(err ** 2))
    assert abs(sigma - s1 * s2 / np.hypot(s1, s2)) < 0.004 and sigma < s1
    assert all(b.sector_points is None for b in blended)
    # views without a second estimate are left as they are, and too few with one means no blend
    same, w1 = blend_estimates([p for p, _ in exact[:2]] + views[:2], (1280, 720))
    assert np.isnan(w1) and all(a is b for a, b in zip(same, [p for p, _ in exact[:2]] + views[:2]))


def test_coverage_warns_about_views_that_never_leave_the_centre():
    rng = np.random.default_rng(4)
    centre = _synthetic_views(rng, 10, 0.0, centre_only=True)
    spread = _synthetic_views(rng, 14, 0.0)
    _, rc = calibrate_views(centre, heldout_folds=0)
    _, rs = calibrate_views(spread, heldout_folds=0)
    cc = coverage([p.image_points for p, _ in centre], (1280, 720), [v.tilt_deg for v in rc.views])
    cs = coverage([p.image_points for p, _ in spread], (1280, 720), [v.tilt_deg for v in rs.views])
    assert cc.corners_reached == () and any("never reached" in w for w in cc.warnings())
    assert cc.bars["X"] < 0.2 and cs.bars["X"] > cc.bars["X"]
    # the tilts come from the calibrated poses: 15-40 degrees as drawn
    assert all(14 < v.tilt_deg < 41 for v in rs.views) and cs.n_tilted >= 3


def test_cli_counts_the_inner_corners_and_reports_the_heldout_figure(tmp_path, capsys):
    paths = sorted((DATA / "opencv_stereo").glob("right*.jpg"))
    out = tmp_path / "right.yaml"
    assert main(["camera", "calibrate", *map(str, paths), "--board", "chessboard:auto:0.025", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    report = json.loads(out.with_suffix(".calibration.json").read_text())
    assert report["board"] == "chessboard:9x6:0.025" and report["views_used"] == 13
    assert report["rms_px"] < report["heldout_rms_px"] < 0.4
    assert all(v["finder"] and v["heldout_rms_px"] is not None for v in report["views"])
    assert "held out" in text and "coverage" in text


def _glare(gray):
    """A lamp's reflection: a Gaussian blob of +200 DN on the image centre, clipped at 255."""
    yy, xx = np.mgrid[0:gray.shape[0], 0:gray.shape[1]]
    g = 200 * np.exp(-((xx - gray.shape[1] / 2) ** 2 + (yy - gray.shape[0] / 2) ** 2) / (2 * 80.0 ** 2))
    return np.clip(gray + g, 0, 255).astype(np.uint8)


def test_cascade_finds_boards_under_glare_where_the_first_finder_fails(left):
    """Real photographs with a glare spot: the later finders take over, and their corners are the clean image's."""
    finders = []
    for g in left[:8]:
        clean = detect_points(g, BOARD)
        p = detect_points(_glare(g), BOARD)
        assert isinstance(p, BoardPoints), p
        finders.append(p.finder)
        c = p.image_points
        if np.abs(c[::-1] - clean.image_points).mean() < np.abs(c - clean.image_points).mean():
            c = c[::-1]
        d = np.linalg.norm(c - clean.image_points, axis=1)
        # where the glare adds little the corners are where they were; inside it, clipped, they move
        u, v = clean.image_points.T
        added = 200 * np.exp(-((u - g.shape[1] / 2) ** 2 + (v - g.shape[0] / 2) ** 2) / (2 * 80.0 ** 2))
        assert np.sqrt(np.mean(d[added < 20] ** 2)) < 0.1 and d.max() < 3, (p.finder, d[added < 20].max(), d.max())
    assert _sb(_glare(left[0])) is None  # the first finder alone misses it
    assert {"SB exhaustive", "classic"} <= set(finders)
