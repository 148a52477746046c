"""A session's report: the warnings policy, report.json, report.md, the plots and the merged rerun file."""

from __future__ import annotations

import math
import os
import time

from tdcr.control.memory_excitation import MEMORY_RUN
from tdcr.control.recording import write_json_atomic, write_text_atomic

__all__ = ["warnings", "verdict", "write_report", "same_m", "mm", "num", "new_report"]


def new_report(robot, opts, rig, reused: dict, backup) -> dict:
    """The report a session starts with (``complete`` False until the last step).

    Parameters
    ----------
    robot : Robot
    opts : SessionOptions
    rig : Rig
    reused : dict
        The steps ``--resume`` reuses.
    backup : Path or None

    Returns
    -------
    dict
    """
    from dataclasses import fields

    from tdcr.control.recording import jsonable
    report = {"format": "tdcr.session_report", "version": 1, "complete": False, "finished": [],
              "robot": robot.name, "seed": opts.seed,
              "options": jsonable({f.name: getattr(opts, f.name) for f in fields(opts) if f.name != "faults"}),
              "faults": jsonable(opts.faults.__dict__), "modes": {}, "events": [], "rig": rig.kind,
              "reused": sorted(reused), "backup": None if backup is None else str(backup)}
    if rig.has_truth and "true_params" in rig.meta():
        report["true_params"] = rig.meta()["true_params"]
    return report


def warnings(report: dict, say) -> list:
    """What made things worse, said loudly.

    Calibration worse than nominal on held-out data and a closed loop worse than the open loop are
    warnings; a run's RMSE dominated by the reachability floor is a note, not a failure.

    Parameters
    ----------
    report : dict
    say : callable
        Where each warning and note is said.

    Returns
    -------
    list of str
        The warnings.
    """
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
        elif cl.get(key) is not None and ol.get(key) is not None and cl[key] > ol[key] + same_m(ol[key]):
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


def verdict(report: dict) -> str | None:
    """One sentence naming the best test mode and by how much it beats the next (None with fewer than two modes).

    True RMSE where every mode has it, else vision RMSE; a change after the fit is named.

    Parameters
    ----------
    report : dict

    Returns
    -------
    str or None
    """
    modes = {m: s for m, s in report.get("modes", {}).items() if not s.get("fault")}
    key = "rmse_true_m" if modes and all("rmse_true_m" in s for s in modes.values()) else "rmse_vision_m"
    scored = sorted((s[key], m) for m, s in modes.items() if s.get(key) is not None)
    if len(scored) < 2:
        return None
    (best, m1), (second, m2) = scored[0], scored[1]
    change = f" after {', '.join(report['after_fit'])}" if report.get("after_fit") else ""
    name = {"open_loop_nominal": "the nominal open loop", "open_loop_calibrated": "the calibrated open loop",
            "closed_loop": "the closed loop"}
    if second - best <= same_m(second):
        return (f"{name.get(m1, m1)} and {name.get(m2, m2)} are the same{change} ({key[5:-2]} RMSE "
                f"{best * 1e3:.2f} and {second * 1e3:.2f} mm)")
    return (f"{name.get(m1, m1)} is the best mode{change}: {key[5:-2]} RMSE {best * 1e3:.2f} mm against "
            f"{second * 1e3:.2f} mm for {name.get(m2, m2)} ({second / max(best, 1e-12):.1f}x)")


def same_m(rmse: float) -> float:
    """Two runs' RMSE closer than this are the same (m): 2 % or 10 um, whichever is larger.

    Both loops at a reachability floor land on the same nearest points; a difference that small is the
    noise of the samples, not feedback that made things worse.

    Parameters
    ----------
    rmse : float
        The reference RMSE (m).

    Returns
    -------
    float
    """
    return max(0.02 * rmse, 1e-5)


def mm(v) -> str:
    """A length in m as mm with two decimals, ``-`` for None.

    Parameters
    ----------
    v : float or None
        Metres.

    Returns
    -------
    str
    """
    return "-" if v is None else f"{v * 1e3:.2f}"


def num(v, unit: str) -> str:
    """A finite number with two decimals and its unit, ``-`` otherwise.

    Parameters
    ----------
    v : float or None
    unit : str

    Returns
    -------
    str
    """
    return "-" if v is None or not math.isfinite(float(v)) else f"{float(v):.2f} {unit}"


def _merge_rerun(ctx, runs: dict) -> None:
    viz, out = ctx.viz, ctx.out
    viz.log_summary({m: r for m, r in runs.items() if hasattr(r, "traj")})   # runs of this invocation
    viz.rec.flush()
    main_part = out / "session.rrd.part"
    parts = [out / f"{mode}.rrd.part" for mode in ctx.opts.modes if (out / f"{mode}.rrd.part").exists()]
    if viz.serve_url is None:
        viz.close()
    if parts:
        from tdcr.control.viz import merge_rrd
        merge_rrd([main_part, *parts], out / "session.rrd")
    else:
        os.replace(main_part, out / "session.rrd")


def measured_robot_time(out, modes) -> dict:
    """The robot time the session's runs took (s), from their recordings: frames / fps.

    On hardware this is the cost (the robot moves for it); the plan printed at the start is its
    estimate from the trajectories.

    Parameters
    ----------
    out : Path
        The session folder.
    modes : iterable of str
        The test runs.

    Returns
    -------
    dict
        ``excitation``, ``task_rounds``, ``test_runs``, ``memory_run`` (where ``--memory`` recorded it)
        and ``total`` (s); a run without a recording counts 0.
    """
    from pathlib import Path

    from tdcr.control.recording import read_meta

    def run_s(name):
        try:
            meta = read_meta(Path(out) / name)
        except (OSError, ValueError):
            return 0.0
        return float(meta.get("n_frames", 0)) / float(meta.get("fps") or 1.0)

    rounds = sorted(p.name for p in Path(out).glob("excitation_task_*") if p.is_dir())
    t = {"excitation": run_s("excitation"), "task_rounds": sum(run_s(r) for r in rounds),
         "test_runs": sum(run_s(m) for m in modes)}
    if (Path(out) / MEMORY_RUN).is_dir():
        t["memory_run"] = run_s(MEMORY_RUN)          # --memory's reversals
    t["total"] = sum(t.values())
    return t


def write_report(ctx, runs: dict) -> None:
    """The plots, the merged rerun file, report.md and report.json (atomically), marking the session complete.

    Parameters
    ----------
    ctx : SessionContext
    runs : dict
        mode -> RunResult or RunData.
    """
    from tdcr.control.compare import plot_runs, report_markdown
    out, report, viz = ctx.out, ctx.report, ctx.viz
    plot_runs(runs, out)
    if viz is not None:
        _merge_rerun(ctx, runs)
    report["wall_s"] = time.perf_counter() - ctx.t_start
    report["robot_time_s"] = measured_robot_time(out, report.get("modes", {}))
    report["outputs"] = {"report_md": "report.md", "plots": ["trajectories.png", "errors.png"],
                         "rrd": "session.rrd" if ctx.opts.rerun else None, "fit": "fit.json"}
    report["complete"] = True
    report["finished"].append("report")
    write_text_atomic(out / "report.md", report_markdown(report))
    write_json_atomic(out / "report.json", report)
    if viz is not None and viz.serve_url is not None:
        if viz.keep_serving:
            viz.serve_until_interrupted()
        viz.close()
