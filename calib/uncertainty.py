r"""The physics model's predictive uncertainty, growing with the distance from its training data.

Sits between the physics fit (:mod:`tdcr.calib.fit`) and the hybrid model
(:mod:`tdcr.calib.hybrid`): :func:`fit_prior` measures how the physics' error
grows away from the data it was fitted on, :class:`PhysicsPrior` evaluates that
error variance anywhere, and :class:`~tdcr.calib.hybrid.HybridModel` uses it as
its sigma where the learned residual has no support (everywhere, for a
physics-only model). :func:`tdcr.calib.recipe.calibrate` builds one.

With q standardised per column, delta(q) the distance from q to its nearest
training input in median nearest-neighbour spacings, v_i the local mean square
physics residual around training input i (its ``n_neighbours`` nearest) and
i*(q) the training input nearest to q, the prior variance per axis is

    v_prior(q) = v_{i*(q)} g(delta(q)),   g(delta) = (1 + max(delta - delta_0, 0) / lambda)^2

so sigma is the local fit error within delta_0 = 1 spacing of the data (a
gap the data have between their own samples) and grows linearly with the
distance beyond, by its own size every lambda spacings. lambda comes from
blocked cross-validation: the training data are cut into spatial blocks (the
outer third along each of the two principal axes of q, both ways, and the
outer third by distance from the median q), the physics is refitted without
each block, and lambda maximises the Gaussian likelihood of the refitted
physics' errors on the left-out blocks, at the distances they lie from the
data kept (each with the refit's own local level). The level v is local
because the physics' error is not the same everywhere: on ARM-Lab it is
larger at the large bends, where an extrapolation starts from (with one
global level, ARM-Lab's inner -> outer split had 69 % of its errors within
2 sigma instead of 95 %; a development measurement). A free level factor
on top (fitted with lambda) covered 100 % of a synthetic random third: the
blocks' errors near the data are those of a physics that never saw that
region, not of one fitted among its samples.

Why refit: the physics fitted on all the data has seen every block, so its
errors there say nothing about extrapolation; ARM-Lab's inner -> outer split
(benchmarks/bench_hybrid.py) had 47 % of the physics' per-axis errors within
2 sigma of its fit error alone.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree
from tdcr.calib.exceptions import InputError

__all__ = ["PhysicsPrior", "fit_prior", "spatial_folds", "standardise", "pack_array", "unpack_array"]

_FORMAT = "tdcr.physics_prior"


def pack_array(a) -> dict:
    """An array as JSON: little-endian float64 in base64 (exact; a tenth of a number list).

    Parameters
    ----------
    a : array_like

    Returns
    -------
    dict
        ``{"dtype": "<f8", "shape": [...], "base64": "..."}``.
    """
    a = np.ascontiguousarray(a, dtype="<f8")
    return {"dtype": "<f8", "shape": list(a.shape), "base64": base64.b64encode(a.tobytes()).decode("ascii")}


def unpack_array(d, name, what="residual JSON") -> np.ndarray:
    """Inverse of :func:`pack_array`; a plain nested list is accepted too.

    Parameters
    ----------
    d : dict or list
    name : str
        Field name, for the error message.
    what : str
        Document kind, for the error message.

    Returns
    -------
    ndarray
    """
    if isinstance(d, list):
        return np.asarray(d, dtype=float)
    if not isinstance(d, dict) or d.get("dtype") != "<f8" or "base64" not in d or "shape" not in d:
        raise InputError(f"{what}: {name} must be a base64 float64 array {{dtype, shape, base64}}")
    try:
        raw = base64.b64decode(d["base64"], validate=True)
        return np.frombuffer(raw, dtype="<f8").reshape([int(v) for v in d["shape"]]).astype(float)
    except (ValueError, TypeError) as e:
        raise InputError(f"{what}: {name}: {e}") from None


def growth(delta, start, length):
    """g(delta) = (1 + max(delta - start, 0) / length)^2, the prior variance's growth factor.

    Parameters
    ----------
    delta : array_like
        Distance from the data (sample spacings).
    start, length : float
        delta_0 and lambda (spacings); ``length`` inf: no growth.

    Returns
    -------
    ndarray
        Same shape as ``delta``, >= 1, non-decreasing in ``delta``.
    """
    x = np.maximum(np.asarray(delta, float) - start, 0.0)
    return (1.0 + x / length) ** 2


@dataclass(frozen=True, eq=False)
class PhysicsPrior:
    """Error variance of the physics model, growing off its data (see the module docstring).

    Attributes
    ----------
    q : ndarray, shape (N, n)
        Training tendon displacements (m).
    v_local : ndarray, shape (N, 3)
        Local mean square physics residual around each training input, per axis (m^2).
    center, scale : ndarray, shape (n,)
        Standardisation of q.
    spacing : float
        Median nearest-neighbour distance of the training inputs (standardised units).
    start : float
        delta_0 (spacings): no growth within it.
    length : float
        lambda (spacings): sigma doubles over this distance beyond ``start``; inf: no growth measured.
    level : float
        Factor on ``v_local`` (:func:`fit_prior` leaves it at 1: the local fit error).
    _cache : dict
        Search tree, built on first use (not a setting).
    """

    q: np.ndarray
    v_local: np.ndarray
    center: np.ndarray
    scale: np.ndarray
    spacing: float
    start: float
    length: float
    level: float = 1.0
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        q, v = np.array(self.q, dtype=float), np.array(self.v_local, dtype=float)
        if q.ndim != 2 or len(q) < 1 or v.shape != (len(q), 3):
            raise InputError(f"physics prior: q must be (N >= 1, n) and v_local (N, 3), got {q.shape} and {v.shape}")
        if not (self.spacing > 0 and self.start >= 0 and self.length > 0 and self.level > 0):
            raise InputError(f"physics prior: need spacing > 0, start >= 0, length > 0, level > 0; got "
                             f"spacing={self.spacing}, start={self.start}, length={self.length}, level={self.level}")
        for name, a in (("q", q), ("v_local", v), ("center", self.center), ("scale", self.scale)):
            a = np.array(a, dtype=float)
            if not np.all(np.isfinite(a)):
                raise InputError(f"physics prior: {name} must be finite")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if self.center.shape != (q.shape[1],) or self.scale.shape != (q.shape[1],) or np.any(self.scale <= 0):
            raise InputError(f"physics prior: center and scale must be ({q.shape[1]},) with scale > 0")
        if np.any(self.v_local < 0):
            raise InputError("physics prior: v_local must be >= 0")

    n_tendons = property(lambda self: self.q.shape[1])

    def _tree(self):
        if "tree" not in self._cache:
            self._cache["tree"] = cKDTree((self.q - self.center) / self.scale)
        return self._cache["tree"]

    def distance(self, q):
        """Distance (spacings) from each q to the nearest training input, and that input's index.

        Parameters
        ----------
        q : array_like, shape (..., n)
            Tendon displacements (m).

        Returns
        -------
        delta : ndarray, shape (...)
        nearest : ndarray of int, shape (...)
        """
        q = np.asarray(q, dtype=float)
        d, i = self._tree().query(((q - self.center) / self.scale).reshape(-1, self.n_tendons), 1)
        return (d / self.spacing).reshape(q.shape[:-1]), np.asarray(i).reshape(q.shape[:-1])

    def level_at(self, q):
        """The prior's level v_{i*} (times ``level``) (..., 3) (m^2) and growth factor g(delta) (...) at q.

        Parameters
        ----------
        q : array_like, shape (..., n)

        Returns
        -------
        v0 : ndarray, shape (..., 3)
        g : ndarray, shape (...)
        """
        delta, i = self.distance(q)
        return self.level * self.v_local[i], growth(delta, self.start, self.length)

    def variance(self, q):
        """Prior error variance of the physics' tip per axis (..., 3) (m^2): v_{i*} g(delta) (times ``level``).

        Parameters
        ----------
        q : array_like, shape (..., n)

        Returns
        -------
        ndarray, shape (..., 3)
        """
        v0, g = self.level_at(q)
        return v0 * g[..., None]

    def to_dict(self) -> dict:
        """Plain-JSON form (SI); the arrays as base64 float64."""
        return {"format": _FORMAT, "version": 1, "spacing": self.spacing, "start_spacings": self.start,
                "length_spacings": None if math.isinf(self.length) else self.length, "level": self.level,
                "center": self.center.tolist(), "scale": self.scale.tolist(), "q_m": pack_array(self.q),
                "v_local_m2": pack_array(self.v_local)}

    @classmethod
    def from_dict(cls, d: dict) -> PhysicsPrior:
        """The prior of :meth:`to_dict`; raises InputError naming a missing or malformed field."""
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            raise InputError(f"not a {_FORMAT} document")
        what = "physics prior JSON"
        try:
            length = d["length_spacings"]
            return cls(q=unpack_array(d["q_m"], "q_m", what), v_local=unpack_array(d["v_local_m2"], "v_local_m2", what),
                       center=d["center"], scale=d["scale"], spacing=float(d["spacing"]),
                       start=float(d["start_spacings"]), length=math.inf if length is None else float(length),
                       level=float(d["level"]))
        except KeyError as e:
            raise InputError(f"{what}: field {e.args[0]!r} missing") from None
        except (TypeError, ValueError) as e:
            raise InputError(f"{what}: a field has the wrong type or shape: {e}") from None


# ------------------------------------------------------------------ the fit

def standardise(x):
    """Each column centred on its mean and divided by its standard deviation (1 where it is constant).

    Parameters
    ----------
    x : array_like, shape (N, n)

    Returns
    -------
    z : ndarray, shape (N, n)
    center, scale : ndarray, shape (n,)
        ``z = (x - center) / scale``.
    """
    x = np.asarray(x, float)
    center, scale = x.mean(0), x.std(0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    return (x - center) / scale, center, scale


def spatial_folds(z, holdout=1 / 3, n_axes=2):
    """Blocks of the workspace to leave out in turn: the outer ``holdout`` along each principal axis
    (both ways) and by distance from the median.

    Parameters
    ----------
    z : ndarray, shape (N, n)
        Standardised inputs.
    holdout : float
        Fraction of the samples in each block.
    n_axes : int
        Principal axes used.

    Returns
    -------
    list of (str, ndarray of bool, shape (N,))
        Name and held-out mask of each block.
    """
    zc = z - z.mean(0)
    axes = np.linalg.svd(zc, full_matrices=False)[2][: min(n_axes, z.shape[1])]
    scores = [(f"axis {a} {'+' if sg > 0 else '-'}", sg * (zc @ axes[a])) for a in range(len(axes)) for sg in (1, -1)]
    scores.append(("outer", np.linalg.norm(z - np.median(z, 0), axis=1)))
    return [(name, s > np.quantile(s, 1 - holdout)) for name, s in scores]


def _local_level(z, r, k, tree=None):
    """Mean square residual (N, 3) over each input's k nearest inputs (itself included)."""
    tree = cKDTree(z) if tree is None else tree
    i = np.asarray(tree.query(z, k)[1]).reshape(len(z), k)
    return np.mean(r[i] ** 2, 1)


def _level_at(tree, zk, keep, nn, k, residual):
    """``_local_level(zk, r, k, tree)[nn]`` without the residual and the neighbours of every kept input.

    Only the kept inputs nearest to the held-out block need their level, and
    only their k neighbours their residual: on ARM-Lab's 20,000 kept samples
    per block, a few hundred model evaluations instead of all (the same
    neighbours from the same tree, so the same numbers). ``residual(index)``
    gives tip - model at the samples ``index`` of the whole set (``keep`` maps
    rows of ``zk`` to it).
    """
    uniq, inv = np.unique(nn, return_inverse=True)
    nb = np.asarray(tree.query(zk[uniq], k)[1]).reshape(len(uniq), k)
    need, where = np.unique(nb, return_inverse=True)
    r = residual(keep[need])
    return np.mean(r[where.reshape(nb.shape)] ** 2, 1)[inv]


def _spacing(z):
    """Median distance between distinct nearest inputs (repeated inputs, e.g. the same q reached from both
    directions, would make it zero)."""
    u = np.unique(z, axis=0)
    if len(u) < 2:
        return 1.0
    d = cKDTree(u).query(u, 2)[0][:, 1]
    return float(np.median(d)) or float(np.mean(d)) or 1.0


def _nll(e, v):
    """Mean Gaussian negative log likelihood (up to constants) of errors e with variances v."""
    return float(np.mean(np.log(v) + e ** 2 / v))


def _fit_growth(e, v, delta, start):
    """lambda maximising the likelihood of fold errors e (M, 3) with levels v (M, 3) at distances delta (M,):
    a bounded 1-D search (0.1 to 10^4 spacings), kept only when it beats no growth at all (inf)."""
    v = np.maximum(v, 1e-6 * float(np.mean(v)) + 1e-18)

    def nll(length):
        return _nll(e, v * growth(delta, start, length)[:, None])

    opt = math.exp(_minimize_log(lambda t: nll(math.exp(t)), math.log(0.1), math.log(1e4)))
    return opt if nll(opt) < nll(math.inf) else math.inf


def _minimize_log(f, lo, hi):
    """Argmin of a scalar f on [lo, hi]: a coarse grid, then Nelder-Mead from its best point."""
    grid = np.linspace(lo, hi, 25)
    t0 = grid[int(np.argmin([f(t) for t in grid]))]
    res = minimize(lambda t: f(float(np.clip(t[0], lo, hi))), [t0], method="Nelder-Mead",
                   options={"xatol": 1e-3, "fatol": 1e-9})
    return float(np.clip(res.x[0], lo, hi))


def fit_prior(q, tip, physics, refit=None, direction=None, *, n_neighbours=50, holdout=1 / 3, start=1.0):
    """Fit the :class:`PhysicsPrior` of a physics model by blocked cross-validation (module docstring).

    Parameters
    ----------
    q : array_like, shape (N, n)
        Tendon displacements (m) the physics was fitted on.
    tip : array_like, shape (N, 3)
        Measured tips (m).
    physics : object with ``tip(q, direction)``
        The physics model fitted on all of them.
    refit : callable, optional
        ``refit(index)`` -> a model with ``tip(q, direction)``, the physics refitted on the samples
        ``index`` only (raising ValueError when it cannot). None: no growth is measured
        (``length`` inf): sigma is then the fit error at the data, a lower bound far away.
    direction : array_like, shape (N, n), optional
        Directions of the last moves.
    n_neighbours : int
        Neighbours of the local level v.
    holdout : float
        Fraction of the samples in each spatial block.
    start : float
        delta_0 (spacings): no growth within it.

    Returns
    -------
    prior : PhysicsPrior
    report : dict
        Spacing, start and length; the blocks left out with the refitted physics' RMSE there (m)
        and their median distance from the data kept; the fraction of their per-axis errors
        within 2 prior sigma, and within 2 sigma of the fit error alone (no growth).
    """
    q, tip = np.asarray(q, float), np.asarray(tip, float)
    d = None if direction is None else np.asarray(direction, float)
    N = len(q)
    r = tip - physics.tip(q, d)
    z, center, scale = standardise(q)
    spacing, k = _spacing(z), int(max(1, min(n_neighbours, N)))
    tree = cKDTree(z)
    v_local = _local_level(z, r, k, tree)
    E, V, D, blocks = _fold_errors(q, tip, d, z, spacing, k, refit, holdout)
    report = {"spacing": spacing, "start_spacings": start, "n_neighbours": k, "blocks": blocks}
    length = math.inf
    if len(E):
        length = _fit_growth(E, V, D, start)
        g = growth(D, start, length)[:, None]
        report["fold_coverage_2sigma"] = float(np.mean(np.abs(E) <= 2 * np.sqrt(V * g)))
        report["fold_coverage_2sigma_fit_error"] = float(np.mean(np.abs(E) <= 2 * np.sqrt(V)))
        report["fold_distance_p95_spacings"] = float(np.quantile(D, 0.95))
    report.update({"length_spacings": None if math.isinf(length) else length, "level": 1.0})
    return PhysicsPrior(q=q, v_local=v_local, center=center, scale=scale, spacing=spacing, start=start,
                        length=length), report


def _fold_errors(q, tip, d, z, spacing, k, refit, holdout):
    """Errors (M, 3) of the physics refitted without each spatial block, on that block, with the refit's local
    level (M, 3) at the nearest kept input and the distance (M,) to it in spacings; and the blocks' report."""
    E, V, D, blocks = [], [], [], []
    if refit is None or len(q) < 30:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), blocks
    for name, ho in spatial_folds(z, holdout):
        keep = np.flatnonzero(~ho)
        if len(keep) < 10 or not ho.any():
            continue
        try:
            m = refit(keep)
        except ValueError as e:               # InputError and the fit's own failures: skip the block, say so
            blocks.append({"block": name, "skipped": str(e)})
            continue
        tk = cKDTree(z[keep])
        dist, nn = tk.query(z[ho], 1)
        e = m.tip(q[ho], None if d is None else d[ho]) - tip[ho]
        E.append(e)
        V.append(_level_at(tk, z[keep], keep, nn, min(k, len(keep)), lambda i, m=m: tip[i] - m.tip(
            q[i], None if d is None else d[i])))
        D.append(dist / spacing)
        blocks.append({"block": name, "n_held_out": int(ho.sum()), "rmse_m": float(np.sqrt(np.mean(np.sum(e ** 2, 1)))),
                       "median_distance_spacings": float(np.median(dist / spacing))})
    if not E:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), blocks
    return np.concatenate(E), np.concatenate(V), np.concatenate(D), blocks
