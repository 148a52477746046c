"""The robot's memory in the controllers: its state carried through a run, the inverse at it, on plants with memory.

The plants are the virtual rig's actuators (:class:`tdcr.control.sim.actuators.Actuators`: latency,
position loop, speed limit, and between the motor and the tendon a known backlash or a
Prandtl-Ishlinskii operator) driving a backbone whose tip is a known function of the true tendon
displacements (a constant-curvature model with zero offsets). The controllers see only the tip and
the encoders, so what their model assumes of the memory is tested, not told. The position loop's
deadband and the encoder's quantum are set near zero: what is left of an error is the memory's.
"""

import numpy as np
import pytest
from tdcr.calib import builtin_robot
from tdcr.calib.hybrid import HybridModel
from tdcr.calib.hysteresis import MAX_WEIGHT, PlayOperators, fit_play, play
from tdcr.calib.model import CalibratedModel
from tdcr.calib.modelfile import load_model
from tdcr.calib.recipe import fit_session_model
from tdcr.control.cli import build_parser, session_options_from_args
from tdcr.control.controllers import Limits, OpenLoop, ResolvedRate, TaskSpacePI, make_controller
from tdcr.control.recording import write_text_atomic
from tdcr.control.sim.actuators import ActuatorParams, Actuators

ROBOT = builtin_robot()
BACKBONE = CalibratedModel.nominal(ROBOT, kind="extensible").replace(zero=[2e-4, -1e-4, 0.0])
LIMITS = Limits.from_robot(ROBOT)
DT = 1 / 15
NEAR_EXACT = dict(deadband=1e-7, encoder_resolution=1e-9)
PI = ActuatorParams.from_robot(ROBOT, backlash=0.0, **NEAR_EXACT).with_hysteresis(0)
HALF = 3e-4                                        # the known play's half-width (m)
PLAY = ActuatorParams.from_robot(ROBOT, backlash=2 * HALF, **NEAR_EXACT)


def _memory_of(params):
    """The plant's PI operator as the model's memory, exactly."""
    return PlayOperators(params.play_radii, np.tile(params.play_weights, (ROBOT.n_tendons, 1)))


def _drive(params, ctrl, targets, hold_s=4.0, record=None):
    """Run ``ctrl`` on the plant, each target held ``hold_s``; the true tip at the end of each hold (m)."""
    act = Actuators(params, ROBOT.n_tendons)
    t, ends, true, enc = 0.0, [], np.zeros(3), np.zeros(3)
    for target in targets:
        for _ in range(int(round(hold_s / DT))):
            q = ctrl.step(t, target, BACKBONE.tip(true), True, enc)
            if record is not None:
                record.append(q.copy())
            true, enc = act.step(t, q)
            t += DT
        ends.append(BACKBONE.tip(true))
    return np.array(ends)


def _targets():
    # back and forth: every tendon reverses, by more than the plays' widths
    v = [[0.0, -0.004, 0.008], [0.0, 0.0, 0.002], [0.003, -0.006, 0.010], [0.0, 0.002, -0.001],
         [0.0, -0.004, 0.008]]
    return BACKBONE.tip(np.array(v))


def _excitation(params, n=60, seed=3, hold_s=3.0):
    """A random walk of held commands on the plant: settled encoder readings and tips, in recording order."""
    rng = np.random.default_rng(seed)
    act = Actuators(params, ROBOT.n_tendons)
    commands = np.clip(np.cumsum(rng.uniform(-0.004, 0.004, (n, 3)), axis=0), -0.012, 0.012)
    t, q, tip = 0.0, [], []
    for c in commands:
        act.step(t, c)
        t += hold_s
        true, enc = act.step(t, None)
        q.append(enc)
        tip.append(BACKBONE.tip(true))
    return np.array(q), np.array(tip)


def _smallest_gain():
    """The smallest singular value of d tip / d v over the targets: a tendon offset moves the tip at least this much."""
    return min(np.linalg.svd(BACKBONE.jacobian(BACKBONE.inverse(p)))[1].min() for p in _targets())


def test_the_actuators_pi_operator_is_the_memory_on_the_motor_path_and_composes_with_the_backlash():
    """The plant's tendon is the model's memory applied to the motor's path; behind a backlash of half-width h
    the plays compose (a play of radius r after one of radius h is one of radius h + r)."""
    rng = np.random.default_rng(4)
    commands = np.cumsum(rng.uniform(-0.002, 0.002, (80, 3)), axis=0)
    for backlash in (0.0, 4e-4):
        params = ActuatorParams.from_robot(ROBOT, backlash=backlash, **NEAR_EXACT).with_hysteresis(1)
        act = Actuators(params, ROBOT.n_tendons)
        motor, true = [], []
        for k, c in enumerate(commands):
            # held long enough for the motor to arrive: between two readings it moves one way only
            act.step(k * 2.0, c)
            x, _ = act.step(k * 2.0 + 1.95, None)
            motor.append(act.motor - params.home)
            true.append(x)
        motor, true = np.array(motor), np.array(true)
        h, r, w = backlash / 2, np.array(params.play_radii), np.array(params.play_weights)
        u, y = np.zeros(3), np.zeros((3, r.size))
        expected = []
        for m in motor:
            u = play(m, u, h)                               # the backlash
            y = play(m[:, None], y, h + r)                  # the plays behind it, composed
            expected.append(u + np.sum(w * (y - u[:, None]), axis=-1))
        np.testing.assert_allclose(true, expected, atol=1e-15)
        if backlash == 0:
            ops = _memory_of(params)
            np.testing.assert_allclose(true, ops.effective(motor, ops.sequence(motor, ops.start(np.zeros(3)))),
                                       atol=1e-15)


def test_the_hysteresis_draw_is_seeded_and_declared():
    a, b = ActuatorParams().with_hysteresis(7), ActuatorParams().with_hysteresis(7)
    assert a == b and a != ActuatorParams().with_hysteresis(8)
    assert len(a.play_radii) == 3 and 0.4 <= sum(a.play_weights) <= 0.7
    assert a.to_dict()["play_radii"] == list(a.play_radii)          # recorded in recording.json


@pytest.mark.parametrize("plant", ["pi", "play"])
def test_open_loop_with_the_memory_lands_on_target_and_without_it_does_not(plant):
    """PI plant, memory given exactly: on target to the solver's tolerance. Known play of half-width h
    (weight 1), memory a play of radius h at the largest weight the model allows: off by the weight
    left, (1 - MAX_WEIGHT) of the memoryless error. Without the memory, every approach stops short by
    sum_k w_k r_k (the plays lagging at their edges) in tendon space, at least that times the smallest
    gain of the tip in v."""
    targets = _targets()
    if plant == "pi":
        params, memory = PI, _memory_of(PI)
    else:
        params, memory = PLAY, PlayOperators([HALF], [[MAX_WEIGHT]] * 3)
    lag = float(np.sum(memory.radii * memory.weights[0])) / (memory.weights[0].sum() if plant == "play" else 1)
    aware = np.linalg.norm(_drive(params, OpenLoop(HybridModel(BACKBONE, memory=memory), LIMITS, DT), targets)
                           - targets, axis=1)
    blind = np.linalg.norm(_drive(params, OpenLoop(BACKBONE, LIMITS, DT), targets) - targets, axis=1)
    assert blind.min() > 0.5 * lag * _smallest_gain()
    if plant == "pi":
        assert aware.max() < 1e-5
    else:
        np.testing.assert_allclose(aware / blind, 1 - MAX_WEIGHT, rtol=0.2)


@pytest.mark.parametrize("plant", ["pi", "play"])
def test_open_loop_with_a_memory_fitted_on_the_plants_own_run_lands_near_target(plant):
    """The memory fitted (:func:`fit_play`, its default radii) from a random walk on the plant, then used on
    other targets: within a fraction of the memoryless error (the default radii do not hold the play's exact
    radius; the PI plant's plays lie between them)."""
    params = PI if plant == "pi" else PLAY
    q, tip = _excitation(params)
    memory = fit_play(q, tip, BACKBONE.tip, BACKBONE.jacobian)
    rng = np.random.default_rng(21)
    targets = BACKBONE.tip(rng.uniform(-0.008, 0.008, (5, 3)))
    fitted = np.linalg.norm(_drive(params, OpenLoop(HybridModel(BACKBONE, memory=memory), LIMITS, DT), targets)
                            - targets, axis=1)
    blind = np.linalg.norm(_drive(params, OpenLoop(BACKBONE, LIMITS, DT), targets) - targets, axis=1)
    assert np.all(fitted < (0.15 if plant == "pi" else 0.3) * blind)


def test_the_controller_carries_the_state_and_its_held_solution_is_a_fixed_point_of_the_move():
    """The history after a run is the memory stepped along the commands sent (slewed, not the goals); at the
    state a move leaves, the model's tip at the command is the target and solving again gives the same
    command: v(q; state after moving to q) = v*."""
    memory = _memory_of(PI)
    model = HybridModel(BACKBONE, memory=memory)
    ctrl = OpenLoop(model, LIMITS, DT)
    assert ctrl.remembers and not ctrl.hysteretic
    kw = dict(q_min=LIMITS.q_min, q_max=LIMITS.q_max, pretension=LIMITS.pretension)
    sent, t = [], 0.0
    for target in _targets():
        for j in range(60):
            sent.append(ctrl.step(t, target).copy())
            t += DT
            if j == 8:
                # mid-move: solving at the state the slew has reached gives the goal solved when it began
                np.testing.assert_allclose(model.inverse(target, ctrl.q, direction=ctrl.history, **kw),
                                           ctrl._held[1], atol=1e-7)
        np.testing.assert_array_equal(ctrl.history, memory.sequence(np.array(sent), memory.start(np.zeros(3)))[-1])
        np.testing.assert_allclose(model.tip(ctrl.q, ctrl.history), target, atol=1e-7)
        np.testing.assert_allclose(model.inverse(target, ctrl.q, direction=ctrl.history, **kw), ctrl.q, atol=1e-7)
        # and the command is not the memoryless one: it leads v* by the plays it moves
        assert np.max(np.abs(ctrl.q - BACKBONE.inverse(target, **kw))) > 0.5 * memory.radii.min()
    ctrl.reset()
    assert ctrl.history is None


def test_the_backlash_direction_models_do_not_carry_a_history():
    lash = BACKBONE.replace(hysteresis=np.full(3, 2e-4))
    for model in (BACKBONE, lash, HybridModel(lash), HybridModel(BACKBONE, memory=PlayOperators([1e-4], np.zeros((3, 1))))):
        ctrl = OpenLoop(model, LIMITS, DT)
        ctrl.step(0.0, BACKBONE.tip(np.zeros(3)))
        assert not ctrl.remembers and ctrl.history is None


@pytest.mark.parametrize(("cls", "plant"), [(TaskSpacePI, "pi"), (TaskSpacePI, "play"), (ResolvedRate, "pi")])
def test_the_closed_loops_at_the_memory_land_on_target(cls, plant):
    """With the exact PI memory the observer sees no model error at the encoders (their own path's history):
    its bias stays at the solver's tolerance, where the memoryless model's bias is the hysteresis. On the
    play plant (the memory at weight MAX_WEIGHT, 5 % short) the corrections within a set-point are solved as
    one move from where it began: solved at the state the last correction left, a small reversal sits in
    the dead zone, where the model's slope is 1 - MAX_WEIGHT, and the command hunts across it."""
    targets = _targets()
    if plant == "pi":
        params, memory = PI, _memory_of(PI)
    else:
        params, memory = PLAY, PlayOperators([HALF], [[MAX_WEIGHT]] * 3)
    ctrl = cls(HybridModel(BACKBONE, memory=memory), LIMITS, dt=DT)
    err = np.linalg.norm(_drive(params, ctrl, targets, hold_s=6.0) - targets, axis=1)
    assert err.max() < 2e-5
    if cls is TaskSpacePI and plant == "pi":
        assert np.linalg.norm(ctrl.bias) < 1e-5
        blind = TaskSpacePI(BACKBONE, LIMITS, dt=DT)
        _drive(PI, blind, targets, hold_s=6.0)
        assert np.linalg.norm(blind.bias) > 0.5 * float(np.sum(PI.play_radii * np.array(PI.play_weights))) \
            * _smallest_gain()


@pytest.mark.parametrize("controller", ["open_loop", "pi"])
def test_a_fit_json_with_a_memory_loads_and_drives_the_controller_identically(tmp_path, controller):
    """FIT.json with a memory fitted on the PI plant's own run, written and read back: the loaded model's
    controller sends the same commands as the fitted one's (to the last bits that the robot description's
    angles in degrees round; a second round trip is exact), and lands near target."""
    q, tip = _excitation(PI)
    fitted = HybridModel(BACKBONE, memory=fit_play(q, tip, BACKBONE.tip, BACKBONE.jacobian))
    path = tmp_path / "FIT.json"
    write_text_atomic(path, fitted.to_json())
    loaded = load_model(path)
    assert loaded.carries_history
    np.testing.assert_array_equal(loaded.memory.weights, fitted.memory.weights)
    np.testing.assert_array_equal(loaded.memory.radii, fitted.memory.radii)
    write_text_atomic(tmp_path / "FIT2.json", loaded.to_json())
    again = load_model(tmp_path / "FIT2.json")
    targets = BACKBONE.tip(np.random.default_rng(5).uniform(-0.008, 0.008, (3, 3)))
    runs = []
    for model in (fitted, loaded, again):
        sent = []
        ends = _drive(PI, make_controller(controller, model, LIMITS, dt=DT), targets, record=sent)
        runs.append((np.array(sent), ends))
    np.testing.assert_allclose(runs[1][0], runs[0][0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(runs[2][0], runs[1][0])
    blind = np.linalg.norm(_drive(PI, OpenLoop(BACKBONE, LIMITS, DT), targets) - targets, axis=1)
    assert np.all(np.linalg.norm(runs[1][1] - targets, axis=1) < 0.15 * blind)


def test_the_session_fit_offers_the_memory_only_when_asked():
    parse = lambda *flags: session_options_from_args(build_parser().parse_args(["session", *flags]))  # noqa: E731
    assert parse("--memory").memory and not parse().memory
    q, tip = _excitation(PI, n=40)
    d = BACKBONE.history_from_sequence(q)             # each tendon's last direction of motion
    offered, _ = fit_session_model(ROBOT, q, tip, "extensible", direction=d, memory=True, residual=False)
    plain, _ = fit_session_model(ROBOT, q, tip, "extensible", direction=d, residual=False)
    assert "memory" in offered.groups["groups"] and plain.groups is None


def test_the_pi_loop_with_a_memory_not_the_plants_lands_on_target_after_an_overshoot():
    """Regression: the observer evaluated the model at the encoders with the history of their own path,
    the inverse at the set-point's history as one move. A tendon that overshot its goal and came back
    (a reversal inside the model's plays) made the two models of the same pose differ by the resting plays'
    weights times the overshoot, and the loop settled on that difference (up to 23 um off). With both at
    the set-point's history the fixed point, encoders on the goal, is the target whatever the memory."""
    # a model like the session's fit on the PI plant: a play of 0.2 mm at weight 0.42 where the plant's
    # smallest is 0.1 mm, and physics a little off (zero offsets, length): the loop's corrections overshoot
    wrong = PlayOperators([2e-4, 4.3e-4], [[0.42, 0.14]] * 3)
    physics = BACKBONE.replace(zero=[5e-4, -3e-4, 1e-4], length=[0.215])
    targets = BACKBONE.tip(np.random.default_rng(30).uniform(-0.008, 0.008, (8, 3)))
    ctrl = TaskSpacePI(HybridModel(physics, memory=wrong), LIMITS, dt=DT)
    err = np.linalg.norm(_drive(PI, ctrl, targets, hold_s=6.0) - targets, axis=1)
    assert err.max() < 2e-6, err                   # 73 um on one target before
