"""``tdcr session``: the calibration session, end to end.

camera calibration -> excitation run (and task rounds) -> model fit -> the test trajectory in each
mode (open loop with the nominal model, open loop with the calibrated model, closed loop on the
tracked tip) -> report.

The package's parts, each one job: :mod:`~.options` (what a session does, and its flags),
:mod:`~.store` (the folder, its lock, provenance and ``--resume``), :mod:`~.steps` (each step a
function of one :class:`~.steps.SessionContext`), :mod:`~.parallel` (the test runs as jobs for worker
processes), :mod:`~.report` (warnings, report.json and report.md, plots) and :mod:`~.plan` (the dry
run). A session composes a rig (:mod:`tdcr.control.rigs`, asked what it can do), the eyes
(:mod:`tdcr.control.eyes`), the run loop (:mod:`tdcr.control.run`), tdcr.calib and the controllers.

Layout of a session folder::

    SESSION/
      cameras/camera0.yaml ...     calibrated cameras (OpenCV FileStorage)
      excitation/ excitation_task_*/   recordings: the fit's data
      open_loop_nominal/ open_loop_calibrated/ closed_loop/   recordings
      fit.json  report.json  report.md  trajectories.png  errors.png  session.rrd
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

from tdcr.calib.model import CalibratedModel
from tdcr.calib.robot import Robot
from tdcr.control.exceptions import InputError
from tdcr.control.recording import write_json_atomic
from tdcr.control.rigs import Faults
from tdcr.control.session.fit import fit_step, reachability_step
from tdcr.control.session.options import MAX_FPS, MIN_FIT_SAMPLES, MODES, SessionOptions, check_quick
from tdcr.control.session.parallel import start_test_workers, test_runs_step
from tdcr.control.session.plan import STEPS, dry_run, plan_lines
from tdcr.control.session.report import warnings
from tdcr.control.session.steps import (
    RigSpec,
    SessionContext,
    cameras_step,
    check_one_camera,
    excitation_step,
    session_limits,
    spiral_excitation,
    task_rounds,
    task_step,
)
from tdcr.control.trajectories import load_test_trajectory, quick_trajectory, with_lead_in

__all__ = ["SessionOptions", "Faults", "run_session", "dry_run", "MODES", "MAX_FPS", "MIN_FIT_SAMPLES",
           "session_limits", "spiral_excitation", "warnings"]


def step(ctx: SessionContext, name: str, what: str) -> None:
    """Say ``[k/N] name: what`` before a step's own lines and progress (on stderr, in the log and the report).

    Parameters
    ----------
    ctx : SessionContext
    name : str
        One of :data:`~.plan.STEPS`.
    what : str
        What the step does, in a few words.
    """
    ctx.say(f"[{STEPS.index(name) + 1}/{len(STEPS)}] {name}: {what}")


def run_steps(ctx: SessionContext) -> dict:
    """Every step in order (the report is filled in ``ctx.report``), each announced as ``[k/N]``.

    Parameters
    ----------
    ctx : SessionContext

    Returns
    -------
    dict
        The test runs by mode.
    """
    opts = ctx.opts
    for line in plan_lines(ctx.robot, opts, ctx.test_traj, ctx.rig.kind):
        ctx.say(line)
    step(ctx, "cameras", "calibrating the cameras" if "cameras" not in ctx.reused else "reused")
    ctx.cameras = cameras_step(ctx)
    if len(ctx.cameras) == 1:
        check_one_camera(ctx.test_traj, ctx.robot)
    ctx.limits = session_limits(ctx.rig, ctx.robot)
    test_traj = ctx.test_traj
    if opts.quick:
        test_traj = quick_trajectory(test_traj, int(opts.quick), speed=ctx.robot.actuators.speed)
    test_traj = with_lead_in(test_traj, opts.lead_in_s)
    start_test_workers(ctx, test_traj)     # the workers, and the nominal open loop, beside the excitation
    step(ctx, "excitation", "the spiral of bends and common mode, each held until settled")
    data = excitation_step(ctx, with_lead_in(spiral_excitation(ctx.robot, opts), opts.lead_in_s))
    step(ctx, "task excitation", f"up to {task_rounds(opts)} round(s) along the test trajectory's displacements"
         if task_rounds(opts) else "off (--task-rounds 0)")
    data = task_step(ctx, test_traj, data)
    step(ctx, "fit", "the model on the settled samples (and how close it can reach each target)")
    model = fit_step(ctx, data)
    nominal = CalibratedModel.nominal(ctx.robot, kind=model.kind)
    reach = reachability_step(ctx, model, test_traj)
    step(ctx, "test runs", f"{', '.join(opts.modes)} on {len(test_traj.t_s)} samples")
    return test_runs_step(ctx, nominal, model, test_traj, reach)


def _check_before_work(robot: Robot, opts: SessionOptions):
    """What can be refused before any rig opens or anything is written; the test trajectory."""
    stall = opts.faults.stall
    if stall is not None and not (int(stall[0]) == stall[0] and 0 <= stall[0] < robot.n_tendons):
        # checked before anything runs: the jam is injected minutes later, in the closed-loop run
        raise InputError(f"--stall TENDON must be a tendon index 0..{robot.n_tendons - 1} of robot "
                         f"{robot.name!r}, got {stall[0]}")
    test_traj = load_test_trajectory(opts.trajectory, robot)
    check_quick(opts.quick, len(test_traj.t_s), f"trajectory {opts.trajectory!r}")
    if opts.n_cameras == 1:
        check_one_camera(test_traj, robot)
    return test_traj


def _check_faults(rig, opts: SessionOptions) -> None:
    unsupported = [k for k in opts.faults.kinds() if k not in rig.faults]
    if unsupported:
        raise InputError(f"the {rig.kind} rig cannot inject {', '.join(unsupported)} "
                         f"(--lose-tracking / --stall need a rig that declares them)")
    changes = [c.kind for c in opts.changes() if c.kind not in rig.changes]
    if changes:
        raise InputError(f"--after-fit: the {rig.kind} rig (plant {opts.plant!r}) cannot apply {', '.join(changes)}; "
                         f"it declares {', '.join(sorted(rig.changes)) or 'no changes'}")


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
        A rig to drive (its runs then stay in this process); default the one ``opts.rig`` names, built
        with ``opts.rig_options()`` (and built again by each worker process for the test runs).
    rerun_args : dict, optional
        Live viewer options (spawn, connect, serve, serve_host, keep_serving).
    on_existing : {"refuse", "resume", "force"}
        A non-empty ``out``: refused (one line), resumed (finished steps whose inputs hash the same are
        reused, :mod:`tdcr.control.session.store`), or its contents moved aside into
        ``OUT.backup-TIMESTAMP`` (nothing is deleted).
    provenance : dict, optional
        Files to write into the folder first: ``session.toml`` (the resolved configuration, replaced)
        and ``command.txt`` (the command line, appended: a resumed session lists every invocation).

    Returns
    -------
    dict
        The report; ``complete`` is False (and ``finished`` lists the steps done) when the session was
        interrupted or failed, and the exception propagates after the partial report is written.
    """
    from tdcr.control.session import store
    test_traj = _check_before_work(robot, opts)
    spec = RigSpec(opts.rig, robot, opts.rig_options()) if rig is None else None
    if opts.dry_run:
        with contextlib.ExitStack() as stack:
            rig = rig if rig is not None else stack.enter_context(spec.build())
            _check_faults(rig, opts)
            return dry_run(rig, robot, opts, test_traj)
    out = Path(out)
    with store.session_folder(out, on_existing) as backup, contextlib.ExitStack() as stack:
        if rig is None:
            # the session opened the rig, so it releases it (motors stopped and channels closed on hardware)
            rig = stack.enter_context(spec.build())
        _check_faults(rig, opts)
        store.write_provenance(out, provenance or {})
        return _session_steps(out, robot, opts, rig, spec, test_traj, rerun_args, on_existing == "resume", backup)


def _session_steps(out, robot, opts, rig, spec, test_traj, rerun_args, resume, backup) -> dict:
    """The session's steps in a locked folder; a partial report.json if they do not all finish."""
    from tdcr.control.outputs import Manifest
    from tdcr.control.session import report as rp
    from tdcr.control.session import store
    t_start = time.perf_counter()
    manifest = Manifest(out)
    keys = store.step_keys(robot, opts, test_traj, rig.kind)
    reused = store.reusable_steps(manifest, keys) if resume else {}
    if resume:
        backup = store.set_aside_the_rest(out, manifest, reused) or backup
    ctx = SessionContext(out, robot, opts, rig, spec, test_traj, manifest, keys, reused,
                         rp.new_report(robot, opts, rig, reused, backup), rerun_args=rerun_args, t_start=t_start)
    try:
        if opts.rerun:
            from tdcr.control.viz import SessionViz
            # written as session.rrd.part and renamed at the end: an interrupted session leaves no session.rrd
            ctx.viz = SessionViz(out / "session.rrd.part", robot, rerun_args=rerun_args)
        if backup is not None:
            ctx.say(f"earlier contents of {out} moved to {backup}")
        runs = run_steps(ctx)
        closing = ctx.pool.close_in_background() if ctx.pool is not None else None
        step(ctx, "report", "warnings, plots, report.md, report.json" + (", session.rrd" if opts.rerun else ""))
        ctx.report["warnings"] = rp.warnings(ctx.report, ctx.say)
        ctx.report["verdict"] = rp.verdict(ctx.report)
        if ctx.report["verdict"]:
            ctx.say(ctx.report["verdict"])
        rp.write_report(ctx, runs)
        if closing is not None:
            closing.join()
        return ctx.report
    except BaseException as e:
        if ctx.pool is not None:
            ctx.pool.__exit__(type(e), e, e.__traceback__)
        ctx.report["wall_s"] = time.perf_counter() - t_start
        ctx.report["stopped_by"] = f"{type(e).__name__}: {e}"
        ctx.report["runs"] = store.runs_on_disk(out, opts.modes)
        write_json_atomic(out / "report.json", ctx.report)     # readable, and says what finished
        if ctx.viz is not None:
            ctx.viz.close()
        raise
