"""Accuracy of ``tdcr camera calibrate``'s detection against OpenCV's plain detectors, on rendered views.

Per seed: 14 views of the board (docs/vision.md's poses: the image's corners
and centre, tilted 20-40 degrees, 0.4-0.6 m) through a lens with k1 = -0.25
and the principal point off centre, blurred 0.8 px, noise 2 DN. Each
detector's corners go through the same calibration
(tdcr.tracking.calibration.calibrate_views); the table gives the worst of fx,
fy (relative) and of cx, cy (px) against the renderer's true camera, mean and
worst over the seeds, and each row's ratio to the first (the baseline, run in
the same process).

    python benchmarks/bench_camera_calibration.py [--seeds 4]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
from tdcr.calib.robot import load_robot
from tdcr.control.sim.render import SceneRenderer, board_poses_covering
from tdcr.tracking.calibration import BoardPoints, calibrate_views, detect_points, parse_board
from tdcr.tracking.camera import Camera, default_camera

DIST = (-0.25, 0.09, 0.0008, -0.0005, 0.0)


def _plain(gray, board):
    ok, c = cv2.findChessboardCorners(gray, board.pattern_size)
    if not ok:
        return "no board found"
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    c = cv2.cornerSubPix(gray, c, (11, 11), (-1, -1), crit)
    return BoardPoints(board.object_points(), c.reshape(-1, 2).astype(np.float64), len(c))


def _sector(gray, board):
    ok, c = cv2.findChessboardCornersSB(gray, board.pattern_size,
                                        flags=cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return "no board found"
    return BoardPoints(board.object_points(), np.asarray(c, np.float64).reshape(-1, 2), board.cols * board.rows)


def measure(seeds: int) -> dict:
    """Focal and principal-point errors per (board, detector) over ``seeds`` seeds of 14 rendered views."""
    robot = load_robot("mosqueda2018")
    cam = default_camera(robot, dist_coeffs=DIST)
    K = cam.camera_matrix.copy()
    K[0, 2] += 7.3
    K[1, 2] -= 4.1
    cam = Camera(K, cam.dist_coeffs, cam.width, cam.height, cam.base2camera)
    cases = [("chessboard:9x6:0.025", "findChessboardCorners + cornerSubPix", _plain),
             ("chessboard:9x6:0.025", "findChessboardCornersSB, accuracy flag", _sector),
             ("chessboard:9x6:0.025", "tdcr (SB + cornerSubPix)", detect_points),
             ("charuco:10x7:0.025:0.018", "tdcr (CharucoDetector + cornerSubPix, markers out)", detect_points)]
    results = {}
    for spec, name, detect in cases:
        board = parse_board(spec)
        f_errs, pp_errs = [], []
        for seed in range(seeds):
            r = SceneRenderer(cam, robot, seed=seed)
            poses = board_poses_covering(cam, board, 14, np.random.default_rng(seed))
            grays = [cv2.cvtColor(r.render_board_view(board, T, passes=4, blur_px=0.8), cv2.COLOR_BGR2GRAY)
                     for T in poses]
            est, _ = calibrate_views([(detect(g, board), (cam.width, cam.height)) for g in grays])
            f_errs.append(np.abs(est.camera_matrix[[0, 1], [0, 1]] / K[[0, 1], [0, 1]] - 1).max())
            pp_errs.append(np.abs(est.camera_matrix[:2, 2] - K[:2, 2]).max())
        results[(spec, name)] = (np.array(f_errs), np.array(pp_errs))
    return results


def rows(quick: bool) -> list[dict]:
    """benchmarks/run.py's rows: the tdcr detectors' worst errors against the plain OpenCV baseline."""
    results = measure(1 if quick else 4)
    base_f, base_pp = next(iter(results.values()))
    out = []
    for (spec, name), (f, pp) in results.items():
        board = spec.split(":")[0]
        out.append({"figure": f"camera calibration, 14 views, {board}, {name}: worst focal / principal point error",
                    "value": f"{f.max():.4%} / {pp.max():.3f} px",
                    "baseline": f"plain OpenCV {base_f.max():.4%} / {base_pp.max():.3f} px; targets 0.05 % / 0.5 px",
                    "ratio": float(f.max() / base_f.max()) if base_f.max() > 0 else None})
    return out


def main():
    """Print the table (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    args = ap.parse_args()
    results = measure(args.seeds)
    base_f, base_pp = next(iter(results.values()))
    print(f"{args.seeds} seeds x 14 views; focal error (worst of fx, fy) and principal point error (worst of cx, cy)")
    print(f"{'board':<26} {'detector':<52} {'focal mean':>10} {'worst':>8} {'pp mean':>8} {'worst':>7}"
          f" {'f ratio':>7} {'pp ratio':>8}")
    for (spec, name), (f, pp) in results.items():
        print(f"{spec:<26} {name:<52} {f.mean():>10.4%} {f.max():>8.4%} {pp.mean():>6.3f}px {pp.max():>5.3f}px"
              f" {f.mean() / base_f.mean():>7.2f} {pp.mean() / base_pp.mean():>8.2f}")


if __name__ == "__main__":
    main()
