r"""The robot's memory: a Prandtl-Ishlinskii operator on each tendon's displacement.

A tendon's effective displacement depends on its history, not only on where
it is: it lags behind a reversal (play between actuator and tendon, friction
along its path) by an amount that grows with the size of the reversal until
it saturates. The classical rate-independent, invertible form of that memory
is a weighted sum of play (backlash) operators (Prandtl-Ishlinskii; Brokate &
Sprekels 1996, ch. 2). Play operator of radius r on a displacement q(t):

    y(t) = clip(y(t-), q(t) - r, q(t) + r)

(y follows q at a distance r once q has moved r past it; it stays put in
between). Tendon i's effective displacement, with weights w_ik >= 0 on K radii:

    v_i = q_i + sum_k w_ik (y_ik - q_i)

w = 0 is no memory; a single w = 1 is a pure backlash of half-width r. The
state (the history a run carries) is the operators' outputs y, (n K) numbers
per sample, tendon-major. With sum_k w_ik < 1 the map q_i -> v_i at a fixed
state is continuous, piecewise linear and strictly increasing (slope 1 where
every play moves, 1 - sum of the resting plays' weights elsewhere), so it has
an exact inverse (:meth:`PlayOperators.inverse`): the controllers solve the
model for v and then for the displacement that gives v at the current state.

:func:`fit_play` learns the weights from ordinary time-series data (rows in
recording order) by linearising the model around the memoryless displacement:
tip(v) ~ tip(q) + J(q) (v - q), linear in w, non-negative least squares.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls
from tdcr.calib.exceptions import InputError

__all__ = ["PlayOperators", "play", "fit_play", "default_radii", "run_starts", "MAX_WEIGHT"]

_FORMAT = "tdcr.play_operators"
# sum of a tendon's weights at most this: the map q -> v keeps a slope >= 0.05 (an exact, stable inverse)
MAX_WEIGHT = 0.95


def play(q, y, r):
    """One step of a play operator of radius r: ``clip(y, q - r, q + r)``.

    Parameters
    ----------
    q : array_like, shape (...)
        Input now.
    y : array_like, shape (...)
        Output before this step.
    r : array_like
        Radius (>= 0), broadcast against q.

    Returns
    -------
    ndarray
    """
    q = np.asarray(q, float)
    return np.clip(y, q - r, q + r)


@dataclass(frozen=True, eq=False)
class PlayOperators:
    """A Prandtl-Ishlinskii operator on each tendon (the module docstring).

    Attributes
    ----------
    radii : ndarray, shape (K,)
        Play radii (m), > 0.
    weights : ndarray, shape (n, K)
        Weights per tendon and radius, >= 0, each row's sum <= :data:`MAX_WEIGHT`.
    """

    radii: np.ndarray
    weights: np.ndarray

    def __post_init__(self):
        r = np.array(self.radii, dtype=float).reshape(-1)
        w = np.array(self.weights, dtype=float)
        if w.ndim != 2 or w.shape[1] != r.size:
            raise InputError(f"play weights must have shape (n, {r.size}) for {r.size} radii, got {w.shape}")
        if not np.all(r > 0) or not np.all(np.isfinite(r)):
            raise InputError(f"play radii must be finite and > 0 m, got {r}")
        if not np.all(w >= 0) or np.any(w.sum(1) > MAX_WEIGHT + 1e-12):
            raise InputError(f"play weights must be >= 0 with each tendon's sum <= {MAX_WEIGHT}, got {w}")
        r.setflags(write=False)
        w.setflags(write=False)
        object.__setattr__(self, "radii", r)
        object.__setattr__(self, "weights", w)

    n_tendons = property(lambda self: self.weights.shape[0])
    size = property(lambda self: self.weights.size, doc="State numbers per sample: n K.")

    def _split(self, state, q):
        q = np.asarray(q, float)
        if q.shape[-1:] != (self.n_tendons,):
            raise InputError(f"q must have shape (..., {self.n_tendons}), got {q.shape}")
        if state is None:
            return q, np.broadcast_to(q[..., None], q.shape + (self.radii.size,))
        s = np.asarray(state, float)
        if s.shape[-1:] != (self.size,):
            raise InputError(f"play state must have shape (..., {self.size}), got {s.shape}")
        return q, s.reshape(s.shape[:-1] + self.weights.shape)

    def start(self, q):
        """State of a robot at rest at q: every play centred on its input, (..., n K).

        Parameters
        ----------
        q : array_like, shape (..., n)

        Returns
        -------
        ndarray, shape (..., n K)
        """
        q = np.asarray(q, float)
        return np.repeat(q[..., None], self.radii.size, axis=-1).reshape(q.shape[:-1] + (self.size,))

    def advance(self, state, q):
        """State after moving to q (every play stepped), (..., n K).

        Parameters
        ----------
        state : array_like, shape (..., n K), or None (at rest at q)
        q : array_like, shape (..., n)

        Returns
        -------
        ndarray, shape (..., n K)
        """
        q, y = self._split(state, q)
        y = play(q[..., None], y, self.radii)
        return y.reshape(y.shape[:-2] + (self.size,))

    def sequence(self, q, state=None, runs=None):
        """State at each row of q (N, n) in recording order, from ``state`` (default: at rest at q[0]).

        Parameters
        ----------
        q : array_like, shape (N, n)
        state : array_like, shape (n K,), optional
            State before the first row (without ``runs``).
        runs : array_like, shape (N,), optional
            Which run each row belongs to (rows of one run consecutive). Each run
            starts again from the homed robot (:func:`run_starts`): at the first
            row of a run the state is stepped from ``start(0)``, not from the end
            of the run before. None: all rows are one run, from ``state``.

        Returns
        -------
        ndarray, shape (N, n K)
        """
        q = np.asarray(q, float)
        first = run_starts(runs, len(q))
        home = self.start(np.zeros(q.shape[1]))
        s = self.start(q[0]) if state is None else np.asarray(state, float)
        out = np.empty((len(q), self.size))
        for k in range(len(q)):
            if first[k] and runs is not None:
                s = home
            s = self.advance(s, q[k])
            out[k] = s
        return out

    def effective(self, q, state=None):
        """Effective displacements v (..., n) at q, the plays stepped from ``state`` to q.

        Parameters
        ----------
        q : array_like, shape (..., n)
        state : array_like, shape (..., n K), optional
            None: every play centred on q (no history known): v = q.

        Returns
        -------
        ndarray, shape (..., n)
        """
        q, y = self._split(state, q)
        y = play(q[..., None], y, self.radii)
        return q + np.sum(self.weights * (y - q[..., None]), axis=-1)

    def slope(self, q, state=None):
        """dv_i / dq_i at q (..., n): 1 - the weights of the plays at rest (a play at its edge moves on).

        Parameters
        ----------
        q : array_like, shape (..., n)
        state : array_like, shape (..., n K), optional

        Returns
        -------
        ndarray, shape (..., n)
        """
        q, y = self._split(state, q)
        resting = np.abs(y - q[..., None]) < self.radii * (1 - 1e-12)
        return 1.0 - np.sum(self.weights * resting, axis=-1)

    def inverse(self, v, state=None):
        """The displacements q (..., n) whose effective displacements from ``state`` are v: exact.

        v(q) is piecewise linear in each q_i with breakpoints at y_ik -+ r_k and
        slope 1 beyond all of them; the interval holding v is found among the
        breakpoints' values and v is interpolated linearly in it.

        Parameters
        ----------
        v : array_like, shape (..., n)
        state : array_like, shape (..., n K), optional
            None: at rest (every play centred on its input): q = v.

        Returns
        -------
        ndarray, shape (..., n)
        """
        v = np.asarray(v, float)
        if state is None:
            return v.copy()
        _, y = self._split(state, v)
        y = np.broadcast_to(y, v.shape + (self.radii.size,))
        bp = np.sort(np.concatenate([y - self.radii, y + self.radii], axis=-1), axis=-1)      # (..., n, 2K)
        state_b = np.broadcast_to(np.asarray(state, float), v.shape[:-1] + (self.size,))
        vb = np.stack([self.effective(bp[..., j], state_b) for j in range(bp.shape[-1])], axis=-1)
        vv = v[..., None]
        # index of the last breakpoint whose value is <= v (-1: below all of them)
        j = np.sum(vb <= vv, axis=-1) - 1
        lo = np.clip(j, 0, bp.shape[-1] - 2)
        take = lambda a, i: np.take_along_axis(a, i[..., None], axis=-1)[..., 0]   # noqa: E731
        q0, q1, v0, v1 = take(bp, lo), take(bp, lo + 1), take(vb, lo), take(vb, lo + 1)
        inside = q0 + (v - v0) * (q1 - q0) / np.maximum(v1 - v0, 1e-300)
        below = take(bp, np.zeros_like(j)) + (v - take(vb, np.zeros_like(j)))           # slope 1 below all
        last = np.full_like(j, bp.shape[-1] - 1)
        above = take(bp, last) + (v - take(vb, last))                                    # and above all
        return np.where(j < 0, below, np.where(j >= bp.shape[-1] - 1, above, inside))

    def to_dict(self) -> dict:
        """Plain-JSON form (SI)."""
        return {"format": _FORMAT, "version": 1, "radii_m": self.radii.tolist(), "weights": self.weights.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> PlayOperators:
        """Operators from :meth:`to_dict`; InputError naming what is missing.

        Parameters
        ----------
        d : dict

        Returns
        -------
        PlayOperators
        """
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            raise InputError(f"not a {_FORMAT} JSON document")
        for key in ("radii_m", "weights"):
            if not isinstance(d.get(key), list):
                raise InputError(f"play operators JSON: field {key!r} missing or not a list")
        return cls(np.asarray(d["radii_m"], float), np.asarray(d["weights"], float))


def run_starts(runs, n: int) -> np.ndarray:
    """Rows (bool, (n,)) where a run starts: the first row and every row whose run differs from the row before.

    A session's fit rows are several recordings one after the other (the
    excitation, then each task round), each driven from the homed robot; the
    memory's state starts again at home at each of these rows.

    Parameters
    ----------
    runs : array_like, shape (n,), or None
        Run of each row (any labels; rows of one run consecutive). None: one run.
    n : int
        Number of rows.

    Returns
    -------
    ndarray of bool, shape (n,)
    """
    first = np.zeros(n, bool)
    if n:
        first[0] = True
    if runs is not None:
        r = np.asarray(runs)
        if r.shape != (n,):
            raise InputError(f"runs must have one entry per row, shape ({n},), got {r.shape}")
        first[1:] = r[1:] != r[:-1]
    return first


def default_radii(q, k: int = 5):
    """Play radii (m) spread geometrically from 1 % to 20 % of the largest tendon's range in the data.

    Parameters
    ----------
    q : array_like, shape (N, n)
    k : int

    Returns
    -------
    ndarray, shape (k,)
    """
    span = float(np.max(np.ptp(np.asarray(q, float), axis=0)))
    return np.geomspace(0.01, 0.2, k) * max(span, 1e-6)


def fit_play(q, tip, tip_of, jacobian_of, radii=None, *, state=None, states=None, runs=None,
             shared: bool = False):
    """Play weights that best explain the tips of a run: non-negative least squares on the linearised model.

    ``tip(v) ~ tip_of(q) + J(q) (v - q)`` with ``v - q = sum_k w_ik (y_ik - q_i)``
    is linear in w: columns ``J[:, :, i] (y_ik - q_i)``. Each tendon's weights
    are then scaled to sum at most :data:`MAX_WEIGHT`.

    Parameters
    ----------
    q : array_like, shape (N, n)
        Displacements (m), rows in recording order.
    tip : array_like, shape (N, 3)
        Measured tips (m).
    tip_of, jacobian_of : callable
        The memoryless model: ``tip_of(q) -> (N, 3)``, ``jacobian_of(q) -> (N, 3, n)``.
    radii : array_like, shape (K,), optional
        Default :func:`default_radii`.
    state : array_like, shape (n K,), optional
        State before the first row (default: at rest at q[0]).
    states : array_like, shape (N, n K), optional
        The operators' states at the rows, computed on the whole run (for rows
        that are a subsample of it; ``radii`` must then be given).
    runs : array_like, shape (N,), optional
        Run of each row: each run starts from home (:meth:`PlayOperators.sequence`).
    shared : bool
        One set of K weights for every tendon (tendons driven through the same kind
        of transmission): K unknowns instead of n K, for short runs.

    Returns
    -------
    PlayOperators
    """
    q, tip = np.asarray(q, float), np.asarray(tip, float)
    radii = default_radii(q) if radii is None else np.asarray(radii, float)
    n, K = q.shape[1], radii.size
    ops = PlayOperators(radii, np.zeros((n, K)))
    y = (ops.sequence(q, state, runs) if states is None else np.asarray(states, float)).reshape(len(q), n, K)
    J = jacobian_of(q)                                            # (N, 3, n)
    A = (J[:, :, :, None] * (y - q[:, :, None])[:, None])                      # (N, 3, n, K)
    A = A.sum(2).reshape(3 * len(q), K) if shared else A.reshape(3 * len(q), n * K)
    b = (tip - tip_of(q)).reshape(-1)
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0] = 1.0
    w = nnls(A / scale, b)[0] / scale
    w = np.broadcast_to(w, (n, K)).copy() if shared else w.reshape(n, K)
    total = w.sum(1, keepdims=True)
    w = np.where(total > MAX_WEIGHT, w * MAX_WEIGHT / np.maximum(total, 1e-300), w)
    return PlayOperators(radii, w)
