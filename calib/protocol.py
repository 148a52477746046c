r"""The Model protocol: what every calibrated robot model offers the controllers, the session and the fit.

One robot API across every model kind (physics alone, physics plus a learned
residual, a model with a hysteresis memory), declared once so that a caller
asks a model what it can do and never branches on its class:

``tip(q, history)``
    tip marker position (..., 3) in the sensor frame (m) for tendon
    displacements q (..., n), vectorised over leading axes;
``jacobian(q, history)``
    d tip / d q (..., 3, n);
``inverse(target, q0, direction=history)``
    displacements (..., n) that put the tip at ``target`` (or at the nearest
    point it reaches), solved at the given history state (the keyword is
    ``direction`` for every model: what the backlash models' history is);
``predict(q, history, return_std=True)``
    the tip and its predictive standard deviation per axis (m), positive;
history
    the state a model with memory carries through a run: ``history_size``
    numbers per tendon sample, ``start_history(q)`` at rest at q,
    ``advance(history, q_prev, q)`` after a move from q_prev to q, and
    ``history_from_sequence(q)`` the state at each row of a recording
    (rows in recording order), ``history_of_run(q, direction)`` that of
    recorded samples whose directions were recorded. A model whose tip does not depend on the
    history (``uses_history`` False) ignores it; ``None`` always means "no
    history known" (the middle of any backlash, a controller's plain ``tip(q)``).
    For the backlash models the history is the direction of each tendon's
    last move (+1 pull, -1 release, 0 not moved); for the play-operator model
    (:mod:`tdcr.calib.hysteresis`) it is the operators' outputs.
    ``carries_history`` says whether a controller carries the history through
    a run itself and inverts at it: True where the inverse at a history solves
    for the state the move leaves (a play memory: the plays are stepped to the
    solution inside the inverse), False for the backlash-direction models,
    whose direction after a move is its sign, which the controllers choose by
    their own heading. The controllers read it with a default of False, so a
    model written before it existed keeps the backlash-direction path.
``to_dict()``
    the plain-JSON form that :func:`tdcr.calib.hybrid.model_from_dict` reads back.

tests/test_model_protocol.py runs one conformance check on every model kind.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Model", "directions_advance"]


@runtime_checkable
class Model(Protocol):
    """A calibrated robot model (see the module docstring for the contract).

    Attributes
    ----------
    robot : Robot
        The nominal robot it calibrates.
    n_tendons : int
    history_size : int
        Numbers of history state per sample (0: none).
    uses_history : bool
        The tip depends on the history state.
    carries_history : bool
        A controller carries the history through a run and inverts at it (the module docstring).
    """

    robot: object
    n_tendons: int
    history_size: int
    uses_history: bool
    carries_history: bool

    def tip(self, q, history=None) -> np.ndarray:
        """Tip marker position (..., 3) in the sensor frame (m)."""

    def jacobian(self, q, history=None) -> np.ndarray:
        """d tip / d q, shape (..., 3, n)."""

    def inverse(self, target, q0=None, **kw) -> np.ndarray:
        """Displacements (..., n) that put the tip at ``target`` (keyword ``direction``: the history to solve at)."""

    def predict(self, q, history=None, *, return_std=False):
        """The tip (..., 3), with ``return_std`` also its standard deviation per axis (..., 3) (m)."""

    def start_history(self, q) -> np.ndarray:
        """History state (..., history_size) of a robot at rest at q."""

    def advance(self, history, q_prev, q) -> np.ndarray:
        """History state after the move from q_prev to q."""

    def history_from_sequence(self, q) -> np.ndarray:
        """History state (N, history_size) at each row of a run q (N, n) in recording order."""

    def history_of_run(self, q, direction=None):
        """History of recorded samples (rows in recording order) given their recorded directions."""

    def to_dict(self) -> dict:
        """Plain-JSON form (SI)."""


def directions_advance(direction, q_prev, q):
    """The backlash models' history step: a tendon that moved takes the sign of its move, one held keeps its own.

    Parameters
    ----------
    direction : array_like, shape (..., n)
        Direction of each tendon's last move before this step (+1, -1, 0).
    q_prev, q : array_like, shape (..., n)
        Displacements before and after the step (m).

    Returns
    -------
    ndarray, shape (..., n)
    """
    step = np.sign(np.asarray(q, float) - np.asarray(q_prev, float))
    return np.where(step != 0, step, np.asarray(direction, float))
