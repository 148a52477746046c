"""The test runs of a session: one job per mode, in worker processes when the rig can be built again there.

A job is a :class:`TestJob` (data only: the rig's factory and arguments, the models, the cameras), so a
worker builds its own rig, plant and detector from their factories; nothing live (an engine handle, a
device, a thread) is ever pickled or copied.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

from tdcr.calib.robot import Robot
from tdcr.control.controllers import Limits, OpenLoop, make_controller
from tdcr.control.eyes import make_eyes
from tdcr.control.metrics import rmse_floor
from tdcr.control.recording import jsonable
from tdcr.control.run import RunResult, SettledHolds, run_trajectory
from tdcr.control.session.options import MODES, SessionOptions
from tdcr.control.session.steps import RigSpec, SessionContext, files_in
from tdcr.control.trajectories import Trajectory

__all__ = ["TestJob", "run_test_job", "start_test_workers", "test_runs_step"]


@dataclass(frozen=True)
class TestJob:
    """One test run, as sent to a worker process.

    Attributes
    ----------
    mode : str
        One of :data:`~tdcr.control.session.options.MODES`.
    rig_spec : RigSpec or None
        Built in the worker; None: ``rig`` is used (inline runs only).
    out : path
        The session folder (the run writes ``out/mode``).
    robot : Robot
    opts : SessionOptions
    cameras : list of Camera
    nominal, model
        The nominal and the calibrated model.
    limits : Limits
    traj : Trajectory
    log_rrd : bool
        Write the run's part of the rerun file.
    recording_id : str or None
        The session's rerun recording id.
    rerun_args : dict or None
        Live viewer sinks.
    meta : dict or None
        Extra recording.json fields.
    """

    mode: str
    rig_spec: RigSpec | None
    out: object
    robot: Robot
    opts: SessionOptions
    cameras: list
    nominal: object
    model: object
    limits: Limits
    traj: Trajectory
    log_rrd: bool
    recording_id: str | None
    rerun_args: dict | None
    meta: dict | None


def _controller(job: TestJob):
    """The mode's controller; the closed loop is given the cameras (with one, it feeds back only what it sees)."""
    dt = 1 / job.opts.fps
    if job.mode == "open_loop_nominal":
        return OpenLoop(job.nominal, job.limits, dt)
    if job.mode == "open_loop_calibrated":
        return OpenLoop(job.model, job.limits, dt)
    return make_controller(job.opts.controller, job.model, job.limits, dt=dt, cameras=job.cameras,
                           **dict(job.opts.gains))


def _holds(job: TestJob) -> SettledHolds | None:
    """An open-loop run's holds end once its encoders have settled (``--test-holds settled``); the closed loop's never.

    The closed loop corrects until a hold's end, so its encoders seldom stay still for long before it, and
    a hold cut at the first still moment would score it before it has converged.
    """
    return SettledHolds() if job.opts.test_holds == "settled" and job.mode != "closed_loop" else None


def run_test_job(job: TestJob, viz=None, rig=None) -> RunResult:
    """One test run (a worker process's job, or inline with the session's viewer and rig).

    Parameters
    ----------
    job : TestJob
    viz : SessionViz, optional
        The session's viewer (inline runs); a worker writes its own part file.
    rig : Rig, optional
        A rig to drive (inline runs whose rig cannot be built from a spec).

    Returns
    -------
    RunResult
    """
    from tdcr.control.console import configure_worker_logging
    configure_worker_logging()      # warnings to stderr, and to the parent's --log-file
    if rig is None:
        rig = job.rig_spec.build()
    changes = job.opts.changes()
    if changes:
        # after the fit: the calibrated model knows nothing of these
        rig.apply_changes(changes, duration_s=job.traj.duration)
    if job.mode == "closed_loop":
        rig.inject(job.opts.faults)
    own_viz = None
    if viz is None and job.log_rrd:
        from tdcr.control.viz import SessionViz
        # live viewers get the worker's stream too; the part file is merged into session.rrd
        own_viz = viz = SessionViz(job.out / f"{job.mode}.rrd.part", job.robot, recording_id=job.recording_id,
                                   rerun_args=_worker_rerun_args(job.rerun_args), image_every=job.opts.image_every)
    try:
        run = run_trajectory(job.mode, rig, make_eyes(job.cameras, job.robot), _controller(job), job.traj,
                             job.out / job.mode, cameras=job.cameras, video=job.opts.video, viz=viz,
                             progress=job.opts.progress, position=list(MODES).index(job.mode), codec=job.opts.codec,
                             extra_meta=job.meta, settle=_holds(job))
        if own_viz is not None:
            own_viz.log_summary({job.mode: run})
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


def _jobs(ctx: SessionContext, modes, nominal, model, traj, meta) -> list[TestJob]:
    served = getattr(ctx.viz, "serve_url", None)
    rerun_args = {**(ctx.rerun_args or {}), "serve_url": served} if served else ctx.rerun_args
    return [TestJob(mode, ctx.rig_spec, ctx.out, ctx.robot, ctx.opts, ctx.cameras, nominal, model, ctx.limits, traj,
                    ctx.viz is not None, ctx.viz.recording_id if ctx.viz is not None else None, rerun_args, meta)
            for mode in modes]


def _workers(ctx: SessionContext, n_jobs: int) -> int:
    """Worker processes for ``n_jobs`` test runs: one per run up to the cores and ``workers``; 1 means inline."""
    parallel = ctx.rig.parallel and ctx.rig_spec is not None
    return min(n_jobs, os.cpu_count() or 1, ctx.opts.workers) if parallel else 1


#: what a test run's worker imports before its first job (the run loop, the rig, the encoder, the viewer)
WARM_MODULES = ("tdcr.control.session.parallel", "tdcr.control.rigs.virtual", "tdcr.tracking.video", "av",
                "tdcr.control.viz")


def _expected_kind(ctx: SessionContext) -> str:
    """The backbone the fit will use: ``--kind`` when given; with ``auto`` the extensible one.

    The nominal open loop runs the nominal model of the kind the fit chooses (so that the two open loops
    differ only by calibration). Started before the fit, it takes this guess; a fit that chooses the
    other kind has it run again (:func:`test_runs_step`). On the spring plant and the rod the
    cross-validation has chosen the extensible backbone: both shorten under load.
    """
    return ctx.opts.kind if ctx.opts.kind != "auto" else "extensible"


def _early_meta(ctx: SessionContext) -> dict:
    return {"after_fit": list(ctx.opts.after_fit)} if ctx.opts.after_fit else {}


def start_test_workers(ctx: SessionContext, test_traj: Trajectory) -> None:
    """Start the test runs' workers now, in the background (``ctx.pool``), and the nominal open loop on one.

    A LocalCluster and its workers' imports take seconds that the test-run step would otherwise wait
    for; started at the excitation, they are ready by the fit. The nominal open loop needs the cameras
    and the nominal model, not the fit, so it runs beside the excitation and the task rounds
    (``ctx.early``), on the core they leave idle; :func:`test_runs_step` collects it. The session
    closes the pool (:func:`tdcr.control.session._session_steps`).

    Parameters
    ----------
    ctx : SessionContext
    test_traj : Trajectory
        The test trajectory as run.
    """
    from tdcr.calib.model import CalibratedModel
    from tdcr.control.executor import Executor, Job
    todo = [m for m in ctx.opts.modes if m not in ctx.reused]
    workers = _workers(ctx, len(todo))
    if workers <= 1 or ctx.pool is not None:
        return
    ctx.pool = Executor("local", workers, progress=False)
    ctx.pool.start_in_background(WARM_MODULES)
    if "open_loop_nominal" in todo:
        kind = _expected_kind(ctx)
        job = _jobs(ctx, ["open_loop_nominal"], CalibratedModel.nominal(ctx.robot, kind=kind), None, test_traj,
                    _early_meta(ctx))[0]
        ctx.early = (kind, ctx.pool.submit(run_test_job, Job(job.mode, (job,), {}), capture=False))
        ctx.say(f"open_loop_nominal: started beside the excitation on a worker process (it needs no fit; "
                f"the nominal {kind} backbone)")


def _run_jobs(ctx: SessionContext, jobs: list[TestJob], submitted=()) -> dict:
    """The jobs in worker processes when the rig declares ``parallel`` and can be built there, else inline.

    ``submitted``: jobs already running on the session's pool (the nominal open loop), collected with these.
    A signal to the session raises :class:`tdcr.control.workers.Interrupted` in the main process (the CLI
    installs :func:`tdcr.control.workers.signals_raise`); the executor then closes its workers.
    """
    from tdcr.control.executor import Executor, Job
    workers = _workers(ctx, len(jobs) + len(submitted))
    if workers > 1:
        # the longest first (the closed loop: its holds never end early), so the shorter two share the other worker
        named = [Job(j.mode, (j,), {}) for j in sorted(jobs, key=lambda j: _holds(j) is not None)]
    else:
        # inline: the runs log into the session's own viewer and drive fresh copies of the session's rig
        named = [Job(j.mode, (j,), {"viz": ctx.viz, "rig": ctx.rig.fresh()}) for j in jobs]
    pool = ctx.pool if workers > 1 and ctx.pool is not None and ctx.pool.workers == workers else None
    # SIGINT/SIGTERM: the executor ends its workers at once (no restarts) before it closes (Executor.__exit__;
    # the session's own pool is ended so by the session)
    with (contextlib.nullcontext(pool) if pool is not None else
          Executor("local" if workers > 1 else "serial", workers if workers > 1 else None, progress=False)) as ex:
        # capture=False: the runs' progress and warnings reach the terminal as they happen
        done = {o.name: o for o in ex.map(run_test_job, named, capture=False, submitted=submitted)}
    modes = [j.mode for j in jobs] + [s.job.name for s in submitted]
    for mode in modes:
        o = done[mode]
        if not o.ok:
            raise o.exception if o.exception is not None else RuntimeError(f"{mode} run failed: {o.error}")
    return {mode: done[mode].value for mode in modes}


def _collect_early(ctx: SessionContext, kind: str) -> tuple:
    """The early nominal open loop: (submitted jobs to collect, modes still to run).

    Run with the kind the fit chose, it is collected with the other runs, its recording given the
    reachability it could not know; run with the other kind, it is waited for, and its folder and viewer
    part removed (a run of a model the session does not use) so that it runs again.
    """
    guess, sub = ctx.early
    ctx.early = None
    if guess == kind:
        return [sub], []
    import shutil
    ctx.pool.wait(sub)     # it writes into the folder until it ends
    shutil.rmtree(ctx.out / "open_loop_nominal", ignore_errors=True)
    (ctx.out / "open_loop_nominal.rrd.part").unlink(missing_ok=True)
    ctx.say(f"open_loop_nominal: run again with the nominal {kind} backbone the fit chose (it was started with "
            f"the {guess} one)")
    return [], ["open_loop_nominal"]


def test_runs_step(ctx: SessionContext, nominal, model, test_traj: Trajectory, reach) -> dict:
    """4. test runs: independent given the fit; finished ones (``--resume``) read back.

    Parameters
    ----------
    ctx : SessionContext
    nominal, model
        The nominal and the calibrated model.
    test_traj : Trajectory
        The test trajectory as run (thinned by ``--quick``, with its lead-in).
    reach : ndarray
        Each target's distance to the calibrated model's reachable set (m).

    Returns
    -------
    dict
        mode -> RunResult (or RunData read back).
    """
    from tdcr.control.compare import load_run
    from tdcr.control.session.report import mm, num
    todo = [m for m in ctx.opts.modes if m not in ctx.reused]
    meta = {"reach_distances_m": reach.tolist()}
    if ctx.opts.after_fit:
        meta["after_fit"] = ctx.report["after_fit"] = list(ctx.opts.after_fit)
        ctx.say(f"after the fit: {', '.join(ctx.opts.after_fit)} (the calibrated model does not know it)")
    submitted = []
    if ctx.early is not None:
        submitted, again = _collect_early(ctx, model.kind)
        todo = [m for m in todo if m != "open_loop_nominal"] + again
    fresh = _run_jobs(ctx, _jobs(ctx, todo, nominal, model, test_traj, meta), submitted) if todo or submitted else {}
    if submitted:
        # the early run could not know the calibrated model's reach: its recording gets it now
        from tdcr.control.recording import read_meta, write_json_atomic
        folder = ctx.out / "open_loop_nominal"
        write_json_atomic(folder / "recording.json", {**read_meta(folder), **jsonable(meta)})
    runs = {}
    for mode in ctx.opts.modes:
        if mode in ctx.reused:
            runs[mode] = load_run(ctx.out / mode)
            summary, events = ctx.reused[mode]["summary"], ctx.reused[mode]["events"]
            ctx.say(f"{mode}: reused (--resume, inputs unchanged)")
            ctx.done(mode)
        else:
            runs[mode] = run = fresh[mode]
            n_done = test_traj.index(run.t_s[-1]) + 1 if len(run.t_s) else 0
            run.summary["rmse_floor_m"] = rmse_floor(reach[:n_done])
            summary, events = jsonable(run.summary), run.events
            ctx.done(mode, files_in(ctx.out / mode), {"summary": summary, "events": events})
        ctx.report["modes"][mode] = summary
        for t_ev, msg in events:
            ctx.say(f"{mode} t={num(t_ev, 's')}: {msg}")
        ctx.say(f"{mode}: RMSE vision {mm(summary.get('rmse_vision_m'))} mm"
                + (f", true {mm(summary.get('rmse_true_m'))} mm" if "rmse_true_m" in summary else "")
                + f" (reachability floor {mm(summary.get('rmse_floor_m'))} mm)"
                + (f" [{summary['fault']}]" if summary.get("fault") else ""))
    return runs
