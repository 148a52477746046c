"""``tdcr replay``: track a video (or a recording folder) into track.csv and a .rrd.

The per-frame pipeline is :mod:`tdcr.control.eyes` (also what a live or
virtual run uses); :func:`replay_video` adds the video, the progress bar, the
RTS smoothing pass, the CSV and rerun. A recording folder replays into
``REC/replay/``, so a run's own live ``track.csv`` is never overwritten.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tdcr.calib.robot import Robot, robot_from_dict
from tdcr.control.eyes import FrameTracker, MultiCameraTracker
from tdcr.control.recording import TrackWriter, camera_from_dict, read_csv_table, read_meta
from tdcr.control.robots import marker_appearances, open_robot
from tdcr.tracking.camera import Camera, load_camera
from tdcr.tracking.exceptions import FileFormatError, InputError
from tdcr.tracking.video import VideoReader

__all__ = ["ReplayResult", "replay_video", "replay_recording", "replay_source", "truth_error"]


@dataclass(frozen=True)
class ReplayResult:
    """What a replay wrote and how its frames went.

    Attributes
    ----------
    track_csv : Path
    rrd : Path or None
    n_frames, n_accepted, n_coasting, n_lost : int
        Frames tracked, with a measurement used, predicted only, lost.
    seconds : float
        Wall time.
    """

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
    readers = _open_readers(videos, cameras, frames_csv)
    eyes = (FrameTracker(cameras[0], robot, sigma_px=sigma_px, plane_std=plane_std) if len(cameras) == 1
            else MultiCameraTracker(cameras, robot, sigma_px=sigma_px))
    viz = None
    if rrd:
        from tdcr.control.viz import ReplayViz
        # replay.rrd.part, renamed with track.csv at the end: an interrupted replay over an earlier one
        # leaves the earlier pair as it was, never a new partial .rrd beside an old track.csv
        viz = ReplayViz(out / "replay.rrd.part", eyes.names, image_every=image_every)
    total = min(len(r) for r in readers) or None
    if max_frames is not None and total:
        total = min(total, max_frames)
    times = readers[0]._times
    # the smoothed tip needs the whole pass, so rows are written at the end: into a temporary file renamed
    # over track.csv, so an interrupted replay never leaves a half-written track.csv
    path = out / "track.csv"
    writer = TrackWriter(out / "track.csv.part", eyes.names, len(cameras), eyes.tip_name)
    t0 = time.perf_counter()
    bar = progress_bar(total, "replay", show=progress, unit="frame")
    try:
        rows, counts = _track(readers, eyes, writer, viz, bar, max_frames, times, frames_csv, videos[0])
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
    _write_smoothed(writer, rows, eyes)
    if viz is not None:
        os.replace(out / "replay.rrd.part", out / "replay.rrd")
    os.replace(writer.path, path)
    return ReplayResult(path, out / "replay.rrd" if rrd else None, len(rows), int(counts[0]), int(counts[1]),
                        int(counts[2]), seconds)


def _open_readers(videos, cameras, frames_csv) -> list:
    """One reader per video, checked against its camera (size, colour) and frames.csv (not fewer rows)."""
    # decoding overlaps tracking (one core each)
    readers = [VideoReader(v, frames_csv, prefetch=4 if len(videos) == 1 else 2) for v in videos]
    for rd, cam, v in zip(readers, cameras, videos):
        if rd.grayscale:
            raise InputError(f"{v}: a grayscale video (its three colour channels are equal); the markers are found "
                             "by their colour, so tracking needs the colour video")
        if (rd.width, rd.height) != cam.size:
            turned = (f" (the video is shown turned {rd.rotation_deg} degrees clockwise, from its metadata; the camera "
                      "was calibrated on frames turned otherwise)" if rd.rotation_deg % 180 == 90
                      and (rd.height, rd.width) == cam.size else "")
            raise InputError(f"{v}: the video is {rd.width}x{rd.height} px but its camera file says "
                             f"{cam.width}x{cam.height}{turned}")
        times = rd._times
        if times is not None and rd.frame_count and rd.frame_count > len(times):
            # more frames than timestamps: frames.csv is the earlier writer, so it is the wrong file, not a cut one
            raise FileFormatError(frames_csv, None, f"{len(times)} rows but {v} has {rd.frame_count} frames")
    return readers


def _track(readers, eyes, writer, viz, bar, max_frames, times, frames_csv, video) -> tuple[list, np.ndarray]:
    """Every frame set through the eyes: track.csv rows (not yet written) and counts (accepted, coasting, lost)."""
    rows = []
    counts = np.zeros(3, int)
    for items in zip(*readers):
        i, t_s, frame = items[0]
        if max_frames is not None and i >= max_frames:
            break
        if times is not None and i >= len(times):
            raise FileFormatError(frames_csv, None, f"{len(times)} rows but {video} has more frames "
                                  f"(at least {i + 1})")
        r = eyes.step(tuple(it[2] for it in items), t_s)
        fl = r.flags
        rows.append(writer.row(i, t_s, r, per_camera=eyes.last_detections))
        counts += [bool(fl.accepted), bool(fl.coasting), bool(fl.lost)]
        if viz is not None:
            uv = np.array([[r.detections[n].u, r.detections[n].v] for n in eyes.names])
            viz.log_frame(i, t_s, frame, uv, r.markers_base, r.tip, r.tip_std,
                          {"coasting": fl.coasting, "lost": fl.lost})
        bar.update(1)
    return rows, counts


def _write_smoothed(writer, rows, eyes) -> None:
    """The rows with the RTS-smoothed tip of the whole pass filled in, written and closed."""
    if rows:
        xs, _ = eyes.filter.smoothed()
        col = writer.columns.index("tip_smooth_x_m")
        for row, x in zip(rows, xs):
            row[col:col + 3] = list(x[:3])
    for row in rows:
        writer.write_row(row)
    writer.close()


def replay_recording(folder, out_dir=None, **kw) -> ReplayResult:
    """Replay a recording folder: camera and robot from ``recording.json``, times from ``frames.csv``.

    Keys read: ``robot`` (a robot TOML table), and either ``videos`` with
    ``cameras`` (one camera table per video: tracked together, triangulated)
    or ``camera`` with the folder's ``video.*``. Writes into ``REC/replay/``
    unless ``out_dir`` says otherwise.

    Parameters
    ----------
    folder : path
        The recording folder.
    out_dir : path, optional
        Default ``folder/replay``.
    **kw
        Passed to :func:`replay_video`.

    Returns
    -------
    ReplayResult
    """
    folder = Path(folder)
    meta_path = folder / "recording.json"
    meta = read_meta(folder)   # checks JSON and format_version
    for key in ("camera", "robot"):
        if key not in meta:
            raise FileFormatError(meta_path, key, "missing")
    robot = robot_from_dict(meta["robot"], meta_path)
    marker_appearances(robot, meta_path)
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
    """The CLI's entry: a recording folder, or a plain video with camera and robot files.

    Parameters
    ----------
    source : path
        A recording folder or a video file.
    camera : path, optional
        Camera file (a plain video).
    robot : path or str, optional
        Robot file or built-in name (a plain video).
    out : path, optional
        Output folder.
    **kw
        Passed to :func:`replay_video`.

    Returns
    -------
    ReplayResult
    """
    src = Path(source)
    if src.is_dir():
        if not (src / "recording.json").is_file():
            raise FileFormatError(src, "recording.json", "a folder to replay must be a recording (no recording.json)")
        return replay_recording(src, out, **kw)
    if camera is None or robot is None:
        raise InputError("a plain video needs --camera CAMERA.yaml and --robot ROBOT.toml")
    out = out if out is not None else src.with_name(src.stem + "_replay")
    return replay_video(src, load_camera(camera), open_robot(robot), out, **kw)


def truth_error(track_csv, truth_csv) -> dict | None:
    """How far a replay's filtered (and smoothed) tip is from a simulated rig's truth, frame by frame.

    The frames are matched by time (a replay of a recording folder keeps the recording's frame times);
    every frame where both the replayed tip and the truth are finite counts.

    Parameters
    ----------
    track_csv : path
        The replay's track.csv.
    truth_csv : path
        The recording's truth.csv (``t_s``, ``tip_x``, ``tip_y``, ``tip_z``).

    Returns
    -------
    dict or None
        ``frames`` (matched frames), ``filtered_rmse_m`` and ``smoothed_rmse_m`` (RMS of the 3D
        distance; the smoothed one NaN where the replay wrote none); None when no frame matched.

    Raises
    ------
    FileFormatError
        A table that is not a numeric CSV with those columns.
    """
    tc, td, _ = read_csv_table(Path(track_csv))
    uc, ud, _ = read_csv_table(Path(truth_csv))
    for path, cols, need in ((track_csv, tc, ["t_s", "tip_filt_x_m", "tip_filt_y_m", "tip_filt_z_m"]),
                             (truth_csv, uc, ["t_s", "tip_x", "tip_y", "tip_z"])):
        missing = [c for c in need if c not in cols]
        if missing:
            raise FileFormatError(Path(path), missing[0], f"missing column; expected {need}")
    t_track, t_truth = td[:, tc.index("t_s")], ud[:, uc.index("t_s")]
    if not len(t_track) or not len(t_truth):
        return None
    # nearest truth row for each replayed frame, kept when within half the median frame period
    j = np.clip(np.searchsorted(t_truth, t_track), 1, len(t_truth) - 1) if len(t_truth) > 1 else np.zeros(
        len(t_track), int)
    if len(t_truth) > 1:
        j = np.where(np.abs(t_truth[j - 1] - t_track) <= np.abs(t_truth[j] - t_track), j - 1, j)
    period = float(np.median(np.diff(t_truth))) if len(t_truth) > 1 else np.inf
    near = np.abs(t_truth[j] - t_track) <= 0.5 * period + 1e-9
    truth = ud[j][:, [uc.index(c) for c in ("tip_x", "tip_y", "tip_z")]]

    def rms(names):
        if not all(c in tc for c in names):
            return float("nan"), 0
        e = np.linalg.norm(td[:, [tc.index(c) for c in names]] - truth, axis=1)
        ok = near & np.isfinite(e)
        return (float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else float("nan")), int(ok.sum())
    filt, n = rms(["tip_filt_x_m", "tip_filt_y_m", "tip_filt_z_m"])
    if not n:
        return None
    smooth, _ = rms(["tip_smooth_x_m", "tip_smooth_y_m", "tip_smooth_z_m"])
    return {"frames": n, "filtered_rmse_m": filt, "smoothed_rmse_m": smooth}
