"""``tdcr session``: the calibration session, end to end (orchestration only).

camera calibration -> excitation run -> model fit -> the test trajectory in
each mode (open loop with the nominal model, open loop with the calibrated
model, closed loop on the tracked tip) -> report.

The parts it composes: a rig (:mod:`tdcr.control.rigs`, asked what it can
do), the eyes (:mod:`tdcr.control.eyes`), the run loop
(:mod:`tdcr.control.run`), tdcr.calib (the model and its fit) and the
controllers. Every run is a recording in its own folder of the session
folder, tracked live (``track.csv``); the session writes ``fit.json``,
``report.json``, ``report.md`` (atomically), two plots and one rerun file.

Layout of a session folder::

    SESSION/
      cameras/camera0.yaml ...     calibrated cameras (OpenCV FileStorage)
      excitation/                  a recording: the fit's data
      open_loop_nominal/ open_loop_calibrated/ closed_loop/   recordings
      fit.json  report.json  report.md  trajectories.png  errors.png  session.rrd
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tdcr.calib.model import CalibratedModel
from tdcr.calib.recipe import fit_rays, fit_session_model, ray_errors
from tdcr.calib.robot import Robot
from tdcr.control.controllers import ExcitationPlayback, Limits, OpenLoop, make_controller
from tdcr.control.exceptions import InputError, RigFault
from tdcr.control.eyes import make_eyes
from tdcr.control.metrics import reach_distances, rmse_floor
from tdcr.control.recording import jsonable, write_json_atomic, write_text_atomic
from tdcr.control.rigs import Faults, RigOptions, open_rig
from tdcr.control.run import RunResult, run_trajectory, settled_pairs
from tdcr.control.trajectories import excitation_trajectory, load_test_trajectory, quick_trajectory, settling_holds, task_excitation, with_lead_in
from tdcr.tracking.camera import camera_center

log = logging.getLogger(__name__)

__all__ = ["SessionOptions", "Faults", "run_session", "dry_run", "MODES", "fit_session_model", "fit_rays"]

#: Highest --fps accepted (Hz): the cameras of a real rig do 30 to 120; a virtual session at 240 already
#: takes 16 times as long as at the default 15.
MAX_FPS = 240.0
#: Fewer settled excitation holds than this cannot identify the session model's parameters.
MIN_FIT_SAMPLES = 12

#: The test runs of a session, in report order.
MODES = ("open_loop_nominal", "open_loop_calibrated", "closed_loop")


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
        Closed-loop controller, a name in :data:`tdcr.control.controllers.CONTROLLERS`.
    gains : tuple of (str, float)
        Settings of the controller (``--gain kp=0.5``), checked against its constructor.
    rig : str
        The rig: ``virtual`` (default), ``hardware``, an installed name or ``MODULE:FACTORY``.
    plant : str
        The virtual rig's plant: ``spring`` (default), ``rod``, an installed name or ``MODULE:FACTORY``.
    config : path or None
        The rig file (``--rig hardware``).
    dry_run : bool
        Hardware: open nothing that moves.
    kind : str
        Backbone model fitted and used: ``auto`` (default: both fitted, the one
        with the lower held-out error chosen), ``extensible`` or ``inextensible``.
    strict : bool
        Exit non-zero (``tdcr session --strict``) when the session warns that
        calibration or feedback made things worse (``report["warnings"]``).
    excitation_samples : int
        Configurations held during the excitation run.
    hold_s : float
        Shortest hold per excitation configuration (s); longer where the
        actuators need the time to get there and settle.
    task_rounds : int
        At most this many rounds (2 with ``quick``) of excitation along the test trajectory's own
        displacements after the spiral (0: none): the model is fitted where it
        will be used. Rounds go on while each new round's error, predicted
        before it is learned, is at least ``task_gain`` smaller than the last.
    task_samples : int
        Samples per task round (at most the trajectory's; half in ``quick``).
    task_gain : float
        Relative improvement of the held-out error a round must bring for the next to run.
    task_spread_m : float
        Random perturbation of a task round's displacements (m, standard deviation).
    quick : int
        0 for the full session; N > 0 for a shortened one (every N-th sample of
        the trajectory, half the excitation, at most 2 task rounds, fewer board views): CI, demos.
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
        Progress: bars on a terminal, plain lines every 10 % otherwise (None, the default); True: bars; False: none.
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
    gains: tuple = ()
    rig: str = "virtual"
    plant: str = "spring"
    config: str | None = None
    dry_run: bool = False
    kind: str = "auto"
    strict: bool = False
    excitation_samples: int = 36
    hold_s: float = 1.2
    task_rounds: int = 4
    task_samples: int = 40
    task_gain: float = 0.1
    task_spread_m: float = 5e-4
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
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            raise InputError(f"--seed must be a whole number in 0 .. 2**32-1, got {self.seed!r}")
        if not (math.isfinite(self.fps) and 0 < self.fps <= MAX_FPS):
            # a virtual session's work grows with fps: 1e6 would run for days
            raise InputError(f"--fps must be in (0, {MAX_FPS:g}] Hz, got {self.fps}")
        self.faults.check()
        from tdcr.tracking.video import CODECS
        if self.codec not in CODECS:
            raise InputError(f"--codec must be one of {sorted(CODECS)}, got {self.codec!r}")
        if int(self.quick) != self.quick or self.quick < 0:
            raise InputError(f"--quick takes a whole number of samples to step by, got {self.quick!r}")
        if isinstance(self.task_rounds, bool) or int(self.task_rounds) != self.task_rounds or self.task_rounds < 0:
            raise InputError(f"--task-rounds must be a whole number >= 0, got {self.task_rounds!r}")
        if int(self.task_samples) != self.task_samples or self.task_samples < 4:
            raise InputError(f"--task-samples must be a whole number >= 4, got {self.task_samples!r}")
        if not (math.isfinite(self.task_gain) and 0 <= self.task_gain < 1):
            raise InputError(f"--task-gain is a relative improvement in [0, 1), got {self.task_gain}")
        if not (math.isfinite(self.task_spread_m) and 0 <= self.task_spread_m <= 0.01):
            raise InputError(f"task_spread_m must be in [0, 0.01] m, got {self.task_spread_m}")
        if self.kind not in ("auto", "extensible", "inextensible"):
            raise InputError(f"--kind must be auto, extensible or inextensible, got {self.kind!r}")
        from tdcr.control.controllers import CONTROLLERS, controller_gains
        if self.controller not in CONTROLLERS or self.controller == "open_loop":
            raise InputError(f"--controller must be one of {sorted(set(CONTROLLERS) - {'open_loop'})}, "
                             f"got {self.controller!r}")
        known = controller_gains(self.controller)
        for name, value in self.gains:
            if name not in known:
                raise InputError(f"--gain {name}: controller {self.controller!r} has no such setting; it takes "
                                 f"{sorted(known)}")
            if not math.isfinite(float(value)):
                raise InputError(f"--gain {name}: expected a finite number, got {value!r}")

    def rig_options(self) -> RigOptions:
        """What the rig factory gets (:class:`tdcr.control.rigs.RigOptions`)."""
        return RigOptions(fps=self.fps, seed=self.seed, n_cameras=self.n_cameras, plant=self.plant,
                          config=None if self.config is None else Path(self.config), dry_run=self.dry_run)



def run_session(out, robot: Robot, opts: SessionOptions = SessionOptions(), *, rig=None, rerun_args=None,
                on_existing: str = "refuse", provenance: dict | None = None) -> dict:
    """Run a whole calibration session into folder ``out``; returns the report (also report.json).

    Parameters
    ----------
    out : path
    robot : Robot
        The nominal robot.
    opts : SessionOptions
    rig : Rig, optional
        A rig to drive; default the one ``opts.rig`` names, built with ``opts.rig_options()``.
    rerun_args : dict, optional
        Live viewer options (spawn, connect, serve, serve_host, keep_serving).
    on_existing : {"refuse", "resume", "force"}
        A non-empty ``out``: refused (one line), resumed (finished steps whose
        inputs hash the same are reused, :mod:`tdcr.control.resume`), or its
        contents moved aside into ``OUT.backup-TIMESTAMP`` (nothing is deleted).
    provenance : dict, optional
        Files to write into the folder first: ``session.toml`` (the resolved
        configuration, replaced) and ``command.txt`` (the command line,
        appended: a resumed session lists every invocation).

    Returns
    -------
    dict
        The report; ``complete`` is False (and ``finished`` lists the steps
        done) when the session was interrupted or failed, and the exception
        propagates after the partial report is written.
    """
    from tdcr.control.outputs import LOCK_NAME, prepare_session_folder
    stall = opts.faults.stall
    if stall is not None and not (int(stall[0]) == stall[0] and 0 <= stall[0] < robot.n_tendons):
        # checked before anything runs: the jam is injected minutes later, in the closed-loop run
        raise InputError(f"--stall TENDON must be a tendon index 0..{robot.n_tendons - 1} of robot "
                         f"{robot.name!r}, got {stall[0]}")
    # a bad trajectory file fails now, before any rig starts or anything is written
    test_traj = load_test_trajectory(opts.trajectory, robot)
    if opts.n_cameras == 1:
        _check_one_camera(test_traj, robot)
    if opts.dry_run:
        if rig is None:
            with open_rig(opts.rig, robot, opts.rig_options()) as own:
                _check_faults(own, opts)
                return dry_run(own, robot, opts, test_traj)
        _check_faults(rig, opts)
        return dry_run(rig, robot, opts, test_traj)
    out = Path(out)
    created = not out.exists()
    # the folder is checked, created and locked before a rig opens: a second writer or a full disk fails now
    lock, backup = prepare_session_folder(out, on_existing)
    try:
        with contextlib.ExitStack() as stack:
            if rig is None:
                # the session opened the rig, so it releases it (motors stopped and channels closed on hardware)
                rig = stack.enter_context(open_rig(opts.rig, robot, opts.rig_options()))
            try:
                _check_faults(rig, opts)
            except BaseException:
                if created and not any(p.name != LOCK_NAME for p in out.iterdir()):
                    lock.release()
                    out.rmdir()         # refused before anything ran: leave no trace
                raise
            _write_provenance(out, provenance or {})
            return _session_steps(out, robot, opts, rig, test_traj, rerun_args, on_existing == "resume", backup)
    except BaseException:
        if created and lock.held and not any(p.name != LOCK_NAME for p in out.iterdir()):
            lock.release()
            out.rmdir()     # the rig could not be opened: nothing ran
        raise
    finally:
        lock.release()


def _write_provenance(out: Path, files: dict) -> None:
    for name, text in files.items():
        if name == "command.txt":
            with open(out / name, "a", encoding="utf-8") as f:
                f.write(text.rstrip("\n") + "\n")
        else:
            write_text_atomic(out / name, text)


def _check_faults(rig, opts):
    unsupported = [k for k in opts.faults.kinds() if k not in rig.faults]
    if unsupported:
        raise InputError(f"the {rig.kind} rig cannot inject {', '.join(unsupported)} "
                         f"(--lose-tracking / --stall need a rig that declares them)")


def _session_steps(out, robot, opts, rig, test_traj, rerun_args, resume, backup) -> dict:
    """The session's steps in a locked folder; a partial report.json if they do not all finish."""
    from tdcr.control import resume as rs
    from tdcr.control.outputs import Manifest
    t_start = time.perf_counter()
    manifest = Manifest(out)
    keys = rs.step_keys(robot, opts, test_traj, rig.kind)
    reused = rs.reusable_steps(manifest, keys) if resume else {}
    if resume:
        backup = rs.set_aside_the_rest(out, manifest, reused) or backup
    report = {"format": "tdcr.session_report", "version": 1, "complete": False, "finished": [],
              "robot": robot.name, "seed": opts.seed,
              "options": jsonable({k: getattr(opts, k) for k in opts.__dataclass_fields__ if k != "faults"}),
              "faults": jsonable(opts.faults.__dict__), "modes": {}, "events": [], "rig": rig.kind,
              "reused": sorted(reused), "backup": None if backup is None else str(backup)}
    if rig.has_truth and "true_params" in rig.meta():
        report["true_params"] = rig.meta()["true_params"]
    viz = None
    try:
        if opts.rerun:
            from tdcr.control.viz import SessionViz
            # written as session.rrd.part and renamed at the end: an interrupted session leaves no session.rrd
            viz = SessionViz(out / "session.rrd.part", robot, rerun_args=rerun_args)

        def say(msg):
            report["events"].append((round(time.perf_counter() - t_start, 2), msg))
            if viz is not None:
                viz.log_event(msg)
            print(msg, file=sys.stderr)

        if backup is not None:
            say(f"earlier contents of {out} moved to {backup}")
        _steps(out, robot, opts, rig, test_traj, rerun_args, manifest, keys, reused, report, say, viz, t_start)
        return report
    except BaseException as e:
        report["wall_s"] = time.perf_counter() - t_start
        report["stopped_by"] = f"{type(e).__name__}: {e}"
        report["runs"] = _runs_on_disk(out, opts)
        write_json_atomic(out / "report.json", report)     # readable, and says what finished
        if viz is not None:
            viz.close()
        raise


def _runs_on_disk(out, opts) -> dict:
    """Each run folder's state as its recording.json says (a partial session's report lists them)."""
    import json
    runs = {}
    tasks = sorted((p.name for p in out.glob("excitation_task_*") if p.is_dir()), key=lambda n: int(n.rsplit("_", 1)[1])
                   if n.rsplit("_", 1)[1].isdigit() else 0)
    for name in ("excitation", *tasks, *opts.modes):
        p = out / name / "recording.json"
        if p.is_file():
            try:
                m = json.loads(p.read_text(encoding="utf-8"))
            except ValueError:
                m = {}
            frames = m.get("n_frames")
            if frames is None and (p.parent / "frames.csv").is_file():
                # still open when stopped: its complete rows (the header and a cut last row are not frames)
                frames = max(0, (p.parent / "frames.csv").read_bytes().count(b"\n") - 1)
            runs[name] = {"complete": bool(m.get("complete")), "frames": frames}
    return runs


def _steps(out, robot, opts, rig, test_traj, rerun_args, manifest, keys, reused, report, say, viz, t_start):
    """The session's steps, each reused when ``reused`` holds it (``--resume``), recorded in the manifest when run."""
    step = _Step(out, manifest, keys, reused, report, say)
    cameras = _cameras_step(step, rig, opts, viz)
    if len(cameras) == 1:
        _check_one_camera(test_traj, robot)
    limits = session_limits(rig, robot)
    if opts.quick:
        test_traj = quick_trajectory(test_traj, int(opts.quick), speed=robot.actuators.speed)
    test_traj = with_lead_in(test_traj, opts.lead_in_s)
    exc = with_lead_in(spiral_excitation(robot, opts), opts.lead_in_s)
    data = _excitation_step(step, rig, robot, opts, cameras, limits, exc, viz)
    data = _task_step(step, rig, robot, opts, cameras, limits, test_traj, data, viz)
    model = _fit_step(step, robot, opts, cameras, data)
    nominal = CalibratedModel.nominal(robot, kind=model.kind)
    reach = _reachability(step, model, test_traj, limits)
    runs = _test_steps(step, rig, robot, opts, cameras, nominal, model, limits, test_traj, viz, rerun_args, reach)
    report["warnings"] = _warnings(report, say)
    _write_report(out, report, runs, opts, viz, t_start)


@dataclass
class _Step:
    """What every step of a session needs besides its own inputs: the folder, the manifest, the report."""

    out: Path
    manifest: object
    keys: dict
    reused: dict
    report: dict
    say: object

    def done(self, name: str, files=None, data=None) -> None:
        if files is not None:
            self.manifest.record(name, self.keys[name], files, data)
        self.report["finished"].append(name)


def _cameras_step(step, rig, opts, viz):
    """1. cameras: calibrated (or the rig's), or reused."""
    from tdcr.control import resume as rs
    out = step.out
    if "cameras" in step.reused:
        cameras = rs.load_cameras(out, step.reused["cameras"])
        step.report["camera_calibration"] = step.reused["cameras"]["report"]
        step.say(f"cameras: reused {len(cameras)} calibrated cameras (--resume, inputs unchanged)")
        if viz is not None:
            viz.log_cameras(cameras)
        step.done("cameras")
        return cameras
    cameras = _calibrate(rig, out, opts, step.report, step.say, viz)
    files = sorted((out / "cameras").glob("*.yaml"))
    step.done("cameras", files, {"report": step.report["camera_calibration"],
                                 "files": [f.relative_to(out).as_posix() for f in files]})
    return cameras


def spiral_excitation(robot: Robot, opts: SessionOptions):
    """The session's first excitation: the spiral of bends and common mode, each sample held until settled.

    Parameters
    ----------
    robot : Robot
    opts : SessionOptions

    Returns
    -------
    Trajectory
    """
    exc = excitation_trajectory(robot, max(12, opts.excitation_samples // (2 if opts.quick else 1)), opts.hold_s)
    return settling_holds(exc, robot.actuators.speed, min_hold_s=opts.hold_s)


def _fit_eyes(cameras, robot: Robot):
    """The tracker of the excitation runs: with one camera, foreshortened tip discs still update the filter.

    The live single-camera gate takes a tip detection below quality 0.8 for a
    partly covered marker and coasts. The spiral tilts the tip disc away from
    a lone camera (quality 0.71 at its larger bends: a disc seen 30 degrees
    off its axis is an ellipse with roundness cos 30), so half its settled
    holds went untracked at --quick 8 (9 of 18). A foreshortened disc's
    centroid is still on the ray the fit uses, and the averaging over a hold
    dilutes a brief occlusion; the test runs keep the live gate.
    """
    return make_eyes(cameras, robot, **({"min_update_quality": 0.5} if len(cameras) == 1 else {}))


def _excitation_step(step, rig, robot, opts, cameras, limits, exc, viz):
    """2. excitation: bends and a small common mode played as displacements, eased on a stalled actuator."""
    fault = None
    if "excitation" in step.reused:
        data = step.reused["excitation"]
        q_fit, tip_fit = (np.asarray(data[k], float) for k in ("q", "tip"))
        d_fit = np.asarray(data["direction"], float) if "direction" in data else None
        step.report["excitation"] = data.get("report", {})
        step.say(f"excitation: reused, {len(q_fit)} settled samples")
        step.done("excitation")
    else:
        exc_ctrl = ExcitationPlayback(exc, robot, limits, 1 / opts.fps)
        exc_run = run_trajectory("excitation", rig.fresh(), _fit_eyes(cameras, robot), exc_ctrl, exc,
                                 step.out / "excitation", cameras=cameras, video=opts.video, viz=viz,
                                 progress=opts.progress, codec=opts.codec)
        for t_ev, msg in exc_run.events:
            step.say(f"excitation t={t_ev:.2f} s: {msg}")
        q_fit, tip_fit, d_fit = settled_pairs(exc_run, return_direction=True)
        fault = exc_run.fault
        step.report["excitation"] = {"samples": int(len(q_fit)), "back_offs": exc_ctrl.back_offs,
                                     "common_mode_scale": exc_ctrl.scale, "bend_scale": exc_ctrl.bend_scale}
        step.say(f"excitation: {len(q_fit)} settled samples" + (f", backed off {exc_ctrl.back_offs} time(s)"
                                                                 if exc_ctrl.back_offs else ""))
        step.done("excitation", _files(step.out / "excitation"),
                  {"q": q_fit, "tip": tip_fit, "direction": d_fit, "report": step.report["excitation"]})
    if len(q_fit) < MIN_FIT_SAMPLES:
        # a fit on fewer holds than parameters is meaningless: stop here, with what the excitation recorded
        raise RigFault(f"the excitation gave {len(q_fit)} settled samples, the fit needs at least {MIN_FIT_SAMPLES}"
                       + (f" ({fault})" if fault else " (tracking lost on most holds?)")
                       + f"; its recording is in {step.out / 'excitation'}")
    return {"q": q_fit, "tip": tip_fit, "direction": d_fit}


def _task_rounds(opts) -> int:
    """Task-excitation rounds at most: ``opts.task_rounds``, at most 2 in a quick session."""
    return min(int(opts.task_rounds), 2) if opts.quick else int(opts.task_rounds)


def _task_step(step, rig, robot, opts, cameras, limits, test_traj, data, viz):
    """2b. excitation along the task: rounds of the test trajectory's own displacements, while they pay.

    Each round's samples are first predicted by the model fitted on
    everything before them (held out by construction: the round was not
    recorded yet), then added. The curve of those errors against the samples
    learned from is the excitation's learning curve; the rounds stop when a
    round improves on the last by less than ``opts.task_gain``.
    """
    if "task" in step.reused:
        saved = step.reused["task"]
        step.report["task_excitation"] = saved["report"]
        step.say(f"task excitation: reused, {saved['report']['samples']} settled samples")
        step.done("task")
        return {k: None if saved[k] is None else np.asarray(saved[k], float) for k in ("q", "tip", "direction")}
    rounds, curve, report = _task_rounds(opts), [], {"rounds": [], "samples": 0}
    if rounds == 0 or data["direction"] is None:
        report["stopped"] = "off (--task-rounds 0)" if rounds == 0 else "reused excitation without directions"
        step.report["task_excitation"] = report
        step.done("task", [], {"report": report, **data})
        return data
    center = camera_center(cameras[0]) if len(cameras) == 1 else None
    samples = max(4, opts.task_samples // (2 if opts.quick else 1))
    targets = np.asarray(test_traj.tip, dtype=float)
    for r in range(1, rounds + 1):
        result, _ = fit_session_model(robot, data["q"], data["tip"], opts.kind, seed=opts.seed, center=center,
                                      direction=data["direction"])
        q_task = result.model.inverse(targets, q_min=limits.q_min, q_max=limits.q_max, pretension=limits.pretension)
        name = f"excitation_task_{r}"
        traj = with_lead_in(settling_holds(
            task_excitation(name, robot, q_task, samples=samples, round_index=r, spread_m=opts.task_spread_m,
                            limits=limits, seed=opts.seed), robot.actuators.speed, min_hold_s=opts.hold_s),
            opts.lead_in_s)
        run = run_trajectory(name, rig.fresh(), _fit_eyes(cameras, robot), ExcitationPlayback(traj, robot, limits,
                             1 / opts.fps), traj, step.out / name, cameras=cameras, video=opts.video, viz=viz,
                             progress=opts.progress, codec=opts.codec)
        for t_ev, msg in run.events:
            step.say(f"{name} t={t_ev:.2f} s: {msg}")
        q, tip, d = settled_pairs(run, return_direction=True)
        if run.fault or len(q) < 2:
            report["stopped"] = f"round {r}: {run.fault or 'too few settled samples'}"
            step.say(f"task excitation stopped: {report['stopped']}")
            break
        err = float(np.sqrt(np.mean(ray_errors(result.model, q, tip, center, d) ** 2)))
        curve.append({"samples_learned": int(len(data["q"])), "held_out_rmse_m": err, "round": r,
                      "round_samples": int(len(q))})
        data = {k: np.concatenate([data[k], v]) for k, v in (("q", q), ("tip", tip), ("direction", d))}
        step.say(f"{name}: {len(q)} settled samples; the model of the {curve[-1]['samples_learned']} before them "
                 f"predicted them to {err * 1e3:.3f} mm RMS")
        report["rounds"].append(name)
        if r > 1 and err > (1 - opts.task_gain) * curve[-2]["held_out_rmse_m"]:
            gain = 1 - err / curve[-2]["held_out_rmse_m"]
            report["stopped"] = (f"round {r} changed the held-out error by {-100 * gain:+.0f} % "
                                 f"(a round must improve it by {100 * opts.task_gain:.0f} % to go on)")
            break
    else:
        report["stopped"] = (f"{rounds} round(s), the most " + ("a quick session runs" if rounds < opts.task_rounds
                                                                 else "--task-rounds allows"))
    report.update(samples=int(sum(c["round_samples"] for c in curve)), curve=curve)
    step.report["task_excitation"] = report
    step.say(f"task excitation: {len(curve)} round(s), {report['samples']} samples; stopped: {report['stopped']}")
    files = [f for name in report["rounds"] for f in _files(step.out / name)]
    step.done("task", files, {"report": report, **data})
    return data


def _fit_step(step, robot, opts, cameras, data):
    """3. fit (both backbone kinds unless --kind says which): the calibrated model, or the one a finished fit wrote."""
    if "fit" in step.reused:
        from tdcr.control.fit_cmd import load_params
        model = load_params(step.out / "fit.json")
        step.report["fit"] = step.reused["fit"]["fit"]
        step.say(f"fit: reused fit.json ({model.kind} backbone)")
        step.done("fit")
        return model
    t0 = time.perf_counter()
    # one camera sees rays: the fit takes them as such (the plane its eyes assume is wrong off the test's plane)
    center = camera_center(cameras[0]) if len(cameras) == 1 else None
    result, fit_eval = fit_session_model(robot, data["q"], data["tip"], opts.kind, seed=opts.seed, center=center,
                                         direction=data["direction"])
    model = result.model
    write_text_atomic(step.out / "fit.json", result.to_json())
    step.report["fit"] = {"seconds": time.perf_counter() - t0, **jsonable(fit_eval),
                          "parameters": jsonable(result.to_dict().get("parameters", {}))}
    step.done("fit", [step.out / "fit.json"], {"fit": step.report["fit"]})
    for k, sc in fit_eval["kinds"].items():
        step.say(f"fit {k}: held-out RMSE {sc['held_out']['rmse'] * 1e3:.2f} mm "
                 f"(nominal {sc['held_out_nominal']['rmse'] * 1e3:.2f} mm), cross-validated {sc['cv_rmse'] * 1e3:.2f} mm")
    step.say(f"fit in {step.report['fit']['seconds']:.2f} s: {model.kind} backbone (chosen by {fit_eval['chosen_by']}), "
             f"held-out RMSE {fit_eval['held_out']['rmse'] * 1e3:.2f} mm "
             f"(nominal {fit_eval['held_out_nominal']['rmse'] * 1e3:.2f} mm) on {len(data['q'])} samples")
    res = fit_eval.get("residual")
    if res is None:
        step.say("residual: not learned (one camera: the samples are rays, not points)" if center is not None
                 else "residual: off")
    elif res["chosen"] is None:
        step.say(f"residual: not used, it did not beat the physics in cross-validation "
                 f"({res['cv_rmse_m']['blocked'] * 1e3:.3f} against {res['physics_cv_rmse_m'] * 1e3:.3f} mm)")
    else:
        step.say(f"residual: used; cross-validated RMSE {res['cv_rmse_m']['random'] * 1e3:.3f} mm (random folds), "
                 f"{res['cv_rmse_m']['blocked'] * 1e3:.3f} mm (blocks) against {res['physics_cv_rmse_m'] * 1e3:.3f} mm "
                 f"for the physics alone")
    return model


def _reachability(step, model, test_traj, limits):
    """How close the calibrated model can come to each target within the actuator limits."""
    reach = reach_distances(model, test_traj.tip, limits)
    step.report["reachability"] = {"model": model.kind, "rmse_floor_m": rmse_floor(reach),
                                   "max_distance_m": float(reach.max()), "out_of_reach": int(np.sum(reach > 1e-4)),
                                   "samples": int(len(reach)), "distances_m": reach.tolist()}
    step.say(f"reachability: {int(np.sum(reach > 1e-4))} of {len(reach)} targets out of the calibrated model's reach "
             f"(> 0.1 mm), up to {reach.max() * 1e3:.2f} mm: RMSE floor {rmse_floor(reach) * 1e3:.2f} mm")
    return reach


def _test_steps(step, rig, robot, opts, cameras, nominal, model, limits, test_traj, viz, rerun_args, reach) -> dict:
    """4. test runs: independent given the fit, so on a rig that can make independent copies they run in parallel."""
    todo = SessionOptions(**{**opts.__dict__, "modes": tuple(m for m in opts.modes if m not in step.reused)})
    fresh = _test_runs(rig, step.out, robot, todo, cameras, nominal, model, limits, test_traj, viz, rerun_args,
                       {"reach_distances_m": reach.tolist()}) if todo.modes else {}
    runs = {}
    for mode in opts.modes:
        if mode in step.reused:
            from tdcr.control.compare import load_run
            runs[mode] = load_run(step.out / mode)
            summary, events = step.reused[mode]["summary"], step.reused[mode]["events"]
            step.say(f"{mode}: reused (--resume, inputs unchanged)")
            step.done(mode)
        else:
            runs[mode] = run = fresh[mode]
            n_done = test_traj.index(run.t_s[-1]) + 1 if len(run.t_s) else 0
            run.summary["rmse_floor_m"] = rmse_floor(reach[:n_done])
            summary, events = jsonable(run.summary), run.events
            step.done(mode, _files(step.out / mode), {"summary": summary, "events": events})
        step.report["modes"][mode] = summary
        for t_ev, msg in events:
            step.say(f"{mode} t={_num(t_ev, 's')}: {msg}")
        step.say(f"{mode}: RMSE vision {_mm(summary.get('rmse_vision_m'))} mm"
                 + (f", true {_mm(summary.get('rmse_true_m'))} mm" if "rmse_true_m" in summary else "")
                 + (f" (reachability floor {_mm(summary.get('rmse_floor_m'))} mm)")
                 + (f" [{summary['fault']}]" if summary.get("fault") else ""))
    return runs


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file())


def session_limits(rig, robot: Robot) -> Limits:
    """The controllers' limits: the robot's stroke, narrowed to what the rig accepts (:meth:`Rig.limits`).

    Parameters
    ----------
    rig : Rig
    robot : Robot

    Returns
    -------
    Limits
    """
    limits = Limits.from_robot(robot)
    declared = rig.limits()
    if declared is None:
        return limits
    lo, hi = (np.asarray(v, float) for v in declared)
    return Limits(np.maximum(limits.q_min, lo), np.minimum(limits.q_max, hi), limits.pretension, limits.speed)


def dry_run(rig, robot: Robot, opts: SessionOptions, test_traj) -> dict:
    """Check a session without moving anything or writing a file; print its plan.

    Opens the rig in its dry-run mode (it logs what it would open and home),
    checks the cameras it would track with and the trajectories, and prints
    the plan: runs, their samples and durations, the first commands.

    Parameters
    ----------
    rig : Rig
    robot : Robot
    opts : SessionOptions
    test_traj : Trajectory

    Returns
    -------
    dict
        ``{"dry_run": True, "plan": [lines]}``.

    Raises
    ------
    InputError
        What is not ready (e.g. a camera without its calibration file or base2camera).
    """
    limits = session_limits(rig, robot)
    exc = spiral_excitation(robot, opts)
    traj = quick_trajectory(test_traj, int(opts.quick), speed=robot.actuators.speed) if opts.quick else test_traj
    plan = [f"dry run: {rig.kind} rig, robot {robot.name!r}, {robot.n_tendons} tendons, {rig.fps:g} fps"]
    cams = rig.cameras
    problems = []
    if not cams:
        problems.append("the rig has no camera")
    for k, c in enumerate(cams):
        if c is None:
            problems.append(f"camera {k} has no calibration file (camera.calibration_file; tdcr camera calibrate)")
        elif getattr(c, "base2camera", None) is None:
            problems.append(f"camera {k} has no base2camera (tdcr camera locate)")
        else:
            plan.append(f"camera {k}: {c.width}x{c.height} px, f = {c.focal_px:.1f} px, located")
    plan.append(f"excitation: {len(exc.t_s)} configurations, {exc.duration + opts.lead_in_s:.0f} s")
    if _task_rounds(opts):
        per_round = min(max(4, opts.task_samples // (2 if opts.quick else 1)), len(traj.t_s))
        plan.append(f"task excitation: up to {_task_rounds(opts)} round(s) of {per_round} samples along the test "
                    f"trajectory's "
                    f"displacements, while a round improves the held-out error by {100 * opts.task_gain:.0f} %")
    for mode in opts.modes:
        plan.append(f"{mode}: trajectory {traj.name!r}, {len(traj.t_s)} samples, {traj.duration + opts.lead_in_s:.0f} s")
    q0 = limits.clamp(exc.q[1])
    plan.append("first excitation command after home: q = [" + ", ".join(f"{v * 1e3:.2f}" for v in q0) + "] mm")
    with rig:
        rig.start()
        rig.stop()
    for line in plan:
        print(line)
    if problems:
        raise InputError("dry run: not ready: " + "; ".join(problems))
    print("dry run: ready (nothing moved, nothing written)")
    return {"dry_run": True, "plan": plan}


def _calibrate(rig, out, opts, report, say, viz):
    """1. cameras: whatever the rig declares it can do (rendered boards, or its configured camera files)."""
    t0 = time.perf_counter()
    cameras, cam_report = rig.calibrate_cameras(out / "cameras", n_views=8 if opts.quick else 12, seed=opts.seed)
    report["camera_calibration"] = cam_report
    parts = []
    for c in cam_report["cameras"]:
        if "focal_error_rel" in c:
            parts.append(f"cam{c['camera']} f err {100 * c['focal_error_rel']:+.3f} %, "
                         f"reproj {c['reprojection_rms_px']:.3f} px")
        else:
            parts.append(f"cam{c['camera']} from {c.get('from', 'the rig')}")
    say(f"cameras calibrated in {time.perf_counter() - t0:.1f} s: " + "; ".join(parts))
    if viz is not None:
        viz.log_cameras(cameras)
    return cameras


def _test_runs(rig, out, robot, opts, cameras, nominal, model, limits, traj, viz, rerun_args, meta=None) -> dict:
    """The test runs, one per mode; in worker processes (control/executor.py) when the rig declares ``parallel``.

    A signal to the session raises :class:`tdcr.control.workers.Interrupted` in the main process (the
    CLI installs :func:`tdcr.control.workers.signals_raise`); the executor then closes its workers.
    """
    jobs = []
    for mode in opts.modes:
        r = rig.fresh()
        if mode == "closed_loop":
            r.inject(opts.faults)
        served = getattr(viz, "serve_url", None)
        jobs.append((mode, r, out, robot, opts, cameras, nominal, model, limits, traj, viz is not None,
                     viz.recording_id if viz is not None else None,
                     {**(rerun_args or {}), "serve_url": served} if served else rerun_args, meta))
    workers = min(len(jobs), os.cpu_count() or 1, opts.workers) if rig.parallel else 1
    from tdcr.control.executor import Executor, Job
    # the batch layer every command shares (control/executor.py): a LocalCluster here;
    # inline, the runs log into the session's own viz
    named = [Job(job[0], (job,), {} if workers > 1 else {"viz": viz}) for job in jobs]
    with Executor("local" if workers > 1 else "serial", workers if workers > 1 else None, progress=False) as ex:
        try:
            # capture=False: the runs' progress and warnings reach the terminal as they happen
            done = {o.name: o for o in ex.map(_run_mode, named, capture=False)}
        except KeyboardInterrupt as e:
            from tdcr.control.workers import stop_process_tree
            # SIGINT/SIGTERM: every worker gets it now, before the executor's own (slower) close
            stop_process_tree(getattr(e, "signum", signal.SIGINT))
            raise
    for mode in opts.modes:
        o = done[mode]
        if not o.ok:
            raise o.exception if o.exception is not None else RuntimeError(f"{mode} run failed: {o.error}")
    return {mode: done[mode].value for mode in opts.modes}


def _write_report(out, report, runs, opts, viz, t_start):
    from tdcr.control.compare import plot_runs, report_markdown
    plot_runs(runs, out)
    if viz is not None:
        viz.log_summary({m: r for m, r in runs.items() if hasattr(r, "traj")})   # runs of this invocation
        viz.rec.flush()
        main_part = out / "session.rrd.part"
        parts = [out / f"{mode}.rrd.part" for mode in opts.modes if (out / f"{mode}.rrd.part").exists()]
        if viz.serve_url is None:
            viz.close()
        if parts:
            from tdcr.control.viz import merge_rrd
            merge_rrd([main_part, *parts], out / "session.rrd")
        else:
            os.replace(main_part, out / "session.rrd")
    report["wall_s"] = time.perf_counter() - t_start
    report["outputs"] = {"report_md": "report.md", "plots": ["trajectories.png", "errors.png"],
                         "rrd": "session.rrd" if opts.rerun else None, "fit": "fit.json"}
    report["complete"] = True
    report["finished"].append("report")
    write_text_atomic(out / "report.md", report_markdown(report))
    write_json_atomic(out / "report.json", report)
    if viz is not None and viz.serve_url is not None:
        if viz.keep_serving:
            viz.serve_until_interrupted()
        viz.close()


def _run_mode(job, viz=None) -> RunResult:
    """One test run (a worker process's job, or inline)."""
    mode, rig, out, robot, opts, cameras, nominal, model, limits, traj, log_rrd, recording_id, rerun_args, meta = job
    from tdcr.control.console import configure_worker_logging
    configure_worker_logging()      # warnings to stderr, and to the parent's --log-file
    if mode == "open_loop_nominal":
        ctrl = OpenLoop(nominal, limits, 1 / opts.fps)
    elif mode == "open_loop_calibrated":
        ctrl = OpenLoop(model, limits, 1 / opts.fps)
    else:
        ctrl = make_controller(opts.controller, model, limits, dt=1 / opts.fps, **dict(opts.gains))
        if len(cameras) == 1:
            ctrl.sight = camera_center(cameras[0])     # feed back only what one camera sees
    own_viz = None
    if viz is None and log_rrd:
        from tdcr.control.viz import SessionViz
        # live viewers get the worker's stream too; the part file is merged into session.rrd
        own_viz = viz = SessionViz(out / f"{mode}.rrd.part", robot, recording_id=recording_id,
                                   rerun_args=_worker_rerun_args(rerun_args), image_every=opts.image_every)
    try:
        run = run_trajectory(mode, rig, make_eyes(cameras, robot), ctrl, traj, out / mode, cameras=cameras,
                             video=opts.video, viz=viz, progress=opts.progress, position=list(MODES).index(mode),
                             codec=opts.codec, extra_meta=meta)
        if own_viz is not None:
            own_viz.log_summary({mode: run})
        return run
    finally:
        if own_viz is not None:
            own_viz.close()


def _worker_rerun_args(rerun_args) -> dict:
    """A worker's viewer sinks: the parent's, but a served session is reached through its server's URL."""
    a = {k: v for k, v in (rerun_args or {}).items() if k not in ("serve", "serve_host", "serve_port", "keep_serving")}
    if (rerun_args or {}).get("serve_url"):
        a["also_connect"] = [rerun_args["serve_url"]]
    return a


def _check_one_camera(traj, robot: Robot, tol_m: float = 1e-3) -> None:
    """One camera measures the tip on a plane (y = the tip marker's offset in {B}): refuse a trajectory off it."""
    tm = robot.tip_marker
    y0 = float(tm.offset[1]) if tm is not None else 0.0
    off = float(np.max(np.abs(traj.tip[:, 1] - y0)))
    if off > tol_m:
        raise InputError(f"--cameras 1: one camera measures the tip only in the plane y = {y0 * 1e3:.1f} mm of the "
                         f"base frame, and trajectory {traj.name!r} leaves it by up to {off * 1e3:.1f} mm; use "
                         f"--cameras 2 (or a planar trajectory)")


def _warnings(report: dict, say) -> list:
    """What made things worse, said loudly: calibration worse than nominal on held-out data, closed loop
    worse than open loop, a run's RMSE dominated by the reachability floor (a note, not a failure)."""
    warn = []
    f = report.get("fit", {})
    if f and f["held_out"]["rmse"] > f["held_out_nominal"]["rmse"]:
        warn.append(f"the calibrated {f['kind']} model is worse than the nominal one on held-out samples "
                    f"({f['held_out']['rmse'] * 1e3:.2f} mm against {f['held_out_nominal']['rmse'] * 1e3:.2f} mm)")
    modes = report.get("modes", {})
    key = "rmse_true_m" if all("rmse_true_m" in m for m in modes.values()) else "rmse_vision_m"
    ol, cl = modes.get("open_loop_calibrated", {}), modes.get("closed_loop", {})
    if ol and cl:
        if cl.get("fault") and not ol.get("fault"):
            warn.append(f"the closed loop stopped on a fault ({cl['fault']}) where the open loop did not")
        elif cl.get(key) is not None and ol.get(key) is not None and cl[key] > ol[key] + _same_m(ol[key]):
            warn.append(f"the closed loop is worse than the calibrated open loop ({key[5:-2]} RMSE "
                        f"{cl[key] * 1e3:.3f} mm against {ol[key] * 1e3:.3f} mm)")
    for msg in warn:
        say(f"WARNING: {msg}")
    for mode, m in modes.items():
        rmse, floor = m.get(key), m.get("rmse_floor_m")
        if rmse and floor and floor >= 0.5 * rmse:
            say(f"note: {mode}: the reachability floor {floor * 1e3:.2f} mm is {100 * floor / rmse:.0f} % of its "
                f"RMSE {rmse * 1e3:.2f} mm: targets off the calibrated model's reachable set, not the control, "
                f"limit it")
    return warn


def _same_m(rmse: float) -> float:
    """Two runs' RMSE closer than this are the same (m): 2 % or 10 um, whichever is larger.

    Both loops at a reachability floor land on the same nearest points (the rod
    plant, --quick 8: 4.3295 against 4.3292 mm); a difference that small is the noise of the
    samples, not feedback that made things worse.
    """
    return max(0.02 * rmse, 1e-5)


def _mm(v):
    return "-" if v is None else f"{v * 1e3:.2f}"


def _num(v, unit: str) -> str:
    return "-" if v is None or not math.isfinite(float(v)) else f"{float(v):.2f} {unit}"
