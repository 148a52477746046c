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


def _session_rows(plant_tip, seed=0):
    """A quick session's spiral then reversals' run on a plant ``plant_tip(q, runs)``, tips with 30 um noise."""
    opts = SessionOptions(quick=8, memory=True)
    spiral, reversals = spiral_excitation(ROBOT, opts).q, memory_excitation(ROBOT, opts).q
    q = np.vstack([spiral, reversals])
    runs = np.r_[np.zeros(len(spiral)), np.ones(len(reversals))]
    tip = plant_tip(q, runs) + np.random.default_rng(seed).normal(0, 3e-5, q.shape)
    return q, tip, runs


def test_a_memory_the_plant_does_not_have_is_dropped_and_the_fit_is_the_one_without_the_reversals():
    # a plant with a plain backlash (the direction model's own form): the memory gains on no kind of block
    # of the ordinary rows, and the model is exactly the fit of those rows without --memory
    from tdcr.calib.recipe import fit_session_model
    truth = CalibratedModel.nominal(ROBOT, kind="extensible").replace(zero=[5e-4, -3e-4, 1e-4],
                                                                       hysteresis=np.full(3, 2e-4))
    direction = lambda q, runs: np.vstack([truth.history_from_sequence(q[runs == r]) for r in (0, 1)])  # noqa: E731
    q, tip, runs = _session_rows(lambda q, runs: truth.tip(q, direction(q, runs)))
    d, only = direction(q, runs), runs == 1
    offered, _ = fit_session_model(ROBOT, q, tip, "extensible", direction=d, runs=runs, memory=True,
                                   memory_radii=memory_radii(), memory_rows=only, residual=False)
    plain, _ = fit_session_model(ROBOT, q[~only], tip[~only], "extensible", direction=d[~only], runs=runs[~only],
                                 residual=False)
    assert not offered.groups["groups"]["memory"]["kept"] and offered.model.memory is None
    x = np.random.default_rng(1).uniform(-0.01, 0.01, (20, 3))
    np.testing.assert_array_equal(offered.model.tip(x, np.sign(x)), plain.model.tip(x, np.sign(x)))


def test_a_memory_the_plant_has_is_kept_and_predicts_a_new_run_better_than_the_backlash():
    # a plant with a Prandtl-Ishlinskii operator of other radii than the session's (those of the virtual
    # actuators' with_hysteresis(0)) and physics off the nominal: the memory wins on every kind of block of
    # the ordinary rows, and on a new run from home (a walk with reversals of every size) it predicts the
    # tips better than the fit without --memory
    from tdcr.calib.recipe import fit_session_model
    from tdcr.control.sim.actuators import ActuatorParams
    p = ActuatorParams.from_robot(ROBOT).with_hysteresis(0)
    ops = PlayOperators(p.play_radii, np.tile(p.play_weights, (3, 1)))
    truth = CalibratedModel.nominal(ROBOT, kind="extensible").replace(zero=[5e-4, -3e-4, 1e-4])
    plant = lambda q, runs: truth.tip(ops.effective(q, ops.sequence(q, runs=runs)))          # noqa: E731
    q, tip, runs = _session_rows(plant)
    only = runs == 1
    d = np.vstack([truth.history_from_sequence(q[runs == r]) for r in (0, 1)])
    offered, _ = fit_session_model(ROBOT, q, tip, "extensible", direction=d, runs=runs, memory=True,
                                   memory_radii=memory_radii(), memory_rows=only, residual=False)
    plain, _ = fit_session_model(ROBOT, q[~only], tip[~only], "extensible", direction=d[~only], runs=runs[~only],
                                 residual=False)
    assert offered.groups["groups"]["memory"]["kept"]
    walk = np.clip(np.cumsum(np.random.default_rng(2).normal(0, 1e-3, (60, 3)), axis=0), -0.01, 0.01)
    new = plant(walk, np.zeros(len(walk)))                       # from home
    err = {}
    for name, m in (("memory", offered.model), ("backlash", plain.model)):
        history = m.history_of_run(walk, runs=np.zeros(len(walk))) if m.memory is not None \
            else m.history_from_sequence(walk)
        e = m.tip(walk, history) - new
        err[name] = float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
    assert err["memory"] < 0.3 * err["backlash"], err         # 36 um against 335 um when written
