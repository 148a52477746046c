"""The robot's memory (tdcr.calib.hysteresis): a play operator's loops against their closed form, the
Prandtl-Ishlinskii operator's exact inverse, the state carried across a run, and the weights recovered
from a run's tips."""

import numpy as np
import pytest
from tdcr.calib import builtin_robot
from tdcr.calib.hybrid import HybridModel, model_from_dict
from tdcr.calib.hysteresis import MAX_WEIGHT, PlayOperators, fit_play, play
from tdcr.calib.model import CalibratedModel


def test_a_play_operator_traces_its_closed_loop_of_width_two_r():
    # from rest at 0, q = A sin t: y stays at 0 until q = r, then follows q - r up to A - r, stays there until
    # q = A - 2r on the way down, follows q + r down to -A + r, and so on: the parallelogram of width 2r
    A, r = 3e-3, 5e-4
    t = np.linspace(0, 4 * np.pi, 4001)
    q = A * np.sin(t)
    ops = PlayOperators([r], [[0.9]])
    y = ops.sequence(q[:, None])[:, 0]
    rising = np.gradient(q) > 0
    after = t > np.pi / 2 + 0.05                          # past the first maximum: on the loop
    on_up = after & rising & (q > -A + 2 * r + 1e-6)       # rising and past the lower reversal's dead zone
    on_down = after & ~rising & (q < A - 2 * r - 1e-6)
    np.testing.assert_allclose(y[on_up], q[on_up] - r, atol=1e-15)
    np.testing.assert_allclose(y[on_down], q[on_down] + r, atol=1e-15)
    # the first rise from rest: 0 until q reaches r
    first = (t < np.pi / 2) & (q < r)
    np.testing.assert_array_equal(y[first], 0.0)
    # the loop closes: the second period repeats the first after its start
    half = len(t) // 2
    np.testing.assert_allclose(y[half + 1000:], y[1000:half + 1], atol=1e-15)
    # the one-step function is the same operator
    np.testing.assert_allclose(play(q[1:], y[:-1], r), y[1:], atol=0)


def test_the_inverse_is_exact_at_any_state():
    rng = np.random.default_rng(0)
    radii = np.array([1e-4, 5e-4, 2e-3, 6e-3])
    for _ in range(20):
        w = rng.uniform(0, 1, (3, 4))
        w *= rng.uniform(0, MAX_WEIGHT) / w.sum(1, keepdims=True)
        ops = PlayOperators(radii, w)
        state = ops.sequence(rng.uniform(-0.01, 0.01, (30, 3)))[-1]        # a history with reversals
        q = rng.uniform(-0.02, 0.02, (200, 3))
        v = ops.effective(q, np.broadcast_to(state, (200, 12)))
        np.testing.assert_allclose(ops.inverse(v, state), q, atol=1e-13)
        # strictly increasing in each tendon: a larger v needs a larger q
        qs = np.sort(q, axis=0)
        assert np.all(np.diff(ops.effective(qs, np.broadcast_to(state, (200, 12))), axis=0) > 0)
    # without a history the map is the identity both ways
    np.testing.assert_array_equal(ops.effective(q), q)
    np.testing.assert_array_equal(ops.inverse(q), q)


def test_a_pure_backlash_is_the_direction_models_backlash():
    """One play per tendon at (almost) full weight is the physics' backlash term on the same run."""
    robot = builtin_robot("mosqueda2018")
    h = 4e-4
    t = np.linspace(0, 6 * np.pi, 300)
    q = 0.01 * np.stack([np.sin(t), np.sin(t + 2.1), np.sin(t + 4.2)], 1)
    lash = CalibratedModel.nominal(robot, "extensible", hysteresis=[h] * 3)
    d = lash.history_from_sequence(q)
    w = MAX_WEIGHT
    ops = PlayOperators([h], [[w]] * 3)
    memory = HybridModel(CalibratedModel.nominal(robot, "extensible"), memory=ops)
    y = memory.history_from_sequence(q)
    # where a play sits on its edge (it has moved more than 2 h since its last reversal) y = q - h d, so
    # v = q - w h d: the backlash model's u = q - hysteresis d with hysteresis = w h
    edge = np.all(np.isclose(np.abs(y - q), h, rtol=0, atol=1e-15), axis=1)
    assert edge.sum() > 150
    tip_lash = CalibratedModel.nominal(robot, "extensible", hysteresis=[w * h] * 3).tip(q, d)
    np.testing.assert_allclose(memory.tip(q, y)[edge], tip_lash[edge], atol=1e-15)
    # inside the dead zone after a reversal the two differ: the play has not crossed over yet
    assert np.max(np.linalg.norm(memory.tip(q, y)[~edge] - tip_lash[~edge], axis=1)) > 1e-5


def test_the_state_is_carried_across_a_run():
    rng = np.random.default_rng(1)
    ops = PlayOperators([3e-4, 1e-3], rng.uniform(0, 0.4, (3, 2)))
    model = HybridModel(CalibratedModel.nominal(builtin_robot("mosqueda2018")), memory=ops)
    q = np.cumsum(rng.normal(0, 5e-4, (120, 3)), axis=0)
    whole = model.history_from_sequence(q)
    # two runs, the second started from the first's last state, are the one run
    first = ops.sequence(q[:50])
    second = ops.sequence(q[50:], state=first[-1])
    np.testing.assert_array_equal(np.concatenate([first, second]), whole)
    # the same memory gives different tips at one q after different histories (it is a memory), and the
    # inverse at the current state returns to that q
    up = ops.sequence(np.linspace([0, 0, 0], [0.008, 0.002, 0], 40))[-1]
    down = ops.sequence(np.linspace([0.016, 0.004, 0], [0.008, 0.002, 0], 40))[-1]
    qx = np.array([0.008, 0.002, 0.0])
    a, b = model.tip(qx, up), model.tip(qx, down)
    assert np.linalg.norm(a - b) > 1e-4
    for state, target in ((up, a), (down, b)):
        qi = model.inverse(target, direction=state)
        np.testing.assert_allclose(model.tip(qi, state), target, atol=1e-9)


def test_the_weights_are_recovered_from_a_runs_tips_and_saved_in_the_json():
    robot = builtin_robot("mosqueda2018")
    physics = CalibratedModel.nominal(robot, "extensible")
    radii = np.array([2e-4, 6e-4, 1.8e-3])
    truth = PlayOperators(radii, [[0.3, 0.0, 0.2], [0.0, 0.4, 0.1], [0.1, 0.1, 0.3]])
    rng = np.random.default_rng(2)
    # a random walk with reversals of every size
    q = np.clip(np.cumsum(rng.normal(0, 6e-4, (1500, 3)), axis=0), -0.012, 0.012)
    tip = physics.tip(truth.effective(q, truth.sequence(q))) + rng.normal(0, 2e-5, (1500, 3))
    ops = fit_play(q, tip, physics.tip, physics.jacobian, radii)
    np.testing.assert_allclose(ops.weights, truth.weights, atol=0.03)
    model = HybridModel(physics, memory=ops)
    e = model.tip(q, model.history_from_sequence(q)) - tip
    assert np.sqrt(np.mean(np.sum(e ** 2, 1))) < 1e-4
    back = model_from_dict(model.to_dict())
    np.testing.assert_array_equal(back.memory.weights, ops.weights)
    d = model.to_dict()
    del d["memory"]["weights"]
    with pytest.raises(ValueError, match="weights"):
        model_from_dict(d)


def test_the_recipe_keeps_a_memory_the_data_have_and_it_pays_on_the_rest_of_the_run():
    from tdcr.calib.recipe import Recipe
    robot = builtin_robot("mosqueda2018")
    truth_phys = CalibratedModel.nominal(robot, length=[0.21], zero=[1e-3, -5e-4, 0])
    truth = PlayOperators([3e-4, 1e-3, 3e-3], [[0.2, 0.2, 0.2]] * 3)
    t = np.linspace(0, 30 * np.pi, 450)
    q = 0.012 * np.stack([np.sin(t), np.sin(1.3 * t + 2.1), np.sin(0.7 * t + 4.2)], 1) * (
        0.4 + 0.6 * np.abs(np.sin(t / 7)))[:, None]
    tip = truth_phys.tip(truth.effective(q, truth.sequence(q))) + np.random.default_rng(0).normal(0, 5e-5, q.shape)
    d = truth_phys.history_from_sequence(q)
    tr, te = np.arange(300), np.arange(300, 450)
    errs = {}
    for name, cands in (("memory", ("memory",)), ("backlash", ())):
        r = Recipe(residual=False, uncertainty=False, candidates=cands).fit(q[tr], tip[tr], robot, direction=d[tr])
        m = r.model_
        # the held-out end of the run, its state carried from the start of the run
        e = m.tip(q[te], m.history_of_run(q, d)[te]) - tip[te]
        errs[name] = np.sqrt(np.mean(np.sum(e ** 2, 1)))
        assert (m.memory is not None) == (name == "memory") and r.groups_ == cands
    assert errs["memory"] < 0.8 * errs["backlash"], errs


def test_each_run_starts_its_memory_from_home_not_from_the_run_before():
    rng = np.random.default_rng(4)
    ops = PlayOperators([3e-4, 1e-3], rng.uniform(0, 0.4, (3, 2)))
    # the first run goes out to 4 mm and back 0.5 mm; the second starts near there, from home: every play
    # sits at q - r from home, but (for the small radius) above q on the way down from the first run's end
    a = np.concatenate([np.linspace(0, 0.004, 20), np.linspace(0.004, 0.0035, 10)])[:, None] * [1.0, 0.5, -0.7]
    b = np.cumsum(rng.normal(0, 5e-4, (30, 3)), axis=0) + np.array([0.0036, 0.0018, -0.0025])
    q = np.concatenate([a, b])
    runs = np.r_[np.zeros(len(a)), np.ones(len(b))]
    home = ops.start(np.zeros(3))
    states = ops.sequence(q, runs=runs)
    # the second run's first row: its plays stepped from home (centred on 0), i.e. clip(0, q - r, q + r)
    expect = np.clip(0.0, b[0][:, None] - ops.radii, b[0][:, None] + ops.radii).reshape(-1)
    np.testing.assert_allclose(states[len(a)], expect, rtol=0, atol=0)
    np.testing.assert_array_equal(states[:len(a)], ops.sequence(a, state=home))
    np.testing.assert_array_equal(states[len(a):], ops.sequence(b, state=home))
    # ... and not the state run on from the first run's end, which differs there
    assert np.max(np.abs(ops.sequence(q, state=home)[len(a)] - states[len(a)])) > 1e-4
    model = HybridModel(CalibratedModel.nominal(builtin_robot("mosqueda2018")), memory=ops)
    np.testing.assert_array_equal(model.history_of_run(q, runs=runs), states)
    # without run marks: one run, at rest at the first row, as before
    np.testing.assert_array_equal(model.history_of_run(q), ops.sequence(q))
    with pytest.raises(ValueError, match="runs"):
        ops.sequence(q, runs=runs[:-1])


def test_the_weights_fitted_with_run_boundaries_beat_those_that_run_through_them():
    # a PI plant recorded as four runs, each from home (q = 0, plays centred on 0), concatenated: the fit told
    # where each run starts recovers the weights; one told nothing runs the state through the boundaries
    robot = builtin_robot("mosqueda2018")
    physics = CalibratedModel.nominal(robot, "extensible")
    radii = np.array([2e-4, 6e-4, 1.8e-3])
    truth = PlayOperators(radii, [[0.3, 0.0, 0.2], [0.0, 0.4, 0.1], [0.1, 0.1, 0.3]])
    rng = np.random.default_rng(5)
    runs = np.repeat(np.arange(4.0), 150)
    # each run moves out from home to an offset of its own and walks about it: its first rows are far from
    # where the run before ended
    q = np.concatenate([np.clip(off + np.cumsum(rng.normal(0, 6e-4, (150, 3)), axis=0), -0.012, 0.012)
                        for off in rng.uniform(-0.008, 0.008, (4, 3))])
    tip = physics.tip(truth.effective(q, truth.sequence(q, runs=runs))) + rng.normal(0, 2e-5, q.shape)
    with_runs = fit_play(q, tip, physics.tip, physics.jacobian, radii, runs=runs)
    without = fit_play(q, tip, physics.tip, physics.jacobian, radii)
    err = {k: float(np.max(np.abs(o.weights - truth.weights))) for k, o in (("runs", with_runs), ("none", without))}
    assert err["runs"] < 0.03, err
    assert err["runs"] < 0.5 * err["none"], err


def test_shared_weights_recover_a_common_memory_from_a_short_run_better_than_one_per_tendon():
    # a session's few dozen samples: n K = 9 weights are poorly determined, K = 3 shared ones better (the
    # same equations, a third of the unknowns); mean weight error over five seeded 30-sample walks
    robot = builtin_robot("mosqueda2018")
    physics = CalibratedModel.nominal(robot, "extensible")
    radii = np.array([2e-4, 6e-4, 1.8e-3])
    truth = PlayOperators(radii, [[0.25, 0.1, 0.2]] * 3)
    err = {True: [], False: []}
    for seed in range(5):
        rng = np.random.default_rng(seed)
        q = np.clip(np.cumsum(rng.normal(0, 1.5e-3, (30, 3)), axis=0), -0.012, 0.012)
        tip = physics.tip(truth.effective(q, truth.sequence(q))) + rng.normal(0, 1e-4, q.shape)
        for shared in err:
            w = fit_play(q, tip, physics.tip, physics.jacobian, radii, shared=shared).weights
            if shared:
                assert np.all(w == w[0])                                   # one row for every tendon
            err[shared].append(float(np.sqrt(np.mean((w - truth.weights) ** 2))))
    mean = {k: float(np.mean(v)) for k, v in err.items()}
    assert mean[True] < 0.03, mean
    assert mean[True] < 0.6 * mean[False], mean
