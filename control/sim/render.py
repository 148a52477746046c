"""The virtual rig's camera: renders the robot as the tracker will see it.

Composes the robot description (tdcr.calib: marker colours, sizes, disks) with
a camera model (tdcr.tracking.camera) into BGR frames plus the pixel truth the
vision tests and benchmarks compare against. Used by the virtual rig each
frame, so it must cost a few ms per 1280x720 frame:

- the textured background is rendered once;
- sensor noise comes from a precomputed bank of noise frames, a random
  window of which is added per frame (cv2.addWeighted does gain and noise in
  one pass);
- only the body (cv2 polylines, LINE_AA, sub-pixel ``shift``) and the
  markers are drawn per frame, each by the drawer of its appearance kind
  (tdcr.tracking.appearance): a colour disc as an analytically anti-aliased
  disc in a small patch, so the drawn centre is exactly the projected
  centre; an ArUco square as a planar patch on its disk, posed by the
  backbone frame at the marker and mapped through the lens model pixel by
  pixel (:meth:`SceneRenderer._draw_aruco`), so its drawn centre is the
  projected centre too.

Calibration images: :meth:`SceneRenderer.render_board_view` draws a chessboard
or a ChArUco board at 4x resolution (polygons with sub-pixel ``shift``, edges
subdivided so lens distortion bends them), area-downsamples it and blurs it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from tdcr.control.robots import marker_appearances
from tdcr.tracking.appearance import ArucoSquare, aruco_dictionary
from tdcr.tracking.camera import BoardTarget, Camera, project
from tdcr.tracking.exceptions import InputError

__all__ = ["SceneRenderer", "aruco_texture", "board_pose", "board_poses_covering", "marker_bgr", "marker_rotations",
           "planar_cc_pose"]

_SHIFT = 4  # cv2 fixed-point bits: 1/16 px vertex resolution
_ONE = 1 << _SHIFT


def marker_bgr(disc) -> tuple[int, int, int]:
    """BGR colour (0..255) of a colour disc's ``hsv_center`` at full saturation and value.

    The centre of an HSV range is usually a dull colour near the range's low
    edge in S and V; a real marker is bright, so S and V are pushed toward
    the top of the range.

    Parameters
    ----------
    disc : tdcr.tracking.appearance.ColourDisc

    Returns
    -------
    (b, g, r) : tuple of int
    """
    h, s, v = disc.hsv_center
    r = disc.hsv_ranges[0] if disc.hsv_ranges else (0, 0, 0, 180, 0, 255)
    s = 0.25 * s + 0.75 * r[4] * 0.95
    v = 0.25 * v + 0.75 * r[5] * 0.9
    px = np.array([[[h, s, v]]], dtype=np.uint8)
    return tuple(int(c) for c in cv2.cvtColor(px, cv2.COLOR_HSV2BGR)[0, 0])


#: printed ArUco: black ink and white paper levels (DN of 255), before the lighting gain
ARUCO_BLACK, ARUCO_WHITE = 28.0, 228.0


def aruco_texture(square: ArucoSquare, px_per_module: int = 12) -> tuple[np.ndarray, float]:
    """A printed ArUco marker with a one-module white margin, and its half-size.

    Parameters
    ----------
    square : tdcr.tracking.appearance.ArucoSquare
    px_per_module : int
        Texture pixels per bit cell.

    Returns
    -------
    texture : ndarray, shape (N, N, 2), float32
        Ink levels (:data:`ARUCO_BLACK` / :data:`ARUCO_WHITE`) and coverage
        (1): sampled together, with 0 outside, they give premultiplied ink.
    half_size : float
        Half the side of the printed patch, margin included (m).
    """
    d = aruco_dictionary(square.dictionary)
    cells = d.markerSize + 2  # bits plus the one-cell black border
    img = cv2.aruco.generateImageMarker(d, square.marker_id, cells * px_per_module, borderBits=1)
    img = cv2.copyMakeBorder(img, px_per_module, px_per_module, px_per_module, px_per_module, cv2.BORDER_CONSTANT,
                             value=255)
    ink = np.where(img > 127, ARUCO_WHITE, ARUCO_BLACK).astype(np.float32)
    return np.dstack([ink, np.ones_like(ink)]), square.side / 2 * (cells + 2) / cells


def marker_rotations(robot, names, positions: dict, backbone) -> dict:
    """Each marker's local frame rotation (3, 3): of the backbone frame that carries it.

    The renderer is handed marker positions and backbone frames, not the
    marker frames; the frame carrying a marker is the one whose
    ``R @ offset + origin`` lands nearest the marker's position (exact for
    markers on disks, which are backbone frames; between frames, off by at
    most half a sampling step's rotation).

    Parameters
    ----------
    robot : tdcr.calib.robot.Robot
    names : list of str
    positions : dict name -> (3,)
        Marker positions in {B} (m).
    backbone : ndarray, shape (n, 4, 4) or (n, 3)
        Frames (or points: the frame is then built from the tangent, x in the x-z plane).

    Returns
    -------
    dict name -> ndarray (3, 3)
    """
    bb = np.asarray(backbone, dtype=np.float64)
    if bb.ndim == 2:
        t = np.gradient(bb, axis=0)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        x = np.cross([0.0, 1.0, 0.0], t)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        R = np.stack([x, np.cross(t, x), t], axis=2)
        o = bb
    else:
        R, o = bb[:, :3, :3], bb[:, :3, 3]
    out = {}
    for n in names:
        off = np.asarray(robot.marker(n).offset)
        err = np.linalg.norm(R @ off + o - np.asarray(positions[n]), axis=1)
        out[n] = R[int(np.argmin(err))]
    return out


def planar_cc_pose(robot, kappa: float, n_points: int = 57):
    """A planar (phi = 0) constant-curvature pose: marker positions and disk frames.

    A small stand-in for tdcr.calib.kinematics for tests and benchmarks:
    backbone p(s) = ((1 - cos k s)/k, 0, sin(k s)/k), frame R(s) = Ry(k s),
    markers at p(s) + R(s) offset.

    Parameters
    ----------
    robot : Robot
    kappa : float
        Curvature (1/m).
    n_points : int
        Backbone frames.

    Returns
    -------
    markers : dict name -> ndarray (3,)
        Marker positions in {B} (m).
    frames : ndarray, shape (n_points, 4, 4)
        Backbone frames from s = 0 to the robot's length.
    """
    def frame(s):
        t = kappa * s
        if abs(t) < 1e-8:
            x, z = s * t / 2, s
        else:
            x, z = (1 - math.cos(t)) / kappa, math.sin(t) / kappa
        c, sn = math.cos(t), math.sin(t)
        T = np.eye(4)
        T[:3, :3] = [[c, 0, sn], [0, 1, 0], [-sn, 0, c]]
        T[:3, 3] = [x, 0.0, z]
        return T

    frames = np.stack([frame(s) for s in np.linspace(0.0, robot.length, n_points)])
    markers = {}
    for m in robot.markers:
        T = frame(m.s)
        markers[m.name] = T[:3, :3] @ np.asarray(m.offset) + T[:3, 3]
    return markers, frames


def board_pose(rng, board, *, distance=(0.45, 0.7)) -> np.ndarray:
    """A random calibration pose ``board2camera`` (4x4): tilted up to ~30 degrees, centred in view.

    Parameters
    ----------
    rng : numpy.random.Generator
    board : Chessboard or CharucoBoard
        Anything with ``cols``, ``rows`` and ``square``.
    distance : (float, float)
        Range of the board's depth (m).

    Returns
    -------
    ndarray, shape (4, 4)
    """
    ang = rng.uniform(-0.5, 0.5, 3)
    ang[2] = rng.uniform(-0.3, 0.3)
    R = cv2.Rodrigues(ang)[0]
    c = np.array([(board.cols - 1) * board.square / 2, (board.rows - 1) * board.square / 2, 0])
    t = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.07, 0.07), rng.uniform(*distance)])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t - R @ c
    return T


def board_poses_covering(camera: Camera, board, n: int, rng, *, tilt_deg=(20.0, 40.0),
                         distance=(0.4, 0.6)) -> list[np.ndarray]:
    """``n`` calibration poses ``board2camera`` the way a lab is told to take them (docs/vision.md).

    The board's centre visits a 3 x 3 grid over the image (the corners, where
    distortion is largest, and the centre), cycling; each pose is tilted by
    ``tilt_deg`` about an axis at a random angle in the board plane (so views
    disagree on the focal length's direction of trade-off with depth) and
    rolled up to 20 degrees. Poses that leave the board partly out of view
    are drawn again.

    Parameters
    ----------
    camera : Camera
    board : Chessboard or CharucoBoard
        Anything with ``object_points()``.
    n : int
    rng : numpy.random.Generator
    tilt_deg, distance : (float, float)
        Ranges of the tilt (degrees) and of the board centre's depth (m).

    Returns
    -------
    list of ndarray, shape (4, 4)
    """
    obj = board.object_points()
    lo, hi = obj.min(axis=0), obj.max(axis=0)
    centre = (lo + hi) / 2
    outline = np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0]])
    outline = centre + 1.25 * (outline - centre)  # the margin must be in view too
    K, w, h = camera.camera_matrix, camera.width, camera.height
    grid = [(gx, gy) for gy in (0.25, 0.5, 0.75) for gx in (0.22, 0.5, 0.78)]
    poses = []
    while len(poses) < n:
        gx, gy = grid[len(poses) % len(grid)]
        z = rng.uniform(*distance)
        ray = np.linalg.solve(K, [gx * w, gy * h, 1.0])
        a = rng.uniform(0, 2 * np.pi)
        tilt = np.radians(rng.uniform(*tilt_deg)) * np.array([np.cos(a), np.sin(a), 0.0])
        R = cv2.Rodrigues(tilt)[0] @ cv2.Rodrigues(np.array([0.0, 0.0, np.radians(rng.uniform(-20, 20))]))[0]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = ray * z - R @ centre
        uv, _ = cv2.projectPoints(outline.reshape(-1, 1, 3), cv2.Rodrigues(R)[0], T[:3, 3].copy(), K,
                                  camera.dist_coeffs)
        uv = uv.reshape(-1, 2)
        if uv.min() >= 2 and uv[:, 0].max() <= w - 3 and uv[:, 1].max() <= h - 3:
            poses.append(T)
    return poses


def _shrink_for_fillpoly(poly: np.ndarray) -> np.ndarray:
    """Move the edges of polygons (q, n, 2) inward by what cv2.fillPoly adds.

    fillPoly fills every pixel an edge touches (measured: x from 10.3 to 20.3
    fills pixels 10 to 20), so a polygon grows by half a pixel square,
    0.5 (|n_x| + |n_y|) along an edge of unit normal n: black squares drawn
    so came out 0.125 px too large at 4x supersampling.
    """
    nxt = np.roll(poly, -1, axis=1)
    e = nxt - poly
    area = np.sum(poly[..., 0] * nxt[..., 1] - nxt[..., 0] * poly[..., 1], axis=1)
    # inward normal of edge i (from vertex i to i+1): left of e for counter-clockwise (area > 0)
    n = np.stack([-e[..., 1], e[..., 0]], axis=-1) * np.sign(area)[:, None, None]
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    d = 0.5 * (np.abs(n[..., 0]) + np.abs(n[..., 1]))
    # vertex i joins edges i-1 and i: move it so both lines shift by their own d (miter)
    n0, d0 = np.roll(n, 1, axis=1), np.roll(d, 1, axis=1)
    A = np.stack([n0, n], axis=-2)  # rows: the two normals
    b = np.stack([d0, d], axis=-1)
    det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    parallel = np.abs(det) < 1e-6
    A[parallel] = np.eye(2)  # collinear edges: solved below instead
    shift = np.linalg.solve(A, b[..., None])[..., 0]
    shift[parallel] = (n * d[..., None])[parallel]
    return poly + shift


@dataclass
class _Occlusion:
    name: str
    frames_left: int
    offset: np.ndarray  # occluder centre relative to the marker, in marker radii
    radius: float  # in marker radii


class SceneRenderer:
    """Renders frames of the robot for one camera.

    Parameters
    ----------
    camera : Camera
        With extrinsics.
    robot : tdcr.calib.robot.Robot
        Markers (colour, size) and disks (diameter) come from here.
    seed : int
        Everything random (texture, noise, occlusions) derives from it.
    occlusion_rate : float
        Probability per frame that an occlusion event starts (a grey object
        partly or wholly covering one marker for 2-12 frames, 7 on average:
        the default 0.004 covers part of some marker in ~3 % of frames). 0 disables.
    noise : float
        Sensor noise standard deviation (DN of 255).
    lighting_drift : float
        Relative amplitude of the slow gain drift (period 23 s).
    body_diameter : float
        Diameter of the drawn tube (m).
    n_noise_frames : int
        Precomputed noise fields cycled through (drawing fresh noise per frame costs more than rendering).
    """

    def __init__(self, camera: Camera, robot, seed: int = 0, *, occlusion_rate: float = 0.004,
                 noise: float = 2.0, lighting_drift: float = 0.06, body_diameter: float = 0.022,
                 n_noise_frames: int = 4):
        if camera.base2camera is None:
            raise InputError("SceneRenderer needs a camera with base2camera extrinsics")
        if not 0 <= occlusion_rate <= 1:
            raise InputError(f"occlusion_rate must be in [0, 1], got {occlusion_rate}")
        self.camera, self.robot = camera, robot
        self.rng = np.random.default_rng(seed)
        self.occlusion_rate, self.noise, self.lighting_drift = occlusion_rate, noise, lighting_drift
        self.body_diameter = body_diameter
        disk = [s.disk_diameter for s in robot.segments if s.disk_diameter]
        self.disk_diameter = disk[0] if disk else 0.08
        self.appearances = marker_appearances(robot)
        # each appearance kind has its drawer: draw(img, name, uv, depth, position, rotation) -> radius (px)
        self._drawers = {"colour_disc": self._draw_colour_disc, "aruco": self._draw_aruco}
        self.colours = {n: marker_bgr(a) for n, a in self.appearances.items() if a.kind == "colour_disc"}
        self._textures = {n: aruco_texture(a) for n, a in self.appearances.items() if a.kind == "aruco"}
        self.background = self._texture(camera.width, camera.height)
        self._pad = 64
        h, w = camera.height + self._pad, camera.width + self._pad
        if noise > 0:
            bank = self.rng.normal(128.0, noise, size=(n_noise_frames, h, w, 3))
            self._noise = np.clip(np.rint(bank), 0, 255).astype(np.uint8)
        else:
            self._noise = np.full((1, h, w, 3), 128, np.uint8)
        self._phase = self.rng.uniform(0, 2 * np.pi)
        self._events: list[_Occlusion] = []
        self._norm = None  # undistortion grid, made on the first ArUco frame

    # ------------------------------------------------------------ scene parts
    def _texture(self, w, h):
        """A static, low-saturation textured wall: multi-scale smooth noise plus a faint grid."""
        acc = np.full((h, w), 120.0, np.float32)
        for scale, amp in ((64, 30.0), (16, 14.0), (4, 6.0)):
            small = self.rng.normal(0, 1, (h // scale + 2, w // scale + 2)).astype(np.float32)
            acc += amp * cv2.resize(small, (w + 2 * scale, h + 2 * scale), interpolation=cv2.INTER_CUBIC)[
                scale:scale + h, scale:scale + w]
        gray = np.clip(acc, 20, 235)
        tint = np.array([1.02, 1.0, 0.96], np.float32)  # a warm grey: saturation stays far below the markers'
        img = np.clip(gray[..., None] * tint, 0, 255).astype(np.uint8)
        for x in range(0, w, 80):
            cv2.line(img, (x, 0), (x, h - 1), (95, 95, 92), 1, cv2.LINE_AA)
        for y in range(0, h, 80):
            cv2.line(img, (0, y), (w - 1, y), (95, 95, 92), 1, cv2.LINE_AA)
        return img

    def _fixed(self, uv):
        return np.rint(np.asarray(uv) * _ONE).astype(np.int32)

    def _draw_body(self, img, backbone):
        bb = np.asarray(backbone, dtype=np.float64)
        if bb.ndim == 3 and bb.shape[1:] == (4, 4):
            pts, xaxes = bb[:, :3, 3], bb[:, :3, 0]
        elif bb.ndim == 2 and bb.shape[1] == 3:
            pts = bb
            t = np.gradient(pts, axis=0)
            t /= np.linalg.norm(t, axis=1, keepdims=True)
            xaxes = np.cross([0.0, 1.0, 0.0], t)
        else:
            raise InputError(f"backbone_base must be (n, 4, 4) frames or (n, 3) points, got {bb.shape}")
        uv = project(self.camera, pts)
        depth = (pts @ self.camera.base2camera[2, :3] + self.camera.base2camera[2, 3])
        f = self.camera.focal_px
        thick = max(int(round(f * self.body_diameter / float(np.median(depth)))), 1)
        cv2.polylines(img, [self._fixed(uv).reshape(-1, 1, 2)], False, (188, 192, 196), thick, cv2.LINE_AA, _SHIFT)
        # disks at the section ends: every (n-1)/7-th point when the backbone is sampled that finely
        n_sec = next((s.n_sections for s in self.robot.segments if s.n_sections), 7)
        idx = np.unique(np.rint(np.linspace(0, len(pts) - 1, n_sec + 1)).astype(int))
        r = self.disk_diameter / 2
        ends = np.concatenate([pts[idx] - r * xaxes[idx], pts[idx] + r * xaxes[idx]])
        e_uv = self._fixed(project(self.camera, ends))
        k = len(idx)
        for a, b in zip(e_uv[:k], e_uv[k:]):
            cv2.line(img, tuple(a), tuple(b), (70, 72, 74), 5, cv2.LINE_AA, _SHIFT)

    @staticmethod
    def _disc(img, u, v, r, colour):
        """Blend an anti-aliased disc (coverage = clip(r + 0.5 - distance, 0, 1) at pixel centres)."""
        h, w = img.shape[:2]
        x0, x1 = max(int(math.floor(u - r - 2)), 0), min(int(math.ceil(u + r + 2)) + 1, w)
        y0, y1 = max(int(math.floor(v - r - 2)), 0), min(int(math.ceil(v + r + 2)) + 1, h)
        if x1 <= x0 or y1 <= y0:
            return
        xs = np.arange(x0, x1, dtype=np.float32) - np.float32(u)
        ys = np.arange(y0, y1, dtype=np.float32) - np.float32(v)
        d = np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2)
        cov = np.clip(r + 0.5 - d, 0.0, 1.0)[..., None]
        patch = img[y0:y1, x0:x1].astype(np.float32)
        img[y0:y1, x0:x1] = np.rint(patch + cov * (np.asarray(colour, np.float32) - patch)).astype(np.uint8)

    def _draw_colour_disc(self, img, name, uv, depth, position, rotation):
        """A colour disc facing the camera; returns its radius (px)."""
        r = self.camera.focal_px * self.appearances[name].diameter / 2 / depth
        self._disc(img, uv[0], uv[1], r, self.colours[name])
        return r

    def _draw_aruco(self, img, name, uv, depth, position, rotation, supersample: int = 2):
        """A printed ArUco patch on the marker's disk; returns half its square's side (px).

        The patch lies in the plane through the marker normal to its offset
        direction (facing out of the disk's rim), its rows running from the
        tip toward the base. Every pixel of a ``supersample`` x finer grid
        is undistorted to a ray (interpolated in :meth:`_normalised_grid`)
        and met with the patch plane (a homography from normalised
        coordinates to the texture), the texture is sampled there
        bilinearly (its cells about one fine pixel: a box filter) and the
        grid area-averaged back: edge pixels get their covered fraction
        and the drawn centre is the projected centre, lens distortion included.
        """
        cam, S = self.camera, int(supersample)
        tex, half = self._textures[name]
        off = np.asarray(self.robot.marker(name).offset)
        normal = rotation @ (off / np.linalg.norm(off) if np.linalg.norm(off) > 0 else np.array([0.0, -1.0, 0.0]))
        t = rotation[:, 2] - (rotation[:, 2] @ normal) * normal
        t /= np.linalg.norm(t)
        right, down = np.cross(t, normal), -t
        corners = position + half * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) @ np.stack([right, down])
        c_uv = project(cam, corners)
        h, w = img.shape[:2]
        x0, y0 = max(int(np.floor(c_uv[:, 0].min())) - 1, 0), max(int(np.floor(c_uv[:, 1].min())) - 1, 0)
        x1, y1 = min(int(np.ceil(c_uv[:, 0].max())) + 2, w), min(int(np.ceil(c_uv[:, 1].max())) + 2, h)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return 0.0
        Tc = cam.base2camera
        cc = corners @ Tc[:3, :3].T + Tc[:3, 3]
        N = tex.shape[0]
        H = cv2.getPerspectiveTransform((cc[:, :2] / cc[:, 2:]).astype(np.float32),
                                        np.float32([[-0.5, -0.5], [N - 0.5, -0.5], [N - 0.5, N - 0.5], [-0.5, N - 0.5]]))
        # texture coordinates at the frame's pixel centres (undistortion interpolated from the grid, then H) ...
        g = self._GRID
        X, Y = np.meshgrid((np.arange(x0, x1) / g).astype(np.float32), (np.arange(y0, y1) / g).astype(np.float32))
        xy = cv2.remap(self._normalised_grid(), X, Y, cv2.INTER_LINEAR).astype(np.float64)
        den = H[2, 0] * xy[..., 0] + H[2, 1] * xy[..., 1] + H[2, 2]
        m = np.stack([(H[0, 0] * xy[..., 0] + H[0, 1] * xy[..., 1] + H[0, 2]) / den,
                      (H[1, 0] * xy[..., 0] + H[1, 1] * xy[..., 1] + H[1, 2]) / den], -1).astype(np.float32)
        # ... and at the fine pixels: fine pixel i sits at frame coordinate (i + 0.5) / S - 0.5, cv2.resize's
        # alignment; the map is smooth (a homography of a smooth undistortion), bilinear between pixels is exact enough
        m_hi = cv2.resize(m, ((x1 - x0) * S, (y1 - y0) * S), interpolation=cv2.INTER_LINEAR)
        mx, my = m_hi[..., 0], m_hi[..., 1]
        hi = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        lo = cv2.resize(hi, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        ink, cov = lo[..., 0:1], lo[..., 1:2]  # premultiplied ink and coverage
        patch = img[y0:y1, x0:x1].astype(np.float32)
        img[y0:y1, x0:x1] = np.clip(np.rint(patch * (1.0 - cov) + ink), 0, 255).astype(np.uint8)
        return float(cam.focal_px * self.appearances[name].side / 2 / depth)

    _GRID = 4  # px between the samples of the undistortion grid

    def _normalised_grid(self) -> np.ndarray:
        """Normalised image coordinates of every 4th frame pixel, (rows, cols, 2) float32 (computed once).

        The undistortion is smooth: bilinear interpolation between samples 4 px
        apart is off by ~3e-4 px at the default camera's distortion.
        """
        if self._norm is None:
            g, cam = self._GRID, self.camera
            gx, gy = np.meshgrid(np.arange(0, cam.width + 2 * g, g, dtype=np.float64),
                                 np.arange(0, cam.height + 2 * g, g, dtype=np.float64))
            xy = cv2.undistortPoints(np.stack([gx, gy], -1).reshape(-1, 1, 2), cam.camera_matrix, cam.dist_coeffs,
                                     criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12))
            self._norm = xy.reshape(gx.shape + (2,)).astype(np.float32)
        return self._norm

    # ----------------------------------------------------------------- frames
    def render(self, marker_positions_base: dict, backbone_base, t_s: float, occlude=()):
        """Render one frame.

        Parameters
        ----------
        marker_positions_base : dict name -> array_like (3,)
            Marker centres in {B} (m).
        backbone_base : ndarray, shape (n, 4, 4) or (n, 3)
            Backbone frames (or points) base to tip, for the tube and disks.
        t_s : float
            Time (s), drives the lighting drift.
        occlude : iterable of str
            Markers to cover completely in this frame (on top of the random occlusions).

        Returns
        -------
        image_bgr : ndarray, shape (height, width, 3), uint8
        truth_px : dict name -> ndarray (2,)
            Drawn marker centres (px).
        occluded : dict name -> bool
            True where an occluder covers any part of the marker.
        """
        img = self.background.copy()
        self._draw_body(img, backbone_base)
        names = [n for n in marker_positions_base if n in self.appearances]
        P = np.array([marker_positions_base[n] for n in names], dtype=np.float64).reshape(-1, 3)
        uv = project(self.camera, P)
        depth = P @ self.camera.base2camera[2, :3] + self.camera.base2camera[2, 3]
        rot = (marker_rotations(self.robot, [n for n in names if n in self._textures], marker_positions_base,
                                backbone_base) if self._textures else {})
        truth, radius = {}, {}
        for k in np.argsort(-depth):  # far first
            n = names[k]
            draw = self._drawers[self.appearances[n].kind]
            radius[n] = draw(img, n, uv[k], depth[k], P[k], rot.get(n))
            truth[n] = uv[k].copy()
        occluded = {n: False for n in names}
        # random occlusion events: a grey object over part or all of one marker for a few frames
        if names and self.occlusion_rate > 0 and self.rng.random() < self.occlusion_rate:
            full = self.rng.random() < 0.5
            off = np.zeros(2) if full else self.rng.normal(0, 1, 2)
            if not full:
                off *= self.rng.uniform(1.0, 2.0) / np.linalg.norm(off)
            self._events.append(_Occlusion(names[self.rng.integers(len(names))], int(self.rng.integers(2, 13)),
                                           off, 1.6 if full else 1.2))
        for ev in self._events:
            if ev.name in truth:
                c = truth[ev.name] + ev.offset * radius[ev.name]
                R = ev.radius * radius[ev.name]
                cv2.circle(img, tuple(self._fixed(c)), int(round(R * _ONE)), (105, 108, 110), -1, cv2.LINE_AA, _SHIFT)
                for n in truth:
                    reach = radius[n] * (math.sqrt(2) if n in self._textures else 1.0)  # a square's corners
                    if np.hypot(*(truth[n] - c)) < R + reach:
                        occluded[n] = True
            ev.frames_left -= 1
        self._events = [e for e in self._events if e.frames_left > 0]
        for n in occlude:
            if n in truth:
                cv2.circle(img, tuple(self._fixed(truth[n])), int(round(1.8 * radius[n] * _ONE)), (105, 108, 110),
                           -1, cv2.LINE_AA, _SHIFT)
                occluded[n] = True
        gain = 1.0 + self.lighting_drift * math.sin(2 * math.pi * t_s / 23.0 + self._phase)
        return self._finish(img, gain), truth, occluded

    def _finish(self, img, gain):
        """Lighting gain and sensor noise in one pass: out = gain * img + noise - 128."""
        h, w = img.shape[:2]
        bank = self._noise[self.rng.integers(len(self._noise))]
        oy, ox = self.rng.integers(0, self._pad + 1, 2)
        return cv2.addWeighted(img, gain, bank[oy:oy + h, ox:ox + w], 1.0, -128.0)

    # ------------------------------------------------------------ calibration
    def render_board_view(self, board, board2camera, *, supersample: int = 4, passes: int = 4,
                          blur_px: float = 0.0) -> np.ndarray:
        """A calibration image of a board at the pose ``board2camera`` (4x4).

        Parameters
        ----------
        board : Chessboard or tdcr.tracking.calibration.CharucoBoard
            Anything with ``printed_quads()``: quads in the board plane, in
            painting order (white sheet first, then ink and white cells).
        board2camera : array_like, shape (4, 4)
        supersample : int
            Quads are drawn at this many times the resolution (edges
            subdivided 4 times, so distortion curves them) and
            area-downsampled.
        passes : int
            Draw ``passes`` x ``passes`` times, shifted by fractions of a
            high-resolution pixel, and average. cv2.fillPoly snaps each edge
            to whole pixels (and fills both end pixels), so one pass leaves
            edges on a 1/``supersample`` px staircase: measured on a straight
            edge, up to 0.25 px off at ``supersample`` 4, 0.07 px at 16;
            4 passes at 4 are the same grid as 16 (0.16 s CPU per 1280x720
            view). One pass calibrated the seed-0 views of
            tests/test_camera.py to 0.26 % in focal length, 4 passes to 0.03 %.
        blur_px : float
            Standard deviation of a Gaussian optical blur (px), applied before
            the sensor noise.

        Returns
        -------
        ndarray, shape (height, width, 3), uint8
        """
        cam = self.camera
        T = np.asarray(board2camera, dtype=np.float64)
        S, m = int(supersample), int(passes)
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        t = np.linspace(0, 1, 5)[:-1, None]
        quads = board.printed_quads()
        # every quad's 4 edges subdivided 4 times, projected in one call
        xy = np.stack([np.concatenate([q[k] + t * (q[(k + 1) % 4] - q[k]) for k in range(4)]) for q, _ in quads])
        pts = np.concatenate([xy, np.zeros(xy.shape[:2] + (1,))], axis=-1).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(pts, rvec, T[:3, 3].copy(), cam.camera_matrix, cam.dist_coeffs)
        # low-res pixel centre u sits at high-res coordinate (u + 0.5) S - 0.5
        hi_uv = _shrink_for_fillpoly((uv.reshape(len(quads), -1, 2) + 0.5) * S - 0.5)[:, :, None, :]
        runs, k = [], 0
        while k < len(quads):  # runs of one colour go to one fillPoly call (they never overlap)
            j = k
            while j < len(quads) and quads[j][1] == quads[k][1]:
                j += 1
            runs.append((k, j, 25 if quads[k][1] else 235))
            k = j
        acc = np.zeros((cam.height, cam.width), np.float32)
        for dy in (np.arange(m) + 0.5) / m - 0.5:
            for dx in (np.arange(m) + 0.5) / m - 0.5:
                fixed = np.rint((hi_uv + (dx, dy)) * _ONE).astype(np.int32)
                hi = np.full((cam.height * S, cam.width * S), 90, np.uint8)
                for k, j, value in runs:
                    cv2.fillPoly(hi, list(fixed[k:j]), value, cv2.LINE_8, _SHIFT)
                acc += cv2.resize(hi, (cam.width, cam.height), interpolation=cv2.INTER_AREA).astype(np.float32)
        lo = np.clip(np.rint(acc / (m * m)), 0, 255).astype(np.uint8)
        if blur_px > 0:
            lo = cv2.GaussianBlur(lo, (0, 0), blur_px)
        return self._finish(cv2.cvtColor(lo, cv2.COLOR_GRAY2BGR), 1.0)

    def render_target(self, target: BoardTarget) -> np.ndarray:
        """The base-fixed extrinsics target as this camera sees it."""
        return self.render_board_view(target.board, self.camera.base2camera @ target.target2base)
