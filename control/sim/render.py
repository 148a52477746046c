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
  markers (an analytically anti-aliased disc in a small patch each, so the
  drawn centre is exactly the projected centre) are drawn per frame.

Calibration images: :meth:`SceneRenderer.render_board_view` draws a chessboard
at 4x resolution (polygons with sub-pixel ``shift``, edges subdivided so lens
distortion bends them) and area-downsamples it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from tdcr.tracking.camera import BoardTarget, Camera, Chessboard, project
from tdcr.tracking.exceptions import InputError

__all__ = ["SceneRenderer", "planar_cc_pose", "marker_bgr"]

_SHIFT = 4  # cv2 fixed-point bits: 1/16 px vertex resolution
_ONE = 1 << _SHIFT


def marker_bgr(marker) -> tuple[int, int, int]:
    """BGR colour (0..255) of a marker's ``hsv_center`` at full saturation and value.

    The centre of an HSV range is usually a dull colour near the range's low
    edge in S and V; a real marker is bright, so S and V are pushed toward
    the top of the range.

    Parameters
    ----------
    marker : Marker
        With ``hsv_center``.

    Returns
    -------
    tuple of int
        (B, G, R).
    """
    h, s, v = marker.hsv_center
    r = marker.hsv_ranges[0] if marker.hsv_ranges else (0, 0, 0, 180, 0, 255)
    s = 0.25 * s + 0.75 * r[4] * 0.95
    v = 0.25 * v + 0.75 * r[5] * 0.9
    px = np.array([[[h, s, v]]], dtype=np.uint8)
    return tuple(int(c) for c in cv2.cvtColor(px, cv2.COLOR_HSV2BGR)[0, 0])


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
    """A random calibration pose ``board2camera`` (4x4): tilted up to ~30 degrees, centred in view."""
    ang = rng.uniform(-0.5, 0.5, 3)
    ang[2] = rng.uniform(-0.3, 0.3)
    R = cv2.Rodrigues(ang)[0]
    c = np.array([(board.cols - 1) * board.square / 2, (board.rows - 1) * board.square / 2, 0])
    t = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.07, 0.07), rng.uniform(*distance)])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t - R @ c
    return T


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
        self.colours = {m.name: marker_bgr(m) for m in robot.markers}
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
        names = [n for n in marker_positions_base if n in self.colours]
        P = np.array([marker_positions_base[n] for n in names], dtype=np.float64).reshape(-1, 3)
        uv = project(self.camera, P)
        depth = P @ self.camera.base2camera[2, :3] + self.camera.base2camera[2, 3]
        f = self.camera.focal_px
        truth, radius = {}, {}
        for k in np.argsort(-depth):  # far first
            n = names[k]
            r = f * self.robot.marker(n).diameter / 2 / depth[k]
            self._disc(img, uv[k, 0], uv[k, 1], r, self.colours[n])
            truth[n] = uv[k].copy()
            radius[n] = r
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
                    if np.hypot(*(truth[n] - c)) < R + radius[n]:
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
    def render_board_view(self, board: Chessboard, board2camera, *, supersample: int = 4) -> np.ndarray:
        """A calibration image of a chessboard at the pose ``board2camera`` (4x4).

        The board has a one-square white margin; squares are drawn at
        ``supersample`` x resolution with edges subdivided 4 times (distortion
        curves them) and area-downsampled, so corners are accurate to ~0.01 px.
        """
        cam = self.camera
        T = np.asarray(board2camera, dtype=np.float64)
        S = int(supersample)
        W, H = cam.width * S, cam.height * S
        hi = np.full((H, W), 90, np.uint8)
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        tvec = T[:3, 3].copy()

        def proj(pts_board):
            uv, _ = cv2.projectPoints(np.asarray(pts_board, np.float64).reshape(-1, 1, 3), rvec, tvec,
                                      cam.camera_matrix, cam.dist_coeffs)
            # low-res pixel centre u sits at high-res coordinate (u + 0.5) S - 0.5
            return np.rint(((uv.reshape(-1, 2) + 0.5) * S - 0.5) * _ONE).astype(np.int32)

        def poly(x0, y0, x1, y1):
            t = np.linspace(0, 1, 5)[:-1]
            e = [np.stack([x0 + (x1 - x0) * t, np.full(4, y0)], 1), np.stack([np.full(4, x1), y0 + (y1 - y0) * t], 1),
                 np.stack([x1 - (x1 - x0) * t, np.full(4, y1)], 1), np.stack([np.full(4, x0), y1 - (y1 - y0) * t], 1)]
            xy = np.concatenate(e)
            return proj(np.concatenate([xy, np.zeros((len(xy), 1))], 1))

        sq = board.square
        cv2.fillPoly(hi, [poly(-2 * sq, -2 * sq, (board.cols + 1) * sq, (board.rows + 1) * sq).reshape(-1, 1, 2)],
                     235, cv2.LINE_8, _SHIFT)
        polys = []
        for j in range(-1, board.rows):
            for i in range(-1, board.cols):
                if (i + j) % 2 == 0:
                    polys.append(poly(i * sq, j * sq, (i + 1) * sq, (j + 1) * sq).reshape(-1, 1, 2))
        cv2.fillPoly(hi, polys, 25, cv2.LINE_8, _SHIFT)
        lo = cv2.resize(hi, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        return self._finish(cv2.cvtColor(lo, cv2.COLOR_GRAY2BGR), 1.0)

    def render_target(self, target: BoardTarget) -> np.ndarray:
        """The base-fixed extrinsics target as this camera sees it."""
        return self.render_board_view(target.board, self.camera.base2camera @ target.target2base)
