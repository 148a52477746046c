"""``tdcr session``: the calibration session, end to end.

camera calibration -> excitation run -> model fit -> the test trajectory in
each mode (open loop with the nominal model, open loop with the calibrated
model, closed loop on the tracked tip) -> report.

Every run is a recording (DESIGN.md, "Recording format") in its own folder of
the session folder, tracked live (``track.csv``), and the session writes
``fit.json``, ``report.json`` (atomically), ``report.md``, two plots and one
rerun file. Composes the rig (virtual by default), tdcr.tracking (the eyes),
tdcr.calib (the model and its fit) and the controllers.

Layout of a session folder::

    SESSION/
      cameras/camera0.yaml ...     calibrated cameras (OpenCV FileStorage)
      excitation/                  a recording: the fit's data
      open_loop_nominal/ open_loop_calibrated/ closed_loop/   recordings
      fit.json  report.json  report.md  trajectories.png  errors.png  session.rrd
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from tdcr.calib.fit import FitSpec, evaluate, fit, split
from tdcr.calib.model import CalibratedModel
from tdcr.calib.robot import Robot
from tdcr.control.controllers import Limits, OpenLoop, make_controller
from tdcr.control.exceptions import InputError, RigFault
from tdcr.control.metrics import settled_errors, summarise
from tdcr.control.recording import RecordingWriter, _write_json_atomic
from tdcr.control.trajectories import Trajectory, _from_arcs, trajectory as named_trajectory

log = logging.getLogger(__name__)

__all__ = ["SessionOptions", "Faults", "run_session", "run_trajectory", "RunResult", "MODES",
           "excitation_trajectory", "StallDetector"]

MODES = ("open_loop_nominal", "open_loop_calibrated", "closed_loop")


@dataclass(frozen=True)
class Faults:
    """Faults injected into a virtual run (tests and demonstrations).

    lost_tracking : (t_start_s, duration_s) or None
        The tip marker is covered in every camera.
    stall : (tendon, t_start_s) or None
        That actuator seizes (stops turning) from then on.
    """

    lost_tracking: tuple | None = None
    stall: tuple | None = None


@dataclass(frozen=True)
class SessionOptions:
    """What a session does; every CLI flag of ``tdcr session`` lands here.

    Attributes
    ----------
    seed : int
        The virtual rig's seed (true parameters, noise, occlusions).
    fps : float
        Camera frame rate (Hz); control runs once per frame. 15 by default (the
        rig's own default is 30): the seed's test holds each sample 2 s, so
        15 Hz is 30 control updates a hold, and the whole session fits in
        the 3 minutes a session should take on 2 cores.
    n_cameras : int
        1: the seed's planar measurement (ray-plane); 2: triangulated 3D.
    trajectory : str
        A named trajectory (``seed``, ``p2p``, ``circle``) or a CSV path.
    controller : str
        Closed-loop controller: ``pi``, ``resolved_rate`` or ``broyden``.
    kind : str
        Backbone model fitted and used: ``extensible`` or ``inextensible``.
    excitation_samples : int
        Configurations held during the excitation run.
    hold_s : float
        Hold per excitation configuration (s).
    quick : int
        0 for the full session; N > 0 for a shortened one (every N-th sample of
        the trajectory, half the excitation, fewer board views): CI, demos.
    modes : tuple of str
    video : bool
        Record videos (one per camera).
    codec : str
        Video codec (tdcr.tracking.video.CODECS): H264 by default, about 4 kB a
        camera frame against 120 kB for JPEG at the same replay accuracy
        (table and method in docs/vision.md); JPEG and the others stay selectable.
    rerun : bool
        Write ``session.rrd``.
    image_every : int
        Log every n-th camera frame to rerun.
    faults : Faults
        Injected into the closed-loop run.
    progress : bool or None
        Progress bars (default: when stderr is a terminal).
    workers : int
        Processes for the test runs of a virtual session (they are independent given the fit).
    lead_in_s : float
        Extra hold of every run's first sample, to reach the start pose (s).
    """

    seed: int = 0
    fps: float = 15.0
    n_cameras: int = 2
    trajectory: str = "seed"
    controller: str = "pi"
    kind: str = "extensible"
    excitation_samples: int = 36
    hold_s: float = 1.2
    quick: int = 0
    modes: tuple = MODES
    codec: str = "H264"
    video: bool = True
    rerun: bool = True
    image_every: int = 15
    faults: Faults = field(default_factory=Faults)
    progress: bool | None = None
    workers: int = 2
    lead_in_s: float = 3.0

    def __post_init__(self):
        if self.n_cameras not in (1, 2, 3):
            raise InputError(f"--cameras must be 1, 2 or 3, got {self.n_cameras}")
        for m in self.modes:
            if m not in MODES:
                raise InputError(f"unknown mode {m!r}; modes are {MODES}")
        if not self.fps > 0:
            raise InputError(f"--fps must be > 0, got {self.fps}")
        from tdcr.tracking.video import CODECS
        if self.codec not in CODECS:
            raise InputError(f"--codec must be one of {sorted(CODECS)}, got {self.codec!r}")
        if int(self.quick) != self.quick or self.quick < 0:
            raise InputError(f"--quick takes a whole number of samples to step by, got {self.quick!r}")
        if self.kind not in ("extensible", "inextensible"):
            raise InputError(f"--kind must be extensible or inextensible, got {self.kind!r}")


# ----------------------------------------------------------------- the rig

def virtual_cameras(robot: Robot, n: int):
    """The virtual rig's true cameras: the first faces the bending plane, the others turned about z."""
    from tdcr.tracking.camera import default_camera
    azimuths = (0.0, 55.0, -55.0)[:n]
    return [default_camera(robot, azimuth_deg=a) for a in azimuths]


class _MultiRenderer:
    """One SceneRenderer per camera behind the VirtualRig's renderer callable; injects occlusions."""

    def __init__(self, renderers, robot, faults: Faults):
        self.renderers = renderers
        self.tip = robot.tip_marker.name
        self.faults = faults

    def __call__(self, markers, backbone, t_s):
        occlude = ()
        lt = self.faults.lost_tracking
        if lt is not None and lt[0] <= t_s < lt[0] + lt[1]:
            occlude = (self.tip,)
        outs = [r.render(markers, backbone, t_s, occlude=occlude) for r in self.renderers]
        return tuple(o[0] for o in outs), [o[1] for o in outs], [o[2] for o in outs]


def make_virtual_rig(robot: Robot, opts: SessionOptions, faults: Faults | None = None):
    """A VirtualRig with ``opts.n_cameras`` rendered cameras; frames come as a tuple, one per camera."""
    from tdcr.control.render import SceneRenderer
    from tdcr.control.virtual_rig import VirtualRig
    cams = virtual_cameras(robot, opts.n_cameras)
    renderers = [SceneRenderer(c, robot, seed=opts.seed * 100 + k) for k, c in enumerate(cams)]
    rig = VirtualRig(robot, seed=opts.seed, fps=opts.fps, renderer=_MultiRenderer(renderers, robot, faults or Faults()),
                     camera=cams[0])
    rig.true_cameras = cams
    rig.renderers = renderers
    return rig


# ------------------------------------------------------- camera calibration

def calibrate_cameras(rig, robot: Robot, out: Path, *, n_views: int, seed: int) -> tuple[list, dict]:
    """Intrinsics from rendered chessboard views, extrinsics from the base-fixed target, per camera.

    Returns the calibrated cameras (what tracking uses from now on: never the
    rig's true cameras) and a report with the errors against the truth.
    """
    from tdcr.control.render import board_pose
    from tdcr.tracking.camera import (Chessboard, calibrate_intrinsics, camera_center, default_target,
                                      extrinsics_from_target, save_camera)
    out.mkdir(parents=True, exist_ok=True)
    board = Chessboard(9, 6, 0.025)
    target = default_target(robot.length, robot.markers[0].offset[1] if robot.markers else 0.0)
    rng = np.random.default_rng(seed)
    cams, report = [], []
    for k, (true, renderer) in enumerate(zip(rig.true_cameras, rig.renderers)):
        views = [renderer.render_board_view(board, board_pose(rng, board)) for _ in range(n_views)]
        cam, rep = calibrate_intrinsics(views, board)
        T = extrinsics_from_target(cam, renderer.render_target(target), target)
        cam = cam.with_extrinsics(T)
        save_camera(cam, out / f"camera{k}.yaml")
        cams.append(cam)
        R_err = true.base2camera[:3, :3].T @ T[:3, :3]
        report.append({
            "camera": k, "views_used": len(rep.used), "views_rejected": len(rep.rejected),
            "reprojection_rms_px": float(rep.rms_px),
            "focal_error_rel": float(cam.focal_px / true.focal_px - 1),
            "rotation_error_deg": float(np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)))),
            "centre_error_m": float(np.linalg.norm(camera_center(cam) - camera_center(true))),
        })
    return cams, {"cameras": report}


def make_eyes(cameras, robot: Robot):
    """The live per-frame tracker: ray-plane for one camera, triangulation for more.

    Live runs never smooth, so the filter keeps no per-frame history.
    """
    from tdcr.control.replay import FrameTracker, MultiCameraTracker
    if len(cameras) == 1:
        return FrameTracker(cameras[0], robot, history=False)
    return MultiCameraTracker(cameras, robot, history=False)


# ------------------------------------------------------------ trajectories

def excitation_trajectory(robot: Robot, n_samples: int, hold_s: float) -> Trajectory:
    """Configurations that excite every parameter: bends in all directions and lengths.

    A spiral in (theta, phi) from straight to the seed's bend (so consecutive
    configurations are close: the actuators are slow), with the arc length
    shortened by 0 to 5 % (the common mode the extensible model needs). Only
    shortened: a spring backbone works in compression, and lengthening past
    its free length slackens the tendons (on one virtual robot with 4.5 % long
    tendon paths a +-4 % swing did, and its fit's held-out error went from
    0.2 mm to 4.4 mm).
    """
    if n_samples < 8:
        raise InputError(f"the excitation needs >= 8 samples, got {n_samples}")
    m = len(robot.segments)
    u = np.linspace(0, 1, n_samples)
    theta_max = np.array([s.length / 0.14 for s in robot.segments])
    theta = np.sqrt(u)[:, None] * theta_max * 1.05
    phi = np.repeat((2 * np.pi * 2.5 * u - np.pi)[:, None], m, 1)
    ell = np.array([s.length for s in robot.segments]) * (1 - 0.025 * (1 - np.cos(2 * np.pi * 3.3 * u)))[:, None]
    kappa = theta / ell
    return _from_arcs("excitation", robot, np.arange(n_samples) * hold_s, kappa, phi, ell)


def quick_trajectory(traj: Trajectory, every: int = 4) -> Trajectory:
    """Every ``every``-th sample at the same hold time (a shorter run of the same motion)."""
    idx = np.arange(0, len(traj.t_s), every)
    hold = float(np.median(np.diff(traj.t_s)))
    return replace(traj, name=traj.name + "_quick", t_s=np.arange(len(idx)) * hold, kappa=traj.kappa[idx],
                   phi=traj.phi[idx], ell=traj.ell[idx], tip=traj.tip[idx], q=traj.q[idx])


def with_lead_in(traj: Trajectory, lead_in_s: float) -> Trajectory:
    """The first sample held ``lead_in_s`` longer: time to reach the start pose before the motion begins.

    A real experiment moves to its start pose first; without it the first
    sample scores the approach from the rig's home (10 mm of common-mode travel
    took a whole 2 s hold at 5.7 mm/s on one virtual robot).
    """
    t = traj.t_s + lead_in_s
    t[0] = 0.0
    return replace(traj, t_s=t)


def load_test_trajectory(name: str, robot: Robot) -> Trajectory:
    path = Path(name)
    if path.suffix.lower() == ".csv" or path.exists():
        from tdcr.control.trajectories import load_trajectory_csv
        return load_trajectory_csv(path, robot)
    return named_trajectory(name, robot)


# ------------------------------------------------------------------- a run

class StallDetector:
    """Flags an actuator that is told to move but whose encoder does not.

    A tendon is stalled when its command has been more than ``min_error``
    (m) from its encoder for ``window_s`` while the encoder moved less than
    ``min_motion`` (m): a moving actuator covers speed * window_s (2.8 mm in
    0.5 s at 5.7 mm/s), so 0.1 mm is far below any real motion and far above
    encoder noise. Detection takes window_s plus the actuators' latency.
    """

    def __init__(self, n, fps, *, window_s=0.5, min_error=5e-4, min_motion=1e-4):
        self.window = max(2, int(round(window_s * fps)))
        self.min_error, self.min_motion = float(min_error), float(min_motion)
        self._enc = []
        self._err = []

    def update(self, q_cmd, q_enc):
        """Index of a stalled tendon, or None."""
        self._enc.append(np.asarray(q_enc, float))
        self._err.append(np.abs(np.asarray(q_cmd, float) - q_enc))
        if len(self._enc) > self.window:
            self._enc.pop(0)
            self._err.pop(0)
        if len(self._enc) < self.window:
            return None
        enc = np.array(self._enc)
        moved = enc.max(axis=0) - enc.min(axis=0)
        stuck = (np.min(self._err, axis=0) > self.min_error) & (moved < self.min_motion)
        return int(np.flatnonzero(stuck)[0]) if np.any(stuck) else None


@dataclass
class RunResult:
    """One run: what was commanded, seen and true, frame by frame, and its figures."""

    name: str
    folder: Path
    t_s: np.ndarray
    target: np.ndarray
    tip_vision: np.ndarray
    tip_std: np.ndarray
    tip_true: np.ndarray | None
    tracking_ok: np.ndarray
    q_cmd: np.ndarray
    q_enc: np.ndarray
    traj: Trajectory
    summary: dict
    events: list
    fault: str | None = None


def _track_header(names, n_cameras):
    cols = ["frame", "t_s"]
    for n in names:
        for c in range(n_cameras):
            cols += [f"{n}_u{c}_px", f"{n}_v{c}_px"]
        cols += [f"{n}_quality", f"{n}_x_m", f"{n}_y_m", f"{n}_z_m"]
    cols += ["tip_filt_x_m", "tip_filt_y_m", "tip_filt_z_m", "tip_filt_sx_m", "tip_filt_sy_m", "tip_filt_sz_m",
             "detected", "accepted", "gated", "coasting", "lost", "reacquired", "nis", "target_x_m", "target_y_m",
             "target_z_m"]
    return cols


def run_trajectory(name: str, rig, eyes, controller, traj: Trajectory, folder: Path, *, cameras, video=True,
                   viz=None, progress=False, extra_meta=None, stall_detector=True, stall_fault=None,
                   position=None, codec="JPEG") -> RunResult:
    """Drive ``traj`` with ``controller`` on ``rig``, tracking every frame; record everything.

    The measured tip fed back at frame k is the filter's estimate after frame
    k-1 (the command for a frame is decided before the frame is seen).
    A :class:`RigFault` (lost tracking beyond the controller's timeout, a
    stalled actuator, a hardware fault) stops the run safely: the rig holds,
    the recording is closed as incomplete and kept, and the result carries
    the fault's message.
    """
    from tqdm import tqdm

    from tdcr.tracking.video import CODECS, VideoWriter
    hold = float(np.median(np.diff(traj.t_s))) if len(traj.t_s) > 1 else 1.0
    n_frames = int(math.floor((traj.duration + hold) * rig.fps + 1e-9))
    robot = rig.robot
    names = list(eyes.names)
    meta = dict(rig.meta() if hasattr(rig, "meta") else {"rig": rig.kind})
    from tdcr.control.virtual_rig import camera_to_dict
    meta.update({"trajectory": traj.name, "mode": name, "controller": getattr(controller, "kind", None),
                 "cameras": [camera_to_dict(c) for c in cameras], "camera": camera_to_dict(cameras[0]),
                 "videos": [f"video_cam{k}{CODECS[codec][1]}" for k in range(len(cameras))] if video else [],
                 "codec": codec if video else None,
                 "samples_t_s": traj.t_s.tolist(), "samples_tip_m": traj.tip.tolist()})
    meta.update(extra_meta or {})
    has_truth = rig.kind == "virtual"
    writer = RecordingWriter(folder, meta, robot.n_tendons, [m.name for m in robot.markers], truth=has_truth,
                             overwrite=True)
    videos = []
    # line-buffered like the recording's tables: a killed run leaves every complete row on disk
    track_f = (folder / "track.csv").open("w", buffering=1, newline="", encoding="utf-8")
    track = csv.writer(track_f, lineterminator="\n")
    track.writerow(_track_header(names, len(cameras)))
    # per-frame results in buffers sized once (the frame count is known): a long run's memory stays
    # flat, where lists of small arrays grew by about a kilobyte a frame
    n_t = robot.n_tendons
    buf_t = np.full(n_frames, np.nan)
    buf_target, buf_tip, buf_std, buf_true = (np.full((n_frames, 3), np.nan) for _ in range(4))
    buf_ok = np.zeros(n_frames, bool)
    buf_qc, buf_qe = np.full((n_frames, n_t), np.nan), np.full((n_frames, n_t), np.nan)
    done = 0
    stall = StallDetector(robot.n_tendons, rig.fps) if stall_detector else None
    fault = None
    measured, ok, q_meas = None, False, None
    show = sys.stderr.isatty() if progress is None else progress
    bar = tqdm(total=n_frames, desc=f"{name:>22}", unit="frame", disable=not show, leave=True, position=position)
    t_wall = time.perf_counter()
    if viz is not None:
        viz.begin_run(name, traj.tip)
    try:
        rig.start()
        for i in range(n_frames):
            t = i / rig.fps
            target, _ = traj.at(t)
            if stall_fault is not None and t >= stall_fault[1] and hasattr(rig, "actuators"):
                rig.actuators.jam(stall_fault[0])
            q = controller.step(t, target, measured, ok, q_measured=q_meas)
            rig.command(t, q)
            s = rig.read()
            frames = s.frame if isinstance(s.frame, tuple) else (s.frame,)
            # the frame's rows first, then its images: a run killed in between leaves a video no longer than
            # frames.csv (replay tracks up to the last complete frame), never a frame without a timestamp
            writer.write_sample(s, target)
            if video and s.frame is not None:
                if not videos:
                    videos = [VideoWriter(folder / f"video_cam{k}{CODECS[codec][1]}", rig.fps,
                                          (f.shape[1], f.shape[0]), codec, threaded=True)
                              for k, f in enumerate(frames)]
                for vw, f in zip(videos, frames):
                    vw.write(f)
            r = eyes.step(frames if len(cameras) > 1 else frames[0], s.t_s)
            fl = r.flags
            # feed back only estimates updated by this frame's measurement: a coasting filter is a guess
            ok = bool(fl.accepted) and bool(np.all(np.isfinite(r.tip)))
            measured = r.tip if np.all(np.isfinite(r.tip)) else None
            q_meas = s.q_enc if np.all(np.isfinite(s.q_enc)) else None
            row = [i, s.t_s]
            dets = getattr(eyes, "last_detections", None)
            for k, n in enumerate(names):
                d = r.detections[n]
                for c in range(len(cameras)):
                    dc = dets[c][n] if dets is not None else d
                    row += [dc.u, dc.v]
                row += [d.quality, *r.markers_base[k]]
            row += [*r.tip, *r.tip_std, int(r.detections[eyes.tip_name].ok), int(fl.accepted), int(fl.gated),
                    int(fl.coasting), int(fl.lost), int(fl.reacquired), fl.nis, *target]
            track.writerow([repr(float(v)) if isinstance(v, (float, np.floating)) else v for v in row])
            buf_t[i], buf_target[i], buf_tip[i], buf_std[i], buf_ok[i] = s.t_s, target, r.tip, r.tip_std, ok
            buf_qc[i], buf_qe[i] = s.q_cmd, s.q_enc
            if s.truth is not None:
                buf_true[i] = s.truth["tip"]
            done = i + 1
            if viz is not None:
                viz.log_run_frame(name, i, s, frames, r, target, controller, per_camera=dets)
            if stall is not None:
                bad = stall.update(s.q_cmd, s.q_enc)
                if bad is not None:
                    raise RigFault(f"actuator {bad} stalled at t = {s.t_s:.2f} s: commanded "
                                   f"{s.q_cmd[bad] * 1e3:.2f} mm, encoder {s.q_enc[bad] * 1e3:.2f} mm and not moving "
                                   f"for {stall.window / rig.fps:.2f} s; run stopped, actuators held")
            bar.update(1)
    except RigFault as e:
        fault = str(e)
        log.error("%s: %s", name, fault)
        rig.stop()
    finally:
        bar.close()
        track_f.close()
        for vw in videos:
            vw.close()
    wall = time.perf_counter() - t_wall
    t, tip, ok = buf_t[:done], buf_tip[:done], buf_ok[:done]
    tip_true = buf_true[:done] if has_truth else None
    summary = {"frames": int(len(t)), "wall_s": wall, "realtime_factor": (len(t) / rig.fps) / max(wall, 1e-9),
               "tracking_lost_frames": int(np.sum(~ok))}
    n_done = traj.index(t[-1]) + 1 if len(t) else 0
    if len(t):
        st = traj.t_s[:n_done]
        ev = settled_errors(st, traj.tip[:n_done], t, tip, ok, t_end=min(t[-1] + 1e-9, traj.duration + hold))
        summary.update(summarise(ev, "vision"))
        if tip_true is not None:
            et = settled_errors(st, traj.tip[:n_done], t, tip_true, None, t_end=min(t[-1] + 1e-9, traj.duration + hold))
            summary.update(summarise(et, "true"))
    stats = getattr(controller, "stats", None)
    events = list(stats.events) if stats is not None else []
    if stats is not None:
        summary.update({"saturated_steps": stats.saturated_steps, "lost_episodes": stats.lost_episodes})
    if hasattr(rig, "actuators") and hasattr(rig.actuators, "clamp_counts"):
        summary["actuator_clamps"] = dict(rig.actuators.clamp_counts)
    events = [(t_ev if t_ev is not None else float("nan"), msg) for t_ev, msg in events]
    if fault:
        events.append((float(t[-1]) if len(t) else 0.0, fault))
    summary["fault"] = fault
    writer.close(complete=fault is None, summary=_jsonable(summary), fault=fault)
    return RunResult(name, folder, t, buf_target[:done], tip, buf_std[:done], tip_true, ok, buf_qc[:done],
                     buf_qe[:done], traj, summary, events, fault)


def _jsonable(d):
    return json.loads(json.dumps(d, default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v)))


# ------------------------------------------------------------------- the fit

def settled_pairs(run: RunResult, window_s=0.3):
    """(q_enc, tip_vision) means over the last ``window_s`` of each hold with valid tracking."""
    traj = run.traj
    ends = np.append(traj.t_s[1:], traj.t_s[-1] + float(np.median(np.diff(traj.t_s))))
    if len(run.t_s) > 1:
        window_s = max(window_s, 2.5 * float(np.median(np.diff(run.t_s))))  # >= 2 frames at low frame rates
    q, tip = [], []
    for t0, t1 in zip(traj.t_s, ends):
        sel = (run.t_s >= t1 - window_s) & (run.t_s < t1) & run.tracking_ok
        if np.sum(sel) >= 2:
            q.append(run.q_enc[sel].mean(axis=0))
            tip.append(run.tip_vision[sel].mean(axis=0))
    return np.array(q), np.array(tip)


def fit_session_model(robot: Robot, q, tip, kind: str, *, seed: int = 0):
    """Fit on 2/3 of the excitation samples, score on the held-out third, then refit on all.

    Free: effective length, tendon offset, pattern rotation, per-tendon zero
    offsets and the base pose (the vision frame is the calibrated base
    target, which is not exactly the robot's base: tilt). A weak prior keeps
    weakly identified parameters near nominal.
    """
    spec = FitSpec(kind=kind, free=("length", "offset", "rotation", "zero", "base"), loss="soft_l1",
                   f_scale=5e-3, prior={"zero": 5e-3, "rotation": 0.2}, sigma_tip=2e-4)
    train, test = split(len(q), 1 / 3, seed)
    res = fit(q[train], tip[train], robot, spec)
    held = evaluate(res.model, q[test], tip[test])
    nominal = evaluate(CalibratedModel.nominal(robot, kind=kind), q[test], tip[test])
    full = fit(q, tip, robot, spec, init=res.model)
    return full, {"held_out": held, "held_out_nominal": nominal, "n_train": int(len(train)), "n_test": int(len(test))}


# ---------------------------------------------------------------- session

def run_session(out, robot: Robot, opts: SessionOptions = SessionOptions(), *, rig=None, rerun_args=None) -> dict:
    """Run a whole calibration session into folder ``out``; returns the report (also report.json).

    Parameters
    ----------
    out : path
    robot : Robot
        The nominal robot.
    opts : SessionOptions
    rig : Rig, optional
        A rig to drive (hardware); default a virtual rig from ``opts``.
    """
    stall = opts.faults.stall
    if stall is not None and not (int(stall[0]) == stall[0] and 0 <= stall[0] < robot.n_tendons):
        # checked before anything runs: the jam is injected minutes later, in the closed-loop run
        raise InputError(f"--stall TENDON must be a tendon index 0..{robot.n_tendons - 1} of robot "
                         f"{robot.name!r}, got {stall[0]}")
    # a bad trajectory file fails now, before any rig starts or anything is written
    test_traj = load_test_trajectory(opts.trajectory, robot)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    report = {"format": "tdcr.session_report", "version": 1, "robot": robot.name, "seed": opts.seed,
              "options": _jsonable({k: getattr(opts, k) for k in opts.__dataclass_fields__ if k != "faults"}),
              "faults": _jsonable(opts.faults.__dict__), "modes": {}, "events": []}
    virtual = rig is None
    if virtual:
        rig = make_virtual_rig(robot, opts, opts.faults)
    report["rig"] = rig.kind
    if virtual:
        report["true_params"] = rig.params.to_dict()

    viz = None
    if opts.rerun:
        from tdcr.control.viz import SessionViz
        viz = SessionViz(out / "session.rrd", robot, rerun_args=rerun_args)

    def say(msg):
        report["events"].append((round(time.perf_counter() - t_start, 2), msg))
        if viz is not None:
            viz.log_event(msg)
        print(msg, file=sys.stderr)

    # 1. cameras
    t0 = time.perf_counter()
    if virtual:
        cameras, cam_report = calibrate_cameras(rig, robot, out / "cameras", n_views=8 if opts.quick else 12,
                                                seed=opts.seed)
    else:
        cameras, cam_report = [rig.camera], {"cameras": [{"camera": 0, "from": "rig config"}]}
    report["camera_calibration"] = cam_report
    say(f"cameras calibrated in {time.perf_counter() - t0:.1f} s: " + "; ".join(
        f"cam{c['camera']} f err {100 * (c.get('focal_error_rel') or 0):+.3f} %, "
        f"reproj {c.get('reprojection_rms_px') or float('nan'):.3f} px" for c in cam_report["cameras"]))
    if viz is not None:
        viz.log_cameras(cameras)

    limits = Limits.from_robot(robot)
    nominal = CalibratedModel.nominal(robot, kind=opts.kind)
    if opts.quick:
        test_traj = quick_trajectory(test_traj, int(opts.quick))
    test_traj = with_lead_in(test_traj, opts.lead_in_s)
    exc = with_lead_in(excitation_trajectory(robot, max(12, opts.excitation_samples // (2 if opts.quick else 1)),
                                             opts.hold_s), opts.lead_in_s)

    def fresh_rig():
        if not virtual:
            return rig
        r = make_virtual_rig(robot, opts, Faults())
        r.camera = cameras[0]
        return r

    # 2. excitation (open loop on nominal displacements)
    exc_rig = fresh_rig()
    exc_run = run_trajectory("excitation", exc_rig, make_eyes(cameras, robot), OpenLoop(nominal, limits, 1 / opts.fps), exc,
                             out / "excitation", cameras=cameras, video=opts.video, viz=viz, progress=opts.progress,
                             codec=opts.codec)
    q_fit, tip_fit = settled_pairs(exc_run)
    say(f"excitation: {len(q_fit)} settled samples")

    # 3. fit
    t0 = time.perf_counter()
    result, fit_eval = fit_session_model(robot, q_fit, tip_fit, opts.kind, seed=opts.seed)
    model = result.model
    tmp = out / "fit.json.tmp"
    tmp.write_text(result.to_json(), encoding="utf-8")
    tmp.replace(out / "fit.json")   # atomic, like report.json
    report["fit"] = {"seconds": time.perf_counter() - t0, **_jsonable(fit_eval),
                     "parameters": _jsonable(result.to_dict().get("parameters", {}))}
    say(f"fit in {report['fit']['seconds']:.2f} s: held-out RMSE "
        f"{fit_eval['held_out']['rmse'] * 1e3:.2f} mm (nominal {fit_eval['held_out_nominal']['rmse'] * 1e3:.2f} mm)")

    # 4. test runs: independent given the fit, so on a virtual rig they run in parallel processes
    runs = {}
    jobs = [(mode, out, robot, opts, cameras, nominal, model, limits, test_traj, viz is not None,
             viz.recording_id if viz is not None else None, rerun_args) for mode in opts.modes]
    workers = min(len(jobs), os.cpu_count() or 1, opts.workers) if virtual else 1
    if workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            results = list(pool.map(_run_mode, jobs))
    else:
        results = [_run_mode(job, rig=None if virtual else rig, viz=viz) for job in jobs]
    for mode, run in zip(opts.modes, results):
        runs[mode] = run
        report["modes"][mode] = _jsonable(run.summary)
        for t_ev, msg in run.events:
            say(f"{mode} t={t_ev:.2f} s: {msg}")
        s = run.summary
        say(f"{mode}: RMSE vision {_mm(s.get('rmse_vision_m'))} mm"
            + (f", true {_mm(s.get('rmse_true_m'))} mm" if "rmse_true_m" in s else "")
            + (f" [{s['fault']}]" if s.get("fault") else ""))

    # 5. report
    from tdcr.control.compare import plot_runs, report_markdown
    plot_runs(runs, out)
    if viz is not None:
        viz.log_summary(runs)
        viz.close()
        parts = [out / f"{mode}.rrd.part" for mode in opts.modes if (out / f"{mode}.rrd.part").exists()]
        if parts:
            from tdcr.control.viz import merge_rrd
            main_part = out / "session.rrd.part"
            (out / "session.rrd").replace(main_part)
            merge_rrd([main_part, *parts], out / "session.rrd")
    report["wall_s"] = time.perf_counter() - t_start
    report["outputs"] = {"report_md": "report.md", "plots": ["trajectories.png", "errors.png"],
                         "rrd": "session.rrd" if opts.rerun else None, "fit": "fit.json"}
    _write_json_atomic(out / "report.json", _jsonable(report))
    md = report_markdown(report)
    tmp = out / "report.md.tmp"
    tmp.write_text(md, encoding="utf-8")
    tmp.replace(out / "report.md")
    return report


def _run_mode(job, rig=None, viz=None) -> RunResult:
    """One test run (a worker process's job on the virtual rig, or inline)."""
    mode, out, robot, opts, cameras, nominal, model, limits, traj, log_rrd, recording_id, rerun_args = job
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    if mode == "open_loop_nominal":
        ctrl = OpenLoop(nominal, limits, 1 / opts.fps)
    elif mode == "open_loop_calibrated":
        ctrl = OpenLoop(model, limits, 1 / opts.fps)
    else:
        ctrl = make_controller(opts.controller, model, limits, dt=1 / opts.fps)
    faults = opts.faults if mode == "closed_loop" else Faults()
    if rig is None:
        rig = make_virtual_rig(robot, opts, faults)
        rig.camera = cameras[0]
    own_viz = None
    if viz is None and log_rrd:
        from tdcr.control.viz import SessionViz
        # live viewers get the worker's stream too; the part file is merged into session.rrd
        own_viz = viz = SessionViz(out / f"{mode}.rrd.part", robot, recording_id=recording_id,
                                   rerun_args={k: v for k, v in (rerun_args or {}).items() if k != "serve"},
                                   image_every=opts.image_every)
    try:
        run = run_trajectory(mode, rig, make_eyes(cameras, robot), ctrl, traj, out / mode, cameras=cameras,
                             video=opts.video, viz=viz, progress=opts.progress, stall_fault=faults.stall,
                             position=list(MODES).index(mode), codec=opts.codec)
        if own_viz is not None:
            own_viz.log_summary({mode: run})
        return run
    finally:
        if own_viz is not None:
            own_viz.close()


def _mm(v):
    return "-" if v is None else f"{v * 1e3:.2f}"
