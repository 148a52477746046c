"""The excitation that identifies the robot's memory (``tdcr session --memory``): its reversals saturate
each play radius it is meant to identify and leave it partial too, and the weights it yields."""

import numpy as np
import pytest
from tdcr.calib import builtin_robot
from tdcr.calib.hysteresis import PlayOperators, fit_play
from tdcr.calib.model import CalibratedModel
from tdcr.control.exceptions import InputError
from tdcr.control.memory_excitation import (
    MEMORY_AMPLITUDES_M,
    bend_patterns,
    half_swings,
    memory_identification,
    memory_radii,
)
from tdcr.control.session.options import SessionOptions
from tdcr.control.session.steps import memory_excitation, spiral_excitation

ROBOT = builtin_robot("mosqueda2018")


def _edges(q, radii):
    """Per row, tendon and radius: +1 where the play sits at q - r (dragged up), -1 at q + r, 0 inside."""
    y = PlayOperators(radii, np.zeros((q.shape[1], len(radii)))).sequence(q).reshape(q.shape + (len(radii),))
    gap = (q[..., None] - y) / radii
    return np.where(gap > 1 - 1e-9, 1, np.where(gap < -1 + 1e-9, -1, 0))


def test_each_tendons_reversals_saturate_the_radii_below_their_half_swing_and_leave_the_others_partial():
    # around q0, tendon j alone goes +a0, -a1, +a2, ...: after reversal k (to the sign of a_(k+1)) a play
    # of radius r is at its new edge exactly when the half-swing h_k = (a_k + a_(k+1)) / 2 exceeds r
    radii, h = memory_radii(), half_swings()
    a = np.asarray(MEMORY_AMPLITUDES_M)
    K = len(a)
    q0 = np.array([4e-3, -2e-3, -1e-3])
    q = memory_identification(ROBOT, q0)
    assert q.shape == (3 * (K + 1), 3)
    edge = _edges(np.vstack([q0, q]), radii)[1:]              # from rest at the operating point
    for j in range(3):
        rows = slice(j * (K + 1), (j + 1) * (K + 1))
        dq = q[rows, j] - q0[j]
        np.testing.assert_allclose(np.abs(dq[:K]), a)                       # the amplitudes, on tendon j
        np.testing.assert_allclose(dq[K], 0.0, atol=1e-15)                  # and back to the operating point
        e = edge[rows, j]                                                    # (K + 1, radii)
        for k in range(1, K + 1):
            sign = np.sign(dq[k]) if k < K else -np.sign(dq[K - 1])          # the way reversal k - 1 went
            saturated = h[k - 1] > radii
            np.testing.assert_array_equal(e[k][saturated], sign)
            assert np.all(e[k][~saturated] == 0)
        # every radius is both: saturated by some reversal, left inside by another
        for r in range(len(radii)):
            assert {-1, 1} <= set(e[:, r].tolist()) and 0 in e[:, r]
    # the radii lie strictly between consecutive half-swings, so none sits on a reversal's boundary
    assert np.all((radii[::-1] < h[:-1]) & (radii[::-1] > h[1:]))


def test_the_bend_patterns_keep_each_segments_length_and_pull_their_own_tendon():
    for robot in (ROBOT, builtin_robot("seed_two_segment")):
        u = bend_patterns(robot)
        seg = robot.tendon_segment
        np.testing.assert_allclose(np.diag(u), 1.0)
        # equally spaced tendons: each segment's displacements sum to zero (a pure bend, no common mode)
        for s in np.unique(seg):
            np.testing.assert_allclose(u[:, seg == s].sum(axis=1), 0.0, atol=1e-12)
        assert np.all(u[seg[:, None] != seg[None, :]] == 0)          # only the tendon's own segment moves


def test_the_memory_run_is_the_operating_point_then_each_tendons_reversals_and_the_spiral_is_unchanged():
    plain = spiral_excitation(ROBOT, SessionOptions(quick=8))
    mem = spiral_excitation(ROBOT, SessionOptions(quick=8, memory=True))
    np.testing.assert_array_equal(mem.q, plain.q)                    # --memory adds a run, the spiral stays
    np.testing.assert_array_equal(mem.t_s, plain.t_s)
    run = memory_excitation(ROBOT, SessionOptions(quick=8, memory=True))
    np.testing.assert_allclose(run.q[0], plain.q[-1])                # the spiral's end (its largest bend)
    np.testing.assert_array_equal(run.q[1:], memory_identification(ROBOT, run.q[0]))
    np.testing.assert_allclose(run.common, np.tile(plain.common[-1], (len(run.q), 1)))
    # every hold long enough to travel there and settle (the first from home, after the lead-in)
    travel = np.abs(np.diff(run.q, axis=0)).max(axis=1)
    assert np.all(np.diff(run.t_s) >= travel / ROBOT.actuators.speed)
    with pytest.raises(InputError, match="decreasing"):
        memory_identification(ROBOT, plain.q[-1], [1e-3, 2e-3])


def _weight_errors(noise_m, seeds):
    """Per seed, (max |w - w_true|, sum_k |w_k - w_true_k| r_k) of fit_play's shared weights on a synthetic
    Prandtl-Ishlinskii plant with the session's radii, driven by the quick session's spiral then the
    reversals' run (True) or by the spiral alone (False); the physics known, tips with ``noise_m`` noise.

    The second figure is the most the fitted memory's effective displacement can differ from the plant's
    at any state: what an open loop would get wrong in each tendon."""
    physics = CalibratedModel.nominal(ROBOT, "extensible")
    radii = memory_radii()
    opts = SessionOptions(quick=8, memory=True)
    spiral, reversals = spiral_excitation(ROBOT, opts).q, memory_excitation(ROBOT, opts).q
    out = {True: [], False: []}
    for seed in seeds:
        rng = np.random.default_rng(seed)
        w = rng.uniform(0.2, 1.0, radii.size)
        truth = PlayOperators(radii, np.tile(w * 0.6 / w.sum(), (3, 1)))
        for memory in out:
            q = np.vstack([spiral, reversals]) if memory else spiral
            runs = np.r_[np.zeros(len(spiral)), np.ones(len(reversals))] if memory else None
            tip = physics.tip(truth.effective(q, truth.sequence(q, runs=runs))) + rng.normal(0, noise_m, q.shape)
            fitted = fit_play(q, tip, physics.tip, physics.jacobian, radii, runs=runs, shared=True)
            dw = np.abs(fitted.weights[0] - truth.weights[0])
            out[memory].append((float(dw.max()), float(np.sum(dw * radii))))
    return {k: np.array(v) for k, v in out.items()}


def test_the_reversals_determine_the_weights_that_the_spiral_alone_confounds():
    # noise-free tips: what the moves can tell at all. The spiral's steps (millimetres) leave every play at
    # its edge, where only sum_k w_k r_k shows (a backlash); the reversals recover each weight, to the
    # linearisation of fit_play
    err = _weight_errors(0.0, range(5))
    assert np.all(err[True][:, 0] < 0.01), err[True]
    assert np.all(err[False][:, 0] > 5 * err[True][:, 0]), err
    assert np.all(err[False][:, 1] > 5 * err[True][:, 1]), err


def test_with_the_sessions_tip_noise_the_reversals_cut_the_memorys_displacement_error():
    # 20 um per settled tip (the mean of a hold's last frames); ten seeded plants. The small plays move the
    # tip by less than the noise (weight 0.1 at 0.08 mm is about 25 um), so their weights are loose; what
    # they do to the displacements is bounded: sum_k |dw_k| r_k within 0.1 mm on every plant, and on
    # average under 0.6 of the spiral alone's
    err = _weight_errors(2e-5, range(10))
    assert np.all(err[True][:, 1] < 1e-4), err[True]
    assert err[True][:, 1].mean() < 0.6 * err[False][:, 1].mean(), err
