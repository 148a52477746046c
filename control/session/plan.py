"""A session's plan: its steps and robot time (printed at the start), and ``--dry-run`` (check, move nothing)."""

from __future__ import annotations

from tdcr.calib.robot import Robot
from tdcr.control.exceptions import InputError
from tdcr.control.memory_excitation import memory_radii
from tdcr.control.session.options import SessionOptions
from tdcr.control.session.steps import (
    memory_excitation,
    session_limits,
    spiral_excitation,
    task_round_samples,
    task_rounds,
)
from tdcr.control.trajectories import quick_trajectory

__all__ = ["dry_run", "STEPS", "robot_time", "plan_lines"]

# the steps a session announces as [k/N] (tdcr.control.session.run_steps)
STEPS = ("cameras", "excitation", "task excitation", "fit", "test runs", "report")


def _run_s(traj) -> float:
    """A run's robot time (s): the trajectory and its last hold (tdcr.control.run.run_trajectory)."""
    import numpy as np
    hold = float(np.median(np.diff(traj.t_s))) if len(traj.t_s) > 1 else 1.0
    return float(traj.duration + hold)


def robot_time(robot: Robot, opts: SessionOptions, test_traj) -> dict:
    """The session's robot time (s) from its trajectories' durations, before any run.

    The task rounds' trajectories are made from the fit of the samples before them, so a round is
    estimated as its samples at the test trajectory's mean time per sample.

    Parameters
    ----------
    robot : Robot
    opts : SessionOptions
    test_traj : Trajectory
        As loaded (``--quick`` thins it here).

    Returns
    -------
    dict
        ``excitation_s``, ``task_round_s``, ``task_rounds`` (at most), ``test_run_s``, ``test_runs``,
        ``total_s`` (every task round run) and ``min_s`` (none run); with ``opts.memory`` also
        ``memory_s``, the run that identifies the memory (in both totals).
    """
    from tdcr.control.trajectories import with_lead_in
    traj = quick_trajectory(test_traj, int(opts.quick), speed=robot.actuators.speed) if opts.quick else test_traj
    exc = _run_s(with_lead_in(spiral_excitation(robot, opts), opts.lead_in_s))
    test = _run_s(with_lead_in(traj, opts.lead_in_s))
    rounds = task_rounds(opts)
    per_sample = traj.duration / max(len(traj.t_s), 1)
    task = min(task_round_samples(opts), len(traj.t_s)) * per_sample + opts.lead_in_s if rounds else 0.0
    n_test = len(opts.modes)
    out = {"excitation_s": exc, "task_round_s": task, "task_rounds": rounds, "test_run_s": test,
           "test_runs": n_test, "total_s": exc + rounds * task + n_test * test, "min_s": exc + n_test * test}
    if opts.memory:
        mem = _run_s(memory_excitation(robot, opts))
        out.update(memory_s=mem, total_s=out["total_s"] + mem, min_s=out["min_s"] + mem)
    return out


def plan_lines(robot: Robot, opts: SessionOptions, test_traj, rig_kind: str = "virtual") -> list[str]:
    """What a session will do, in lines for the person starting it: the steps and the robot time.

    Parameters
    ----------
    robot : Robot
    opts : SessionOptions
    test_traj : Trajectory
    rig_kind : str
        The rig's kind (the first line names it).

    Returns
    -------
    list of str
    """
    rt = robot_time(robot, opts, test_traj)
    rounds = (f", task rounds up to {rt['task_rounds']} x {rt['task_round_s']:.0f} s"
              if rt["task_rounds"] else "")
    memory = (f", the memory's reversals {rt['memory_s']:.0f} s (--memory: play radii "
              f"{', '.join(f'{r * 1e3:.2g}' for r in memory_radii())} mm)" if "memory_s" in rt else "")
    return [f"plan: {len(STEPS)} steps on the {rig_kind} rig: " + ", ".join(f"[{k}] {n}" for k, n in
                                                                          enumerate(STEPS, 1)),
            f"plan: robot time at most {rt['total_s']:.0f} s (excitation {rt['excitation_s']:.0f} s{rounds}{memory}, "
            f"{rt['test_runs']} test run(s) x {rt['test_run_s']:.0f} s: {', '.join(opts.modes)}; holds end "
            f"early once the actuators settle)"]


def _camera_lines(rig) -> tuple[list, list]:
    plan, problems = [], []
    cams = rig.cameras
    if not cams:
        problems.append("the rig has no camera")
    for k, c in enumerate(cams):
        if c is None:
            problems.append(f"camera {k} has no calibration file (camera.calibration_file; tdcr camera calibrate)")
        elif getattr(c, "base2camera", None) is None:
            problems.append(f"camera {k} has no base2camera (tdcr camera locate)")
        else:
            plan.append(f"camera {k}: {c.width}x{c.height} px, f = {c.focal_px:.1f} px, located")
    return plan, problems


def dry_run(rig, robot: Robot, opts: SessionOptions, test_traj) -> dict:
    """Check a session without moving anything or writing a file; print its plan.

    Opens the rig in its dry-run mode (it logs what it would open and home), checks the cameras it would
    track with and the trajectories, and prints the plan: runs, their samples and durations, the first
    commands.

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
    cam_lines, problems = _camera_lines(rig)
    plan += cam_lines
    plan.append(f"excitation: {len(exc.t_s)} configurations, {exc.duration + opts.lead_in_s:.0f} s")
    if task_rounds(opts):
        per_round = min(task_round_samples(opts), len(traj.t_s))
        plan.append(f"task excitation: up to {task_rounds(opts)} round(s) of {per_round} samples along the test "
                    f"trajectory's displacements, while a round improves the held-out error by "
                    f"{100 * opts.task_gain:.0f} %")
    for mode in opts.modes:
        plan.append(f"{mode}: trajectory {traj.name!r}, {len(traj.t_s)} samples, {traj.duration + opts.lead_in_s:.0f} s")
    plan.append(plan_lines(robot, opts, test_traj, rig.kind)[1])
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
