"""Backlash end to end: the model's direction input, its inverse, the controllers and the fit data.

The "plant" in the control tests is a CalibratedModel with a per-tendon
backlash, stepped each frame at the direction its actuators really moved
(the sign of their last motion, tracked from the slewed commands): the
controllers only see its tip, so which side of the backlash they assume is
tested, not told.
"""

import numpy as np
import pytest
from tdcr.calib import builtin_robot
from tdcr.calib.hybrid import HybridModel, fit_residual
from tdcr.calib.model import CalibratedModel
from tdcr.control.controllers import Limits, OpenLoop, TaskSpacePI
from tdcr.control.run import settled_means
from tdcr.control.trajectories import excitation_trajectory, settling_holds, task_excitation

ROBOT = builtin_robot()
H = np.array([0.3e-3, 0.25e-3, 0.35e-3])       # backlash half-widths (m, effective displacement)
PLANT = CalibratedModel.nominal(ROBOT, kind="extensible").replace(hysteresis=H, zero=[2e-4, -1e-4, 0.0])
LIMITS = Limits.from_robot(ROBOT)
DT = 1 / 15


def test_at_direction_folds_the_backlash_into_the_zeros():
    rng = np.random.default_rng(0)
    q = rng.uniform(-0.02, 0.02, (50, 3))
    for d in ([1, 1, 1], [-1, 1, 0], [0, -1, -1]):
        d = np.array(d, float)
        folded = PLANT.at_direction(d)
        assert not folded.uses_direction
        np.testing.assert_allclose(folded.tip(q), PLANT.tip(q, np.broadcast_to(d, q.shape)), atol=1e-12)
    assert PLANT.at_direction(np.zeros(3)).zero.tolist() == PLANT.zero.tolist()


@pytest.mark.parametrize("d", [[1, -1, 1], [-1, -1, 1]])
def test_inverse_at_a_direction_round_trips_and_differs_by_the_backlash(d):
    d = np.array(d, float)
    target = PLANT.tip(np.array([0.004, -0.006, 0.009]))
    q_d = PLANT.inverse(target, direction=d)
    q_0 = PLANT.inverse(target)
    np.testing.assert_allclose(PLANT.tip(q_d, d), target, atol=1e-7)
    # the extensible model is a function of q - zero': the solutions differ by exactly h d / gain
    np.testing.assert_allclose(q_d - q_0, H * d / PLANT.gain, atol=1e-7)


def test_a_hybrid_inverse_at_a_direction_round_trips_with_a_direction_residual():
    rng = np.random.default_rng(1)
    q = rng.uniform(-0.015, 0.015, (400, 3))
    d = rng.choice([-1.0, 1.0], (400, 3))
    truth = PLANT.tip(q, d) + 2e-4 * np.sin(40 * q[:, [0, 1, 2]])      # a smooth unmodelled residual
    physics = PLANT.replace(hysteresis=np.zeros(3))                  # knows no backlash: the residual must
    res, rep = fit_residual(q, truth - physics.tip(q), d)
    assert res is not None and rep["chosen"]["use_direction"]
    hybrid = HybridModel(physics, res)
    assert hybrid.uses_direction
    target = truth[7]
    q_sol = hybrid.inverse(target, q[7], direction=d[7])
    np.testing.assert_allclose(hybrid.tip(q_sol, d[7]), target, atol=1e-6)


def _run(ctrl, targets, n_frames=90):
    """Drive the backlash plant: returns the tip at the end of each target's hold."""
    q_act, d_act, ends = np.zeros(3), np.zeros(3), []
    t = 0.0
    for target in targets:
        for _ in range(n_frames):
            measured = PLANT.tip(q_act, d_act)
            q_new = ctrl.step(t, target, measured, True, q_act)
            moved = np.abs(q_new - q_act) > 1e-9       # a solver-tolerance wobble is no move
            d_act = np.where(moved, np.sign(q_new - q_act), d_act)
            q_act = q_new
            t += DT
        ends.append(PLANT.tip(q_act, d_act))
    return np.array(ends)


def _targets():
    # back and forth along tendon 2's bend: every tendon changes way
    qs = [[0.0, -0.004, 0.008], [0.0, 0.0, 0.002], [0.003, -0.006, 0.010], [0.0, 0.002, -0.001], [0.0, -0.004, 0.008]]
    return PLANT.tip(np.array(qs))     # reachable tips (the plant at the middle of its backlash)


def test_open_loop_with_the_backlash_model_lands_on_target_and_without_it_does_not():
    targets = _targets()
    aware = np.linalg.norm(_run(OpenLoop(PLANT, LIMITS, DT), targets) - targets, axis=1)
    blind = np.linalg.norm(_run(OpenLoop(PLANT.replace(hysteresis=np.zeros(3)), LIMITS, DT), targets) - targets,
                           axis=1)
    assert aware.max() < 2e-5                 # exact model, exact direction: only the solver's tolerance
    assert blind.min() > 2e-4                 # the middle of the backlash is off by it on every approach


def test_pi_at_the_right_direction_converges_and_holds_without_flipping_sides():
    ctrl = TaskSpacePI(PLANT, LIMITS, dt=DT)
    targets = _targets()
    err = np.linalg.norm(_run(ctrl, targets, 120) - targets, axis=1)
    assert err.max() < 2e-5
    # a noisy measurement at a hold must not flip the side it assumes (Schmitt trigger on the goal)
    d_before = ctrl.direction.copy()
    rng = np.random.default_rng(2)
    q = ctrl.q.copy()
    for k in range(60):
        ctrl.step(100 + k * DT, targets[-1], PLANT.tip(q, d_before) + rng.normal(0, 2e-5, 3), True, q)
    np.testing.assert_array_equal(ctrl.direction, d_before)


def test_settled_means_gives_the_direction_of_the_last_move_through_encoder_dither():
    t = np.arange(0, 6, 0.05)
    samples = np.array([0.0, 2.0, 4.0])
    q = np.zeros((len(t), 2))
    # tendon 0 rises to 1 mm in hold 0, falls to 0.5 mm in hold 1, stays in hold 2 (dithering by a count);
    # tendon 1 never moves
    q[:, 0] = np.interp(t, [0, 1, 2, 3, 6], [0, 1e-3, 1e-3, 0.5e-3, 0.5e-3])
    q[(t > 4.5) & (np.arange(len(t)) % 2 == 0), 0] += 2e-5
    tip = np.zeros((len(t), 3))
    _, _, d = settled_means(samples, t, q, tip, np.ones(len(t), bool), return_direction=True, move_tol=3e-5)
    np.testing.assert_array_equal(d, [[1, 0], [-1, 0], [-1, 0]])


def test_settling_holds_give_every_step_its_travel_time():
    exc = excitation_trajectory(ROBOT, 24, 1.2)
    speed = ROBOT.actuators.speed
    slow = settling_holds(exc, speed, min_hold_s=1.2, settle_s=0.8)
    hold = np.diff(slow.t_s)                        # sample k is held from t_k to t_(k+1)
    travel = np.abs(np.diff(np.vstack([np.zeros(3), exc.q]), axis=0)).max(axis=1)[:-1]   # into sample k, from home
    np.testing.assert_allclose(hold, np.maximum(1.2, travel / speed + 0.8))
    assert hold.max() > 1.2 + 1e-9                  # the spiral's steps do need more than the seed's hold
    np.testing.assert_array_equal(slow.q, exc.q)


def test_task_rounds_visit_different_samples_of_the_path_both_ways_inside_the_limits():
    q_task = np.linspace([0.0, -0.01, 0.02], [0.01, 0.01, -0.02], 40)
    r1 = task_excitation("r1", ROBOT, q_task, samples=10, round_index=1, spread_m=0.0, limits=LIMITS)
    r2 = task_excitation("r2", ROBOT, q_task, samples=10, round_index=2, spread_m=0.0, limits=LIMITS)
    idx1 = [int(np.argmin(np.abs(q_task - q).sum(1))) for q in r1.q]
    idx2 = [int(np.argmin(np.abs(q_task - q).sum(1))) for q in r2.q]
    assert idx1 == list(range(0, 40, 4)) and idx2 == list(range(1, 40, 4))[::-1]
    wide = task_excitation("w", ROBOT, q_task * 10, samples=10, round_index=1, spread_m=1e-3, limits=LIMITS)
    assert np.all(wide.q >= LIMITS.q_min - 1e-12) and np.all(wide.q <= LIMITS.q_max + 1e-12)
