"""The session's excitation (issue 12): safe on an unknown robot, and it backs off instead of stopping.

Checked on the real plants: the rod plant (inextensible, where a common-mode pull is all tension) and the
spring plant, driven through the excitation's displacements."""

import numpy as np
import pytest
from tdcr.calib import builtin_robot
from tdcr.calib import kinematics as K
from tdcr.control.controllers import ExcitationPlayback, Limits
from tdcr.control.sim.actuators import ActuatorParams
from tdcr.control.sim.rod import rod_plant
from tdcr.control.trajectories import excitation_trajectory, from_arcs


@pytest.fixture(scope="module")
def robot():
    return builtin_robot()


def _max_tensions(plant, q_samples, substeps=4):
    """Drive a plant through displacement samples (linearly between them, as slewed actuators do)."""
    worst = np.zeros(q_samples.shape[1])
    prev = np.zeros(q_samples.shape[1])
    for q in q_samples:
        for a in np.linspace(0, 1, substeps + 1)[1:]:
            worst = np.maximum(worst, plant.step(prev + a * (q - prev)).tensions)
        prev = q
    return worst


def test_the_excitation_is_pure_bends_plus_a_small_non_negative_ramped_common_mode(robot):
    traj = excitation_trajectory(robot, 36, 1.2)
    L = robot.segments[0].length
    c = traj.common[:, 0]
    assert c[0] == 0 and np.all(c >= 0) and c.max() <= 0.02 * L + 1e-12
    bend = traj.q - traj.common[:, robot.tendon_segment]
    # the bend part keeps the nominal arc length (chord routing: not exactly a zero sum), the common part
    # alone shortens it
    _, _, ell = K.arcs_from_displacements(bend, robot, tol=None)
    np.testing.assert_allclose(ell, L, rtol=1e-9)
    _, _, ell_q = K.arcs_from_displacements(traj.q, robot, tol=None)
    assert np.all(ell_q <= L + 1e-12) and ell_q.min() < L - 0.01 * L
    # the common mode's envelope grows in steps over the first third: no early sample pulls the full amount
    first = slice(0, 12)
    assert np.all(c[first] <= np.ceil(np.minimum(3 * np.linspace(0, 1, 36)[first], 1) * 6) / 6 * 0.02 * L + 1e-12)


def test_on_the_rod_no_actuator_reaches_its_stall_force(robot):
    # the rod cannot shorten: the old excitation (arc length shortened by up to 5 %) drove every cable to the
    # 150 N stall (issue 12); the new one stays well below it on the seed's rod
    stall = ActuatorParams.from_robot(robot).stall_force
    traj = excitation_trajectory(robot, 36, 1.2)
    worst = _max_tensions(rod_plant(robot, 15.0, 0), traj.q)
    assert worst.max() < 0.8 * stall
    u = np.linspace(0, 1, 36)
    ell = robot.segments[0].length * (1 - 0.025 * (1 - np.cos(2 * np.pi * 3.3 * u)))[:, None]
    theta = np.sqrt(u)[:, None] * robot.segments[0].length / 0.14 * 1.05
    phi = (2 * np.pi * 2.5 * u - np.pi)[:, None]
    old = from_arcs("old", robot, u, theta / ell, phi, ell)
    assert _max_tensions(rod_plant(robot, 15.0, 0), old.q[::3]).max() >= stall


def test_on_the_spring_backbone_the_common_mode_shortens_it(robot):
    # what the extensible model needs to see: the excitation's common mode does change the length there
    from tdcr.control.sim import open_plant
    traj = excitation_trajectory(robot, 36, 1.2)
    k = int(np.argmax(traj.common[:, 0]))
    plant = open_plant("spring", robot, 15.0, 0)
    bend_only = traj.q[k] - traj.common[k, robot.tendon_segment]
    for a in np.linspace(0, 1, 8)[1:]:
        plant.step(a * bend_only)
    len_bend = plant.state.section_lengths.sum()
    for a in np.linspace(0, 1, 5)[1:]:
        plant.step(bend_only + a * traj.common[k, robot.tendon_segment])
    assert plant.state.section_lengths.sum() < len_bend - 1e-3


def test_back_off_halves_the_common_mode_then_the_bends_and_then_gives_up(robot):
    traj = excitation_trajectory(robot, 12, 1.0)
    lim = Limits.from_robot(robot)
    lim = Limits(lim.q_min, lim.q_max)                   # no speed limit: a step's command is its sample's
    ctrl = ExcitationPlayback(traj, robot, lim, dt=0.1, max_back_offs=5)
    k = int(np.argmax(traj.common[:, 0]))
    t = traj.t_s[k] + 0.5
    np.testing.assert_array_equal(ctrl.step(0.0), 0)    # the first command holds home
    np.testing.assert_allclose(ctrl.step(t), traj.q[k], atol=1e-15)
    bend = traj.q[k] - traj.common[k, robot.tendon_segment]
    scales = []
    for _ in range(5):
        assert ctrl.back_off(t, 0)
        scales.append((ctrl.scale, ctrl.bend_scale))
    assert scales == [(0.5, 1), (0.25, 1), (0.125, 1), (0.125, 0.5), (0.125, 0.25)]
    assert not ctrl.back_off(t, 0)                       # the sixth: the run stops as any other
    want = 0.25 * bend + 0.125 * traj.common[k, robot.tendon_segment]
    np.testing.assert_allclose(ctrl.step(t), want, atol=1e-15)
    assert len(ctrl.stats.events) == 5 and "backed off" in ctrl.stats.events[0][1]


def test_a_test_run_controller_does_not_back_off(robot):
    from tdcr.calib.model import CalibratedModel
    from tdcr.control.controllers import OpenLoop, TaskSpacePI
    m = CalibratedModel.nominal(robot, kind="extensible")
    lim = Limits.from_robot(robot)
    assert not OpenLoop(m, lim).back_off(1.0, 0)
    assert not TaskSpacePI(m, lim).back_off(1.0, 0)


def _bend_coords(traj, robot):
    """Each sample's bend (theta cos phi, theta sin phi) per segment, (K, 2 m)."""
    kappa, phi, ell = K.arcs_from_displacements(traj.q - traj.common[:, robot.tendon_segment], robot, tol=None)
    theta = kappa * ell
    return np.concatenate([theta * np.cos(phi), theta * np.sin(phi)], axis=1)


@pytest.mark.parametrize("name", ["seed_two_segment", "seed_three_segment"])
def test_a_multi_segment_spiral_bends_and_shortens_each_segment_on_its_own(name):
    # every segment alike (one phi, thetas in proportion) left the bends on a 2D plane of the 2m-dimensional
    # bend space: the segments' parameters were confounded (a two-segment session's open loop 3.5 mm)
    multi = builtin_robot(name)
    m = len(multi.segments)
    traj = excitation_trajectory(multi, 60, 1.2)
    s = np.linalg.svd(_bend_coords(traj, multi), compute_uv=False)
    assert s[-1] > 0.2 * s[0]                          # all 2 m bend directions, none much weaker
    # the segments' shortenings are not in proportion either
    c = traj.common / np.array([seg.length for seg in multi.segments])
    assert np.linalg.matrix_rank(c, tol=1e-3 * np.abs(c).max()) == m
    # and it stays as safe: pure bends of at most half the seed's, a non-negative common mode
    assert np.all(traj.common >= 0) and traj.common.max() <= 0.02 * max(seg.length for seg in multi.segments)
    theta = np.hypot(*np.split(_bend_coords(traj, multi), 2, axis=1))
    assert np.all(theta <= 0.525 * np.array([seg.length for seg in multi.segments]) / 0.14 + 1e-9)


def test_a_one_segment_spiral_is_the_plain_spiral(robot):
    # the per-segment turns and swings start at the second segment: the seed robot's spiral is unchanged
    traj = excitation_trajectory(robot, 36, 1.2)
    u = np.linspace(0, 1, 36)
    L = robot.segments[0].length
    theta = np.sqrt(u) * L / 0.14 * 1.05 * 0.5
    plain = from_arcs("plain", robot, u, (theta / L)[:, None], (2 * np.pi * 2.5 * u - np.pi)[:, None],
                      np.full((36, 1), L))
    np.testing.assert_allclose(traj.q - traj.common[:, robot.tendon_segment], plain.q, atol=1e-12)
    envelope = np.minimum(np.ceil(np.minimum(3 * u, 1) * 6) / 6, 1.0)
    np.testing.assert_allclose(traj.common[:, 0], envelope * 0.5 * (1 - np.cos(2 * np.pi * 3.3 * u)) * 0.02 * L,
                               atol=1e-15)


def test_task_rounds_stop_when_the_task_is_predicted_as_well_as_the_fit_or_a_round_stops_paying():
    """The learning-curve rule: go on while a round is predicted worse than the model's own cross-validated
    error and better than the round before by ``--task-gain``."""
    from tdcr.control.session.steps import _round_stop

    def rnd(r, err, cv):
        return {"round": r, "held_out_rmse_m": err, "cv_rmse_m": cv}
    gain = 0.1
    # the spiral's model misses the task's region by 3x its own CV error: another round is needed
    assert _round_stop([rnd(1, 0.49e-3, 0.17e-3)], gain) is None
    # the next round is predicted better than the model fits what it has seen: the region is learned
    why = _round_stop([rnd(1, 0.49e-3, 0.17e-3), rnd(2, 0.12e-3, 0.19e-3)], gain)
    assert why is not None and "learned" in why
    # just inside the margin (within 10 % of the CV error) still stops, just outside goes on
    assert "learned" in _round_stop([rnd(1, 0.5e-3, 0.2e-3), rnd(2, 0.219e-3, 0.2e-3)], gain)
    assert _round_stop([rnd(1, 0.5e-3, 0.2e-3), rnd(2, 0.221e-3, 0.2e-3)], gain) is None
    # far above the CV error but no longer improving by 10 %: the rounds stop paying
    why = _round_stop([rnd(1, 0.5e-3, 0.1e-3), rnd(2, 0.46e-3, 0.1e-3)], gain)
    assert why is not None and "-8 %" in why
