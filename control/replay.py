"""``tdcr replay``: track a video (or a recording folder) into track.csv and a .rrd.

Composes the robot description (tdcr.calib: marker colours, sizes and where
they sit) with tdcr.tracking (detector, camera, filter). The per-frame pipeline
is :class:`FrameTracker` (also what a live or virtual rig runs); :func:`replay_video`
adds the video, the progress bar, the RTS smoothing pass, the CSV and rerun.

Single camera: each marker's metric position is its pixel's ray intersected
with the plane the marker moves in. For a planar bend (phi = 0, bending about
the base y axis) a marker at local offset (ox, oy, oz) stays in the plane
y = oy of {B}; the robot file's offsets define the plane (the x-z plane
itself for oy = 0).
"""

from __future__ import annotations

import csv
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tdcr.calib.robot import Robot, load_robot, robot_from_dict
from tdcr.tracking.camera import Camera, camera_center, load_camera, plane_from_pixels, project, triangulate
from tdcr.tracking.exceptions import FileFormatError, InputError
from tdcr.tracking.filter import StepFlags, TipFilter, process_noise_from_speed
from tdcr.tracking.markers import Detection, MarkerSpec, MarkerTracker
from tdcr.tracking.video import VideoReader

__all__ = ["FrameTracker", "MultiCameraTracker", "FrameResult", "marker_specs", "replay_video", "replay_recording", "replay_source",
           "tip_speed_bound"]

_NORMAL = np.array([0.0, 1.0, 0.0])


def tip_speed_bound(robot: Robot) -> float:
    """An upper bound on the tip speed (m/s) from the actuator speed.

    theta = (2 / (N d)) sum Delta_i cos sigma_i, so one tendon at speed v turns
    the tip by 2 v / (N d) rad/s and antagonistic tendons at most double it;
    the tip moves at most ell * theta_dot.
    """
    seg = robot.segments[0]
    return 2 * 2 * robot.actuators.speed / (seg.n_tendons * seg.tendon_offset) * robot.length


def _straight_marker_positions(robot: Robot) -> dict[str, np.ndarray]:
    return {m.name: np.array([m.offset[0], m.offset[1], m.s + m.offset[2]]) for m in robot.markers}


def marker_specs(robot: Robot, camera: Camera) -> list[MarkerSpec]:
    """Tracker specs from the robot's markers; expected size from the straight pose's depth."""
    pos = _straight_marker_positions(robot)
    T = camera.base2camera
    specs = []
    for k, m in enumerate(robot.markers):
        d_px = None
        if T is not None:
            depth = float(T[2, :3] @ pos[m.name] + T[2, 3])
            d_px = camera.focal_px * m.diameter / depth if depth > 0 else None
        specs.append(MarkerSpec(m.name, m.hsv_ranges, d_px, k))
    return specs


@dataclass(frozen=True)
class FrameResult:
    """One tracked frame.

    Attributes
    ----------
    detections : dict name -> Detection
    markers_base : ndarray, shape (n_markers, 3)
        Metric marker positions in {B} (m), NaN where not detected.
    tip : ndarray, shape (3,)
        Filtered tip (m), NaN before the first detection.
    tip_std : ndarray, shape (3,)
        Its standard deviation (m).
    flags : StepFlags
    """

    detections: dict
    markers_base: np.ndarray
    tip: np.ndarray
    tip_std: np.ndarray
    flags: StepFlags


class FrameTracker:
    """Detector + plane intersection + tip filter for one camera.

    Parameters
    ----------
    camera : Camera
        With extrinsics.
    robot : Robot
        Markers with HSV ranges; the ``tip`` marker (else the most distal) is filtered.
    sigma_px : float
        Centroid noise of a perfect detection (px); lower quality inflates it
        as sigma_px (1 + ((1 - quality) / 0.1)^2) (a partly covered marker's
        centroid moves toward the visible part by up to about a radius times
        the covered fraction; the gate then rejects it).
    q : float or None
        Filter process noise density (m^2/s^3); default from :func:`tip_speed_bound`.
    max_marker_misses : int
        Frames a non-tip marker is searched around its last position before a full-frame search.
    history : bool
        Keep the filter's per-frame history for the RTS smoother (replay); live runs pass False.
    max_coast : int
        Frames without a tip measurement before the filter's track is lost.
    plane_std : float
        How far (m, 1 sigma) the markers may be off their plane: tilt of the
        base, twist of the tendon pattern, out-of-plane bending. It enters the
        measurement covariance along the ray (default 2 mm; the virtual rig's
        drawn parameters put the tip 1.7-3.1 mm off the nominal plane).
    min_update_quality : float
        Tip detections below this quality (partly covered) do not update the
        filter, which coasts instead (flagged); a lost track takes any detection.
    """

    def __init__(self, camera: Camera, robot: Robot, *, sigma_px: float = 0.05, q: float | None = None,
                 max_marker_misses: int = 5, max_coast: int = 30, plane_std: float = 2e-3,
                 min_update_quality: float = 0.8, history: bool = True):
        if camera.base2camera is None:
            raise InputError("replay needs a camera file with base2camera (run the extrinsics calibration)")
        if not robot.markers:
            raise InputError(f"robot {robot.name!r} has no markers to track")
        for m in robot.markers:
            if not m.hsv_ranges:
                raise InputError(f"marker {m.name!r} has no hsv_ranges in the robot file")
        self.camera, self.robot = camera, robot
        self.specs = marker_specs(robot, camera)
        self.names = [s.name for s in self.specs]
        tip = robot.tip_marker
        self.tip_name = tip.name
        self.tip_index = self.names.index(tip.name)
        self.planes = {m.name: np.array([0.0, m.offset[1], 0.0]) for m in robot.markers}
        base_px = project(camera, np.array([0.0, robot.markers[0].offset[1], 0.0]))
        self.tracker = MarkerTracker(self.specs, chain_start_px=base_px)
        self.sigma_px = float(sigma_px)
        if not plane_std >= 0:
            raise InputError(f"plane_std must be >= 0 m, got {plane_std}")
        self.plane_std = float(plane_std)
        self.min_update_quality = float(min_update_quality)
        self._center = camera_center(camera)
        q = q if q is not None else process_noise_from_speed(tip_speed_bound(robot), 1.0)
        self.filter = TipFilter(q, max_coast=max_coast, history=history)
        self.max_marker_misses = int(max_marker_misses)
        self._last = {n: None for n in self.names}
        self._misses = {n: 0 for n in self.names}
        self._t = None
        self._radius_px = {s.name: (s.diameter_px or 10.0) / 2 for s in self.specs}

    def _tip_prediction(self):
        f = self.filter
        if f.lost:
            return None
        p = f.position
        uv = project(self.camera, np.stack([p, p + f.position_std * [1, 0, 0], p + f.position_std * [0, 0, 1]]))
        spread = float(np.max(np.abs(uv[1:] - uv[0])))  # 1 sigma in px along the plane's axes
        hw = 0.5 * 2 * self._radius_px[self.tip_name] + 6 + 3 * spread
        if hw > 0.25 * self.camera.width:
            return None  # so uncertain that a full-frame search is as good
        return (uv[0, 0], uv[0, 1], hw)

    def measurement(self, name: str, det: Detection):
        """Metric position (3,) and covariance (3, 3) of one detection on its plane."""
        P = plane_from_pixels(self.camera, self._jacobian_pixels(det), self.planes[name], _NORMAL)
        return P[0], self._covariance(det, P)

    _H_PX = 0.5

    def _jacobian_pixels(self, det):
        h = self._H_PX
        return np.array([[det.u, det.v], [det.u + h, det.v], [det.u, det.v + h]])

    def _covariance(self, det, P):
        # clean detections have quality ~0.97-0.99; below ~0.9 part of the marker
        # is missing and its centroid is biased by up to r x the missing fraction
        sig = self.sigma_px * (1.0 + ((1.0 - det.quality) / 0.1) ** 2)
        J = (P[1:] - P[0]).T / self._H_PX  # (3, 2) metres per px
        # a marker delta off its plane is seen where its ray meets the plane:
        # displaced by delta d / (d . n) along the ray d, not along the normal
        d = P[0] - self._center
        a = d / (d @ _NORMAL)
        return sig ** 2 * J @ J.T + self.plane_std ** 2 * np.outer(a, a) + 1e-14 * np.eye(3)

    def step(self, image_bgr, t_s: float) -> FrameResult:
        """Track one frame taken at time ``t_s`` (s)."""
        dt = 0.0 if self._t is None else max(float(t_s) - self._t, 0.0)
        self._t = float(t_s)
        f = self.filter
        f.predict(dt)
        preds = {}
        for n in self.names:
            if n == self.tip_name:
                preds[n] = self._tip_prediction()
            elif self._last[n] is not None and self._misses[n] <= self.max_marker_misses:
                preds[n] = self._last[n]
        dets = self.tracker.detect(image_bgr, preds)
        markers = np.full((len(self.names), 3), np.nan)
        for n in self.names:
            d = dets[n]
            if d.ok:
                self._last[n] = (d.u, d.v)
                self._misses[n] = 0
            else:
                self._misses[n] += 1
        # one ray-plane call per plane for all markers (and the tip's two Jacobian pixels)
        tip = dets[self.tip_name]
        tip_P = None
        for plane in {tuple(p) for p in self.planes.values()}:
            ks = [k for k, n in enumerate(self.names) if dets[n].ok and tuple(self.planes[n]) == plane]
            if not ks:
                continue
            uv = [[dets[self.names[k]].u, dets[self.names[k]].v] for k in ks]
            with_tip = self.tip_index in ks
            if with_tip:
                uv += list(self._jacobian_pixels(tip)[1:])
            P = plane_from_pixels(self.camera, np.array(uv), np.array(plane), _NORMAL)
            markers[ks] = P[:len(ks)]
            if with_tip:
                tip_P = np.concatenate([markers[self.tip_index][None], P[len(ks):]])
        if tip_P is not None and np.all(np.isfinite(tip_P)) and (f.lost or tip.quality >= self.min_update_quality):
            f.update(tip_P[0], self._covariance(tip, tip_P))
        else:
            # a partly covered tip (quality below ~0.8) is biased by up to a
            # radius; coasting on a good velocity is more accurate, and flagged
            f.miss()
        return FrameResult(dets, markers, f.position, f.position_std, f.last)


class MultiCameraTracker:
    """Detector per camera + triangulation + tip filter: 3D without the plane assumption.

    Parameters
    ----------
    cameras : sequence of Camera (>= 2), with extrinsics in the same base frame
    robot : Robot
    sigma_px, q, max_marker_misses, max_coast
        As for :class:`FrameTracker`.
    """

    def __init__(self, cameras, robot: Robot, *, sigma_px: float = 0.05, q: float | None = None,
                 max_marker_misses: int = 5, max_coast: int = 30, history: bool = True):
        self.cameras = list(cameras)
        if len(self.cameras) < 2:
            raise InputError("MultiCameraTracker needs >= 2 cameras; use FrameTracker for one")
        # one FrameTracker per camera for detection and its per-camera bookkeeping; the filter is shared
        self.views = [FrameTracker(c, robot, sigma_px=sigma_px, q=q, max_marker_misses=max_marker_misses,
                                   max_coast=max_coast, history=history) for c in self.cameras]
        self.names = self.views[0].names
        self.tip_name, self.tip_index = self.views[0].tip_name, self.views[0].tip_index
        self.filter = self.views[0].filter
        self.sigma_px = float(sigma_px)
        self._t = None

    def step(self, images_bgr, t_s: float) -> FrameResult:
        """Track one synchronised set of frames (one per camera) taken at ``t_s`` (s)."""
        if len(images_bgr) != len(self.cameras):
            raise InputError(f"expected {len(self.cameras)} images, got {len(images_bgr)}")
        dt = 0.0 if self._t is None else max(float(t_s) - self._t, 0.0)
        self._t = float(t_s)
        f = self.filter
        f.predict(dt)
        dets = []
        for view in self.views:
            preds = {}
            for n in self.names:
                if n == self.tip_name:
                    preds[n] = view._tip_prediction()
                elif view._last[n] is not None and view._misses[n] <= view.max_marker_misses:
                    preds[n] = view._last[n]
            d = view.tracker.detect(np.asarray(images_bgr[len(dets)]), preds)
            for n in self.names:
                if d[n].ok:
                    view._last[n] = (d[n].u, d[n].v)
                    view._misses[n] = 0
                else:
                    view._misses[n] += 1
            dets.append(d)
        m = len(self.cameras)
        markers = np.full((len(self.names), 3), np.nan)
        both = [k for k, n in enumerate(self.names) if all(d[n].ok for d in dets)]
        if both:
            uv = np.array([[[d[self.names[k]].u, d[self.names[k]].v] for k in both] for d in dets])  # (m, K, 2)
            markers[both] = triangulate(self.cameras, uv)
        tip = [d[self.tip_name] for d in dets]
        if all(t.ok for t in tip):
            # Jacobian of the triangulated tip w.r.t. each camera's pixel, all perturbations in one call
            h = 0.5
            base = np.array([[t.u, t.v] for t in tip])  # (m, 2)
            uv = np.repeat(base[:, None, :], 1 + 2 * m, axis=1)
            for c in range(m):
                uv[c, 1 + 2 * c, 0] += h
                uv[c, 2 + 2 * c, 1] += h
            X = triangulate(self.cameras, uv)  # (1 + 2m, 3)
            J = (X[1:] - X[0]).T / h  # (3, 2m)
            sig = np.repeat([self.sigma_px * (1.0 + ((1.0 - t.quality) / 0.1) ** 2) for t in tip], 2)
            R = (J * sig ** 2) @ J.T + 1e-14 * np.eye(3)  # a floor keeps R invertible
            f.update(X[0], R)
        else:
            f.miss()
        merged = {n: max((d[n] for d in dets), key=lambda x: x.quality) for n in self.names}
        self.last_detections = dets  # per camera, for logging (FrameResult carries the merged ones)
        return FrameResult(merged, markers, f.position, f.position_std, f.last)


def _header(names):
    cols = ["frame", "t_s"]
    for n in names:
        cols += [f"{n}_u_px", f"{n}_v_px", f"{n}_quality", f"{n}_x_m", f"{n}_y_m", f"{n}_z_m"]
    cols += ["tip_filt_x_m", "tip_filt_y_m", "tip_filt_z_m", "tip_filt_sx_m", "tip_filt_sy_m", "tip_filt_sz_m",
             "tip_smooth_x_m", "tip_smooth_y_m", "tip_smooth_z_m",
             "detected", "accepted", "gated", "coasting", "lost", "reacquired", "nis"]
    return cols


@dataclass(frozen=True)
class ReplayResult:
    track_csv: Path
    rrd: Path | None
    n_frames: int
    n_accepted: int
    n_coasting: int
    n_lost: int
    seconds: float


def replay_video(video, camera: Camera, robot: Robot, out_dir, *, frames_csv=None, rrd: bool = True,
                 image_every: int = 10, max_frames: int | None = None, progress: bool | None = None,
                 sigma_px: float = 0.05, plane_std: float = 2e-3) -> ReplayResult:
    """Track a video; write ``out_dir/track.csv`` and ``out_dir/replay.rrd``.

    Parameters
    ----------
    video : path
    camera, robot : Camera, Robot
    out_dir : path
        Created if missing.
    frames_csv : path or None
        Frame timestamps (``frame,t_s``); else from the container.
    rrd : bool
        Write the rerun file.
    image_every : int
        Log every n-th frame's image to rerun (0: none).
    max_frames : int or None
        Stop after this many frames.
    progress : bool or None
        Progress: a bar on a terminal, plain lines every 10 % otherwise (None, the default); True: a bar; False: none.
    sigma_px, plane_std : float
        See :class:`FrameTracker`.
    """
    from tdcr.control.console import progress_bar

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    videos = list(video) if isinstance(video, (list, tuple)) else [video]
    cameras = list(camera) if isinstance(camera, (list, tuple)) else [camera]
    if len(videos) != len(cameras):
        raise InputError(f"{len(videos)} videos but {len(cameras)} cameras")
    # decoding overlaps tracking (one core each)
    readers = [VideoReader(v, frames_csv, prefetch=4 if len(videos) == 1 else 2) for v in videos]
    if len(cameras) == 1:
        ft = FrameTracker(cameras[0], robot, sigma_px=sigma_px, plane_std=plane_std)
    else:
        ft = MultiCameraTracker(cameras, robot, sigma_px=sigma_px)
    for rd, cam, v in zip(readers, cameras, videos):
        if (rd.width, rd.height) != cam.size:
            raise InputError(f"{v}: the video is {rd.width}x{rd.height} px but its camera says "
                             f"{cam.width}x{cam.height}")
    viz = None
    if rrd:
        from tdcr.control.viz import ReplayViz
        viz = ReplayViz(out / "replay.rrd", ft.names, image_every=image_every)
    total = min(len(r) for r in readers) or None
    if max_frames is not None and total:
        total = min(total, max_frames)
    for reader, v in zip(readers, videos):
        times = reader._times
        if times is not None and reader.frame_count and reader.frame_count > len(times):
            # more frames than timestamps: frames.csv is the earlier writer, so it is the wrong file, not a cut one
            raise FileFormatError(frames_csv, None, f"{len(times)} rows but {v} has {reader.frame_count} frames")
    rows = []
    t0 = time.perf_counter()
    bar = progress_bar(total, "replay", show=progress, unit="frame")
    try:
        for items in zip(*readers):
            i, t_s, frame = items[0]
            if max_frames is not None and i >= max_frames:
                break
            if times is not None and i >= len(times):
                raise FileFormatError(frames_csv, None, f"{len(times)} rows but {videos[0]} has more frames "
                                      f"(at least {i + 1})")
            r = ft.step(frame if len(items) == 1 else [it[2] for it in items], t_s)
            uv = np.array([[r.detections[n].u, r.detections[n].v] for n in ft.names])
            row = [i, t_s]
            for k, n in enumerate(ft.names):
                d = r.detections[n]
                row += [d.u, d.v, d.quality, *r.markers_base[k]]
            fl = r.flags
            row += [*r.tip, *r.tip_std, np.nan, np.nan, np.nan,
                    int(r.detections[ft.tip_name].ok), int(fl.accepted), int(fl.gated), int(fl.coasting),
                    int(fl.lost), int(fl.reacquired), fl.nis]
            rows.append(row)
            if viz is not None:
                viz.log_frame(i, t_s, frame, uv, r.markers_base, r.tip, r.tip_std,
                              {"coasting": fl.coasting, "lost": fl.lost})
            bar.update(1)
    finally:
        bar.close()
        for rd in readers:
            rd.close()
        if viz is not None:
            viz.close()
    seconds = time.perf_counter() - t0
    if times is not None and len(rows) < len(times) and (max_frames is None or len(rows) < max_frames):
        # a run killed mid-frame (or a video cut short): tracked up to the last complete frame
        print(f"tdcr replay: warning: {frames_csv} has {len(times)} rows but {videos[0]} has {len(rows)} "
              f"complete frames; tracked those {len(rows)}", file=sys.stderr)
    if rows:
        xs, _ = ft.filter.smoothed()
        col = _header(ft.names).index("tip_smooth_x_m")
        for row, x in zip(rows, xs):
            row[col:col + 3] = list(x[:3])
    path = out / "track.csv"
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(_header(ft.names))
        for row in rows:
            w.writerow([f"{v:.9g}" if isinstance(v, float) else v for v in row])
    flags = np.array([[r[-6], r[-4], r[-3]] for r in rows]) if rows else np.zeros((0, 3))
    return ReplayResult(path, out / "replay.rrd" if rrd else None, len(rows), int(flags[:, 0].sum()),
                        int(flags[:, 1].sum()), int(flags[:, 2].sum()), seconds)


def camera_from_dict(d: dict, path=None) -> Camera:
    """A Camera from recording.json's ``camera`` table (camera_matrix, dist_coeffs, width, height, base2camera)."""
    try:
        return Camera(np.asarray(d["camera_matrix"], float), np.asarray(d["dist_coeffs"], float),
                      int(d["width"]), int(d["height"]),
                      None if d.get("base2camera") is None else np.asarray(d["base2camera"], float))
    except KeyError as e:
        raise FileFormatError(path, f"camera.{e.args[0]}", "missing") from None
    except (TypeError, ValueError) as e:
        raise FileFormatError(path, "camera", str(e)) from None


def replay_recording(folder, out_dir=None, **kw) -> ReplayResult:
    """Replay a recording folder: camera and robot from ``recording.json``, times from ``frames.csv``.

    Keys read: ``robot`` (a robot TOML table), and either ``videos`` with
    ``cameras`` (one camera table per video: tracked together, triangulated)
    or ``camera`` with the folder's ``video.*``. Writes into ``REC/replay/``
    unless ``out_dir`` says otherwise.
    """
    folder = Path(folder)
    meta_path = folder / "recording.json"
    from tdcr.control.recording import read_meta
    meta = read_meta(folder)   # checks JSON and format_version
    for key in ("camera", "robot"):
        if key not in meta:
            raise FileFormatError(meta_path, key, "missing")
    robot = robot_from_dict(meta["robot"], meta_path)
    if meta.get("videos"):
        # a multi-camera recording: one video per camera, tracked together (triangulated)
        videos = [folder / v for v in meta["videos"]]
        missing = [v.name for v in videos if not v.is_file()]
        if missing:
            raise FileFormatError(meta_path, "videos", f"listed but missing in the folder: {missing}")
        cams = meta.get("cameras") or [meta["camera"]]
        if len(cams) != len(videos):
            raise FileFormatError(meta_path, "cameras", f"{len(cams)} cameras for {len(videos)} videos")
        cameras = [camera_from_dict(c, meta_path) for c in cams]
    else:
        videos = sorted(p for p in folder.glob("video.*"))
        if not videos:
            raise FileFormatError(folder, "video.*", "no video file in the recording folder")
        videos, cameras = videos[:1], [camera_from_dict(meta["camera"], meta_path)]
    frames_csv = folder / "frames.csv"
    # into REC/replay/ by default: a live run's own track.csv is never overwritten
    return replay_video(videos if len(videos) > 1 else videos[0], cameras if len(cameras) > 1 else cameras[0],
                        robot, out_dir or folder / "replay",
                        frames_csv=frames_csv if frames_csv.is_file() else None, **kw)


def replay_source(source, *, camera=None, robot=None, out=None, **kw) -> ReplayResult:
    """The CLI's entry: a recording folder, or a plain video with camera and robot files."""
    src = Path(source)
    if src.is_dir():
        if not (src / "recording.json").is_file():
            raise FileFormatError(src, "recording.json", "a folder to replay must be a recording (no recording.json)")
        return replay_recording(src, out, **kw)
    if camera is None or robot is None:
        raise InputError("a plain video needs --camera CAMERA.yaml and --robot ROBOT.toml")
    out = out if out is not None else src.with_name(src.stem + "_replay")
    return replay_video(src, load_camera(camera), load_robot(robot), out, **kw)
