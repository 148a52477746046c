"""Camera models: projection, pixel -> metric, calibration, camera files.

Sits between the image (pixels from :mod:`tdcr.tracking.markers`) and the
base frame {B} (metres, what the filter and the fit work in). A :class:`Camera`
is OpenCV's pinhole model with distortion plus the extrinsics ``base2camera``
(maps points in {B} to the OpenCV camera frame: x right, y down, z forward).

One camera gives metric positions only on a known surface: the ray through the
undistorted pixel is intersected with the bending plane
(:func:`plane_from_pixels`). Two or more cameras give 3D by triangulation
(:func:`triangulate`).

Camera files are OpenCV FileStorage YAML with the keys OpenCV's own calibration
tools write (``camera_matrix``, ``distortion_coefficients``, ``image_width``,
``image_height``) plus ``base2camera`` (4x4) when the extrinsics are known.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tdcr.tracking.exceptions import FileFormatError, InputError

__all__ = ["Camera", "Chessboard", "BoardTarget", "load_camera", "save_camera",
           "project", "undistort_pixels", "rays_from_pixels", "plane_from_pixels", "triangulate",
           "detect_board", "find_chessboard", "chessboard_estimates", "FINDERS", "extrinsics_from_target", "default_camera",
           "camera_center", "look_at", "default_target"]


def _readonly(a, shape=None, name="array"):
    a = np.array(a, dtype=np.float64)
    if shape is not None and a.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {a.shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera with OpenCV distortion and optional extrinsics.

    Attributes
    ----------
    camera_matrix : ndarray, shape (3, 3)
        Intrinsics K (px).
    dist_coeffs : ndarray, shape (k,)
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
    width, height : int
        Image size (px).
    base2camera : ndarray, shape (4, 4) or None
        Maps points in the base frame {B} to the camera frame (m).
    """

    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    width: int
    height: int
    base2camera: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "camera_matrix", _readonly(self.camera_matrix, (3, 3), "camera_matrix"))
        K = self.camera_matrix
        if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
            raise InputError(f"camera_matrix: focal lengths fx, fy must be > 0 px, got {K[0, 0]:g}, {K[1, 1]:g}")
        d = _readonly(self.dist_coeffs, None, "dist_coeffs").reshape(-1)
        if d.size not in (4, 5, 8, 12, 14):
            raise InputError(f"dist_coeffs must have 4, 5, 8, 12 or 14 entries, got {d.size}")
        d.setflags(write=False)
        object.__setattr__(self, "dist_coeffs", d)
        if not (int(self.width) > 0 and int(self.height) > 0):
            raise InputError(f"image size must be > 0 px, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        if self.base2camera is not None:
            T = _readonly(self.base2camera, (4, 4), "base2camera")
            R = T[:3, :3]
            if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
                    and np.allclose(T[3], [0, 0, 0, 1])):
                raise InputError("base2camera must be a rigid transform (orthonormal rotation, last row 0 0 0 1)")
            object.__setattr__(self, "base2camera", T)
            object.__setattr__(self, "_rvec", cv2.Rodrigues(T[:3, :3])[0])  # projectPoints wants it every call

    @property
    def focal_px(self) -> float:
        """Mean focal length (fx + fy) / 2 in px."""
        return float((self.camera_matrix[0, 0] + self.camera_matrix[1, 1]) / 2)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in px, the order OpenCV wants."""
        return (self.width, self.height)

    def with_extrinsics(self, base2camera) -> Camera:
        """The same intrinsics with ``base2camera`` (4x4) as the extrinsics."""
        return Camera(self.camera_matrix, self.dist_coeffs, self.width, self.height, base2camera)

    def same_as(self, other: Camera) -> bool:
        """Exact equality of all fields (arrays compared element-wise)."""
        if (self.base2camera is None) != (other.base2camera is None):
            return False
        return (np.array_equal(self.camera_matrix, other.camera_matrix)
                and np.array_equal(self.dist_coeffs, other.dist_coeffs)
                and self.size == other.size
                and (self.base2camera is None or np.array_equal(self.base2camera, other.base2camera)))


def _need_extrinsics(camera: Camera) -> np.ndarray:
    if camera.base2camera is None:
        raise InputError("this camera has no base2camera extrinsics; run extrinsics_from_target first")
    return camera.base2camera


def camera_center(camera: Camera) -> np.ndarray:
    """Camera centre in the base frame, shape (3,) (m).

    Parameters
    ----------
    camera : Camera
        Intrinsics, distortion and base2camera.

    Returns
    -------
    ndarray (3,)
    """
    T = _need_extrinsics(camera)
    return -T[:3, :3].T @ T[:3, 3]


# ------------------------------------------------------------------ files

def save_camera(camera: Camera, path) -> None:
    """Write an OpenCV FileStorage YAML camera file (standard keys + base2camera).

    Parameters
    ----------
    camera : Camera
    path : path
    """
    p = Path(path)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise FileFormatError(p, None, "cannot open for writing")
    fs.write("image_width", camera.width)
    fs.write("image_height", camera.height)
    fs.write("camera_matrix", np.ascontiguousarray(camera.camera_matrix))
    fs.write("distortion_coefficients", np.ascontiguousarray(camera.dist_coeffs.reshape(1, -1)))
    if camera.base2camera is not None:
        fs.write("base2camera", np.ascontiguousarray(camera.base2camera))
    fs.release()


_KEY = re.compile(r"([A-Za-z_]\w*)\s*:(.*)")
_FIELD = re.compile(r"(rows|cols|dt|data)\s*:(.*)")


def _scalar(text):
    """A FileStorage scalar: int, float, or (quoted or bare) string."""
    t = text.strip()
    if re.fullmatch(r"[+-]?\d+", t):
        return int(t)
    try:
        return float(t)
    except ValueError:
        return t[1:-1] if len(t) >= 2 and t[0] == t[-1] == '"' else t


def read_filestorage_yaml(path) -> dict:
    """The top-level keys of an OpenCV FileStorage YAML file: scalars and ``!!opencv-matrix`` arrays.

    A pure-Python reader of the subset camera files use (what ``cv2.FileStorage``
    and OpenCV's calibration tools write: ``%YAML:1.0``, ``key: scalar``,
    ``key: !!opencv-matrix`` with ``rows``, ``cols``, ``dt``, ``data: [...]``).
    OpenCV's own parser is not given untrusted text: fuzzing showed a few
    mutated bytes of a valid camera file abort the process in it (heap
    corruption in 3,000 ASCII mutations, every seed tried).

    Raises
    ------
    FileFormatError
        Naming the file, the line and what was expected.
    """
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as e:
        raise FileFormatError(p, None, f"not a UTF-8 text file: {e}") from None
    out, i = {}, 0
    while i < len(lines):
        line, s = lines[i], lines[i].strip()
        if not s or s.startswith("#") or s.startswith("%YAML") or s == "---":
            i += 1
            continue
        m = _KEY.fullmatch(line)
        if m is None:
            raise FileFormatError(p, None, f"expected 'key: value' at the top level, got {s[:40]!r}", line=i + 1)
        key, rest = m.group(1), m.group(2).strip()
        if key in out:
            raise FileFormatError(p, key, "given twice", line=i + 1)
        start, i = i + 1, i + 1
        if not rest.startswith("!!opencv-matrix"):
            if rest.startswith(("!!", "{", "[")) or not rest:
                raise FileFormatError(p, key, "expected a scalar or an !!opencv-matrix", line=start)
            out[key] = _scalar(rest)
            continue
        fields = {}
        while i < len(lines) and lines[i][:1].isspace():
            sub = lines[i].strip()
            if not sub or sub.startswith("#"):
                i += 1
                continue
            f = _FIELD.fullmatch(sub)
            if f is None or f.group(1) in fields:
                raise FileFormatError(p, key, f"expected rows, cols, dt and data once each, got {sub[:40]!r}",
                                      line=i + 1)
            name, val = f.group(1), f.group(2).strip()
            if name == "data":
                first = i
                while "]" not in val:
                    i += 1
                    if i >= len(lines):
                        raise FileFormatError(p, key, "data: '[' without its ']'", line=first + 1)
                    val += " " + lines[i].strip()
                inner, _, tail = val.partition("]")
                if not inner.lstrip().startswith("[") or tail.strip():
                    raise FileFormatError(p, key, "expected data: [ numbers ]", line=first + 1)
                try:
                    nums = [float(v) for v in inner.lstrip()[1:].split(",") if v.strip()]
                except ValueError:
                    raise FileFormatError(p, key, "data: expected numbers", line=first + 1) from None
                fields["data"] = nums
            else:
                fields[name] = val
            i += 1
        try:
            rows, cols = int(fields["rows"]), int(fields["cols"])
            dt = fields["dt"].strip('"')
            data = fields["data"]
        except (KeyError, ValueError):
            raise FileFormatError(p, key, "an !!opencv-matrix needs integer rows, cols, a dt and data",
                                  line=start) from None
        channels = int(dt[:-1]) if len(dt) > 1 and dt[:-1].isdigit() else 1
        if rows < 0 or cols < 0 or len(data) != rows * cols * channels:
            raise FileFormatError(p, key, f"{rows}x{cols}x{channels} matrix but {len(data)} numbers", line=start)
        out[key] = np.array(data, dtype=np.float64).reshape((rows, cols, channels) if channels > 1 else (rows, cols))
    return out


def load_camera(path) -> Camera:
    """Read a camera file written by OpenCV's calibration tools or :func:`save_camera`.

    Parameters
    ----------
    path : path

    Returns
    -------
    Camera

    Raises
    ------
    FileFormatError
        Missing file, not FileStorage YAML, or a key missing or of the wrong shape.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(p, None, "no such camera file")
    data = read_filestorage_yaml(p)

    def mat(key, required=True):
        if key not in data:
            if required:
                raise FileFormatError(p, key, "missing (expected an opencv-matrix)")
            return None
        m = data[key]
        if not isinstance(m, np.ndarray):
            raise FileFormatError(p, key, "expected an opencv-matrix")
        if not np.all(np.isfinite(m)):
            raise FileFormatError(p, key, "expected finite numbers")
        return m

    def integer(key):
        v = data.get(key)
        if not isinstance(v, int):
            raise FileFormatError(p, key, "missing or not an integer (px)")
        return v

    K = mat("camera_matrix")
    if K.shape != (3, 3):
        raise FileFormatError(p, "camera_matrix", f"expected 3x3, got {K.shape}")
    d = mat("distortion_coefficients").reshape(-1)
    T = mat("base2camera", required=False)
    if T is not None and T.shape != (4, 4):
        raise FileFormatError(p, "base2camera", f"expected 4x4, got {T.shape}")
    w, h = integer("image_width"), integer("image_height")
    try:
        return Camera(K, d, w, h, T)
    except InputError as e:
        raise FileFormatError(p, None, str(e)) from None


# ------------------------------------------------------------ projection

def _check_points(a, last, name):
    a = np.asarray(a, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != last:
        raise InputError(f"{name} must have shape (..., {last}), got {a.shape}")
    return a


def project(camera: Camera, points_base) -> np.ndarray:
    """Project points in the base frame to pixels, distortion included.

    Parameters
    ----------
    camera : Camera
        Intrinsics, distortion and base2camera.
    points_base : array_like, shape (..., 3)
        Points in {B} (m).

    Returns
    -------
    uv : ndarray, shape (..., 2)
        Pixel coordinates (px), OpenCV convention (pixel centres at integers).
    """
    P = _check_points(points_base, 3, "points_base")
    T = _need_extrinsics(camera)
    pts = P.reshape(-1, 3)
    if pts.shape[0] == 0:
        return np.zeros(P.shape[:-1] + (2,))
    uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), camera._rvec, T[:3, 3].copy(), camera.camera_matrix,
                              camera.dist_coeffs)
    return uv.reshape(P.shape[:-1] + (2,))


_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-15)


def undistort_pixels(camera: Camera, uv, normalized: bool = False) -> np.ndarray:
    """Remove lens distortion from pixel coordinates.

    cv2.undistortPoints with a convergence criterion (its default is a fixed 5
    iterations, ~1e-4 px off at the image corners), so that project ->
    undistort round trips reach ~1e-12 px.

    Parameters
    ----------
    camera : Camera
        Intrinsics, distortion and base2camera.
    uv : array_like, shape (..., 2)
        Distorted pixel coordinates (px).
    normalized : bool
        Return normalised image coordinates (x/z, y/z) instead of pixels.

    Returns
    -------
    ndarray, shape (..., 2)
    """
    uv = _check_points(uv, 2, "uv")
    flat = uv.reshape(-1, 2)
    K = camera.camera_matrix
    if flat.shape[0] == 0:
        return np.zeros_like(uv)
    # OpenCV's default stops after 5 fixed-point iterations (~1e-4 px off at
    # the corners); with a criterion it converges to ~1e-13 px in <= 20
    xy = cv2.undistortPoints(flat.reshape(-1, 1, 2), K, camera.dist_coeffs, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
    if normalized:
        return xy.reshape(uv.shape)
    out = np.empty_like(xy)
    out[:, 0] = K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2]
    out[:, 1] = K[1, 1] * xy[:, 1] + K[1, 2]
    return out.reshape(uv.shape)


def rays_from_pixels(camera: Camera, uv) -> tuple[np.ndarray, np.ndarray]:
    """Rays through pixels in the base frame.

    Parameters
    ----------
    camera : Camera
        Intrinsics, distortion and base2camera.
    uv : array_like (..., 2)
        Pixels (px).

    Returns
    -------
    origin : ndarray, shape (3,)
        Camera centre in {B} (m).
    directions : ndarray, shape (..., 3)
        Unit ray directions in {B}.
    """
    T = _need_extrinsics(camera)
    xy = undistort_pixels(camera, uv, normalized=True)
    d_cam = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    d = d_cam @ T[:3, :3]  # R^T d for each row
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return camera_center(camera), d


def plane_from_pixels(camera: Camera, uv, plane_point_base, plane_normal_base) -> np.ndarray:
    """Metric points where the rays through pixels meet a plane in {B}.

    The single-camera (planar) case: markers of a robot bending in a plane
    lie on a known plane, e.g. y = -0.041 m for the seed robot's rim markers.

    Parameters
    ----------
    camera : Camera
        Intrinsics, distortion and base2camera.
    uv : array_like, shape (..., 2)
        Distorted pixel coordinates (px).
    plane_point_base, plane_normal_base : array_like, shape (3,)
        A point on the plane and its normal, in {B} (m).

    Returns
    -------
    ndarray, shape (..., 3)
        Points in {B} (m); NaN where the ray is parallel to or points away from the plane.
    """
    p0 = _check_points(plane_point_base, 3, "plane_point_base").reshape(3)
    n = _check_points(plane_normal_base, 3, "plane_normal_base").reshape(3)
    if not np.linalg.norm(n) > 0:
        raise InputError("plane_normal_base must be non-zero")
    o, d = rays_from_pixels(camera, uv)
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((p0 - o) @ n) / denom
    t = np.where((np.abs(denom) > 1e-12) & (t > 0), t, np.nan)
    return o + t[..., None] * d


def triangulate(cameras, uvs) -> np.ndarray:
    """3D points in {B} from pixels in two or more cameras.

    Linear DLT on undistorted normalised coordinates, then Gauss-Newton on the
    normalised reprojection error (3 steps; DLT minimises an algebraic error,
    which weights cameras by depth).

    Parameters
    ----------
    cameras : sequence of Camera, length m >= 2
    uvs : array_like, shape (m, ..., 2)
        Distorted pixels of the same points in each camera (px).

    Returns
    -------
    ndarray, shape (..., 3)
    """
    cameras = list(cameras)
    uvs = _check_points(uvs, 2, "uvs")
    if len(cameras) < 2 or uvs.shape[0] != len(cameras):
        raise InputError(f"triangulate needs >= 2 cameras and uvs of shape (m, ..., 2); "
                         f"got {len(cameras)} cameras and uvs {uvs.shape}")
    lead = uvs.shape[1:-1]
    xs = np.stack([undistort_pixels(c, uvs[i].reshape(-1, 2), normalized=True) for i, c in enumerate(cameras)])
    Ps = np.stack([_need_extrinsics(c)[:3] for c in cameras])  # (m, 3, 4)
    npts = xs.shape[1]
    A = np.empty((npts, 2 * len(cameras), 4))
    for i in range(len(cameras)):
        A[:, 2 * i] = xs[i, :, :1] * Ps[i, 2] - Ps[i, 0]
        A[:, 2 * i + 1] = xs[i, :, 1:2] * Ps[i, 2] - Ps[i, 1]
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1, :3] / vt[:, -1, 3:4]
    for _ in range(3):
        Jrows, rrows = [], []
        for i in range(len(cameras)):
            pc = X @ Ps[i, :, :3].T + Ps[i, :, 3]  # (n, 3)
            z = pc[:, 2:3]
            rrows.append(pc[:, :2] / z - xs[i])
            # d(x/z)/dX = (R_row0 - x R_row2)/z
            Jrows.append((Ps[i, None, :2, :3] - (pc[:, :2] / z)[:, :, None] * Ps[i, None, 2:3, :3]) / z[:, :, None])
        J = np.concatenate(Jrows, axis=1)  # (n, 2m, 3)
        r = np.concatenate(rrows, axis=1)  # (n, 2m)
        JtJ = np.einsum("nki,nkj->nij", J, J)
        Jtr = np.einsum("nki,nk->ni", J, r)
        X = X - np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
    return X.reshape(lead + (3,))


# ----------------------------------------------------------- calibration

@dataclass(frozen=True)
class Chessboard:
    """A chessboard calibration target.

    Attributes
    ----------
    cols, rows : int
        Inner corners along x and y of the board (OpenCV's ``patternSize``).
    square : float
        Side of one square (m).
    """

    cols: int = 9
    rows: int = 6
    square: float = 0.025

    @property
    def pattern_size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """Inner corners in the board frame (z = 0), row-major as OpenCV orders them, shape (n, 3) (m)."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([i.ravel() * self.square, j.ravel() * self.square, np.zeros(i.size)], axis=-1)

    def printed_quads(self) -> list[tuple[np.ndarray, bool]]:
        """The printed pattern as quads in the board plane, in painting order, with a one-square margin.

        Returns
        -------
        list of (ndarray (4, 2), bool)
            Corners (m, board x-y, around the quad) and whether the quad is
            ink (black); the first is the white sheet.
        """
        s = self.square

        def rect(x0, y0, x1, y1):
            return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)

        quads = [(rect(-2 * s, -2 * s, (self.cols + 1) * s, (self.rows + 1) * s), False)]
        quads += [(rect(i * s, j * s, (i + 1) * s, (j + 1) * s), True)
                  for j in range(-1, self.rows) for i in range(-1, self.cols) if (i + j) % 2 == 0]
        return quads


@dataclass(frozen=True, eq=False)
class BoardTarget:
    """A chessboard fixed to the robot's base, for the extrinsics.

    Attributes
    ----------
    board : Chessboard
    target2base : ndarray, shape (4, 4)
        Maps points in the board frame (origin at the first inner corner,
        z = 0 on the board) to {B} (m).
    """

    board: Chessboard
    target2base: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "target2base", _readonly(self.target2base, (4, 4), "target2base"))


def _gray(image):
    image = np.asarray(image)
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2:
        raise InputError(f"image must be (h, w) or (h, w, 3), got {image.shape}")
    return image


#: The detection cascade, most accurate finder first; each name is what a view's report line says found it.
FINDERS = ("SB", "SB exhaustive", "classic", "SB (CLAHE)", "SB exhaustive (CLAHE)", "classic (CLAHE)")


def _refine(gray, corners: np.ndarray) -> np.ndarray:
    """cornerSubPix (the saddle point of the intensity) in a window of about 0.4 square, 7 x 7 to 23 x 23 px."""
    c = np.asarray(corners, dtype=np.float32).reshape(-1, 1, 2)  # OpenCV 5 may return (n, 2) or (n, 1, 2)
    spacing = float(np.median(np.linalg.norm(np.diff(c.reshape(-1, 2), axis=0), axis=1)))
    half = int(np.clip(round(0.2 * spacing), 3, 11))  # the window must not reach the next corner
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    return np.asarray(cv2.cornerSubPix(gray, c, (half, half), (-1, -1), crit), dtype=np.float64).reshape(-1, 2)


def _sb(gray, pattern_size, exhaustive: bool, accurate: bool = False):
    # the search runs without CALIB_CB_ACCURACY, which costs several times the search even where there
    # is no board; a view where the board is found is searched again with it
    flags = (cv2.CALIB_CB_NORMALIZE_IMAGE | (cv2.CALIB_CB_EXHAUSTIVE if exhaustive else 0)
             | (cv2.CALIB_CB_ACCURACY if accurate else 0))
    ok, corners = cv2.findChessboardCornersSB(gray, pattern_size, flags=flags)
    return corners if ok and corners is not None else None


def _classic(gray, pattern_size):
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, corners = cv2.findChessboardCorners(gray, pattern_size, flags=flags)
    return corners if ok and corners is not None else None


def _find(image, board: Chessboard, with_sector: bool):
    gray = _gray(image)
    size = board.pattern_size
    for tag, g in (("", gray), (" (CLAHE)", None)):
        if g is None:
            g = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(gray)
        for name, exhaustive in (("SB", False), ("SB exhaustive", True), ("classic", None)):
            c = _classic(g, size) if exhaustive is None else _sb(g, size, exhaustive)
            if c is None or np.asarray(c).size != 2 * board.cols * board.rows:
                continue
            saddle = _refine(gray, c)
            sector = None
            if with_sector and name == "SB" and not tag:
                sector = _same_grid(saddle, _sb(g, size, False, accurate=True))
            return saddle, sector, name + tag
    return None, None, ""


def _same_grid(saddle: np.ndarray, sector) -> np.ndarray | None:
    """The SB finder's corners in the saddle points' order, or None when they are not the same grid."""
    if sector is None:
        return None
    sector = np.asarray(sector, np.float64).reshape(-1, 2)
    if len(sector) != len(saddle):
        return None
    if np.abs(sector[::-1] - saddle).max() < np.abs(sector - saddle).max():
        sector = sector[::-1]  # the second search started from the other end
    return sector if np.abs(sector - saddle).max() <= 3.0 else None


def find_chessboard(image, board: Chessboard) -> tuple[np.ndarray | None, str]:
    """Inner chessboard corners by a cascade of OpenCV's finders, and which one found them.

    In order (:data:`FINDERS`), the first that finds the whole board wins:
    findChessboardCornersSB with CALIB_CB_NORMALIZE_IMAGE;
    the same with CALIB_CB_EXHAUSTIVE (dim, noisy or partly covered boards);
    findChessboardCorners with adaptive thresholds; then all three again on a
    contrast-normalised copy (CLAHE). Whichever finds them, the corners are
    then refined by cornerSubPix in a window of about 0.4 square (on the
    original image): the saddle points. A calibration also takes the SB
    finder's own estimate (:func:`chessboard_estimates`) and weighs the two
    by their measured scatter (:func:`tdcr.tracking.calibration.blend_estimates`).

    Parameters
    ----------
    image : ndarray
        BGR or grey image.
    board : Chessboard

    Returns
    -------
    corners : ndarray, shape (n, 2), or None
        Pixels (px), in OpenCV's order.
    finder : str
        The :data:`FINDERS` entry that found them, or "" when none did.
    """
    saddle, _, finder = _find(image, board, False)
    return saddle, finder


def chessboard_estimates(image, board: Chessboard) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """:func:`find_chessboard`'s corners, and the SB finder's own estimate of them where it found the board.

    The second estimate is findChessboardCornersSB with CALIB_CB_ACCURACY,
    searched again on a view the first finder (SB on the image as it is)
    found; the later stages give none: they are for hard views (glare, dim
    light, occlusion), where SB's own corners move with image content far
    from the corner and the saddle points do not.

    Parameters
    ----------
    image : ndarray
        BGR or grey image.
    board : Chessboard

    Returns
    -------
    saddle : ndarray, shape (n, 2), or None
        cornerSubPix's saddle points (px), OpenCV's order.
    sector : ndarray, shape (n, 2), or None
        SB's estimate of the same corners, same order (px), or None.
    finder : str
    """
    return _find(image, board, True)


def detect_board(image, board: Chessboard) -> np.ndarray | None:
    """Inner chessboard corners, shape (n, 2) (px), or None when not found (:func:`find_chessboard`).

    Parameters
    ----------
    image : ndarray
        BGR or grey image.
    board : Chessboard
    """
    return find_chessboard(image, board)[0]


def extrinsics_from_target(camera: Camera, image, target: BoardTarget) -> np.ndarray:
    """``base2camera`` from one image of a base-fixed chessboard.

    The target must be seen upright (its x axis toward the image's right), the
    only way to tell a chessboard from itself turned by 180 degrees.

    solvePnP with IPPE (exact for planar targets, no initial guess needed),
    then Levenberg-Marquardt refinement of the reprojection error.

    Parameters
    ----------
    camera : Camera
        Intrinsics.
    image : ndarray
        An image of the target.
    target : BoardTarget

    Returns
    -------
    ndarray (4, 4)
        base2camera.

    Returns
    -------
    base2camera : ndarray, shape (4, 4)

    Raises
    ------
    InputError
        When the board is not found.
    """
    corners = detect_board(image, target.board)
    if corners is None:
        raise InputError("the base-fixed target was not found in the image")
    # a chessboard looks the same turned by 180 degrees, so the detector may
    # start from either end; the target is mounted upright, board x to the
    # image's right: put the first corner on the left
    if corners[target.board.cols - 1, 0] < corners[0, 0]:
        corners = corners[::-1].copy()
    obj = target.board.object_points()
    ok, rvec, tvec = cv2.solvePnP(obj, corners, camera.camera_matrix, camera.dist_coeffs, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise InputError("solvePnP failed on the base-fixed target")
    rvec, tvec = cv2.solvePnPRefineLM(obj, corners, camera.camera_matrix, camera.dist_coeffs, rvec, tvec)
    target2camera = np.eye(4)
    target2camera[:3, :3] = cv2.Rodrigues(rvec)[0]
    target2camera[:3, 3] = tvec.reshape(3)
    base2target = np.linalg.inv(target.target2base)
    return target2camera @ base2target


# ----------------------------------------------------------- defaults

def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``base2camera`` of a camera at ``eye`` looking at ``target`` (OpenCV axes, y down).

    Parameters
    ----------
    eye : array_like (3,)
        Camera centre in {B} (m).
    target : array_like (3,)
        Point looked at (m).
    up : array_like (3,)
        The direction that appears up in the image.

    Returns
    -------
    ndarray (4, 4)
        base2camera.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def default_camera(robot_length: float = 0.22, *, azimuth_deg: float = 0.0, distance: float = 0.6,
                   focal_px: float = 1050.0, width: int = 1280, height: int = 720,
                   dist_coeffs=(-0.05, 0.02, 0.0, 0.0, 0.0)) -> Camera:
    """The virtual rig's camera: 1280x720, f = 1050 px, facing the bending plane.

    At ``azimuth_deg = 0`` the camera sits at y = -``distance`` in front of the
    x-z bending plane, looking along +y at mid-height of the robot, so the
    seed robot (0.22 m, bending to about 90 degrees toward +x and -x: tip
    within |x| <= 0.14 m, 0 <= z <= 0.22 m) and the base target below it are in
    view (the view spans about 0.65 m x 0.37 m at the plane). Other azimuths
    rotate the camera about the base z axis: a second camera for 3D.

    Parameters
    ----------
    azimuth_deg : float
        Camera turned about the base z axis (deg).
    distance : float
        From the robot's middle (m).
    focal_px : float
    width, height : int
        (px).
    dist_coeffs : array_like (5,)
        OpenCV distortion coefficients.

    Returns
    -------
    Camera

    Parameters
    ----------
    robot_length : float or Robot
        Length of the robot (m); a Robot-like object with ``.length`` is accepted.
    """
    length = float(getattr(robot_length, "length", robot_length))
    mid = np.array([0.0, 0.0, 0.45 * length])
    a = np.radians(azimuth_deg)
    eye = mid + distance * np.array([np.sin(a), -np.cos(a), 0.0])
    K = np.array([[focal_px, 0.0, (width - 1) / 2], [0.0, focal_px, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(K, np.asarray(dist_coeffs, dtype=np.float64), width, height, look_at(eye, mid))


def default_target(robot_length: float = 0.22, plane_y: float = -0.041, *, tilt_deg: float = 35.0) -> BoardTarget:
    """A 10x7-square chessboard (12 mm) fixed below the base on a wedge, tilted ``tilt_deg`` back.

    Board x along base +x; board y runs down the wedge, its bottom edge
    toward the camera, so its z axis points away from the camera (OpenCV sees
    its front). The tilt is there because PnP on a board seen face-on is at
    its worst: the rotation about the board's in-plane axes trades against
    depth and focal length (measured on the virtual rig: 0.75 degree and 8 mm
    of camera-pose error face-on with a 70 x 40 mm board).

    Parameters
    ----------
    robot_length : float
        (m).
    plane_y : float
        The markers' plane y in {B} (m).
    tilt_deg : float
        Wedge tilt (deg).

    Returns
    -------
    BoardTarget
    """
    board = Chessboard(cols=9, rows=6, square=0.012)
    a = math.radians(tilt_deg)
    T = np.eye(4)
    # columns of R are board axes in {B}: x_b -> +x, y_b -> down and toward the camera, z_b = x_b x y_b
    y_b = np.array([0.0, -math.sin(a), -math.cos(a)])
    x_b = np.array([1.0, 0.0, 0.0])
    T[:3, :3] = np.stack([x_b, y_b, np.cross(x_b, y_b)], axis=1)
    T[:3, 3] = [-0.5 * (board.cols - 1) * board.square, plane_y + 0.03, -0.02]
    return BoardTarget(board, T)
