r"""The moves that identify the robot's memory: decaying back-and-forths on each tendon (``--memory``).

A Prandtl-Ishlinskii memory (:mod:`tdcr.calib.hysteresis`) is a weighted sum
of plays of several radii. A play of radius r only shows itself on a reversal:
after a move the ways it went, its output lags the input by r; on the way
back it stays put until the input has come back 2 r, then follows at the
other edge. A reversal smaller than 2 r leaves it inside (partial), a larger
one takes it to its other edge (saturated). So the weight of radius r is seen
only in data with reversals on both sides of 2 r, and a session's moves
between samples (millimetres) are mostly far larger than the plays: nearly
every play sits at its edge, where the memory is just a backlash of
half-width sum(w r), and the data cannot tell the two apart
(docs/calibration.md, "The robot's memory").

This is the classic identification signal of such operators (first-order
reversal curves; Brokate & Sprekels 1996, ch. 2): around an operating point
``q0``, for each tendon j in turn, the bend toward it is played back and
forth with amplitudes decaying geometrically,

    q0 + a_0 u_j,  q0 - a_1 u_j,  q0 + a_2 u_j,  ...,  q0 +- a_(K-1) u_j,  q0

with ``u_j`` the pure-bend pattern of tendon j's segment toward it (tendon j
moves by a, the segment's other tendons by ``a cos(sigma_i - sigma_j)``;
the segment's length is unchanged, so it is as safe as the spiral's bends).
The reversal from ``+a_k`` to ``-a_(k+1)`` is a swing of ``a_k + a_(k+1)``;
its half, h_k, is the largest radius it saturates. :func:`memory_radii` puts
one play radius between each pair of consecutive half-swings, so each radius
has reversals that saturate it and reversals that leave it partial.
"""

from __future__ import annotations

import numpy as np
from tdcr.calib.model import CalibratedModel
from tdcr.calib.robot import Robot
from tdcr.control.exceptions import InputError
from tdcr.control.trajectories import Trajectory

__all__ = ["MEMORY_RUN", "MEMORY_AMPLITUDES_M", "half_swings", "memory_radii", "bend_patterns", "memory_identification",
           "memory_trajectory"]

#: The identification run's name: its recording's folder in a session (fit data, like the excitation's)
MEMORY_RUN = "excitation_memory"

#: Reversal amplitudes (m) of each tendon's back-and-forth: 3 mm halving to 0.09 mm, so that the
#: half-swings (2.25 mm to 0.05 mm) span plays from an actuator's deadband to a few millimetres of
#: sheath friction, with 7 samples per tendon.
MEMORY_AMPLITUDES_M = tuple(float(a) for a in 3e-3 * 0.5 ** np.arange(6))


def _check_amplitudes(amplitudes) -> np.ndarray:
    a = np.asarray(amplitudes, dtype=float).reshape(-1)
    if a.size < 2 or not np.all(a > 0) or not np.all(np.diff(a) < 0):
        raise InputError(f"memory amplitudes must be >= 2 decreasing values > 0 m, got {a.tolist()}")
    return a


def half_swings(amplitudes=MEMORY_AMPLITUDES_M) -> np.ndarray:
    """Half of each reversal's swing (m), decreasing: ``(a_k + a_(k+1)) / 2``, and ``a_(K-1) / 2`` back to q0.

    Parameters
    ----------
    amplitudes : sequence of float
        Decreasing amplitudes a_k (m).

    Returns
    -------
    ndarray, shape (K,)
    """
    a = _check_amplitudes(amplitudes)
    return np.append(0.5 * (a[:-1] + a[1:]), 0.5 * a[-1])


def memory_radii(amplitudes=MEMORY_AMPLITUDES_M) -> np.ndarray:
    """The play radii (m, increasing) the back-and-forths identify: the geometric means of consecutive half-swings.

    Radius ``sqrt(h_k h_(k+1))`` is saturated by the reversals 0..k (half-swing
    larger) and left partial by the others.

    Parameters
    ----------
    amplitudes : sequence of float
        Decreasing amplitudes (m).

    Returns
    -------
    ndarray, shape (K - 1,)
    """
    h = half_swings(amplitudes)
    return np.sqrt(h[:-1] * h[1:])[::-1]


def bend_patterns(robot: Robot) -> np.ndarray:
    """Per tendon j, the displacements (n,) of the pure bend of its segment toward it (tendon j moves by 1).

    Parameters
    ----------
    robot : Robot

    Returns
    -------
    ndarray, shape (n, n)
        Row j: ``cos(sigma_i - sigma_j)`` for the tendons i of tendon j's segment, 0 for the others.
    """
    sigma = np.concatenate([np.asarray(s.tendon_angles, dtype=float) for s in robot.segments])
    seg = robot.tendon_segment
    u = np.cos(sigma[None, :] - sigma[:, None])
    return np.where(seg[None, :] == seg[:, None], u, 0.0)


def memory_identification(robot: Robot, q0, amplitudes=MEMORY_AMPLITUDES_M) -> np.ndarray:
    """The back-and-forths around ``q0``: each tendon's decaying reversals, in turn (module docstring).

    Parameters
    ----------
    robot : Robot
    q0 : array_like, shape (n,)
        Operating point (m).
    amplitudes : sequence of float
        Decreasing amplitudes (m).

    Returns
    -------
    ndarray, shape (n (K + 1), n)
        Displacements (m), tendon 0's K reversals and return to q0, then tendon 1's, ...
    """
    a = _check_amplitudes(amplitudes)
    q0 = np.asarray(q0, dtype=float)
    if q0.shape != (robot.n_tendons,):
        raise InputError(f"q0 must have shape ({robot.n_tendons},), got {q0.shape}")
    signed = np.append(a * (-1.0) ** np.arange(a.size), 0.0)                   # +a0, -a1, +a2, ..., 0
    u = bend_patterns(robot)
    return (q0[None, None, :] + signed[None, :, None] * u[:, None, :]).reshape(-1, robot.n_tendons)


def memory_trajectory(robot: Robot, q0, common0, hold_s: float, amplitudes=MEMORY_AMPLITUDES_M):
    """The identification run: to the operating point ``q0``, then :func:`memory_identification` around it.

    The first sample is the operating point itself: the move there from home is
    larger than every radius, so it leaves each play at its edge whatever the
    state before (the run's history is known from its first sample on).

    Parameters
    ----------
    robot : Robot
    q0 : array_like, shape (n,)
        Operating point (m), bend and common mode.
    common0 : array_like, shape (m,)
        Its common-mode part per segment (m): kept through the run, so that a
        back-off on a stalled actuator eases it as in the excitation.
    hold_s : float
        Hold of each sample (s) before :func:`tdcr.control.trajectories.settling_holds`.
    amplitudes : sequence of float
        Decreasing amplitudes (m).

    Returns
    -------
    Trajectory
        ``1 + n (K + 1)`` samples (NaN arcs; tips of the nominal extensible model, only recorded).
    """
    q0 = np.asarray(q0, dtype=float)
    q = np.vstack([q0, memory_identification(robot, q0, amplitudes)])
    k, m = len(q), len(robot.segments)
    nan = np.full((k, m), np.nan)
    common = np.tile(np.asarray(common0, dtype=float).reshape(m), (k, 1))
    tip = CalibratedModel.nominal(robot, kind="extensible").tip(q)
    return Trajectory(MEMORY_RUN, hold_s * np.arange(k), nan, nan, nan.copy(), tip, q, common)
