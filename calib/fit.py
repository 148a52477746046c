r"""Model calibration: fit :class:`~tdcr.calib.model.CalibratedModel` parameters to tip data.

Data flow: a :class:`~tdcr.calib.tipdata.TipData` (tendon displacements and
measured tip positions) and a nominal robot go in; a :class:`FitResult` comes
out, holding the calibrated model (what the controller uses), standard errors,
correlations, identifiability warnings and residual statistics.

The fit minimises, with :func:`scipy.optimize.least_squares` (trust-region
reflective, bounds, robust loss),

    sum_k loss(|tip_model(q_k) - tip_k|^2 / f^2)  +  sum_p ((theta_p - theta0_p) sigma_tip / sigma_p)^2

where the second sum is a Gaussian prior toward the nominal value for the
groups given in :attr:`FitSpec.prior` (weakly identified parameters). The
Jacobian is a vectorised forward difference: parameters that only move the
sensor frame or the marker reuse the kinematics, and the inextensible model's
equilibrium is warm-started from the unperturbed solution.

Start: the base pose (when free) comes in closed form from a Kabsch/Umeyama
alignment of the nominal model's tips to the measured ones; with the segment
length and offset free, a few scaled starts are tried on a subsample and the
best refined on all samples.

Standard errors: Cov = s^2 (J^T J)^-1 at the optimum, s^2 = 2 cost / (M - P).
Held-out evaluation is the default in the CLI (:func:`split`).
"""

from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from tdcr.calib import kinematics as K
from tdcr.calib.exceptions import InputError
from tdcr.calib.model import GROUPS, CalibratedModel
from tdcr.calib.robot import Robot

__all__ = ["FitSpec", "FitResult", "fit", "evaluate", "split", "kabsch", "initial_base", "param_names", "n_free_parameters"]

# Groups that only act after the kinematics (reuse tip2base in the Jacobian).
_POST = ("base", "marker")
# Groups whose nominal value is their lower bound, started this fraction of their range inside it.
_LIFTED = ("friction",)
# Scale-like groups, fitted as their logarithm (positive, and a relative step means the same at any size).
_LOG = ("stiffness", "slack_width", "tendon")
# Every residual of a trial step the model cannot evaluate (m): far above any real tip error
_INVALID_RESIDUAL_M = 1.0
_START_INSIDE = 0.02


@dataclass(frozen=True)
class FitSpec:
    """What to fit and how.

    Attributes
    ----------
    kind : {"inextensible", "extensible"}
        Backbone model (see :mod:`tdcr.calib.model`).
    free : tuple of str
        Free parameter groups (:data:`tdcr.calib.model.GROUPS`); an entry
        ``"zero[0,3]"`` frees only those elements. Everything else is fixed at
        its value in the start model.
    bounds : dict
        ``group -> (lo, hi)`` (scalars or per-element arrays, SI); defaults in
        :meth:`default_bounds`.
    prior : dict
        ``group -> sigma`` (SI): a Gaussian prior toward the nominal value
        with that standard deviation.
    sigma_tip : float
        Tip measurement scale (m) that weighs the prior against the data.
    loss : str
        ``least_squares`` loss ("linear", "soft_l1", "huber", "cauchy").
    f_scale : float
        Residual scale (m) of the robust loss.
    slack : bool
        Inextensible model: tendons only pull (one-sided).
    slack_width : float
        Width of the smooth slack ramp (m).
    starts : int
        Number of scaled starts (length/offset) when those are free; 1 = nominal only.
    presample : int
        With more samples than twice this, the fit first converges on a random
        subsample of this size and then refines on all samples (a few
        iterations from a converged start instead of dozens on all: 30,000
        samples in seconds). 0 disables.
    max_nfev : int
    """

    kind: str = "inextensible"
    free: tuple = ("length", "offset", "base")
    bounds: dict = field(default_factory=dict)
    prior: dict = field(default_factory=dict)
    sigma_tip: float = 1e-3
    loss: str = "soft_l1"
    f_scale: float = 2e-2
    slack: bool = True
    slack_width: float = 2e-4
    starts: int = 1
    max_nfev: int = 200
    presample: int = 5000

    def __post_init__(self):
        object.__setattr__(self, "free", tuple(self.free))
        for f in self.free:
            if _parse_free(f)[0] not in GROUPS:
                raise InputError(f"unknown parameter group {f!r}; known: {GROUPS}")
        for g in list(self.bounds) + list(self.prior):
            if g not in GROUPS:
                raise InputError(f"unknown parameter group {g!r} in bounds/prior; known: {GROUPS}")
        if not (math.isfinite(self.f_scale) and self.f_scale > 0):
            # least_squares divides by it: 0 gives NaN residuals deep inside the solver
            raise InputError(f"f_scale (the robust loss's residual scale) must be a finite number > 0 m, "
                             f"got {self.f_scale!r}")

    def default_bounds(self, model: CalibratedModel) -> dict:
        """Bounds per group (lo, hi arrays), the spec's overriding these defaults."""
        stroke = model.robot.actuators.stroke
        nominal_L = np.array([s.length for s in model.robot.segments])
        nominal_d = np.array([s.tendon_offset for s in model.robot.segments])
        b = {"length": (0.3 * nominal_L, 3.0 * nominal_L), "offset": (0.2 * nominal_d, 5.0 * nominal_d),
             "rotation": (-math.pi, math.pi), "angle": (-0.5, 0.5), "zero": (-stroke, stroke), "gain": (0.2, 5.0),
             "base": (-np.inf, np.inf), "marker": (-0.1, 0.1), "hysteresis": (-0.005, 0.005),
             "stiffness": (1e-4, 1e2), "stiffening": (0.0, 100.0), "compression": (0.0, 10.0),
             "tendon": (0.1, 10.0), "through": (0.3, 3.0), "friction": (0.0, 1.0), "slack_width": (5e-5, 5e-3)}
        b.update(self.bounds)
        return b


def _parse_free(entry: str):
    m = re.fullmatch(r"(\w+)(?:\[([\d,\s]+)\])?", entry.strip())
    if not m:
        raise InputError(f"bad free-parameter entry {entry!r}: expected 'group' or 'group[i,j]'")
    idx = None if m.group(2) is None else [int(v) for v in m.group(2).split(",") if v.strip()]
    return m.group(1), idx


def n_free_parameters(robot: Robot | CalibratedModel, spec: FitSpec) -> int:
    """How many scalars ``spec`` frees for this robot (a fit needs at least a third as many samples).

    Parameters
    ----------
    robot : Robot or CalibratedModel
    spec : FitSpec

    Returns
    -------
    int
    """
    model = robot if isinstance(robot, CalibratedModel) else CalibratedModel.nominal(robot, spec.kind)
    return len(_Packer(model.replace(kind=spec.kind), spec).entries)


def param_names(model: CalibratedModel, group: str) -> list[str]:
    """Human names of a group's elements (e.g. ``zero[t3]``, ``base.rx``).

    Parameters
    ----------
    model : CalibratedModel
    group : str
        A parameter group (``zero``, ``base``, ...).

    Returns
    -------
    list of str
    """
    n = model.group(group).size
    if group == "base":
        return ["base.rx", "base.ry", "base.rz", "base.tx", "base.ty", "base.tz"]
    if group == "marker":
        return ["marker.x", "marker.y", "marker.z"]
    if group == "slack_width":
        return ["slack_width"]
    if group in ("length", "offset", "rotation", "stiffness", "stiffening", "compression", "tendon", "through",
                 "friction"):
        return [f"{group}[s{j}]" for j in range(n)]
    return [f"{group}[t{i}]" for i in range(n)]


class _Packer:
    """Maps the free-parameter vector to models (stiffness is fitted as its log)."""

    def __init__(self, model: CalibratedModel, spec: FitSpec):
        self.model = model
        self.entries = []                      # (group, element index)
        masks = {}
        for f in spec.free:
            g, idx = _parse_free(f)
            size = model.group(g).size
            mk = masks.setdefault(g, np.zeros(size, bool))
            mk[list(range(size)) if idx is None else idx] = True
        for g in GROUPS:
            if g in masks:
                self.entries += [(g, i) for i in np.flatnonzero(masks[g])]
        bounds = spec.default_bounds(model)
        lo, hi = [], []
        for g, i in self.entries:
            size = model.group(g).size
            bl, bh = (np.broadcast_to(np.asarray(v, float), (size,))[i] for v in bounds[g])
            if g in _LOG:
                bl, bh = math.log(bl), math.log(bh)
            lo.append(bl)
            hi.append(bh)
        self.lo, self.hi = np.array(lo), np.array(hi)

    def x_of(self, model):
        return np.array([math.log(model.group(g)[i]) if g in _LOG else model.group(g)[i]
                         for g, i in self.entries])

    def model_of(self, x, base=None):
        base = self.model if base is None else base
        vals = {}
        for (g, i), v in zip(self.entries, x):
            arr = vals.setdefault(g, np.array(base.group(g), dtype=float))
            arr[i] = math.exp(v) if g in _LOG else v
        return base.replace(**vals) if vals else base

    def names(self):
        return [param_names(self.model, g)[i] for g, i in self.entries]


def kabsch(src, dst):
    """Rotation R and translation t minimising sum |R src + t - dst|^2 (Kabsch/Umeyama, no scale).

    Parameters
    ----------
    src, dst : array_like, shape (N, 3)

    Returns
    -------
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def split(n: int, fraction: float, seed: int = 0):
    """Random held-out split: ``(train_index, test_index)``, test = ``round(fraction n)`` samples.

    Both sorted, so that each keeps the recording order.

    Parameters
    ----------
    n : int
        Samples.
    fraction : float
        Held-out fraction, in (0, 1).
    seed : int

    Returns
    -------
    train, test : ndarray of int
    """
    if not 0 < fraction < 1:
        raise InputError(f"holdout fraction must be in (0, 1), got {fraction}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise InputError(f"seed must be a whole number >= 0, got {seed!r}")
    perm = np.random.default_rng(seed).permutation(n)
    n_test = int(round(fraction * n))
    return np.sort(perm[n_test:]), np.sort(perm[:n_test])


def evaluate(model: CalibratedModel, q, tip, direction=None) -> dict:
    """Tip error statistics of ``model`` on (q, tip), in m.

    Parameters
    ----------
    model : CalibratedModel
    q : array_like (n, n_tendons)
        Displacements (m).
    tip : array_like (n, 3)
        Measured tips (m, sensor frame).
    direction : array_like (n, n_tendons), optional
        Direction each tendon last moved (backlash).

    Returns
    -------
    dict
        n, rmse, median, p95, max, aligned_rmse, mean_offset (m).

    Returns
    -------
    dict
        ``n``, ``rmse``, ``median``, ``p95``, ``max`` of the Euclidean tip
        error, ``aligned_rmse`` (after removing the mean error vector computed
        on these samples: the opencr lab's metric) and ``mean_offset`` (3,).
    """
    q, tip = np.asarray(q, float), np.asarray(tip, float)
    e = model.tip(q, direction) - tip
    return _stats(e)


def _stats(e):
    n = np.linalg.norm(e, axis=-1)
    off = e.mean(0)
    na = np.linalg.norm(e - off, axis=-1)
    return {"n": int(len(n)), "rmse": float(np.sqrt(np.mean(n ** 2))), "median": float(np.median(n)),
            "p95": float(np.percentile(n, 95)), "max": float(n.max()),
            "aligned_rmse": float(np.sqrt(np.mean(na ** 2))), "mean_offset": off.tolist()}


@dataclass(frozen=True, eq=False)
class FitResult:
    """Outcome of :func:`fit`.

    Attributes
    ----------
    model : CalibratedModel
        The calibrated model.
    names : list of str
        Free parameters, in vector order.
    values, se : ndarray, shape (P,)
        Estimates and standard errors (SI; stiffness as its value, SE by the delta method).
    corr : ndarray, shape (P, P)
        Correlation matrix of the estimates.
    cond : float
        Condition number of the column-scaled Jacobian.
    rank : int
        Numerical rank of the Jacobian (of P).
    warnings : list of str
        Identifiability warnings (rank, condition, high correlations, large SE).
    before, after : dict
        :func:`evaluate` statistics on the fit data with the start and the fitted model.
    residuals : ndarray, shape (N,)
        Tip error norms at the optimum (m), fit data.
    spec : FitSpec
    nfev : int
    seconds : float
        Wall time of the fit.
    test : dict or None
        Held-out statistics, filled by the caller (:meth:`with_test`).
    test_before : dict or None
        The same statistics of the starting (nominal) model.
    """

    model: CalibratedModel
    names: list
    values: np.ndarray
    se: np.ndarray
    corr: np.ndarray
    cond: float
    rank: int
    warnings: list
    before: dict
    after: dict
    residuals: np.ndarray
    spec: FitSpec
    nfev: int
    seconds: float
    test: dict | None = None
    test_before: dict | None = None

    def with_test(self, q, tip, direction=None, start: CalibratedModel | None = None) -> FitResult:
        """A copy with held-out statistics of the fitted (and the start) model."""
        from dataclasses import replace
        tb = None if start is None else evaluate(start, q, tip, direction)
        return replace(self, test=evaluate(self.model, q, tip, direction), test_before=tb)

    def identified(self, max_corr: float = 0.99) -> list[str]:
        """Per free parameter: "yes" if the data identify it, else "no: " and why.

        Not identified: in a rank-deficient direction of the Jacobian, at a bound
        (the data push it past its physical range), correlated beyond
        ``max_corr`` with another parameter (only their combination is
        determined), or with a standard error above a quarter of its range
        (the warnings' criterion).

        Parameters
        ----------
        max_corr : float

        Returns
        -------
        list of str, one per entry of :attr:`names`
        """
        out = []
        P = len(self.names)
        for k, name in enumerate(self.names):
            tagged = [w for w in self.warnings if name in w]
            c = np.abs(self.corr[k]).copy()
            c[k] = 0.0
            j = int(np.argmax(c)) if P > 1 else 0
            if any("rank deficient" in w for w in tagged):
                out.append("no: rank deficient")
            elif any("at its bound" in w for w in tagged):
                out.append("no: at its bound")
            elif P > 1 and c[j] > max_corr:
                out.append(f"no: correlation {self.corr[k, j]:+.3f} with {self.names[j]}")
            elif any("poorly determined" in w for w in tagged):
                out.append("no: standard error > range / 4")
            else:
                out.append("yes")
        return out

    def table(self) -> str:
        """Human-readable report (mm and degrees), with which parameters the data identify."""
        lines = [f"model: {self.model.kind}" + (" + slack" if self.model.backbone.equilibrium and
                                                  self.model.slack else ""),
                 f"fit: {self.after['n']} samples, {len(self.names)} parameters, {self.nfev} evaluations, "
                 f"{self.seconds * 1e3:.0f} ms; loss {self.spec.loss} (f_scale {self.spec.f_scale * 1e3:g} mm)",
                 "", f"{'parameter':<18}{'value':>12}{'std err':>12}  unit  identified by the data"]
        for name, v, s, ident in zip(self.names, self.values, self.se, self.identified()):
            scale, unit = _display_unit(name)
            digits = 4 if unit == "-" else 3
            row = f"{name:<18}{v * scale:>12.{digits}f}{s * scale:>12.{digits}f}  {unit:<4}"
            lines.append(row + "  " + ident)
        lines.append("")
        lines.append(f"Jacobian rank {self.rank} of {len(self.names)}, condition {self.cond:.3g}")
        P = len(self.names)
        high = [(self.names[i], self.names[j], self.corr[i, j]) for i in range(P) for j in range(i + 1, P)
                if abs(self.corr[i, j]) > 0.95]
        lines += _grouped_warnings(self.warnings, high)
        lines.append("")
        lines.append(f"{'tip error (mm)':<24}{'rmse':>8}{'median':>8}{'p95':>8}{'max':>8}{'aligned':>9}")
        rows = [("fit data, start", self.before), ("fit data, fitted", self.after)]
        if self.test_before is not None:
            rows.append(("held out, start", self.test_before))
        if self.test is not None:
            rows.append(("held out, fitted", self.test))
        for label, s in rows:
            lines.append(f"{label:<24}{s['rmse'] * 1e3:>8.3f}{s['median'] * 1e3:>8.3f}{s['p95'] * 1e3:>8.3f}"
                         f"{s['max'] * 1e3:>8.3f}{s['aligned_rmse'] * 1e3:>9.3f}")
        if self.test is None:
            lines.append("(no held-out data: fit error alone overstates accuracy)")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """FIT.json's content: model, spec, parameters with standard errors, correlations, errors (SI)."""
        hist, edges = np.histogram(self.residuals, bins=10)
        return {"format": "tdcr.fit_result", "version": 1, "model": self.model.to_dict(),
                "spec": {"kind": self.spec.kind, "free": list(self.spec.free), "loss": self.spec.loss,
                         "f_scale_m": self.spec.f_scale, "slack": self.spec.slack,
                         "prior": {k: np.asarray(v).tolist() for k, v in self.spec.prior.items()}},
                "parameters": [{"name": n, "value": float(v), "se": float(s)}
                               for n, v, s in zip(self.names, self.values, self.se)],
                "correlation": self.corr.tolist(), "condition": self.cond, "rank": self.rank,
                "warnings": list(self.warnings), "identified": self.identified(), "fit": self.after, "fit_start": self.before,
                "test": self.test, "test_start": self.test_before,
                "residual_histogram_m": {"counts": hist.tolist(), "edges": edges.tolist()},
                "nfev": self.nfev, "seconds": self.seconds}

    def to_json(self, **kw) -> str:
        """:meth:`to_dict` as JSON text (``json.dumps`` keywords in ``kw``)."""
        return json.dumps(self.to_dict(), **kw)


# ------------------------------------------------------------------ the fit

class _Problem:
    """Residuals and their vectorised forward-difference Jacobian."""

    def __init__(self, packer, q, tip, direction, spec, nominal, body=None, rays=None):
        self.p, self.q, self.tip, self.dir, self.spec = packer, q, tip, direction, spec
        self.rays = rays
        # body markers (N, K, 3), NaN where not seen: their residuals use the full model
        self.body = None if body is None else np.asarray(body, float)
        self.seen = None if body is None else np.isfinite(self.body)
        self.x0_prior = packer.x_of(nominal)
        self.prior_w = np.zeros(len(packer.entries))
        for k, (g, i) in enumerate(packer.entries):
            if g in spec.prior:
                sig = float(np.broadcast_to(np.asarray(spec.prior[g], float), nominal.group(g).shape)[i])
                if g in _LOG:
                    sig = sig / nominal.group(g)[i]       # sigma of the log
                self.prior_w[k] = spec.sigma_tip / sig
        self.has_prior = np.flatnonzero(self.prior_w)
        self.w_cache = None
        self.nfev = 0

    def _tip2base(self, model, update):
        """tip2base (N, 4, 4); the slack equilibrium warm-starts from the last accepted solution."""
        if model.backbone.equilibrium and model.slack:
            w = model.bend(self.q, self.dir, w0=self.w_cache)
            if update:
                self.w_cache = w
            return self._T_from_w(model, w)
        return model.tip2base(self.q, self.dir)

    @staticmethod
    def _post(model, T):
        R, t = model._base2sensor_matrix()
        return (np.einsum("nij,j->ni", T[:, :3, :3], model.marker) + T[:, :3, 3]) @ R.T + t

    def residual(self, x):
        self.nfev += 1
        model = self.p.model_of(x)
        try:
            T = self._tip2base(model, update=True)
        except InputError:
            # a trial step whose parameters no arc explains for some sample (extensible: an arc length
            # <= 0 where a short segment's tendons are pulled far): the worst residual there is, so the
            # trust region rejects the step and shrinks instead of the whole fit stopping
            n_body = 0 if self.body is None else int(self.seen.sum())
            return np.full(3 * len(self.q) + n_body + self.has_prior.size, _INVALID_RESIDUAL_M)
        e = self._perp(self._post(model, T) - self.tip).ravel()
        return np.concatenate([e, self._body(model), self.prior_w[self.has_prior] * (x - self.x0_prior)[self.has_prior]])

    def _perp(self, e):
        """Tip errors (N, 3); with rays, only their components across the rays (what one camera sees)."""
        if self.rays is None:
            return e
        return e - np.einsum("ni,ni->n", e, self.rays)[:, None] * self.rays

    def _body(self, model):
        if self.body is None:
            return np.zeros(0)
        return (model.markers(self.q, self.dir) - np.where(self.seen, self.body, 0.0))[self.seen]

    def _force(self, model, w, jac=False):
        """Equilibrium force balance at bends w (N, 2m) for ``model``'s parameters (the energy's
        gradient without friction), and its Jacobian in w with ``jac``."""
        s = None if self.dir is None else np.sign(self.dir)
        return model.force(w, model.effective(self.q, self.dir), s, jac=jac)

    def _T_from_w(self, model, w):
        x = model.coords_from_bend(w.reshape(len(w), -1, 2), model.effective(self.q, self.dir))
        if x.shape[-2] == 1:
            return K._transform_from_coords(x[..., 0, :])
        return K._compose(K._transform_from_coords(x))[..., -1, :, :]

    def jac(self, x):
        model = self.p.model_of(x)
        T0 = self._tip2base(model, update=True)
        f0 = self._post(model, T0).ravel()
        b0 = self._body(model)
        J = np.zeros((f0.size + b0.size + self.has_prior.size, x.size))
        statics = model.backbone.equilibrium and model.slack
        if statics:
            # Implicit function theorem: the equilibrium moves by dw = -H^-1 d(grad E); one
            # factorisation serves every parameter instead of a Newton solve each.
            w0 = self.w_cache.reshape(len(self.q), -1)
            g0, H = self._force(model, w0, jac=True)
            Hinv = np.linalg.inv(H)
        for k_, (g, _) in enumerate(self.p.entries):
            ref = 0.1 if g in ("length", "offset", "marker", "zero", "hysteresis") else 1.0
            h = 1e-7 * max(ref, abs(x[k_]))
            xk = x.copy()
            xk[k_] += h
            if xk[k_] > self.p.hi[k_]:
                h = -h
                xk[k_] = x[k_] + h
            mk = self.p.model_of(xk)
            if g in _POST:
                T = T0
            elif statics:
                dg = self._force(mk, w0) - g0
                T = self._T_from_w(mk, w0 - np.einsum("nab,nb->na", Hinv, dg))
            else:
                try:
                    T = self._tip2base(mk, update=False)
                except InputError:
                    # x is on the edge of what the model can evaluate (see residual): difference backwards
                    h = -h
                    xk[k_] = x[k_] + h
                    mk = self.p.model_of(xk)
                    T = self._tip2base(mk, update=False)
            J[: f0.size, k_] = self._perp((self._post(mk, T).ravel() - f0).reshape(-1, 3) / h).ravel()
            if b0.size:
                J[f0.size: f0.size + b0.size, k_] = (self._body(mk) - b0) / h
        for r_, k_ in enumerate(self.has_prior):
            J[f0.size + b0.size + r_, k_] = self.prior_w[k_]
        return J


def initial_base(model, q, tip, direction=None):
    """base2sensor (6,) from a Kabsch alignment of the model's base-frame tips to the measured ones (N, 3).

    Parameters
    ----------
    model : CalibratedModel
    q : array_like (n, n_tendons)
    tip : array_like (n, 3)
    direction : array_like, optional

    Returns
    -------
    ndarray (6,)
        Rotation vector (rad) and translation (m).
    """
    p = model.replace(base=np.zeros(6)).tip(q, direction)
    R, t = kabsch(p, tip)
    return np.concatenate([Rotation.from_matrix(R).as_rotvec(), t])


def fit(q, tip, robot: Robot | CalibratedModel, spec: FitSpec = FitSpec(), *, init: CalibratedModel | None = None,
        direction=None, markers=None, rays=None) -> FitResult:
    """Fit the free parameters of ``spec`` to measured tips.

    Parameters
    ----------
    q : array_like, shape (N, n)
        Tendon displacements (m), positive = pulled.
    tip : array_like, shape (N, 3)
        Measured tip marker positions (m) in the sensor frame.
    robot : Robot or CalibratedModel
        Nominal robot (its nominal model is the prior's centre and the start).
    spec : FitSpec
    init : CalibratedModel, optional
        Start model (default: nominal; base pose by Kabsch if free).
    direction : array_like, shape (N, n), optional
        Direction of each tendon's last move (for the hysteresis group).
    markers : array_like, shape (N, K, 3), optional
        Measured positions (m, sensor frame) of the robot's markers along the
        body, in ``robot.markers`` order, NaN where a marker was not seen
        (leave the tip marker's column NaN: ``tip`` carries it). They constrain
        the per-segment parameters the tip alone leaves correlated.
    rays : array_like, shape (N, 3), optional
        One camera: the direction of each sample's ray (camera centre through
        ``tip``). The tip is then known only to lie on its ray, and the residual
        is the model tip's distance to it: the error's component across the ray
        (reprojection error times depth). One camera sees no scale along its
        rays, so fix the base translation or the length (``spec.free``).

    Returns
    -------
    FitResult
    """
    t_start = time.perf_counter()
    q, tip = np.asarray(q, float), np.asarray(tip, float)
    nominal = robot if isinstance(robot, CalibratedModel) else CalibratedModel.nominal(robot, spec.kind)
    nominal = nominal.replace(kind=spec.kind, slack=spec.slack, slack_width=spec.slack_width)
    if q.ndim != 2 or q.shape[1] != nominal.n_tendons or tip.shape != (q.shape[0], 3):
        raise InputError(f"fit needs q (N, {nominal.n_tendons}) and tip (N, 3), got {q.shape} and {tip.shape}")
    start = nominal if init is None else init.replace(kind=spec.kind, slack=spec.slack,
                                                      slack_width=spec.slack_width)
    frees = {_parse_free(f)[0] for f in spec.free}
    if init is None and "base" in frees:
        start = start.replace(base=initial_base(start, q, tip, direction))
    packer = _Packer(start, spec)
    if not packer.entries:
        raise InputError("nothing to fit: spec.free is empty")
    if 3 * len(q) < len(packer.entries):
        # fewer residuals than unknowns: the problem is underdetermined (and least_squares' 'exact' solver fails)
        raise InputError(f"{len(q)} samples ({3 * len(q)} residuals) for {len(packer.entries)} free parameters: "
                         f"need at least {-(-len(packer.entries) // 3)} samples")

    body = None if markers is None else np.asarray(markers, float)
    if body is not None and body.shape != (len(q), len(nominal.robot.markers), 3):
        raise InputError(f"markers must have shape (N, {len(nominal.robot.markers)}, 3) for the robot's markers, "
                         f"got {body.shape}")

    if rays is not None:
        rays = np.asarray(rays, float)
        if rays.shape != tip.shape:
            raise InputError(f"rays must have the shape of tip {tip.shape}, got {rays.shape}")
        rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def solve(model0, qs, tips, dirs, max_nfev, tol=1e-8, sub=None):
        pk = _Packer(model0, spec)
        pr = _Problem(pk, qs, tips, dirs, spec, nominal,
                      None if body is None else (body if sub is None else body[sub]),
                      None if rays is None else (rays if sub is None else rays[sub]))
        x0 = np.clip(pk.x_of(model0), pk.lo + 1e-12, pk.hi - 1e-12)
        # trust-region-reflective scales a step by the distance to the bound: a parameter that starts
        # on its bound (friction's nominal 0) takes 1e-10 steps and the fit stops there by ftol
        for k_, (g, _) in enumerate(pk.entries):
            if g in _LIFTED and np.isfinite(pk.hi[k_] - pk.lo[k_]):
                x0[k_] = max(x0[k_], pk.lo[k_] + _START_INSIDE * (pk.hi[k_] - pk.lo[k_]))
        # Large problems: the dense SVD trf does each iteration on a (3N, P) Jacobian dominates
        # the time; LSMR solves the same trust-region subproblem iteratively.
        big = 3 * len(qs) >= 15000
        res = least_squares(pr.residual, x0, jac=pr.jac, bounds=(pk.lo, pk.hi), loss=spec.loss,
                            f_scale=spec.f_scale, x_scale="jac", max_nfev=max_nfev, method="trf",
                            tr_solver="lsmr" if big else "exact", ftol=tol, xtol=tol)
        return res, pk, pr

    # Multi-start over the length/offset scale (bends scale with 1/d and tip reach with ell),
    # each start's base pose realigned in closed form, judged on a subsample.
    candidates = [start]
    if spec.starts > 1 and frees & {"length", "offset"}:
        for s in np.geomspace(0.6, 1.6, spec.starts):
            if abs(s - 1) < 1e-9:
                continue
            c = start.replace(length=start.length * (s if "length" in frees else 1),
                              offset=start.offset * (s if "offset" in frees else 1))
            if "base" in frees:
                c = c.replace(base=initial_base(c, q, tip, direction))
            candidates.append(c)
    if len(candidates) > 1:
        sub = np.random.default_rng(0).permutation(len(q))[: min(len(q), 1000)]
        dsub = None if direction is None else np.asarray(direction)[sub]
        best = None
        for c in candidates:
            res, pk, _ = solve(c, q[sub], tip[sub], dsub, 15, sub=sub)
            if best is None or res.cost < best[0]:
                best = (res.cost, pk.model_of(res.x))
        start_refined = best[1]
    else:
        start_refined = start

    if spec.presample and len(q) > 2 * spec.presample:
        sub = np.sort(np.random.default_rng(1).permutation(len(q))[: spec.presample])
        res, pk, _ = solve(start_refined, q[sub], tip[sub], None if direction is None else np.asarray(direction)[sub],
                           spec.max_nfev, sub=sub)
        start_refined = pk.model_of(res.x)
        # from a converged start, 1e-6 relative change in cost is below any reported digit
        res, pk, pr = solve(start_refined, q, tip, direction, min(spec.max_nfev, 6), tol=1e-6)
    else:
        res, pk, pr = solve(start_refined, q, tip, direction, spec.max_nfev)
    model = pk.model_of(res.x)
    seconds = time.perf_counter() - t_start

    # Standard errors: Cov = s^2 (J^T J)^-1 from the (loss-scaled) Jacobian at the optimum.
    J = res.jac
    M, P = J.shape
    dof = max(M - pr.has_prior.size - P, 1)
    s2 = 2 * res.cost / dof
    scale = np.linalg.norm(J, axis=0)
    scale[scale == 0] = 1.0
    Js = J / scale
    U, sv, Vt = np.linalg.svd(Js, full_matrices=False)
    # the Jacobian is a forward difference (relative error ~1e-7): below 1e-6 of the largest
    # singular value a direction is numerically unidentified
    tolr = sv.max() * 1e-6
    rank = int(np.sum(sv > tolr))
    cond = float(sv.max() / sv.min()) if sv.min() > 0 else float("inf")
    inv_sv2 = np.where(sv > tolr, 1.0 / np.maximum(sv, tolr) ** 2, 0.0)
    cov = (Vt.T * inv_sv2) @ Vt / np.outer(scale, scale) * s2
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    corr = np.nan_to_num(corr)
    names = pk.names()
    values = pk.x_of(model)
    for k, (g, _) in enumerate(pk.entries):
        if g in _LOG:
            values[k] = math.exp(values[k])
            se[k] = values[k] * se[k]
    warnings = []
    if rank < P:
        for k in range(rank, P):
            v = Vt[k]
            involved = [names[i] for i in np.argsort(-np.abs(v))[:3] if abs(v[i]) > 0.2]
            warnings.append(f"rank deficient ({rank} of {P}): the data cannot separate {', '.join(involved)}")
    elif cond > 1e4:
        v = Vt[-1]
        involved = [names[i] for i in np.argsort(-np.abs(v))[:3] if abs(v[i]) > 0.2]
        warnings.append(f"ill-conditioned (condition {cond:.2g}): weakly identified combination of "
                        f"{', '.join(involved)}")
    for k, (g, _i) in enumerate(pk.entries):
        lo, hi = pk.lo[k], pk.hi[k]
        x = pk.x_of(model)[k]
        if np.isfinite(lo) and np.isfinite(hi) and (x - lo < 1e-6 * (hi - lo) or hi - x < 1e-6 * (hi - lo)):
            blo, bhi = (math.exp(lo), math.exp(hi)) if g in _LOG else (lo, hi)
            scale, unit = _display_unit(names[k])
            warnings.append(f"{names[k]} is at its bound: the fit wants it beyond [{blo * scale:.4g}, "
                            f"{bhi * scale:.4g}]" + ("" if unit == "-" else f" {unit}"))
    # Poorly determined: a standard error larger than a quarter of the parameter's
    # plausible range (its bounds, or its own size for scale-like groups).
    for k, (g, _i) in enumerate(pk.entries):
        lo, hi = pk.lo[k], pk.hi[k]
        span = (hi - lo) if np.isfinite(hi - lo) and g not in _LOG else abs(values[k]) * 4
        if span > 0 and se[k] > span / 4 and not any(names[k] in w for w in warnings):
            scale, unit = _display_unit(names[k])
            u = "" if unit == "-" else f" {unit}"
            warnings.append(f"{names[k]} is poorly determined by these data (standard error {se[k] * scale:.3g}{u} "
                            f"against a range of {span * scale:.3g}{u})")
    # Planar data: tip positions that span only a plane leave out-of-plane parameters unidentified.
    sv_tip = np.linalg.svd(tip - tip.mean(0), compute_uv=False)
    if sv_tip[-1] < 1e-3 * sv_tip[0]:
        warnings.append("the tips lie in a plane: out-of-plane parameters are not identified by these data")
    e = pr._perp(pr._post(model, model.tip2base(q, direction)) - tip)
    before = pr._perp(pr._post(start, start.tip2base(q, direction)) - tip)
    # the model's predictive sigma: its per-axis error level on the fit data (floored: a noiseless fit)
    model = model.replace(sigma=max(float(np.sqrt(np.mean(e ** 2))), 1e-9))
    return FitResult(model=model, names=names, values=values, se=se, corr=corr, cond=cond, rank=rank,
                     warnings=warnings, before=_stats(before), after=_stats(e),
                     residuals=np.linalg.norm(e, axis=1), spec=spec, nfev=int(res.nfev),
                     seconds=seconds)


def _display_unit(name: str) -> tuple[float, str]:
    """How a parameter is shown to a person: (scale from SI, unit): degrees, mm, or a bare number."""
    if name.startswith(("rotation", "angle", "base.r")):
        return 180.0 / math.pi, "deg"
    if name.startswith(("gain", "stiffness", "stiffening", "compression", "tendon", "through", "friction")):
        return 1.0, "-"
    return 1e3, "mm"


def _grouped_warnings(warnings, high) -> list[str]:
    """The fit's warnings for the table: parameters at their bounds in one line, correlations summarised."""
    lines = []
    if high:
        top = sorted(high, key=lambda t: -abs(t[2]))
        shown = "; ".join(f"{a} ~ {b} {c:+.3f}" for a, b, c in top[:3])
        lines.append(f"  correlations beyond 0.95: {len(high)} pair(s); strongest {shown}"
                     + (f" (and {len(high) - 3} more, in the fit file)" if len(high) > 3 else ""))
    bound = [w for w in warnings if " is at its bound: the fit wants it beyond " in w]
    if bound:
        parts = [w.replace(" is at its bound: the fit wants it beyond ", " beyond ") for w in bound]
        lines.append(f"  WARNING: {len(bound)} parameter(s) at their bounds (the data push them past their "
                     f"physical range): " + "; ".join(parts))
    poor = [w for w in warnings if " is poorly determined by these data (standard error " in w]
    if poor:
        parts = [w.replace(" is poorly determined by these data (standard error ", " ").replace(" against a range of ",
                                                                                               " of ").rstrip(")")
                 for w in poor]
        lines.append(f"  WARNING: {len(poor)} parameter(s) poorly determined by these data (standard error over a "
                     f"quarter of their range): " + "; ".join(parts))
    lines += [f"  WARNING: {w}" for w in warnings if w not in bound and w not in poor]
    return lines
