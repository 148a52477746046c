"""``tdcr camera calibrate`` and ``tdcr camera locate``: a real camera's model from board images.

The command-line glue around :mod:`tdcr.tracking.calibration`: where the
frames come from (image files, or a live camera through ``cv2.VideoCapture``:
:class:`ImageFiles`, :class:`CaptureFrames`), what is printed and which
files are written. Nothing here is an algorithm.

Files written by ``calibrate --out CAMERA.yaml``: ``CAMERA.yaml`` (OpenCV
FileStorage, :func:`~tdcr.tracking.camera.save_camera`), ``CAMERA.ros.yaml``
(ROS camera_info) and ``CAMERA.calibration.json`` (per-view table, rejected
views with the reason). ``locate --out`` writes the camera file with
``base2camera``. Existing files are never overwritten without ``--force``,
and ``locate`` never writes over its ``--camera`` input.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import time
from pathlib import Path

import cv2
import numpy as np
from tdcr.control.cli.images import FrameSource, ImageFiles
from tdcr.control.cli.stereo import add_stereo_parser
from tdcr.control.exceptions import InputError
from tdcr.tracking.calibration import (
    BoardPoints,
    board_spec,
    calibrate_views,
    detect_points,
    find_pattern_size,
    is_auto_spec,
    load_board2base,
    locate_camera,
    parse_board,
)
from tdcr.tracking.camera import camera_center, load_camera, save_camera
from tdcr.tracking.camera_info import save_camera_info
from tdcr.tracking.coverage import coverage
from tdcr.tracking.exceptions import InputError as TrackingInputError

__all__ = ["COMMANDS", "CaptureFrames", "add_camera_arguments", "calibration_outputs", "collect_views", "run_camera"]


def _capture_source(device: str):
    """A ``--device`` value: a device index, else a URL or video file path."""
    return int(device) if str(device).isdigit() else str(device)


class CaptureFrames:
    """Frames of a live camera (or a video file or stream) through ``cv2.VideoCapture``.

    Parameters
    ----------
    device : str
        A device index (``"0"``), or a URL or video file.
    interval_s : float
        Least time between two frames yielded (s). A video file is timed by
        its own timestamps (``CAP_PROP_POS_MSEC``), so it plays as a camera
        would; a camera by the wall clock.
    timeout_s : float, optional
        Stop after this long (s) of the source's time.
    clock : callable
        Monotonic clock (s) for live cameras.
    """

    def __init__(self, device: str, interval_s: float = 1.0, timeout_s: float | None = None,
                 clock=time.monotonic):
        if not (interval_s >= 0 and math.isfinite(interval_s)):
            raise InputError(f"--interval must be >= 0 s, got {interval_s}")
        self.source = _capture_source(device)
        self.is_file = isinstance(self.source, str) and Path(self.source).is_file()
        self.interval_s, self.timeout_s, self._clock = float(interval_s), timeout_s, clock
        # a source that does not open is our one-line error, not OpenCV's backend warnings
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        try:
            self._cap = cv2.VideoCapture(self.source)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not self._cap.isOpened():
            raise InputError(f"--device {device}: cannot open (expected a camera index, a URL or a video file)")

    def _now(self, t0):
        if self.is_file:
            return self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1e3
        return self._clock() - t0

    def frames(self):
        """Yield ``(frame label, image)`` every ``interval_s`` until the source ends (:class:`FrameSource`)."""
        t0, last, k = self._clock(), -math.inf, 0
        try:
            while True:
                ok, image = self._cap.read()
                if not ok:
                    return
                t = self._now(t0)
                if self.timeout_s is not None and t > self.timeout_s:
                    return
                if t - last >= self.interval_s:
                    last = t
                    yield f"frame{k:04d}@{t:.2f}s", image
                k += 1
        finally:
            self._cap.release()


# ------------------------------------------------------------------ arguments

def add_camera_arguments(p: argparse.ArgumentParser) -> None:
    """The ``tdcr camera calibrate|locate`` options.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The ``camera`` subcommand's parser.
    """
    sub = p.add_subparsers(dest="camera_command", metavar="calibrate|stereo|locate", required=True)
    board_help = ("chessboard:COLSxROWS:SQUARE_M (COLSxROWS inner corners, OpenCV's pattern size: "
                  "chessboard:9x6:0.025 is 10 x 7 squares of 25 mm; calibrate: chessboard:auto:SQUARE_M counts "
                  "them) or charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT] "
                  "(COLSxROWS squares; DICT default DICT_5X5_100)")
    c = sub.add_parser("calibrate", help="intrinsics and distortion from images of a board",
                       description="Intrinsics and distortion from 10-20 images of a board in different poses.")
    c.add_argument("images", nargs="*", metavar="IMAGE", help="board images (or --device)")
    c.add_argument("--board", required=True, metavar="SPEC", help=board_help)
    c.add_argument("--out", required=True, metavar="CAMERA.yaml",
                   help="camera file; CAMERA.ros.yaml and CAMERA.calibration.json are written beside it")
    c.add_argument("--device", metavar="N|URL|VIDEO", help="take the views from a live camera instead of IMAGE...")
    c.add_argument("--frames", type=int, default=20, metavar="N", help="--device: views to take (default 20)")
    c.add_argument("--interval", type=float, default=1.0, metavar="S",
                   help="--device: at least S seconds between views (default 1)")
    c.add_argument("--timeout", type=float, default=300.0, metavar="S", help="--device: give up after S s (default 300)")
    c.add_argument("--save-views", metavar="DIR", help="--device: also save the views taken as PNG files here")
    c.add_argument("--fix-k3", action="store_true", help="fit k1, k2, p1, p2 only (k3 = 0): lenses with little "
                   "distortion, or few views")
    c.add_argument("--refine-corners", action="store_true",
                   help="localise the chessboard corners again in each view's fronto-parallel board image, "
                   "iterated with the calibration (docs/vision.md: nearer the truth on rendered views, not on real "
                   "photographs' held-out figure, so off by default)")
    c.add_argument("--name", metavar="NAME", help="camera_name in the ROS file (default: the --out file's stem)")
    c.add_argument("--force", action="store_true", help="overwrite existing output files")
    c.set_defaults(_camera_run=run_calibrate)

    add_stereo_parser(sub, board_help)

    loc = sub.add_parser("locate", help="base2camera from an image of a board fixed to the robot's base",
                         description="base2camera from one image of a board fixed to the robot's base.")
    loc.add_argument("image", nargs="?", metavar="IMAGE", help="image of the base-fixed board (or --device)")
    loc.add_argument("--camera", required=True, metavar="CAMERA.yaml", help="calibrated camera file (not modified)")
    loc.add_argument("--board", metavar="SPEC", help=board_help + "; default: the board2base file's board")
    loc.add_argument("--board2base", required=True, metavar="BOARD.toml",
                     help="the board's pose on the robot (4x4, m): docs/vision.md")
    loc.add_argument("--out", required=True, metavar="CAMERA.yaml", help="camera file with base2camera")
    loc.add_argument("--device", metavar="N|URL|VIDEO", help="take the image from a live camera instead of IMAGE")
    loc.add_argument("--frames", type=int, default=10, metavar="N",
                     help="--device: average N frames (the board and camera are still; default 10)")
    loc.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    loc.set_defaults(_camera_run=run_locate)


def run_camera(args: argparse.Namespace) -> int:
    """Run ``tdcr camera calibrate`` or ``tdcr camera locate``.

    Parameters
    ----------
    args : argparse.Namespace

    Returns
    -------
    int
        Exit code.
    """
    return args._camera_run(args)


def _board(spec: str):
    try:
        return parse_board(spec)
    except TrackingInputError as e:
        raise InputError(f"--board: {e}") from None


def _source(args) -> FrameSource:
    images = args.images if hasattr(args, "images") else ([args.image] if args.image else [])
    if args.device is not None and images:
        raise InputError("give IMAGE or --device, not both")
    if args.device is not None:
        if args.frames < 1:
            raise InputError(f"--frames must be >= 1, got {args.frames}")
        return CaptureFrames(args.device, getattr(args, "interval", 0.0), getattr(args, "timeout", None))
    return ImageFiles(images)


def _refuse_overwrite(paths, force: bool) -> None:
    existing = [str(p) for p in paths if Path(p).exists()]
    if existing and not force:
        raise InputError(f"{existing[0]}: exists; --force to overwrite")


# ------------------------------------------------------------------ calibrate

def calibration_outputs(out) -> tuple[Path, Path, Path]:
    """The files ``calibrate --out CAMERA.yaml`` writes.

    Parameters
    ----------
    out : str or Path

    Returns
    -------
    camera, ros, report : Path
        ``CAMERA.yaml``, ``CAMERA.ros.yaml``, ``CAMERA.calibration.json``.
    """
    p = Path(out)
    return p, p.with_suffix(".ros.yaml"), p.with_suffix(".calibration.json")


def _moved(prev: BoardPoints | None, cur: BoardPoints, min_px: float = 20.0) -> bool:
    """Whether the board moved since the last view kept (mean shift of the points both have > min_px)."""
    if prev is None:
        return True
    a = {tuple(o): i for o, i in zip(prev.object_points.round(9), prev.image_points)}
    shifts = [np.linalg.norm(i - a[tuple(o)]) for o, i in zip(cur.object_points.round(9), cur.image_points)
              if tuple(o) in a]
    return not shifts or float(np.mean(shifts)) > min_px


def collect_views(source: FrameSource, board, *, live: bool, n_views: int, save_dir=None, keep_images: bool = False):
    """Detect the board in every frame of a source.

    Parameters
    ----------
    source : FrameSource
    board : Chessboard or CharucoBoard
    live : bool
        A live source: keep only frames in which the board is found and has
        moved since the last view kept, until ``n_views``; files: every frame,
        with the reason where the board is not usable.
    n_views : int
    save_dir : Path, optional
        Save the views kept here (PNG).
    keep_images : bool
        Also return each view's image (``--refine-corners`` needs them; a set of
        high-resolution photographs is large in memory).

    Returns
    -------
    names : list of str
    views : list of (BoardPoints or str, (width, height))
    images : list of ndarray, or None
        With ``keep_images``, each view's image in grey, for the calibration's refinement of the
        corners (:func:`~tdcr.tracking.calibration.calibrate_views`); otherwise None.
    """
    names, views, images, last, seen = [], [], [], None, 0
    for name, image in source.frames():
        seen += 1
        pts = detect_points(image, board, sector=True)  # calibrate_views blends the two estimates
        size = (image.shape[1], image.shape[0])
        if live:
            if isinstance(pts, str) or not _moved(last, pts):
                continue
            last = pts
            print(f"view {len(views) + 1}/{n_views}: {name}, {len(pts.image_points)} points", flush=True)
            if save_dir is not None:
                cv2.imwrite(str(Path(save_dir) / f"view{len(views):03d}.png"), image)
        names.append(name)
        views.append((pts, size))
        if keep_images:
            images.append(image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
        if live and len(views) >= n_views:
            break
    if live and len(views) < n_views:
        print(f"warning: the source ended after {seen} frames with {len(views)} of {n_views} views "
              f"(the board must be found and move by > 20 px between views)", flush=True)
    return names, views, images if keep_images else None


def _table(result) -> str:
    w = max([len(v.name) for v in result.views] + [4])
    lines = [f"{'view':<{w}}  points  rms px  held-out px  tilt deg  finder                 status"]

    def num(x, fmt):
        return "-" if math.isnan(x) else format(x, fmt)

    for v in result.views:
        lines.append(f"{v.name:<{w}}  {v.n_points:>6}  {num(v.rms_px, '.3f'):>6}  {num(v.heldout_rms_px, '.3f'):>11}  "
                     f"{num(v.tilt_deg, '.0f'):>8}  {v.finder or '-':<21}  "
                     + ("used" if v.used else f"rejected: {v.reason}"))
    return "\n".join(lines)


def resolve_board(spec: str, source):
    """The board of a ``--board`` spec; ``chessboard:auto:SQUARE_M`` counts the inner corners in the images.

    Parameters
    ----------
    spec : str
    source : ImageFiles or None
        The images to count in (``auto`` needs image files).

    Returns
    -------
    Chessboard or CharucoBoard
    """
    if not is_auto_spec(spec):
        return _board(spec)
    if not isinstance(source, ImageFiles):
        raise InputError(f"--board {spec}: auto needs IMAGE files (give COLSxROWS with --device)")
    square = spec.split(":")[2]
    n = find_pattern_size(image for _, image in source.frames())
    if n is None:
        raise InputError(f"--board {spec}: no chessboard of >= 3x3 inner corners found in any of "
                         f"{len(source.paths)} images")
    board = _board(f"chessboard:{n[0]}x{n[1]}:{square}")
    print(f"--board {spec}: found {n[0]}x{n[1]} inner corners ({n[0] + 1} x {n[1] + 1} squares); "
          f"using {board_spec(board)}")
    return board


def run_calibrate(args: argparse.Namespace) -> int:
    """``tdcr camera calibrate``: see :func:`add_camera_arguments`.

    Parameters
    ----------
    args : argparse.Namespace

    Returns
    -------
    int
        Exit code.
    """
    outs = calibration_outputs(args.out)
    if outs[0].suffix.lower() not in (".yaml", ".yml"):
        raise InputError(f"--out {args.out}: expected a .yaml file name")
    _refuse_overwrite(outs, args.force)
    if args.save_views and args.device is None:
        raise InputError("--save-views only applies to --device")
    if args.name is not None and not re.fullmatch(r"[\w.\-/]+", args.name):
        raise InputError(f"--name {args.name!r}: letters, digits and _ . - / only (a ROS camera name)")
    source = _source(args)
    board = resolve_board(args.board, source) if is_auto_spec(args.board) else _board(args.board)
    if args.save_views:
        Path(args.save_views).mkdir(parents=True, exist_ok=True)
    names, views, images = collect_views(source, board, live=args.device is not None, n_views=args.frames,
                                         save_dir=args.save_views, keep_images=args.refine_corners)
    if not any(isinstance(p, BoardPoints) for p, _ in views):
        where = f"--device {args.device}" if args.device is not None else f"{len(views)} images"
        raise InputError(f"no board {args.board} found in any view ({where})")
    cam, result = calibrate_views(views, names=names, flags=cv2.CALIB_FIX_K3 if args.fix_k3 else 0,
                                  images=images)
    print(_table(result))
    K = cam.camera_matrix
    held = "-" if math.isnan(result.heldout_rms_px) else f"{result.heldout_rms_px:.3f} px"
    print(f"calibrated from {result.n_used} of {len(result.views)} views: RMS {result.rms_px:.3f} px "
          f"(training), {held} held out (each view scored by a calibration on the other half); "
          f"fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} (+-{result.std_focal_px:.2f}) cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} "
          f"(+-{max(result.std_principal_px):.2f}) px; distortion {np.array2string(cam.dist_coeffs, precision=5)}")
    if result.n_used < 10:
        print(f"warning: only {result.n_used} views used; 10-20 in different poses are needed for a reliable model")
    used = [(p, v) for (p, _), v in zip(views, result.views) if v.used]
    cov = coverage([p.image_points for p, _ in used], result.image_size, [v.tilt_deg for _, v in used])
    print("coverage (ROS camera_calibration's bars; Tilt replaces Skew):")
    for line in cov.lines():
        print("  " + line)
    print(f"  image corners reached: {len(cov.corners_reached)} of 4; views tilted > 15 deg: {cov.n_tilted}")
    for w in cov.warnings():
        print(f"warning: {w}")
    if result.rms_px > 0.5:
        print(f"warning: reprojection RMS {result.rms_px:.2f} px is high (expect < 0.3 px): blur, a bent board, "
              "or the wrong --board")
    save_camera(cam, outs[0])
    save_camera_info(cam, outs[1], args.name or re.sub(r"[^\w.\-]", "_", outs[0].stem))

    def finite(v):
        return None if not math.isfinite(v) else float(v)

    report = {"board": board_spec(board), "image_width": cam.width, "image_height": cam.height,
              "rms_px": result.rms_px, "heldout_rms_px": finite(result.heldout_rms_px), "views_used": result.n_used,
              "coverage": {**cov.bars, "corners_reached": list(cov.corners_reached), "views_tilted": cov.n_tilted,
                           "warnings": cov.warnings()}, "std_focal_px": finite(result.std_focal_px),
              "std_principal_px": [finite(v) for v in result.std_principal_px],
              "camera_matrix": K.tolist(), "distortion_coefficients": cam.dist_coeffs.tolist(),
              "views": [{"name": v.name, "points": v.n_points, "rms_px": finite(v.rms_px),
                         "heldout_rms_px": finite(v.heldout_rms_px), "finder": v.finder,
                         "tilt_deg": finite(v.tilt_deg), "used": v.used, "reason": v.reason} for v in result.views]}
    outs[2].write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {outs[0]}, {outs[1]} and {outs[2]}")
    return 0


# --------------------------------------------------------------------- locate

def _same_file(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(a).resolve() == Path(b).resolve()


def _mean_image(source: FrameSource, n: int) -> tuple[str, np.ndarray]:
    acc, k = None, 0
    for _, image in source.frames():
        acc = image.astype(np.float64) if acc is None else acc + image
        k += 1
        if k >= n:
            break
    if acc is None:
        raise InputError("--device: no frame could be read")
    return f"mean of {k} frames", np.clip(np.rint(acc / k), 0, 255).astype(np.uint8)


def run_locate(args: argparse.Namespace) -> int:
    """``tdcr camera locate``: see :func:`add_camera_arguments`.

    Parameters
    ----------
    args : argparse.Namespace

    Returns
    -------
    int
        Exit code.
    """
    out = Path(args.out)
    if Path(args.camera).exists() and _same_file(args.camera, out):
        raise InputError(f"--out {out}: is the --camera input, which is never modified; choose another file")
    _refuse_overwrite([out], args.force)
    camera = load_camera(args.camera)
    board2base, file_board = load_board2base(args.board2base)
    if args.board is None and file_board is None:
        raise InputError(f"--board: not given and {args.board2base} has no board = \"...\"")
    board = _board(args.board if args.board is not None else file_board)
    if args.board is not None and file_board is not None and parse_board(file_board) != board:
        raise InputError(f"--board {args.board} differs from {args.board2base}'s board {file_board}")
    if args.device is not None:
        name, image = _mean_image(_source(args), args.frames)
    else:
        name, image = next(_source(args).frames())
    try:
        r = locate_camera(camera, image, board, board2base)
    except TrackingInputError as e:
        raise InputError(f"{args.image or '--device ' + str(args.device)}: {e}") from None
    located = camera.with_extrinsics(r.base2camera)
    c = camera_center(located)
    view = r.base2camera[2, :3]  # the optical axis in {B}
    print(f"{name}: {r.n_points} board points, reprojection RMS {r.rms_px:.3f} px; camera centre in the base frame "
          f"({c[0]:+.4f}, {c[1]:+.4f}, {c[2]:+.4f}) m, {np.linalg.norm(c):.3f} m from the base, looking along "
          f"({view[0]:+.3f}, {view[1]:+.3f}, {view[2]:+.3f})")
    if r.rms_px > 1.0:
        print(f"warning: reprojection RMS {r.rms_px:.2f} px is high: wrong camera file, board spec or a moved board")
    save_camera(located, out)
    print(f"wrote {out}")
    return 0


def add_camera(p: argparse.ArgumentParser):
    """``tdcr camera``'s options; returns its runner."""
    add_camera_arguments(p)
    return run_camera


COMMANDS = {"camera": ("calibrate a real camera from board images, and locate it on the robot (base2camera)", add_camera)}
