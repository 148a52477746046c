r"""Hybrid calibrated model: the physics model plus a learned residual that falls back to it.

Sits on top of :class:`~tdcr.calib.model.CalibratedModel` (the physics, fitted by
:mod:`tdcr.calib.fit`) and has its interface (``tip``, ``jacobian``, ``inverse``,
``markers``, JSON), so the controllers and the session use either unchanged.
:func:`tdcr.calib.recipe.calibrate` builds one; FIT.json stores it.

The residual r(x) = tip_measured - tip_physics is learned by local kernel
regression on the inputs x (tendon displacements, optionally the direction of
each tendon's last move, standardised per column). With d_i the distance from x
to its i-th nearest training input and

    b(x) = min(d_{k+1}(x), h),   w_i = (1 - (d_i / b)^2)^2   (biweight, i <= k),

    r(x) = s(d_1) sum_i w_i r_i / sum_i w_i,   s = 1 - 3 v^2 + 2 v^3,  v = clip((d_1 / h - 1 + f) / f, 0, 1)

the prediction is the weighted mean of the k nearest residuals where data are
dense (b = the (k+1)-th neighbour's distance: the weights, and so r, are
continuous in x). The support s fades it smoothly (C1) to zero over the last
fraction f of the radius h from the nearest training input: where no
training input lies within h, r = 0 and **the model is the physics model
exactly**. k, h and whether the direction is an input are chosen by
cross-validation (:func:`fit_residual`), h in units of the median
nearest-neighbour spacing of the training inputs.

Predictive uncertainty (per axis), with v_loc the weighted scatter of the
neighbours' residuals (one pseudo-sample of the cross-validated error variance
v_cv added), n_eff = W^2 / sum w_i^2, and the physics prior
v_prior(q) = v0(q) g(delta(q)) of :mod:`tdcr.calib.uncertainty` (the physics'
cross-validated error level near the data, v0, times its growth g >= 1 with
the distance delta from the training data, measured by refitting the physics
without blocks of the workspace):

    var(x) = c s v_loc (1 + 1 / n_eff) + v0 (g - s)

Inside the data (g = 1) it blends the local scatter with the physics' level
by the support; away from them the physics' extrapolation error v0 (g - 1) is
added whatever the support (the residual's correction is extrapolated there
too), and where s = 0 it is the physics prior exactly. c is calibrated on the
random cross-validation predictions so that 95.45 % of their errors lie within
2 sigma. Without a prior (FIT.json files before it) the variance is the older
c [ s v_loc (1 + 1 / n_eff) + (1 - s) v_phys ], with v_phys the physics' error
on the fit data: far from the data that understates the error (36 % of
ARM-Lab's inner -> outer errors inside 2 sigma).

Why local regression and not a global GP or thin-plate spline: on ARM-Lab the
residual of the physics has sub-mm structure (backlash, scan order) that a
Gaussian process with 1000 inducing points did not resolve (0.73 mm held out
on the random third, against 0.33 mm for this estimator; a development
measurement, not kept as a benchmark), and an exact GP on 20,000 samples does
not fit in 10 s.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from tdcr.calib.exceptions import InputError
from tdcr.calib.hysteresis import PlayOperators
from tdcr.calib.model import CalibratedModel
from tdcr.calib.uncertainty import PhysicsPrior, growth, standardise
from tdcr.calib.uncertainty import pack_array as _pack
from tdcr.calib.uncertainty import unpack_array as _unpack

__all__ = ["LocalResidual", "HybridModel", "fit_residual", "model_from_dict", "model_from_json",
           "COVERAGE_2SIGMA", "pattern_of", "pattern_blocks"]

_FORMAT = "tdcr.hybrid_model"
_RES_FORMAT = "tdcr.local_residual"
COVERAGE_2SIGMA = math.erf(2 / math.sqrt(2))     # 0.9545: P(|z| <= 2) of a normal variable


@dataclass(frozen=True, eq=False)
class LocalResidual:
    """A fitted local kernel regression of the physics residual (see the module docstring).

    Attributes
    ----------
    x : ndarray, shape (N, D)
        Training inputs, raw (q in m, then the directions when ``use_direction``).
    r : ndarray, shape (N, 3)
        Training residuals tip_measured - tip_physics (m), sensor frame.
    n_tendons : int
    use_direction : bool
        The direction of each tendon's last move (-1, 0, +1) is an input.
    k : int
        Neighbours averaged.
    radius : float
        Support radius h in standardised input units: beyond it, no correction.
    fade : float
        Fraction f of the radius over which the correction fades to zero (0 < f <= 1).
    center, scale : ndarray, shape (D,)
        Standardisation of the inputs.
    v_phys, v_cv : ndarray, shape (3,)
        Physics error variance and cross-validated residual error variance per axis (m^2).
    var_scale : float
        Calibration factor c of the variance.
    _cache : dict
        Derived arrays and search trees, built on first use (not a setting).
    """

    x: np.ndarray
    r: np.ndarray
    n_tendons: int
    use_direction: bool
    k: int
    radius: float
    fade: float
    center: np.ndarray
    scale: np.ndarray
    v_phys: np.ndarray
    v_cv: np.ndarray
    var_scale: float = 1.0
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        x, r = np.asarray(self.x, float), np.asarray(self.r, float)
        D = self.n_tendons * (2 if self.use_direction else 1)
        if x.ndim != 2 or x.shape[1] != D or r.shape != (len(x), 3) or len(x) < 2:
            raise InputError(f"residual: x must be (N >= 2, {D}) and r (N, 3), got {x.shape} and {r.shape}")
        if not (1 <= self.k < len(x)) or not self.radius > 0 or not 0 < self.fade <= 1 or not self.var_scale > 0:
            raise InputError(f"residual: need 1 <= k < N, radius > 0, 0 < fade <= 1, var_scale > 0; got k={self.k}, "
                             f"radius={self.radius}, fade={self.fade}, var_scale={self.var_scale}")
        for name, v in (("x", x), ("r", r), ("center", self.center), ("scale", self.scale),
                        ("v_phys", self.v_phys), ("v_cv", self.v_cv)):
            v = np.array(v, dtype=float)
            if not np.all(np.isfinite(v)):
                raise InputError(f"residual: {name} must be finite")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        if np.any(self.scale <= 0):
            raise InputError(f"residual: scale must be > 0, got {self.scale}")

    @property
    def z(self) -> np.ndarray:
        """Standardised training inputs (N, D)."""
        if "z" not in self._cache:
            self._cache["z"] = (self.x - self.center) / self.scale
        return self._cache["z"]

    def query(self, zq, k, q_only=False):
        """Distances and indices of the k nearest training inputs of standardised queries.

        Parameters
        ----------
        zq : ndarray, shape (B, D) or (B, n) with ``q_only``
            Queries in standardised units.
        k : int
        q_only : bool
            Search on the displacement columns only (no direction given).

        Returns
        -------
        d, idx : ndarray, shape (B, k)
        """
        return _knn(self._train(q_only), zq, k, self._cache.setdefault("q" if q_only else "full", {}))

    def _train(self, q_only):
        if not q_only:
            return self.z
        if "zq" not in self._cache:
            self._cache["zq"] = np.ascontiguousarray(self.z[:, : self.n_tendons])
        return self._cache["zq"]

    def features(self, q, direction=None):
        """Raw inputs (B, D) of the regression.

        Parameters
        ----------
        q : array_like, shape (..., n)
            Tendon displacements (m).
        direction : array_like, shape (..., n), optional
            Directions of the last moves; None: q alone (see :meth:`predict`).

        Returns
        -------
        x : ndarray, shape (B, D) or (B, n) without directions
        """
        q = np.asarray(q, dtype=float).reshape(-1, self.n_tendons)
        if not self.use_direction:
            return q
        if direction is None:
            return q
        d = np.broadcast_to(np.asarray(direction, float), np.asarray(q).shape).reshape(-1, self.n_tendons)
        return np.hstack([q, d])

    def predict(self, q, direction=None, *, std=False, grad=False, prior=None):
        """Residual mean (..., 3) (m); with ``std`` its standard deviation (..., 3), with ``grad``
        d mean / d q (..., 3, n).

        Parameters
        ----------
        q : array_like, shape (..., n)
            Tendon displacements (m).
        direction : array_like, shape (..., n), optional
            Direction of each tendon's last move (used when ``use_direction``).
            None (what the controllers give): the neighbours are searched on q
            alone, so the correction averages both sides of the backlash, as
            the physics' hysteresis term does with no direction.
        std, grad : bool
            Also return the predictive standard deviation / the gradient.
        prior : PhysicsPrior, optional
            The physics prior of the variance (module docstring); None: the
            older variance with the physics' fit error ``v_phys`` as prior.

        Returns
        -------
        mean : ndarray, shape (..., 3)
        sigma : ndarray, shape (..., 3), only with ``std``
        support : ndarray, shape (...), only with ``std``
            s in [0, 1): 0 = no training data within the radius (pure physics).
        dmean_dq : ndarray, shape (..., 3, n), only with ``grad``
        """
        batch = np.shape(q)[:-1]
        q_only = self.use_direction and direction is None
        D = self.n_tendons if q_only else len(self.center)
        z = (self.features(q, direction) - self.center[:D]) / self.scale[:D]
        Z = self._train(q_only)
        d, idx = self.query(z, self.k + 1, q_only)
        w, u, b = _weights(d, self.k, self.radius)
        ik = idx[:, self.k]
        d, idx = d[:, : self.k], idx[:, : self.k]
        rn = self.r[idx]                                              # (B, k, 3)
        tau, dtau = _support(d[:, 0], self.radius, self.fade)
        mean, loc, s = _moments(w, rn, tau, self.v_cv, std)
        out = [mean.reshape(batch + (3,))]
        if std:
            if prior is None:
                var = self.var_scale * (loc + (1 - s)[:, None] * self.v_phys)
            else:
                v0, g = prior.level_at(np.asarray(q, float).reshape(-1, self.n_tendons))
                var = _blend(self.var_scale, loc, s, v0, g)
            out += [np.sqrt(var).reshape(batch + (3,)), s.reshape(batch)]
        if grad:
            out.append(self._grad(Z, z, d, idx, ik, b, w, u, tau, dtau, rn).reshape(batch + (3, self.n_tendons)))
        return out[0] if len(out) == 1 else tuple(out)

    def _grad(self, Z, z, d, idx, ik, b, w, u, tau, dtau, rn):
        """d mean / d q (B, 3, n): chain rule through the weights, the adaptive bandwidth b and the support."""
        diff = z[:, None, :] - Z[idx]                                   # (B, k, D), standardised units
        # b = d_{k+1} while it is below the radius: it moves with x too
        dk = z - Z[ik]
        dk_norm = np.linalg.norm(dk, axis=1)
        adaptive = (dk_norm < self.radius) & (dk_norm > 0)
        db = np.where(adaptive[:, None], dk / np.maximum(dk_norm, 1e-300)[:, None], 0.0)   # (B, D)
        # u = |x - x_i|^2 / b^2,  du = 2 (x - x_i) / b^2 - 2 |x - x_i|^2 / b^3 db;  dw = -2 (1 - u) du
        du = 2 * diff / b[:, None, None] ** 2 - 2 * (d ** 2)[:, :, None] / b[:, None, None] ** 3 * db[:, None, :]
        dw = np.where((u < 1)[:, :, None], -2 * (1 - u)[:, :, None] * du, 0.0)          # (B, k, D)
        W = np.maximum(w.sum(1), 1e-300)
        avg = np.einsum("bk,bki->bi", w, rn) / W[:, None]
        # mean = s(d_1) avg:  d mean = ds avg + s (dN - avg dW) / W,  d d_1 = (x - x_1) / d_1
        dN = np.einsum("bki,bkd->bid", rn, dw)
        dW = dw.sum(1)
        g = tau[:, None, None] * (dN - avg[:, :, None] * dW[:, None, :]) / W[:, None, None]
        dd1 = diff[:, 0, :] / np.maximum(d[:, 0], 1e-300)[:, None]
        g = g + (dtau[:, None] * avg)[:, :, None] * dd1[:, None, :]
        return g[:, :, : self.n_tendons] / self.scale[: self.n_tendons]

    def to_dict(self) -> dict:
        """Plain-JSON form (SI); the training inputs and residuals as base64 float64 (exact, compact)."""
        return {"format": _RES_FORMAT, "version": 1, "method": "local kernel regression (adaptive biweight kNN)",
                "n_tendons": self.n_tendons, "use_direction": self.use_direction, "k": self.k,
                "radius": self.radius, "fade": self.fade, "center": self.center.tolist(),
                "scale": self.scale.tolist(), "v_phys_m2": self.v_phys.tolist(), "v_cv_m2": self.v_cv.tolist(),
                "var_scale": self.var_scale, "x": _pack(self.x), "r_m": _pack(self.r)}

    @classmethod
    def from_dict(cls, d: dict) -> LocalResidual:
        """The residual of :meth:`to_dict`; raises InputError naming a missing or malformed field."""
        if not isinstance(d, dict) or d.get("format") != _RES_FORMAT:
            raise InputError(f"not a {_RES_FORMAT} document")
        try:
            return cls(x=_unpack(d["x"], "x"), r=_unpack(d["r_m"], "r_m"), n_tendons=int(d["n_tendons"]), use_direction=bool(d["use_direction"]),
                       k=int(d["k"]), radius=float(d["radius"]), fade=float(d["fade"]), center=d["center"],
                       scale=d["scale"], v_phys=d["v_phys_m2"], v_cv=d["v_cv_m2"], var_scale=float(d["var_scale"]))
        except KeyError as e:
            raise InputError(f"residual JSON: field {e.args[0]!r} missing") from None
        except (TypeError, ValueError) as e:
            raise InputError(f"residual JSON: a field has the wrong type or shape: {e}") from None


def _knn(Z, zq, k, cache=None):
    """k nearest rows of Z (N, D) for each query (B, D): (distances, indices), nearest first.

    A k-d tree in low dimension; in high dimension (opencr: 9 tendons + 9
    directions) a tree visits most leaves and brute force through one matrix
    product per chunk is several times faster.
    """
    N, D = Z.shape
    if D <= 6:
        if cache is None or "tree" not in cache:
            tree = cKDTree(Z)
            if cache is not None:
                cache["tree"] = tree
        tree = cache["tree"] if cache is not None else tree
        d, i = tree.query(zq, k)
        return d.reshape(len(zq), k), i.reshape(len(zq), k)
    zz = (Z * Z).sum(1)
    d_out = np.empty((len(zq), k))
    i_out = np.empty((len(zq), k), dtype=np.intp)
    step = max(1, 2_000_000 // N)
    for s in range(0, len(zq), step):
        c = zq[s:s + step]
        d2 = np.maximum((c * c).sum(1)[:, None] + zz[None, :] - 2 * c @ Z.T, 0.0)
        part = np.argpartition(d2, k - 1, axis=1)[:, :k] if k < N else np.tile(np.arange(N), (len(c), 1))
        dp = np.take_along_axis(d2, part, 1)
        o = np.argsort(dp, axis=1)
        i_out[s:s + step] = np.take_along_axis(part, o, 1)
        d_out[s:s + step] = np.sqrt(np.take_along_axis(dp, o, 1))
    return d_out, i_out


def _weights(d, k, radius):
    """Biweight weights (B, k) of the k nearest of k + 1 neighbour distances d (B, >= k + 1),
    bandwidth b = min(d_{k+1}, radius); also u = (d / b)^2 clipped at 1 and b."""
    b = np.maximum(np.minimum(d[:, k], radius), 1e-300)
    u = np.minimum((d[:, :k] / b[:, None]) ** 2, 1.0)
    return (1.0 - u) ** 2, u, b


def _support(d1, radius, fade):
    """Support s (B,) from the nearest distance d1 (B,) and ds / d d1: 1 inside, smoothstep to 0 at the radius."""
    v = np.clip((d1 / radius - 1 + fade) / fade, 0.0, 1.0)
    return 1 - v * v * (3 - 2 * v), -6 * v * (1 - v) / (fade * radius)


def _moments(w, rn, s, v_cv, want_var=True):
    """Mean (B, 3), the local part of the variance s v_loc (1 + 1 / n_eff) (B, 3) (uncalibrated, c = 1)
    and the support (B,) from weights, neighbour residuals and the support s (B,)."""
    W = w.sum(1)
    wr = np.einsum("bk,bki->bi", w, rn)
    mean = wr * (s / np.maximum(W, 1e-300))[:, None]
    if not want_var:
        return mean, None, None
    dev = rn - (wr / np.maximum(W, 1e-300)[:, None])[:, None, :]
    # one pseudo-sample of the cross-validated error keeps a lone neighbour from claiming zero variance
    v_loc = (np.einsum("bk,bki->bi", w, dev ** 2) + v_cv) / (W + 1.0)[:, None]
    inv_neff = np.divide((w * w).sum(1), W * W, out=np.zeros_like(W), where=W > 0)
    return mean, s[:, None] * v_loc * (1 + inv_neff)[:, None], s


def _blend(c, loc, s, v0, g):
    """var = c loc + v0 (g - s): the calibrated local part, the physics' level where the support
    fades and its growth off the data (module docstring); (B, 3) from loc, v0 (B, 3), s, g (B,)."""
    return c * loc + v0 * (g - s)[:, None]


class HybridModel:
    """Physics model + local residual, with the :class:`CalibratedModel` interface.

    Parameters
    ----------
    physics : CalibratedModel
    residual : LocalResidual or None
        None: the hybrid is the physics model (the fit found no residual worth learning).
    prior : PhysicsPrior or None
        The physics' error variance growing off the data (:mod:`tdcr.calib.uncertainty`), the
        variance where the residual has no support; None (older FIT.json files): a
        physics-only model has no sigma (NaN) and the residual's falls back to the fit error.
    memory : PlayOperators or None
        The robot's memory (:mod:`tdcr.calib.hysteresis`): the displacements pass
        through a play operator per tendon before the physics and the residual
        (which then see the effective displacements v), and the history is the
        operators' state instead of the direction of the last moves. None: no memory.
    """

    def __init__(self, physics: CalibratedModel, residual: LocalResidual | None = None,
                 prior: PhysicsPrior | None = None, memory: PlayOperators | None = None):
        if not isinstance(physics, CalibratedModel):
            raise InputError(f"physics must be a CalibratedModel, got {type(physics).__name__}")
        if residual is not None and residual.n_tendons != physics.n_tendons:
            raise InputError(f"residual has {residual.n_tendons} tendons, the physics model {physics.n_tendons}")
        if prior is not None and prior.n_tendons != physics.n_tendons:
            raise InputError(f"prior has {prior.n_tendons} tendons, the physics model {physics.n_tendons}")
        if memory is not None and memory.n_tendons != physics.n_tendons:
            raise InputError(f"memory has {memory.n_tendons} tendons, the physics model {physics.n_tendons}")
        self.physics = physics
        self.residual = residual
        self.prior = prior
        self.memory = memory

    def _through_memory(self, q, history):
        """(q, history) as the physics and the residual see them: (v, None) with a memory, else unchanged."""
        if self.memory is None:
            return q, history
        return self.memory.effective(q, history), None

    robot = property(lambda self: self.physics.robot, doc="The nominal robot.")
    kind = property(lambda self: self.physics.kind, doc="Backbone model of the physics part.")
    n_tendons = property(lambda self: self.physics.n_tendons)

    def tip(self, q, direction=None):
        """Tip marker position (..., 3) in the sensor frame (m): physics + residual.

        Parameters
        ----------
        q : array_like, shape (..., n)
            Tendon displacements (m).
        direction : array_like, shape (..., n), optional
            Direction of each tendon's last move (hysteresis); None = middle of the backlash.

        Returns
        -------
        tip : ndarray, shape (..., 3)
        """
        q, direction = self._through_memory(q, direction)
        p = self.physics.tip(q, direction)
        return p if self.residual is None else p + self.residual.predict(q, direction)

    def predict(self, q, direction=None, *, return_std=False, return_support=False):
        """Tip (..., 3), with ``return_std`` its predictive standard deviation per axis (..., 3) (m).

        Parameters
        ----------
        q, direction : array_like, shape (..., n)
        return_std : bool
            Also return sigma: the residual's variance blended with the physics
            prior (the module docstring); for a physics-only hybrid the prior's,
            or without a prior (older FIT.json files) the physics' fit ``sigma``
            (NaN if that is unknown too).
        return_support : bool
            Also return the residual's support (...): 0 where no data support
            it (pure physics), towards 1 where dense.

        Returns
        -------
        tip : ndarray, shape (..., 3)
        std : ndarray, shape (..., 3), only with ``return_std``
        support : ndarray, shape (...), only with ``return_support``
        """
        q, direction = self._through_memory(q, direction)
        p = self.physics.tip(q, direction)
        if self.residual is None:
            shape = np.shape(p)
            sigma = (np.full(shape, self.physics.sigma) if self.prior is None else
                     np.sqrt(self.prior.variance(q)))
            sup = np.zeros(shape[:-1])
        else:
            r, sigma, sup = self.residual.predict(q, direction, std=True, prior=self.prior)
            p = p + r
        out = (p,) + ((sigma,) if return_std else ()) + ((sup,) if return_support else ())
        return out if len(out) > 1 else p

    def jacobian(self, q, direction=None):
        """d tip / d q, shape (..., 3, n): the physics Jacobian plus the residual's analytic one.

        Parameters
        ----------
        q, direction : array_like, shape (..., n)

        Returns
        -------
        J : ndarray, shape (..., 3, n)
        """
        slope = None if self.memory is None else self.memory.slope(q, direction)[..., None, :]
        q, direction = self._through_memory(q, direction)
        J = self.physics.jacobian(q, direction)
        if self.residual is not None:
            J = J + self.residual.predict(q, direction, grad=True)[1]
        # d tip / d q = d tip / d v diag(dv / dq)
        return J if slope is None else J * slope

    def markers(self, q, direction=None):
        """Marker positions (..., K, 3) in the sensor frame: the physics ones, the tip marker corrected.

        Parameters
        ----------
        q, direction : array_like, shape (..., n)

        Returns
        -------
        markers : ndarray, shape (..., K, 3)
        """
        q, direction = self._through_memory(q, direction)
        p = self.physics.markers(q, direction)
        tipm = self.robot.tip_marker
        if self.residual is not None and tipm is not None:
            p[..., self.robot.markers.index(tipm), :] += self.residual.predict(q, direction)
        return p

    backlash = property(lambda self: self.physics.backlash, doc="The physics' backlash half-widths (m), (n,).")

    @property
    def uses_direction(self) -> bool:
        """The tip depends on the direction of each tendon's last move (physics hysteresis or residual input).

        False with a memory: its history is the play operators' state, not a direction."""
        if self.memory is not None:
            return False
        return self.physics.uses_direction or (self.residual is not None and self.residual.use_direction)

    # the Model protocol's history (tdcr.calib.protocol): the memory's state, else the physics' direction
    @property
    def history_size(self) -> int:
        """History numbers per sample: the play states (n K) with a memory, else one direction per tendon."""
        return self.physics.history_size if self.memory is None else self.memory.size

    @property
    def uses_history(self) -> bool:
        """The tip depends on the history."""
        if self.memory is not None:
            return bool(np.any(self.memory.weights))
        return self.physics.uses_history or self.uses_direction

    @property
    def carries_history(self) -> bool:
        """A controller carries the history through a run and inverts at it: with a memory whose tip depends on it.

        The memory's inverse at a state steps the plays to the solution, so the
        command it gives is the one whose own move leaves the effective
        displacements asked for (:meth:`inverse`)."""
        return self.memory is not None and self.uses_history

    def history_of_run(self, q, direction=None, runs=None):
        """The history of recorded samples: the directions as recorded, or with a memory its state along q.

        Parameters
        ----------
        q : array_like, shape (N, n)
            Displacements in recording order.
        direction : array_like, shape (N, n), optional
            The recorded direction of each tendon's last move.
        runs : array_like, shape (N,), optional
            Run of each row; with a memory each run's state starts at home
            (:meth:`PlayOperators.sequence`). None: one run, at rest at q[0].

        Returns
        -------
        ndarray or None
        """
        return direction if self.memory is None else self.memory.sequence(q, runs=runs)

    def start_history(self, q):
        """History at rest at q (:meth:`CalibratedModel.start_history`).

        Parameters
        ----------
        q : array_like, shape (..., n)

        Returns
        -------
        ndarray, shape (..., n)
        """
        return self.physics.start_history(q) if self.memory is None else self.memory.start(q)

    def advance(self, history, q_prev, q):
        """History after the move q_prev -> q (:meth:`CalibratedModel.advance`).

        Parameters
        ----------
        history, q_prev, q : array_like, shape (..., n)

        Returns
        -------
        ndarray, shape (..., n)
        """
        return self.physics.advance(history, q_prev, q) if self.memory is None else self.memory.advance(history, q)

    def history_from_sequence(self, q):
        """History at each row of a run in recording order (:meth:`CalibratedModel.history_from_sequence`).

        Parameters
        ----------
        q : array_like, shape (N, n)

        Returns
        -------
        ndarray, shape (N, n)
        """
        return self.physics.history_from_sequence(q) if self.memory is None else self.memory.sequence(q)

    def inverse(self, target, q0=None, *, direction=None, **kw):
        """Tendon displacements that put the hybrid's tip at ``target``.

        Starts from the physics inverse of the target less the residual there
        (one fixed-point step: close when the residual varies slowly), then
        damped least squares on the hybrid itself with its Jacobian
        (:meth:`CalibratedModel.solve_inverse`: same tendon modes, bounds and
        pretension as the physics inverse).

        Parameters
        ----------
        target : array_like, shape (..., 3)
        q0 : array_like, shape (..., n), optional
        direction : array_like, shape (n,), optional
            Direction each tendon will have moved in (the physics' hysteresis and
            the residual's direction input); None: the middle of the backlash.
            With a memory, its state before the move (n K,) (None: at rest at
            the solution): the solution q is the command whose own move from
            that state gives the effective displacements the target needs,
            v(q; state stepped to q) = v*, exact in one solve because the
            memory's inverse at a state is piecewise linear and steps the plays
            to q (a move that reaches q monotonically, as a slewed one does,
            leaves the same state as the one step).
        **kw
            As :meth:`CalibratedModel.inverse` (q_min, q_max, pretension, iterations, damping, tol).

        Returns
        -------
        q : ndarray, shape (..., n)
        """
        if self.memory is not None:
            # the memoryless model's inverse gives the effective displacements v; the memory's exact
            # inverse at the current state the displacements that produce them
            inner = HybridModel(self.physics, self.residual, self.prior)
            v0 = None if q0 is None else self.memory.effective(q0, direction)
            return self.memory.inverse(inner.inverse(target, v0, **kw), direction)
        target = np.asarray(target, dtype=float)
        # the physics at this direction has no hysteresis left: its inverse, modes and pretension are exact
        phys = self.physics if direction is None else self.physics.at_direction(direction)
        q = phys.inverse(target, q0, **kw)
        if self.residual is None:
            return q
        d = None if direction is None else np.broadcast_to(np.asarray(direction, float), np.shape(q))
        q = phys.inverse(target - self.residual.predict(q, d), q, **kw)
        return phys.solve_inverse(lambda x: self.tip(x, d), lambda x: self.jacobian(x, d), target, q, **kw)

    def to_dict(self) -> dict:
        """Plain-JSON form (SI)."""
        return {"format": _FORMAT, "version": 1, "kind": self.kind, "physics": self.physics.to_dict(),
                "residual": None if self.residual is None else self.residual.to_dict(),
                "prior": None if self.prior is None else self.prior.to_dict(),
                **({} if self.memory is None else {"memory": self.memory.to_dict()})}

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

    @classmethod
    def from_dict(cls, d: dict) -> HybridModel:
        """A hybrid from :meth:`to_dict`; raises InputError naming what is wrong."""
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            raise InputError(f"not a {_FORMAT} JSON document")
        if "physics" not in d:
            raise InputError("hybrid model JSON: field 'physics' missing")
        res, prior, memory = d.get("residual"), d.get("prior"), d.get("memory")
        return cls(CalibratedModel.from_dict(d["physics"]), None if res is None else LocalResidual.from_dict(res),
                   None if prior is None else PhysicsPrior.from_dict(prior),
                   None if memory is None else PlayOperators.from_dict(memory))

    @classmethod
    def from_json(cls, text: str) -> HybridModel:
        return model_from_json(text, cls)


def model_from_dict(d: dict):
    """A :class:`HybridModel` or a :class:`CalibratedModel` (older FIT.json files) from its JSON dict.

    Parameters
    ----------
    d : dict
        A model document (``format`` tdcr.hybrid_model or tdcr.calibrated_model).

    Returns
    -------
    HybridModel or CalibratedModel
    """
    fmt = d.get("format") if isinstance(d, dict) else None
    if fmt == _FORMAT:
        return HybridModel.from_dict(d)
    return CalibratedModel.from_dict(d)


def model_from_json(text: str, cls=None):
    """:func:`model_from_dict` of JSON text.

    Parameters
    ----------
    text : str
    cls : type, optional
        Demand this class (InputError otherwise).

    Returns
    -------
    HybridModel or CalibratedModel
    """
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON: {e}") from None
    try:
        m = model_from_dict(d)
    except KeyError as e:
        raise InputError(f"model JSON: field {e.args[0]!r} missing") from None
    except (TypeError, AttributeError) as e:
        raise InputError(f"model JSON: a field has the wrong type: {e}") from None
    if cls is not None and not isinstance(m, cls):
        raise InputError(f"expected a {cls.__name__} document, got {type(m).__name__}")
    return m


# ------------------------------------------------------------------ the fit

def pattern_of(label: str) -> str:
    """The excitation pattern of a sample label: the label less a trailing ``_hold``
    (opencr's mark of a settled sample within its pattern).

    Parameters
    ----------
    label : str

    Returns
    -------
    str
    """
    return label[:-5] if label.endswith("_hold") else label


def pattern_blocks(n: int, n_blocks: int, patterns=None) -> list:
    """Contiguous blocks of the recording for cross-validation, cut only between patterns.

    Without patterns: ``n_blocks`` equal runs of rows. With them: the runs of
    equal pattern (in recording order) are kept whole, and consecutive runs are
    joined into ``n_blocks`` blocks of about ``n / n_blocks`` samples each
    (fewer when there are fewer runs).

    Parameters
    ----------
    n : int
        Samples.
    n_blocks : int
    patterns : sequence of str, optional
        Per-sample pattern, length n.

    Returns
    -------
    list of ndarray of int
        Sample indices of each block, in recording order; together every sample once.
    """
    if patterns is None:
        return np.array_split(np.arange(n), n_blocks)
    pat = np.asarray([str(p) for p in patterns])
    if pat.shape != (n,):
        raise InputError(f"patterns must have one entry per sample ({n}), got {pat.shape[0]}")
    starts = np.flatnonzero(np.r_[True, pat[1:] != pat[:-1]])            # first sample of each run
    # a run goes to the block its first sample falls in (equal shares of the samples)
    block_of_run = np.minimum((starts * n_blocks) // n, n_blocks - 1)
    edges = np.r_[starts[np.r_[True, np.diff(block_of_run) > 0]], n]
    return [np.arange(a, b) for a, b in zip(edges[:-1], edges[1:])]


def _cv_neighbours(z, schemes, kmax):
    """Per fold scheme: (held-out index, neighbour distances, neighbour indices into all samples)."""
    out = {}
    for name, folds in schemes.items():
        parts = []
        for f in folds:
            keep = np.ones(len(z), bool)
            keep[f] = False
            tr = np.flatnonzero(keep)
            d, i = _knn(z[tr], z[f], kmax + 1)
            parts.append((f, d, tr[i]))
        out[name] = parts
    return out


def _cv_errors(parts, r, k, radius, fade, v_cv=None):
    """Held-out errors (N, 3) of one candidate; with v_cv also the local part of the variance (N, 3)
    (uncalibrated) and the support (N,)."""
    err = np.zeros_like(r)
    loc = None if v_cv is None else np.zeros_like(r)
    sup = None if v_cv is None else np.zeros(len(r))
    for f, d, i in parts:
        w, _, _ = _weights(d, k, radius)
        s = _support(d[:, 0], radius, fade)[0]
        mean, v, _ = _moments(w, r[i[:, :k]], s, v_cv, v_cv is not None)
        err[f] = mean - r[f]
        if loc is not None:
            loc[f], sup[f] = v, s
    return err, loc, sup


def _mse(parts, r, k, radius, fade):
    return float(np.mean(np.sum(_cv_errors(parts, r, k, radius, fade)[0] ** 2, 1)))


def _space(q, direction, schemes, kmax):
    """One input space: raw inputs, standardisation, median nearest-neighbour spacing, CV neighbours."""
    x = q if direction is None else np.hstack([q, np.asarray(direction, float)])
    z, center, scale = standardise(x)
    dnn = _knn(z, z, 2)[0][:, 1]
    spacing = float(np.median(dnn)) or float(np.mean(dnn)) or 1.0
    return x, center, scale, spacing, _cv_neighbours(z, schemes, kmax)


def _prior_cv(prior, q, parts):
    """The prior's level v0 (N, 3) and growth g (N,) at each held-out sample, from the samples kept in its fold."""
    v0, g = np.zeros((len(q), 3)), np.ones(len(q))
    z = (q - prior.center) / prior.scale
    for f, _, _ in parts:
        keep = np.ones(len(q), bool)
        keep[f] = False
        tr = np.flatnonzero(keep)
        dist, nn = cKDTree(z[tr]).query(z[f], 1)
        v0[f] = prior.level * prior.v_local[tr[nn]]
        g[f] = growth(dist / prior.spacing, prior.start, prior.length)
    return v0, g


def _coverage(e, c, loc, s, v0, g):
    return float(np.mean(np.abs(e) <= 2 * np.sqrt(_blend(c, loc, s, v0, g))))


def _variance_scale(parts, r, k, radius, fade, v_cv, v_phys, q=None, prior=None):
    """Variance factor c that puts 95.45 % of the randomly held-out errors within 2 sigma, and the
    resulting 2-sigma coverage per fold scheme (with the prior's variance when given)."""
    cv = {}
    for name, p in parts.items():
        e, loc, s = _cv_errors(p, r, k, radius, fade, v_cv)
        if prior is None:       # the older variance c [loc + (1 - s) v_phys]: c in closed form
            v0, g = np.broadcast_to(v_phys, r.shape), np.ones(len(r))
        else:
            v0, g = _prior_cv(prior, q, p)
        cv[name] = (e, loc, s, v0, g)
    e, loc, s, v0, g = cv["random"]
    if prior is None:
        z = np.abs(e) / np.sqrt(np.maximum(loc + (1 - s)[:, None] * v0, 1e-30))
        c = max(float((np.quantile(z, COVERAGE_2SIGMA) / 2.0) ** 2), 1e-6)
        return c, {n: _coverage(cv[n][0], c, cv[n][1], cv[n][2], c * cv[n][3], cv[n][4]) for n in cv}
    # coverage grows with c: bisection on log c
    lo, hi = math.log(1e-6), math.log(1e6)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _coverage(e, math.exp(mid), loc, s, v0, g) < COVERAGE_2SIGMA else (lo, mid)
    c = math.exp(hi)
    return c, {n: _coverage(*cv[n][:1], c, *cv[n][1:]) for n in cv}


def fit_residual(q, r, direction=None, *, ks=(2, 3, 4, 6, 8, 12), radii=(1.0, 2.0, 4.0, 8.0, 16.0, 32.0),
                 fades=(0.5, 1.0), n_folds=5, n_blocks=10, min_gain=0.02, seed=0, patterns=None, prior=None):
    """Fit a :class:`LocalResidual` to physics residuals, every choice by cross-validation.

    Two fold schemes, both scored: random folds (interpolation between samples) and
    contiguous blocks of the recording (whole stretches of the workspace left
    out: extrapolation). The inputs and k are chosen on the random folds
    (where data are dense the reach does not matter), the support radius and
    fade on the blocks (away from the data only the reach matters). The
    residual is used only when it beats the physics alone in both, by
    ``min_gain`` on the blocks; else the hybrid is the physics model.

    Parameters
    ----------
    q : array_like, shape (N, n)
        Tendon displacements (m), in recording order.
    r : array_like, shape (N, 3)
        Residuals tip_measured - tip_physics (m).
    direction : array_like, shape (N, n), optional
        Directions of the last moves; tried as extra inputs when they vary.
    ks, radii, fades : sequences
        Candidate neighbour counts, support radii (in median nearest-neighbour
        spacings of the training inputs) and fade fractions.
    n_folds : int
        Random folds.
    n_blocks : int
        Contiguous blocks of the recording (each left out in turn).
    patterns : sequence of str, optional
        Per-sample excitation pattern (e.g. :func:`pattern_of` of opencr's
        ``pattern_label``): the blocks then hold whole patterns, so that a
        left-out block is unseen patterns (what a test on new patterns asks),
        not a cut through one (see :func:`pattern_blocks`).
    min_gain : float
        Relative RMSE improvement over the physics the residual must show in
        the contiguous-block cross-validation to be used. A smaller gain is
        within the noise of the estimate: on opencr's half -> half split
        (benchmarks/bench_hybrid.py) a 1.7 % gain in that cross-validation
        became a 0.5 % loss on the other half of the workspace.
    seed : int
        Seed of the random folds.
    prior : PhysicsPrior, optional
        The physics prior (:func:`tdcr.calib.uncertainty.fit_prior`) the
        hybrid's variance will use: the variance factor c is calibrated with
        it. None: calibrated for the older variance (physics' fit error as prior).

    Returns
    -------
    residual : LocalResidual or None
        None when no candidate beats the physics model in cross-validation.
    report : dict
        Cross-validated RMSE (m) of the physics and of the chosen residual per
        scheme, the chosen settings, and the 2-sigma coverage of the calibrated
        variance on the cross-validation errors.
    """
    q, r = np.asarray(q, float), np.asarray(r, float)
    N, n = q.shape
    if r.shape != (N, 3):
        raise InputError(f"fit_residual needs r of shape ({N}, 3), got {r.shape}")
    base_mse = float(np.mean(np.sum(r ** 2, 1)))
    if N < 8:           # too few to cross-validate anything: the physics alone
        return None, {"n": N, "physics_cv_rmse_m": math.sqrt(base_mse), "chosen": None, "candidates": 0,
                      "cv_rmse_m": {"random": math.sqrt(base_mse), "blocked": math.sqrt(base_mse)}}
    n_folds = max(2, min(n_folds, N // 2))
    kmax = max(1, min(max(ks), N - N // n_folds - 2))
    ks = sorted({min(k, kmax) for k in ks if k >= 1})
    schemes = {"random": np.array_split(np.random.default_rng(seed).permutation(N), n_folds),
               "blocked": pattern_blocks(N, max(2, min(n_blocks, N // 2)), patterns)}
    report = {"n": N, "physics_cv_rmse_m": math.sqrt(base_mse)}
    spaces = [False]
    if direction is not None and np.ptp(np.asarray(direction, float), axis=0).max() > 0:
        spaces.append(True)
    # Stage 1, interpolation: inputs and k by the random folds (the radius is irrelevant where
    # data are dense). Stage 2, extrapolation: radius and fade by the contiguous blocks, where
    # the held-out samples are far from the rest and only the reach of the correction matters.
    cands = {use_dir: _space(q, direction if use_dir else None, schemes, kmax) for use_dir in spaces}
    scores = {(use_dir, k): _mse(c[4]["random"], r, k, max(radii) * c[3], min(fades))
              for use_dir, c in cands.items() for k in ks}
    use_dir, k = min(scores, key=scores.get)
    x, center, scale, spacing, parts = cands[use_dir]
    stage2 = {(c, f): {s: _mse(p, r, k, c * spacing, f) for s, p in parts.items()} for c in radii for f in fades}
    c, fade = min(stage2, key=lambda key: stage2[key]["blocked"])
    mse, radius = stage2[(c, fade)], c * spacing
    report.update({"candidates": len(scores) + len(stage2),
                   "chosen": {"use_direction": use_dir, "k": k, "radius_spacings": c, "fade": fade},
                   "cv_rmse_m": {s: math.sqrt(v) for s, v in mse.items()}})
    if mse["random"] >= base_mse or math.sqrt(mse["blocked"]) > (1 - min_gain) * math.sqrt(base_mse):
        report["chosen"] = None        # the correction does not pay in cross-validation: physics alone
        return None, report
    v_phys = np.mean(r ** 2, 0)
    v_cv = np.mean(_cv_errors(parts["random"], r, k, radius, fade)[0] ** 2, 0)
    var_scale, report["cv_coverage_2sigma"] = _variance_scale(parts, r, k, radius, fade, v_cv, v_phys, q, prior)
    report["var_scale"] = var_scale
    res = LocalResidual(x=x, r=r, n_tendons=n, use_direction=use_dir, k=k, radius=radius, fade=fade,
                        center=center, scale=scale, v_phys=v_phys, v_cv=v_cv, var_scale=var_scale)
    return res, report
