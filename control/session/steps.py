"""The steps of a session, each a function of one :class:`SessionContext`.

cameras -> excitation (the spiral) -> task rounds (excitation along the test trajectory) -> fit ->
reachability -> test runs (:mod:`tdcr.control.session.parallel`). A step already finished in the
folder with the same inputs (``--resume``) is read back instead of run.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tdcr.calib.fit import n_free_parameters
from tdcr.calib.model import KINDS
from tdcr.calib.recipe import fit_session_model, ray_errors
from tdcr.calib.robot import Robot
from tdcr.calib.specs import excitation_spec
from tdcr.control.controllers import ExcitationPlayback, Limits
from tdcr.control.exceptions import InputError, RigFault
from tdcr.control.eyes import make_eyes
from tdcr.control.memory_excitation import MEMORY_RUN, memory_radii, memory_trajectory
from tdcr.control.run import SettledHolds, run_trajectory, settled_pairs
from tdcr.control.session.options import EXCITATION_SAMPLES_PER_PARAMETER, MIN_FIT_SAMPLES, SessionOptions
from tdcr.control.trajectories import Trajectory, excitation_trajectory, settling_holds, task_excitation, with_lead_in
from tdcr.tracking.camera import camera_center

__all__ = ["SessionContext", "RigSpec", "spiral_excitation", "memory_excitation", "MEMORY_RUN", "spiral_samples",
           "memory_fit_radii", "session_limits", "check_one_camera", "files_in", "cameras_step", "excitation_step",
           "task_step", "one_camera_center"]


@dataclass(frozen=True)
class RigSpec:
    """How to build the session's rig anew (in a worker process too): its registry name and options.

    Parameters
    ----------
    name : str
        A rig name or ``MODULE:FACTORY`` (:func:`tdcr.control.rigs.open_rig`).
    robot : Robot
    options : RigOptions
    """

    name: str
    robot: Robot
    options: object

    def build(self):
        """A new rig from its factory (never a copy of a live one)."""
        from tdcr.control.rigs import open_rig
        return open_rig(self.name, self.robot, self.options)


@dataclass
class SessionContext:
    """Everything a session's steps share: the folder, the rig, the options, the report, the viewer.

    Attributes
    ----------
    out : Path
        The (locked) session folder.
    robot : Robot
        The nominal robot.
    opts : SessionOptions
    rig : Rig
        The opened rig; runs get ``rig.fresh()`` copies.
    rig_spec : RigSpec or None
        How a worker builds its own rig; None when the caller passed a rig object (runs then stay in
        this process).
    test_traj : Trajectory
        The test trajectory as loaded (before ``--quick`` thins it).
    manifest, keys, reused
        Resume bookkeeping (:mod:`tdcr.control.session.store`).
    report : dict
        The report being filled in.
    viz : SessionViz or None
    rerun_args : dict or None
    t_start : float
        ``time.perf_counter()`` at the start.
    cameras : list
        Set by the cameras step.
    limits : Limits
        Set after the cameras step.
    pool : Executor or None
        The test runs' worker processes, started early (:func:`~.parallel.start_test_workers`).
    early : tuple or None
        (backbone kind, Submitted): the nominal open loop started before the fit.
    """

    out: Path
    robot: Robot
    opts: SessionOptions
    rig: object
    rig_spec: RigSpec | None
    test_traj: Trajectory
    manifest: object
    keys: dict
    reused: dict
    report: dict
    viz: object = None
    rerun_args: dict | None = None
    t_start: float = field(default_factory=time.perf_counter)
    cameras: list = field(default_factory=list)
    limits: Limits | None = None
    pool: object = None
    early: object = None

    def say(self, msg: str) -> None:
        """An event: in the report (seconds since the start), the viewer, on stderr and in ``--log-file``."""
        from tdcr.control.console import say
        self.report["events"].append((round(time.perf_counter() - self.t_start, 2), msg))
        if self.viz is not None:
            self.viz.log_event(msg)
        say(msg)

    def done(self, name: str, files=None, data=None) -> None:
        """Step ``name`` finished: recorded in the manifest (when it ran) and in the report."""
        if files is not None:
            self.manifest.record(name, self.keys[name], files, data)
        self.report["finished"].append(name)


def files_in(folder: Path) -> list[Path]:
    """Every file under ``folder``, sorted (what a step's manifest entry hashes).

    Parameters
    ----------
    folder : Path

    Returns
    -------
    list of Path
    """
    return sorted(p for p in folder.rglob("*") if p.is_file())


def cameras_step(ctx: SessionContext) -> list:
    """1. cameras: calibrated (or the rig's), or reused.

    Parameters
    ----------
    ctx : SessionContext

    Returns
    -------
    list of Camera
    """
    from tdcr.control.session import store
    if "cameras" in ctx.reused:
        cameras = store.load_cameras(ctx.out, ctx.reused["cameras"])
        ctx.report["camera_calibration"] = ctx.reused["cameras"]["report"]
        ctx.say(f"cameras: reused {len(cameras)} calibrated cameras (--resume, inputs unchanged)")
    else:
        cameras = _calibrate(ctx)
        files = sorted((ctx.out / "cameras").glob("*.yaml"))
        ctx.done("cameras", files, {"report": ctx.report["camera_calibration"],
                                    "files": [f.relative_to(ctx.out).as_posix() for f in files]})
    if ctx.viz is not None:
        ctx.viz.log_cameras(cameras)
    if "cameras" in ctx.reused:
        ctx.done("cameras")
    return cameras


def _calibrate(ctx: SessionContext) -> list:
    """Whatever the rig declares it can do (rendered boards, or its configured camera files)."""
    t0 = time.perf_counter()
    # as many board views in a quick session as in a full one: the closed loop is no better than the cameras'
    # calibration, whose bias it cannot see (docs/performance.md)
    cameras, cam_report = ctx.rig.calibrate_cameras(ctx.out / "cameras", n_views=12, seed=ctx.opts.seed)
    ctx.report["camera_calibration"] = cam_report
    parts = []
    for c in cam_report["cameras"]:
        if "focal_error_rel" in c:
            parts.append(f"cam{c['camera']} f err {100 * c['focal_error_rel']:+.3f} %, "
                         f"reproj {c['reprojection_rms_px']:.3f} px")
        else:
            parts.append(f"cam{c['camera']} from {c.get('from', 'the rig')}")
    ctx.say(f"cameras calibrated in {time.perf_counter() - t0:.1f} s: " + "; ".join(parts))
    return cameras


def spiral_excitation(robot: Robot, opts: SessionOptions) -> Trajectory:
    """The session's first excitation: the spiral of bends and common mode, each sample held until settled.

    Parameters
    ----------
    robot : Robot
    opts : SessionOptions

    Returns
    -------
    Trajectory
    """
    exc = excitation_trajectory(robot, spiral_samples(robot, opts), opts.hold_s)
    return settling_holds(exc, robot.actuators.speed, min_hold_s=opts.hold_s)


def memory_excitation(robot: Robot, opts: SessionOptions) -> Trajectory:
    """The run that identifies the memory (``--memory``): each tendon's decaying back-and-forth.

    Around the spiral's last configuration (its largest bend, where the tendons are loaded and the tip
    moves most per millimetre of tendon), with its common mode; a run of its own, after the task rounds
    (:func:`tdcr.control.memory_excitation.memory_trajectory`), with its lead-in.

    Parameters
    ----------
    robot : Robot
    opts : SessionOptions

    Returns
    -------
    Trajectory
    """
    spiral = excitation_trajectory(robot, spiral_samples(robot, opts), opts.hold_s)
    traj = memory_trajectory(robot, spiral.q[-1], spiral.common[-1], opts.hold_s)
    return with_lead_in(settling_holds(traj, robot.actuators.speed, min_hold_s=opts.hold_s), opts.lead_in_s)


def memory_fit_radii(opts: SessionOptions):
    """The play radii (m) a session's memory fit uses: those its excitation's reversals identify (None without --memory).

    Parameters
    ----------
    opts : SessionOptions

    Returns
    -------
    ndarray or None
    """
    return memory_radii() if opts.memory else None


def spiral_samples(robot: Robot, opts: SessionOptions) -> int:
    """Configurations of the spiral: ``opts.excitation_samples`` or, by default, a number sized to the fit.

    By default :data:`EXCITATION_SAMPLES_PER_PARAMETER` per free parameter of the richer of the two
    backbone kinds' fits (:func:`tdcr.calib.specs.excitation_spec` with backlash, fitted to points):
    36 for the seed robot's 16, 59 for a two-segment robot's 26. Half (at least 12) in a quick session.

    Parameters
    ----------
    robot : Robot
    opts : SessionOptions

    Returns
    -------
    int
    """
    n = opts.excitation_samples
    if n is None:
        k = max(n_free_parameters(robot, excitation_spec(kind, hysteresis=True)) for kind in KINDS)
        n = math.ceil(EXCITATION_SAMPLES_PER_PARAMETER * k)
    return max(12, int(n) // (2 if opts.quick else 1))


def fit_eyes(cameras, robot: Robot):
    """The tracker of the excitation runs: with one camera, foreshortened tip discs still update the filter.

    The live single-camera gate takes a tip detection below quality 0.8 for a partly covered marker and
    coasts. The spiral tilts the tip disc away from a lone camera (a disc seen 30 degrees off its axis is
    an ellipse of roundness cos 30, quality about 0.7). A foreshortened disc's centroid is still on the
    ray the fit uses, and averaging over a hold dilutes a brief occlusion; the test runs keep the live
    gate.
    """
    return make_eyes(cameras, robot, **({"min_update_quality": 0.5} if len(cameras) == 1 else {}))


def _playback_run(ctx: SessionContext, name: str, traj: Trajectory):
    """One excitation-like run (the displacements played as they are), with its events said.

    Each hold ends once the encoders have been still for half a second, the fit's averaging window and
    the command latency (:class:`tdcr.control.holds.SettledHolds`): a lead-in to a start pose the
    actuators are already at, or reach early, is not waited out.
    """
    ctrl = ExcitationPlayback(traj, ctx.robot, ctx.limits, 1 / ctx.opts.fps)
    run = run_trajectory(name, ctx.rig.fresh(), fit_eyes(ctx.cameras, ctx.robot), ctrl, traj, ctx.out / name,
                         cameras=ctx.cameras, video=ctx.opts.video and ctx.opts.video_runs == "all", viz=ctx.viz,
                         progress=ctx.opts.progress, codec=ctx.opts.codec, settle=SettledHolds())
    for t_ev, msg in run.events:
        ctx.say(f"{name} t={t_ev:.2f} s: {msg}")
    return run, ctrl


def excitation_step(ctx: SessionContext, exc: Trajectory) -> dict:
    """2. excitation: bends and a small common mode played as displacements, eased on a stalled actuator.

    Parameters
    ----------
    ctx : SessionContext
    exc : Trajectory
        The spiral (:func:`spiral_excitation`) with its lead-in.

    Returns
    -------
    dict
        ``q``, ``tip``, ``direction``: the settled samples; ``run``: the run each came from (0 here).
    """
    fault = None
    if "excitation" in ctx.reused:
        data = ctx.reused["excitation"]
        q_fit, tip_fit = (np.asarray(data[k], float) for k in ("q", "tip"))
        d_fit = np.asarray(data["direction"], float) if "direction" in data else None
        ctx.report["excitation"] = data.get("report", {})
        ctx.say(f"excitation: reused, {len(q_fit)} settled samples")
        ctx.done("excitation")
    else:
        run, ctrl = _playback_run(ctx, "excitation", exc)
        q_fit, tip_fit, d_fit = settled_pairs(run, return_direction=True)
        fault = run.fault
        ctx.report["excitation"] = {"samples": int(len(q_fit)), "back_offs": ctrl.back_offs,
                                    "common_mode_scale": ctrl.scale, "bend_scale": ctrl.bend_scale}
        ctx.say(f"excitation: {len(q_fit)} settled samples"
                + (f", backed off {ctrl.back_offs} time(s)" if ctrl.back_offs else ""))
        ctx.done("excitation", files_in(ctx.out / "excitation"),
                 {"q": q_fit, "tip": tip_fit, "direction": d_fit, "report": ctx.report["excitation"]})
    if len(q_fit) < MIN_FIT_SAMPLES:
        # a fit on fewer holds than parameters is meaningless: stop here, with what the excitation recorded
        raise RigFault(f"the excitation gave {len(q_fit)} settled samples, the fit needs at least {MIN_FIT_SAMPLES}"
                       + (f" ({fault})" if fault else " (tracking lost on most holds?)")
                       + f"; its recording is in {ctx.out / 'excitation'}")
    # each run starts from the homed robot: the fit's memory starts its state again at a run's first row
    return {"q": q_fit, "tip": tip_fit, "direction": d_fit, "run": np.zeros(len(q_fit))}


def task_rounds(opts: SessionOptions) -> int:
    """Task-excitation rounds at most: ``opts.task_rounds``, at most 2 in a quick session."""
    return min(int(opts.task_rounds), 2) if opts.quick else int(opts.task_rounds)


def task_round_samples(opts: SessionOptions) -> int:
    """Samples a task round asks for: the same in a quick session and a full one (the full one may run more rounds)."""
    return max(4, int(opts.task_samples))


def one_camera_center(cameras):
    """One camera sees rays from its centre; two or more see points (None).

    Parameters
    ----------
    cameras : list of Camera

    Returns
    -------
    ndarray (3,) or None
        The lone camera's centre in the base frame (m).
    """
    return camera_center(cameras[0]) if len(cameras) == 1 else None


def task_step(ctx: SessionContext, test_traj: Trajectory, data: dict) -> dict:
    """2b. excitation along the task: rounds of the test trajectory's own displacements, while they pay.

    Each round's samples are first predicted by the model fitted on everything before them (held out by
    construction: the round was not recorded yet), then added. The curve of those errors against the
    samples learned from is the excitation's learning curve. The rounds stop when a round's samples were
    predicted within ``opts.task_gain`` of that model's own cross-validated error (the task's region is
    then predicted as well as what the model was fitted on), or when a round improves on the last by less
    than ``opts.task_gain``.

    Parameters
    ----------
    ctx : SessionContext
    test_traj : Trajectory
        The test trajectory as the test runs play it.
    data : dict
        The samples so far (``q``, ``tip``, ``direction``, ``run``).

    Returns
    -------
    dict
        The samples with every round's added (round r's ``run`` is r).
    """
    if "task" in ctx.reused:
        saved = ctx.reused["task"]
        ctx.report["task_excitation"] = saved["report"]
        ctx.say(f"task excitation: reused, {saved['report']['samples']} settled samples")
        ctx.done("task")
        return {k: None if saved.get(k) is None else np.asarray(saved[k], float)
                for k in ("q", "tip", "direction", "run")}
    rounds, curve, report = task_rounds(ctx.opts), [], {"rounds": [], "samples": 0}
    if rounds == 0 or data["direction"] is None:
        report["stopped"] = "off (--task-rounds 0)" if rounds == 0 else "reused excitation without directions"
        ctx.report["task_excitation"] = report
        files = []
        if ctx.opts.memory and data["direction"] is not None:
            data = _memory_run(ctx, data, report)
            files = files_in(ctx.out / MEMORY_RUN)
        ctx.done("task", files, {"report": report, **data})
        return data
    for r in range(1, rounds + 1):
        data, stop = _task_round(ctx, test_traj, data, r, curve, report)
        if stop:
            report["stopped"] = stop
            break
    else:
        report["stopped"] = (f"{rounds} round(s), the most " + ("a quick session runs" if rounds < ctx.opts.task_rounds
                                                                 else "--task-rounds allows"))
    report.update(samples=int(sum(c["round_samples"] for c in curve)), curve=curve)
    ctx.report["task_excitation"] = report
    ctx.say(f"task excitation: {len(curve)} round(s), {report['samples']} samples; stopped: {report['stopped']}")
    files = [f for name in report["rounds"] for f in files_in(ctx.out / name)]
    if ctx.opts.memory:
        data = _memory_run(ctx, data, report)
        files += files_in(ctx.out / MEMORY_RUN)
    ctx.done("task", files, {"report": report, **data})
    return data


def _memory_run(ctx: SessionContext, data: dict, report: dict) -> dict:
    """The run that identifies the memory (:func:`memory_excitation`), after the task rounds: its samples added.

    After the rounds, which are then those of a session without ``--memory``: their stopping rule compares
    a round's samples with a model's cross-validated error on samples like them (the reversals' small
    moves are where a model without the memory errs most). A run of its own, from home (its ``run`` the
    next number).
    """
    run, _ = _playback_run(ctx, MEMORY_RUN, memory_excitation(ctx.robot, ctx.opts))
    q, tip, d = settled_pairs(run, return_direction=True)
    report["memory_run"] = {"samples": int(len(q)), "fault": run.fault}
    ctx.say(f"{MEMORY_RUN}: {len(q)} settled samples of each tendon's reversals (play radii "
            + ", ".join(f"{r * 1e3:.2g}" for r in memory_radii()) + " mm)"
            + (f"; {run.fault}" if run.fault else ""))
    if len(q) == 0:
        return data
    runs = np.zeros(len(data["q"])) if data.get("run") is None else data["run"]
    return {**{k: np.concatenate([data[k], v]) for k, v in (("q", q), ("tip", tip), ("direction", d))},
            "run": np.concatenate([runs, np.full(len(q), float(runs.max()) + 1)])}


def _own_cv_rmse(scores: dict) -> float:
    """The cross-validated RMSE of the model a session fit returns (m): the residual's where it is used.

    Parameters
    ----------
    scores : dict
        :func:`tdcr.calib.recipe.fit_session_model`'s scores.

    Returns
    -------
    float
        The residual's random-fold CV RMSE when the hybrid uses it, else the chosen physics kind's.
    """
    res = scores.get("residual")
    if res is not None and res.get("chosen") is not None:
        return float(res["cv_rmse_m"]["random"])
    return float(scores["cv_rmse"])


def _task_round(ctx: SessionContext, test_traj: Trajectory, data: dict, r: int, curve: list, report: dict):
    """One task round: predicted by the model of everything before it, then learned; (data, reason to stop)."""
    opts, center = ctx.opts, one_camera_center(ctx.cameras)
    # the memory is offered once the run that identifies it is in (the final fit): on the spiral and the
    # rounds alone its weights are confounded with the backlash, and a round placed by such a model is off
    result, scores = fit_session_model(ctx.robot, data["q"], data["tip"], opts.kind, seed=opts.seed, center=center,
                                       direction=data["direction"], runs=data.get("run"))
    cv = _own_cv_rmse(scores)
    lim = ctx.limits
    q_task = result.model.inverse(np.asarray(test_traj.tip, dtype=float), q_min=lim.q_min, q_max=lim.q_max,
                                  pretension=lim.pretension)
    name = f"excitation_task_{r}"
    traj = with_lead_in(settling_holds(
        task_excitation(name, ctx.robot, q_task, samples=task_round_samples(opts), round_index=r,
                        spread_m=opts.task_spread_m, limits=lim, seed=opts.seed),
        ctx.robot.actuators.speed, min_hold_s=opts.hold_s), opts.lead_in_s)
    run, _ = _playback_run(ctx, name, traj)
    q, tip, d = settled_pairs(run, return_direction=True)
    if run.fault or len(q) < 2:
        stop = f"round {r}: {run.fault or 'too few settled samples'}"
        ctx.say(f"task excitation stopped: {stop}")
        return data, stop
    # the round is a run of its own, from home: a memory's state along it, else the recorded directions
    err = float(np.sqrt(np.mean(ray_errors(result.model, q, tip, center, result.model.history_of_run(q, d)) ** 2)))
    curve.append({"samples_learned": int(len(data["q"])), "held_out_rmse_m": err, "round": r,
                  "round_samples": int(len(q)), "cv_rmse_m": cv})
    runs = np.zeros(len(data["q"])) if data.get("run") is None else data["run"]
    data = {**{k: np.concatenate([data[k], v]) for k, v in (("q", q), ("tip", tip), ("direction", d))},
            "run": np.concatenate([runs, np.full(len(q), float(r))])}
    ctx.say(f"{name}: {len(q)} settled samples; the model of the {curve[-1]['samples_learned']} before them "
            f"predicted them to {err * 1e3:.3f} mm RMS (its cross-validated RMSE {cv * 1e3:.3f} mm)")
    report["rounds"].append(name)
    return data, _round_stop(curve, opts.task_gain)


def _round_stop(curve: list, gain: float) -> str | None:
    """Why the task rounds stop after the last round of ``curve``, or None to run another.

    Parameters
    ----------
    curve : list of dict
        The rounds so far: ``round``, ``held_out_rmse_m`` (the round's samples predicted by the model before
        it) and ``cv_rmse_m`` (that model's own cross-validated error).
    gain : float
        ``--task-gain``.

    Returns
    -------
    str or None
    """
    last = curve[-1]
    r, err, cv = last["round"], last["held_out_rmse_m"], last["cv_rmse_m"]
    if err <= (1 + gain) * cv:
        return (f"round {r}'s samples were predicted to {err * 1e3:.3f} mm, within {100 * gain:.0f} % of the "
                f"model's own cross-validated {cv * 1e3:.3f} mm: the task's region is learned")
    if len(curve) > 1 and err > (1 - gain) * curve[-2]["held_out_rmse_m"]:
        change = err / curve[-2]["held_out_rmse_m"] - 1
        return (f"round {r} changed the held-out error by {100 * change:+.0f} % "
                f"(a round must improve it by {100 * gain:.0f} % to go on)")
    return None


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


def check_one_camera(traj: Trajectory, robot: Robot, tol_m: float = 1e-3) -> None:
    """One camera measures the tip on a plane (y = the tip marker's offset in {B}): refuse a trajectory off it.

    Parameters
    ----------
    traj : Trajectory
    robot : Robot
    tol_m : float
        How far the trajectory may leave the plane (m).

    Raises
    ------
    InputError
    """
    tm = robot.tip_marker
    y0 = float(tm.offset[1]) if tm is not None else 0.0
    off = float(np.max(np.abs(traj.tip[:, 1] - y0)))
    if off > tol_m:
        raise InputError(f"--cameras 1: one camera measures the tip only in the plane y = {y0 * 1e3:.1f} mm of the "
                         f"base frame, and trajectory {traj.name!r} leaves it by up to {off * 1e3:.1f} mm; use "
                         f"--cameras 2 (or a planar trajectory)")
