r"""Optional model groups kept or dropped per fit, by cross-validation on blocks of that fit's own data.

A recipe chosen on one robot's data is a hypothesis about that robot: whether
the tendons have a toe (``slack_width``), whether they rub on the disks
(``friction``), whether the tendons of distal segments pass the proximal ones
off their own radius (``through``) or are softer (``tendon``) differs between
robots. :func:`select_groups` decides each candidate on the data being fitted:

1. cut the fit data into blocks of two kinds, the two questions new data can ask
   of a fit: ``n_blocks`` contiguous blocks in recording order, never inside a
   pattern when the samples carry pattern labels
   (:func:`tdcr.calib.hybrid.pattern_blocks`): a held-out block is a part of
   the run the fit has not seen, as the next run is (mostly the same
   workspace); and blocks of the workspace (:func:`workspace_blocks`: the outer
   third of the standardised q along its first principal axis, both ways, and
   the outer third by distance from the median q): a held-out block is a
   region the fit has not reached, as a test beyond the training workspace is;
2. for each block, refit the physics without the block (warm from the fit on
   all samples, on at most ``n_max`` samples and ``max_nfev`` evaluations;
   ``workspace_budget`` on the workspace blocks),
   then the same refit with one candidate group freed (started from the
   first: it can only fit the training data better), and score both on the block;
3. per kind of block, the candidate's relative gain is
   1 - cv_rmse(with it) / cv_rmse(without); keep it when its gain on at least
   one kind is more than ``margin``. The groups are judged one at a time
   against the same base.

Why both kinds, and why either: blocks in recording order measure how a fit
does on the next stretch of the run (with pattern labels: on patterns it has
not seen), mostly inside the same workspace, so they drop a group that is
nearly redundant inside the data and matters beyond them; blocks of the
workspace measure extrapolation and cannot see a pattern the run has not
combined yet. The fit's data cannot say which question its user's next data
will ask, and a group that only fits the training data better gains on
neither. docs/calibration.md ("Groups chosen per fit") has the check on
training data behind this rule.

The report says which groups the data kept and what each bought on the
held-out blocks.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from tdcr.calib.exceptions import InputError
from tdcr.calib.fit import FitSpec, fit
from tdcr.calib.hybrid import HybridModel, pattern_blocks, pattern_of
from tdcr.calib.hysteresis import PlayOperators, default_radii, fit_play
from tdcr.calib.model import CalibratedModel
from tdcr.calib.robot import Robot
from tdcr.calib.specs import PRIORS, group_entry
from tdcr.calib.uncertainty import spatial_folds, standardise

__all__ = ["applicable", "spec_with", "select_groups", "workspace_blocks", "fit_memory", "MEMORY", "SCHEMES"]

# the candidate that gives the model a memory (tdcr.calib.hysteresis) instead of a per-tendon backlash
MEMORY = "memory"

# the kinds of held-out block of select_groups: the next stretch of the run, a region beyond the data
SCHEMES = ("recording", "workspace")


def applicable(robot: Robot, spec: FitSpec, group: str) -> bool:
    """The group has parameters in this robot's model and is not already free in ``spec``.

    Parameters
    ----------
    robot : Robot
    spec : FitSpec
    group : str

    Returns
    -------
    bool
    """
    inextensible_only = group in ("stiffness", "stiffening", "compression", "tendon", "through", "friction",
                                  "slack_width")
    if inextensible_only and (spec.kind != "inextensible" or not spec.slack):
        return False
    free = {f.split("[")[0] for f in spec.free}
    return group not in free and group_entry(group, robot) is not None


def spec_with(spec: FitSpec, robot: Robot, groups) -> FitSpec:
    """``spec`` with the extension ``groups`` freed too (their priors from :data:`tdcr.calib.specs.PRIORS`).

    Parameters
    ----------
    spec : FitSpec
    robot : Robot
    groups : sequence of str

    Returns
    -------
    FitSpec
    """
    groups = [g for g in groups if applicable(robot, spec, g)]
    prior = {**spec.prior, **{g: PRIORS[g] for g in groups if g in PRIORS}}
    return replace(spec, free=tuple(spec.free) + tuple(group_entry(g, robot) for g in groups), prior=prior)


def fit_memory(q, tip, robot: Robot, spec: FitSpec, init: CalibratedModel, *, rows=None, radii=None, runs=None,
               alternations: int = 1, shared: bool = False, n_radii: int = 5):
    """Physics and a play-operator memory fitted together on a run (rows in recording order).

    The memory replaces the direction-based backlash: the physics is refitted
    without directions, then ``alternations`` times the play weights are fitted
    on its tips (:func:`tdcr.calib.hysteresis.fit_play`) and the physics is
    refitted on the effective displacements v; the weights once more on the last
    physics. The physics fitted with the backlash has taken the partial reversals
    for tendon zero offsets; each alternation hands more of them back to the
    memory (one alternation left most of them in the zeros: docs/calibration.md).

    Parameters
    ----------
    q : array_like, shape (N, n)
        The whole run (the operators' states need every row).
    tip : array_like, shape (N, 3)
    robot : Robot
    spec : FitSpec
    init : CalibratedModel
        Warm start.
    rows : array_like of int, optional
        Fit on these rows only (default: all).
    radii : array_like, optional
        Play radii (default :func:`tdcr.calib.hysteresis.default_radii` of q).
    runs : array_like, shape (N,), optional
        Run of each row: each run's memory starts at home (:meth:`PlayOperators.sequence`). None: one run.
    alternations : int
        Weight fits and physics refits, alternated.
    shared : bool
        One set of play weights for all tendons (``fit_play(shared=True)``): a session's few dozen
        samples do not determine n K weights.
    n_radii : int
        Play radii when ``radii`` is not given.

    Returns
    -------
    model : HybridModel
        The physics with its memory (no residual).
    physics : FitResult
        The last physics fit (on the effective displacements).
    """
    q, tip = np.asarray(q, float), np.asarray(tip, float)
    rows = np.arange(len(q)) if rows is None else np.asarray(rows)
    radii = default_radii(q, n_radii) if radii is None else np.asarray(radii, float)
    spec = replace(spec, free=tuple(f for f in spec.free if f.split("[")[0] != "hysteresis"))
    states = PlayOperators(radii, np.zeros((q.shape[1], radii.size))).sequence(q, runs=runs)
    qr, tr, sr = q[rows], tip[rows], states[rows]
    phys = fit(qr, tr, robot, spec, init=init.replace(hysteresis=np.zeros(q.shape[1]))).model
    res = None
    for _ in range(alternations):
        ops = fit_play(qr, tr, phys.tip, phys.jacobian, radii, states=sr, shared=shared)
        res = fit(ops.effective(qr, sr), tr, robot, spec, init=phys)
        phys = res.model
    ops = fit_play(qr, tr, phys.tip, phys.jacobian, radii, states=sr, shared=shared)
    return HybridModel(phys, memory=ops), res


def _rmse(model, q, tip, d):
    e = model.tip(q, d) - tip
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def workspace_blocks(q, holdout: float = 1 / 3, n_axes: int = 1) -> list:
    """Blocks of the workspace to hold out: the outer ``holdout`` of the standardised q along its first
    ``n_axes`` principal axes (both ways) and by distance from the median q
    (:func:`tdcr.calib.uncertainty.spatial_folds`).

    Parameters
    ----------
    q : array_like, shape (N, n)
        Displacements (m).
    holdout : float
        Fraction of the samples in each block.
    n_axes : int
        Principal axes used.

    Returns
    -------
    list of ndarray of int
        Sample indices of each block (sorted), the empty blocks left out.
    """
    z = standardise(q)[0]
    return [np.flatnonzero(m) for _, m in spatial_folds(z, holdout, n_axes) if 0 < m.sum() < len(z)]


def select_groups(q, tip, robot: Robot, spec: FitSpec, base: CalibratedModel, candidates, *, direction=None,
                  labels=None, runs=None, memory_options=None, memory_only=None, memory_every_kind: bool = False,
                  n_blocks: int = 3, n_max: int = 600, max_nfev: int = 8,
                  workspace_budget=(600, 6), margin: float = 0.005, schemes=SCHEMES, seed: int = 0):
    """Which candidate groups the data keep (the module docstring's procedure).

    Parameters
    ----------
    q : array_like, shape (N, n)
        Displacements (m), in recording order.
    tip : array_like, shape (N, 3)
    robot : Robot
    spec : FitSpec
        The base physics fit (the groups always fitted).
    base : CalibratedModel
        The base fit on all samples (the refits' warm start).
    candidates : sequence of str
        Extension groups to decide (those that do not apply to this robot or spec are skipped), and
        :data:`MEMORY`: a play-operator memory instead of the backlash (:func:`fit_memory`; the
        memory's state runs through the whole recording, held-out rows included, as it does on the robot).
    direction : array_like, shape (N, n), optional
    labels : sequence of str, optional
        Pattern labels: the recording-order blocks are cut only between patterns.
    runs : array_like, shape (N,), optional
        Run of each row (the memory's state starts at home at each run's first row). None: one run.
    memory_options : dict, optional
        Keywords of :func:`fit_memory` for the memory candidate (``shared``, ``alternations``).
    memory_only : array_like of bool, shape (N,), optional
        Rows recorded only to identify the memory (a session's reversals): only the memory candidate is
        fitted on them, and no block is scored on them, so that the memory is kept only where it predicts
        the other rows (the robot's ordinary moves) better than the model without them.
    memory_every_kind : bool
        Keep the memory only if it gains more than ``margin`` on every kind of block, not on one: it
        replaces the backlash in every sample's prediction, and a session's test runs are the next
        stretch of the run (what the recording-order blocks measure).
    n_blocks, n_max, max_nfev : int
        Recording-order blocks, samples per refit (at most) and evaluations per refit.
    workspace_budget : (int, int)
        Samples per refit (at most) and evaluations per refit on the workspace blocks: fewer evaluations,
        so that the two kinds of block cost about 1.3 times what the recording-order blocks alone do
        (fewer samples instead left too few to compare groups: docs/calibration.md).
    margin : float
        Relative improvement of the cross-validated RMSE a group must buy on at least one kind of block
        to be kept.
    schemes : sequence of str
        Kinds of held-out block, from :data:`SCHEMES` (``recording``: ``n_blocks`` blocks in
        recording order; ``workspace``: :func:`workspace_blocks`).
    seed : int
        Seed of the subsamples.

    Returns
    -------
    kept : tuple of str
    report : dict
        ``blocks`` (all of them), ``cut`` (how the recording-order blocks were cut), ``schemes``
        {scheme: number of blocks}, ``base_cv_rmse_m`` (over every held-out block), ``base_cv_m``
        {scheme: RMSE}, ``groups`` {group: {cv_rmse_m, gain_m (base - with, over every block),
        cv_m {scheme: RMSE}, gain {scheme: relative gain}, score (the larger), kept}}, ``skipped``
        (not applicable).
    """
    q, tip = np.asarray(q, float), np.asarray(tip, float)
    bad = [s for s in schemes if s not in SCHEMES]
    if bad or not schemes:
        raise ValueError(f"select_groups: schemes must be some of {SCHEMES}, got {tuple(schemes)}")
    d = None if direction is None else np.asarray(direction, float)
    at = (lambda idx: None) if d is None else (lambda idx: d[idx])
    todo = [g for g in candidates if g == MEMORY or applicable(robot, spec, g)]
    skipped = [g for g in candidates if g not in todo]
    patterns = None if labels is None else [pattern_of(str(v)) for v in labels]
    folds = {}
    if "recording" in schemes:
        folds["recording"] = pattern_blocks(len(q), n_blocks, patterns)
    if "workspace" in schemes and len(q) >= 3 * n_blocks:
        folds["workspace"] = workspace_blocks(q)
    folds = {s: f for s, f in folds.items() if len(f) >= 2}
    report = {"blocks": sum(len(f) for f in folds.values()),
              "cut": "between patterns" if patterns else "in recording order",
              "schemes": {s: len(f) for s, f in folds.items()},
              "base_cv_rmse_m": None, "groups": {}, "skipped": skipped}
    if not todo or not folds:
        return (), report
    rng = np.random.default_rng(seed)
    only = np.zeros(len(q), bool) if memory_only is None else np.asarray(memory_only, bool)
    sse = {(s, g): 0.0 for s in folds for g in [None] + todo}
    n_test = dict.fromkeys(folds, 0)
    for s, blocks in folds.items():
        cap, nfev = workspace_budget if s == "workspace" else (n_max, max_nfev)
        fast = replace(spec, max_nfev=nfev, presample=0, starts=1)
        for test in blocks:
            train = np.setdiff1d(np.arange(len(q)), test)
            test = test[~only[test]]
            if not len(test):
                continue
            tr = train if len(train) <= cap else np.sort(rng.choice(train, cap, replace=False))
            te = test if len(test) <= n_max else np.sort(rng.choice(test, n_max, replace=False))
            tm, tr = tr, tr[~only[tr]]                  # the memory also learns from the memory-only rows
            try:
                b = fit(q[tr], tip[tr], robot, fast, init=base, direction=at(tr)).model
            except InputError:
                if not only.any():
                    raise
                continue                                # too few ordinary rows left to train on: no score
            sse[s, None] += _rmse(b, q[te], tip[te], at(te)) ** 2 * len(te)
            for g in todo:
                if g == MEMORY:
                    mm = fit_memory(q, tip, robot, fast, b, rows=tm, runs=runs, **(memory_options or {}))[0]
                    e = mm.tip(q, mm.history_of_run(q, runs=runs))[te] - tip[te]
                    sse[s, g] += float(np.sum(e * e))
                    continue
                m = fit(q[tr], tip[tr], robot, spec_with(fast, robot, [g]), init=b, direction=at(tr)).model
                sse[s, g] += _rmse(m, q[te], tip[te], at(te)) ** 2 * len(te)
            n_test[s] += len(te)
    cv = {k: float(np.sqrt(v / n_test[k[0]])) for k, v in sse.items()}
    total = sum(n_test.values())
    overall = {g: float(np.sqrt(sum(sse[s, g] for s in folds) / total)) for g in [None] + todo}
    report["base_cv_rmse_m"] = overall[None]
    report["base_cv_m"] = {s: cv[s, None] for s in folds}
    groups = {}
    for g in todo:
        gain = {s: 1 - cv[s, g] / cv[s, None] for s in folds}
        best = min(gain.values()) if g == MEMORY and memory_every_kind else max(gain.values())
        groups[g] = {"cv_rmse_m": overall[g], "gain_m": overall[None] - overall[g],
                     "cv_m": {s: cv[s, g] for s in folds}, "gain": gain, "score": best, "kept": best > margin}
    report["groups"] = groups
    return tuple(g for g in todo if groups[g]["kept"]), report
