"""Iterative refinement of control points (tdcr.tracking.calibration.refine_views, Datta, Kim & Kanade 2009).

The canonical warp against its inverse (two formulations: OpenCV's forward
projection, and undistortion plus a ray-plane intersection), and the
refined corners against the true corners of views drawn by tdcr's renderer
(a lens, blur and sensor noise), whose corners are known exactly.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from tdcr.calib.robot import load_robot
from tdcr.control.sim.render import SceneRenderer, board_poses_covering
from tdcr.tracking.calibration import (
    BoardPoints,
    calibrate_views,
    canonical_from_image,
    detect_points,
    image_from_canonical,
    parse_board,
    refine_view,
    refine_views,
)
from tdcr.tracking.camera import Camera, default_camera

BOARD = parse_board("chessboard:9x6:0.025")
DIST = np.array([-0.25, 0.09, 0.0008, -0.0005, 0.0])


def _camera():
    cam = default_camera(load_robot("mosqueda2018"), dist_coeffs=DIST)
    K = cam.camera_matrix.copy()
    K[0, 2] += 7.3  # a principal point off the image centre, as a real lens has
    K[1, 2] -= 4.1
    return Camera(K, cam.dist_coeffs, cam.width, cam.height, cam.base2camera)


def test_canonical_warp_and_inverse_round_trip():
    """canonical -> image -> canonical and image -> canonical -> image return each point to 1e-6 px."""
    cam = _camera()
    K, d = cam.camera_matrix, cam.dist_coeffs
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(20):
        rvec = rng.uniform(-0.6, 0.6, 3)
        R = cv2.Rodrigues(rvec)[0]
        c = np.array([0.1, 0.0625, 0.0])  # the board's centre on the optical axis, 0.4-0.7 m away
        tvec = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), rng.uniform(0.4, 0.7)]) - R @ c
        p = float(rng.uniform(12, 64))
        origin = rng.uniform(-0.03, 0.0, 2)
        uv = rng.uniform(0, 9 * p, (200, 2))
        img = image_from_canonical(uv, origin, BOARD.square, p, K, d, rvec, tvec)
        back = canonical_from_image(img, origin, BOARD.square, p, K, d, rvec, tvec)
        again = image_from_canonical(back, origin, BOARD.square, p, K, d, rvec, tvec)
        worst = max(worst, np.abs(back - uv).max(), np.abs(again - img).max())
        # and the board points themselves: canonical grid positions are the board's corners
        corners = image_from_canonical((BOARD.object_points()[:, :2] - origin) * p / BOARD.square, origin,
                                       BOARD.square, p, K, d, rvec, tvec)
        truth, _ = cv2.projectPoints(BOARD.object_points(), rvec, tvec, K, d)
        worst = max(worst, np.abs(corners - truth.reshape(-1, 2)).max())
    assert worst < 1e-6


@pytest.fixture(scope="module")
def rendered():
    """8 views by tdcr's renderer (lens, 0.8 px blur, noise) with their true corners."""
    cam = _camera()
    K, d = cam.camera_matrix, cam.dist_coeffs
    r = SceneRenderer(cam, load_robot("mosqueda2018"), seed=3)
    poses = board_poses_covering(cam, BOARD, 8, np.random.default_rng(3))
    images, truth = [], []
    for T in poses:
        images.append(cv2.cvtColor(r.render_board_view(BOARD, T, passes=4, blur_px=0.8), cv2.COLOR_BGR2GRAY))
        uv, _ = cv2.projectPoints(BOARD.object_points(), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, d)
        truth.append(uv.reshape(-1, 2))
    points = []
    for g, t in zip(images, truth):
        p = detect_points(g, BOARD)
        assert not isinstance(p, str)
        if np.abs(p.image_points[::-1] - t).mean() < np.abs(p.image_points - t).mean():
            p = BoardPoints(p.object_points, p.image_points[::-1].copy(), p.of, p.finder)
        points.append(p)
    return cam, poses, images, truth, points


def _rms(points, truth):
    return float(np.sqrt(np.mean([np.sum((p.image_points - t) ** 2, axis=1) for p, t in zip(points, truth)])))


def test_refined_corners_nearer_the_truth(rendered):
    """Refined under their own calibration, the corners are nearer the true ones than the detector's."""
    cam, _, images, truth, points = rendered
    refined = refine_views(images, points, cam.size)
    before, after = _rms(points, truth), _rms(refined, truth)
    assert after < 0.7 * before, (before, after)


def test_refine_view_under_the_true_camera(rendered):
    """With the true intrinsics and pose the canonical image is exact: each view's fit lands nearer the truth."""
    cam, poses, images, truth, points = rendered
    K, d = cam.camera_matrix, cam.dist_coeffs
    for g, T, t, p in zip(images, poses, truth, points):
        q = refine_view(g, p, K, d, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3])  # points in the truth's order
        assert _rms([q], [t]) < _rms([p], [t])


def test_views_without_an_image_are_not_refined(rendered):
    """A view given no image (a ChArUco view) keeps its corners; the others move."""
    cam, _, images, _, points = rendered
    out = refine_views([None] + images[1:], points, cam.size)
    assert np.array_equal(out[0].image_points, points[0].image_points)
    assert all(np.abs(a.image_points - b.image_points).max() > 1e-4 for a, b in zip(out[1:], points[1:]))


def test_calibrate_views_with_images_nearer_the_true_camera(rendered):
    """calibrate_views given the images (the command's path) gets nearer the true focal length and centre."""
    cam, _, images, _, points = rendered
    views = [(p, cam.size) for p in points]
    plain, _ = calibrate_views(views, heldout_folds=0)
    refined, _ = calibrate_views(views, heldout_folds=0, images=images)

    def err(c):
        K, K0 = c.camera_matrix, cam.camera_matrix
        return np.abs(K[[0, 1], [0, 1]] / K0[[0, 1], [0, 1]] - 1).max(), np.abs(K[:2, 2] - K0[:2, 2]).max()

    (f0, c0), (f1, c1) = err(plain), err(refined)
    assert f1 < f0 and c1 < c0, (f0, c0, f1, c1)


def test_cli_refine_corners_reaches_the_calibration(tmp_path):
    """``tdcr camera calibrate --refine-corners`` writes the camera calibrate_views gives with the images; without it, without."""
    from pathlib import Path

    from tdcr.control.cli import main
    from tdcr.tracking.camera import load_camera
    paths = sorted((Path(__file__).resolve().parent / "data" / "opencv_stereo").glob("left*.jpg"))[:8]
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]
    views = [(detect_points(g, BOARD, sector=True), (640, 480)) for g in images]
    expect = {False: calibrate_views(views)[0], True: calibrate_views(views, images=images)[0]}
    assert np.abs(expect[True].camera_matrix - expect[False].camera_matrix).max() > 1e-3
    for flag in (False, True):
        out = tmp_path / f"cam_{flag}.yaml"
        args = ["camera", "calibrate", *map(str, paths), "--board", "chessboard:9x6:0.025", "--out", str(out)]
        assert main(args + (["--refine-corners"] if flag else [])) == 0
        got = load_camera(out)
        assert np.allclose(got.camera_matrix, expect[flag].camera_matrix, rtol=0, atol=1e-6)
        assert np.allclose(got.dist_coeffs, expect[flag].dist_coeffs, rtol=0, atol=1e-9)


def test_rounds_settle_on_sharp_views():
    """Regression: on views without optical blur (the session's board renders) the rounds settle.

    A pixel-sharp edge reaches the canonical image narrower than the erf model resolves; with the
    edge width free to collapse (to 0.3 canonical px, where half the corners sat) the fit stayed
    near the corner the calibration predicted and each round moved fx further from the truth
    (+0.039 %, +0.050 %, +0.054 %, +0.058 % after rounds 2-5). With the width held at
    REFINE_MIN_WIDTH the rounds are a fixed point: fx moves by less than 0.005 % after round 2.
    """
    from tdcr.control.sim.render import board_pose
    from tdcr.tracking.calibration import _solve, blend_estimates

    cam = default_camera(load_robot("mosqueda2018"), dist_coeffs=DIST)
    r = SceneRenderer(cam, load_robot("mosqueda2018"), seed=0)
    rng = np.random.default_rng(0)
    images = [cv2.cvtColor(r.render_board_view(BOARD, board_pose(rng, BOARD)), cv2.COLOR_BGR2GRAY) for _ in range(8)]
    points = [detect_points(g, BOARD, sector=True) for g in images]
    assert not any(isinstance(p, str) for p in points)
    start, _ = blend_estimates(points, cam.size)
    K, d, rv, tv, _ = _solve(start, cam.size, 0)
    fx = []
    for _ in range(5):
        out = [refine_view(g, p, K, d, a, b) for g, p, a, b in zip(images, start, rv, tv)]
        K, d, rv, tv, _ = _solve(out, cam.size, 0)
        fx.append(K[0, 0] / cam.camera_matrix[0, 0] - 1)
    print("fx error after each round: " + ", ".join(f"{f:+.4%}" for f in fx))
    assert abs(fx[-1] - fx[1]) < 5e-5, fx
