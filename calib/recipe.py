r"""The calibration recipe: one estimator, :class:`Recipe`, in the style of scikit-learn's.

Data flow: tip data (q, tip) and a nominal robot go in; ``Recipe(settings).fit(q, tip, robot)``
learns, and its learned attributes end in ``_``: ``model_`` (the
:class:`~tdcr.calib.hybrid.HybridModel` the controllers use, a
:class:`~tdcr.calib.protocol.Model`), ``physics_`` (the physics fit,
:class:`~tdcr.calib.fit.FitResult`: parameters, standard errors,
identifiability), ``result_`` (:class:`~tdcr.calib.result.CalibrationResult`,
what FIT.json stores) and the cross-validation reports. ``recipe.predict(q,
return_std=True)`` is the model's prediction and its sigma. The constructor holds
settings only, so one recipe fits any robot's data (a recipe frozen on one
robot is applied unchanged to another). The CLI (`tdcr fit`) only parses
options into these settings.

Steps of :meth:`Recipe.fit`:

1. The physics model (:func:`~tdcr.calib.specs.default_spec`, or a session's
   :func:`~tdcr.calib.specs.excitation_spec`): inextensible backbone with slack,
   per-tendon zero, relative gain, backlash, tip-marker offset, stiffness,
   stiffening, axial compression and the tendons' toe width, within physical
   ranges, on all samples (``physics_samples`` trades that for speed). With
   ``kind="auto"`` (or ``kind_folds``) each backbone kind is scored by
   cross-validation and the best refitted on all samples; with one camera
   (``center``) the physics is fitted to the rays through the tracked tips.
2. The physics' uncertainty: its error variance near the data and its growth
   with the distance from them, by refitting the physics without blocks of
   the workspace (:func:`tdcr.calib.uncertainty.fit_prior`, :func:`physics_refit`).
3. The residual tip_measured - tip_physics on every fit sample, learned by
   :func:`tdcr.calib.hybrid.fit_residual` (settings by cross-validation;
   physics alone when the residual does not pay in cross-validation), its
   variance calibrated with that prior.

The older entry points are uses of it: :func:`calibrate` (``Recipe(...).fit(...).result_``),
:func:`fit_rays`, :func:`fit_session_model`, and the two evaluation procedures
:func:`fit_excitation` (a held-out score) and :func:`learning_curve` (held-out error
against the number of samples), which take any recipe.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from tdcr.calib.exceptions import InputError
from tdcr.calib.fit import FitResult, FitSpec, evaluate, fit, split
from tdcr.calib.groups import MEMORY, SCHEMES, fit_memory, select_groups, spec_with
from tdcr.calib.hybrid import HybridModel, fit_residual, pattern_of
from tdcr.calib.model import KINDS, CalibratedModel
from tdcr.calib.result import CalibrationResult, evaluate_hybrid
from tdcr.calib.robot import Robot
from tdcr.calib.specs import (
    CANDIDATES,
    DEFAULT_EXTENSIONS,
    EXTENSIONS,
    PREVIOUS_EXTENSIONS,
    PRIORS,
    default_spec,
    excitation_spec,
    physical_bounds,
)
from tdcr.calib.uncertainty import fit_prior
from threadpoolctl import threadpool_limits

__all__ = ["Recipe", "RECIPES", "EXTENSIONS", "DEFAULT_EXTENSIONS", "CANDIDATES", "PRIORS", "CalibrationResult", "calibrate",
           "default_spec", "physical_bounds", "excitation_spec", "fit_excitation", "learning_curve",
           "evaluate_hybrid", "fit_rays", "ray_errors", "fit_session_model", "physics_refit"]

_PHYSICS = ("default", "excitation")


class Recipe:
    """The calibration estimator: settings in the constructor, :meth:`fit` learns (attributes ending in ``_``).

    Parameters
    ----------
    kind : {"inextensible", "extensible", "auto"}
        Backbone model; ``auto``: each kind scored by ``kind_folds``-fold
        cross-validation on the fit data, the lower RMSE refitted on all samples.
    physics : {"default", "excitation"}
        The physics fit's family: :func:`~tdcr.calib.specs.default_spec` (`tdcr fit`,
        with the options below) or :func:`~tdcr.calib.specs.excitation_spec` (a
        session's excitation; a backlash is free when the fit gets directions).
    extensions, base_known, slack, loss, f_scale, starts, physical
        :func:`~tdcr.calib.specs.default_spec` options (family ``default``);
        ``extensions`` are the groups always fitted.
    candidates : sequence of str
        Optional groups kept or dropped per fit by cross-validation on blocks of
        the fit's own data (:func:`tdcr.calib.groups.select_groups`); empty: none.
    group_blocks : int
        Blocks in recording order of that cross-validation.
    group_margin : float
        Relative improvement of the held-out blocks' RMSE a candidate must buy, on at least one kind of
        block, to be kept.
    group_schemes : sequence of str
        Kinds of held-out block of that cross-validation (:data:`tdcr.calib.groups.SCHEMES`: blocks
        in recording order, blocks of the workspace).
    memory_shared : bool
        The memory candidate's play weights shared by the tendons (:func:`tdcr.calib.groups.fit_memory`).
    memory_alternations : int
        Its weight fits alternated with physics refits.
    memory_radii : array_like, optional
        Its play radii (m); None: :func:`tdcr.calib.hysteresis.default_radii` of the data. A session
        gives the radii its reversals identify.
    memory_every_kind : bool
        The memory kept only if it gains on every kind of held-out block (``select_groups``).
    spec : FitSpec, optional
        The physics fit, given explicitly (replaces the family; its kind is used).
    center : array_like (3,), optional
        One camera: its centre in the base frame (m). The physics is fitted to the
        rays through the tracked tips; no residual (its target would be a point).
    residual : bool
        Learn the residual (the hybrid); False: physics only.
    uncertainty : bool
        Fit the physics prior (the predictive sigma off the data).
    physics_samples : int
        With the residual on and more than twice this many samples, fit the
        physics on a random subsample of this size; 0: on all samples.
    kind_folds : int
        Folds of the kind's cross-validation (0: none unless ``kind="auto"``, which uses 3).
    kind_samples : int
        Score the kinds on a random this many of the fit samples when there are
        more (0: on all); the chosen kind is then fitted on all of them.
    seed : int
        Seed of the subsamples and of the cross-validation folds.
    """

    def __init__(self, kind="inextensible", physics="default", *, extensions=DEFAULT_EXTENSIONS, base_known=False,
                 slack=True, loss="soft_l1", f_scale=0.02, starts=1, physical=True, candidates=CANDIDATES,
                 group_blocks=3, group_margin=0.005, group_schemes=SCHEMES, memory_shared=False,
                 memory_alternations=1, memory_radii=None, memory_every_kind=False, spec=None, center=None, residual=True,
                 uncertainty=True, physics_samples=0,
                 kind_folds=0, kind_samples=0, seed=0):
        self.kind = kind
        self.physics = physics
        self.extensions = tuple(extensions)
        self.base_known = base_known
        self.slack = slack
        self.loss = loss
        self.f_scale = f_scale
        self.starts = starts
        self.physical = physical
        self.candidates = tuple(candidates)
        self.group_blocks = group_blocks
        self.group_margin = group_margin
        self.group_schemes = tuple(group_schemes)
        self.memory_shared = memory_shared
        self.memory_alternations = memory_alternations
        self.memory_radii = None if memory_radii is None else tuple(float(r) for r in memory_radii)
        self.memory_every_kind = bool(memory_every_kind)
        self.spec = spec
        self.center = center
        self.residual = residual
        self.uncertainty = uncertainty
        self.physics_samples = physics_samples
        self.kind_folds = kind_folds
        self.kind_samples = kind_samples
        self.seed = seed

    _SETTINGS = ("kind", "physics", "extensions", "base_known", "slack", "loss", "f_scale", "starts", "physical",
                 "candidates", "group_blocks", "group_margin", "group_schemes", "memory_shared",
                 "memory_alternations", "memory_radii", "memory_every_kind", "spec", "center", "residual",
                 "uncertainty", "physics_samples", "kind_folds",
                 "kind_samples", "seed")

    def get_params(self) -> dict:
        """The settings (scikit-learn's ``get_params``): ``Recipe(**r.get_params())`` is an unfitted copy."""
        return {k: getattr(self, k) for k in self._SETTINGS}

    def set_params(self, **settings) -> Recipe:
        """A copy with some settings changed (unfitted).

        Parameters
        ----------
        **settings
            Constructor arguments.

        Returns
        -------
        Recipe
        """
        unknown = set(settings) - set(self._SETTINGS)
        if unknown:
            raise InputError(f"Recipe has no setting(s) {sorted(unknown)}; settings: {self._SETTINGS}")
        return Recipe(**{**self.get_params(), **settings})

    def __repr__(self):
        changed = {k: v for k, v in self.get_params().items() if repr(v) != repr(getattr(_DEFAULT, k, None))}
        return "Recipe(" + ", ".join(f"{k}={v!r}" for k, v in changed.items()) + ")"

    def spec_for(self, robot: Robot, kind: str, hysteresis: bool = False) -> FitSpec:
        """The physics fit of one backbone kind for ``robot``.

        Parameters
        ----------
        robot : Robot
        kind : {"inextensible", "extensible"}
        hysteresis : bool
            Family ``excitation``: free a per-tendon backlash (the fit has directions).

        Returns
        -------
        FitSpec
        """
        if self.spec is not None:
            return self.spec if self.spec.kind == kind else replace(self.spec, kind=kind)
        if self.physics == "excitation":
            return excitation_spec(kind, self.center, hysteresis=hysteresis)
        return default_spec(robot, kind=kind, extensions=self.extensions, base_known=self.base_known,
                            slack=self.slack, loss=self.loss, f_scale=self.f_scale, starts=self.starts,
                            physical=self.physical)

    def _memory_options(self) -> dict:
        return {"shared": self.memory_shared, "alternations": self.memory_alternations,
                "radii": None if self.memory_radii is None else np.asarray(self.memory_radii)}

    def _check(self, robot):
        if self.physics not in _PHYSICS:
            raise InputError(f"Recipe physics must be one of {_PHYSICS}, got {self.physics!r}")
        if self.kind not in KINDS + ("auto",):
            raise InputError(f"Recipe kind must be one of {KINDS + ('auto',)}, got {self.kind!r}")
        if not self.group_schemes or set(self.group_schemes) - set(SCHEMES):
            raise InputError(f"Recipe group_schemes must be some of {SCHEMES}, got {self.group_schemes!r}")
        bad = [e for e in self.extensions + self.candidates if e not in EXTENSIONS + (MEMORY,)]
        if bad:
            raise InputError(f"extensions: unknown {bad}; choose from {','.join(EXTENSIONS)}")

    def _physics_fit(self, q, tip, robot, spec, direction, init=None) -> FitResult:
        """The physics fit, to points or (one camera) to rays (:func:`fit_rays`)."""
        if self.center is None:
            return fit(q, tip, robot, spec, init=init, direction=direction)
        # started from the nominal model: without ``init`` the fit would set the base pose from the points
        model = CalibratedModel.nominal(robot, kind=spec.kind) if init is None else init
        return fit(q, tip, robot, spec, init=model, rays=tip - np.asarray(self.center, dtype=float),
                   direction=direction)

    def _choose_kind(self, q, tip, robot, d):
        """Cross-validated scores of every candidate kind: (best kind, its first-fold fit, scores)."""
        if self.kind_samples and len(q) > self.kind_samples:
            keep = np.sort(np.random.default_rng(self.seed + 1).permutation(len(q))[:self.kind_samples])
            q, tip, d = q[keep], tip[keep], None if d is None else d[keep]
        at = (lambda idx: None) if d is None else (lambda idx: d[idx])
        kinds = ("extensible", "inextensible") if self.kind == "auto" else (self.kind,)
        n = len(q)
        # every sample is held out once (a single third of 18 quick samples let one slack pose, the homed
        # q = 0, decide the choice); the first fold's test part is the reported held-out split
        folds = np.array_split(np.random.default_rng(self.seed).permutation(n), self.kind_folds or 3)
        per_kind, fits = {}, {}
        for k in kinds:
            spec = self.spec_for(robot, k, hysteresis=d is not None)
            errs = []
            for f, test in enumerate(folds):
                train = np.setdiff1d(np.arange(n), test)
                res = self._physics_fit(q[train], tip[train], robot, spec, at(train))
                errs.append(ray_errors(res.model, q[test], tip[test], self.center, at(test)))
                if f == 0:
                    fits[k] = res
                    per_kind[k] = {"held_out": _scores(res.model, q[test], tip[test], self.center, at(test)),
                                   "held_out_nominal": _scores(CalibratedModel.nominal(robot, kind=k), q[test],
                                                               tip[test], self.center)}
            e = np.concatenate(errs)
            per_kind[k]["cv_rmse"] = float(np.sqrt(np.mean(e ** 2)))
        best = min(kinds, key=lambda k: per_kind[k]["cv_rmse"])
        scores = {**per_kind[best], "kind": best,
                  "chosen_by": f"{len(folds)}-fold cross-validated RMSE" if self.kind == "auto" else "--kind",
                  "kinds": per_kind, "n_train": int(n - len(folds[0])), "n_test": int(len(folds[0]))}
        return best, fits[best].model, scores

    def fit(self, q, tip, robot: Robot, *, direction=None, labels=None, runs=None, memory_rows=None) -> Recipe:
        """Calibrate ``robot``'s model on tip data; returns this recipe, fitted.

        Parameters
        ----------
        q : array_like, shape (N, n)
            Tendon displacements (m), in recording order.
        tip : array_like, shape (N, 3)
            Measured tip marker positions (m), sensor frame.
        robot : Robot
            The nominal robot.
        direction : array_like, shape (N, n), optional
            Direction of each tendon's last move (hysteresis).
        labels : sequence of str, optional
            Per-sample labels naming the excitation pattern (opencr's
            ``pattern_label``): the residual's block cross-validation then leaves
            out whole patterns (:func:`tdcr.calib.hybrid.pattern_blocks`).
        runs : array_like, shape (N,), optional
            Run (recording) of each row, rows of one run consecutive: a memory's
            state starts at home at each run's first row
            (:meth:`tdcr.calib.hysteresis.PlayOperators.sequence`). None: one run.
        memory_rows : array_like of bool, shape (N,), optional
            Rows recorded only to identify a memory (a session's reversals): used only by the memory
            candidate and by the fit that keeps it; a model without the memory is fitted, chosen and
            scored without them (``select_groups(memory_only=...)``), exactly as if they were not there.

        Returns
        -------
        Recipe
            ``self``, with ``model_``, ``physics_``, ``result_``, ``kind_``,
            ``kind_scores_`` (None without a kind cross-validation), ``groups_``
            (the candidate groups the data kept) and ``groups_report_``,
            ``residual_report_``, ``prior_report_``, ``n_physics_``, ``seconds_``.
        """
        t0 = time.perf_counter()
        self._check(robot)
        q, tip = np.asarray(q, float), np.asarray(tip, float)
        if q.ndim != 2 or q.shape[1] != robot.n_tendons or tip.shape != (len(q), 3):
            raise InputError(f"calibrate needs q (N, {robot.n_tendons}) and tip (N, 3), got {q.shape} and {tip.shape}")
        if labels is not None and len(labels) != len(q):
            raise InputError(f"labels: {len(labels)} entries for {len(q)} samples")
        if runs is not None and len(runs) != len(q):
            raise InputError(f"runs: {len(runs)} entries for {len(q)} samples")
        d = None if direction is None else np.asarray(direction, float)
        residual = self.residual and self.center is None
        sub = np.arange(len(q))
        if residual and self.physics_samples and len(q) > 2 * self.physics_samples:
            sub = np.sort(np.random.default_rng(self.seed).permutation(len(q))[:self.physics_samples])
        only = np.zeros(len(q), bool) if memory_rows is None else np.asarray(memory_rows, bool).reshape(-1)
        if only.shape != (len(q),):
            raise InputError(f"memory_rows: {only.size} entries for {len(q)} samples")
        sub_all, sub = sub, sub[~only[sub]]
        ds = None if d is None else d[sub]
        # one BLAS thread: the fit's products are of tall, thin Jacobians, where OpenBLAS's threads cost
        # more than they give
        with threadpool_limits(limits=1, user_api="blas"):
            init, self.kind_scores_ = None, None
            kind = self.spec.kind if self.spec is not None and self.kind != "auto" else self.kind
            if self.kind == "auto" or self.kind_folds:
                kind, init, self.kind_scores_ = self._choose_kind(q[sub], tip[sub], robot, ds)
            spec = self.spec_for(robot, kind, hysteresis=d is not None)
            phys = self._physics_fit(q[sub], tip[sub], robot, spec, ds, init)
            self.groups_, self.groups_report_ = (), None
            if self.candidates and self.center is None:
                sg = sub_all if MEMORY in self.candidates else sub
                self.groups_, self.groups_report_ = select_groups(
                    q[sg], tip[sg], robot, spec, phys.model, self.candidates, direction=None if d is None else d[sg],
                    labels=None if labels is None else [labels[i] for i in sg],
                    runs=None if runs is None else np.asarray(runs)[sg], n_blocks=self.group_blocks,
                    margin=self.group_margin, schemes=self.group_schemes, seed=self.seed,
                    memory_options=self._memory_options(), memory_only=only[sg],
                    memory_every_kind=self.memory_every_kind)
                if set(self.groups_) - {MEMORY}:
                    spec = spec_with(spec, robot, [g for g in self.groups_ if g != MEMORY])
                    phys = self._physics_fit(q[sub], tip[sub], robot, spec, ds, phys.model)
            memory, qv, dv = None, q, d
            if MEMORY not in self.groups_ and only.any():
                # without the memory its reversals are left out: the rest of the fit as if never recorded
                keep = ~only
                q, qv, tip, dv = q[keep], q[keep], tip[keep], None if d is None else d[keep]
                labels = None if labels is None else [v for v, k in zip(labels, keep) if k]
            if MEMORY in self.groups_:
                # the memory replaces the backlash: physics, prior and residual see v along the run, no direction
                mm, phys = fit_memory(q, tip, robot, spec, phys.model, rows=sub_all, runs=runs,
                                      **self._memory_options())
                memory, dv = mm.memory, None
                spec = replace(spec, free=tuple(f for f in spec.free if f.split("[")[0] != "hysteresis"))
                qv = memory.effective(q, memory.sequence(q, runs=runs))
            prior, self.prior_report_ = None, None
            if self.uncertainty and self.center is None:
                prior, self.prior_report_ = fit_prior(qv, tip, phys.model, physics_refit(
                    qv, tip, robot, spec, phys.model, direction=dv, seed=self.seed), dv)
            res, self.residual_report_ = None, None
            if residual:
                patterns = None if labels is None else [pattern_of(str(v)) for v in labels]
                res, self.residual_report_ = fit_residual(qv, tip - phys.model.tip(qv, dv), dv, seed=self.seed,
                                                          patterns=patterns, prior=prior)
        self.kind_ = kind
        self.physics_ = phys
        self.model_ = HybridModel(phys.model, res, prior, memory)
        self.n_physics_ = len(sub)
        self.seconds_ = time.perf_counter() - t0
        self.result_ = CalibrationResult(model=self.model_, physics=phys, residual=self.residual_report_,
                                         n_physics=self.n_physics_, seconds=self.seconds_, prior=self.prior_report_,
                                         groups=self.groups_report_, kinds=_kind_choice(self.kind_scores_))
        return self

    def predict(self, q, direction=None, *, return_std=False):
        """The fitted model's tip (..., 3) and, with ``return_std``, its sigma per axis (m).

        Parameters
        ----------
        q, direction : array_like, shape (..., n)
        return_std : bool

        Returns
        -------
        tip : ndarray, shape (..., 3)
        std : ndarray, shape (..., 3), only with ``return_std``
        """
        if not hasattr(self, "model_"):
            raise InputError("this Recipe is not fitted yet: call fit(q, tip, robot) first")
        return self.model_.predict(q, direction, return_std=return_std)


_DEFAULT = Recipe()

# Named recipes (settings only: each fits any robot's data). "previous" is the release before the
# groups were chosen per fit: its fixed set of groups, nothing chosen on the data but the residual.
# "memory" also lets the data choose a play-operator memory in place of the backlash (tdcr.calib.hysteresis).
RECIPES = {"default": _DEFAULT,
           "previous": Recipe(extensions=PREVIOUS_EXTENSIONS, candidates=()),
           "memory": Recipe(candidates=CANDIDATES + (MEMORY,))}


def physics_refit(q, tip, robot: Robot, spec: FitSpec, init: CalibratedModel, *, direction=None,
                  n_max: int = 1000, max_nfev: int = 6, seed: int = 0):
    """``refit(index)`` for :func:`tdcr.calib.uncertainty.fit_prior`: the physics refitted on some samples.

    Warm-started from the fit on all samples, on at most ``n_max`` of the
    samples given and ``max_nfev`` evaluations: on ARM-Lab a refit on 2,000
    samples without a third of the workspace reached a fit RMSE 0.3 % above
    that of 200 evaluations, and the same held-out RMSE within 1.3 %, in half
    the time (3.1 against 5.8 s; a development measurement). On all 30,000
    ARM-Lab samples, 1,000 samples and 6 evaluations gave the same growth
    length (7.77 against 7.47 spacings) and fold coverage (95.5 against
    95.1 %) as 2,000 and 10, for 1.7 against 2.7 s of CPU: what keeps the whole
    calibration within its 10 s.

    Parameters
    ----------
    q : array_like, shape (N, n)
    tip : array_like, shape (N, 3)
    robot : Robot
    spec : FitSpec
        The physics fit (its evaluation budget and presampling are replaced).
    init : CalibratedModel
        The physics fitted on all samples.
    direction : array_like, shape (N, n), optional
    n_max, max_nfev : int
    seed : int
        Seed of the subsamples.

    Returns
    -------
    callable
        ``refit(index) -> CalibratedModel``.
    """
    q, tip = np.asarray(q, float), np.asarray(tip, float)
    d = None if direction is None else np.asarray(direction, float)
    rng = np.random.default_rng(seed)
    fast = replace(spec, max_nfev=max_nfev, presample=0, starts=1)

    def refit(index):
        index = np.asarray(index)
        sub = index if len(index) <= n_max else np.sort(rng.choice(index, n_max, replace=False))
        return fit(q[sub], tip[sub], robot, fast, init=init, direction=None if d is None else d[sub]).model
    return refit



def calibrate(q, tip, robot: Robot, *, direction=None, spec: FitSpec | None = None, residual: bool = True,
              physics_samples: int = 0, seed: int = 0, labels=None, uncertainty: bool = True,
              candidates=CANDIDATES, **spec_options) -> CalibrationResult:
    """``Recipe(...).fit(q, tip, robot).result_``: the default recipe of `tdcr fit` as one call.

    Parameters
    ----------
    q : array_like, shape (N, n)
        Tendon displacements (m), in recording order.
    tip : array_like, shape (N, 3)
        Measured tip marker positions (m), sensor frame.
    robot : Robot
        The nominal robot.
    direction : array_like, shape (N, n), optional
        Direction of each tendon's last move (hysteresis).
    spec : FitSpec, optional
        The physics fit; default :func:`default_spec` ``(robot, **spec_options)``.
    residual, physics_samples, seed, uncertainty, candidates
        :class:`Recipe` settings (``candidates`` are freed on top of ``spec`` where the data keep them).
    labels : sequence of str, optional
        As :meth:`Recipe.fit`.
    **spec_options
        Keyword arguments of :func:`default_spec` (kind, extensions, base_known, ...), and
        :class:`Recipe`'s ``kind_samples`` (with ``kind="auto"``).

    Returns
    -------
    CalibrationResult
    """
    if spec is not None and spec_options:
        raise InputError(f"give either spec or default_spec options, not both ({sorted(spec_options)})")
    recipe = Recipe(spec=spec, residual=residual, physics_samples=physics_samples, seed=seed,
                    uncertainty=uncertainty, candidates=candidates, **spec_options)
    return recipe.fit(q, tip, robot, direction=direction, labels=labels).result_


def fit_rays(q, tip, robot: Robot, spec: FitSpec, center=None, *, init=None, direction=None) -> FitResult:
    """The physics fit of :func:`tdcr.calib.fit.fit`, or with one camera its fit to rays.

    One camera measures a direction, not a point: the tip lies somewhere on the
    ray from the camera centre through its pixel (here through the tracked
    tip, which the single-camera eyes put on that ray, at the depth of the
    plane they assume: wrong wherever the robot leaves it, as the excitation
    does). The fit then minimises the model tips' distances to their rays
    (``fit(..., rays=)``: reprojection error times depth). The physics step of
    ``Recipe(spec=spec, center=center)``.

    Parameters
    ----------
    q, tip : ndarray, (n, n_tendons), (n, 3)
    robot : Robot
    spec : FitSpec
    center : array_like (3,), optional
        Camera centre in the base frame (m); None: ``tip`` are points (two or more cameras).
    init : CalibratedModel, optional
    direction : ndarray, (n, n_tendons), optional
        Direction of each tendon's last move (with ``hysteresis`` free).

    Returns
    -------
    FitResult
    """
    return Recipe(spec=spec, center=center, candidates=())._physics_fit(q, tip, robot, spec, direction, init)


def ray_errors(model, q, tip, center=None, direction=None):
    """Per-sample model errors (m): distances to the tips, or with one camera to the rays through them.

    Parameters
    ----------
    model : CalibratedModel or HybridModel
    q, tip : ndarray, (n, n_tendons), (n, 3)
    center : array_like (3,), optional
    direction : ndarray, (n, n_tendons), optional

    Returns
    -------
    ndarray, (n,)
    """
    e = model.tip(q, direction) - tip
    if center is not None:
        d = tip - np.asarray(center, dtype=float)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        e = e - np.einsum("ij,ij->i", e, d)[:, None] * d
    return np.linalg.norm(e, axis=1)


def _kind_choice(scores):
    """What FIT.json keeps of the kinds' cross-validation: the kind chosen, how, each kind's figure (m)."""
    if scores is None:
        return None
    return {"kind": scores["kind"], "chosen_by": scores["chosen_by"],
            "n": scores["n_train"] + scores["n_test"],
            "cv_rmse_m": {k: v["cv_rmse"] for k, v in scores["kinds"].items()}}


def _scores(model, q, tip, center=None, direction=None) -> dict:
    """:func:`tdcr.calib.fit.evaluate`, or with one camera the statistics of the ray distances."""
    if center is None:
        return evaluate(model, q, tip, direction)
    e = ray_errors(model, q, tip, center, direction)
    return {"n": int(len(e)), "rmse": float(np.sqrt(np.mean(e ** 2))), "median": float(np.median(e)),
            "max": float(np.max(e)), "metric": "distance to the camera ray"}



def fit_session_model(robot: Robot, q, tip, kind: str = "auto", *, seed: int = 0, center=None, direction=None,
                      residual: bool = True, memory: bool = False, runs=None, memory_radii=None,
                      memory_rows=None):
    """A session's calibrated model: ``Recipe(kind, physics="excitation", kind_folds=3, ...)`` fitted.

    Both backbone kinds (``kind="auto"``) or the one given are scored by 3-fold
    cross-validation (every sample held out once); the lower cross-validated
    RMSE is refitted on all samples. A spring backbone shortens under a
    common-mode pull and an inextensible rod does not: the held-out samples say
    which the robot is, the user need not. With ``direction`` the physics has a
    per-tendon backlash. Then, with ``residual`` and points (not rays), the
    residual of that physics is learned (used only where it pays in
    cross-validation, the physics exactly beyond the data).

    Parameters
    ----------
    robot : Robot
    q, tip : ndarray, (n, n_tendons), (n, 3)
        Settled encoder displacements and tracked tips (m), in recording order.
    kind : str
        ``auto``, ``extensible`` or ``inextensible``.
    seed : int
        Seed of the split and of the residual's folds.
    center : array_like (3,), optional
        One camera: its centre in the base frame (m); errors are then distances to the rays
        (:func:`fit_rays`) and no residual is learned.
    direction : ndarray, (n, n_tendons), optional
        Direction of each tendon's last move before each sample.
    residual : bool
        Learn the residual.
    memory : bool
        Also offer a play-operator memory (:data:`tdcr.calib.groups.MEMORY`,
        :mod:`tdcr.calib.hysteresis`) in place of the backlash, kept only if it
        wins the group selection's cross-validation on these samples (the
        samples must then be in recording order, each reached from the one
        before). Points only: with ``center`` it is not offered.
    runs : array_like, shape (N,), optional
        Which run (recording) each sample came from: each run was driven from
        the homed robot, where the memory's state starts again. None: one run.
    memory_radii : array_like, optional
        The memory's play radii (m): a session passes those its excitation's reversals identify.
        None: from the data's range (:func:`tdcr.calib.hysteresis.default_radii`).
    memory_rows : array_like of bool, shape (N,), optional
        With ``memory``: the rows recorded only to identify it (:meth:`Recipe.fit`). The memory is kept
        only if it predicts the other rows better on every kind of held-out block
        (``Recipe(memory_every_kind=True)``); dropped, the fit is the one without these rows.

    Returns
    -------
    result : CalibrationResult
        The chosen kind's physics fit on all samples and the hybrid (``result.model``).
    scores : dict
        ``held_out``, ``held_out_nominal`` (the chosen kind, first fold), ``cv_rmse``, ``kind`` (chosen),
        ``chosen_by``, ``kinds`` {kind: {held_out, held_out_nominal, cv_rmse}} for every kind fitted,
        ``n_train``, ``n_test``, ``residual`` (its cross-validation report, or None).
    """
    # a session's few dozen samples: one set of play weights for the tendons, alternated with the physics
    # until the backlash fit's zero offsets are handed back (docs/calibration.md, "The robot's memory")
    r = Recipe(kind, "excitation", center=center, residual=residual, uncertainty=False, kind_folds=3, seed=seed,
               candidates=(MEMORY,) if memory else (), memory_shared=True, memory_alternations=3,
               memory_radii=memory_radii, memory_every_kind=True)
    r.fit(q, tip, robot, direction=direction, runs=runs, memory_rows=memory_rows if memory else None)
    return r.result_, {**r.kind_scores_, "residual": r.residual_report_}


def _excitation_recipe(kind, spec, seed):
    return Recipe(kind, "excitation", spec=spec, seed=seed, candidates=())


def fit_excitation(q, tip, robot: Robot, *, kind: str = "inextensible", spec: FitSpec | None = None,
                   holdout: float = 1 / 3, seed: int = 0, recipe: Recipe | None = None):
    """A recipe fitted on a session's excitation pairs, with a held-out score.

    Fits on ``1 - holdout`` of the pairs, scores the hybrid, its physics and the
    nominal model on the rest, then refits on all pairs (the returned model uses
    every sample; the score is that of the smaller fit, so it is if anything
    pessimistic).

    Parameters
    ----------
    q : array_like, shape (N, n)
        Settled tendon displacements (m), in recording order.
    tip : array_like, shape (N, 3)
        Tip positions seen by the camera (m).
    robot : Robot
    kind : {"inextensible", "extensible"}
    spec : FitSpec, optional
        Physics fit (default :func:`excitation_spec`).
    holdout : float
    seed : int
    recipe : Recipe, optional
        The recipe to score (default ``Recipe(kind, "excitation", spec=spec, seed=seed)``).

    Returns
    -------
    result : CalibrationResult
        Fitted on all pairs; ``result.model`` is the hybrid for the controllers.
    score : dict
        ``held_out`` (hybrid, with its 2-sigma coverage), ``held_out_physics``,
        ``held_out_nominal`` (:func:`evaluate_hybrid` statistics, m), ``n_train``, ``n_test``.
    """
    q, tip = np.asarray(q, float), np.asarray(tip, float)
    recipe = _excitation_recipe(kind, spec, seed) if recipe is None else recipe
    tr, te = split(len(q), holdout, seed)
    part = recipe.set_params().fit(q[tr], tip[tr], robot).result_.with_test(q[te], tip[te])
    nominal = evaluate(CalibratedModel.nominal(robot, kind=part.physics.spec.kind), q[te], tip[te])
    full = recipe.set_params().fit(q, tip, robot).result_
    return full, {"held_out": part.test, "held_out_physics": part.test_physics, "held_out_nominal": nominal,
                  "n_train": int(len(tr)), "n_test": int(len(te))}


def learning_curve(q, tip, robot: Robot, sizes=None, *, kind: str = "inextensible", spec: FitSpec | None = None,
                   holdout: float = 1 / 3, seed: int = 0, recipe: Recipe | None = None) -> list[dict]:
    """Held-out error of a recipe's hybrid and of its physics against the number of excitation samples.

    One held-out set (a random ``holdout`` fraction); each point fits on the
    first ``n`` remaining samples in recording order (a shorter excitation) and
    scores on that same held-out set, so the points differ only in the amount of data.

    Parameters
    ----------
    q : array_like, shape (N, n)
    tip : array_like, shape (N, 3)
    robot : Robot
    sizes : sequence of int, optional
        Training sizes; default six from 12 to all training samples, geometric.
    kind : {"inextensible", "extensible"}
    spec : FitSpec, optional
        Physics fit (default :func:`excitation_spec`).
    holdout : float
    seed : int
    recipe : Recipe, optional
        The recipe to trace (default ``Recipe(kind, "excitation", spec=spec, seed=seed)``).

    Returns
    -------
    list of dict
        Per size: ``n``, ``rmse_m`` (hybrid), ``rmse_physics_m``,
        ``coverage_2sigma`` (None without a residual), ``residual_used``, ``seconds``.
    """
    q, tip = np.asarray(q, float), np.asarray(tip, float)
    recipe = _excitation_recipe(kind, spec, seed) if recipe is None else recipe
    tr, te = split(len(q), holdout, seed)
    if sizes is None:
        sizes = np.unique(np.geomspace(min(12, len(tr)), len(tr), 6).astype(int))
    out = []
    for n in sizes:
        n = int(n)
        if not 2 <= n <= len(tr):
            raise InputError(f"learning_curve: size {n} outside 2..{len(tr)} (training samples)")
        res = recipe.set_params().fit(q[tr[:n]], tip[tr[:n]], robot).result_.with_test(q[te], tip[te])
        out.append({"n": n, "rmse_m": res.test["rmse"], "rmse_physics_m": res.test_physics["rmse"],
                    "coverage_2sigma": res.test.get("coverage_2sigma"),
                    "residual_used": res.model.residual is not None, "seconds": res.seconds})
    return out
