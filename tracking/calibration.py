"""Camera calibration from images of a real board: intrinsics, then the camera's place on the robot.

Sits before everything else in the data flow: a lab photographs a printed board
(:class:`~tdcr.tracking.camera.Chessboard` or :class:`CharucoBoard`) in 10-20
poses, :func:`calibrate_views` gives the :class:`~tdcr.tracking.camera.Camera`
intrinsics and distortion, and :func:`locate_camera` gives ``base2camera`` from
one image of a board fixed to the robot's base (``board2base`` from a small
TOML file, :func:`load_board2base`). The CLI (``tdcr camera``) is
:mod:`tdcr.control.cli.camera`; the file formats are
:func:`~tdcr.tracking.camera.save_camera` (OpenCV FileStorage) and
:func:`tdcr.tracking.camera_info.save_camera_info` (ROS
``camera_info`` YAML).

Board frames (SI, right-handed, z into the board, away from a viewer in front):

- chessboard ``chessboard:COLSxROWS:SQUARE``: COLS x ROWS *inner corners*
  (OpenCV's pattern size; the board has COLS+1 x ROWS+1 squares), origin at the
  first inner corner, x along a row of corners;
- ChArUco ``charuco:COLSxROWS:SQUARE:MARKER[:DICT]``: COLS x ROWS *squares*
  (OpenCV's ``CharucoBoard`` size; (COLS-1) x (ROWS-1) inner corners), origin
  at the board's outer corner next to square (0, 0), which is black; markers
  in the white squares, ids from 0 in row-major order (what
  ``cv2.aruco.CharucoBoard.generateImage`` prints).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
from tdcr.tracking.camera import FINDERS, Camera, Chessboard, chessboard_estimates, find_chessboard
from tdcr.tracking.exceptions import FileFormatError, InputError

__all__ = ["DEFAULT_DICTIONARY", "MIN_POINTS", "BoardPoints", "CharucoBoard", "IntrinsicsResult", "LocateResult",
           "REFINE_HALF", "REFINE_MIN_WIDTH", "ViewResult", "blend_estimates", "board_spec", "calibrate_views", "combine_estimates",
           "canonical_from_image", "image_from_canonical", "refine_view", "refine_views", "detect_points", "find_pattern_size", "heldout_errors",
           "is_auto_spec", "load_board2base", "locate_camera",
           "parse_board", "CalibrationReport", "calibrate_intrinsics"]

DEFAULT_DICTIONARY = "DICT_5X5_100"
#: fewest board points a view needs: 6 point pairs give 12 equations for a
#: pose's 6 unknowns, twice what the view costs the calibration
MIN_POINTS = 6


@dataclass(frozen=True)
class CharucoBoard:
    """A ChArUco board: a chessboard with ArUco markers in its white squares.

    Attributes
    ----------
    cols, rows : int
        Squares along the board's x and y (OpenCV's ``CharucoBoard`` size).
    square : float
        Side of a chessboard square (m).
    marker : float
        Side of a marker, black border included (m), < ``square``.
    dictionary : str
        Name of an OpenCV predefined dictionary, e.g. ``"DICT_5X5_100"``.
    """

    cols: int
    rows: int
    square: float
    marker: float
    dictionary: str = DEFAULT_DICTIONARY

    def __post_init__(self):
        if not (int(self.cols) >= 3 and int(self.rows) >= 3):
            raise InputError(f"a ChArUco board needs >= 3x3 squares, got {self.cols}x{self.rows}")
        if not 0 < self.marker < self.square:
            raise InputError(f"ChArUco marker side must be in (0, square = {self.square}) m, got {self.marker}")
        if not hasattr(cv2.aruco, self.dictionary) or not self.dictionary.startswith("DICT_"):
            raise InputError(f"unknown ArUco dictionary {self.dictionary!r} (expected e.g. {DEFAULT_DICTIONARY})")
        n_markers = (self.cols * self.rows) // 2
        if n_markers > self.cv_dictionary.bytesList.shape[0]:
            raise InputError(f"{self.cols}x{self.rows} squares need {n_markers} markers; {self.dictionary} has "
                             f"{self.cv_dictionary.bytesList.shape[0]}")

    @cached_property
    def cv_dictionary(self):
        """The ``cv2.aruco.Dictionary``."""
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    @cached_property
    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, self.cv_dictionary)

    @property
    def n_corners(self) -> int:
        """Inner chessboard corners, (cols - 1) (rows - 1)."""
        return (self.cols - 1) * (self.rows - 1)

    def object_points(self) -> np.ndarray:
        """Inner corners in the board frame, by ChArUco id, shape (n, 3) (m)."""
        return np.asarray(self.cv_board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def printed_quads(self) -> list[tuple[np.ndarray, bool]]:
        """The printed pattern as quads in the board plane, in painting order.

        Returns
        -------
        list of (ndarray (4, 2), bool)
            Corners (m, board x-y, around the quad) and whether the quad is
            ink (black); the first is the white sheet with a one-square margin.
        """
        s = self.square
        quads = [(_rect(-s, -s, (self.cols + 1) * s, (self.rows + 1) * s), False)]
        markers = np.asarray(self.cv_board.getObjPoints(), dtype=np.float64)[..., :2]  # (m, 4, 2): TL TR BR BL
        white = {(int(m[:, 0].mean() // s), int(m[:, 1].mean() // s)) for m in markers}
        quads += [(_rect(i * s, j * s, (i + 1) * s, (j + 1) * s), True)
                  for j in range(self.rows) for i in range(self.cols) if (i, j) not in white]
        bits = self.cv_dictionary.markerSize + 2  # one border cell each side
        for m, marker_id in zip(markers, np.asarray(self.cv_board.getIds()).ravel()):
            quads.append((m, True))
            cells = cv2.aruco.generateImageMarker(self.cv_dictionary, int(marker_id), bits, borderBits=1)
            ex, ey = (m[1] - m[0]) / bits, (m[3] - m[0]) / bits
            for r, c in zip(*np.nonzero(cells > 127)):
                o = m[0] + c * ex + r * ey
                quads.append((np.stack([o, o + ex, o + ex + ey, o + ey]), False))
        return quads


def _rect(x0, y0, x1, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


_SPEC_HELP = ("expected chessboard:COLSxROWS:SQUARE_M (inner corners) or "
              "charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT] (squares), e.g. chessboard:9x6:0.025")


def parse_board(spec: str) -> Chessboard | CharucoBoard:
    """A board from its command-line spec.

    Parameters
    ----------
    spec : str
        ``chessboard:COLSxROWS:SQUARE_M`` (COLS x ROWS inner corners, OpenCV's
        pattern size: ``chessboard:9x6:0.025`` is 10 x 7 squares of 25 mm) or
        ``charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT]`` (COLS x ROWS squares,
        ``DICT`` an OpenCV dictionary name, default ``DICT_5X5_100``).

    Returns
    -------
    Chessboard or CharucoBoard

    Raises
    ------
    InputError
        Naming the spec and what was expected.
    """
    parts = str(spec).strip().split(":")
    kind = parts[0].lower()
    n_num = {"chessboard": 3, "charuco": 4}.get(kind)
    if n_num is None or not (len(parts) == n_num or (kind == "charuco" and len(parts) == 5)):
        raise InputError(f"board spec {spec!r}: {_SPEC_HELP}")
    m = re.fullmatch(r"(\d+)[xX](\d+)", parts[1])
    if m is None:
        raise InputError(f"board spec {spec!r}: COLSxROWS must be two whole numbers like 9x6, got {parts[1]!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    try:
        sizes = [float(v) for v in parts[2:n_num]]
    except ValueError:
        raise InputError(f"board spec {spec!r}: sizes must be numbers in metres, got {parts[2:n_num]}") from None
    for v in sizes:
        if not (math.isfinite(v) and 0 < v <= 0.5):
            raise InputError(f"board spec {spec!r}: sizes are in metres (0 < size <= 0.5; 25 mm is 0.025), got {v}")
    if kind == "chessboard":
        if cols < 3 or rows < 3:
            raise InputError(f"board spec {spec!r}: a chessboard needs >= 3x3 inner corners, got {cols}x{rows}")
        return Chessboard(cols, rows, sizes[0])
    dictionary = parts[4].upper() if len(parts) == 5 else DEFAULT_DICTIONARY
    if not dictionary.startswith("DICT_"):
        dictionary = "DICT_" + dictionary
    try:
        return CharucoBoard(cols, rows, sizes[0], sizes[1], dictionary)
    except InputError as e:
        raise InputError(f"board spec {spec!r}: {e}") from None


def board_spec(board: Chessboard | CharucoBoard) -> str:
    """The spec string :func:`parse_board` reads back to ``board``.

    Parameters
    ----------
    board : Chessboard or CharucoBoard

    Returns
    -------
    str
    """
    if isinstance(board, CharucoBoard):
        return f"charuco:{board.cols}x{board.rows}:{board.square!r}:{board.marker!r}:{board.dictionary}"
    return f"chessboard:{board.cols}x{board.rows}:{board.square!r}"


def is_auto_spec(spec: str) -> bool:
    """Whether a board spec is ``chessboard:auto:SQUARE_M`` (inner-corner count to be found).

    Parameters
    ----------
    spec : str
    """
    parts = str(spec).strip().split(":")
    return len(parts) == 3 and parts[0].lower() == "chessboard" and parts[1].lower() == "auto"


def find_pattern_size(images) -> tuple[int, int] | None:
    """A chessboard's inner-corner count (COLS, ROWS) from images of it.

    findChessboardCornersSBWithMeta with CALIB_CB_LARGER on a 3x3 pattern
    returns the whole grid it can follow; over several views the count seen
    most often wins, the larger on a tie (a finger over an edge cuts a row,
    never adds one). COLS is the longer side, as OpenCV's samples write it.

    Parameters
    ----------
    images : iterable of ndarray (h, w[, 3])

    Returns
    -------
    (int, int) or None
        None when no view shows a grid of at least 3x3 inner corners.
    """
    counts: dict[tuple[int, int], int] = {}
    flags = cv2.CALIB_CB_LARGER | cv2.CALIB_CB_NORMALIZE_IMAGE
    for image in images:
        g = _gray(image)
        ok, _, meta = cv2.findChessboardCornersSBWithMeta(g, (3, 3), flags)
        if not ok:
            ok, _, meta = cv2.findChessboardCornersSBWithMeta(g, (3, 3), flags | cv2.CALIB_CB_EXHAUSTIVE)
        if ok and meta is not None:
            r, c = np.asarray(meta).shape[:2]
            key = (max(r, c), min(r, c))
            counts[key] = counts.get(key, 0) + 1
    if not counts:
        return None
    return max(counts, key=lambda k: (counts[k], k[0] * k[1]))


# ------------------------------------------------------------- detection

@dataclass(frozen=True)
class BoardPoints:
    """Board points found in one image.

    Attributes
    ----------
    object_points : ndarray, shape (n, 3)
        In the board frame (m).
    image_points : ndarray, shape (n, 2)
        Pixels (px).
    of : int
        Points the whole board has.
    finder : str
        Which detector found them (:data:`~tdcr.tracking.camera.FINDERS`, or ``"CharucoDetector"``).
    sector_points : ndarray, shape (n, 2), or None
        A second estimate of the same points (the SB finder's own, see
        :func:`~tdcr.tracking.camera.chessboard_estimates`), which
        :func:`blend_estimates` weighs against ``image_points``.
    """

    object_points: np.ndarray
    image_points: np.ndarray
    of: int
    finder: str = ""
    sector_points: np.ndarray | None = None


def _gray(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2:
        raise InputError(f"image must be (h, w) or (h, w, 3), got {image.shape}")
    return image


def _markers_painted_out(gray: np.ndarray, marker_corners) -> np.ndarray:
    """A copy of the image with each detected marker filled with its square's white level.

    The quad is grown by 2.5 px (the blurred edge) about its centre; the
    white level is the 90th percentile in the quad grown to twice its size
    (its white square and beyond).
    """
    out = gray.copy()
    for quad in marker_corners:
        q = np.asarray(quad, np.float64).reshape(4, 2)
        centre = q.mean(axis=0)
        r = np.linalg.norm(q - centre, axis=1).mean()
        grown = centre + (q - centre) * (1 + 2.5 / max(r, 1e-9))
        x0, y0 = np.maximum(np.floor(centre - 2 * r), 0).astype(int)
        x1, y1 = np.minimum(np.ceil(centre + 2 * r), gray.shape[::-1]).astype(int)
        white = float(np.percentile(gray[y0:y1, x0:x1], 90)) if x1 > x0 and y1 > y0 else 255.0
        cv2.fillConvexPoly(out, np.rint(grown * 16).astype(np.int32), round(white), cv2.LINE_8, 4)
    return out


def detect_points(image, board: Chessboard | CharucoBoard, sector: bool = False) -> BoardPoints | str:
    """Find the board's points in an image.

    Chessboards: :func:`~tdcr.tracking.camera.find_chessboard`'s cascade
    (all corners or none). ChArUco: ``cv2.aruco.CharucoDetector`` (any subset of the corners,
    each identified by its markers), then ``cornerSubPix``.

    Parameters
    ----------
    image : ndarray, shape (h, w) or (h, w, 3)
    board : Chessboard or CharucoBoard
    sector : bool
        Chessboards: also the SB finder's own estimate of the corners
        (``sector_points``, :func:`~tdcr.tracking.camera.chessboard_estimates`),
        for a calibration to blend in; it costs a second search of the view.

    Returns
    -------
    BoardPoints, or str
        The reason when the view cannot be used: ``"no board found"`` or
        ``"too few corners (k of n)"`` (fewer than :data:`MIN_POINTS`, or all on one line). A chessboard's
        reason names the finders tried.
    """
    gray = _gray(image)
    if isinstance(board, Chessboard):
        if sector:
            c, c_sector, finder = chessboard_estimates(gray, board)
        else:
            (c, finder), c_sector = find_chessboard(gray, board), None
        if c is None:
            return f"no board found (no {board.cols}x{board.rows} inner corners by SB, SB exhaustive, classic, " \
                "nor after CLAHE)"
        return BoardPoints(board.object_points(), c, board.cols * board.rows, finder, c_sector)
    corners, ids, marker_corners, marker_ids = cv2.aruco.CharucoDetector(board.cv_board).detectBoard(gray)
    n = 0 if ids is None else len(ids)
    if n == 0:
        return "no board found" if marker_ids is None or len(marker_ids) == 0 else "too few corners (0 of " \
            f"{board.n_corners})"
    if n < MIN_POINTS or board.cv_board.checkCharucoCornersCollinear(ids):
        return f"too few corners ({n} of {board.n_corners}{', on one line' if n >= MIN_POINTS else ''})"
    c = np.asarray(corners, np.float32).reshape(-1, 1, 2)
    gaps = np.linalg.norm(c[:, None, 0] - c[None, :, 0], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    spacing = float(np.median(gaps.min(axis=1)))  # px per square, foreshortened
    # saddle-point refinement as for chessboards, on a copy with the markers
    # painted white, so that the window can be as large: a window kept in
    # the white margin beside the markers scattered 0.04-0.07 px, twice a
    # chessboard's (taking in the markers' borders: 2-3x worse again)
    half = int(np.clip(round(0.25 * spacing), 3, 11))
    corners = cv2.cornerSubPix(_markers_painted_out(gray, marker_corners), c, (half, half), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
    ids = np.asarray(ids).ravel()
    return BoardPoints(board.object_points()[ids], np.asarray(corners, np.float64).reshape(-1, 2), board.n_corners,
                       "CharucoDetector")


# ----------------------------------------------------------- intrinsics

@dataclass(frozen=True)
class ViewResult:
    """One view of an intrinsic calibration.

    Attributes
    ----------
    name : str
        File name or frame label.
    n_points : int
        Board points found (0 when none).
    rms_px : float
        RMS reprojection error under the final calibration (px); NaN when the board was not found.
    used : bool
        Whether the final calibration used this view.
    reason : str
        Why it was rejected (empty when used).
    heldout_rms_px : float
        RMS reprojection error of its points under a calibration that did not see it, its pose solved with
        those intrinsics (px); NaN when not scored.
    finder : str
        Which detector found the board (empty when none).
    tilt_deg : float
        Angle between the board's normal and the optical axis (deg); NaN when the board was not found.
    """

    name: str
    n_points: int
    rms_px: float
    used: bool
    reason: str = ""
    heldout_rms_px: float = float("nan")
    finder: str = ""
    tilt_deg: float = float("nan")


@dataclass(frozen=True)
class IntrinsicsResult:
    """What :func:`calibrate_views` did.

    Attributes
    ----------
    rms_px : float
        RMS reprojection error over all points of the views used (px).
    views : tuple of ViewResult
        In input order.
    image_size : tuple of int
        (width, height) (px).
    std_focal_px : float
        One-sigma uncertainty of fx from OpenCV's covariance estimate (px).
    std_principal_px : tuple of float
        One-sigma uncertainty of (cx, cy) (px).
    heldout_rms_px : float
        RMS reprojection error over the views used, each scored by a calibration that did not see it
        (``heldout_folds``-fold split, :func:`calibrate_views`); NaN with too few views to split.
    """

    rms_px: float
    views: tuple[ViewResult, ...]
    image_size: tuple[int, int]
    std_focal_px: float = float("nan")
    std_principal_px: tuple[float, float] = (float("nan"), float("nan"))
    heldout_rms_px: float = float("nan")

    @property
    def n_used(self) -> int:
        """Views the final calibration used."""
        return sum(v.used for v in self.views)


def _view_rms(obj, img, rvec, tvec, K, d) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, d)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))


def _solve(points: list[BoardPoints], size, flags):
    """cv2.calibrateCameraExtended on the views: K, d, each view's rvec and tvec, the intrinsics' std."""
    obj = [p.object_points.astype(np.float32) for p in points]
    img = [p.image_points.astype(np.float32) for p in points]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    _, K, d, rv, tv, std_in, _, _ = cv2.calibrateCameraExtended(obj, img, size, None, None, flags=flags,
                                                                 criteria=crit)
    return K, d, rv, tv, std_in


def _calibrate(points: list[BoardPoints], size, flags):
    K, d, rv, tv, std_in = _solve(points, size, flags)
    obj = [p.object_points.astype(np.float32) for p in points]
    img = [p.image_points.astype(np.float32) for p in points]
    errs = [_view_rms(o, i, r, t, K, d) for o, i, r, t in zip(obj, img, rv, tv)]
    tilts = [math.degrees(math.acos(min(1.0, abs(float(cv2.Rodrigues(r)[0][2, 2]))))) for r in rv]
    return K, np.asarray(d, np.float64).reshape(-1), errs, np.asarray(std_in, np.float64).reshape(-1), tilts


def _pose_rms(pts: BoardPoints, K, d) -> float:
    """A view's reprojection RMS with its pose solved under given intrinsics (IPPE, then LM)."""
    ok, rv, tv = cv2.solvePnP(pts.object_points, pts.image_points, K, d, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return float("nan")
    rv, tv = cv2.solvePnPRefineLM(pts.object_points, pts.image_points, K, d, rv, tv)
    return _view_rms(pts.object_points, pts.image_points, rv, tv, K, d)


def heldout_errors(points, size, flags: int = 0, folds: int = 2, min_views: int = 3) -> np.ndarray:
    """Each view's reprojection RMS under a calibration that did not see it.

    View k goes to fold ``k % folds``; each fold is scored by a calibration
    on the other folds' views: the view's pose is solved with those
    intrinsics (solvePnP) and its points reprojected.

    Parameters
    ----------
    points : sequence of BoardPoints
    size : (int, int)
        Image (width, height) (px).
    flags : int
        ``cv2.calibrateCamera`` flags.
    folds : int
        Number of folds (>= 2).
    min_views : int
        Fewest views a fold's calibration needs.

    Returns
    -------
    ndarray, shape (len(points),)
        Held-out RMS per view (px); all NaN when a fold's calibration would have fewer than ``min_views`` views.
    """
    points = list(points)
    out = np.full(len(points), np.nan)
    if len(points) - -(-len(points) // folds) < min_views:
        return out
    for f in range(folds):
        train = [p for k, p in enumerate(points) if k % folds != f]
        K, d, *_ = _calibrate(train, size, flags)
        for k in range(f, len(points), folds):
            out[k] = _pose_rms(points[k], K, d)
    return out


def _pooled_rms(errs, n) -> float:
    errs, n = np.asarray(errs, np.float64), np.asarray(n, np.float64)
    return float(np.sqrt(np.sum(n * np.square(errs)) / n.sum()))


def blend_estimates(points, size, flags: int = 0, min_views: int = 3) -> tuple[list, float]:
    """Each view's points as the inverse-variance weighted mean of its two estimates.

    Where views carry a second estimate (``sector_points``: the SB finder's
    own corners beside cornerSubPix's saddle points), each estimate's scatter
    is measured by calibrating on it alone (its RMS reprojection error r over
    the views that have both), and each point becomes
    ``w * saddle + (1 - w) * sector`` with ``w = r_sector^2 / (r_sector^2 +
    r_saddle^2)``: the two estimators err in different ways (the saddle point
    of a small window against SB's fit of the whole grid), so the weighted
    mean scatters less than either, and the weight follows the camera (a
    sharp render where SB's corners scatter three times more gets w near
    0.9, a real photograph about 0.65).

    Parameters
    ----------
    points : sequence of BoardPoints
    size : (int, int)
        Image (width, height) (px).
    flags : int
        ``cv2.calibrateCamera`` flags of the scatter measurement.
    min_views : int
        Fewest views with both estimates for a blend; with fewer, the points are returned as they are.

    Returns
    -------
    points : list of BoardPoints
        Blended where both estimates exist (``sector_points`` then None), the others unchanged.
    weight : float
        w, the saddle points' share; NaN when nothing was blended.
    """
    points = list(points)
    both = [i for i, p in enumerate(points) if p.sector_points is not None]
    if len(both) < min_views:
        return points, float("nan")
    r = []
    for attr in ("image_points", "sector_points"):
        views = [BoardPoints(points[i].object_points, getattr(points[i], attr), points[i].of) for i in both]
        _, _, errs, _, _ = _calibrate(views, size, flags)
        r.append(_pooled_rms(errs, [len(v.image_points) for v in views]))
    w = r[1] ** 2 / (r[0] ** 2 + r[1] ** 2)
    for i in both:
        p = points[i]
        points[i] = BoardPoints(p.object_points, w * p.image_points + (1.0 - w) * p.sector_points, p.of, p.finder)
    return points, float(w)


# ------------------------------------------- refinement of control points

#: half-window of the saddle fit in the canonical image, as a fraction of a square: it must stay inside the
#: printed squares around the outer corners (a board cut half a square beyond them is common)
REFINE_HALF = 0.3
#: least width s of the saddle fit's edges (canonical px, >= the image's): an edge sharper than a pixel
#: (a render without optical blur) reaches the canonical image as the pixel's footprint through the bicubic
#: kernel, which the erf model cannot resolve below about a pixel; left free, s collapses, the residual
#: stops depending on the corner's place within a pixel, the fit stays where the calibration predicted
#: the corner, and the calibration rounds walk instead of settling. Blurred views fit s of 1.2-1.5 px
#: (10th percentile to median), so the floor leaves them as they were.
REFINE_MIN_WIDTH = 1.0
#: canonical scale limits (px per square)
_CANON_MIN_PX, _CANON_MAX_PX = 12, 64
_TWO_BY_SQRT_PI = 2.0 / math.sqrt(math.pi)


def _grid_square(object_points: np.ndarray) -> float:
    """The square of a board's corner grid (m): the smallest distance between two of its points."""
    xy = np.asarray(object_points, np.float64)[:, :2]
    gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    return float(gaps.min())


def image_from_canonical(uv, origin, square, px_per_square, K, d, rvec, tvec) -> np.ndarray:
    """Image pixels of canonical board-image pixels (the board plane seen fronto-parallel).

    The canonical image of a view shows the board plane at ``px_per_square``
    pixels per square, board point ``origin`` at canonical pixel (0, 0), x and
    y along the board's: canonical ``(u, v)`` is the board point
    ``origin + (u, v) * square / px_per_square`` (z = 0), seen through the
    view's pose and the camera's intrinsics and distortion.

    Parameters
    ----------
    uv : array_like, shape (..., 2)
        Canonical pixels.
    origin : array_like, shape (2,)
        Board point (m) at canonical (0, 0).
    square : float
        Side of a square (m).
    px_per_square : float
        Canonical scale.
    K, d : ndarray
        Camera matrix (3, 3) and distortion coefficients (OpenCV's order).
    rvec, tvec : array_like, shape (3,)
        The view's board2camera (Rodrigues vector, m).

    Returns
    -------
    ndarray, shape (..., 2)
        Image pixels (px).
    """
    uv = np.asarray(uv, np.float64)
    xy = np.asarray(origin, np.float64) + uv.reshape(-1, 2) * (square / px_per_square)
    obj = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1).reshape(-1, 1, 3)
    img, _ = cv2.projectPoints(obj, np.asarray(rvec, np.float64), np.asarray(tvec, np.float64), K, d)
    return img.reshape(uv.shape)


def canonical_from_image(uv, origin, square, px_per_square, K, d, rvec, tvec) -> np.ndarray:
    """The inverse of :func:`image_from_canonical`: canonical pixels of image pixels.

    Each pixel is undistorted to its ray (``cv2.undistortPoints`` iterated
    to 1e-12) and the ray met with the board plane.

    Parameters
    ----------
    uv : array_like, shape (..., 2)
        Image pixels (px).
    origin, square, px_per_square, K, d, rvec, tvec
        As :func:`image_from_canonical`.

    Returns
    -------
    ndarray, shape (..., 2)
        Canonical pixels.
    """
    uv = np.asarray(uv, np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, d, criteria=crit).reshape(-1, 2)
    R = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
    t = np.asarray(tvec, np.float64).reshape(3)
    # board point P = [x, y, 0]: R[:, :2] @ [x, y] + t = lambda * [xn, yn, 1], three equations in x, y, lambda
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    A = np.stack([np.broadcast_to(R[:, 0], rays.shape), np.broadcast_to(R[:, 1], rays.shape), -rays], axis=-1)
    sol = np.linalg.solve(A, np.broadcast_to(-t, rays.shape)[..., None])[..., 0]
    return ((sol[:, :2] - np.asarray(origin, np.float64)) * (px_per_square / square)).reshape(uv.shape)


def _saddle_fit(patches, X, Y, sigma0: float, iters: int = 8, s_min: float = 0.3):
    """Least-squares fit of an ideal blurred right-angled saddle to each patch, about the patch's centre.

    Model, per patch (canonical pixel offsets X, Y from the patch centre)::

        I = (b0 + b1 X + b2 Y) + (a0 + a1 X + a2 Y) erf((X - x0) / s) erf((Y - y0) / s)

    the printed corner blurred by a Gaussian of width s, under an
    illumination and a contrast that vary linearly across the window (a
    spotlight, vignetting, a shadow's edge: without them a brightness
    gradient pulls the corner sideways). The six coefficients are linear
    and projected out (variable projection); (x0, y0, s) by damped
    Gauss-Newton.

    Parameters
    ----------
    patches : ndarray, shape (n, m)
        Intensities at the offsets.
    X, Y : ndarray, shape (m,)
        Offsets (canonical px).
    sigma0 : float
        Starting blur (canonical px), >= ``s_min``.
    iters : int
    s_min : float
        Least edge width s (canonical px, :data:`REFINE_MIN_WIDTH`).

    Returns
    -------
    xy : ndarray, shape (n, 2)
        (x0, y0), the corner's offset from the patch centre.
    ok : ndarray of bool, shape (n,)
        The fit converged to a corner inside half the window.
    """
    from scipy.special import erf
    n = len(patches)
    half = float(np.abs(X).max())
    base = np.stack([np.ones_like(X), X, Y])  # (3, m)
    x0, y0, s = np.zeros(n), np.zeros(n), np.full(n, float(sigma0))
    lam = np.full(n, 1e-3)
    eye6 = 1e-9 * np.eye(6)

    def linear(x0, y0, s, I):
        u = (X - x0[:, None]) / s[:, None]
        v = (Y - y0[:, None]) / s[:, None]
        ex, ey = erf(u), erf(v)
        L = np.concatenate([np.broadcast_to(base, (len(I), 3, X.size)), (ex * ey)[:, None] * base], axis=1)  # (k, 6, m)
        LL = L @ L.transpose(0, 2, 1) + eye6
        coef = np.linalg.solve(LL, L @ I[..., None])[..., 0]
        res = (coef[:, None, :] @ L)[:, 0] - I
        return u, v, ex, ey, L, LL, coef, res

    active = np.arange(n)  # corners whose last step moved them by more than 1e-4 canonical px
    for _ in range(iters):
        k = active
        I = patches[k]
        u, v, ex, ey, L, LL, coef, res = linear(x0[k], y0[k], s[k], I)
        sk = s[k][:, None]
        a = coef[:, 3:4] + coef[:, 4:5] * X + coef[:, 5:6] * Y
        gx = -_TWO_BY_SQRT_PI * np.exp(-u * u) / sk  # d erf(u) / d x0
        gy = -_TWO_BY_SQRT_PI * np.exp(-v * v) / sk
        J = np.stack([a * gx * ey, a * ex * gy, a * (gx * u * ey + ex * gy * v)], axis=1)  # (k, 3, m)
        # Kaufman's variable projection: the Jacobian with its part in the span of the linear terms removed
        P = np.linalg.solve(LL, L @ J.transpose(0, 2, 1))  # (k, 6, 3)
        Jp = J - P.transpose(0, 2, 1) @ L
        JtJ = Jp @ Jp.transpose(0, 2, 1)
        g = (Jp @ res[..., None])[..., 0]
        damp = lam[k][:, None, None] * (np.diagonal(JtJ, axis1=1, axis2=2)[:, :, None] * np.eye(3) + 1e-12 * np.eye(3))
        step = -np.linalg.solve(JtJ + damp, g[..., None])[..., 0]
        trial = (x0[k] + step[:, 0], y0[k] + step[:, 1], np.clip(s[k] + step[:, 2], s_min, half))
        t_res = linear(*trial, I)[-1]
        better = np.sum(t_res * t_res, axis=1) < np.sum(res * res, axis=1)
        x0[k], y0[k], s[k] = (np.where(better, new, old) for new, old in zip(trial, (x0[k], y0[k], s[k])))
        lam[k] = np.where(better, lam[k] * 0.3, lam[k] * 10.0)
        active = k[np.abs(step[:, :2]).max(axis=1) >= 1e-4]
        if not len(active):
            break
    ok = (np.abs(x0) < half / 2) & (np.abs(y0) < half / 2) & np.isfinite(x0) & np.isfinite(y0)
    return np.stack([x0, y0], axis=1), ok


def refine_view(image, points: BoardPoints, K, d, rvec, tvec, half_square: float = REFINE_HALF) -> BoardPoints:
    """One view's corners localised again in its canonical (fronto-parallel) board image.

    Iterative refinement of control points (Datta, Kim and Kanade,
    "Accurate camera calibration using iterative refinement of control
    points", ICCV Workshops 2009): under the current intrinsics and the
    view's pose the image is resampled (bicubic) onto the board plane
    (:func:`image_from_canonical`), where every corner is an ideal
    right-angled saddle of known size whatever the perspective and the lens
    did to it; a saddle model is fitted there around each corner's
    predicted place (:func:`_saddle_fit`: the whole window of +- ``half_square``
    square, not only the gradients near the corner), and the fitted corner
    is mapped back to the image through the same projection. The
    canonical scale is the view's largest square in the image (px per
    square, 12 to 64), so that the image is never undersampled.

    Parameters
    ----------
    image : ndarray, shape (h, w) or (h, w, 3)
    points : BoardPoints
        The view's chessboard corners (their object points give the grid).
    K, d : ndarray
        Camera matrix and distortion coefficients of the current calibration.
    rvec, tvec : array_like, shape (3,)
        The view's board2camera under that calibration.
    half_square : float
        Half-window of the fit (squares).

    Returns
    -------
    BoardPoints
        Same points, refined image positions; a corner whose window leaves
        the image, or whose fit does not converge, keeps its position.
        ``sector_points`` are kept.
    """
    gray = _gray(image).astype(np.float32)
    h_img, w_img = gray.shape
    obj = np.asarray(points.object_points, np.float64)
    square = _grid_square(obj)
    spacing = float(np.max(np.linalg.norm(points.image_points[:, None] - points.image_points[None], axis=-1)
                           [np.isclose(np.linalg.norm(obj[:, None, :2] - obj[None, :, :2], axis=-1), square)]))
    p = int(np.clip(math.ceil(spacing), _CANON_MIN_PX, _CANON_MAX_PX))
    half = max(2, int(round(half_square * p)))
    origin = obj[:, :2].min(axis=0)
    centres = (obj[:, :2] - origin) * (p / square)  # exact grid positions, whole canonical pixels
    r = np.arange(-half, half + 1, dtype=np.float64)
    Yo, Xo = (a.ravel() for a in np.meshgrid(r, r, indexing="ij"))
    canon = centres[:, None, :] + np.stack([Xo, Yo], axis=-1)[None]  # (n, m, 2)
    where = image_from_canonical(canon, origin, square, p, K, d, rvec, tvec).astype(np.float32)
    inside = ((where[..., 0] >= 0) & (where[..., 0] <= w_img - 1) & (where[..., 1] >= 0)
              & (where[..., 1] <= h_img - 1)).all(axis=1)
    patches = cv2.remap(gray, where[..., 0], where[..., 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    xy, ok = _saddle_fit(patches.astype(np.float64), Xo, Yo, sigma0=max(1.0, 0.04 * p, REFINE_MIN_WIDTH),
                         s_min=REFINE_MIN_WIDTH)
    ok &= inside
    new = image_from_canonical(centres + xy, origin, square, p, K, d, rvec, tvec)
    img = np.where(ok[:, None], new, points.image_points)
    return BoardPoints(points.object_points, img, points.of, points.finder, points.sector_points)


def refine_views(images, points, size, flags: int = 0, rounds: int = 4, tol_px: float = 0.01):
    """Iterative refinement of control points over a calibration's views (:func:`refine_view`).

    Calibrate; localise every view's corners again in its canonical image
    under that calibration; calibrate again; until no intrinsic (fx, fy, cx,
    cy) moves by more than ``tol_px`` or after ``rounds`` localisations.
    Each round localises afresh from the
    canonical grid, so the corners are those of the final calibration's
    warp, not an accumulation.

    Parameters
    ----------
    images : sequence of ndarray or None
        One image per entry of ``points``; None: the view takes part in the
        calibrations unrefined (a ChArUco view, whose markers would enter the window).
    points : sequence of BoardPoints
        Chessboard corners.
    size : (int, int)
        Image (width, height) (px).
    flags : int
        ``cv2.calibrateCamera`` flags.
    rounds : int
        Most localisations.
    tol_px : float
        Convergence threshold on the intrinsics (px).

    Returns
    -------
    list of BoardPoints
    """
    start = list(points)
    K, d, rv, tv, _ = _solve(start, size, flags)
    out = start
    for _ in range(rounds):
        out = [p if im is None else refine_view(im, p, K, d, r, t) for im, p, r, t in zip(images, start, rv, tv)]
        K_new, d, rv, tv, _ = _solve(out, size, flags)
        moved = float(np.abs(K_new - K).max())
        K = K_new
        if moved < tol_px:
            break
    return out


def combine_estimates(points, size, flags: int = 0, min_views: int = 3, images=None) -> tuple[list, bool]:
    """A calibration's final corners: the two estimates blended, refined in the canonical images, blended again.

    :func:`blend_estimates` on the views given; then, with the images, the
    chessboard views' corners are localised again (:func:`refine_views`,
    starting from the blended corners' calibration) and blended again with
    SB's estimate, the weight measured anew (the refined corners scatter less).

    Parameters
    ----------
    points : sequence of BoardPoints
        The views a calibration keeps.
    size : (int, int)
        Image (width, height) (px).
    flags : int
        ``cv2.calibrateCamera`` flags.
    min_views : int
        Fewest views for a blend.
    images : sequence of ndarray or None, optional
        One per view (None entries: not refined; ChArUco views never are).

    Returns
    -------
    points : list of BoardPoints
    changed : bool
        Whether any view's corners differ from those given.
    """
    kept = list(points)
    blended, w = blend_estimates(kept, size, flags, min_views)
    changed = bool(np.isfinite(w))
    if images is None:
        return blended, changed
    chess = [im if im is not None and p.finder in FINDERS else None for im, p in zip(images, kept)]
    if all(im is None for im in chess) or len(kept) < min_views:
        return blended, changed
    # SB's estimate carried through the refinement for the second blend
    start = [BoardPoints(b.object_points, b.image_points, b.of, b.finder, k.sector_points) for b, k in zip(blended, kept)]
    return blend_estimates(refine_views(chess, start, size, flags), size, flags, min_views)[0], True


def calibrate_views(views, *, names=None, reject_factor: float = 3.0, reject_min_px: float = 0.5,
                    flags: int = 0, min_views: int = 3, heldout_folds: int = 2,
                    images=None) -> tuple[Camera, IntrinsicsResult]:
    """Intrinsics and distortion from the board points of several views.

    Calibrates (``cv2.calibrateCamera``, OpenCV's 5-coefficient plumb-bob
    model unless ``flags`` say otherwise) on every usable view; while the
    worst view's RMS reprojection error exceeds
    ``max(reject_factor * median, reject_min_px)`` (a moved board, a wrong
    detection, a frame through another lens), rejects it and calibrates again.
    Views kept whose points carry a second estimate (``sector_points``) are
    then blended (:func:`blend_estimates`); given the images, the kept
    chessboard views' corners are then localised again in each view's
    canonical board image (:func:`refine_views`, iterated with the
    calibration) and blended again (:func:`combine_estimates`); then
    calibrated again.
    The views kept are then scored held out (:func:`heldout_errors`): the
    training RMS says how well the model fits the views it saw, the held-out
    RMS how well it predicts a view it did not see, the figure to judge a
    calibration by.

    Parameters
    ----------
    views : sequence of (BoardPoints or str, (width, height))
        Per view, :func:`detect_points`' result and the image size (px).
    names : sequence of str, optional
        View names for the report (default ``view0``, ``view1``, ...).
    reject_factor, reject_min_px : float
        Outlier threshold, see above.
    flags : int
        ``cv2.calibrateCamera`` flags (e.g. ``cv2.CALIB_FIX_K3``).
    min_views : int
        Fewest usable views.
    heldout_folds : int
        Folds of the held-out score (0: none). The views' corners are those
        refined under the calibration on all views kept.
    images : sequence of ndarray or None, optional
        The views' images, in the order of ``views`` (None entries allowed):
        refines the chessboard corners (see above). Without them the
        corners are used as detected.

    Returns
    -------
    camera : Camera
        Without extrinsics.
    result : IntrinsicsResult

    Raises
    ------
    InputError
        Fewer than ``min_views`` views have the board.
    """
    views = list(views)
    names = [f"view{i}" for i in range(len(views))] if names is None else [str(n) for n in names]
    if len(names) != len(views):
        raise InputError(f"{len(names)} names for {len(views)} views")
    sizes = [tuple(int(v) for v in s) for _, s in views if not isinstance(_, str)]
    size = sizes[0] if sizes else None
    reasons = {}
    for i, (pts, s) in enumerate(views):
        if isinstance(pts, str):
            reasons[i] = pts
        elif tuple(s) != size:
            reasons[i] = f"image size {s[0]}x{s[1]}, the others are {size[0]}x{size[1]}"
    good = [i for i in range(len(views)) if i not in reasons]
    if len(good) < min_views:
        raise InputError(f"the board was found in {len(good)} of {len(views)} views; calibration needs >= "
                         f"{min_views}" + (f" (first problem: {names[min(reasons)]}: {reasons[min(reasons)]})"
                                           if reasons else ""))
    # drop the worst view while it is an outlier: one bad view inflates every
    # other view's error, so rejecting all above the limit at once also threw
    # out good views (measured: a view at 0.03 px in the end, 0.99 px before)
    outliers = []
    while True:
        K, d, errs, std, tilts = _calibrate([views[i][0] for i in good], size, flags)
        limit = max(reject_factor * float(np.median(errs)), reject_min_px)
        worst = int(np.argmax(errs))
        if errs[worst] <= limit or len(good) - 1 < min_views:
            break
        outliers.append(good.pop(worst))
    # chessboard views carrying SB's own corners beside the saddle points: blended, weighed by the
    # scatter of each on the views kept (an outlier view would inflate both and pull w toward 0.5)
    if images is not None:
        images = list(images)
        if len(images) != len(views):
            raise InputError(f"{len(images)} images for {len(views)} views")
    blended, changed = combine_estimates([views[i][0] for i in good], size, flags, min_views,
                                         None if images is None else [images[i] for i in good])
    if changed:
        views = list(views)
        for i, pts in zip(good, blended):
            views[i] = (pts, views[i][1])
        K, d, errs, std, tilts = _calibrate([views[i][0] for i in good], size, flags)
    held = (heldout_errors([views[i][0] for i in good], size, flags, heldout_folds, min_views)
            if heldout_folds >= 2 else np.full(len(good), np.nan))
    results = []
    for i, (pts, _) in enumerate(views):
        if isinstance(pts, str):
            results.append(ViewResult(names[i], 0, float("nan"), False, reasons[i]))
            continue
        if i in good:
            e, h, tilt = errs[good.index(i)], float(held[good.index(i)]), tilts[good.index(i)]
        else:  # its error under the final model, for the report
            e, h, tilt = _pose_rms(pts, K, d), float("nan"), float("nan")
            if i in outliers:
                reasons[i] = f"outlier reprojection ({e:.2f} px > {limit:.2f} px)"
        results.append(ViewResult(names[i], len(pts.image_points), e, i in good, reasons.get(i, ""), h,
                                  pts.finder, tilt))
    n = np.array([len(views[i][0].image_points) for i in good])
    rms = _pooled_rms(errs, n)
    held_rms = _pooled_rms(held, n) if np.all(np.isfinite(held)) else float("nan")
    return (Camera(K, d, size[0], size[1]),
            IntrinsicsResult(rms, tuple(results), size, float(std[0]), (float(std[2]), float(std[3])), held_rms))


# ------------------------------------------------------------ extrinsics

@dataclass(frozen=True)
class LocateResult:
    """What :func:`locate_camera` found.

    Attributes
    ----------
    base2camera : ndarray, shape (4, 4)
    board2camera : ndarray, shape (4, 4)
    rms_px : float
        RMS reprojection error of the board points (px).
    n_points : int
        Board points used.
    """

    base2camera: np.ndarray
    board2camera: np.ndarray
    rms_px: float
    n_points: int


def locate_camera(camera: Camera, image, board: Chessboard | CharucoBoard, board2base) -> LocateResult:
    """``base2camera`` from one image of a board fixed to the robot's base.

    solvePnP with IPPE (exact for planar targets, no initial guess), then
    Levenberg-Marquardt refinement of the reprojection error;
    ``base2camera = board2camera @ inv(board2base)``. A chessboard looks the
    same turned by 180 degrees, so it must be seen upright (its x axis toward
    the image's right); a ChArUco board's markers say which corner is which.

    Parameters
    ----------
    camera : Camera
        Intrinsics (its extrinsics are ignored).
    image : ndarray, shape (h, w) or (h, w, 3)
        The camera's size.
    board : Chessboard or CharucoBoard
    board2base : array_like, shape (4, 4)
        Maps points in the board frame to {B} (m).

    Returns
    -------
    LocateResult

    Raises
    ------
    InputError
        Wrong image size, or the board not found (with the reason).
    """
    h, w = np.asarray(image).shape[:2]
    if (w, h) != camera.size:
        raise InputError(f"image is {w}x{h} px, the camera was calibrated at {camera.width}x{camera.height}")
    pts = detect_points(image, board)
    if isinstance(pts, str):
        raise InputError(f"the base-fixed board: {pts}")
    obj, img = pts.object_points, pts.image_points
    if isinstance(board, Chessboard) and img[board.cols - 1, 0] < img[0, 0]:
        img = img[::-1].copy()  # the detector started from the other end: put the first corner on the left
    K, d = camera.camera_matrix, camera.dist_coeffs
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, d, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise InputError("solvePnP failed on the base-fixed board")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, d, rvec, tvec)
    board2camera = np.eye(4)
    board2camera[:3, :3] = cv2.Rodrigues(rvec)[0]
    board2camera[:3, 3] = tvec.reshape(3)
    base2camera = board2camera @ np.linalg.inv(_check_rigid(board2base, "board2base"))
    return LocateResult(base2camera, board2camera, _view_rms(obj, img, rvec, tvec, K, d), len(img))


def _check_rigid(T, name, tol=1e-9) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{name} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not (np.abs(R @ R.T - np.eye(3)).max() <= tol and np.linalg.det(R) > 0 and np.allclose(T[3], [0, 0, 0, 1])):
        raise InputError(f"{name} must be a rigid transform (rotation orthonormal to {tol:g}, last row 0 0 0 1)")
    return T


def load_board2base(path) -> tuple[np.ndarray, str | None]:
    """Read a base-fixed board's pose from TOML.

    Format (SI units)::

        # maps points in the board frame to the robot's base frame {B}
        board2base = [[1.0, 0.0, 0.0, -0.048],
                      [0.0, -0.5736, 0.8192, -0.011],
                      [0.0, -0.8192, -0.5736, -0.020],
                      [0.0, 0.0, 0.0, 1.0]]
        board = "chessboard:9x6:0.012"   # optional, the --board spec

    The rotation may be typed to 4 decimals: it must be orthonormal to 1e-3
    and is replaced by the nearest rotation (SVD).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    board2base : ndarray, shape (4, 4)
    board : str or None
        The ``board`` spec when the file has one.

    Raises
    ------
    FileFormatError
        Naming the file, the key and what was expected.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(p, None, "no such board2base file")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise FileFormatError(p, None, f"not TOML: {e}") from None
    unknown = set(data) - {"board2base", "board"}
    if unknown:
        raise FileFormatError(p, min(unknown), "unknown key (expected board2base and optionally board)")
    try:
        T = np.array(data["board2base"], dtype=np.float64)
    except KeyError:
        raise FileFormatError(p, "board2base", "missing (expected a 4x4 list of lists, m)") from None
    except (TypeError, ValueError):
        raise FileFormatError(p, "board2base", "expected a 4x4 list of lists of numbers (m)") from None
    try:
        T = _check_rigid(T, "board2base", tol=1e-3)
    except InputError as e:
        raise FileFormatError(p, "board2base", str(e).removeprefix("board2base ")) from None
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = U @ Vt
    board = data.get("board")
    if board is not None and not isinstance(board, str):
        raise FileFormatError(p, "board", "expected a board spec string like \"chessboard:9x6:0.012\"")
    return T, board


@dataclass(frozen=True)
class CalibrationReport:
    """What :func:`calibrate_intrinsics` did.

    Attributes
    ----------
    rms_px : float
        RMS reprojection error over the views kept (px).
    per_view_rms_px : tuple of float
        RMS per input view (px); NaN where the board was not found.
    used : tuple of int
        Indices of the views the final calibration used.
    rejected : tuple of int
        Views rejected for a reprojection error far above the others.
    not_found : tuple of int
        Views in which the board was not detected.
    """

    rms_px: float
    per_view_rms_px: tuple[float, ...]
    used: tuple[int, ...]
    rejected: tuple[int, ...]
    not_found: tuple[int, ...]


def calibrate_intrinsics(views, board: Chessboard, *, reject_factor: float = 3.0, reject_min_px: float = 0.5,
                         flags: int = 0, on_view=None, refine: bool = False) -> tuple[Camera, CalibrationReport]:
    """Intrinsic calibration from chessboard views.

    :func:`tdcr.tracking.calibration.calibrate_views` on the corners of
    :func:`detect_board`: calibrates on all views where the board is found,
    then, while the worst view's RMS reprojection error exceeds
    ``max(reject_factor * median, reject_min_px)``, rejects it and calibrates
    again; with ``refine``, the corners are then refined in each view's
    canonical board image (:func:`refine_views`).

    Parameters
    ----------
    views : sequence of ndarray (h, w[, 3])
        Images, all of the same size.
    board : Chessboard
    reject_factor, reject_min_px : float
        Outlier threshold, see above.
    flags : int
        ``cv2.calibrateCamera`` flags.
    on_view : callable, optional
        Called with no argument after each view's corners are searched (a caller's progress).
    refine : bool
        Refine the corners in the canonical board images (:func:`refine_views`). Off by default: on the
        session's sharp renders it biases the focal length (docs/vision.md).

    Returns
    -------
    camera : Camera
        Without extrinsics.
    report : CalibrationReport
    """

    views = list(views)
    if not views:
        raise InputError("calibrate_intrinsics needs at least one view")
    h, w = np.asarray(views[0]).shape[:2]
    detections = []
    for i, im in enumerate(views):
        if np.asarray(im).shape[:2] != (h, w):
            raise InputError(f"view {i} is {np.asarray(im).shape[:2]}, expected {(h, w)}")
        detections.append((detect_points(im, board, sector=True), (w, h)))
        if on_view is not None:
            on_view()
    # CalibrationReport has no held-out figure: skip its cost
    cam, res = calibrate_views(detections, reject_factor=reject_factor, reject_min_px=reject_min_px, flags=flags,
                               heldout_folds=0, images=views if refine else None)
    v = res.views
    return cam, CalibrationReport(
        res.rms_px, tuple(r.rms_px for r in v), tuple(i for i, r in enumerate(v) if r.used),
        tuple(i for i, r in enumerate(v) if not r.used and r.n_points),
        tuple(i for i, r in enumerate(v) if not r.n_points))
