"""The outcome of a calibration (:class:`CalibrationResult`: the fitted model, the physics fit's
report, the residual's and the prior's cross-validation reports, the held-out scores) and the
held-out statistics of any model (:func:`evaluate_hybrid`). FIT.json is :meth:`CalibrationResult.to_dict`."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np
from tdcr.calib.fit import FitResult, evaluate
from tdcr.calib.hybrid import HybridModel
from tdcr.calib.model import CalibratedModel

__all__ = ["CalibrationResult", "evaluate_hybrid"]


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Outcome of :func:`calibrate`.

    Attributes
    ----------
    model : HybridModel
        The calibrated model (physics + residual; the residual is None when it did not pay).
    physics : FitResult
        The physics fit (parameters, standard errors, identifiability).
    residual : dict or None
        Cross-validation report of the residual (:func:`tdcr.calib.hybrid.fit_residual`), None if off.
    n_physics : int
        Samples the physics was fitted on (a subsample of large datasets).
    seconds : float
        Wall time of the whole calibration.
    test, test_physics, test_start : dict or None
        Held-out statistics of the hybrid, of its physics part and of the
        nominal start model (:meth:`with_test`), with the hybrid's 2-sigma coverage.
    prior : dict or None
        Blocked cross-validation report of the physics prior
        (:func:`tdcr.calib.uncertainty.fit_prior`), None if not fitted.
    groups : dict or None
        Which optional model groups the fit data kept, by blocked cross-validation
        (:func:`tdcr.calib.groups.select_groups`), None if none were candidates.
    kinds : dict or None
        How the backbone kind was chosen: ``kind``, ``chosen_by``, ``n`` (samples
        scored) and ``cv_rmse_m`` {kind: cross-validated RMSE (m)}; None when the
        kind was given and not scored.
    """

    model: HybridModel
    physics: FitResult
    residual: dict | None
    n_physics: int
    seconds: float
    test: dict | None = None
    test_physics: dict | None = None
    test_start: dict | None = None
    prior: dict | None = None
    groups: dict | None = None
    kinds: dict | None = None

    def with_test(self, q, tip, direction=None, start: CalibratedModel | None = None) -> CalibrationResult:
        """A copy with held-out statistics of the hybrid, its physics and the nominal start.

        Parameters
        ----------
        q : array_like, shape (N, n)
        tip : array_like, shape (N, 3)
        direction : array_like, shape (N, n), optional
        start : CalibratedModel, optional
            The uncalibrated model to compare with (e.g. nominal with the start base pose).

        Returns
        -------
        CalibrationResult
        """
        q, tip = np.asarray(q, float), np.asarray(tip, float)
        t = evaluate_hybrid(self.model, q, tip, direction)
        # the physics sees what it was fitted on: with a memory, the effective displacements along the run
        mem = self.model.memory
        qp, dp = (q, direction) if mem is None else (mem.effective(q, mem.sequence(q)), None)
        phys = evaluate(self.model.physics, qp, tip, dp)
        return replace(self, test=t, test_physics=phys, physics=self.physics.with_test(qp, tip, dp, start=start),
                       test_start=None if start is None else evaluate(start, q, tip, direction))

    def table(self) -> str:
        """Human-readable report (mm): the physics table, then the residual and the hybrid's errors."""
        lines = [_kind_line(self.kinds, self.model.kind), self.physics.table(), ""]
        n_fit = self.residual["n"] if self.residual else self.physics.after["n"]
        if self.n_physics < n_fit:
            lines.append(f"physics fitted on a random {self.n_physics} of the {n_fit} samples; "
                         "the residual on all")
        r = self.residual
        if r is None:
            lines.append("residual: off (physics model only)")
        elif r["chosen"] is None:
            lines.append(f"residual: not used: it did not beat the physics in cross-validation (random folds "
                         f"{r['cv_rmse_m']['random'] * 1e3:.3f} mm, contiguous blocks "
                         f"{r['cv_rmse_m']['blocked'] * 1e3:.3f} mm, physics {r['physics_cv_rmse_m'] * 1e3:.3f} mm)")
        else:
            c = r["chosen"]
            lines.append(f"residual: local kernel regression, k={c['k']}, support radius {c['radius_spacings']:g} "
                         f"sample spacings (fading over its outer {100 * c['fade']:.0f} %), inputs q" + (" + direction" if c["use_direction"]
                                                                                 else "")
                         + f"; {r['candidates']} settings cross-validated")
            lines.append(f"  cross-validated tip RMSE (mm): random folds {r['cv_rmse_m']['random'] * 1e3:.3f}, "
                         f"contiguous blocks {r['cv_rmse_m']['blocked'] * 1e3:.3f}; physics alone "
                         f"{r['physics_cv_rmse_m'] * 1e3:.3f}")
            cov = r["cv_coverage_2sigma"]
            lines.append(f"  errors within the predicted 2 sigma (cross-validation): random {100 * cov['random']:.1f} %,"
                         f" blocks {100 * cov['blocked']:.1f} %")
        lines += _group_lines(self.groups)
        lines += _prior_lines(self.prior)
        lines.append(f"calibration wall time {self.seconds:.1f} s")
        if self.test is not None:
            lines.append("")
            lines.append(f"{'held out (mm)':<24}{'rmse':>8}{'median':>8}{'p95':>8}{'max':>8}{'aligned':>9}")
            rows = [("nominal start", self.test_start), ("physics", self.test_physics), ("hybrid", self.test)]
            for label, s in rows:
                if s is not None:
                    lines.append(f"{label:<24}{s['rmse'] * 1e3:>8.3f}{s['median'] * 1e3:>8.3f}{s['p95'] * 1e3:>8.3f}"
                                 f"{s['max'] * 1e3:>8.3f}{s['aligned_rmse'] * 1e3:>9.3f}")
            if self.test.get("coverage_2sigma") is not None:
                lines.append(f"held-out errors within the predicted 2 sigma: {100 * self.test['coverage_2sigma']:.1f} %"
                             f" (95.4 % expected); residual support {self.test['support_mean']:.2f}"
                             + ("" if self.test.get("distance_median") is None else
                                f", median distance from the fit data {self.test['distance_median']:.1f} sample spacings"))
            if self.test["rmse"] > self.test_physics["rmse"]:
                lines.append(f"WARNING: the hybrid is WORSE than its physics model on these data "
                             f"({self.test['rmse'] * 1e3:.3f} > {self.test_physics['rmse'] * 1e3:.3f} mm)")
        else:
            lines.append("(no held-out data: fit error alone overstates accuracy)")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """FIT.json content: the physics fit's fields, ``model`` = the hybrid (SI)."""
        d = self.physics.to_dict()
        d["physics_model"] = d["model"]
        d["model"] = self.model.to_dict()
        d.update({"residual": self.residual, "n_physics": self.n_physics, "seconds_total": self.seconds,
                  "test": self.test, "test_physics": self.test_physics, "test_start": self.test_start,
                  "prior": self.prior, "groups": self.groups, "kind_choice": self.kinds})
        return d

    def to_json(self, **kw) -> str:
        """:meth:`to_dict` as JSON text.

        Parameters
        ----------
        **kw
            Passed to :func:`json.dumps`.

        Returns
        -------
        str
        """
        return json.dumps(self.to_dict(), **kw)


def evaluate_hybrid(model, q, tip, direction=None) -> dict:
    """:func:`tdcr.calib.fit.evaluate` statistics of any model, plus a hybrid's uncertainty figures.

    Parameters
    ----------
    model : HybridModel or CalibratedModel
    q : array_like, shape (N, n)
    tip : array_like, shape (N, 3)
    direction : array_like, shape (N, n), optional

    Returns
    -------
    dict
        ``evaluate``'s keys; when the model has a sigma (a residual or a physics
        prior) also ``coverage_2sigma`` (fraction of per-axis errors within 2
        predicted sigma) and ``support_mean``; with a prior ``distance_median``
        (median distance of the samples from the fit data, in sample spacings).
    """
    q, tip = np.asarray(q, float), np.asarray(tip, float)
    direction = model.history_of_run(q, direction)
    s = evaluate(model, q, tip, direction)
    if isinstance(model, HybridModel) and (model.residual is not None or model.prior is not None):
        p, sigma, support = model.predict(q, direction, return_std=True, return_support=True)
        s["coverage_2sigma"] = float(np.mean(np.abs(p - tip) <= 2 * sigma))
        s["support_mean"] = float(np.mean(support))
        s["distance_median"] = None if model.prior is None else float(np.median(model.prior.distance(q)[0]))
    return s


def _kind_line(k, kind):
    """The table's first line: the backbone kind, and how the data chose it (each kind's figure, mm)."""
    if k is None:
        return f"backbone: {kind} (given, not chosen)"
    figures = ", ".join(f"{name} {v * 1e3:.3f} mm" for name, v in sorted(k["cv_rmse_m"].items(), key=lambda kv: kv[1]))
    return f"backbone: {k['kind']}, chosen by {k['chosen_by']}; on {k['n']} fit samples {figures}"


def _group_lines(g):
    """The table's lines on the optional groups the data kept or dropped, none without candidates."""
    if g is None:
        return []
    if g["base_cv_rmse_m"] is None:
        return [f"optional groups: none applies to this model ({', '.join(g['skipped']) or '-'} skipped)"]
    if "schemes" not in g:                                  # a FIT.json of the release with recording-order blocks only
        out = [f"optional groups, cross-validated on {g['blocks']} held-out blocks of the fit data (cut {g['cut']}): "
               f"without them {g['base_cv_rmse_m'] * 1e3:.3f} mm"]
        for name, r in g["groups"].items():
            out.append(f"  {name:<12} {'kept' if r['kept'] else 'dropped':<8} held-out RMSE {r['cv_rmse_m'] * 1e3:.3f} mm "
                       f"({r['gain_m'] * 1e3:+.3f} mm bought)")
    else:
        kinds = {"recording": f"in recording order, cut {g['cut']}", "workspace": "of the workspace"}
        sch = list(g["schemes"])
        out = [f"optional groups, cross-validated on {g['blocks']} held-out blocks of the fit data ("
               + "; ".join(f"{n} {kinds[s]}" for s, n in g["schemes"].items()) + "): without them "
               + ", ".join(f"{g['base_cv_m'][s] * 1e3:.3f} mm ({s})" for s in sch)
               + "; a group is kept when it gains more than the margin on either"]
        for name, r in g["groups"].items():
            out.append(f"  {name:<12} {'kept' if r['kept'] else 'dropped':<8} held-out RMSE "
                       + " / ".join(f"{r['cv_m'][s] * 1e3:.3f}" for s in sch) + " mm ("
                       + " / ".join(f"{100 * r['gain'][s]:+.1f} %" for s in sch)
                       + " bought)")
    if g["skipped"]:
        out.append(f"  not applicable to this model: {', '.join(g['skipped'])}")
    return out


def _prior_lines(p):
    """The table's lines on the physics prior (its report from fit_prior), none without one."""
    if p is None:
        return []
    growth = ("no growth measured (sigma is the fit error: a lower bound far from the data)"
              if p["length_spacings"] is None else
              f"sigma grows by its own size every {p['length_spacings']:.1f} sample spacings beyond "
              f"{p['start_spacings']:.1f} from the data")
    out = [f"physics uncertainty: {growth}"]
    if "fold_coverage_2sigma" in p:
        done = [b for b in p["blocks"] if "rmse_m" in b]
        out.append(f"  physics refitted without {len(done)} blocks of the workspace: held-out RMSE "
                   + ", ".join(f"{b['rmse_m'] * 1e3:.2f}" for b in done) + " mm; errors within 2 sigma "
                   f"{100 * p['fold_coverage_2sigma']:.1f} % (fit error alone: {100 * p['fold_coverage_2sigma_fit_error']:.1f} %), "
                   f"95 % of them within {p['fold_distance_p95_spacings']:.0f} spacings of the data kept")
    return out
