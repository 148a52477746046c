"""One run: drive a trajectory on a rig, track every frame, record everything.

The run loop of every session step (excitation and test runs alike), a
:class:`Pipeline`::

    for each frame: target = traj(t) -> controller.step(measured) -> rig.command -> rig.read  (RigSource)
                    -> sinks that record what was seen (recording tables, video)
                    -> eyes.step -> sinks of the tracked frame (track.csv, the result's buffers, viewer)
                    -> stall watch, hold clock

(the sinks are in :mod:`tdcr.control.sinks`, the per-stage profile in
:mod:`tdcr.control.profile`, holds that end when the actuators have settled
in :mod:`tdcr.control.holds`), plus the :class:`StallDetector` that stops a
run on a seized actuator, the :class:`RunResult` it returns, and
:func:`settled_pairs`, the (q, tip) samples a fit takes from a run. Knows
nothing of sessions or of which rig it drives: it asks the rig
(``has_truth``, ``counters``, ``meta``, ``stage_times``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tdcr.control.exceptions import RigFault
from tdcr.control.holds import HoldClock, SettledHolds
from tdcr.control.metrics import completed_holds, settled_errors, summarise
from tdcr.control.profile import RunProfile, StageTimes
from tdcr.control.recording import RecordingWriter, TrackWriter, camera_to_dict, jsonable
from tdcr.control.sinks import FrameRecord, RecordingSink, RunBuffers, TrackSink, VideoSink, ViewerSink
from tdcr.control.trajectories import Trajectory

log = logging.getLogger(__name__)

__all__ = ["StallDetector", "StallWatch", "RigSource", "SettledHolds", "HoldClock", "Pipeline", "RunResult",
           "run_trajectory", "settled_means", "settled_pairs", "recorded_pairs"]


class StallDetector:
    """Flags an actuator that is told to move but whose encoder does not.

    A tendon is stalled when its command has been more than ``min_error``
    (m) from its encoder for ``window_s`` while the encoder moved less than
    ``min_motion`` (m): a moving actuator covers speed * window_s (2.8 mm in
    0.5 s at 5.7 mm/s), so 0.1 mm is far below any real motion and far above
    encoder noise. Detection takes window_s plus the actuators' latency.

    Parameters
    ----------
    n : int
        Tendons.
    fps : float
        Frame rate (Hz).
    window_s : float
        (s).
    min_error : float
        (m).
    min_motion : float
        (m).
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
    """One run: what was commanded, seen and true, frame by frame, and its figures.

    Attributes
    ----------
    name : str
    folder : Path
    t_s : ndarray (n,)
    target, tip_vision, tip_std : ndarray (n, 3)
        (m).
    tip_true : ndarray (n, 3) or None
    tracking_ok : ndarray of bool (n,)
    q_cmd, q_enc : ndarray (n, n_tendons)
        (m).
    traj : Trajectory
    summary : dict
        The run's figures (SI).
    events : list of (t_s, str)
    fault : str or None
        Why the run stopped early.
    profile : dict or None
        Where the run's time went: CPU and wall ms per frame of each stage
        (:meth:`tdcr.control.profile.RunProfile.to_dict`; also ``summary["profile"]``).
    t_end : float or None
        End of the last hold (s), where holds ended when the actuators settled
        (:class:`SettledHolds`); None: one median hold after its start.
    """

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
    profile: dict | None = None
    t_end: float | None = None


class RigSource:
    """The rig's side of the loop: one command and one read a frame, on the run's clock.

    The run's clock starts at its first sample (a rig reused across runs
    keeps its own). The next command is for the next frame: ``(i + 1) / fps``
    while frames come on schedule (a simulated rig's clock is exact), else the
    last frame's time plus a period (a real camera may fall behind).

    Parameters
    ----------
    rig : Rig
    stages : StageTimes
        Where the rig's time goes (``rig``; the rig's own ``plant`` and ``render`` come from the rig).
    """

    def __init__(self, rig, stages: StageTimes):
        self.rig, self.fps, self.stages = rig, float(rig.fps), stages
        self._t0 = None
        self.t_next = 0.0

    def exchange(self, i: int, q, since):
        """Command ``q`` for the next frame's time and read frame ``i``.

        Parameters
        ----------
        i : int
            Frame number.
        q : ndarray, (n_tendons,)
            Commanded displacements (m).
        since : (float, float)
            :meth:`StageTimes.tic` before the call (the rig's stage starts there).

        Returns
        -------
        RigSample
            On the run's clock.
        """
        self.rig.command(self.t_next, q)
        s = self.rig.read()
        self.stages.toc("rig", since)
        self._t0 = s.t_s if self._t0 is None else self._t0
        if self._t0:
            s = replace(s, t_s=s.t_s - self._t0)
        on_time = abs(s.t_s - i / self.fps) < 0.25 / self.fps
        self.t_next = (i + 1) / self.fps if on_time else s.t_s + 1.0 / self.fps
        return s


class StallWatch:
    """Stops a run on a stalled actuator (:class:`StallDetector`), unless the controller backs off.

    Parameters
    ----------
    n_tendons : int
    fps : float
    enabled : bool
    """

    def __init__(self, n_tendons: int, fps: float, enabled: bool = True):
        self.n, self.fps = int(n_tendons), float(fps)
        self.detector = StallDetector(self.n, self.fps) if enabled else None

    def check(self, s, controller) -> None:
        """Watch one sample; an excitation's controller may ease its commands, else :class:`RigFault`.

        Parameters
        ----------
        s : RigSample
        controller : Controller
        """
        if self.detector is None:
            return
        bad = self.detector.update(s.q_cmd, s.q_enc)
        if bad is None:
            return
        if controller.back_off(s.t_s, bad):
            # the controller eased its commands (an excitation): watch the actuators afresh
            self.detector = StallDetector(self.n, self.fps)
            return
        raise RigFault(f"actuator {bad} stalled at t = {s.t_s:.2f} s: commanded {s.q_cmd[bad] * 1e3:.2f} mm, "
                       f"encoder {s.q_enc[bad] * 1e3:.2f} mm and not moving for "
                       f"{self.detector.window / self.fps:.2f} s; run stopped, actuators held")


class Pipeline:
    """source -> eyes -> controller -> rig, each frame's record handed to the sinks.

    The measured tip fed back at frame k is the filter's estimate after frame
    k-1 (the command for a frame is decided before the frame is seen), and
    only an estimate updated by a measurement counts as seen (a coasting
    filter is a guess).

    Parameters
    ----------
    source : RigSource
    eyes : Eyes
    controller : Controller
    traj : Trajectory
    seen, tracked : list of Sink
        Sinks of each frame before and after the eyes look at it (:mod:`tdcr.control.sinks`).
    watch : StallWatch
    stages : StageTimes
    clock : HoldClock
        The trajectory's time (the controller and the targets follow it; the rig the run's clock).
    """

    def __init__(self, source, eyes, controller, traj, seen, tracked, watch, stages, clock):
        self.source, self.eyes, self.controller, self.traj = source, eyes, controller, traj
        self.seen, self.tracked, self.watch, self.stages = list(seen), list(tracked), watch, stages
        self.clock = clock
        self.measured, self.ok, self.q_meas = None, False, None

    def step(self, i: int) -> bool:
        """Frame ``i`` through the whole pipeline; False when the run has ended (its clock passed the end)."""
        st, clock = self.stages, self.clock
        if clock.end is not None:
            return False
        t = st.tic()
        t_traj = clock.traj_time(self.source.t_next)
        target, _ = self.traj.at(t_traj)
        q = self.controller.step(t_traj, target, self.measured, self.ok, q_measured=self.q_meas)
        t = st.toc("control", t)
        s = self.source.exchange(i, q, t)
        if clock.ended(s.t_s):
            return False
        rec = FrameRecord(i, s, target)
        t = st.tic()
        for sink in self.seen:
            sink.write(rec)
            t = st.toc(sink.stage, t)
        r = rec.result = self.eyes.step(s.frames, s.t_s)
        finite = bool(np.all(np.isfinite(r.tip)))
        rec.ok = self.ok = bool(r.flags.accepted) and finite
        self.measured = r.tip if finite else None
        self.q_meas = s.q_enc if np.all(np.isfinite(s.q_enc)) else None
        rec.per_camera = self.eyes.last_detections
        t = st.tic()
        for sink in self.tracked:
            sink.write(rec)
            t = st.toc(sink.stage, t)
        self.watch.check(s, self.controller)
        clock.observe(s, self.source.t_next)
        st.toc("control", t)
        return True


def _recording_meta(name, rig, controller, traj, cameras, video_names, codec, extra_meta) -> dict:
    """recording.json's fields of a run: the rig's, the run's, the cameras', the trajectory's samples."""
    meta = dict(rig.meta())
    meta.update({"trajectory": traj.name, "mode": name, "controller": controller.kind,
                 "cameras": [camera_to_dict(c) for c in cameras], "camera": camera_to_dict(cameras[0]),
                 "videos": video_names, "codec": codec if video_names else None,
                 "samples_t_s": traj.t_s.tolist(), "samples_tip_m": traj.tip.tolist()})
    meta.update(extra_meta or {})
    return meta


def _hold(traj: Trajectory) -> float:
    """The trajectory's median hold (s), the time its last sample is held."""
    return float(np.median(np.diff(traj.t_s))) if len(traj.t_s) > 1 else 1.0


def run_trajectory(name: str, rig, eyes, controller, traj: Trajectory, folder: Path, *, cameras, video=True,
                   viz=None, progress=False, extra_meta=None, stall_detector=True, position=None,
                   codec="JPEG", settle: SettledHolds | None = None) -> RunResult:
    """Drive ``traj`` with ``controller`` on ``rig``, tracking every frame; record everything.

    A :class:`Pipeline` of a :class:`RigSource`, the eyes and the controller,
    each frame handed to the sinks (:mod:`tdcr.control.sinks`): the
    recording's tables, the videos, track.csv, the result's buffers and the
    viewer. A :class:`RigFault` (lost tracking beyond the controller's
    timeout, a stalled actuator, a hardware fault) stops the run safely: the
    rig holds, the recording is closed as incomplete and kept, and the result
    carries the fault's message. Faults to inject are armed on the rig
    beforehand (:meth:`Rig.inject`).

    Parameters
    ----------
    name : str
        The run's name (a mode of the session, or ``excitation``).
    rig : Rig
    eyes : Eyes
        :func:`tdcr.control.eyes.make_eyes`.
    controller : Controller
    traj : Trajectory
    folder : path
        The recording folder (created; refused if it holds a recording).
    cameras : list of Camera
        What the eyes use (recorded in recording.json).
    video : bool
        Record the frames.
    viz : SessionViz, optional
    progress : bool or None
        Progress: a bar on a terminal, plain lines every 10 % otherwise (None); True: a bar; False: none.
    extra_meta : dict, optional
        More recording.json fields.
    stall_detector : bool
        Watch for a stalled actuator: the controller may back off
        (``controller.back_off``, an excitation does), else the run stops.
    position : int, optional
        Row of the progress bar.
    codec : str
        Video codec (tdcr.tracking.video.CODECS).
    settle : SettledHolds, optional
        End each hold once the actuators have settled (robot time saved); the
        result's ``traj`` then holds the samples' as-run start times and
        ``t_end`` the end of the last hold. None: every hold as planned.

    Returns
    -------
    RunResult
        With its :attr:`RunResult.profile`.
    """
    from tdcr.control.console import progress_bar
    hold = _hold(traj)
    # the frame at or just after the last hold's end: a floor left that hold up to a period short of it, and
    # unscored (completed_holds wants a frame within 1.25 periods of a hold's end)
    n_frames = int(math.ceil((traj.duration + hold) * rig.fps - 1e-9))
    robot, stages = rig.robot, StageTimes()
    videos = VideoSink(folder, rig.fps, codec) if video else None
    meta = _recording_meta(name, rig, controller, traj, cameras, videos.filenames(len(cameras)) if video else [],
                           codec, extra_meta)
    recording = RecordingSink(RecordingWriter(folder, meta, robot.n_tendons, [m.name for m in robot.markers],
                                              truth=rig.has_truth, overwrite=True))
    buffers = RunBuffers(n_frames, robot.n_tendons)
    tracked = [TrackSink(TrackWriter(folder / "track.csv", list(eyes.names), len(cameras), eyes.tip_name)), buffers]
    if viz is not None:
        tracked.append(ViewerSink(viz, name, controller))
        viz.begin_run(name, traj.tip)
    seen = [recording] + ([videos] if videos is not None else [])
    clock = HoldClock(traj, rig.fps, traj.duration + hold, settle)
    pipe = Pipeline(RigSource(rig, stages), eyes, controller, traj, seen, tracked,
                    StallWatch(robot.n_tendons, rig.fps, stall_detector), stages, clock)
    profile = RunProfile(stages)
    for part in (rig, eyes) + ((videos,) if videos is not None else ()):
        profile.watch(part)
    fault = _drive(name, pipe, n_frames, progress_bar(n_frames, f"{name:>22}", show=progress, unit="frame",
                                                      position=position))
    profile.stop()
    run_traj, t_end = clock.as_run(traj), None
    if settle is not None:
        t_end = clock.end if clock.end is not None else float(run_traj.t_s[-1] + hold)
        hold = t_end - float(run_traj.t_s[-1])      # the last hold ended when it settled
    summary = _summary(name, buffers, run_traj, hold, rig, controller, fault, profile)
    as_run = {}
    if settle is not None:
        as_run = {"samples_t_s": run_traj.t_s.tolist(), "samples_end_s": t_end, "settled_holds": jsonable(
            {"still_s": settle.still_s, "tol_m": settle.tol})}
    recording.finish(complete=fault is None, summary=jsonable(summary), fault=fault, **as_run)
    res = _result(name, folder, buffers, run_traj, summary, controller, fault, rig.has_truth, summary["profile"])
    return replace(res, t_end=t_end) if t_end is not None else res


def _drive(name, pipe: Pipeline, n_frames: int, bar) -> str | None:
    """Run the pipeline over its frames; the fault that stopped it, or None. The rig holds at the end."""
    rig, fault = pipe.source.rig, None
    try:
        rig.start()
        for i in range(n_frames):
            if not pipe.step(i):
                break
            bar.update(1)
        # hold at the end of the run: the rig must not wait for commands while the session fits or starts the next
        # run (a hardware rig's watchdog trips on a silent second)
        rig.stop()
    except RigFault as e:
        fault = str(e)
        log.error("%s: %s", name, fault)
        rig.stop()
    finally:
        bar.close()
        for sink in pipe.tracked + pipe.seen:
            sink.close()
    return fault


def _summary(name: str, buffers: RunBuffers, traj: Trajectory, hold: float, rig, controller, fault, profile) -> dict:
    """The run's figures: frames, wall time, tracking losses, settled errors (vision, truth), counters, profile."""
    n = buffers.n
    t, tip, ok = buffers.t_s[:n], buffers.tip[:n], buffers.ok[:n]
    wall = profile.total[1]
    summary = {"frames": int(n), "wall_s": wall, "realtime_factor": (n / rig.fps) / max(wall, 1e-9),
               "tracking_lost_frames": int(np.sum(~ok))}
    # only the holds the run finished are scored (a run stopped mid-hold has a tip still on its way)
    n_done, ends = completed_holds(traj.t_s, t, hold_s=hold)
    summary["samples_total"], summary["samples_unfinished"] = len(traj.t_s), len(traj.t_s) - n_done
    if n_done:
        st = traj.t_s[:n_done]
        t_end = min(float(ends[n_done - 1]), t[-1] + 1e-9)     # the last hold's window ends at its last frame
        summary.update(summarise(settled_errors(st, traj.tip[:n_done], t, tip, ok, t_end=t_end), "vision"))
        if rig.has_truth:
            summary.update(summarise(settled_errors(st, traj.tip[:n_done], t, buffers.tip_true[:n], None,
                                                    t_end=t_end), "true"))
    stats = controller.stats
    # one definition of an episode, the controller's (each one is also a "tracking lost" event); shorter gaps
    # are frames without a measurement, said once here
    summary.update({"saturated_steps": stats.saturated_steps, "lost_episodes": stats.lost_episodes,
                    "lost_short_gaps": stats.short_gaps})
    if summary["tracking_lost_frames"]:
        log.info("%s: %d of %d frames without a tip measurement%s%s", name, summary["tracking_lost_frames"], n,
                 f"; {stats.lost_episodes} episode(s) of lost tracking (the events)" if stats.lost_episodes else "",
                 f"; {stats.short_gaps} shorter gap(s), ridden out" if stats.short_gaps else "")
    summary.update(rig.counters())
    if summary.get("actuator_clamps", {}).get("speed"):
        log.info("%s: %d actuator command(s) asked for more than the speed limit; the actuators moved at the limit",
                 name, summary["actuator_clamps"]["speed"])
    summary["fault"] = fault
    summary["profile"] = profile.to_dict(n)
    return summary


def _result(name, folder, b: RunBuffers, traj, summary, controller, fault, has_truth, profile) -> RunResult:
    """The :class:`RunResult` of the buffers' first frames, with the controller's events (and the fault)."""
    n = b.n
    events = [(t_ev if t_ev is not None else float("nan"), msg) for t_ev, msg in controller.stats.events]
    if fault:
        events.append((float(b.t_s[n - 1]) if n else 0.0, fault))
    return RunResult(name, folder, b.t_s[:n], b.target[:n], b.tip[:n], b.tip_std[:n],
                     b.tip_true[:n] if has_truth else None, b.ok[:n], b.q_cmd[:n], b.q_enc[:n], traj, summary,
                     events, fault, profile)


def settled_means(samples_t, t_s, q_enc, tip, ok, window_s=0.3, *, return_direction=False, move_tol=2e-5,
                  t_end=None):
    """(q_enc, tip) means over the last ``window_s`` of each hold where the tip was tracked.

    With ``return_direction`` also the direction each tendon last moved in
    before the end of the hold (what a model with hysteresis needs): the sign
    of its final encoder reading less the last reading more than ``move_tol``
    away from it (so an encoder that dithers by a count at a hold does not
    set it), 0 for a tendon that never moved.

    Parameters
    ----------
    samples_t : ndarray, (k,)
        Start times of the holds (s); each hold ends where the next starts,
        the last one a median hold after its start.
    t_s : ndarray, (n,)
        Frame times (s).
    q_enc : ndarray, (n, n_tendons)
        Encoder displacements per frame (m).
    tip : ndarray, (n, 3)
        Tracked tip per frame (m).
    ok : ndarray of bool, (n,)
        Frames whose tip estimate was updated by a measurement.
    window_s : float
        Averaging window at the end of each hold (s); at least 2.5 frames.
    return_direction : bool
        Also return the directions of the last moves.
    move_tol : float
        Smallest encoder change that counts as a move (m).
    t_end : float, optional
        End of the last hold (s); default one median hold after its start.

    Returns
    -------
    q : ndarray, (m, n_tendons)
    tip : ndarray, (m, 3)
        One row per hold with at least 2 tracked frames in its window.
    direction : ndarray, (m, n_tendons), only with ``return_direction``
        -1, 0 or +1.
    """
    samples_t = np.asarray(samples_t, float)
    hold = float(np.median(np.diff(samples_t))) if len(samples_t) > 1 else 1.0
    ends = np.append(samples_t[1:], samples_t[-1] + hold if t_end is None else float(t_end))
    if len(t_s) > 1:
        window_s = max(window_s, 2.5 * float(np.median(np.diff(t_s))))  # >= 2 frames at low frame rates
    qs, tips, dirs = [], [], []
    q_enc = np.asarray(q_enc, dtype=float)
    for t1 in ends:
        sel = (t_s >= t1 - window_s) & (t_s < t1) & ok
        if np.sum(sel) >= 2:
            qs.append(q_enc[sel].mean(axis=0))
            tips.append(tip[sel].mean(axis=0))
            if return_direction:
                dirs.append(_last_move(q_enc[: np.flatnonzero(sel)[-1] + 1], move_tol))
    n = np.shape(q_enc)[1] if np.ndim(q_enc) == 2 else 0
    out = np.array(qs).reshape(-1, n), np.array(tips).reshape(-1, 3)
    return (*out, np.array(dirs).reshape(-1, n)) if return_direction else out


def _last_move(q, tol):
    """Sign of q[-1] - (the last row more than ``tol`` from it), per column; 0 where none is (q: (k, n))."""
    away = np.abs(q - q[-1]) > tol
    d = np.zeros(q.shape[1])
    for j in np.flatnonzero(away.any(axis=0)):
        d[j] = np.sign(q[-1, j] - q[np.flatnonzero(away[:, j])[-1], j])
    return d


def settled_pairs(run: RunResult, window_s=0.3, *, return_direction=False):
    """(q_enc, tip_vision) means over the last ``window_s`` of each hold of a run (:func:`settled_means`).

    Parameters
    ----------
    run : RunResult
    window_s : float
        (s).
    return_direction : bool
        Also the direction of each tendon's last move before each hold's end.

    Returns
    -------
    q, tip : ndarray
    direction : ndarray, only with ``return_direction``
    """
    return settled_means(run.traj.t_s, run.t_s, run.q_enc, run.tip_vision, run.tracking_ok, window_s,
                         return_direction=return_direction, t_end=run.t_end)


def recorded_pairs(folder, window_s=0.3, *, return_direction=False):
    """Settled (q_enc, tip) pairs of a recording folder, or of every tracked recording in a session folder.

    The encoder samples come through :class:`tdcr.control.rigs.recorded.RecordedRig`,
    the tip from the run's ``track.csv`` (frames whose filter accepted a
    measurement), the holds from recording.json's ``samples_t_s``.

    Parameters
    ----------
    folder : path
        A recording folder (recording.json and track.csv), or a session folder
        holding such recordings (excitation and test runs).
    window_s : float
        Averaging window at the end of each hold (s).
    return_direction : bool
        Also the direction of each tendon's last move before each hold's end (:func:`settled_means`).

    Returns
    -------
    q : ndarray, (m, n_tendons)
    tip : ndarray, (m, 3)
    labels : list of str
        The recording each pair came from.
    direction : ndarray, (m, n_tendons), only with ``return_direction``

    Raises
    ------
    FileFormatError
        No tracked recording in the folder, or a recording without its samples.
    """
    from tdcr.control.exceptions import FileFormatError
    from tdcr.control.recording import read_csv_table
    from tdcr.control.rigs.recorded import RecordedRig
    folder = Path(folder)
    if (folder / "recording.json").is_file():
        runs = [folder]
    else:
        runs = sorted(p.parent for p in folder.glob("*/recording.json") if (p.parent / "track.csv").is_file())
    if not runs:
        raise FileFormatError(folder, "recording.json", "not a recording or session folder with a tracked run "
                              "(recording.json and track.csv)")
    qs, tips, dirs, labels = [], [], [], []
    for run in runs:
        rig = RecordedRig(run)
        samples = rig.recording.meta.get("samples_t_s")
        if not samples:
            raise FileFormatError(run / "recording.json", "samples_t_s", "missing: not a trajectory run")
        cols, data, _ = read_csv_table(run / "track.csv")
        try:
            tip = data[:, [cols.index(f"tip_filt_{a}_m") for a in "xyz"]]
            ok = data[:, cols.index("accepted")] > 0.5
            t_track = data[:, cols.index("t_s")]
        except ValueError as e:
            raise FileFormatError(run / "track.csv", None, f"missing column: {e}") from None
        n = min(len(rig), len(t_track))
        rig.start()
        q_enc = np.array([rig.read().q_enc for _ in range(n)]).reshape(n, rig.robot.n_tendons)
        q, p, d = settled_means(samples, t_track[:n], q_enc, tip[:n], ok[:n] & np.all(np.isfinite(tip[:n]), 1),
                                window_s, return_direction=True, t_end=rig.recording.meta.get("samples_end_s"))
        qs.append(q)
        tips.append(p)
        dirs.append(d)
        labels += [run.name] * len(q)
    out = np.concatenate(qs), np.concatenate(tips), labels
    return (*out, np.concatenate(dirs)) if return_direction else out
