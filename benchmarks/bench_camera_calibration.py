"""``tdcr camera calibrate`` against OpenCV's two textbook recipes, on every test set, held out.

Sets (docs/vision.md says what each is and what it cannot show):

- ``opencv-left``, ``opencv-right``: OpenCV's own real stereo photographs
  (tests/data/opencv_stereo, 13 views each, 640x480, no ground truth);
- ``mujoco-0`` (used while choosing the corner refinement) and ``mujoco-1``
  (kept aside until then): 14 views each from MuJoCo's renderer with lights
  and shadows, lens distortion, blur, vignetting, noise and JPEG added
  (tests/data/mujoco_board, benchmarks/render_mujoco_board.py), true camera known;
- ``tdcr-render``: 14 views from tdcr's own renderer (control/sim/render.py), true camera known
  (``--tdcr-seeds N``: seeds 0..N-1, the later ones as ``tdcr-render-SEED``);
- any ``--extra DIR`` written by ``benchmarks/render_mujoco_board.py`` (e.g. seeds 2 and 3, which
  were rendered only to confirm the choice of SADDLE_WEIGHT and are not in tests/data).

Recipes, each calibrated with cv2.calibrateCamera (5 coefficients):

- ``plain``: findChessboardCorners + cornerSubPix(11 x 11), OpenCV's tutorial;
- ``SB``: findChessboardCornersSB with CALIB_CB_NORMALIZE_IMAGE | CALIB_CB_ACCURACY;
- ``tdcr``: tdcr.tracking.calibration.detect_points + calibrate_views (what the command does: the
  two estimates blended, combine_estimates);
- ``tdcr-rc``: the same with ``--refine-corners`` (the images given: the corners localised again in
  each view's canonical board image, iterated with the calibration, blended again).

The refinement uses a calibration, so tdcr's training corners of each held-out split are refined
under a calibration on that split's training views only (the test views' corners are SB's or
plain's, never refined with their own views).

Held-out RMS: on the views every recipe found, view k goes to fold k % 2; each
recipe calibrates on one fold and, on each view of the other, the pose is
solved with those intrinsics and the corners reprojected. ``SB k%2`` scores
every recipe on the SB finder's corners of the held-out views (the same
reference for all; the issue's figure); ``SB rand`` the same over 20 random
half splits, each used both ways (one split of 13 views moves the ratio of two
recipes by 3-5 %); ``plain`` on the plain recipe's corners, ``own`` on the
recipe's own. A calibration scores best on the corners it was trained on
(each finder's bias is partly absorbed by the intrinsics), which is why more
than one reference is printed. The truth sets add the worst of fx, fy
(relative) and of cx, cy (px) from a calibration on all views, and the RMS
distance of the recipe's corners from the true ones.

    python benchmarks/bench_camera_calibration.py
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
from tdcr.tracking.calibration import BoardPoints, calibrate_views, combine_estimates, detect_points, parse_board

DATA = Path(__file__).resolve().parent.parent / "tests" / "data"
BOARD = parse_board("chessboard:9x6:0.025")
DIST = (-0.25, 0.09, 0.0008, -0.0005, 0.0)
CRIT = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)


def plain(gray):
    """OpenCV's tutorial recipe: findChessboardCorners, cornerSubPix 11 x 11."""
    ok, c = cv2.findChessboardCorners(gray, BOARD.pattern_size)
    if not ok:
        return None
    return cv2.cornerSubPix(gray, c, (11, 11), (-1, -1), CRIT).reshape(-1, 2).astype(np.float64)


def sector(gray):
    """findChessboardCornersSB with normalisation and its accuracy flag, corners as it gives them."""
    ok, c = cv2.findChessboardCornersSB(gray, BOARD.pattern_size,
                                        flags=cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE)
    return np.asarray(c, np.float64).reshape(-1, 2) if ok else None


def tdcr(gray):
    """tdcr's cascade and refinement: BoardPoints with both corner estimates (blended per set, see measure)."""
    p = detect_points(gray, BOARD, sector=True)
    return None if isinstance(p, str) else p


RECIPES = {"plain": plain, "SB": sector, "tdcr": tdcr, "tdcr-rc": tdcr}


def _points(c) -> BoardPoints:
    return BoardPoints(BOARD.object_points(), c, len(c))


def _calibrate(cs, size):
    obj = [BOARD.object_points().astype(np.float32)] * len(cs)
    _, K, d, _, _ = cv2.calibrateCamera(obj, [c.astype(np.float32).reshape(-1, 1, 2) for c in cs], size, None, None)
    return K, d


def _pose_rms(c, K, d):
    obj = BOARD.object_points()
    ok, r, t = cv2.solvePnP(obj, c, K, d, flags=cv2.SOLVEPNP_IPPE)
    r, t = cv2.solvePnPRefineLM(obj, c, K, d, r, t)
    p, _ = cv2.projectPoints(obj, r, t, K, d)
    return float(np.mean(np.sum((p.reshape(-1, 2) - c) ** 2, axis=1)))


def _splits(n: int, random_splits: int = 0):
    """(train, test) index lists: k % 2 two-fold, or ``random_splits`` seeded random halves used both ways."""
    if not random_splits:
        return [([k for k in range(n) if k % 2 != f], [k for k in range(n) if k % 2 == f]) for f in (0, 1)]
    rng, out = np.random.default_rng(0), []
    for _ in range(random_splits):
        p = rng.permutation(n)
        out += [(list(p[:n // 2]), list(p[n // 2:])), (list(p[n // 2:]), list(p[:n // 2]))]
    return out


def heldout(train, score, size, random_splits: int = 0, refit=None) -> float:
    """Held-out RMS (px): calibrate on ``train`` corners of a split's one side, score ``score``'s of the other.

    ``refit(indices)``, when given, returns the training corners of those views (a recipe whose corners
    depend on the views calibrated together); otherwise ``train``'s are used.
    """
    errs = []
    for tr, te in _splits(len(train), random_splits):
        K, d = _calibrate(refit(tr) if refit is not None else [train[k] for k in tr], size)
        errs += [_pose_rms(score[k], K, d) for k in te]
    return float(np.sqrt(np.mean(errs)))


def _aligned(c, ref):
    """``c`` in ``ref``'s corner order (a chessboard's grid can be found from either end)."""
    return c[::-1] if np.abs(c[::-1] - ref).mean() < np.abs(c - ref).mean() else c


def _mujoco_set(d: Path):
    truth = json.loads((d / "truth.json").read_text())
    return ([cv2.imread(str(d / v["name"]), cv2.IMREAD_GRAYSCALE) for v in truth["views"]],
            np.array(truth["camera_matrix"]), [np.asarray(v["corners_px"], np.float64) for v in truth["views"]])


def load_sets(quick: bool, extra=(), tdcr_seeds: int = 1):
    """name -> (grey images, true K or None, true corners or None)."""
    sets = {}
    for side in ("left", "right"):
        files = sorted((DATA / "opencv_stereo").glob(f"{side}*.jpg"))
        sets[f"opencv-{side}"] = ([cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files], None, None)
    for seed in (0, 1):
        sets[f"mujoco-{seed}"] = _mujoco_set(DATA / "mujoco_board" / f"seed{seed}")
    for d in extra:
        sets[f"extra-{Path(d).name}"] = _mujoco_set(Path(d))
    if not quick:
        from tdcr.calib.robot import load_robot
        from tdcr.control.sim.render import SceneRenderer, board_poses_covering
        from tdcr.tracking.camera import Camera, default_camera
        robot = load_robot("mosqueda2018")
        cam = default_camera(robot, dist_coeffs=DIST)
        K = cam.camera_matrix.copy()
        K[0, 2] += 7.3
        K[1, 2] -= 4.1
        cam = Camera(K, cam.dist_coeffs, cam.width, cam.height, cam.base2camera)
        for seed in range(tdcr_seeds):
            r = SceneRenderer(cam, robot, seed=seed)
            poses = board_poses_covering(cam, BOARD, 14, np.random.default_rng(seed))
            name = "tdcr-render" if seed == 0 else f"tdcr-render-{seed}"
            sets[name] = ([cv2.cvtColor(r.render_board_view(BOARD, T, passes=4, blur_px=0.8), cv2.COLOR_BGR2GRAY)
                           for T in poses], K, None)
    return sets


def _measure_set(name, images, K_true, corners_true) -> list[dict]:
    """measure's rows of one set."""
    out = []
    size = images[0].shape[::-1]
    found = {k: [f(g) for g in images] for k, f in RECIPES.items() if k != "tdcr-rc"}
    raw = found.pop("tdcr")
    idx = [i for i, p in enumerate(raw) if p is not None]

    cache = {}

    def combined(views, with_images):
        """tdcr's corners of views (indices into idx) as calibrate_views makes them from those views."""
        key = (tuple(int(k) for k in views), with_images)
        if key not in cache:
            pts, _ = combine_estimates([raw[idx[k]] for k in views], size,
                                       images=[images[idx[k]] for k in views] if with_images else None)
            cache[key] = [p.image_points for p in pts]
        return cache[key]

    for k, with_images in (("tdcr", False), ("tdcr-rc", True)):
        found[k] = [None] * len(images)
        for i, c in zip(idx, combined(range(len(idx)), with_images)):
            found[k][i] = c
    either = [i for i in range(len(images)) if found["plain"][i] is not None or found["SB"][i] is not None]
    common = [i for i in range(len(images)) if all(found[k][i] is not None for k in RECIPES)]
    ref = [found["SB"][i] for i in common]
    ref_plain = [_aligned(found["plain"][i], r) for i, r in zip(common, ref)]
    for k, cs in found.items():
        own = [_aligned(cs[i], r) for i, r in zip(common, ref)]
        refit = None
        if k.startswith("tdcr"):
            at = [idx.index(i) for i in common]

            def refit(tr, k=k, at=at):
                return [_aligned(c, ref[j]) for j, c in zip(tr, combined([at[j] for j in tr], k == "tdcr-rc"))]
        row = {"set": name, "recipe": k, "views": len(images), "found": sum(c is not None for c in cs),
               "missed_where_opencv_found": sum(cs[i] is None for i in either),
               "heldout_sb_px": heldout(own, ref, size, refit=refit),
               "heldout_sb_rand_px": heldout(own, ref, size, random_splits=20, refit=refit),
               "heldout_plain_px": heldout(own, ref_plain, size, refit=refit),
               "heldout_own_px": heldout(own, own, size)}
        if K_true is not None:
            usable = [c for c in cs if c is not None]
            if k.startswith("tdcr"):
                est, _ = calibrate_views([(_points(c), size) for c in usable], heldout_folds=0)
                K = est.camera_matrix
            else:
                K, _ = _calibrate(usable, size)
            row["focal_err"] = float(np.abs(K[[0, 1], [0, 1]] / K_true[[0, 1], [0, 1]] - 1).max())
            row["pp_err_px"] = float(np.abs(K[:2, 2] - K_true[:2, 2]).max())
        if corners_true is not None:
            e = [_aligned(c, t) - t for c, t in zip(cs, corners_true) if c is not None]
            row["corner_err_px"] = float(np.sqrt(np.mean(np.sum(np.concatenate(e) ** 2, axis=1))))
        out.append(row)
    return out


def measure(quick: bool = False, extra=(), tdcr_seeds: int = 1) -> list[dict]:
    """One dict per (set, recipe): found, held-out RMS on each reference, focal and principal-point errors."""
    out = []
    for name, (images, K_true, corners_true) in load_sets(quick, extra, tdcr_seeds).items():
        out += _measure_set(name, images, K_true, corners_true)
    return out


def rows(quick: bool) -> list[dict]:
    """benchmarks/run.py's rows: per set, tdcr's held-out RMS against the better OpenCV recipe's."""
    res = measure(quick)
    out = []
    for s in dict.fromkeys(r["set"] for r in res):
        by = {r["recipe"]: r for r in res if r["set"] == s}
        best = min(("plain", "SB"), key=lambda k: by[k]["heldout_sb_px"])
        t = by["tdcr"]
        extra = f"; focal {t['focal_err']:.4%}, pp {t['pp_err_px']:.3f} px" if "focal_err" in t else ""
        out.append({"figure": f"camera calibration, {s}: held-out RMS on SB corners (tdcr){extra}",
                    "value": round(t["heldout_sb_px"], 4), "unit": "px",
                    "baseline": f"OpenCV {best} {by[best]['heldout_sb_px']:.4f} px",
                    "ratio": t["heldout_sb_px"] / by[best]["heldout_sb_px"]})
    return out


def cost(quick: bool = False, extra=()) -> list[dict]:
    """CPU (process time, all threads) per view of ``tdcr camera calibrate``'s work, with and without the refinement.

    Per set: detection (detect_points with SB's second estimate) plus calibrate_views with its
    held-out score, the images given (refined) or not; and the session's camera step on tdcr's
    renderer (the virtual rig's board views, rendered, then calibrate_intrinsics with refine on or off),
    8 views as ``--quick`` sessions take.
    """
    out = []
    for name, (images, _, _) in load_sets(True, extra).items():
        size = images[0].shape[::-1]
        t0 = time.process_time()
        views = [(detect_points(g, BOARD, sector=True), size) for g in images]
        t_detect = time.process_time() - t0
        row = {"set": name, "views": len(images), "detect_s": t_detect / len(images)}
        for key, ims in (("plain_s", None), ("refined_s", images)):
            t0 = time.process_time()
            calibrate_views(views, images=ims)
            row[key] = (t_detect + time.process_time() - t0) / len(images)
        out.append(row)
    if not quick:
        from tdcr.calib.robot import load_robot
        from tdcr.control.sim.render import SceneRenderer, board_pose
        from tdcr.tracking.calibration import calibrate_intrinsics
        from tdcr.tracking.camera import Chessboard, default_camera
        robot = load_robot("mosqueda2018")
        board = Chessboard(9, 6, 0.025)
        row = {"set": "session (8)", "views": 8}
        for key, refine in (("plain_s", False), ("refined_s", True)):
            r = SceneRenderer(default_camera(robot, dist_coeffs=DIST), robot, seed=0)
            rng = np.random.default_rng(0)
            t0 = time.process_time()
            calibrate_intrinsics([r.render_board_view(board, board_pose(rng, board)) for _ in range(8)], board,
                                 refine=refine)
            row[key] = (time.process_time() - t0) / 8
        row["detect_s"] = float("nan")
        out.append(row)
    return out


def main():
    """Print the table (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="leave out the tdcr-render set (it renders 14 views)")
    ap.add_argument("--extra", nargs="*", default=(), metavar="DIR",
                    help="more sets written by benchmarks/render_mujoco_board.py")
    ap.add_argument("--tdcr-seeds", type=int, default=1, metavar="N", help="tdcr-render sets, seeds 0..N-1")
    ap.add_argument("--cost", action="store_true", help="print the CPU per view with and without the refinement instead")
    args = ap.parse_args()
    t0 = time.perf_counter()
    if args.cost:
        print("CPU s per view (process time, all threads): detection; detection + calibrate_views (held-out score "
              "included), corners as detected / refined; session: rendering + calibrate_intrinsics")
        print(f"{'set':<14} {'views':>5} {'detect':>7} {'as found':>8} {'refined':>8} {'ratio':>6}")
        for r in cost(args.quick, args.extra):
            print(f"{r['set']:<14} {r['views']:>5} {r['detect_s']:>7.3f} {r['plain_s']:>8.3f} {r['refined_s']:>8.3f}"
                  f" {r['refined_s'] / r['plain_s']:>6.2f}")
        print(f"({time.perf_counter() - t0:.0f} s)")
        return
    res = measure(args.quick, args.extra, args.tdcr_seeds)
    print("held-out RMS (px) scored on: SB corners (k % 2 folds; 20 random half splits), plain's corners, own")
    print(f"{'set':<14} {'recipe':<7} {'found':>6} {'missed':>6} {'SB k%2':>7} {'SB rand':>7} {'plain':>7}"
          f" {'own':>7} {'vs best':>8} {'corner px':>9} {'focal err':>9} {'pp px':>6}")
    for r in res:
        best = min(x["heldout_sb_px"] for x in res if x["set"] == r["set"] and x["recipe"] in ("plain", "SB"))
        f = f"{r['focal_err']:.4%}" if "focal_err" in r else "-"
        pp = f"{r['pp_err_px']:.3f}" if "pp_err_px" in r else "-"
        ce = f"{r['corner_err_px']:.4f}" if "corner_err_px" in r else "-"
        print(f"{r['set']:<14} {r['recipe']:<7} {r['found']:>3}/{r['views']:<2} {r['missed_where_opencv_found']:>6}"
              f" {r['heldout_sb_px']:>7.4f} {r['heldout_sb_rand_px']:>7.4f} {r['heldout_plain_px']:>7.4f}"
              f" {r['heldout_own_px']:>7.4f} {r['heldout_sb_px'] / best - 1:>+8.2%} {ce:>9} {f:>9} {pp:>6}")
    print("(vs best: SB k%2 against the better of plain and SB; corner px: RMS distance from the true corners;"
          f" missed: views where plain or SB found the board and this recipe did not; {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
