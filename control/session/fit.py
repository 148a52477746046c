"""Steps 3 and 4 of a session: the fit (both backbone kinds, the residual) and each target's reachability."""

from __future__ import annotations

import time

import numpy as np
from tdcr.calib.recipe import fit_session_model
from tdcr.control.metrics import reach_distances, rmse_floor
from tdcr.control.recording import jsonable, write_text_atomic
from tdcr.control.session.steps import SessionContext, memory_fit_radii, one_camera_center
from tdcr.control.trajectories import Trajectory

__all__ = ["fit_step", "reachability_step"]


def fit_step(ctx: SessionContext, data: dict):
    """3. fit (both backbone kinds unless --kind says which): the calibrated model, or the one a finished fit wrote.

    Parameters
    ----------
    ctx : SessionContext
    data : dict
        The settled samples (``q``, ``tip``, ``direction``, and ``run``: the run each came from).

    Returns
    -------
    HybridModel or CalibratedModel
    """
    if "fit" in ctx.reused:
        from tdcr.calib.modelfile import load_model
        model = load_model(ctx.out / "fit.json")
        ctx.report["fit"] = ctx.reused["fit"]["fit"]
        ctx.say(f"fit: reused fit.json ({model.kind} backbone)")
        ctx.done("fit")
        return model
    t0 = time.perf_counter()
    # one camera sees rays: the fit takes them as such (the plane its eyes assume is wrong off the test's plane)
    center = one_camera_center(ctx.cameras)
    result, fit_eval = fit_session_model(ctx.robot, data["q"], data["tip"], ctx.opts.kind, seed=ctx.opts.seed,
                                         center=center, direction=data["direction"], memory=ctx.opts.memory,
                                         runs=data.get("run"), memory_radii=memory_fit_radii(ctx.opts),
                                         memory_rows=_memory_rows(ctx, len(data["q"])))
    write_text_atomic(ctx.out / "fit.json", result.to_json())
    ctx.report["fit"] = {"seconds": time.perf_counter() - t0, **jsonable(fit_eval),
                         "parameters": jsonable(result.to_dict().get("parameters", {}))}
    if ctx.opts.memory:
        # the group selection's verdict on the memory it was offered (None: not evaluated, e.g. one camera)
        ctx.report["fit"]["memory"] = jsonable((result.groups or {}).get("groups", {}).get("memory"))
    ctx.done("fit", [ctx.out / "fit.json"], {"fit": ctx.report["fit"]})
    _say_fit(ctx, fit_eval, result.model, len(data["q"]), center)
    if ctx.opts.memory:
        ctx.say(_memory_line(result.groups, center))
    return result.model


def _memory_rows(ctx: SessionContext, n: int):
    """The fit rows of the memory's reversals (--memory: the last run, after the task rounds), or None."""
    k = int(((ctx.report.get("task_excitation") or {}).get("memory_run") or {}).get("samples", 0))
    if not ctx.opts.memory or k == 0:
        return None
    return np.arange(n) >= n - k


def _memory_line(groups, center) -> str:
    """What the fit made of the memory it was offered (--memory), from its group selection's report."""
    mem = (groups or {}).get("groups", {}).get("memory")
    if mem is None:
        return ("memory: not offered (one camera: the samples are rays, not points)" if center is not None
                else "memory: not evaluated")
    verdict = "kept: the controllers carry its state" if mem["kept"] else "not kept"
    return (f"memory: {verdict} (cross-validated {mem['cv_rmse_m'] * 1e3:.3f} mm against "
            f"{groups['base_cv_rmse_m'] * 1e3:.3f} mm with the backlash)")


def _say_fit(ctx: SessionContext, fit_eval: dict, model, n: int, center) -> None:
    for k, sc in fit_eval["kinds"].items():
        ctx.say(f"fit {k}: held-out RMSE {sc['held_out']['rmse'] * 1e3:.2f} mm "
                f"(nominal {sc['held_out_nominal']['rmse'] * 1e3:.2f} mm), cross-validated {sc['cv_rmse'] * 1e3:.2f} mm")
    ctx.say(f"fit in {ctx.report['fit']['seconds']:.2f} s: {model.kind} backbone (chosen by {fit_eval['chosen_by']}), "
            f"held-out RMSE {fit_eval['held_out']['rmse'] * 1e3:.2f} mm "
            f"(nominal {fit_eval['held_out_nominal']['rmse'] * 1e3:.2f} mm) on {n} samples")
    res = fit_eval.get("residual")
    if res is None:
        ctx.say("residual: not learned (one camera: the samples are rays, not points)" if center is not None
                else "residual: off")
    elif res["chosen"] is None:
        ctx.say(f"residual: not used, it did not beat the physics in cross-validation "
                f"({res['cv_rmse_m']['blocked'] * 1e3:.3f} against {res['physics_cv_rmse_m'] * 1e3:.3f} mm)")
    else:
        ctx.say(f"residual: used; cross-validated RMSE {res['cv_rmse_m']['random'] * 1e3:.3f} mm (random folds), "
                f"{res['cv_rmse_m']['blocked'] * 1e3:.3f} mm (blocks) against {res['physics_cv_rmse_m'] * 1e3:.3f} mm "
                f"for the physics alone")


def reachability_step(ctx: SessionContext, model, test_traj: Trajectory) -> np.ndarray:
    """How close the calibrated model can come to each target within the actuator limits.

    Parameters
    ----------
    ctx : SessionContext
    model
        The calibrated model.
    test_traj : Trajectory

    Returns
    -------
    ndarray
        Each target's distance to the reachable set (m).
    """
    reach = reach_distances(model, test_traj.tip, ctx.limits)
    n_out = int(np.sum(reach > 1e-4))
    ctx.report["reachability"] = {"model": model.kind, "rmse_floor_m": rmse_floor(reach),
                                  "max_distance_m": float(reach.max()), "out_of_reach": n_out,
                                  "samples": int(len(reach)), "distances_m": reach.tolist()}
    ctx.say(f"reachability: {n_out} of {len(reach)} targets out of the calibrated model's reach "
            f"(> 0.1 mm), up to {reach.max() * 1e3:.2f} mm: RMSE floor {rmse_floor(reach) * 1e3:.2f} mm")
    return reach
